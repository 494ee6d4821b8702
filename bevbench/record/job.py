"""What the recorder is asked to do and what it reports: :class:`RecordJob` (one town's routes into a folder) and
:class:`RouteResult` (one route's recording). Plain data, shared by the recorder and its parts (world set-up,
manifest) without any of them importing the capture loop."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from bevbench.record.traffic import TM_PORT


@dataclass
class RouteResult:
    """What one route's recording did."""

    town: str
    route_id: int
    frames: int  # frames in the route (complete) or written so far
    new_frames: int  # frames written by this call
    skipped: bool  # already complete
    bytes: int = 0


@dataclass
class RecordJob:
    """What to record: one town's routes into ``out``."""

    town: str
    out: Path
    routes_file: Path | None = None  # None: the town's embedded procedural routes
    route_ids: list[int] | None = None
    spacing_m: float | None = None  # None: the generator's spacing for the route's split (route_spacings)
    procedural: bool = False  # build the server's world from our embedded procedural town
    xodr_file: Path | None = None  # build the server's world from this OpenDRIVE file
    tm_port: int = TM_PORT  # the Traffic Manager's port (moving traffic, generate.vehicles_per_km > 0)
