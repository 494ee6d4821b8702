"""IoU at the thresholds selected on the validation route, beside the fixed-threshold headline.

``bevbench evaluate`` selects one threshold per channel on the validation route (Town01 route 00) and logs,
per evaluated split: metrics ``<split>/iou_<ch>_valthr`` (IoU at the selected thresholds), params
``eval.threshold_<ch>`` (the thresholds) and the artifact ``eval/<split>/iou_vs_threshold.csv`` (IoU at every
threshold of a fixed grid, read by :func:`bevbench.report.data.threshold_curves`). Runs evaluated before that
carry none of these; then :func:`valthr_table` is None and the report leaves the section out.
"""
from __future__ import annotations

import math

import pandas as pd

from bevbench.report.tables import EXTRA_IOU_COLUMNS, IOU_COLUMNS, iou_headings, iou_table, order_models

SUFFIX = "_valthr"
#: Param of a run holding the threshold selected for a channel key.
THRESHOLD_PARAM = "params.eval.threshold_{key}"
FIXED_PARAM = "params.train.threshold"


def fixed_threshold(runs: pd.DataFrame) -> float:
    """The fixed threshold of the headline IoU: the runs' ``train.threshold`` (the most common value), else 0.5."""
    if FIXED_PARAM in runs.columns:
        vals = pd.to_numeric(runs[FIXED_PARAM], errors="coerce").dropna()
        if len(vals):
            return float(vals.mode().iloc[0])
    return 0.5


def selected_thresholds(runs: pd.DataFrame) -> pd.DataFrame:
    """Mean selected threshold per model label (rows, paper order) and channel key (columns road, lane, route,
    and vehicle / pedestrian where some run carries their param); NaN where a run lacks the param."""
    out = pd.DataFrame(index=pd.Index(order_models(runs["label"]), name="model"))
    keys = list(IOU_COLUMNS.values()) + [k for k in EXTRA_IOU_COLUMNS.values() if THRESHOLD_PARAM.format(key=k) in runs.columns]
    for key in keys:
        col = THRESHOLD_PARAM.format(key=key)
        vals = pd.to_numeric(runs[col], errors="coerce") if col in runs.columns else pd.Series(math.nan, index=runs.index)
        out[key] = vals.groupby(runs["label"]).mean().reindex(out.index)
    return out


def has_valthr(runs: pd.DataFrame, split: str) -> bool:
    """True when some run carries ``<split>/iou_<ch>_valthr``."""
    cols = [f"metrics.{split}/iou_{k}{SUFFIX}" for k in IOU_COLUMNS.values()]
    return any(c in runs.columns and runs[c].notna().any() for c in cols)


def valthr_table(runs: pd.DataFrame, split: str) -> pd.DataFrame | None:
    """IoU per channel on ``split`` at the validation-selected thresholds (mean ± 95% CI over seeds, like
    :func:`bevbench.report.tables.iou_table`), the mean selected threshold ``<Heading> thr`` and the gain over
    the fixed threshold ``<Heading> gain`` (``_valthr`` minus fixed IoU); None when no run carries the metrics."""
    if not has_valthr(runs, split):
        return None
    table = iou_table(runs, split, suffix=SUFFIX)
    fixed = iou_table(runs, split)
    thr = selected_thresholds(runs)
    headings = iou_headings(table)
    for heading, key in headings.items():
        table[f"{heading} thr"] = thr[key].reindex(table.index) if key in thr.columns else math.nan
    for heading in headings:
        table[f"{heading} gain"] = table[heading] - (fixed[heading].reindex(table.index) if heading in fixed.columns else math.nan)
    return table


def curve_means(curves: pd.DataFrame) -> pd.DataFrame:
    """IoU against threshold per model label: the mean over seeds at each threshold (columns label, threshold,
    road, lane, route, and vehicle / pedestrian when some run has them), from
    :func:`bevbench.report.data.threshold_curves`."""
    keys = list(IOU_COLUMNS.values()) + [k for k in EXTRA_IOU_COLUMNS.values() if k in curves.columns and curves[k].notna().any()]
    if curves.empty:
        return pd.DataFrame(columns=["label", "threshold", *keys])
    c = curves.assign(threshold=curves["threshold"].round(6))
    return c.groupby(["label", "threshold"])[keys].mean().reset_index()
