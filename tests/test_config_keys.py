"""Strict study configs: a key no stage reads is one clear error naming it and the closest valid key."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from citygeo.errors import CityGeoError
from citygeo.keys import closest
from pipeline.cli import main as cli
from pipeline.study import runner as study

ROOT = Path(__file__).resolve().parents[1]
BASE = """
[sources]
berlin = ["package:samples/berlin_lod2_3910_5817.gml.gz"]

[[aoi]]
name = "k"
center_xy = [391490, 5817850]
size = [20, 20]

[[grid]]
name = "s10"
step = 10

[render]
size = [40, 30]

[train]
epochs = 2
"""


def parse(text):
    return study.parse_config(tomllib.loads(text), ROOT / "configs")


@pytest.mark.parametrize(("old", "new", "message"), [
    ("epochs = 2", "epochz = 12", r"unknown key 'epochz' in \[train\]; did you mean 'epochs'\?"),
    ("step = 10", "step = 10\nyaw_stp = 5", r"unknown key 'yaw_stp' in \[\[grid\]\] 's10'; did you mean 'yaw_step'\?"),
    ("size = [20, 20]", "size = [20, 20]\ncentre_xy = [1, 2]",
     r"'centre_xy' in \[\[aoi\]\] 'k'; did you mean 'center_xy'"),
    ("size = [40, 30]", "size = [40, 30]\ndepth_fra = 200", r"'depth_fra' in \[render\]; did you mean 'depth_far'"),
    ("[sources]", "seed = [0]\n[sources]", r"'seed' in the study config \(top level\); did you mean 'seeds'"),
    ("[train]", "[aoi_options]\nterain = 'keep'\n[train]", r"'terain' in \[aoi_options\]; did you mean 'terrain'"),
    ("[train]", "[extras]\nretreival = true\n[train]", r"'retreival' in \[extras\]; did you mean 'retrieval'"),
    ("[train]", "[extras.retrieval]\ndescriptrs = ['thumb']\n[train]",
     r"'descriptrs' in \[extras.retrieval\]; did you mean 'descriptors'"),
    ("[train]", "[extras.localization]\nheigth_offset = 0.4\n[train]",
     r"'heigth_offset' in \[extras.localization\]; did you mean 'height_offset'"),
    ("[train]", "[extras.transfer]\nsource = 'k'\ntarget = 'k'\ntrain = { lrr = 0.1 }\n[train]",
     r"'lrr' in \[extras.transfer.train\]; did you mean 'lr'"),
])
def test_a_typo_in_any_section_is_named_with_its_closest_key(old, new, message):
    parse(BASE)  # the base config is valid
    with pytest.raises(CityGeoError, match=message):
        parse(BASE.replace(old, new, 1))


def test_a_key_the_study_sets_itself_is_an_error_too():
    with pytest.raises(CityGeoError, match=r"\[train\]: 'input' is set by the study per cell \(from `inputs`\)"):
        parse(BASE.replace("epochs = 2", "input = 'edges'"))


def test_every_valid_train_setting_and_aoi_option_passes():
    cfg = parse(BASE.replace("epochs = 2", "epochs = 2\npreset = 'cpu'\nlr = 0.001\norientation = 'circle'\n"
                             "[aoi_options]\nterrain = 'keep'\nmargin = 100\ncamera_height = 1.6"))
    assert cfg.train["epochs"] == 2 and cfg.train["lr"] == 0.001 and cfg.aoi_options["margin"] == 100


def test_dry_run_fails_on_a_typo(tmp_path, capsys):
    path = tmp_path / "typo.toml"
    path.write_text(BASE.replace("epochs = 2", "epochz = 12"))
    assert cli(["study", str(path), "-o", str(tmp_path / "out"), "--dry-run"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"citygeo: error: {path}: unknown key 'epochz' in [train]")
    assert not (tmp_path / "out").exists()


def test_demo_train_options_are_checked_before_anything_runs():
    from pipeline.demo import demo_config

    with pytest.raises(CityGeoError, match=r"'batchsize' in --train-option; did you mean 'batch_size'"):
        demo_config("demo", train={"batchsize": 8})


def test_no_suggestion_for_a_key_like_none():
    assert closest("zzzz", ["epochs", "lr"]) is None
    with pytest.raises(CityGeoError, match=r"unknown key 'zzzz' in \[train\] \(valid: "):
        parse(BASE.replace("epochs = 2", "zzzz = 1"))
