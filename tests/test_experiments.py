"""LoD swap (OSM LoD1 vs CityGML LoD2 of Berlin Mitte) and transfer, on a tiny AOI with 1-2 epochs."""

from __future__ import annotations

import json

import pytest

from citygeo.errors import CityGeoError
from pipeline.study import experiments

CENTER = (391225.0, 5819060.0)  # the street north of the Leipziger Strasse row both models have
TINY = {"epochs": 1, "arch": "resnet18-w0.125", "batch_size": 32, "threads": 1, "monitor_views": 64}
GRID = {"size": (20.0, 20.0), "step": 10.0, "yaw_step": 30.0, "pitch": (0.0, 6.0), "image_size": (40, 30)}


@pytest.fixture(scope="module")
def swap(data_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("lod") / "swap"
    osm, gml = [data_dir / "berlin_mitte_leipziger.osm.pbf"], [data_dir / "berlin_lod2_3910_5819.gml.gz"]
    result = experiments.lod_swap(osm, gml, out, center_xy=CENTER, train_settings=TINY, **GRID)
    return out, osm, gml, result


def test_lod_swap_table_and_files(swap):
    out, _, _, r = swap
    assert set(r["table"]) == {"osm", "lod2"} and all(set(row) == {"osm", "lod2"} for row in r["table"].values())
    n_a, n_c = r["common"]["train"], r["common"]["test"]
    assert 0 < n_a <= min(m["valid_train"] for m in r["models"].values())
    assert 0 < n_c <= min(m["valid_test"] for m in r["models"].values())
    for row in r["table"].values():
        for cell in row.values():
            assert cell["A"]["n"] == n_a and cell["C"]["n"] == n_c
            assert cell["A"]["1nn"] is not None and cell["C"]["1nn"] is None
            assert 0.0 <= cell["C"]["D<1_2d"] <= cell["C"]["D<3_2d"] <= 1.0
    assert r["baseline"]["A"]["n"] == n_a and r["baseline"]["C"]["n"] == n_c
    # the two cities differ (LoD1 boxes vs LoD2 roofs) but share their buildings after the common filter
    osm, lod2 = r["models"]["osm"], r["models"]["lod2"]
    assert osm["buildings"]["kept"] < osm["buildings"]["loaded"] and lod2["buildings"]["kept"] > 0
    assert osm["triangles"] != lod2["triangles"]
    for m in ("osm", "lod2"):
        for f in (f"aoi_{m}/aoi.json", f"aoi_{m}/sampling_map.png", f"ds_{m}/render.json", f"run_{m}/last.pt"):
            assert (out / f).is_file(), f
    assert (out / "lod_swap_views.png").stat().st_size > 5_000
    assert json.loads((out / "lod_swap.json").read_text())["common"] == r["common"]
    md = (out / "lod_swap.md").read_text()
    assert md == experiments.lod_swap_markdown(r) and md.count("\n| LoD") == 4 and "(same)" in md
    assert "constant prediction" in md


def test_lod_swap_rerun_reuses_stages(swap):
    out, osm, gml, r = swap
    stamps = {p: p.stat().st_mtime_ns for p in (out / "aoi_osm" / "aoi.json", out / "ds_lod2" / "render.json",
                                                out / "run_osm" / "last.pt", out / "run_lod2" / "last.pt")}
    again = experiments.lod_swap(osm, gml, out, center_xy=CENTER, train_settings=TINY, **GRID)
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    assert again["table"] == r["table"]


def test_lod_swap_errors(swap, tmp_path):
    out, osm, gml, _ = swap
    with pytest.raises(CityGeoError, match="no .*source files"):
        experiments.lod_swap([], gml, tmp_path, center_xy=CENTER, train_settings=TINY, **GRID)
    with pytest.raises(CityGeoError, match=r"other AOI settings \(grid\)"):
        experiments.lod_swap(osm, gml, out, center_xy=CENTER, train_settings=TINY, **{**GRID, "yaw_step": 60.0})
    with pytest.raises(CityGeoError, match="bad grid"):
        experiments.lod_swap(osm, gml, tmp_path, center_xy=CENTER, train_settings=TINY, **{**GRID, "yaw_step": 7.0})


def test_transfer_curves_and_table(swap, tmp_path):
    out, _, _, _ = swap
    settings = {**TINY, "epochs": 2}
    r = experiments.transfer(None, out / "ds_lod2", tmp_path, train_settings=settings, source_run=out / "run_osm")
    assert set(r["runs"]) == {"scratch", "init"}
    for name, run in r["runs"].items():
        assert run["epochs"] == 2 and len(run["history"]) == 2, name
        assert run["final_val_loss"] > 0 and run["A"]["task"] == "A" and run["C"]["task"] == "C"
    cfg = json.loads((tmp_path / "init" / "config.json").read_text())
    assert cfg["init_from"] and "run_osm" in cfg["init_from"]
    assert json.loads((tmp_path / "scratch" / "config.json").read_text())["init_from"] is None
    # the initialized run starts from the source weights: its first epoch differs from scratch's
    h0 = [r["runs"][k]["history"][0]["val_loss"] for k in ("scratch", "init")]
    assert h0[0] != h0[1]
    assert (tmp_path / "transfer.png").stat().st_size > 10_000
    md = (tmp_path / "transfer.md").read_text()
    assert "from scratch" in md and "initialized from source" in md and "transfer.png" in md
    with pytest.raises(CityGeoError, match=r"other settings \(lr\)"):
        experiments.transfer(None, out / "ds_lod2", tmp_path, train_settings={**settings, "lr": 1e-3},
                   source_run=out / "run_osm")
    with pytest.raises(CityGeoError, match="not a training run"):
        experiments.transfer(None, out / "ds_lod2", tmp_path / "x", train_settings=settings, source_run=tmp_path)


def test_cross_model_queries_of_one_model_in_a_run_of_the_other(swap, capsys):
    """LoD2 queries located in the OSM (LoD1) run and back: the 2 x 2 table, and the same on the command line."""
    from pipeline.cli import main as cli
    from pipeline.study.cross_model import cross_model, cross_model_markdown

    out, _, _, _ = swap
    models = ("osm", "lod2")
    doc = cross_model({m: out / f"aoi_{m}" for m in models}, {m: out / f"ds_{m}" for m in models},
                      {m: out / f"run_{m}" for m in models}, out / "cross", n=16, seeds=1, search="fast")
    assert set(doc["rows"]) == {"osm->osm", "osm->lod2", "lod2->osm", "lod2->lod2"}
    located = [r for r in doc["rows"].values() if r["refined"]["n"]]  # a query set without valid views: n = 0
    assert located and all(r["refined"]["n"] == r["network"]["n"] for r in doc["rows"].values())
    for row in located:
        assert 0.0 <= row["refined"]["within_5m"] <= 1.0 and row["refined"]["xy_err_median_m"] >= 0
    qm = located[0]["queries"]
    rm = "lod2" if qm == "osm" else "osm"
    md = cross_model_markdown(doc, experiments.MODEL_NAMES)
    assert md.count("| network + refine |") == 4 and "LoD1 (OSM, extruded)" in md
    capsys.readouterr()
    assert cli(["locate", str(out / f"run_{rm}"), str(out / "cross" / f"queries_{qm}"), "-o", str(out / "cli_cross"),
                "--aoi", str(out / f"aoi_{rm}"), "--seeds", "1", "--search", "fast", "--quiet", "--json"]) == 0
    line = json.loads(capsys.readouterr().out)["metrics"]
    assert line["n"] == doc["rows"][f"{qm}->{rm}"]["refined"]["n"]
