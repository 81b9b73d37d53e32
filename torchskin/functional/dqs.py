"""Dual quaternion skinning (Kavan et al. 2007, 2008), with non-rigid bones and the LBS/DQS mix.

Per bone ``j`` with rigid part ``x -> R_j x + t_j`` and rotation quaternion ``q_j``, the unit dual
quaternion is ``q^_j = q_j + eps (1/2)(0, t_j) q_j``. Per vertex ``v`` with weights ``w_j``:

1. pick a pivot quaternion ``p`` (see ``pivot`` below) and signs ``s_j = +1`` if
   ``p . q_j >= 0``, else ``-1`` (``q`` and ``-q`` are the same rotation);
2. blend ``b = sum_j s_j w_j q^_j = (b0, be)``;
3. with ``b0 = (a0, d0)`` and ``be = (ae, de)`` divided by ``|b0|`` (clamped at a per-dtype
   eps), ``v' = v + 2 d0 x (d0 x v + a0 v) + 2 (a0 de - ae d0 + d0 x de)``.

The result does not depend on the weights' scale (``b`` is normalised), so weights need not sum
to one. **Degenerate blends**: with the ``max_weight`` pivot ``|b0| >= max_j w_j``, so ``|b0|``
only vanishes when all of a vertex's weights are zero (padding rows); then the numerator is zero
too and the vertex stays at its **rest position** (finite values and gradients, no NaN).

**Pivots** (antipodality), all per vertex:

- ``"max_weight"`` (default): the influence with the largest weight, ties to the lowest joint
  index, so the result does not depend on the order of the influences;
- ``"first"``: the first influence with a non-zero weight in storage order (Kavan's ``dqs.cg``);
- ``"running"``: each influence is flipped against the running sum of the ones before it, in
  storage order (libigl since PR #2390, Blender's ``add_weighted_dq_dq``); order-dependent.

They agree whenever all of a vertex's rotations lie within 90 degrees of each other (every
pairwise ``q_i . q_j`` keeps its sign) and can differ once influences are more than 180 degrees
apart.

**Non-rigid bones.** A bone's 3x3 block ``A_j`` may be a rotation, a uniform scale times a
rotation, or general (non-uniform scale, shear, ``det < 0``); :func:`classify_transforms` tells
which. A non-rigid matrix is never converted to a dual quaternion: each bone's rotation ``R_j``
is extracted first, and the non-rigid remainder is handled by one of two rules:

- ``"blender"`` (default): per vertex, bone ``j`` becomes the rigid motion with rotation ``R_j``
  that carries ``v`` to ``M_j v``: translation ``t'_j(v) = M_j v - R_j v``; then plain DQS over
  these per-vertex rigid bones. This is the rule that reproduces Blender's Preserve Volume with
  scaled bones (direct-skinning notes, section 6). ``R_j`` is, as in Blender, the
  orthonormalisation of ``A_j B_j`` that keeps its Y column (the bone axis), times ``B_j^T``,
  where ``B_j`` is the bone's rest frame (``bind_matrices``, Blender's ``bone.matrix_local``).
  Without ``bind_matrices`` it is the polar rotation of ``A_j``; the two are equal whenever the
  bone is scaled along its own axes (``A_j B_j`` has orthogonal columns, no inherited shear),
  because then ``A_j = (R_j) (B_j diag(s) B_j^T)`` is already a polar decomposition.
- ``"two_phase"`` (Kavan et al. 2008): ``A_j = R_j S_j`` by polar decomposition; phase 1 blends
  the stretches linearly in bind space, ``v_s = sum_j w_j S_j v``; phase 2 is DQS of the rigid
  parts ``(R_j, t_j)`` applied to ``v_s``. Bones that are pure scales give LBS of the scales.

Both rules give plain DQS for rigid bones, reproduce one bone exactly (one-hot weights), and
apply a uniform scale ``s`` shared by a vertex's influences exactly: the result is ``s`` times the
DQS of the rigid parts with translations ``t_j / s`` (the dual quaternion blend is linear in the
translations, so ``s - 1`` times ``R_j v`` blends to exactly ``(s - 1) R_b v``).

**Routes.** On CPU, without gradients, with unbatched rest data and the ``blender`` rule, the
fused kernel of :mod:`torchskin._kernels` does the blend and the position formula per vertex
(the bone terms above are still formed here, once per pose and bone). Otherwise, with
unbatched rest data (``verts (V, 3)``, weights ``(V, K)``) and a pose-independent
pivot (``max_weight``, ``first``), the blend is two CSR products: the sign of ``q_j`` only depends
on the pair (pivot joint, joint), so each pair's signed terms are formed once per pose (every
pair while ``J^2 B`` is small, else only the pairs in use) and pose-independent CSR matrices with
values ``w`` (real part) and ``w [v; 1]`` (dual part) gather them; per-influence dual
quaternions are never materialised. Otherwise (batched rest data, ``running``) each vertex
gathers its influences' terms. Dense weights go through the same code with ``K = J``.

References:
    Kavan, Collins, Zara, O'Sullivan 2007. Skinning with dual quaternions. I3D.
    Kavan, Collins, Zara, O'Sullivan 2008. Geometric skinning with approximate dual quaternion
    blending. ACM TOG 27(4).
"""

from __future__ import annotations

import torch

from .. import _kernels, _precision
from .._chunks import run_in_pose_chunks
from .._utils import (
    broadcast_shapes,
    check_finite,
    check_same_float,
    check_shape,
    checks_enabled,
    drop_broadcast_dims,
    eps_for,
)
from ..errors import TorchskinError, ValueCheckError
from ._sparse import row_sparse_matmul
from .dual_quaternion import translation_to_dual_part
from .lbs import linear_blend_skinning
from .rotation import matrix_to_quaternion, polar_decomposition
from .weights import check_skinning_inputs

__all__ = [
    "PIVOTS",
    "NONRIGID_RULES",
    "RIGID",
    "SIMILARITY",
    "GENERAL",
    "classify_transforms",
    "dual_quaternion_skinning",
    "blended_skinning",
]

PIVOTS = ("max_weight", "first", "running")
NONRIGID_RULES = ("blender", "two_phase")

# Codes of :func:`classify_transforms`.
RIGID, SIMILARITY, GENERAL = 0, 1, 2

# Relative tolerances of :func:`classify_transforms` (float32 data stored in glTF files carries
# about 1e-5 of anisotropy, e.g. RobotExpressive's 100x armature).
_CLASSIFY_TOL = {torch.float64: 1e-9, torch.float32: 1e-4}


def _check_option(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        listed = ", ".join(repr(c) for c in choices)
        raise TorchskinError(f"unknown {name} {value!r}; choose from {listed}")


def classify_transforms(transforms: torch.Tensor, tol: float | None = None) -> torch.Tensor:
    """Which kind of bone each transform is, with tensor ops only (no host sync).

    With ``A`` the 3x3 block, ``G = A^T A`` and ``s^2 = trace(G)/3``: :data:`SIMILARITY` (1, a
    uniform scale times a rotation) when ``|G - s^2 I| <= tol s^2`` and ``det A > 0``;
    :data:`RIGID` (0) when moreover ``|s^2 - 1| <= tol``; otherwise :data:`GENERAL` (2:
    non-uniform scale, shear or ``det A <= 0``).

    Args:
        transforms: ``(..., 4, 4)``.
        tol: relative tolerance; default 1e-4 for float32 (and lower precisions), 1e-9 for
            float64.

    Returns:
        ``(...)`` int64 codes.
    """
    check_shape("transforms", transforms, ("...", 4, 4))
    if tol is None:
        tol = _CLASSIFY_TOL.get(transforms.dtype, 1e-4)
    a = transforms[..., :3, :3]
    gram = a.transpose(-1, -2) @ a
    s2 = gram.diagonal(dim1=-2, dim2=-1).sum(-1) / 3.0
    eye = torch.eye(3, dtype=a.dtype, device=a.device)
    off = (gram - s2[..., None, None] * eye).abs().amax((-1, -2))
    similar = (off <= tol * s2) & (torch.linalg.det(a) > 0)
    rigid = similar & ((s2 - 1.0).abs() <= tol)
    kind = torch.full(s2.shape, GENERAL, dtype=torch.long, device=a.device)
    kind = torch.where(similar, torch.full_like(kind, SIMILARITY), kind)
    return torch.where(rigid, torch.full_like(kind, RIGID), kind)


# --------------------------------------------------------------------------- per-bone terms


def _keep_y_rotation(linear: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
    """Blender's orthonormalisation of ``A B`` keeping its Y column, mapped back: ``A^ B^T``."""
    a = linear @ frames
    y = a[..., :, 1]
    y = y / torch.linalg.vector_norm(y, dim=-1, keepdim=True).clamp_min(eps_for(a.dtype))
    z = torch.linalg.cross(a[..., :, 0], y)
    z = z / torch.linalg.vector_norm(z, dim=-1, keepdim=True).clamp_min(eps_for(a.dtype))
    x = torch.linalg.cross(y, z)
    return torch.stack([x, y, z], dim=-1) @ frames.transpose(-1, -2)


def _vector_right_product(q: torch.Tensor) -> torch.Tensor:
    """``P(q)`` with ``(0, x) q = P(q) x``, ``(..., 4) -> (..., 4, 3)``."""
    w, x, y, z = q.unbind(-1)
    rows = [-x, -y, -z, w, z, -y, -z, w, x, y, -x, w]
    return torch.stack(rows, dim=-1).reshape(q.shape[:-1] + (4, 3))


def _bone_terms(
    transforms: torch.Tensor, nonrigid: str, bind_matrices: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Per bone: real part ``(..., J, 4)``, signed dual terms ``(..., J, 4 or 16)``, stretch.

    ``blender``: the dual term is the 4x4 ``G_j`` with ``G_j [v; 1] = (1/2)(0, t'_j(v)) q_j``,
    i.e. ``G_j = (1/2) P(q_j) [A_j - R_j | t_j]``. ``two_phase``: the dual part of ``(R_j, t_j)``
    and the stretch ``S_j`` (``(..., J, 9)``, blended without signs).
    """
    linear = transforms[..., :3, :3]
    translation = transforms[..., :3, 3]
    if nonrigid == "two_phase":
        rotation, stretch = polar_decomposition(linear)
        real = matrix_to_quaternion(rotation)
        dual = translation_to_dual_part(real, translation)
        return real, dual, stretch.reshape(stretch.shape[:-2] + (9,))
    if bind_matrices is None:
        rotation = polar_decomposition(linear)[0]
    else:
        frames = polar_decomposition(bind_matrices[..., :3, :3])[0]
        rotation = _keep_y_rotation(linear, frames)
    real = matrix_to_quaternion(rotation)
    residual = torch.cat([linear - rotation, translation.unsqueeze(-1)], dim=-1)  # (..., 3, 4)
    g = 0.5 * (_vector_right_product(real) @ residual)  # (..., J, 4, 4)
    return real, g.reshape(g.shape[:-2] + (16,)), None


class _BoneTerms(torch.autograd.Function):
    """The ``blender`` bone terms (:func:`_bone_terms`, no bind frames) computed in C, with their
    analytic backward in C (``dqs_bone_terms_backward``; autograd of the PyTorch formula runs
    back through 12 unrolled Newton steps instead).

    With ``A = R S`` (``R = polar(A)``, after the reflection sign ``s`` and the singular shift of
    the C code), a perturbation ``dA`` turns ``R`` by ``dR = R [w]x`` where
    ``(tr(S) I - S) w = unskew(R^T dA)`` (``S W + W S`` for skew ``W``); the quaternion moves by
    ``dq = q (0, w) / 2``. So ``g_A = s R [y]x`` with ``y = (tr(S) I - S)^-1 g_w``, and
    ``g_w = unskew(R^T g_R) + vec(conj(q) g_q) / 2``; ``G = P(q) [A - R | t] / 2`` adds its own
    terms to ``g_q``, ``g_R`` and ``g_A``, ``g_t``."""

    @staticmethod
    def forward(ctx, transforms):  # noqa: ANN001, ANN205
        real, dual, rigid = _kernels.dqs_bone_terms(transforms)
        ctx.save_for_backward(transforms, real)
        rigid = torch.tensor(rigid)
        ctx.mark_non_differentiable(rigid)
        return real, dual, rigid

    @staticmethod
    def backward(ctx, grad_real, grad_dual, _grad_rigid):  # noqa: ANN001, ANN205
        transforms, real = ctx.saved_tensors
        if torch.is_grad_enabled():  # create_graph=True: the PyTorch formula, signs aligned
            with torch.no_grad():  # the C quaternions' signs against the formula's
                dot = (_bone_terms(transforms, "blender", None)[0] * real).sum(-1, keepdim=True)
                sign = torch.where(dot < 0, -1.0, 1.0).to(real.dtype)

            def formula(t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
                r, d = _bone_terms(t, "blender", None)[:2]
                return r * sign, d * sign

            grads = (grad_real, grad_dual)
            return _kernels.formula_backward(ctx, formula, (transforms,), grads, 0)[0]
        return _kernels.dqs_bone_terms_backward(transforms, real, grad_real, grad_dual)


# --------------------------------------------------------------------------- pivots


def _pivot_joints(weights: torch.Tensor, indices: torch.Tensor, pivot: str) -> torch.Tensor:
    """The pivot joint of each vertex, ``(..., V)`` long (``max_weight`` or ``first``)."""
    idx = indices.expand(weights.shape)
    if pivot == "max_weight":
        top = weights.amax(-1, keepdim=True)
        return idx.masked_fill(weights != top, torch.iinfo(idx.dtype).max).min(-1).values
    slot = (weights != 0).to(torch.uint8).argmax(-1, keepdim=True)  # first non-zero, else 0
    return idx.gather(-1, slot).squeeze(-1)


def _running_signs(quaternions: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Signs against the running sum in storage order, ``(..., V, K)`` (a loop over ``K``)."""
    total = torch.zeros_like(quaternions[..., 0, :])
    signs = []
    for k in range(quaternions.shape[-2]):
        q = quaternions[..., k, :]
        sign = torch.where((total * q).sum(-1) < 0, -1.0, 1.0).to(q.dtype)
        total = total + (sign * weights[..., k]).unsqueeze(-1) * q
        signs.append(sign)
    return torch.stack(signs, dim=-1)


# --------------------------------------------------------------------------- sparse product


def _csr_product(values: torch.Tensor, columns: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """``(V, n)`` values at ``(V, n)`` columns times ``rhs (N, C, B)``, giving ``(V, C, B)``."""
    rows, channels, poses = rhs.shape
    out = row_sparse_matmul(values, columns, rhs.reshape(rows, channels * poses))
    return out.reshape(values.shape[0], channels, poses)


def _spread(
    values: torch.Tensor, columns: torch.Tensor, width: int, factors: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Values ``w_k f_c`` at columns ``width * col_k + c``: ``(V, K) -> (V, K * width)``."""
    count = values.shape[0]
    spread = (values[:, :, None] * factors[:, None, :width]).reshape(count, -1)
    offsets = torch.arange(width, device=columns.device)
    return spread, (width * columns[:, :, None] + offsets).reshape(count, -1)


def _channels_first(x: torch.Tensor) -> torch.Tensor:
    """``(B, N, C) -> (N, C, B)``."""
    return x.permute(1, 2, 0)


# Up to this many (pair, pose) rows the sparse route forms the terms of every (pivot, joint) pair;
# beyond it only the pairs in use (a sort of the V x K pair ids per call).
_PAIR_TABLE_LIMIT = 1 << 17


def _blend_sparse(
    verts: torch.Tensor,
    weights: torch.Tensor,
    indices: torch.Tensor,
    terms: tuple[torch.Tensor, torch.Tensor, torch.Tensor | None],
    nonrigid: str,
    pivot: str,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Blended real and dual parts and the points they act on, each ``(V, 4 or 3, B)``.

    Bone terms are ``(B, J, ...)``. The signs only depend on (pivot joint, joint), so each used
    pair's signed terms are formed once per pose; CSR products with the pose-independent weights
    (times ``[v; 1]`` where the dual part depends on the vertex) do the blending.
    """
    real, signed, stretch = terms
    poses, joints = real.shape[:2]
    pivots = _pivot_joints(weights, indices, pivot)  # (V,)
    keys = pivots[:, None] * joints + indices  # (V, K) pair ids
    if joints * joints * poses <= _PAIR_TABLE_LIMIT:  # a shape test: every pair, no sort
        pairs, inverse = torch.arange(joints * joints, device=keys.device), keys
    else:  # only the pairs in use (typically a few per joint)
        pairs, inverse = torch.unique(keys, return_inverse=True)
    pair_pivot, pair_joint = pairs // joints, pairs % joints
    # index_select, not x[:, idx]: its backward is a deterministic index_add (advanced indexing
    # accumulates with atomics across threads, so gradients would vary in the last bits).
    pivot_q, joint_q = real.index_select(1, pair_pivot), real.index_select(1, pair_joint)
    dots = (pivot_q * joint_q).sum(-1, keepdim=True)  # (B, P, 1)
    signs = torch.where(dots < 0, -1.0, 1.0).to(real.dtype)
    homogeneous = torch.cat([verts, torch.ones_like(verts[:, :1])], dim=-1)  # (V, 4)
    if nonrigid == "two_phase":
        rigid = torch.cat([real, signed], dim=-1).index_select(1, pair_joint) * signs  # (B, P, 8)
        blend = _csr_product(weights, inverse, _channels_first(rigid))
        # Phase 1: v_s = sum_k w_k S_k v, unsigned, columns (joint, c).
        values, columns = _spread(weights, indices, 3, homogeneous)
        rhs = stretch.reshape(poses, joints, 3, 3).permute(1, 3, 2, 0)  # (J, c, r, B)
        points = _csr_product(values, columns, rhs.reshape(joints * 3, 3, poses))
        return blend[:, :4], blend[:, 4:], points
    q = _channels_first(joint_q * signs)  # (P, 4, B)
    blend_real = _csr_product(weights, inverse, q)
    # Dual part G [v; 1]: columns (pair, c) with values w_k vbar_c.
    g = signed.reshape(poses, joints, 4, 4).index_select(1, pair_joint) * signs.unsqueeze(-1)
    rhs = g.permute(1, 3, 2, 0).reshape(pairs.shape[0] * 4, 4, poses)  # (P c, r, B)
    values, columns = _spread(weights, inverse, 4, homogeneous)
    blend_dual = _csr_product(values, columns, rhs)
    return blend_real, blend_dual, verts.unsqueeze(-1)


def _blend_gather(
    verts: torch.Tensor,
    weights: torch.Tensor,
    indices: torch.Tensor,
    terms: tuple[torch.Tensor, torch.Tensor, torch.Tensor | None],
    nonrigid: str,
    pivot: str,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(..., V, 4 or 3)`` blended real and dual parts and points, gathering each influence."""
    real, signed, stretch = terms
    q = real[..., indices, :]  # (..., V, K, 4)
    if pivot == "running":
        batch = broadcast_shapes(q.shape[:-1], weights.shape)
        signs = _running_signs(q.expand(batch + (4,)), weights.expand(batch))
    else:
        p = _gather_joint(real, _pivot_joints(weights, indices, pivot))  # (..., V, 4)
        signs = torch.where((q * p.unsqueeze(-2)).sum(-1) < 0, -1.0, 1.0).to(q.dtype)
    signed_w = (weights * signs).unsqueeze(-1)
    blend_real = (signed_w * q).sum(-2)
    blend_dual = (signed_w * signed[..., indices, :]).sum(-2)
    homogeneous = torch.cat([verts, torch.ones_like(verts[..., :1])], dim=-1)
    if nonrigid == "two_phase":
        s = (weights.unsqueeze(-1) * stretch[..., indices, :]).sum(-2)
        points = (s.unflatten(-1, (3, 3)) * verts.unsqueeze(-2)).sum(-1)
        return blend_real, blend_dual, points
    g = blend_dual.unflatten(-1, (4, 4))
    return blend_real, (g * homogeneous.unsqueeze(-2)).sum(-1), verts


def _gather_joint(values: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
    """``values[..., joints[..., v], :]`` for per-vertex joints, broadcasting batch dims."""
    batch = broadcast_shapes(values.shape[:-2], joints.shape[:-1])
    values = values.expand(batch + values.shape[-2:])
    joints = joints.expand(batch + joints.shape[-1:])
    index = joints.unsqueeze(-1).expand(joints.shape + (values.shape[-1],))
    return torch.gather(values, -2, index)


# --------------------------------------------------------------------------- positions


def _positions(
    real: torch.Tensor,
    dual: torch.Tensor,
    points: torch.Tensor,
    dim: int,
    out_dim: int | None = None,
) -> torch.Tensor:
    """The closed form ``p + (2/|b0|^2)(d0 x (d0 x p + a0 p + de) + a0 de - ae d0)``.

    (``d0 x (d0 x p + a0 p) + d0 x de`` folded into one cross product.) Components are taken
    along ``dim`` and written out, which keeps the work to about 40 elementwise operations.
    """
    a0, dx, dy, dz = real.unbind(dim)
    ae, ex, ey, ez = dual.unbind(dim)
    px, py, pz = points.unbind(dim)
    norm2 = a0 * a0
    for c in (dx, dy, dz):
        norm2 = norm2.addcmul(c, c)
    scale = 2.0 / norm2.clamp_min(eps_for(real.dtype))

    def fma3(a: torch.Tensor, b: torch.Tensor, c: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        """``a b - c d``, in two passes."""
        return (a * b).addcmul_(c, d, value=-1.0)

    # u = d0 x p + a0 p + de, then o = d0 x u + a0 de - ae d0 (in-place on fresh tensors only).
    ux = fma3(dy, pz, dz, py).addcmul_(a0, px).add_(ex)
    uy = fma3(dz, px, dx, pz).addcmul_(a0, py).add_(ey)
    uz = fma3(dx, py, dy, px).addcmul_(a0, pz).add_(ez)
    ox = fma3(dy, uz, dz, uy).addcmul_(a0, ex).addcmul_(ae, dx, value=-1.0)
    oy = fma3(dz, ux, dx, uz).addcmul_(a0, ey).addcmul_(ae, dy, value=-1.0)
    oz = fma3(dx, uy, dy, ux).addcmul_(a0, ez).addcmul_(ae, dz, value=-1.0)
    out = [px + scale * ox, py + scale * oy, pz + scale * oz]
    return torch.stack(out, dim=dim if out_dim is None else out_dim)


# --------------------------------------------------------------------------- public API


def _validate(
    verts: torch.Tensor,
    weights: torch.Tensor,
    transforms: torch.Tensor,
    indices: torch.Tensor | None,
    pivot: str,
    nonrigid: str,
    bind_matrices: torch.Tensor | None,
) -> int:
    _check_option("pivot", pivot, PIVOTS)
    _check_option("non-rigid rule", nonrigid, NONRIGID_RULES)
    joints = check_skinning_inputs(verts, weights, transforms, indices)
    if bind_matrices is not None:
        check_shape("bind_matrices", bind_matrices, ("...", joints, 4, 4))
        check_same_float(transforms=transforms, bind_matrices=bind_matrices)
    if checks_enabled():
        check_finite("transforms", transforms)
        check_finite("verts", verts)
        if bind_matrices is not None:
            check_finite("bind_matrices", bind_matrices)
    return joints


def _kernel_mode(
    verts: torch.Tensor,
    weights: torch.Tensor,
    transforms: torch.Tensor,
    nonrigid: str,
    bind_matrices: torch.Tensor | None,
) -> str | None:
    """Which fused path replaces the blend on the CPU: ``"inference"`` (no gradient wanted),
    ``"autograd"`` (the bone terms, the blend and both backwards in C; bind frames' bone terms
    in PyTorch) or None (the PyTorch path)."""
    if verts.dim() != 2 or weights.dim() != 2 or nonrigid != "blender":
        return None
    if bind_matrices is not None and bind_matrices.dim() != 3:
        return None  # per-pose bind frames: the PyTorch path broadcasts them
    inputs = (verts, weights, transforms) + (() if bind_matrices is None else (bind_matrices,))
    if not _kernels.available(*inputs):
        return None
    return "autograd" if _kernels.wants_grad(*inputs) else "inference"


def fused_with_gradients(
    verts: torch.Tensor,
    weights: torch.Tensor,
    indices: torch.Tensor,
    transforms: torch.Tensor,
    pivot: str,
    pivots: torch.Tensor | None,
    bind_matrices: torch.Tensor | None = None,
) -> torch.Tensor:
    """DQS with the ``blender`` rule where gradients are wanted: the bone terms, the blend and
    both backwards in C (bind frames' bone terms in PyTorch), a double backward through the
    PyTorch formulas. ``verts (V, 3)``, ``weights``/``indices (V, K)``, ``transforms (B, J, 4,
    4)``, ``pivots`` from :func:`_pivot_joints` (None for ``pivot="running"``); ``(B, V, 3)``.
    Callers check the inputs and :func:`_kernels.available` first."""
    rigid = False
    if bind_matrices is None:
        real, dual, rigid = _BoneTerms.apply(transforms)
        rigid = bool(rigid)
    else:  # the y-keeping rotation: the PyTorch formula and its autograd
        real, dual = _bone_terms(transforms, "blender", bind_matrices)[:2]
    shape = transforms.shape[:2]
    real, dual = real.expand(shape + (4,)), dual.expand(shape + (16,))

    def formula(v, w, r, d):  # noqa: ANN001, ANN202 - the PyTorch blend, for double backward
        return _positions(*_blend_gather(v, w, indices, (r, d, None), "blender", pivot), dim=-1)

    eps = eps_for(verts.dtype)
    return _kernels.dqs_blend(verts, weights, indices, pivots, real, dual, eps, rigid, formula)


def dual_quaternion_skinning(
    verts: torch.Tensor,
    weights: torch.Tensor,
    transforms: torch.Tensor,
    indices: torch.Tensor | None = None,
    pivot: str = "max_weight",
    nonrigid: str = "blender",
    bind_matrices: torch.Tensor | None = None,
) -> torch.Tensor:
    """Dual quaternion skinning of rest vertices, with non-rigid bones (see the module notes).

    Args:
        verts: rest vertices, ``(..., V, 3)``.
        weights: ``(..., V, J)`` dense, or ``(..., V, K)`` values of the sparse form. They need
            not sum to one (the blend is normalised); a vertex with all weights zero stays at its
            rest position.
        transforms: skinning transforms ``T_j = G_j B_j^-1``, ``(..., J, 4, 4)``; rigid, or with
            scale/shear handled by ``nonrigid``.
        indices: ``(V, K)`` joint indices for sparse weights; ``None`` for dense.
        pivot: antipodality rule, ``"max_weight"`` (default), ``"first"`` or ``"running"``.
        nonrigid: rule for non-rigid bones, ``"blender"`` (default) or ``"two_phase"``; both
            give plain DQS for rigid bones.
        bind_matrices: optional ``(..., J, 4, 4)`` bone rest frames (Blender's
            ``bone.matrix_local``, Y along the bone); only the ``"blender"`` rule reads them (their
            rotation). ``None`` uses the polar rotation of each bone.

    Returns:
        Posed vertices, ``(..., V, 3)``, batch dims broadcast over all inputs.

    Raises:
        ShapeError, DTypeError, WeightsError: on inconsistent inputs.
        TorchskinError: on an unknown ``pivot`` or ``nonrigid`` name.
        ValueCheckError: with checks enabled, on non-finite transforms or vertices.

    Example:
        >>> import torch
        >>> from torchskin.functional.dqs import dual_quaternion_skinning
        >>> verts = torch.zeros(5, 3)
        >>> weights = torch.full((5, 2), 0.5)
        >>> transforms = torch.eye(4).expand(7, 2, 4, 4)
        >>> dual_quaternion_skinning(verts, weights, transforms).shape
        torch.Size([7, 5, 3])
    """
    if _precision.needs_upcast(verts, weights, transforms):  # float16/bfloat16: float32 inside
        args = (verts, weights, transforms, indices, pivot, nonrigid, bind_matrices)
        return _precision.run_upcast(dual_quaternion_skinning, *args, agree=3)
    joints = _validate(verts, weights, transforms, indices, pivot, nonrigid, bind_matrices)
    shared = drop_broadcast_dims(verts, 2), drop_broadcast_dims(weights, 2)
    if shared[0].dim() < verts.dim() or shared[1].dim() < weights.dim():  # one rest for all poses
        batch = broadcast_shapes(verts.shape[:-2], weights.shape[:-2], transforms.shape[:-3])
        args = (transforms, indices, pivot, nonrigid, bind_matrices)
        posed = dual_quaternion_skinning(*shared, *args)
        return posed.expand(batch + posed.shape[-2:])
    if indices is None:
        indices = torch.arange(joints, device=weights.device).expand(weights.shape[-2:])
    indices = indices.long()
    mode = _kernel_mode(verts, weights, transforms, nonrigid, bind_matrices)
    if mode == "autograd":
        flat = transforms.reshape((-1, joints, 4, 4))
        pivots = None if pivot == "running" else _pivot_joints(weights, indices, pivot)
        posed = fused_with_gradients(verts, weights, indices, flat, pivot, pivots, bind_matrices)
        return posed.reshape(transforms.shape[:-3] + verts.shape)
    if mode == "inference":
        batch = transforms.shape[:-3]
        flat = transforms.reshape((-1, joints, 4, 4))
        terms = None
        if bind_matrices is not None:
            real, dual = _bone_terms(flat, nonrigid, bind_matrices)[:2]
            terms = (real.expand(flat.shape[:2] + (4,)), dual.expand(flat.shape[:2] + (16,)))
        pivots = None if pivot == "running" else _pivot_joints(weights, indices, pivot)
        posed = _kernels.dqs_forward(
            verts, weights, indices, pivots, flat, eps_for(verts.dtype), terms
        )
        return posed.reshape(batch + verts.shape)
    unbatched = verts.dim() == 2 and weights.dim() == 2
    if unbatched and (bind_matrices is None or bind_matrices.dim() == 3):
        # Large batches in chunks of poses: the intermediates stay under the memory budget.
        chunked = run_in_pose_chunks(
            lambda part: dual_quaternion_skinning(
                verts, weights, part, indices, pivot, nonrigid, bind_matrices
            ),
            transforms,
            verts.shape[0] * (8 * weights.shape[-1] + 16),
        )
        if chunked is not None:
            return chunked
    terms = _bone_terms(transforms, nonrigid, bind_matrices)
    if unbatched and pivot != "running":
        batch = terms[0].shape[:-2]
        flat = tuple(None if x is None else x.reshape((-1,) + x.shape[-2:]) for x in terms)
        real, dual, points = _blend_sparse(verts, weights, indices, flat, nonrigid, pivot)
        posed = _positions(real, dual, points, dim=1, out_dim=-1)  # (V, B, 3)
        return posed.transpose(0, 1).reshape(batch + verts.shape)
    real, dual, points = _blend_gather(verts, weights, indices, terms, nonrigid, pivot)
    return _positions(real, dual, points, dim=-1)


def blended_skinning(
    verts: torch.Tensor,
    weights: torch.Tensor,
    transforms: torch.Tensor,
    mix: torch.Tensor | float,
    indices: torch.Tensor | None = None,
    pivot: str = "max_weight",
    nonrigid: str = "blender",
    bind_matrices: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-vertex mix of LBS and DQS (Maya's weight-blended mode): ``(1 - m) LBS + m DQS``.

    Args:
        verts: rest vertices, ``(..., V, 3)``.
        weights: ``(..., V, J)`` dense, or ``(..., V, K)`` with ``indices``.
        transforms: ``(..., J, 4, 4)``.
        mix: ``(..., V)`` factors in [0, 1] (0 = LBS, 1 = DQS), or one float for all vertices.
        indices: ``(V, K)`` joint indices for sparse weights; ``None`` for dense.
        pivot: as :func:`dual_quaternion_skinning`.
        nonrigid: as :func:`dual_quaternion_skinning`.
        bind_matrices: as :func:`dual_quaternion_skinning`.

    Returns:
        ``(..., V, 3)``, differentiable with respect to ``mix`` too.

    Raises:
        ShapeError: if ``mix`` does not match the vertices.
        ValueCheckError: with checks enabled, if ``mix`` leaves [0, 1] or is not finite.

    Example:
        >>> import torch
        >>> from torchskin.functional.dqs import blended_skinning
        >>> verts = torch.zeros(5, 3)
        >>> weights = torch.full((5, 2), 0.5)
        >>> blended_skinning(verts, weights, torch.eye(4).expand(2, 4, 4), torch.rand(5)).shape
        torch.Size([5, 3])
    """
    if _precision.needs_upcast(verts, weights, transforms):  # float16/bfloat16: float32 inside
        args = (verts, weights, transforms, mix, indices, pivot, nonrigid, bind_matrices)
        return _precision.run_upcast(blended_skinning, *args, agree=3)
    mix = torch.as_tensor(mix, dtype=verts.dtype, device=verts.device)
    if mix.dim() > 0:
        check_shape("mix", mix, ("...", verts.shape[-2]))
    if checks_enabled():
        check_finite("mix", mix)
        if bool(((mix < 0) | (mix > 1)).any()):
            raise ValueCheckError("`mix` must lie in [0, 1]")
    dqs = dual_quaternion_skinning(
        verts, weights, transforms, indices, pivot, nonrigid, bind_matrices
    )
    lbs = linear_blend_skinning(verts, weights, transforms, indices)
    factor = mix.unsqueeze(-1) if mix.dim() > 0 else mix
    return lbs + factor * (dqs - lbs)
