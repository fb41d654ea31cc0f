"""The study's tables in the paper's layout (Markdown and CSV), and the demo's report.

Table 1 (Kadosh et al. 2019): rows dataset x input type; columns B 1nn, A 1nn, A 3nn, C 2D D<1, D<3,
4D D<1, D<3. Each dataset block ends with the constant-prediction baseline (the mean training label
answered for every view: what a network that learned nothing scores). Table 2: mean and median ℓ2
errors of tasks A and C, position in metres and orientation (yaw, pitch) in degrees. With several seeds,
an entry is the mean over seeds (the paper averages three AOIs instead).
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

import numpy as np

from citygeo.io import read_json, write_text
from learn import retrieval
from learn.runs import TASKS
from pipeline.study.localization import localization_markdown

TABLE1 = [("B 1nn", "B", "1nn"), ("A 1nn", "A", "1nn"), ("A 3nn", "A", "3nn"), ("C 2D D<1", "C", "D<1_2d"),
          ("C 2D D<3", "C", "D<3_2d"), ("C 4D D<1", "C", "D<1_4d"), ("C 4D D<3", "C", "D<3_4d")]
L2 = [("A xy mean m", "A", "xy_err_mean_m"), ("A xy median m", "A", "xy_err_median_m"),
      ("A yaw mean °", "A", "yaw_err_mean_deg"), ("A yaw median °", "A", "yaw_err_median_deg"),
      ("A pitch mean °", "A", "pitch_err_mean_deg"), ("A pitch median °", "A", "pitch_err_median_deg"),
      ("C xy mean m", "C", "xy_err_mean_m"), ("C xy median m", "C", "xy_err_median_m"),
      ("C yaw mean °", "C", "yaw_err_mean_deg"), ("C yaw median °", "C", "yaw_err_median_deg"),
      ("C pitch mean °", "C", "pitch_err_mean_deg"), ("C pitch median °", "C", "pitch_err_median_deg")]
INPUT_NAMES = {"edges": "Edges", "faces": "Faces", "depth": "Depth", "edges+faces": "Edges+Faces",
               "edges+faces+depth": "Edges+Faces+Depth"}


def _num(v: Any) -> float | None:
    return None if v is None or (isinstance(v, float) and not np.isfinite(v)) else float(v)


def _mean(vals: list[Any]) -> float | None:
    vals = [float(v) for v in vals if _num(v) is not None]
    return float(np.mean(vals)) if vals else None


def fmt(v: Any, digits: int = 2) -> str:
    v = _num(v)
    return "–" if v is None else f"{v:.{digits}f}"


def aggregate(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One entry per (block, input): every Table 1 / ℓ2 figure averaged over seeds and over the AOIs of a
    block (a block is one dataset unless AOIs share a ``group``), plus the baseline."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r.get("block") or r["dataset"], r["input"]), []).append(r)
    out = []
    for (ds, inp), rs in groups.items():
        e: dict[str, Any] = {"dataset": ds, "label": rs[0].get("block_label") or rs[0]["label"], "input": inp,
                             "seeds": len({r["seed"] for r in rs}), "aois": len({r["dataset"] for r in rs})}
        for col, task, key in TABLE1 + L2:
            e[col] = _mean([r[task].get(key) for r in rs if r.get(task)])
            e[f"baseline {col}"] = _mean([r[task].get("baseline", {}).get(key) for r in rs if r.get(task)])
        for task in TASKS:
            e[f"{task} n"] = next((r[task].get("n") for r in rs if r.get(task)), None)
        out.append(e)
    return out


def table1_markdown(entries: list[dict[str, Any]], valid: dict[str, dict[str, int]] | None = None) -> str:
    """The paper's Table 1: one block per dataset, one row per input, then the constant baseline."""
    head = ["dataset", "input"] + [c for c, _, _ in TABLE1]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for ds, block in _blocks(entries):
        label = block[0]["label"]
        if valid and ds in valid:
            label += f", {valid[ds]['train']:,} train / {valid[ds]['test']:,} test views"
        for i, e in enumerate(block):
            lines.append("| " + " | ".join([label if i == 0 else "", INPUT_NAMES.get(e["input"], e["input"])]
                                           + [fmt(e[c]) for c, _, _ in TABLE1]) + " |")
        b = block[0]
        lines.append("| | *constant baseline* | " + " | ".join(f"*{fmt(b[f'baseline {c}'])}*" for c, _, _ in TABLE1)
                     + " |")
    return "\n".join(lines) + "\n"


def l2_markdown(entries: list[dict[str, Any]]) -> str:
    """The paper's ℓ2-error table (their Table 2), for every input rather than only edges+faces."""
    head = ["dataset", "input"] + [c for c, _, _ in L2]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for _, block in _blocks(entries):
        for i, e in enumerate(block):
            lines.append("| " + " | ".join([block[0]["label"] if i == 0 else "",
                                            INPUT_NAMES.get(e["input"], e["input"])]
                                           + [fmt(e[c], 1) for c, _, _ in L2]) + " |")
    return "\n".join(lines) + "\n"


def valid_views_markdown(datasets: list[Any]) -> str:
    lines = ["| dataset | grid poses (train / mid-point) | valid train views | valid mid-point views |",
             "|---|---|---|---|"]
    for d in datasets:
        v = d.valid_views()
        lines.append(f"| {d.label} | {v['grid_train']:,} / {v['grid_test']:,} | {v['train']:,} | {v['test']:,} |")
    return "\n".join(lines) + "\n"


def block_valid_views(datasets: list[Any]) -> dict[str, dict[str, int]]:
    """Valid views per Table 1 block (the mean over its AOIs, as the paper's "number of images")."""
    per: dict[str, list[dict[str, int]]] = {}
    for d in datasets:
        per.setdefault(d.block or d.name, []).append(d.valid_views())
    return {b: {k: round(float(np.mean([v[k] for v in vs]))) for k in vs[0]} for b, vs in per.items()}


def _blocks(entries: list[dict[str, Any]]) -> list[tuple[str, list[dict[str, Any]]]]:
    order: dict[str, list[dict[str, Any]]] = {}
    for e in entries:
        order.setdefault(e["dataset"], []).append(e)
    return list(order.items())


def csv_text(entries: list[dict[str, Any]], valid: dict[str, dict[str, int]] | None = None) -> str:
    cols = ["dataset", "label", "input", "seeds", "aois", "valid_train_views", "valid_test_views"]
    cols += [c for c, _, _ in TABLE1] + [c for c, _, _ in L2] + [f"baseline {c}" for c, _, _ in TABLE1]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(cols)
    for e in entries:
        v = (valid or {}).get(e["dataset"], {})
        row = {**e, "valid_train_views": v.get("train"), "valid_test_views": v.get("test")}
        w.writerow(["" if row.get(c) is None else (f"{row[c]:.4f}" if isinstance(row[c], float) else row[c])
                    for c in cols])
    return buf.getvalue()


# -- the beyond-paper sections -----------------------------------------------------------------------------

def retrieval_markdown(res: dict[str, Any]) -> str:
    if res.get("error"):
        return f"*Not run: {res['error']}.*\n"

    parts = [f"\"Store all images and search\": nearest-neighbour retrieval over compact descriptors of the "
             f"{res['input']} lean images, answering the nearest database pose or a pose interpolated from the "
             f"k = {res['k']} best matches (a retrieved grid pose shares a mid-point pose's 2D cell only 1 time in "
             "4), beside the CNN regressor trained on the same views.\n"]
    for r in res["rows"]:
        parts.append(f"### {r['dataset']}: task {r['task']}, descriptor `{r['descriptor']}`\n")
        parts.append(retrieval.retrieval_markdown(r["metrics"], r.get("regressor")))
    return "\n".join(parts) + "\n"


def orientation_markdown(res: dict[str, Any]) -> str:
    lines = [f"Task C ({res['input']}) with the paper's hemisphere quaternion (w ≥ 0, discontinuous at yaw 180°) "
             "and with the continuous (cos, sin) target of yaw and pitch.\n",
             "| dataset | orientation target | loss weight | 2D D<1 | 2D D<3 | 4D D<1 | 4D D<3 | xy median m | "
             "yaw mean ° | yaw median ° |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        m = r["C"]
        lines.append(f"| {r['dataset']} | {r['orientation']} | {r['orientation_weight']:g} | {fmt(m.get('D<1_2d'))} "
                     f"| {fmt(m.get('D<3_2d'))} | {fmt(m.get('D<1_4d'))} | {fmt(m.get('D<3_4d'))} | "
                     f"{fmt(m.get('xy_err_median_m'), 1)} | {fmt(m.get('yaw_err_mean_deg'), 1)} | "
                     f"{fmt(m.get('yaw_err_median_deg'), 1)} |")
    return "\n".join(lines) + "\n"


def extras_markdown(extras: dict[str, Any]) -> str:
    parts = []
    if "retrieval" in extras:
        parts.append("## Retrieval baseline\n\n" + retrieval_markdown(extras["retrieval"]))
    if "orientation" in extras:
        parts.append("## Continuous orientation target versus the quaternion (task C)\n\n"
                     + orientation_markdown(extras["orientation"]))
    for key, title in (("lod_swap", "LoD1 from OSM versus LoD2 from CityGML"),
                       ("transfer", "Transfer learning: scratch versus --init from another AOI")):
        if key in extras:
            e = extras[key]
            body = (f"*Not run: {e['error']}.*\n" if e.get("error") else
                    (e.get("markdown") or f"```\n{e.get('result')}\n```\n"))
            parts.append(f"## {title}\n\n{body}")
    if extras.get("localization"):
        parts.append("## Localizing unseen views\n\n" + "\n".join(
            f"### {doc.get('label', name)} (input {doc.get('input')})\n\n"
            + localization_markdown(doc, doc.get("figure_rel")) for name, doc in extras["localization"].items()))
    if extras.get("citywide"):
        from pipeline.study.citywide import citywide_markdown

        doc = extras["citywide"]
        parts.append("## Localization over the whole sample\n\n" + citywide_markdown(doc, doc.get("figure_rel")))
    return "\n".join(parts)


# -- the study's results.md --------------------------------------------------------------------------------

def write_study(result: Any) -> None:
    """``results.md`` and ``results.csv`` of a study (``pipeline.study.runner.StudyResult``)."""
    root = Path(result.root)
    cfg = result.config
    entries = aggregate(result.rows)
    valid = block_valid_views(result.datasets)
    arch = next((r[t]["arch"] for r in result.rows for t in TASKS if r.get(t)), "?")
    lines = [f"# Study {cfg.name}\n"]
    if cfg.description:
        lines.append(cfg.description.strip() + "\n")
    lines.append(f"Tasks {', '.join(cfg.tasks)}; inputs {', '.join(cfg.inputs)}; seeds {', '.join(map(str, cfg.seeds))}"
                 f"; network {arch}. Entries are shares of the valid views evaluated (higher is better); "
                 "*constant baseline*: the mean training pose answered for every view. A and B are scored on the "
                 "views the network was fitted on (the 10 % validation views apart: metrics.json by_role.val).\n")
    lines.append("## Table 1: geo-matching (A, B) and geo-interpolation (C)\n")
    lines.append(table1_markdown(entries, valid))
    lines.append("## ℓ2 errors (position in metres, orientation in degrees)\n")
    lines.append(l2_markdown(entries))
    lines.append("## Valid views per dataset\n")
    lines.append(valid_views_markdown(result.datasets))
    extra = extras_markdown(result.extras)
    if extra:
        lines.append(extra)
    lines.append(f"\n*Study time this call: {result.seconds:.0f} s; "
                 f"{sum(1 for s in result.stages if s['reused'])} stages reused, "
                 f"{sum(1 for s in result.stages if not s['reused'])} run.*\n")
    write_text(root / "results.md", "\n".join(lines))
    write_text(root / "results.csv", csv_text(entries, valid))


# -- the demo's report.md ----------------------------------------------------------------------------------

def findings(entry: dict[str, Any]) -> list[tuple[str, bool, str]]:
    """The paper's qualitative findings, checked on one Table 1 entry: (claim, holds, figures)."""
    a1, b1 = entry.get("A 1nn"), entry.get("B 1nn")
    c1, c3 = entry.get("C 2D D<1"), entry.get("C 2D D<3")
    bc1, bc3 = entry.get("baseline C 2D D<1"), entry.get("baseline C 2D D<3")
    out = []
    if a1 is not None:
        out.append(("task A (geo-matching, true poses): 1nn ≥ 0.9", a1 >= 0.9, f"A 1nn = {fmt(a1)}"))
    if a1 is not None and b1 is not None:
        out.append(("task B (shuffled poses) far below task A: B 1nn ≤ A 1nn / 2", b1 <= a1 / 2,
                    f"B 1nn = {fmt(b1)} against A 1nn = {fmt(a1)}"))
    if c1 is not None and bc1 is not None and c3 is not None and bc3 is not None:
        out.append(("task C (geo-interpolation) well above the constant baseline: 2D D<1 at least twice the "
                    "baseline's and D<3 at least 0.1 above it", c1 >= 2 * bc1 and c1 > 0 and c3 >= bc3 + 0.1,
                    f"C 2D D<1 = {fmt(c1)}, D<3 = {fmt(c3)} against the baseline's {fmt(bc1)} and {fmt(bc3)}"))
    return out


def demo_markdown(res: Any, figs: dict[str, Path], timings: dict[str, Any], preset: str) -> str:
    """The demo's report: settings, Table 1, findings, ℓ2 errors, figures, timings."""
    entries = aggregate(res.rows)
    e = entries[0]
    ds = res.datasets[0]
    v = ds.valid_views()
    a = ds.aoi
    row = res.rows[0]
    m_a = row.get("A") or {}
    run_cfg = (read_json(Path(row["runs"]["true"]) / "config.json", missing_ok=True) or {})
    g = a["grid"]
    pitches = ", ".join(f"{p:g}" for p in g["pitch"])
    render = ds.render
    L = [f"# citygeo demo ({preset} preset)\n",
         "Camera geo-localization from city geometry alone, after Kadosh, Moses & Shamir (2019), on the Berlin "
         "LoD2 CityGML sample embedded in citygeo (`citygeo/samples/berlin_lod2_3910_5817.gml.gz`, Kreuzberg, "
         "EPSG:25833).\n",
         "## Setting\n",
         f"- AOI: {a['size'][0]:g} x {a['size'][1]:g} m centred at ({a['center'][0]:.0f}, {a['center'][1]:.0f}) "
         f"({a['crs']}), {a['counts']['buildings']} buildings within the {a['margin']:g} m margin "
         f"({a['counts']['buildings_in_aoi']} inside the AOI), {a['counts']['triangles']:,} triangles.",
         f"- Pose grid: step {g['step']:g} m, yaw every {g['yaw_step']:g}° ({g['n_yaw']} values), pitch {pitches}°, "
         f"camera {g['camera_height']:g} m above ground; mid-point test poses at the cell centres.",
         f"- Views: {v['grid_train']:,} training-grid and {v['grid_test']:,} mid-point poses; "
         f"{v['train']:,} training and {v['test']:,} mid-point views valid (≥ 8 edges, ≥ 50 % sky on the top row, "
         "outside buildings).",
         f"- Lean images: {render.get('size', ['?', '?'])[0]}x{render.get('size', ['?', '?'])[1]} px "
         f"(fov {render.get('fov_deg', '?')}°), input edges+faces; rendered with Mitsuba "
         f"({render.get('variant')}).",
         f"- Network: {run_cfg.get('arch')} ({fmt((run_cfg.get('parameters') or 0) / 1e6)} M parameters), "
         f"{run_cfg.get('epochs')} epochs, batch {run_cfg.get('batch_size')}, lr {run_cfg.get('lr')} "
         f"({run_cfg.get('schedule')}), orientation target {run_cfg.get('orientation')} "
         f"(weight {run_cfg.get('orientation_weight')}), on {run_cfg.get('device_resolved')}; one training with "
         "true poses (evaluated on the training views: task A, last epoch; on the mid-point views: task C, best "
         "epoch on the 10 % validation split) and one with poses shuffled among the views (task B).",
         ]
    if preset != "paper":
        L.append("- **Reduced from the paper**, sized for about 10 minutes on an idle 2-core CPU (the Time section "
                 "says what this run measured): the paper uses "
                 "400x400 m (and 800x800 m) AOIs at steps 20 and 10 m, 160x120 images and a ResNet-50 "
                 "(`citygeo demo --preset paper` on a GPU). The angular grid is the paper's.")
    L += ["", "## Results (the paper's Table 1 columns)\n", table1_markdown(entries, block_valid_views(res.datasets)),
          "Shares of the valid views (higher is better). B, A: geo-matching on the fitted training views (the "
          "10 % validation views are reported apart, metrics.json by_role.val; 1nn / 3nn: "
          "the true grid pose is the nearest / among the 3 nearest to the prediction); C: geo-interpolation on "
          "the mid-point views (D: Manhattan distance between the grid cells of prediction and truth).\n",
          "### Do the paper's findings hold at this scale?\n"]
    for claim, ok, figures_ in findings(e):
        L.append(f"- {'**holds**' if ok else '**does not hold at demo scale**'}: {claim} ({figures_}).")
    if not all(ok for _, ok, _ in findings(e)):
        L.append("\nWhere a finding does not hold, the figures above are what this demo measured; the demo "
                 "is not tuned until it does (a larger AOI, more epochs or the paper preset on a GPU are the "
                 "levers; see `configs/cpu_table1.toml`).")
    L += ["", "## ℓ2 errors\n", l2_markdown(entries)]
    loc = next(iter((getattr(res, "extras", None) or {}).get("localization", {}).values()), None)
    if loc:
        L += ["## Localizing unseen views\n", "Beyond the paper: where was a view taken that is not on the grid, "
              "seen by another camera or degraded like a photo's segmentation? The network above gives a first "
              "answer; render and compare refines it.\n", localization_markdown(loc, loc.get("figure_rel"))]
    if m_a.get("inference_ms_per_image") is not None:
        L.append(f"Inference: {m_a['inference_ms_per_image']:.3f} ms per image ({m_a.get('device')}).\n")
    L.append("## Figures\n")
    captions = {
        "sampling_map.png": "Sampling map: training-grid positions (green; red: no valid view) and mid-point "
                            "test positions (blue; orange: none), marker size the share of valid views.",
        "contact_sheet.png": "Contact sheet: valid lean images (edges, faces, depth) of random poses.",
        "contact_sheet_invalid.png": "Invalid views and the rule that rejected them.",
        "distinctiveness_C.png": "Distinctiveness map, task C: share of each mid-point position's views with "
                                 "2D D<1.",
        "distinctiveness_A.png": "Distinctiveness map, task A: share of each training position's views with a "
                                 "correct 1nn.",
        "curves_true_poses.png": "Learning curves, true poses (tasks A and C).",
        "curves_shuffled_poses.png": "Learning curves, shuffled poses (task B).",
    }
    for name, path in figs.items():
        rel = f"{path.parent.name}/{path.name}"
        L.append(f"### {captions.get(name, name)}\n\n[![{path.name}]({rel})]({rel})\n")
    L += time_markdown(timings.get("calls", []))
    L.append("\nA rerun of `citygeo demo` reuses every finished stage. The tables as CSV: "
             "[results.csv](results.csv); the study view: [results.md](results.md).\n")
    return "\n".join(L) + "\n"


def time_markdown(calls: list[dict[str, Any]]) -> list[str]:
    """The demo's times: every stage from the call that ran it (a rerun reuses finished stages), and the calls."""
    ran: dict[str, dict[str, Any]] = {}
    for c in calls:
        for st in c["stages"]:
            if not st["reused"] or st["stage"] not in ran:
                ran[st["stage"]] = {**st, "call": calls.index(c) + 1}
    total = sum(st["seconds"] for st in ran.values() if not st["reused"])
    machine = next((c["machine"] for c in reversed(calls) if c.get("machine")), None)
    L = ["## Time\n", f"The pipeline took {total:.0f} s of stage time in all (each stage timed in the call that "
         f"ran it; {len(calls)} call(s) of `citygeo demo` here)"
         + (f" on a machine whose float32 matmul (2048², {machine['threads']} threads) ran at "
            f"**{machine['matmul_gflops']:.0f} GFLOP/s** when the call started" if machine else "") + ":\n",
         "| stage | seconds | call | throughput |", "|---|---|---|---|"]
    for name, st in ran.items():
        rate = (f"{st['images_per_s']:.0f} training images/s" if st.get("images_per_s") else
                f"{st['views_per_s']:.0f} views/s" if st.get("views_per_s") and not st["reused"] else "")
        rate += _share(st, calls[st["call"] - 1].get("machine") if not st["reused"] else None)
        L.append(f"| {name} | {st['seconds']:.1f} | {st['call'] if not st['reused'] else 'reused'} | {rate} |")
    if any(st["reused"] for st in ran.values()):
        L.append("\nStages marked *reused* were made by a call that recorded no times here (one that was "
                 "interrupted before this record was kept); the total leaves them out.")
    L.append("\n| call | at | wall s | stages run | load average (1 min) start / end, cores | matmul GFLOP/s | |")
    L.append("|---|---|---|---|---|---|---|")
    for i, c in enumerate(calls, 1):
        load = c.get("load_average") or {}
        rate = (c.get("machine") or {}).get("matmul_gflops")
        L.append(f"| {i} | {c.get('at', '?')} | {c['seconds']:.0f} | {sum(1 for s in c['stages'] if not s['reused'])}"
                 f" | {load.get('start')} / {load.get('end')}, {load.get('cores')} | "
                 f"{'' if rate is None else f'{rate:.0f}'} | {'failed: ' + c['failed'] if c.get('failed') else ''} |")
    if any(_busy(c.get("load_average") or {}) for c in calls):
        L.append("\nA load average above the core count means other processes shared the CPU: the times are then "
                 "longer than on an idle machine.")
    return L


def _share(stage: dict[str, Any], machine: dict[str, Any] | None) -> str:
    """``" (31 GFLOP/s, 27 % of the matmul rate)"`` for a training stage whose FLOPs per image are known."""
    if not stage.get("images_per_s") or not stage.get("gflop_per_image"):
        return ""
    gflops = stage["images_per_s"] * stage["gflop_per_image"]
    peak = (machine or {}).get("matmul_gflops")
    return f" ({gflops:.0f} GFLOP/s" + (f", {100 * gflops / peak:.0f} % of the matmul rate)" if peak else ")")


def _busy(load: dict[str, Any]) -> bool:
    peak = max((v for v in (load.get("start"), load.get("end")) if v is not None), default=0.0)
    return bool(load.get("cores")) and peak > load["cores"]
