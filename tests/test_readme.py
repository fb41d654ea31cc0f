"""Every command in the README's code blocks runs, as a user would type it.

The blocks are parsed from README.md (no copy kept here). ``citygeo ...`` lines run in a fresh folder
that holds the embedded sample at its documented path, in this process through the console script's own entry
point (:func:`helpers.docs.run_doc_commands`); ``make ...`` lines are the set-up commands CI
itself runs, so they are not repeated here. Any other command in a bash block fails the test, so a new
example cannot slip by untested.
"""

from __future__ import annotations

import shlex
from pathlib import Path

import pytest
from helpers.docs import doc_folder, readme_commands, run_doc_commands

ROOT = Path(__file__).resolve().parents[1]
SETUP_COMMANDS = {"make"}  # the README's two set-up commands; CI runs them


def test_parser_joins_continuations():
    text = "x\n```bash\nmake demo    # note\ncitygeo aoi a \\\n    --size 6\n# only a comment\n```\n"
    assert readme_commands(text) == ["make demo", "citygeo aoi a      --size 6"]


@pytest.mark.timeout(1200)  # every README command, an index included
@pytest.mark.slow
def test_readme_commands_run(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(doc_folder(tmp_path))
    commands = readme_commands((ROOT / "README.md").read_text())
    runnable = [c for c in commands if shlex.split(c)[0] == "citygeo"]
    others = [c for c in commands if shlex.split(c)[0] not in {"citygeo", *SETUP_COMMANDS}]
    assert not others, f"README commands the test does not know how to run: {others}"
    assert len(runnable) >= 5
    run_doc_commands(runnable, capsys)
    # What the tour says it makes is there.
    assert (tmp_path / "out" / "kreuzberg" / "aoi.json").exists()
    assert (tmp_path / "out" / "kreuzberg-sheet.png").stat().st_size > 10_000
    assert (tmp_path / "out" / "kreuzberg-map.png").stat().st_size > 10_000
    assert (tmp_path / "out" / "kreuzberg-located" / "predictions.parquet").is_file()
    assert (tmp_path / "out" / "corner" / "index.json").is_file()
    for name in ("corner-gps", "corner-anywhere"):
        assert (tmp_path / "out" / name / "predictions.parquet").is_file()
