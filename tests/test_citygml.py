"""CityGML loader on the real Berlin files (1.0, 2.0, 3.0) and on small broken documents."""

from __future__ import annotations

import gzip
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import shapely
from lxml import etree

import citygeo.sources.citygml as cg
from citygeo.city import City, CityBuilder, SurfaceClass
from citygeo.errors import SourceError
from citygeo.facets import newell_normal
from citygeo.sources.citygml import load_citygml, sniff_citygml

GML = "{http://www.opengis.net/gml}"
CITYGML1 = "berlin_lod2_3890_5819_citygml1.gml.gz"
MOABIT2 = "berlin_moabit_1bldg_citygml2.gml.gz"
MOABIT3 = "berlin_moabit_1bldg_citygml3.gml.gz"
MOABIT_SRS = "urn:ogc:def:crs,crs:EPSG:6.12:25833,crs:EPSG:6.12:5783"


@pytest.fixture(scope="module")
def sample_city(berlin_sample: Path) -> City:
    return load_citygml(berlin_sample)


@pytest.fixture(scope="module")
def citygml1_city(data_dir: Path) -> City:
    return load_citygml(data_dir / CITYGML1)


def _text(path: Path) -> str:
    with gzip.open(path, "rt", encoding="utf-8") as fh:
        return fh.read()


def _tree(path: Path) -> etree._ElementTree:
    with gzip.open(path) as fh:
        return etree.parse(fh)


def _write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def _tri_area(city: City, mask: np.ndarray | None = None) -> float:
    v = city.vertices[city.triangles if mask is None else city.triangles[mask]]
    return float(np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1).sum() / 2)


def _doc(buildings: str, *, srs: str | None = "EPSG:25833", doctype: str = "") -> str:
    """A CityGML 2.0 document around ``buildings`` (members written by the test)."""
    env = (f'<gml:boundedBy><gml:Envelope srsName="{srs}"><gml:lowerCorner>0 0 0</gml:lowerCorner>'
           f'<gml:upperCorner>1 1 1</gml:upperCorner></gml:Envelope></gml:boundedBy>') if srs else ""
    return (f'<?xml version="1.0" encoding="UTF-8"?>{doctype}\n'
            '<CityModel xmlns="http://www.opengis.net/citygml/2.0" xmlns:gml="http://www.opengis.net/gml" '
            'xmlns:bldg="http://www.opengis.net/citygml/building/2.0" '
            'xmlns:xlink="http://www.w3.org/1999/xlink">'
            f"{env}{buildings}</CityModel>")


def _poly(coords: str, pid: str | None = None, interiors: tuple[str, ...] = ()) -> str:
    gid = f' gml:id="{pid}"' if pid else ""
    holes = "".join(f"<gml:interior><gml:LinearRing><gml:posList>{h}</gml:posList></gml:LinearRing>"
                    "</gml:interior>" for h in interiors)
    return (f"<gml:Polygon{gid}><gml:exterior><gml:LinearRing><gml:posList>{coords}</gml:posList>"
            f"</gml:LinearRing></gml:exterior>{holes}</gml:Polygon>")


def _surface(kind: str, *polys: str) -> str:
    members = "".join(f"<gml:surfaceMember>{p}</gml:surfaceMember>" for p in polys)
    return (f"<bldg:boundedBy><bldg:{kind}><bldg:lod2MultiSurface><gml:MultiSurface>{members}"
            f"</gml:MultiSurface></bldg:lod2MultiSurface></bldg:{kind}></bldg:boundedBy>")


def _building(inner: str, bid: str = "b1") -> str:
    return f'<cityObjectMember><bldg:Building gml:id="{bid}">{inner}</bldg:Building></cityObjectMember>'


ROOF = "0 0 10 10 0 10 10 10 10 0 10 10 0 0 10"
GROUND = "0 0 0 0 10 0 10 10 0 10 0 0 0 0 0"
WALL = "0 0 0 10 0 0 10 0 10 0 0 10 0 0 0"


# -- the embedded Berlin tile (CityGML 2.0) -------------------------------------------------------------
def test_berlin_sample_counts(sample_city: City) -> None:
    src = sample_city.sources[0]
    c = src.counts
    assert (src.format, src.version) == ("citygml", "2.0")
    assert len(sample_city.buildings) == c["buildings"] == 166
    assert c["building_parts"] == 15 == sum(b.parts for b in sample_city.buildings)
    # 3080 gml:Polygon elements; the 21 lod2Solids reference 622 of them again by xlink: counted once.
    assert c["polygons"] == 3080
    assert c["xlink_references"] == 622
    assert (c["wall_surfaces"], c["roof_surfaces"], c["ground_surfaces"]) == (532, 387, 180)
    assert c["wall_polygons"] + c["roof_polygons"] + c["ground_polygons"] == 3080
    assert c["interior_rings"] == 2
    assert src.skipped == {}
    assert sample_city.facet_polygons.sum() == 3080


def test_berlin_sample_crs_and_extent(sample_city: City) -> None:
    assert sample_city.crs is not None and sample_city.crs.to_epsg() == 25833
    assert sample_city.sources[0].crs_name == "urn:ogc:def:crs:EPSG::25833"  # on each Building's Envelope
    minx, miny, maxx, maxy = sample_city.extent()
    assert 390997 <= minx < 391100 and 391900 < maxx <= 391983
    assert 5817682 <= miny < 5817800 and 5817900 < maxy <= 5818018
    z = sample_city.vertices[:, 2]
    assert z.min() > 25 and z.max() < 130


def test_berlin_sample_facets(sample_city: City) -> None:
    c = sample_city.sources[0].counts
    # Coplanar edge-sharing polygons are merged: 557 pairs (DESIGN quotes 276, counted another way:
    # see the loader report). Each of the 180 GroundSurfaces is one flat facet.
    assert c["facets"] == sample_city.n_facets < c["polygons"]
    assert 276 <= c["coplanar_pairs_merged"] <= 700
    assert c["polygons"] - sample_city.n_facets <= c["coplanar_pairs_merged"]
    assert np.sum(sample_city.facet_class == SurfaceClass.GROUND) == 180
    assert set(np.unique(sample_city.facet_class)) == {SurfaceClass.WALL, SurfaceClass.ROOF,
                                                       SurfaceClass.GROUND}


def test_berlin_sample_attributes(sample_city: City) -> None:
    by_id = {b.source_id: b for b in sample_city.buildings}
    b = by_id["DEB_LOD2_UUID_6172685a-b6f9-4fef-9e35-74f805c8eb8a"]  # one with a lod2Solid of xlinks
    assert b.height == pytest.approx(4.228)
    assert b.attributes["roofType"] == "1000" and b.attributes["lod"] == 2
    assert sum("function" in b.attributes for b in sample_city.buildings) == 159
    assert all(b.footprint.area > 1 for b in sample_city.buildings)


@pytest.mark.parametrize(("name", "buildings", "polygons"), [
    ("berlin_lod2_3900_5819.gml.gz", 4, 122),
    ("berlin_lod2_3910_5819.gml.gz", 35, 1207),
])
def test_berlin_mitte_tiles(data_dir: Path, name: str, buildings: int, polygons: int) -> None:
    city = load_citygml(data_dir / name)
    c = city.sources[0].counts
    assert len(city.buildings) == c["buildings"] == buildings
    assert c["polygons"] == polygons
    assert city.crs.to_epsg() == 25833
    if name.startswith("berlin_lod2_3910"):
        minx, miny, maxx, maxy = city.extent()
        assert minx > 391003 and maxx < 392010 and miny > 5818982 and maxy < 5819136


# -- CityGML 1.0 -------------------------------------------------------------------------------------------
def test_citygml1_counts(citygml1_city: City) -> None:
    src = citygml1_city.sources[0]
    c = src.counts
    assert src.version == "1.0"
    assert len(citygml1_city.buildings) == 40
    assert (c["wall_polygons"], c["roof_polygons"], c["ground_polygons"]) == (1102, 652, 49)
    assert (c["wall_surfaces"], c["roof_surfaces"], c["ground_surfaces"]) == (1102, 652, 49)
    assert c["interior_rings"] == 58
    assert citygml1_city.crs.to_epsg() == 25833 and src.crs_name == "EPSG:25833"


def test_citygml1_crs_from_multisurface(data_dir: Path, tmp_path: Path) -> None:
    """Without the file's Envelope the srsName on every MultiSurface gives the CRS."""
    text = _text(data_dir / CITYGML1)
    start = text.index("<gml:boundedBy>")
    end = text.index("</gml:boundedBy>") + len("</gml:boundedBy>")
    assert start < text.index("<cityObjectMember>")
    city = load_citygml(_write(tmp_path, "no_envelope.gml", text[:start] + text[end:]))
    assert city.crs.to_epsg() == 25833
    assert len(city.buildings) == 40


def test_citygml1_holes_left_open(data_dir: Path, citygml1_city: City) -> None:
    """Triangulated area = sum of exterior minus interior areas, computed independently from the XML."""
    tree = _tree(data_dir / CITYGML1)

    def ring(r: etree._Element) -> np.ndarray:
        return np.array(r.findtext(f"{GML}posList").split(), float).reshape(-1, 3)

    total = holes = 0.0
    for p in tree.iter(f"{GML}Polygon"):
        total += np.linalg.norm(newell_normal(ring(p.find(f"{GML}exterior/{GML}LinearRing")))) / 2
        for i in p.findall(f"{GML}interior/{GML}LinearRing"):
            holes += np.linalg.norm(newell_normal(ring(i))) / 2
    assert holes > 1000  # 58 holes, 6,700 m2: the check below would see them filled
    assert _tri_area(citygml1_city) == pytest.approx(total - holes, rel=1e-6)


def test_citygml1_one_holed_polygon(data_dir: Path, tmp_path: Path) -> None:
    """One real polygon with holes, alone in a building: its triangles cover the shapely area."""
    tree = _tree(data_dir / CITYGML1)
    holed = max((p for p in tree.iter(f"{GML}Polygon") if p.find(f"{GML}interior") is not None),
                key=lambda p: len(p.findall(f"{GML}interior")))
    rings = [np.array(r.text.split(), float).reshape(-1, 3) for r in holed.iter(f"{GML}posList")]
    n = newell_normal(rings[0])
    axis = int(np.argmax(np.abs(n)))  # project onto the plane's dominant axis, scale back
    keep = [i for i in range(3) if i != axis]
    flat = shapely.Polygon(rings[0][:, keep], [r[:, keep] for r in rings[1:]])
    expected = flat.area * np.linalg.norm(n) / abs(n[axis])
    xml = etree.tostring(holed, encoding="unicode")
    doc = _doc(_building(_surface("WallSurface", xml)))
    city = load_citygml(_write(tmp_path, "holed.gml", doc))
    assert city.sources[0].counts["interior_rings"] == len(rings) - 1 >= 1
    assert _tri_area(city) == pytest.approx(expected, rel=1e-6)
    assert _tri_area(city) < np.linalg.norm(n) / 2 - 0.01  # less than the exterior alone


# -- CityGML 2.0 against 3.0 -----------------------------------------------------------------------------
def test_moabit_2_and_3_same_building(data_dir: Path) -> None:
    a = load_citygml(data_dir / MOABIT2)
    b = load_citygml(data_dir / MOABIT3)
    assert (a.sources[0].version, b.sources[0].version) == ("2.0", "3.0")
    for city in (a, b):
        assert city.crs.to_epsg() == 25833  # horizontal part of the compound URN
        assert city.sources[0].crs_name == MOABIT_SRS
        assert len(city.buildings) == 1
    va = np.unique(np.round(a.vertices, 3), axis=0)
    vb = np.unique(np.round(b.vertices, 3), axis=0)
    assert va.shape == vb.shape and np.abs(va - vb).max() <= 1e-3
    assert len(a.triangles) == len(b.triangles) and a.n_facets == b.n_facets
    assert sorted(a.facet_class.tolist()) == sorted(b.facet_class.tolist())
    ba, bb = a.buildings[0], b.buildings[0]
    assert ba.source_id == bb.source_id == "BLDG_0003000b001e15b2"
    assert ba.footprint.area == pytest.approx(bb.footprint.area, abs=1e-6) and ba.footprint.area > 100
    assert ba.height == bb.height == pytest.approx(4.08551)  # 2.0 measuredHeight, 3.0 con:height
    assert ba.attributes["function"] == bb.attributes["function"] == "1179"


def test_sniff(data_dir: Path, berlin_sample: Path, tmp_path: Path) -> None:
    assert sniff_citygml(data_dir / CITYGML1) == ("citygml", "1.0")
    assert sniff_citygml(berlin_sample) == ("citygml", "2.0")
    assert sniff_citygml(data_dir / MOABIT3) == ("citygml", "3.0")
    assert sniff_citygml(_write(tmp_path, "x.xml", "<a xmlns='urn:x'/>")) == ("xml", None)


# -- files and CRS options -------------------------------------------------------------------------------
def test_gz_and_plain_identical(data_dir: Path, tmp_path: Path) -> None:
    gz = data_dir / "berlin_lod2_3910_5819.gml.gz"
    plain = _write(tmp_path, "plain.gml", _text(gz))
    a, b = load_citygml(gz), load_citygml(plain)
    for field in ("vertices", "triangles", "tri_facet", "facet_building", "facet_class", "facet_polygons"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field
    assert [x.source_id for x in a.buildings] == [x.source_id for x in b.buildings]
    assert all(x.footprint.equals(y.footprint) for x, y in zip(a.buildings, b.buildings, strict=True))
    assert a.sources[0].counts == b.sources[0].counts


def test_crs_override_missing_and_conflicting(data_dir: Path, tmp_path: Path) -> None:
    text = _text(data_dir / "berlin_lod2_3900_5819.gml.gz")
    over = load_citygml(data_dir / "berlin_lod2_3900_5819.gml.gz", crs="EPSG:25832")
    assert over.crs.to_epsg() == 25832 and len(over.buildings) == 4
    assert over.sources[0].crs_name == "urn:ogc:def:crs:EPSG::25833"  # what the file says

    srs = 'srsName="urn:ogc:def:crs:EPSG::25833"'
    none = load_citygml(_write(tmp_path, "nocrs.gml", text.replace(srs, "")))
    assert none.crs is None and none.sources[0].crs_name is None and len(none.buildings) == 4

    k = text.index(srs, text.index("</bldg:Building>"))  # the second building's Envelope
    mixed = text[:k] + 'srsName="EPSG:4326"' + text[k + len(srs):]
    city = load_citygml(_write(tmp_path, "mixed.gml", mixed))
    assert city.crs.to_epsg() == 25833
    assert len(city.buildings) == 3 and city.sources[0].skipped["conflicting_srs"] == 1


def test_lod_choice(data_dir: Path) -> None:
    path = data_dir / "berlin_lod2_3900_5819.gml.gz"
    assert load_citygml(path, lod=2).sources[0].counts == load_citygml(path).sources[0].counts
    none = load_citygml(path, lod=1)
    assert len(none.buildings) == 0 and none.sources[0].skipped["other_lod_polygon"] == 122


def test_xlink_to_solid_polygons_and_unresolved(tmp_path: Path) -> None:
    """Polygons defined in a Solid and referenced from boundedBy take the referrer's semantics, once."""
    solid = ("<bldg:lod2Solid><gml:Solid><gml:exterior><gml:CompositeSurface>"
             f"<gml:surfaceMember>{_poly(ROOF, 'r')}</gml:surfaceMember>"
             f"<gml:surfaceMember>{_poly(WALL, 'w')}</gml:surfaceMember>"
             f"<gml:surfaceMember>{_poly(GROUND, 'g')}</gml:surfaceMember>"
             "</gml:CompositeSurface></gml:exterior></gml:Solid></bldg:lod2Solid>")
    ref = ("<bldg:boundedBy><bldg:RoofSurface><bldg:lod2MultiSurface><gml:MultiSurface>"
           '<gml:surfaceMember xlink:href="#r"/><gml:surfaceMember xlink:href="#elsewhere"/>'
           "</gml:MultiSurface></bldg:lod2MultiSurface></bldg:RoofSurface></bldg:boundedBy>")
    city = load_citygml(_write(tmp_path, "x.gml", _doc(_building(solid + ref))))
    src = city.sources[0]
    assert src.counts["polygons"] == 3 and src.counts["xlink_references"] == 1
    assert src.skipped["unresolved_xlink"] == 1
    assert src.counts["roof_surfaces"] == 1  # via the reference
    assert src.counts["polygons_classified_by_normal"] == 2  # the wall and the ground, from normals
    assert sorted(city.facet_class.tolist()) == [SurfaceClass.WALL, SurfaceClass.ROOF, SurfaceClass.GROUND]


def test_building_part_merged(tmp_path: Path) -> None:
    part = ("<bldg:consistsOfBuildingPart><bldg:BuildingPart gml:id='p'>"
            f"{_surface('WallSurface', _poly(WALL))}</bldg:BuildingPart></bldg:consistsOfBuildingPart>")
    doc = _doc(_building("<bldg:measuredHeight>7.5</bldg:measuredHeight>"
                         + _surface("RoofSurface", _poly(ROOF)) + _surface("GroundSurface", _poly(GROUND))
                         + part))
    city = load_citygml(_write(tmp_path, "part.gml", doc))
    assert len(city.buildings) == 1 and city.buildings[0].parts == 1
    assert city.buildings[0].height == 7.5 and city.buildings[0].ground_z == 0
    assert city.sources[0].counts["polygons"] == 3
    assert city.buildings[0].footprint.area == pytest.approx(100)


# -- bad input ---------------------------------------------------------------------------------------------
def test_truncated_file(data_dir: Path, tmp_path: Path) -> None:
    text = _text(data_dir / "berlin_lod2_3910_5819.gml.gz")
    path = _write(tmp_path, "cut_in_half.gml", text[: len(text) // 2])
    with pytest.raises(SourceError, match=r"cut_in_half\.gml: malformed XML at line \d+"):
        load_citygml(path)
    gz = tmp_path / "cut.gml.gz"
    gz.write_bytes((data_dir / "berlin_lod2_3910_5819.gml.gz").read_bytes()[:20000])
    with pytest.raises(SourceError, match="cut.gml.gz"):
        load_citygml(gz)


def test_not_citygml(tmp_path: Path) -> None:
    path = _write(tmp_path, "other.xml", '<?xml version="1.0"?><osm version="0.6"><node id="1"/></osm>')
    with pytest.raises(SourceError, match="not a CityGML file.*<osm>"):
        load_citygml(path)
    with pytest.raises(SourceError, match="malformed XML"):
        load_citygml(_write(tmp_path, "text.gml", "no xml here"))
    with pytest.raises(SourceError, match="no such file"):
        load_citygml(tmp_path / "missing.gml")


def test_xxe_not_resolved(tmp_path: Path) -> None:
    secret = tmp_path / "secret.txt"
    secret.write_text("TOP-SECRET-1234 0 0 0 1 0 0 1 1 0", encoding="utf-8")
    doctype = (f'<!DOCTYPE x [<!ENTITY e SYSTEM "{secret.as_uri()}"><!ENTITY p SYSTEM "file:///etc/passwd">'
               '<!ENTITY % d SYSTEM "http://127.0.0.1:9/evil.dtd"> %d;]>')
    inner = ("<gml:name>&e;&p;</gml:name><bldg:function>&p;</bldg:function>"
             + _surface("RoofSurface", _poly(ROOF), "<gml:Polygon><gml:exterior><gml:LinearRing>"
                        "<gml:posList>&e;</gml:posList></gml:LinearRing></gml:exterior></gml:Polygon>")
             + _surface("GroundSurface", _poly(GROUND)))
    city = load_citygml(_write(tmp_path, "xxe.gml", _doc(_building(inner), doctype=doctype)))
    assert len(city.buildings) == 1
    assert "name" not in city.buildings[0].attributes and "function" not in city.buildings[0].attributes
    assert "TOP-SECRET" not in repr(city.buildings[0]) and "root:" not in repr(city.buildings[0])
    assert city.sources[0].skipped["bad_coordinates"] == 1  # the posList that was only an entity


def test_billion_laughs(tmp_path: Path) -> None:
    entities = '<!ENTITY a0 "lol">' + "".join(
        f'<!ENTITY a{i} "{f"&a{i - 1};" * 10}">' for i in range(1, 10))
    inner = f"<gml:name>&a9;</gml:name>{_surface('RoofSurface', _poly(ROOF))}"
    path = _write(tmp_path, "lol.gml", _doc(_building(inner), doctype=f"<!DOCTYPE x [{entities}]>"))
    try:
        city = load_citygml(path)
    except SourceError as exc:  # libxml2 refuses the amplification: fine, it failed fast
        assert "lol.gml" in str(exc)
    else:
        assert len(str(city.buildings[0].attributes.get("name", ""))) < 1000


def test_bad_polygons_skipped_and_counted(tmp_path: Path) -> None:
    two_points = "0 0 10 5 5 10 0 0 10 5 5 10 0 0 10"
    odd = "0 0 10 10 0 10 10 10 10 0 10"
    nan = "0 0 10 10 0 10 nan 10 10 0 10 10 0 0 10"
    words = "0 0 10 ten 0 10 10 10 10 0 10 10 0 0 10"
    surfaces = (_surface("RoofSurface", _poly(ROOF), _poly(two_points), _poly(odd), _poly(nan), _poly(words))
                + _surface("GroundSurface", _poly(GROUND)))
    city = load_citygml(_write(tmp_path, "bad.gml", _doc(_building(surfaces))))
    src = city.sources[0]
    assert src.skipped["bad_coordinates"] == 3
    assert src.skipped["degenerate_polygon"] == 1
    assert len(city.buildings) == 1 and city.n_facets == 2


def test_no_buildings(tmp_path: Path) -> None:
    doc = _doc('<cityObjectMember><tran:Road xmlns:tran="http://www.opengis.net/citygml/transportation/2.0" '
               'gml:id="road"/></cityObjectMember>')
    city = load_citygml(_write(tmp_path, "roads.gml", doc))
    assert len(city.buildings) == 0 and len(city.triangles) == 0
    assert city.sources[0].counts["city_objects"] == 1
    assert city.sources[0].skipped["non_building_object"] == 1
    assert city.crs.to_epsg() == 25833


# -- memory ------------------------------------------------------------------------------------------------
def test_tree_is_released_while_streaming(berlin_sample: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """When a building is read, nothing that came before it is left in the tree but its ancestors.

    (What comes after it is the parser's read-ahead, one 32 KiB chunk at most.)
    """
    before: list[int] = []
    ahead: list[int] = []
    original = cg.GMLReader._building

    def spy(self: cg.GMLReader, b: etree._Element) -> None:
        ancestors = set(b.iterancestors())
        nodes = list(b.getroottree().getroot().iter())
        k = nodes.index(b)
        before.append(sum(1 for n in nodes[:k] if n not in ancestors))
        ahead.append(len(nodes) - k - sum(1 for _ in b.iter()))
        original(self, b)

    monkeypatch.setattr(cg.GMLReader, "_building", spy)
    builder = CityBuilder(berlin_sample, "citygml", "2.0")
    cg.GMLReader(berlin_sample, builder, None, None).read()
    assert len(before) == 166 == builder.counts["buildings_read"]
    assert max(before) <= 1  # the previous member, cleared, until this building is released
    assert max(ahead) < 1000  # the sample has 25,000 elements


RSS_SCRIPT = textwrap.dedent("""
    import resource, sys
    from pathlib import Path
    from citygeo.city import CityBuilder
    from citygeo.sources.citygml import GMLReader

    def read(path):
        builder = CityBuilder(path, "citygml", "2.0")
        GMLReader(path, builder, None, None).read()
        return builder.counts["buildings_read"]

    def peak_mib():
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    start = peak_mib()
    n1 = read(Path(sys.argv[1]))
    once = peak_mib()
    n10 = read(Path(sys.argv[2]))
    print(n1, n10, once - start, peak_mib() - once)
""")


def test_peak_memory_bounded(berlin_sample: Path, tmp_path: Path) -> None:
    """Ten times the buildings: the parser's peak memory grows by far less than the file does."""
    text = gzip.decompress(berlin_sample.read_bytes())
    i = text.index(b"<cityObjectMember>")
    j = text.rindex(b"</cityObjectMember>") + len(b"</cityObjectMember>")
    once, big = tmp_path / "once.gml", tmp_path / "ten_times.gml"
    once.write_bytes(text)
    big.write_bytes(text[:i] + text[i:j] * 10 + text[j:])
    out = subprocess.run([sys.executable, "-c", RSS_SCRIPT, str(once), str(big)], capture_output=True,
                         text=True, check=True, cwd=Path(__file__).resolve().parents[1]).stdout.split()
    n1, n10, first_mib, more_mib = int(out[0]), int(out[1]), float(out[2]), float(out[3])
    assert (n1, n10) == (166, 1660)
    big_mib = big.stat().st_size / 2**20  # 28 MiB of XML
    # Kept whole, the ten-fold tree would take about 140 MiB; streamed, the peak rises by a few MiB (the
    # builder's polygons), over what reading the sample once took.
    assert more_mib < 0.25 * big_mib, (first_mib, more_mib)


def test_lod1_solid_by_normals_beside_lod2(tmp_path: Path) -> None:
    """An outward LoD1 box is classed from its normals; with LoD2 beside it the highest LoD is used."""
    box = [  # outward rings of a 10 x 10 x 10 box
        "0 0 0 0 10 0 10 10 0 10 0 0 0 0 0", "0 0 10 10 0 10 10 10 10 0 10 10 0 0 10",
        "0 0 0 10 0 0 10 0 10 0 0 10 0 0 0", "10 0 0 10 10 0 10 10 10 10 0 10 10 0 0",
        "10 10 0 0 10 0 0 10 10 10 10 10 10 10 0", "0 10 0 0 0 0 0 0 10 0 10 10 0 10 0",
    ]
    members = "".join(f"<gml:surfaceMember>{_poly(r)}</gml:surfaceMember>" for r in box)
    lod1 = (f"<bldg:lod1Solid><gml:Solid><gml:exterior><gml:CompositeSurface>{members}"
            "</gml:CompositeSurface></gml:exterior></gml:Solid></bldg:lod1Solid>")
    lod2 = _surface("RoofSurface", _poly(ROOF)) + _surface("GroundSurface", _poly(GROUND))
    path = _write(tmp_path, "lods.gml", _doc(_building("<!-- a comment -->" + lod1 + lod2)))
    only1 = load_citygml(_write(tmp_path, "lod1.gml", _doc(_building(lod1))))
    assert sorted(only1.facet_class.tolist()) == [1, 1, 1, 1, 2, 3]  # 4 walls, roof, ground
    assert only1.sources[0].counts["polygons_classified_by_normal"] == 6
    assert only1.buildings[0].attributes["lod"] == 1 and only1.buildings[0].height == 10
    both = load_citygml(path)
    assert both.sources[0].counts["polygons"] == 2 and both.sources[0].skipped["other_lod_polygon"] == 6
    forced = load_citygml(path, lod=1)
    assert forced.sources[0].counts["polygons"] == 6 and forced.sources[0].skipped["other_lod_polygon"] == 2
