"""What ``bevbench robustness`` leaves in a report folder, as the report reads it: the file names, the catalogue's
corruption groups in their order, the channel headings, the summary table and the Robustness section of
``report.md`` (:func:`report_section`, from ``robustness.json``).

The report (:mod:`bevbench.report.document`) puts that section into every ``report.md`` it writes, and
``bevbench robustness`` (:mod:`bevbench.robustness.outputs`, a layer above the report) writes the files and
refreshes an existing ``report.md`` with :func:`update_report_md`: both use the names defined here, so the report
never imports the robustness package. :data:`GROUPS` is the catalogue's (:mod:`bevbench.robustness.catalogue`
takes it from here).
"""
from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from bevbench.config import STUDY_CHANNELS
from bevbench.io import atomic_write_text

#: The corruption groups of the catalogue, in the order of its tables (``mRR <group>`` columns).
GROUPS = ("sensor", "calibration", "image", "scene")

#: Channel headings as in the report's IoU tables (route = the paper's "Trajectory").
HEADINGS = {"road": "Road", "route": "Trajectory", "lane": "Lane"}
#: Headings of the optional channels (``bev.channels`` after the study's three), in their order.
EXTRA_HEADINGS = {"vehicle": "Vehicle", "pedestrian": "Pedestrian"}
CHANNELS = tuple(STUDY_CHANNELS)  # the study's three: mean_iou, rr and the overall mrr are over these
ALL_CHANNELS = (*CHANNELS, *EXTRA_HEADINGS)


def channels_in(columns) -> list[str]:
    """The channels with an ``iou_<channel>`` column (or ``mrr_<channel>`` key), the study's three first."""
    cols = set(columns)
    return [c for c in ALL_CHANNELS if c in CHANNELS or f"iou_{c}" in cols or f"mrr_{c}" in cols]


def _heading(c: str) -> str:
    return HEADINGS.get(c) or EXTRA_HEADINGS[c]


FILES = ("robustness.md", "robustness.tex", "robustness.csv", "robustness.png", "robustness.json")
GAIN_FIGURE = "robustness_gain.png"  # written beside FILES by bevbench.robustness (outputs.OUTPUT_FILES)
#: Under the summary table when it has the vision-gain columns (bevbench.robustness.gain computes them).
GAIN_NOTE = ("Gain mIoU = clean minus blind mIoU (every camera image the normalisation's mean image, the route raster "
             "kept); Kept mIoU = the mean share of that gain the corruptions keep, (IoU_c - IoU_blind) / (IoU_clean - "
             "IoU_blind), undefined below a gain of 0.01. A model marked (blind) draws its BEV from the route raster: its "
             "resilience rates near 1.00 mean blind, not robust.")
START, END = "<!-- robustness:start -->", "<!-- robustness:end -->"


def _f(v: float, digits: int = 3) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def has_gain(summ: dict[str, dict[str, Any]]) -> bool:
    """Whether the summary carries the vision-gain columns (runs before the blind reference do not)."""
    return any("vision_gain" in s for s in summ.values())


def _summary_rows(summ: dict[str, dict[str, Any]], groups: list[str]) -> tuple[list[str], list[list[str]]]:
    extra = [c for c in EXTRA_HEADINGS if any(f"mrr_{c}" in s for s in summ.values())]
    shown = [*HEADINGS, *extra]
    blind = any("blind_mean_iou" in s for s in summ.values())
    gain = has_gain(summ)
    head = ["Model", "Clean mIoU", *(["Blind mIoU (ratio)"] if blind else []), *(["Gain mIoU", "Kept mIoU"] if gain else []),
            *[f"mRR {_heading(c)}" for c in shown], "mRR", *[f"mRR {g}" for g in groups], "Worst corruption"]
    rows = []
    for m, s in summ.items():
        worst = f"{s['worst']} ({_f(s['worst_rr'], 2)})" if s["worst"] else "–"
        cells = [f"{_f(s.get('blind_mean_iou', math.nan))} ({_f(s.get('blind_rr', math.nan), 2)})"] if blind else []
        if gain:  # the vision gain (clean - blind mIoU) and the share of it the corruptions keep on average
            g = f"{s.get('vision_gain', math.nan):+.3f}" if np.isfinite(s.get("vision_gain", math.nan)) else "–"
            cells += [g + (" (blind)" if s.get("blind_model") else ""), _f(s.get("mean_gain_kept", math.nan), 2)]
        rows.append([m, _f(s["clean_mean_iou"]), *cells, *[_f(s.get(f"mrr_{c}", math.nan)) for c in shown], _f(s["mrr"]),
                     *[_f(s[f"mrr_{g}"]) for g in groups], worst])
    return head, rows


def markdown_table(head: list[str], rows: list[list[str]], bold: list[list[bool]] | None = None) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join([":---"] + ["---:"] * (len(head) - 1)) + "|"]
    for i, r in enumerate(rows):
        cells = [f"**{c}**" if bold and bold[i][j] and c else c for j, c in enumerate(r)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _groups(summ: dict[str, dict[str, Any]]) -> list[str]:
    return [g for g in GROUPS if any(np.isfinite(s[f"mrr_{g}"]) for s in summ.values())]


def summary_markdown(summ: dict[str, dict[str, Any]]) -> str:
    return markdown_table(*_summary_rows(summ, _groups(summ)))


def report_section(out_dir: str | Path) -> list[str]:
    """Lines of the Robustness section of ``report.md`` (between markers), or [] without ``robustness.json``."""
    path = Path(out_dir) / "robustness.json"
    if not path.is_file():
        return []
    meta = json.loads(path.read_text())
    summ = {m: {k: (math.nan if v is None else v) for k, v in meta["summary"][m].items()} for m in meta["models"]}
    rt = meta.get("runtime", {})
    return [START, "## Robustness", "",
            f"Every model under {len(meta['corruptions'])} test-time corruptions at severities "
            f"{', '.join(map(str, meta['severities']))} on {meta['frames']} frames "
            f"({rt.get('wall_s', float('nan')):.0f} s). Mean resilience rate (mRR: corrupted / clean IoU, mean over "
            "corruptions of the mean over severities) per channel and group, beside the blind reference (every camera "
            "image the normalisation's mean image) and the share of the vision gain each model keeps; details in "
            "[robustness.md](robustness.md) ([LaTeX](robustness.tex), [CSV](robustness.csv)).", "",
            summary_markdown(summ), *([GAIN_NOTE, ""] if has_gain(summ) else []),
            "![IoU against severity](robustness.png)", "",
            *([f"![share of the vision gain kept]({GAIN_FIGURE})", ""] if (Path(out_dir) / GAIN_FIGURE).is_file() else []),
            END, ""]


def update_report_md(out_dir: str | Path) -> bool:
    """Put the current Robustness section into an existing ``report.md`` (replacing an older one, else
    before its Notes, else at the end). False when there is no ``report.md``."""
    path = Path(out_dir) / "report.md"
    if not path.is_file():
        return False
    text = path.read_text()
    section = "\n".join(report_section(out_dir))
    if START in text and END in text:
        text = re.sub(re.escape(START) + r".*?" + re.escape(END) + r"\n?", lambda _: section, text, flags=re.S)
    elif "\n## Notes\n" in text:
        text = text.replace("\n## Notes\n", "\n" + section + "\n## Notes\n", 1)
    else:
        text = text.rstrip("\n") + "\n\n" + section
    atomic_write_text(path, text)
    return True
