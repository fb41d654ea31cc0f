"""One WGS84 order everywhere (docs/definitions.md, "Coordinates and their order"): points latitude first, boxes
W,S,E,N, every key naming its order; a lat/lon pair that misses the data but would hit it swapped is told so.

Every flag and file key holding a WGS84 pair is listed in FLAGS and KEYS below, and a scan of the code fails when
one is added without a line here."""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import pytest
from helpers.cli import fails
from pyproj import Transformer

from citygeo.aoi import GridOptions, build_aoi
from citygeo.tiles import make_tiles
from pipeline.cli import build_parser
from pipeline.cli import main as cli
from pipeline.study import runner as study

ROOT = Path(__file__).resolve().parents[1]
BERLIN = "berlin_lod2_3900_5819.gml.gz"  # 4 buildings in Mitte, EPSG:25833
CENTER_XY = (390830.0, 5819000.0)
LON, LAT = Transformer.from_crs("EPSG:25833", "EPSG:4326", always_xy=True).transform(*CENTER_XY)
GRID = {"options": GridOptions(preset="demo", yaw_step=90.0, pitch=(0.0,), margin=50.0)}

FLAGS = {"--center": "LAT,LON", "--prior": "LAT,LON", "--bbox-wgs84": "W,S,E,N"}
"""Every flag taking WGS84 degrees, with its order (the metavar)."""
KEYS = {"center_lat_lon": "lat,lon", "center_wgs84": "lat,lon", "center": "lat,lon (study [[aoi]])",
        "extent_wsen": "W,S,E,N", "extent_wgs84": "W,S,E,N", "bbox_wsen": "W,S,E,N", "bbox_wgs84": "W,S,E,N",
        "tiles_bbox_wsen": "W,S,E,N", "tiles_bbox_wgs84": "W,S,E,N", "lat": "scalar", "lon": "scalar"}
"""Every file or config key holding WGS84 degrees, with its order."""


def _is_point(pair, lat=LAT, lon=LON, tol=0.01) -> bool:
    return abs(pair[0] - lat) < tol and abs(pair[1] - lon) < tol


def _is_box(box, lat=LAT, lon=LON, tol=0.01) -> bool:
    w, s, e, n = box
    return w < e and s < n and w - tol < lon < e + tol and s - tol < lat < n + tol


def test_every_wgs84_flag_and_key_in_the_code_is_listed_here():
    """Every option of every command whose metavar or help speaks of WGS84 degrees, and every quoted key naming
    wgs84 / lat_lon / wsen in the package sources, is one listed above (and each listed one exists)."""
    flags = {}
    parser = build_parser("*")
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, p in sub.choices.items():
        for a in p._actions:
            text = f"{a.metavar or ''} {a.help or ''}"
            if re.search(r"WGS84|\bLAT\b|\bLON\b|latitude|longitude", text, re.IGNORECASE):
                flags.setdefault(a.option_strings[-1], set()).add((name, a.metavar))
    assert {f: {m for _, m in v} for f, v in flags.items()} == {f: {m} for f, m in FLAGS.items()}
    pattern = re.compile(r"""["']([a-z_]*(?:wgs84|lat_lon|wsen)[a-z_]*)["']""")
    found = set()
    for pkg in ("citygeo", "render", "learn", "locate", "pipeline"):
        for path in (ROOT / pkg).rglob("*.py"):
            found |= set(pattern.findall(path.read_text()))
    listed = {k for k in KEYS if re.search("wgs84|lat_lon|wsen", k)}
    assert found - {"wgs84"} == listed


def test_metavars_name_the_order(capsys):
    for cmd, flag in (("aoi", "--center"), ("tiles", "--bbox-wgs84"), ("locate", "--prior")):
        assert cli([cmd, "--help"]) == 0
        out = capsys.readouterr().out
        assert f"{flag} {FLAGS[flag]}" in out


def test_aoi_center_lat_lon_and_its_keys(data_dir, tmp_path, capsys):
    out = tmp_path / "a"
    assert cli(["aoi", str(data_dir / BERLIN), "-o", str(out), "--center", f"{LAT},{LON}", "--size", "40",
                "--preset", "demo", "--yaw-step", "90", "--pitch", "0"]) == 0
    meta = json.loads((out / "aoi.json").read_text())
    assert _is_point(meta["center_lat_lon"], tol=1e-6) and meta["center_wgs84"] == meta["center_lat_lon"]
    assert meta["center"] == pytest.approx(list(CENTER_XY), abs=0.01)
    capsys.readouterr()  # the bundle's summary (stderr)
    # the same pair swapped misses, and the error says the swapped one hits
    fails(capsys, ["aoi", data_dir / BERLIN, "-o", tmp_path / "b", "--center", f"{LON},{LAT}", "--size", "40"],
          "does not overlap the data", "other way round", f"--center {LAT},{LON}", "LAT,LON")
    # a pair that misses both ways gets no such hint
    with pytest.raises(Exception, match="does not overlap") as err:
        build_aoi([data_dir / BERLIN], tmp_path / "c", center=(52.0, 13.0), size_m=(40.0, 40.0),
                  options=GridOptions(preset="demo"))
    assert "other way round" not in str(err.value)
    # latitude beyond 90 (a longitude first, far from the equator's longitudes): the range error hints too
    far = (-122.42, 37.77)  # San Francisco lon,lat; the data here is Berlin: no hint
    with pytest.raises(Exception, match="not a WGS84 latitude,longitude") as err:
        build_aoi([data_dir / BERLIN], tmp_path / "d", center=far, size_m=(40.0, 40.0),
                  options=GridOptions(preset="demo"))
    assert "other way round" not in str(err.value)
    assert not (tmp_path / "b").exists() and not (tmp_path / "c").exists()


def test_info_extent_is_west_south_east_north(data_dir, capsys):
    assert cli(["info", str(data_dir / BERLIN), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert _is_box(info["extent_wsen"]) and info["extent_wgs84"] == info["extent_wsen"]


def test_tiles_bbox_wgs84_is_west_south_east_north(berlin_sample, tmp_path, capsys):
    x, y = 391470.0, 5817850.0  # in the Kreuzberg sample
    lon, lat = Transformer.from_crs("EPSG:25833", "EPSG:4326", always_xy=True).transform(x, y)
    d = 0.0002
    box = (lon - d, lat - d, lon + d, lat + d)
    index = make_tiles([berlin_sample], tmp_path / "t", bbox_wgs84=box, tile=40.0, **GRID)
    for key in ("bbox_wsen", "bbox_wgs84"):
        assert index[key] == list(box)
    assert _is_box(index["tiles_bbox_wsen"], lat, lon) and index["tiles_bbox_wgs84"] == index["tiles_bbox_wsen"]
    swapped = f"{lat - d},{lon - d},{lat + d},{lon + d}"
    fails(capsys, ["tiles", berlin_sample, "-o", tmp_path / "s", f"--bbox-wgs84={swapped}", "--tile", "40"],
          "no buildings inside the area", "other way round",
          f"--bbox-wgs84 {lon - d},{lat - d},{lon + d},{lat + d}", "W,S,E,N")
    assert not (tmp_path / "s").exists()


def test_study_center_lat_lon_and_its_older_name(berlin_sample, tmp_path):
    def parse(key: str) -> study.StudyConfig:
        doc = {"sources": {"berlin": [str(berlin_sample)]},
               "aoi": [{"name": "k", "source": "berlin", key: [LAT, LON], "size": 20}]}
        return study.parse_config(doc, tmp_path, check_files=False)

    a, b = parse("center_lat_lon").aois[0], parse("center").aois[0]
    assert a.center == b.center == (LAT, LON) and a.center_xy is None
    doc = {"sources": {"berlin": [str(berlin_sample)]},
           "aoi": [{"name": "k", "center_lat_lon": [LAT, LON], "center": [LAT, LON]}]}
    with pytest.raises(Exception, match="give one of center_xy"):
        study.parse_config(doc, tmp_path, check_files=False)
