"""The study's UNet baseline: every camera image and the trajectory raster stacked channel-wise into one image.

    images [B,N,3,H,W] --resize--> [B,3N,Hu,Wu];  trajectory [B,1,h,w] --resize--> [B,1,Hu,Wu]
    concat [B,3N+1,Hu,Wu] --encoder (shared backbone factory, in_chans = 3N+1, taps at strides 2..32)-->
    decoder (x2 upsample, concat skip, 2 x conv3x3-BN-ReLU per stage; last stage back to Hu x Wu) -->
    3x3 conv -> [B,3,Hu,Wu] --bilinear resize--> logits [B,3,h,w]

There is no geometry: the network must learn the camera-to-BEV mapping from the stacking order alone, so the
camera order (and N) is fixed at construction.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from bevbench.errors import BevbenchError
from bevbench.geometry import BevGrid
from bevbench.models.backbone import build_backbone
from bevbench.models.registry import BuildSpec, register_model


def _resize(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """x [B,C,h,w] -> [B,C,*size]: area averaging when shrinking (keeps thin raster lines), bilinear otherwise."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    if x.shape[-2] >= size[0] and x.shape[-1] >= size[1]:
        return F.interpolate(x, size=size, mode="area")
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


class UNetDecoderBlock(nn.Module):
    """Upsample to the skip's size (or x2 without a skip), concat the skip, two conv3x3-BN-ReLU."""

    def __init__(self, in_ch: int, skip_ch: int, out_ch: int):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(in_ch + skip_ch, out_ch, 3, padding=1, bias=False),
            nn.BatchNorm2d(out_ch),
            nn.ReLU(inplace=True),
            nn.Conv2d(out_ch, out_ch, 3, padding=1, bias=False),
            nn.BatchNorm2d(out_ch),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None, size: tuple[int, int]) -> torch.Tensor:
        """x [B,C_in,h,w], skip [B,C_skip,H',W'] or None, size (H', W') -> [B,C_out,H',W']."""
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=False)  # [B,C_in,H',W']
        if skip is not None:
            x = torch.cat([x, skip], 1)  # [B,C_in+C_skip,H',W']
        return self.conv(x)  # [B,C_out,H',W']


class UNet(nn.Module):
    """UNet baseline: ``forward(batch) -> logits [B,3,h,w]`` for exactly ``n_cameras`` cameras.

    ``input_hw`` (pixels) is the common size images and trajectory are resized to; ``taps`` the encoder outputs
    (backbone.py indexing, shallow to deep); ``decoder_channels`` one block per tap (deepest first), the last
    block upsamples to ``input_hw`` without a skip.
    """

    def __init__(
        self,
        grid: BevGrid,
        n_cameras: int,
        *,
        input_hw: tuple[int, int] = (192, 192),
        backbone: str = "efficientnet_b4",
        pretrained: str = "none",
        taps: tuple[int, ...] = (1, 2, 3, 5, 7),
        decoder_channels: tuple[int, ...] = (256, 128, 64, 32, 16),
        out_channels: int = 3,
    ):
        super().__init__()
        if len(decoder_channels) != len(taps):
            raise BevbenchError(f"needs one decoder block per encoder tap ({len(taps)}), got {len(decoder_channels)}",
                                field="model.unet_decoder_channels")
        self.grid, self.n_cameras, self.input_hw = grid, int(n_cameras), tuple(input_hw)
        self.encoder = build_backbone(backbone, pretrained=pretrained, in_chans=3 * self.n_cameras + 1,
                                      out_indices=taps)
        enc = self.encoder.channels[::-1]  # deepest first
        skips = enc[1:] + [0]  # the last block has no skip (full input resolution)
        blocks, ch = [], enc[0]
        for skip_ch, out in zip(skips, decoder_channels):
            blocks.append(UNetDecoderBlock(ch, skip_ch, out))
            ch = out
        self.decoder = nn.ModuleList(blocks)
        self.head = nn.Conv2d(ch, out_channels, 3, padding=1)

    def forward(self, batch: dict) -> torch.Tensor:
        """batch: images [B,N,3,H,W], trajectory [B,1,h,w] -> logits [B,3,h,w]."""
        images = batch["images"]
        B, N, _, H, W = images.shape
        if N != self.n_cameras:
            raise BevbenchError(f"UNet was built for {self.n_cameras} cameras, batch has {N}", field="images")
        x = _resize(images.reshape(B, N * 3, H, W), self.input_hw)  # [B,3N,Hu,Wu]
        t = _resize(batch["trajectory"].to(x.dtype), self.input_hw)  # [B,1,Hu,Wu]
        x = torch.cat([x, t], 1)  # [B,3N+1,Hu,Wu]
        if self.encoder.model.conv_stem.weight.is_contiguous(memory_format=torch.channels_last):
            x = x.contiguous(memory_format=torch.channels_last)
        feats = self.encoder(x)[::-1]  # deepest first: [B,C_i,Hu/s_i,Wu/s_i]
        y = feats[0]
        for i, block in enumerate(self.decoder):
            skip = feats[i + 1] if i + 1 < len(feats) else None
            size = tuple(skip.shape[-2:]) if skip is not None else self.input_hw
            y = block(y, skip, size)  # [B,C_i,...]
        y = self.head(y)  # [B,3,Hu,Wu]
        return F.interpolate(y, size=(self.grid.height, self.grid.width), mode="bilinear",
                             align_corners=False)  # [B,3,h,w]


# ----------------------------------------------------------------------------------------------- registration
@dataclass
class UNetConfig:
    """``model.unet.*``: the UNet's own options (defaults: the study's baseline)."""

    input_height: int = 192  # common size every camera image and the trajectory are resized to
    input_width: int = 192
    taps: list[int] = field(default_factory=lambda: [1, 2, 3, 5, 7])  # encoder outputs: strides 2, 4, 8, 16, 32
    decoder_channels: list[int] = field(default_factory=lambda: [256, 128, 64, 32, 16])  # deepest first


#: The flat ``model.<key>`` names these options had before the registry (old config files, ``--set`` keys).
LEGACY_KEYS = {"unet_input_height": "input_height", "unet_input_width": "input_width", "unet_taps": "taps",
               "unet_decoder_channels": "decoder_channels"}


def check_unet(o: UNetConfig, spec: BuildSpec) -> None:
    """Inconsistent ``model.unet.*`` options -> one-line :class:`BevbenchError` naming the key."""
    if not o.decoder_channels or any(int(v) <= 0 for v in o.decoder_channels):
        raise BevbenchError(f"needs a non-empty list of positive integers, got {o.decoder_channels!r}",
                            field="model.unet.decoder_channels")
    if o.input_height <= 0 or o.input_width <= 0:
        raise BevbenchError("UNet input size must be positive", field="model.unet.input_height")
    if not o.taps:
        raise BevbenchError("needs at least one backbone tap", field="model.unet.taps")


@register_model("unet", config=UNetConfig, legacy=LEGACY_KEYS, check=check_unet,
                summary="UNet baseline: the cameras and the route raster stacked as image channels, no geometry")
def build_unet(spec: BuildSpec) -> UNet:
    """The UNet of ``spec`` (its ``options`` are a :class:`UNetConfig`), for exactly ``spec.n_cameras`` cameras."""
    o = spec.options
    return UNet(
        spec.grid,
        spec.n_cameras,
        input_hw=(int(o.input_height), int(o.input_width)),
        backbone=spec.backbone,
        pretrained=spec.pretrained,
        taps=tuple(int(t) for t in o.taps),
        decoder_channels=tuple(int(c) for c in o.decoder_channels),
        out_channels=spec.out_channels,
    )
