"""Tables, figure, JSON and MLflow logging of a robustness run; its section of ``report.md`` is rendered by
:mod:`bevbench.report.robustness` (which the report reads too), from the ``robustness.json`` written here.

Files (in the report folder of the town, ``reports/<sweep id>/<town>/``)::

    robustness.md | .tex   summary per model (clean IoU, mean resilience rate per channel, per group, overall,
                           worst corruption) and the mean IoU of every model under every corruption
    robustness.csv         every result: per model, corruption, severity and camera variant ("all" = the mean
                           over variants), IoU and resilience rate per channel
    robustness.png         IoU per channel against severity (0 = clean), one line per model, a panel per corruption
    robustness.json        the same numbers, the catalogue's parameters, the runtime, the notes

**Resilience rate** (RoboBEV): RR = IoU under the corruption / clean IoU on the same frames, per channel. The
mean resilience rate (mRR) of a channel is the mean over corruptions of the mean over severities; the overall
mRR is the mean of the three study channels' mRR. Not-applicable results are left out (never counted as zero).

**Optional channels**: a child trained with ``bev.channels`` adding ``vehicle`` / ``pedestrian`` gets IoU and RR
columns for them (after the study's three); a model without them has NaN there (blank / "–" in the tables, no
key in its JSON summary, no MLflow metric). ``mean_iou``, ``rr`` and the overall ``mrr`` stay over the study's
three channels, so models with and without the extra channels compare on the same numbers.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only (before pyplot is imported by the report's figures)
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from bevbench.data import format as fmt  # noqa: E402
from bevbench.report.robustness import (  # noqa: E402, F401  (FILES, START, END, summary_markdown, report_section: re-exported)
    ALL_CHANNELS, CHANNELS, END, EXTRA_HEADINGS, FILES, HEADINGS, START, _f, _groups, _heading, _summary_rows, channels_in,
    markdown_table, report_section, summary_markdown, update_report_md,
)
from bevbench.robustness import catalogue as cat  # noqa: E402


# ----------------------------------------------------------------------------------------------- numbers
def aggregate(rows: pd.DataFrame) -> pd.DataFrame:
    """One row per model, corruption and severity: IoU per channel averaged over the camera variants, the
    resilience rate per channel (``rr_<channel>``), ``mean_iou`` and ``rr`` (means over the channels)."""
    chans = channels_in(rows.columns)
    ious = [f"iou_{c}" for c in chans]
    rows = rows.assign(**{c: np.nan for c in ious if c not in rows.columns})
    keys = ["model", "group", "corruption", "severity"]
    ok = rows[rows["applicable"]]
    agg = ok.groupby(keys, sort=False)[ious].mean().reset_index()
    agg["variants"] = ok.groupby(keys, sort=False).size().to_numpy()
    agg["applicable"] = True
    agg["note"] = ok.groupby(keys, sort=False)["note"].first().to_numpy()
    na = rows[~rows["applicable"]].drop_duplicates(keys)
    na = na[~na.set_index(keys).index.isin(agg.set_index(keys).index)]
    agg = pd.concat([agg, na[keys + ious + ["applicable", "note"]].assign(variants=0)], ignore_index=True)
    clean = agg[agg["corruption"] == "clean"].set_index("model")
    for c in chans:
        base = agg["model"].map(clean[f"iou_{c}"])
        agg[f"rr_{c}"] = np.where(base > 0, agg[f"iou_{c}"] / base.where(base > 0), np.nan)
    agg["mean_iou"] = agg[[f"iou_{c}" for c in CHANNELS]].mean(axis=1, skipna=False)  # the study's three
    agg["rr"] = agg[[f"rr_{c}" for c in CHANNELS]].mean(axis=1)
    order = {n: i for i, n in enumerate([*cat.UNGRADED, *cat.CATALOGUE])}
    agg["_o"] = agg["corruption"].map(order)
    return agg.sort_values(["model", "_o", "severity"], kind="stable").drop(columns="_o").reset_index(drop=True)


def _mrr(part: pd.DataFrame, col: str) -> float:
    """Mean over corruptions of the mean over severities of ``col`` (NaN-skipping; NaN when nothing)."""
    per = part.groupby("corruption")[col].mean().dropna()
    return float(per.mean()) if len(per) else math.nan


def summary(agg: pd.DataFrame, models: list[str]) -> dict[str, dict[str, Any]]:
    """Per model: clean IoU per channel and mean, mRR per channel / overall / per group, worst corruption.
    Optional channels only for the models that predict them; mean, overall mRR and worst over the study's three."""
    out = {}
    chans = channels_in(agg.columns)
    for m in models:
        a = agg[agg["model"] == m]
        clean = a[a["corruption"] == "clean"].iloc[0]
        cor = a[~a["corruption"].isin(cat.UNGRADED) & a["applicable"]]
        blind = a[a["corruption"] == cat.BLIND_NAME]
        mine = [c for c in chans if c in CHANNELS or np.isfinite(float(clean[f"iou_{c}"]))]
        s: dict[str, Any] = {f"clean_iou_{c}": float(clean[f"iou_{c}"]) for c in mine}
        s["clean_mean_iou"] = float(clean["mean_iou"])
        if len(blind):  # the blind reference (every camera black): its IoU and its ratio to clean
            s.update({f"blind_iou_{c}": float(blind.iloc[0][f"iou_{c}"]) for c in mine})
            s["blind_mean_iou"] = float(blind.iloc[0]["mean_iou"])
            s["blind_rr"] = float(blind.iloc[0]["rr"])
        for c in mine:
            s[f"mrr_{c}"] = _mrr(cor, f"rr_{c}")
        vals = [s[f"mrr_{c}"] for c in CHANNELS if np.isfinite(s[f"mrr_{c}"])]
        s["mrr"] = float(np.mean(vals)) if vals else math.nan
        for g in cat.GROUPS:
            s[f"mrr_{g}"] = _mrr(cor[cor["group"] == g], "rr")
        per = cor.groupby("corruption")["rr"].mean().dropna()
        s["worst"] = str(per.idxmin()) if len(per) else ""
        s["worst_rr"] = float(per.min()) if len(per) else math.nan
        s["not_applicable"] = sorted(set(a.loc[~a["applicable"], "corruption"]))
        out[m] = s
    return out


# ----------------------------------------------------------------------------------------------- tables


def _detail_rows(agg: pd.DataFrame, models: list[str]) -> tuple[list[str], list[list[str]], list[list[bool]]]:
    """Rows: clean, then each corruption and severity; cells: mean IoU (resilience rate) per model."""
    head = ["Corruption", "Severity", *models]
    keys = agg[["corruption", "severity"]].drop_duplicates().itertuples(index=False)
    rows, bold = [], []
    for corr, sev in keys:
        part = agg[(agg["corruption"] == corr) & (agg["severity"] == sev)].set_index("model")
        vals = [float(part.at[m, "mean_iou"]) if m in part.index and part.at[m, "applicable"] else math.nan for m in models]
        best = np.nanmax(vals) if np.isfinite(vals).any() else math.nan
        cells = []
        for m, v in zip(models, vals):
            if m not in part.index:
                cells.append("")
            elif not part.at[m, "applicable"]:
                cells.append("n/a")
            elif corr == "clean":
                cells.append(_f(v))
            else:
                cells.append(f"{_f(v)} ({_f(float(part.at[m, 'rr']), 2)})")
        rows.append([corr, "–" if corr in cat.UNGRADED else str(sev), *cells])
        bold.append([False, False, *[bool(np.isfinite(v) and v == best) for v in vals]])
    return head, rows, bold


def _tex(text: str) -> str:
    for a, b in (("\\", r"\textbackslash{}"), ("&", r"\&"), ("%", r"\%"), ("_", r"\_"), ("#", r"\#")):
        text = text.replace(a, b)
    return text.replace("–", "--")


def latex_table(head: list[str], rows: list[list[str]], caption: str, label: str, bold: list[list[bool]] | None = None) -> str:
    lines = [r"\begin{table}[t]", r"\centering", r"\small", rf"\caption{{{_tex(caption)}}}", rf"\label{{{label}}}",
             r"\begin{tabular}{l" + "r" * (len(head) - 1) + "}", r"\toprule", " & ".join(_tex(h) for h in head) + r" \\", r"\midrule"]
    for i, r in enumerate(rows):
        cells = [rf"\textbf{{{_tex(c)}}}" if bold and bold[i][j] and c else _tex(c) for j, c in enumerate(r)]
        lines.append(" & ".join(cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------- figure
def figure(agg: pd.DataFrame, models: list[str], title: str):
    """IoU per channel against severity (x = 0 is clean), one line per model, one panel row per corruption."""
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from bevbench.report.figures import model_color

    corrs = [c for c in cat.CATALOGUE if c in set(agg["corruption"])]
    shown = [*HEADINGS, *[c for c in channels_in(agg.columns) if c in EXTRA_HEADINGS and agg[f"iou_{c}"].notna().any()]]
    k = len(shown)
    n = max(1, len(corrs))
    blocks = 2 if n > 6 and k == 3 else 1
    nrows = math.ceil(n / blocks)
    height = 1.75 * nrows + 0.9
    fig, axes = plt.subplots(nrows, k * blocks, figsize=(2.35 * k * blocks, height), squeeze=False)
    top = {c: max(1e-3, float(np.nanmax(agg[f"iou_{c}"].to_numpy(dtype=float))) if agg[f"iou_{c}"].notna().any() else 1e-3) for c in shown}
    for i, corr in enumerate(corrs):
        r, b = i % nrows, i // nrows
        for j, ch in enumerate(shown):
            ax = axes[r][k * b + j]
            for m in models:
                a = agg[agg["model"] == m]
                d = a[(a["corruption"] == corr) & a["applicable"]].sort_values("severity")
                if d.empty or d[f"iou_{ch}"].isna().all():  # a model without this optional channel
                    continue
                clean = float(a.loc[a["corruption"] == "clean", f"iou_{ch}"].iloc[0])
                ax.plot([0, *d["severity"]], [clean, *d[f"iou_{ch}"]], marker="o", ms=3, lw=1.3, color=model_color(m))
            ax.set_title(f"{corr} · {_heading(ch).lower()}", fontsize=8.5)
            ax.set_xticks([0, 1, 2, 3], ["clean", "1", "2", "3"], fontsize=7)
            ax.tick_params(axis="y", labelsize=7)
            ax.set_xlim(-0.2, 3.2)
            ax.set_ylim(0, top[ch] * 1.08)
            ax.grid(alpha=0.3, lw=0.5)
            if j == 0:
                ax.set_ylabel("IoU", fontsize=8)
    for i in range(len(corrs), nrows * blocks):
        r, b = i % nrows, i // nrows
        for j in range(k):
            axes[r][k * b + j].axis("off")
    handles = [Line2D([], [], color=model_color(m), marker="o", ms=4, lw=1.5, label=m) for m in models]
    fig.legend(handles=handles, loc="lower center", ncol=min(len(models), 6), fontsize=9, frameon=False)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout(rect=(0, 0.4 / height, 1, 1 - 0.3 / height))
    return fig


# ----------------------------------------------------------------------------------------------- writing
def _clean_json(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _clean_json(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean_json(x) for x in v]
    if isinstance(v, (np.floating, float)):
        return None if not np.isfinite(v) else float(v)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if isinstance(v, Path):
        return str(v)
    return v


def write_outputs(result) -> list[Path]:
    """Write the five files of the module docstring into ``result.out_dir`` (and refresh an existing
    ``report.md``'s Robustness section). Returns the paths (also appended to ``result.files``)."""
    from bevbench.report.figures import save_png

    out = Path(result.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    models = list(result.models)
    agg = aggregate(result.rows)
    summ = summary(agg, models)
    result.aggregate, result.summary = agg, summ
    groups = _groups(summ)
    sh, sr = _summary_rows(summ, groups)
    dh, dr, db = _detail_rows(agg, models)
    rt = result.runtime
    what = (f"Sweep `{result.sweep.parent_name}` (parent run `{result.sweep.parent_id}`), {result.town}, "
            f"{result.frames} frames, seed {result.seed}; {rt['wall_s']:.0f} s wall, {rt['cpu_s']:.0f} s CPU.")
    md = [f"# Robustness on {result.town}", "", what, "",
          "Resilience rate (RR) = IoU under the corruption / clean IoU on the same frames; mRR = mean over corruptions "
          "of the mean over severities (overall: mean of the study's three channels road, lane, route; vehicle / pedestrian "
          "columns only for the models trained with them). n/a = not applicable, left out of the means. "
          "Blind = every camera image black (the model sees only the route raster): not a corruption, left out of the "
          "mRR; its ratio to clean near 1 means the model hardly uses the cameras, and its RRs then say little.",
          "", "## Summary", "", markdown_table(sh, sr),
          "## Mean IoU of the three channels (RR in parentheses)", "",
          "Best model per row in bold; per-channel values and every camera variant in [robustness.csv](robustness.csv).", "",
          markdown_table(dh, dr, db), "![IoU against severity](robustness.png)", ""]
    if result.notes:
        md += ["## Notes", "", *[f"- {n}" for n in result.notes], ""]
    tex = latex_table(sh, sr, f"Mean resilience rate per model on {result.town}", f"tab:robustness-summary-{result.town.lower()}")
    tex += "\n" + latex_table(dh, dr, f"Mean IoU under each corruption on {result.town} (resilience rate in parentheses)",
                              f"tab:robustness-{result.town.lower()}", db)
    variants = result.rows[result.rows["variant"] != "all"]  # the camera sets of camera-crash / camera-removed
    csv = pd.concat([agg.assign(variant="all"), variants.drop(columns=["run_id"])], ignore_index=True)
    chans = channels_in(agg.columns)
    csv = csv[["model", "group", "corruption", "severity", "variant", "applicable", *[f"iou_{c}" for c in chans],
               *[f"rr_{c}" for c in chans], "mean_iou", "rr", "variants", "note"]]
    files = {
        "robustness.md": "\n".join(md) + "\n",
        "robustness.tex": tex,
        "robustness.csv": csv.to_csv(index=False),
    }
    paths = []
    for name, text in files.items():
        fmt.atomic_write_text(out / name, text)
        paths.append(out / name)
    paths.append(save_png(figure(agg, models, f"{result.town}: IoU against corruption severity ({result.frames} frames)"), out / "robustness.png"))
    meta = {
        "sweep": result.sweep.parent_id, "sweep_name": result.sweep.parent_name, "town": result.town, "frames": result.frames,
        "seed": result.seed, "corruptions": result.selection.corruptions, "severities": result.selection.severities,
        "camera": result.selection.camera, "scenes": {f"{n}:{s}": d for (n, s), d in result.selection.scenes.items()},
        "catalogue": {n: {"group": c.group, "levels": list(c.levels), "unit": c.unit, "doc": c.doc, "albumentations": c.library}
                      for n, c in cat.CATALOGUE.items() if n in result.selection.corruptions},
        "models": models, "summary": summ, "runtime": rt, "notes": result.notes,
        "results": agg.to_dict(orient="records"), "variants": result.rows.to_dict(orient="records"),
        "files": [*FILES],
    }
    fmt.atomic_write_text(out / "robustness.json", json.dumps(_clean_json(meta), indent=2, sort_keys=True) + "\n")
    paths.append(out / "robustness.json")
    result.files.extend(paths)
    update_report_md(out)
    return paths


def log_to_mlflow(result) -> None:
    """``{town}-robust/{corruption}-{severity}/iou_<channel>`` (and ``clean``, ``blind``, ``mrr``, ``mrr_<channel>``) on
    each child run; the files onto the sweep's parent run under ``report/<town>/``."""
    import time

    from mlflow.entities import Metric

    client = result.sweep.client()
    now = int(time.time() * 1000)
    prefix = f"{result.town}-robust"
    run_ids = dict(zip(result.rows["model"], result.rows["run_id"]))
    for m in result.models:
        a = result.aggregate[(result.aggregate["model"] == m) & result.aggregate["applicable"]]
        metrics = []
        for r in a.itertuples(index=False):
            key = cat.split_key(r.corruption, r.severity)
            for c in channels_in(result.aggregate.columns):  # NaN (not logged) for channels the model lacks
                v = getattr(r, f"iou_{c}")
                if np.isfinite(v):
                    metrics.append(Metric(f"{prefix}/{key}/iou_{c}", float(v), now, 0))
        s = result.summary[m]
        for k in ("mrr", "blind_rr", *[f"mrr_{c}" for c in ALL_CHANNELS if f"mrr_{c}" in s]):
            if k in s and np.isfinite(s[k]):
                metrics.append(Metric(f"{prefix}/{k}", float(s[k]), now, 0))
        for i in range(0, len(metrics), 900):
            client.log_batch(run_ids[m], metrics=metrics[i:i + 900])
        client.set_tag(run_ids[m], f"robust.{result.town}.frames", str(result.frames))
    for p in result.files:
        client.log_artifact(result.sweep.parent_id, str(p), f"report/{result.town}")
