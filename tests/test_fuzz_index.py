"""Property-based fuzzing of every file a localization index holds (issue 30): index.json, the tables, the
descriptors, the descriptor network, the tiles, and the zarr chunks of a query dataset.

The property: opening the damaged index and locating a query over it ends in an answer or in one
:class:`~citygeo.errors.CityGeoError` naming the index, never another exception; and an index whose files
were damaged is never "localized" more than 5 m off. The ``forged`` variants also rewrite ``index.json``'s
record of the damaged part (and its seal) to match, as a crafted index would, so the readers' own checks are
what stands; there the property is an answer or one line. Cases come from :mod:`helpers.fuzzing`;
``CITYGEO_FUZZ=long`` (``make fuzz``) runs many more.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from helpers import fuzzing
from hypothesis import given, settings
from hypothesis import strategies as st

from citygeo.errors import CityGeoError
from citygeo.index_parts import describe_part, seal

pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

INDEX: dict[str, Path] = {}


@pytest.fixture(scope="module", autouse=True)
def _index(tiny_index):
    INDEX["root"] = tiny_index
    return tiny_index


@cache
def query() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A held-out view of the index (its calibration renders) that the whole index localizes right: edges,
    faces, the true (x, y)."""
    import pandas as pd

    from render.store import open_dataset

    root = INDEX["root"]
    answers = pd.read_parquet(root / "calibration" / "answers.parquet")
    clean = answers[answers["set"] == "clean"].sort_values("xy_err_m")
    row = clean.iloc[0]
    ds = open_dataset(root / "calibration" / "clean")
    v = np.array([int(row["view"])])
    return ds.read("edges", v)[0], ds.read("faces", v)[0], np.array([row["x"], row["y"]])


def _copy() -> Path:
    root = INDEX["root"]
    dest = Path(tempfile.mkdtemp(prefix="citygeo-fuzz-index-")) / "idx"

    def skip(d: str, names: list[str]) -> list[str]:
        return [n for n in names if (Path(d) == root and n == "views")
                or (Path(d).name == "calibration" and n in ("clean", "corrupt"))]

    shutil.copytree(root, dest, ignore=skip)
    return dest


def _forge(d: Path, rel: str) -> None:
    """Rewrite index.json's entry of the part ``rel`` (and its seal) to match the part as it is now: all of it
    where the damaged file can still be described, else its size and digest (a forger's best)."""
    from citygeo.index_parts import part_bytes, part_digest, part_files

    meta = json.loads((d / "index.json").read_text())

    def forged(p: dict) -> dict:
        try:
            return describe_part(d, rel, meta["id"])
        except Exception:  # noqa: BLE001 - a file no reader can describe: forge what needs no reading
            path = d / rel
            return {**p, "bytes": part_bytes(path), "files": len(part_files(path)), "sha256": part_digest(path)}

    meta["parts"] = [forged(p) if p["path"] == rel else p for p in meta["parts"]]
    (d / "index.json").write_text(json.dumps(seal(meta)))


def _holds(d: Path, accurate: bool = True) -> str:
    """The property (see the module doc); returns "refused" or "answered"."""
    from locate.index.citywide import CityLocalizer

    edges, faces, truth = query()
    try:
        loc = CityLocalizer(d)
        a = loc.localize(edges[None], faces[None], [None])[0]
    except CityGeoError as exc:
        assert str(d) in str(exc), exc
        assert "\n" not in str(exc).strip(), exc
        return "refused"
    if accurate and a.localized:
        assert np.hypot(*(a.pose[:2] - truth)) <= 5.0, (a.pose, truth, a.confidence)
    return "answered"


def _run(change, forged: str | None = None) -> str:
    d = _copy()
    try:
        change(d)
        if forged is not None:
            _forge(d, forged)
        return _holds(d, accurate=forged is None)
    finally:
        shutil.rmtree(d.parent, ignore_errors=True)


def _meta() -> dict:
    return json.loads((INDEX["root"] / "index.json").read_text())


def _json_bytes(doc: object) -> bytes:
    try:
        return json.dumps(doc).encode()
    except (RecursionError, ValueError):
        return b"[" * 5000 + b"]" * 5000


def test_the_whole_index_answers_its_query():
    """The seed: the undamaged index localizes the fuzz query within 5 m (so a refusal below is the damage's)."""
    assert _run(lambda d: None) == "answered"


# -- index.json --------------------------------------------------------------------------------------------------
@settings(max_examples=fuzzing.examples(30))
@given(doc=st.builds(lambda: None).flatmap(lambda _: fuzzing.mutated_tree(_meta())), forged=st.booleans())
def test_fuzz_index_json_structure(doc, forged):
    def change(d: Path) -> None:
        body = seal(doc) if forged and isinstance(doc, dict) else doc
        (d / "index.json").write_bytes(_json_bytes(body))

    _run(change) if not forged else _holds_forged(change)


def _holds_forged(change) -> None:
    d = _copy()
    try:
        change(d)
        _holds(d, accurate=False)
    finally:
        shutil.rmtree(d.parent, ignore_errors=True)


@settings(max_examples=fuzzing.examples(20))
@given(data=st.builds(lambda: None).flatmap(
    lambda _: fuzzing.mutated_bytes((INDEX["root"] / "index.json").read_bytes())))
def test_fuzz_index_json_bytes(data):
    _run(lambda d: (d / "index.json").write_bytes(data))


# -- the parts: bytes damaged, with index.json's record as built or forged to match --------------------------------
PARTS = ("database/descriptors.npy", "database/views.parquet", "descriptor/model.pt", "calibration/answers.parquet",
         "tiles/tile_0_0/mesh.npz", "tiles/tiles.json")
FORGEABLE = {"database/descriptors.npy", "database/views.parquet", "descriptor/model.pt",
             "calibration/answers.parquet"}
"""Parts whose readers check what they read (a forged tile is refused only by its digest)."""


def _part_of(rel: str) -> str:
    return "tiles" if rel.startswith("tiles/") else rel


@settings(max_examples=fuzzing.examples(40))
@given(rel=st.sampled_from(PARTS).flatmap(lambda rel: st.tuples(st.just(rel), fuzzing.mutated_bytes(
    (INDEX["root"] / rel).read_bytes()))), forged=st.booleans())
def test_fuzz_index_parts(rel, forged):
    rel, data = rel
    forged = forged and rel in FORGEABLE
    _run(lambda d: (d / rel).write_bytes(data), forged=_part_of(rel) if forged else None)


@settings(max_examples=fuzzing.examples(15))
@given(values=st.lists(st.sampled_from([np.nan, np.inf, -np.inf, 0.0, 1e30, -1.0]), min_size=1, max_size=4),
       rows=st.lists(st.integers(0, 10**6), min_size=1, max_size=4), forged=st.booleans())
def test_fuzz_descriptor_values(values, rows, forged):
    """Odd values written into the descriptors (the file stays a sound .npy of the right shape)."""
    def change(d: Path) -> None:
        a = np.load(d / "database/descriptors.npy")
        for v, r in zip(values, rows, strict=False):
            a.reshape(-1)[r % a.size] = v
        np.save(d / "database/descriptors.npy", a)

    _run(change, forged="database/descriptors.npy" if forged else None)


# -- zarr chunks of a query dataset -----------------------------------------------------------------------------------
@settings(max_examples=fuzzing.examples(30))
@given(data=st.data())
def test_fuzz_query_chunks(data):
    from render.store import open_dataset

    src = INDEX["root"] / "calibration" / "clean"
    chunks = sorted(p.relative_to(src) for p in (src / "images.zarr").rglob("*")
                    if p.is_file() and "c" in p.relative_to(src / "images.zarr").parts
                    and p.relative_to(src / "images.zarr").parts[0] in ("edges", "faces", "depth"))
    rel = data.draw(st.sampled_from(chunks))
    blob = data.draw(fuzzing.mutated_bytes((src / rel).read_bytes()))
    d = Path(tempfile.mkdtemp(prefix="citygeo-fuzz-chunk-")) / "Q"
    try:
        shutil.copytree(src, d)
        (d / rel).write_bytes(blob)
        ds = open_dataset(d)
        views = ds.poses["view"].to_numpy()
        views = views[views >= 0]
        name = rel.parts[1]
        try:
            imgs = ds.read(name, views)
        except CityGeoError as exc:
            assert str(d) in str(exc) and name in str(exc), exc
            return
        assert imgs.shape[0] == len(views)
    finally:
        shutil.rmtree(d.parent, ignore_errors=True)
