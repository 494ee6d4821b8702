"""``--engine``: what runs the CVT's image encoder (the resize and the backbone) during a robustness pass.

* ``torch`` (default): PyTorch, as in training.
* ``openvino``: each CVT's backbone (BatchNorms folded first, when ``fold``) is converted once with
  ``openvino.convert_model`` and compiled for the CPU by OpenVINO Runtime, at the pass's precision
  (``INFERENCE_PRECISION_HINT`` f32 for "32-true", bf16 for "bf16-mixed") and with torch's thread count. The
  resize stays in torch (:meth:`~bevbench.models.cvt.CrossViewTransformer.resize_images`), and so does
  everything after the backbone (the cross-view attention and the decoder: faster in torch here). Measured on
  the quick preset's backbone (2-core AMD EPYC with AVX-512 BF16, 1 thread, 8 frames of 4 cameras): fp32 51 vs
  87 ms/frame in torch with features equal to 3e-8; bf16 31 vs 51-61 ms/frame under torch's autocast, features
  within 4e-4 of fp32 (docs/robustness.md, Speed). Conversion takes about 5 s per model.

The UNet runs in torch whatever the engine (it has no per-image encoder, and its whole network in OpenVINO
was slower than torch bf16 here: 42 vs 28 ms/frame); the run's notes say so. The converted encoder is an
instance attribute of the network (``net.encode_images``), so the feature cache
(:mod:`bevbench.robustness.cache`) wraps it as it wraps torch's, and the checkpoint is unchanged; at the end of
the run :func:`detach` removes both and releases the OpenVINO objects (no reference cycle is left for the
garbage collector to finalise at some later, arbitrary point).
"""
from __future__ import annotations

import warnings

import torch

from bevbench.errors import BevbenchError

ENGINES = ("torch", "openvino")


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
    """``[M,3,H,W] -> list of [M,C_s,H_s,W_s]`` like ``CrossViewTransformer.encode_images``, the backbone run by
    OpenVINO Runtime (batch dimension dynamic, image size that of the network's input)."""

    def __init__(self, net, precision: str = "32-true", threads: int = 1):
        ov = require_openvino()
        h, w = net.input_hw or net.image_hw
        self.input_hw = net.input_hw  # no reference to the network: no cycle left for the garbage collector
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
        from bevbench.models.cvt import resize_images

        if self.compiled is None:
            raise RuntimeError("this OpenVINO encoder was closed")
        with torch.autocast("cpu", enabled=False):
            x = resize_images(x.float(), self.input_hw)  # [M,3,H',W']
        res = self.request.infer([x.contiguous().numpy()])  # outputs copied out of the request
        return [torch.from_numpy(res[o]) for o in self.compiled.outputs]  # list of [M,C_s,H_s,W_s]


def apply_engine(label: str, net, engine: str, precision: str, threads: int) -> str | None:
    """Run ``net``'s image encoder on ``engine`` (in place); returns a note for the run when the engine does not
    apply to this network (None otherwise)."""
    from bevbench.models.cvt import CrossViewTransformer

    if engine == "torch":
        return None
    if not isinstance(net, CrossViewTransformer):
        return f"{label}: runs in torch under --engine {engine} (no per-image encoder; the whole UNet in OpenVINO was slower than torch)"
    net.encode_images = OpenVinoEncoder(net, precision, threads)
    return None


def detach(net) -> None:
    """Undo :func:`apply_engine` and :func:`bevbench.robustness.cache.attach` on ``net``: the instance attribute
    ``encode_images`` (a feature cache, an OpenVINO encoder, or a cache around one) is removed, so the network's
    own method is back, and an OpenVINO encoder is closed."""
    enc = net.__dict__.pop("encode_images", None)
    inner = getattr(enc, "inner", enc)  # a FeatureCache wraps the encoder
    if isinstance(inner, OpenVinoEncoder):
        inner.close()
