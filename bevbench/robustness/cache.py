"""A content-addressed cache of per-image features, so that a model is not re-run on images it has already seen.

Sensor failures and calibration errors leave most camera images of a frame unchanged (a crash blacks one
camera, a yaw error changes only E), and every black image is the same. For a network that encodes each camera
image separately (the CVT: ``encode_images(images.flatten(0, 1))``, i.e. the optional resize to the model's
input size and the backbone), :class:`FeatureCache` wraps that step: each image of the batch is hashed (SHA-1
of its bytes, before the resize), the features of images already seen are reused, and only the new ones are
resized and go through the backbone, in one batch. The result is the same as encoding every image (BatchNorm
is in eval mode and the resize is per image, so each image's features depend only on that image; the test
compares both to float tolerance). The UNet stacks all cameras into one input and gets no cache.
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


class FeatureCache:
    """Wraps an image encoder ``[M,3,H,W] -> list of [M,C_i,H_i,W_i]``; reuses features of images seen before.

    ``enabled`` switches the cache on (off: a plain call). At most ``max_entries`` images are kept (least
    recently used dropped). ``hits`` / ``misses`` count images.
    """

    def __init__(self, encode, max_entries: int = 512):
        self.inner = encode
        self.max_entries = int(max_entries)
        self.enabled = False
        self.hits = 0
        self.misses = 0
        self._store: OrderedDict[bytes, tuple[torch.Tensor, ...]] = OrderedDict()

    def clear(self) -> None:
        self._store.clear()

    def __call__(self, x: torch.Tensor) -> list[torch.Tensor]:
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
    """Wrap ``net.encode_images`` in a :class:`FeatureCache` when the network encodes each camera image on its
    own (the CVT); returns the cache, or None for networks without a per-image encoder (the UNet). The network's
    modules and state dict are unchanged (the cache is an instance attribute shadowing the method)."""
    from bevbench.models.cvt import CrossViewTransformer

    if not isinstance(net, CrossViewTransformer):
        return None
    current = net.__dict__.get("encode_images")
    if isinstance(current, FeatureCache):
        return current
    cache = FeatureCache(net.encode_images, max_entries)
    net.encode_images = cache
    return cache
