"""Tables, figure, JSON and MLflow logging of a robustness run; its section of ``report.md`` is rendered by
:mod:`bevbench.report.robustness` (which the report reads too), from the ``robustness.json`` written here.

Files (in the report folder of the town, ``reports/<sweep id>/<town>/``)::

    robustness.md | .tex   summary per model (clean IoU, mean resilience rate per channel, per group, overall,
                           worst corruption) and the mean IoU of every model under every corruption
    robustness.csv         every result: per model, corruption, severity and camera variant ("all" = the mean
                           over variants), IoU and resilience rate per channel
    robustness.png         IoU per channel against severity (0 = clean), one line per model, a panel per corruption
    robustness_gain.png    the share of the vision gain kept (mIoU, then per channel) against severity, likewise
    robustness.json        the same numbers, the catalogue's parameters, the runtime, the notes

**Share of the vision gain kept** (:mod:`bevbench.robustness.gain`): ``(IoU_c - IoU_blind) / (IoU_clean -
IoU_blind)`` per channel (``gain_kept_<channel>``) and of the mean IoU (``gain_kept``), undefined where the vision
gain is below 0.01 ("blind" models); in the md/tex tables, the CSV, the JSON summary and ``robustness_gain.png``.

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
from bevbench.robustness import gain as G  # noqa: E402
from bevbench.robustness.figures import iou_limits, severity_figure  # noqa: E402

#: Every file a run writes (the report's FILES, then the gain figure).
OUTPUT_FILES = (*FILES, G.GAIN_FIGURE)


# ----------------------------------------------------------------------------------------------- numbers
def aggregate(rows: pd.DataFrame) -> pd.DataFrame:
    """One row per model, corruption and severity: IoU per channel averaged over the camera variants, the
    resilience rate per channel (``rr_<channel>``), ``mean_iou`` and ``rr`` (means over the channels), and the share
    of the vision gain kept (``gain_kept_<channel>``, ``gain_kept``: :func:`bevbench.robustness.gain.add_gain_kept`)."""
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
    agg = agg.sort_values(["model", "_o", "severity"], kind="stable").drop(columns="_o").reset_index(drop=True)
    return G.add_gain_kept(agg)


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
    shown = [*HEADINGS, *[c for c in channels_in(agg.columns) if c in EXTRA_HEADINGS and agg[f"iou_{c}"].notna().any()]]
    columns = [(f"iou_{c}", _heading(c).lower()) for c in shown]
    return severity_figure(agg, models, title, columns, ylabel="IoU", ylim=iou_limits(agg, [c for c, _ in columns]))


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
    """Write the six files of the module docstring into ``result.out_dir`` (and refresh an existing
    ``report.md``'s Robustness section). Returns the paths (also appended to ``result.files``)."""
    from bevbench.report.figures import save_png

    out = Path(result.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    models = list(result.models)
    agg = aggregate(result.rows)
    summ = summary(agg, models)
    gains = G.gain_summary(agg, models)
    for m in models:
        summ[m].update(gains[m])
    result.aggregate, result.summary = agg, summ
    groups = _groups(summ)
    sh, sr = _summary_rows(summ, groups)
    dh, dr, db = _detail_rows(agg, models)
    gh, gr = G.summary_rows(gains, groups)
    gdh, gdr, gdb = G.detail_rows(agg, models)
    rt = result.runtime
    what = (f"Sweep `{result.sweep.parent_name}` (parent run `{result.sweep.parent_id}`), {result.town}, "
            f"{result.frames} frames, seed {result.seed}; {rt['wall_s']:.0f} s wall, {rt['cpu_s']:.0f} s CPU.")
    md = [f"# Robustness on {result.town}", "", what, "",
          "Resilience rate (RR) = IoU under the corruption / clean IoU on the same frames; mRR = mean over corruptions "
          "of the mean over severities (overall: mean of the study's three channels road, lane, route; vehicle / pedestrian "
          "columns only for the models trained with them). n/a = not applicable, left out of the means. "
          "Blind = every camera image the mean image of the model's normalisation, as in `bevbench evaluate`'s blind "
          "pass (the model sees only the route raster; camera-crash stays black): not a corruption, left out of the "
          "mRR; its ratio to clean near 1 means the model hardly uses the cameras, and its RRs then say little.",
          "", "## Summary", "", markdown_table(sh, sr),
          "## Vision gain and the share of it each corruption keeps", "", G.NOTE + " Gain = clean - blind IoU; Kept = the "
          "mean over corruptions of the mean over severities of the share kept (overall, per channel, per group); Least "
          "kept = the corruption keeping the least (its mean share over severities).", "", markdown_table(gh, gr),
          "## Mean IoU of the three channels (RR in parentheses)", "",
          "Best model per row in bold; per-channel values and every camera variant in [robustness.csv](robustness.csv).", "",
          markdown_table(dh, dr, db), "![IoU against severity](robustness.png)", "",
          "## Share of the mIoU vision gain kept", "",
          "Best model per row in bold; – = undefined (a blind model, or a vision gain below "
          f"{G.BLIND_GAIN}); per-channel shares in [robustness.csv](robustness.csv) (`gain_kept_<channel>`).", "",
          markdown_table(gdh, gdr, gdb), f"![share of the vision gain kept against severity]({G.GAIN_FIGURE})", ""]
    if result.notes:
        md += ["## Notes", "", *[f"- {n}" for n in result.notes], ""]
    tex = latex_table(sh, sr, f"Mean resilience rate per model on {result.town}", f"tab:robustness-summary-{result.town.lower()}")
    tex += "\n" + latex_table(gh, gr, f"Vision gain (clean - blind IoU) and the mean share of it kept per model on {result.town} "
                              f"(undefined below a gain of {G.BLIND_GAIN}: blind)", f"tab:robustness-gain-summary-{result.town.lower()}")
    tex += "\n" + latex_table(dh, dr, f"Mean IoU under each corruption on {result.town} (resilience rate in parentheses)",
                              f"tab:robustness-{result.town.lower()}", db)
    tex += "\n" + latex_table(gdh, gdr, f"Share of the mIoU vision gain kept under each corruption on {result.town}",
                              f"tab:robustness-gain-{result.town.lower()}", gdb)
    variants = result.rows[result.rows["variant"] != "all"]  # the camera sets of camera-crash / camera-removed
    csv = pd.concat([agg.assign(variant="all"), variants.drop(columns=["run_id"])], ignore_index=True)
    chans = channels_in(agg.columns)
    csv = csv[["model", "group", "corruption", "severity", "variant", "applicable", *[f"iou_{c}" for c in chans],
               *[f"rr_{c}" for c in chans], "mean_iou", "rr", *[f"gain_kept_{c}" for c in chans], "gain_kept", "variants", "note"]]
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
    paths.append(save_png(G.figure(agg, models, summ, f"{result.town}: share of the vision gain (clean - blind IoU) kept "
                                   f"against corruption severity ({result.frames} frames)"), out / G.GAIN_FIGURE))
    meta = {
        "sweep": result.sweep.parent_id, "sweep_name": result.sweep.parent_name, "town": result.town, "frames": result.frames,
        "seed": result.seed, "corruptions": result.selection.corruptions, "severities": result.selection.severities,
        "camera": result.selection.camera, "scenes": {f"{n}:{s}": d for (n, s), d in result.selection.scenes.items()},
        "catalogue": {n: {"group": c.group, "levels": list(c.levels), "unit": c.unit, "doc": c.doc, "albumentations": c.library}
                      for n, c in cat.CATALOGUE.items() if n in result.selection.corruptions},
        "models": models, "summary": summ, "runtime": rt, "notes": result.notes,
        "results": agg.to_dict(orient="records"), "variants": result.rows.to_dict(orient="records"),
        "files": [*OUTPUT_FILES], "blind_gain_threshold": G.BLIND_GAIN,
    }
    fmt.atomic_write_text(out / "robustness.json", json.dumps(_clean_json(meta), indent=2, sort_keys=True) + "\n")
    paths.append(out / "robustness.json")
    result.files.extend(paths)
    update_report_md(out)
    return paths


def log_to_mlflow(result) -> None:
    """``{town}-robust/{corruption}-{severity}/iou_<channel>`` and ``.../gain_kept[_<channel>]`` (and ``clean``,
    ``blind``, ``mrr``, ``mrr_<channel>``, ``vision_gain[_<channel>]``, ``mean_gain_kept``) on each child run; the files
    onto the sweep's parent run under ``report/<town>/``."""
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
                for name in (f"iou_{c}", f"gain_kept_{c}"):  # the share of the vision gain: NaN for a blind model
                    v = getattr(r, name)
                    if np.isfinite(v) and not (name.startswith("gain") and r.corruption in cat.UNGRADED):
                        metrics.append(Metric(f"{prefix}/{key}/{name}", float(v), now, 0))
            if np.isfinite(r.gain_kept) and r.corruption not in cat.UNGRADED:
                metrics.append(Metric(f"{prefix}/{key}/gain_kept", float(r.gain_kept), now, 0))
        s = result.summary[m]
        for k in ("mrr", "blind_rr", *[f"mrr_{c}" for c in ALL_CHANNELS if f"mrr_{c}" in s], "vision_gain", "mean_gain_kept",
                  *[f"vision_gain_{c}" for c in ALL_CHANNELS if f"vision_gain_{c}" in s]):
            if k in s and np.isfinite(s[k]):
                metrics.append(Metric(f"{prefix}/{k}", float(s[k]), now, 0))
        for i in range(0, len(metrics), 900):
            client.log_batch(run_ids[m], metrics=metrics[i:i + 900])
        client.set_tag(run_ids[m], f"robust.{result.town}.frames", str(result.frames))
    for p in result.files:
        client.log_artifact(result.sweep.parent_id, str(p), f"report/{result.town}")
