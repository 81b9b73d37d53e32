"""Private helpers: one shape-check formatter, the per-dtype eps table, the checks switch."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator, Sequence

import torch

from .errors import DTypeError, ShapeError, ValueCheckError

__all__ = [
    "broadcast_shapes",
    "check_shape",
    "check_float",
    "check_same_float",
    "eps_for",
    "checks_enabled",
    "enable_checks",
    "check_finite",
]

_FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)

# Per-dtype thresholds: `tiny` guards divisions, `small_angle` is where the Taylor
# branches of the rotation formulas take over; `series` is that angle for the SE(3) coefficients,
# whose closed forms cancel to (theta^2) relative precision and so need it earlier.
_EPS = {
    torch.float16: {"tiny": 1e-4, "small_angle": 0.3, "series": 0.5},
    torch.bfloat16: {"tiny": 1e-3, "small_angle": 0.3, "series": 0.5},
    torch.float32: {"tiny": 1e-12, "small_angle": 0.1, "series": 0.3},
    torch.float64: {"tiny": 1e-30, "small_angle": 1e-2, "series": 0.05},
}


def clamped_norm(x: torch.Tensor, floor: float) -> torch.Tensor:
    """``max(|x|, floor)`` along the last dim (kept), with a zero gradient below ``floor``.

    Built from the sum of squares: ``torch.linalg.vector_norm`` under nested forward-mode AD
    (``torch.func.jvp`` of a ``jvp``, the exact normals' edge terms) breaks a later backward pass
    (PyTorch 2.13: "modified by an inplace operation").
    """
    squared_floor = max(floor * floor, torch.finfo(x.dtype).tiny)
    return (x * x).sum(-1, keepdim=True).clamp_min(squared_floor).sqrt()


def drop_broadcast_dims(x: torch.Tensor, dims: int) -> torch.Tensor:
    """``x`` without the leading dims that are broadcast views (stride 0), down to ``dims`` dims.

    A rest mesh expanded over poses (``Character.rest_vertices_at`` without morph targets) then
    takes the unbatched routes; the caller expands the result back to the batch.
    """
    while x.dim() > dims and x.shape[0] > 0 and x.stride(0) == 0:
        x = x[0]
    return x


def broadcast_shapes(*shapes: Sequence[int]) -> torch.Size:
    """The broadcast of ``shapes``, as :func:`torch.broadcast_shapes` computes it.

    Pure Python: ``torch.broadcast_shapes`` imports sympy on its first call (0.4-0.7 s), which
    every process would pay on its first skinning call.

    Raises:
        RuntimeError: when the shapes do not broadcast (torch's exception type).
    """
    result: list[int] = []
    for shape in shapes:
        shape = tuple(shape)
        if len(shape) > len(result):
            result = [1] * (len(shape) - len(result)) + result
        offset = len(result) - len(shape)
        for i, size in enumerate(shape):
            current = result[offset + i]
            if size != current and size != 1 and current != 1:
                raise RuntimeError(
                    f"shape mismatch: {tuple(shapes)} cannot be broadcast to a single shape"
                )
            if current == 1:
                result[offset + i] = size
    return torch.Size(result)


def eps_for(dtype: torch.dtype, kind: str = "tiny") -> float:
    """The threshold ``kind`` ("tiny", "small_angle" or "series") for ``dtype``."""
    return _EPS.get(dtype, _EPS[torch.float32])[kind]


def _format_spec(spec: Sequence[str | int]) -> str:
    return "(" + ", ".join(str(s) for s in spec) + ")"


def check_shape(
    name: str, tensor: torch.Tensor, spec: Sequence[str | int], sizes: dict | None = None
) -> dict:
    """Check ``tensor`` against ``spec``, e.g. ``("...", "V", 3)``, and return the named sizes.

    A leading ``"..."`` admits any batch dims. Named symbols must agree with ``sizes`` (updated in
    place and returned) so that several tensors can be checked against each other.

    Raises:
        ShapeError: naming the argument, the expected and the actual shape.
    """
    if sizes is None:
        sizes = {}
    if not isinstance(tensor, torch.Tensor):
        raise ShapeError(
            f"`{name}` must be a torch.Tensor of shape {_format_spec(spec)}, "
            f"got {type(tensor).__name__}"
        )
    shape = tuple(tensor.shape)
    batched = len(spec) > 0 and spec[0] == "..."
    core = list(spec[1:] if batched else spec)
    ok = len(shape) >= len(core) if batched else len(shape) == len(core)
    if ok:
        tail = shape[len(shape) - len(core) :] if core else ()
        for want, got in zip(core, tail, strict=True):
            if isinstance(want, int):
                ok = ok and want == got
            elif want in sizes and sizes[want] != got:
                raise ShapeError(
                    f"`{name}` must have shape {_format_spec(spec)} with {want}={sizes[want]}, "
                    f"got {shape}"
                )
            else:
                sizes[want] = got
    if not ok:
        raise ShapeError(f"`{name}` must have shape {_format_spec(spec)}, got {shape}")
    return sizes


def check_float(name: str, tensor: torch.Tensor) -> None:
    """Raise DTypeError unless ``tensor`` is floating point."""
    if tensor.dtype not in _FLOAT_DTYPES:
        raise DTypeError(f"`{name}` must be a floating-point tensor, got dtype {tensor.dtype}")


def check_same_float(**tensors: torch.Tensor) -> None:
    """Raise DTypeError unless all tensors are floating point with one dtype and one device."""
    items = list(tensors.items())
    for name, t in items:
        check_float(name, t)
    name0, t0 = items[0]
    for name, t in items[1:]:
        if t.dtype != t0.dtype:
            raise DTypeError(
                f"`{name}` has dtype {t.dtype} but `{name0}` has {t0.dtype}; use one dtype"
            )
        if t.device != t0.device:
            raise DTypeError(
                f"`{name}` is on {t.device} but `{name0}` is on {t0.device}; use one device"
            )


_state = threading.local()


def checks_enabled() -> bool:
    """Whether costly value checks (finiteness, orthonormality, sums) are on in this thread."""
    return getattr(_state, "enabled", False)


@contextlib.contextmanager
def enable_checks(enabled: bool = True) -> Iterator[None]:
    """Turn costly value checks on (or off) inside a ``with`` block.

    Example:
        >>> import torchskin
        >>> with torchskin.enable_checks():
        ...     pass
    """
    previous = checks_enabled()
    _state.enabled = enabled
    try:
        yield
    finally:
        _state.enabled = previous


def check_finite(name: str, tensor: torch.Tensor) -> None:
    """Raise ValueCheckError if ``tensor`` holds NaN or infinity (call only when checks are on)."""
    if not bool(torch.isfinite(tensor).all()):
        bad = int((~torch.isfinite(tensor)).sum())
        raise ValueCheckError(f"`{name}` holds {bad} non-finite values (NaN or infinity)")
