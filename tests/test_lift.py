"""The Simple-BEV-style lifting model (bevbench/models/lift.py) at tiny sizes with random weights: projection
conventions, the sampler against grid_sample, camera permutation, frustum locality, gradients, calibration errors,
shapes, parameter counts and the registry entry."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from bevbench.errors import BevbenchError
from bevbench.geometry import BevGrid, carla_matrix, intrinsics_from_fov, project_points
from bevbench.models.lift import (LiftConfig, LiftNet, build_lift, check_options, project_to_cameras,
                                  sampling_plan, voxel_centres)
from bevbench.models.registry import BuildSpec, get

H, W = 48, 80  # loader images
GRID = BevGrid(height=24, width=20, resolution=1.0, ego_offset_px=6)  # 17.5 m ahead, 6 m behind, 10 m each side
NAMES = ("left", "front", "right", "rear", "side")
POSES = [  # the study's rig + one pitched, rolled extra camera
    (1.2, -0.25, 1.3, 0.0, -45.0, 0.0),
    (1.2, 0.0, 1.3, 0.0, 0.0, 0.0),
    (1.2, 0.25, 1.3, 0.0, 45.0, 0.0),
    (-1.5, 0.0, 1.3, 0.0, 180.0, 0.0),
    (0.0, 0.9, 1.6, -10.0, 80.0, 3.0),
]
TINY = dict(taps=(3, 4), feat_channels=8, z_levels=3, z_min=-0.25, z_max=2.0, bev_channels=(8, 16),
            bev_blocks=(1, 1), route_channels=4)


@pytest.fixture(autouse=True, scope="module")
def _threads(one_torch_thread):
    yield


def calib(n: int, b: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    K = torch.tensor(intrinsics_from_fov(90.0, W, H), dtype=torch.float32)
    E = torch.stack([torch.tensor(carla_matrix(*p), dtype=torch.float32) for p in POSES[:n]])
    return K.expand(b, n, 3, 3).clone(), E.expand(b, n, 4, 4).clone()


def make_batch(n: int, b: int = 1, grid: BevGrid = GRID, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    K, E = calib(n, b)
    return {
        "images": torch.randn(b, n, 3, H, W, generator=g),
        "intrinsics": K,
        "extrinsics": E,
        "trajectory": (torch.rand(b, 1, grid.height, grid.width, generator=g) > 0.9).float(),
    }


def tiny(n: int = 4, grid: BevGrid = GRID, **kw) -> LiftNet:
    torch.manual_seed(0)
    return LiftNet(grid, (H, W), camera_names=NAMES[:n], backbone="tf_efficientnet_lite0",
                   **{**TINY, **kw}).eval()


@pytest.fixture(scope="module")
def net4() -> LiftNet:
    return tiny(4)


# ------------------------------------------------------------------------------------------------ geometry
def test_projection_matches_geometry():
    """Ego points into every camera (pitched and rolled too) land where bevbench.geometry.project_points puts them;
    a point on the front camera's optical axis lands on the principal point, one to the right and below to the right
    of and below it; behind-camera and off-image points are not valid."""
    K, E = calib(5)
    pts = np.array([[10.0, 2.0, 0.5], [8.0, -3.0, 0.0], [-6.0, 0.5, 1.0], [3.0, 6.0, 2.0], [20.0, 0.0, 1.3]])
    uv, valid = project_to_cameras(torch.tensor(pts, dtype=torch.float32), K, E, (H, W))  # [1,P,N,2], [1,P,N]
    for n in range(5):
        ref, depth = project_points(pts, K[0, n].double().numpy(), E[0, n].double().numpy())
        inside = (depth >= 0.1) & (ref[:, 0] >= 0) & (ref[:, 0] < W) & (ref[:, 1] >= 0) & (ref[:, 1] < H)
        assert valid[0, :, n].numpy().tolist() == inside.tolist(), n
        np.testing.assert_allclose(uv[0, inside, n].numpy(), ref[inside], atol=1e-3)
    assert bool(valid[0, :, 1].any())
    axis = torch.tensor([[21.2, 0.0, 1.3], [21.2, 1.0, 0.3]])  # on the front camera's axis; right of it and lower
    uv, valid = project_to_cameras(axis, K, E, (H, W))
    np.testing.assert_allclose(uv[0, 0, 1].numpy(), [W / 2, H / 2], atol=1e-4)
    assert uv[0, 1, 1, 0] > W / 2 and uv[0, 1, 1, 1] > H / 2 and bool(valid[0, :, 1].all())
    assert not bool(valid[0, :, 3].any())  # the rear camera sees neither


def test_voxel_centres_follow_the_bev_grid():
    """Voxel cell (i, j) at stride s is centred on BEV pixel (i s + (s-1)/2, j s + (s-1)/2) (BevGrid.pixel_to_ego)."""
    grid = BevGrid(height=12, width=8, resolution=0.5, ego_offset_px=3)
    v = voxel_centres(grid, 2, -0.5, 1.5, 3)  # [hv,wv,Z,3]
    assert tuple(v.shape) == (6, 4, 3, 3)
    for i, j in ((0, 0), (5, 3), (2, 1)):
        xy = grid.pixel_to_ego(np.array([i * 2 + 0.5, j * 2 + 0.5]))
        np.testing.assert_allclose(v[i, j, 0, :2].numpy(), xy, atol=1e-6)
    np.testing.assert_allclose(v[0, 0, :, 2].numpy(), [-0.5, 0.5, 1.5])


def test_sampling_reads_the_projected_pixel():
    """A feature map that is a linear function of the pixel position, lifted through the front camera alone: a voxel
    it sees gets the value at its projected pixel (bilinear sampling is exact on linear functions), others 0; with a
    second camera of constant features seeing the same voxels, the mean of the two."""
    net = tiny(4)
    K, E = calib(2)
    K, E = K[:, 1:], E[:, 1:]  # the front camera
    Hf, Wf, C = 6, 10, TINY["feat_channels"]
    ii, jj = torch.meshgrid(torch.arange(Hf, dtype=torch.float32), torch.arange(Wf, dtype=torch.float32), indexing="ij")
    feats = torch.zeros(1, 1, C, Hf, Wf)
    feats[0, 0, 0], feats[0, 0, 1] = jj, ii  # channel 0 = column, 1 = row of the feature cell
    lifted, vis = net.lift(feats, K, E, (H, W))  # [1,Z*C,hv,wv], [1,1,hv,wv]
    uv, valid = project_to_cameras(net.voxels.reshape(-1, 3), K, E, (H, W))  # [1,P,1,2], [1,P,1]
    x, y = uv[0, :, 0, 0] * Wf / W - 0.5, uv[0, :, 0, 1] * Hf / H - 0.5  # [P] feature-map coordinates
    inner = valid[0, :, 0] & (x >= 0) & (x <= Wf - 1) & (y >= 0) & (y <= Hf - 1)  # [P] away from the map's border
    assert int(inner.sum()) > 10
    hv, wv = net.voxel_hw
    Z = net.z_levels

    def per_voxel(t: torch.Tensor) -> torch.Tensor:  # [1,Z*C,hv,wv] -> [P,C] in voxel order (hv, wv, Z)
        return t[0].reshape(Z, C, hv, wv).permute(2, 3, 0, 1).reshape(-1, C)

    got = per_voxel(lifted)
    torch.testing.assert_close(got[inner, 0], x[inner], atol=1e-4, rtol=0)
    torch.testing.assert_close(got[inner, 1], y[inner], atol=1e-4, rtol=0)
    unseen = ~valid[0, :, 0]
    assert bool(unseen.any()) and float(got[unseen].abs().max()) == 0.0
    assert 0.0 < float(vis.mean()) < 1.0
    two = torch.cat([feats, torch.full_like(feats, 4.0)], 1)  # the same camera twice, the copy's features all 4
    mean, _ = net.lift(two, K.repeat(1, 2, 1, 1), E.repeat(1, 2, 1, 1), (H, W))
    torch.testing.assert_close(per_voxel(mean)[inner, 0], (x[inner] + 4.0) / 2, atol=1e-4, rtol=0)


@pytest.mark.parametrize("b", [1, 2])
def test_bag_sampler_equals_grid_sample(b):
    """The embedding-bag sampler (only the pairs some camera sees) equals grid_sample of every voxel in every camera
    (bilinear, zeros outside, mean over the seeing cameras), forward and gradient; per-sample calibrations."""
    net = tiny(5)
    K, E = calib(5, b)
    if b > 1:
        E[1, :, 0, 3] += 0.7  # the second sample's rig is shifted forward
        K[1, :, 0, 0] *= 1.2
    torch.manual_seed(1)
    feats = torch.randn(b, 5, TINY["feat_channels"], 6, 10, requires_grad=True)
    weight = torch.rand(b, net.z_levels * TINY["feat_channels"], *net.voxel_hw)
    out = {}
    for sampler in ("bag", "grid_sample"):
        net.sampler = sampler
        lifted, vis = net.lift(feats, K, E, (H, W))
        grad, = torch.autograd.grad((lifted * weight).sum(), feats)
        out[sampler] = (lifted, vis, grad)
    for a, r in zip(out["bag"], out["grid_sample"]):
        torch.testing.assert_close(a, r, atol=1e-5, rtol=1e-5)
    if b > 1:
        assert not torch.equal(out["bag"][0][0], out["bag"][0][1])


def test_plan_follows_the_calibration(net4):
    """The sampling plan is reused while K and E are unchanged and rebuilt when any value changes."""
    K, E = calib(4)
    net4._plan_cache = None
    p1 = net4._plan(K, E, (H, W), (6, 10))
    assert net4._plan(K.clone(), E.clone(), (H, W), (6, 10)) is p1
    E2 = E.clone()
    E2[0, 1, 1, 3] += 0.3
    p2 = net4._plan(K, E2, (H, W), (6, 10))
    assert p2 is not p1 and not torch.equal(p2.w, p1.w)
    batch = make_batch(4)
    with torch.no_grad():
        y1 = net4(batch)
        batch["extrinsics"] = E2
        y2 = net4(batch)
    assert not torch.equal(y1, y2)  # a calibration corruption reaches the output


# ------------------------------------------------------------------------------------------------ the network
def test_camera_permutation_leaves_output_unchanged(net4):
    batch = make_batch(4, b=2)
    perm = [2, 0, 3, 1]
    permuted = {k: (v[:, perm] if k in ("images", "intrinsics", "extrinsics") else v) for k, v in batch.items()}
    with torch.no_grad():
        y, yp = net4(batch), net4(permuted)
    torch.testing.assert_close(y, yp, atol=1e-5, rtol=1e-5)


def test_zeroing_a_camera_changes_only_its_frustum(net4):
    """Zeroing camera k's features changes the lifted BEV cells some height level of which k sees, and leaves every
    other cell bit-identical."""
    K, E = calib(4)
    torch.manual_seed(2)
    feats = torch.randn(1, 4, TINY["feat_channels"], 6, 10)
    base, _ = net4.lift(feats, K, E, (H, W))  # [1,Z*C,hv,wv]
    _, valid = project_to_cameras(net4.voxels.reshape(-1, 3), K, E, (H, W))  # [1,P,N]
    hv, wv = net4.voxel_hw
    for k in range(4):
        zeroed = feats.clone()
        zeroed[:, k] = 0
        out, _ = net4.lift(zeroed, K, E, (H, W))
        frustum = valid[0, :, k].reshape(hv, wv, -1).any(-1)  # [hv,wv]
        changed = (out != base)[0].any(0)  # [hv,wv]
        assert bool(changed.any()), k
        assert not bool((changed & ~frustum).any()), k
        assert torch.equal(out[0][:, ~frustum], base[0][:, ~frustum])


def test_gradients_reach_the_backbone():
    """Also after an inference-mode pass (validation) on the same calibration built the reused sampling plan."""
    net = tiny(3)
    batch = make_batch(3, b=2)
    with torch.inference_mode():
        net(batch)
    net.train()
    net(batch).square().mean().backward()
    grads = [p.grad for p in net.backbone.parameters()]
    assert all(g is not None for g in grads)
    assert float(net.backbone.model.conv_stem.weight.grad.abs().sum()) > 0
    assert float(net.neck.fuse[0].weight.grad.abs().sum()) > 0


@pytest.mark.parametrize("field,names", [("intrinsics", NAMES[:4]), ("extrinsics", NAMES[:4]), ("intrinsics", ())])
def test_bad_calibration_is_one_line_naming_camera_and_field(field, names):
    net = LiftNet(GRID, (H, W), camera_names=names, backbone="tf_efficientnet_lite0", **TINY).eval()
    batch = make_batch(4, b=2)
    if field == "intrinsics":
        batch["intrinsics"][1, 2] = torch.tensor([[0.0, 0, 40], [0, 0, 24], [0, 0, 1]])  # singular K
    else:
        batch["extrinsics"][1, 2, 0, 3] = float("nan")
    with pytest.raises(BevbenchError) as err:
        net(batch)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{field}:")
    assert ("'right'" if names else "camera 2") in msg and "sample 1" in msg
    assert ("singular" if field == "intrinsics" else "non-finite") in msg


ODD = BevGrid(height=21, width=13, resolution=1.2, ego_offset_px=4)  # not square, not divisible by the stride


@pytest.mark.parametrize("n,grid", [(3, GRID), (4, GRID), (4, ODD)])
def test_output_shape(n, grid):
    """3 or 4 cameras, square or not, a grid not divisible by the voxel stride: logits [B,C,h,w]."""
    net = tiny(n, grid=grid)
    with torch.no_grad():
        y = net(make_batch(n, b=2, grid=grid))
    assert tuple(y.shape) == (2, 3, grid.height, grid.width) and bool(torch.isfinite(y).all())
    net5 = tiny(n, grid=grid, voxel_stride=3, out_channels=5)
    with torch.no_grad():
        assert tuple(net5(make_batch(n, grid=grid)).shape) == (1, 5, grid.height, grid.width)


def test_route_prior_starts_as_the_route_logit(net4):
    """The head's route row starts at zero: at initialisation the route logit is the raster's prior alone, so the
    images do not move it; road and lane do depend on them."""
    net = tiny(4)
    batch = make_batch(4)
    other = dict(batch, images=torch.randn_like(batch["images"]))
    with torch.no_grad():
        y, y2 = net(batch), net(other)
    assert torch.equal(y[:, 2], y2[:, 2])
    assert not torch.equal(y[:, 0], y2[:, 0])
    no_prior = tiny(4, route_prior=False)
    with torch.no_grad():
        assert not torch.equal(no_prior(batch)[:, 2], no_prior(other)[:, 2])


def test_route_join_off_keeps_the_raster_out_of_the_other_channels():
    """route_join=False: the raster reaches the route logit only (its prior); road and lane see the images alone."""
    net = tiny(4, route_join=False)
    batch = make_batch(4)
    other = dict(batch, trajectory=torch.roll(batch["trajectory"], 5, -1))
    with torch.no_grad():
        y, y2 = net(batch), net(other)
    assert torch.equal(y[:, :2], y2[:, :2]) and not torch.equal(y[:, 2], y2[:, 2])
    joined = tiny(4)
    with torch.no_grad():
        assert not torch.equal(joined(batch)[:, 0], joined(other)[:, 0])


def test_parameter_counts():
    """The tiny net is small and the backbone is truncated (taps (3, 4): blocks 0-3 of Lite0 only); the quick-scale
    options are about a million parameters, the paper-scale defaults a few million."""
    net = tiny(4)
    n_backbone = sum(p.numel() for p in net.backbone.parameters())
    assert 150_000 < n_backbone < 400_000  # full tf_efficientnet_lite0: 4.65 M
    assert sum(p.numel() for p in net.parameters()) - n_backbone < 100_000
    paper = build_lift(BuildSpec(BevGrid(), (144, 256), 4, NAMES[:4], 3, "efficientnet_b4", "none", LiftConfig()))
    assert 2_000_000 < sum(p.numel() for p in paper.parameters()) < 8_000_000


# ------------------------------------------------------------------------------------------------ registry
def test_registered_with_its_config():
    spec = get("lift")
    assert spec.config is LiftConfig and spec.builder is build_lift
    opts = dataclasses.replace(LiftConfig(), **{**TINY, "taps": [3, 4], "bev_channels": [8, 16], "bev_blocks": [1, 1]})
    net = spec.builder(BuildSpec(GRID, (H, W), 3, NAMES[:3], 3, "tf_efficientnet_lite0", "none", opts))
    assert isinstance(net, LiftNet) and net.input_hw is None and net.camera_names == NAMES[:3]
    x = torch.randn(2, 3, H, W)
    assert [tuple(f.shape[:2]) for f in net.encode_images(x)] == [(2, 40), (2, 80)]


@pytest.mark.parametrize("key,value", [("voxel_stride", 0), ("z_levels", 0), ("bev_channels", []),
                                       ("bev_blocks", [1]), ("z_max", -1.0), ("image_height", 10), ("sampler", "x"),
                                       ("taps", [])])
def test_bad_options_name_the_key(key, value):
    opts = dataclasses.replace(LiftConfig(), **{key: value})
    with pytest.raises(BevbenchError, match=f"model.lift.{key}"):
        check_options(opts, None)


def test_plan_weights_sum_to_one_per_seen_voxel():
    """Inside the image, the bilinear weights of a voxel's bag sum to 1 (corners off the map excepted)."""
    K, E = calib(4)
    net = tiny(4)
    uv, valid = project_to_cameras(net.voxels.reshape(-1, 3), K, E, (H, W))
    plan = sampling_plan(uv, valid, (H, W), (6, 10))
    sums = torch.zeros(plan.count.numel()).index_add_(0, torch.repeat_interleave(
        torch.arange(plan.count.numel()), plan.count * 4), plan.w)  # [B*P]
    seen = plan.count > 0
    assert float(sums[seen].max()) <= 1.0 + 1e-5 and float(sums[seen].mean()) > 0.8
    assert float(sums[~seen].abs().max()) == 0.0
