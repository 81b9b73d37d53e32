"""Bone segments of a rest skeleton, swing/twist decomposition, endpoint weights.

The deformation primitives (:mod:`.stbs`, :mod:`.swing_twist`, :mod:`.spline`) need more than one
transform per joint: the rest *segment* of each bone, the twist of a joint about a bone axis, and
for each vertex where it lies along a bone. This module holds those pieces.

**Bones.** Joint ``j``'s bone starts at the joint, ``a_j``, and ends at its tip ``b_j``
(:func:`bone_segments`):

- one child ``c``: ``b_j = a_c`` and the bone's *tip joint* is ``c`` (its pose gives the
  bone's posed tip and the twist at the tip);
- several children: ``b_j`` is the mean of the children's positions and there is no tip joint
  (-1): which child's twist or distance should drive the bone is ambiguous (the chest's children
  are the neck and both clavicles), so such a bone stays rigid (no stretch, no twist at its tip);
- a leaf: ``b_j = a_j + leaf_length (a_j - a_parent)``, the parent bone's direction continued
  for ``leaf_length`` times its length; no tip joint;
- a bone of (near) zero length (a child at the joint's position, a root leaf): no axis. Its axis
  is set to zero, its endpoint weights to 0 and it takes no twist and no stretch (it moves
  rigidly, as in LBS); ``lengths`` reports it. ``strict=True`` makes it an error instead.

**Swing/twist** (course notes, section 10; the decomposition is exact algebra, checked by the
tests: ``swing * twist`` recomposes ``q`` and swing's axis is perpendicular to the twist axis).
For ``q = (w, u)`` and a unit axis ``a``: ``twist = normalize(w, (u . a) a)``,
``swing = q * conj(twist)``. Where ``w`` and ``u . a`` both vanish (a swing of exactly 180
degrees) the twist is undefined; the identity twist is returned (so ``swing = q``), with finite
gradients.

**Endpoint weights** (Jacobson and Sorkine 2011) ``e_j(v)`` run from 0 at the bone's start to 1 at
its tip. :func:`projection_endpoint_weights` is the clamped projection onto the segment;
:func:`harmonic_endpoint_weights` is a smooth, shape-aware version solved on the mesh (see its
docstring for the exact system). The paper's own weights minimise a Laplacian-type energy with
those boundary values; the exact energy and constraint sets used here are this library's choice
(recalled, not checked against the paper) and are pinned by the tests.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch

from .._utils import broadcast_shapes, check_float, check_shape, eps_for
from ..errors import SkeletonError, ValueCheckError
from .rotation import matrix_to_quaternion, polar_decomposition, quaternion_conjugate
from .rotation import quaternion_multiply as _qmul

__all__ = [
    "Bones",
    "bone_segments",
    "swing_twist_decomposition",
    "twist_angle",
    "rotate_about_axis",
    "transform_rotations",
    "relative_twist",
    "projection_endpoint_weights",
    "harmonic_endpoint_weights",
    "mesh_laplacian",
    "twisted_bone_blend",
]


class Bones(NamedTuple):
    """Rest bone segments of a skeleton (see the module docstring for the rules).

    Attributes:
        starts: ``(J, 3)`` the joint positions ``a_j``.
        tips: ``(J, 3)`` the bone tips ``b_j``.
        axes: ``(J, 3)`` unit directions ``(b_j - a_j) / |b_j - a_j|``; zero for zero-length bones.
        lengths: ``(J,)`` ``|b_j - a_j|``.
        tip_joints: ``(J,)`` long, the single child that carries the tip, or -1.
        parents: ``(J,)`` long parents, -1 for roots.
    """

    starts: torch.Tensor
    tips: torch.Tensor
    axes: torch.Tensor
    lengths: torch.Tensor
    tip_joints: torch.Tensor
    parents: torch.Tensor


def _check_forest(parents: torch.Tensor | Sequence[int], count: int) -> list[int]:
    plist = [int(p) for p in (parents.tolist() if isinstance(parents, torch.Tensor) else parents)]
    if len(plist) != count:
        raise SkeletonError(
            f"`parents` must have {count} entries (one per joint), got {len(plist)}"
        )
    for j, p in enumerate(plist):
        if p < -1 or p >= count or p == j:
            raise SkeletonError(f"`parents[{j}]` = {p} is not -1 or another joint's index")
    for j in range(count):  # no cycles: every walk up reaches a root within `count` steps
        k, steps = j, 0
        while k >= 0:
            k, steps = plist[k], steps + 1
            if steps > count:
                raise SkeletonError(f"`parents` has a cycle through joint {j}")
    return plist


def bone_segments(
    joints: torch.Tensor,
    parents: torch.Tensor | Sequence[int],
    leaf_length: float = 1.0,
    strict: bool = False,
    min_length: float | None = None,
) -> Bones:
    """Rest bone segments from joint positions and parents.

    Args:
        joints: ``(J, 3)`` rest joint positions.
        parents: ``(J,)`` parent of each joint, -1 for roots (any order; no cycles).
        leaf_length: a leaf's bone continues its parent's bone for this fraction of its length.
        strict: raise on zero-length bones instead of making them rigid.
        min_length: bones shorter than this count as zero-length; default ``1e-6`` times the
            skeleton's extent.

    Returns:
        :class:`Bones`.

    Raises:
        ShapeError: on a bad ``joints`` shape.
        SkeletonError: on bad parents, or (``strict``) on a zero-length bone.

    Example:
        >>> import torch
        >>> joints = torch.tensor([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
        >>> bones = bone_segments(joints, [-1, 0, 1])
        >>> bones.tips.tolist(), bones.tip_joints.tolist()
        ([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0]], [1, 2, -1])
    """
    sizes = check_shape("joints", joints, ("J", 3))
    check_float("joints", joints)
    count = sizes["J"]
    plist = _check_forest(parents, count)
    children: list[list[int]] = [[] for _ in range(count)]
    for j, p in enumerate(plist):
        if p >= 0:
            children[p].append(j)
    tips = []
    tip_joints = []
    for j in range(count):
        kids = children[j]
        if len(kids) == 1:
            tips.append(joints[kids[0]])
            tip_joints.append(kids[0])
        elif kids:
            tips.append(joints[kids].mean(0))
            tip_joints.append(-1)
        elif plist[j] >= 0:
            tips.append(joints[j] + leaf_length * (joints[j] - joints[plist[j]]))
            tip_joints.append(-1)
        else:
            tips.append(joints[j])
            tip_joints.append(-1)
    tip_t = torch.stack(tips) if count else joints.clone()
    vector = tip_t - joints
    lengths = torch.linalg.vector_norm(vector, dim=-1)
    if min_length is None:
        extent = float((joints.amax(0) - joints.amin(0)).norm()) if count else 0.0
        min_length = 1e-6 * max(extent, 1e-12)
    short = lengths <= min_length
    if strict and bool(short.any()):
        j = int(short.nonzero()[0])
        raise SkeletonError(
            f"bone of joint {j} has length {float(lengths[j]):.3g} (at most {min_length:.3g}): "
            "its tip coincides with the joint"
        )
    axes = torch.where(
        short[:, None], torch.zeros_like(vector), vector / lengths.clamp_min(min_length)[:, None]
    )
    tip_index = torch.tensor(tip_joints, dtype=torch.long, device=joints.device)
    tip_index = torch.where(short, torch.full_like(tip_index, -1), tip_index)
    return Bones(
        joints,
        tip_t,
        axes,
        lengths,
        tip_index,
        torch.tensor(plist, dtype=torch.long, device=joints.device),
    )


def swing_twist_decomposition(
    quaternions: torch.Tensor, axis: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Split rotations into ``q = swing * twist`` with twist about ``axis``, swing perpendicular.

    Args:
        quaternions: ``(..., 4)`` wxyz unit quaternions.
        axis: ``(..., 3)`` unit twist axes, broadcastable.

    Returns:
        ``(swing, twist)``, both ``(..., 4)`` unit quaternions. At a 180-degree swing (``w`` and
        ``u . axis`` both zero) the twist is the identity and ``swing = q``.

    Example:
        >>> import torch
        >>> q = torch.tensor([0.0, 1.0, 0.0, 0.0])  # 180 degrees about x
        >>> swing, twist = swing_twist_decomposition(q, torch.tensor([1.0, 0.0, 0.0]))
        >>> twist.tolist(), swing.tolist()
        ([0.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0])
    """
    check_shape("quaternions", quaternions, ("...", 4))
    check_shape("axis", axis, ("...", 3))
    w = quaternions[..., :1]
    along = (quaternions[..., 1:] * axis).sum(-1, keepdim=True)
    norm2 = w * w + along * along
    tiny = eps_for(quaternions.dtype, "tiny")
    degenerate = norm2 <= tiny
    norm = torch.where(degenerate, torch.ones_like(norm2), norm2).sqrt()
    twist = torch.cat([w, along * axis], dim=-1) / norm
    identity = torch.zeros_like(twist)
    identity[..., 0] = 1.0
    twist = torch.where(degenerate, identity, twist)
    swing = _qmul(quaternions, quaternion_conjugate(twist))
    return swing, twist


def twist_angle(quaternions: torch.Tensor, axis: torch.Tensor) -> torch.Tensor:
    """Signed twist angle ``2 atan2(u . a, w)`` of rotations about unit ``axis``, in ``(-pi, pi]``.

    The quaternion is first put on the ``w >= 0`` hemisphere. At a 180-degree swing (undefined
    twist) the angle is 0, with finite gradients.

    Args:
        quaternions: ``(..., 4)`` wxyz unit quaternions.
        axis: ``(..., 3)`` unit axes, broadcastable.

    Returns:
        ``(...)`` angles in radians.
    """
    check_shape("quaternions", quaternions, ("...", 4))
    check_shape("axis", axis, ("...", 3))
    sign = torch.where(quaternions[..., 0] < 0, -1.0, 1.0).to(quaternions.dtype)
    w = sign * quaternions[..., 0]
    along = sign * (quaternions[..., 1:] * axis).sum(-1)
    degenerate = w * w + along * along <= eps_for(quaternions.dtype, "tiny")
    w_safe = torch.where(degenerate, torch.ones_like(w), w)
    return torch.where(degenerate, torch.zeros_like(w), 2.0 * torch.atan2(along, w_safe))


def rotate_about_axis(
    points: torch.Tensor, centers: torch.Tensor, axes: torch.Tensor, angles: torch.Tensor
) -> torch.Tensor:
    """Rotate points by ``angles`` about the lines through ``centers`` along unit ``axes``.

    Rodrigues' formula; a zero axis leaves the points in place.

    Args:
        points: ``(..., 3)``.
        centers: ``(..., 3)``, broadcastable.
        axes: ``(..., 3)`` unit (or zero) vectors, broadcastable.
        angles: ``(...)`` radians, broadcastable.

    Returns:
        ``(..., 3)``.
    """
    x = points - centers
    c = torch.cos(angles).unsqueeze(-1)
    s = torch.sin(angles).unsqueeze(-1)
    along = (axes * x).sum(-1, keepdim=True)
    batch = broadcast_shapes(axes.shape, x.shape)
    cross = torch.linalg.cross(axes.expand(batch), x.expand(batch))
    return centers + c * x + s * cross + (1.0 - c) * along * axes


def transform_rotations(transforms: torch.Tensor) -> torch.Tensor:
    """The rotation of each affine transform's linear part (polar decomposition).

    Args:
        transforms: ``(..., 4, 4)`` or ``(..., 3, 3)``.

    Returns:
        ``(..., 3, 3)`` rotations (equal to the linear part when it is already a rotation).
    """
    linear = transforms[..., :3, :3]
    return polar_decomposition(linear)[0]


def relative_twist(
    transforms: torch.Tensor, bones: Bones, reference: torch.Tensor, moving: torch.Tensor
) -> torch.Tensor:
    """Twist angle of joint ``moving`` relative to joint ``reference`` about the bone axes.

    With ``A`` the linear parts of the skinning transforms, the relative rotation
    ``A_reference^T A_moving / |det|^(1/3)`` (in rest coordinates; exactly ``R_ref^T R_mov`` for
    rotations times uniform scales, an estimate under non-uniform scale or shear) is split into
    swing and twist about ``bones.axes``; entries with ``reference`` or ``moving`` equal to -1 get
    angle 0.

    Args:
        transforms: ``(..., J, 4, 4)`` skinning transforms.
        bones: rest bones; ``bones.axes`` ``(J, 3)`` are the twist axes.
        reference: ``(J,)`` long joint indices (or -1).
        moving: ``(J,)`` long joint indices (or -1).

    Returns:
        ``(..., J)`` angles in ``(-pi, pi]``.
    """
    linear = transforms[..., :3, :3]
    valid = (reference >= 0) & (moving >= 0)
    a0 = linear[..., reference.clamp_min(0), :, :]
    a1 = linear[..., moving.clamp_min(0), :, :]
    relative = a0.transpose(-1, -2) @ a1
    # Divide out a uniform scale (exactly: |det|^(1/3)); the quaternion is then exact for
    # rotations times uniform scales and the nearest-quaternion estimate otherwise.
    det = torch.linalg.det(relative).abs().clamp_min(eps_for(relative.dtype))
    q = matrix_to_quaternion(relative / det.pow(1.0 / 3.0)[..., None, None])
    angle = twist_angle(q, bones.axes.to(q))
    return torch.where(valid, angle, torch.zeros_like(angle))


def projection_endpoint_weights(
    verts: torch.Tensor, bones: Bones, indices: torch.Tensor | None = None
) -> torch.Tensor:
    """The cheap endpoint weights ``clamp((v - a) . (b - a) / |b - a|^2, 0, 1)``.

    Args:
        verts: ``(..., V, 3)`` rest vertices.
        bones: rest bones (``J`` of them).
        indices: optional ``(V, K)`` joint indices: return the weights of those bones only.

    Returns:
        ``(..., V, J)``, or ``(..., V, K)`` with ``indices``; 0 for zero-length bones.
    """
    check_shape("verts", verts, ("...", "V", 3))
    starts, axes = bones.starts.to(verts), bones.axes.to(verts)
    lengths = bones.lengths.to(verts)
    scale = torch.where(lengths > 0, 1.0 / lengths.clamp_min(eps_for(verts.dtype)), 0.0)
    if indices is None:
        t = ((verts.unsqueeze(-2) - starts) * axes).sum(-1) * scale
    else:
        idx = indices.long()
        t = ((verts.unsqueeze(-2) - starts[idx]) * axes[idx]).sum(-1) * scale[idx]
    return t.clamp(0.0, 1.0)


def mesh_laplacian(verts: np.ndarray, faces: np.ndarray, kind: str = "cotangent"):  # noqa: ANN201
    """The positive semi-definite graph Laplacian ``L = D - W`` of a triangle mesh (scipy CSR).

    Args:
        verts: ``(V, 3)`` vertex positions.
        faces: ``(F, 3)`` vertex indices.
        kind: ``"cotangent"`` (``W_ik = (cot alpha + cot beta) / 2`` over the two triangles of
            edge ``ik``; degenerate triangles contribute 0) or ``"uniform"`` (``W_ik = 1`` per
            edge).

    Returns:
        ``scipy.sparse.csr_matrix`` of shape ``(V, V)``, rows summing to 0.
    """
    import scipy.sparse as sp

    if kind not in ("cotangent", "uniform"):
        raise ValueCheckError(f"laplacian must be 'cotangent' or 'uniform', got {kind!r}")
    verts = np.asarray(verts, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n = verts.shape[0]
    rows, cols, vals = [], [], []
    for k in range(3):
        i, j, o = faces[:, (k + 1) % 3], faces[:, (k + 2) % 3], faces[:, k]
        if kind == "cotangent":
            e1, e2 = verts[i] - verts[o], verts[j] - verts[o]
            cross = np.linalg.norm(np.cross(e1, e2), axis=1)
            dot = (e1 * e2).sum(1)
            w = np.where(
                cross > 1e-12 * (dot * dot + 1e-300) ** 0.5,
                0.5 * dot / np.maximum(cross, 1e-300),
                0.0,
            )
        else:
            w = np.full(i.shape, 0.5)  # each interior edge is seen from two triangles
        rows += [i, j]
        cols += [j, i]
        vals += [w, w]
    weights = sp.coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    ).tocsr()
    if kind == "uniform":
        weights.data[:] = 1.0
    weights.setdiag(0.0)
    weights.eliminate_zeros()
    degree = np.asarray(weights.sum(axis=1)).ravel()
    return (sp.diags(degree) - weights).tocsr()


def _component_near(lap, mask: np.ndarray, distance2: np.ndarray) -> np.ndarray:
    """The connected part of ``mask`` (mesh edges of ``lap``) holding its vertex nearest a point."""
    from scipy.sparse.csgraph import connected_components

    if not mask.any():
        return mask
    inside = np.flatnonzero(mask)
    _, labels = connected_components(lap[inside][:, inside], directed=False)
    seed = int(np.argmin(distance2[inside]))
    keep = np.zeros_like(mask)
    keep[inside[labels == labels[seed]]] = True
    return keep


def harmonic_endpoint_weights(
    verts: torch.Tensor,
    faces: torch.Tensor,
    bones: Bones,
    weights: torch.Tensor | None = None,
    laplacian: str = "cotangent",
    regularization: float = 1e-6,
) -> torch.Tensor:
    """Smooth endpoint weights: a Laplacian solve on the mesh per bone (float64, scipy).

    For bone ``j`` with projection parameter ``t(v) = (v - a) . (b - a) / |b - a|^2``:

    - the domain is the bone's support (``weights[:, j] > 0``; the whole mesh without weights);
    - support vertices with ``t <= 0`` are fixed to 0 and those with ``t >= 1`` to 1, but only the
      connected region (along mesh edges) of each set that holds its vertex nearest the bone's
      start (resp. tip): a part of the mesh that folds back behind the start is not pinned;
    - the other vertices of the support are free; vertices outside the support keep
      ``clamp(t, 0, 1)`` (the projection) and act as fixed values for their free neighbours;
    - the free vertices solve ``(L_ff + mu I) e_f = -L_fc e_c + mu clamp(t_f, 0, 1)`` with ``L``
      the mesh Laplacian (:func:`mesh_laplacian`) and ``mu = regularization * mean(diag L)``.

    The small ``mu`` keeps the system positive definite where a free region touches no fixed
    vertex (it then falls back to the projection). The result is clipped to [0, 1] (cotangent
    weights can be negative on obtuse triangles). On a straight tube it equals the projection up
    to discretisation; on a bent mesh it follows the surface. Not differentiable (rig data).

    Args:
        verts: ``(V, 3)`` rest vertices of a welded (connected) mesh.
        faces: ``(F, 3)`` triangles.
        bones: rest bones (``J`` of them).
        weights: optional ``(V, J)`` dense skin weights giving each bone's support.
        laplacian: ``"cotangent"`` or ``"uniform"``.
        regularization: ``mu`` relative to the mean Laplacian diagonal.

    Returns:
        ``(V, J)`` endpoint weights in [0, 1], dtype and device of ``verts``; 0 for zero-length
        bones.
    """
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    check_shape("verts", verts, ("V", 3))
    check_shape("faces", faces, ("F", 3))
    v64 = verts.detach().cpu().double()
    lap = mesh_laplacian(v64.numpy(), faces.detach().cpu().numpy(), laplacian)
    proj = (
        ((v64.unsqueeze(-2) - bones.starts.double().cpu()) * bones.axes.double().cpu()).sum(-1)
        / bones.lengths.double().cpu().clamp_min(1e-300)
    ).numpy()  # (V, J) unclamped
    n, count = proj.shape
    mean_diag = float(lap.diagonal().mean()) if n else 1.0
    mu = regularization * (mean_diag if mean_diag > 0 else 1.0)
    out = np.clip(proj, 0.0, 1.0)
    support_all = None if weights is None else (weights.detach().cpu().numpy() > 0)
    for j in range(count):
        if float(bones.lengths[j]) <= 0 or bool((bones.axes[j] == 0).all()):
            out[:, j] = 0.0
            continue
        t = proj[:, j]
        support = np.ones(n, bool) if support_all is None else support_all[:, j]
        start = v64[:, :].numpy() - bones.starts[j].double().cpu().numpy()
        tip = v64[:, :].numpy() - bones.tips[j].double().cpu().numpy()
        values = np.clip(t, 0.0, 1.0)
        pin0 = _component_near(lap, support & (t <= 0), (start * start).sum(1))
        pin1 = _component_near(lap, support & (t >= 1), (tip * tip).sum(1))
        values[pin0] = 0.0
        values[pin1] = 1.0
        free = support & ~pin0 & ~pin1
        if not free.any():
            out[:, j] = values
            continue
        fixed = ~free
        lff = lap[free][:, free]
        lfc = lap[free][:, fixed]
        rhs = -(lfc @ values[fixed]) + mu * values[free]
        system = (lff + mu * sp.identity(int(free.sum()), format="csr")).tocsc()
        solution = spla.spsolve(system, rhs)
        values[free] = solution
        out[:, j] = np.clip(values, 0.0, 1.0)
    return torch.from_numpy(out).to(dtype=verts.dtype, device=verts.device)


def twisted_bone_blend(
    verts: torch.Tensor,
    weights: torch.Tensor,
    transforms: torch.Tensor,
    centers: torch.Tensor,
    axes: torch.Tensor,
    angles: torch.Tensor,
    offsets: torch.Tensor | None = None,
    indices: torch.Tensor | None = None,
    blend: str = "linear",
) -> torch.Tensor:
    """Blend per-vertex twisted bones: ``M_j(v) = Tr(o_j(v)) T_j Rot_{c_j, d_j}(phi_j(v))``.

    The kernel shared by STBS and the swing/twist deformer: each influence first rotates the
    vertex by its own angle about its bone's axis line, then applies the bone's transform, then
    adds an optional offset (STBS's stretch). ``p_j = M_j(v) v`` is that influence's point.

    - ``blend="linear"``: ``v' = sum_j w_j p_j`` (LBS of the per-vertex transforms);
    - ``blend="dual_quaternion"``: each influence becomes, for this vertex, the rigid motion with
      rotation ``R_j Rot(phi_j)`` (``R_j`` the polar rotation of ``T_j``) that carries ``v`` to
      ``p_j`` (the per-vertex rule of the course notes, section 6, which is plain DQS for rigid
      transforms and no twist/offset); the motions are blended as dual quaternions, signs aligned
      to the vertex's largest weight (ties to the first), and applied to ``v``.

    Args:
        verts: ``(..., V, 3)`` rest vertices.
        weights: ``(V, J)`` dense or ``(V, K)`` with ``indices``.
        transforms: ``(..., J, 4, 4)`` skinning transforms.
        centers: ``(J, 3)`` points on the axis lines.
        axes: ``(J, 3)`` unit axes.
        angles: ``(..., V, J)`` or ``(..., V, K)`` per-influence angles (radians).
        offsets: optional ``(..., V, J, 3)`` or ``(..., V, K, 3)`` per-influence offsets.
        indices: optional ``(V, K)`` joint indices.
        blend: ``"linear"`` or ``"dual_quaternion"``.

    Returns:
        ``(..., V, 3)``.

    Raises:
        ValueCheckError: on an unknown ``blend``.
    """
    if blend not in ("linear", "dual_quaternion"):
        raise ValueCheckError(f"blend must be 'linear' or 'dual_quaternion', got {blend!r}")
    if indices is None:
        c, d = centers, axes
        t = transforms
        moved = rotate_about_axis(verts.unsqueeze(-2), c, d, angles)  # (..., V, J, 3)
        posed = torch.einsum("...jab,...vjb->...vja", t[..., :3, :3], moved)
        posed = posed + t[..., None, :, :3, 3]
    else:
        idx = indices.long()
        c, d = centers[idx], axes[idx]  # (V, K, 3)
        moved = rotate_about_axis(verts.unsqueeze(-2), c, d, angles)  # (..., V, K, 3)
        t = transforms[..., idx, :, :]  # (..., V, K, 4, 4)
        posed = (t[..., :3, :3] @ moved.unsqueeze(-1)).squeeze(-1) + t[..., :3, 3]
    if offsets is not None:
        posed = posed + offsets
    if blend == "linear":
        return (weights.unsqueeze(-1) * posed).sum(-2)
    from .dual_quaternion import dual_quaternion_apply, translation_to_dual_part
    from .rotation import axis_angle_to_quaternion, quaternion_apply

    bone_q = matrix_to_quaternion(transform_rotations(transforms))  # (..., J, 4)
    bone_q = bone_q.unsqueeze(-3) if indices is None else bone_q[..., indices.long(), :]
    q = _qmul(bone_q, axis_angle_to_quaternion(angles.unsqueeze(-1) * d))  # (..., V, K, 4)
    rest = verts.unsqueeze(-2)
    translation = posed - quaternion_apply(q, rest)
    pivot = weights.argmax(-1, keepdim=True)  # (V, 1)
    q_pivot = q.gather(
        -2, pivot.expand(q.shape[:-2] + (1,)).unsqueeze(-1).expand(q.shape[:-2] + (1, 4))
    )
    sign = torch.where((q * q_pivot).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(q.dtype)
    real = (weights.unsqueeze(-1) * sign * q).sum(-2)
    dual = (weights.unsqueeze(-1) * sign * translation_to_dual_part(q, translation)).sum(-2)
    return dual_quaternion_apply(torch.cat([real, dual], dim=-1), verts)
