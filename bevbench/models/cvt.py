"""Cross-View Transformer (Zhou & Kraehenbuehl, CVPR 2022) as used by the BEV-generation study.

Data flow (shapes for B samples, N cameras, images H x W, BEV grid h x w, query grid qh x qw, width D)::

    images [B,N,3,H,W] (--optional resize to input_hw, fast variant-->) [B,N,3,H',W']
        --backbone (shared, truncated EfficientNet-B4)--> f_s [B*N, C_s, H_s, W_s], s = 1..R
    BEV query x [B,D,qh,qw] = learned query (+ encoded trajectory raster, trajectory="query")
    for each scale s:  x <- CrossViewAttention_s(x, f_s, K, E);  x <- Bottleneck blocks(x)   (iterative refinement)
    x --decoder (bilinear x2 + conv blocks, residual)--> [B,C,~h,~w] --1x1--> logits [B,3,h,w]

Camera-aware positional embedding (official CVT): every feature cell's pixel centre x = (u, v, 1) is unprojected
to a ray d = R K^-1 x in the **ego** frame (OpenCV -> UE4 axis swap, then the camera-to-ego rotation of E) and the
camera centre c = E[:3, 3]; the key embedding is ``normalize(W_img [c + d; 1] - W_cam [c; 1])``. BEV query cells
carry ``normalize(W_bev [x, y] / 10 m)`` of their ego coordinates.

Cross-view attention runs over the tokens of *all* cameras jointly (one softmax) with
``torch.nn.functional.scaled_dot_product_attention``. The official query is camera-relative,
``q_n = to_q(x + normalize(W_bev w - W_cam c_n))``, which needs one query set per camera and so cannot be one
SDPA call. Here the camera-relative part is kept linear: ``q_n = to_q(x + pos(w)) - P c_n``, hence
``q_n . k = q . k - (P c_n) . k`` where the second term depends on the key only; it goes into SDPA as an
additive ``attn_mask`` of shape [B, heads, 1, T]. Exact, one joint softmax, same cost as a shared query.

Trajectory: ``"query"`` (default) encodes the raster [B,1,h,w] with a strided conv stack to [B,D,qh,qw] and adds
it to the learned query. ``"camera"`` (ablation) instead appends the encoded raster as one more "camera": an
orthographic top-down pseudo-camera whose token at BEV cell (x, y) has its own centre c = (x, y, 1 m) and ray
d = (0, 0, -1) (straight down), embedded by the same W_img / W_cam as the real cameras.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from bevbench.errors import BevbenchError, unknown_name
from bevbench.geometry import UE4_TO_OPENCV, BevGrid
from bevbench.models.backbone import build_backbone
from bevbench.models.registry import BuildSpec, register_model

#: Metres per unit of the BEV / pseudo-camera coordinates fed to the positional embeddings (conditioning only).
POS_SCALE_M = 10.0
#: Height (metres) of the trajectory pseudo-camera above each BEV cell.
PSEUDO_CAMERA_HEIGHT_M = 1.0


def _normalize(x: torch.Tensor, dim: int = -1) -> torch.Tensor:
    return x / (x.norm(dim=dim, keepdim=True) + 1e-7)


def feature_rays(
    intrinsics: torch.Tensor, extrinsics: torch.Tensor, image_hw: tuple[int, int], feat_hw: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Ego-frame rays through the centres of a feature map's cells, and the camera centres.

    intrinsics [B,N,3,3] (pixels of the ``image_hw`` images, c = (w/2, h/2)), extrinsics [B,N,4,4]
    (camera-to-ego, CARLA ``get_matrix``; camera axes UE4). Cell (i, j) of a ``feat_hw`` map covers image pixel
    centre (u, v) = ((j + 0.5) W / w_f, (i + 0.5) H / h_f). Returns d [B,N,h_f*w_f,3] (metres per unit of
    OpenCV depth, not normalised) and c [B,N,3] (metres).
    """
    H, W = image_hw
    hf, wf = feat_hw
    dev, dt = intrinsics.device, intrinsics.dtype
    v, u = torch.meshgrid(
        (torch.arange(hf, device=dev, dtype=dt) + 0.5) * (H / hf),
        (torch.arange(wf, device=dev, dtype=dt) + 0.5) * (W / wf),
        indexing="ij",
    )
    pix = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3)  # [T,3] homogeneous pixels
    cv = pix @ torch.linalg.inv(intrinsics).transpose(-1, -2)  # [B,N,T,3] OpenCV camera frame, z = 1
    m = torch.as_tensor(UE4_TO_OPENCV, device=dev, dtype=dt)  # cv = m @ ue4
    ue4 = cv @ m  # [B,N,T,3] (= m^T cv) UE4 camera frame
    d = ue4 @ extrinsics[..., :3, :3].transpose(-1, -2)  # [B,N,T,3] ego frame
    return d, extrinsics[..., :3, 3]


class CrossViewAttention(nn.Module):
    """One scale of cross-view attention: BEV query [B,Q,D] attends to all cameras' tokens jointly.

    ``feat_dim``: channels of the image features at this scale; ``traj_dim`` > 0 adds the trajectory
    pseudo-camera's own feature projections (its features have ``traj_dim`` channels).
    """

    def __init__(self, feat_dim: int, dim: int, heads: int, traj_dim: int = 0, qkv_bias: bool = True):
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} not divisible by heads {heads}")
        self.heads, self.dim_head = heads, dim // heads

        def feat_branch(c: int) -> nn.Sequential:
            return nn.Sequential(nn.BatchNorm2d(c), nn.ReLU(), nn.Conv2d(c, dim, 1, bias=False))

        self.feature_proj = feat_branch(feat_dim)  # image features added to the key embedding
        self.feature_linear = feat_branch(feat_dim)  # image features -> values
        if traj_dim:
            self.traj_proj = feat_branch(traj_dim)
            self.traj_linear = feat_branch(traj_dim)
        self.img_embed = nn.Linear(4, dim, bias=False)  # [c + d; 1] -> D
        self.cam_embed = nn.Linear(4, dim, bias=False)  # [c; 1] -> D
        self.bev_embed = nn.Linear(2, dim)  # BEV cell (x, y) / POS_SCALE_M -> D
        self.q_cam = nn.Linear(3, dim, bias=False)  # camera-relative part of the query, from c / POS_SCALE_M
        self.to_q = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim, bias=qkv_bias))
        self.to_k = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim, bias=qkv_bias))
        self.to_v = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim, bias=qkv_bias))
        self.proj = nn.Linear(dim, dim)
        self.prenorm = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))
        self.postnorm = nn.LayerNorm(dim)

    def _key_pos(self, d: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """Rays d [...,T,3] from centres c [...,T,3] (metres) -> normalised key embedding [...,T,D]."""
        one = torch.ones_like(c[..., :1])
        p = torch.cat([c + d, one], -1)  # [...,T,4] point at unit depth on the ray
        c4 = torch.cat([c, one], -1)  # [...,T,4]
        return _normalize(self.img_embed(p) - self.cam_embed(c4))  # [...,T,D]

    def project_keys(
        self,
        feats: torch.Tensor,
        intrinsics: torch.Tensor,
        extrinsics: torch.Tensor,
        image_hw: tuple[int, int],
        traj: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """feats [B,N,C,h,w], intrinsics [B,N,3,3], extrinsics [B,N,4,4], optional pseudo-camera (features
        [B,Ct,qh,qw], cell ego metres [Q,2]) -> keys k [B,hd,T,dh], values v [B,hd,T,dh] and the additive
        attention bias [B,hd,1,T] of the camera-relative query part, T = N*h*w (+ Q), camera by camera. Each
        token's entries depend on its own camera (feature cell, K and E) only."""
        B, N, C, h, w = feats.shape
        D = self.heads * self.dim_head
        d, c = feature_rays(intrinsics, extrinsics, image_hw, (h, w))  # [B,N,T,3], [B,N,3]
        c_tok = c[:, :, None, :].expand_as(d)  # [B,N,T,3] camera centre of each token
        key_pos = self._key_pos(d, c_tok).reshape(B, N * h * w, D)  # [B,NT,D]
        f = feats.flatten(0, 1)  # [B*N,C,h,w]
        fk = self.feature_proj(f).flatten(2).transpose(1, 2).reshape(B, N * h * w, D)  # [B,NT,D]
        fv = self.feature_linear(f).flatten(2).transpose(1, 2).reshape(B, N * h * w, D)  # [B,NT,D]
        keys, vals, centres = [key_pos + fk], [fv], [c_tok.reshape(B, N * h * w, 3)]
        if traj is not None:
            tf, cell_xy = traj  # [B,Ct,qh,qw], [Q,2]
            ct = torch.cat([cell_xy, torch.full_like(cell_xy[:, :1], PSEUDO_CAMERA_HEIGHT_M)], -1)  # [Q,3]
            ct = ct.expand(B, -1, -1)  # [B,Q,3]
            dt = torch.zeros_like(ct)
            dt[..., 2] = -1.0  # straight down
            keys.append(self._key_pos(dt, ct) + self.traj_proj(tf).flatten(2).transpose(1, 2))  # [B,Q,D]
            vals.append(self.traj_linear(tf).flatten(2).transpose(1, 2))  # [B,Q,D]
            centres.append(ct)
        key, val, cen = torch.cat(keys, 1), torch.cat(vals, 1), torch.cat(centres, 1)  # [B,T,D] x2, [B,T,3]
        T = key.shape[1]
        hd, dh = self.heads, self.dim_head
        k = self.to_k(key).reshape(B, T, hd, dh).transpose(1, 2)  # [B,hd,T,dh]
        v = self.to_v(val).reshape(B, T, hd, dh).transpose(1, 2)  # [B,hd,T,dh]
        p = self.q_cam(cen / POS_SCALE_M).reshape(B, T, hd, dh).transpose(1, 2)  # [B,hd,T,dh]
        bias = (-(p * k).sum(-1) * self.scale)[:, :, None, :]  # [B,hd,1,T]: -(P c_n).k of q_n = q - P c_n
        return k, v, bias

    @property
    def scale(self) -> float:
        return 1.0 / math.sqrt(self.dim_head)

    def project_query(self, x: torch.Tensor, bev_xy: torch.Tensor) -> torch.Tensor:
        """x [B,Q,D] BEV query, bev_xy [Q,2] ego metres of its cells -> q [B,hd,Q,dh]."""
        B, D = x.shape[0], x.shape[-1]
        query = x + _normalize(self.bev_embed(bev_xy / POS_SCALE_M))[None]  # [B,Q,D]
        return self.to_q(query).reshape(B, -1, self.heads, self.dim_head).transpose(1, 2)  # [B,hd,Q,dh]

    def finish(self, z: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """Attention output z [B,hd,Q,dh], the query x [B,Q,D] it attended from -> the updated query [B,Q,D]."""
        B, D = x.shape[0], x.shape[-1]
        z = self.proj(z.transpose(1, 2).reshape(B, -1, D))  # [B,Q,D]
        z = self.prenorm(z + x)  # [B,Q,D]
        z = z + self.mlp(z)  # [B,Q,D]
        return self.postnorm(z)  # [B,Q,D]

    def forward(
        self,
        x: torch.Tensor,
        bev_xy: torch.Tensor,
        feats: torch.Tensor,
        intrinsics: torch.Tensor,
        extrinsics: torch.Tensor,
        image_hw: tuple[int, int],
        traj: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """x [B,Q,D] BEV query, bev_xy [Q,2] ego metres of the query cells, feats [B,N,C,h,w],
        intrinsics [B,N,3,3], extrinsics [B,N,4,4], optional pseudo-camera (features [B,Ct,qh,qw],
        cell ego metres [Q,2]). Returns the updated query [B,Q,D]."""
        k, v, bias = self.project_keys(feats, intrinsics, extrinsics, image_hw, traj)  # [B,hd,T,dh] x2, [B,hd,1,T]
        q = self.project_query(x, bev_xy)  # [B,hd,Q,dh]
        z = F.scaled_dot_product_attention(q, k, v, attn_mask=bias, scale=self.scale)  # [B,hd,Q,dh]
        return self.finish(z, x)  # [B,Q,D]


class DecoderBlock(nn.Module):
    """Official CVT decoder block: bilinear x2, conv3x3-BN-ReLU, conv1x1-BN, + 1x1 residual of the input, ReLU."""

    def __init__(self, in_ch: int, out_ch: int):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(in_ch, out_ch, 3, padding=1, bias=False),
            nn.BatchNorm2d(out_ch),
            nn.ReLU(inplace=True),
            nn.Conv2d(out_ch, out_ch, 1, bias=False),
            nn.BatchNorm2d(out_ch),
        )
        self.skip = nn.Conv2d(in_ch, out_ch, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x [B,C_in,h,w] -> [B,C_out,2h,2w]."""
        up = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)  # [B,C_in,2h,2w]
        return F.relu(self.conv(up) + self.skip(up))  # [B,C_out,2h,2w]


def conv_bn_relu(in_ch: int, out_ch: int, stride: int = 1) -> nn.Sequential:
    """3x3 conv (padding 1) + BatchNorm + ReLU."""
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False), nn.BatchNorm2d(out_ch), nn.ReLU(inplace=True))


class TrajectoryEncoder(nn.Module):
    """Sparse trajectory raster [B,1,h,w] -> features [B,out_ch,qh,qw] at the BEV query resolution.

    ``n_down`` stride-2 conv blocks (channels 16, 32, 64, ...), then area-resampling to exactly (qh, qw).
    """

    def __init__(self, bev_hw: tuple[int, int], query_hw: tuple[int, int], out_ch: int):
        super().__init__()
        n_down = max(0, int(round(math.log2(max(bev_hw[0] / query_hw[0], 1.0)))))
        layers, ch = [], 1
        for i in range(n_down):
            nxt = min(16 * 2**i, out_ch)
            layers.append(conv_bn_relu(ch, nxt, stride=2))
            ch = nxt
        layers.append(conv_bn_relu(ch, out_ch))
        self.net = nn.Sequential(*layers)
        self.query_hw = tuple(query_hw)

    def forward(self, traj: torch.Tensor) -> torch.Tensor:
        """traj [B,1,h,w] in [0, 1] -> [B,out_ch,qh,qw]."""
        y = self.net(traj)  # [B,out_ch,~qh,~qw]
        if tuple(y.shape[-2:]) != self.query_hw:
            y = F.adaptive_avg_pool2d(y, self.query_hw) if y.shape[-2] >= self.query_hw[0] else F.interpolate(
                y, size=self.query_hw, mode="bilinear", align_corners=False)
        return y


def resize_images(x: torch.Tensor, input_hw: tuple[int, int] | None) -> torch.Tensor:
    """Images x [M,3,H,W] -> [M,3,H',W'] at ``input_hw`` (antialiased bilinear); x itself when None or equal."""
    if input_hw is not None and tuple(input_hw) != tuple(x.shape[-2:]):
        x = F.interpolate(x, size=tuple(input_hw), mode="bilinear", align_corners=False, antialias=True)  # [M,3,H',W']
    return x


class CrossViewTransformer(nn.Module):
    """CVT: ``forward(batch) -> logits [B,3,h,w]`` (road, lane, route) on the BEV grid.

    Args: ``grid`` the BEV grid of targets/trajectory; ``image_hw`` the (H, W) of the input images (pixels);
    ``input_hw`` the (H', W') the images are resized to before the backbone ((0, 0): none, the study; the
    intrinsics stay in input-image pixels, since a feature cell covers the same rays at any image size);
    ``backbone``/``pretrained``/``taps`` the shared backbone (tap indices, see backbone.py); ``dim``/``heads``
    attention width; ``query_side`` qh (qw follows the grid's aspect); ``refine_blocks`` ResNet bottlenecks after
    each scale; ``decoder_channels`` one x2 upsampling block each; ``trajectory`` "query" | "camera".
    """

    def __init__(
        self,
        grid: BevGrid,
        image_hw: tuple[int, int],
        *,
        input_hw: tuple[int, int] = (0, 0),
        backbone: str = "efficientnet_b4",
        pretrained: str = "none",
        taps: tuple[int, ...] = (2, 4),
        dim: int = 128,
        heads: int = 4,
        query_side: int = 24,
        refine_blocks: int = 2,
        decoder_channels: tuple[int, ...] = (128, 128, 64),
        trajectory: str = "query",
        out_channels: int = 3,
    ):
        from torchvision.models.resnet import Bottleneck  # here, not at import: the registry loads this file cheaply

        super().__init__()
        if trajectory not in ("query", "camera"):
            raise ValueError(f"trajectory must be 'query' or 'camera', got {trajectory!r}")
        self.grid, self.image_hw, self.trajectory = grid, tuple(image_hw), trajectory
        self.input_hw = tuple(int(v) for v in input_hw) if min(input_hw) > 0 else None  # None: no resize
        self.backbone = build_backbone(backbone, pretrained=pretrained, out_indices=taps)
        qh = int(query_side)
        qw = max(1, int(round(qh * grid.width / grid.height)))
        self.query_hw = (qh, qw)
        # BEV query cells: ego (x, y) metres of the centres of a qh x qw tiling of the BEV grid
        rows = (torch.arange(qh, dtype=torch.float32) + 0.5) * (grid.height / qh) - 0.5
        cols = (torch.arange(qw, dtype=torch.float32) + 0.5) * (grid.width / qw) - 0.5
        r, c = torch.meshgrid(rows, cols, indexing="ij")
        xy = torch.stack([(grid.ego_row - r) * grid.resolution, (c - grid.ego_col) * grid.resolution], -1)
        self.register_buffer("bev_xy", xy.reshape(-1, 2), persistent=False)  # [Q,2] ego metres
        self.query = nn.Parameter(0.1 * torch.randn(1, dim, qh, qw))  # learned BEV query (official sigma 0.1)
        self.traj_encoder = TrajectoryEncoder((grid.height, grid.width), self.query_hw, dim)
        traj_dim = dim if trajectory == "camera" else 0
        self.cross_views = nn.ModuleList(
            CrossViewAttention(ch, dim, heads, traj_dim=traj_dim) for ch in self.backbone.channels)
        self.refine = nn.ModuleList(
            nn.Sequential(*[Bottleneck(dim, dim // 4) for _ in range(refine_blocks)]) for _ in self.backbone.channels)
        blocks, ch = [], dim
        for out in decoder_channels:
            blocks.append(DecoderBlock(ch, out))
            ch = out
        self.decoder = nn.Sequential(*blocks)
        self.head = nn.Sequential(conv_bn_relu(ch, ch), nn.Conv2d(ch, out_channels, 1))

    def resize_images(self, x: torch.Tensor) -> torch.Tensor:
        """Camera images x [M,3,H,W] -> [M,3,H',W'] at ``input_hw`` (x itself when unset or already that size)."""
        return resize_images(x, self.input_hw)

    def encode_images(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Camera images x [M,3,H,W] -> backbone features [M,C_s,H_s,W_s] per scale: resized to ``input_hw``
        first when set. Each image is encoded on its own (the robustness feature cache relies on it)."""
        x = self.resize_images(x)  # [M,3,H',W']
        if self.backbone.model.conv_stem.weight.is_contiguous(memory_format=torch.channels_last):
            x = x.contiguous(memory_format=torch.channels_last)
        return self.backbone(x)  # list of [M,C_s,H_s,W_s]

    def forward(self, batch: dict) -> torch.Tensor:
        """batch: images [B,N,3,H,W], intrinsics [B,N,3,3], extrinsics [B,N,4,4], trajectory [B,1,h,w].

        Returns logits [B,3,h,w].
        """
        images = batch["images"]
        B, N, _, H, W = images.shape
        K = batch["intrinsics"].to(torch.float32)  # pixels of the H x W images
        E = batch["extrinsics"].to(torch.float32)
        traj = batch["trajectory"].to(images.dtype)  # [B,1,h,w]
        feats = self.encode_images(images.flatten(0, 1))  # list of [B*N,C_s,H_s,W_s]
        tf = self.traj_encoder(traj)  # [B,D,qh,qw]
        q = self.query.expand(B, -1, -1, -1)  # [B,D,qh,qw]
        pseudo = None
        if self.trajectory == "query":
            q = q + tf  # [B,D,qh,qw]
        else:
            pseudo = (tf, self.bev_xy)
        qh, qw = self.query_hw
        for f, attend, refine in zip(feats, self.cross_views, self.refine):
            f = f.reshape(B, N, *f.shape[1:])  # [B,N,C_s,H_s,W_s]
            tokens = q.flatten(2).transpose(1, 2)  # [B,Q,D]
            tokens = attend(tokens, self.bev_xy, f, K, E, (H, W), pseudo)  # [B,Q,D]
            q = tokens.transpose(1, 2).reshape(B, -1, qh, qw)  # [B,D,qh,qw]
            q = refine(q)  # [B,D,qh,qw]
        y = self.head(self.decoder(q))  # [B,3,qh*2^L,qw*2^L]
        out_hw = (self.grid.height, self.grid.width)
        if tuple(y.shape[-2:]) != out_hw:
            y = F.interpolate(y, size=out_hw, mode="bilinear", align_corners=False)  # [B,3,h,w]
        return y


# ----------------------------------------------------------------------------------------------- registration
#: Valid ``model.cvt.trajectory`` values.
TRAJECTORY_MODES = ("query", "camera")


@dataclass
class CvtConfig:
    """``model.cvt.*``: the CVT's own options (defaults: the study / official CVT)."""

    trajectory: str = "query"  # trajectory conditioning: "query" (fuse into the BEV queries) | "camera" (pseudo-camera)
    dim: int = 128  # embedding width
    heads: int = 4
    bev_query: int = 24  # learned BEV query side (cells); the decoder upsamples to the BEV grid
    # input size: 0 x 0 = the camera images as the loader gives them (study: 256 x 144, no resize); else the CVT
    # resizes them to this inside its forward (K stays in loader pixels)
    image_height: int = 0
    image_width: int = 0
    # backbone taps (bevbench/models/backbone.py indexing): official CVT 2 = stride 4 / 32 ch and 4 = stride 16 /
    # 112 ch of EfficientNet-B4 (the fast variant taps 3 = stride 8 instead); one cross-view attention scale each
    taps: list[int] = field(default_factory=lambda: [2, 4])
    refine_blocks: int = 2  # ResNet bottlenecks after each scale's attention (official middle: [2, 2])
    decoder_channels: list[int] = field(default_factory=lambda: [128, 128, 64])  # one x2 upsampling each


#: The flat ``model.<key>`` names these options had before the registry (old config files, ``--set`` keys).
LEGACY_KEYS = {"trajectory": "trajectory", "dim": "dim", "heads": "heads", "bev_query": "bev_query",
               "cvt_image_height": "image_height", "cvt_image_width": "image_width", "cvt_taps": "taps",
               "cvt_refine_blocks": "refine_blocks", "decoder_channels": "decoder_channels"}


def check_cvt(o: CvtConfig, spec: BuildSpec) -> None:
    """Inconsistent ``model.cvt.*`` options -> one-line :class:`BevbenchError` naming the key."""
    if o.trajectory not in TRAJECTORY_MODES:
        raise unknown_name("model.cvt.trajectory", o.trajectory, TRAJECTORY_MODES)
    if o.dim <= 0 or o.heads <= 0 or o.dim % o.heads:
        raise BevbenchError(f"dim {o.dim} must be a positive multiple of heads {o.heads}", field="model.cvt.dim")
    if o.dim % 4:
        raise BevbenchError(f"dim {o.dim} must be a multiple of 4 (bottleneck width dim/4)", field="model.cvt.dim")
    if o.bev_query <= 0:
        raise BevbenchError(f"must be positive, got {o.bev_query}", field="model.cvt.bev_query")
    if o.refine_blocks < 0:
        raise BevbenchError("must be >= 0", field="model.cvt.refine_blocks")
    if not o.decoder_channels or any(int(v) <= 0 for v in o.decoder_channels):
        raise BevbenchError(f"needs a non-empty list of positive integers, got {o.decoder_channels!r}",
                            field="model.cvt.decoder_channels")
    if not o.taps:
        raise BevbenchError("needs at least one backbone tap", field="model.cvt.taps")
    hw = (int(o.image_height), int(o.image_width))
    if min(hw) < 0 or (min(hw) == 0) != (max(hw) == 0):
        raise BevbenchError(f"CVT input size must be 0 x 0 (no resize) or both positive, got {hw[0]} x {hw[1]}",
                            field="model.cvt.image_height")


@register_model("cvt", config=CvtConfig, legacy=LEGACY_KEYS, check=check_cvt,
                summary="Cross-View Transformer: learned camera-aware attention from BEV queries to image features")
def build_cvt(spec: BuildSpec) -> CrossViewTransformer:
    """The CVT of ``spec`` (its ``options`` are a :class:`CvtConfig`); it runs on any number of cameras."""
    o = spec.options
    return CrossViewTransformer(
        spec.grid,
        spec.image_hw,
        input_hw=(int(o.image_height), int(o.image_width)),
        backbone=spec.backbone,
        pretrained=spec.pretrained,
        taps=tuple(int(t) for t in o.taps),
        dim=int(o.dim),
        heads=int(o.heads),
        query_side=int(o.bev_query),
        refine_blocks=int(o.refine_blocks),
        decoder_channels=tuple(int(c) for c in o.decoder_channels),
        trajectory=o.trajectory,
        out_channels=spec.out_channels,
    )
