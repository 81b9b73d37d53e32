"""Bounds on each field of a :class:`~torchskin.implicit.fields.SkinningField`, for the fused
projection loop's field skipping (``torchskin/_kernels/implicit_body.h``, ``Bounds``).

Between two evaluations at a vertex a field cannot rise by more than its Lipschitz bound times
the distance moved, so a field whose last value plus that cannot reach the best value at the
vertex is not evaluated. The loop's result is then the max over all fields, as when it visits
every one, provided that

- :func:`field_lipschitz` bounds ``|grad f_k|``, and
- :func:`field_rounding` bounds how far the field's value in the loop's dtype can lie from the
  exact one (float32 HRBFs are ill-conditioned: on MakeHuman a few fields are off by up to 0.15
  in float32, most by 5e-5).

Both are sampled on a lattice over each support capsule's box (the HRBF has no closed-form
bound) and enlarged by a margin; a gridded field's Lipschitz bound is one by construction.
``tests/test_kernels_implicit.py`` checks them and that the loop's result is unchanged.
"""

from __future__ import annotations

import torch

from .fields import _segment_distance, _window, compact_map

__all__ = ["field_bounds", "field_lipschitz", "field_rounding"]

# The lattice (points per axis) and the factors on its sampled maxima. On the fields of the
# shared models and the bench tubes a 96^3 lattice (64^3 for MakeHuman) finds at most 1.11x
# the largest gradient of this one, and up to 2.7x its largest rounding error, which is
# erratic from point to point (experiments/results/field_bounds.json).
_LATTICE = 20
_LIPSCHITZ_MARGIN = 1.5
_ROUNDING_MARGIN = 8.0


def _lattice(field) -> tuple[torch.Tensor, ...]:  # noqa: ANN001
    """The unit coordinates ``q (F, M, 3)`` of rest points on each field's capsule box, and
    the window ``(w, w')`` there, float64."""
    dtype = torch.float64
    start, end = field.seg_start.to(dtype), field.seg_end.to(dtype)
    radius = field.radius.to(dtype)
    inner, outer = field.window.to(dtype)[0] * radius, field.window.to(dtype)[1] * radius
    lo = torch.minimum(start, end) - outer[:, None]
    hi = torch.maximum(start, end) + outer[:, None]
    t = torch.linspace(0, 1, _LATTICE, dtype=dtype)
    unit = torch.stack(torch.meshgrid(t, t, t, indexing="ij"), -1).reshape(-1, 3)
    y = lo[:, None] + unit * (hi - lo)[:, None]
    q = (y - field.offset.to(dtype)[:, None]) / field.scale.to(dtype)[:, None, None]
    dist, _ = _segment_distance(y, start[:, None], end[:, None])
    w, w_slope = _window(dist, inner[:, None], outer[:, None])
    return q, w, w_slope


@torch.no_grad()
def field_bounds(field, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:  # noqa: ANN001
    """``(field_lipschitz(field), field_rounding(field, dtype))`` from one lattice (what the
    fused tables take: the lattice's elementwise work costs more than its HRBF sums)."""
    return _bounds(field, dtype)


def field_lipschitz(field) -> torch.Tensor:  # noqa: ANN001 - SkinningField
    """``(F,)`` float64 bounds of ``|grad f_k|`` in each field's rest frame.

    With ``f = tf(h) w(d)``, ``|grad f| <= |tf'(h)| w |grad h| + tf |w'(d)|``:

    - an exact HRBF field takes the largest value of that sum on the lattice, times a margin;
    - a gridded field takes ``max |tf'| = 15 / (16 R)`` times the largest gradient the
      trilinear interpolation can have (its steps between grid nodes), plus ``max |w'| =
      15 / (8 (b - a) R)``.

    The loop multiplies it by a bound of ``||A^-1||`` for each pose's posed frame.
    """
    return field_bounds(field, torch.float64)[0]


def field_rounding(field, dtype: torch.dtype) -> torch.Tensor:  # noqa: ANN001 - SkinningField
    """``(F,)`` float64 bounds of how far two evaluations of ``f_k`` in ``dtype`` can differ from
    what the exact values allow: twice the largest ``|f_k - f_k^(float64)|`` on the lattice with
    the HRBF (or grid) in float32, times a margin, and for float64 that scaled by the ratio of
    the two machine epsilons. At least 64 epsilons of ``dtype``."""
    return field_bounds(field, dtype)[1]


def _bounds(field, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:  # noqa: ANN001
    """:func:`field_bounds` (see :func:`field_lipschitz` and :func:`field_rounding`)."""
    double = torch.float64
    count = field.num_fields
    lipschitz = torch.zeros(count, dtype=double)
    rounding = torch.zeros(count, dtype=double)
    if count == 0:
        return lipschitz, rounding
    radius, scale = field.radius.to(double), field.scale.to(double)
    q, w, w_slope = _lattice(field)
    h, grad_h = field._hrbf(q, None)  # exact fields: the HRBF; gridded ones: the grid
    h = h.to(double) * scale[:, None]
    tf, tf_slope = compact_map(h, radius[:, None])
    sample = tf_slope.abs() * w * grad_h.to(double).norm(dim=-1) + tf * w_slope.abs()
    lipschitz = _LIPSCHITZ_MARGIN * sample.amax(1)
    gridded = field.grid_index >= 0
    if bool(gridded.any()):  # the bound of the trilinear interpolation instead
        rows = gridded.nonzero().squeeze(1)
        grids = field.grid_values.to(double)[field.grid_index[rows], 0]  # (F', n, n, n) h
        spacing = (field.grid_hi - field.grid_lo).to(double)[rows] / (grids.shape[-1] - 1)
        steps = [grids.diff(dim=1 + c).abs().flatten(1).amax(1) / spacing[:, c] for c in range(3)]
        span = (field.window.to(double)[1] - field.window.to(double)[0]) * radius[rows]
        grad_grid = torch.stack(steps, -1).norm(dim=-1)
        lipschitz[rows] = 15 / (16 * radius[rows]) * grad_grid + 15 / (8 * span)
    single, _ = field._hrbf(q.float(), None)
    f_single, _ = compact_map(single.to(double) * scale[:, None], radius[:, None])
    error = 2 * _ROUNDING_MARGIN * ((f_single - tf).abs() * w).amax(1)
    if dtype == torch.float64:
        error = error * (torch.finfo(torch.float64).eps / torch.finfo(torch.float32).eps)
    return lipschitz, error.clamp_min(64 * torch.finfo(dtype).eps)
