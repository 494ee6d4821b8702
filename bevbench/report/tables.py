"""Tables of a sweep report: per-channel IoU (paper Tables 2/3), one frame (Table 1), segment types, speed.

Every table is a plain :class:`pandas.DataFrame` with one row per model label (``cvt-focal-3cam`` ...) in the
order of :func:`model_sort_key` (the study grid's run names first, :data:`MODEL_ORDER`); the renderers turn it into
Markdown (``DataFrame.to_markdown``), LaTeX (``Styler.to_latex``, booktabs rules, labels and text escaped by
pandas' ``escape="latex"``) or CSV with the best value of each column in bold. IoU values are fractions in [0, 1]. With several seeds per model a cell is the mean over
seeds with its 95% confidence interval from the t-distribution (``mean ± half-width``).

Helper columns are never displayed: ``<col> ci``, ``<col> n``, ``<col> frames``, ``<col> blind`` and ``source``; a
column of text (``Weights``) is shown as it is, never bold. Rows whose
``source`` is ``study`` (the study's own values, :mod:`bevbench.report.reference`) are shown with the label in
italics and never bold; columns ``<col> Δ`` / ``<col> gain`` (differences) are signed and blank where undefined; ``<col> thr``
(thresholds) have two digits; neither is ever bold.
"""
from __future__ import annotations

import math
from typing import Iterable, Sequence

import numpy as np
import pandas as pd

from bevbench.config import STUDY_GRID
from bevbench.data.format import SEGMENTS
from bevbench.models import registry


def run_name(entry: dict) -> str:
    """The run name ``{model}-{loss}-{n}cam`` of a grid entry (``bevbench.config.STUDY_GRID``)."""
    return f"{entry['model']}-{entry['loss']}-{int(entry['cameras'])}cam"


#: The study's six models in the paper's table order: the run names of the study grid.
MODEL_ORDER = tuple(run_name(e) for e in STUDY_GRID)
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
#: Column suffixes and prefixes of helper columns: in the CSV, never displayed.
HIDDEN = (" ci", " n", " frames", " blind")
HIDDEN_PREFIX = ("timing ",)


def label_model(label: str) -> str:
    """The model name a label ``{model}-{loss}-{n}cam`` starts with (the registry name of the run's model)."""
    return str(label).split("-", 1)[0]


def model_sort_key(label: str) -> tuple[int, int, str]:
    """Sort key: the study grid's run names first, in paper order; then other labels by their model's registration
    order (``bevbench.models.registry.names()``) and alphabetically; then labels of unregistered models."""
    if label in MODEL_ORDER:
        return (0, MODEL_ORDER.index(label), label)
    names = registry.names()
    model = label_model(label)
    return (1, names.index(model), label) if model in names else (2, 0, label)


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


def efficiency_table(iou: pd.DataFrame, params: dict[str, int], fps: dict[str, float], architecture: dict[str, str] | None = None) -> pd.DataFrame:
    """Parameters (millions) and measured frames/s at batch 1 beside the mean IoU over the study's three channels
    (and each channel's IoU, optional ones included). ``architecture``: label -> the name of the timed architecture
    (children that share one share its frames/s), shown as the column ``Architecture``."""
    out = pd.DataFrame(index=iou.index.copy())
    out["Params (M)"] = [params.get(m, math.nan) / 1e6 for m in out.index]
    out["Frames/s"] = [fps.get(m, math.nan) for m in out.index]
    if architecture is not None:
        out["Architecture"] = [architecture.get(m, "") for m in out.index]
    out["Mean IoU"] = iou[list(IOU_COLUMNS)].mean(axis=1)
    for heading in iou_headings(iou):
        out[heading] = iou[heading]
    return out


# ----------------------------------------------------------------------------------------------- rendering
def _best_mask(values: pd.Series, higher_is_better: bool = True) -> pd.Series:
    """True where a value equals the column's best (ties all win); NaN never wins."""
    finite = pd.to_numeric(values, errors="coerce").dropna()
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


def is_text(table: pd.DataFrame, column: str) -> bool:
    """True for a column of text (e.g. ``Weights``): shown as it is, never bold."""
    return not pd.api.types.is_numeric_dtype(table[column]) and table[column].map(lambda v: isinstance(v, str)).any()


def _never_bold(column: str) -> bool:
    return column.startswith("Params") or column.endswith((*SIGNED, " thr"))


def _study_rows(table: pd.DataFrame) -> pd.Series:
    return table["source"].eq("study") if "source" in table.columns else pd.Series(False, index=table.index)


def _cells(table: pd.DataFrame, columns: Sequence[str], digits: dict[str, int], pm: str, bold) -> list[list[str]]:
    """Formatted cells (one list per row: the label, then ``columns``), using ``<col> ci`` where present, the best
    number of a column through ``bold`` (never the study's rows'); text cells as they are."""
    study = _study_rows(table)
    text = {c for c in columns if is_text(table, c)}
    masks = {c: _best_mask(table.loc[~study, c]).reindex(table.index, fill_value=False) for c in columns if c not in text}
    rows = []
    for i, label in enumerate(table.index):
        row = [str(label)]
        for c in columns:
            value = table[c].iloc[i]
            if c in text:
                row.append(value if isinstance(value, str) else "")
                continue
            ci = table[f"{c} ci"].iloc[i] if f"{c} ci" in table.columns else None
            default = 2 if c.endswith(" thr") else 3
            cell = _fmt(value, ci, digits.get(c, default), pm, signed=c.endswith(SIGNED))
            if masks[c].iloc[i] and cell not in ("–", "") and not _never_bold(c) and not study.iloc[i]:
                cell = bold(cell)
            row.append(cell)
        rows.append(row)
    return rows


def value_columns(table: pd.DataFrame) -> list[str]:
    """The displayed columns of a table (without the :data:`HIDDEN` / :data:`HIDDEN_PREFIX` helpers and ``source``)."""
    return [c for c in table.columns if not c.endswith(HIDDEN) and not c.startswith(HIDDEN_PREFIX) and c != "source"]


def to_markdown(table: pd.DataFrame, columns: Sequence[str] | None = None, digits: dict[str, int] | None = None) -> str:
    """GitHub Markdown table through ``DataFrame.to_markdown`` (tabulate's pipe format, rows unpadded); the best
    value of each column in bold, the study's rows' labels in italics; ``mean ± ci`` where the CI is known."""
    columns = list(columns or value_columns(table))
    rows = _cells(table, columns, digits or {}, " ± ", lambda t: f"**{t}**")
    study = _study_rows(table).to_numpy()
    for row, is_study in zip(rows, study):
        row[0] = f"*{row[0]}*" if is_study else row[0]
    frame = pd.DataFrame(rows, columns=["Model", *columns], dtype=object)
    lines = frame.to_markdown(index=False, stralign=None, numalign=None, disable_numparse=True).splitlines()
    lines[1] = "|" + "|".join([":---"] + [":---" if is_text(table, c) else "---:" for c in columns]) + "|"  # text left, numbers right
    return "\n".join(lines) + "\n"


def _tex_symbols(text: str) -> str:
    """Already escaped ``text`` with the two non-ASCII symbols of our headings and captions in math mode."""
    return str(text).replace("Δ", r"$\Delta$").replace("±", r"$\pm$")


def tex_text(text: str) -> str:
    """``text`` escaped for LaTeX by pandas (the escaping of ``Styler.format(escape="latex")``), Δ and ± in math
    mode: for captions, which the Styler writes as given."""
    from pandas.io.formats.style_render import _escape_latex

    return _tex_symbols(_escape_latex(str(text)))


def to_latex(
    table: pd.DataFrame,
    columns: Sequence[str] | None = None,
    digits: dict[str, int] | None = None,
    caption: str = "",
    label: str = "",
) -> str:
    """LaTeX ``table`` through ``Styler.to_latex(hrules=True)`` (booktabs ``\\toprule``/``\\midrule``/
    ``\\bottomrule``): labels, headings and text cells escaped with ``escape="latex"``, the best number of each
    column in bold, the study's rows' labels in italics."""
    columns = list(columns or value_columns(table))
    rows = _cells(table, columns, digits or {}, r" $\pm$ ", lambda t: rf"\textbf{{{t}}}")
    frame = pd.DataFrame(rows, columns=["Model", *columns], dtype=object)
    study = _study_rows(table).to_numpy()
    text = ["Model", *[c for c in columns if is_text(table, c)]]
    styler = (frame.style.hide(axis="index")
              .format(escape="latex", subset=text)
              .format_index(escape="latex", axis=1, formatter=_tex_symbols)
              .apply(lambda col: ["textit:--rwrap;" if s else "" for s in study], subset=["Model"]))
    align = "l" + "".join("l" if is_text(table, c) else "r" for c in columns)
    return styler.to_latex(hrules=True, column_format=align, environment="table", position="t",
                           position_float="centering", caption=tex_text(caption) if caption else None, label=label or None)


def to_csv(table: pd.DataFrame) -> str:
    """CSV with every column (means, CI half-widths, counts, blind IoU) at full precision."""
    return table.reset_index().to_csv(index=False)
