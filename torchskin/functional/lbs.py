"""Linear blend skinning: ``v'_i = (sum_j w_ij T_j) [v_i; 1]``, and its matrix form ``v' = X t``.

Three routes give the same result and are all differentiable with respect to vertices, weights
and transforms:

- dense weights ``(..., V, J)``: the blended matrices come from one ``(V, J) @ (J, 12)`` product;
- sparse top-k weights ``(..., V, K)`` with ``indices (V, K)``: each vertex gathers its ``K``
  transforms;
- the matrix form: :func:`skinning_matrix` builds the sparse ``X`` of size ``3V x 12J`` and
  :func:`general_linear_skinning` applies it to the stacked transforms ``t`` of
  :func:`stack_transforms`. Any ``X`` (multi-weight enveloping, Animation Space) uses that route.

Convention of ``t`` (course notes, section 1): ``t[12 j + 3 c + r] = T_j[r, c]`` for rows
``r < 3`` and columns ``c < 4``, i.e. each ``T_j``'s 3x4 block stacked column by column; the
rows of ``X`` are ``3 i + r``.
"""

from __future__ import annotations

import torch

from .. import _kernels, _precision
from .._chunks import run_in_pose_chunks
from .._utils import (
    broadcast_shapes,
    check_float,
    check_same_float,
    check_shape,
    drop_broadcast_dims,
)
from ..errors import ShapeError, WeightsError
from ._sparse import row_sparse_matmul
from .weights import check_skinning_inputs, check_weights

__all__ = [
    "blend_transforms",
    "apply_affine",
    "linear_blend_skinning",
    "compact_coefficients",
    "compact_skinning",
    "stack_transforms",
    "skinning_matrix",
    "general_linear_skinning",
]


def _flat_affine(transforms: torch.Tensor) -> torch.Tensor:
    """``(..., J, 4, 4) -> (..., J, 12)``: the top 3x4 block, row-major."""
    return transforms[..., :3, :].reshape(transforms.shape[:-2] + (12,))


def blend_transforms(
    weights: torch.Tensor, transforms: torch.Tensor, indices: torch.Tensor | None = None
) -> torch.Tensor:
    """Per-vertex blended affine matrices ``M_i = sum_j w_ij T_j`` (the top 3x4 block).

    Args:
        weights: ``(..., V, J)`` dense, or ``(..., V, K)`` with ``indices``.
        transforms: ``(..., J, 4, 4)``.
        indices: optional ``(V, K)`` joint indices of the sparse form.

    Returns:
        ``(..., V, 3, 4)``; the batch dims are the broadcast of the weights' and transforms'.
    """
    sizes = check_shape("transforms", transforms, ("...", "J", 4, 4))
    check_same_float(weights=weights, transforms=transforms)
    check_weights(weights, indices, sizes["J"])
    flat = _flat_affine(transforms)  # (..., J, 12)
    if indices is None:
        blended = weights @ flat  # (..., V, J) @ (..., J, 12): one GEMM per batch
    else:
        gathered = flat[..., indices.long(), :]  # (..., V, K, 12)
        blended = (weights.unsqueeze(-1) * gathered).sum(-2)
    return blended.reshape(blended.shape[:-1] + (3, 4))


def apply_affine(matrices: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """``M [p; 1]`` for per-point affine matrices.

    Args:
        matrices: ``(..., V, 3, 4)``.
        points: ``(..., V, 3)``, broadcastable.

    Returns:
        ``(..., V, 3)``.
    """
    linear = (matrices[..., :3] * points.unsqueeze(-2)).sum(-1)
    return linear + matrices[..., 3]


def _stack_columns(transforms: torch.Tensor) -> torch.Tensor:
    """``(B, J, 4, 4) -> (4J, 3B)`` with ``S[4 j + c, 3 b + r] = T_bj[r, c]`` (libigl's layout)."""
    count, joints = transforms.shape[:2]
    return transforms[..., :3, :].permute(1, 3, 0, 2).reshape(4 * joints, 3 * count)


def _unstack_positions(posed: torch.Tensor, batch: torch.Size) -> torch.Tensor:
    """``(V, 3B) -> (*batch, V, 3)``."""
    count = posed.shape[0]
    return posed.reshape(count, -1, 3).transpose(0, 1).reshape(batch + (count, 3))


def compact_coefficients(
    verts: torch.Tensor, weights: torch.Tensor, indices: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Entries of libigl's compact LBS matrix ``M`` (``V x 4J``) in row-sparse form.

    Row ``i`` holds ``w_ik [v_i; 1]_c`` at column ``4 j_ik + c``; ``v' = M S`` with the stacked
    transforms ``S[4 j + c, 3 b + r] = T_bj[r, c]``.

    Args:
        verts: ``(V, 3)`` rest vertices.
        weights: ``(V, K)``.
        indices: ``(V, K)`` joint indices.

    Returns:
        ``(values, columns)``, both ``(V, 4K)``; ``values`` is differentiable.
    """
    homogeneous = torch.cat([verts, torch.ones_like(verts[:, :1])], dim=-1)
    values = (weights[:, :, None] * homogeneous[:, None, :]).reshape(verts.shape[0], -1)
    offsets = torch.arange(4, device=indices.device)
    columns = (4 * indices.long()[:, :, None] + offsets).reshape(verts.shape[0], -1)
    return values, columns


def compact_skinning(
    values: torch.Tensor, columns: torch.Tensor, transforms: torch.Tensor
) -> torch.Tensor:
    """``v' = M S`` for the compact LBS matrix of :func:`compact_coefficients`.

    Layers with fixed rest data precompute ``values`` and ``columns`` once and pay only the
    product per call.

    Args:
        values: ``(V, 4K)``.
        columns: ``(V, 4K)`` long, each below ``4 J``.
        transforms: ``(..., J, 4, 4)``.

    Returns:
        ``(..., V, 3)``.
    """
    joints = check_shape("transforms", transforms, ("...", "J", 4, 4))["J"]
    check_shape("columns", columns, values.shape)
    check_same_float(values=values, transforms=transforms)
    # Always checked: the CSR kernel does not bound-check its column indices.
    if columns.numel() and int(columns.max()) >= 4 * joints:
        raise WeightsError(
            f"joint indices need at least {int(columns.max()) // 4 + 1} transforms, got J={joints}"
        )
    # Large batches in chunks of poses: the product and its transposed copy stay bounded. Their
    # 6 floats per vertex and pose measured as 14 in resident growth (the sparse product's own
    # buffers, the allocator's slack): 12 keeps the peak under the output's size (0.5x at
    # 100k x 64 x 64, against 1.04x with 6).
    chunked = run_in_pose_chunks(
        lambda part: _unstack_positions(
            row_sparse_matmul(values, columns, _stack_columns(part)), part.shape[:1]
        ),
        transforms,
        12 * values.shape[0],
    )
    if chunked is not None:
        return chunked
    flat = transforms.reshape((-1, joints, 4, 4))
    posed = row_sparse_matmul(values, columns, _stack_columns(flat))
    return _unstack_positions(posed, transforms.shape[:-3])


# Below this many poses the dense route blends the matrices first; from it on it multiplies the
# (V, 4J) matrix w_ij vbar_i by the stacked transforms in one GEMM (measured: experiments/).
_DENSE_GEMM_MIN_POSES = 4


def linear_blend_skinning(
    verts: torch.Tensor,
    weights: torch.Tensor,
    transforms: torch.Tensor,
    indices: torch.Tensor | None = None,
) -> torch.Tensor:
    """Linear blend skinning of rest vertices.

    With unbatched rest data (``verts (V, 3)``, ``weights (V, J)`` or ``(V, K)``) it runs as one
    product of libigl's compact matrix ``M`` (``V x 4J``, entries ``w_ij [v_i; 1]``) with the
    stacked transforms (``4J x 3B``): dense for dense weights, sparse CSR for top-k weights. On
    CPU, top-k weights take the fused kernel of :mod:`torchskin._kernels` instead (same result
    to round-off, its own backward) where it is available.
    Batched rest data falls back to blending the matrices per vertex (a rest mesh expanded over
    the poses, a stride-0 view, takes the unbatched routes). All routes are
    differentiable; the sparse route's backward is single-order (no double backward).

    Args:
        verts: rest vertices, ``(..., V, 3)``.
        weights: ``(..., V, J)`` dense, or ``(..., V, K)`` values of the sparse form.
        transforms: skinning transforms ``T_j = G_j B_j^-1``, ``(..., J, 4, 4)``.
        indices: ``(V, K)`` joint indices for sparse weights; ``None`` for dense.

    Returns:
        Posed vertices, ``(..., V, 3)``, batch dims broadcast over all inputs.

    Raises:
        ShapeError, DTypeError, WeightsError: on inconsistent inputs.

    Example:
        >>> import torch
        >>> from torchskin.functional.lbs import linear_blend_skinning
        >>> verts = torch.zeros(5, 3)
        >>> weights = torch.full((5, 2), 0.5)
        >>> transforms = torch.eye(4).expand(7, 2, 4, 4)
        >>> linear_blend_skinning(verts, weights, transforms).shape
        torch.Size([7, 5, 3])
    """
    if _precision.needs_upcast(verts, weights, transforms):  # float16/bfloat16: float32 inside
        return _precision.run_upcast(linear_blend_skinning, verts, weights, transforms, indices)
    joints = check_skinning_inputs(verts, weights, transforms, indices)
    shared = drop_broadcast_dims(verts, 2), drop_broadcast_dims(weights, 2)
    if shared[0].dim() < verts.dim() or shared[1].dim() < weights.dim():  # one rest for all poses
        batch = broadcast_shapes(verts.shape[:-2], weights.shape[:-2], transforms.shape[:-3])
        posed = linear_blend_skinning(*shared, transforms, indices)
        return posed.expand(batch + posed.shape[-2:])
    if verts.dim() != 2 or weights.dim() != 2:
        return apply_affine(blend_transforms(weights, transforms, indices), verts)
    if indices is not None:
        if _kernels.available(verts, weights, transforms):
            flat = transforms.reshape((-1, joints, 4, 4))
            posed = _kernels.lbs_forward(verts, weights, indices, flat)
            return posed.reshape(transforms.shape[:-3] + verts.shape)
        return compact_skinning(*compact_coefficients(verts, weights, indices), transforms)
    chunked = run_in_pose_chunks(  # large batches: the product's copy stays bounded
        lambda part: linear_blend_skinning(verts, weights, part, indices),
        transforms,
        6 * verts.shape[0],
    )
    if chunked is not None:
        return chunked
    batch = transforms.shape[:-3]
    flat = transforms.reshape((-1, joints, 4, 4))
    homogeneous = torch.cat([verts, torch.ones_like(verts[:, :1])], dim=-1)  # (V, 4)
    if flat.shape[0] >= _DENSE_GEMM_MIN_POSES:
        compact = (weights[:, :, None] * homogeneous[:, None, :]).reshape(verts.shape[0], -1)
        return _unstack_positions(compact @ _stack_columns(flat), batch)
    # Few poses: blend (B, 12, J) @ (J, V), then apply each vertex's 3x4 in (B, 3, V) layout.
    blended = flat[:, :, :3, :].reshape(-1, joints, 12).transpose(1, 2) @ weights.T
    blended = blended.reshape(-1, 3, 4, verts.shape[0])
    posed = (blended * homogeneous.T).sum(-2)  # (B, 3, V)
    return posed.transpose(1, 2).reshape(batch + (verts.shape[0], 3))


def stack_transforms(transforms: torch.Tensor) -> torch.Tensor:
    """The stacked vector ``t`` of the matrix form, ``(..., J, 4, 4) -> (..., 12 J)``.

    ``t[12 j + 3 c + r] = T_j[r, c]`` (each 3x4 block column by column).
    """
    check_shape("transforms", transforms, ("...", "J", 4, 4))
    block = transforms[..., :3, :].transpose(-1, -2)  # (..., J, 4 cols, 3 rows)
    return block.reshape(transforms.shape[:-3] + (-1,))


def skinning_matrix(
    verts: torch.Tensor,
    weights: torch.Tensor,
    indices: torch.Tensor | None = None,
    num_joints: int | None = None,
) -> torch.Tensor:
    """The sparse LBS matrix ``X`` with ``v' = X t``, size ``(3V, 12J)``.

    Block ``(i, j)`` is ``[w_ij v_i1 I3, w_ij v_i2 I3, w_ij v_i3 I3, w_ij I3]``; only each
    vertex's influences are stored (``12 V K`` entries, repeated indices are summed when used).
    The values are differentiable with respect to ``verts`` and ``weights``.

    Args:
        verts: ``(V, 3)`` rest vertices.
        weights: ``(V, J)`` dense or ``(V, K)`` with ``indices``.
        indices: optional ``(V, K)`` joint indices.
        num_joints: ``J``; required with ``indices``.

    Returns:
        A sparse COO tensor of shape ``(3V, 12J)``.
    """
    sizes = check_shape("verts", verts, ("V", 3))
    check_shape("weights", weights, ("V", "K"), sizes)
    check_same_float(verts=verts, weights=weights)
    count = sizes["V"]
    if indices is None:
        num_joints = weights.shape[-1]
        indices = torch.arange(num_joints, device=weights.device).expand(count, num_joints)
    elif num_joints is None:
        raise ShapeError("`num_joints` is required when `weights` are sparse (with `indices`)")
    check_weights(weights, indices, num_joints)
    k = indices.shape[-1]
    homogeneous = torch.cat([verts, torch.ones_like(verts[:, :1])], dim=-1)  # (V, 4)
    # values[i, k, c, r] = w_ik * vbar_ic, placed at row 3i + r, column 12 j_ik + 3c + r.
    values = (weights[:, :, None] * homogeneous[:, None, :]).unsqueeze(-1).expand(count, k, 4, 3)
    device = verts.device
    vertex = torch.arange(count, device=device)[:, None, None, None]
    col_c = torch.arange(4, device=device)[None, None, :, None]
    row_r = torch.arange(3, device=device)[None, None, None, :]
    rows = (3 * vertex + row_r).expand(count, k, 4, 3)
    cols = (12 * indices.long()[:, :, None, None] + 3 * col_c + row_r).expand(count, k, 4, 3)
    return torch.sparse_coo_tensor(
        torch.stack([rows.reshape(-1), cols.reshape(-1)]),
        values.reshape(-1),
        size=(3 * count, 12 * num_joints),
        check_invariants=False,
    )


def general_linear_skinning(matrix: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Apply a linear skinning matrix: ``v' = X t``.

    Args:
        matrix: ``X``, ``(3V, 12J)``, sparse COO/CSR or dense.
        transforms: ``(..., J, 4, 4)``.

    Returns:
        ``(..., V, 3)``.
    """
    sizes = check_shape("transforms", transforms, ("...", "J", 4, 4))
    check_float("transforms", transforms)
    if matrix.dim() != 2 or matrix.shape[1] != 12 * sizes["J"] or matrix.shape[0] % 3:
        raise ShapeError(
            f"`matrix` must have shape (3V, 12J) with J={sizes['J']}, got {tuple(matrix.shape)}"
        )
    stacked = stack_transforms(transforms)  # (..., 12J)
    batch = stacked.shape[:-1]
    columns = stacked.reshape(-1, stacked.shape[-1]).T  # (12J, B)
    if matrix.layout == torch.strided:
        posed = matrix @ columns
    else:
        posed = torch.sparse.mm(matrix, columns)  # (3V, B)
    return posed.T.reshape(batch + (matrix.shape[0] // 3, 3))
