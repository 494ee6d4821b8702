"""The ego as the traffic sees it: its pose at any time (:class:`EgoTrack`), when it passes each place of the
lanes it drives (:class:`EgoLanes`), and oriented-box helpers (corners, separating-axis overlap test).

World frame as everywhere (CARLA: x forward, y right, z up, metres, yaw in degrees).
"""
from __future__ import annotations

import math

import numpy as np

from bevbench.towns.actors import ActorFrame

EGO_LENGTH, EGO_WIDTH = 4.8, 2.1  # metres: the ego's footprint (as the tests' 4.8 x 2.1 m box)


class EgoTrack:
    """The ego's pose at any time: a :class:`~bevbench.towns.driver.Drive` or an array [T,4] of (t, x, y, yaw)
    rows; held at its first pose before the drive starts and at its last one after it ends."""

    def __init__(self, ego):
        if hasattr(ego, "states"):
            tt, x, y, yaw = ego.col("t"), ego.col("x"), ego.col("y"), ego.col("yaw")
        else:
            a = np.asarray(ego, np.float64)
            tt, x, y, yaw = a[:, 0], a[:, 1], a[:, 2], np.degrees(np.unwrap(np.radians(a[:, 3])))
        self.t, self.x, self.y, self.yaw = (np.asarray(v, np.float64) for v in (tt, x, y, yaw))
        self._memo: dict[float, tuple] = {}

    def pose(self, t) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """x, y (metres), yaw (degrees) at times ``t`` (any shape; scalar times are memoised)."""
        if np.ndim(t) == 0:
            hit = self._memo.get(float(t))
            if hit is None:
                if len(self._memo) > 64:
                    self._memo.clear()
                hit = self._memo[float(t)] = (np.interp(t, self.t, self.x), np.interp(t, self.t, self.y), np.interp(t, self.t, self.yaw))
            return hit
        return np.interp(t, self.t, self.x), np.interp(t, self.t, self.y), np.interp(t, self.t, self.yaw)

    def path(self) -> np.ndarray:
        return np.stack([self.x, self.y], -1)  # [T,2]

    def circles(self, t: float) -> tuple[np.ndarray, float]:
        """Three circles covering the ego's footprint at ``t``: centres [3,2] and their radius."""
        x, y, yaw = (float(v) for v in self.pose(t))
        f = np.array([math.cos(math.radians(yaw)), math.sin(math.radians(yaw))])
        c = np.array([x, y]) + np.array([-1.6, 0.0, 1.6])[:, None] * f  # [3,2]
        return c, math.hypot(EGO_LENGTH / 6, EGO_WIDTH / 2)

    def corners(self, t: float, pad: float = 0.0) -> np.ndarray:
        x, y, yaw = (float(v) for v in self.pose(t))
        return box_corners(np.array([[x, y]]), np.array([yaw]), np.array([EGO_LENGTH + 2 * pad]), np.array([EGO_WIDTH + 2 * pad]))[0]


def box_corners(xy: np.ndarray, yaw_deg: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Corners [N,4,2] of oriented boxes (as :meth:`ActorFrame.corners`)."""
    return ActorFrame(ids=np.zeros(len(xy), np.int32), xy=xy, yaw=yaw_deg, length=length, width=width).corners()


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[N] bool: do convex quads ``a`` [N,4,2] and ``b`` [N,4,2] overlap (separating axis test)."""
    axes = []
    for q in (a, b):
        e = np.roll(q, -1, axis=1) - q  # [N,4,2]
        axes.append(np.stack([-e[..., 1], e[..., 0]], -1)[:, :2])  # [N,2,2] two edge normals per rectangle
    ax = np.concatenate(axes, 1)  # [N,4,2]
    pa = np.einsum("nkd,npd->nkp", ax, a)  # [N,4 axes,4 points]
    pb = np.einsum("nkd,npd->nkp", ax, b)
    sep = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))  # [N,4]
    return ~sep.any(-1)


KEY_M = 100000.0  # edge id * KEY_M + arc length: one sortable key per lane place (edges are far shorter)


class EgoLanes:
    """When the ego passes each place of the lanes it drives: per edge, arc lengths and times of the ego's
    samples (every 0.25 s) that lie within 1.5 m of the lane centre heading the same way (cos > 0.85)."""

    def __init__(self, lines, ego: EgoTrack, step_s: float = 0.25):
        tt = np.arange(float(ego.t[0]), float(ego.t[-1]) + step_s, step_s)  # [Q]
        ex, ey, eyaw = ego.pose(tt)
        q = np.stack([ex, ey], -1)  # [Q,2]
        h = np.stack([np.cos(np.radians(eyaw)), np.sin(np.radians(eyaw))], -1)
        self.trace: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._keys: np.ndarray | None = None
        self._times = np.zeros(0)
        lo, hi = q.min(0) - 2.0, q.max(0) + 2.0
        for e in range(len(lines)):
            pts = lines.points(e)
            if np.any(pts.max(0) < lo) or np.any(pts.min(0) > hi):
                continue
            bl, bh = pts.min(0) - 1.5, pts.max(0) + 1.5
            cand = np.flatnonzero(np.all((q >= bl) & (q <= bh), axis=1))
            if not len(cand):
                continue
            d = np.hypot(pts[:, None, 0] - q[None, cand, 0], pts[:, None, 1] - q[None, cand, 1])  # [S,c]
            k = d.argmin(0)  # nearest lane sample of each ego sample
            tan = lines.tangent[lines.start[e] + k]
            ok = (d[k, np.arange(len(cand))] < 1.5) & ((tan * h[cand]).sum(1) > 0.85)
            if ok.sum() >= 2:
                self.trace[e] = (k[ok] * 0.5, tt[cand[ok]])

    def pass_time(self, edge: np.ndarray, s: np.ndarray, t: float) -> np.ndarray:
        """[N] time the ego passes arc ``s`` of ``edge`` (nan where it does not come within 3 m of that place;
        an edge the ego drives twice answers for one of its passes)."""
        if self._keys is None:
            rows = [(e * KEY_M + ss, ts) for e, (ss, ts) in self.trace.items()]
            k = np.concatenate([r[0] for r in rows]) if rows else np.zeros(0)
            v = np.concatenate([r[1] for r in rows]) if rows else np.zeros(0)
            o = np.argsort(k, kind="stable")
            self._keys, self._times = k[o], v[o]
        out = np.full(len(edge), np.nan)
        if not len(self._keys):
            return out
        q = edge * KEY_M + np.asarray(s, np.float64)  # [N]
        i = np.clip(np.searchsorted(self._keys, q), 1, len(self._keys) - 1)
        k0, k1 = self._keys[i - 1], self._keys[i]
        same = (np.floor(k0 / KEY_M) == edge) & (np.floor(k1 / KEY_M) == edge)
        w = np.clip((q - k0) / np.maximum(k1 - k0, 1e-9), 0.0, 1.0)
        inside = same & (q >= k0 - 3.0) & (q <= k1 + 3.0)
        near0 = (np.floor(k0 / KEY_M) == edge) & (np.abs(q - k0) < 3.0)  # just past the ego's last sample on the edge
        near1 = (np.floor(k1 / KEY_M) == edge) & (np.abs(q - k1) < 3.0)
        out = np.where(inside, self._times[i - 1] * (1 - w) + self._times[i] * w, out)
        out = np.where(~inside & near0, self._times[i - 1], out)
        out = np.where(~inside & ~near0 & near1, self._times[i], out)
        return out
