"""The shell commands of a Markdown page's code blocks, and running them as the doc tests do (README.md,
docs/photos.md)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def readme_commands(text: str) -> list[str]:
    """The shell commands of the page's ```bash blocks: continuations joined, comments dropped."""
    commands = []
    for block in re.findall(r"^```(?:bash|sh|console)\n(.*?)^```", text, flags=re.S | re.M):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" #", 1)[0].strip() if not line.lstrip().startswith("#") else ""
            if line:
                commands.append(line)
    return commands


def doc_folder(root: Path) -> Path:
    """``root`` made a fresh folder holding the embedded sample at its documented path (``citygeo/samples``)."""
    (root / "citygeo").mkdir(parents=True)
    (root / "citygeo" / "samples").symlink_to(ROOT / "citygeo" / "samples")
    return root


def run_doc_commands(commands: list[str], capsys: pytest.CaptureFixture[str]) -> list[str]:
    """Run ``citygeo ...`` commands in order, in the current folder, through the console script's own entry point
    (:func:`pipeline.cli.main`, in this process: no interpreter start per command); each must succeed without a
    traceback. Returns what each printed on stdout."""
    from pipeline.cli import main

    outs = []
    for c in commands:
        argv = shlex.split(c)
        assert argv[0] == "citygeo", c
        rc = main(argv[1:])
        out, err = capsys.readouterr()
        assert rc == 0, f"{c}\n{out[-2000:]}\n{err[-2000:]}"
        assert "Traceback" not in err, c
        outs.append(out)
    return outs
