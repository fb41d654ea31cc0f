"""Study extras (issue 21, reproducers 10 and 11): every value checked under --dry-run, and the inputs of the
localization extra keyed by their settings, so changed settings make new inputs."""

from __future__ import annotations

import json

import pandas as pd
import pytest
from helpers.cli import fails
from helpers.pipeline import tiny_pipeline

from pipeline.cli import main as cli

BASE = """
[sources]
berlin = ["package:samples/berlin_lod2_3910_5817.gml.gz"]
[[aoi]]
name = "k"
center_xy = [391490, 5817850]
size = 36
[[grid]]
step = 10
pitch = [0, 6]
[render]
size = [40, 30]
[train]
preset = "cpu"
device = "cpu"
image_size = "40x30"
epochs = 1
[extras.localization]
n = 2
"""


def config(tmp_path, old: str = "", new: str = "") -> str:
    path = tmp_path / "study.toml"
    text = BASE.replace(old, new) if old else BASE
    assert text != BASE or not old, old
    path.write_text(text)
    return str(path)


def test_the_base_config_passes_the_dry_run(tmp_path, capsys):
    assert cli(["study", config(tmp_path), "-o", str(tmp_path / "S"), "--dry-run"]) == 0
    assert "extras: localization" in capsys.readouterr().err and not (tmp_path / "S").exists()


LOCALIZATION = ['n = "many"', "n = 1.5", "fov = 500", "edge_drop = 5", 'search = "bogus"', "occluders = 1000",
                "seeds = -3", "height_offset = nan", "edge_add = -0.1", "seed = 2.5"]


@pytest.mark.parametrize("value", LOCALIZATION)
def test_dry_run_refuses_bad_localization_values(tmp_path, capsys, value):
    key = value.split(" =")[0]
    path = config(tmp_path, "[extras.localization]\nn = 2", f"[extras.localization]\n{value}")
    fails(capsys, ["study", path, "-o", tmp_path / "S", "--dry-run"], path, f"extras.localization.{key}")


AOI = [("size = 36", f"size = {v}") for v in ("inf", "nan", "0", "-30", "1e12")] + [
    ("center_xy = [391490, 5817850]", "center_xy = inf"),
    ("center_xy = [391490, 5817850]", "center = [952.5, 13.4]")]


@pytest.mark.parametrize(("old", "new"), AOI)
def test_dry_run_refuses_bad_aoi_values(tmp_path, capsys, old, new):
    path = config(tmp_path, old, new)
    fails(capsys, ["study", path, "-o", tmp_path / "S", "--dry-run"], path, "aoi 'k'")


@pytest.mark.parametrize("size", ["30x30", "160x120", "41x31"])
def test_dry_run_refuses_a_train_image_size_that_does_not_fit_the_render(tmp_path, capsys, size):
    path = config(tmp_path, 'image_size = "40x30"', f'image_size = "{size}"')
    fails(capsys, ["study", path, "-o", tmp_path / "S", "--dry-run"], path, "image_size", "40x30")
    assert cli(["study", config(tmp_path, 'image_size = "40x30"', 'image_size = "20x15"'), "-o",
                str(tmp_path / "S"), "--dry-run"]) == 0  # a reduction by a whole factor fits


@pytest.mark.parametrize(("section", "needle"), [
    ("[extras.retrieval]\nk = 0", "extras.retrieval.k"),
    ('[extras.retrieval]\ndescriptors = ["smell"]', "smell"),
    ('[extras.orientation]\ntargets = ["spiral"]', "spiral"),
    ("[extras.orientation]\norientation_weight = {circle = -1}", "orientation_weight.circle"),
    ('[extras.transfer]\nsource = "k"\ntarget = "nowhere"', "nowhere"),
    ('[extras.lod_swap]\nosm = ["missing.osm"]\ncitygml = ["missing.gml"]\ncenter_xy = [0, 0]', "missing.osm"),
])
def test_dry_run_refuses_bad_values_of_the_other_extras(tmp_path, capsys, section, needle):
    path = config(tmp_path)
    with open(path, "a") as f:
        f.write(section + "\n")
    fails(capsys, ["study", path, "-o", tmp_path / "S", "--dry-run"], path, needle)


@pytest.fixture(scope="module")
def p(tmp_path_factory):
    return tiny_pipeline(tmp_path_factory)


def test_localization_inputs_follow_their_settings(p, tmp_path):
    """n=2, then n=5 with edge_drop=0.6: the second call renders 5 queries and corrupts them with 0.6."""
    from pipeline.study.localization import LocalizationOptions, query_sets

    root = tmp_path / "loc"
    first = query_sets(p.aoi, p.dataset, root, LocalizationOptions.from_dict({"n": 2}))
    second = query_sets(p.aoi, p.dataset, root, LocalizationOptions.from_dict({"n": 5, "edge_drop": 0.6}))
    for sets, n, drop in ((first, 2, 0.2), (second, 5, 0.6)):
        assert len(pd.read_parquet(sets["clean"] / "poses.parquet")) == n
        meta = json.loads((sets["corrupted"] / "render.json").read_text())
        assert meta["corruption"]["edge_drop"] == drop
        assert len(pd.read_parquet(sets["corrupted"] / "poses.parquet")) == n
    assert set(first.values()).isdisjoint(second.values())
    again = query_sets(p.aoi, p.dataset, root, LocalizationOptions.from_dict({"n": 2}))
    assert again == first  # unchanged settings: the same inputs, reused
