"""The share of the vision gain a corruption keeps: how much of what the cameras add survives it.

A model's **vision gain** on a channel is its clean IoU minus its blind IoU (every camera the mean image, the route
raster kept: the ``blind`` reference row, as ``evaluate``'s ``{split}/vision_gain/iou_<channel>``). Under a corruption
c the model keeps the share

    gain_kept_<channel> = (IoU_c - IoU_blind) / (IoU_clean - IoU_blind)

of it: 1 = the corruption costs nothing the cameras gave, 0 = the model is down to what it scores blind, below 0 =
worse than blind (the corrupted images mislead it), above 1 = better than clean. ``gain_kept`` (no channel) is the
same share of the mean IoU of the study's three channels (road, lane, route): ``(mIoU_c - mIoU_blind) / (mIoU_clean -
mIoU_blind)``, i.e. the gain-weighted mean of the channels' shares, so a channel whose gain is almost nothing (and
whose share is noise) weighs almost nothing.

A share is undefined (NaN; blank or "–" in the tables) where its vision gain is below :data:`BLIND_GAIN` (0.01 IoU) in
absolute value: a model whose mean-IoU gain is below it is **blind** (its cameras add nothing measurable), and its
resilience rates near 1.00 mean "blind", not "robust".

Per model (:func:`gain_summary`, the JSON summary): ``vision_gain_<channel>`` and ``vision_gain`` (mean IoU),
``blind_model``, and like the mRR, means over corruptions of the mean over severities: ``mean_gain_kept`` (of
``gain_kept``), ``mean_gain_kept_<channel>``, ``mean_gain_kept_<group>``, and the corruption that keeps the least,
``worst_gain`` / ``worst_gain_kept``.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd

from bevbench.report.robustness import CHANNELS, EXTRA_HEADINGS, GAIN_FIGURE, HEADINGS, _f, _heading, channels_in
from bevbench.robustness import catalogue as cat

#: Below this vision gain (clean minus blind IoU, absolute) the share of the gain kept is undefined: "blind".
BLIND_GAIN = 0.01
NOTE = (f"Share of the vision gain kept = (IoU under the corruption - blind IoU) / (clean IoU - blind IoU): 1 = the "
        "corruption costs nothing the cameras add, 0 = down to the blind score (route raster only), < 0 = worse than "
        "blind. The mIoU share is that of the mean IoU of road, lane and route. Undefined (–) where the vision gain is "
        f"below {BLIND_GAIN} IoU; a model whose mIoU gain is below it is **blind**: its resilience rates near 1.00 mean "
        "\"blind\", not \"robust\".")


def add_gain_kept(agg: pd.DataFrame) -> pd.DataFrame:
    """``agg`` (one row per model, corruption and severity, with the ``clean`` and ``blind`` rows) with the columns
    ``gain_kept_<channel>`` and ``gain_kept`` (module docstring); NaN for a model without a blind row."""
    agg = agg.copy()
    chans = channels_in(agg.columns)
    clean = agg[agg["corruption"] == "clean"].drop_duplicates("model").set_index("model")
    blind = agg[agg["corruption"] == cat.BLIND_NAME].drop_duplicates("model").set_index("model")
    for col, name in [*[(f"iou_{c}", f"gain_kept_{c}") for c in chans], ("mean_iou", "gain_kept")]:
        b = agg["model"].map(blind[col]) if col in blind else pd.Series(np.nan, index=agg.index)
        g = agg["model"].map(clean[col]) - b  # the model's vision gain on this channel
        ok = g.abs() >= BLIND_GAIN
        agg[name] = np.where(ok, (agg[col] - b) / g.where(ok), np.nan)
    return agg


def _mean(part: pd.DataFrame, col: str) -> float:
    per = part.groupby("corruption")[col].mean().dropna()
    return float(per.mean()) if len(per) else math.nan


def gain_summary(agg: pd.DataFrame, models: list[str]) -> dict[str, dict[str, Any]]:
    """Per model the keys of the module docstring (from :func:`add_gain_kept`'s columns); channels the model does
    not predict are left out."""
    out = {}
    chans = channels_in(agg.columns)
    for m in models:
        a = agg[agg["model"] == m]
        clean, blind = a[a["corruption"] == "clean"], a[a["corruption"] == cat.BLIND_NAME]
        s: dict[str, Any] = {}
        if clean.empty or blind.empty:
            out[m] = s
            continue
        mine = [c for c in chans if c in CHANNELS or np.isfinite(float(clean.iloc[0][f"iou_{c}"]))]
        for c in mine:
            s[f"vision_gain_{c}"] = float(clean.iloc[0][f"iou_{c}"]) - float(blind.iloc[0][f"iou_{c}"])
        s["vision_gain"] = float(clean.iloc[0]["mean_iou"]) - float(blind.iloc[0]["mean_iou"])
        s["blind_model"] = bool(not abs(s["vision_gain"]) >= BLIND_GAIN)
        cor = a[~a["corruption"].isin(cat.UNGRADED) & a["applicable"]]
        s["mean_gain_kept"] = _mean(cor, "gain_kept")
        for c in mine:
            s[f"mean_gain_kept_{c}"] = _mean(cor, f"gain_kept_{c}")
        for g in cat.GROUPS:
            s[f"mean_gain_kept_{g}"] = _mean(cor[cor["group"] == g], "gain_kept")
        per = cor.groupby("corruption")["gain_kept"].mean().dropna()
        s["worst_gain"] = str(per.idxmin()) if len(per) else ""
        s["worst_gain_kept"] = float(per.min()) if len(per) else math.nan
        out[m] = s
    return out


def _gain_cell(s: dict[str, Any], key: str) -> str:
    v = s.get(key, math.nan)
    return "–" if v is None or not np.isfinite(v) else f"{v:+.3f}"


def summary_rows(summ: dict[str, dict[str, Any]], groups: list[str]) -> tuple[list[str], list[list[str]]]:
    """The gain table: per model its vision gain per channel and mIoU (``blind`` marked), the mean share kept overall,
    per channel and per group, and the corruption keeping the least."""
    extra = [c for c in EXTRA_HEADINGS if any(f"vision_gain_{c}" in s for s in summ.values())]
    shown = [*HEADINGS, *extra]
    head = ["Model", *[f"Gain {_heading(c)}" for c in shown], "Gain mIoU", "Kept mIoU", *[f"Kept {_heading(c)}" for c in shown],
            *[f"Kept {g}" for g in groups], "Least kept"]
    rows = []
    for m, s in summ.items():
        if not s:
            continue
        gain = _gain_cell(s, "vision_gain") + (" (blind)" if s.get("blind_model") else "")
        least = f"{s['worst_gain']} ({_f(s['worst_gain_kept'], 2)})" if s.get("worst_gain") else "–"
        rows.append([m, *[_gain_cell(s, f"vision_gain_{c}") for c in shown], gain, _f(s["mean_gain_kept"], 2),
                     *[_f(s.get(f"mean_gain_kept_{c}", math.nan), 2) for c in shown],
                     *[_f(s[f"mean_gain_kept_{g}"], 2) for g in groups], least])
    return head, rows


def detail_rows(agg: pd.DataFrame, models: list[str]) -> tuple[list[str], list[list[str]], list[list[bool]]]:
    """Rows: each corruption and severity; cells: the share of the mIoU vision gain kept per model (best in bold)."""
    head = ["Corruption", "Severity", *models]
    part_all = agg[~agg["corruption"].isin(cat.UNGRADED)]
    rows, bold = [], []
    for corr, sev in part_all[["corruption", "severity"]].drop_duplicates().itertuples(index=False):
        part = part_all[(part_all["corruption"] == corr) & (part_all["severity"] == sev)].set_index("model")
        vals = [float(part.at[m, "gain_kept"]) if m in part.index and part.at[m, "applicable"] else math.nan for m in models]
        best = np.nanmax(vals) if np.isfinite(vals).any() else math.nan
        cells = ["" if m not in part.index else "n/a" if not part.at[m, "applicable"] else _f(v, 2) for m, v in zip(models, vals)]
        rows.append([corr, str(sev), *cells])
        bold.append([False, False, *[bool(np.isfinite(v) and v == best) for v in vals]])
    return head, rows, bold


def figure(agg: pd.DataFrame, models: list[str], summ: dict[str, dict[str, Any]], title: str):
    """The share of the vision gain kept against severity (x = 0 is clean, 1 by definition): columns mIoU then each
    channel, one line per model; blind models have no lines (legend says so)."""
    from bevbench.robustness.figures import severity_figure

    chans = [*HEADINGS, *[c for c in channels_in(agg.columns) if c in EXTRA_HEADINGS and agg[f"gain_kept_{c}"].notna().any()]]
    columns = [("gain_kept", "mIoU"), *[(f"gain_kept_{c}", _heading(c).lower()) for c in chans]]
    ylim = {}
    for col, _ in columns:
        v = agg[col].to_numpy(dtype=float)
        lo = float(np.nanmin(v)) if np.isfinite(v).any() else 0.0
        hi = float(np.nanmax(v)) if np.isfinite(v).any() else 1.0
        ylim[col] = (max(-1.0, min(-0.1, lo - 0.05)), min(2.0, max(1.1, hi + 0.05)))
    notes = {m: " (blind: no lines)" for m in models if summ.get(m, {}).get("blind_model")}
    return severity_figure(agg, models, title, columns, ylabel="share of vision gain kept", ylim=ylim,
                           hlines=[(0.0, "blind"), (1.0, "clean")], legend_notes=notes, block_columns=4)
