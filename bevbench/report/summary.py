"""The report's written summary: a few bullet points on who wins where, generated from the tables.

A model's *family* is its model name (``model.name``, the run's tag ``model``: ``cvt``, ``unet``, ``lift`` or any
registered model), given as ``families`` (label -> model name); without it, the label's first part.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np
import pandas as pd

from bevbench.data import format as fmt
from bevbench.models import registry
from bevbench.report import tables as T


def family(label: str, families: Mapping[str, str] | None = None) -> str:
    """The model name of ``label``: ``families[label]`` where given, else the label's first part."""
    return str((families or {}).get(label) or T.label_model(label))


def family_order(labels, families: Mapping[str, str] | None = None) -> list[str]:
    """The model names of ``labels``, registered ones in registration order, then the others alphabetically."""
    present = {family(m, families) for m in labels}
    names = registry.names()
    return [n for n in names if n in present] + sorted(present - set(names))


def separable(table: pd.DataFrame, a: str, b: str, col: str) -> str:
    """' (CIs overlap)' when both rows have 95% CIs and they overlap, else ''."""
    ca, cb = table.at[a, f"{col} ci"], table.at[b, f"{col} ci"]
    if not (np.isfinite(ca) and np.isfinite(cb)):
        return ""
    lo_a, hi_a = table.at[a, col] - ca, table.at[a, col] + ca
    lo_b, hi_b = table.at[b, col] - cb, table.at[b, col] + cb
    return " (95% CIs overlap)" if lo_a <= hi_b and lo_b <= hi_a else ""


def summary_text(town: str, iou: pd.DataFrame, seg: pd.DataFrame | None, eff: pd.DataFrame | None,
                 families: Mapping[str, str] | None = None, vision: pd.DataFrame | None = None, f0: str | None = None) -> str:
    """A few Markdown bullet points on who wins where, generated from the tables (no hand-written claims).

    ``vision``: the displayed IoU table with its ``Road vision gain`` column (:func:`bevbench.report.vision.with_vision`);
    ``f0``: finding F0's verdict at the fixed threshold."""
    lines = [f"Summary on {town} ({len(iou)} models):", ""]
    heads = list(T.IOU_COLUMNS)
    iou = iou.copy()
    iou["Mean"] = iou[heads].mean(axis=1)  # of the study's three channels
    for col in T.iou_headings(iou):
        s = iou[col].dropna().sort_values(ascending=False)
        if s.empty:
            continue
        best = s.index[0]
        text = f"- **{col}**: best {best} ({s.iloc[0]:.3f})"
        if len(s) > 1:
            text += f", {s.iloc[0] - s.iloc[1]:+.3f} over {s.index[1]}{separable(iou, best, s.index[1], col)}"
        lines.append(text + ".")
    mean = iou["Mean"].dropna().sort_values(ascending=False)
    if len(mean):
        lines.append(f"- **Overall** (mean of the three channels): {mean.index[0]} ({mean.iloc[0]:.3f}); worst {mean.index[-1]} ({mean.iloc[-1]:.3f}).")
    order = family_order(iou.index, families)
    if len(order) > 1:
        parts = []
        for col in heads:
            best = {f: iou.loc[[family(m, families) == f for m in iou.index], col].max() for f in order}
            best = {f: v for f, v in best.items() if np.isfinite(v)}
            if len(best) > 1:
                top = max(best.values())
                win = [f for f, v in best.items() if v == top]
                parts.append(f"{col} {win[0] if len(win) == 1 else 'tie'} (" + ", ".join(f"{f} {v:.3f}" for f, v in best.items()) + ")")
        if parts:
            lines.append(f"- **{' vs '.join(order)}** (best run of each model): " + "; ".join(parts) + ".")
    lines += _vision_lines(vision, f0)
    for a, b, what in (("3cam", "4cam", "cameras"), ("focal", "l1", "loss")):
        pairs = []
        for m in iou.index:
            if f"-{a}" in m or m.endswith(a):
                other = m.replace(a, b)
                if other in iou.index:
                    d = iou.at[other, "Mean"] - iou.at[m, "Mean"]
                    if np.isfinite(d):
                        pairs.append((m, other, d))
        if pairs:
            wins = sum(d > 0 for _, _, d in pairs)
            detail = ", ".join(f"{o} {d:+.3f} vs {m}" for m, o, d in pairs)
            label = {"cameras": "4 vs 3 cameras", "loss": "L1 vs focal loss"}[what]
            lines.append(f"- **{label}** (mean IoU): {b} better in {wins} of {len(pairs)} pairs ({detail}).")
    if seg is not None and not seg.empty:
        parts = []
        for s in fmt.SEGMENTS:
            col = f"{s} mean"
            if col in seg.columns and seg[col].notna().any():
                parts.append(f"{s}: {seg[col].idxmax()} ({seg[col].max():.3f})")
        if parts:
            lines.append("- **Per segment type** (mean of the channels, per-frame IoU): " + "; ".join(parts) + ".")
        hard = [(s, seg[f"{s} mean"].mean()) for s in fmt.SEGMENTS if f"{s} mean" in seg.columns and seg[f"{s} mean"].notna().any()]
        if len(hard) > 1:
            s, v = min(hard, key=lambda x: x[1])
            lines.append(f"- The hardest segment type for all models on average is **{s}** (mean IoU {v:.3f}).")
    if eff is not None and eff["Frames/s"].notna().any():
        fps = eff["Frames/s"].dropna()
        fast = fps.idxmax()
        if fps.max() == fps.min():
            lines.append(f"- **Speed**: {fps.max():.1f} frames/s at batch 1 for all {len(fps)} models (one architecture timed).")
        else:
            faster = ", ".join(m for m in fps.index if fps[m] == fps.max())
            slower = ", ".join(m for m in fps.index if fps[m] == fps.min())
            lines.append(
                f"- **Speed**: fastest {faster} ({fps.max():.1f} frames/s at batch 1, {eff.at[fast, 'Params (M)']:.2f} M parameters); "
                f"slowest {slower} ({fps.min():.1f} frames/s); children of one architecture share its measurement."
            )
    return "\n".join(lines) + "\n"


def _vision_lines(vision: pd.DataFrame | None, f0: str | None) -> list[str]:
    """The vision bullet: road vision gains, best and lowest, and F0's verdict; [] without blind numbers."""
    col = "Road vision gain"
    if vision is None or col not in vision.columns:
        return []
    ours = vision[vision["source"] != "study"] if "source" in vision.columns else vision
    g = pd.to_numeric(ours[col], errors="coerce").dropna().sort_values(ascending=False)
    if g.empty:
        return ["- **Vision**: no blind numbers (runs evaluated before the blind baseline): whether the models use their cameras "
                "is not checked (F0)."]
    from bevbench.report.vision import VISION_MARGIN

    seeing = int((g >= VISION_MARGIN).sum())
    text = (f"- **Vision** (road IoU minus the blind road IoU, every camera its mean image): best {g.index[0]} ({g.iloc[0]:+.3f}), "
            f"lowest {g.index[-1]} ({g.iloc[-1]:+.3f}); {seeing} of {len(g)} models gain at least {VISION_MARGIN:g}")
    return [text + (f" (F0: {f0})." if f0 else ".")]


def default_route_models(iou: pd.DataFrame, families: Mapping[str, str] | None = None) -> list[str]:
    """The best run (mean IoU) of each model (``cvt``, ``unet``, ...: one line each in the route figure), or the two
    best runs when the sweep has one model only."""
    mean = iou[list(T.IOU_COLUMNS)].mean(axis=1).dropna().sort_values(ascending=False)
    picks = [next((m for m in mean.index if family(m, families) == f), None) for f in family_order(mean.index, families)]
    picks = [p for p in picks if p]
    return picks if len(picks) >= 2 else list(mean.index[:2])
