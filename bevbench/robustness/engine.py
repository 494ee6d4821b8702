"""``--engine``: what runs a network's image encoder (the resize and the backbone) during a robustness pass.

The engines apply to any network with a per-image encoder, the registry's contract for the CVT and lift
(:func:`bevbench.robustness.cache.has_image_encoder`): a method ``encode_images(x [M,3,H,W])`` that is
``backbone(resize_images(x))``, with the attributes ``backbone`` and ``input_hw``.

* ``torch`` (default): PyTorch, as in training.
* ``openvino`` (CPU only): each such network's backbone (BatchNorms folded first, when ``fold``) is converted once
  with ``openvino.convert_model`` and compiled for the CPU by OpenVINO Runtime, at the pass's precision
  (``INFERENCE_PRECISION_HINT`` f32 for "32-true", bf16 for "bf16-mixed") and with torch's thread count. The
  resize stays in torch (the network's ``resize_images``), and so does everything after the backbone (the CVT's
  cross-view attention and decoder, lift's neck, lifting and BEV network: faster in torch here). Measured on
  the quick preset's backbone (2-core AMD EPYC with AVX-512 BF16, 1 thread, 8 frames of 4 cameras): fp32 51 vs
  87 ms/frame in torch with features equal to 3e-8; bf16 31 vs 51-61 ms/frame under torch's autocast, features
  within 4e-4 of fp32 (docs/robustness.md, Speed). Conversion takes about 5 s per model.

``encoder_batch`` (``--encoder-batch``, default 8; either engine): the CVT's encoder runs on at most that many
images per call, the rest of the network on the whole batch. A batch of 8 frames of 4 cameras is 32 images, and
their EfficientNet activations (the expanded MBConv stages) no longer fit the caches: on the quick preset's
backbone (1 thread) 8 images per call cost torch 64.6 instead of 84.8 ms/frame in fp32 and 43.3 instead of 57.0
in bf16, OpenVINO bf16 26.9 instead of 37.3, while the cross-view attention and the decoder are cheapest on the
whole batch (docs/robustness.md, Speed). Each image's features depend on that image alone (eval mode), so the
outputs are those of one call to float rounding. 0 = all images of a batch in one call.

A network without a per-image encoder (the UNet) runs in torch whatever the engine (the whole UNet in OpenVINO
was slower than torch bf16 here: 42 vs 28 ms/frame); the run's notes say so. The converted encoder is an
instance attribute of the network (``net.encode_images``), so the feature cache
(:mod:`bevbench.robustness.cache`) wraps it as it wraps torch's, and the checkpoint is unchanged; at the end of
the run :func:`detach` removes both and releases the OpenVINO objects (no reference cycle is left for the
garbage collector to finalise at some later, arbitrary point).
"""
from __future__ import annotations

import warnings
import weakref

import torch

from bevbench.errors import BevbenchError
from bevbench.robustness.cache import has_image_encoder

ENGINES = ("torch", "openvino")
#: Default of ``--encoder-batch``: images per call of a CVT's image encoder (module docstring).
ENCODER_BATCH = 8


def check_engine(engine: str) -> str:
    """``engine`` if it is one of :data:`ENGINES`, else a one-line :class:`BevbenchError`."""
    if str(engine) not in ENGINES:
        raise BevbenchError(f"unknown engine {engine!r}; valid: {', '.join(ENGINES)}", field="--engine")
    return str(engine)


def require_openvino():
    """The openvino module; not installed: a one-line :class:`BevbenchError` naming ``--engine``."""
    try:
        import openvino
    except ImportError:
        raise BevbenchError("OpenVINO is not installed: pip install 'bevbench[openvino]' (or use --engine torch)",
                            field="--engine") from None
    return openvino


class OpenVinoEncoder:
    """``[M,3,H,W] -> list of [M,C_s,H_s,W_s]`` like the network's ``encode_images``, the backbone run by OpenVINO
    Runtime (batch dimension dynamic, image size that of the network's input after ``resize_images``)."""

    def __init__(self, net, precision: str = "32-true", threads: int = 1):
        ov = require_openvino()
        with torch.no_grad():
            h, w = net.resize_images(torch.zeros(1, 3, *net.image_hw)).shape[-2:]  # the backbone's input size
        self._net = weakref.ref(net)  # for resize_images; no strong reference: no cycle for the garbage collector
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # OpenVINO traces with torch.jit.trace, which warns that it is deprecated
            model = ov.convert_model(net.backbone.eval(), example_input=torch.zeros(2, 3, h, w), input=[(-1, 3, h, w)])
        config = {
            "INFERENCE_PRECISION_HINT": "bf16" if precision == "bf16-mixed" else "f32",
            "INFERENCE_NUM_THREADS": max(1, int(threads)),
            "NUM_STREAMS": 1,
            "PERFORMANCE_HINT": "LATENCY",
            "ENABLE_CPU_PINNING": False,  # two ranks of --devices 2 would both pin their thread to the same core
        }
        self.compiled = ov.Core().compile_model(model, "CPU", config)
        self.request = self.compiled.create_infer_request()
        self.hw = (h, w)

    def close(self) -> None:
        """Release the compiled model and its request now (not whenever the garbage collector gets to them)."""
        self.request = self.compiled = None

    def __call__(self, x: torch.Tensor) -> list[torch.Tensor]:
        net = self._net()
        if self.compiled is None or net is None:
            raise RuntimeError("this OpenVINO encoder was closed")
        with torch.autocast("cpu", enabled=False):
            x = net.resize_images(x.float())  # [M,3,H',W']
        res = self.request.infer([x.contiguous().numpy()])  # outputs copied out of the request
        return [torch.from_numpy(res[o]) for o in self.compiled.outputs]  # list of [M,C_s,H_s,W_s]


class ChunkedEncoder:
    """``[M,3,H,W] -> list of [M,C_s,H_s,W_s]`` by calling ``inner`` on at most ``chunk`` images at a time and
    concatenating its outputs per scale (module docstring: ``encoder_batch``)."""

    def __init__(self, inner, chunk: int):
        if chunk <= 0:
            raise ValueError(f"chunk must be > 0, got {chunk}")
        self.inner, self.chunk = inner, int(chunk)

    def __call__(self, x: torch.Tensor) -> list[torch.Tensor]:
        if x.shape[0] <= self.chunk:
            return self.inner(x)
        parts = [self.inner(x[i:i + self.chunk]) for i in range(0, x.shape[0], self.chunk)]  # each a list of [m,C_s,H_s,W_s]
        return [torch.cat(scale) for scale in zip(*parts)]  # list of [M,C_s,H_s,W_s]


def check_encoder_batch(n: int) -> int:
    """``--encoder-batch``: images per encoder call, >= 0 (0 = the whole batch)."""
    if int(n) != n or n < 0:
        raise BevbenchError(f"must be an integer >= 0 (0 = all images of a batch at once), got {n}", field="--encoder-batch")
    return int(n)


def apply_engine(label: str, net, engine: str, precision: str, threads: int, encoder_batch: int = 0) -> str | None:
    """Run ``net``'s image encoder on ``engine``, on at most ``encoder_batch`` images per call (> 0), in place;
    returns a note for the run when the engine does not apply to this network (None otherwise)."""
    if not has_image_encoder(net):
        if engine == "torch":
            return None
        return (f"{label}: runs in torch under --engine {engine} (its network has no per-image encoder, encode_images; "
                "the whole UNet in OpenVINO was slower than torch)")
    if engine == "openvino":
        net.encode_images = OpenVinoEncoder(net, precision, threads)
    if encoder_batch > 0:
        net.encode_images = ChunkedEncoder(net.encode_images, encoder_batch)
    return None


def detach(net) -> None:
    """Undo :func:`apply_engine` and :func:`bevbench.robustness.cache.attach` on ``net``: the instance attribute
    ``encode_images`` (a feature cache around a chunked encoder around an OpenVINO encoder, or any part of that
    chain) is removed, so the network's own method is back, and an OpenVINO encoder is closed."""
    enc = net.__dict__.pop("encode_images", None)
    while enc is not None:
        if isinstance(enc, OpenVinoEncoder):
            enc.close()
        enc = getattr(enc, "inner", None)  # FeatureCache and ChunkedEncoder wrap the next encoder as .inner
