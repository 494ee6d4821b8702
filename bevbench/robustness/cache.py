"""A content-addressed cache of per-image backbone features, so that a model is not re-run on images it has
already seen.

Sensor failures and calibration errors leave most camera images of a frame unchanged (a crash blacks one
camera, a yaw error changes only E), and every black image is the same. For a network that runs its backbone
on each camera image separately (the CVT: ``backbone(images.flatten(0, 1))``), :class:`FeatureCache` wraps
that backbone: each image of the batch is hashed (SHA-1 of its bytes), the features of images already
seen are reused, and only the new ones go through the backbone, in one batch. The result is the same as
running the backbone on every image (BatchNorm is in eval mode, so each image's features depend only on that
image; the test compares both to float tolerance). The UNet stacks all cameras into one input and gets no
cache.
"""
from __future__ import annotations

import hashlib
from collections import OrderedDict

import numpy as np
import torch
from torch import nn


def image_key(x: torch.Tensor) -> bytes:
    """Hash (SHA-1) of one image tensor's values, shape and memory layout; no copy for NCHW or NHWC memory."""
    t = x.detach()
    layout = "nchw"
    if not t.is_contiguous():
        hwc = t.permute(1, 2, 0)  # a channels_last image is contiguous in H, W, C order
        t, layout = (hwc, "nhwc") if hwc.is_contiguous() else (t.contiguous(), "nchw")
    h = hashlib.sha1(t.cpu().numpy().view(np.uint8).reshape(-1))
    h.update(f"{tuple(x.shape)}{x.dtype}{layout}".encode())
    return h.digest()


class FeatureCache(nn.Module):
    """Wraps a backbone ``[M,3,H,W] -> list of [M,C_i,H_i,W_i]``; reuses features of images seen before.

    ``enabled`` switches the cache on (off: a plain call). At most ``max_entries`` images are kept (least
    recently used dropped). ``hits`` / ``misses`` count images. Attributes the wrapped network reads from its
    backbone (``model``, ``channels``, ``reductions``) are passed through.
    """

    def __init__(self, backbone: nn.Module, max_entries: int = 512):
        super().__init__()
        self.inner = backbone
        self.max_entries = int(max_entries)
        self.enabled = False
        self.hits = 0
        self.misses = 0
        self._store: OrderedDict[bytes, tuple[torch.Tensor, ...]] = OrderedDict()

    @property
    def model(self) -> nn.Module:
        return self.inner.model

    @property
    def channels(self) -> list[int]:
        return self.inner.channels

    @property
    def reductions(self) -> list[int]:
        return self.inner.reductions

    def clear(self) -> None:
        self._store.clear()

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        if not self.enabled or x.device.type != "cpu":
            return self.inner(x)
        keys = [image_key(x[i]) for i in range(x.shape[0])]
        todo: dict[bytes, int] = {}
        for i, k in enumerate(keys):
            if k in self._store:
                self._store.move_to_end(k)
            elif k not in todo:
                todo[k] = i
        self.misses += len(todo)
        self.hits += len(keys) - len(todo)
        fresh: dict[bytes, tuple[torch.Tensor, ...]] = {}
        if todo:
            idx = torch.tensor(list(todo.values()))
            outs = self.inner(x.index_select(0, idx))  # list of [m,C_i,H_i,W_i]
            for j, k in enumerate(todo):
                fresh[k] = tuple(o[j].clone() for o in outs)
        feats = [fresh[k] if k in fresh else self._store[k] for k in keys]
        for k, v in fresh.items():
            self._store[k] = v
        while len(self._store) > self.max_entries:
            self._store.popitem(last=False)
        return [torch.stack([f[t] for f in feats]) for t in range(len(feats[0]))]


def attach(net: nn.Module, max_entries: int = 512) -> FeatureCache | None:
    """Wrap ``net.backbone`` in a :class:`FeatureCache` when the network runs it per camera image (the CVT);
    returns the cache, or None for networks without a per-image backbone (the UNet)."""
    from bevbench.models.cvt import CrossViewTransformer

    if not isinstance(net, CrossViewTransformer):
        return None
    if isinstance(net.backbone, FeatureCache):
        return net.backbone
    cache = FeatureCache(net.backbone, max_entries)
    net.backbone = cache
    return cache
