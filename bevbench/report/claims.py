"""The machinery of the findings scorecard (:mod:`bevbench.report.findings`): numbers over seeds, comparisons
between two of them, the verdict of a list of comparisons, and the sweep access the claims read.

Every finding is a list of *comparisons* ``A > B`` (or ``A ≥ B``) between two numbers of the sweep. A number is
a mean over seeds (one value per child run of a model, i.e. per seed) with the half-width ``h`` of its 95%
t-interval (:func:`bevbench.report.tables.mean_ci`; ``h = 0`` with one seed). A comparison

* *holds* when ``A > B`` (``A ≥ B``) on the means, and *fails* otherwise, **unless** one side has several seeds
  and the intervals ``[A - hA, A + hA]`` and ``[B - hB, B + hB]`` overlap (and are not both of zero width, i.e.
  identical values): then it *overlaps*;
* where ``B`` is scaled or shifted (``1.5 × loss``, ``IoU - 0.01``) the interval is scaled or shifted with it;
* quantities derived from several runs or metrics (differences, means over layouts, a vision gain) are formed
  per seed, on the seeds they share, and the mean / interval is taken over those per-seed values.

A finding is **reproduced** when all its comparisons hold, **not reproduced** when any fails, **inconclusive**
when none fails but some overlap, and **not checked** when the sweep lacks every run or metric it needs.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, Iterable

import pandas as pd

from bevbench.config import STUDY_MODELS
from bevbench.report.tables import mean_ci, order_models

REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE, NOT_CHECKED = "reproduced", "not reproduced", "inconclusive", "not checked"
HOLDS, FAILS, OVERLAP = "holds", "fails", "overlap"
TRAIN_TOWN, TEST_TOWN = "Town01", "Town02"
#: The study's two architectures, as the study grid names them (``bevbench.config.STUDY_MODELS``): the transformer
#: first, then the UNet. F1-F7 are claims about these two; any other registered model is only in F0.
CVT, UNET = STUDY_MODELS
_NAME = re.compile(r"^(?P<model>[a-z0-9_]+)-(?P<loss>[a-z0-9_]+)-(?P<cams>\d+)cam$")


# ----------------------------------------------------------------------------------------------- comparisons
@dataclass(frozen=True)
class Stat:
    """A mean over seeds, the half-width of its 95% interval (NaN with one value) and the number of values."""

    mean: float
    half: float
    n: int

    @classmethod
    def of(cls, values: Iterable[float]) -> "Stat":
        return cls(*mean_ci(list(values)))

    @property
    def ok(self) -> bool:
        return self.n > 0 and math.isfinite(self.mean)

    def bounds(self) -> tuple[float, float]:
        h = self.half if math.isfinite(self.half) else 0.0
        return self.mean - h, self.mean + h

    def affine(self, factor: float = 1.0, offset: float = 0.0) -> "Stat":
        return Stat(self.mean * factor + offset, self.half * abs(factor), self.n)

    def text(self) -> str:
        ci = f" ± {self.half:.3f}" if math.isfinite(self.half) else ""
        return f"{self.mean:.3f}{ci}" + (f", {self.n} seeds" if self.n > 1 else "")


def judge(a: Stat, b: Stat, strict: bool = True) -> str:
    """``holds`` / ``fails`` / ``overlap`` for the claim ``a > b`` (``a ≥ b`` when not ``strict``): module docstring."""
    (alo, ahi), (blo, bhi) = a.bounds(), b.bounds()
    if (a.n > 1 or b.n > 1) and (ahi > alo or bhi > blo) and alo <= bhi and blo <= ahi:
        return OVERLAP
    return HOLDS if (a.mean > b.mean if strict else a.mean >= b.mean) else FAILS


@dataclass(frozen=True)
class Check:
    """One comparison ``a > b`` (``relation`` ">" or "≥") of a finding, with what it is about and a note."""

    what: str
    a_name: str
    a: Stat
    relation: str
    b_name: str
    b: Stat
    note: str = ""

    @property
    def outcome(self) -> str:
        return judge(self.a, self.b, strict=self.relation == ">")

    def text(self) -> str:
        note = f"; {self.note}" if self.note else ""
        return f"{self.what}: {self.a_name} ({self.a.text()}) {self.relation} {self.b_name} ({self.b.text()}): {self.outcome}{note}"

    @property
    def margin(self) -> float:
        return self.a.mean - self.b.mean

    def to_dict(self) -> dict[str, Any]:
        side = lambda s: {"mean": _num(s.mean), "ci": _num(s.half), "n": s.n}  # noqa: E731
        return {"what": self.what, "a": self.a_name, "a_value": side(self.a), "relation": self.relation, "b": self.b_name,
                "b_value": side(self.b), "outcome": self.outcome, "note": self.note}


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


@dataclass
class Outcome:
    """The verdict of a finding under one set of numbers, its comparisons and notes (missing data ...)."""

    verdict: str
    checks: list[Check] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @classmethod
    def conclude(cls, checks: list[Check], notes: list[str]) -> "Outcome":
        outcomes = [c.outcome for c in checks]
        verdict = (NOT_CHECKED if not checks else NOT_REPRODUCED if FAILS in outcomes else INCONCLUSIVE if OVERLAP in outcomes else REPRODUCED)
        return cls(verdict, checks, list(dict.fromkeys(notes)))

    def tally(self) -> str:
        if not self.checks:
            return "; ".join(self.notes) or "no comparison"
        counts = {o: sum(c.outcome == o for c in self.checks) for o in (HOLDS, FAILS, OVERLAP)}
        n = len(self.checks)
        return f"{counts[HOLDS]} of {n} comparison{'s hold' if n > 1 else ' holds'}" + "".join(f", {counts[o]} {o}" for o in (FAILS, OVERLAP) if counts[o])

    def to_dict(self) -> dict[str, Any]:
        return {"verdict": self.verdict, "checks": [c.to_dict() for c in self.checks], "notes": self.notes}


@dataclass
class Finding:
    """One claim of the study and its verdicts: at 0.5 (``fixed``), at the val-selected thresholds (``valthr``,
    None when the runs carry none) and on the study's own numbers (``study``)."""

    id: str
    claim: str
    study_says: str
    fixed: Outcome
    valthr: Outcome | None
    study: Outcome

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "claim": self.claim, "study_says": self.study_says, "fixed": self.fixed.to_dict(),
                "valthr": None if self.valthr is None else self.valthr.to_dict(), "study": self.study.to_dict()}


# ----------------------------------------------------------------------------------------------- sweep access
@dataclass
class Inputs:
    """What the findings read: the sweep's ``runs`` (or :func:`bevbench.report.reference.study_runs`), the
    per-frame IoU of the report's ``town`` (None for the study) and the metric suffix ("" or ``_valthr``)."""

    runs: pd.DataFrame
    per_frame: pd.DataFrame | None
    town: str
    suffix: str = ""
    notes: list[str] = field(default_factory=list)

    def family(self, model: str) -> list[str]:
        return order_models(self.runs.loc[self.runs["model"] == model, "label"])

    def by_seed(self, label: str, column: str) -> pd.Series:
        """The values of ``column`` of ``label``'s runs, one per seed (finite only)."""
        if column not in self.runs.columns:
            return pd.Series(dtype=float)
        sub = self.runs[self.runs["label"] == label]
        return pd.to_numeric(sub[column], errors="coerce").groupby(sub["seed"]).mean().dropna()

    def iou(self, label: str, town: str, key: str) -> pd.Series:
        return self.by_seed(label, f"metrics.{town}/iou_{key}{self.suffix}")

    def stat(self, series: pd.Series, what: str) -> Stat | None:
        """``Stat`` of the per-seed ``series``, or None (and a note naming ``what``) when it is empty."""
        s = Stat.of(series)
        if not s.ok:
            self.notes.append(f"no {what}")
            return None
        return s

    def pairs(self, model_a: str, model_b: str, vary: str = "model") -> list[tuple[str, str]]:
        """(``a``, ``b``) labels named ``{model}-{loss}-{n}cam``: ``vary="model"`` pairs ``model_a`` with
        ``model_b`` at the same loss and cameras; ``vary="cams"`` pairs ``-{model_a}cam`` with ``-{model_b}cam``
        of the same model and loss."""
        labels = set(self.runs["label"])
        out = []
        for a in order_models(labels):
            m = _NAME.match(a)
            if not m:
                continue
            if vary == "model" and m["model"] == model_a:
                b = f"{model_b}-{m['loss']}-{m['cams']}cam"
            elif vary == "cams" and m["cams"] == model_a:
                b = f"{m['model']}-{m['loss']}-{model_b}cam"
            else:
                continue
            if b in labels:
                out.append((a, b))
        return out
