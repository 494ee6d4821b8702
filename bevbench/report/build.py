"""``bevbench report``: one sweep + one town -> tables, figures, a written summary and ``report.md``.

:func:`build_report` reads the sweep from MLflow (:mod:`bevbench.report.data`), the chosen frame and route
from the dataset, loads each child's checkpoint to run the inference grid and to time it
(:mod:`~bevbench.report.inference`), writes everything into ``reports/<sweep id>/<town>/`` (or ``out``) and logs
that folder onto the sweep's parent run under ``report/<town>/``. The pieces live beside it: tables and their
renderers (:mod:`~bevbench.report.tables`), figures, the route map (:mod:`~bevbench.report.maps`), the summary
(:mod:`~bevbench.report.summary`), ``report.md`` / ``report.json`` (:mod:`~bevbench.report.document`) and
what a build produced (:class:`~bevbench.report.result.ReportResult`, importable from here too).

Outputs (file names are stable; tests and docs rely on them)::

    iou.md | iou.tex | iou.csv            per-channel IoU per model (paper Tables 2/3), mean ± 95% CI with seeds,
                                          the study's rows and ours minus the study's (Δ), the vision gain per
                                          channel (IoU minus blind IoU; the blind IoU in the CSV) and the weights
    iou_valthr.md | .tex | .csv           the same at the validation-selected thresholds (runs that carry them)
    frame.md | frame.tex | frame.csv      IoU of each model on the chosen frame (paper Table 1; default: a T-junction)
    segments.md | segments.csv            IoU per segment type (straight / turn / junction) per model
    efficiency.md | efficiency.csv        parameters, frames/s at batch 1 (once per architecture), mean IoU
    inference_grid.png                    inputs, ground truth, each prediction and its blind prediction (Figures 5/6)
    loss_curves.png                       train / val loss per epoch (training-section figure)
    route_iou.png                         IoU along the route, the best run of each model, with the town map (Figures 2b/7)
    segment_iou.png | speed_accuracy.png  beyond the paper
    iou_threshold.png                     IoU against the threshold per channel, fixed and selected ones marked
    summary.md                            which model wins where, generated from the numbers
    (report.md "Findings")                F0 (the models use their cameras) and the study's claims F1-F7 checked on
                                          the sweep (bevbench.report.findings)
    report.json                           the key numbers (machine-readable)
    report.md                             everything above tied together, figures inline
"""
from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Sequence

import matplotlib

matplotlib.use("Agg")  # files only, never a window (before pyplot is imported by .figures)
import pandas as pd  # noqa: E402

from bevbench.data import format as fmt  # noqa: E402
from bevbench.errors import BevbenchError  # noqa: E402
from bevbench.report import figures as F  # noqa: E402
from bevbench.report import reference  # noqa: E402
from bevbench.report import tables as T  # noqa: E402
from bevbench.report import thresholds as TH  # noqa: E402
from bevbench.report.data import Sweep, load_sweep, metric_history, per_frame, threshold_curves  # noqa: E402
from bevbench.report import vision as V  # noqa: E402
from bevbench.report.document import json_default, report_json, report_md  # noqa: E402
from bevbench.report.findings import scorecard  # noqa: E402
from bevbench.report.frames import pick_frame  # noqa: E402
from bevbench.report.inference import load_models, measure_speed, run_inference  # noqa: E402
from bevbench.report.maps import route_path, town_map  # noqa: E402
from bevbench.report.result import ReportResult  # noqa: E402
from bevbench.report.summary import default_route_models, summary_text  # noqa: E402

#: Keys of a sweep parent run (params or tags) that may name its dataset folder.
DATA_KEYS = ("data", "data_dir", "dataset", "bevbench.data", "loader.data_dir")


# ----------------------------------------------------------------------------------------------- helpers
def _write(result: ReportResult, name: str, text: str) -> Path:
    path = result.out_dir / name
    fmt.atomic_write_text(path, text)
    result.files.append(path)
    return path


def _write_table(result: ReportResult, stem: str, table: pd.DataFrame, caption: str, digits: dict[str, int] | None = None, tex: bool = True,
                 note: str = "") -> None:
    result.tables[stem] = table
    _write(result, f"{stem}.md", T.to_markdown(table, digits=digits) + (f"\n{note}\n" if note else ""))
    _write(result, f"{stem}.csv", T.to_csv(table))
    if tex:
        _write(result, f"{stem}.tex", T.to_latex(table, digits=digits, caption=caption, label=f"tab:{stem}-{result.town.lower()}"))


def _save_fig(result: ReportResult, name: str, fig) -> Path:
    path = F.save_png(fig, result.out_dir / name)
    result.files.append(path)
    return path


def find_data_dir(sweep: Sweep, data_dir: str | Path | None) -> Path | None:
    """The dataset folder: ``data_dir`` if given (must hold ``dataset.json``), else one named by the sweep's
    parent run (params / tags in :data:`DATA_KEYS`) or its children's ``params.data``, if it still exists."""
    if data_dir:
        fmt.read_manifest(data_dir)  # a wrong --data is the user's error, named
        return Path(data_dir)
    candidates = [sweep.parent_params.get(k) or sweep.parent_tags.get(k) for k in DATA_KEYS]
    for k in DATA_KEYS:
        col = f"params.{k}"
        if col in sweep.runs.columns:
            candidates += sweep.runs[col].dropna().tolist()
    for c in candidates:
        if c and (Path(c) / fmt.MANIFEST).is_file():
            return Path(c)
    return None



def _device() -> str:
    """The device the report's timing ran on (the networks are loaded on the CPU)."""
    import platform

    return f"cpu ({platform.processor() or platform.machine()})"


# ----------------------------------------------------------------------------------------------- main
def build_report(
    town: str,
    sweep_id: str | None = None,
    out: str | Path | None = None,
    data_dir: str | Path | None = None,
    frame: int | None = None,
    route: int | None = None,
    models: Sequence[str] | None = None,
    tracking_uri: str | None = None,
    speed_frames: int = 5,
    log_to_mlflow: bool = True,
    progress: bool = False,
) -> ReportResult:
    """Write the report of one sweep on one town (``Town01`` = validation route, ``Town02`` = test routes).

    ``models`` restricts the loss-curve and route figures (default: loss curves of all models, route figure
    of the best run of each model, e.g. the best CVT against the best UNet, by mean IoU). ``route`` / ``frame``
    default to a junction frame, a T-junction where the ground truth shows one (:mod:`bevbench.report.frames`). ``data_dir`` is needed for the inference grid, the
    timing and the route map; without it (and none recorded on the sweep) those are skipped with a note.
    Returns the :class:`ReportResult`; raises :class:`BevbenchError` for an unknown sweep, town, route or frame.
    """
    sweep = load_sweep(sweep_id, tracking_uri)
    runs = sweep.runs
    metric_cols = [f"metrics.{town}/iou_{k}" for k in T.IOU_COLUMNS.values()]
    if not any(c in runs.columns and runs[c].notna().any() for c in metric_cols):
        splits = sorted({c[len("metrics."):].split("/")[0] for c in runs.columns if c.startswith("metrics.") and c.endswith("/iou_road")})
        raise BevbenchError(f"no {town}/iou_* metrics in sweep {sweep.parent_id}; evaluated splits: {', '.join(splits) or 'none'}", field="--town")
    labels = sweep.labels
    if models:
        unknown = [m for m in models if m not in labels]
        if unknown:
            raise BevbenchError(f"models {unknown} not in the sweep; it has {', '.join(labels)}", field="--models")
    out_dir = Path(out) if out else Path("reports") / sweep.parent_id / town
    out_dir.mkdir(parents=True, exist_ok=True)
    result = ReportResult(out_dir=out_dir, sweep=sweep, town=town)
    tmp = tempfile.TemporaryDirectory(prefix="bevbench-report-")  # downloaded tables and checkpoints; removed at the end
    cache = Path(tmp.name)
    steps = ["tables", "loss curves", "per-frame", "thresholds", "models", "figures", "report"]

    from rich.progress import Progress

    with Progress(disable=not progress, transient=True) as bar:
        task = bar.add_task(f"report {town}", total=len(steps))

        def step(name: str) -> None:
            bar.update(task, advance=1, description=f"report {town}: {name}")

        # --- Tables 2/3
        iou = T.iou_table(runs, town)
        seeds = int(runs.groupby("label")["seed"].nunique().max())
        ci_note = f"mean ± 95% CI (t-distribution) over {seeds} seeds" if seeds > 1 else "one seed per model"
        ref = f"; rows (study): the study's {reference.TABLES[town]}, Δ = ours minus the study's" if town in reference.TABLES else ""
        result.fixed_threshold = TH.fixed_threshold(runs)
        families = runs.groupby("label")["model"].first().astype(str).to_dict()  # label -> its model name
        vg = ("; vision gain: IoU minus the IoU with every camera image the weights' mean image (the route raster kept); "
              "Weights: the backbone's starting weights")
        shown = V.with_vision(reference.with_reference(iou, town), runs, town)
        _write_table(result, "iou", shown, f"IoU per channel on {town} at threshold {result.fixed_threshold:g} ({ci_note}){ref}{vg}")
        if not V.has_blind(runs, town):
            result.notes.append(f"no {town}/blind/iou_* metrics (runs evaluated before the blind baseline): vision gains blank, F0 not checked")
        valthr = TH.valthr_table(runs, town)
        if valthr is not None:
            _write_table(result, "iou_valthr", V.with_vision(valthr, runs, town, TH.SUFFIX),
                         f"IoU per channel on {town} at the thresholds selected on the validation route ({ci_note}); "
                         f"thr: the selected threshold, gain: over {result.fixed_threshold:g}{vg}")
        else:
            result.notes.append(f"no {town}/iou_*_valthr metrics (runs evaluated before threshold selection): no val-selected IoU table")
        step("tables")

        # --- loss curves
        curve_models = list(models) if models else labels
        histories, losses = {}, {}
        for label in curve_models:
            run = runs[runs["label"] == label].sort_values("seed").iloc[0]
            histories[label] = {s: metric_history(sweep, run["run_id"], f"{s}/loss") for s in ("train", "val")}
            histories[label]["train_step"] = metric_history(sweep, run["run_id"], "train/loss_step")
            losses[label] = run["loss"]
        if any(len(h["train"]) or len(h["val"]) for h in histories.values()):
            _save_fig(result, "loss_curves.png", F.loss_curves(histories, losses))
        else:
            result.notes.append("no train/loss or val/loss history logged; loss curves skipped")
        step("loss curves")

        # --- per-frame tables
        pf = per_frame(sweep, town, cache / "per_frame")
        missing = sorted(set(labels) - set(pf["label"]) if len(pf) else set(labels))
        if missing:
            result.notes.append(f"no per-frame IoU artifact for {', '.join(missing)} on {town}")
        data = find_data_dir(sweep, data_dir)
        if data is None:
            result.notes.append("no dataset folder (--data) given or recorded on the sweep: inference grid, timing and route map skipped")
        seg = eff = None
        if len(pf):
            pf = pf[pf["town"] == town] if "town" in pf.columns and (pf["town"] == town).any() else pf
            result.route, result.frame, result.frame_reason = pick_frame(pf, route, frame, town, data)
            _write_table(result, "frame", T.frame_table(pf, result.route, result.frame), f"IoU per channel on {town} route {result.route:02d}, frame {result.frame}")
            seg = T.segment_table(pf)
            _write_table(result, "segments", seg, f"IoU per segment type on {town}", tex=False)
        result.findings = scorecard(runs, pf if len(pf) else None, town)
        step("per-frame")

        # --- IoU against the threshold
        curves = threshold_curves(sweep, town, cache / "thresholds")
        if len(curves):
            title = f"{town}: dataset-level IoU against the threshold (mean over seeds)"
            _save_fig(result, "iou_threshold.png", F.iou_threshold(TH.curve_means(curves), TH.selected_thresholds(runs), result.fixed_threshold, title))
        else:
            result.notes.append(f"no eval/{town}/iou_vs_threshold.csv artifact on any run: IoU-against-threshold figure skipped")
        step("thresholds")

        # --- checkpoints: inference grid and speed
        loaded = {}
        if data is not None and result.route is not None:
            loaded = load_models(sweep, runs, cache / "ckpt", result.notes)
        if loaded:
            inf = run_inference(loaded, data, town, result.route, result.frame)
            title = f"{town} route {result.route:02d}, frame {result.frame}"
            _save_fig(result, "inference_grid.png", F.inference_grid(
                inf["images"], inf["cameras"], inf["trajectory"], inf["gt"], inf["preds"], inf["ious"], title, channels=inf["channels"],
                pred_channels=inf["pred_channels"], blind_preds=inf["blind_preds"], blind_ious=inf["blind_ious"], blind_images=inf["blind_images"]))
            speed = measure_speed(loaded, data, town, result.route, speed_frames)
            result.timing = speed.describe(_device())
            eff = T.efficiency_table(iou, speed.params, speed.fps, speed.architecture)
            for key, value in (("batch", speed.batch), ("threads", speed.threads), ("rounds", speed.rounds), ("frames", speed.frames)):
                eff[f"timing {key}"] = value  # in the CSV; shown in the note
            _write_table(result, "efficiency", eff, f"Parameters and frames/s at batch 1 beside mean IoU on {town}", digits={"Params (M)": 2, "Frames/s": 1},
                         tex=False, note=f"Frames/s timed at {result.timing}.")
            result.tables["inference_iou"] = pd.DataFrame(inf["ious"]).T
            result.tables["inference_blind_iou"] = pd.DataFrame(inf["blind_ious"]).T
        step("models")

        # --- figures from per-frame IoU
        if len(pf):
            rpf = pf[pf["route"] == result.route].copy()
            path = route_path(data, town, result.route)
            if path is not None:
                rpf = rpf.merge(path[["frame", "s_m"]], on="frame", how="left")
            route_models = list(models) if models else default_route_models(iou, families)
            _save_fig(result, "route_iou.png", F.route_iou(rpf, route_models, town_map(town, data, path, result.notes) if data is not None else None, path, f"{town} route {result.route:02d}: {' vs '.join(route_models)}"))
            _save_fig(result, "segment_iou.png", F.segment_bars(seg))
        if eff is not None:
            import torch

            n = torch.get_num_threads()
            _save_fig(result, "speed_accuracy.png", F.speed_accuracy(eff, device=f"{_device()}, {n} thread{'s' if n != 1 else ''}", families=families))
        step("figures")

        # --- summary, json, report.md
        f0 = next((f.fixed.verdict for f in result.findings if f.id == "F0"), None)
        result.summary = summary_text(town, iou, seg, eff, families, result.tables["iou"], f0)
        _write(result, "summary.md", result.summary)
        _write(result, "report.json", json.dumps(report_json(result, iou, eff, ci_note), indent=2, sort_keys=True, default=json_default) + "\n")
        _write(result, "report.md", report_md(result, ci_note))
        step("report")

    if log_to_mlflow:
        sweep.client().log_artifacts(sweep.parent_id, str(out_dir), artifact_path=f"report/{town}")
    tmp.cleanup()
    return result
