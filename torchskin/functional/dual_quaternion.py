"""Dual quaternions: ``(..., 8)`` tensors, the real part (wxyz) then the dual part (wxyz).

A rigid motion ``x -> R x + t`` with rotation quaternion ``q`` is the unit dual quaternion
``q + eps (1/2) (0, t) q`` (Kavan et al. 2008), whose dual part is ``(1/2)(-t.u, w t + t x u)``
for ``q = (w, u)``. ``q^`` and ``-q^`` are the same motion.

Every function accepts any leading batch dims and takes dtype and device from its inputs. The
power and ScLERP switch to Taylor series near angle 0 with safe denominators, so values and
gradients stay finite on both branches of each ``torch.where``.

References:
    Kavan, Collins, Zara, O'Sullivan 2008. Geometric skinning with approximate dual quaternion
    blending. ACM TOG 27(4).
"""

from __future__ import annotations

import torch

from .._utils import broadcast_shapes, check_float, check_shape, checks_enabled, eps_for
from ..errors import ValueCheckError
from .rotation import matrix_to_quaternion, quaternion_multiply, quaternion_to_matrix

__all__ = [
    "matrix_to_dual_quaternion",
    "dual_quaternion_to_matrix",
    "dual_quaternion_multiply",
    "dual_quaternion_conjugate",
    "dual_quaternion_dual_conjugate",
    "dual_quaternion_normalize",
    "dual_quaternion_apply",
    "dual_quaternion_power",
    "dual_quaternion_sclerp",
    "translation_to_dual_part",
    "dual_quaternion_translation",
]


def translation_to_dual_part(quaternions: torch.Tensor, translations: torch.Tensor) -> torch.Tensor:
    """The dual part ``(1/2)(0, t) q`` of the motion ``x -> R(q) x + t``.

    Args:
        quaternions: ``(..., 4)`` wxyz rotation quaternions.
        translations: ``(..., 3)``, broadcastable with ``quaternions[..., 1:]``.

    Returns:
        ``(..., 4)``: ``(1/2)(-t.u, w t + t x u)``.
    """
    check_shape("quaternions", quaternions, ("...", 4))
    check_shape("translations", translations, ("...", 3))
    batch = broadcast_shapes(quaternions.shape[:-1], translations.shape[:-1])
    w = quaternions[..., :1].expand(batch + (1,))
    u = quaternions[..., 1:].expand(batch + (3,))
    t = translations.expand(batch + (3,))
    scalar = -(t * u).sum(-1, keepdim=True)
    vector = w * t + torch.linalg.cross(t, u)
    return 0.5 * torch.cat([scalar, vector], dim=-1)


def dual_quaternion_translation(dual_quaternions: torch.Tensor) -> torch.Tensor:
    """The translation ``t = 2 vec(d r*) / |r|^2`` of a (not necessarily unit) dual quaternion.

    Args:
        dual_quaternions: ``(..., 8)``.

    Returns:
        ``(..., 3)``. The dual part need not be orthogonal to the real part: its component along
        the real part does not change ``t``.
    """
    check_shape("dual_quaternions", dual_quaternions, ("...", 8))
    real, dual = dual_quaternions[..., :4], dual_quaternions[..., 4:]
    a0, d0 = real[..., :1], real[..., 1:]
    ae, de = dual[..., :1], dual[..., 1:]
    norm2 = (real * real).sum(-1, keepdim=True).clamp_min(eps_for(real.dtype))
    return 2.0 * (a0 * de - ae * d0 + torch.linalg.cross(d0, de)) / norm2


def _rigidity_error(matrices: torch.Tensor) -> torch.Tensor:
    """``max |R^T R - I|`` and ``det R < 0`` folded into one number per ``(..., 3, 3)``."""
    gram = matrices.transpose(-1, -2) @ matrices
    eye = torch.eye(3, dtype=matrices.dtype, device=matrices.device)
    error = (gram - eye).abs().amax((-1, -2))
    return torch.where(torch.linalg.det(matrices) > 0, error, torch.full_like(error, 2.0))


def matrix_to_dual_quaternion(transforms: torch.Tensor) -> torch.Tensor:
    """Unit dual quaternions of rigid transforms, ``(..., 4, 4) -> (..., 8)``.

    The real part has ``w >= 0`` (as :func:`~torchskin.functional.rotation.matrix_to_quaternion`).
    Only rigid transforms are meaningful: a scale or shear is not a dual quaternion (see
    :func:`torchskin.functional.dqs.dual_quaternion_skinning` for non-rigid bones).

    Args:
        transforms: ``(..., 4, 4)`` rigid transforms acting on column vectors.

    Returns:
        ``(..., 8)`` as [real wxyz | dual wxyz].

    Raises:
        ShapeError, DTypeError: on a bad shape or dtype.
        ValueCheckError: with checks enabled, if a 3x3 block is not a rotation (1e-4 in float32,
            1e-8 in float64) or a value is not finite.

    Example:
        >>> import torch
        >>> from torchskin.functional.dual_quaternion import matrix_to_dual_quaternion
        >>> matrix_to_dual_quaternion(torch.eye(4).expand(2, 3, 4, 4)).shape
        torch.Size([2, 3, 8])
    """
    check_shape("transforms", transforms, ("...", 4, 4))
    check_float("transforms", transforms)
    rotation = transforms[..., :3, :3]
    if checks_enabled():
        if not bool(torch.isfinite(transforms).all()):
            raise ValueCheckError("`transforms` holds non-finite values (NaN or infinity)")
        tol = 1e-8 if transforms.dtype == torch.float64 else 1e-4
        worst = _rigidity_error(rotation)
        if worst.numel() and bool((worst > tol).any()):
            raise ValueCheckError(
                f"`transforms` must be rigid (3x3 block a rotation) to convert to dual "
                f"quaternions; the worst |R^T R - I| is {float(worst.max()):.3g} (2 means det < 0)"
            )
    real = matrix_to_quaternion(rotation)
    dual = translation_to_dual_part(real, transforms[..., :3, 3])
    return torch.cat([real, dual], dim=-1)


def dual_quaternion_to_matrix(dual_quaternions: torch.Tensor) -> torch.Tensor:
    """Rigid transforms of dual quaternions, ``(..., 8) -> (..., 4, 4)``.

    Any dual quaternion with a non-zero real part is accepted: the real part is normalised and
    the translation is ``2 vec(d r*) / |r|^2``.
    """
    check_shape("dual_quaternions", dual_quaternions, ("...", 8))
    check_float("dual_quaternions", dual_quaternions)
    rotation = quaternion_to_matrix(dual_quaternions[..., :4])
    translation = dual_quaternion_translation(dual_quaternions)
    top = torch.cat([rotation, translation.unsqueeze(-1)], dim=-1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def dual_quaternion_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Product ``a b = (a_r b_r, a_r b_d + a_d b_r)``: apply ``b`` first, then ``a``.

    Args:
        a: ``(..., 8)``.
        b: ``(..., 8)``, broadcastable with ``a``.

    Returns:
        ``(..., 8)``.
    """
    check_shape("a", a, ("...", 8))
    check_shape("b", b, ("...", 8))
    ar, ad = a[..., :4], a[..., 4:]
    br, bd = b[..., :4], b[..., 4:]
    real = quaternion_multiply(ar, br)
    dual = quaternion_multiply(ar, bd) + quaternion_multiply(ad, br)
    return torch.cat([real, dual], dim=-1)


def dual_quaternion_conjugate(dual_quaternions: torch.Tensor) -> torch.Tensor:
    """Quaternion conjugate of both parts, ``(r*, d*)``: the inverse of a unit dual quaternion."""
    check_shape("dual_quaternions", dual_quaternions, ("...", 8))
    sign = dual_quaternions.new_tensor([1.0, -1.0, -1.0, -1.0, 1.0, -1.0, -1.0, -1.0])
    return dual_quaternions * sign


def dual_quaternion_dual_conjugate(dual_quaternions: torch.Tensor) -> torch.Tensor:
    """Dual-number conjugate ``(r, -d)``."""
    check_shape("dual_quaternions", dual_quaternions, ("...", 8))
    sign = dual_quaternions.new_tensor([1.0, 1.0, 1.0, 1.0, -1.0, -1.0, -1.0, -1.0])
    return dual_quaternions * sign


def dual_quaternion_normalize(dual_quaternions: torch.Tensor) -> torch.Tensor:
    """Unit dual quaternions: ``r <- r/|r|``, ``d <- d/|r|``, then ``d <- d - (r.d) r``.

    The last step makes the dual part orthogonal to the real part (needed before composing or
    taking powers; gl-matrix PR #327); it leaves the translation unchanged. A zero real part
    (clamped at a per-dtype eps) gives a zero result, not NaN.
    """
    check_shape("dual_quaternions", dual_quaternions, ("...", 8))
    check_float("dual_quaternions", dual_quaternions)
    real, dual = dual_quaternions[..., :4], dual_quaternions[..., 4:]
    norm2 = (real * real).sum(-1, keepdim=True)
    inv = norm2.clamp_min(eps_for(real.dtype)).rsqrt()
    real = real * inv
    dual = dual * inv
    dual = dual - (real * dual).sum(-1, keepdim=True) * real
    return torch.cat([real, dual], dim=-1)


def dual_quaternion_apply(dual_quaternions: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Transform points by dual quaternions (normalised by the real part's norm).

    With ``r = (a0, d0)`` and ``d = (ae, de)`` divided by ``|r|``:
    ``p' = p + 2 d0 x (d0 x p + a0 p) + 2 (a0 de - ae d0 + d0 x de)`` (Kavan et al. 2008).

    Args:
        dual_quaternions: ``(..., 8)``, any non-zero real part.
        points: ``(..., 3)``, broadcastable with ``dual_quaternions[..., :3]``.

    Returns:
        ``(..., 3)``.
    """
    check_shape("dual_quaternions", dual_quaternions, ("...", 8))
    check_shape("points", points, ("...", 3))
    return _apply_unnormalized(dual_quaternions[..., :4], dual_quaternions[..., 4:], points)


def _apply_unnormalized(
    real: torch.Tensor, dual: torch.Tensor, points: torch.Tensor
) -> torch.Tensor:
    """``p'`` of the closed form with the division by ``|r|^2`` done once (clamped)."""
    batch = broadcast_shapes(real.shape[:-1], points.shape[:-1])
    a0 = real[..., :1]
    d0 = real[..., 1:]
    ae = dual[..., :1]
    de = dual[..., 1:]
    points = points.expand(batch + (3,))
    norm2 = (real * real).sum(-1, keepdim=True).clamp_min(eps_for(real.dtype))
    inner = torch.linalg.cross(d0.expand(batch + (3,)), points) + a0 * points
    numerator = torch.linalg.cross(d0.expand(batch + (3,)), inner)
    numerator = numerator + a0 * de - ae * d0 + torch.linalg.cross(d0, de)
    return points + (2.0 / norm2) * numerator


def _power_coefficients(
    phi: torch.Tensor, t: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``cos(t phi)``, ``k = sin(t phi)/sin(phi)`` and ``f = (t cos(t phi) - cos(phi) k)/sin^2``.

    Series below the per-dtype ``series`` threshold (both branches finite, with gradients).
    """
    small = phi < eps_for(phi.dtype, "series")
    safe = torch.where(small, torch.ones_like(phi), phi)
    p2 = phi * phi
    t2 = t * t
    a = t * (1.0 - t2)  # t (1 - t^2)
    b = t * (t2 - 1.0) * (t2 - 4.0)
    k_series = t + a * p2 / 6.0 - a * (3.0 * t2 - 7.0) * p2 * p2 / 360.0
    f_series = a / 3.0 + b * p2 / 30.0 - b * (3.0 * t2 - 20.0) * p2 * p2 / 2520.0
    sin = safe.sin()
    k_closed = (t * safe).sin() / sin
    f_closed = (t * (t * safe).cos() - safe.cos() * k_closed) / (sin * sin)
    k = torch.where(small, k_series, k_closed)
    f = torch.where(small, f_series, f_closed)
    return (t * phi).cos(), k, f


def dual_quaternion_power(dual_quaternions: torch.Tensor, t: torch.Tensor | float) -> torch.Tensor:
    """Screw power ``q^t``: the screw motion with ``t`` times the angle and the pitch distance.

    The input is normalised and put on the ``w >= 0`` hemisphere first, so the power follows the
    shorter screw (angle in ``[0, pi]``). With half-angle ``phi``, ``r = (cos phi, u)`` and dual
    part ``(we, ue)``: ``r^t = (cos t phi, k u)`` and its dual part is
    ``(t k we, k ue - f we u)`` with ``k = sin(t phi)/sin(phi)`` and
    ``f = (t cos(t phi) - cos(phi) k) / sin^2(phi)``; both have Taylor series at ``phi = 0`` (a
    pure translation, where ``q^t`` scales the translation by ``t``).

    Args:
        dual_quaternions: ``(..., 8)``.
        t: exponents ``(...)`` broadcastable with the batch dims, or a float.

    Returns:
        ``(..., 8)`` unit dual quaternions.
    """
    check_shape("dual_quaternions", dual_quaternions, ("...", 8))
    check_float("dual_quaternions", dual_quaternions)
    dq = dual_quaternion_normalize(dual_quaternions)
    dq = torch.where(dq[..., :1] < 0, -dq, dq)
    t = torch.as_tensor(t, dtype=dq.dtype, device=dq.device).unsqueeze(-1)
    w, u = dq[..., :1], dq[..., 1:4]
    we, ue = dq[..., 4:5], dq[..., 5:]
    norm_u = (u * u).sum(-1, keepdim=True)
    # sqrt with a safe argument: the gradient of |u| at u = 0 is not needed (series branch).
    tiny = eps_for(dq.dtype)
    sin_phi = torch.where(norm_u > tiny, norm_u, torch.ones_like(norm_u)).sqrt()
    sin_phi = torch.where(norm_u > tiny, sin_phi, torch.zeros_like(sin_phi))
    phi = torch.atan2(sin_phi, w)
    cos_tphi, k, f = _power_coefficients(phi, t)
    real = torch.cat([cos_tphi, k * u], dim=-1)
    dual = torch.cat([t * k * we, k * ue - f * we * u], dim=-1)
    return torch.cat([real, dual], dim=-1)


def dual_quaternion_sclerp(
    a: torch.Tensor, b: torch.Tensor, t: torch.Tensor | float
) -> torch.Tensor:
    """Screw linear interpolation ``a (a* b)^t`` on the shorter screw.

    Args:
        a: ``(..., 8)`` unit dual quaternions (``t = 0``).
        b: ``(..., 8)`` unit dual quaternions (``t = 1``), broadcastable with ``a``.
        t: ``(...)`` interpolation parameters, or a float.

    Returns:
        ``(..., 8)`` unit dual quaternions; ``q`` and ``-q`` inputs give the same motion.
    """
    check_shape("a", a, ("...", 8))
    check_shape("b", b, ("...", 8))
    a = dual_quaternion_normalize(a)
    relative = dual_quaternion_multiply(dual_quaternion_conjugate(a), dual_quaternion_normalize(b))
    return dual_quaternion_multiply(a, dual_quaternion_power(relative, t))
