"""Town map with routes, like the paper's Figure 2: training routes red, validation blue, test green; start
circle, end square, route ids labelled at the start. CARLA world axes: x to the right, y down (unmirrored)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from bevbench.towns.town import Route, Town

ROLE_COLORS = {"train": "#d62728", "val": "#1f4fd6", "test": "#2ca02c", "other": "#ff7f0e"}


def route_roles(town_name: str, route_ids: list[int]) -> dict[int, str]:
    """Role (train / val / test / other) of each route id from the paper config's split lists."""
    from bevbench.config import parse_route_list, resolve

    g = resolve("paper").generate
    roles = {}
    for role, spec in (("train", g.train), ("val", g.val), ("test", g.test)):
        for t, i in parse_route_list(spec):
            if t == town_name:
                roles[i] = role
    return {i: roles.get(i, "other") for i in route_ids}


def plot_town(town: Town, routes: list[Route], out: str | Path, px_m: float = 0.5) -> None:
    """Draw ``town``'s raster (road grey, sidewalk light, markings yellow/white) at ``px_m`` m/px with routes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bevbench.io import atomic_write_bytes

    r = town.raster
    f = max(1, int(round(px_m / r.resolution)))
    h, w = r.shape
    size = (max(1, w // f), max(1, h // f))

    def down(name: str) -> np.ndarray:
        return cv2.resize(r.layer(name).astype(np.float32), size, interpolation=cv2.INTER_AREA)

    img = np.ones((size[1], size[0], 3), np.float32) * np.array([0.93, 0.95, 0.90], np.float32)
    for name, col in (("sidewalk", (0.80, 0.80, 0.78)), ("shoulder", (0.62, 0.62, 0.60)), ("road", (0.45, 0.45, 0.47))):
        a = down(name)[..., None]
        img = img * (1 - a) + a * np.array(col, np.float32)
    lane = np.clip(down("lane") * 3, 0, 1)[..., None]
    img = img * (1 - lane) + lane * np.array([0.98, 0.85, 0.2], np.float32)
    for o in town.scene:
        if o.kind == "building":
            pts = ((o.footprint - r.origin) / (r.resolution * f)).astype(np.float32)
            cv2.fillPoly(img, [np.round(pts * 4).astype(np.int32)], (0.72, 0.62, 0.55), shift=2)
    x0, y0 = r.origin
    ext = [x0 - r.resolution / 2, x0 + size[0] * f * r.resolution, y0 + size[1] * f * r.resolution, y0 - r.resolution / 2]
    aspect = size[0] / size[1]
    fig, ax = plt.subplots(figsize=(10 * min(1.4, aspect), 10 / max(aspect, 0.7)), dpi=120)
    ax.imshow(np.clip(img, 0, 1), extent=ext, interpolation="bilinear")
    roles = route_roles(town.name, [rt.route_id for rt in routes])
    used = set()
    for k, rt in enumerate(routes):
        role = roles[rt.route_id]
        col = ROLE_COLORS[role]
        off = (k % 3 - 1) * 1.2  # small lateral offset so overlapping routes stay visible
        ax.plot(rt.xy[:, 0] + off, rt.xy[:, 1] + off, "-", color=col, lw=1.6, alpha=0.85, label=None if role in used else f"{role} routes")
        used.add(role)
        ax.plot(rt.xy[0, 0], rt.xy[0, 1], "o", ms=9, mfc="white", mec=col, mew=2.2)
        ax.plot(rt.xy[-1, 0], rt.xy[-1, 1], "s", ms=8, mfc=col, mec="black", mew=0.8)
        ax.annotate(f"{rt.route_id:02d}", (rt.xy[0, 0], rt.xy[0, 1]), xytext=(6, 6), textcoords="offset points", fontsize=10,
                    fontweight="bold", color=col, bbox=dict(boxstyle="round,pad=0.15", fc="white", ec=col, alpha=0.85))
    ax.plot([], [], "o", mfc="white", mec="k", label="start")
    ax.plot([], [], "s", mfc="grey", mec="k", label="end")
    ax.set_xlabel("x [m] (CARLA world)")
    ax.set_ylabel("y [m] (CARLA world, pointing down)")
    ax.set_title(f"{town.name} ({town.source}): {len(routes)} routes")
    ax.legend(loc="upper right", fontsize=9, framealpha=0.9)
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    atomic_write_bytes(out, buf.getvalue())


def plot_label_conventions(town: Town, route: Route, s_m: float, out: str | Path, resolutions=(0.2, 0.4), pose=None) -> None:
    """One frame's road / lane / route targets under the ``study`` and ``painted`` label conventions (rows) at
    each BEV resolution (columns; 192 x 192 at 0.2 m/px and the same extent at the others), as an RGB picture:
    road grey, lane white, route translucent blue. ``pose`` (x, y, yaw) defaults to the ego on the route."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bevbench.config import BevConfig
    from bevbench.geometry import BevGrid
    from bevbench.io import atomic_write_bytes
    from bevbench.towns.bev import BevTargets

    fig, axes = plt.subplots(2, len(resolutions), figsize=(3.3 * len(resolutions), 7.0), squeeze=False)
    for i, labels in enumerate(("study", "painted")):
        for j, res in enumerate(resolutions):
            size = int(round(192 * 0.2 / res))
            off = int(round(40 * 0.2 / res))
            cfg = BevConfig(height=size, width=size, resolution=res, ego_offset_px=off, labels=labels)
            t = BevTargets(town, BevGrid(size, size, res, off), cfg).targets(route, s_m, pose=pose)
            img = np.full((size, size, 3), 24, np.float32)
            img[t[0] > 0] = (96, 96, 96)
            img[t[2] > 0] = img[t[2] > 0] * 0.45 + np.array([40, 110, 235], np.float32) * 0.55
            img[t[1] > 0] = (250, 250, 250)
            ax = axes[i, j]
            ax.imshow(img.astype(np.uint8), interpolation="nearest")
            ax.set_title(f"{labels}: {res:g} m/px ({size} x {size})", fontsize=9)
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(f"{town.name} route {route.route_id:02d} at s = {s_m:.0f} m: road grey, lane white, route blue", fontsize=9)
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(out, buf.getvalue())
