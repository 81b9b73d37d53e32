"""Intrinsic blending of rigid transforms: log-exp blending in SE(3) and the Karcher mean.

Linear blends of rigid transforms are not rigid (LBS collapses); these blends stay in SE(3).

**Log-exp blend** (Alexa 2002): ``M_i = exp(sum_j w_ij log T_j)``, ``v'_i = M_i [v_i; 1]``, with
the principal SE(3) logarithm (rotation angle in ``[0, pi]``). The blend is one
``(V, J) @ (J, 6)`` product of the per-joint twists and one ``se3_exp`` per vertex.

*No blend centre is needed, and none would change anything.* Blending "about a centre" ``c``,
``C exp(sum_j w_j log(C^-1 T_j C)) C^-1`` with ``C = Tr(c)``, is the same transform for every
``c``: ``log(C^-1 T C) = Ad_{C^-1} log T`` (conjugation keeps the rotation angle, so the principal
branch is kept), ``Ad`` is linear, and ``exp(Ad_{C^-1} xi) = C^-1 exp(xi) C``. For the same reason
the blend is independent of the world origin and axes: conjugating every ``T_j`` by any rigid
``H`` (a change of world frame, moving the mesh with it) conjugates the result by ``H``. Tests pin
both facts against a per-vertex, per-centre float64 loop. What the log blend is **not** is
equivariant under a global rigid motion applied after the skinning transforms (``T_j -> G T_j``,
moving the whole character): ``exp(sum w log(G T_j)) != G exp(sum w log T_j)`` unless the ``T_j``
commute. LBS, DQS and the Karcher mean below do commute with ``G``. The log is discontinuous where a
bone's rotation crosses pi (the axis flips), and it forgets whole revolutions; see
:mod:`.differential` for a blend that keeps them.

**Karcher (Frechet) mean / exponential barycentre.** ``mu`` with ``sum_j w_j log(T_j mu^-1) = 0``,
found by the fixed-point iteration (Buss & Fillmore 2001; Govindu 2004)::

    space="se3"              (right form):  mu <- exp(sum_j w_j log(T_j mu^-1)) mu
    space="dual_quaternion"  (left form, DIB of Kavan et al. 2006):
                                            mu <- mu exp(sum_j w_j log(mu^-1 T_j))

The left form is dual-quaternion iterative blending: on unit dual quaternions,
``log(b* q_j) = log_SE3(mu^-1 T_j) / 2`` when each ``b* q_j`` is taken on its ``w >= 0``
hemisphere (angle <= pi), which is the shortest-arc sign rule of DIB, so the iterates are the same;
they are computed here with 4x4 matrices. The two fixed-point equations are equivalent
(``log(mu^-1 T) = Ad_{mu^-1} log(T mu^-1)`` and ``Ad`` is linear and invertible), and they are
left- and right-equivariant (``log(H X H^-1) = Ad_H log X``): the mean does not depend on the world
frame or origin, and both spaces converge to the same transform; only the path differs. Its
rotation part is the bi-invariant Riemannian Karcher mean on SO(3).

The iteration starts from the normalised dual-quaternion blend (DQS; Kavan et al. 2008) or from
the log blend, and stops per element when ``||sum_j w_j log(...)|| < tolerance`` (the Euclidean norm
of the twist ``(omega, v)``, radians and length units mixed). With tensors only: a fixed maximum
number of iterations runs, and converged elements are frozen with ``torch.where``, so gradients
flow through an unrolled fixed count (no data-dependent Python branches). The gradient is that of
the unrolled iterations, which approaches the implicit-function gradient of the fixed point as the
iteration converges.

References:
    Alexa 2002, Linear combination of transformations (SIGGRAPH).
    Buss, Fillmore 2001, Spherical averages and applications to spherical splines (ACM TOG 20(2)).
    Govindu 2004, Lie-algebraic averaging for globally consistent motion estimation (CVPR).
    Kavan, Collins, O'Sullivan, Zara 2006, Dual quaternions for rigid transformation blending
    (TCD-CS-2006-46). Kavan, Collins, Zara, O'Sullivan 2008, Geometric skinning with approximate
    dual quaternion blending (ACM TOG 27(4)).
    Pennec, Arsigny 2012, Exponential barycenters of the canonical Cartan connection and invariant
    means on Lie groups.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .._utils import (
    broadcast_shapes,
    check_finite,
    check_float,
    check_same_float,
    check_shape,
    checks_enabled,
)
from ..errors import TorchskinError, ValueCheckError
from .dual_quaternion import (
    _rigidity_error,
    dual_quaternion_normalize,
    dual_quaternion_to_matrix,
    matrix_to_dual_quaternion,
)
from .lbs import apply_affine
from .lie import se3_exp, se3_log
from .weights import check_skinning_inputs, check_weights

__all__ = [
    "log_blend_skinning",
    "log_blend_transforms",
    "karcher_mean",
    "karcher_blend_skinning",
    "KarcherResult",
]

_SPACES = ("se3", "dual_quaternion")
_INITS = ("dqs", "log")

# Default Karcher stopping tolerance on ||sum w log||, per dtype (float32's log is accurate to
# about 1e-7 times the translation scale, so a tighter float32 tolerance would not be reached).
_KARCHER_TOLERANCE = {
    torch.float16: 1e-2,
    torch.bfloat16: 1e-2,
    torch.float32: 1e-5,
    torch.float64: 1e-10,
}


class KarcherResult(NamedTuple):
    """Result of :func:`karcher_mean`.

    Attributes:
        mean: the mean transforms, ``(..., 4, 4)``.
        iterations: update steps taken per element before it met the tolerance, ``(...)`` long.
        residual: ``||sum_j w_j log(T_j mean^-1)||`` (or the left form's) at the returned mean,
            ``(...)``.
    """

    mean: torch.Tensor
    iterations: torch.Tensor
    residual: torch.Tensor


# --------------------------------------------------------------------------- helpers


def _rigid_inverse(transforms: torch.Tensor) -> torch.Tensor:
    """``[R^T, -R^T t; 0 1]`` of rigid 4x4 matrices (no matrix inverse)."""
    rot_t = transforms[..., :3, :3].transpose(-1, -2)
    top = torch.cat([rot_t, -(rot_t @ transforms[..., :3, 3:])], dim=-1)
    return torch.cat([top, transforms[..., 3:, :]], dim=-2)


def _check_rigid(name: str, transforms: torch.Tensor) -> None:
    """With checks enabled: finite, and every 3x3 block a rotation (the logs assume it)."""
    if not checks_enabled():
        return
    check_finite(name, transforms)
    tol = 1e-8 if transforms.dtype == torch.float64 else 1e-4
    worst = _rigidity_error(transforms[..., :3, :3])
    if worst.numel() and bool((worst > tol).any()):
        raise ValueCheckError(
            f"`{name}` must be rigid (3x3 block a rotation) for the SE(3) blends; the worst "
            f"|R^T R - I| is {float(worst.max()):.3g} (2 means det < 0); use DQS or LBS for "
            "scaled bones"
        )


def _blend_rows(weights: torch.Tensor, rows: torch.Tensor, indices: torch.Tensor | None):
    """``sum_j w_ij rows_j``: ``(..., V, K) x (..., J, F) -> (..., V, F)``."""
    if indices is None:
        return weights @ rows  # (..., V, J) @ (..., J, F): one GEMM per batch
    gathered = rows[..., indices.long(), :]  # (..., V, K, F)
    return (weights.unsqueeze(-1) * gathered).sum(-2)


def _apply_rigid(matrices: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """``M [p; 1]`` for ``(..., 4, 4)`` matrices and ``(..., 3)`` points."""
    return apply_affine(matrices[..., :3, :], points)


# --------------------------------------------------------------------------- log-exp blend


def log_blend_transforms(
    weights: torch.Tensor,
    transforms: torch.Tensor,
    indices: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-vertex log-exp blends ``M_i = exp(sum_j w_ij log T_j)``.

    Args:
        weights: ``(..., V, J)`` dense, or ``(..., V, K)`` with ``indices``.
        transforms: rigid ``(..., J, 4, 4)``.
        indices: optional ``(V, K)`` joint indices of sparse weights.

    Returns:
        Rigid ``(..., V, 4, 4)``; batch dims broadcast over the inputs.

    Raises:
        ShapeError, DTypeError, WeightsError: on inconsistent inputs.
        ValueCheckError: with checks enabled, on non-finite or non-rigid transforms.
    """
    joints = check_shape("transforms", transforms, ("...", "J", 4, 4))["J"]
    check_same_float(weights=weights, transforms=transforms)
    check_weights(weights, indices, joints)
    _check_rigid("transforms", transforms)
    return se3_exp(_blend_rows(weights, se3_log(transforms), indices))  # (..., V, 6) -> 4x4


def log_blend_skinning(
    verts: torch.Tensor,
    weights: torch.Tensor,
    transforms: torch.Tensor,
    indices: torch.Tensor | None = None,
) -> torch.Tensor:
    """Log-exp blend skinning in SE(3): ``v'_i = exp(sum_j w_ij log T_j) [v_i; 1]``.

    Independent of the world origin and of any blend centre (module docstring). The rotation logs
    have angles in ``[0, pi]``: the result is discontinuous where a bone's rotation crosses pi, and
    whole revolutions are lost (a 2.5-turn twist blends like a half turn). It does not commute with
    a global rigid motion ``T_j -> G T_j``; :func:`karcher_blend_skinning` does.

    Args:
        verts: rest vertices, ``(..., V, 3)``.
        weights: ``(..., V, J)`` dense, or ``(..., V, K)`` values of the sparse form.
        transforms: rigid skinning transforms ``T_j = G_j B_j^-1``, ``(..., J, 4, 4)``.
        indices: ``(V, K)`` joint indices for sparse weights; ``None`` for dense.

    Returns:
        Posed vertices, ``(..., V, 3)``, batch dims broadcast over all inputs.

    Raises:
        ShapeError, DTypeError, WeightsError: on inconsistent inputs.
        ValueCheckError: with checks enabled, on non-finite or non-rigid transforms.

    Example:
        >>> import torch
        >>> from torchskin.functional.lie_blend import log_blend_skinning
        >>> verts = torch.zeros(5, 3)
        >>> weights = torch.full((5, 2), 0.5)
        >>> transforms = torch.eye(4).expand(7, 2, 4, 4)
        >>> log_blend_skinning(verts, weights, transforms).shape
        torch.Size([7, 5, 3])
    """
    check_skinning_inputs(verts, weights, transforms, indices)
    return _apply_rigid(log_blend_transforms(weights, transforms, indices), verts)


# --------------------------------------------------------------------------- Karcher mean


def _dq_blend(transforms: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Normalised dual-quaternion blend (DQS's blend, max-weight pivot) as rigid ``(..., 4, 4)``.

    ``transforms (..., K, 4, 4)``, ``weights (..., K)``. Used only as the Karcher starting point;
    the pivot rule is :func:`~torchskin.functional.dqs.dual_quaternion_skinning`'s default.
    """
    dual = matrix_to_dual_quaternion(transforms)  # (..., K, 8)
    dual, weights_b = torch.broadcast_tensors(dual, weights.unsqueeze(-1))
    pivot = weights_b[..., :1].argmax(dim=-2, keepdim=True).expand(dual.shape[:-2] + (1, 8))
    pivot_q = dual.gather(-2, pivot)[..., :4]  # (..., 1, 4), ties to the lowest index
    flip = (dual[..., :4] * pivot_q).sum(-1, keepdim=True) < 0
    dual = torch.where(flip, -dual, dual)
    return dual_quaternion_to_matrix(dual_quaternion_normalize((weights_b * dual).sum(-2)))


def _karcher_step(
    transforms: torch.Tensor, weights: torch.Tensor, mean: torch.Tensor, space: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """The update and the residual norm at ``mean``: ``(..., 4, 4)``, ``(...)``."""
    inverse = _rigid_inverse(mean).unsqueeze(-3)
    relative = transforms @ inverse if space == "se3" else inverse @ transforms
    twist = (weights.unsqueeze(-1) * se3_log(relative)).sum(-2)  # (..., 6)
    residual = torch.linalg.vector_norm(twist, dim=-1)
    step = se3_exp(twist)
    updated = step @ mean if space == "se3" else mean @ step
    return updated, residual


def _karcher(
    transforms: torch.Tensor,
    weights: torch.Tensor,
    start: torch.Tensor,
    space: str,
    iterations: int,
    tolerance: float | None,
    report: bool,
) -> KarcherResult:
    if space not in _SPACES:
        raise TorchskinError(f"`space` must be one of {_SPACES}, got {space!r}")
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0:
        raise TorchskinError(f"`iterations` must be a non-negative int, got {iterations!r}")
    if tolerance is None:
        tolerance = _KARCHER_TOLERANCE.get(transforms.dtype, 1e-5)
    batch = broadcast_shapes(transforms.shape[:-3], weights.shape[:-1], start.shape[:-2])
    mean = start.expand(batch + (4, 4))
    count = torch.zeros(batch, dtype=torch.long, device=transforms.device)
    for _ in range(iterations):
        updated, residual = _karcher_step(transforms, weights, mean, space)
        done = residual < tolerance
        mean = torch.where(done[..., None, None], mean, updated)
        count = count + (~done).long()
    if report:
        residual = _karcher_step(transforms, weights, mean, space)[1]
    else:
        residual = torch.full(batch, float("nan"), dtype=mean.dtype, device=mean.device)
    return KarcherResult(mean, count, residual)


def karcher_mean(
    transforms: torch.Tensor,
    weights: torch.Tensor,
    *,
    space: str = "se3",
    iterations: int = 10,
    tolerance: float | None = None,
    init: str | torch.Tensor = "dqs",
) -> KarcherResult:
    """Weighted Karcher mean (exponential barycentre) of rigid transforms.

    Solves ``sum_k w_k log(T_k mu^-1) = 0`` by the fixed-point iteration of the module docstring
    (``space="se3"``: right form ``mu <- exp(sum w log(T mu^-1)) mu``; ``"dual_quaternion"``: DIB,
    the left form). Both converge to the same bi-invariant mean where it is unique (influences
    less than pi apart from it). Exactly ``iterations`` steps run; an element whose residual is
    below ``tolerance`` is frozen, so the function has no data-dependent branches and is
    differentiable through the unrolled steps. Use ``tolerance=0`` for a function smooth in its
    inputs (freezing is a discrete decision).

    Args:
        transforms: rigid ``(..., K, 4, 4)``.
        weights: ``(..., K)``, non-negative, summing to 1 (the fixed point only depends on their
            ratios; their sum scales the step).
        space: ``"se3"`` or ``"dual_quaternion"``.
        iterations: maximum number of update steps (0 returns the starting point).
        tolerance: stop threshold on ``||sum_k w_k log(...)||``; default 1e-10 for float64 and
            1e-5 for float32.
        init: ``"dqs"`` (normalised dual-quaternion blend, max-weight pivot), ``"log"``
            (``exp(sum w log T)``), or a rigid ``(..., 4, 4)`` start.

    Returns:
        :class:`KarcherResult` ``(mean (..., 4, 4), iterations (...) long, residual (...))``.

    Raises:
        ShapeError, DTypeError: on inconsistent inputs.
        TorchskinError: on an unknown ``space`` or ``init`` or a negative ``iterations``.
        ValueCheckError: with checks enabled, on non-finite or non-rigid transforms.

    Example:
        >>> import torch
        >>> from torchskin.functional.lie_blend import karcher_mean
        >>> transforms = torch.eye(4, dtype=torch.float64).expand(3, 2, 4, 4)
        >>> result = karcher_mean(transforms, torch.full((3, 2), 0.5, dtype=torch.float64))
        >>> result.mean.shape, result.iterations.tolist()
        (torch.Size([3, 4, 4]), [0, 0, 0])
    """
    sizes = check_shape("transforms", transforms, ("...", "K", 4, 4))
    check_shape("weights", weights, ("...", "K"), sizes)
    check_same_float(transforms=transforms, weights=weights)
    _check_rigid("transforms", transforms)
    if isinstance(init, torch.Tensor):
        check_shape("init", init, ("...", 4, 4))
        check_float("init", init)
        start = init
    elif init == "dqs":
        start = _dq_blend(transforms, weights)
    elif init == "log":
        start = log_blend_transforms(weights.unsqueeze(-2), transforms).squeeze(-3)
    else:
        raise TorchskinError(f"`init` must be 'dqs', 'log' or a tensor, got {init!r}")
    return _karcher(transforms, weights, start, space, iterations, tolerance, report=True)


def karcher_blend_skinning(
    verts: torch.Tensor,
    weights: torch.Tensor,
    transforms: torch.Tensor,
    indices: torch.Tensor | None = None,
    space: str = "se3",
    iterations: int = 10,
    tolerance: float | None = None,
    init: str = "dqs",
    return_report: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, KarcherResult]:
    """Skinning by the per-vertex Karcher mean of the influencing transforms: ``v'_i = mu_i v_i``.

    ``mu_i`` is :func:`karcher_mean` of vertex ``i``'s transforms with its weights. The mean is
    bi-invariant, so the result is independent of the world frame and commutes with a global rigid
    motion (``T_j -> G T_j`` gives ``G v'``), unlike the log blend. With
    ``iterations=0`` and ``init="dqs"`` it is dual quaternion skinning; DQS is the first-order
    approximation of this mean (they agree to second order in the spread of the influences).

    Cost: ``iterations + 1`` SE(3) logs per vertex and influence; use sparse top-k weights (dense
    weights log every joint for every vertex).

    Args:
        verts: rest vertices, ``(..., V, 3)``.
        weights: ``(..., V, J)`` dense, or ``(..., V, K)`` values of the sparse form.
        transforms: rigid skinning transforms ``T_j = G_j B_j^-1``, ``(..., J, 4, 4)``.
        indices: ``(V, K)`` joint indices for sparse weights; ``None`` for dense.
        space: ``"se3"`` (right form) or ``"dual_quaternion"`` (DIB, left form).
        iterations: maximum number of steps, unrolled.
        tolerance: per-vertex stop threshold (see :func:`karcher_mean`); 0 never freezes.
        init: ``"dqs"`` (normalised DQ blend) or ``"log"`` (the log blend).
        return_report: also return the :class:`KarcherResult` with ``(..., V)`` iteration counts
            and residuals (costs one more log pass).

    Returns:
        Posed vertices ``(..., V, 3)``; with ``return_report`` a pair ``(verts, KarcherResult)``.

    Raises:
        ShapeError, DTypeError, WeightsError: on inconsistent inputs.
        TorchskinError: on an unknown ``space`` or ``init``.
        ValueCheckError: with checks enabled, on non-finite or non-rigid transforms.

    Example:
        >>> import torch
        >>> from torchskin.functional.lie_blend import karcher_blend_skinning
        >>> verts = torch.zeros(5, 3)
        >>> weights = torch.full((5, 2), 0.5)
        >>> transforms = torch.eye(4).expand(7, 2, 4, 4)
        >>> karcher_blend_skinning(verts, weights, transforms).shape
        torch.Size([7, 5, 3])
    """
    check_skinning_inputs(verts, weights, transforms, indices)
    _check_rigid("transforms", transforms)
    if init not in _INITS:
        raise TorchskinError(f"`init` must be one of {_INITS}, got {init!r}")
    if indices is None:
        per_vertex = transforms.unsqueeze(-4)  # (..., 1, J, 4, 4), broadcast against V
    else:
        per_vertex = transforms[..., indices.long(), :, :]  # (..., V, K, 4, 4)
    if init == "dqs":
        start = _dq_blend(per_vertex, weights)
    else:
        start = log_blend_transforms(weights, transforms, indices)
    result = _karcher(per_vertex, weights, start, space, iterations, tolerance, return_report)
    posed = _apply_rigid(result.mean, verts)
    return (posed, result) if return_report else posed
