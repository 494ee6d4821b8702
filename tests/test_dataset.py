"""RouteDataset: sample shapes, camera subsets, intrinsics rescaling, checks and bad files."""
from __future__ import annotations

import dataclasses
import json
import logging

import cv2
import numpy as np
import pytest
import torch

from bevbench.config import BevConfig, default_rig
from bevbench.data import format as fmt
from bevbench.data.dataset import RouteDataset, collate_batch, denormalize_images, finalize_batch
from bevbench.data.synthetic import rig_calibration, synthetic_bev, write_synthetic_dataset
from bevbench.errors import BevbenchError
from bevbench.geometry import carla_matrix, intrinsics_from_fov, project_points

BEV = BevConfig(height=24, width=20, resolution=0.8, ego_offset_px=5)
CAMS4 = ["left", "front", "right", "rear"]


def small_rig(width: int = 64, height: int = 36):
    return [dataclasses.replace(c, width=width, height=height) for c in default_rig()]


@pytest.fixture()
def tiny(tmp_path):
    """Town01 route 01 with 6 frames (64 x 36 images, 24 x 20 BEV), segments cycling straight/turn/junction."""
    write_synthetic_dataset(tmp_path, [("Town01", 1)], 6, rig=small_rig(), bev=BEV, segments=["straight", "turn", "junction"])
    return tmp_path


def test_sample_shapes_and_values(tiny):
    ds = RouteDataset(tiny, "Town01", 1, CAMS4, (36, 64))
    assert len(ds) == 6
    s = ds[2]
    assert s["images"].shape == (4, 3, 36, 64) and s["images"].dtype == torch.float32
    assert s["intrinsics"].shape == (4, 3, 3) and s["extrinsics"].shape == (4, 4, 4)
    assert s["trajectory"].shape == (1, 24, 20) and s["bev"].shape == (3, 24, 20)
    assert (s["town"], s["route"], s["frame"], s["segment"]) == ("Town01", 1, 2, "junction")
    # BEV channels are road, lane, route exactly as written; trajectory likewise
    bev, traj = synthetic_bev(24, 20, 0.3 * 2 + 1)
    assert torch.equal(s["bev"], torch.from_numpy(bev).float())
    assert torch.equal(s["trajectory"][0], torch.from_numpy(traj).float())
    # images are ImageNet-normalised RGB of the stored JPEG
    stored = fmt.read_image(fmt.image_path(fmt.route_dir(tiny, "Town01", 1), "right", 2))  # [H,W,3] RGB
    back = denormalize_images(s["images"][2]).permute(1, 2, 0).numpy()
    assert np.abs(back - stored).max() < 0.01
    assert abs(float(s["images"].mean())) < 3.0
    # extrinsics are the rig's camera-to-ego matrices
    rear = default_rig()[3]
    assert np.allclose(s["extrinsics"][3].numpy(), carla_matrix(rear.x, rear.y, rear.z, rear.pitch, rear.yaw, rear.roll), atol=1e-6)


def test_raw_samples_and_collate(tiny):
    ds = RouteDataset(tiny, "Town01", 1, CAMS4, (36, 64), raw=True)
    s = ds[0]
    assert s["images"].dtype == torch.uint8 and s["bev"].dtype == torch.uint8 and s["trajectory"].dtype == torch.uint8
    batch = finalize_batch(collate_batch([ds[i] for i in range(3)]))
    assert batch["images"].shape == (3, 4, 3, 36, 64) and batch["images"].dtype == torch.float32
    assert batch["bev"].shape == (3, 3, 24, 20) and batch["bev"].dtype == torch.float32
    assert batch["trajectory"].shape == (3, 1, 24, 20)
    assert batch["intrinsics"].shape == (3, 4, 3, 3) and batch["extrinsics"].shape == (3, 4, 4, 4)
    assert batch["frame"] == [0, 1, 2] and batch["town"] == ["Town01"] * 3 and batch["route"] == [1, 1, 1]
    assert batch["segment"] == ["straight", "turn", "junction"]
    float_ds = RouteDataset(tiny, "Town01", 1, CAMS4, (36, 64))
    assert torch.allclose(batch["images"][1], float_ds[1]["images"], atol=1e-5)


def test_camera_subset_keeps_order_and_matching_calibration(tiny):
    ds = RouteDataset(tiny, "Town01", 1, ["rear", "left"], (36, 64))
    full = RouteDataset(tiny, "Town01", 1, CAMS4, (36, 64))
    s, f = ds[1], full[1]
    assert s["images"].shape[0] == 2
    for k, name in enumerate(["rear", "left"]):
        j = CAMS4.index(name)
        assert torch.equal(s["images"][k], f["images"][j])
        assert torch.equal(s["intrinsics"][k], f["intrinsics"][j])
        assert torch.equal(s["extrinsics"][k], f["extrinsics"][j])


def test_unknown_camera_names_calibration(tiny):
    with pytest.raises(BevbenchError, match=r"calibration\.json: cameras: camera\(s\) fisheye not in .*available: ") as err:
        RouteDataset(tiny, "Town01", 1, ["front", "fisheye"], (36, 64))
    assert sorted(str(err.value).split("available: ")[1].split(", ")) == sorted(CAMS4)


def test_resize_rescales_intrinsics_point_lands_on_same_spot(tmp_path):
    """A blob drawn where an ego point projects in the stored image is where the rescaled K projects it."""
    rig = small_rig(128, 72)
    front = rig[1]
    K0 = intrinsics_from_fov(front.fov, front.width, front.height)
    E = carla_matrix(front.x, front.y, front.z, front.pitch, front.yaw, front.roll)
    point = np.array([[9.0, 1.7, 0.4]])  # ego metres: ahead, right, up
    (u0, v0), = project_points(point, K0, E)[0]
    yy, xx = np.mgrid[0:72, 0:128]
    blob = 40 + 200 * np.exp(-((xx + 0.5 - u0) ** 2 + (yy + 0.5 - v0) ** 2) / (2 * 3.0**2))
    img = np.repeat(blob[..., None], 3, -1).astype(np.uint8)
    write_synthetic_dataset(tmp_path, [("Town01", 0)], 1, rig=rig, bev=BEV, images={c.name: img for c in rig}, jpeg_quality=100)

    H, W = 48, 100  # non-uniform: sx = 0.78, sy = 0.67
    ds = RouteDataset(tmp_path, "Town01", 0, ["front"], (H, W))
    s = ds[0]
    K = s["intrinsics"][0].double().numpy()
    assert np.allclose(K[0], np.array(K0[0]) * [W / 128, 1, W / 128]) and np.allclose(K[1], np.array(K0[1]) * [1, H / 72, H / 72])
    (u, v), = project_points(point, K, s["extrinsics"][0].double().numpy())[0]
    grey = denormalize_images(s["images"][0]).mean(0).numpy() - 40  # [H,W]
    grey = np.clip(grey, 0, None)
    grey[grey < 0.2 * grey.max()] = 0
    cu = (grey * (np.arange(W) + 0.5)[None]).sum() / grey.sum()  # continuous u of the blob centre
    cv = (grey * (np.arange(H) + 0.5)[:, None]).sum() / grey.sum()
    assert abs(cu - u) < 0.3 and abs(cv - v) < 0.3
    assert abs(u0 * W / 128 - u) < 1e-6  # and the relative position is the stored one
    assert abs(u - u0) > 5  # the test would catch an unscaled K


def test_calibration_size_mismatch_is_error_naming_file(tiny):
    rdir = fmt.route_dir(tiny, "Town01", 1)
    calib = rig_calibration(small_rig(80, 36))  # says 80 wide, images are 64
    fmt.write_calibration(rdir, calib)
    with pytest.raises(BevbenchError, match=r"calibration\.json: cameras\.left\.width/height: .*80x36.*64x36"):
        RouteDataset(tiny, "Town01", 1, CAMS4, (36, 64))


def test_bev_size_mismatch_is_error_naming_file(tiny):
    meta = json.loads((tiny / fmt.MANIFEST).read_text())
    meta["bev"]["height"] = 30
    (tiny / fmt.MANIFEST).write_text(json.dumps(meta))
    with pytest.raises(BevbenchError, match=r"bev/000000\.png.*20x30"):
        RouteDataset(tiny, "Town01", 1, CAMS4, (36, 64))


def test_missing_image_is_error_naming_file(tiny):
    path = fmt.image_path(fmt.route_dir(tiny, "Town01", 1), "front", 3)
    path.unlink()
    with pytest.raises(BevbenchError, match=r"images/front/000003\.jpg: missing file"):
        RouteDataset(tiny, "Town01", 1, CAMS4, (36, 64))
    # a camera that is not loaded does not matter
    assert len(RouteDataset(tiny, "Town01", 1, ["left", "rear"], (36, 64))) == 6


def test_corrupt_image_is_error_naming_file(tiny):
    path = fmt.image_path(fmt.route_dir(tiny, "Town01", 1), "rear", 4)
    data = path.read_bytes()
    path.write_bytes(data[:20] + bytes(len(data) // 3))  # header then zeros: not decodable
    ds = RouteDataset(tiny, "Town01", 1, CAMS4, (36, 64))  # build-time check is only a cheap stat
    ds[3]
    with pytest.raises(BevbenchError, match=r"images/rear/000004\.jpg: corrupt or unreadable image"):
        ds[4]


def test_skip_bad_drops_and_substitutes_frames_and_logs(tiny, caplog):
    rdir = fmt.route_dir(tiny, "Town01", 1)
    (rdir / fmt.CHECKSUMS).unlink()  # a route written before checksums: build-time checks are a stat per file
    fmt.bev_path(rdir, 1).unlink()  # missing -> dropped at build time
    fmt.image_path(rdir, "left", 2).write_bytes(b"")  # empty -> dropped at build time
    fmt.trajectory_path(rdir, 4).write_bytes(b"not a png at all")  # corrupt -> substituted at read time
    with caplog.at_level(logging.WARNING, logger="bevbench.data.dataset"):
        ds = RouteDataset(tiny, "Town01", 1, CAMS4, (36, 64), skip_bad=True)
        assert ds.skipped == 2 and len(ds) == 4 and ds.frames == [0, 3, 4, 5]
        assert "skipped 2 of 6 frames" in caplog.text
        s = ds[2]  # frame 4 is corrupt: the next good frame comes instead
        assert s["frame"] == 5 and ds.read_failures == 1
        assert "trajectory/000004.png" in caplog.text
        assert ds[2]["frame"] == 5 and ds.read_failures == 1  # remembered, not retried
        assert ds[3]["frame"] == 5
    with pytest.raises(BevbenchError, match="bev/000001.png: missing file"):
        RouteDataset(tiny, "Town01", 1, CAMS4, (36, 64))


def test_skip_bad_drops_changed_files_and_verify_checks_every_read(tiny, caplog):
    rdir = fmt.route_dir(tiny, "Town01", 1)
    path = fmt.image_path(rdir, "front", 3)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] = 0x55 if data[len(data) // 2] != 0x55 else 0x56  # one byte of bit rot in the scan
    path.write_bytes(bytes(data))
    assert fmt.read_image(path).shape == (36, 64, 3)  # still decodes
    assert RouteDataset(tiny, "Town01", 1, CAMS4, (36, 64))[3]["frame"] == 3  # unverified: read as it is
    with caplog.at_level(logging.WARNING, logger="bevbench.data.dataset"):
        ds = RouteDataset(tiny, "Town01", 1, CAMS4, (36, 64), skip_bad=True)
    assert ds.skipped == 1 and ds.frames == [0, 1, 2, 4, 5]
    assert "frame 3 (images/front/000003.jpg: checksum mismatch" in caplog.text
    verified = RouteDataset(tiny, "Town01", 1, CAMS4, (36, 64), verify=True)
    assert verified[2]["frame"] == 2
    with pytest.raises(BevbenchError, match=r"images/front/000003\.jpg: checksum mismatch"):
        verified[3]
    assert RouteDataset(tiny, "Town01", 1, ["left", "rear"], (36, 64), verify=True)[3]["frame"] == 3  # front not loaded
    (rdir / fmt.CHECKSUMS).unlink()  # an older route: verify cannot check it, says so once, reads it
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="bevbench.data.dataset"):
        assert RouteDataset(tiny, "Town01", 1, CAMS4, (36, 64), verify=True)[3]["frame"] == 3
    assert "no checksums.csv" in caplog.text


def test_missing_route_folder_and_bad_size(tiny):
    with pytest.raises(BevbenchError, match="route_07: route folder not found"):
        RouteDataset(tiny, "Town01", 7, CAMS4, (36, 64))
    with pytest.raises(BevbenchError, match="image size"):
        RouteDataset(tiny, "Town01", 1, CAMS4, (0, 64))


def test_resize_with_area_and_linear_matches_opencv(tiny):
    rdir = fmt.route_dir(tiny, "Town01", 1)
    for H, W, interp in ((16, 30, cv2.INTER_AREA), (28, 50, cv2.INTER_LINEAR), (72, 128, cv2.INTER_LINEAR)):
        s = RouteDataset(tiny, "Town01", 1, ["front"], (H, W), raw=True)[0]
        want = cv2.resize(fmt.read_image(fmt.image_path(rdir, "front", 0)), (W, H), interpolation=interp)
        assert s["images"].shape == (1, H, W, 3) and np.array_equal(s["images"][0].numpy(), want)
