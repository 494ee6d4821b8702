"""``--accelerator`` and ``--precision`` of a robustness run: where the model forwards run and in which arithmetic.

* ``cpu``: every forward on the CPU (``--devices N``: the batches split over N CPU processes), optionally under
  ``torch.autocast("cpu", torch.bfloat16)`` (``--precision bf16-mixed``). What ``bevbench robustness`` always did.
* ``gpu``: every forward on a CUDA device (``--devices N``: the batches split over N GPUs, one process each), under
  ``torch.autocast("cuda", torch.bfloat16)`` for ``bf16-mixed``. The loader still decodes and corrupts the uint8
  images on the CPU (its workers); each batch goes to the device as uint8 and is normalised there. The OpenVINO
  engine is CPU-only.
* ``auto``: ``gpu`` when ``torch.cuda.is_available()``, else ``cpu``.

In fp32 a GPU's numbers differ from the CPU's by float rounding only (cuDNN's convolution algorithms, TF32 where
torch allows it by default), not by anything the benchmark does differently.
"""
from __future__ import annotations

import contextlib
import itertools
from typing import Any

import torch

from bevbench.errors import BevbenchError

ACCELERATORS = ("auto", "cpu", "gpu")
PRECISIONS = ("32-true", "bf16-mixed")  # --precision of the robustness pass


def check_precision(precision: str) -> str:
    """``precision`` if it is one of :data:`PRECISIONS` ("32" is "32-true"), else a :class:`BevbenchError`."""
    p = "32-true" if str(precision) in ("32", "fp32") else str(precision)
    if p not in PRECISIONS:
        raise BevbenchError(f"unknown precision {precision!r}; valid: {', '.join(PRECISIONS)}", field="--precision")
    return p


def resolve_accelerator(accelerator: str = "auto", *, devices: int = 1, engine: str = "torch") -> str:
    """``--accelerator`` -> "cpu" or "gpu" (module docstring); one-line :class:`BevbenchError` for an unknown name,
    ``gpu`` without CUDA, more ``--devices`` than GPUs, or ``--engine openvino`` on a GPU."""
    acc = str(accelerator).strip().lower()
    if acc == "cuda":
        acc = "gpu"
    if acc not in ACCELERATORS:
        raise BevbenchError(f"unknown accelerator {accelerator!r}; valid: {', '.join(ACCELERATORS)}", field="--accelerator")
    if acc == "auto":
        acc = "gpu" if torch.cuda.is_available() else "cpu"
    if acc == "gpu":
        if not torch.cuda.is_available():
            raise BevbenchError("gpu asked for, but torch sees no CUDA device (torch.cuda.is_available() is False); "
                                "use --accelerator cpu or auto", field="--accelerator")
        if int(devices) > torch.cuda.device_count():
            raise BevbenchError(f"{devices} GPUs asked for, {torch.cuda.device_count()} visible", field="--devices")
        if engine != "torch":
            raise BevbenchError(f"--engine {engine} runs on the CPU only; use --engine torch on a GPU (or --accelerator cpu)",
                                field="--engine")
    return acc


def autocast(precision: str, device: str | torch.device = "cpu"):
    """The context the model forwards run in: bf16 autocast on the device's type for "bf16-mixed", nothing for fp32."""
    if precision == "bf16-mixed":
        return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def to_device(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    """``batch`` with every tensor on ``device`` (the uint8 images move before they are normalised: 4x fewer bytes);
    the same dict on the CPU."""
    if device.type == "cpu":
        return batch
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def module_device(module: torch.nn.Module) -> torch.device:
    """The device of ``module``'s first parameter or buffer (the CPU for one with neither)."""
    for t in itertools.chain(module.parameters(), module.buffers()):
        return t.device
    return torch.device("cpu")
