"""Implicit skinning of a whole character: the welded rig, the per-frame call, the posing method.

:func:`implicit_rig` prepares, once per rest mesh, everything the per-frame loop needs: the
mesh welded by position (UV seams share one position, so they are projected once and stay
closed), the fitted :class:`~torchskin.implicit.fields.SkinningField` (or a given one), the rest
iso-values ``f(v_i)`` of the welded vertices under exactly the run-time composition, the rest
one-rings with their mean-value weights, and a per-vertex step limit (``max_step_scale`` times
the support radius ``R`` of the vertex's dominant bone; the median ``R`` where that bone has no
field).

:func:`implicit_skinning` then takes base vertices (LBS or DQS of the full mesh), projects the
welded representatives (:func:`~torchskin.implicit.projection.project_to_iso`) and scatters the
result back to every original vertex.

``torchskin pose MODEL --method implicit [--base lbs|dqs] [--iterations N] [--tracking]`` goes
through :func:`prepare` (fits the fields once per character and caches them under the torchskin
cache folder, keyed by a hash of the model file and the fit options) and :func:`pose_method`.
With ``--tracking`` (the 2014 option) each frame starts from the previous frame's result carried
by the bone motion (:func:`~torchskin.implicit.projection.carry_vertices`), in time order; the
first frame starts from the base.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import NamedTuple

import torch

from .._utils import check_shape
from ..errors import TorchskinError, ValueCheckError
from ..functional.weights import check_weights, dense_to_sparse
from .fused import fused_field
from .mesh_ops import RestNeighbourhood, rest_neighbourhood, vertex_normals, weld_vertices
from .projection import ProjectionResult, carry_vertices, project_to_iso

__all__ = [
    "ImplicitRig",
    "implicit_rig",
    "implicit_skinning",
    "BASES",
    "prepare",
    "pose_method",
    "METHOD_OPTIONS",
]

BASES = ("lbs", "dqs")
# Options of `torchskin pose --method implicit` (posing.METHOD_OPTIONS["implicit"]).
METHOD_OPTIONS: dict[str, object] = {"base": "dqs", "iterations": 60, "tracking": False}
# Version of the cached-field format; bump when the fit changes.
_CACHE_VERSION = 1


class ImplicitRig(NamedTuple):
    """What the per-frame loop needs, prepared once (see the module docstring).

    Attributes:
        field: the composed skinning field.
        index_map: ``(V,)`` long welded index of each original vertex.
        first: ``(W,)`` long one original vertex of each welded vertex.
        faces: ``(F, 3)`` long welded faces.
        rest: ``(W, 3)`` welded rest vertices.
        rings: rest one-rings of the welded mesh.
        iso: ``(W,)`` rest iso-values.
        max_step: ``(W,)`` step limits.
        num_joints: ``J``.
    """

    field: torch.nn.Module
    index_map: torch.Tensor
    first: torch.Tensor
    faces: torch.Tensor
    rest: torch.Tensor
    rings: RestNeighbourhood
    iso: torch.Tensor
    max_step: torch.Tensor
    num_joints: int


def _sparse(
    weights: torch.Tensor, indices: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    if indices is not None:
        return weights, indices.long()
    index, values = dense_to_sparse(weights)
    return values, index


def implicit_rig(
    rest_vertices: torch.Tensor,
    faces: torch.Tensor,
    weights: torch.Tensor,
    indices: torch.Tensor | None,
    parents: torch.Tensor,
    rest_joints: torch.Tensor,
    field: torch.nn.Module | None = None,
    weld_tolerance: float = 0.0,
    max_step_scale: float = 0.5,
    **fit_options,  # noqa: ANN003
) -> ImplicitRig:
    """Weld, fit (unless ``field`` is given), and compute iso-values, rings and step limits.

    Args:
        rest_vertices: ``(V, 3)`` rest vertices.
        faces: ``(F, 3)`` triangles.
        weights: ``(V, J)`` dense weights, or ``(V, K)`` with ``indices``.
        indices: optional ``(V, K)`` joint indices.
        parents: ``(J,)`` parent joints (``-1`` for roots).
        rest_joints: ``(J, 3)`` rest joint positions.
        field: a fitted :class:`~torchskin.implicit.fields.SkinningField`; None fits one with
            :func:`~torchskin.implicit.fields.fit_skinning_field` and ``fit_options``.
        weld_tolerance: see :func:`~torchskin.implicit.mesh_ops.weld_vertices`.
        max_step_scale: step limit in support radii of the vertex's dominant bone.
        **fit_options: options of :func:`~torchskin.implicit.fields.fit_skinning_field`.

    Returns:
        An :class:`ImplicitRig` in the dtype and on the device of ``rest_vertices``.

    Raises:
        ShapeError: on inconsistent shapes.
    """
    from .fields import fit_skinning_field
    from .parts import dominant_joints

    sizes = check_shape("rest_vertices", rest_vertices, ("V", 3))
    check_shape("faces", faces, ("F", 3))
    check_shape("parents", torch.as_tensor(parents), ("J",), sizes)
    check_shape("rest_joints", rest_joints, ("J", 3), sizes)
    check_weights(weights, indices)
    if not (isinstance(max_step_scale, int | float) and max_step_scale > 0):
        raise ValueCheckError(f"max_step_scale must be positive, got {max_step_scale!r}")
    dtype, device = rest_vertices.dtype, rest_vertices.device
    values, index = _sparse(weights, indices)
    parents = torch.as_tensor(parents, dtype=torch.long)
    if field is None:
        field = fit_skinning_field(
            rest_vertices.double(),
            faces,
            values.double(),
            index,
            parents,
            rest_joints.double(),
            **fit_options,
        )
    field = field.to(device)
    welded, welded_faces, index_map = weld_vertices(rest_vertices, faces, weld_tolerance)
    first = torch.full((welded.shape[0],), index_map.numel(), dtype=torch.long, device=device)
    first = first.scatter_reduce(
        0, index_map, torch.arange(index_map.numel(), device=device), "amin", include_self=True
    )
    joints = int(sizes["J"])
    identity = torch.eye(4, dtype=dtype, device=device).expand(1, joints, 4, 4)
    with torch.no_grad():
        iso = field.evaluate(welded[None], identity)[0][0].to(dtype)
    rings = rest_neighbourhood(welded, welded_faces)
    # Step limit from the support radius of each vertex's dominant bone.
    radius = field.radius.to(device=device, dtype=dtype)
    median = radius.median() if radius.numel() else welded.new_tensor(1.0)
    by_joint = torch.full((joints,), float(median), dtype=dtype, device=device)
    by_joint[field.bones.to(device)] = radius
    dominant = dominant_joints(values[first].to(dtype), index[first])
    max_step = max_step_scale * by_joint[dominant.to(device)]
    return ImplicitRig(field, index_map, first, welded_faces, welded, rings, iso, max_step, joints)


def implicit_skinning(
    rig: ImplicitRig,
    base_vertices: torch.Tensor,
    transforms: torch.Tensor,
    start: torch.Tensor | None = None,
    **options,  # noqa: ANN003
) -> tuple[torch.Tensor, ProjectionResult]:
    """Project base-skinned vertices onto the rest iso-values of the posed field.

    Args:
        rig: from :func:`implicit_rig`.
        base_vertices: ``(B, V, 3)`` LBS or DQS of the full mesh (the fallback positions).
        transforms: ``(B, J, 4, 4)`` skinning transforms.
        start: optional ``(B, W, 3)`` welded start positions (tracking); default the base.
        **options: options of :func:`~torchskin.implicit.projection.project_to_iso`
            (``max_step`` defaults to the rig's per-vertex limits).

    Returns:
        ``(vertices (B, V, 3), result)``: the result's tensors are per welded vertex
        (``result.status[:, rig.index_map]`` gives them per original vertex).
    """
    sizes = check_shape("base_vertices", base_vertices, ("B", "V", 3))
    check_shape("transforms", transforms, ("B", rig.num_joints, 4, 4), sizes)
    dtype, device = base_vertices.dtype, base_vertices.device
    field = rig.field

    def evaluate(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return field.evaluate(points, transforms)

    # The fused C path runs the whole loop in one call where it is exact (CPU inference, max).
    fused = fused_field(field, base_vertices, transforms)
    base = base_vertices.index_select(1, rig.first.to(device))  # 2x faster than [:, first]
    begin = base if start is None else start
    options.setdefault("max_step", rig.max_step.to(device=device, dtype=dtype))
    result = project_to_iso(
        evaluate if fused is None else fused,
        begin,
        rig.iso.to(device=device, dtype=dtype),
        rig.rings,
        fallback=base,
        normals=vertex_normals(begin, rig.faces.to(device)),
        **options,
    )
    return result.vertices.index_select(1, rig.index_map.to(device)), result


# --------------------------------------------------------------------------- posing method


def _model_hash(path: Path, options: dict) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    digest.update(json.dumps({"version": _CACHE_VERSION, **options}, sort_keys=True).encode())
    return digest.hexdigest()[:24]


def _fitted_field(character, fit_options: dict):  # noqa: ANN001, ANN202
    """The character's field: from the cache when the model file and options match, else fitted
    and cached (the cache is skipped when the model has no file)."""
    from ..assets import _cache_dir
    from .fields import SkinningField, fit_skinning_field
    from .parts import character_skeleton

    path = getattr(character, "path", None)
    cache = None
    if path is not None and Path(path).is_file():
        cache = _cache_dir() / "implicit" / f"{_model_hash(Path(path), fit_options)}.npz"
        if cache.is_file():
            try:
                return SkinningField.load(cache), True
            except (OSError, ValueError, KeyError):
                cache.unlink(missing_ok=True)  # a damaged cache entry: fit again
    parents, rest_joints = character_skeleton(character)
    field = fit_skinning_field(
        character.rest_vertices.double(),
        character.faces,
        character.joint_weights.double(),
        character.joint_indices,
        parents,
        rest_joints,
        **fit_options,
    )
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        field.save(cache)
    return field, False


def prepare(character, dtype=torch.float32, device=None, options=None) -> dict:  # noqa: ANN001
    """``posing.METHOD_PREPARE["implicit"]``: the character's :class:`ImplicitRig` (fitted once,
    cached on disk) and a tracking state."""
    from .parts import character_skeleton

    options = dict(options or {})
    base = options.get("base", METHOD_OPTIONS["base"])
    if base not in BASES:
        raise TorchskinError(f"base must be one of {', '.join(BASES)}, got {base!r}")
    field, _ = _fitted_field(character, {})
    parents, rest_joints = character_skeleton(character)
    rig = implicit_rig(
        character.rest_vertices.to(device=device, dtype=dtype),
        character.faces.to(device),
        character.joint_weights.to(device=device, dtype=dtype),
        character.joint_indices.to(device),
        parents,
        rest_joints.to(device=device, dtype=dtype),
        field=field,
    )
    return {"rig": rig, "state": {}}


def pose_method(  # noqa: ANN201 - registry signature
    rest,  # noqa: ANN001
    weights,  # noqa: ANN001
    indices,  # noqa: ANN001
    transforms,  # noqa: ANN001
    base="dqs",  # noqa: ANN001
    iterations=60,  # noqa: ANN001
    tracking=False,  # noqa: ANN001
    *,
    rig: ImplicitRig,
    state: dict | None = None,
):
    """``posing.METHODS["implicit"]``: base skinning, then projection (see the module docstring)."""
    from ..functional.dqs import dual_quaternion_skinning
    from ..functional.lbs import linear_blend_skinning

    if base not in BASES:
        raise TorchskinError(f"base must be one of {', '.join(BASES)}, got {base!r}")
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0:
        raise TorchskinError(f"iterations must be a non-negative integer, got {iterations!r}")
    if base == "lbs":
        posed = linear_blend_skinning(rest, weights, transforms, indices)
    else:
        posed = dual_quaternion_skinning(rest, weights, transforms, indices)
    if not tracking:
        return implicit_skinning(rig, posed, transforms, iterations=iterations)[0]
    state = {} if state is None else state
    frames = []
    values, index = weights, indices
    for frame in range(transforms.shape[0]):
        t = transforms[frame : frame + 1]
        base_frame = posed[frame : frame + 1]
        start = None
        if "vertices" in state:
            start = carry_vertices(
                state["vertices"],
                state["transforms"],
                t,
                values[rig.first.to(values.device)],
                index[rig.first.to(index.device)],
                fallback=base_frame[:, rig.first.to(base_frame.device)],
            )
        out, result = implicit_skinning(rig, base_frame, t, start, iterations=iterations)
        state["vertices"], state["transforms"] = result.vertices, t
        frames.append(out)
    return torch.cat(frames)
