"""What :func:`bevbench.report.build.build_report` produced (:class:`ReportResult`): read by the document writers
(:mod:`bevbench.report.document`) and returned to the caller; plain data, so neither side imports the other."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from bevbench.report.data import Sweep
from bevbench.report.findings import Finding


@dataclass
class ReportResult:
    """What :func:`build_report` produced: the output folder, the files, the tables and the summary text."""

    out_dir: Path
    sweep: Sweep
    town: str
    files: list[Path] = field(default_factory=list)
    tables: dict[str, pd.DataFrame] = field(default_factory=dict)
    summary: str = ""
    notes: list[str] = field(default_factory=list)
    route: int | None = None
    frame: int | None = None
    findings: list[Finding] = field(default_factory=list)
    fixed_threshold: float = 0.5
    frame_reason: str = ""  # how the frame was chosen (bevbench.report.frames.pick_frame)
    timing: str = ""  # how frames/s were timed (bevbench.report.inference.Speed.describe)
