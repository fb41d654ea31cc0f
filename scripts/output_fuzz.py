"""Every command's ``-o`` against what it must never write over (``make fuzz``; issue 21).

For each command that writes (the CLI registry less ``info`` and ``eval``, which only print), ``-o`` is
pointed at

* ``user``: a user's folder holding a thesis,
* ``file``: a user's file (of the suffix the command writes, where it writes a file),
* ``root``: ``/``,
* ``input``: the command's own input,
* ``ancestor``: the folder holding its input,
* ``symlink``: a symbolic link to the user's folder (or file),

and each time the command must end with one ``citygeo: error:`` line, exit status 2, and leave the whole
workspace (and the package's sample folder) byte-identical: the tree is hashed before and after. ``/`` is
tried under an audit hook (:func:`sys.addaudithook`) that blocks and records any write, rename, removal,
``mkdir`` or ``chmod`` at the top of ``/`` (so a bug cannot write there even when run as root), and its
listing is compared too.

    python scripts/output_fuzz.py [--keep DIR]      # exit 0: nothing changed anywhere
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import os
import shutil
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from citygeo.settings import SAMPLE_CENTER_LATLON  # noqa: E402

CENTER = ",".join(map(str, SAMPLE_CENTER_LATLON))

COMMANDS_COVERED = ("aoi", "tiles", "extrude", "queries", "render", "render-merge", "sheet", "corrupt", "train",
                    "map", "export", "locate", "demo", "study", "index")
CASES = ("user", "file", "root", "input", "ancestor", "symlink")
WRITE_EVENTS = {"open", "os.mkdir", "os.rename", "os.remove", "os.rmdir", "shutil.rmtree", "os.chmod", "os.symlink",
                "os.link", "os.truncate", "os.utime", "shutil.copyfile", "shutil.move", "os.chown"}
GUARD = {"on": False, "hits": []}


def _writes(event: str, args: tuple) -> list[str]:
    """The paths an audited call would create or change (none for a read)."""
    if event == "open":
        path, mode, flags = (list(args) + [None, None, None])[:3]
        writing = (isinstance(mode, str) and any(c in mode for c in "wax+")) or (
            isinstance(flags, int) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_TRUNC))
        return [path] if writing and isinstance(path, str | bytes | os.PathLike) else []
    return [a for a in args[:2] if isinstance(a, str | bytes | os.PathLike)]


def _hook(event: str, args: tuple) -> None:
    if not GUARD["on"] or event not in WRITE_EVENTS:
        return
    for a in _writes(event, args):
        p = Path(os.fsdecode(a)).absolute()
        if p == Path("/") or p.parent == Path("/"):
            GUARD["hits"].append(f"{event} {p}")
            raise PermissionError(f"output_fuzz: {event} {p} blocked")


def tree(paths: list[Path]) -> dict[str, str]:
    out: dict[str, str] = {}
    for root in paths:
        for p in sorted([root, *root.rglob("*")]) if root.is_dir() else [root]:
            key = str(p)
            if p.is_symlink():
                out[key] = "link:" + os.readlink(p)
            elif p.is_dir():
                out[key] = "dir"
            elif p.exists():
                out[key] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def run(argv: list) -> tuple[int, str]:
    from pipeline.cli import main as cli

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = cli([str(a) for a in argv])
    return rc, err.getvalue().strip()


def setup(ws: Path) -> dict[str, Path]:
    """The tiny pipeline of the issue's set-up, inside the workspace ``ws``."""
    from citygeo.settings import BERLIN_SAMPLE

    src = ws / "src"
    src.mkdir()
    shutil.copy(BERLIN_SAMPLE, src / "berlin.gml.gz")
    shutil.copy(ROOT / "tests" / "data" / "berlin_mitte_leipziger.osm.pbf", src / "mitte.osm.pbf")
    (src / "study.toml").write_text(
        '[sources]\nberlin = ["berlin.gml.gz"]\n[[aoi]]\nname = "k"\ncenter_xy = [391490, 5817850]\nsize = 20\n'
        '[[grid]]\nstep = 10\npitch = [0]\n[render]\nsize = [40, 30]\n[train]\npreset = "cpu"\ndevice = "cpu"\n'
        'image_size = "40x30"\nepochs = 1\n')
    w = {n: ws / n for n in ("A", "D", "R", "Q", "S1", "S2")}
    w["q"] = ws / "q.parquet"
    steps = [["aoi", src / "berlin.gml.gz", "-o", w["A"], "--center", CENTER, "--size", "36",
              "--preset", "demo", "-q"],
             ["render", w["A"], "-o", w["D"], "--size", "40x30", "--limit", "96", "-q"],
             ["train", w["D"], "-o", w["R"], "--epochs", "1", "--threads", "1", "--monitor-views", "0", "-q"],
             ["queries", w["A"], "-o", w["q"], "--n", "4", "-q"],
             ["render", w["A"], "--poses", w["q"], "-o", w["Q"], "--size", "40x30", "-q"],
             ["render", w["A"], "-o", w["S1"], "--size", "40x30", "--limit", "16", "--shard", "1/2", "-q"],
             ["render", w["A"], "-o", w["S2"], "--size", "40x30", "--limit", "16", "--shard", "2/2", "-q"]]
    for argv in steps:
        rc, err = run(argv)
        if rc != 0:
            raise SystemExit(f"set-up failed: citygeo {' '.join(map(str, argv))}: {err}")
    return {**w, "src": src}


def commands(w: dict[str, Path]) -> dict[str, tuple[list, Path, str | None]]:
    """name: (argv with OUT, its input, the suffix of the file it writes or None for a folder)."""
    from citygeo.settings import BERLIN_SAMPLE

    sample = w["src"] / "berlin.gml.gz"
    return {
        "aoi": (["aoi", sample, "-o", "OUT", "--center", CENTER, "--size", "20", "--preset", "demo"],
                sample, None),
        "tiles": (["tiles", sample, "-o", "OUT", "--bbox", "391480,5817840,391500,5817860", "--tile", "20"],
                  sample, None),
        "extrude": (["extrude", w["src"] / "mitte.osm.pbf", "-o", "OUT"], w["src"] / "mitte.osm.pbf", ".city.json"),
        "queries": (["queries", w["A"], "-o", "OUT", "--n", "3"], w["A"], ".parquet"),
        "render": (["render", w["A"], "-o", "OUT", "--size", "40x30", "--limit", "8"], w["A"], None),
        "render-merge": (["render-merge", w["S1"], w["S2"], "-o", "OUT"], w["S1"], None),
        "sheet": (["sheet", w["D"], "-o", "OUT", "--n", "2"], w["D"], ".png"),
        "corrupt": (["corrupt", w["Q"], "-o", "OUT", "--edge-drop", "0.2"], w["Q"], None),
        "train": (["train", w["D"], "-o", "OUT", "--epochs", "1", "--threads", "1"], w["D"], None),
        "map": (["map", w["R"], "-o", "OUT"], w["R"], ".png"),
        "export": (["export", w["R"], "-o", "OUT"], w["R"] / "last.pt", None),
        "locate": (["locate", w["R"], w["Q"], "-o", "OUT", "--refine", "none"], w["Q"], None),
        "demo": (["demo", "-o", "OUT", "--epochs", "1"], BERLIN_SAMPLE, None),
        "study": (["study", w["src"] / "study.toml", "-o", "OUT"], w["src"] / "study.toml", None),
        "index": (["index", sample, "-o", "OUT", "--bbox", "391480,5817840,391500,5817860", "--preset", "demo"],
                  sample, None),
    }


def user_file(ws: Path, suffix: str) -> Path:
    """A user's own file with this suffix (real content of that type, not made by citygeo)."""
    path = ws / "user_files" / f"mine{suffix}"
    path.parent.mkdir(exist_ok=True)
    if suffix == ".png":
        from PIL import Image

        Image.new("L", (8, 8), 128).save(path)
    elif suffix == ".parquet":
        import pandas as pd

        pd.DataFrame({"x": [1.0], "y": [2.0], "yaw_deg": [0.0], "pitch_deg": [0.0]}).to_parquet(path)
    else:
        path.write_text('{"type": "CityJSON", "version": "2.0", "CityObjects": {}, "vertices": []}')
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--keep", type=Path, default=None, help="build the workspace here and keep it")
    args = parser.parse_args(argv)
    sys.addaudithook(_hook)
    ws = Path(tempfile.mkdtemp(prefix="citygeo-output-fuzz-")) if args.keep is None else args.keep.resolve()
    ws.mkdir(parents=True, exist_ok=True)
    from citygeo.settings import BERLIN_SAMPLE

    print(f"workspace {ws}: building the tiny pipeline ...", flush=True)
    w = setup(ws)
    user = ws / "U"
    user.mkdir()
    (user / "thesis.tex").write_text("\\documentclass{article} years of work")
    watched = [ws, BERLIN_SAMPLE.parent]
    failures = []
    for name, (template, inp, suffix) in commands(w).items():
        target = user_file(ws, suffix) if suffix else ws / "notes.txt"
        if not suffix:
            target.write_text("my notes")
        link = ws / f"link-{name}{suffix or ''}"  # a file output's link carries its suffix: -o names the link
        link.symlink_to(target if suffix else user)
        outs = {"user": user, "file": target, "root": Path("/"), "input": inp, "ancestor": inp.parent, "symlink": link}
        row = []
        for case in CASES:
            before, top = tree(watched), sorted(os.listdir("/"))
            GUARD["on"], GUARD["hits"] = case == "root", []
            try:
                rc, err = run([outs[case] if a == "OUT" else a for a in template])
            finally:
                GUARD["on"] = False
            after = tree(watched)
            changed = [k for k in set(before) | set(after) if before.get(k) != after.get(k)]
            problems = []
            if rc != 2 or not err.startswith("citygeo: error: ") or "\n" in err:
                problems.append(f"exit {rc}, stderr {err[:200]!r}")
            if changed:
                problems.append(f"changed {sorted(changed)[:3]}")
            if GUARD["hits"] or sorted(os.listdir("/")) != top:
                problems.append(f"touched / ({GUARD['hits'][:2]})")
            row.append("ok" if not problems else "FAIL")
            if problems:
                failures.append(f"{name} -o {case}: {'; '.join(problems)}")
        link.unlink()
        print(f"{name:13s} " + "  ".join(f"{c}={r}" for c, r in zip(CASES, row, strict=True)), flush=True)
    if args.keep is None:
        shutil.rmtree(ws, ignore_errors=True)
    for f in failures:
        print("FAILED", f)
    print(f"{len(COMMANDS_COVERED) * len(CASES) - len(failures)} of {len(COMMANDS_COVERED) * len(CASES)} cases "
          "refused with nothing changed")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
