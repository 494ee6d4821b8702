"""The sample figure (the paper's Figure 3): one frame's camera images, trajectory raster and BEV targets."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from bevbench.data import format as fmt
from bevbench.errors import BevbenchError


def show_sample(root: str | Path, frame: int, out: str | Path, *, town: str | None = None, route: int | None = None) -> Path:
    """Draw frame ``frame`` of (``town``, ``route``) (default: the dataset's first route) to the PNG ``out``.

    Top row: the camera images in rig order; bottom row: the trajectory raster (model input) and the road,
    lane and route targets, then every further stored channel (the manifest's ``bev_channels``: vehicle,
    pedestrian), each positive in its own colour on a dark background (:data:`PANEL_COLOURS`),
    with the ego as a thin red arrowhead. Unknown town/route/frame is a :class:`BevbenchError` naming what exists.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    root = Path(root)
    if not root.is_dir():
        raise BevbenchError("dataset folder not found", path=root)
    routes = fmt.list_routes(root)
    if not routes:
        raise BevbenchError("no route folders", path=root)
    if town is None:
        town = routes[0][0]
    ids = [r for t, r in routes if t == town]
    if not ids:
        raise BevbenchError(f"unknown town {town!r}; the dataset has {sorted({t for t, _ in routes})}", path=root, field="--town")
    if route is None:
        route = ids[0]
    if route not in ids:
        raise BevbenchError(f"{town} has no route {route}; it has {ids}", path=root, field="--route")
    rdir = fmt.route_dir(root, town, route)
    cal = fmt.read_calibration(rdir)
    index = fmt.read_index(rdir)
    rows = index[index["frame"] == int(frame)]
    if rows.empty:
        raise BevbenchError(f"no frame {frame}; frames are 0..{int(index['frame'].max())}", path=rdir / fmt.INDEX, field="--frame")
    row = rows.iloc[0]
    images = {cam: fmt.read_image(fmt.image_path(rdir, cam, frame)) for cam in cal}
    stored = _stored_channels(root)
    bev = fmt.read_bev(fmt.bev_path(rdir, frame), channels=stored, stored=stored)  # [C,h,w]
    traj = fmt.read_trajectory(fmt.trajectory_path(rdir, frame))

    n_cam = len(images)
    cols = max(n_cam, 1 + len(stored))
    fig, axes = plt.subplots(2, cols, figsize=(3.2 * cols, 6.0), gridspec_kw={"height_ratios": [1.0, 1.6]})
    axes = np.atleast_2d(axes)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, (cam, img) in zip(axes[0], images.items()):
        ax.imshow(img)
        ax.set_title(f"{cam} camera", fontsize=10)
    # every binary panel the same way: positive = the channel's colour on a dark background
    res = _bev_resolution(root)
    ego_px = _ego_offset(root, bev.shape[1])
    panels = [("trajectory (input)", traj, PANEL_COLOURS["trajectory"])]
    panels += [(PANEL_TITLES.get(c, c), bev[i], PANEL_COLOURS[c]) for i, c in enumerate(stored)]
    for ax, (title, m, colour) in zip(axes[1], panels):
        ax.imshow(binary_panel(m, colour), interpolation="nearest")
        h, w = m.shape
        # the ego: a thin outlined arrowhead at its BEV pixel, pointing forward (up)
        ax.plot([w / 2 - 0.5], [h - 0.5 - ego_px], marker="^", markersize=7, markerfacecolor="none",
                markeredgecolor=EGO_COLOUR, markeredgewidth=1.0, linestyle="none")
        ax.set_title(title, fontsize=10)
        ax.axis("on")
        ax.set_xticks([])
        ax.set_yticks([])
        for sp in ax.spines.values():
            sp.set_color("#555555")
        if res:
            ax.set_xlabel(f"{w * res:.0f} m x {h * res:.0f} m, forward up", fontsize=8)
    fig.suptitle(f"{town} route {route:02d} frame {frame} - {row['segment']} - s = {row['s_m']:.1f} m", fontsize=11)
    fig.tight_layout(h_pad=1.6)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


#: RGB (0..1) of a positive pixel per panel; the background is :data:`PANEL_BACKGROUND`
PANEL_COLOURS = {"trajectory": (0.95, 0.95, 0.95), "road": (0.62, 0.66, 0.72), "lane": (1.0, 0.82, 0.25), "route": (0.24, 0.86, 0.59),
                 "vehicle": (0.30, 0.60, 1.0), "pedestrian": (0.95, 0.35, 0.95)}
PANEL_TITLES = {"lane": "lane markings", "route": "planned route", "vehicle": "vehicles", "pedestrian": "pedestrians"}
PANEL_BACKGROUND = (0.07, 0.08, 0.10)
EGO_COLOUR = "#ff3b3b"


def binary_panel(mask: np.ndarray, colour: tuple[float, float, float], background=PANEL_BACKGROUND) -> np.ndarray:
    """A {0,1} mask [h,w] -> RGB float [h,w,3]: ``colour`` where positive, ``background`` elsewhere."""
    m = (np.asarray(mask) > 0)[..., None]
    return np.where(m, np.asarray(colour, float), np.asarray(background, float))


def _stored_channels(root: Path) -> list[str]:
    """The dataset's stored BEV channels (manifest ``bev_channels``; the study's three without a manifest)."""
    try:
        meta = fmt.read_manifest(root)
    except BevbenchError:
        return list(fmt.CHANNELS)
    return fmt.manifest_bev_channels(meta, root / fmt.MANIFEST)


def _bev_resolution(root: Path) -> float:
    """BEV metres per pixel from the manifest (0 if unknown)."""
    try:
        return float(fmt.read_manifest(root).get("bev", {}).get("resolution", 0.0))
    except BevbenchError:
        return 0.0


def _ego_offset(root: Path, h: int) -> float:
    """The ego's pixel offset above the BEV bottom edge, from the manifest (0 if unknown)."""
    try:
        return float(fmt.read_manifest(root).get("bev", {}).get("ego_offset_px", 0))
    except BevbenchError:
        return 0.0
