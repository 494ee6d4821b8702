"""The study's values beside ours (bevbench.report.reference) and how the tables render them."""
from __future__ import annotations

import io
import math

import pandas as pd
import pytest

from bevbench.report import reference as REF
from bevbench.report import tables as T


def _runs(labels, road=0.9, seeds=(0,)) -> pd.DataFrame:
    return pd.DataFrame([{"label": m, "seed": s, **{f"metrics.Town01/iou_{k}": road + 0.001 * s for k in ("road", "lane", "route")}}
                         for m in labels for s in seeds])


def test_study_values_are_the_papers_tables():
    assert REF.TABLES == {"Town01": "Table 2", "Town02": "Table 3"}
    assert set(REF.IOU["Town01"]) == set(REF.IOU["Town02"]) == set(T.MODEL_ORDER)
    assert REF.IOU["Town02"]["unet-focal-4cam"] == {"road": 0.6978, "route": 0.5915, "lane": 0.3959}
    assert REF.study_value("Town01", "cvt-l1-4cam", "lane") == 0.4265
    assert math.isnan(REF.study_value("Town03", "cvt-l1-4cam", "lane")) and math.isnan(REF.study_value("Town01", "cvt-l2-9cam", "road"))
    runs = REF.study_runs()
    assert list(runs["label"]) == list(T.MODEL_ORDER) and runs.at[4, "metrics.Town01/iou_route"] == 0.7823  # unet-focal-4cam


def test_reference_rows_and_deltas_in_md_tex_csv():
    iou = T.iou_table(_runs(["cvt-l1-4cam", "cvt-l1-4cam-wide", "unet-l1-4cam"], road=0.95, seeds=(0, 1)), "Town01")
    table = REF.with_reference(iou, "Town01")
    ours = table[table["source"] == "ours"]
    assert list(table.index) == ["cvt-focal-3cam (study)", "cvt-l1-3cam (study)", "cvt-focal-4cam (study)", "cvt-l1-4cam",
                                 "cvt-l1-4cam (study)", "unet-focal-4cam (study)", "unet-l1-4cam", "unet-l1-4cam (study)", "cvt-l1-4cam-wide"]
    assert ours.at["cvt-l1-4cam", "Road Δ"] == pytest.approx(0.9505 - 0.9731)
    assert ours.at["unet-l1-4cam", "Lane Δ"] == pytest.approx(0.9505 - 0.6591)
    assert math.isnan(ours.at["cvt-l1-4cam-wide", "Road Δ"])  # an extra grid entry: no study row, blank delta
    md = T.to_markdown(table).splitlines()
    assert md[0] == "| Model | Road | Trajectory | Lane | Road Δ | Trajectory Δ | Lane Δ |"
    row = {line.split(" | ")[0][2:]: line for line in md[2:]}
    # the study's cvt-l1-4cam road (0.973) beats ours (0.9505) but only our rows compete for bold
    assert row["*cvt-l1-4cam (study)*"] == "| *cvt-l1-4cam (study)* | 0.973 | 0.856 | 0.426 |  |  |  |"
    assert row["cvt-l1-4cam"].startswith("| cvt-l1-4cam | **0.950 ± 0.006** |") and row["cvt-l1-4cam"].endswith("| -0.023 | +0.094 | +0.524 |")
    assert row["cvt-l1-4cam-wide"].endswith("|  |  |  |")
    tex = T.to_latex(table, caption="IoU on Town01")
    assert r"\textit{cvt-l1-4cam (study)} & 0.973 & 0.856 & 0.426 &  &  &  \\" in tex
    assert r"Road $\Delta$" in tex and "cvt-l1-4cam-wide & " in tex and r"\textbf{0.950 $\pm$ 0.006}" in tex
    back = pd.read_csv(io.StringIO(T.to_csv(table))).set_index("model")
    assert back.at["cvt-l1-4cam (study)", "source"] == "study" and back.at["cvt-l1-4cam (study)", "Road"] == 0.9731
    assert back.at["cvt-l1-4cam", "Road Δ"] == pytest.approx(0.9505 - 0.9731) and pd.isna(back.at["cvt-l1-4cam (study)", "Road Δ"])


def test_town_without_study_table_unchanged():
    iou = T.iou_table(_runs(["cvt-l1-4cam"]), "Town01")
    table = REF.with_reference(iou, "Town03")
    assert list(table.index) == ["cvt-l1-4cam"] and not any(c.endswith(" Δ") for c in table.columns)
    assert T.to_markdown(table).splitlines()[0] == "| Model | Road | Trajectory | Lane |"  # `source` is never shown


def test_signed_columns_never_show_minus_zero():
    table = pd.DataFrame({"Road": [0.5, 0.6], "Road gain": [-1e-9, 0.02], "Road thr": [0.35, 0.9]}, index=pd.Index(["a", "b"], name="model"))
    md = T.to_markdown(table).splitlines()
    assert md[2] == "| a | 0.500 | +0.000 | 0.35 |" and md[3] == "| b | **0.600** | +0.020 | 0.90 |"  # thresholds never bold
