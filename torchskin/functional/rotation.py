"""Rotations: quaternions (wxyz), rotation matrices, axis-angle vectors, slerp, polar decomposition.

Conventions (shared by all of :mod:`torchskin.functional`):
    - quaternions are ``(..., 4)`` in **wxyz** order; :func:`xyzw_to_wxyz` converts from glTF, roma,
      scipy and three.js;
    - matrices act on column vectors, ``x' = R x``;
    - angles are radians; an axis-angle vector is ``angle * unit_axis``, ``(..., 3)``.

Every function accepts any leading batch dims and takes dtype and device from its inputs. Near the
singular points (angle 0, angle pi) the formulas switch to Taylor series with safe denominators so
that values and gradients stay finite on both branches of each ``torch.where``.
"""

from __future__ import annotations

import torch

from .._utils import broadcast_shapes, check_float, check_shape, clamped_norm, eps_for

__all__ = [
    "xyzw_to_wxyz",
    "wxyz_to_xyzw",
    "quaternion_normalize",
    "quaternion_standardize",
    "quaternion_conjugate",
    "quaternion_multiply",
    "quaternion_apply",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "axis_angle_to_quaternion",
    "quaternion_to_axis_angle",
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "quaternion_slerp",
    "polar_decomposition",
]


def xyzw_to_wxyz(quaternions: torch.Tensor) -> torch.Tensor:
    """Reorder quaternions from xyzw (glTF, scipy, roma) to wxyz.

    Args:
        quaternions: ``(..., 4)`` as (x, y, z, w).

    Returns:
        ``(..., 4)`` as (w, x, y, z).
    """
    check_shape("quaternions", quaternions, ("...", 4))
    return torch.cat([quaternions[..., 3:], quaternions[..., :3]], dim=-1)


def wxyz_to_xyzw(quaternions: torch.Tensor) -> torch.Tensor:
    """Reorder quaternions from wxyz to xyzw.

    Args:
        quaternions: ``(..., 4)`` as (w, x, y, z).

    Returns:
        ``(..., 4)`` as (x, y, z, w).
    """
    check_shape("quaternions", quaternions, ("...", 4))
    return torch.cat([quaternions[..., 1:], quaternions[..., :1]], dim=-1)


def quaternion_normalize(quaternions: torch.Tensor) -> torch.Tensor:
    """Scale quaternions to unit norm, ``(..., 4) -> (..., 4)``; a zero quaternion stays zero."""
    check_shape("quaternions", quaternions, ("...", 4))
    return quaternions / clamped_norm(quaternions, eps_for(quaternions.dtype))


def quaternion_standardize(quaternions: torch.Tensor) -> torch.Tensor:
    """Pick the representative with ``w >= 0`` of each ``q ~ -q`` pair, ``(..., 4) -> (..., 4)``."""
    check_shape("quaternions", quaternions, ("...", 4))
    return torch.where(quaternions[..., :1] < 0, -quaternions, quaternions)


def quaternion_conjugate(quaternions: torch.Tensor) -> torch.Tensor:
    """Conjugate (w, -x, -y, -z): the inverse of a unit quaternion, ``(..., 4) -> (..., 4)``."""
    check_shape("quaternions", quaternions, ("...", 4))
    sign = quaternions.new_tensor([1.0, -1.0, -1.0, -1.0])
    return quaternions * sign


def quaternion_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a * b`` (apply ``b`` first, then ``a``).

    Args:
        a: ``(..., 4)`` wxyz.
        b: ``(..., 4)`` wxyz, broadcastable with ``a``.

    Returns:
        ``(..., 4)`` wxyz.
    """
    check_shape("a", a, ("...", 4))
    check_shape("b", b, ("...", 4))
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def quaternion_apply(quaternions: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Rotate points by unit quaternions: ``p' = q p q*``.

    Args:
        quaternions: ``(..., 4)`` wxyz, unit norm.
        points: ``(..., 3)``, broadcastable with ``quaternions[..., 1:]``.

    Returns:
        ``(..., 3)``.
    """
    check_shape("quaternions", quaternions, ("...", 4))
    check_shape("points", points, ("...", 3))
    batch = broadcast_shapes(quaternions.shape[:-1], points.shape[:-1])
    w = quaternions[..., :1].expand(batch + (1,))
    u = quaternions[..., 1:].expand(batch + (3,))
    points = points.expand(batch + (3,))
    # p' = p + 2w (u x p) + 2 u x (u x p), no quaternion products needed.
    uxp = torch.linalg.cross(u, points)
    return points + 2.0 * (w * uxp + torch.linalg.cross(u, uxp))


def quaternion_to_matrix(quaternions: torch.Tensor) -> torch.Tensor:
    """Rotation matrices of quaternions, ``(..., 4) -> (..., 3, 3)``.

    Quaternions are normalised first, so any non-zero quaternion gives a rotation.
    """
    check_shape("quaternions", quaternions, ("...", 4))
    check_float("quaternions", quaternions)
    w, x, y, z = quaternion_normalize(quaternions).unbind(-1)
    two = 2.0
    rows = [
        1 - two * (y * y + z * z),
        two * (x * y - w * z),
        two * (x * z + w * y),
        two * (x * y + w * z),
        1 - two * (x * x + z * z),
        two * (y * z - w * x),
        two * (x * z - w * y),
        two * (y * z + w * x),
        1 - two * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(quaternions.shape[:-1] + (3, 3))


def matrix_to_quaternion(matrices: torch.Tensor) -> torch.Tensor:
    """Unit quaternions (``w >= 0``) of rotation matrices, ``(..., 3, 3) -> (..., 4)``.

    Uses the largest-pivot branch (largest of trace, R00, R11, R22), which is accurate at every
    angle including pi. Gradients are finite everywhere.
    """
    check_shape("matrices", matrices, ("...", 3, 3))
    check_float("matrices", matrices)
    m = matrices
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # 4w^2, 4x^2, 4y^2, 4z^2 up to a common factor.
    pivots = torch.stack(
        [
            1 + m00 + m11 + m22,
            1 + m00 - m11 - m22,
            1 - m00 + m11 - m22,
            1 - m00 - m11 + m22,
        ],
        dim=-1,
    )
    candidates = torch.stack(
        [
            torch.stack([pivots[..., 0], m21 - m12, m02 - m20, m10 - m01], dim=-1),
            torch.stack([m21 - m12, pivots[..., 1], m10 + m01, m02 + m20], dim=-1),
            torch.stack([m02 - m20, m10 + m01, pivots[..., 2], m21 + m12], dim=-1),
            torch.stack([m10 - m01, m20 + m02, m12 + m21, pivots[..., 3]], dim=-1),
        ],
        dim=-2,
    )  # (..., 4 candidates, 4 components)
    # Each candidate is q * 4 q_i; divide by 2 sqrt(pivot) with a safe denominator.
    denominators = 2.0 * pivots.clamp_min(0.1).sqrt()
    candidates = candidates / denominators.unsqueeze(-1)
    best = pivots.argmax(dim=-1, keepdim=True)
    index = best.unsqueeze(-1).expand(best.shape + (4,))
    quaternion = candidates.gather(-2, index).squeeze(-2)
    return quaternion_standardize(quaternion_normalize(quaternion))


def axis_angle_to_quaternion(axis_angle: torch.Tensor) -> torch.Tensor:
    """Unit quaternions of axis-angle vectors, ``(..., 3) -> (..., 4)`` (the SO(3) exponential).

    Exact at angle 0 with a finite gradient (Taylor branch below a per-dtype threshold).
    """
    check_shape("axis_angle", axis_angle, ("...", 3))
    check_float("axis_angle", axis_angle)
    theta2 = (axis_angle * axis_angle).sum(-1, keepdim=True)
    threshold = eps_for(axis_angle.dtype, "small_angle")
    small = theta2 < threshold * threshold
    theta = torch.where(small, torch.ones_like(theta2), theta2).sqrt()
    half = 0.5 * theta
    # sin(theta/2)/theta and cos(theta/2) with their series near 0.
    k = torch.where(small, 0.5 - theta2 / 48.0 + theta2 * theta2 / 3840.0, half.sin() / theta)
    w = torch.where(small, 1.0 - theta2 / 8.0 + theta2 * theta2 / 384.0, half.cos())
    return torch.cat([w, k * axis_angle], dim=-1)


def quaternion_to_axis_angle(quaternions: torch.Tensor) -> torch.Tensor:
    """Axis-angle vectors (angle in [0, pi]) of quaternions, ``(..., 4) -> (..., 3)``: SO(3) log.

    The quaternion is first put on the ``w >= 0`` hemisphere; the angle comes from
    ``2 atan2(|u|, w)``, so there is no division by ``sin`` at pi and a series at 0.
    """
    check_shape("quaternions", quaternions, ("...", 4))
    check_float("quaternions", quaternions)
    q = quaternion_standardize(quaternions)
    w = q[..., :1]
    u = q[..., 1:]
    n2 = (u * u).sum(-1, keepdim=True)
    threshold = eps_for(q.dtype, "small_angle")
    # |u| small against w: series of 2 atan(n/w)/n.
    small = n2 < (threshold * threshold) * (w * w)
    n = torch.where(small, torch.ones_like(n2), n2).sqrt()
    w_safe = torch.where(small, w, torch.ones_like(w))
    ratio2 = n2 / (w_safe * w_safe)
    series = (2.0 / w_safe) * (1.0 - ratio2 / 3.0 + ratio2 * ratio2 * (0.2 - ratio2 / 7.0))
    scale = torch.where(small, series, 2.0 * torch.atan2(n, w) / n)
    return scale * u


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rotation matrices of axis-angle vectors, ``(..., 3) -> (..., 3, 3)``."""
    return quaternion_to_matrix(axis_angle_to_quaternion(axis_angle))


def matrix_to_axis_angle(matrices: torch.Tensor) -> torch.Tensor:
    """Axis-angle vectors (angle in [0, pi]) of rotation matrices, ``(..., 3, 3) -> (..., 3)``."""
    return quaternion_to_axis_angle(matrix_to_quaternion(matrices))


def quaternion_slerp(q0: torch.Tensor, q1: torch.Tensor, t: torch.Tensor | float) -> torch.Tensor:
    """Spherical linear interpolation on the short arc.

    ``q1`` is negated where ``q0 . q1 < 0``; nearly equal quaternions fall back to normalised lerp.

    Args:
        q0: ``(..., 4)`` wxyz, unit.
        q1: ``(..., 4)`` wxyz, unit, broadcastable with ``q0``.
        t: ``(...)`` interpolation parameters (0 gives ``q0``, 1 gives ``q1``), or a float.

    Returns:
        ``(..., 4)`` unit quaternions.
    """
    check_shape("q0", q0, ("...", 4))
    check_shape("q1", q1, ("...", 4))
    t = torch.as_tensor(t, dtype=q0.dtype, device=q0.device).unsqueeze(-1)
    dot = (q0 * q1).sum(-1, keepdim=True)
    q1 = torch.where(dot < 0, -q1, q1)
    dot = dot.abs().clamp(max=1.0)
    near = dot > 1.0 - 1e-4 if q0.dtype != torch.float64 else dot > 1.0 - 1e-8
    angle = torch.acos(torch.where(near, torch.zeros_like(dot), dot))
    sin_angle = torch.where(near, torch.ones_like(angle), angle.sin())
    c0 = torch.where(near, 1.0 - t, torch.sin((1.0 - t) * angle) / sin_angle)
    c1 = torch.where(near, t, torch.sin(t * angle) / sin_angle)
    return quaternion_normalize(c0 * q0 + c1 * q1)


def polar_decomposition(
    matrices: torch.Tensor, iterations: int = 12
) -> tuple[torch.Tensor, torch.Tensor]:
    """Split 3x3 matrices into a rotation and a symmetric stretch, ``M = R S``.

    Scaled Newton iteration of Higham (``X <- (g X + X^-T / g) / 2``), which converges
    quadratically and, unlike an SVD, has finite gradients at repeated singular values (the
    identity, uniform scale). Where ``det M < 0`` the orthogonal factor is a reflection; it is
    negated so ``R`` is a proper rotation and ``S = R^T M`` is then negative definite.

    Args:
        matrices: ``(..., 3, 3)``; singular ones (``|det| <= eps |M|^3``) get some rotation
            (that of ``M + sqrt(eps) |M| I``), finite, instead of an error.
        iterations: Newton steps; 12 reach float64 precision for condition numbers up to 1e6.

    Returns:
        ``(R, S)``, both ``(..., 3, 3)``: ``R`` orthonormal with ``det R = 1``, ``S`` symmetric.
    """
    check_shape("matrices", matrices, ("...", 3, 3))
    check_float("matrices", matrices)
    det = torch.linalg.det(matrices)
    sign = torch.sign(det)
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)[..., None, None]
    x = matrices * sign
    # A singular matrix (a bone scaled to zero) has no inverse and no unique polar factor: iterate
    # on x + delta I (delta = sqrt(eps) |M|) instead, which yields a rotation (the identity for
    # M = 0) with R S = M to O(delta), never an error.
    finfo = torch.finfo(x.dtype)
    size = torch.linalg.matrix_norm(x)[..., None, None]
    singular = det.abs()[..., None, None] <= finfo.eps * size**3
    eye = torch.eye(3, dtype=x.dtype, device=x.device)
    x = torch.where(singular, x + (finfo.eps**0.5 * size + eps_for(x.dtype)) * eye, x)
    for _ in range(iterations):
        x_inv_t = torch.linalg.inv(x).transpose(-1, -2)
        # Frobenius-norm scaling speeds up the first steps; it tends to 1 as X becomes orthogonal.
        gamma = (torch.linalg.matrix_norm(x_inv_t) / torch.linalg.matrix_norm(x)).sqrt()[
            ..., None, None
        ]
        x = 0.5 * (gamma * x + x_inv_t / gamma)
    rotation = x
    stretch = rotation.transpose(-1, -2) @ matrices
    stretch = 0.5 * (stretch + stretch.transpose(-1, -2))
    return rotation, stretch
