"""Hypothesis strategies that damage real city files (tests/data, citygeo/samples), configs (configs/), pose
tables, PNG images and exported models.

Seeds are small extracts of the real files (a few buildings each, so one load takes milliseconds); the
strategies then mutate them

* structurally: JSON / TOML trees (replace a value by one of another kind or an extreme number, delete,
  duplicate, wrap, nest deeply), XML trees (CityGML, OSM: delete, duplicate, move or rename elements, set
  texts and attributes to odd numbers and strings), OBJ lines (drop, repeat, swap, rewrite tokens and
  indices);
* byte-wise: flip, insert, delete, duplicate and truncate bytes of the serialized file, optionally of its
  gzip / bzip2 form.

Profiles (``CITYGEO_FUZZ``): ``ci`` (default; fixed seeds so every run tries the same cases, about a
minute for the whole of tests/test_fuzz.py) and ``long`` (``make fuzz``: random, many more cases, found
failures kept in .hypothesis/ and replayed first).
"""

from __future__ import annotations

import bz2
import contextlib
import copy
import gzip
import json
import math
import os
import tomllib
from functools import cache
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from lxml import etree

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "tests" / "data"
SAMPLES = ROOT / "citygeo" / "samples"
CONFIGS = ROOT / "configs"

_COMMON = {"deadline": None, "suppress_health_check": [HealthCheck.too_slow, HealthCheck.data_too_large,
                                                        HealthCheck.large_base_example]}
settings.register_profile("ci", max_examples=40, derandomize=True, database=None, **_COMMON)
settings.register_profile("long", max_examples=1500, **_COMMON)
PROFILE = os.environ.get("CITYGEO_FUZZ", "ci")
settings.load_profile(PROFILE)


def examples(ci: int) -> int:
    """Cases per test: ``ci`` in the CI profile, the profile's count otherwise (``long``: 1500)."""
    return ci if PROFILE == "ci" else settings().max_examples


# -- values --------------------------------------------------------------------------------------------------
ODD_NUMBERS = (0, -1, 1, 3.5, -0.0, 1e300, -1e308, 1e-320, 2**63, -(2**64), 10**30, float("nan"), float("inf"),
               -float("inf"))
ODD_STRINGS = ("", " ", "nan", "inf", "-1", "1e308", "0", "3.5", "abc", "Building", "BuildingPart", "MultiSurface",
               "Solid", "CompositeSolid", "MultiSolid", "GeometryInstance", "RoofSurface", "EPSG:4326",
               "urn:ogc:def:crs:EPSG::99999", "../../x", "\x00", "ÿ\u202e", "1 2 3", "1,2")


def deep(depth: int) -> Any:
    out: Any = []
    for _ in range(depth):
        out = [out]
    return out


json_scalars = st.one_of(
    st.none(), st.booleans(), st.sampled_from(ODD_NUMBERS), st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from(ODD_STRINGS), st.text(max_size=8))
json_values = st.one_of(
    json_scalars, st.just([]), st.just({}), st.lists(st.integers(-3, 60), max_size=6),
    st.lists(json_scalars, max_size=4), st.dictionaries(st.sampled_from(["type", "lod", "boundaries", "values",
                                                                         "surfaces", "parents", "x"]),
                                                        json_scalars, max_size=3),
    st.integers(200, 1200).map(deep))


# -- tree mutations (JSON and TOML documents) ---------------------------------------------------------------
def _slots(doc: Any) -> list[tuple[Any, Any]]:
    """Every (container, key) of a JSON tree."""
    out: list[tuple[Any, Any]] = []
    stack = [doc]
    while stack:
        node = stack.pop()
        items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
        for k, v in items:
            out.append((node, k))
            if isinstance(v, dict | list):
                stack.append(v)
    return out


@st.composite
def mutated_tree(draw: Any, seed: Any, values: Any = json_values, max_ops: int = 4) -> Any:
    doc = copy.deepcopy(seed)
    for _ in range(draw(st.integers(1, max_ops))):
        slots = _slots(doc)
        if not slots:
            break
        node, key = draw(st.sampled_from(slots))
        op = draw(st.sampled_from(("replace", "replace", "delete", "duplicate", "wrap", "empty", "swap")))
        if op == "replace":
            node[key] = draw(values)
        elif op == "delete":
            del node[key]
        elif op == "duplicate":
            if isinstance(node, list):
                node.insert(key, copy.deepcopy(node[key]))
            else:
                node[f"{key}_copy"] = copy.deepcopy(node[key])
        elif op == "wrap":
            node[key] = [node[key]]
        elif op == "empty":
            node[key] = type(node[key])() if isinstance(node[key], list | dict | str) else None
        else:  # swap with another slot's value
            other, okey = draw(st.sampled_from(slots))
            if other is not node or okey != key:
                with contextlib.suppress(KeyError, IndexError):  # the other slot went with this one
                    node[key], other[okey] = copy.deepcopy(other[okey]), copy.deepcopy(node[key])
    return doc


# -- byte mutations -------------------------------------------------------------------------------------------
@st.composite
def mutated_bytes(draw: Any, data: bytes, max_ops: int = 4) -> bytes:
    b = bytearray(data)
    for _ in range(draw(st.integers(1, max_ops))):
        if not b:
            b += draw(st.binary(min_size=1, max_size=8))
            continue
        i = draw(st.integers(0, len(b) - 1))
        op = draw(st.sampled_from(("flip", "insert", "delete", "duplicate", "truncate", "set")))
        if op == "flip":
            b[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "insert":
            b[i:i] = draw(st.one_of(st.binary(min_size=1, max_size=16),
                                    st.sampled_from([b"{", b"[", b"<", b"\"", b"\xff\xfe", b"\x00", b"1e999",
                                                     b"-", b"NaN", b"]]]]"])))
        elif op == "delete":
            del b[i:i + draw(st.integers(1, 64))]
        elif op == "duplicate":
            n = draw(st.integers(1, 64))
            b[i:i] = b[i:i + n]
        elif op == "truncate":
            del b[i:]
        else:
            b[i] = draw(st.integers(0, 255))
    return bytes(b)


@st.composite
def damaged_file(draw: Any, text: bytes, compress: str | None = None) -> tuple[bytes, str]:
    """(bytes, suffix kind): the file mutated plain, or compressed and then (maybe) mutated."""
    mode = draw(st.sampled_from(("plain", "compressed")) if compress else st.just("plain"))
    if mode == "plain":
        return draw(mutated_bytes(text)), "plain"
    packed = gzip.compress(text, mtime=0) if compress == "gz" else bz2.compress(text)
    if draw(st.booleans()):
        packed = draw(mutated_bytes(packed))
    return packed, compress  # type: ignore[return-value]


# -- XML mutations (CityGML, OSM) ----------------------------------------------------------------------------
xml_texts = st.one_of(st.sampled_from([str(v) for v in ODD_NUMBERS] + list(ODD_STRINGS)),
                      st.lists(st.sampled_from(["1", "0", "-5", "1e308", "nan", "391490.5", "5817850", "x"]),
                               min_size=1, max_size=12).map(" ".join), st.text(max_size=10))


@st.composite
def mutated_xml(draw: Any, xml: bytes, attrs: tuple[str, ...] = (), max_ops: int = 4) -> bytes:
    parser = etree.XMLParser(resolve_entities=False, no_network=True, huge_tree=True)
    root = etree.fromstring(xml, parser)
    for _ in range(draw(st.integers(1, max_ops))):
        elems = [e for e in root.iter() if isinstance(e.tag, str)]
        e = draw(st.sampled_from(elems))
        op = draw(st.sampled_from(("text", "text", "attr", "delete", "duplicate", "move", "rename")))
        parent = e.getparent()
        if op == "text":
            with contextlib.suppress(ValueError):  # lxml refuses control characters: XML cannot hold them
                e.text = draw(xml_texts)
        elif op == "attr":
            names = list(e.attrib) + list(attrs)
            if names:
                with contextlib.suppress(ValueError):
                    e.set(draw(st.sampled_from(names)), draw(xml_texts))
        elif op == "delete" and parent is not None:
            parent.remove(e)
        elif op == "duplicate" and parent is not None:
            parent.insert(parent.index(e), copy.deepcopy(e))
        elif op == "move" and parent is not None:
            target = draw(st.sampled_from(elems))
            if target is not e and e not in list(target.iterancestors()):
                target.append(e)
        elif op == "rename":
            e.tag = draw(st.sampled_from(elems)).tag
    return etree.tostring(root, xml_declaration=True, encoding="UTF-8")


# -- OBJ line mutations ---------------------------------------------------------------------------------------
obj_tokens = st.one_of(st.sampled_from(["0", "-1", "-999", "99999", "1.5", "nan", "inf", "1e308", "1/2/3", "//",
                                        "f", "v", "o", "g", "usemtl", "Building", "Water", "x"]),
                       st.integers(-50, 400).map(str))


@st.composite
def mutated_obj(draw: Any, text: str, max_ops: int = 5) -> str:
    lines = text.splitlines()
    for _ in range(draw(st.integers(1, max_ops))):
        if not lines:
            lines.append("f 1 2 3")
            continue
        i = draw(st.integers(0, len(lines) - 1))
        op = draw(st.sampled_from(("token", "token", "delete", "duplicate", "swap", "insert")))
        if op == "token":
            toks = lines[i].split() or [""]
            toks[draw(st.integers(0, len(toks) - 1))] = draw(obj_tokens)
            lines[i] = " ".join(toks)
        elif op == "delete":
            del lines[i]
        elif op == "duplicate":
            lines.insert(i, lines[i])
        elif op == "swap":
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        else:
            lines.insert(i, " ".join(draw(st.lists(obj_tokens, min_size=1, max_size=6))))
    return "\n".join(lines) + "\n"


# -- seeds: small extracts of the real files ------------------------------------------------------------------
@cache
def cityjson_seed(n_buildings: int = 3) -> dict[str, Any]:
    """The first buildings of the Rotterdam CityJSON with only their vertices (renumbered)."""
    doc = json.loads(gzip.decompress((DATA / "rotterdam_subset_lod2.city.json.gz").read_bytes()))
    keep = dict(list(doc["CityObjects"].items())[:n_buildings])
    used: dict[int, int] = {}

    def renumber(x: Any) -> Any:
        if isinstance(x, list):
            return [renumber(v) for v in x]
        return used.setdefault(x, len(used))

    for obj in keep.values():
        for g in obj.get("geometry", []):
            g["boundaries"] = renumber(g["boundaries"])
            g.pop("texture", None)
    doc["vertices"] = [doc["vertices"][old] for old, _ in sorted(used.items(), key=lambda kv: kv[1])]
    doc["CityObjects"] = keep
    doc.pop("appearance", None)
    return doc


@cache
def citygml_seeds() -> dict[str, bytes]:
    """The two one-building CityGML files (2.0, 3.0) and two buildings of the CityGML 1.0 tile."""
    out = {name: gzip.decompress((DATA / f"{name}.gml.gz").read_bytes())
           for name in ("berlin_moabit_1bldg_citygml2", "berlin_moabit_1bldg_citygml3")}
    parser = etree.XMLParser(resolve_entities=False, no_network=True, huge_tree=True)
    root = etree.fromstring(gzip.decompress((DATA / "berlin_lod2_3890_5819_citygml1.gml.gz").read_bytes()), parser)
    members = [e for e in root if isinstance(e.tag, str) and e.tag.endswith("cityObjectMember")]
    for m in members[2:]:
        root.remove(m)
    out["berlin_lod2_3890_5819_citygml1_2bldg"] = etree.tostring(root, xml_declaration=True, encoding="UTF-8")
    return out


@cache
def obj_seed(n_objects: int = 4) -> str:
    """The first building objects of the Delft 3dfier OBJ with only their vertices (renumbered)."""
    lines = gzip.decompress((DATA / "delft_3dfier_testarea.obj.gz").read_bytes()).decode().splitlines()
    verts = [ln for ln in lines if ln.startswith("v ")]
    blocks: list[list[str]] = []
    for ln in lines:
        if ln.startswith("o "):
            blocks.append([ln])
        elif blocks and not ln.startswith("v "):
            blocks[-1].append(ln)
    chosen = [b for b in blocks if any(ln == "usemtl Building" for ln in b)][:n_objects]
    chosen.append(next(b for b in blocks if any(ln == "usemtl Road" for ln in b)))
    used: dict[int, int] = {}
    body = []
    for b in chosen:
        for ln in b:
            if ln.startswith("f "):
                idx = [used.setdefault(int(t.split("/")[0]), len(used) + 1) for t in ln.split()[1:]]
                ln = "f " + " ".join(map(str, idx))
            body.append(ln)
    vlines = [verts[old - 1] for old, _ in sorted(used.items(), key=lambda kv: kv[1])]
    return "\n".join(["mtllib ./3dfier.mtl", *vlines, *body]) + "\n"


@cache
def osm_seed(n_ways: int = 5) -> bytes:
    """A few building ways (and one building relation with its members) of the Leipziger Strasse extract."""
    parser = etree.XMLParser(resolve_entities=False, no_network=True, huge_tree=True)
    root = etree.fromstring(bz2.decompress((DATA / "berlin_mitte_leipziger.osm.bz2").read_bytes()), parser)
    nodes = {e.get("id"): e for e in root.iter("node")}
    ways = {e.get("id"): e for e in root.iter("way")}

    def is_building(e: Any) -> bool:
        return any(t.get("k") in ("building", "building:part") for t in e.iter("tag"))

    rels = [r for r in root.iter("relation") if is_building(r)
            and all(m.get("type") == "way" and m.get("ref") in ways for m in r.iter("member"))][:1]
    keep_ways = [w for w in ways.values() if is_building(w)][:n_ways]
    keep_ways += [ways[m.get("ref")] for r in rels for m in r.iter("member")]
    out = etree.Element("osm", version="0.6", generator="citygeo fuzz seed")
    refs = {nd.get("ref") for w in keep_ways for nd in w.iter("nd")}
    for ref in sorted(refs, key=int):
        if ref in nodes:
            out.append(copy.deepcopy(nodes[ref]))
    for wid in sorted({w.get("id") for w in keep_ways}, key=int):  # osmium wants ids in order
        out.append(copy.deepcopy(ways[wid]))
    for r in rels:
        out.append(copy.deepcopy(r))
    return etree.tostring(out, xml_declaration=True, encoding="UTF-8")


@cache
def toml_seeds() -> dict[str, dict[str, Any]]:
    """The shipped study configs, relative source paths made absolute (so a mutated copy still finds them)."""
    out = {}
    for path in sorted(CONFIGS.glob("*.toml")):
        doc = _absolute(tomllib.loads(path.read_text()), path.parent)
        for name, paths in doc.get("sources", {}).items():  # data outside the repository: the embedded sample
            paths = [paths] if isinstance(paths, str) else paths
            if not all(p.startswith("package:") or Path(p).is_file() for p in paths):
                doc["sources"][name] = ["package:samples/berlin_lod2_3910_5817.gml.gz"]
        out[path.stem] = doc
    loc = copy.deepcopy(out["cpu_table1"])  # every extra's key in play: the localization section in full
    loc["extras"] = {"localization": {"n": 8, "seed": 11, "height_offset": 0.4, "fov": 55.0, "edge_drop": 0.2,
                                      "edge_add": 0.01, "occluders": 1, "seeds": 4, "search": "fast"},
                     "retrieval": {"descriptors": ["thumb"], "k": 4}, "orientation": {"targets": ["circle"]}}
    out["localization"] = loc
    return out


def _absolute(x: Any, base: Path) -> Any:
    if isinstance(x, dict):
        return {k: _absolute(v, base) for k, v in x.items()}
    if isinstance(x, list):
        return [_absolute(v, base) for v in x]
    if isinstance(x, str) and (x.startswith("../") or x.startswith("./")):
        return str((base / x).resolve())
    return x


# -- TOML writing (inline tables: enough for any tree of TOML values) ----------------------------------------
def toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v if x is not None) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {toml_value(x)}" for k, x in v.items() if x is not None) + "}"
    raise TypeError(type(v))


def toml_text(doc: dict[str, Any]) -> str:
    return "".join(f"{json.dumps(str(k))} = {toml_value(v)}\n" for k, v in doc.items() if v is not None)


toml_values = st.one_of(
    st.booleans(), st.sampled_from([v for v in ODD_NUMBERS if not (isinstance(v, int) and abs(v) >= 2**63)]),
    st.integers(-(2**63), 2**63 - 1), st.floats(allow_nan=True, allow_infinity=True), st.sampled_from(ODD_STRINGS),
    st.text(max_size=8), st.just([]), st.just({}), st.lists(st.integers(-3, 400), max_size=4),
    st.lists(st.sampled_from(ODD_STRINGS), max_size=3))


# -- pose tables (render --poses) ----------------------------------------------------------------------------
POSE_COLUMNS = ("x", "y", "z", "yaw_deg", "pitch_deg")
pose_values = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from(ODD_NUMBERS[:13]),
                        st.floats(-100, 200), st.sampled_from(["abc", "", "1.5"]), st.none())


@st.composite
def pose_table(draw: Any, origin: tuple[float, float], size: tuple[float, float]) -> dict[str, list[Any]]:
    """Columns of a pose table: mostly sound rows in the AOI (origin, size), some values odd, some columns gone."""
    n = draw(st.integers(0, 6))
    cols: dict[str, list[Any]] = {
        "x": [origin[0] + draw(st.floats(0, size[0])) for _ in range(n)],
        "y": [origin[1] + draw(st.floats(0, size[1])) for _ in range(n)],
        "z": [draw(st.floats(0.5, 3.0)) for _ in range(n)],
        "yaw_deg": [draw(st.floats(0, 360)) for _ in range(n)],
        "pitch_deg": [draw(st.floats(-10, 20)) for _ in range(n)]}
    for _ in range(draw(st.integers(0, 3))):
        col = draw(st.sampled_from(sorted(cols) or POSE_COLUMNS))
        if n and col in cols and draw(st.booleans()):
            cols[col][draw(st.integers(0, n - 1))] = draw(pose_values)
        elif draw(st.integers(0, 4)) == 0:
            del cols[col]
        else:
            cols[col] = [draw(pose_values) for _ in range(n)]
    return cols


# -- PNG images ----------------------------------------------------------------------------------------------
def png_chunk(kind: bytes, data: bytes) -> bytes:
    import struct
    import zlib

    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


@cache
def png_seed() -> bytes:
    """A real 40x30 8-bit grayscale PNG (Pillow) with edges drawn in it."""
    import io

    import numpy as np
    from PIL import Image

    a = np.zeros((30, 40), np.uint8)
    a[10, 5:35] = 255
    a[5:25, 20] = 255
    buf = io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG")
    return buf.getvalue()


@st.composite
def crafted_png(draw: Any) -> bytes:
    """A PNG assembled chunk by chunk with valid CRCs, so the decoder's own checks are reached: any declared
    size, bit depth and colour type, text chunks of any size, image data short, long or a small zlib bomb."""
    import struct
    import zlib

    w = draw(st.sampled_from([0, 1, 40, 65535, 20000, 2**31 - 1, 2**32 - 1]) | st.integers(1, 100))
    h = draw(st.sampled_from([0, 1, 30, 65535, 20000, 2**31 - 1]) | st.integers(1, 100))
    depth = draw(st.sampled_from([1, 2, 4, 8, 16, 3, 0, 255]))
    ctype = draw(st.sampled_from([0, 2, 3, 4, 6, 5, 7]))
    extra = b""
    for _ in range(draw(st.integers(0, 2))):
        kind = draw(st.sampled_from([b"tEXt", b"zTXt", b"iTXt", b"PLTE", b"gAMA", b"xxXx"]))
        payload = draw(st.sampled_from([b"Comment\x00hi", b"Comment\x00\x00" + zlib.compress(b"a" * 3_000_000),
                                        b"\x00" * 10, b""]))
        extra += png_chunk(kind, payload)
    raw = draw(st.sampled_from([zlib.compress(b"\0" * 16), zlib.compress(b"\0" * 2_000_000), b"garbage", b""]))
    ihdr = struct.pack(">IIBBBBB", w, h, depth, ctype, 0, 0, 0)
    out = b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", ihdr) + extra + png_chunk(b"IDAT", raw)
    return out + (png_chunk(b"IEND", b"") if draw(st.booleans()) else b"")


# -- exported models -----------------------------------------------------------------------------------------
@cache
def export_seed() -> Path:
    """A real export (``citygeo export``) of a tiny untrained network, in a temporary folder."""
    import tempfile

    from learn.checkpoint import save_checkpoint
    from learn.export import export_run
    from learn.models import build_model

    root = Path(tempfile.mkdtemp(prefix="citygeo-fuzz-export-"))
    model = build_model("resnet18-w0.0625", 2)
    save_checkpoint({"model": model.state_dict(), "arch": "resnet18-w0.0625", "channels": ["edges", "faces"],
                     "orientation": "quaternion", "image_hw": [30, 40], "task": "A", "epoch": 1,
                     "aoi": {"origin": [391470.0, 5817830.0], "size": [40.0, 40.0]}}, root / "last.pt")
    export_run(root / "last.pt", root / "export")
    return root / "export"
