"""OBJ loader: the real Delft 3dfier tile, inline boxes, bad input."""

from __future__ import annotations

import gzip
import shutil
from pathlib import Path

import numpy as np
import pytest

from citygeo.city import SurfaceClass
from citygeo.crs import crs_label
from citygeo.errors import SourceError
from citygeo.sources.obj import load_obj

DELFT = "delft_3dfier_testarea.obj.gz"


@pytest.fixture(scope="module")
def delft(data_dir: Path):
    return load_obj(data_dir / DELFT)


def box_obj(name: str = "house", roof_mtl: str = "Building", wall_mtl: str = "BuildingWall",
            ground: bool = False) -> str:
    """A 10 x 6 x 4 m LoD1 box: roof as a 4-triangle fan around its centre, walls as two triangles each."""
    v = ["v 0 0 0", "v 10 0 0", "v 10 6 0", "v 0 6 0",
         "v 0 0 4", "v 10 0 4", "v 10 6 4", "v 0 6 4", "v 5 3 4"]
    roof = ["f 5 6 9", "f 6 7 9", "f 7 8 9", "f 8 5 9"]
    walls = ["f 1 2 6", "f 1 6 5", "f 2 3 7", "f 2 7 6", "f 3 4 8", "f 3 8 7", "f 4 1 5", "f 4 5 8"]
    bottom = ["f 1 4 3", "f 1 3 2"] if ground else []

    out = [f"o {name}"] + v
    out += ([f"usemtl {roof_mtl}"] if roof_mtl else []) + roof + bottom
    out += ([f"usemtl {wall_mtl}"] if wall_mtl else []) + walls
    return "\n".join(out) + "\n"


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


# -- the real tile ------------------------------------------------------------------------------------
def test_delft_counts(delft):
    info = delft.sources[0]
    assert info.format == "obj" and info.version is None
    assert info.counts["obj_vertices"] == 14_760 and info.counts["obj_faces"] == 28_619
    assert info.counts["objects"] == 570
    assert len(delft.buildings) == 160
    assert info.skipped == {"non_building_object": 570 - 160}
    assert delft.crs is None  # OBJ has no CRS
    # building faces only: 1283 roof + 3066 wall triangles
    assert len(delft.triangles) == 1283 + 3066
    assert delft.n_facets < len(delft.triangles) / 3  # coplanar triangles merged
    minx, miny, maxx, maxy = delft.extent()
    assert 84_500 < minx < maxx < 85_300 and 447_300 < miny < maxy < 447_800  # Delft in RD New


def test_delft_lod1_roofs_are_one_facet(delft):
    roof = delft.facet_class == SurfaceClass.ROOF
    per_building = np.bincount(delft.facet_building[roof], minlength=len(delft.buildings))
    assert (per_building == 1).all()  # every flat LoD1 roof: one facet out of its triangles
    assert delft.facet_polygons[roof].max() > 10
    classes = np.bincount(delft.facet_class, minlength=4)
    assert classes[SurfaceClass.OTHER] == 0 and classes[SurfaceClass.GROUND] == 0  # 3dfier writes no floors
    assert classes[SurfaceClass.WALL] > 160 * 2


def test_delft_crs_argument_and_no_mtl_needed(tmp_path, data_dir, delft):
    p = tmp_path / "tile.obj"  # the .mtl is not copied: material names come from usemtl
    with gzip.open(data_dir / DELFT) as src, open(p, "wb") as dst:
        shutil.copyfileobj(src, dst)
    c = load_obj(p, crs="EPSG:28992")
    assert crs_label(c.crs) == "EPSG:28992" and c.sources[0].crs_name == "EPSG:28992"
    assert c.summary() | {"crs": None} == delft.summary()


# -- inline cases -------------------------------------------------------------------------------------
def test_box_facets_and_classes(tmp_path):
    text = box_obj() + "o field\nv 20 0 0\nv 30 0 0\nv 30 10 0\nusemtl Terrain\nf 10 11 12\n"
    c = load_obj(write(tmp_path / "box.obj", text))
    assert [b.source_id for b in c.buildings] == ["house"]
    assert c.sources[0].skipped == {"non_building_object": 1}
    assert c.n_facets == 5  # a roof of 4 triangles and 4 walls of 2 triangles each
    assert sorted(c.facet_polygons.tolist()) == [2, 2, 2, 2, 4]
    classes = np.bincount(c.facet_class, minlength=4)
    assert classes[SurfaceClass.ROOF] == 1 and classes[SurfaceClass.WALL] == 4
    b = c.buildings[0]
    assert b.height == 4.0 and np.isclose(b.footprint.area, 60.0)


def test_classes_from_normals_without_materials(tmp_path):
    # groups instead of objects, no materials: roof up, walls vertical, bottom down
    text = box_obj(roof_mtl="", wall_mtl="", ground=True).replace("o house", "g house")
    c = load_obj(write(tmp_path / "plain.obj", text))
    assert [b.source_id for b in c.buildings] == ["house"]
    classes = np.bincount(c.facet_class, minlength=4)
    assert classes[SurfaceClass.ROOF] == 1 and classes[SurfaceClass.WALL] == 4
    assert classes[SurfaceClass.GROUND] == 1
    assert c.buildings[0].ground_z == 0.0


def test_quads_ngons_relative_indices_and_two_objects(tmp_path):
    text = "\n".join([
        "o a", "v 0 0 0", "v 4 0 0", "v 4 4 0", "v 2 5 0", "v 0 4 0", "v 0 0 3", "v 4 0 3",
        "f 1 2 3 4 5",  # pentagon (no material: by normal; facing up)
        "f 1/1/1 2/2/1 7/3/1 6/4/1",  # quad with vt / vn
        "o b", "v 10 0 0", "v 12 0 0", "v 12 2 0",
        "f -3 -2 -1",  # relative indices: the last three vertices
    ]) + "\n"
    c = load_obj(write(tmp_path / "mixed.obj", text))
    assert [b.source_id for b in c.buildings] == ["a", "b"]
    assert c.n_facets == 3
    assert np.isclose(c.buildings[1].footprint.area, 2.0)
    assert c.vertices[:, 0].max() == 12.0


def test_building_object_with_other_faces(tmp_path):
    text = box_obj() + "usemtl Road\nv 20 0 0\nv 30 0 0\nv 30 10 0\nf 10 11 12\n"
    c = load_obj(write(tmp_path / "mix.obj", text))
    assert len(c.buildings) == 1 and c.n_facets == 5
    assert c.sources[0].skipped == {"non_building_face": 1}


def test_faces_outside_objects_name_the_file(tmp_path):
    text = box_obj().replace("o house\n", "")
    c = load_obj(write(tmp_path / "tile_12.obj", text))
    assert [b.source_id for b in c.buildings] == ["tile_12"]


# -- bad input ----------------------------------------------------------------------------------------
def test_empty_file(tmp_path):
    c = load_obj(write(tmp_path / "empty.obj", ""))
    assert len(c.buildings) == 0 and len(c.triangles) == 0
    c = load_obj(write(tmp_path / "points.obj", "# only points\nv 0 0 0\nv 1 1 1\n"))
    assert len(c.buildings) == 0


def test_garbage_lines_are_counted(tmp_path):
    text = "hello world\n" + box_obj() + "not an obj line\n\tv\t1\t2\t3\n"
    c = load_obj(write(tmp_path / "g.obj", text))
    assert c.n_facets == 5 and c.sources[0].skipped == {"unparsed_line": 2}
    assert c.sources[0].counts["obj_vertices"] == 10  # the tab-separated vertex line is read


def test_bad_faces_are_skipped_and_counted(tmp_path):
    text = box_obj() + "f 1 2 99\nf 1 2 x\nf 1 2\nf 0 1 2\n"
    c = load_obj(write(tmp_path / "bad.obj", text))
    assert c.n_facets == 5 and len(c.buildings) == 1
    assert c.sources[0].skipped == {"bad_vertex_index": 1, "malformed_face": 3}


def test_bad_vertex_is_blanked(tmp_path):
    text = box_obj().replace("v 5 3 4", "v 5 three 4")  # the roof's centre vertex
    c = load_obj(write(tmp_path / "badv.obj", text))
    info = c.sources[0]
    assert info.skipped == {"malformed_vertex": 1, "degenerate_polygon": 4}
    assert c.n_facets == 4  # the walls survive, the roof fan does not


def test_unreadable_files(tmp_path, data_dir):
    with pytest.raises(SourceError, match="cannot read"):
        load_obj(tmp_path / "missing.obj")
    gz = tmp_path / "cut.obj.gz"
    gz.write_bytes((data_dir / DELFT).read_bytes()[:5000])
    with pytest.raises(SourceError, match="gzip"):
        load_obj(gz)
    binary = tmp_path / "x.obj"
    binary.write_bytes(b"\x00\x01\x02" * 100)
    with pytest.raises(SourceError, match="binary"):
        load_obj(binary)
