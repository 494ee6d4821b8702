"""Which frame the report shows (Table 1 and the inference grid, paper Figure 5): the given ``--route`` /
``--frame``, else a frame at a T-junction, as the study's Figure 5 (a Town02 T-junction).

The dataset labels each frame's segment (``straight`` / ``turn`` / ``junction``: the ego inside a junction, going
straight through it; turns inside junctions are ``turn``), not the junction's kind, so the kind is read from the
frame's own ground truth: the number of *arms*, runs of road pixels along the border of the BEV square (three:
a T-junction; four: a crossing; two: the junction mostly out of view). The default (:func:`pick_frame`):

1. among the evaluated frames labelled ``junction`` whose ground-truth road has three arms, the one whose side
   arm (an arm on the left or right edge) is nearest the middle of that edge (the junction centred in the
   square); ties to the lower route, then the lower frame;
2. else (no dataset, or no three-armed junction frame) the middle junction frame of the lowest route that has one;
3. else the middle frame of the lowest evaluated route.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from bevbench.data import format as fmt
from bevbench.errors import BevbenchError

JUNCTION = "junction"
#: Road runs along the border shorter than this many pixels are not arms (a corner's sliver).
MIN_ARM_PX = 3


def road_arms(road: np.ndarray, min_px: int = MIN_ARM_PX) -> tuple[int, float]:
    """Arms of the road {0,1} [h,w] (forward up): the number of runs of road pixels along the square's border
    (clockwise, as one ring) of at least ``min_px`` pixels, and how far the nearest side arm's centre lies from the
    middle of its edge, as a fraction of the height (``inf`` without a side arm)."""
    road = np.asarray(road) > 0
    h, w = road.shape
    rows = np.concatenate([np.zeros(w, int), np.arange(1, h), np.full(w - 1, h - 1), np.arange(h - 2, 0, -1)])  # [P]
    cols = np.concatenate([np.arange(w), np.full(h - 1, w - 1), np.arange(w - 2, -1, -1), np.zeros(h - 2, int)])  # [P]
    ring = road[rows, cols]  # [P] clockwise from the top-left corner
    if ring.all() or not ring.any():
        return 0, float("inf")
    start = int(np.flatnonzero(~ring)[0])  # rotate so the ring starts off the road: no run wraps around
    ring, rows, cols = np.roll(ring, -start), np.roll(rows, -start), np.roll(cols, -start)
    edges = np.flatnonzero(np.diff(np.r_[0, ring.astype(int), 0]))  # run starts and ends, alternating
    arms, side = 0, float("inf")
    for a, b in zip(edges[0::2], edges[1::2]):
        if b - a < min_px:
            continue
        arms += 1
        r, c = rows[a:b].mean(), cols[a:b].mean()
        if c in (0, w - 1):  # wholly on the left or right edge: a side arm
            side = min(side, abs(r - (h - 1) / 2) / h)
    return arms, side


def _middle(frames: list[int]) -> int:
    return int(frames[len(frames) // 2])


def pick_frame(pf: pd.DataFrame, route: int | None, frame: int | None, town: str, data_dir: Path | None = None) -> tuple[int, int, str]:
    """(route, frame, why) to show: the given ones (checked against the evaluated frames), else the module's rule;
    ``why`` says how the frame was chosen (for report.md). A route or frame that was not evaluated is a
    :class:`BevbenchError` naming ``--route`` / ``--frame``."""
    if pf.empty:
        raise BevbenchError(f"no per-frame IoU for {town} in the sweep (was it evaluated?)", field="--town")
    routes = sorted(int(r) for r in pf["route"].unique())
    if route is not None and route not in routes:
        raise BevbenchError(f"route {route} not evaluated on {town}; evaluated routes: {', '.join(map(str, routes))}", field="--route")
    if frame is not None:
        route = routes[0] if route is None else route
        frames = sorted(int(f) for f in pf.loc[pf["route"] == route, "frame"].unique())
        if frame not in frames:
            raise BevbenchError(
                f"frame {frame} not evaluated on {town} route {route:02d}; frames {frames[0]}..{frames[-1]} ({len(frames)})", field="--frame")
        return int(route), int(frame), "the frame asked for (--frame)"
    seen = pf.drop_duplicates(["route", "frame"])[["route", "frame", "segment"]].astype({"route": int, "frame": int})
    if route is not None:
        seen = seen[seen["route"] == route]
    junctions = seen[seen["segment"].astype(str) == JUNCTION].sort_values(["route", "frame"])
    if len(junctions) and data_dir is not None:
        scored = []
        for r, f in junctions[["route", "frame"]].itertuples(index=False):
            path = fmt.bev_path(fmt.route_dir(data_dir, town, r), f)
            if path.is_file():
                arms, side = road_arms(fmt.read_bev(path, channels=["road"])[0])
                if arms == 3:
                    scored.append((side, r, f))
        if scored:
            _, r, f = min(scored)
            return int(r), int(f), (f"a T-junction: of the {len(junctions)} evaluated junction frames, {len(scored)} "
                                    f"{'has' if len(scored) == 1 else 'have'} three road arms in the ground truth; the one with its side arm nearest the middle")
    if len(junctions):
        r = int(junctions["route"].iloc[0])
        return r, _middle(junctions.loc[junctions["route"] == r, "frame"].tolist()), (
            f"a junction frame (the middle one of route {r:02d}); no three-armed junction found" + ("" if data_dir is not None else " (no dataset)"))
    r = routes[0] if route is None else route
    return r, _middle(sorted(seen.loc[seen["route"] == r, "frame"].tolist())), f"the middle frame of route {r:02d} (no junction frame)"
