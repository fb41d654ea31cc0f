"""Experiment grids (``citygeo study``): the paper's Table 1 from one TOML file, resumable cell by cell.

A study config names city-model sources, AOIs (by coordinates), pose grids (step, yaw step, pitches),
the render size, lean-image inputs, tasks, training settings and seeds. A *dataset* is one AOI on one
grid; a *cell* is one dataset x input x seed. Per cell the study trains once with true poses (evaluated
on the training views: task A, last epoch; and on the mid-point views: task C, best epoch on validation,
as the paper does) and once with shuffled poses (task B), when those tasks are asked for.

Everything lands in the study folder, named after what it holds plus a short hash of the settings that
made it, so a changed setting makes a new folder and an unchanged one is reused::

    aois/<aoi>-<grid>-<hash>/        AOI bundles (citygeo.aoi)
    datasets/<aoi>-<grid>-<hash>/    rendered lean images (render.run)
    runs/<dataset>/<input>/<kind>-s<seed>-<hash>/   training runs (learn.train), with eval_<task>.json
    results.md, results.csv          the tables (pipeline.study.report)

A stage whose output is complete is skipped (AOI: ``aoi.json`` written last and atomically; render:
``render.json`` with the same settings; training: all epochs in ``metrics.jsonl``; evaluation:
``eval_<task>.json``), so a rerun after a crash does only what is missing.

Size: the config schema, its validation and the stage runner (AOI, render, train, eval) are read together when
a study is debugged; the report and experiments are their own modules.
"""

from __future__ import annotations

import json
import logging
import time
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from citygeo import checks
from citygeo.aoi import GridOptions, build_aoi
from citygeo.errors import CityGeoError
from citygeo.io import OutputKind, claim_dir, json_digest, sha256, write_json
from citygeo.settings import GRID_STEP_M, PACKAGE_DIR, PITCH_DEG, YAW_STEP_DEG, parse_range
from learn import retrieval
from learn.data import INPUTS
from learn.evaluate import evaluate_run
from learn.runs import TASKS, run_finished
from learn.settings import TRAIN_RULES, resolve_training
from learn.train import train_run
from learn.training_presets import NO_PRESET, training_preset
from pipeline.study import experiments, report
from pipeline.study.checks import check_latlon, check_values, fits, render_size
from pipeline.study.keys import check_study_keys
from pipeline.study.localization import RESULT_JSON, LocalizationOptions, run_localization
from render.run import render_aoi
from render.store import read_render_json

logger = logging.getLogger("citygeo")


def is_study(folder: Path) -> bool:
    """A study (or demo) folder made before output markers: an ``aois`` folder holding AOI bundles."""
    aois = Path(folder) / "aois"
    return aois.is_dir() and any((b / "aoi.json").is_file() for b in aois.iterdir())


STUDY_KIND = OutputKind("study", "a study folder", (
    "aois", "datasets", "runs", "retrieval", "localization", "lod_swap", "transfer", "results.md", "results.csv",
    "report.md", "timings.json", "figures"), legacy=is_study)
"""The output rule's kind of a ``citygeo study`` or ``citygeo demo`` folder (:mod:`citygeo.io`): stages are
added to it piece by piece, each in its own folder of its own kind."""


RENDER_RULES: dict[str, checks.Rule] = {
    "size": lambda v, w: checks.check_pixels(*_pair(v, w), w),
    "fov": lambda v, w: checks.in_range(v, 0, 180, w, lo_open=True, hi_open=True),
    "depth_far": checks.positive,
}


# -- the config --------------------------------------------------------------------------------------------

@dataclass
class AOISpec:
    name: str
    source: str
    size: tuple[float, float]
    center_xy: tuple[float, float] | None = None
    center: tuple[float, float] | None = None  # (lat, lon)
    label: str = ""
    group: str = ""  # AOIs of one group are averaged into one Table 1 block (the paper: three AOIs a block)


@dataclass
class GridSpecEntry:
    name: str
    step: float
    yaw_step: float = YAW_STEP_DEG
    pitch: tuple[float, ...] = PITCH_DEG


@dataclass
class StudyConfig:
    """A parsed study config (see ``configs/*.toml`` and :func:`load_config`)."""

    name: str
    sources: dict[str, list[Path]]
    aois: list[AOISpec]
    grids: list[GridSpecEntry]
    inputs: list[str] = field(default_factory=lambda: ["edges+faces"])
    tasks: list[str] = field(default_factory=lambda: list(TASKS))
    seeds: list[int] = field(default_factory=lambda: [0])
    train: dict[str, Any] = field(default_factory=dict)
    render: dict[str, Any] = field(default_factory=dict)
    aoi_options: dict[str, Any] = field(default_factory=dict)
    extras: dict[str, Any] = field(default_factory=dict)
    description: str = ""
    base: Path = Path(".")  # the folder relative source paths start from
    grid_for: dict[str, list[str]] = field(default_factory=dict)  # AOI name -> its grids (default: all)

    def datasets(self) -> list[tuple[AOISpec, GridSpecEntry]]:
        return [(a, g) for a in self.aois for g in self.grids if g.name in self.grid_for.get(a.name, [g.name])]


def resolve_path(text: str, base: Path) -> Path:
    """A source path: ``package:samples/x.gml.gz`` (inside the installed citygeo package), absolute, or
    relative to the config file's folder."""
    if text.startswith("package:"):
        return PACKAGE_DIR / text.removeprefix("package:")
    p = Path(text).expanduser()
    return p if p.is_absolute() else (base / p).resolve()


def _pair(v: Any, what: str) -> tuple[float, float]:
    if isinstance(v, int | float) and not isinstance(v, bool):  # one number for both: checked like two
        return checks.check_pair((v, v), what)
    try:
        a, b = (float(x) for x in v)
    except (TypeError, ValueError):
        raise CityGeoError(f"{what}: give two numbers, e.g. [400, 400]") from None
    return checks.check_pair((a, b), what)


def _pitch(v: Any, what: str) -> tuple[float, ...]:
    if isinstance(v, str):
        return checks.check_pitch(parse_range(v), what)
    try:
        return checks.check_pitch([float(x) for x in v], what)
    except (TypeError, ValueError):
        raise CityGeoError(f"{what}: give a list of degrees or START:STOP:STEP") from None


def parse_config(doc: dict[str, Any], base: Path, *, check_files: bool = True) -> StudyConfig:
    """Validate a study config document (``base``: the folder relative paths start from)."""
    check_study_keys(doc)  # every key of every section is one a stage reads
    sources: dict[str, list[Path]] = {}
    for name, paths in (doc.get("sources") or {}).items():
        paths = [paths] if isinstance(paths, str) else list(paths)
        sources[name] = []
        for text in map(str, paths):
            p = resolve_path(text, base)
            found = sorted(p.parent.glob(p.name)) if any(c in p.name for c in "*?[") else [p]
            if check_files and (not found or not all(f.is_file() for f in found)):
                what = "matches no file" if any(c in p.name for c in "*?[") else "does not exist"
                raise CityGeoError(f"source {name!r}: {p} {what} (paths are relative to the config file; "
                                   "`package:samples/...` points into the installed package)")
            sources[name] += found or [p]
    if not sources:
        raise CityGeoError("the study names no [sources]")
    aois = []
    for i, a in enumerate(doc.get("aoi") or []):
        name = checks.check_name(a.get("name") or f"aoi{i}", "aoi name")
        src = str(a.get("source") or next(iter(sources)))
        if src not in sources:
            raise CityGeoError(f"aoi {name!r}: unknown source {src!r} (have {', '.join(sources)})")
        wgs = [k for k in ("center_lat_lon", "center") if k in a]  # center: the older name of center_lat_lon
        if ("center_xy" in a) + len(wgs) != 1:
            raise CityGeoError(f"aoi {name!r}: give one of center_xy = [x, y] (model CRS) or center_lat_lon = "
                               "[lat, lon] (WGS84; also spelt center)")
        aois.append(AOISpec(name, src, checks.check_size(_pair(a.get("size", 400), f"aoi {name!r} size"),
                                                         f"aoi {name!r} size"),
                            _pair(a["center_xy"], f"aoi {name!r} center_xy") if "center_xy" in a else None,
                            check_latlon(_pair(a[wgs[0]], f"aoi {name!r} {wgs[0]}"), f"aoi {name!r} {wgs[0]}")
                            if wgs else None,
                            str(a.get("label", "")), str(a.get("group", ""))))
    if not aois:
        raise CityGeoError("the study names no [[aoi]]")
    grids = []
    for i, g in enumerate(doc.get("grid") or [{"step": GRID_STEP_M}]):
        if "step" not in g:
            raise CityGeoError(f"grid {i}: give its step in metres")
        step = checks.positive(g["step"], f"grid {i} step")
        grids.append(GridSpecEntry(checks.check_name(g.get("name") or f"s{step:g}", "grid name"), step,
                                   checks.positive(g.get("yaw_step", YAW_STEP_DEG), f"grid {i} yaw_step"),
                                   _pitch(g.get("pitch", list(PITCH_DEG)), f"grid {i} pitch")))
    names = [g.name for g in grids]
    if len(set(names)) < len(names) or len({a.name for a in aois}) < len(aois):
        raise CityGeoError("aoi and grid names must be unique")
    inputs = list(doc.get("inputs") or ["edges+faces"])
    for inp in inputs:
        if inp not in INPUTS:
            raise CityGeoError(f"unknown input {inp!r}; use {', '.join(INPUTS)}")
    tasks = [str(t).upper() for t in doc.get("tasks") or TASKS]
    for t in tasks:
        if t not in TASKS:
            raise CityGeoError(f"unknown task {t!r}; use A, B, C")
    train = dict(doc.get("train") or {})
    if train.get("preset") is not None:
        train["preset"] = str(train["preset"])
        if train["preset"] != NO_PRESET:
            training_preset(train["preset"])  # a known name (the settings are resolved when the study runs)
    seeds = [checks.integer(s, "seeds", 0) for s in doc.get("seeds") or [0]]
    checks.check_fields(train, TRAIN_RULES, "train")
    checks.check_fields(dict(doc.get("render") or {}), RENDER_RULES, "render")
    grid_for = {str(k): [str(x) for x in v] for k, v in (doc.get("grid_for") or {}).items()}
    for k, v in grid_for.items():
        if k not in {a.name for a in aois} or not set(v) <= set(names):
            raise CityGeoError(f"grid_for.{k}: names an unknown AOI or grid")
    cfg = StudyConfig(str(doc.get("name") or "study"), sources, aois, grids, inputs, tasks, seeds, train,
                      dict(doc.get("render") or {}), dict(doc.get("aoi_options") or {}),
                      dict(doc.get("extras") or {}), str(doc.get("description", "")), base, grid_for)
    if "image_size" not in (doc.get("train") or {}) and not fits(cfg.train.get("image_size"), render_size(cfg)):
        cfg.train["image_size"] = None  # a [train] preset's size that does not fit the renders: the stored size
    check_values(cfg, train_settings(cfg).get("image_size"), resolve_path)  # extras, image-size fit: before any run
    return cfg


def load_config(path: str | Path, sources: dict[str, list[str]] | None = None) -> StudyConfig:
    """Read a study config; ``sources`` replaces named sources (paths relative to the working directory)."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise CityGeoError(f"{path}: no such study config") from None
    except tomllib.TOMLDecodeError as exc:
        raise CityGeoError(f"{path}: not valid TOML ({exc})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CityGeoError(f"{path}: cannot read the study config ({getattr(exc, 'strerror', None) or exc})"
                           ) from None
    for name, paths in (sources or {}).items():
        if not isinstance(doc.get("sources"), dict) or name not in doc["sources"]:
            have = doc.get("sources") if isinstance(doc.get("sources"), dict) else {}
            raise CityGeoError(f"--source {name}=...: the config {path} has no source {name!r} "
                               f"(it has {', '.join(have) or 'none'})")
        doc["sources"][name] = [str(Path(p).expanduser().resolve()) for p in paths]
    try:
        return parse_config(doc, path.resolve().parent)
    except CityGeoError as exc:
        raise CityGeoError(f"{path}: {exc}") from None
    except (TypeError, ValueError, AttributeError, KeyError, IndexError) as exc:
        # a value of the wrong kind somewhere in the document (a table where a list belongs, ...)
        raise CityGeoError(f"{path}: malformed study config ({type(exc).__name__}: {exc})") from None


# -- stages, each skipped when its output is complete ------------------------------------------------------

def short_hash(obj: Any) -> str:
    return json_digest(obj, 8)


class Log:
    """Stage lines (the ``citygeo`` logger: stderr), with the time each took; also kept for the report."""

    def __init__(self, quiet: bool = False) -> None:
        self.quiet = quiet
        self.stages: list[dict[str, Any]] = []

    def __call__(self, msg: str) -> None:
        if not self.quiet:
            logger.info(msg)

    def stage(self, name: str, seconds: float, reused: bool, **info: Any) -> None:
        self.stages.append({"stage": name, "seconds": round(seconds, 1), "reused": reused, **info})
        self(f"  {name}: {'reused' if reused else 'done'} in {seconds:.1f} s")


@dataclass
class DatasetResult:
    name: str
    label: str
    aoi_dir: Path
    dataset_dir: Path
    aoi: dict[str, Any]
    render: dict[str, Any]
    aoi_name: str = ""
    block: str = ""  # the Table 1 block: AOI group (or name) and grid
    block_label: str = ""
    _valid: dict[str, int] | None = field(default=None, repr=False, compare=False)

    def valid_views(self) -> dict[str, int]:
        """Valid and grid views per split (read once: the dataset is finished when its result is made)."""
        import pandas as pd

        if self._valid is not None:
            return dict(self._valid)
        poses = pd.read_parquet(self.dataset_dir / "poses.parquet", columns=["split", "valid"])
        out = {s: int(poses["valid"][poses["split"] == s].sum()) for s in ("train", "test")}
        out["rendered"] = len(poses)
        out["grid_train"] = int(self.aoi["counts"]["train_poses"])
        out["grid_test"] = int(self.aoi["counts"]["test_poses"])
        self._valid = out
        return dict(out)


def _aoi_key(spec: AOISpec) -> dict[str, Any]:
    """What makes an AOI bundle: where and how large (not its name, label or table group)."""
    d = {k: v for k, v in asdict(spec).items() if k != "group"}
    return d | {"label": None, "name": None}


def ensure_aoi(cfg: StudyConfig, spec: AOISpec, grid: GridSpecEntry, root: Path, log: Log,
               plot: bool = True) -> tuple[Path, dict[str, Any]]:
    """The AOI bundle of ``spec`` on ``grid`` (built unless a complete one exists)."""
    sources = cfg.sources[spec.source]
    key = {"sources": [sha256(p) for p in sources], "aoi": _aoi_key(spec),
           "grid": asdict(grid) | {"name": None}, "options": cfg.aoi_options}
    out = root / "aois" / f"{spec.name}-{grid.name}-{short_hash(key)}"
    t0 = time.perf_counter()
    if (out / "aoi.json").is_file():
        meta = json.loads((out / "aoi.json").read_text())
        log.stage(f"AOI {out.name}", time.perf_counter() - t0, True)
        return out, meta
    log(f"AOI {out.name}: {spec.size[0]:g}x{spec.size[1]:g} m, step {grid.step:g} m, yaw step "
        f"{grid.yaw_step:g}, pitch {', '.join(f'{p:g}' for p in grid.pitch)}")
    options = GridOptions(**{**cfg.aoi_options, "step": grid.step, "yaw_step": grid.yaw_step, "pitch": grid.pitch})
    meta = build_aoi(sources, out, center=spec.center, center_xy=spec.center_xy, size_m=spec.size, options=options,
                     plot=plot)
    c = meta["counts"]
    log.stage(f"AOI {out.name}", time.perf_counter() - t0, False, train_poses_valid=c["train_poses_valid"],
              test_poses_valid=c["test_poses_valid"])
    return out, meta


def ensure_dataset(cfg: StudyConfig, aoi_dir: Path, root: Path, log: Log, progress: bool = True) -> Path:
    """Render the AOI (render.run resumes an interrupted render and skips a finished one)."""
    size = cfg.render.get("size")
    size = tuple(int(v) for v in _pair(size, "render size")) if size is not None else None
    opts = {"size": size, "fov_deg": cfg.render.get("fov"), "depth_far": float(cfg.render.get("depth_far", 500.0))}
    out = root / "datasets" / f"{aoi_dir.name}-{short_hash(opts)}"
    done = (out / "render.json").is_file()
    t0 = time.perf_counter()
    if not done:
        log(f"render {out.name}")
    meta = render_aoi(aoi_dir, out, image_size_px=opts["size"], fov_deg=opts["fov_deg"], depth_far=opts["depth_far"],
                  variant=cfg.render.get("variant"), progress=progress and not done)
    log.stage(f"render {out.name}", time.perf_counter() - t0, done, views=meta.get("views"),
              valid_views=meta.get("valid_views"), views_per_s=meta.get("views_per_s"))
    return out


def train_settings(cfg: StudyConfig) -> dict[str, Any]:
    """The study's training settings: its ``[train]`` table over its preset (named, else the device's), by
    :func:`learn.settings.resolve_training`, as ``citygeo train`` resolves its flags. A preset's image size
    that does not fit the render size gives way to the stored size (as the demo does); one the config names
    itself must fit (:func:`pipeline.study.checks.check_values`)."""
    settings = resolve_training(cfg.train)
    size = settings.get("image_size")
    if size and "image_size" not in cfg.train and not fits(size, render_size(cfg)):
        settings["image_size"] = None
    return settings


def ensure_run(dataset_dir: Path, run_dir: Path, settings: dict[str, Any], task: str, log: Log,
               progress: bool = True) -> Path:
    """Train (or finish) one run; ``task`` C trains on true poses (best epoch kept), B on shuffled ones."""
    t0 = time.perf_counter()
    epochs = int(settings.get("epochs", 20))
    if run_finished(run_dir, epochs):
        log.stage(f"train {run_dir.relative_to(run_dir.parents[2])}", time.perf_counter() - t0, True)
        return run_dir
    log(f"train {run_dir.relative_to(run_dir.parents[2])} (task {task}, {settings.get('arch')}, {epochs} epochs)")
    conf = {**settings, "dataset": str(dataset_dir), "run_dir": str(run_dir), "task": task, "resume": True,
            "progress": progress}
    if conf.get("threads") == "auto":  # learn.train picks the cores that other processes leave free
        conf["threads"] = None
    res = train_run(conf)
    log.stage(f"train {run_dir.relative_to(run_dir.parents[2])}", time.perf_counter() - t0, False,
              images_per_s=res.images_per_s, epochs=res.epochs_done)
    return run_dir


def ensure_eval(run_dir: Path, task: str, log: Log, dataset_dir: Path | None = None) -> dict[str, Any]:
    """Evaluate a run for ``task`` (A: training views, last epoch; B: training views with the shuffled
    labels; C: mid-point views, best epoch); cached in ``eval_<task>.json`` of the run (one per dataset)."""
    tag = "" if dataset_dir is None else f"_{dataset_dir.name}"
    path = run_dir / f"eval_{task}{tag}.json"
    t0 = time.perf_counter()
    if path.is_file() and path.stat().st_mtime >= (run_dir / "last.pt").stat().st_mtime:
        log.stage(f"eval {task} {run_dir.name}", time.perf_counter() - t0, True)
        return json.loads(path.read_text())
    split, checkpoint = {"A": ("train", "last"), "B": ("train", "last"), "C": ("test", "best")}[task]
    metrics = evaluate_run(run_dir, dataset=dataset_dir, split=split, checkpoint=checkpoint)
    metrics["task"] = task
    write_json(path, metrics)
    log.stage(f"eval {task} {run_dir.name}", time.perf_counter() - t0, False)
    return metrics


# -- the study ---------------------------------------------------------------------------------------------

@dataclass
class StudyResult:
    root: Path
    config: StudyConfig
    datasets: list[DatasetResult]
    rows: list[dict[str, Any]]  # one per dataset x input x seed: metrics per task
    extras: dict[str, Any]
    stages: list[dict[str, Any]]
    seconds: float


def dataset_label(spec: AOISpec, grid: GridSpecEntry) -> str:
    base = spec.label or spec.name
    return f"{base} {spec.size[0]:g}x{spec.size[1]:g} m, step {grid.step:g} m"


def run_dir_for(root: Path, ds_dir: Path, inp: str, kind: str, seed: int, settings: dict[str, Any]) -> Path:
    key = {k: v for k, v in settings.items()
           if k not in ("progress", "device", "workers", "threads", "cache", "preset")}  # not what is trained
    return root / "runs" / ds_dir.name / inp / f"{kind}-s{seed}-{short_hash(key)}"


def run_study(cfg: StudyConfig, root: str | Path, *, progress: bool = True, quiet: bool = False,
              write: bool = True, log: Log | None = None, figure_format: str = "png",
              inputs: list[str | Path] | tuple[str | Path, ...] = ()) -> StudyResult:
    """Run every missing stage of the study in ``root``; write results.md / results.csv; return the results.

    ``log`` collects the stage times (also of a call that fails part-way); the extras' plots are drawn as
    ``figure_format`` (png, pdf or svg). ``root`` follows the output rule (:mod:`citygeo.io`) with the
    config's sources and ``inputs`` (the config file) as the inputs."""
    t_start = time.perf_counter()
    root = claim_dir(root, STUDY_KIND, [*inputs, *(p for ps in cfg.sources.values() for p in ps)])
    log = log or Log(quiet)
    settings = train_settings(cfg)
    datasets: list[DatasetResult] = []
    rows: list[dict[str, Any]] = []
    cells = [(a, g, i, s) for a, g in cfg.datasets() for i in cfg.inputs for s in cfg.seeds]
    log(f"study {cfg.name}: {len(cfg.datasets())} dataset(s), {len(cells)} cell(s), tasks {''.join(cfg.tasks)}; "
        f"training {settings.get('arch')}, {settings.get('epochs')} epochs -> {root}")
    for spec, grid in cfg.datasets():
        aoi_dir, meta = ensure_aoi(cfg, spec, grid, root, log)
        ds_dir = ensure_dataset(cfg, aoi_dir, root, log, progress)
        render_meta = read_render_json(ds_dir)
        group = spec.group or spec.name
        glabel = dataset_label(spec, grid) if not spec.group else (
            f"{spec.group} ({sum(1 for a, g in cfg.datasets() if a.group == spec.group and g == grid)} AOIs) "
            f"{spec.size[0]:g}x{spec.size[1]:g} m, step {grid.step:g} m")
        datasets.append(DatasetResult(f"{spec.name}-{grid.name}", dataset_label(spec, grid), aoi_dir, ds_dir, meta,
                                      render_meta, spec.name, f"{group}-{grid.name}", glabel))
    # cells input by input, and per input the true-pose runs (A, C) of every dataset before the shuffled
    # ones (B): a long study shows a full row of A and C early
    for inp in cfg.inputs:
        for seed in cfg.seeds:
            block = [{"dataset": ds.name, "label": ds.label, "block": ds.block, "block_label": ds.block_label,
                      "input": inp, "seed": seed, "runs": {}, "_ds": ds} for ds in datasets]
            rows += block
            st = {**settings, "input": inp, "seed": seed}
            for kind, task, evals in (("true", "C", ("A", "C")), ("shuffled", "B", ("B",))):
                if not set(evals) & set(cfg.tasks):
                    continue
                for row in block:
                    ds_dir = row["_ds"].dataset_dir
                    rd = run_dir_for(root, ds_dir, inp, kind, seed, st)
                    ensure_run(ds_dir, rd, st, task, log, progress)
                    row["runs"][kind] = str(rd)
                    for t in evals:
                        if t in cfg.tasks:
                            row[t] = ensure_eval(rd, t, log)
                    if write:  # the tables so far: a long study shows its finished cells while it runs
                        done = [r for r in rows if any(t in r for t in TASKS)]
                        report.write_study(StudyResult(root, cfg, datasets, done, {}, log.stages,
                                                       time.perf_counter() - t_start))
    for row in rows:
        row.pop("_ds", None)
    extras = run_extras(cfg, root, datasets, rows, settings, log, progress, figure_format)
    result = StudyResult(root, cfg, datasets, rows, extras, log.stages, time.perf_counter() - t_start)
    if write:
        report.write_study(result)
        log(f"study {cfg.name}: {root / 'results.md'} and results.csv written ({result.seconds:.0f} s)")
    return result


# -- beyond the paper --------------------------------------------------------------------------------------

def run_extras(cfg: StudyConfig, root: Path, datasets: list[DatasetResult], rows: list[dict[str, Any]],
               settings: dict[str, Any], log: Log, progress: bool, figure_format: str = "png") -> dict[str, Any]:
    """The optional sections: ``retrieval``, ``orientation``, ``lod_swap``, ``transfer``, ``localization``,
    ``citywide`` (see configs)."""
    ex = cfg.extras
    out: dict[str, Any] = {}
    if _on(ex.get("retrieval")):
        out["retrieval"] = _retrieval(_opts(ex["retrieval"]), root, datasets, rows, log)
    if _on(ex.get("orientation")):
        out["orientation"] = _orientation(cfg, _opts(ex["orientation"]), root, datasets, settings, log, progress)
    for name in ("lod_swap", "transfer"):
        if _on(ex.get(name)):
            out[name] = _experiment(name, {**_opts(ex[name]), "figure_format": figure_format}, cfg, root, datasets,
                                    rows, settings, log)
    if _on(ex.get("localization")):
        opts = LocalizationOptions.from_dict(_opts(ex["localization"]))
        out["localization"] = _localization(opts, root, datasets, rows, log, progress)
    if _on(ex.get("citywide")):
        from pipeline.study.citywide import CitywideOptions, run_citywide

        t0 = time.perf_counter()
        cw_root = root / "citywide"
        doc = run_citywide(cw_root, CitywideOptions.from_dict(_opts(ex["citywide"])), progress=progress)
        doc["figure_rel"] = str(Path(doc["figure"]).relative_to(root))
        out["citywide"] = doc
        log.stage("citywide", time.perf_counter() - t0, False)
    return out


def _localization(opts: LocalizationOptions, root: Path, datasets: list[DatasetResult], rows: list[dict[str, Any]],
                  log: Log, progress: bool) -> dict[str, Any]:
    """Localizing unseen views (:mod:`pipeline.study.localization`) with each dataset's first true-pose run."""
    out: dict[str, Any] = {}
    for ds in datasets:
        row = next((r for r in rows if r["dataset"] == ds.name and "true" in r["runs"]), None)
        if row is None:
            log(f"localization {ds.name}: no run with true poses; skipped")
            continue
        t0 = time.perf_counter()
        loc_root = root / "localization" / ds.dataset_dir.name
        done = (loc_root / RESULT_JSON).is_file()
        doc = run_localization(row["runs"]["true"], ds.aoi_dir, ds.dataset_dir, loc_root, opts, progress=progress)
        if doc.get("figure"):
            doc["figure_rel"] = str(Path(doc["figure"]).relative_to(root))
        doc["label"], doc["input"] = ds.label, row["input"]
        out[ds.name] = doc
        log.stage(f"localization {ds.name}", time.perf_counter() - t0, done)
    return out


def _on(v: Any) -> bool:
    """An extras entry is on when it is ``true`` or a table (``[extras.name]``) without ``enabled = false``."""
    return v.get("enabled", True) is not False if isinstance(v, dict) else bool(v)


def _opts(v: Any) -> dict[str, Any]:
    return {k: x for k, x in v.items() if k != "enabled"} if isinstance(v, dict) else {}


def _retrieval(opts: dict[str, Any], root: Path, datasets: list[DatasetResult], rows: list[dict[str, Any]],
               log: Log) -> dict[str, Any]:
    """Nearest-neighbour retrieval over lean-image descriptors (:mod:`learn.retrieval`), tasks A and C, beside
    the regressor trained on the same dataset and input."""
    inp = str(opts.get("input", rows[0]["input"] if rows else "edges+faces"))
    descriptors = list(opts.get("descriptors") or [opts.get("descriptor", "thumb")])
    k = int(opts.get("k", 4))
    res: dict[str, Any] = {"input": inp, "k": k, "rows": []}
    for ds in datasets:
        row = next((r for r in rows if r["dataset"] == ds.name and r["input"] == inp), None)
        true_run = (row or {}).get("runs", {}).get("true")
        for desc in descriptors:
            if desc == "learned" and not true_run:
                log(f"retrieval {ds.name}: the learned descriptor needs a true-pose run of input {inp}; skipped")
                continue
            for task, split in (("A", "train"), ("C", "test")):
                out_dir = root / "retrieval" / ds.dataset_dir.name / f"{inp}-{desc}-k{k}"
                if desc == "learned":
                    out_dir = out_dir.with_name(out_dir.name + "-" + Path(true_run).name)
                cache = out_dir / f"retrieval_{split}.json"
                t0 = time.perf_counter()
                done = cache.is_file()
                if done:
                    m = json.loads(cache.read_text())
                else:
                    m = retrieval.retrieval_run(ds.dataset_dir, out_dir, input=inp, descriptor=desc, k=k, split=split,
                                       db_split="train", run_dir=true_run if desc == "learned" else None)
                log.stage(f"retrieval {task} {ds.name} {desc}", time.perf_counter() - t0, done)
                res["rows"].append({"dataset": ds.label, "descriptor": desc, "task": task, "metrics": m,
                                    "regressor": (row or {}).get(task)})
    return res


def _orientation(cfg: StudyConfig, opts: dict[str, Any], root: Path, datasets: list[DatasetResult],
                 settings: dict[str, Any], log: Log, progress: bool) -> dict[str, Any]:
    """Task C with the paper's hemisphere quaternion versus the continuous (circle) orientation target."""
    inp = str(opts.get("input", cfg.inputs[0]))
    targets = list(opts.get("targets", ["quaternion", "circle"]))
    weights = {"quaternion": 1.0, "circle": float(settings.get("orientation_weight", 1.0)),
               **{k: float(v) for k, v in dict(opts.get("orientation_weight", {})).items()}}
    res: dict[str, Any] = {"input": inp, "rows": []}
    for ds in datasets:
        for target in targets:
            st = {**settings, "input": inp, "seed": cfg.seeds[0], "orientation": target,
                  "orientation_weight": weights.get(target, 1.0)}
            rd = run_dir_for(root, ds.dataset_dir, inp, "true", cfg.seeds[0], st)
            ensure_run(ds.dataset_dir, rd, st, "C", log, progress)
            res["rows"].append({"dataset": ds.label, "orientation": target,
                                "orientation_weight": st["orientation_weight"], "C": ensure_eval(rd, "C", log),
                                "run": str(rd)})
    return res


def _find_dataset(datasets: list[DatasetResult], name: str, what: str) -> DatasetResult:
    for d in datasets:
        if name in (d.name, d.aoi_name):
            return d
    raise CityGeoError(f"extras.{what}: no dataset {name!r} in the study (have {', '.join(d.name for d in datasets)})")


def _experiment(name: str, opts: dict[str, Any], cfg: StudyConfig, root: Path, datasets: list[DatasetResult],
                rows: list[dict[str, Any]], settings: dict[str, Any], log: Log) -> dict[str, Any]:
    """LoD1-OSM vs LoD2 swap and transfer learning, by :mod:`pipeline.study.experiments`."""
    t0 = time.perf_counter()
    inp = str(opts.pop("input", cfg.inputs[0]))
    st = {**settings, "input": inp, "seed": cfg.seeds[0], **dict(opts.pop("train", {}))}
    if st.get("threads") == "auto":
        st["threads"] = None
    out_dir = root / name
    existed = (out_dir / f"{name}.json").is_file()  # a finished experiment: its stages are all reused
    log(f"{name} -> {out_dir}")
    if name == "lod_swap":
        osm = [resolve_path(str(p), cfg.base) for p in _list(opts.pop("osm", []))]
        gml = [resolve_path(str(p), cfg.base) for p in _list(opts.pop("citygml", []))]
        for key in ("center_xy", "size", "image_size"):
            if key in opts:
                opts[key] = tuple(_pair(opts[key], f"extras.lod_swap.{key}"))
        if "image_size" in opts:
            opts["image_size"] = tuple(int(v) for v in opts["image_size"])
        if "pitch" in opts:
            opts["pitch"] = _pitch(opts["pitch"], "extras.lod_swap.pitch")
        result = experiments.lod_swap(osm, gml, out_dir, train_settings=st, progress=False, **opts)
        md = experiments.lod_swap_markdown(result)
    else:
        missing = [k for k in ("source", "target") if k not in opts]
        if missing:
            raise CityGeoError(f"extras.{name}: give {' and '.join(missing)} (a dataset or AOI name)")
        src = _find_dataset(datasets, str(opts.pop("source")), name)
        dst = _find_dataset(datasets, str(opts.pop("target")), name)
        src_row = next((r for r in rows if r["dataset"] == src.name and r["input"] == inp), None)
        source_run = (src_row or {}).get("runs", {}).get("true")
        st["task"] = "C"
        result = experiments.transfer(src.dataset_dir, dst.dataset_dir, out_dir, train_settings=st,
                                      source_run=source_run, **opts)
        md = experiments.transfer_markdown(result)
        plot = Path(result.get("plot", ""))
        if plot.is_file():  # its link is relative to its own folder; results.md sits above it
            md = md.replace(f"]({plot.name})", f"]({plot.resolve().relative_to(root.resolve())})")
    log.stage(name, time.perf_counter() - t0, existed)
    return {"result": result, "markdown": md}


def _list(v: Any) -> list[Any]:
    return [v] if isinstance(v, str) else list(v or [])
