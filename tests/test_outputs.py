"""The output rule (citygeo.io): nothing of the user's is ever deleted or changed (issue 21, reproducers 1-6
and the run folder left by a refused ``train --init``).

Every case runs the command as a user would (in-process CLI), checks the one-line error and then that the
tree around it is unchanged, byte for byte (:func:`helpers.pipeline.tree_digest`).
"""

from __future__ import annotations

import json
import os

import pytest
from helpers.cli import fails
from helpers.pipeline import copy, tiny_pipeline, tree_digest

from citygeo.errors import CityGeoError
from citygeo.io import MARKER, OutputKind, check_output_dir, check_output_file, claim_dir, output_dir, read_marker
from citygeo.queries import POSES_FILE
from pipeline.cli import main as cli


@pytest.fixture(scope="module")
def p(tmp_path_factory):
    return tiny_pipeline(tmp_path_factory)


@pytest.fixture
def user(tmp_path):
    """A user's folder with a thesis in it, and a user's text file."""
    u = tmp_path / "U"
    u.mkdir()
    (u / "thesis.tex").write_text("\\documentclass{article} years of work")
    (tmp_path / "notes.txt").write_text("my notes")
    return u


def unchanged(root, argv, capsys, *needles):
    """The CLI refuses ``argv`` with one line holding ``needles`` and leaves ``root`` as it was."""
    before = tree_digest(root)
    capsys.readouterr()  # what earlier commands printed
    err = fails(capsys, argv, *needles)
    assert tree_digest(root) == before, argv
    return err


# -- reproducer 1: locate ------------------------------------------------------------------------------------
def test_locate_never_onto_its_run_nor_a_folder_holding_a_metrics_json(p, user, tmp_path, capsys):
    run = copy(p.run, tmp_path / "R")
    assert cli(["eval", run, "-q"]) == 0 and (run / "metrics.json").is_file()  # eval writes metrics.json
    unchanged(tmp_path, ["locate", run, p.queries, "-o", run, "-q"], capsys, str(run), "input")
    (user / "metrics.json").write_text("{}")  # any folder with a metrics.json is not a locate output
    unchanged(tmp_path, ["locate", run, p.queries, "-o", user, "-q"], capsys, str(user), "thesis.tex")
    assert {"best.pt", "config.json", "last.pt"} <= set(os.listdir(run))


def test_locate_writes_a_new_folder_and_replaces_only_its_own(p, tmp_path, capsys):
    out = tmp_path / "O"
    for _ in range(2):  # the second run replaces its own output
        assert cli(["locate", p.run, p.queries, "-o", out, "--refine", "none", "-q"]) == 0
    assert read_marker(out)["kind"] == "locate"
    assert sorted(os.listdir(out)) == [MARKER, "metrics.json", "predictions.parquet"]
    (out / "mine.md").write_text("x")
    unchanged(tmp_path, ["locate", p.run, p.queries, "-o", out, "--refine", "none", "-q"], capsys, "mine.md")


# -- reproducer 2: export ------------------------------------------------------------------------------------
def test_export_refuses_a_user_folder_the_run_the_dataset_and_a_file(p, user, tmp_path, capsys):
    run = copy(p.run, tmp_path / "R")
    data = copy(p.dataset, tmp_path / "D")
    unchanged(tmp_path, ["export", run, "-o", user], capsys, "thesis.tex")
    unchanged(tmp_path, ["export", run, "-o", run], capsys, "holds the input")
    unchanged(tmp_path, ["export", run, "-o", data], capsys, str(data))
    unchanged(tmp_path, ["export", run, "-o", tmp_path / "notes.txt"], capsys, "exists and is not a folder")
    assert (tmp_path / "notes.txt").read_text() == "my notes"


def test_reexport_keeps_a_user_file_and_a_symlink_stays_a_link(p, tmp_path, capsys):
    run = copy(p.run, tmp_path / "R")
    assert cli(["export", run]) == 0 and cli(["export", run]) == 0  # its own export: replaced
    (run / "export" / "mine.txt").write_text("mine")
    unchanged(tmp_path, ["export", run], capsys, "mine.txt")
    (run / "export" / "mine.txt").unlink()
    link = tmp_path / "lnk"
    link.symlink_to(run / "export", target_is_directory=True)
    assert cli(["export", run, "-o", link]) == 0
    assert link.is_symlink() and (link / "model.safetensors").is_file()
    assert not [e for e in os.listdir(tmp_path) if e.startswith(".lnk")]  # no .lnk.old-PID left behind
    user = tmp_path / "U2"
    user.mkdir()
    (user / "a.txt").write_text("a")
    link2 = tmp_path / "lnk2"
    link2.symlink_to(user, target_is_directory=True)
    unchanged(tmp_path, ["export", run, "-o", link2], capsys, "a.txt")


# -- reproducer 3: train -------------------------------------------------------------------------------------
def test_train_refuses_root_a_user_config_and_a_dataset(p, tmp_path, capsys):
    top = set(os.listdir("/"))
    fails(capsys, ["train", p.dataset, "-o", "/", "--epochs", "1", "-q"], "root folder")
    assert set(os.listdir("/")) == top
    user = tmp_path / "U"
    user.mkdir()
    (user / "config.json").write_text('{"my": "settings"}')
    data = copy(p.dataset, tmp_path / "D")
    q = copy(p.queries, tmp_path / "Q")
    unchanged(tmp_path, ["train", data, "-o", user, "--epochs", "1", "-q"], capsys, "config.json")
    unchanged(tmp_path, ["train", data, "-o", q, "--epochs", "1", "-q"], capsys, "not a training run")
    unchanged(tmp_path, ["train", data, "-o", data, "--epochs", "1", "-q"], capsys, "input")
    unchanged(tmp_path, ["train", data, "-o", data / "run", "--epochs", "1", "-q"], capsys, "inside the input")


def test_refused_train_init_leaves_no_run_folder(p, tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    unchanged(tmp_path, ["train", p.dataset, "-o", tmp_path / "new" / "run", "--init", bad, "--epochs", "1", "-q"],
              capsys, "bad.pt")
    assert not (tmp_path / "new").exists()


# -- reproducer 4: corrupt -----------------------------------------------------------------------------------
def test_corrupt_refuses_a_copy_with_notes_another_render_and_its_own_inside(p, tmp_path, capsys):
    q = copy(p.queries, tmp_path / "Q")
    q2 = copy(p.queries, tmp_path / "Q2")
    (q2 / "notes.md").write_text("notes")
    d = copy(p.dataset, tmp_path / "D")
    unchanged(tmp_path, ["corrupt", q, "-o", q2, "--edge-drop", "0.2"], capsys, str(q2), "not a corrupted copy")
    unchanged(tmp_path, ["corrupt", q, "-o", d, "--edge-drop", "0.2"], capsys, "not a corrupted copy")
    unchanged(tmp_path, ["corrupt", q, "-o", q / "sub"], capsys, "inside the input")
    out = tmp_path / "C"
    assert cli(["corrupt", q, "-o", out, "--edge-drop", "0.2", "-q"]) == 0
    assert cli(["corrupt", q, "-o", out, "--edge-drop", "0.4", "-q"]) == 0  # its own corrupted copy: replaced
    assert json.loads((out / "render.json").read_text())["corruption"]["edge_drop"] == 0.4
    unchanged(tmp_path, ["render", p.aoi, "-o", out, "--size", "40x30", "--limit", "8", "-q"], capsys,
              "corrupted copy")


# -- reproducer 5: render ------------------------------------------------------------------------------------
def test_render_keeps_a_user_poses_parquet_with_or_without_poses(p, tmp_path, capsys):
    user = tmp_path / "U"
    user.mkdir()
    copy(p.poses, user / "poses.parquet")
    unchanged(tmp_path, ["render", p.aoi, "-o", user, "--limit", "8", "-q"], capsys, "poses.parquet")
    unchanged(tmp_path, ["render", p.aoi, "-o", user, "--poses", user / "poses.parquet", "-q"], capsys,
              "holds the input")


# -- reproducer 6: queries -----------------------------------------------------------------------------------
def test_queries_never_into_the_bundle_nor_over_a_text_file(p, user, tmp_path, capsys):
    a = copy(p.aoi, tmp_path / "A")
    unchanged(tmp_path, ["queries", a, "-o", a / "poses.parquet", "--n", "3"], capsys, "inside the input")
    unchanged(tmp_path, ["queries", a, "-o", tmp_path / "notes.txt", "--n", "3"], capsys, "not a pose table")
    out = tmp_path / "q.parquet"
    assert cli(["queries", a, "-o", out, "--n", "3", "-q"]) == 0
    assert cli(["queries", a, "-o", out, "--n", "4", "-q"]) == 0  # its own pose table: replaced
    assert POSES_FILE.ours(out)


# -- the rule itself -----------------------------------------------------------------------------------------
KIND = OutputKind("thing", "a thing", ("a.txt", "b-*"), legacy=lambda f: (f / "thing.json").is_file())


def test_rule_new_empty_own_legacy_foreign_and_places(tmp_path):
    assert check_output_dir(tmp_path / "new", KIND) == (tmp_path / "new").resolve()
    assert not (tmp_path / "new").exists()  # a check creates nothing
    (tmp_path / "empty").mkdir()
    check_output_dir(tmp_path / "empty", KIND)
    with output_dir(tmp_path / "own", KIND) as tmp:
        (tmp / "a.txt").write_text("1")
        (tmp / "b-1").mkdir()
    assert read_marker(tmp_path / "own")["holds"] == ["a.txt", "b-1"]
    with output_dir(tmp_path / "own", KIND) as tmp:  # its own: replaced whole
        (tmp / "a.txt").write_text("2")
    assert sorted(os.listdir(tmp_path / "own")) == [MARKER, "a.txt"]
    (tmp_path / "own" / ".a.txt.x1y2.tmp").write_text("")  # a crashed writer's temporary file is ours
    check_output_dir(tmp_path / "own", KIND)
    (tmp_path / "own" / "c.txt").write_text("user")
    with pytest.raises(CityGeoError, match="c.txt"):
        check_output_dir(tmp_path / "own", KIND)
    check_output_dir(tmp_path / "own", KIND, replace=False)  # written piece by piece: c.txt is never touched
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "thing.json").write_text("{}")
    with pytest.raises(CityGeoError, match="thing.json"):  # recognised, but thing.json is not in the holds
        check_output_dir(tmp_path / "old", KIND)
    claim_dir(tmp_path / "old2", KIND)
    other = OutputKind("other", "another thing", ("a.txt",))
    with pytest.raises(CityGeoError, match="holds a thing, not another thing"):
        check_output_dir(tmp_path / "old2", other)
    for bad, msg in (("/", "root folder"), (os.path.expanduser("~"), "home folder")):
        with pytest.raises(CityGeoError, match=msg):
            check_output_dir(bad, KIND)
    src = tmp_path / "in" / "data.bin"
    src.parent.mkdir()
    src.write_bytes(b"x")
    for out, msg in ((src, "is an input"), (tmp_path / "in", "holds the input"), (tmp_path, "holds the input")):
        with pytest.raises(CityGeoError, match=msg):
            check_output_dir(out, KIND, [src])
    with pytest.raises(CityGeoError, match="inside the input"):
        check_output_file(tmp_path / "in" / "x" / "f.parquet", POSES_FILE, [tmp_path / "in"])
    dangling = tmp_path / "dangling"
    dangling.symlink_to(tmp_path / "nowhere")
    with pytest.raises(CityGeoError, match="does not exist"):
        check_output_dir(dangling, KIND)
    assert not (tmp_path / "nowhere").exists()


def test_every_command_that_writes_checks_its_output():
    """Each command of the CLI registry that takes -o is covered by scripts/output_fuzz.py (make fuzz)."""
    import importlib.util
    from pathlib import Path

    from pipeline.cli import COMMANDS

    spec = importlib.util.spec_from_file_location("output_fuzz", Path(__file__).parents[1] / "scripts" /
                                                  "output_fuzz.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    writers = {name for name in COMMANDS if name not in ("info", "eval", "check")}  # they only print
    assert writers == set(mod.COMMANDS_COVERED)


def test_figure_commands_refuse_a_folder_root_and_a_user_image(p, tmp_path, capsys):
    from PIL import Image

    Image.new("L", (8, 8), 128).save(tmp_path / "mine.png")  # a user's image, not a citygeo figure
    for out, needle in (("/", "is a folder"), (tmp_path, "is a folder"),
                        (tmp_path / "mine.png", "not a contact sheet")):
        unchanged(tmp_path, ["sheet", p.dataset, "-o", out], capsys, needle)
    unchanged(tmp_path, ["map", p.run, "-o", tmp_path / "mine.png"], capsys, "not a distinctiveness map")
    assert cli(["sheet", str(p.dataset), "-o", str(tmp_path / "s.png"), "--n", "2"]) == 0
    assert cli(["sheet", str(p.dataset), "-o", str(tmp_path / "s.png"), "--n", "3"]) == 0  # its own sheet: replaced
    unchanged(tmp_path, ["map", p.run, "-o", tmp_path / "s.png"], capsys, "not a distinctiveness map")
