"""The fused CPU path of implicit skinning: the composed field and the projection loop in C.

:class:`FusedField` wraps a :class:`~torchskin.implicit.fields.SkinningField` posed by one batch
of transforms. Called on points it returns the composed value and gradient, like
``field.evaluate(points, transforms)``; its :meth:`FusedField.loop` runs the iteration loop of
:func:`~torchskin.implicit.projection.project_to_iso` (Newton steps, stopping rules, contact
rollback, relaxation) in one call of ``torchskin/_kernels/implicit.c``, and
:meth:`FusedField.finish` the steps after it (fallbacks, contact smoothing, the final residual)
in another, so a frame costs no Python per iteration; it skips the fields that provably cannot
win at a vertex (:mod:`~torchskin.implicit.bounds`), with the same result. They are exact
replacements of the PyTorch path (same formulas, round-off apart;
``tests/test_kernels_implicit.py``) and are used only where that holds: CPU tensors of float32
or float64, no gradient wanted, every joint operator ``max`` (the default; the other operators
take the PyTorch path), the kernels enabled (:func:`torchskin._kernels.use_kernels`).
"""

from __future__ import annotations

import math

import torch

from .. import _kernels
from .._utils import eps_for
from .compose import operator_code

__all__ = ["FusedField", "fused_field", "field_tables"]

_MAX = operator_code("max")


def field_tables(field, dtype: torch.dtype) -> dict:  # noqa: ANN001 - SkinningField
    """The field's static arrays for the kernels, in ``dtype``, cached on the field.

    The cache holds the buffers it was built from and their versions: a replaced buffer
    (:meth:`build_grids`, ``.to()``) or an in-place edit rebuilds it.
    """
    names = ("centers", "alpha", "beta", "poly", "offset", "scale", "radius", "seg_start",
             "seg_end", "window", "grid_index", "grid_values", "grid_lo", "grid_hi")  # fmt: skip
    buffers = [getattr(field, n) for n in names]
    versions = [t._version for t in buffers]
    cache = field.__dict__.setdefault("_fused_tables", {})
    if dtype in cache:
        built_from, built_versions, tables = cache[dtype]
        same = all(a is b for a, b in zip(built_from, buffers, strict=True))
        if same and built_versions == versions:
            return tables

    from .bounds import field_bounds  # bounds -> fields -> this module

    def cast(name: str) -> torch.Tensor:
        return getattr(field, name).to(dtype)

    radius, window = cast("radius"), cast("window")
    params = torch.cat(
        [
            cast("seg_start"),
            cast("seg_end"),
            radius[:, None],
            (window[0] * radius)[:, None],
            (window[1] * radius)[:, None],
            cast("offset"),
            cast("scale")[:, None],
            cast("grid_lo"),
            cast("grid_hi"),
            *(bound.to(dtype)[:, None] for bound in field_bounds(field, dtype)),
        ],
        dim=1,
    ).contiguous()
    soa = _kernels.hrbf_table(cast("centers"), cast("alpha"), cast("beta"))
    grids = cast("grid_values").permute(0, 2, 3, 4, 1)  # node-major (G, n, n, n, 4)
    if grids.shape[0] == 0:
        grids = torch.zeros(1, 1, 1, 1, 4, dtype=dtype)
    tables = {
        "params": params,
        "soa": soa,
        "poly": cast("poly").contiguous(),
        "grid_index": field.grid_index.long().contiguous(),
        "grids": grids.contiguous(),
        "hrbf_tiny": eps_for(dtype, "tiny"),
        "tiny": torch.finfo(dtype).tiny,
    }
    cache[dtype] = (buffers, versions, tables)
    return tables


def _posed_table(field, transforms: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:  # noqa: ANN001
    """``(B, F, 16)``: ``A^-1``, ``shift``, the capsule sphere's middle and squared reach
    (:meth:`SkinningField._posed_bones`, in C: its dozen small tensor operations took 0.8 ms a
    frame)."""
    outer = field.window[1].to(dtype) * field.radius.to(dtype)
    table, bad = _kernels.posed_table(
        transforms.to(dtype), field.bones, field.seg_start, field.seg_end, outer
    )
    if bad:  # a singular or non-finite block: the PyTorch path names it (or inverts it)
        inverse, shift, middle, reach = field._posed_bones(transforms, dtype)
        table = torch.cat([inverse.flatten(-2), shift, middle, (reach * reach)[..., None]], -1)
    return table


class FusedField:
    """A :class:`SkinningField` posed by ``transforms (B, J, 4, 4)``, evaluated in C.

    ``fused(points (B, P, 3)) -> (values (B, P), gradients (B, P, 3))``, the
    :data:`~torchskin.implicit.projection.FieldFunction` of the posed field.
    """

    def __init__(self, field, transforms: torch.Tensor, dtype: torch.dtype) -> None:  # noqa: ANN001
        self.dtype = dtype
        self.tables = field_tables(field, dtype)
        self.posed = _posed_table(field, transforms, dtype).contiguous()
        # The loop's field bounds (torchskin.implicit.bounds); False visits every field each time,
        # with the same result: for tests.
        self.bounds = True

    def __call__(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        values, grads = _kernels.implicit_field(points.to(self.dtype), self.tables, self.posed)
        return values.to(points.dtype), grads.to(points.dtype)

    def loop(
        self,
        vertices: torch.Tensor,
        iso: torch.Tensor,
        options: dict,
        rings,  # noqa: ANN001 - RestNeighbourhood or None
        normals: torch.Tensor | None,
        max_step: torch.Tensor | float | None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, int]:
        """The projection's iteration loop; see :func:`torchskin._kernels.implicit_project`."""
        dtype = vertices.dtype
        if max_step is not None and not isinstance(max_step, torch.Tensor):
            max_step = torch.tensor(float(max_step), dtype=dtype)
        rollback = options["contact_rollback"]
        mode = 1 if rollback is True else (2 if rollback == "auto" and normals is not None else 0)
        numbers = {**options, "cos_contact": math.cos(math.radians(options["contact_angle"]))}
        return _kernels.implicit_project(
            vertices, iso, self.tables, self.posed, numbers, normals, max_step, rings, mode,
            self.bounds,
        )  # fmt: skip

    def finish(
        self,
        vertices: torch.Tensor,
        fallback: torch.Tensor,
        status: torch.Tensor,
        iso: torch.Tensor,
        last: torch.Tensor,
        rings,  # noqa: ANN001 - RestNeighbourhood or None
        options: dict,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The projection's steps after the loop; see :func:`torchskin._kernels.implicit_finish`."""
        return _kernels.implicit_finish(
            vertices, fallback, status, iso, last, self.tables, self.posed, rings,
            options["diffusion"], options["smoothing"],
        )  # fmt: skip


def fused_field(field, points: torch.Tensor, transforms: torch.Tensor) -> FusedField | None:  # noqa: ANN001
    """A :class:`FusedField` where the fused path is an exact replacement, else None."""
    if points.dtype != transforms.dtype or points.dtype not in (torch.float32, torch.float64):
        return None
    if bool((field.codes != _MAX).any()):
        return None
    if not _kernels.inference_available(points, transforms, *field.buffers()):
        return None
    return FusedField(field, transforms, points.dtype)
