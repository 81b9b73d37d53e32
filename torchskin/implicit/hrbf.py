"""Hermite radial basis function (HRBF) implicits with the kernel ``phi(r) = r^3``.

An HRBF (Macêdo, Gois, Velho 2011) interpolates points ``p_i`` with normals ``n_i``:

``h(x) = sum_j [alpha_j phi(|x - c_j|) + beta_j . grad phi(x - c_j)] (+ a0 + a . x)``,

with centres ``c_j = p_i``, ``h(p_i) = 0`` and ``grad h(p_i) = n_i`` (the gradient is matched
exactly, not only in direction). For ``phi = r^3``, with ``d = x - c_j`` and ``r = |d|``:

- ``h = sum_j [alpha_j r^3 + 3 r (beta_j . d)]``;
- ``grad h = sum_j [3 alpha_j r d + 3 r beta_j + 3 (beta_j . d) d / r]`` (a term with ``r = 0``
  contributes 0).

``h`` is negative inside (opposite to the normals), 0 on the surface, positive outside.

**Fit** (:func:`fit_hrbf`): the dense ``4N x 4N`` system (``4N + 4`` with the optional linear
polynomial, whose side conditions are ``sum alpha_j = 0`` and ``sum (alpha_j c_j - beta_j) = 0``)
is assembled and solved in float64 by LU (``torch.linalg.solve``) in unit-normalised coordinates
(samples centred on their mean and divided by their RMS radius). The kernel space is invariant
under translation and uniform scale, so the interpolant in world units is exactly
``h(x) = s h_unit((x - m) / s)``. Samples closer than ``1e-9`` of the scale to an earlier one are
dropped first (coincident samples make the system singular); if the solve still fails or leaves a
relative residual above ``tolerance``, a ridge ``lambda I`` (Macêdo's regularisation) is added,
``lambda = 1e-12 * max|A|`` and growing by 100 up to ``1e-4 * max|A|``; the residual and the ridge
used are reported (:class:`HRBFFit`).

**Evaluation** (:func:`hrbf_evaluate`): on CPU without gradients, the fused kernel of
:mod:`torchskin._kernels` (explicit differences, vectorised over the centres); otherwise value
and gradient of several HRBFs (one per "bone", with padded centres whose coefficients are 0) at
batches of query points, written with matrix products
(``r^2 = |x|^2 + |c|^2 - 2 x . c``) and chunked over the points so that the ``(bones, chunk,
centres)`` intermediates stay under ``max_elements``. Pure torch, differentiable with respect to
the points and the coefficients (autograd of the value equals the returned gradient to round-off;
``r`` is clamped at ``sqrt(tiny)`` so that the derivative of ``sqrt`` stays finite at a centre).

References:
    Macêdo, Gois, Velho 2011. Hermite radial basis functions implicits. Computer Graphics Forum
    30(1).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .. import _kernels
from .._utils import check_float, check_shape, eps_for
from ..errors import ValueCheckError

__all__ = ["HRBF", "HRBFFit", "fit_hrbf", "hrbf_evaluate", "hrbf_system"]


class HRBF(NamedTuple):
    """Coefficients of one HRBF, or of several padded to one centre count.

    Attributes:
        centers: ``(..., N, 3)`` centres ``c_j``.
        alpha: ``(..., N)`` scalar coefficients.
        beta: ``(..., N, 3)`` vector coefficients.
        poly: ``(..., 4)`` linear polynomial ``[a0, a_x, a_y, a_z]`` (zeros without it).
    """

    centers: torch.Tensor
    alpha: torch.Tensor
    beta: torch.Tensor
    poly: torch.Tensor


class HRBFFit(NamedTuple):
    """An HRBF fitted in unit-normalised coordinates, with its report.

    ``h_world(x) = scale * h_unit((x - offset) / scale)`` where ``h_unit`` is ``hrbf``.

    Attributes:
        hrbf: the coefficients (float64) in unit coordinates.
        offset: ``(3,)`` the sample mean ``m``.
        scale: ``()`` the RMS distance of the samples to ``m`` (``s``).
        kept: ``(N,)`` long indices of the samples used (coincident ones dropped).
        residual: relative residual ``|A x - b| / |b|`` of the solve (without the ridge).
        ridge: the ridge ``lambda`` that was added (0.0 when none was needed).
        condition: the 1-norm condition number of the system (``inf`` when singular, ``nan``
            unless asked for).
    """

    hrbf: HRBF
    offset: torch.Tensor
    scale: torch.Tensor
    kept: torch.Tensor
    residual: float
    ridge: float
    condition: float


def hrbf_system(
    points: torch.Tensor, normals: torch.Tensor, polynomial: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """The interpolation system ``A x = b`` of an ``r^3`` HRBF through ``points`` with ``normals``.

    Unknowns are ordered ``[alpha_0, beta_0 (3), alpha_1, beta_1, ..., (a0, a (3))]``; equations
    ``[h(p_0) = 0, grad h(p_0) = n_0, ...]`` then the polynomial side conditions.

    Args:
        points: ``(N, 3)`` samples (the centres).
        normals: ``(N, 3)`` gradients to match (unit outward normals).
        polynomial: add the linear polynomial ``a0 + a . x`` and its side conditions.

    Returns:
        ``(A (M, M), b (M,))`` with ``M = 4N`` or ``4N + 4``, in the dtype of ``points``.
    """
    sizes = check_shape("points", points, ("N", 3))
    check_shape("normals", normals, ("N", 3), sizes)
    n = points.shape[0]
    d = points[:, None, :] - points[None, :, :]  # (N, N, 3): p_i - c_j
    r2 = (d * d).sum(-1)
    r = torch.sqrt(r2)
    safe = torch.where(r > 0, r, torch.ones_like(r))
    eye = torch.eye(3, dtype=points.dtype, device=points.device)
    block = torch.zeros(n, n, 4, 4, dtype=points.dtype, device=points.device)
    block[..., 0, 0] = r2 * r
    block[..., 0, 1:] = 3 * r[..., None] * d
    block[..., 1:, 0] = 3 * r[..., None] * d
    dd = d[..., :, None] * d[..., None, :] / safe[..., None, None]
    block[..., 1:, 1:] = 3 * r[..., None, None] * eye + 3 * dd
    matrix = block.permute(0, 2, 1, 3).reshape(4 * n, 4 * n)
    rhs = torch.zeros(4 * n, dtype=points.dtype, device=points.device)
    rhs.view(n, 4)[:, 1:] = normals
    if not polynomial:
        return matrix, rhs
    poly = torch.zeros(4 * n, 4, dtype=points.dtype, device=points.device)
    rows = poly.view(n, 4, 4)
    rows[:, 0, 0] = 1.0  # h(p_i) gets a0 + a . p_i
    rows[:, 0, 1:] = points
    rows[:, 1:, 1:] = eye  # grad h(p_i) gets a
    # side conditions: sum alpha_j = 0 and sum (alpha_j c_j - beta_j) = 0
    side = torch.zeros(4, 4 * n, dtype=points.dtype, device=points.device)
    cols = side.view(4, n, 4)
    cols[0, :, 0] = 1.0
    cols[1:, :, 0] = points.T
    cols[1:, :, 1:] = -eye[:, None, :]
    top = torch.cat([matrix, poly], dim=1)
    bottom = torch.cat([side, torch.zeros(4, 4, dtype=points.dtype, device=points.device)], 1)
    full_rhs = torch.cat([rhs, torch.zeros(4, dtype=points.dtype, device=points.device)])
    return torch.cat([top, bottom], dim=0), full_rhs


def _dedupe(points: torch.Tensor, tolerance: float) -> torch.Tensor:
    """Indices of the samples kept: each one farther than ``tolerance`` from every earlier one."""
    n = points.shape[0]
    dist = torch.cdist(points, points)
    close = (dist <= tolerance) & torch.ones(n, n, dtype=torch.bool).tril(-1).to(points.device)
    return (~close.any(dim=1)).nonzero().squeeze(1)


def fit_hrbf(
    points: torch.Tensor,
    normals: torch.Tensor,
    polynomial: bool = True,
    regularization: float = 0.0,
    tolerance: float = 1e-8,
    estimate_condition: bool = False,
) -> HRBFFit:
    """Fit an ``r^3`` HRBF through ``points`` with gradients ``normals``, in float64.

    Args:
        points: ``(N, 3)`` samples, any float dtype (the fit runs in float64).
        normals: ``(N, 3)`` unit outward normals.
        polynomial: add the linear polynomial term.
        regularization: a ridge ``lambda`` added to the diagonal (relative to ``max|A|``) from
            the start; 0 for exact interpolation.
        tolerance: largest relative residual accepted before the ridge fallback starts.
        estimate_condition: compute the 1-norm condition number (an extra inverse).

    Returns:
        An :class:`HRBFFit` (coefficients in unit-normalised coordinates, float64).

    Raises:
        ValueCheckError: with fewer than 2 distinct samples, non-finite input, or when even the
            largest ridge leaves the system unsolvable.
    """
    sizes = check_shape("points", points, ("N", 3))
    check_shape("normals", normals, ("N", 3), sizes)
    check_float("points", points)
    check_float("normals", normals)
    p = points.detach().to(torch.float64)
    n = normals.detach().to(torch.float64)
    if not bool(torch.isfinite(p).all() & torch.isfinite(n).all()):
        raise ValueCheckError("fit_hrbf: `points` or `normals` hold non-finite values")
    offset = p.mean(0) if p.shape[0] else torch.zeros(3, dtype=torch.float64)
    scale = ((p - offset).square().sum(-1).mean().sqrt()) if p.shape[0] else torch.ones(())
    if not bool(scale > 0):
        scale = torch.ones((), dtype=torch.float64, device=p.device)
    unit = (p - offset) / scale
    kept = _dedupe(unit, 1e-9)
    if kept.numel() < 2:
        raise ValueCheckError(
            f"fit_hrbf: need at least 2 distinct samples, got {int(kept.numel())}"
        )
    unit, n = unit[kept], n[kept]
    matrix, rhs = hrbf_system(unit, n, polynomial)
    size = float(matrix.abs().max())
    ridge_values = [regularization * size] if regularization > 0 else [0.0]
    ridge_values += [size * 10.0**e for e in (-12, -10, -8, -6, -4)]
    solution, residual, ridge = None, float("inf"), 0.0
    eye = torch.eye(matrix.shape[0], dtype=matrix.dtype, device=matrix.device)
    norm_b = max(float(rhs.norm()), 1e-300)
    for lam in ridge_values:  # the first solve within tolerance, else the smallest residual
        system = matrix + lam * eye if lam > 0 else matrix
        try:
            x = torch.linalg.solve(system, rhs)
        except RuntimeError:  # torch.linalg.LinAlgError: exactly singular
            continue
        if not bool(torch.isfinite(x).all()):
            continue
        res = float((matrix @ x - rhs).norm()) / norm_b
        if res < residual:
            solution, residual, ridge = x, res, lam
        if res <= tolerance:
            break
    if solution is None:
        raise ValueCheckError("fit_hrbf: the HRBF system is singular even with a ridge")
    condition = float("nan")
    if estimate_condition:
        try:
            condition = float(torch.linalg.cond(matrix, p=1))
        except RuntimeError:
            condition = float("inf")
    count = unit.shape[0]
    coeffs = solution[: 4 * count].view(count, 4)
    poly = solution[4 * count :] if polynomial else torch.zeros(4, dtype=torch.float64)
    hrbf = HRBF(unit, coeffs[:, 0].clone(), coeffs[:, 1:].clone(), poly.clone())
    return HRBFFit(hrbf, offset, scale, kept, residual, ridge, condition)


def _evaluate_chunk(x: torch.Tensor, hrbf: HRBF, tiny: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Value ``(F, M)`` and gradient ``(F, M, 3)`` of ``F`` HRBFs at ``x (F, M, 3)``.

    With ``q_j = (beta_j . d_j) / r_j`` and ``u_j = alpha_j r_j + q_j``: ``h = sum r_j^2 (u_j +
    2 q_j)`` and ``grad h = 3 [(sum u_j) x - sum u_j c_j + sum r_j beta_j]`` (+ the polynomial).
    """
    c, alpha, beta, poly = hrbf
    x2 = (x * x).sum(-1, keepdim=True)  # (F, M, 1)
    c2 = (c * c).sum(-1)[..., None, :]  # (F, 1, N)
    r2 = torch.baddbmm(x2 + c2, x, c.transpose(-1, -2), alpha=-2).clamp_min_(tiny)  # (F, M, N)
    r = r2.sqrt()
    beta_c = (beta * c).sum(-1)[..., None, :].expand_as(r2)
    q = torch.baddbmm(-beta_c, x, beta.transpose(-1, -2)).div_(r)  # (beta . d) / r
    u = torch.addcmul(q, r, alpha[..., None, :])
    value = (r2 * torch.add(u, q, alpha=2)).sum(-1)
    grad = 3 * (u.sum(-1, keepdim=True) * x - u @ c + r @ beta)
    value = value + poly[..., None, 0] + (x * poly[..., None, 1:]).sum(-1)
    return value, grad + poly[..., None, 1:]


def _evaluate_chunk_direct(
    x: torch.Tensor, hrbf: HRBF, tiny: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """As :func:`_evaluate_chunk` with explicit differences ``d = x - c`` (exact near centres)."""
    c, alpha, beta, poly = hrbf
    d = x[..., :, None, :] - c[..., None, :, :]  # (F, M, N, 3)
    r2 = (d * d).sum(-1).clamp_min(tiny)
    r = r2.sqrt()
    b = beta[..., None, :, :]
    bd = (b * d).sum(-1)
    a = alpha[..., None, :]
    value = (r * (r2 * a + 3 * bd)).sum(-1)
    w = 3 * (r * a + bd / r)
    grad = (w[..., None] * d + 3 * r[..., None] * b).sum(-2)
    value = value + poly[..., None, 0] + (x * poly[..., None, 1:]).sum(-1)
    return value, grad + poly[..., None, 1:]


def _shapes_agree(points: torch.Tensor, hrbf: HRBF) -> bool:
    """The common case of :func:`_check_shapes`, inline: a call on few points costs tens of
    microseconds, and the named checks took 10 of them."""
    centers, alpha, beta, poly = hrbf
    if not all(isinstance(t, torch.Tensor) for t in (points, *hrbf)) or centers.dim() != 3:
        return False
    fields, count, width = centers.shape
    return (
        width == 3
        and alpha.shape == (fields, count)
        and beta.shape == centers.shape
        and poly.shape == (fields, 4)
        and points.dim() == 3
        and points.shape[2] == 3
        and points.shape[0] in (1, fields)
    )


def _check_shapes(points: torch.Tensor, hrbf: HRBF) -> None:
    """ShapeError or ValueCheckError naming the argument whose shape does not fit."""
    sizes = check_shape("centers", hrbf.centers, ("F", "N", 3))
    check_shape("alpha", hrbf.alpha, ("F", "N"), sizes)
    check_shape("beta", hrbf.beta, ("F", "N", 3), sizes)
    check_shape("poly", hrbf.poly, ("F", 4), sizes)
    check_shape("points", points, ("G", "M", 3))
    fields = hrbf.centers.shape[0]
    if points.shape[0] not in (1, fields):
        raise ValueCheckError(
            f"`points` must have shape (F, M, 3) or (1, M, 3) with F={fields}, "
            f"got {tuple(points.shape)}"
        )


def _use_kernel(points: torch.Tensor, hrbf: HRBF) -> bool:
    """The fused kernel evaluates inference calls on CPU (it has no backward)."""
    tensors = (points, *hrbf)
    return len({t.dtype for t in tensors}) == 1 and _kernels.inference_available(*tensors)


def hrbf_evaluate(
    points: torch.Tensor, hrbf: HRBF, max_elements: int = 1 << 22, exact: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """Values and gradients of ``F`` HRBFs at per-HRBF query points.

    Args:
        points: ``(F, M, 3)`` query points, one set per HRBF (broadcast ``(1, M, 3)`` for shared
            points), or ``(M, 3)`` with a single (unbatched) HRBF.
        hrbf: coefficients with centres ``(F, N, 3)``, ``alpha (F, N)``, ``beta (F, N, 3)``,
            ``poly (F, 4)`` (or unbatched ``(N, 3)``...); padded centres need zero coefficients.
        max_elements: bound on ``F * chunk * N`` for the intermediates.
        exact: form the differences ``x - c_j`` explicitly (about 3x slower, 3x the memory)
            instead of ``r^2 = |x|^2 + |c|^2 - 2 x . c``, whose cancellation leaves an absolute
            error of about ``sqrt(eps)`` in ``r`` at a centre (1.5e-8 in float64, 2.4e-4 in
            float32, in unit coordinates): the matrix form is accurate to about ``1e-10``
            (float64) in the gradient at the samples, the exact form to round-off.

    Returns:
        ``(values (F, M), gradients (F, M, 3))`` (unbatched: ``(M,)`` and ``(M, 3)``).
    """
    single = isinstance(hrbf.centers, torch.Tensor) and hrbf.centers.dim() == 2
    if single:
        hrbf = HRBF(*(t.unsqueeze(0) for t in hrbf))
        points = points.unsqueeze(0) if isinstance(points, torch.Tensor) else points
    if not _shapes_agree(points, hrbf):
        _check_shapes(points, hrbf)  # raises, naming the argument
    fields, count = hrbf.centers.shape[:2]
    if points.shape[0] != fields:
        points = points.expand(fields, -1, -1)
    tiny = eps_for(points.dtype, "tiny")
    if _use_kernel(points, hrbf):  # fused, exact differences, no intermediates to chunk
        return _kernels.hrbf_forward(points, *hrbf, tiny, unbatched=single)
    m = points.shape[1]
    kernel = _evaluate_chunk_direct if exact else _evaluate_chunk
    chunk = max(1, max_elements // max(1, fields * count * (3 if exact else 1)))
    if m <= chunk:
        value, grad = kernel(points, hrbf, tiny)
    else:
        parts = [
            kernel(points[:, start : start + chunk], hrbf, tiny) for start in range(0, m, chunk)
        ]
        value = torch.cat([p[0] for p in parts], dim=1)
        grad = torch.cat([p[1] for p in parts], dim=1)
    if single:
        return value[0], grad[0]
    return value, grad
