"""The report's written summary: a few bullet points on who wins where, generated from the tables."""
from __future__ import annotations

import numpy as np
import pandas as pd

from bevbench.data import format as fmt
from bevbench.report import tables as T


def family(label: str) -> str:
    return label.split("-", 1)[0]


def separable(table: pd.DataFrame, a: str, b: str, col: str) -> str:
    """' (CIs overlap)' when both rows have 95% CIs and they overlap, else ''."""
    ca, cb = table.at[a, f"{col} ci"], table.at[b, f"{col} ci"]
    if not (np.isfinite(ca) and np.isfinite(cb)):
        return ""
    lo_a, hi_a = table.at[a, col] - ca, table.at[a, col] + ca
    lo_b, hi_b = table.at[b, col] - cb, table.at[b, col] + cb
    return " (95% CIs overlap)" if lo_a <= hi_b and lo_b <= hi_a else ""


def summary_text(town: str, iou: pd.DataFrame, seg: pd.DataFrame | None, eff: pd.DataFrame | None) -> str:
    """A few Markdown bullet points on who wins where, generated from the tables (no hand-written claims)."""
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
    fams = {f: iou[[family(m) == f for m in iou.index]] for f in ("cvt", "unet")}
    if all(len(v) for v in fams.values()):
        parts = []
        for col in heads:
            c, u = fams["cvt"][col].max(), fams["unet"][col].max()
            if np.isfinite(c) and np.isfinite(u):
                parts.append(f"{col} {'CVT' if c > u else 'UNet' if u > c else 'tie'} (CVT {c:.3f}, UNet {u:.3f})")
        if parts:
            lines.append("- **CVT vs UNet** (best of each family): " + "; ".join(parts) + ".")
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
        fast = eff["Frames/s"].idxmax()
        lines.append(
            f"- **Speed**: fastest {fast} ({eff.at[fast, 'Frames/s']:.1f} frames/s at batch 1, {eff.at[fast, 'Params (M)']:.2f} M parameters); "
            f"slowest {eff['Frames/s'].idxmin()} ({eff['Frames/s'].min():.1f} frames/s)."
        )
    return "\n".join(lines) + "\n"


def default_route_models(iou: pd.DataFrame) -> list[str]:
    """Best CVT and best UNet by mean IoU (or the two best models when a family is missing)."""
    mean = iou[list(T.IOU_COLUMNS)].mean(axis=1).dropna().sort_values(ascending=False)
    picks = [next((m for m in mean.index if family(m) == f), None) for f in ("cvt", "unet")]
    picks = [p for p in picks if p]
    return picks if len(picks) == 2 else list(mean.index[:2])
