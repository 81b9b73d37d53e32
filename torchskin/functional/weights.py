"""Skin weights: dense ``(..., V, J)``, or sparse top-k: ``(V, K)`` indices, ``(..., V, K)`` values.

The sparse form lists, for each vertex, ``K`` joint indices and their weights. Unused slots hold
weight 0 (their index is arbitrary, usually 0); repeated indices are summed.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .._utils import (
    broadcast_shapes,
    check_finite,
    check_float,
    check_same_float,
    check_shape,
    checks_enabled,
)
from ..errors import DTypeError, ShapeError, WeightsError

__all__ = [
    "normalize_weights",
    "dense_to_sparse",
    "nonzero_influences",
    "sparse_to_dense",
    "prune_weights",
    "PruneReport",
    "check_weights",
    "check_skinning_inputs",
]


def check_weights(
    weights: torch.Tensor, indices: torch.Tensor | None = None, num_joints: int | None = None
) -> None:
    """Check the layout of skin weights (always) and their values (when checks are enabled).

    Args:
        weights: ``(..., V, J)`` dense, or ``(..., V, K)`` with ``indices``.
        indices: optional ``(V, K)`` integer joint indices.
        num_joints: the number of joints ``J``, to check the dense width or the index range.

    Raises:
        ShapeError, DTypeError: on a bad layout.
        WeightsError: on indices out of range (always), negative weights, non-finite values or
            sums away from 1 (only when checks are enabled).
    """
    check_float("weights", weights)
    sizes = check_shape("weights", weights, ("...", "V", "K"))
    if indices is not None:
        check_shape("indices", indices, ("V", "K"), dict(sizes))
        if indices.dtype.is_floating_point or indices.dtype == torch.bool:
            raise WeightsError(f"`indices` must hold integers, got dtype {indices.dtype}")
        if indices.device != weights.device:
            raise DTypeError(
                f"`indices` is on {indices.device} but `weights` is on {weights.device}; "
                "use one device"
            )
    elif num_joints is not None and sizes["K"] != num_joints:
        raise WeightsError(
            f"dense `weights` must have shape (..., V, J) with J={num_joints}, "
            f"got {tuple(weights.shape)}"
        )
    # The index range is always checked: the sparse kernels would read out of bounds otherwise.
    # Without `num_joints` (layers, before any transforms are seen) negative indices still are.
    if indices is not None and indices.numel() > 0:
        low = int(indices.min())
        high = int(indices.max()) if num_joints is not None else None
        if num_joints is not None and (low < 0 or high >= num_joints):
            raise WeightsError(
                f"`indices` must lie in [0, {num_joints - 1}], got values in [{low}, {high}]"
            )
        if low < 0:
            raise WeightsError(f"`indices` must be non-negative, got values down to {low}")
    if not checks_enabled():
        return
    if not bool(torch.isfinite(weights).all()):
        raise WeightsError("`weights` holds non-finite values (NaN or infinity)")
    if bool((weights < 0).any()):
        raise WeightsError(f"`weights` must be non-negative, min is {float(weights.min()):.3g}")
    sums = weights.sum(-1)
    worst = float((sums - 1).abs().max()) if sums.numel() else 0.0
    if worst > 1e-3:
        raise WeightsError(f"`weights` must sum to 1 per vertex, worst sum is off by {worst:.3g}")


def check_skinning_inputs(
    verts: torch.Tensor,
    weights: torch.Tensor,
    transforms: torch.Tensor,
    indices: torch.Tensor | None = None,
) -> int:
    """The checks every skinning function makes on its inputs; returns the joint count ``J``.

    Args:
        verts: ``(..., V, 3)``.
        weights: ``(..., V, J)`` dense, or ``(..., V, K)`` with ``indices``.
        transforms: ``(..., J, 4, 4)``.
        indices: optional ``(V, K)`` joint indices.

    Raises:
        ShapeError, DTypeError, WeightsError: on inconsistent inputs (batch dims that do not
            broadcast, dtypes or devices that differ, indices out of range).
        ValueCheckError, WeightsError: with checks enabled, on non-finite vertices or transforms
            and on the weight values (see :func:`check_weights`).
    """
    sizes = check_shape("verts", verts, ("...", "V", 3))
    check_shape("weights", weights, ("...", "V", "K"), sizes)
    joints = check_shape("transforms", transforms, ("...", "J", 4, 4))["J"]
    check_same_float(verts=verts, weights=weights, transforms=transforms)
    try:
        broadcast_shapes(verts.shape[:-2], weights.shape[:-2], transforms.shape[:-3])
    except RuntimeError:
        raise ShapeError(
            f"the batch dims of `verts` {tuple(verts.shape[:-2])}, `weights` "
            f"{tuple(weights.shape[:-2])} and `transforms` {tuple(transforms.shape[:-3])} "
            "do not broadcast"
        ) from None
    check_weights(weights, indices, joints)
    if checks_enabled():
        check_finite("verts", verts)
        check_finite("transforms", transforms)
    return joints


def normalize_weights(weights: torch.Tensor) -> torch.Tensor:
    """Scale each vertex's weights to sum to one, ``(..., V, K) -> (..., V, K)``.

    Raises:
        WeightsError: if a vertex's weights sum to zero (or less), naming how many do.
    """
    check_float("weights", weights)
    check_shape("weights", weights, ("...", "V", "K"))
    sums = weights.sum(-1, keepdim=True)
    bad = sums <= 0
    if bool(bad.any()):
        raise WeightsError(
            f"{int(bad.sum())} vertices have weights that sum to zero; "
            "give each vertex at least one positive weight"
        )
    return weights / sums


def sparse_to_dense(indices: torch.Tensor, weights: torch.Tensor, num_joints: int) -> torch.Tensor:
    """Scatter sparse weights into a dense matrix (repeated indices are summed).

    Args:
        indices: ``(V, K)`` joint indices.
        weights: ``(..., V, K)``.
        num_joints: ``J``.

    Returns:
        ``(..., V, J)``.
    """
    check_weights(weights, indices, num_joints)
    dense = weights.new_zeros(weights.shape[:-1] + (num_joints,))
    index = indices.long().expand(weights.shape)
    return dense.scatter_add(-1, index, weights)


def dense_to_sparse(
    weights: torch.Tensor, k: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` largest weights of each vertex and their joint indices.

    Args:
        weights: ``(V, J)`` dense weights (the indices are shared, so no batch dims).
        k: influences to keep; default the largest number of non-zero weights of any vertex.
            The kept weights are not renormalised: use :func:`prune_weights` for that.

    Returns:
        ``(indices, values)``: ``(V, k)`` long and ``(V, k)``, sorted by decreasing weight.
    """
    check_float("weights", weights)
    check_shape("weights", weights, ("V", "J"))
    if k is None:
        k = max(int((weights != 0).sum(-1).max()) if weights.numel() else 1, 1)
    k = min(k, weights.shape[-1])
    values, indices = torch.topk(weights, k, dim=-1)
    return indices, values


def nonzero_influences(weights: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The non-zero weights of each vertex in ascending joint order, as a sparse form.

    Unlike :func:`dense_to_sparse` the order is the dense storage order, so every rule that
    depends on it (DQS's ``first`` and ``running`` pivots) gives the same result on both forms.

    Args:
        weights: ``(V, J)`` dense weights.

    Returns:
        ``(indices, values)``: ``(V, K)`` long and ``(V, K)``, ``K`` the largest number of
        non-zero weights of any vertex (at least 1); shorter rows are padded with joint 0 at
        weight 0, which adds nothing.
    """
    check_float("weights", weights)
    check_shape("weights", weights, ("V", "J"))
    nonzero = weights != 0
    k = max(int(nonzero.sum(-1).max()) if weights.numel() else 1, 1)
    order = torch.argsort((~nonzero).to(torch.int8), dim=-1, stable=True)[:, :k]
    values = weights.gather(-1, order)
    indices = torch.where(values != 0, order, torch.zeros_like(order))
    return indices.contiguous(), values.contiguous()


@dataclass(frozen=True)
class PruneReport:
    """What pruning to ``k`` influences removed.

    Attributes:
        k: influences kept per vertex.
        vertices_changed: vertices that lost at least one non-zero weight.
        max_removed_weight: the largest weight mass removed from one vertex (before renormalising).
        mean_removed_weight: the mean removed mass over all vertices.
        max_position_error: with ``verts`` and ``transforms`` given to :func:`prune_weights`, the
            largest distance between a vertex skinned with the original and the pruned weights
            over all given poses; otherwise None.
    """

    k: int
    vertices_changed: int
    max_removed_weight: float
    mean_removed_weight: float
    max_position_error: float | None = None


def prune_weights(
    indices: torch.Tensor,
    weights: torch.Tensor,
    k: int,
    verts: torch.Tensor | None = None,
    transforms: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, PruneReport]:
    """Keep each vertex's ``k`` largest weights and renormalise them to sum to one.

    Args:
        indices: ``(V, K)`` joint indices (for dense weights, pass ``dense_to_sparse(w)`` first).
        weights: ``(V, K)``.
        k: influences to keep, ``1 <= k``.
        verts: optional ``(V, 3)`` rest vertices, to measure the position error in the report.
        transforms: optional ``(..., J, 4, 4)`` poses for that measurement.

    Returns:
        ``(indices, weights, report)`` with ``(V, k)`` tensors sorted by decreasing weight and a
        :class:`PruneReport` of the removed weight mass.
    """
    check_weights(weights, indices)
    if weights.dim() != 2:
        raise WeightsError(f"`weights` must have shape (V, K) to prune, got {tuple(weights.shape)}")
    if k < 1:
        raise WeightsError(f"`k` must be at least 1, got {k}")
    k = min(k, weights.shape[-1])
    ranked, order = torch.sort(weights, dim=-1, descending=True)
    kept = ranked[..., :k]
    kept_indices = indices.gather(-1, order[..., :k])
    # Sum the dropped weights themselves: total - kept would count round-off as removed mass.
    dropped = ranked[..., k:]
    removed = dropped.sum(-1)
    pruned = normalize_weights(kept)
    position_error = None
    if verts is not None and transforms is not None:
        from .lbs import linear_blend_skinning  # lbs imports this module

        before = linear_blend_skinning(verts, weights, transforms, indices)
        after = linear_blend_skinning(verts, pruned, transforms, kept_indices)
        distance = torch.linalg.vector_norm(after - before, dim=-1)
        position_error = float(distance.max()) if distance.numel() else 0.0
    report = PruneReport(
        k=k,
        vertices_changed=int((dropped != 0).any(-1).sum()),
        max_removed_weight=float(removed.max()) if removed.numel() else 0.0,
        mean_removed_weight=float(removed.mean()) if removed.numel() else 0.0,
        max_position_error=position_error,
    )
    return kept_indices, pruned, report
