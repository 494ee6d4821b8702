"""The figures of a robustness run: a value against severity (x = 0 is clean), one line per model, one panel per
corruption and column (``robustness.png``: IoU per channel; ``robustness_gain.png``: the share of the vision gain
kept, :mod:`bevbench.robustness.gain`)."""
from __future__ import annotations

import math
from typing import Sequence

import matplotlib

matplotlib.use("Agg")  # files only (before pyplot is imported)
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from bevbench.robustness import catalogue as cat  # noqa: E402


def severity_figure(agg: pd.DataFrame, models: Sequence[str], title: str, columns: Sequence[tuple[str, str]], *,
                    ylabel: str, ylim: dict[str, tuple[float, float]], hlines: Sequence[tuple[float, str]] = (),
                    legend_notes: dict[str, str] | None = None, block_columns: int = 3):
    """``columns``: (column of ``agg``, panel heading) each; one panel row per corruption of the catalogue in
    ``agg`` (two blocks of rows side by side when there are many corruptions and at most ``block_columns`` columns), the line
    of a model from its clean value (x = 0) through its severities, models without a value left out of a panel.
    ``ylim``: per column; ``hlines``: (y, label) reference lines in every panel; ``legend_notes``: text added to a
    model's legend entry (e.g. why it has no lines)."""
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from bevbench.report.figures import model_color

    corrs = [c for c in cat.CATALOGUE if c in set(agg["corruption"])]
    k = len(columns)
    n = max(1, len(corrs))
    blocks = 2 if n > 6 and k <= block_columns else 1
    nrows = math.ceil(n / blocks)
    height = 1.75 * nrows + 0.9
    fig, axes = plt.subplots(nrows, k * blocks, figsize=(2.35 * k * blocks, height), squeeze=False)
    for i, corr in enumerate(corrs):
        r, b = i % nrows, i // nrows
        for j, (col, heading) in enumerate(columns):
            ax = axes[r][k * b + j]
            for y, _ in hlines:
                ax.axhline(y, color="0.55", lw=0.8, ls=":")
            for m in models:
                a = agg[agg["model"] == m]
                d = a[(a["corruption"] == corr) & a["applicable"]].sort_values("severity")
                clean = a.loc[a["corruption"] == "clean", col]
                if d.empty or d[col].isna().all() or clean.isna().all():  # a model without this value
                    continue
                ax.plot([0, *d["severity"]], [float(clean.iloc[0]), *d[col]], marker="o", ms=3, lw=1.3, color=model_color(m))
            ax.set_title(f"{corr} · {heading}", fontsize=8.5)
            ax.set_xticks([0, 1, 2, 3], ["clean", "1", "2", "3"], fontsize=7)
            ax.tick_params(axis="y", labelsize=7)
            ax.set_xlim(-0.2, 3.2)
            ax.set_ylim(*ylim[col])
            ax.grid(alpha=0.3, lw=0.5)
            if j == 0:
                ax.set_ylabel(ylabel, fontsize=8)
    for i in range(len(corrs), nrows * blocks):
        r, b = i % nrows, i // nrows
        for j in range(k):
            axes[r][k * b + j].axis("off")
    notes = legend_notes or {}
    handles = [Line2D([], [], color=model_color(m), marker="o", ms=4, lw=1.5, label=m + notes.get(m, "")) for m in models]
    fig.legend(handles=handles, loc="lower center", ncol=min(len(models), 6 if not notes else 4), fontsize=9, frameon=False)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout(rect=(0, 0.4 / height, 1, 1 - 0.3 / height))
    return fig


def iou_limits(agg: pd.DataFrame, columns: Sequence[str]) -> dict[str, tuple[float, float]]:
    """0 to 1.08 x the largest value of each column (at least 1e-3)."""
    out = {}
    for c in columns:
        v = agg[c].to_numpy(dtype=float) if c in agg else np.array([])
        top = float(np.nanmax(v)) if np.isfinite(v).any() else 1e-3
        out[c] = (0.0, max(1e-3, top) * 1.08)
    return out
