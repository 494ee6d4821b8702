"""The study's own numbers, kept as data, and the IoU table with them beside ours.

Source: *An Initial Study of Bird's-Eye View Generation for Autonomous Vehicles using Cross-View Transformers*,
Table 2 (Town01, validation route 00) and Table 3 (Town02, all test routes): dataset-level IoU per channel of
the six models, and the training section's loss curves (UNet's final validation loss 156% above CVT's).
The study's "Trajectory" column is our ``route`` channel. Keys are our run names (``{model}-{loss}-{n}cam``).

:func:`with_reference` turns the report's IoU table (:func:`bevbench.report.tables.iou_table`) into the
displayed one: each of our rows followed by the study's row of the same model (label ``<model> (study)``,
column ``source`` = ``study``; ours are ``ours``), and per channel a column ``<Heading> Δ`` = our mean minus
the study's value, blank where the study has no such model or no table for the town.
"""
from __future__ import annotations

import math

import pandas as pd

from bevbench.report.tables import IOU_COLUMNS, order_models

SOURCE = (
    "An Initial Study of Bird's-Eye View Generation for Autonomous Vehicles using Cross-View Transformers, "
    "Table 2 (Town01, route 00) and Table 3 (Town02, all routes)"
)
#: The study's table of each town.
TABLES = {"Town01": "Table 2", "Town02": "Table 3"}
#: Dataset-level IoU of the study: town -> run name -> channel key (road, route, lane) -> IoU.
IOU: dict[str, dict[str, dict[str, float]]] = {
    "Town01": {
        "cvt-focal-4cam": {"road": 0.9659, "route": 0.8650, "lane": 0.4013},
        "unet-focal-4cam": {"road": 0.9072, "route": 0.7823, "lane": 0.6972},
        "cvt-l1-4cam": {"road": 0.9731, "route": 0.8563, "lane": 0.4265},
        "unet-l1-4cam": {"road": 0.8863, "route": 0.7759, "lane": 0.6591},
        "cvt-focal-3cam": {"road": 0.9676, "route": 0.9028, "lane": 0.4321},
        "cvt-l1-3cam": {"road": 0.9593, "route": 0.8959, "lane": 0.4317},
    },
    "Town02": {
        "cvt-focal-4cam": {"road": 0.9079, "route": 0.7528, "lane": 0.2906},
        "unet-focal-4cam": {"road": 0.6978, "route": 0.5915, "lane": 0.3959},
        "cvt-l1-4cam": {"road": 0.9144, "route": 0.7808, "lane": 0.3158},
        "unet-l1-4cam": {"road": 0.6804, "route": 0.5642, "lane": 0.3809},
        "cvt-focal-3cam": {"road": 0.8981, "route": 0.7787, "lane": 0.2970},
        "cvt-l1-3cam": {"road": 0.8823, "route": 0.7935, "lane": 0.3099},
    },
}
#: The weights the study's models started from (its collector's code, gustavokcouto/bev_transformer, builds the
#: backbone with ``EfficientNet.from_pretrained('efficientnet-b4')``): the ``Weights`` cell of its rows.
STUDY_WEIGHTS = "efficientnet-b4 ImageNet (the study's code)"
#: The study's loss-curve claim: UNet's final Town01 validation loss relative to CVT's, minus one (+156%).
VAL_LOSS_EXCESS = 1.56
SOURCE_COLUMN = "source"
STUDY_SUFFIX = " (study)"


def study_value(town: str, label: str, key: str) -> float:
    """The study's IoU of ``label`` on ``town`` for channel ``key`` (road / lane / route); NaN where it has none."""
    return IOU.get(town, {}).get(label, {}).get(key, math.nan)


def study_runs() -> pd.DataFrame:
    """The study's six models as a ``runs`` frame of :class:`bevbench.report.data.Sweep` (one seed, 0): columns
    label, model, loss, cameras, seed, run_id and ``metrics.<town>/iou_<key>``, so the findings can be computed
    on the study's own numbers by the same code as on ours."""
    rows = []
    for label in order_models(IOU["Town01"]):
        model, loss, cams = label.split("-")
        row = {"run_id": f"study:{label}", "label": label, "model": model, "loss": loss, "cameras": int(cams[0]), "seed": 0}
        for town, table in IOU.items():
            for key, value in table.get(label, {}).items():
                row[f"metrics.{town}/iou_{key}"] = value
        rows.append(row)
    return pd.DataFrame(rows)


def with_reference(iou: pd.DataFrame, town: str) -> pd.DataFrame:
    """Our IoU table with the study's rows and the per-channel deltas (module docstring). A town the study has no
    table for comes back unchanged but for ``source`` (no study rows, no delta columns)."""
    out = iou.copy()
    out[SOURCE_COLUMN] = "ours"
    study = IOU.get(town)
    if not study:
        return out
    for heading, key in IOU_COLUMNS.items():
        out[f"{heading} Δ"] = [out.at[m, heading] - study_value(town, m, key) for m in out.index]
    rows = []
    for label in order_models([*out.index, *study]):
        if label in out.index:
            rows.append(out.loc[[label]])
        if label in study:
            ref = {h: study[label][k] for h, k in IOU_COLUMNS.items()}
            ref.update({f"{h} n": 1 for h in IOU_COLUMNS})
            ref[SOURCE_COLUMN] = "study"
            rows.append(pd.DataFrame([ref], index=pd.Index([label + STUDY_SUFFIX], name=out.index.name)))
    table = pd.concat(rows)
    return table[[*out.columns]]
