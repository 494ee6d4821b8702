"""Figures of a sweep report (matplotlib; :mod:`bevbench.report.build` selects the Agg backend, notebooks keep theirs): inference grid, loss curves, IoU along a route with the town
map, IoU per segment type, speed against accuracy, IoU against the threshold.

Every function returns a :class:`matplotlib.figure.Figure`; :func:`save_png` writes it atomically. Colours
are shared across figures: BEV channels (:data:`CHANNEL_COLORS`), segment types (:data:`SEGMENT_COLORS`) and
models (:func:`model_color`).
"""
from __future__ import annotations

import io
import zlib
from pathlib import Path
from typing import Mapping, Sequence

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from matplotlib.patches import Patch

from bevbench.config import GRIDS
from bevbench.data.format import SEGMENTS, atomic_write_bytes
from bevbench.models import registry
from bevbench.report.tables import EXTRA_IOU_COLUMNS, IOU_COLUMNS, iou_columns, label_model, order_models, run_name

#: RGB in [0,1] of each BEV channel in composites (road, lane, route, then the optional vehicle, pedestrian),
#: drawn in that order (later on top).
CHANNEL_COLORS = {"road": (0.62, 0.62, 0.66), "lane": (1.0, 0.85, 0.1), "route": (0.85, 0.1, 0.35),
                  "vehicle": (0.2, 0.55, 1.0), "pedestrian": (0.2, 0.9, 0.85)}
#: Legend names of the channels.
CHANNEL_NAMES = {"road": "road", "lane": "lane markings", "route": "planned route", "vehicle": "vehicles", "pedestrian": "pedestrians"}
STUDY_CHANNELS = ("road", "lane", "route")
#: Segment type colours, used on the route IoU plot and the town map alike.
SEGMENT_COLORS = {"straight": "#4C72B0", "turn": "#DD8452", "junction": "#55A868"}
_MODEL_PALETTE = plt.get_cmap("tab10").colors
_OTHER_PALETTE = plt.get_cmap("tab20b").colors
_FAMILY_PALETTE = plt.get_cmap("Dark2").colors
#: Labels with a fixed colour of :data:`_MODEL_PALETTE`: the run names of every named grid (the study's six first).
GRID_LABELS = tuple(dict.fromkeys(run_name(e) for grid in GRIDS.values() for e in grid))

plt.rcParams.update({"font.size": 11, "axes.titlesize": 12, "axes.labelsize": 11, "legend.fontsize": 10})


def model_color(label: str) -> tuple[float, float, float]:
    """Fixed colour of a model label: the grids' run names (:data:`GRID_LABELS`; the study's six first) get tab10's
    colours in order, any other label one of tab20b's by a hash of its name (the same in every figure and report)."""
    if label in GRID_LABELS:
        return _MODEL_PALETTE[GRID_LABELS.index(label) % len(_MODEL_PALETTE)]
    return _OTHER_PALETTE[zlib.crc32(label.encode()) % len(_OTHER_PALETTE)]


def family_color(model: str) -> tuple[float, float, float]:
    """Fixed colour of a model name (``cvt``, ``unet``, ``lift``, ...): by its registration order."""
    names = registry.names()
    idx = names.index(model) if model in names else len(names) + zlib.crc32(model.encode()) % 4
    return _FAMILY_PALETTE[idx % len(_FAMILY_PALETTE)]


def save_png(fig, path: str | Path, dpi: int = 120) -> Path:
    """Render ``fig`` to PNG bytes and write them atomically to ``path``; closes the figure."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight", facecolor="white")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def png_is_nonblank(path: str | Path, min_std: float = 5.0) -> bool:
    """True when the PNG at ``path`` decodes and is not (nearly) a single colour (grey-level std > ``min_std``)."""
    import cv2

    data = np.fromfile(str(path), dtype=np.uint8) if Path(path).is_file() else np.zeros(0, np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE) if data.size else None
    return img is not None and min(img.shape) > 16 and float(img.std()) > min_std


def bev_composite(bev: np.ndarray, channels: Sequence[str] | None = None) -> np.ndarray:
    """BEV channels {0,1} [C,h,w] named by ``channels`` (default road, lane, route) -> RGB float [h,w,3] on a dark
    background, each channel in its :data:`CHANNEL_COLORS` colour in that order (later on top)."""
    bev = np.asarray(bev) > 0
    names = list(channels) if channels is not None else list(STUDY_CHANNELS)
    out = np.full((*bev.shape[1:], 3), 0.1)
    for name in CHANNEL_COLORS:
        if name in names:
            out[bev[names.index(name)]] = CHANNEL_COLORS[name]
    return out


def _channel_legend(channels: Sequence[str] | None = None) -> list[Patch]:
    names = list(channels) if channels is not None else list(STUDY_CHANNELS)
    return [Patch(color=CHANNEL_COLORS[k], label=CHANNEL_NAMES.get(k, k)) for k in names]


def inference_grid(
    images: Sequence[np.ndarray],
    camera_names: Sequence[str],
    trajectory: np.ndarray,
    gt: np.ndarray,
    preds: Mapping[str, np.ndarray],
    ious: Mapping[str, Mapping[str, float]] | None = None,
    title: str = "",
    channels: Sequence[str] | None = None,
    pred_channels: Mapping[str, Sequence[str]] | None = None,
    blind_preds: Mapping[str, np.ndarray] | None = None,
    blind_ious: Mapping[str, Mapping[str, float]] | None = None,
    blind_images: Mapping[str, np.ndarray] | None = None,
):
    """Paper Figures 5/6: the inputs (camera images, trajectory raster) above ground truth and each prediction, and
    below each prediction the same model's blind prediction (every camera image its normalisation's mean image, the
    route raster kept) when ``blind_preds`` is given.

    ``images``: RGB uint8 [H,W,3] per camera; ``trajectory`` {0,1} [h,w]; ``gt`` {0,1} [C,h,w] of ``channels``
    (default road, lane, route; vehicle / pedestrian get their own colours); ``preds`` label -> {0,1} [C',h,w]
    of ``pred_channels[label]`` (default ``channels``); ``ious`` label -> {"Road": x, "Trajectory": y, "Lane": z,
    ...} shown under each prediction; ``blind_preds`` / ``blind_ious`` the same for the blind input, the IoU shown
    with the vision gain on this frame (IoU minus blind IoU); ``blind_images`` label -> the blind camera image the
    model saw, RGB uint8 [H,W,3] (its mean image), drawn under the ground truth. BEV panels are forward-up.
    """
    blind = bool(blind_preds)
    n_bev = 1 + len(preds)
    width = max(2.6 * n_bev, 3.2 * (len(images) + 1))
    top_h = width / (len(images) * 16 / 9 + 1) + 0.7  # camera row: panels of 16:9 and a square trajectory
    bottom_h = width / n_bev + 1.6  # square BEV panels + titles, IoU labels and the legend
    heights = [top_h, bottom_h] + ([bottom_h] if blind else [])  # inputs, BEV with cameras, BEV blind
    fig = plt.figure(figsize=(width, sum(heights)), layout="constrained")
    subs = fig.subfigures(len(heights), 1, height_ratios=heights)
    top, bottom = subs[0], subs[1]
    axes = top.subplots(1, len(images) + 1, gridspec_kw={"width_ratios": [16 / 9] * len(images) + [1.0]})
    for ax, img, name in zip(axes, images, camera_names):
        ax.imshow(img)
        ax.set_title(f"camera: {name}")
        ax.set_axis_off()
    axes[-1].imshow(np.asarray(trajectory) > 0, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
    axes[-1].set_title("input trajectory")
    axes[-1].set_xticks([])
    axes[-1].set_yticks([])
    top.suptitle("Inputs", fontsize=12, fontweight="bold")

    pred_channels = pred_channels or {}
    panels = [("ground truth", gt, None, channels)]
    panels += [(label, p, (ious or {}).get(label), pred_channels.get(label, channels)) for label, p in preds.items()]
    _bev_row(np.atleast_1d(bottom.subplots(1, n_bev)), panels)
    bottom.suptitle("BEV (forward up): ground truth and predictions", fontsize=12, fontweight="bold")
    legend = _channel_legend(channels)
    last = bottom
    if blind:
        last = subs[2]
        baxes = np.atleast_1d(last.subplots(1, n_bev))
        _blind_input(baxes[0], blind_images or {})
        rows = []
        for label in preds:
            bi, real = (blind_ious or {}).get(label) or {}, (ious or {}).get(label) or {}
            text = {k: f"{v:.2f} (gain {round(real[k] - v, 2) + 0.0:+.2f})" if k in real else f"{v:.2f}" for k, v in bi.items()}  # no -0.00
            rows.append((f"{label}, blind", blind_preds.get(label, np.zeros_like(preds[label])), text, pred_channels.get(label, channels)))
        _bev_row(baxes[1:], rows)
        last.suptitle("Blind: every camera image the weights' mean image, the route raster kept (gain = IoU minus blind IoU)",
                      fontsize=12, fontweight="bold")
    last.legend(handles=legend, loc="outside lower center", ncols=len(legend), frameon=False)  # below the IoU captions
    if title:
        fig.suptitle(title, fontsize=13)
    return fig


def _bev_row(axes, panels) -> None:
    """BEV composites in ``axes``: (title, bev [C,h,w], {heading: IoU or text} or None, channel names) each."""
    for ax, (name, bev, iou, names) in zip(axes, panels):
        ax.imshow(bev_composite(bev, names), interpolation="nearest")
        ax.set_title(name, fontweight="bold" if name == "ground truth" else None)
        if iou:
            ax.set_xlabel("\n".join(f"{k} IoU {v:.2f}" if not isinstance(v, str) else f"{k} IoU {v}" for k, v in iou.items()), fontsize=10)
        ax.set_xticks([])
        ax.set_yticks([])


def _blind_input(ax, images: Mapping[str, np.ndarray]) -> None:
    """The blind camera input: each distinct mean image of the models' normalisations as a band, named by the models."""
    distinct: dict[bytes, tuple[np.ndarray, list[str]]] = {}
    for label, img in images.items():
        distinct.setdefault(np.asarray(img).tobytes(), (np.asarray(img), []))[1].append(label)
    if not distinct:
        ax.set_axis_off()
        return
    bands = [np.broadcast_to(img[img.shape[0] // 2, img.shape[1] // 2], (16, 28, 3)) for img, _ in distinct.values()]
    ax.imshow(np.concatenate(bands, axis=0), interpolation="nearest", aspect="auto")
    if len(distinct) > 1:
        for i, (_, labels) in enumerate(distinct.values()):
            ax.text(14, 16 * i + 8, "\n".join(labels), ha="center", va="center", fontsize=7)
    rgb = ", ".join(f"({', '.join(str(int(v)) for v in img[0, 0])})" for img, _ in distinct.values())
    ax.set_title("blind camera input")
    ax.set_xlabel(f"every camera: the mean image\nRGB {rgb}", fontsize=10)
    ax.set_xticks([])
    ax.set_yticks([])


def loss_curves(histories: Mapping[str, Mapping[str, pd.DataFrame]], losses: Mapping[str, str], min_epochs: int = 3):
    """Training (solid) and validation (dashed, squares) loss curves, one panel per loss function (their scales
    differ).

    ``histories``: label -> {"train": df, "val": df, optional "train_step": df} with columns ``step``, ``epoch``,
    ``value``; ``losses``: label -> loss name ("focal" | "l1"). Per epoch when the runs have at least
    ``min_epochs`` epochs; shorter runs (e.g. the quick preset's 250 steps in one epoch) are drawn per
    optimisation step instead: the logged step loss (smoothed) and the validation passes at their steps.
    """
    n_epochs = max((len(h.get("train", ())) for h in histories.values()), default=0)
    by_step = n_epochs < min_epochs and any(len(h.get("train_step", ())) for h in histories.values())
    kinds = [k for k in ("focal", "l1") if k in set(losses.values())] + sorted(set(losses.values()) - {"focal", "l1"})
    fig, axes = plt.subplots(1, max(len(kinds), 1), figsize=(6.5 * max(len(kinds), 1), 4.4), squeeze=False, layout="constrained")
    for ax, kind in zip(axes[0], kinds):
        epochs: set[int] = set()
        for label, hist in histories.items():
            if losses.get(label) != kind:
                continue
            color = model_color(label)
            if by_step:
                tr, va = hist.get("train_step"), hist.get("val")
                if tr is not None and len(tr):
                    smooth = tr["value"].rolling(5, min_periods=1, center=True).mean()
                    ax.plot(tr["step"], smooth, "-", color=color, lw=1.6, label=f"{label} (train)")
                if va is not None and len(va):
                    ax.plot(va["step"], va["value"], "--", color=color, marker="s", ms=6, label=f"{label} (val)")
                continue
            for split, style, marker in (("train", "-", "o"), ("val", "--", "s")):
                df = hist.get(split)
                if df is not None and len(df):
                    ax.plot(df["epoch"], df["value"], style, color=color, marker=marker, ms=5, label=f"{label} ({split})")
                    epochs.update(int(e) for e in df["epoch"])
        ax.set_title(f"{'Focal' if kind == 'focal' else 'L1' if kind == 'l1' else kind} loss")
        ax.set_xlabel("optimisation step" if by_step else "epoch")
        ax.set_ylabel("loss")
        if by_step:
            ax.set_yscale("log")
        elif epochs and len(epochs) <= 12:
            ax.set_xticks(sorted(epochs))
        else:
            ax.xaxis.get_major_locator().set_params(integer=True)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper right")
    if by_step:
        fig.suptitle("Training loss per step (solid, smoothed over 5 logs) and validation loss (dashed, squares)")
    else:
        fig.suptitle("Training (solid, circles) and validation (dashed, squares) loss per epoch")
    return fig


def _segment_runs(x: np.ndarray, segments: Sequence[str]) -> list[tuple[float, float, str]]:
    """Contiguous (x_start, x_end, segment) spans along a route (x sorted)."""
    spans = []
    if len(x) == 0:
        return spans
    start = 0
    for i in range(1, len(x) + 1):
        if i == len(x) or segments[i] != segments[start]:
            lo = x[start] - (x[start + 1] - x[start]) / 2 if start + 1 < len(x) else x[start] - 0.5
            hi = x[i - 1] + (x[i - 1] - x[i - 2]) / 2 if i - 1 > 0 else x[i - 1] + 0.5
            spans.append((float(lo), float(hi), segments[start]))
            start = i
    # make the spans touch
    for k in range(1, len(spans)):
        mid = (spans[k - 1][1] + spans[k][0]) / 2
        spans[k - 1] = (spans[k - 1][0], mid, spans[k - 1][2])
        spans[k] = (mid, spans[k][1], spans[k][2])
    return spans


def route_iou(
    per_frame: pd.DataFrame,
    models: Sequence[str],
    town_map: dict | None,
    path: pd.DataFrame | None,
    title: str = "",
):
    """Paper Figures 2b and 7: IoU of each channel along one route for ``models``, the background coloured by
    segment type, beside the town map with the route drawn in the same segment colours.

    ``per_frame``: rows of one route with columns label, frame, segment, iou_road, iou_lane, iou_route and
    optionally ``s_m`` (metres along the route; the x axis when present, else the frame number).
    ``town_map``: {"road": uint8 [H,W], "origin": (x0, y0), "resolution": m/px, "dense": None or the route
    at 1 m (x, y, s_m, segment)} or None (then other routes' frames, ``path.attrs["background"]``, sketch the
    town). ``path``: the evaluated frames' poses (x, y, segment, s_m) in metres, or None.
    """
    fig = plt.figure(figsize=(17, 7.2), layout="constrained")
    left, right = fig.subfigures(1, 2, width_ratios=[1.0, 1.35])
    # --- town map
    ax = left.subplots()
    if town_map is not None:
        road = np.asarray(town_map["road"]) > 0
        x0, y0 = town_map["origin"]
        r = town_map["resolution"]
        extent = (x0 - r / 2, x0 + (road.shape[1] - 0.5) * r, y0 + (road.shape[0] - 0.5) * r, y0 - r / 2)
        ax.imshow(np.where(road, 0.78, 0.97), cmap="gray", vmin=0, vmax=1, extent=extent, interpolation="nearest")
    dense = town_map.get("dense") if town_map is not None else None
    if path is not None and len(path):
        if "background" in path.attrs and dense is None:
            bg = path.attrs["background"]
            ax.scatter(bg["x"], bg["y"], s=2, color="0.7", label="other routes' frames")
        xy = path[["x", "y"]].to_numpy()
        if dense is not None:  # the route itself, 1 m apart, coloured by segment type
            dxy = dense[["x", "y"]].to_numpy()
            dseg = dense["segment"].astype(str).to_numpy()
            for seg in SEGMENTS:
                m = dseg == seg
                if m.any():
                    ax.scatter(dxy[m, 0], dxy[m, 1], s=5, color=SEGMENT_COLORS[seg], label=seg, zorder=2)
            ax.scatter(xy[:, 0], xy[:, 1], s=36, facecolor="white", edgecolor="black", zorder=3, label="evaluated frames")
        else:
            segs = path["segment"].astype(str).to_numpy()
            for seg in SEGMENTS:
                m = segs == seg
                if m.any():
                    ax.scatter(xy[m, 0], xy[m, 1], s=14, color=SEGMENT_COLORS[seg], label=seg, zorder=3)
            ax.plot(xy[:, 0], xy[:, 1], color="0.25", lw=0.6, zorder=2)
        ax.scatter([xy[0, 0]], [xy[0, 1]], s=140, marker="*", color="black", zorder=4, label="first frame")
        if town_map is None:
            pad = 15.0
            ax.set_xlim(xy[:, 0].min() - pad, xy[:, 0].max() + pad)
            ax.set_ylim(xy[:, 1].max() + pad, xy[:, 1].min() - pad)
    ax.set_aspect("equal")
    ax.set_xlabel("world x (m)")
    ax.set_ylabel("world y (m)")
    ax.set_title("Town map: route coloured by segment type")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", markerscale=1.5)
    else:
        ax.text(0.5, 0.5, "no dataset: route poses unknown", ha="center", va="center", transform=ax.transAxes)
    # --- IoU along the route: one row per channel (the study's three, then vehicle / pedestrian when present)
    headings = iou_columns(per_frame)
    axes = np.atleast_1d(right.subplots(len(headings), 1, sharex=True))
    xcol = "s_m" if "s_m" in per_frame.columns and per_frame["s_m"].notna().all() else "frame"
    ref = per_frame.drop_duplicates("frame").sort_values(xcol)
    if dense is not None and xcol == "s_m":  # true segment extents along the route
        ref = dense.sort_values("s_m")
    spans = _segment_runs(ref[xcol].to_numpy(dtype=float), ref["segment"].astype(str).tolist())
    present = [s for s in SEGMENTS if any(sp[2] == s for sp in spans)]
    for ax, (heading, key) in zip(axes, headings.items()):
        for lo, hi, seg in spans:
            ax.axvspan(lo, hi, color=SEGMENT_COLORS.get(seg, "0.9"), alpha=0.18, lw=0)
        for label in models:
            sub = per_frame[per_frame["label"] == label].groupby(xcol)[f"iou_{key}"].mean().sort_index()
            if len(sub):
                ax.plot(sub.index, sub.to_numpy(), color=model_color(label), lw=1.8, marker="o" if len(sub) < 40 else None, ms=3, label=label)
        ax.set_ylabel(f"{heading} IoU")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("distance along the route (m)" if xcol == "s_m" else "frame")
    handles, labels = axes[0].get_legend_handles_labels()
    handles += [Patch(color=SEGMENT_COLORS[s], alpha=0.35, label=s) for s in present]
    axes[0].legend(handles=handles, loc="lower left", ncols=min(len(handles), 5), bbox_to_anchor=(0, 1.02), frameon=False)
    right.suptitle("IoU along the route per channel")
    if title:
        fig.suptitle(title, fontsize=13)
    return fig


def segment_bars(table: pd.DataFrame):
    """IoU per segment type (x) and model (bars), one panel per channel. ``table`` from ``tables.segment_table``."""
    segs = [s for s in SEGMENTS if f"{s} Road" in table.columns]
    models = list(table.index)
    headings = list(IOU_COLUMNS) + [h for h in EXTRA_IOU_COLUMNS if any(f"{s} {h}" in table.columns for s in segs)]
    fig, axes = plt.subplots(1, len(headings), figsize=(16 * len(headings) / 3, 4.6), sharey=True, layout="constrained")
    width = 0.8 / max(len(models), 1)
    x = np.arange(len(segs))
    for ax, heading in zip(axes, headings):
        for i, label in enumerate(models):
            vals = [table.at[label, f"{s} {heading}"] if f"{s} {heading}" in table.columns else np.nan for s in segs]
            ax.bar(x - 0.4 + width * (i + 0.5), vals, width, color=model_color(label), label=label)
        ax.set_xticks(x, [f"{s}\n({int(table[f'{s} frames'].max())} frames)" if f"{s} frames" in table else s for s in segs])
        ax.set_title(f"{heading} IoU")
        ax.set_xlabel("segment type")
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("mean IoU")
    axes[0].set_ylim(0, 1.0)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside right center")
    fig.suptitle("IoU per segment type")
    return fig


def speed_accuracy(table: pd.DataFrame, device: str = "cpu", families: Mapping[str, str] | None = None):
    """Measured frames/s at batch 1 (x) against mean IoU over the channels (y): one marker per model label,
    coloured by its model (``families``: label -> model name, default the label's first part), marker area ~
    parameters."""
    families = dict(families or {})
    fig, ax = plt.subplots(figsize=(7.5, 5.0), layout="constrained")
    params = table["Params (M)"].fillna(0).to_numpy(dtype=float)
    size = 60 + 340 * params / max(params.max(), 1e-9)
    shared: dict[float, int] = {}  # children of one architecture share its frames/s: stack their names
    order = np.argsort(-table["Mean IoU"].fillna(-1).to_numpy(), kind="stable")  # stacked names top-down like their markers
    for (label, row), s in zip(table.iloc[order].iterrows(), size[order]):
        ax.scatter(row["Frames/s"], row["Mean IoU"], s=s, color=family_color(families.get(label, label_model(label))), alpha=0.85,
                   edgecolor="black")
        k = shared[row["Frames/s"]] = shared.get(row["Frames/s"], -1) + 1
        ax.annotate(label, (row["Frames/s"], row["Mean IoU"]), textcoords="offset points", xytext=(10, 6 - 12 * k), fontsize=9)
    shown = list(dict.fromkeys(families.get(m, label_model(m)) for m in table.index))
    handles = []
    for model in shown:
        rows = table[[families.get(m, label_model(m)) == model for m in table.index]]
        p = rows["Params (M)"].dropna()
        text = f"{model} ({p.min():.1f} M)" if len(p) and p.min() == p.max() else f"{model} ({p.min():.1f}-{p.max():.1f} M)" if len(p) else model
        handles.append(plt.Line2D([], [], ls="", marker="o", ms=10, color=family_color(model), mec="black", label=text))
    ax.set_xlabel(f"frames/s at batch 1 ({device}, measured once per architecture)")
    ax.set_ylabel("mean IoU (road, trajectory, lane)")
    ax.grid(alpha=0.3)
    ax.legend(handles=handles, title="model (parameters)", loc="best", fontsize=9)
    ax.set_title("Speed against accuracy (marker area ~ parameters)")
    return fig


def iou_threshold(curves: pd.DataFrame, selected: pd.DataFrame, fixed: float = 0.5, title: str = ""):
    """Dataset-level IoU against the threshold, one panel per channel, one line per model; the fixed threshold
    as a dashed vertical line and each model's validation-selected threshold as a diamond on its curve.

    ``curves``: columns label, threshold, road, lane, route (the mean over seeds, ``thresholds.curve_means``; a
    vehicle / pedestrian column adds a panel); ``selected``: label -> road, lane, route ... thresholds
    (``thresholds.selected_thresholds``; NaN: none marked).
    """
    headings = iou_columns(curves, "{key}")
    fig, axes = plt.subplots(1, len(headings), figsize=(16 * len(headings) / 3, 4.8), sharey=True, layout="constrained")
    labels = order_models(curves["label"])
    for ax, (heading, key) in zip(axes, headings.items()):
        for label in labels:
            sub = curves[curves["label"] == label].sort_values("threshold")
            x, y = sub["threshold"].to_numpy(float), sub[key].to_numpy(float)
            ax.plot(x, y, "-", color=model_color(label), lw=1.8, label=label)
            t = selected.at[label, key] if label in selected.index and key in selected.columns else np.nan
            if np.isfinite(t) and len(x):
                ax.plot([t], [np.interp(t, x, y)], "D", color=model_color(label), ms=8, mec="black", zorder=4)
        ax.axvline(fixed, color="0.3", ls="--", lw=1.2)
        ax.set_title(f"{heading} IoU")
        ax.set_xlabel("threshold on the sigmoid probability")
        ax.set_xlim(0, 1)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("dataset-level IoU")
    axes[0].set_ylim(0, 1.02)
    handles, names = axes[0].get_legend_handles_labels()
    handles += [plt.Line2D([], [], color="0.3", ls="--", label=f"fixed threshold {fixed:g}"),
                plt.Line2D([], [], ls="", marker="D", color="0.6", mec="black", ms=8, label="validation-selected threshold")]
    fig.legend(handles=handles, loc="outside right center")
    fig.suptitle(title or "IoU against the threshold")
    return fig
