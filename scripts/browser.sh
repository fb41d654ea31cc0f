#!/usr/bin/env bash
# The browser of the page's test (tests/test_serve_browser.py): Debian's chromium and chromium-driver, installed
# where missing as root through apt-get (as setup.sh installs libllvm19). Elsewhere it says what to install and
# exits 0: the test then skips with that reason.
set -euo pipefail
if command -v chromedriver >/dev/null && { command -v chromium >/dev/null || command -v chromium-browser >/dev/null; }; then
  exit 0
fi
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  echo "browser: installing Debian's chromium and chromium-driver for the page's browser test"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null \
    || echo "browser: apt-get could not install chromium: the page's browser test will skip" >&2
else
  echo "browser: no chromium/chromedriver and no root apt-get: the page's browser test will skip" \
       "(apt-get install chromium chromium-driver)" >&2
fi
