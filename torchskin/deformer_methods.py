"""The deformation primitives as posing methods: ``stbs``, ``swing-twist`` and ``spline``.

Registered in :data:`torchskin.posing.METHODS` (``torchskin pose MODEL --method stbs``). Each has a
``prepare`` function (:data:`torchskin.posing.METHOD_PREPARE`) that builds the per-character rig
data once:

- **rest skeleton** (:func:`rest_skeleton`): each joint's rest position is the translation of the
  inverse of its inverse bind matrix (the bind pose); its parent is its nearest ancestor node that
  is a joint of the same skin (the joint trees of :func:`torchskin.posing.differential_rig`),
  given over the character's global joint list;
- **bones** (:func:`~torchskin.functional.bones.bone_segments`, leaves continue their parent's
  direction by its length, joints with several children are rigid bones);
- **endpoint weights** (``stbs``, ``swing-twist``; option ``endpoints``): ``"projection"`` (the
  default, cheap) or ``"harmonic"`` (a cotangent-Laplacian solve on the welded mesh,
  :meth:`Character.welded`, per bone on its support), cached on disk under the torchskin cache
  folder (``$TORCHSKIN_CACHE``, see :mod:`torchskin.assets`) in ``deformers/``, keyed by the
  SHA-256 of the model file;
- **chains and curve binding** (``spline``; option ``samples`` per segment).

``stbs`` and ``swing-twist`` take ``blend``: ``"linear"`` (default) or ``"dual_quaternion"``
(:func:`~torchskin.functional.bones.twisted_bone_blend`).

The methods take the skinning transforms of the clip as the pose, so animated translations of
child joints stretch bones (STBS, spline) and twists about bone axes are spread along the bones.
``spline`` binds the character's rest mesh once: morph targets (``rest_vertices_at``) move only
the rigidly skinned joints' vertices there.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch

from ._chunks import pose_step
from .errors import TorchskinError
from .functional.bones import (
    Bones,
    bone_segments,
    harmonic_endpoint_weights,
    projection_endpoint_weights,
)
from .functional.spline import spline_bind, spline_chains, spline_skinning
from .functional.stbs import stretchable_twistable_bones
from .functional.swing_twist import swing_twist_skinning

__all__ = [
    "ENDPOINTS",
    "BLENDS",
    "rest_skeleton",
    "endpoint_weights",
    "prepare_bones",
    "prepare_spline",
    "stbs_method",
    "swing_twist_method",
    "spline_method",
]

ENDPOINTS = ("projection", "harmonic")
BLENDS = ("linear", "dual_quaternion")
_CACHE_VERSION = "1"


def rest_skeleton(character) -> tuple[torch.Tensor, torch.Tensor]:  # noqa: ANN001 - Character
    """Rest joint positions ``(J, 3)`` float64 and parents ``(J,)`` over the global joint list."""
    from .posing import differential_rig

    rig = differential_rig(character)
    bind = torch.linalg.inv(character.inverse_bind_matrices.to(torch.float64))
    joints = bind[:, :3, 3].clone()
    parents = torch.full((character.num_joints,), -1, dtype=torch.long)
    order = rig.order
    has_parent = rig.parents >= 0
    parents[order[has_parent]] = order[rig.parents[has_parent]]
    return joints, parents


def _file_hash(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _cache_path(character, endpoints: str) -> Path | None:  # noqa: ANN001
    from .assets import _cache_dir

    path = getattr(character, "path", None)
    if path is None or not Path(path).is_file():
        return None
    key = hashlib.sha256(
        f"{_file_hash(Path(path))}|{endpoints}|cotangent|{_CACHE_VERSION}".encode()
    ).hexdigest()[:32]
    return _cache_dir() / "deformers" / f"endpoints-{key}.npz"


def endpoint_weights(character, bones: Bones, endpoints: str = "projection") -> torch.Tensor:  # noqa: ANN001
    """Endpoint weights ``(V, K)`` float64 of each vertex's influences (the character's layout).

    ``"harmonic"`` is solved on the welded mesh and cached on disk (see the module docstring).

    Raises:
        TorchskinError: on an unknown ``endpoints``.
    """
    if endpoints not in ENDPOINTS:
        raise TorchskinError(f"endpoints must be one of {', '.join(ENDPOINTS)}, got {endpoints!r}")
    indices = character.joint_indices.long()
    rest = character.rest_vertices.to(torch.float64)
    if endpoints == "projection":
        return projection_endpoint_weights(rest, bones, indices)
    cache = _cache_path(character, endpoints)
    if cache is not None and cache.is_file():
        with np.load(cache) as data:
            values = torch.from_numpy(data["endpoint_weights"])
        if values.shape == indices.shape:
            return values
    welded, faces, index_map = character.welded()
    count = welded.shape[0]
    dense = torch.zeros(rest.shape[0], bones.starts.shape[0], dtype=torch.float64)
    dense.scatter_add_(1, indices, character.joint_weights.to(torch.float64))
    # the support of a welded vertex: any of its copies' weights
    support = torch.zeros(count, dense.shape[1], dtype=torch.float64)
    support.index_add_(0, index_map, dense)
    e = harmonic_endpoint_weights(welded.to(torch.float64), faces, bones, support, "cotangent")
    values = e[index_map].gather(1, indices)
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        temporary = cache.with_suffix(".tmp.npz")
        np.savez(temporary, endpoint_weights=values.numpy())
        temporary.replace(cache)
    return values


def prepare_bones(character, dtype=torch.float32, device=None, options=None) -> dict:  # noqa: ANN001
    """``METHOD_PREPARE`` entry of ``stbs`` and ``swing-twist``: bones and endpoint weights."""
    options = options or {}
    joints, parents = rest_skeleton(character)
    bones = bone_segments(joints, parents)
    e = endpoint_weights(character, bones, options.get("endpoints", "projection"))
    bones = Bones(
        *(
            t.to(device=device, dtype=dtype) if t.is_floating_point() else t.to(device)
            for t in bones
        )
    )
    return {"bones": bones, "endpoint_weights": e.to(device=device, dtype=dtype)}


def prepare_spline(character, dtype=torch.float32, device=None, options=None) -> dict:  # noqa: ANN001
    """``METHOD_PREPARE`` entry of ``spline``: chains and the rest binding."""
    options = options or {}
    samples = options.get("samples", 8)
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise TorchskinError(f"samples must be a positive integer, got {samples!r}")
    joints, parents = rest_skeleton(character)
    rig = spline_chains(joints, parents, samples=samples)
    binding, normals = spline_bind(
        character.rest_vertices.to(torch.float64),
        rig,
        character.joint_indices.long(),
        character.joint_weights,
    )

    def move(t: torch.Tensor) -> torch.Tensor:
        return t.to(device=device, dtype=dtype) if t.is_floating_point() else t.to(device)

    rig = type(rig)(*(move(t) if torch.is_tensor(t) else t for t in rig))
    binding = type(binding)(*(move(t) for t in binding))
    return {"rig": rig, "binding": binding, "rest_normals": move(normals)}


def _chunked(fn, transforms: torch.Tensor, per_pose: int) -> torch.Tensor:  # noqa: ANN001
    step = pose_step(per_pose)
    return torch.cat([fn(start, start + step) for start in range(0, transforms.shape[0], step)])


def _check_blend(blend: str) -> None:
    if blend not in BLENDS:
        raise TorchskinError(f"blend must be one of {', '.join(BLENDS)}, got {blend!r}")


def stbs_method(  # noqa: ANN201 - registry signature
    rest,  # noqa: ANN001
    weights,  # noqa: ANN001
    indices,  # noqa: ANN001
    transforms,  # noqa: ANN001
    *,
    bones,  # noqa: ANN001
    endpoint_weights,  # noqa: ANN001
    endpoints=None,  # noqa: ANN001, ARG001 - used by prepare
    blend="linear",  # noqa: ANN001
):
    """``METHODS["stbs"]``: stretchable and twistable bones over a clip's poses."""
    _check_blend(blend)

    def run(a: int, b: int) -> torch.Tensor:
        return stretchable_twistable_bones(
            rest[a:b], weights, transforms[a:b], bones, endpoint_weights, indices, blend=blend
        )

    return _chunked(run, transforms, weights.numel() * 24)


def swing_twist_method(  # noqa: ANN201 - registry signature
    rest,  # noqa: ANN001
    weights,  # noqa: ANN001
    indices,  # noqa: ANN001
    transforms,  # noqa: ANN001
    *,
    bones,  # noqa: ANN001
    endpoint_weights,  # noqa: ANN001
    endpoints=None,  # noqa: ANN001, ARG001 - used by prepare
    blend="linear",  # noqa: ANN001
):
    """``METHODS["swing-twist"]``: joint-based swing/twist deformers over a clip's poses."""
    _check_blend(blend)

    def run(a: int, b: int) -> torch.Tensor:
        return swing_twist_skinning(
            rest[a:b], weights, transforms[a:b], bones, endpoint_weights, indices, blend=blend
        )

    return _chunked(run, transforms, weights.numel() * 24)


def spline_method(rest, weights, indices, transforms, *, rig, binding, rest_normals, samples=None):  # noqa: ANN001, ANN201, ARG001
    """``METHODS["spline"]``: spline skinning over a clip's poses (one rest binding)."""
    del samples

    def run(a: int, b: int) -> torch.Tensor:
        return spline_skinning(
            rest[a:b], weights, transforms[a:b], rig, binding, rest_normals, indices
        )

    return _chunked(run, transforms, weights.numel() * 40)
