"""A content-addressed cache of per-image features, so that a model is not re-run on images it has already seen.

Sensor failures and calibration errors leave most camera images of a frame unchanged (a crash blacks one
camera, a yaw error changes only E), and every black image is the same. For any network that encodes each camera
image separately through a method ``encode_images(x [M,3,H,W]) -> list of features`` (the registry's contract for
the CVT and lift: the optional resize to the model's input size and the backbone), :class:`FeatureCache` wraps
that step: each image of the batch is hashed (before the resize), the features of images already seen are reused,
and only the new ones are resized and go through the backbone, in one batch. The result is the same as encoding
every image (BatchNorm is in eval mode and the resize is per image, so each image's features depend only on that
image; the test compares both to float tolerance). A network without ``encode_images`` (the UNet stacks all
cameras into one input) gets no cache.

The key of an image on the CPU is the SHA-1 of its bytes (:func:`image_key`); on an accelerator the images are not
copied to the host: the key is a 128-bit universal hash computed on the device (:func:`device_keys`, two random
linear forms of its bit patterns modulo 2^64), of which only the 16 bytes per image come back.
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


_WEIGHTS: dict[tuple[int, str], torch.Tensor] = {}


def device_keys(x: torch.Tensor) -> list[bytes]:
    """Keys of the images ``x`` [M,...] on any device without copying them to the host: per image two sums
    ``sum_i w_ki b_i mod 2^64`` of its elements' bit patterns ``b`` (int64 arithmetic wraps) with fixed random odd
    weights ``w`` (seeded, one set per length and device), plus the shape, dtype and layout; 16 bytes per image
    cross to the host."""
    t = x.detach().contiguous()
    views = {8: torch.int64, 4: torch.int32, 2: torch.int16, 1: torch.uint8}
    bits = t.reshape(t.shape[0], -1).view(views[t.element_size()]).to(torch.int64)  # [M,L]
    key = (bits.shape[1], str(t.device))
    if key not in _WEIGHTS:
        g = torch.Generator().manual_seed(0x5EED)
        w = torch.randint(-(2 ** 62), 2 ** 62, (2, bits.shape[1]), generator=g, dtype=torch.int64) * 2 + 1  # [2,L] odd
        _WEIGHTS[key] = w.to(t.device)
    w = _WEIGHTS[key]
    h = torch.stack([(bits * w[k]).sum(1) for k in range(2)], 1).cpu().numpy()  # [M,2] int64
    tail = f"{tuple(x.shape[1:])}{x.dtype}".encode()
    return [h[i].tobytes() + tail for i in range(h.shape[0])]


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
        self.last_keys: list[bytes] | None = None  # the keys of the last call's images (None: cache off)
        self._store: OrderedDict[bytes, tuple[torch.Tensor, ...]] = OrderedDict()

    def clear(self) -> None:
        self._store.clear()
        self.last_keys = None

    def __call__(self, x: torch.Tensor) -> list[torch.Tensor]:
        if not self.enabled:
            self.last_keys = None
            return self.inner(x)
        keys = [image_key(x[i]) for i in range(x.shape[0])] if x.device.type == "cpu" else device_keys(x)
        self.last_keys = keys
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


def has_image_encoder(net: nn.Module) -> bool:
    """Whether ``net`` encodes each camera image on its own: a callable ``encode_images`` (the registry's contract
    for per-image networks, with ``backbone``, ``input_hw`` and ``resize_images``)."""
    return callable(getattr(net, "encode_images", None))


def attach(net: nn.Module, max_entries: int = 512) -> FeatureCache | None:
    """Wrap ``net.encode_images`` in a :class:`FeatureCache` when the network encodes each camera image on its
    own (it has ``encode_images``: the CVT, lift, any registered model keeping that contract); returns the cache,
    or None for networks without a per-image encoder (the UNet). The network's modules and state dict are
    unchanged (the cache is an instance attribute shadowing the method)."""
    if not has_image_encoder(net):
        return None
    current = net.__dict__.get("encode_images")
    if isinstance(current, FeatureCache):
        return current
    cache = FeatureCache(net.encode_images, max_entries)
    net.encode_images = cache
    return cache
