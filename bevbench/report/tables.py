"""Tables of a sweep report: per-channel IoU (paper Tables 2/3), one frame (Table 1), segment types, speed.

Every table is a plain :class:`pandas.DataFrame` with one row per model label (``cvt-focal-3cam`` ...) in
:data:`MODEL_ORDER`; the renderers turn it into Markdown, LaTeX (booktabs) or CSV with the best value of each
column in bold. IoU values are fractions in [0, 1]. With several seeds per model a cell is the mean over
seeds with its 95% confidence interval from the t-distribution (``mean ± half-width``).

Helper columns are never displayed: ``<col> ci``, ``<col> n``, ``<col> frames`` and ``source``. Rows whose
``source`` is ``study`` (the study's own values, :mod:`bevbench.report.reference`) are shown with the label in
italics and never bold; columns ``<col> Δ`` / ``<col> gain`` (differences) are signed and blank where undefined; ``<col> thr``
(thresholds) have two digits; neither is ever bold.
"""
from __future__ import annotations

import math
from typing import Iterable, Sequence

import numpy as np
import pandas as pd

from bevbench.data.format import SEGMENTS

#: The six models of the study in the paper's table order.
MODEL_ORDER = ("cvt-focal-3cam", "cvt-l1-3cam", "cvt-focal-4cam", "cvt-l1-4cam", "unet-focal-4cam", "unet-l1-4cam")
#: Table columns (paper headings) -> channel key of the metrics (``{split}/iou_<key>``): the study's three.
IOU_COLUMNS = {"Road": "road", "Trajectory": "route", "Lane": "lane"}
#: The optional BEV channels' columns (``bev.channels``), shown after the study's three wherever runs carry them.
EXTRA_IOU_COLUMNS = {"Vehicle": "vehicle", "Pedestrian": "pedestrian"}


def iou_columns(frame: pd.DataFrame | None = None, template: str = "iou_{key}") -> dict[str, str]:
    """Headings -> channel keys of a table: the study's three (:data:`IOU_COLUMNS`), then each optional channel
    (:data:`EXTRA_IOU_COLUMNS`) whose column ``template.format(key=...)`` exists in ``frame`` with a value."""
    out = dict(IOU_COLUMNS)
    if frame is not None:
        for heading, key in EXTRA_IOU_COLUMNS.items():
            col = template.format(key=key)
            if col in frame.columns and frame[col].notna().any():
                out[heading] = key
    return out


def iou_headings(table: pd.DataFrame) -> dict[str, str]:
    """Headings -> keys of the IoU columns a built table has (the study's three, then any optional one present)."""
    return {h: k for h, k in {**IOU_COLUMNS, **EXTRA_IOU_COLUMNS}.items() if h in table.columns}
#: Column suffixes of differences: shown signed, blank where undefined, never bold.
SIGNED = (" Δ", " gain")


def model_sort_key(label: str) -> tuple[int, str]:
    """Sort key putting the paper's six models first, in paper order, then anything else alphabetically."""
    return (MODEL_ORDER.index(label), label) if label in MODEL_ORDER else (len(MODEL_ORDER), label)


def order_models(labels: Iterable[str]) -> list[str]:
    """Unique model labels in paper order."""
    return sorted(set(labels), key=model_sort_key)


def mean_ci(values: Sequence[float], confidence: float = 0.95) -> tuple[float, float, int]:
    """Mean, half-width of the two-sided t confidence interval, and the count of the finite ``values``.

    One value gives a half-width of NaN (no interval); no value gives (NaN, NaN, 0).
    """
    from scipy import stats

    arr = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=np.float64)
    n = int(arr.size)
    if n == 0:
        return math.nan, math.nan, 0
    mean = float(arr.mean())
    if n == 1:
        return mean, math.nan, 1
    sem = float(arr.std(ddof=1)) / math.sqrt(n)
    half = float(stats.t.ppf(0.5 + confidence / 2.0, df=n - 1)) * sem
    return mean, half, n


def iou_table(runs: pd.DataFrame, split: str, confidence: float = 0.95, suffix: str = "") -> pd.DataFrame:
    """Per-channel IoU table of one split (paper Tables 2 and 3).

    ``runs`` has one row per child run with a ``label`` column and the summary metrics
    ``metrics.{split}/iou_road|iou_lane|iou_route`` (as ``mlflow.search_runs`` returns them; with ``suffix``,
    e.g. ``_valthr``, the metrics ``iou_road{suffix}`` ... instead), and ``iou_vehicle`` / ``iou_pedestrian`` where
    runs trained those channels. Returns a frame indexed by label (paper order) with, per heading of
    :func:`iou_columns` (the study's three first, then Vehicle / Pedestrian when present), the columns ``<Heading>``
    (mean), ``<Heading> ci`` (half-width, NaN with one seed) and ``<Heading> n`` (seeds with a value).
    """
    rows = []
    headings = iou_columns(runs, f"metrics.{split}/iou_{{key}}{suffix}")
    for label in order_models(runs["label"]):
        sub = runs[runs["label"] == label]
        row: dict[str, object] = {"model": label}
        for heading, key in headings.items():
            col = f"metrics.{split}/iou_{key}{suffix}"
            vals = sub[col].tolist() if col in sub.columns else []
            mean, half, n = mean_ci(vals, confidence)
            row[heading], row[f"{heading} ci"], row[f"{heading} n"] = mean, half, n
        rows.append(row)
    return pd.DataFrame(rows).set_index("model") if rows else pd.DataFrame(columns=["model"]).set_index("model")


def frame_table(per_frame: pd.DataFrame, route: int, frame: int) -> pd.DataFrame:
    """IoU of each model on one frame (paper Table 1).

    ``per_frame`` has columns label, route, frame, iou_road, iou_lane, iou_route (and iou_vehicle ... where
    trained; several seeds of a model are averaged). Returns a frame indexed by label with the columns of
    :func:`iou_columns`.
    """
    headings = iou_columns(per_frame)
    sel = per_frame[(per_frame["route"] == route) & (per_frame["frame"] == frame)]
    out = sel.groupby("label")[[f"iou_{k}" for k in headings.values()]].mean()
    out.columns = list(headings)
    out = out.loc[order_models(out.index)]
    out.index.name = "model"
    return out


def segment_table(per_frame: pd.DataFrame) -> pd.DataFrame:
    """Mean IoU per model and segment type (straight / turn / junction), averaged over the study's three channels
    too.

    Returns a frame indexed by label with columns ``<segment> <Heading>`` (e.g. ``turn Road``; also ``turn Vehicle``
    ... where trained), ``<segment> mean`` (of the study's three) and ``<segment> frames`` (frame count, per seed)
    for every segment type present.
    """
    headings = iou_columns(per_frame)
    cols = [f"iou_{k}" for k in IOU_COLUMNS.values()]
    all_cols = [f"iou_{k}" for k in headings.values()]
    out = pd.DataFrame(index=pd.Index(order_models(per_frame["label"]), name="model"))
    for seg in [s for s in SEGMENTS if (per_frame["segment"] == s).any()]:
        sub = per_frame[per_frame["segment"] == seg]
        g = sub.groupby("label")
        means = g[all_cols].mean()
        for heading, key in headings.items():
            out[f"{seg} {heading}"] = means[f"iou_{key}"]
        out[f"{seg} mean"] = means[cols].mean(axis=1)
        out[f"{seg} frames"] = (g.size() / g["seed"].nunique()).round().astype(int) if "seed" in sub else g.size()
    return out


def efficiency_table(iou: pd.DataFrame, params: dict[str, int], fps: dict[str, float]) -> pd.DataFrame:
    """Parameters (millions) and measured frames/s at batch 1 beside the mean IoU over the study's three channels
    (and each channel's IoU, optional ones included)."""
    out = pd.DataFrame(index=iou.index.copy())
    out["Params (M)"] = [params.get(m, math.nan) / 1e6 for m in out.index]
    out["Frames/s"] = [fps.get(m, math.nan) for m in out.index]
    out["Mean IoU"] = iou[list(IOU_COLUMNS)].mean(axis=1)
    for heading in iou_headings(iou):
        out[heading] = iou[heading]
    return out


# ----------------------------------------------------------------------------------------------- rendering
def _best_mask(values: pd.Series, higher_is_better: bool = True) -> pd.Series:
    """True where a value equals the column's best (ties all win); NaN never wins."""
    finite = values.dropna()
    if finite.empty:
        return pd.Series(False, index=values.index)
    best = finite.max() if higher_is_better else finite.min()
    return values.apply(lambda v: bool(np.isfinite(v) and np.isclose(v, best, rtol=0, atol=1e-12)))


def _fmt(value: float, ci: float | None, digits: int, pm: str, signed: bool = False) -> str:
    if value is None or not np.isfinite(value):
        return "" if signed else "–"
    if signed:
        value = round(float(value), digits) + 0.0  # no "-0.000"
    text = f"{value:+.{digits}f}" if signed else f"{value:.{digits}f}"
    if ci is not None and np.isfinite(ci):
        text += f"{pm}{ci:.{digits}f}"
    return text


def _never_bold(column: str) -> bool:
    return column.startswith("Params") or column.endswith((*SIGNED, " thr"))


def _cells(table: pd.DataFrame, columns: Sequence[str], digits: dict[str, int], pm: str, bold, italic, escape=str) -> list[list[str]]:
    """Formatted cells (one list per row: the label, escaped, then ``columns``), using ``<col> ci`` where present,
    best in bold, study rows' labels in italics."""
    study = table["source"].eq("study") if "source" in table.columns else pd.Series(False, index=table.index)
    masks = {c: _best_mask(table.loc[~study, c], higher_is_better=True).reindex(table.index, fill_value=False) for c in columns}
    rows = []
    for i, label in enumerate(table.index):
        name = escape(str(label))
        row = [italic(name) if study.iloc[i] else name]
        for c in columns:
            ci = table[f"{c} ci"].iloc[i] if f"{c} ci" in table.columns else None
            default = 2 if c.endswith(" thr") else 3
            text = _fmt(table[c].iloc[i], ci, digits.get(c, default), pm, signed=c.endswith(SIGNED))
            if masks[c].iloc[i] and text not in ("–", "") and not _never_bold(c) and not study.iloc[i]:
                text = bold(text)
            row.append(text)
        rows.append(row)
    return rows


def value_columns(table: pd.DataFrame) -> list[str]:
    """The displayed columns of a table (without the ``ci`` / ``n`` / ``frames`` / ``source`` helpers)."""
    return [c for c in table.columns if not c.endswith((" ci", " n", " frames")) and c != "source"]


def to_markdown(table: pd.DataFrame, columns: Sequence[str] | None = None, digits: dict[str, int] | None = None) -> str:
    """GitHub Markdown table; the best value of each column in bold; ``mean ± ci`` where the CI is known."""
    columns = list(columns or value_columns(table))
    rows = _cells(table, columns, digits or {}, " ± ", lambda t: f"**{t}**", lambda t: f"*{t}*")
    head = ["Model", *columns]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join([":---"] + ["---:"] * len(columns)) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _tex_escape(text: str) -> str:
    for a, b in (("\\", r"\textbackslash{}"), ("&", r"\&"), ("%", r"\%"), ("_", r"\_"), ("#", r"\#"), ("Δ", r"$\Delta$")):
        text = text.replace(a, b)
    return text


def to_latex(
    table: pd.DataFrame,
    columns: Sequence[str] | None = None,
    digits: dict[str, int] | None = None,
    caption: str = "",
    label: str = "",
) -> str:
    """LaTeX ``table`` with a booktabs ``tabular`` (``\\toprule``/``\\midrule``/``\\bottomrule``), best in bold."""
    columns = list(columns or value_columns(table))
    rows = _cells(table, columns, digits or {}, r" $\pm$ ", lambda t: rf"\textbf{{{t}}}", lambda t: rf"\textit{{{t}}}", _tex_escape)
    lines = [r"\begin{table}[t]", r"\centering"]
    if caption:
        lines.append(rf"\caption{{{_tex_escape(caption)}}}")
    if label:
        lines.append(rf"\label{{{label}}}")
    lines += [
        r"\begin{tabular}{l" + "r" * len(columns) + "}",
        r"\toprule",
        " & ".join(["Model", *[_tex_escape(c) for c in columns]]) + r" \\",
        r"\midrule",
    ]
    lines += [" & ".join(r) + r" \\" for r in rows]
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    return "\n".join(lines) + "\n"


def to_csv(table: pd.DataFrame) -> str:
    """CSV with every column (means, CI half-widths, counts) at full precision."""
    return table.reset_index().to_csv(index=False)
