"""``torchskin pose --normals none|classic|correct|exact|recomputed``: skinned normals.

- ``classic``: the cofactor of the blended 3x3 (``lbs``), the blended rotation (``dqs``), the
  mix of both (``dqs-lbs-mix``);
- ``correct``: the normals of the Jacobian with the weight gradients and the edge terms (the
  weight change along each edge of the mesh), in closed form, for the same three methods;
- ``exact``: the same Jacobian from Jacobian-vector products of the method itself (any
  differentiable method of :data:`torchskin.posing.METHODS`, called through the registry);
- ``recomputed``: the area-weighted vertex normals of the posed, welded mesh.

Rest normals are the file's (``Character.normals``) when it has them, else the area-weighted
vertex normals of the welded rest mesh (:meth:`Character.welded`, within each skinned node);
weight gradients are formed on the welded mesh. The normals go to the ``.npz`` as ``normals``
``(T, V, 3)`` and into per-frame mesh outputs.
"""

from __future__ import annotations

import argparse

import torch

__all__ = [
    "NORMALS",
    "ANALYTIC_METHODS",
    "add_pose_arguments",
    "check_normals_request",
    "character_surface",
    "character_welding",
    "pose_normals",
]

NORMALS = ("none", "classic", "correct", "exact", "recomputed")
# Methods with analytic classic/correct normals.
ANALYTIC_METHODS = ("lbs", "dqs", "dqs-lbs-mix")
# Poses per exact-normal chunk (two jvps hold a few copies of the per-influence terms).
_EXACT_CHUNK = 32


def add_pose_arguments(pose: argparse.ArgumentParser) -> None:
    """Add ``--normals`` to ``pose``."""
    pose.add_argument(
        "--normals",
        choices=NORMALS,
        default="none",
        help="also write vertex normals: classic (blended 3x3 / rotation) or correct (with the "
        "weight gradients) for lbs, dqs, dqs-lbs-mix; exact (Jacobian-vector products of the "
        "method) or recomputed (from the posed mesh) for every method",
    )


def check_normals_request(kind: str, method: str, out: str) -> None:
    """Refuse a normal kind that does not apply to ``method`` or ``out`` before any work.

    Raises:
        CommandError: one line naming the problem.
    """
    from .cli import CommandError

    if kind in ("classic", "correct") and method not in ANALYTIC_METHODS:
        raise CommandError(
            f"--normals {kind} applies to --method {', '.join(ANALYTIC_METHODS)}; use --normals "
            f"exact or recomputed with --method {method}"
        )
    lower = out.lower()
    if (lower.endswith(".glb") or lower.endswith(".gltf")) and "{frame}" not in out:
        raise CommandError(
            "--normals: a .glb/.gltf animation does not carry normals; write .npz or per-frame "
            "meshes (--out frame_{frame}.obj)"
        )


def character_welding(character) -> torch.Tensor:  # noqa: ANN001
    """``(V,)`` welded vertex of each vertex: :meth:`Character.welded` within each skinned node.

    Vertices at the same rest position in different skinned nodes (instances of one mesh, as in
    RecursiveSkeletons) move apart when posed, so they are never merged.
    """
    index_map = character.welded()[2]
    node = torch.zeros_like(index_map)
    for number, skinned in enumerate(character.skinned_nodes):
        node[skinned.vertices] = number
    return torch.unique(torch.stack([index_map, node], 1), dim=0, return_inverse=True)[1]


def character_surface(character, dtype: torch.dtype, device: torch.device | str | None):  # noqa: ANN001, ANN201
    """The :class:`~torchskin.functional.normals.SkinnedSurface` of a loaded character."""
    from .functional.normals import skinned_surface

    index_map = character_welding(character)
    normals = None if character.normals is None else character.normals.double()
    surface = skinned_surface(
        character.rest_vertices.double(),
        character.faces,
        character.joint_weights.double(),
        character.joint_indices,
        normals=normals,
        index_map=index_map,
    )
    return type(surface)(
        *(
            x.to(device=device, dtype=dtype) if x.dtype.is_floating_point else x.to(device)
            for x in surface
        )
    )


def _options(method: str, given: dict) -> dict:
    from .posing import METHOD_OPTIONS

    options = dict(METHOD_OPTIONS[method])
    options.update({k: v for k, v in given.items() if v is not None})
    return options


def _exact_extras(character, method, clip, times, transforms, options, dtype, device):  # noqa: ANN001, ANN202
    """Keyword inputs of a registry method beyond ``(rest, weights, indices, transforms)``."""
    from .errors import TorchskinError
    from .posing import (
        CHARACTER_METHODS,
        METHOD_PREPARE,
        differential_pose,
        differential_rig,
    )

    extra: dict = {}
    if method == "differential":
        rig = differential_rig(character)
        t64 = character.skinning_transforms(clip, times, dtype=torch.float64)
        extra = {
            "rig": rig,
            "pose": differential_pose(rig, t64, None, character.joint_names, times),
        }
    elif method in CHARACTER_METHODS:
        extra = {"joint_names": character.joint_names, "times": times}
    if method in METHOD_PREPARE:
        prepared = METHOD_PREPARE[method](character, dtype=dtype, device=device, options=options)
        count = character.num_vertices
        per_vertex = [
            name
            for name, value in prepared.items()
            if isinstance(value, torch.Tensor) and value.dim() > 0 and value.shape[0] == count
        ]
        if per_vertex:
            raise TorchskinError(
                f"--normals exact: method {method!r} reads per-vertex data other than the skin "
                f"weights ({', '.join(per_vertex)}), whose variation over the surface the "
                "Jacobian-vector product cannot see; use --normals recomputed"
            )
        extra.update(prepared)
    return extra


def pose_normals(
    character,  # noqa: ANN001 - torchskin.io.Character
    kind: str,
    method: str,
    clip,  # noqa: ANN001 - a Clip or None
    times: torch.Tensor,
    vertices: torch.Tensor,
    transforms: torch.Tensor,
    options: dict | None = None,
) -> torch.Tensor:
    """Normals ``(T, V, 3)`` of a posed character, in the dtype and device of ``vertices``.

    Args:
        character: the loaded character.
        kind: ``"classic"``, ``"correct"``, ``"exact"`` or ``"recomputed"``.
        method: a key of :data:`torchskin.posing.METHODS`.
        clip: the posed clip, or ``None``.
        times: ``(T,)`` sample times.
        vertices: ``(T, V, 3)`` posed vertices (for ``recomputed``).
        transforms: ``(T, J, 4, 4)`` skinning transforms over all joints.
        options: the method's options given on the command line.

    Raises:
        TorchskinError: when the kind does not apply to the method.
    """
    from .errors import TorchskinError
    from .functional import normals as fn
    from .posing import METHODS

    dtype, device = vertices.dtype, vertices.device
    if kind == "recomputed":
        index_map = character_welding(character).to(device)
        return fn.vertex_normals(vertices, character.faces.to(device), index_map=index_map)
    if kind in ("classic", "correct") and method not in ANALYTIC_METHODS:
        raise TorchskinError(f"--normals {kind} does not apply to --method {method}")
    options = _options(method, options or {})
    surface = character_surface(character, dtype, device)
    n, w, idx, g = surface.normals, surface.weights, surface.indices, surface.gradients
    edges = surface.edge_terms
    t = transforms.to(dtype=dtype, device=device)
    dqs = {k: options[k] for k in ("pivot", "nonrigid") if k in options}
    if kind in ("classic", "correct"):
        from .posing import METHOD_PREPARE

        if options.get("params") is not None:
            raise TorchskinError(
                f"--normals {kind} uses the model's own skin weights, not --params; use --normals "
                "recomputed"
            )
        if method in METHOD_PREPARE:  # bone frames of --bone-frames bind
            prepared = METHOD_PREPARE[method](
                character, dtype=dtype, device=device, options=options
            )
            dqs["bind_matrices"] = prepared.get("bind_matrices")
    rest = character.rest_vertices_at(clip, times).to(device=device, dtype=dtype)
    if kind == "classic":
        if method == "lbs":
            return fn.lbs_classic_normals(n, w, t, idx)
        if method == "dqs":
            return fn.dqs_classic_normals(n, w, t, idx, **dqs)
        return fn.blended_classic_normals(n, w, t, options["mix"], idx, **dqs)
    if kind == "correct":
        if method == "lbs":
            return fn.lbs_correct_normals(rest, n, w, g, t, idx, edges)
        if method == "dqs":
            return fn.dqs_correct_normals(rest, n, w, g, t, idx, edge_terms=edges, **dqs)
        mix = options["mix"]
        return fn.blended_correct_normals(rest, n, w, g, t, mix, idx, edge_terms=edges, **dqs)
    if kind != "exact":
        raise TorchskinError(f"unknown --normals {kind!r}; choose from {', '.join(NORMALS)}")
    skin = METHODS[method]
    extra = _exact_extras(character, method, clip, times, t, options, dtype, device)
    chunks = []
    for start in range(0, t.shape[0], _EXACT_CHUNK):
        part = slice(start, start + _EXACT_CHUNK)
        chunk_extra = {k: (v[part] if k == "times" else v) for k, v in extra.items() if k != "pose"}
        if "pose" in extra:
            chunk_extra["pose"] = type(extra["pose"])(*(x[part] for x in extra["pose"]))

        def deform(v: torch.Tensor, weights: torch.Tensor, part=part, extra=chunk_extra):  # noqa: ANN001, ANN202
            return skin(v, weights, idx, t[part], **options, **extra)

        try:
            chunks.append(fn.exact_normals(deform, rest[part], n, w, g, edge_terms=edges))
        except TorchskinError as error:
            raise TorchskinError(f"--normals exact with --method {method}: {error}") from None
    return torch.cat(chunks)
