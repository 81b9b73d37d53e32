"""Spline skinning (after Forstmann et al. 2007): curve deformers along the joint chains.

**Chains** (:func:`spline_chains`). The skeleton is cut into chains of control points: a chain
starts at a root, or at a joint with several children (its *branch point*, which then also ends
the chain above it), and follows single children down to a leaf or the next branch point. A
chain that ends at a leaf gets one more control point, the leaf's bone tip
(:func:`~torchskin.functional.bones.bone_segments`). Each control point has a rest position and a
*poser*, the joint whose skinning transform moves it (a joint's own position is moved by its own
transform, the branch point by the branching joint's, the tip by the leaf's). Each joint belongs
to one chain: the one where it is not the branch point. Consecutive control points closer than
``min_length`` are merged (the first is kept); a chain left with a single point (a lone root,
a root whose children all branch off) cannot carry a curve: its joints are skinned rigidly
(``T_j v``, as LBS with one influence).

**Curves.** A uniform Catmull-Rom spline through the control points (phantom end points
``2 P_0 - P_1`` and ``2 P_{n-1} - P_{n-2}``), sampled ``samples`` times per segment; it is affine
invariant, so a rigid motion of all control points moves the curve rigidly. Chains are padded to
one length by continuing their last segment linearly; vertices never bind to the padding.

**Frames.** Rotation-minimising frames by double reflection (Wang et al. 2008) along the samples,
started from the first poser's rotation applied to the rest frame, then twisted about the
tangent so that at every control point the frame's normal matches the poser's rotated rest
normal; the twist correction is interpolated linearly between control points (*rotation
minimising plus twist interpolated*). The rest frames are the same construction on the rest
curve (so at rest the correction is 0).

**Binding and deformation.** Each (vertex, influence) pair is bound at rest to the closest point of
its chain's sampled curve (sample ``i``, fraction ``f``) and to its coordinates
``l = F0^T (v - C0)`` in the rest frame there. Posed: ``x = C + s F l`` with ``C`` and ``F`` the
posed curve point and frame (interpolated between samples, re-orthonormalised), and ``s`` the
uniform scale of the posers (``|det A|^(1/3)``, interpolated along the curve: the only deformation
style implemented). The deformers are blended linearly with the skin weights:
``v' = sum_j w_j x_j(v)``. Rotations of the posers are taken from their linear parts divided by
that scale.

Verified here (tests): rest pose -> rest mesh; a rigid motion of the whole skeleton -> that rigid
motion; a straight chain stretched uniformly by ``s`` moves a vertex at parameter ``u`` along it
to ``s u``; twist grows monotonically between control points. Recalled, not checked against the
paper: Forstmann et al.'s exact curve type (they use splines through joint positions with a
twist profile and "deformation styles"); the choices above are this library's.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch

from .._utils import broadcast_shapes, check_float, check_shape, eps_for
from ..errors import ShapeError, SkeletonError
from .bones import _check_forest, bone_segments
from .rotation import polar_decomposition

__all__ = [
    "SplineRig",
    "SplineBinding",
    "spline_chains",
    "catmull_rom",
    "rotation_minimizing_frames",
    "spline_frames",
    "spline_bind",
    "spline_skinning",
]


class SplineRig(NamedTuple):
    """Chains of control points over a skeleton (see the module docstring).

    Attributes:
        points: ``(C, M, 3)`` rest control points, padded by continuing the last segment.
        posers: ``(C, M)`` long, the joint that moves each control point (padding repeats the
            last one).
        counts: ``(C,)`` long, the number of real control points of each chain (>= 2).
        chain_of_joint: ``(J,)`` long, each joint's chain, -1 for joints skinned rigidly.
        samples: samples per segment.
    """

    points: torch.Tensor
    posers: torch.Tensor
    counts: torch.Tensor
    chain_of_joint: torch.Tensor
    samples: int


class SplineBinding(NamedTuple):
    """Rest binding of (vertex, influence) pairs to their chains' curves.

    Attributes:
        chain: ``(V, K)`` long chain per pair (-1: rigid).
        segment: ``(V, K)`` long sample index ``i`` (the point lies between samples ``i, i + 1``).
        fraction: ``(V, K)`` in [0, 1].
        local: ``(V, K, 3)`` coordinates in the rest frame at the bound point.
    """

    chain: torch.Tensor
    segment: torch.Tensor
    fraction: torch.Tensor
    local: torch.Tensor


def spline_chains(
    joints: torch.Tensor,
    parents: torch.Tensor | Sequence[int],
    samples: int = 8,
    leaf_length: float = 1.0,
    min_length: float | None = None,
) -> SplineRig:
    """Cut a skeleton into chains of control points (see the module docstring).

    Args:
        joints: ``(J, 3)`` rest joint positions.
        parents: ``(J,)`` parents, -1 for roots (any order).
        samples: curve samples per segment (>= 1).
        leaf_length: length of a leaf's tip point as a fraction of its parent bone.
        min_length: control points closer than this are merged; default ``1e-6`` times the
            skeleton's extent.

    Returns:
        :class:`SplineRig`.

    Raises:
        ShapeError, SkeletonError: on bad joints or parents, or ``samples < 1``.
    """
    sizes = check_shape("joints", joints, ("J", 3))
    check_float("joints", joints)
    if samples < 1:
        raise SkeletonError(f"samples must be at least 1, got {samples}")
    count = sizes["J"]
    plist = _check_forest(parents, count)
    bones = bone_segments(joints, plist, leaf_length=leaf_length, min_length=min_length)
    if min_length is None:
        extent = float((joints.amax(0) - joints.amin(0)).norm()) if count else 0.0
        min_length = 1e-6 * max(extent, 1e-12)
    children: list[list[int]] = [[] for _ in range(count)]
    for j, p in enumerate(plist):
        if p >= 0:
            children[p].append(j)
    heads = [j for j in range(count) if plist[j] < 0 or len(children[plist[j]]) > 1]
    chains: list[tuple[list[torch.Tensor], list[int]]] = []
    chain_of_joint = [-1] * count
    for head in heads:
        members = [head]
        while len(children[members[-1]]) == 1:
            members.append(children[members[-1]][0])
        points = [joints[m] for m in members]
        posers = list(members)
        if plist[head] >= 0:  # starts at its branch point
            points.insert(0, joints[plist[head]])
            posers.insert(0, plist[head])
        last = members[-1]
        if not children[last]:
            points.append(bones.tips[last])
            posers.append(last)
        kept_p, kept_j = [points[0]], [posers[0]]
        for p, j in zip(points[1:], posers[1:], strict=True):
            if float((p - kept_p[-1]).norm()) > min_length:
                kept_p.append(p)
                kept_j.append(j)
        if len(kept_p) < 2:
            continue  # rigid joints
        for m in members:
            chain_of_joint[m] = len(chains)
        chains.append((kept_p, kept_j))
    longest = max((len(p) for p, _ in chains), default=2)
    padded_points, padded_posers, counts = [], [], []
    for points, posers in chains:
        n = len(points)
        step = points[-1] - points[-2]
        extra = [points[-1] + (k + 1) * step for k in range(longest - n)]
        padded_points.append(torch.stack(points + extra))
        padded_posers.append(posers + [posers[-1]] * (longest - n))
        counts.append(n)
    device = joints.device
    if chains:
        points_t = torch.stack(padded_points)
    else:
        points_t = joints.new_zeros((0, longest, 3))
    return SplineRig(
        points_t,
        torch.tensor(padded_posers, dtype=torch.long, device=device).reshape(-1, longest),
        torch.tensor(counts, dtype=torch.long, device=device),
        torch.tensor(chain_of_joint, dtype=torch.long, device=device),
        int(samples),
    )


def catmull_rom(points: torch.Tensor, samples: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Uniform Catmull-Rom spline through control points, sampled per segment.

    Args:
        points: ``(..., M, 3)`` control points, ``M >= 2``.
        samples: samples per segment.

    Returns:
        ``(positions, tangents)``, both ``(..., (M - 1) samples + 1, 3)``; tangents are the
        derivative with respect to the segment parameter.

    Raises:
        ShapeError: with fewer than two control points.
    """
    sizes = check_shape("points", points, ("...", "M", 3))
    if sizes["M"] < 2:
        raise ShapeError(f"`points` needs at least 2 control points, got {sizes['M']}")
    first = 2 * points[..., :1, :] - points[..., 1:2, :]
    last = 2 * points[..., -1:, :] - points[..., -2:-1, :]
    ext = torch.cat([first, points, last], dim=-2)  # (..., M + 2, 3)
    p0, p1, p2, p3 = (ext[..., k : k + sizes["M"] - 1, :].unsqueeze(-2) for k in range(4))
    u = torch.arange(samples, dtype=points.dtype, device=points.device) / samples
    u = u[:, None]  # (S, 1)
    a = 2 * p1
    b = p2 - p0
    c = 2 * p0 - 5 * p1 + 4 * p2 - p3
    d = -p0 + 3 * p1 - 3 * p2 + p3
    pos = 0.5 * (a + b * u + c * u * u + d * u * u * u)  # (..., M - 1, S, 3)
    tan = 0.5 * (b + 2 * c * u + 3 * d * u * u)
    batch = pos.shape[:-3]
    pos = pos.reshape(batch + (-1, 3))
    tan = tan.reshape(batch + (-1, 3))
    end_tan = 0.5 * (ext[..., -1, :] - ext[..., -3, :])  # derivative at u = 1 of the last segment
    pos = torch.cat([pos, points[..., -1:, :]], dim=-2)
    tan = torch.cat([tan, end_tan.unsqueeze(-2)], dim=-2)
    return pos, tan


def _normalize(x: torch.Tensor) -> torch.Tensor:
    norm = torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    return x / norm.clamp_min(eps_for(x.dtype, "tiny") ** 0.5)


def rotation_minimizing_frames(
    positions: torch.Tensor, tangents: torch.Tensor, normal: torch.Tensor
) -> torch.Tensor:
    """Rotation-minimising frames by double reflection (Wang, Juettler, Zheng, Liu 2008).

    Args:
        positions: ``(..., N, 3)`` curve samples.
        tangents: ``(..., N, 3)`` tangents (any length).
        normal: ``(..., 3)`` the first frame's normal (made perpendicular to the first tangent).

    Returns:
        ``(..., N, 3, 3)`` frames with columns (tangent, normal, binormal).
    """
    t = _normalize(tangents)
    tiny = eps_for(positions.dtype, "tiny") ** 0.5
    r = _normalize(normal - (normal * t[..., 0, :]).sum(-1, keepdim=True) * t[..., 0, :])
    normals = [r]
    for i in range(positions.shape[-2] - 1):
        v1 = positions[..., i + 1, :] - positions[..., i, :]
        c1 = (v1 * v1).sum(-1, keepdim=True)
        ok1 = c1 > tiny * tiny
        c1s = torch.where(ok1, c1, torch.ones_like(c1))
        r_l = torch.where(ok1, r - (2 / c1s) * (v1 * r).sum(-1, keepdim=True) * v1, r)
        t_l = t[..., i, :]
        t_l = torch.where(ok1, t_l - (2 / c1s) * (v1 * t_l).sum(-1, keepdim=True) * v1, t_l)
        v2 = t[..., i + 1, :] - t_l
        c2 = (v2 * v2).sum(-1, keepdim=True)
        ok2 = c2 > tiny * tiny
        c2s = torch.where(ok2, c2, torch.ones_like(c2))
        r = torch.where(ok2, r_l - (2 / c2s) * (v2 * r_l).sum(-1, keepdim=True) * v2, r_l)
        # keep it exactly perpendicular (round-off)
        r = _normalize(r - (r * t[..., i + 1, :]).sum(-1, keepdim=True) * t[..., i + 1, :])
        normals.append(r)
    n = torch.stack(normals, dim=-2)
    b = torch.linalg.cross(t, n)
    return torch.stack([t, n, b], dim=-1)


def _rotations(linear: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(rotation, uniform scale) of linear parts: the polar factor and ``|det|^(1/3)``."""
    scale = torch.linalg.det(linear).abs().clamp_min(eps_for(linear.dtype)).pow(1.0 / 3.0)
    return polar_decomposition(linear / scale[..., None, None])[0], scale


def _twist_about(frames: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """Rotate each frame's normal and binormal about its tangent by ``angles`` ``(...)``."""
    c, s = torch.cos(angles)[..., None], torch.sin(angles)[..., None]
    n, b = frames[..., 1], frames[..., 2]
    return torch.stack([frames[..., 0], c * n + s * b, c * b - s * n], dim=-1)


def spline_frames(
    rig: SplineRig, transforms: torch.Tensor | None = None, rest_normals: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Curve samples, frames and scales of every chain, at rest or posed.

    Args:
        rig: from :func:`spline_chains`.
        transforms: ``(..., J, 4, 4)`` skinning transforms; ``None`` for the rest pose.
        rest_normals: ``(C, M, 3)`` the rest frame normals at the control points (from the rest
            call); needed with ``transforms``.

    Returns:
        ``(positions (..., C, N, 3), frames (..., C, N, 3, 3), scale (..., C, N))``; at rest the
        third is the rest normals at control points instead, ``(C, M, 3)``.
    """
    samples = rig.samples
    if transforms is None:
        points = rig.points
        first_normal = _first_normal(points)
        pos, tan = catmull_rom(points, samples)
        frames = rotation_minimizing_frames(pos, tan, first_normal)
        return pos, frames, frames[..., ::samples, :, 1]
    linear = transforms[..., rig.posers, :3, :3]  # (..., C, M, 3, 3)
    offset = transforms[..., rig.posers, :3, 3]
    rest_points = rig.points.to(transforms)
    points = (linear @ rest_points.unsqueeze(-1)).squeeze(-1) + offset
    rotation, scale = _rotations(linear)
    pos, tan = catmull_rom(points, samples)
    rest_normals = rest_normals.to(transforms)
    target = (rotation @ rest_normals.unsqueeze(-1)).squeeze(-1)  # (..., C, M, 3)
    frames = rotation_minimizing_frames(pos, tan, target[..., 0, :])
    at_points = frames[..., ::samples, :, :]  # (..., C, M, 3, 3)
    n, b = at_points[..., 1], at_points[..., 2]
    delta = torch.atan2((target * b).sum(-1), (target * n).sum(-1))  # (..., C, M)
    # unwrap the corrections along the chain, then interpolate them between control points
    step = delta[..., 1:] - delta[..., :-1]
    step = torch.remainder(step + torch.pi, 2 * torch.pi) - torch.pi
    delta = torch.cat([delta[..., :1], delta[..., :1] + torch.cumsum(step, dim=-1)], dim=-1)
    u = torch.arange(samples, dtype=pos.dtype, device=pos.device) / samples
    lo, hi = delta[..., :-1, None], delta[..., 1:, None]
    per_sample = (lo + (hi - lo) * u).flatten(-2)
    per_sample = torch.cat([per_sample, delta[..., -1:]], dim=-1)  # (..., C, N)
    s_lo, s_hi = scale[..., :-1, None], scale[..., 1:, None]
    scale_s = torch.cat([(s_lo + (s_hi - s_lo) * u).flatten(-2), scale[..., -1:]], dim=-1)
    return pos, _twist_about(frames, per_sample), scale_s


def _first_normal(points: torch.Tensor) -> torch.Tensor:
    """A rest normal for the first frame of each chain: the world axis least along the chain."""
    direction = _normalize(points[..., 1, :] - points[..., 0, :])
    eye = torch.eye(3, dtype=points.dtype, device=points.device)
    pick = direction.abs().argmin(-1)
    return eye[pick]


def _interpolate(pos, frames, scale, chain, segment, fraction):  # noqa: ANN001, ANN202
    """Curve point, re-orthonormalised frame and scale at (chain, segment, fraction) pairs."""
    c = chain.clamp_min(0)
    f = fraction.unsqueeze(-1)
    p = pos[..., c, segment, :] * (1 - f) + pos[..., c, segment + 1, :] * f
    fr = (
        frames[..., c, segment, :, :] * (1 - f[..., None])
        + frames[..., c, segment + 1, :, :] * f[..., None]
    )
    t = _normalize(fr[..., 0])
    n = _normalize(fr[..., 1] - (fr[..., 1] * t).sum(-1, keepdim=True) * t)
    frame = torch.stack([t, n, torch.linalg.cross(t, n)], dim=-1)
    if scale is None:
        return p, frame, None
    s = scale[..., c, segment] * (1 - fraction) + scale[..., c, segment + 1] * fraction
    return p, frame, s


def spline_bind(
    verts: torch.Tensor,
    rig: SplineRig,
    indices: torch.Tensor,
    weights: torch.Tensor | None = None,
    chunk: int = 16384,
) -> tuple[SplineBinding, torch.Tensor]:
    """Bind (vertex, influence) pairs to the closest point of their chains' rest curves.

    Args:
        verts: ``(V, 3)`` rest vertices.
        rig: from :func:`spline_chains`.
        indices: ``(V, K)`` joint indices of the influences (``torch.arange(J).expand(V, J)`` for
            dense weights).
        weights: optional ``(V, K)`` weights of those influences: pairs of weight 0 are not
            bound (chain -1; they contribute nothing).
        chunk: (vertex, influence) pairs per distance computation.

    Returns:
        ``(binding, rest_normals)``: the :class:`SplineBinding` and the rest frame normals at the
        control points, ``(C, M, 3)``, that :func:`spline_skinning` needs.
    """
    check_shape("verts", verts, ("V", 3))
    chain = rig.chain_of_joint.to(indices.device)[indices.long()]  # (V, K)
    if rig.points.shape[0] == 0:  # every joint rigid
        zeros = torch.zeros_like(chain)
        binding = SplineBinding(
            chain, zeros, verts.new_zeros(chain.shape), verts.new_zeros(chain.shape + (3,))
        )
        return binding, rig.points.new_zeros(rig.points.shape)
    pos, frames, rest_normals = spline_frames(rig)
    pos, frames = pos.to(verts), frames.to(verts)
    valid_segments = (rig.counts - 1) * rig.samples  # (C,)
    n_seg = pos.shape[-2] - 1
    seg_ok = torch.arange(n_seg, device=pos.device)[None] < valid_segments[:, None].to(pos.device)
    a, b = pos[:, :-1], pos[:, 1:]  # (C, N - 1, 3)
    ab = b - a
    ab2 = (ab * ab).sum(-1).clamp_min(eps_for(verts.dtype, "tiny"))
    if weights is not None:
        chain = torch.where(weights > 0, chain, torch.full_like(chain, -1))
    # Only the pairs on a chain need a closest point; each chunk holds `chunk` of them.
    pair_vertex, pair_slot = (chain >= 0).nonzero(as_tuple=True)
    segment = torch.zeros_like(chain)
    fraction = verts.new_zeros(chain.shape)
    v_all = verts.detach()
    for start in range(0, pair_vertex.shape[0], chunk):
        pv, ps = pair_vertex[start : start + chunk], pair_slot[start : start + chunk]
        c = chain[pv, ps]
        rel = v_all[pv, None, :] - a[c]  # (P, N - 1, 3)
        f = ((rel * ab[c]).sum(-1) / ab2[c]).clamp(0, 1)
        d = (rel - f.unsqueeze(-1) * ab[c]).pow(2).sum(-1)
        d = torch.where(seg_ok[c], d, torch.full_like(d, float("inf")))
        best = d.argmin(-1)
        segment[pv, ps] = best
        fraction[pv, ps] = f.gather(-1, best.unsqueeze(-1)).squeeze(-1)
    point, frame, _ = _interpolate(pos, frames, None, chain, segment, fraction)
    local = (frame.transpose(-1, -2) @ (verts.unsqueeze(-2) - point).unsqueeze(-1)).squeeze(-1)
    return SplineBinding(chain, segment, fraction, local), rest_normals


def spline_skinning(
    verts: torch.Tensor,
    weights: torch.Tensor,
    transforms: torch.Tensor,
    rig: SplineRig,
    binding: SplineBinding,
    rest_normals: torch.Tensor,
    indices: torch.Tensor | None = None,
) -> torch.Tensor:
    """Skin with curve deformers blended linearly (see the module docstring).

    Args:
        verts: ``(..., V, 3)`` rest vertices, used only by rigidly skinned joints (the curve
            deformers use the binding's rest coordinates).
        weights: ``(V, J)`` dense, or ``(V, K)`` with ``indices``.
        transforms: ``(..., J, 4, 4)`` skinning transforms.
        rig: from :func:`spline_chains`.
        binding: from :func:`spline_bind` (with the same influence layout as ``weights``).
        rest_normals: from :func:`spline_bind`.
        indices: optional ``(V, K)`` joint indices.

    Returns:
        ``(..., V, 3)`` posed vertices.

    Raises:
        ShapeError: when the binding does not match the weights.

    Example:
        >>> import torch
        >>> joints = torch.tensor([[0.0, 0, 0], [1.0, 0, 0]])
        >>> rig = spline_chains(joints, [-1, 0])
        >>> verts = torch.rand(5, 3)
        >>> w = torch.full((5, 2), 0.5)
        >>> binding, normals = spline_bind(verts, rig, torch.arange(2).expand(5, 2))
        >>> out = spline_skinning(verts, w, torch.eye(4).expand(3, 2, 4, 4), rig, binding, normals)
        >>> out.shape
        torch.Size([3, 5, 3])
    """
    check_shape("transforms", transforms, ("...", "J", 4, 4))
    check_shape("weights", weights, ("V", "K"))
    if binding.chain.shape != weights.shape:
        raise ShapeError(
            f"the binding has shape {tuple(binding.chain.shape)} but `weights` "
            f"{tuple(weights.shape)}; bind with the influences of the weights"
        )
    batch = broadcast_shapes(transforms.shape[:-3], verts.shape[:-2])
    out = verts.new_zeros(batch + (weights.shape[0], 3)) * transforms.new_zeros(())
    on_curve = binding.chain >= 0
    # Only the pairs that contribute are evaluated: curve pairs, and rigid pairs of weight != 0.
    cv, cs = on_curve.nonzero(as_tuple=True)
    if rig.points.shape[0] and cv.numel():
        pos, frames, scale = spline_frames(rig, transforms, rest_normals)
        point, frame, s = _interpolate(
            pos,
            frames,
            scale,
            binding.chain[cv, cs],
            binding.segment[cv, cs],
            binding.fraction[cv, cs],
        )  # (..., P, 3), (..., P, 3, 3), (..., P)
        local = binding.local[cv, cs].to(frame)
        curve = point + s.unsqueeze(-1) * (frame @ local.unsqueeze(-1)).squeeze(-1)
        out = out.index_add(-2, cv, weights[cv, cs].unsqueeze(-1) * curve)
    rv, rs = (~on_curve & (weights != 0)).nonzero(as_tuple=True)
    if rv.numel():
        joint = rs if indices is None else indices.long()[rv, rs]
        t = transforms[..., joint, :, :]  # (..., P, 4, 4)
        v = verts[..., rv, :]
        rigid = (t[..., :3, :3] @ v.unsqueeze(-1)).squeeze(-1) + t[..., :3, 3]
        out = out.index_add(-2, rv, weights[rv, rs].unsqueeze(-1) * rigid)
    return out
