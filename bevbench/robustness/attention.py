"""A cache of per-camera partial attentions for the CVT's first cross-view attention, so that an instance which
changes only some cameras' images (a crash, a lost frame, a removed camera, the blind reference) does not redo the
attention over the unchanged ones.

The CVT's cross-view attention is one softmax over the tokens of all cameras (:mod:`bevbench.models.cvt`). A
softmax over a union of key sets is the log-sum-exp merge of the softmaxes over each set: with camera ``n``'s
partial output ``o_n`` (attention over its own tokens) and its log-sum-exp ``l_n`` (per query and head),

    l = logsumexp_n l_n,    o = sum_n exp(l_n - l) o_n

is exactly the joint attention (float rounding only). At the **first scale** the query is the learned BEV query
plus the encoded route raster, the same for every instance of a batch, and camera ``n``'s keys depend only on its
own image features, K and E (``CrossViewAttention.project_keys``); so a partial keyed on (the image's key in the
:class:`~bevbench.robustness.cache.FeatureCache`, K_n, E_n, the query) is computed once per batch and re-used by
every instance in which that camera shows the same image under the same calibration: the clean images, the
black image of a crashed or lost camera, the mean image of the blind reference. A removed camera is simply left
out of the merge. Calibration instances change K or E, so their partials are new (computed, not re-used: the
work as the joint attention in per-camera pieces, which the CPU kernel runs slower than one joint call: 4 x
13.5 against 44 ms at the quick preset), so the robustness loop switches the cache off for them (``enabled``)
and they attend jointly. The later scales attend from a query that already
depends on the instance, and run as usual.

The partials come from PyTorch's CPU flash-attention kernel, which returns the log-sum-exp beside the output
(``aten._scaled_dot_product_flash_attention_for_cpu``, the kernel ``scaled_dot_product_attention`` itself runs
on the CPU); so the cache is attached on the CPU only (a GPU run attends jointly, as in training). At the quick
preset it saves the first scale's key projection and attention, 90 of the 187 ms of a 4-camera CVT's forward
on cached features (batch of 8 frames, one thread, bf16), for 28 of the 38 instances of the clean pass.
Numerically the merged attention equals the joint one to float rounding: 5e-7 in fp32 (test), the bf16 rounding
of the partial outputs under ``--precision bf16-mixed``.
"""
from __future__ import annotations

import torch
from torch import nn

from bevbench.robustness.cache import FeatureCache, image_key


def _partial(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, bias: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Attention of q [M,hd,Q,dh] over k, v [M,hd,T,dh] with the additive bias [M,hd,1,T] -> (output [M,hd,Q,dh],
    log-sum-exp [M,hd,Q] float32): the CPU flash kernel, inputs in q's dtype."""
    dt = q.dtype
    out, lse = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu(
        q, k.to(dt), v.to(dt), 0.0, False, attn_mask=bias.to(dt), scale=scale)
    return out, lse.float()


def merge(outs: torch.Tensor, lses: torch.Tensor) -> torch.Tensor:
    """Partial outputs [B,N',hd,Q,dh] and their log-sum-exps [B,N',hd,Q] over disjoint key sets -> the attention
    over their union [B,hd,Q,dh] (float32)."""
    lse = torch.logsumexp(lses, dim=1, keepdim=True)  # [B,1,hd,Q]
    w = torch.exp(lses - lse)  # [B,N',hd,Q]
    return (w[..., None] * outs.float()).sum(1)  # [B,hd,Q,dh]


class PartialAttentionCache:
    """Wraps ``attention.forward`` (a :class:`~bevbench.models.cvt.CrossViewAttention`, the first scale of a
    CVT whose route raster goes into the query); re-uses per-camera partials (module docstring) while the
    network's :class:`FeatureCache` is enabled and holds the keys of this forward's images. ``hits`` / ``misses``
    count (sample, camera) partials."""

    def __init__(self, attention: nn.Module, features: FeatureCache):
        self.attention, self.features = attention, features
        self.inner = attention.forward
        self.enabled = True  # off: the joint attention (an instance whose partials nothing would re-use)
        self.hits = 0
        self.misses = 0
        self._store: dict[tuple[bytes, ...], tuple[torch.Tensor, torch.Tensor]] = {}

    def clear(self) -> None:
        self._store.clear()

    def __call__(self, x, bev_xy, feats, intrinsics, extrinsics, image_hw, traj=None) -> torch.Tensor:
        keys = self.features.last_keys if self.features.enabled and self.enabled else None
        B, N = feats.shape[:2]
        if traj is not None or keys is None or len(keys) != B * N:
            return self.inner(x, bev_xy, feats, intrinsics, extrinsics, image_hw, traj)
        att = self.attention
        q = att.project_query(x, bev_xy)  # [B,hd,Q,dh]
        qkeys = [image_key(x[b].contiguous()) for b in range(B)]  # the query of sample b (the same in every instance)
        K = intrinsics.to(torch.float32).cpu().numpy()
        E = extrinsics.to(torch.float32).cpu().numpy()
        ids = [[(keys[b * N + n], K[b, n].tobytes(), E[b, n].tobytes(), qkeys[b]) for n in range(N)] for b in range(B)]
        todo: dict[tuple[bytes, ...], tuple[int, int]] = {}
        for b in range(B):
            for n in range(N):
                if ids[b][n] not in self._store and ids[b][n] not in todo:
                    todo[ids[b][n]] = (b, n)
        self.misses += len(todo)
        self.hits += B * N - len(todo)
        if todo:
            bi = torch.tensor([b for b, _ in todo.values()])
            ni = torch.tensor([n for _, n in todo.values()])
            f = feats[bi, ni][:, None]  # [M,1,C,h,w]
            k, v, bias = att.project_keys(f, intrinsics[bi, ni][:, None], extrinsics[bi, ni][:, None], image_hw)  # [M,hd,T_n,dh]
            out, lse = _partial(q.index_select(0, bi), k, v, bias, att.scale)  # [M,hd,Q,dh], [M,hd,Q]
            for j, key in enumerate(todo):
                self._store[key] = (out[j], lse[j])
        outs = torch.stack([torch.stack([self._store[i][0] for i in row]) for row in ids])  # [B,N,hd,Q,dh]
        lses = torch.stack([torch.stack([self._store[i][1] for i in row]) for row in ids])  # [B,N,hd,Q]
        z = merge(outs, lses).to(q.dtype)  # [B,hd,Q,dh]
        return att.finish(z, x)  # [B,Q,D]


def available() -> bool:
    """Whether this PyTorch has the CPU flash-attention kernel that returns the log-sum-exp."""
    return hasattr(torch.ops.aten, "_scaled_dot_product_flash_attention_for_cpu")


def attach_attention(net: nn.Module, features: FeatureCache | None) -> PartialAttentionCache | None:
    """Wrap the first cross-view attention of a CVT-like ``net`` (``cross_views``, route raster in the query)
    whose images go through ``features``; None for any other network, without a feature cache, or without the
    CPU kernel. The caller runs it on the CPU only. The module's state dict is unchanged (an instance attribute
    shadows ``forward``; :func:`detach_attention` removes it)."""
    views = getattr(net, "cross_views", None)
    if features is None or not views or getattr(net, "trajectory", "query") != "query" or not available():
        return None
    first = views[0]
    if not all(callable(getattr(first, a, None)) for a in ("project_keys", "project_query", "finish")):
        return None
    current = first.__dict__.get("forward")
    if isinstance(current, PartialAttentionCache):
        return current
    cache = PartialAttentionCache(first, features)
    first.forward = cache
    return cache


def detach_attention(net: nn.Module) -> None:
    """Remove what :func:`attach_attention` attached (nothing when there is none)."""
    views = getattr(net, "cross_views", None)
    if views and isinstance(views[0].__dict__.get("forward"), PartialAttentionCache):
        del views[0].forward

