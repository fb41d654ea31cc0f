# Sourced by the set-up scripts: uv does not read pip's configuration, so hand it the local wheel
# folders pip is configured with (`find-links`; e.g. where the CPU build of torch lies on disk).
# Sets UV_LINK_ARGS (an array of --find-links arguments, possibly empty).
UV_LINK_ARGS=()
_links="${PIP_FIND_LINKS:-$("${PYTHON:-python3}" -m pip config get global.find-links 2>/dev/null || true)}"
for _l in $_links; do
  [ -e "${_l#file://}" ] && UV_LINK_ARGS+=(--find-links "$_l")
done
unset _l _links
