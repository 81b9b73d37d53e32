"""Posing a loaded character through a clip with a named skinning method.

:data:`METHODS` maps the names the command line accepts (``--method``) to functions of
``(rest_vertices (T, V, 3), joint_weights (V, K), joint_indices (V, K), transforms (T, J, 4, 4),
**options)``; :data:`METHOD_OPTIONS` lists the options each method takes (with defaults), and
:func:`pose_character` rejects the others. :data:`METHOD_HELP` is the one-line description the
command line shows. Methods in :data:`CHARACTER_METHODS` also receive keyword inputs derived from
the character (joint names, sample times and, for ``differential``, the rig and its unwrapped
local rotations; see :func:`differential_rig` and :func:`differential_pose`).

**Non-rigid transforms in the intrinsic blends.** ``log-blend`` and ``karcher`` blend rigid
motions. A uniform scale ``s`` shared by a vertex's influences (a scaled armature, as in
RobotExpressive) is factored out: each ``T_j = [s R_j, t_j]`` is blended as ``[R_j, t_j / s]``
and the blended point is scaled by ``s``, which is exact for one-hot weights. Non-uniform scale or
shear, or influences of one vertex with different scales, raise
:class:`~torchskin.errors.ValueCheckError`.

**Differential blending from a glTF character** (``differential``). The joint tree of each skin is
each skin joint's nearest ancestor that is a joint of the same skin (``-1`` if none), joints sorted
into topological order. Per sample time, with ``S_k = G_k B_k^-1`` the skinning transforms,
``B_k`` the inverse of the inverse bind matrix (its rotation ``Q_k`` taken by polar decomposition,
so a uniformly scaled bind frame is fine), ``p_k`` the joint's bind position and
``F_k = S_parent^-1 S_k`` (``S_root / s_root`` for a root with uniform scale ``s_root``):

- the local rotation ``r_k`` relative to the bind-pose local rotation is the rotation part of
  ``B_k^-1 F_k B_k`` as an axis-angle vector in the joint's bind frame, unwrapped over the
  sample sequence (:func:`~torchskin.functional.differential.unwrap_axis_angle`);
- the local translation relative to bind is ``u_k = F_k p_k - p_k`` (the root's is its
  translation relative to bind, what the functional calls ``root_translation``).

Each vertex then gets ``s(v) prod_k Tr(c_k u_k) Rot_{p_k}(exp(c_k Q_k r_k)) v``, with ``c_k`` the
cumulative subtree weights and ``s(v)`` the roots' scales weighted by ``c_root``: the formula of
:func:`~torchskin.functional.differential.differential_blending_skinning` with each joint's
translation blended by its subtree weight, as the functional does for the root. (The functional
takes a root translation only, and real clips translate non-root joints, e.g. Fox's hips, or keep
offsets that differ slightly from the bind pose, as in CesiumMan; without ``u_k`` those models
would be off FK by up to 2% of their size. The blend is written here with the functional's own
helpers until the functional grows a per-joint translation input.)

Unwrapping keeps whole turns only when the samples are dense enough that a joint turns less than
pi between two of them (sample with ``--fps``; a clip's key times are usually enough); sparse
samples fold each joint's rotation to the turn nearest the previous sample, and the first sample
is always the principal one (angle at most pi).

The result equals forward kinematics (LBS) for one-hot weights, including animated translations
and animated non-joint nodes between joints (their motion is part of ``F_k``). Not represented:

- scale or shear of a non-root joint relative to its parent joint: dropped for the joint and its
  descendants (they keep their bind-pose size and offsets), only its rotation (polar
  decomposition) and the motion of its bind position are kept;
- a non-uniform scale, shear or mirror of a root joint: an error
  (:class:`~torchskin.errors.ValueCheckError`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch

from . import deformer_methods as _deformers
from ._chunks import pose_step
from .errors import ClipError, SkeletonError, TorchskinError, ValueCheckError
from .examples import FIT_MODELS, fitted_skinning, prepare_fitted
from .functional.differential import (
    cumulative_weights,
    differential_blending_skinning,
    unwrap_axis_angle,
)
from .functional.dqs import blended_skinning, dual_quaternion_skinning
from .functional.lie import so3_log
from .functional.lie_blend import karcher_blend_skinning, log_blend_skinning
from .functional.rotation import polar_decomposition
from .implicit import methods as _implicit
from .io.animation import as_times

__all__ = [
    "METHODS",
    "METHOD_OPTIONS",
    "METHOD_HELP",
    "CHARACTER_METHODS",
    "METHOD_PREPARE",
    "DifferentialRig",
    "DifferentialPose",
    "differential_rig",
    "differential_pose",
    "sample_times",
    "pose_character",
]

SkinningMethod = Callable[..., torch.Tensor]

# Relative tolerance of the rigidity and uniform-scale checks (float32 files carry ~1e-6 noise).
_RIGID_TOLERANCE = 1e-5
_SCALE_TOLERANCE = 1e-3


def _dqs(  # noqa: ANN202 - registry signature
    rest,  # noqa: ANN001
    weights,  # noqa: ANN001
    indices,  # noqa: ANN001
    transforms,  # noqa: ANN001
    pivot="max_weight",  # noqa: ANN001
    nonrigid="blender",  # noqa: ANN001
    bone_frames="none",  # noqa: ANN001, ARG001 - read by _bone_frames
    bind_matrices=None,  # noqa: ANN001
):
    return dual_quaternion_skinning(
        rest, weights, transforms, indices, pivot, nonrigid, bind_matrices
    )


BONE_FRAMES = ("none", "bind")


def _bone_frames(character, dtype, device, options) -> dict:  # noqa: ANN001
    """``bone_frames="bind"``: each joint's bind frame, the rotation (polar factor) of its inverse
    inverse bind matrix, as the ``bind_matrices`` of the ``blender`` rule. For rigs made in
    Blender the glTF joints keep the bones' axes (Y along the bone), so this with
    ``pivot="running"`` is Blender's Preserve Volume rule exactly, sheared bones included."""
    choice = options.get("bone_frames", "none")
    if choice not in BONE_FRAMES:
        raise TorchskinError(f"bone_frames must be one of {BONE_FRAMES}, got {choice!r}")
    if choice == "none":
        return {}
    bind = torch.linalg.inv(character.inverse_bind_matrices.to(torch.float64))
    frames = bind.clone()
    frames[..., :3, :3] = polar_decomposition(bind[..., :3, :3])[0]
    return {"bind_matrices": frames.to(device=device, dtype=dtype)}


def _dqs_lbs_mix(  # noqa: ANN202 - registry signature
    rest,
    weights,
    indices,
    transforms,
    mix=0.5,
    pivot="max_weight",
    nonrigid="blender",  # noqa: ANN001
    bone_frames="none",  # noqa: ANN001, ARG001 - read by _bone_frames
    bind_matrices=None,  # noqa: ANN001
):
    return blended_skinning(rest, weights, transforms, mix, indices, pivot, nonrigid, bind_matrices)


def _joint_label(names: Sequence[str] | None, joint: int) -> str:
    return repr(names[joint]) if names is not None and joint < len(names) else str(joint)


def _time_label(times: torch.Tensor | None, pose: int) -> str:
    return f"t={float(times[pose]):.6g}" if times is not None else f"pose {pose}"


def _similarity_split(
    transforms: torch.Tensor,
    weights: torch.Tensor,
    indices: torch.Tensor,
    method: str,
    joint_names: Sequence[str] | None = None,
    times: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Rigid parts ``[R_j, t_j / s_j]`` of similarity transforms and each vertex's scale.

    Returns ``(rigid (T, J, 4, 4), scale (T, V) or None)``; ``None`` (and the transforms unchanged)
    when every transform is already rigid.
    """
    linear = transforms[..., :3, :3].double()
    eye = torch.eye(3, dtype=linear.dtype, device=linear.device)
    if bool(((linear.transpose(-1, -2) @ linear - eye).abs() <= _RIGID_TOLERANCE).all()):
        return transforms, None
    rotation, stretch = polar_decomposition(linear)
    scale = stretch.diagonal(dim1=-2, dim2=-1).mean(-1)  # (T, J)
    spread = (stretch - scale[..., None, None] * eye).abs().amax((-1, -2))
    bad = (spread > _SCALE_TOLERANCE * scale.abs()) | (scale <= 0)
    if bool(bad.any()):
        pose, joint = (int(i) for i in bad.nonzero()[0])
        raise ValueCheckError(
            f"method {method!r} needs rigid or uniformly scaled skinning transforms; joint "
            f"{_joint_label(joint_names, joint)} has a non-uniform scale, shear or mirror at "
            f"{_time_label(times, pose)}"
        )
    influence = scale[:, indices]  # (T, V, K)
    vertex_scale = (weights.double() * influence).sum(-1) / weights.double().sum(-1).clamp_min(
        1e-30
    )
    mismatch = (weights > 0) & (
        (influence - vertex_scale[..., None]).abs() > _SCALE_TOLERANCE * vertex_scale[..., None]
    )
    if bool(mismatch.any()):
        pose, vertex, slot = (int(i) for i in mismatch.nonzero()[0])
        raise ValueCheckError(
            f"method {method!r} needs the influences of a vertex to share one uniform scale; "
            f"vertex {vertex} mixes scales {float(influence[pose, vertex].min()):.6g} and "
            f"{float(influence[pose, vertex].max()):.6g} at {_time_label(times, pose)}"
        )
    rigid = torch.zeros_like(transforms)
    rigid[..., :3, :3] = rotation.to(transforms.dtype)
    rigid[..., :3, 3] = transforms[..., :3, 3] / scale.to(transforms.dtype)[..., None]
    rigid[..., 3, 3] = 1.0
    return rigid, vertex_scale.to(transforms.dtype)


def _intrinsic_blend(blend, method, rest, weights, indices, transforms, joint_names, times):  # noqa: ANN001, ANN202
    rigid, scale = _similarity_split(transforms, weights, indices, method, joint_names, times)
    step = pose_step(weights.numel() * 16)
    posed = torch.cat(
        [
            blend(rest[start : start + step], rigid[start : start + step])
            for start in range(0, rigid.shape[0], step)
        ]
    )
    return posed if scale is None else posed * scale.unsqueeze(-1)


def _log_blend(rest, weights, indices, transforms, joint_names=None, times=None):  # noqa: ANN001, ANN202
    def blend(verts, rigid):  # noqa: ANN001, ANN202
        return log_blend_skinning(verts, weights, rigid, indices)

    return _intrinsic_blend(
        blend, "log-blend", rest, weights, indices, transforms, joint_names, times
    )


def _karcher(  # noqa: ANN202 - registry signature
    rest,  # noqa: ANN001
    weights,  # noqa: ANN001
    indices,  # noqa: ANN001
    transforms,  # noqa: ANN001
    iterations=10,  # noqa: ANN001
    space="se3",  # noqa: ANN001
    joint_names=None,  # noqa: ANN001
    times=None,  # noqa: ANN001
):
    def blend(verts, rigid):  # noqa: ANN001, ANN202
        return karcher_blend_skinning(verts, weights, rigid, indices, space, iterations)

    return _intrinsic_blend(
        blend, "karcher", rest, weights, indices, transforms, joint_names, times
    )


# --------------------------------------------------------------------------- differential


class DifferentialRig(NamedTuple):
    """A character's skins as topologically ordered joint trees (see the module docstring).

    Attributes:
        order: ``(J,)`` long, the global joint index of each rig joint (skins concatenated).
        parents: ``(J,)`` long parents in rig order, within each skin, ``-1`` for roots.
        roots: ``(J,)`` long, the rig index of each joint's tree root.
        inverse_bind_matrices: ``(J, 4, 4)`` float64 rigid ``[Q^T, -Q^T p]`` of the bind frames.
        blocks: per skinned node, ``(vertex slice, rig joint slice)``.
    """

    order: torch.Tensor
    parents: torch.Tensor
    roots: torch.Tensor
    inverse_bind_matrices: torch.Tensor
    blocks: list[tuple[slice, slice]]


class DifferentialPose(NamedTuple):
    """Per-pose inputs of differential blending, in rig order.

    Attributes:
        local_rotations: ``(T, J, 3)`` unwrapped local rotation vectors relative to bind, in each
            joint's bind frame.
        local_translations: ``(T, J, 3)`` each joint's translation relative to bind, in bind-space
            axes: ``F_k p_k - p_k`` with ``F_k = S_parent^-1 S_k`` (``S_root / s_root`` at a
            root); 0 where the joint only rotates about its bind position.
        root_scale: ``(T, J)``, a root's uniform scale; 1 for non-roots.
    """

    local_rotations: torch.Tensor
    local_translations: torch.Tensor
    root_scale: torch.Tensor


def differential_rig(character) -> DifferentialRig:  # noqa: ANN001 - torchskin.io.Character
    """The joint trees and rigid bind frames differential blending needs for a character.

    Raises:
        ValueCheckError: on a singular or non-finite inverse bind matrix.
    """
    node_parents = character.node_parents.tolist()
    joint_nodes = character.joint_nodes.tolist()
    order: list[int] = []
    parents: list[int] = []
    roots: list[int] = []
    joint_slices = {}
    for skin in character.skins:
        start = len(order)
        members = sorted(range(skin.joints.start, skin.joints.stop), key=lambda j: joint_nodes[j])
        position: dict[int, int] = {}
        for joint in members:
            node = joint_nodes[joint]
            ancestor = node_parents[node]
            while ancestor >= 0 and ancestor not in position:
                ancestor = node_parents[ancestor]
            parent = position[ancestor] if ancestor >= 0 else -1
            parents.append(parent)
            roots.append(len(order) if parent < 0 else roots[parent])
            position.setdefault(node, len(order))
            order.append(joint)
        joint_slices[skin.index] = slice(start, len(order))
    order_t = torch.tensor(order, dtype=torch.long)
    inverse_bind = character.inverse_bind_matrices.to(torch.float64)[order_t]
    det = torch.linalg.det(inverse_bind[:, :3, :3])
    bad = ~torch.isfinite(inverse_bind).all(-1).all(-1) | (det.abs() < 1e-12)
    if bool(bad.any()):
        joint = order[int(bad.nonzero()[0])]
        raise ValueCheckError(
            f"method 'differential': the inverse bind matrix of joint "
            f"{_joint_label(character.joint_names, joint)} is singular or not finite"
        )
    bind = torch.linalg.inv(inverse_bind)
    frame = polar_decomposition(bind[:, :3, :3])[0]  # Q_k
    rigid = torch.eye(4, dtype=torch.float64).repeat(len(order), 1, 1)
    rigid[:, :3, :3] = frame.transpose(-1, -2)
    rigid[:, :3, 3] = -(frame.transpose(-1, -2) @ bind[:, :3, 3:]).squeeze(-1)
    blocks = [(node.vertices, joint_slices[node.skin]) for node in character.skinned_nodes]
    return DifferentialRig(
        order_t,
        torch.tensor(parents, dtype=torch.long),
        torch.tensor(roots, dtype=torch.long),
        rigid,
        blocks,
    )


def _apply(matrices: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    return (matrices[..., :3, :3] @ points.unsqueeze(-1)).squeeze(-1) + matrices[..., :3, 3]


def differential_pose(
    rig: DifferentialRig,
    transforms: torch.Tensor,
    previous: torch.Tensor | None = None,
    joint_names: Sequence[str] | None = None,
    times: torch.Tensor | None = None,
) -> DifferentialPose:
    """Unwrapped local rotations, translations and root scales from skinning transforms (float64).

    Args:
        rig: from :func:`differential_rig`.
        transforms: ``(T, J, 4, 4)`` skinning transforms over the global joint list.
        previous: ``(J, 3)`` unwrapped local rotations of the sample before the first (to unwrap a
            long sequence chunk by chunk), or None.
        joint_names: global joint names, for error messages.
        times: ``(T,)`` sample times, for error messages.

    Raises:
        ValueCheckError: when a root's skinning transform is not a positive uniform scale times a
            rotation.
    """
    s = transforms.to(torch.float64)[:, rig.order]  # (T, J, 4, 4) in rig order
    linear = s[..., :3, :3]
    rotation, stretch = polar_decomposition(linear)
    scale = stretch.diagonal(dim1=-2, dim2=-1).mean(-1)  # (T, J)
    is_root = rig.parents < 0
    eye = torch.eye(3, dtype=s.dtype)
    spread = (stretch - scale[..., None, None] * eye).abs().amax(-1).amax(-1)
    bad = ((spread > _SCALE_TOLERANCE * scale.abs()) | (scale <= 0)) & is_root
    if bool(bad.any()):
        pose, joint = (int(i) for i in bad.nonzero()[0])
        raise ValueCheckError(
            "method 'differential' needs each root joint's skinning transform to be a rotation "
            f"times a uniform scale; root "
            f"{_joint_label(joint_names, int(rig.order[joint]))} has a non-uniform scale, shear "
            f"or mirror at {_time_label(times, pose)}"
        )
    frame = rig.inverse_bind_matrices[:, :3, :3]  # Q_k^T
    centers = -(frame.transpose(-1, -2) @ rig.inverse_bind_matrices[:, :3, 3:]).squeeze(-1)  # p_k
    parent = rig.parents.clamp_min(0)
    # F_k = S_parent^-1 S_k (the tree's common scale cancels); the root's is S_root / s_root.
    relative = torch.linalg.solve(s[:, parent], s)
    relative_rotation = polar_decomposition(relative[..., :3, :3])[0]
    relative_rotation = torch.where(is_root[:, None, None], rotation, relative_rotation)
    local = so3_log(frame @ relative_rotation @ frame.transpose(-1, -2))  # (T, J, 3)
    if previous is not None:
        local = unwrap_axis_angle(torch.cat([previous.to(local).unsqueeze(0), local]))[1:]
    else:
        local = unwrap_axis_angle(local)
    moved = torch.where(
        is_root[:, None], _apply(s, centers) / scale.unsqueeze(-1), _apply(relative, centers)
    )
    scale = torch.where(is_root, scale, torch.ones_like(scale))
    return DifferentialPose(local, moved - centers, scale)


def _differential(  # noqa: ANN202 - registry signature
    rest,  # noqa: ANN001
    weights,  # noqa: ANN001
    indices,  # noqa: ANN001
    transforms,  # noqa: ANN001
    *,
    rig: DifferentialRig,
    pose: DifferentialPose,
):
    dtype, device = rest.dtype, rest.device
    rank = torch.empty_like(rig.order)
    rank[rig.order] = torch.arange(rig.order.numel())
    rank = rank.to(device)
    posed = torch.empty(rest.shape, dtype=dtype, device=device)
    for vertices, joints in rig.blocks:
        count = joints.stop - joints.start
        local_parents = rig.parents[joints]
        local_parents = torch.where(local_parents >= 0, local_parents - joints.start, local_parents)
        w = weights[vertices]
        local_indices = rank[indices[vertices]] - joints.start
        outside = (w > 0) & ((local_indices < 0) | (local_indices >= count))
        if bool(outside.any()):
            raise SkeletonError(
                "method 'differential': a vertex is weighted to a joint outside its skin"
            )
        local_indices = local_indices.clamp(0, count - 1)
        inverse_bind = rig.inverse_bind_matrices[joints].to(device=device, dtype=dtype)
        rotations = pose.local_rotations[:, joints].to(device=device, dtype=dtype)
        translations = pose.local_translations[:, joints].to(device=device, dtype=dtype)
        # Each vertex's scale: the roots' scales weighted by its weight in each root's subtree.
        root_share = cumulative_weights(w, local_parents, local_indices)
        root_share = root_share * (local_parents < 0).to(device=device, dtype=dtype)
        scale = root_share @ pose.root_scale[:, joints].to(device=device, dtype=dtype).unsqueeze(-1)
        step = pose_step(w.shape[0] * count * 16)
        for start in range(0, rest.shape[0], step):
            part = slice(start, start + step)
            blended = differential_blending_skinning(
                rest[part, vertices],
                w,
                rotations[part],
                local_parents,
                inverse_bind_matrices=inverse_bind,
                indices=local_indices,
                joint_translations=translations[part],
            )
            posed[part, vertices] = scale[part] * blended
    return posed


METHODS: dict[str, SkinningMethod] = {
    "lbs": fitted_skinning("lbs"),  # plain LBS, or fitted weights with --params
    "dqs": _dqs,
    "dqs-lbs-mix": _dqs_lbs_mix,
    "log-blend": _log_blend,
    "karcher": _karcher,
    "differential": _differential,
}
METHOD_OPTIONS: dict[str, dict[str, object]] = {
    "lbs": {},
    "dqs": {"pivot": "max_weight", "nonrigid": "blender", "bone_frames": "none"},
    "dqs-lbs-mix": {
        "mix": 0.5,
        "pivot": "max_weight",
        "nonrigid": "blender",
        "bone_frames": "none",
    },
    "log-blend": {},
    "karcher": {"iterations": 10, "space": "se3"},
    "differential": {},
}
METHOD_HELP = {
    "lbs": "linear blend skinning (sparse top-k weights)",
    "dqs": "dual quaternion skinning (--pivot, --nonrigid, --bone-frames; Blender's Preserve "
    "Volume exactly: --pivot running --bone-frames bind)",
    "dqs-lbs-mix": "(1 - mix) LBS + mix DQS, one mix factor for all vertices (--mix, --pivot, "
    "--nonrigid)",
    "log-blend": "log-exp blend exp(sum w log T) in SE(3); forgets whole turns; needs rigid "
    "transforms or one uniform scale per vertex",
    "karcher": "per-vertex Karcher mean in SE(3), started from DQS (--iterations, --space); "
    "transforms as log-blend",
    "differential": "differential blending of unwrapped local joint rotations (Oztireli 2013); "
    "keeps whole turns when sampled densely (--fps); equals LBS for one-hot weights; drops "
    "scale/shear of non-root joints; a non-uniformly scaled root is an error",
}
CHARACTER_METHODS = frozenset({"log-blend", "karcher", "differential"})
# Methods that need per-character data computed once before posing (bone frames, fitted fields,
# parameters read from a file): name -> prepare(character, dtype=, device=, options=) returning
# extra keyword inputs of the method. Each module that adds a method registers it here.
METHOD_PREPARE: dict[str, Callable[..., dict]] = {}
METHOD_PREPARE.update({"dqs": _bone_frames, "dqs-lbs-mix": _bone_frames})
# Fitted linear models (`torchskin fit`): lbs takes an optional --params (fitted weights; without
# it lbs is unchanged), animation-space and mwe need one. The file is read once, in prepare.
METHODS.update({name: fitted_skinning(name) for name in FIT_MODELS})
METHOD_OPTIONS.update({m: {**METHOD_OPTIONS.get(m, {}), "params": None} for m in FIT_MODELS})
METHOD_HELP["lbs"] += "; --params PARAMS.npz: weights fitted by `torchskin fit --model lbs`"
METHOD_HELP["animation-space"] = "Animation Space (Merry 2006) fitted by `torchskin fit` (--params)"
METHOD_HELP["mwe"] = "multi-weight enveloping (Wang 2002) fitted by `torchskin fit` (--params)"
METHOD_PREPARE.update({name: prepare_fitted(name) for name in FIT_MODELS})
# Deformation primitives (issue 5): per-character bones, endpoint weights and curve bindings are
# built once in prepare (torchskin/deformer_methods.py).
METHODS.update({"stbs": _deformers.stbs_method, "swing-twist": _deformers.swing_twist_method})
METHODS["spline"] = _deformers.spline_method
METHOD_OPTIONS.update(
    {m: {"endpoints": "projection", "blend": "linear"} for m in ("stbs", "swing-twist")}
)
METHOD_OPTIONS["spline"] = {"samples": 8}
METHOD_HELP["stbs"] = (
    "stretchable, twistable bones (Jacobson 2011): stretch and twist spread along each bone by "
    "endpoint weights (--endpoints, --blend)"
)
METHOD_HELP["swing-twist"] = (
    "joint based swing/twist deformers (after Kavan 2012): each joint's twist spread along its "
    "bone, swing blended linearly (--endpoints, --blend)"
)
METHOD_HELP["spline"] = (
    "spline skinning (after Forstmann 2007): curves through the joint chains, rotation "
    "minimising frames corrected for twist (--samples)"
)
METHOD_PREPARE.update({"stbs": _deformers.prepare_bones, "swing-twist": _deformers.prepare_bones})
METHOD_PREPARE["spline"] = _deformers.prepare_spline
# Implicit skinning (issue 7): fields fitted once per character and cached on disk, in prepare
# (torchskin/implicit/methods.py).
METHODS["implicit"] = _implicit.pose_method
METHOD_OPTIONS["implicit"] = dict(_implicit.METHOD_OPTIONS)
METHOD_HELP["implicit"] = (
    "implicit skinning (Vaillant 2013): LBS or DQS (--base) projected onto per-bone HRBF fields, "
    "contact creases, no pass-through at joints (--iterations, --tracking)"
)
METHOD_PREPARE["implicit"] = _implicit.prepare


def sample_times(character, clip=None, times: Sequence[float] | None = None, fps=None):  # noqa: ANN001
    """The sample times (seconds) for a clip: explicit ``times``, a uniform ``fps`` grid over the
    clip's range, or the clip's key times; ``[0.0]`` for the default pose when there is no clip.

    Raises:
        ClipError: on a non-finite time or a non-positive ``fps``.
    """
    if times is not None:
        values = as_times(times)  # the loader's one check: numbers, finite, shape (T,)
        if values.numel() == 0:
            raise ClipError("times must not be empty")
        return values
    if clip is None:
        return torch.zeros(1, dtype=torch.float64)
    if fps is not None:
        if not fps > 0:
            raise ClipError(f"--fps must be positive, got {fps}")
        # Every frame inside [start, end]; the small slack keeps an end that lands on a frame.
        count = int(math.floor((clip.end - clip.start) * fps + 1e-9)) + 1
        return clip.start + torch.arange(count, dtype=torch.float64) / fps
    return torch.as_tensor(clip.key_times, dtype=torch.float64)


def _check_options(method: str, options: dict) -> None:
    if "iterations" in options:
        value = options["iterations"]
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise TorchskinError(f"iterations must be a non-negative integer, got {value!r}")
    if "space" in options and options["space"] not in ("se3", "dual_quaternion"):
        raise TorchskinError(f"space must be 'se3' or 'dual_quaternion', got {options['space']!r}")


def pose_character(
    character,  # noqa: ANN001 - torchskin.io.Character
    clip=None,  # noqa: ANN001 - a Clip, its name or index, or None for the default pose
    times: torch.Tensor | None = None,
    method: str = "lbs",
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
    chunk: int = 512,
    progress: bool = False,
    options: dict | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Posed vertices and skinning transforms of a character at the given times.

    Args:
        character: a loaded :class:`torchskin.io.Character`.
        clip: a clip, its name or index; ``None`` poses the default node transforms.
        times: ``(T,)`` seconds; default the clip's key times. ``differential`` unwraps its joint
            rotations over this sequence, in order.
        method: a key of :data:`METHODS`.
        dtype: computation dtype.
        device: computation device.
        chunk: poses evaluated together (bounds memory on long clips).
        progress: show a progress bar over chunks.
        options: keyword options of the method (see :data:`METHOD_OPTIONS`), e.g.
            ``{"pivot": "first"}`` for ``"dqs"``; ``None`` entries are dropped.

    Returns:
        ``(vertices (T, V, 3), transforms (T, J, 4, 4))`` on ``device``.

    Raises:
        TorchskinError: on an unknown method or option, or a model the method cannot pose (see
            the module docstring).
    """
    if method not in METHODS:
        raise TorchskinError(f"unknown method {method!r}; choose from {sorted(METHODS)}")
    options = {k: v for k, v in (options or {}).items() if v is not None}
    unknown = sorted(set(options) - set(METHOD_OPTIONS[method]))
    if unknown:
        allowed = ", ".join(METHOD_OPTIONS[method]) or "none"
        raise TorchskinError(
            f"method {method!r} takes no option {unknown[0]!r} (options: {allowed})"
        )
    _check_options(method, options)
    clip_obj = None if clip is None else character.clip(clip) if not hasattr(clip, "name") else clip
    if times is None:
        times = sample_times(character, clip_obj)
    times = torch.as_tensor(times, dtype=torch.float64)
    weights = character.joint_weights.to(device=device, dtype=dtype)
    indices = character.joint_indices.to(device=device)
    skin = METHODS[method]
    rig = differential_rig(character) if method == "differential" else None
    prepared: dict = {}
    if method in METHOD_PREPARE:
        prepared = METHOD_PREPARE[method](character, dtype=dtype, device=device, options=options)
    previous = None
    starts = range(0, times.shape[0], chunk)
    if progress and len(starts) > 1:
        from tqdm import tqdm

        starts = tqdm(starts, desc=f"posing ({method})", unit="chunk")
    vertices, transforms = [], []
    for start in starts:
        part = times[start : start + chunk]
        extra: dict = {}
        if rig is not None:
            t64 = character.skinning_transforms(clip_obj, part, dtype=torch.float64)
            pose = differential_pose(rig, t64, previous, character.joint_names, part)
            previous = pose.local_rotations[-1]
            extra = {"rig": rig, "pose": pose}
            t = t64.to(device=device, dtype=dtype)
        else:
            t = character.skinning_transforms(clip_obj, part, dtype=dtype, device=device)
            if method in CHARACTER_METHODS:
                extra = {"joint_names": character.joint_names, "times": part}
        rest = character.rest_vertices_at(clip_obj, part).to(device=device, dtype=dtype)
        vertices.append(skin(rest, weights, indices, t, **options, **extra, **prepared))
        transforms.append(t)
    return torch.cat(vertices), torch.cat(transforms)
