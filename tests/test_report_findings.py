"""The findings scorecard (bevbench.report.findings) on constructed sweeps: each claim where it must hold, where it
must fail, inconclusive with several seeds, and on the study's own numbers. Runs are frames shaped like
``Sweep.runs`` (what ``mlflow.search_runs`` gives plus label/model/loss/cameras/seed); the MLflow wiring is
tested in test_report_thresholds.py."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from bevbench.report import findings as FD
from bevbench.report.document import findings_markdown
from bevbench.report.reference import IOU, study_runs
from bevbench.report.tables import MODEL_ORDER

CH = ("road", "lane", "route")


def sweep_runs(seeds=(0,), spread: float = 0.0, edit=None, valthr: dict | None = None, blind: bool = True) -> pd.DataFrame:
    """One run per model and seed: the study's IoU (seed s shifted by ``d = spread * (s - mean seed)``), a final
    val/loss of UNet 3x CVT's and a train/loss 20% lower (shifted by d / 10), equal budgets. ``edit(row)`` changes a row in place;
    ``valthr`` {column suffix-less metric: value} adds ``_valthr`` metrics (default: none); ``blind``: blind IoU
    metrics 0.3 below the IoU (road; 0.1 for lane and route), at every threshold, so every model sees (F0)."""
    rows = []
    centre = float(np.mean(seeds))
    for label in MODEL_ORDER:
        model, loss, cams = label.split("-")
        for s in seeds:
            d = spread * (s - centre)
            row = {"run_id": f"{label}-{s}", "label": label, "model": model, "loss": loss, "cameras": int(cams[0]), "seed": s,
                   "params.train.max_steps": "250", "params.train.batch_size": "4"}
            for town in ("Town01", "Town02"):
                for k in CH:
                    row[f"metrics.{town}/iou_{k}"] = IOU[town][label][k] + d
            base = 0.1 if loss == "focal" else 0.3
            row["metrics.val/loss"] = base * (3.0 if model == "unet" else 1.0) + d / 10
            row["metrics.train/loss"] = base * (0.8 if model == "unet" else 1.0) * 0.5 + d / 10
            if valthr is not None:
                for town in ("Town01", "Town02"):
                    for k in CH:
                        row[f"metrics.{town}/iou_{k}_valthr"] = valthr.get((label, town, k), row[f"metrics.{town}/iou_{k}"] + 0.01)
            if blind:
                for town in ("Town01", "Town02"):
                    for k in CH:
                        for sfx in ("", "_valthr") if valthr is not None else ("",):
                            row[f"metrics.{town}/blind/iou_{k}{sfx}"] = row[f"metrics.{town}/iou_{k}{sfx}"] - (0.3 if k == "road" else 0.1)
            if edit:
                edit(row)
            rows.append(row)
    return pd.DataFrame(rows)


def segment_frames(cvt_turn: float = 0.8, unet_turn: float = 0.5, cvt_straight: float = 0.8, unet_straight: float = 0.75, seeds=(0,), noise: float = 0.0) -> pd.DataFrame:
    """Per-frame IoU of Town02 (4 frames per segment type per run); junction like turn."""
    rng = np.random.default_rng(1)
    rows = []
    for label in MODEL_ORDER:
        cvt = label.startswith("cvt")
        for s in seeds:
            for seg, (c, u) in {"straight": (cvt_straight, unet_straight), "turn": (cvt_turn, unet_turn), "junction": (cvt_turn, unet_turn)}.items():
                for f in range(4):
                    v = (c if cvt else u) + noise * rng.standard_normal()
                    rows.append({"town": "Town02", "route": 0, "frame": f, "segment": seg, "iou_road": v, "iou_lane": v, "iou_route": v, "label": label, "seed": s})
    return pd.DataFrame(rows)


def verdicts(runs, pf=None, town="Town02"):
    return FD.verdicts(FD.scorecard(runs, pf, town))


def fixed(runs, pf=None):
    return {k: v["fixed"] for k, v in verdicts(runs, pf).items()}


# ----------------------------------------------------------------------------------------------- comparisons
def test_judge_one_seed_by_means_several_by_intervals():
    one = lambda m: FD.Stat(m, float("nan"), 1)  # noqa: E731
    assert FD.judge(one(0.6), one(0.5)) == FD.HOLDS and FD.judge(one(0.5), one(0.6)) == FD.FAILS
    assert FD.judge(one(0.5), one(0.5)) == FD.FAILS and FD.judge(one(0.5), one(0.5), strict=False) == FD.HOLDS
    assert FD.judge(FD.Stat(0.6, 0.06, 3), FD.Stat(0.5, 0.05, 3)) == FD.OVERLAP  # 0.54 <= 0.55
    assert FD.judge(FD.Stat(0.6, 0.04, 3), FD.Stat(0.5, 0.05, 3)) == FD.HOLDS  # 0.56 > 0.55
    assert FD.judge(FD.Stat(0.4, 0.04, 3), FD.Stat(0.5, 0.05, 3)) == FD.FAILS
    assert FD.judge(FD.Stat(0.6, 0.2, 3), one(0.5)) == FD.OVERLAP  # a point inside the other's interval
    assert FD.judge(FD.Stat(0.5, 0.0, 2), FD.Stat(0.5, 0.0, 2)) == FD.FAILS  # identical values: decided on the means
    assert FD.Stat.of([0.4, 0.5, 0.6]).half == pytest.approx(4.302653 * 0.1 / np.sqrt(3), rel=1e-5)


def test_study_numbers_reproduce_their_own_claims():
    v = verdicts(study_runs())
    for fid in ("F1", "F2", "F3", "F6", "F7"):
        assert v[fid]["study"] == FD.REPRODUCED, fid
        assert v[fid]["fixed"] == FD.REPRODUCED, fid  # the same rows taken as a sweep
    assert v["F4"]["study"] == v["F5"]["study"] == FD.NOT_CHECKED  # the study gives no numbers for them
    assert v["F4"]["fixed"] == FD.NOT_CHECKED and v["F5"]["fixed"] == FD.NOT_CHECKED  # no losses, no per-frame IoU
    assert all(x["valthr"] is None for x in v.values())  # no _valthr metrics


def test_every_finding_holds_on_a_study_like_sweep():
    assert set(fixed(sweep_runs(), segment_frames()).values()) == {FD.REPRODUCED}


# ----------------------------------------------------------------------------------------------- each claim failing
def _set(label, col, value):
    """Set ``col`` of every run whose label (or, for "cvt" / "unet", model) is ``label``."""
    def edit(row):
        if label in (row["label"], row["model"]):
            row[col] = value
    return edit


@pytest.mark.parametrize(
    "fid,edit",
    [
        ("F1", _set("cvt-focal-4cam", "metrics.Town02/iou_route", 0.59)),  # one CVT below the best UNet (0.5915) on trajectory
        ("F2", _set("unet", "metrics.Town02/iou_lane", 0.30)),  # both UNets below the best CVT (0.3158) on Town02 lanes
        ("F3", _set("unet-l1-4cam", "metrics.Town02/iou_road", 0.85)),  # UNet L1 drops 0.036 < CVT L1's 0.059
        ("F4", _set("unet-focal-4cam", "metrics.val/loss", 0.12)),  # only +20%: not "well above"
        ("F4", _set("unet-l1-4cam", "metrics.train/loss", 0.2)),  # UNet's training loss above CVT's (0.15)
        ("F6", _set("cvt-l1-4cam", "metrics.Town02/iou_road", 0.86)),  # L1 mean 0.871 < focal 0.903 - 0.01
        ("F7", _set("cvt-l1-4cam", "metrics.Town02/iou_lane", 0.39)),  # 4 cams +0.033 mean IoU over 3 cams
    ],
)
def test_each_finding_fails_where_it_must(fid, edit):
    v = fixed(sweep_runs(edit=edit), segment_frames())
    assert v[fid] == FD.NOT_REPRODUCED, v
    assert all(x == FD.REPRODUCED for k, x in v.items() if k != fid), v  # the others are untouched


def test_segments_finding_fails_and_needs_per_frame():
    assert fixed(sweep_runs(), segment_frames(cvt_turn=0.5, unet_turn=0.6))["F5"] == FD.NOT_REPRODUCED  # UNet wins turns
    # CVT wins everywhere but UNet's relative result is worst on straights (-0.3) and better on turns (-0.1)
    assert fixed(sweep_runs(), segment_frames(cvt_turn=0.7, unet_turn=0.6, cvt_straight=0.9, unet_straight=0.6))["F5"] == FD.NOT_REPRODUCED
    card = {f.id: f for f in FD.scorecard(sweep_runs(), None, "Town02")}
    assert card["F5"].fixed.verdict == FD.NOT_CHECKED and "per-frame" in card["F5"].fixed.notes[0]


def test_budgets_must_match_for_the_camera_finding():
    edit = _set("cvt-l1-4cam", "params.train.max_steps", "500")
    card = {f.id: f for f in FD.scorecard(sweep_runs(edit=edit, spread=0.0), None, "Town02")}
    out = card["F7"].fixed
    assert out.verdict == FD.REPRODUCED and len(out.checks) == 2  # only the focal pair, both towns
    assert any("cvt-l1-4cam vs cvt-l1-3cam left out" in n and "train.max_steps 500 vs 250" in n for n in out.notes)


def test_missing_family_is_not_checked():
    runs = sweep_runs()
    runs = runs[runs["model"] == "cvt"]
    v = fixed(runs)
    assert v["F1"] == v["F2"] == v["F3"] == v["F4"] == FD.NOT_CHECKED
    assert v["F6"] == v["F7"] == FD.REPRODUCED


# ----------------------------------------------------------------------------------------------- seeds
def test_several_seeds_inconclusive_when_intervals_overlap():
    """Three seeds with a wide spread: the means keep the study's order but the 95% intervals overlap."""
    wide = fixed(sweep_runs(seeds=(0, 1, 2), spread=0.024), segment_frames(seeds=(0, 1, 2)))  # IoU intervals ± 0.060
    assert wide["F2"] == FD.INCONCLUSIVE  # Town02 lanes: UNet 0.396 vs CVT 0.316 (Town01's 0.265 gap holds)
    assert wide["F6"] == FD.INCONCLUSIVE and wide["F7"] == FD.INCONCLUSIVE  # margins of 0.005 and 0.002
    assert wide["F1"] == FD.REPRODUCED  # the smallest gap, 0.161, survives the spread
    assert wide["F3"] == FD.REPRODUCED  # a run's Town01-Town02 drop does not move with the seed shift
    tight = fixed(sweep_runs(seeds=(0, 1, 2), spread=0.0001), segment_frames(seeds=(0, 1, 2)))
    assert set(tight.values()) == {FD.REPRODUCED}
    # a failing comparison stays a failure when its intervals do not overlap, even with seeds
    edit = _set("cvt-l1-3cam", "metrics.Town02/iou_route", 0.3)
    assert fixed(sweep_runs(seeds=(0, 1, 2), spread=0.024, edit=edit))["F1"] == FD.NOT_REPRODUCED


def test_segment_finding_inconclusive_with_noisy_seeds():
    pf = segment_frames(cvt_turn=0.62, unet_turn=0.6, unet_straight=0.79, seeds=(0, 1, 2), noise=0.2)
    assert fixed(sweep_runs(seeds=(0, 1, 2)), pf)["F5"] == FD.INCONCLUSIVE


# ----------------------------------------------------------------------------------------------- thresholds
def test_valthr_verdicts_beside_the_fixed_ones():
    # at the selected thresholds one CVT drops below the UNets on Town02 road
    runs = sweep_runs(valthr={("cvt-focal-3cam", "Town02", "road"): 0.6})
    v = verdicts(runs, segment_frames())
    assert v["F1"] == {"fixed": FD.REPRODUCED, "valthr": FD.NOT_REPRODUCED, "study": FD.REPRODUCED}
    assert v["F2"]["valthr"] == FD.REPRODUCED
    assert v["F4"]["valthr"] == v["F4"]["fixed"] == FD.REPRODUCED  # the losses do not depend on the threshold
    assert v["F5"]["valthr"] == FD.NOT_CHECKED  # per-frame IoU exists at the fixed threshold only
    md = findings_markdown(FD.scorecard(runs, segment_frames(), "Town02"))
    assert "| F1 |" in md and "**reproduced** | not reproduced |" in md and "thresholds absent" not in md


def test_markdown_and_json_name_the_numbers():
    card = FD.scorecard(sweep_runs(), segment_frames(), "Town02")
    md = findings_markdown(card)
    assert md.startswith("## Findings") and md.count("thresholds absent") == 9  # F0-F7 and the sentence
    assert md.index("| F0 |") < md.index("| F1 |") and "cvt-l1-4cam (0.300) ≥ 0.05 (0.050): holds; IoU 0.914, blind 0.614" in md
    assert "unet-focal-4cam (0.300) > 1.5 × cvt-focal-4cam (0.150): holds; UNet +200% vs CVT (study +156%)" in md
    assert "L1 − focal -0.0047" in md
    assert "(all of them are in report.json)" in md and md.count("Town02 road: cvt-") < 16  # F1's 16 shortened
    js = FD.to_json(card)
    f1 = next(f for f in js if f["id"] == "F1")
    assert len(f1["fixed"]["checks"]) == 16 and f1["valthr"] is None
    assert {c["outcome"] for c in f1["fixed"]["checks"]} == {FD.HOLDS}


# ----------------------------------------------------------------------------------------------- F0: the models see
def test_vision_finding_one_comparison_per_model():
    card = {f.id: f for f in FD.scorecard(sweep_runs(), None, "Town02")}
    f0 = card["F0"]
    assert f0.fixed.verdict == FD.REPRODUCED and [c.a_name for c in f0.fixed.checks] == list(MODEL_ORDER)
    assert all(c.a.mean == pytest.approx(0.3) and c.b.mean == 0.05 for c in f0.fixed.checks)
    assert f0.valthr is None and f0.study.verdict == FD.NOT_CHECKED  # the study has no blind numbers
    # one model that draws its road from the route raster: road IoU only 0.03 above its blind IoU
    blind = _set("unet-l1-4cam", "metrics.Town02/blind/iou_road", IOU["Town02"]["unet-l1-4cam"]["road"] - 0.03)
    out = {f.id: f for f in FD.scorecard(sweep_runs(edit=blind), None, "Town02")}["F0"].fixed
    assert out.verdict == FD.NOT_REPRODUCED and [c.a_name for c in out.checks if c.outcome == FD.FAILS] == ["unet-l1-4cam"]
    # the report's town decides: Town01 keeps every gain at 0.3
    assert fixed(sweep_runs(edit=blind), None)["F0"] == FD.NOT_REPRODUCED
    assert FD.verdicts(FD.scorecard(sweep_runs(edit=blind), None, "Town01"))["F0"]["fixed"] == FD.REPRODUCED


def test_vision_finding_not_checked_without_blind_metrics_and_at_valthr():
    card = {f.id: f for f in FD.scorecard(sweep_runs(blind=False), None, "Town02")}
    assert card["F0"].fixed.verdict == FD.NOT_CHECKED and "blind" in card["F0"].fixed.notes[0]
    assert card["F1"].fixed.verdict == FD.REPRODUCED  # the study's claims do not need them
    # at the val-selected thresholds: the blind _valthr metrics decide (here one model's gain 0.04)
    edit = _set("cvt-focal-3cam", "metrics.Town02/blind/iou_road_valthr", IOU["Town02"]["cvt-focal-3cam"]["road"] + 0.01 - 0.04)
    v = verdicts(sweep_runs(valthr={}, edit=edit))["F0"]
    assert v["fixed"] == FD.REPRODUCED and v["valthr"] == FD.NOT_REPRODUCED


def test_vision_finding_with_seeds_is_inconclusive_near_the_margin():
    """Per seed gains 0.03, 0.05, 0.07 for one model: mean 0.05 with an interval around the margin."""
    def edit(row):
        if row["label"] == "cvt-l1-4cam":
            row["metrics.Town02/blind/iou_road"] = row["metrics.Town02/iou_road"] - (0.03 + 0.02 * row["seed"])
    assert fixed(sweep_runs(seeds=(0, 1, 2), edit=edit))["F0"] == FD.INCONCLUSIVE


def test_other_models_take_part_in_f0_only():
    """A registered model beyond the study's two (lift) is one more F0 comparison and changes no study claim."""
    runs = sweep_runs()
    extra = []
    for cams, road in ((3, 0.2), (4, 0.9)):  # lift 4cam far above 3cam: F7 would fail if lift were in it
        row = {"run_id": f"lift-{cams}", "label": f"lift-focal-{cams}cam", "model": "lift", "loss": "focal", "cameras": cams, "seed": 0,
               "params.train.max_steps": "250", "params.train.batch_size": "4"}
        for town in ("Town01", "Town02"):
            for k in CH:
                row[f"metrics.{town}/iou_{k}"] = road
                row[f"metrics.{town}/blind/iou_{k}"] = road - 0.01  # lift does not see
        extra.append(row)
    runs = pd.concat([runs, pd.DataFrame(extra)], ignore_index=True)
    card = {f.id: f for f in FD.scorecard(runs, segment_frames(), "Town02")}
    assert [c.a_name for c in card["F0"].fixed.checks][-2:] == ["lift-focal-3cam", "lift-focal-4cam"]
    assert card["F0"].fixed.verdict == FD.NOT_REPRODUCED
    assert {k: f.fixed.verdict for k, f in card.items() if k != "F0"} == {f"F{i}": FD.REPRODUCED for i in range(1, 8)}
