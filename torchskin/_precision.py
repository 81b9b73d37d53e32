"""The precision policy for float16 and bfloat16 inputs (and autocast).

Skinning blends many terms per vertex, normalises quaternions and takes signs of dot products;
in half precision the sign tests flip near ``p . q = 0`` and the blends lose digits (direct
skinning notes, section 13: float16 DQS reaches errors of 6.4 through flipped signs). So:

- **Inputs** in float16 or bfloat16 are computed in **float32**: every accumulation, sign test and
  normalisation happens in float32, and the result is cast back to the input dtype. Gradients flow
  through both casts (they arrive in the input dtype).
- **Under autocast** (``torch.autocast``) the skinning functions run with autocast disabled, in
  float32 for half inputs and in the input dtype otherwise, so that autocast cannot lower the
  blend's matrix products to half precision; the result has the input dtype.
- float32 and float64 inputs are computed in their own dtype (no cost, no change).
- Mixed dtypes are still an error (:class:`~torchskin.errors.DTypeError`), as for full precision.

:func:`compute_dtype` is the rule; :func:`needs_upcast` and :func:`run_upcast` apply it at the
entry of a function in two lines::

    if needs_upcast(verts, weights, transforms):
        return run_upcast(linear_blend_skinning, verts, weights, transforms, indices)
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable
from typing import Any

import torch

__all__ = ["LOW_PRECISION", "compute_dtype", "needs_upcast", "run_upcast"]

#: Dtypes computed in float32.
LOW_PRECISION = (torch.float16, torch.bfloat16)

# Set while run_upcast calls its function: nested skinning calls take their normal path.
_state = threading.local()


def compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype a skinning function computes in for inputs of ``dtype``.

    Example:
        >>> import torch
        >>> from torchskin._precision import compute_dtype
        >>> compute_dtype(torch.bfloat16), compute_dtype(torch.float64)
        (torch.float32, torch.float64)
    """
    return torch.float32 if dtype in LOW_PRECISION else dtype


def _autocast_on(device_type: str) -> bool:
    try:
        return torch.is_autocast_enabled(device_type)
    except TypeError:  # torch < 2.4: no device argument
        if device_type == "cpu":
            return torch.is_autocast_cpu_enabled()
        return device_type == "cuda" and torch.is_autocast_enabled()
    except RuntimeError:  # a device without autocast (meta, ...)
        return False


def needs_upcast(*tensors: Any) -> bool:
    """Whether any tensor is float16/bfloat16, or autocast is on for the first tensor's device."""
    if getattr(_state, "active", False):
        return False
    first = None
    for tensor in tensors:
        if isinstance(tensor, torch.Tensor):
            if tensor.dtype in LOW_PRECISION:
                return True
            first = tensor if first is None else first
    if first is None:
        return False
    return _autocast_on("cpu" if first.is_cpu else first.device.type)


def run_upcast(fn: Callable[..., Any], *args: Any, agree: int | None = None, **kwargs: Any) -> Any:
    """Call ``fn`` with half-precision tensor arguments in float32, autocast off; cast back.

    The floating tensors among the first ``agree`` positional arguments (default: all arguments)
    must share one low-precision dtype; then every tensor argument of that dtype is cast to
    float32 (integer indices and other dtypes are passed as they are) and the floating result
    (or each floating tensor of a tuple result) is cast back. When they disagree nothing is cast
    and ``fn`` reports the mismatch (:class:`~torchskin.errors.DTypeError`).
    """
    decisive = args if agree is None else args[:agree]
    if agree is None:
        decisive = (*decisive, *kwargs.values())
    floats = [a for a in decisive if isinstance(a, torch.Tensor) and a.dtype.is_floating_point]
    dtypes = {a.dtype for a in floats}
    low = next(iter(dtypes)) if len(dtypes) == 1 and floats[0].dtype in LOW_PRECISION else None

    def up(value: Any) -> Any:
        if low is not None and isinstance(value, torch.Tensor) and value.dtype == low:
            return value.float()
        return value

    device_type = floats[0].device.type if floats else "cpu"
    previous = getattr(_state, "active", False)
    _state.active = True
    try:
        try:
            guard = torch.autocast(device_type=device_type, enabled=False)
        except RuntimeError:  # a device type autocast does not know: nothing to disable
            guard = contextlib.nullcontext()
        with guard:
            result = fn(*(up(a) for a in args), **{k: up(v) for k, v in kwargs.items()})
    finally:
        _state.active = previous
    if low is None:
        return result

    def down(value: Any) -> Any:
        if isinstance(value, torch.Tensor) and value.is_floating_point():
            return value.to(low)
        return value

    return tuple(down(r) for r in result) if isinstance(result, tuple) else down(result)
