"""Optional BEV channels (vehicle, pedestrian): config, storage, loader, check-data, models, losses, metrics,
report tables, show-sample. The end-to-end sweep + report is tests/test_channels_e2e.py."""
from __future__ import annotations

import copy

import cv2
import numpy as np
import pandas as pd
import pytest
import torch

from bevbench.config import resolve, validate_channels
from bevbench.data import format as fmt
from bevbench.data.synthetic import synthetic_actors, synthetic_bev, write_synthetic_dataset
from bevbench.errors import BevbenchError

ALL = ["road", "lane", "route", "vehicle", "pedestrian"]


def _bev_cfg(channels):
    bev = copy.deepcopy(resolve("smoke").bev)
    bev.channels = list(channels)
    return bev


def _old_encode_bev(bev: np.ndarray) -> bytes:
    """The bev PNG encoder as it was before the optional channels (the byte-identity reference)."""
    rgb = np.moveaxis((bev > 0).astype(np.uint8) * 255, 0, -1)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    assert ok
    return buf.tobytes()


def _frame(c: int, seed: int = 0, h: int = 24, w: int = 32):
    rng = np.random.default_rng(seed)
    bev = (rng.random((c, h, w)) > 0.5).astype(np.uint8)  # [C,h,w]
    traj = (rng.random((h, w)) > 0.9).astype(np.uint8)
    images = {"front": rng.integers(0, 255, (16, 24, 3), dtype=np.uint8)}
    return images, bev, traj


# ----------------------------------------------------------------------------------------------- config
@pytest.mark.parametrize("bad, entry", [
    (["road", "lane"], "nothing"), (["lane", "road", "route"], "'lane'"), (["road", "lane", "route", "car"], "'car'"),
    (["road", "lane", "route", "pedestrian", "vehicle"], "'vehicle'"), (["road", "lane", "route", "vehicle", "vehicle"], "'vehicle'"),
    (["road", "lane", "route", "road"], "'road'"),
])
def test_bad_channel_lists_are_errors_naming_the_key_and_entry(bad, entry):
    with pytest.raises(BevbenchError, match="bev.channels") as exc:
        resolve("smoke", {"bev.channels": bad})
    assert entry in str(exc.value) and "\n" not in str(exc.value)
    with pytest.raises(BevbenchError, match="bev.channels"):
        resolve("smoke", {"bev.channels": ",".join(bad)})  # the CLI's --set form


def test_good_channel_lists_and_cli_exit_2(tmp_path, capsys):
    for ok in (["road", "lane", "route"], ["road", "lane", "route", "vehicle"], ["road", "lane", "route", "pedestrian"], ALL):
        assert validate_channels(ok) == ok
    from bevbench.cli import main

    rc = main(["train", "--preset", "smoke", "--data", str(tmp_path), "--set", "bev.channels=road,lane,route,bus"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "bev.channels" in err and "'bus'" in err and len(err.splitlines()) == 1


def test_traffic_variant_bundle_and_study_presets():
    for preset in ("paper", "quick", "smoke"):
        cfg = resolve(preset)
        assert cfg.generate.variant == "study" and cfg.bev.channels == ["road", "lane", "route"]
        assert cfg.generate.vehicles_per_km == 0 and cfg.generate.pedestrians_per_km == 0
        t = resolve(preset, {"generate.variant": "traffic"})
        assert t.bev.channels == ALL and t.generate.vehicles_per_km == 20 and t.generate.pedestrians_per_km == 20
        assert t.flat()["bev.channels"] == ALL  # what every run logs (config params and config.json)
        assert t.model.variant == cfg.model.variant and t.bev.height == cfg.bev.height  # the preset's other keys kept
    mixed = resolve("smoke", {"generate.variant": "traffic", "bev.channels": "road,lane,route,vehicle"})
    assert mixed.bev.channels == ["road", "lane", "route", "vehicle"] and mixed.generate.pedestrians_per_km == 20
    from bevbench.config import Config, apply_overrides

    back = apply_overrides(resolve("smoke", {"generate.variant": "traffic"}), {"generate.variant": "study"})
    assert back.bev.channels == ["road", "lane", "route"] and back.generate.vehicles_per_km == 0  # a variant replaces another
    assert Config.from_dict(resolve("smoke", {"generate.variant": "traffic"}).to_dict()).bev.channels == ALL
    with pytest.raises(BevbenchError, match="generate.variant"):
        resolve("smoke", {"generate.variant": "rush-hour"})


# ----------------------------------------------------------------------------------------------- storage
def test_format_round_trip_five_channels_bits_exact(tmp_path):
    rdir = tmp_path / "Town01" / "route_00"
    images, bev, traj = _frame(5)
    sums: dict = {}
    fmt.write_frame(rdir, 7, images, bev, traj, checksums=sums)
    assert fmt.bev_extra_path(rdir, 7).is_file()
    assert set(sums) == set(fmt.frame_relpaths(["front"], 7, bev_extra=True))
    assert "bev_extra/000007.png" in sums and "bev_extra/000007.png" not in fmt.frame_relpaths(["front"], 7)
    path = fmt.bev_path(rdir, 7)
    assert np.array_equal(fmt.read_bev(path, channels=ALL, stored=ALL), bev)
    sub = ["road", "lane", "route", "pedestrian"]
    assert np.array_equal(fmt.read_bev(path, channels=sub, stored=ALL), bev[[0, 1, 2, 4]])
    assert np.array_equal(fmt.read_bev(path), bev[:3])
    packed = cv2.imread(str(fmt.bev_extra_path(rdir, 7)), cv2.IMREAD_UNCHANGED)
    assert packed.dtype == np.uint8 and packed.ndim == 2 and packed.max() <= 3  # bit 0 vehicle, bit 1 pedestrian
    # the first three stay in the bev PNG exactly as before
    assert path.read_bytes() == _old_encode_bev(bev[:3])


def test_three_channels_byte_identical_and_no_extra_file(tmp_path):
    rdir = tmp_path / "r"
    images, bev, traj = _frame(3, seed=1)
    sums: dict = {}
    fmt.write_frame(rdir, 0, images, bev, traj, checksums=sums)
    assert fmt.bev_path(rdir, 0).read_bytes() == _old_encode_bev(bev) == fmt.encode_bev(bev)
    assert not (rdir / fmt.BEV_EXTRA).exists() and set(sums) == set(fmt.frame_relpaths(["front"], 0))
    # a synthetic 3-channel dataset's manifest carries no bev_channels (exactly as before); its frames are the study's
    root = write_synthetic_dataset(tmp_path / "ds", [("Town01", 0)], 2, bev=_bev_cfg(fmt.CHANNELS))
    meta = fmt.read_manifest(root)
    assert fmt.BEV_CHANNELS_KEY not in meta and fmt.manifest_bev_channels(meta) == list(fmt.CHANNELS)
    b, _ = synthetic_bev(meta["bev"]["height"], meta["bev"]["width"], 0.0)
    assert fmt.bev_path(fmt.route_dir(root, "Town01", 0), 0).read_bytes() == _old_encode_bev(b)


def test_manifest_helpers():
    assert fmt.bev_channels_meta(ALL) == {"bev_channels": ALL}
    with pytest.raises(BevbenchError, match="bev_channels"):
        fmt.bev_channels_meta(["road", "vehicle"])
    assert fmt.manifest_bev_channels({"bev": {"channels": ["road", "lane", "route", "vehicle"]}}) == ["road", "lane", "route", "vehicle"]
    assert fmt.manifest_bev_channels({"bev_channels": ALL, "bev": {"channels": list(fmt.CHANNELS)}}) == ALL
    assert fmt.manifest_bev_channels({}) == list(fmt.CHANNELS)


@pytest.fixture(scope="module")
def five(tmp_path_factory):
    """A 5-channel synthetic dataset at the smoke grid: two Town01 routes of 3 frames."""
    return write_synthetic_dataset(tmp_path_factory.mktemp("five") / "data", [("Town01", 0), ("Town01", 1)], 3, bev=_bev_cfg(ALL))


def test_dataset_returns_the_asked_channels(five):
    from bevbench.data.dataset import RouteDataset

    meta = fmt.read_manifest(five)
    assert meta["bev_channels"] == ALL
    h, w = meta["bev"]["height"], meta["bev"]["width"]
    for channels in (ALL, ["road", "lane", "route", "pedestrian"], list(fmt.CHANNELS)):
        ds = RouteDataset(five, "Town01", 1, ["front"], (32, 56), channels=channels, verify=True)
        s = ds[2]
        assert s["bev"].shape == (len(channels), h, w) and s["bev"].dtype == torch.float32
        b, _ = synthetic_bev(h, w, 0.3 * 2 + 1)
        full = np.concatenate([b, synthetic_actors(h, w, 0.3 * 2 + 1, ALL)])  # [5,h,w] as written
        assert np.array_equal(s["bev"].numpy().astype(np.uint8), full[[ALL.index(c) for c in channels]])
    assert full[3].any() and full[4].any()  # the synthetic frames do carry vehicles and pedestrians


def test_missing_stored_channel_is_one_line_error(tmp_path):
    from bevbench.data.datamodule import BevDataModule
    from bevbench.data.dataset import RouteDataset

    root = write_synthetic_dataset(tmp_path / "ds", [("Town01", 0)], 1, bev=_bev_cfg(["road", "lane", "route", "pedestrian"]))
    with pytest.raises(BevbenchError) as exc:
        RouteDataset(root, "Town01", 0, ["front"], (32, 56), channels=["road", "lane", "route", "vehicle"])
    msg = str(exc.value)
    assert "\n" not in msg and "dataset.json" in msg and "bev_channels" in msg and "vehicle" in msg
    cfg = resolve("smoke", {"bev.channels": ALL, "loader.train": "Town01:00"})
    with pytest.raises(BevbenchError, match=r"dataset\.json.*bev_channels.*vehicle"):
        BevDataModule(cfg, root).split_dataset("Town01:00")
    with pytest.raises(BevbenchError, match="bev_channels"):
        fmt.read_bev(fmt.bev_path(fmt.route_dir(root, "Town01", 0), 0), channels=ALL)  # manifest read from the path


def test_check_data_verifies_the_extra_files(tmp_path):
    from bevbench.data.check import add_checksums, check_dataset

    root = write_synthetic_dataset(tmp_path / "ds", [("Town01", 0)], 3, bev=_bev_cfg(ALL))
    problems, counts = check_dataset(root)
    assert problems == [] and counts["verified_files"] == counts["files"] - 1  # all but checksums.csv itself
    rdir = fmt.route_dir(root, "Town01", 0)
    extra = fmt.bev_extra_path(rdir, 1)
    packed = cv2.imread(str(extra), cv2.IMREAD_UNCHANGED)
    ok, buf = cv2.imencode(".png", packed | np.uint8(4))  # a bit no stored channel has
    extra.write_bytes(buf.tobytes())
    fmt.bev_extra_path(rdir, 2).unlink()
    problems, _ = check_dataset(root)
    by_path = {p.path: p.message for p in problems}
    assert "missing file" in by_path[str(fmt.bev_extra_path(rdir, 2))]
    assert "checksum mismatch" in by_path[str(extra)]
    unverified = {p.path: p.message for p in check_dataset(root, verify=False)[0]}
    assert "bits above" in unverified[str(extra)]
    # add-checksums on a route without them records the extra files too
    root2 = write_synthetic_dataset(tmp_path / "ds2", [("Town01", 0)], 2, bev=_bev_cfg(ALL))
    (fmt.route_dir(root2, "Town01", 0) / fmt.CHECKSUMS).unlink()
    sealed, problems = add_checksums(root2)
    assert problems == [] and len(sealed) == 1
    assert "bev_extra/000001.png" in fmt.read_checksums(sealed[0])


# ----------------------------------------------------------------------------------------------- models, losses, metrics
@pytest.mark.usefixtures("one_torch_thread")
@pytest.mark.parametrize("name", ["cvt", "unet"])
def test_models_output_one_logit_per_channel(name):
    from bevbench.training.module import build_network

    cfg = resolve("smoke", {"model.name": name, "bev.channels": ALL})
    net = build_network(cfg).eval()
    b, n, h, w = 1, 4, cfg.loader.image_height, cfg.loader.image_width
    from bevbench.data.synthetic import rig_calibration
    from bevbench.config import default_rig

    cal = rig_calibration(default_rig())
    from bevbench.geometry import scale_intrinsics

    K = torch.tensor(np.stack([scale_intrinsics(c["K"], w / c["width"], h / c["height"]) for c in cal.values()]), dtype=torch.float32)
    E = torch.tensor(np.stack([c["E"] for c in cal.values()]), dtype=torch.float32)
    batch = {"images": torch.randn(b, n, 3, h, w), "intrinsics": K[None], "extrinsics": E[None],
             "trajectory": torch.zeros(b, 1, cfg.bev.height, cfg.bev.width)}
    with torch.no_grad():
        out = net(batch)
    assert out.shape == (b, 5, cfg.bev.height, cfg.bev.width)


def test_losses_and_metrics_per_channel():
    from bevbench.training.losses import build_loss
    from bevbench.training.metrics import BevIoU, FrameIoUTable, curve_frame, summarise_frames

    cfg = resolve("smoke", {"bev.channels": ALL, "train.pos_weights": "1,3,1"})
    loss = build_loss(cfg.train, cfg.bev.channels)
    assert loss.pos_weights.flatten().tolist() == [1, 3, 1, 1, 1] and loss.weights.numel() == 5
    logits, target = torch.randn(2, 5, 8, 8), (torch.rand(2, 5, 8, 8) > 0.5).float()
    total, per = loss(logits, target)
    assert per.shape == (5,) and torch.isfinite(total)
    assert build_loss(resolve("smoke", {"train.pos_weights": "2"}).train, ALL).pos_weights.flatten().tolist() == [2] * 5
    assert build_loss(resolve("smoke", {"train.pos_weights": "1,2,3,4,5"}).train, ALL).pos_weights.flatten().tolist() == [1, 2, 3, 4, 5]
    with pytest.raises(BevbenchError, match=r"train\.pos_weights.*2 values for 5 channels"):
        build_loss(resolve("smoke", {"train.pos_weights": "1,2"}).train, ALL)
    with pytest.raises(BevbenchError, match=r"train\.channel_weights"):
        build_loss(resolve("smoke", {"train.channel_weights": "1,1,1,1"}).train, ALL)
    iou = BevIoU(0.5, ALL)
    iou.update(target, target)
    assert set(iou.compute()) == {f"iou_{c}" for c in ALL}
    table = FrameIoUTable(ALL)
    table.add({"town": "Town01", "route": 0, "frame": [0, 1], "segment": "straight"}, torch.rand(2, 5))
    df = table.frame()
    assert list(df.columns)[-5:] == [f"iou_{c}" for c in ALL]
    assert "frame_mean_iou_pedestrian" in summarise_frames(df)
    assert list(curve_frame(np.zeros((2, 5)), [0.3, 0.6], ALL).columns) == ["threshold", *ALL]


# ----------------------------------------------------------------------------------------------- report, show-sample
def test_report_tables_show_the_channels_found():
    from bevbench.report import tables as T

    runs = pd.DataFrame({"label": ["a", "b"], "seed": [0, 0],
                         **{f"metrics.Town01/iou_{c}": [0.5, 0.6] for c in fmt.CHANNELS},
                         "metrics.Town01/iou_vehicle": [np.nan, 0.4]})
    table = T.iou_table(runs, "Town01")
    assert T.value_columns(table) == ["Road", "Trajectory", "Lane", "Vehicle"]  # the study's three first
    md = T.to_markdown(table)
    assert "Vehicle" in md and "Pedestrian" not in md and "**0.400**" in md
    plain = T.iou_table(runs.drop(columns="metrics.Town01/iou_vehicle"), "Town01")
    assert T.value_columns(plain) == ["Road", "Trajectory", "Lane"]
    pf = pd.DataFrame({"label": ["a", "b"], "route": [0, 0], "frame": [3, 3], "segment": ["turn", "turn"], "seed": [0, 0],
                       **{f"iou_{c}": [0.1, 0.2] for c in ALL}})
    assert list(T.frame_table(pf, 0, 3).columns) == ["Road", "Trajectory", "Lane", "Vehicle", "Pedestrian"]
    assert "turn Pedestrian" in T.segment_table(pf).columns


def test_figures_colour_every_channel():
    from bevbench.report.figures import CHANNEL_COLORS, bev_composite
    from bevbench.training.callbacks import bev_to_rgb

    bev = np.zeros((5, 4, 4), np.uint8)
    bev[3, 0, 0] = bev[4, 1, 1] = 1
    rgb = bev_composite(bev, ALL)
    assert tuple(rgb[0, 0]) == CHANNEL_COLORS["vehicle"] and tuple(rgb[1, 1]) == CHANNEL_COLORS["pedestrian"]
    assert len({tuple(map(float, c)) for c in CHANNEL_COLORS.values()}) == 5
    t = bev_to_rgb(torch.tensor(bev, dtype=torch.float32), ALL)
    assert not np.allclose(t[0, 0], t[1, 1]) and not np.allclose(t[0, 0], t[2, 2])


def test_show_sample_renders_five_channels(five, tmp_path):
    from bevbench.data.sample_figure import show_sample

    three = write_synthetic_dataset(tmp_path / "three", [("Town01", 0)], 2, bev=_bev_cfg(fmt.CHANNELS))
    a = cv2.imread(str(show_sample(five, 1, tmp_path / "five.png")))
    b = cv2.imread(str(show_sample(three, 1, tmp_path / "three.png")))
    assert a is not None and b is not None
    assert a.shape[1] == pytest.approx(b.shape[1] * 6 / 4, rel=0.02)  # 1 + 5 BEV panels against 4 cameras
