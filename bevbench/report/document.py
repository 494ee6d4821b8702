"""The report's two tying documents: ``report.md`` (tables and figures inline, and the Findings scorecard of
:mod:`bevbench.report.findings` rendered by :func:`findings_markdown`) and ``report.json`` (the key numbers,
machine-readable), from a :class:`bevbench.report.result.ReportResult`."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from bevbench.report import findings as FD
from bevbench.report import reference
from bevbench.report import tables as T
from bevbench.report import vision as V
from bevbench.report.result import ReportResult
from bevbench.report.robustness import report_section

#: report.md lists every comparison of a finding up to this many, else only the telling ones.
MAX_LISTED = 8


def json_default(obj: Any) -> Any:
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(type(obj))


def nan_to_none(v: Any) -> Any:
    return None if isinstance(v, float) and math.isnan(v) else v


def _value(v: Any) -> Any:
    """A table cell for JSON: text as it is, a number as a float (None for NaN)."""
    return v if isinstance(v, str) else nan_to_none(float(v))


def report_json(result: ReportResult, iou: pd.DataFrame, eff: pd.DataFrame | None, ci_note: str) -> dict[str, Any]:
    return {
        "sweep": result.sweep.parent_id,
        "sweep_name": result.sweep.parent_name,
        "town": result.town,
        "route": result.route,
        "frame": result.frame,
        "ci": ci_note,
        "iou": {m: {k: nan_to_none(float(v)) for k, v in row.items()} for m, row in iou.iterrows()},
        "efficiency": None if eff is None else {m: {k: _value(v) for k, v in row.items()} for m, row in eff.iterrows()},
        "timing": result.timing or None,
        "vision": V.gains_json(result.tables["iou"]) if "iou" in result.tables else None,
        "vision_valthr": V.gains_json(result.tables["iou_valthr"]) if "iou_valthr" in result.tables else None,
        "weights": _weights(result.tables.get("iou")),
        "frame_reason": result.frame_reason or None,
        "fixed_threshold": result.fixed_threshold,
        "iou_valthr": _numbers(result.tables.get("iou_valthr")),
        "reference": _reference_json(result.town, iou),
        "findings": FD.to_json(result.findings),
        "files": sorted(p.name for p in result.files),
        "notes": result.notes,
    }


def _numbers(table: pd.DataFrame | None) -> dict[str, dict[str, float | str | None]] | None:
    if table is None:
        return None
    cols = [c for c in table.columns if c != reference.SOURCE_COLUMN]
    return {m: {k: _value(row[k]) for k in cols} for m, row in table.iterrows()}


def _weights(table: pd.DataFrame | None) -> dict[str, str] | None:
    """label -> the weights its runs started from (the ``Weights`` column of our rows)."""
    if table is None or "Weights" not in table.columns:
        return None
    ours = table[table[reference.SOURCE_COLUMN] != "study"] if reference.SOURCE_COLUMN in table.columns else table
    return {str(m): str(w) for m, w in ours["Weights"].items()}


def _reference_json(town: str, iou: pd.DataFrame) -> dict[str, Any] | None:
    """The study's values of ``town`` (by heading) and our deltas per model, or None when it has no table."""
    if town not in reference.TABLES:
        return None
    study = {m: {h: reference.study_value(town, m, k) for h, k in T.IOU_COLUMNS.items()} for m in reference.IOU[town]}
    delta = {m: {h: nan_to_none(float(iou.at[m, h] - study[m][h])) for h in T.IOU_COLUMNS} for m in iou.index if m in study}
    return {"source": reference.SOURCE, "table": reference.TABLES[town], "iou": study, "delta": delta}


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
        f"Dataset-level IoU (intersections and unions summed over every frame) at the fixed threshold {result.fixed_threshold:g}, "
        "like the paper's Tables 2 and 3. "
        + (f"Rows in italics marked (study) are the study's own {reference.TABLES[t]}; `<channel> Δ` is our value minus "
           "the study's for the same model (blank where the study has no such model). " if t in reference.TABLES else
           f"The study reports no values for {t}. ")
        + _extra_channels_note(result.tables["iou"])
        + _VISION_NOTE
        + "Also as [LaTeX](iou.tex) and [CSV](iou.csv) (with the blind IoU per channel).",
        "",
        T.to_markdown(result.tables["iou"]),
    ]
    if "iou_valthr" in result.tables:
        parts += [
            "### IoU at the validation-selected thresholds",
            "",
            "The same IoU with one threshold per channel and model, selected on the validation route (Town01 route 00) "
            f"by the evaluation; `thr` is the selected threshold (mean over seeds), `gain` the IoU gained over {result.fixed_threshold:g}. "
            + ("On Town01 the thresholds were selected on these same frames, so this is an optimistic figure. " if t == "Town01" else "")
            + f"The headline stays the fixed {result.fixed_threshold:g}. [LaTeX](iou_valthr.tex), [CSV](iou_valthr.csv).",
            "",
            T.to_markdown(result.tables["iou_valthr"]),
        ]
    if "iou_threshold.png" in names:
        parts += [
            "![IoU against the threshold](iou_threshold.png)",
            "",
            f"Dataset-level IoU on {t} at every threshold of the evaluation's grid; dashed: the fixed {result.fixed_threshold:g}, "
            "diamonds: each model's validation-selected threshold.",
            "",
        ]
    if result.findings:
        parts.append(findings_markdown(result.findings, result.fixed_threshold))
    if "frame" in result.tables:
        parts += [
            f"## One frame: route {result.route:02d}, frame {result.frame}",
            "",
            (f"The frame: {result.frame_reason} (`--route` / `--frame` choose another). " if result.frame_reason else "")
            + "Per-frame IoU from the evaluation (like the paper's Table 1); empty cells are channels absent from both "
            "target and prediction. [LaTeX](frame.tex), [CSV](frame.csv).",
            "",
            T.to_markdown(result.tables["frame"]),
        ]
    if "inference_grid.png" in names:
        parts += ["### Inputs, ground truth and predictions", "",
                  "Each model's prediction on the frame (middle row) and, below it, its prediction on the blind input: every camera "
                  "image replaced by the mean image of the model's normalisation (shown in the first panel, from the model's own "
                  "mean and std), the route raster kept; gain = IoU minus blind IoU on this frame.", "",
                  "![inference grid](inference_grid.png)", ""]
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
            f"Frames/s measured by the report on this machine: {result.timing or 'batch 1'}. Children of one architecture "
            "(`Architecture`) share one measurement, so a difference between them is never timing noise.",
            "",
            T.to_markdown(result.tables["efficiency"], digits={"Params (M)": 2, "Frames/s": 1}),
        ]
        if "speed_accuracy.png" in names:
            parts += ["![speed against accuracy](speed_accuracy.png)", ""]
    parts += report_section(result.out_dir)  # written by `bevbench robustness` into the same folder, if it ran
    if result.notes:
        parts += ["## Notes", ""] + [f"- {n}" for n in result.notes] + [""]
    return "\n".join(parts) + "\n"


_VISION_NOTE = ("`<channel> vision gain` is the IoU minus the IoU of the blind pass (every camera image the mean image of the "
                "model's normalisation, the route raster kept; blank for runs evaluated before it): near 0 the model draws its BEV "
                "from the route raster, not from its cameras (F0). `Weights`: the backbone and the weights it started from. ")


def _extra_channels_note(iou: pd.DataFrame) -> str:
    """A sentence on the optional channels' columns (Vehicle, Pedestrian) when the table has them, else ''."""
    extra = [h for h in T.EXTRA_IOU_COLUMNS if h in iou.columns]
    if not extra:
        return ""
    return (f"{' and '.join(extra)}: the optional dynamic BEV channel{'s' if len(extra) > 1 else ''} (`bev.channels`), for the runs "
            "that trained them (`–` elsewhere; the study has no such channels). ")


# ----------------------------------------------------------------------------------------------- findings
def _verdict_cell(outcome: FD.Outcome | None, bold: bool = False) -> str:
    if outcome is None:
        return "thresholds absent"
    if outcome.verdict == FD.NOT_CHECKED:
        return "–"
    return f"**{outcome.verdict}**" if bold else outcome.verdict


def findings_markdown(findings: list[FD.Finding], fixed_threshold: float = 0.5) -> str:
    """The ``## Findings`` section: the scorecard table, then the comparisons behind each verdict."""
    lines = [
        "## Findings",
        "",
        "F0, whether the models use their cameras, then the study's claims F1-F7 about its two architectures, checked on "
        "this sweep. A comparison holds or fails on the means; where a model has "
        "several seeds and the two 95% intervals overlap it is *overlap*. A finding is reproduced when every "
        "comparison holds, not reproduced when one fails, inconclusive when none fails but some overlap; "
        "`–` where the sweep lacks the numbers. \"The study\" is the same check on the study's own tables. "
        "The rules of each finding are in docs/report.md.",
        "",
        f"| | Claim | The study | at {fixed_threshold:g} | at val-selected thresholds |",
        "|:---|:---|:---|:---|:---|",
    ]
    for f in findings:
        study = f"{f.study_says}: {f.study.verdict}" if f.study.verdict != FD.NOT_CHECKED else f.study_says
        lines.append(f"| {f.id} | {f.claim} | {study} | {_verdict_cell(f.fixed, bold=True)} | {_verdict_cell(f.valthr)} |")
    if all(f.valthr is None for f in findings):
        lines += ["", "The runs carry no `_valthr` IoU (evaluated before threshold selection): thresholds absent."]
    lines += ["", "### The numbers behind each verdict", "",
              f"Comparisons as `A (mean ± 95% half-width) > B`; with more than {MAX_LISTED} only those that do not hold and "
              "the closest that do are listed (all of them are in report.json).", ""]
    for f in findings:
        lines.append(f"**{f.id}** {f.claim}.")
        lines.append("")
        for name, outcome in ((f"at {fixed_threshold:g}", f.fixed), ("at val-selected thresholds", f.valthr), ("on the study's numbers", f.study)):
            if outcome is None:
                continue
            lines.append(f"- {name}: **{outcome.verdict}** ({outcome.tally()})")
            if outcome is f.study:
                continue  # the study's numbers are in the IoU table
            lines += [f"  - {c.text()}" for c in _listed(outcome.checks)]
            if outcome.checks:
                lines += [f"  - note: {n}" for n in outcome.notes]
        lines.append("")
    return "\n".join(lines) + "\n"


def _listed(checks: list[FD.Check]) -> list[FD.Check]:
    """All ``checks`` when few, else those that do not hold and the two closest that do (in their order)."""
    if len(checks) <= MAX_LISTED:
        return checks
    keep = {id(c) for c in checks if c.outcome != FD.HOLDS}
    keep |= {id(c) for c in sorted((c for c in checks if c.outcome == FD.HOLDS), key=lambda c: c.margin)[:2]}
    return [c for c in checks if id(c) in keep]
