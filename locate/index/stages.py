"""The stages of ``citygeo index`` (:mod:`locate.index.build`), each a function that skips itself when done."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.aoi import GridOptions
from citygeo.errors import CityGeoError
from citygeo.extent import sources_extent
from citygeo.index_parts import describe_parts
from citygeo.io import atomic_path
from citygeo.tiles import make_tiles
from learn.runtime import restores_torch_threads
from locate.index.settings import Build, IndexSettings, peak_mb, remove_ours

VIEWS = "views"
CALIBRATION = "calibration"
VIEW_STAGES: list[str] = ["skyline", "descriptor", "database", "photo"]
"""The stages that read the rendered grid views (``views/``). The build renders them again when one of these
has to run and the views were dropped, and drops them (unless ``--keep-views``) only once every one of these
has run: a new stage that reads the views adds its name here."""


def area_stage(build: Build, key: str, paths: list[Path], bbox: Any, bbox_wgs84: Any, crs: Any) -> dict[str, Any]:
    done = build.done("area", key)
    if done is not None:
        return done
    t0 = time.perf_counter()
    if bbox is not None:
        src_crs = crs or sources_extent(paths[:1], None)[1]
        box, source = list(bbox), "bbox"
    elif bbox_wgs84 is not None:
        from citygeo.crs import from_wgs84

        src_crs = crs or sources_extent(paths[:1], None)[1]
        box = [float(v) for v in from_wgs84(src_crs).transform_bounds(*bbox_wgs84, densify_pts=21)]
        source = "bbox_wgs84"
    else:
        ext, src_crs = sources_extent(paths, crs)
        box, source = [float(v) for v in ext], "sources"
    build.say("area", f"[{box[0]:.0f}, {box[1]:.0f}, {box[2]:.0f}, {box[3]:.0f}] ({source}), "
                      f"{(box[2] - box[0]) * (box[3] - box[1]) / 1e6:.3f} km²")
    return build.record("area", key, t0, bbox=box, source=source, crs_wkt=src_crs.to_wkt())


def tiles_stage(build: Build, key: str, paths: list[Path], out: Path, area: dict[str, Any], s: IndexSettings,
                crs: str | None) -> dict[str, Any]:
    done = build.done("tiles", key)
    if done is not None:
        return done
    t0 = time.perf_counter()
    build.say("tiles", f"{s.tile:g} m tiles with {s.margin:g} m margins, grid {s.step:g} m / {s.yaw_step:g}° / "
                       f"pitch {','.join(f'{p:g}' for p in s.pitch)}")
    options = GridOptions(step=s.step, yaw_step=s.yaw_step, pitch=tuple(s.pitch), camera_height=s.camera_height,
                          margin=s.margin, crs=crs)
    index = make_tiles(paths, out, bbox=tuple(area["bbox"]), tile=s.tile, options=options, overwrite=True,
                       progress=build.progress, clip=True)
    return build.record("tiles", key, t0, tiles=len(index["tiles"]), peak_memory_mb=index["peak_rss_mb"],
                        train_poses_valid=index["counts"]["train_poses_valid"],
                        parts=describe_parts(out.parent, out.name))


def views_stage(build: Build, key: str, out: Path, s: IndexSettings, dask: str | None,
                scheduler: str | None, needed: bool = True) -> dict[str, Any]:
    """Render every tile's grid into ``views/``; a finished record whose views were dropped is rendered again
    when ``needed`` (a stage of :data:`VIEW_STAGES` still has to run)."""
    from render.distributed import render_distributed

    done = build.done("views", key)
    if done is not None and (not needed or views_present(out)):
        return done
    t0 = time.perf_counter()
    build.say("views", f"rendering the grid at {s.view_size[0]}x{s.view_size[1]}"
                       + (f" on Dask ({dask or scheduler})" if dask or scheduler else ""))
    meta = render_distributed(out / "tiles", out / VIEWS, dask=dask, scheduler=scheduler, progress=build.progress,
                              image_size_px=s.view_size, fov_deg=s.fov_deg, split="train")
    return build.record("views", key, t0, views=int(meta["views"]), valid_views=int(meta["valid_views"]),
                        views_per_s=meta.get("views_per_s"), peak_memory_mb=meta.get("peak_memory_mb"),
                        distributed={k: (meta.get("distributed") or {}).get(k) for k in ("scheduler", "workers")})


def views_present(out: Path) -> bool:
    """Whether the index holds its rendered grid views (a finished ``views/`` dataset)."""
    return (out / VIEWS / "render.json").is_file()


def drop_views(out: Path) -> int:
    """Remove the index's own ``views/`` (every stage that reads them has run; the tiles render any view
    again); returns the bytes freed."""
    folder = out / VIEWS
    if not folder.exists():
        return 0
    freed = int(sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()))
    remove_ours(folder)
    return freed


def train_views(out: Path) -> Any:
    """The valid views of the index's view dataset as :class:`learn.descriptor_train.TrainViews` (and their
    pose rows)."""
    from learn.descriptor_train import TrainViews
    from render.store import open_dataset

    ds = open_dataset(out / VIEWS)
    p = ds.poses
    p = p[p["valid"].astype(bool) & (p["view"] >= 0)].sort_values("view").reset_index(drop=True)
    v = p["view"].to_numpy()
    tv = TrainViews(ds.read("edges", v), ds.read("faces", v), p["x"].to_numpy(np.float64),
                    p["y"].to_numpy(np.float64), p["yaw_deg"].to_numpy(np.float64), p["pitch_deg"].to_numpy(np.float64),
                    p[["ix", "iy", "iyaw", "ipitch"]].to_numpy(np.int64))
    return tv, p


@restores_torch_threads
def descriptor_stage(build: Build, key: str, out: Path, s: IndexSettings, given: Path | None = None
                     ) -> dict[str, Any]:
    """Train the place descriptor on the views, or (``given``) take a trained one (``--descriptor MODEL``)."""
    from learn.descriptor import DescriptorSpec, load_descriptor, save_descriptor
    from learn.descriptor_train import TrainSpec, train_descriptor
    from learn.runtime import auto_threads, set_threads

    done = build.done("descriptor", key)
    if done is not None:
        return done
    t0 = time.perf_counter()
    if given is not None:
        model, extra = load_descriptor(given)
        if tuple(model.spec.hw) != (s.view_size[1], s.view_size[0]):
            raise CityGeoError(f"--descriptor {given}: made for {model.spec.hw[1]}x{model.spec.hw[0]} views, the "
                               f"index renders {s.view_size[0]}x{s.view_size[1]}")
        build.say("descriptor", f"the trained descriptor {given}")
        remove_ours(out / "descriptor")
        (out / "descriptor").mkdir(parents=True)
        save_descriptor(model, out / "descriptor" / "model.pt", extra)
        return build.record("descriptor", key, t0, descriptor={"arch": "PlaceNet", **model.spec.as_dict(),
                                                               **(extra.get("record") or {}), "given": str(given)},
                            peak_memory_mb=peak_mb(), parts=describe_parts(out, "descriptor/model.pt"))
    views, _ = train_views(out)
    w, h = s.view_size
    spec = DescriptorSpec(hw=(h, w), dim=s.dim, pool=s.pool)
    train = TrainSpec(steps=s.steps, batch=s.batch, seed=s.seed)
    build.say("descriptor", f"training on {len(views)} views ({s.steps} steps of {s.batch} pairs)")
    set_threads(auto_threads())
    model, record = train_descriptor(views, out / "descriptor", spec, train, progress=build.progress)
    save_descriptor(model, out / "descriptor" / "model.pt", {"record": record})
    return build.record("descriptor", key, t0, descriptor={"arch": "PlaceNet", **spec.as_dict(), **record},
                        peak_memory_mb=peak_mb(), parts=describe_parts(out, "descriptor/model.pt"))


def database_stage(build: Build, key: str, out: Path) -> dict[str, Any]:
    from learn.descriptor import describe, descriptor_input, load_descriptor
    from learn.place_index import store_descriptors
    from locate.index.citywide import DATABASE, DESCRIPTORS_NPY, VIEWS_PARQUET

    done = build.done("database", key)
    if done is not None:
        return done
    t0 = time.perf_counter()
    views, table = train_views(out)
    model, _ = load_descriptor(out / "descriptor" / "model.pt")
    build.say("database", f"describing {len(views)} views")
    bar = None
    if build.progress:
        from tqdm import tqdm

        bar = tqdm(total=len(views), desc="database", unit=" views", leave=False, disable=None)
    parts = []
    for lo in range(0, len(views), 8192):
        hi = min(len(views), lo + 8192)
        parts.append(describe(model, descriptor_input(views.edges[lo:hi], views.faces[lo:hi], model.spec.hw)))
        if bar is not None:
            bar.update(hi - lo)
    if bar is not None:
        bar.close()
    desc = np.concatenate(parts).astype(np.float32)
    folder = out / DATABASE
    remove_ours(folder)
    folder.mkdir(parents=True)
    store_descriptors(folder / DESCRIPTORS_NPY, desc)
    names = sorted(table["tile"].astype(str).unique())
    cols = table[["view", "x", "y", "yaw_deg", "pitch_deg", "tile", "ix", "iy", "iyaw", "ipitch"]].copy()
    import pandas as pd

    from citygeo.io import read_json

    order = [t["name"] for t in read_json(out / "tiles" / "tiles.json")["tiles"]]
    cols["tile_index"] = pd.Series(cols["tile"].astype(str)).map({n: i for i, n in enumerate(order)}).to_numpy()
    if cols["tile_index"].isna().any():
        raise CityGeoError(f"{out}: views of tiles {names} that the tiles index does not list; rebuild the index")
    cols["tile_index"] = cols["tile_index"].astype(np.int64)
    from citygeo.geoparquet import write_points

    tiles_json = read_json(out / "tiles" / "tiles.json")
    write_points(cols, folder / VIEWS_PARQUET, tiles_json.get("crs_wkt") or tiles_json["crs"])  # GeoParquet
    from render.store import open_dataset

    return finish_database(build, key, t0, folder, desc, cols, tile_views=tile_views(open_dataset(out / VIEWS).poses))


def tile_views(poses: Any) -> dict[str, int]:
    """Kept (rendered) views per tile of a mosaicked dataset's pose table: what numbers the mosaic's views."""
    p = poses[poses["view"].to_numpy() >= 0]
    counts = p.groupby(p["tile"].astype(str)).size()
    return {str(k): int(v) for k, v in counts.items()}


def finish_database(build: Build, key: str, t0: float, folder: Path, desc: np.ndarray, cols: Any,
                     **figures: Any) -> dict[str, Any]:
    """The search over the stored descriptors (chosen from measurements, :func:`learn.place_index.choose_retrieval`)
    and the database stage's record."""
    from learn.place_index import PlaceIndex, load_descriptors
    from locate.index.citywide import DESCRIPTORS_NPY, FAISS_INDEX, VIEWS_PARQUET

    index = PlaceIndex(load_descriptors(folder / DESCRIPTORS_NPY))  # what a query searches: the stored rows
    index.save(folder / FAISS_INDEX)
    positions = int(len(cols.drop_duplicates(["x", "y"])))
    files = [folder / DESCRIPTORS_NPY, folder / VIEWS_PARQUET, folder / FAISS_INDEX]
    return build.record("database", key, t0, descriptors=len(desc), positions=positions,
                        dtype=str(np.load(folder / DESCRIPTORS_NPY, mmap_mode="r").dtype), retrieval=index.retrieval(),
                        bytes=int(sum(f.stat().st_size for f in files if f.is_file())), peak_memory_mb=peak_mb(),
                        parts=describe_parts(folder.parent, *(f"{folder.name}/{f.name}" for f in files)), **figures)


def calibration_stage(build: Build, key: str, out: Path, s: IndexSettings) -> dict[str, Any]:
    """Held-out views located without a prior fit the confidence (:mod:`locate.confidence`)."""
    from citygeo import index_queries
    from locate.confidence import FEATURES, fit
    from locate.index.citywide import CityLocalizer
    from locate.index.run import answers_frame, query_images
    from render.corrupt import Corruption, corrupt_dataset
    from render.index_render import render_index_poses
    from render.store import open_dataset

    done = build.done("calibration", key)
    if done is not None:
        return done
    t0 = time.perf_counter()
    folder = out / CALIBRATION
    from citygeo.io import read_json, write_json

    if (read_json(folder / "key.json", missing_ok=True) or {}).get("key") != key:
        remove_ours(folder)  # our own renders of other settings
    folder.mkdir(parents=True, exist_ok=True)
    write_json(folder / "key.json", {"key": key})
    build.say("calibration", f"{s.calibration_queries} held-out views, clean and corrupted")
    poses = folder / "queries.parquet"
    index_queries.write_index_query_poses(out, poses, s.calibration_queries, seed=10_000 + s.seed, calibrating=True)
    render_index_poses(out, poses, folder / "clean", progress=build.progress, image_size_px=s.size, fov_deg=s.fov_deg,
                       calibrating=True)
    drop, add, occ = s.calibration_corrupt
    if not (folder / "corrupt" / "render.json").is_file():
        corrupt_dataset(folder / "clean", folder / "corrupt", Corruption(drop, add, int(occ)), seed=s.seed)
    loc = CityLocalizer(out, calibrating=True)
    frames = []
    for name in ("clean", "corrupt"):
        ds = open_dataset(folder / name)
        q, edges, faces = query_images(ds, None)
        answers = loc.localize(edges, faces, None)
        f = answers_frame(q, answers, loc)
        f["set"] = name
        frames.append(f)
    import pandas as pd

    table = pd.concat(frames, ignore_index=True)
    from citygeo.geoparquet import prediction_frame, write_geoparquet

    with atomic_path(folder / "answers.parquet") as tmp:  # GeoParquet: points at the answers, lat/lon beside
        write_geoparquet(prediction_frame(table, loc.meta.get("crs_wkt") or loc.meta["crs"]), tmp)
    x = table[list(FEATURES)].to_numpy(np.float64)
    correct = table["xy_err_m"].to_numpy() < 5.0
    cal = fit(x, correct)
    conf = cal.as_dict()
    forms = {}  # per query form where its held-out views hold both outcomes (locate.engine's form keys)
    for name, form in (("clean", "lean"), ("corrupt", "corrupted")):
        sel = (table["set"] == name).to_numpy()
        if sel.sum() >= 8 and 0 < correct[sel].sum() < sel.sum():
            forms[form] = fit(x[sel], correct[sel]).as_dict()
    if forms:
        conf["forms"] = forms
    conf.update({"calibration_views": int(len(table)), "queries": int(s.calibration_queries),
                 "corruption": list(s.calibration_corrupt),
                 "within_5m": {n: float((g["xy_err_m"] < 5).mean()) for n, g in table.groupby("set")},
                 "ms_per_query": float(table["ms"].mean())})
    build.say("calibration", f"threshold {cal.threshold:.3f}: localized {conf['localized_share']:.2f}, "
                             f"precision within 5 m {conf['precision_5m'] or 0:.3f}")
    return build.record("calibration", key, t0, confidence=conf, peak_memory_mb=peak_mb(),
                        parts=describe_parts(out, f"{CALIBRATION}/queries.parquet", f"{CALIBRATION}/answers.parquet"))


def skyline_stage(build: Build, key: str, out: Path) -> dict[str, Any]:
    """The skyline panoramas of every index position (:mod:`learn.skyline`), from the rendered views (all of
    them, valid or not: a view with little sky still shows where the boundary is not), before the views may
    be dropped."""
    from learn.skyline import SKYLINE_DIR, panoramas_from_views, save_skyline
    from render.store import open_dataset

    done = build.done("skyline", key)
    if done is not None:
        return done
    t0 = time.perf_counter()
    ds = open_dataset(out / VIEWS)
    p = ds.poses
    p = p[p["view"] >= 0].sort_values("view").reset_index(drop=True)
    build.say("skyline", f"panoramas of {p[['x', 'y']].drop_duplicates().shape[0]} positions from {len(p)} views")
    v = p["view"].to_numpy()
    chunks = (ds.read("faces", v[lo:lo + 8192]) for lo in range(0, len(v), 8192))
    pano, positions, top = panoramas_from_views(chunks, p, int(ds.meta["width"]), int(ds.meta["height"]),
                                                float(ds.meta["fov_deg"]))
    cols = [c for c in ("x", "y", "tile", "ix", "iy") if c in positions.columns]
    folder = out / SKYLINE_DIR
    remove_ours(folder)
    save_skyline(folder, pano, positions[cols], top, {"views": int(len(p))})
    return build.record("skyline", key, t0, positions=int(len(pano)), top_deg=round(top, 3),
                        bytes=int(pano.nbytes), peak_memory_mb=peak_mb(), parts=describe_parts(out, SKYLINE_DIR))


PHOTO = "photo"


@restores_torch_threads
def photo_stage(build: Build, key: str, out: Path, s: IndexSettings, given: str | Path | None = None
                ) -> dict[str, Any]:
    """The photo descriptor: a silhouette PlaceNet trained on the views through random cameras with segmenter
    damage (:mod:`learn.descriptor_train`'s photo mode), or (``given``) a trained one (``--photo-descriptor
    MODEL``), and its descriptors of the database's views."""
    from learn.descriptor import DescriptorSpec, describe, save_descriptor, silhouette_input
    from learn.descriptor_train import TrainSpec, train_descriptor
    from learn.runtime import auto_threads, set_threads

    done = build.done(PHOTO, key)
    if done is not None:
        return done
    t0 = time.perf_counter()
    folder = out / PHOTO
    steps = s.photo_training_steps
    if steps <= 0:
        remove_ours(folder)
        return build.record(PHOTO, key, t0, trained=False)
    w, h = s.view_size
    if given is not None:
        model, extra = given_photo_model(given, s)
        build.say(PHOTO, f"the trained photo descriptor {given}")
    views, _ = train_views(out)  # the database's rows, in its order
    t_train = time.perf_counter()
    if given is None:
        spec = DescriptorSpec(hw=(h, w), dim=s.dim, pool=s.pool, inputs="silhouette")
        train = TrainSpec(steps=steps, batch=s.batch, seed=s.seed, photo=True, view_fov_deg=s.fov_deg)
        build.say(PHOTO, f"training the photo descriptor on {len(views)} views ({steps} steps of {s.batch} pairs)")
        set_threads(auto_threads())
        model, record = train_descriptor(views, folder, spec, train, progress=build.progress)
        extra = {"record": record}
    else:
        remove_ours(folder)
        folder.mkdir(parents=True)
    save_descriptor(model, folder / "model.pt", extra)
    t_train = time.perf_counter() - t_train
    desc = np.concatenate([describe(model, silhouette_input(views.faces[lo:lo + 8192], None, (h, w)))
                           for lo in range(0, len(views), 8192)]) if len(views) else np.zeros((0, model.spec.dim))
    with atomic_path(folder / "descriptors.npy") as tmp, open(tmp, "wb") as f:
        np.save(f, desc.astype(np.float16))
    how = {"trained": True, "train_seconds": round(t_train, 3)} if given is None \
        else {"trained": False, "given": str(given)}
    return build.record(PHOTO, key, t0, **how, descriptors=int(len(desc)),
                        descriptor={"arch": "PlaceNet", **model.spec.as_dict(), **(extra.get("record") or {})},
                        peak_memory_mb=peak_mb(),
                        parts=describe_parts(out, f"{PHOTO}/model.pt", f"{PHOTO}/descriptors.npy"))


def given_photo_model(path: str | Path, s: IndexSettings) -> tuple[Any, dict[str, Any]]:
    """The trained photo descriptor of ``--photo-descriptor`` and its checkpoint's keys: a silhouette descriptor
    of the index's view size, else one :class:`CityGeoError`."""
    from learn.descriptor import load_descriptor

    model, extra = load_descriptor(path)
    w, h = s.view_size
    if model.spec.inputs != "silhouette" or tuple(model.spec.hw) != (h, w):
        raise CityGeoError(f"--photo-descriptor {path}: a {model.spec.inputs} descriptor of "
                           f"{model.spec.hw[1]}x{model.spec.hw[0]} views; the index needs a photo (silhouette) "
                           f"descriptor of {w}x{h} views (another index's photo/model.pt)")
    return model, extra
