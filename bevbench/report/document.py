"""The report's two tying documents: ``report.md`` (tables and figures inline) and ``report.json`` (the key
numbers, machine-readable), from a :class:`bevbench.report.build.ReportResult`."""
from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from bevbench.report import tables as T

if TYPE_CHECKING:
    from bevbench.report.build import ReportResult


def json_default(obj: Any) -> Any:
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(type(obj))


def nan_to_none(v: Any) -> Any:
    return None if isinstance(v, float) and math.isnan(v) else v


def report_json(result: ReportResult, iou: pd.DataFrame, eff: pd.DataFrame | None, ci_note: str) -> dict[str, Any]:
    return {
        "sweep": result.sweep.parent_id,
        "sweep_name": result.sweep.parent_name,
        "town": result.town,
        "route": result.route,
        "frame": result.frame,
        "ci": ci_note,
        "iou": {m: {k: nan_to_none(float(v)) for k, v in row.items()} for m, row in iou.iterrows()},
        "efficiency": None if eff is None else {m: {k: nan_to_none(float(v)) for k, v in row.items()} for m, row in eff.iterrows()},
        "files": sorted(p.name for p in result.files),
        "notes": result.notes,
    }


def report_md(result: ReportResult, ci_note: str) -> str:
    """``report.md``: the tables inline (Markdown) and the figures inline (relative links)."""
    names = {p.name for p in result.files}
    t = result.town
    parts = [
        f"# bevbench report: {t}",
        "",
        f"Sweep `{result.sweep.parent_name}` (parent run `{result.sweep.parent_id}`), tracking URI `{result.sweep.uri}`. "
        f"{'Validation route of Town01' if t == 'Town01' else 'Test routes of Town02' if t == 'Town02' else t}. "
        "IoU is a fraction in [0, 1]; the best value of each column is bold.",
        "",
        result.summary,
        f"## IoU per channel ({ci_note})",
        "",
        "Dataset-level IoU (intersections and unions summed over every frame), like the paper's Tables 2 and 3. "
        "Also as [LaTeX](iou.tex) and [CSV](iou.csv).",
        "",
        T.to_markdown(result.tables["iou"]),
    ]
    if "frame" in result.tables:
        parts += [
            f"## One frame: route {result.route:02d}, frame {result.frame}",
            "",
            "Per-frame IoU from the evaluation (like the paper's Table 1); empty cells are channels absent from both "
            "target and prediction. [LaTeX](frame.tex), [CSV](frame.csv).",
            "",
            T.to_markdown(result.tables["frame"]),
        ]
    if "inference_grid.png" in names:
        parts += ["### Inputs, ground truth and predictions", "", "![inference grid](inference_grid.png)", ""]
    if "loss_curves.png" in names:
        parts += ["## Training", "", "![loss curves](loss_curves.png)", ""]
    if "route_iou.png" in names:
        parts += [
            f"## IoU along route {result.route:02d}",
            "",
            "Per-frame IoU along the route, the background coloured by segment type; the map shows the route in the same colours.",
            "",
            "![IoU along the route](route_iou.png)",
            "",
        ]
    if "segments" in result.tables:
        seg = result.tables["segments"]
        cols = [c for c in seg.columns if c.endswith(" mean")]
        parts += [
            "## IoU per segment type",
            "",
            "Mean per-frame IoU per segment type (all channels in [segments.csv](segments.csv)).",
            "",
            T.to_markdown(seg, columns=cols),
        ]
        if "segment_iou.png" in names:
            parts += ["![IoU per segment type](segment_iou.png)", ""]
    if "efficiency" in result.tables:
        parts += [
            "## Size and speed",
            "",
            "Frames/s measured by the report at batch 1 on this machine (model forward only, median of a few frames).",
            "",
            T.to_markdown(result.tables["efficiency"], digits={"Params (M)": 2, "Frames/s": 1}),
        ]
        if "speed_accuracy.png" in names:
            parts += ["![speed against accuracy](speed_accuracy.png)", ""]
    if result.notes:
        parts += ["## Notes", ""] + [f"- {n}" for n in result.notes] + [""]
    return "\n".join(parts) + "\n"
