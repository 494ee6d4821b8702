"""The study's claims checked on a sweep: the findings scorecard (``## Findings`` in ``report.md``, ``findings``
in ``report.json``).

Each finding is a list of comparisons judged as :mod:`bevbench.report.claims` says (means over seeds, 95%
t-intervals, holds / fails / overlap; reproduced / not reproduced / inconclusive / not checked). Verdicts are given
at the fixed threshold (metrics ``<town>/iou_<ch>``), at the validation-selected thresholds (``<town>/iou_<ch>_valthr``;
"thresholds absent" when no run carries them), and on the study's own numbers (:mod:`bevbench.report.reference`)
where the claim can be computed from its tables. Run names are ``{model}-{loss}-{n}cam``.

F0  The models use their cameras: every model's road vision gain (IoU minus the IoU of the blind pass, every camera
    image the normalisation's mean image) is at least 0.05 on the report's town: one comparison per model
    (:func:`bevbench.report.vision.f0`). Ours, not the study's: the precondition of reading F1-F7 as claims about
    seeing; any registered model takes part.

F1-F7 are the study's claims about its two architectures, the model names of the study grid
(``bevbench.config.STUDY_MODELS``: ``CVT``, ``UNET`` below, "cvt" and "unet"); "pairs" match a UNet run with the
CVT run of the same loss and cameras. Runs of any other model are not part of them.

F1  Town02, every CVT (model ``cvt``) beats every UNet on road and on trajectory (``route``): one comparison
    ``CVT > UNet`` per CVT model x UNet model x channel.
F2  The best UNet beats the best CVT on lanes, in Town01 and in Town02: the family's best model is the one with
    the highest mean lane IoU; one comparison ``UNet > CVT`` per town.
F3  UNet loses more road IoU than CVT from Town01 to Town02: per run, ``drop = Town01 road - Town02 road``; per
    pair one comparison ``drop(UNet) > drop(CVT)``.
F4  At the end of training UNet's Town01 validation loss is well above CVT's while its training loss is lower:
    the last logged ``val/loss`` and ``train/loss`` (``train/loss_step`` where a pair lacks ``train/loss``) of
    each run; per pair ``val(UNet) > 1.5 × val(CVT)`` ("well above" = at least +50%; the study reports +156%)
    and ``train(CVT) > train(UNet)``. Losses do not depend on the threshold: the same verdict at both.
F5  Per segment type, CVT beats UNet on turns and junctions and UNet's best relative result is on straights,
    on the report's town: per run and segment type the mean over the channels of the mean per-frame IoU (as the
    segments table); per pair ``CVT > UNet`` on ``turn`` and on ``junction``, and
    ``(UNet - CVT) on straight > (UNet - CVT) on s`` for every other segment type ``s`` present. Per-frame IoU
    exists at the fixed threshold only, so there is no val-selected verdict.
F6  With L1, CVT is at least as good on Town02 road as with focal loss, mean over the camera layouts: the layouts
    ``n`` with both ``cvt-l1-{n}cam`` and ``cvt-focal-{n}cam``; per seed the mean over those layouts; one
    comparison ``L1 ≥ focal - 0.01`` ("at least as good" = not worse by more than the margin 0.01 IoU).
F7  4 cameras do not beat 3 cameras at the same training budget, on mean IoU (the mean of road, trajectory and
    lane per run): per model and loss with both ``-4cam`` and ``-3cam`` runs, in Town01 and Town02, one
    comparison ``3cam + 0.01 ≥ 4cam``. Pairs whose ``train.max_steps`` / ``train.epochs`` /
    ``train.batch_size`` params differ are left out (noted).
"""
from __future__ import annotations

import math
from typing import Any, Callable

import pandas as pd

from bevbench.report.claims import (  # noqa: F401  (re-exported: the scorecard's vocabulary)
    CVT, FAILS, HOLDS, INCONCLUSIVE, NOT_CHECKED, NOT_REPRODUCED, OVERLAP, REPRODUCED, TEST_TOWN, TRAIN_TOWN, UNET, _NAME,
    Check, Finding, Inputs, Outcome, Stat, judge,
)
from bevbench.report.reference import VAL_LOSS_EXCESS, study_runs
from bevbench.report.thresholds import SUFFIX as VALTHR
from bevbench.report.thresholds import has_valthr
from bevbench.report.vision import VISION_MARGIN, f0

#: "Well above" in F4: UNet's final validation loss at least this many times CVT's.
WELL_ABOVE = 1.5
#: IoU margin of "at least as good" (F6) and "do not beat" (F7).
MARGIN = 0.01
BUDGET_PARAMS = ("train.max_steps", "train.epochs", "train.batch_size")
_CHANNEL = {"road": "road", "route": "trajectory", "lane": "lane"}


def _mean_iou(inp: Inputs, label: str, town: str) -> pd.Series:
    parts = [inp.iou(label, town, k) for k in ("road", "lane", "route")]
    return pd.concat(parts, axis=1).dropna().mean(axis=1)


# ----------------------------------------------------------------------------------------------- the claims
def f1(inp: Inputs) -> Outcome:
    checks = []
    cvts, unets = inp.family(CVT), inp.family(UNET)
    if not cvts or not unets:
        return Outcome.conclude([], [f"the sweep needs CVT and UNet runs (has CVT: {len(cvts)}, UNet: {len(unets)})"])
    for key in ("road", "route"):
        for c in cvts:
            for u in unets:
                a = inp.stat(inp.iou(c, TEST_TOWN, key), f"{TEST_TOWN}/iou_{key}{inp.suffix} of {c}")
                b = inp.stat(inp.iou(u, TEST_TOWN, key), f"{TEST_TOWN}/iou_{key}{inp.suffix} of {u}")
                if a and b:
                    checks.append(Check(f"{TEST_TOWN} {_CHANNEL[key]}", c, a, ">", u, b, f"{a.mean - b.mean:+.3f}"))
    return Outcome.conclude(checks, inp.notes)


def f2(inp: Inputs) -> Outcome:
    checks = []
    for town in (TRAIN_TOWN, TEST_TOWN):
        best = {}
        for model in (UNET, CVT):
            stats = {m: Stat.of(inp.iou(m, town, "lane")) for m in inp.family(model)}
            stats = {m: s for m, s in stats.items() if s.ok}
            if stats:
                best[model] = max(stats.items(), key=lambda kv: kv[1].mean)
            else:
                inp.notes.append(f"no {town}/iou_lane{inp.suffix} of any {model.upper()} run")
        if len(best) == 2:
            (u, a), (c, b) = best[UNET], best[CVT]
            checks.append(Check(f"{town} lane, best of each family", u, a, ">", c, b, f"{a.mean - b.mean:+.3f}"))
    return Outcome.conclude(checks, inp.notes)


def f3(inp: Inputs) -> Outcome:
    checks = []
    for u, c in inp.pairs(UNET, CVT):
        drops = {m: inp.iou(m, TRAIN_TOWN, "road") - inp.iou(m, TEST_TOWN, "road") for m in (u, c)}
        a = inp.stat(drops[u].dropna(), f"Town01 and Town02 road IoU{inp.suffix} of {u}")
        b = inp.stat(drops[c].dropna(), f"Town01 and Town02 road IoU{inp.suffix} of {c}")
        if a and b:
            checks.append(Check(f"road drop {TRAIN_TOWN} → {TEST_TOWN}", u, a, ">", c, b))
    if not checks and not inp.notes:
        inp.notes.append("no UNet/CVT pair of the same loss and cameras")
    return Outcome.conclude(checks, inp.notes)


def f4(inp: Inputs) -> Outcome:
    checks = []
    for u, c in inp.pairs(UNET, CVT):
        val = {m: inp.stat(inp.by_seed(m, "metrics.val/loss"), f"val/loss of {m}") for m in (u, c)}
        if val[u] and val[c]:
            excess = val[u].mean / val[c].mean - 1.0 if val[c].mean else math.nan
            checks.append(Check("final Town01 validation loss", u, val[u], ">", f"{WELL_ABOVE:g} × {c}", val[c].affine(WELL_ABOVE),
                                f"UNet {excess:+.0%} vs CVT (study {VAL_LOSS_EXCESS:+.0%})"))
        key = "metrics.train/loss" if all(len(inp.by_seed(m, "metrics.train/loss")) for m in (u, c)) else "metrics.train/loss_step"
        train = {m: inp.stat(inp.by_seed(m, key), f"train/loss or train/loss_step of {m}") for m in (u, c)}
        if train[u] and train[c]:
            checks.append(Check(f"final training loss ({key[len('metrics.'):]})", c, train[c], ">", u, train[u],
                                f"UNet {train[u].mean / train[c].mean - 1.0:+.0%} vs CVT" if train[c].mean else ""))
    if not checks and not inp.notes:
        inp.notes.append("no UNet/CVT pair of the same loss and cameras")
    return Outcome.conclude(checks, inp.notes)


def f5(inp: Inputs) -> Outcome:
    pf = inp.per_frame
    if inp.suffix:
        return Outcome.conclude([], ["per-frame IoU is logged at the fixed threshold only"])
    if pf is None or pf.empty:
        return Outcome.conclude([], [f"no per-frame IoU of {inp.town}"])
    cols = [f"iou_{k}" for k in ("road", "lane", "route")]
    # per run (label, seed) and segment type: mean over frames per channel, then over the channels
    table = pf.groupby(["label", "seed", "segment"])[cols].mean().mean(axis=1).unstack("segment")
    present = [s for s in ("straight", "turn", "junction") if s in table.columns]
    others = sorted(set(table.columns) - set(present))
    segs = present + others

    def seg(label: str, s: str) -> pd.Series:
        return table.loc[label, s].dropna() if label in table.index.get_level_values(0) else pd.Series(dtype=float)

    checks = []
    for u, c in inp.pairs(UNET, CVT):
        for s in ("turn", "junction"):
            if s not in segs:
                inp.notes.append(f"no {s} frames in {inp.town}")
                continue
            a, b = inp.stat(seg(c, s), f"per-frame IoU of {c} on {s}"), inp.stat(seg(u, s), f"per-frame IoU of {u} on {s}")
            if a and b:
                checks.append(Check(f"{inp.town} {s}, mean IoU", c, a, ">", u, b, f"{a.mean - b.mean:+.3f}"))
        if "straight" not in segs:
            inp.notes.append(f"no straight frames in {inp.town}")
            continue
        rel = {s: (seg(u, s) - seg(c, s)).dropna() for s in segs}
        a = inp.stat(rel["straight"], f"per-frame IoU of {u} and {c} on straight")
        for s in segs:
            b = inp.stat(rel[s], f"per-frame IoU of {u} and {c} on {s}") if s != "straight" else None
            if a and b:
                checks.append(Check(f"{inp.town} {u} − {c}, mean IoU", "on straight", a, ">", f"on {s}", b))
    if not inp.pairs(UNET, CVT):
        inp.notes.append("no UNet/CVT pair of the same loss and cameras")
    return Outcome.conclude(checks, inp.notes)


def f6(inp: Inputs) -> Outcome:
    layouts = [n for n in sorted({int(_NAME.match(lb)["cams"]) for lb in inp.family(CVT) if _NAME.match(lb)})
               if {f"{CVT}-l1-{n}cam", f"{CVT}-focal-{n}cam"} <= set(inp.runs["label"])]
    if not layouts:
        return Outcome.conclude([], [f"no camera layout with both {CVT}-l1 and {CVT}-focal runs"])
    per = {loss: pd.concat([inp.iou(f"{CVT}-{loss}-{n}cam", TEST_TOWN, "road") for n in layouts], axis=1).dropna().mean(axis=1) for loss in ("l1", "focal")}
    where = ", ".join(f"{n} cams" for n in layouts)
    a = inp.stat(per["l1"], f"{TEST_TOWN}/iou_road{inp.suffix} of every {CVT}-l1 layout")
    b = inp.stat(per["focal"], f"{TEST_TOWN}/iou_road{inp.suffix} of every {CVT}-focal layout")
    checks = []
    if a and b:
        checks.append(Check(f"{TEST_TOWN} road, CVT, mean over {where}", "L1", a, "≥", f"focal − {MARGIN:g}", b.affine(1.0, -MARGIN),
                            f"L1 − focal {a.mean - b.mean:+.4f}"))
    return Outcome.conclude(checks, inp.notes)


def _budget(inp: Inputs, a: str, b: str) -> str:
    """'' when runs ``a`` and ``b`` have the same training budget params (or none logged), else what differs."""
    diffs = []
    for key in BUDGET_PARAMS:
        col = f"params.{key}"
        if col in inp.runs.columns:
            vals = [set(inp.runs.loc[inp.runs["label"] == m, col].dropna().astype(str)) for m in (a, b)]
            if vals[0] and vals[1] and vals[0] != vals[1]:
                diffs.append(f"{key} {'/'.join(sorted(vals[0]))} vs {'/'.join(sorted(vals[1]))}")
    return ", ".join(diffs)


def f7(inp: Inputs) -> Outcome:
    checks = []
    pairs = [(a, b) for a, b in inp.pairs("4", "3", vary="cams") if _NAME.match(a)["model"] in (CVT, UNET)]  # the study's models
    if not pairs:
        inp.notes.append(f"no {CVT} or {UNET} model with both 4- and 3-camera runs of the same loss")
    for four, three in pairs:
        differ = _budget(inp, four, three)
        if differ:
            inp.notes.append(f"{four} vs {three} left out: training budgets differ ({differ})")
            continue
        for town in (TRAIN_TOWN, TEST_TOWN):
            a = inp.stat(_mean_iou(inp, three, town), f"{town} IoU{inp.suffix} of {three}")
            b = inp.stat(_mean_iou(inp, four, town), f"{town} IoU{inp.suffix} of {four}")
            if a and b:
                checks.append(Check(f"{town} mean IoU", f"{three} + {MARGIN:g}", a.affine(1.0, MARGIN), "≥", four, b,
                                    f"4 − 3 cameras {b.mean - a.mean:+.4f}"))
    return Outcome.conclude(checks, inp.notes)


#: (id, claim, what the study says, check function, uses IoU thresholds)
CLAIMS: tuple[tuple[str, str, str, Callable[[Inputs], Outcome], bool], ...] = (
    ("F0", f"the models use their cameras: every model's road vision gain ≥ {VISION_MARGIN:g}", "no blind numbers", f0, True),
    ("F1", "every CVT beats every UNet on road and on trajectory in Town02", "Table 3", f1, True),
    ("F2", "the best UNet beats the best CVT on lanes (Town01 and Town02)", "Tables 2 and 3", f2, True),
    ("F3", "UNet loses more road IoU than CVT from Town01 to Town02", "Tables 2 and 3", f3, True),
    ("F4", f"at the end of training UNet's Town01 validation loss is well above CVT's (≥ {WELL_ABOVE:g}×) while its "
           "training loss is lower", f"loss curves: UNet's validation loss {VAL_LOSS_EXCESS:+.0%}", f4, False),
    ("F5", "CVT beats UNet on turns and junctions; UNet's best relative result is on straights", "claimed, no numbers", f5, False),
    ("F6", f"with L1, CVT is at least as good on Town02 road as with focal loss (mean over camera layouts, margin {MARGIN:g})",
     "Table 3", f6, True),
    ("F7", f"4 cameras do not beat 3 cameras at the same training budget (mean IoU, margin {MARGIN:g})", "Tables 2 and 3", f7, True),
)


def scorecard(runs: pd.DataFrame, per_frame: pd.DataFrame | None, town: str) -> list[Finding]:
    """Every finding of :data:`CLAIMS` on the sweep's ``runs`` (and ``per_frame`` IoU of ``town`` for F5), F0 first."""
    valthr = any(has_valthr(runs, t) for t in (TRAIN_TOWN, TEST_TOWN))
    study = study_runs()
    out = []
    for fid, claim, says, check, thresholded in CLAIMS:
        fixed = check(Inputs(runs, per_frame, town))
        if not valthr:
            vt = None
        elif thresholded or fid == "F5":
            vt = check(Inputs(runs, per_frame, town, VALTHR))
        else:  # the losses do not depend on the threshold
            vt = Outcome(fixed.verdict, fixed.checks, [*fixed.notes, "threshold-free: the same comparisons as at 0.5"])
        ref = check(Inputs(study, None, town)) if thresholded else Outcome(NOT_CHECKED, [], ["the study gives the claim, not the numbers"])
        out.append(Finding(fid, claim, says, fixed, vt, ref))
    return out


def to_json(findings: list[Finding]) -> list[dict[str, Any]]:
    return [f.to_dict() for f in findings]


def verdicts(findings: list[Finding]) -> dict[str, dict[str, str | None]]:
    """{id: {"fixed": verdict, "valthr": verdict or None, "study": verdict}} (for tests and summaries)."""
    return {f.id: {"fixed": f.fixed.verdict, "valthr": None if f.valthr is None else f.valthr.verdict, "study": f.study.verdict} for f in findings}
