"""``lift``: Simple-BEV-style lifting (Harley et al., ICRA 2023) written for bevbench: no learned depth, the
calibration does the view transform.

Data flow (B samples, N cameras, images H x W, BEV grid h x w, voxel stride s, hv x wv = ceil(h/s) x ceil(w/s),
Z height levels, feature width C_f, BEV width D, C = out_channels)::

    images [B,N,3,H,W] (--optional resize to input_hw-->) [B*N,3,H',W']
        --backbone (shared, truncated)--> f_t [B*N,C_t,H_t,W_t] per tap t
        --neck: upsample to the finest tap, concat, conv3x3-BN-ReLU, 1x1--> F [B*N,C_f,Hf,Wf]
    voxel centres [hv,wv,Z,3] (ego metres: the BEV grid at stride s, Z levels z_min..z_max), P = hv*wv*Z
        --project with the batch's K [B,N,3,3], E [B,N,4,4]--> pixels (u, v) [B,P,N,2], valid mask [B,P,N]
        --bilinear sampling of F (zeros outside), mean over the cameras that see each voxel--> [B,Z,C_f,hv,wv]
        --fold Z into channels--> lifted [B,Z*C_f,hv,wv]  (+ visibility [B,1,hv,wv]: share of Z levels seen)
    route raster [B,1,h,w] --RoutePrior (small U-Net)--> prior logit [B,1,hv,wv], route features [B,R,hv,wv]
    1x1 convs of (lifted) and (route features, visibility), summed, BN, ReLU --> [B,D_0,hv,wv]
        --residual BEV U-Net (level l: D_l channels at (hv, wv) / 2^l, BasicBlocks, added back up)--> [B,D_0,hv,wv]
        --1x1 head--> logits [B,C,hv,wv];  route channel += prior logit (the vision part corrects the prior)
        --bilinear x s, crop--> logits [B,C,h,w]

Sampling: ``grid_sample`` of every voxel in every camera computes N x P x C_f values of which most are zeros
(a voxel is seen by 1.3 of the 4 study cameras on average). The default sampler ("bag") does the same bilinear
sampling and camera mean as one weighted ``F.embedding_bag`` over the (voxel, camera) pairs that are seen (four
corners each, weight = bilinear weight / cameras seeing the voxel), and its backward as a second one over the
transposed plan; the plan depends on K, E and the sizes only, so it is built once per calibration and reused
while they stay equal. ``sampler="grid_sample"`` is the reference (equal to float rounding, tests/test_lift.py).

Projection (DESIGN.md, :func:`bevbench.geometry.project_points`): ego point p -> UE4 camera frame E^-1 p ->
OpenCV (x, y, z) -> (y, -z, x) -> K -> (u, v) in loader pixels (c = (W/2, H/2): pixel (i, j) covers
[j, j+1) x [i, i+1)). The intrinsics stay in loader pixels whatever ``input_hw`` is (normalised sampling
coordinates 2u/W - 1 do not depend on the feature map's size). A voxel is valid for a camera when its depth is
at least ``MIN_DEPTH_M`` and (u, v) lies inside the image. Intrinsics and extrinsics are the batch's own, every
forward: calibration corruptions reach the lifting.

The route prior has its own path to the route logit (the raster alone, through a small U-Net at up to 1/8 of
the grid's resolution), to which the lifted features add a correction; the head's route row starts at zero, so
at the first step the route is the prior's. Road, lane and any further channels come from the lifted features
with the route features beside them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn
from torchvision.models.resnet import BasicBlock

from bevbench.errors import BevbenchError
from bevbench.geometry import UE4_TO_OPENCV, BevGrid
from bevbench.models.backbone import build_backbone
from bevbench.models.cvt import conv_bn_relu, resize_images
from bevbench.models.registry import BuildSpec, register_model

#: Voxels closer than this along a camera's optical axis (metres) are not seen by it.
MIN_DEPTH_M = 0.1
#: Index of the route channel in the BEV channels (DESIGN.md: road, lane, route, then optional ones).
ROUTE_CHANNEL = 2
#: Voxel samplers: "bag" (one weighted embedding_bag over the seeing (voxel, camera) pairs) | "grid_sample"
#: (the reference: every voxel in every camera); equal to float rounding (tests/test_lift.py).
SAMPLERS = ("bag", "grid_sample")
#: |det K| below this (pixels^2) is a singular intrinsic matrix.
MIN_DET_K = 1e-6


@dataclass
class LiftConfig:
    """``model.lift.*``; the defaults are the ``paper`` scale (the quick preset sets its own, docs/models.md)."""

    # backbone taps (bevbench/models/backbone.py indexing): 3 = stride 8, 4 = stride 16 on EfficientNet-B4 and
    # -Lite0; joined at the finest tap's stride by the neck
    taps: list[int] = field(default_factory=lambda: [3, 4])
    # input size of the backbone: 0 x 0 = the loader's images as they are (K stays in loader pixels either way)
    image_height: int = 0
    image_width: int = 0
    feat_channels: int = 64  # C_f: image features after the neck, the channels sampled into the voxels
    voxel_stride: int = 2  # voxel cell = voxel_stride BEV pixels (quick and paper: 96 x 96 cells of 0.4 m)
    z_min: float = -0.25  # lowest voxel centre (metres above the ego origin on the ground): below the road
    z_max: float = 2.75  # highest voxel centre: above a car's roof (CARLA cars ~1.5 m, vans ~2.5 m)
    z_levels: int = 8  # Z: voxel centres evenly spaced from z_min to z_max (folded into channels)
    # BEV network (a small residual U-Net): level l at 1/2^l of the voxel grid with bev_channels[l] channels and
    # bev_blocks[l] BasicBlocks (two 3x3 conv-BN each); deeper levels are upsampled and added back
    bev_channels: list[int] = field(default_factory=lambda: [64, 128, 256])
    bev_blocks: list[int] = field(default_factory=lambda: [2, 2, 2])
    route_channels: int = 32  # width of the route prior's features joined in BEV
    route_prior: bool = True  # the route logit = the prior's logit from the raster + the vision correction
    route_join: bool = True  # also join the route prior's features in BEV (False: road, lane, ... see images only)
    visibility: bool = True  # join the fraction of height levels some camera sees, per BEV cell
    sampler: str = "bag"  # "bag" (only the pairs a camera sees) | "grid_sample" (reference, every voxel x camera)


class Join(nn.Module):
    """1x1 conv of each input, summed (= one 1x1 conv of their concatenation, without copying the large lifted
    tensor into a concatenation), BatchNorm, ReLU: [B,C_i,hv,wv] each -> [B,D,hv,wv]."""

    def __init__(self, in_channels: list[int], out_ch: int):
        super().__init__()
        self.convs = nn.ModuleList(nn.Conv2d(c, out_ch, 1, bias=False) for c in in_channels)
        self.bn = nn.BatchNorm2d(out_ch)

    def forward(self, xs: list[torch.Tensor]) -> torch.Tensor:
        y = sum(conv(x) for conv, x in zip(self.convs, xs))  # [B,D,hv,wv]
        return F.relu(self.bn(y), inplace=True)


def voxel_centres(grid: BevGrid, stride: int, z_min: float, z_max: float, z_levels: int) -> torch.Tensor:
    """Ego (x, y, z) metres of the voxel centres, [hv, wv, Z, 3]: cell (i, j) covers BEV pixels
    [i s, (i+1) s) x [j s, (j+1) s), centred at pixel (i s + (s-1)/2, j s + (s-1)/2); Z levels from z_min to z_max."""
    s = int(stride)
    hv, wv = math.ceil(grid.height / s), math.ceil(grid.width / s)
    rows = torch.arange(hv, dtype=torch.float64) * s + (s - 1) / 2.0  # [hv] BEV pixel rows
    cols = torch.arange(wv, dtype=torch.float64) * s + (s - 1) / 2.0  # [wv]
    x = (grid.ego_row - rows) * grid.resolution  # [hv] metres ahead
    y = (cols - grid.ego_col) * grid.resolution  # [wv] metres right
    z = torch.linspace(z_min, z_max, z_levels, dtype=torch.float64)  # [Z] (z_min alone for one level)
    xx, yy, zz = torch.meshgrid(x, y, z, indexing="ij")  # [hv,wv,Z] each
    return torch.stack([xx, yy, zz], -1).float()  # [hv,wv,Z,3]


def projection_matrices(intrinsics: torch.Tensor, extrinsics: torch.Tensor) -> torch.Tensor:
    """Ego -> (u w, v w, w, depth) of every camera, [B,N,4,4]: rows K R | K t and R_z | t_z, where [R | t] maps
    ego points to the OpenCV camera frame (E^-1, then UE4 -> OpenCV). intrinsics [B,N,3,3], extrinsics
    [B,N,4,4] camera-to-ego (UE4 camera axes); the convention of :func:`bevbench.geometry.project_points`."""
    ego_to_cam = torch.linalg.inv(extrinsics)  # [B,N,4,4] ego -> UE4 camera
    m = torch.as_tensor(UE4_TO_OPENCV, dtype=extrinsics.dtype, device=extrinsics.device)  # [3,3] cv = m @ ue4
    Rt = m @ ego_to_cam[..., :3, :]  # [B,N,3,4] ego -> OpenCV camera
    return torch.cat([intrinsics @ Rt, Rt[..., 2:3, :]], -2)  # [B,N,4,4]


def project_to_cameras(points: torch.Tensor, intrinsics: torch.Tensor, extrinsics: torch.Tensor,
                       image_hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Ego points [P,3] into every camera: pixels (u, v) [B,P,N,2] (loader pixels, u = column; meaningless where
    not valid) and the valid mask [B,P,N] (depth >= MIN_DEPTH_M and inside the H x W image). intrinsics
    [B,N,3,3], extrinsics [B,N,4,4]: see :func:`projection_matrices`. Camera-minor, so that the pairs of one
    point are adjacent (:func:`sampling_plan`)."""
    H, W = image_hw
    B, N = intrinsics.shape[:2]
    M = projection_matrices(intrinsics, extrinsics)  # [B,N,4,4]
    ph = torch.cat([points, torch.ones_like(points[:, :1])], 1)  # [P,4] homogeneous
    out = (ph @ M.reshape(B * N * 4, 4).T).reshape(-1, B, N, 4).transpose(0, 1)  # [B,P,N,4] (u w, v w, w, depth)
    uv = out[..., :2] / out[..., 2:3].clamp(min=1e-6)  # [B,P,N,2]
    u, v = uv.unbind(-1)  # [B,P,N] each
    valid = (out[..., 3] >= MIN_DEPTH_M) & (out[..., 2] > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)  # [B,P,N]
    return uv, valid


@dataclass(eq=False)
class Plan:
    """Bilinear sampling of the voxels as weighted bags of feature cells (:func:`sampling_plan`)."""

    idx: torch.Tensor  # [Q*4] rows of the feature table: (b N + n) Hf Wf + y Wf + x
    w: torch.Tensor  # [Q*4] bilinear weight / number of cameras seeing the voxel (0 for corners off the map)
    offsets: torch.Tensor  # [B*P] start of bag b P + p in idx
    count: torch.Tensor  # [B*P] cameras seeing each voxel
    rows: int  # B*N*Hf*Wf rows of the feature table
    _transposed: tuple | None = None

    def transposed(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The same entries by table row, for the backward pass (built on first use, then kept with the plan):
        their bags [Q*4], weights [Q*4] and the start of each row's entries [rows]."""
        if self._transposed is None:
            order = torch.sort(self.idx, stable=True).indices  # [Q*4] entries by table row
            per_row = torch.bincount(self.idx, minlength=self.rows)  # [rows]
            t_offsets = torch.zeros_like(per_row)
            t_offsets[1:] = torch.cumsum(per_row, 0)[:-1]  # [rows]
            bags = torch.repeat_interleave(torch.arange(self.count.numel(), device=self.idx.device),
                                           self.count * 4)  # [Q*4] the bag of every entry
            self._transposed = (bags.index_select(0, order), self.w.index_select(0, order), t_offsets)
        return self._transposed


def sampling_plan(uv: torch.Tensor, valid: torch.Tensor, image_hw: tuple[int, int],
                  feat_hw: tuple[int, int]) -> Plan:
    """The bilinear sampling of every (sample, point) as one weighted bag of feature cells, for pixels uv
    [B,P,N,2] and valid [B,P,N] (:func:`project_to_cameras`), images ``image_hw`` and feature maps ``feat_hw``.

    Bag b P + p holds the four corners of every camera that sees point p in sample b, each weighted by its
    bilinear weight / the number of those cameras: summed, it is the mean over the cameras of
    ``grid_sample(bilinear, zeros outside, align_corners=False)`` (corners outside the map weigh 0), and an
    empty bag is zero. The transposed plan (:meth:`Plan.transposed`, entries by table row) makes the backward pass
    one bag sum too."""
    H, W = image_hw
    Hf, Wf = feat_hw
    B, P, N = valid.shape
    count = valid.sum(-1).reshape(B * P)  # [B*P] cameras seeing each point
    q = valid.reshape(-1).nonzero().squeeze(1)  # [Q] flat (b P + p) N + n of the seeing pairs, in bag order
    uq = uv.reshape(-1, 2).index_select(0, q)  # [Q,2]
    x = uq[:, 0] * (Wf / W) - 0.5  # [Q] feature-map coordinates of the pixel (cell centres at integers)
    y = uq[:, 1] * (Hf / H) - 0.5
    x0, y0 = x.floor(), y.floor()  # [Q]
    ax, ay = x - x0, y - y0  # [Q] bilinear fractions
    x0, y0 = x0.long(), y0.long()
    bag = q // N  # [Q] b P + p
    inv = 1.0 / count.index_select(0, bag).to(uv.dtype)  # [Q]
    cx = torch.stack([x0, x0 + 1, x0, x0 + 1], 1)  # [Q,4]
    cy = torch.stack([y0, y0, y0 + 1, y0 + 1], 1)  # [Q,4]
    w = torch.stack([(1 - ax) * (1 - ay), ax * (1 - ay), (1 - ax) * ay, ax * ay], 1) * inv[:, None]  # [Q,4]
    w = w * ((cx >= 0) & (cx < Wf) & (cy >= 0) & (cy < Hf))  # [Q,4] zeros outside the map
    cam = (bag // P) * N + q % N  # [Q] b N + n
    idx = (cam[:, None] * (Hf * Wf) + cy.clamp(0, Hf - 1) * Wf + cx.clamp(0, Wf - 1)).reshape(-1)  # [Q*4]
    w = w.reshape(-1)  # [Q*4]
    offsets = torch.zeros(B * P, dtype=torch.long, device=uv.device)
    offsets[1:] = torch.cumsum(count * 4, 0)[:-1]  # [B*P]
    return Plan(idx, w, offsets, count, B * N * Hf * Wf)


class _BagSample(torch.autograd.Function):
    """table [R,C] -> bag sums [B*P,C] of a :class:`Plan`; the gradient of the table is the transposed plan's
    bag sums of the output gradient (one ``embedding_bag`` each way, no scatter, no sort per step)."""

    @staticmethod
    def forward(ctx, table: torch.Tensor, plan: Plan) -> torch.Tensor:
        ctx.plan = plan
        return F.embedding_bag(plan.idx, table, plan.offsets, mode="sum",
                               per_sample_weights=plan.w.to(table.dtype))  # [B*P,C]

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        bags, w, offsets = ctx.plan.transposed()  # [Q*4], [Q*4], [R]
        g = F.embedding_bag(bags, grad.contiguous(), offsets, mode="sum", per_sample_weights=w.to(grad.dtype))  # [R,C]
        return g, None


def bag_sample(table: torch.Tensor, plan: Plan) -> torch.Tensor:
    """Feature table [B*N*Hf*Wf,C] -> the voxels' mean features over the cameras [B*P,C] (:func:`sampling_plan`)."""
    return _BagSample.apply(table, plan)


class ImageNeck(nn.Module):
    """Backbone taps [M,C_t,H_t,W_t] -> one map [M,C_f,Hf,Wf] at the finest tap's size: upsample, concat,
    conv3x3-BN-ReLU, 1x1 (linear, so a camera's features can be of either sign)."""

    def __init__(self, in_channels: list[int], out_ch: int):
        super().__init__()
        self.fuse = conv_bn_relu(sum(in_channels), out_ch)
        self.out = nn.Conv2d(out_ch, out_ch, 1)

    def forward(self, feats: list[torch.Tensor]) -> torch.Tensor:
        size = feats[0].shape[-2:]
        x = torch.cat([feats[0]] + [F.interpolate(f, size=size, mode="bilinear", align_corners=False)
                                    for f in feats[1:]], 1)  # [M,sum C_t,Hf,Wf]
        return self.out(self.fuse(x))  # [M,C_f,Hf,Wf]


class RoutePrior(nn.Module):
    """Route raster [B,1,h,w] -> (prior route logit [B,1,hv,wv], route features [B,R,hv,wv]).

    A small U-Net: three stride-2 conv blocks (16, R, R channels: h/2, h/4, h/8), two conv blocks at h/8 (the
    4 m keypoint spacing is 2.5 cells there), then up to h/4 and h/2 with skips; resampled to (hv, wv)."""

    def __init__(self, voxel_hw: tuple[int, int], ch: int):
        super().__init__()
        self.voxel_hw = tuple(voxel_hw)
        self.d1 = conv_bn_relu(1, 16, stride=2)
        self.d2 = conv_bn_relu(16, ch, stride=2)
        self.d3 = conv_bn_relu(ch, ch, stride=2)
        self.mid = nn.Sequential(conv_bn_relu(ch, ch), conv_bn_relu(ch, ch))
        self.u2 = conv_bn_relu(2 * ch, ch)
        self.u1 = conv_bn_relu(ch + 16, ch)
        self.logit = nn.Conv2d(ch, 1, 1)

    def forward(self, traj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        a = self.d1(traj)  # [B,16,h/2,w/2]
        b = self.d2(a)  # [B,R,h/4,w/4]
        c = self.mid(self.d3(b))  # [B,R,h/8,w/8]
        c = F.interpolate(c, size=b.shape[-2:], mode="bilinear", align_corners=False)  # [B,R,h/4,w/4]
        b = self.u2(torch.cat([c, b], 1))  # [B,R,h/4,w/4]
        b = F.interpolate(b, size=a.shape[-2:], mode="bilinear", align_corners=False)  # [B,R,h/2,w/2]
        x = self.u1(torch.cat([b, a], 1))  # [B,R,h/2,w/2]
        if tuple(x.shape[-2:]) != self.voxel_hw:
            x = F.interpolate(x, size=self.voxel_hw, mode="bilinear", align_corners=False)  # [B,R,hv,wv]
        return self.logit(x), x  # [B,1,hv,wv], [B,R,hv,wv]


class BevNet(nn.Module):
    """Residual BEV network, a small U-Net: level l runs at (hv, wv) / 2^l with ``channels[l]`` channels and
    ``blocks[l]`` BasicBlocks (the first of a level > 0 has stride 2); each deeper level's output is upsampled,
    projected by a 1x1 conv-BN and added to the level above it (then ReLU). [B,channels[0],hv,wv] -> same."""

    def __init__(self, channels: list[int], blocks: list[int]):
        super().__init__()
        self.levels = nn.ModuleList()
        for lvl, (ch, n) in enumerate(zip(channels, blocks)):
            layers = []
            if lvl > 0:
                prev = channels[lvl - 1]
                proj = nn.Sequential(nn.Conv2d(prev, ch, 1, 2, bias=False), nn.BatchNorm2d(ch))
                layers.append(BasicBlock(prev, ch, stride=2, downsample=proj))
            layers += [BasicBlock(ch, ch) for _ in range(n - (lvl > 0))]
            self.levels.append(nn.Sequential(*layers))
        self.ups = nn.ModuleList(nn.Sequential(nn.Conv2d(channels[lvl], channels[lvl - 1], 1, bias=False),
                                               nn.BatchNorm2d(channels[lvl - 1])) for lvl in range(1, len(channels)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        outs = []
        for level in self.levels:
            x = level(x)  # [B,channels[l],hv/2^l,wv/2^l]
            outs.append(x)
        for lvl in range(len(outs) - 1, 0, -1):
            up = F.interpolate(self.ups[lvl - 1](x), size=outs[lvl - 1].shape[-2:], mode="bilinear",
                               align_corners=False)  # [B,channels[l-1],hv/2^(l-1),wv/2^(l-1)]
            x = F.relu(outs[lvl - 1] + up)  # [B,channels[l-1],...]
        return x  # [B,channels[0],hv,wv]


class LiftNet(nn.Module):
    """Simple-BEV-style lifting: ``forward(batch) -> logits [B,C,h,w]`` (module docstring).

    Args: ``grid`` the BEV grid; ``image_hw`` the loader's (H, W); ``camera_names`` (loader order) name the
    cameras in calibration errors; ``backbone``/``pretrained`` the shared backbone (none | imagenet | a path);
    the rest as
    :class:`LiftConfig`; ``out_channels`` C.
    """

    def __init__(self, grid: BevGrid, image_hw: tuple[int, int], *, camera_names: tuple[str, ...] = (),
                 backbone: str = "efficientnet_b4", pretrained: str = "none", out_channels: int = 3,
                 taps=(3, 4), image_height: int = 0, image_width: int = 0, feat_channels: int = 64,
                 voxel_stride: int = 2, z_min: float = -0.25, z_max: float = 2.75, z_levels: int = 8,
                 bev_channels=(64, 128, 256), bev_blocks=(2, 2, 2), route_channels: int = 32,
                 route_prior: bool = True, route_join: bool = True, visibility: bool = True, sampler: str = "bag"):
        super().__init__()
        self.grid, self.image_hw = grid, tuple(int(v) for v in image_hw)
        self.camera_names = tuple(camera_names)
        self.input_hw = (int(image_height), int(image_width)) if min(image_height, image_width) > 0 else None
        self.stride, self.z_levels, self.visibility = int(voxel_stride), int(z_levels), bool(visibility)
        self.out_channels = int(out_channels)
        self.route_prior = bool(route_prior) and self.out_channels > ROUTE_CHANNEL
        self.backbone = build_backbone(backbone, pretrained=pretrained, out_indices=tuple(taps))
        self.neck = ImageNeck(self.backbone.channels, feat_channels)
        self.register_buffer("voxels", voxel_centres(grid, self.stride, z_min, z_max, self.z_levels),
                             persistent=False)  # [hv,wv,Z,3] ego metres
        self.voxel_hw = tuple(self.voxels.shape[:2])
        if sampler not in SAMPLERS:
            raise ValueError(f"sampler must be one of {SAMPLERS}, got {sampler!r}")
        self.sampler = sampler
        self._plan_cache = None  # (key, K, E, plan) of the last calibration seen (_plan)
        self.route = RoutePrior(self.voxel_hw, route_channels)
        if not bev_channels or len(bev_channels) != len(bev_blocks):
            raise ValueError(f"bev_channels {bev_channels} and bev_blocks {bev_blocks} need one entry per level")
        self.route_join = bool(route_join)
        side_ch = route_channels * self.route_join + int(self.visibility)
        self.compress = Join([feat_channels * self.z_levels] + ([side_ch] if side_ch else []), bev_channels[0])
        self.bev = BevNet(list(bev_channels), list(bev_blocks))
        self.head = nn.Conv2d(bev_channels[0], self.out_channels, 1)
        if self.route_prior:
            with torch.no_grad():  # the route starts as the prior's; the lifted features learn the correction
                self.head.weight[ROUTE_CHANNEL].zero_()
                self.head.bias[ROUTE_CHANNEL].zero_()

    # ---------------------------------------------------------------------------------------------- images
    def resize_images(self, x: torch.Tensor) -> torch.Tensor:
        """Camera images x [M,3,H,W] -> [M,3,H',W'] at ``input_hw`` (x itself when unset or already that size)."""
        return resize_images(x, self.input_hw)

    def encode_images(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Camera images x [M,3,H,W] -> backbone features [M,C_t,H_t,W_t] per tap (each image on its own)."""
        x = self.resize_images(x)  # [M,3,H',W']
        if self.backbone.model.conv_stem.weight.is_contiguous(memory_format=torch.channels_last):
            x = x.contiguous(memory_format=torch.channels_last)
        return self.backbone(x)  # list of [M,C_t,H_t,W_t]

    # ---------------------------------------------------------------------------------------------- geometry
    def _camera(self, n: int) -> str:
        return repr(self.camera_names[n]) if n < len(self.camera_names) else f"{n}"

    def check_calibration(self, K: torch.Tensor, E: torch.Tensor) -> None:
        """K [B,N,3,3], E [B,N,4,4]: a non-finite or singular K or E is a one-line :class:`BevbenchError`
        naming the camera (``camera_names``, else its index) and the field."""
        for name, mat, det_min in (("intrinsics", K, MIN_DET_K), ("extrinsics", E, 1e-9)):
            finite = torch.isfinite(mat).flatten(2).all(-1)  # [B,N]
            det = torch.linalg.det(torch.where(finite[..., None, None], mat, torch.eye(mat.shape[-1], dtype=mat.dtype,
                                                                                        device=mat.device)))  # [B,N]
            bad = ~finite | ~(det.abs() >= det_min)  # [B,N]
            if bool(bad.any()):
                b, n = (int(i) for i in torch.nonzero(bad)[0])
                what = ("non-finite values" if not bool(finite[b, n])
                        else f"a singular matrix (det {float(det[b, n]):.3g})")
                raise BevbenchError(f"camera {self._camera(n)} (sample {b}) has {what}", field=name)

    def lift(self, feats: torch.Tensor, K: torch.Tensor, E: torch.Tensor,
             image_hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """Image features feats [B,N,C_f,Hf,Wf] -> (lifted [B,Z*C_f,hv,wv], visibility [B,1,hv,wv]).

        K [B,N,3,3] (pixels of the ``image_hw`` images), E [B,N,4,4]. Each voxel takes the mean over the cameras
        that see it of their bilinearly sampled features (zeros where none does); channel z C_f + c is feature c
        at height level z. Visibility is the fraction of a cell's Z levels that some camera sees.
        """
        B, N, C, Hf, Wf = feats.shape
        Z, (hv, wv) = self.z_levels, self.voxel_hw
        plan = self._plan(K, E, tuple(image_hw), (Hf, Wf))
        if self.sampler == "bag":
            table = feats.permute(0, 1, 3, 4, 2).reshape(B * N * Hf * Wf, C)  # [B*N*Hf*Wf,C] one row per cell
            out = bag_sample(table, plan)  # [B*P,C], P = hv*wv*Z
            out = out.reshape(B, hv, wv, Z * C).permute(0, 3, 1, 2)  # [B,Z*C,hv,wv] (channels-last memory)
        else:  # the reference: grid_sample of every voxel in every camera (the plan's count gives the mean)
            uv, valid = project_to_cameras(self.voxels.reshape(-1, 3), K, E, image_hw)  # [B,P,N,2], [B,P,N]
            H, W = image_hw
            g = uv * torch.tensor([2.0 / W, 2.0 / H], dtype=uv.dtype, device=uv.device) - 1.0  # [B,P,N,2]
            g = torch.where(valid[..., None], g, torch.full_like(g, -2.0))  # outside: wholly off the map, zeros
            g = g.permute(0, 2, 1, 3).reshape(B * N, -1, 1, 2)  # [B*N,P,1,2]
            s = F.grid_sample(feats.reshape(B * N, C, Hf, Wf), g.to(feats.dtype), mode="bilinear",
                              padding_mode="zeros", align_corners=False)  # [B*N,C,P,1]
            s = s.reshape(B, N, C, hv, wv, Z).sum(1)  # [B,C,hv,wv,Z]
            cnt = plan.count.reshape(B, 1, hv, wv, Z).clamp(min=1).to(s.dtype)  # [B,1,hv,wv,Z]
            out = (s / cnt).permute(0, 4, 1, 2, 3).reshape(B, Z * C, hv, wv)  # [B,Z*C,hv,wv]
        vis = (plan.count.reshape(B, 1, hv, wv, Z) > 0).to(feats.dtype).mean(-1)  # [B,1,hv,wv]
        return out, vis

    def _plan(self, K: torch.Tensor, E: torch.Tensor, image_hw: tuple[int, int], feat_hw: tuple[int, int]):
        """The :class:`Plan` of this calibration (:func:`sampling_plan`); kept while K, E and the sizes stay the
        same (every batch of a fixed rig), rebuilt as soon as any value changes (calibration corruptions)."""
        key = (image_hw, feat_hw, K.device)
        hit = self._plan_cache
        if hit is not None and hit[0] == key and torch.equal(hit[1], K) and torch.equal(hit[2], E):
            return hit[3]
        with torch.no_grad():
            uv, valid = project_to_cameras(self.voxels.reshape(-1, 3), K, E, image_hw)  # [B,P,N,2], [B,P,N]
            plan = sampling_plan(uv, valid, image_hw, feat_hw)
        self._plan_cache = (key, K.clone(), E.clone(), plan)
        return plan

    # ---------------------------------------------------------------------------------------------- forward
    def forward(self, batch: dict) -> torch.Tensor:
        """batch: images [B,N,3,H,W], intrinsics [B,N,3,3], extrinsics [B,N,4,4], trajectory [B,1,h,w].

        Returns logits [B,C,h,w]."""
        images = batch["images"]
        B, N, _, H, W = images.shape
        K = batch["intrinsics"].to(torch.float32)  # [B,N,3,3] pixels of the H x W images
        E = batch["extrinsics"].to(torch.float32)  # [B,N,4,4]
        self.check_calibration(K, E)
        feats = self.neck(self.encode_images(images.flatten(0, 1)))  # [B*N,C_f,Hf,Wf]
        feats = feats.reshape(B, N, *feats.shape[1:])  # [B,N,C_f,Hf,Wf]
        lifted, vis = self.lift(feats, K, E, (H, W))  # [B,C_f*Z,hv,wv], [B,1,hv,wv]
        prior, route = self.route(batch["trajectory"].to(lifted.dtype))  # [B,1,hv,wv], [B,R,hv,wv]
        side = ([route] if self.route_join else []) + ([vis.to(route.dtype)] if self.visibility else [])
        x = self.bev(self.compress([lifted] + ([torch.cat(side, 1)] if side else [])))  # [B,D,hv,wv]
        y = self.head(x)  # [B,C,hv,wv]
        if self.route_prior:
            y = torch.cat([y[:, :ROUTE_CHANNEL], y[:, ROUTE_CHANNEL:ROUTE_CHANNEL + 1] + prior,
                           y[:, ROUTE_CHANNEL + 1:]], 1)  # [B,C,hv,wv]: route = prior + vision correction
        s = self.stride
        if s > 1:
            y = F.interpolate(y, size=(self.voxel_hw[0] * s, self.voxel_hw[1] * s), mode="bilinear",
                              align_corners=False)  # [B,C,hv*s,wv*s]
        return y[:, :, : self.grid.height, : self.grid.width]  # [B,C,h,w]


def check_options(opt: LiftConfig, spec: BuildSpec) -> None:
    """Inconsistent ``model.lift.*`` options -> :class:`BevbenchError` naming the key."""
    def positive(key: str) -> None:
        if not int(getattr(opt, key)) > 0:
            raise BevbenchError(f"must be a positive integer, got {getattr(opt, key)!r}", field=f"model.lift.{key}")

    for key in ("feat_channels", "voxel_stride", "z_levels", "route_channels"):
        positive(key)
    if not opt.bev_channels or any(int(c) <= 0 for c in opt.bev_channels):
        raise BevbenchError(f"needs a non-empty list of positive integers, got {opt.bev_channels!r}",
                            field="model.lift.bev_channels")
    if len(opt.bev_blocks) != len(opt.bev_channels) or any(int(n) < 1 for n in opt.bev_blocks):
        raise BevbenchError(f"needs one block count >= 1 per BEV level ({len(opt.bev_channels)}), got "
                            f"{opt.bev_blocks!r}", field="model.lift.bev_blocks")
    if opt.sampler not in SAMPLERS:
        raise BevbenchError(f"unknown sampler {opt.sampler!r}; valid: {', '.join(SAMPLERS)}",
                            field="model.lift.sampler")
    if not opt.taps:
        raise BevbenchError("needs at least one backbone tap", field="model.lift.taps")
    if not float(opt.z_max) >= float(opt.z_min):
        raise BevbenchError(f"z_max {opt.z_max} must be >= z_min {opt.z_min}", field="model.lift.z_max")
    hw = (int(opt.image_height), int(opt.image_width))
    if min(hw) < 0 or (min(hw) == 0) != (max(hw) == 0):
        raise BevbenchError(f"input size must be 0 x 0 (no resize) or both positive, got {hw[0]} x {hw[1]}",
                            field="model.lift.image_height")


@register_model("lift", config=LiftConfig, check=check_options,
                summary="Simple-BEV-style lifting: voxel centres projected with the calibration, bilinear sampling, "
                        "mean over cameras, residual BEV net, route prior corrected by vision")
def build_lift(spec: BuildSpec) -> nn.Module:
    """The :class:`LiftNet` of ``spec`` (``spec.options`` a :class:`LiftConfig`)."""
    opt = spec.options if spec.options is not None else LiftConfig()
    check_options(opt, spec)
    return LiftNet(spec.grid, spec.image_hw, camera_names=tuple(spec.camera_names), backbone=spec.backbone,
                   pretrained=spec.pretrained, out_channels=spec.out_channels,
                   taps=tuple(int(t) for t in opt.taps), image_height=int(opt.image_height),
                   image_width=int(opt.image_width), feat_channels=int(opt.feat_channels),
                   voxel_stride=int(opt.voxel_stride), z_min=float(opt.z_min), z_max=float(opt.z_max),
                   z_levels=int(opt.z_levels), bev_channels=tuple(int(c) for c in opt.bev_channels),
                   bev_blocks=tuple(int(n) for n in opt.bev_blocks), route_channels=int(opt.route_channels),
                   route_prior=bool(opt.route_prior), route_join=bool(opt.route_join),
                   visibility=bool(opt.visibility), sampler=str(opt.sampler))

