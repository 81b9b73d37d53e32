"""Skeletons and forward kinematics.

A skeleton is a ``(J,)`` long tensor ``parents`` with ``parents[j] < j`` (topological order) and
``-1`` for roots; there may be several roots. Local transforms are ``(..., J, 4, 4)`` column-vector
matrices relative to the parent joint (or to the world for roots).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .. import _kernels
from .._utils import (
    broadcast_shapes,
    check_finite,
    check_float,
    check_same_float,
    check_shape,
    checks_enabled,
)
from ..errors import SkeletonError, ValueCheckError
from .rotation import quaternion_to_matrix

__all__ = [
    "check_parents",
    "depth_levels",
    "topological_order",
    "trs_to_matrix",
    "rigid_inverse",
    "forward_kinematics",
    "skinning_transforms",
]


def _as_parent_list(parents: torch.Tensor | Sequence[int]) -> list[int]:
    if isinstance(parents, torch.Tensor):
        if parents.dim() != 1:
            raise SkeletonError(f"`parents` must have shape (J,), got {tuple(parents.shape)}")
        if parents.dtype.is_floating_point or parents.dtype == torch.bool:
            raise SkeletonError(f"`parents` must hold integers, got dtype {parents.dtype}")
        return [int(p) for p in parents.tolist()]
    return [int(p) for p in parents]


def check_parents(parents: torch.Tensor | Sequence[int]) -> list[int]:
    """Check that ``parents`` is topologically ordered and return it as a list.

    Args:
        parents: ``(J,)`` parent index of each joint, ``-1`` for roots, ``parents[j] < j``.

    Raises:
        SkeletonError: if a parent index is out of range or not before its child.
    """
    plist = _as_parent_list(parents)
    if len(plist) == 0:
        raise SkeletonError("`parents` is empty: a skeleton needs at least one joint")
    for j, p in enumerate(plist):
        if p < -1 or p >= j:
            raise SkeletonError(
                f"`parents` must satisfy -1 <= parents[j] < j (topological order); "
                f"parents[{j}] = {p}"
            )
    return plist


def topological_order(parents: Sequence[int]) -> list[int]:
    """An order of the joints in which every parent comes before its children.

    ``parents`` may be in any order (as in glTF skins); ``-1`` marks roots.

    Raises:
        SkeletonError: on an index out of range or a cycle.
    """
    count = len(parents)
    children: list[list[int]] = [[] for _ in range(count)]
    roots = []
    for j, p in enumerate(parents):
        if p == -1:
            roots.append(j)
        elif 0 <= p < count and p != j:
            children[p].append(j)
        else:
            raise SkeletonError(f"joint {j} has invalid parent {p} (expected -1 or 0..{count - 1})")
    order: list[int] = []
    stack = list(reversed(roots))
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children[j]))
    if len(order) != count:
        missing = sorted(set(range(count)) - set(order))
        raise SkeletonError(f"the skeleton has a cycle through joints {missing[:10]}")
    return order


def depth_levels(parents: torch.Tensor | Sequence[int]) -> list[list[int]]:
    """Joint indices grouped by depth (roots first), for level-parallel kinematics."""
    plist = check_parents(parents)
    depth = [0] * len(plist)
    for j, p in enumerate(plist):
        depth[j] = 0 if p < 0 else depth[p] + 1
    levels: list[list[int]] = [[] for _ in range(max(depth) + 1)]
    for j, d in enumerate(depth):
        levels[d].append(j)
    return levels


def trs_to_matrix(
    translation: torch.Tensor, rotation: torch.Tensor, scale: torch.Tensor
) -> torch.Tensor:
    """Compose ``T * R * S`` (glTF's local transform order) into 4x4 matrices.

    Args:
        translation: ``(..., 3)``.
        rotation: ``(..., 4)`` quaternions, wxyz.
        scale: ``(..., 3)``.

    Returns:
        ``(..., 4, 4)``; the leading dims are the broadcast of the three inputs'.
    """
    check_shape("translation", translation, ("...", 3))
    check_shape("rotation", rotation, ("...", 4))
    check_shape("scale", scale, ("...", 3))
    batch = broadcast_shapes(translation.shape[:-1], rotation.shape[:-1], scale.shape[:-1])
    linear = quaternion_to_matrix(rotation) * scale.unsqueeze(-2)  # R @ diag(s)
    linear = linear.expand(batch + (3, 3))
    translation = translation.expand(batch + (3,))
    bottom = linear.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(batch + (1, 4))
    top = torch.cat([linear, translation.unsqueeze(-1)], dim=-1)
    return torch.cat([top, bottom], dim=-2)


def rigid_inverse(transforms: torch.Tensor) -> torch.Tensor:
    """Inverse of affine 4x4 matrices ``[A t; 0 1]``, ``(..., 4, 4) -> (..., 4, 4)``.

    Uses ``[A^-1, -A^-1 t]``, so it is exact for rotations and also right for scale and shear.

    Raises:
        ValueCheckError: if a 3x3 block is singular.
    """
    check_shape("transforms", transforms, ("...", 4, 4))
    try:
        linear_inv = torch.linalg.inv(transforms[..., :3, :3])
    except torch.linalg.LinAlgError as error:  # a singular 3x3 block (e.g. a zero scale)
        raise ValueCheckError(f"`transforms` are not invertible ({error})") from None
    translation = -(linear_inv @ transforms[..., :3, 3:])
    top = torch.cat([linear_inv, translation], dim=-1)
    return torch.cat([top, transforms[..., 3:, :]], dim=-2)


def forward_kinematics(
    local_transforms: torch.Tensor,
    parents: torch.Tensor | Sequence[int],
    root_transform: torch.Tensor | None = None,
) -> torch.Tensor:
    """World transforms ``G_j = G_parent(j) L_j`` of a skeleton.

    All joints of one depth are composed in one batched matmul, so the Python loop runs over the
    skeleton's depth, never over joints or poses.

    Args:
        local_transforms: ``(..., J, 4, 4)`` local matrices, relative to the parent.
        parents: ``(J,)`` parent indices, ``parents[j] < j``, ``-1`` for roots.
        root_transform: optional ``(..., 4, 4)`` matrix applied before every root (the world
            transform of their common non-joint ancestors).

    Returns:
        ``(..., J, 4, 4)`` world matrices.

    Raises:
        ShapeError: if the shapes disagree with ``parents``.
        SkeletonError: if ``parents`` is not topologically ordered.
        DTypeError: if ``root_transform`` has another dtype or device.
        ValueCheckError: with checks enabled, on non-finite local transforms.
    """
    sizes = check_shape("local_transforms", local_transforms, ("...", "J", 4, 4))
    check_float("local_transforms", local_transforms)
    if root_transform is not None:
        check_shape("root_transform", root_transform, ("...", 4, 4))
        check_same_float(local_transforms=local_transforms, root_transform=root_transform)
    if checks_enabled():
        check_finite("local_transforms", local_transforms)
    levels = depth_levels(parents)
    plist = check_parents(parents)
    if len(plist) != sizes["J"]:
        raise SkeletonError(
            f"`parents` has {len(plist)} joints but `local_transforms` has J={sizes['J']}"
        )
    if root_transform is None and _kernels.available(local_transforms):
        flat = local_transforms.reshape((-1,) + local_transforms.shape[-3:])
        parent_tensor = torch.tensor(plist, dtype=torch.long)
        world = _kernels.fk_forward(
            flat, parent_tensor, lambda x: _forward_kinematics_levels(x, plist, levels, None)
        )
        return world.reshape(local_transforms.shape)
    return _forward_kinematics_levels(local_transforms, plist, levels, root_transform)


def _forward_kinematics_levels(
    local_transforms: torch.Tensor,
    plist: list[int],
    levels: list[list[int]],
    root_transform: torch.Tensor | None,
) -> torch.Tensor:
    """The PyTorch path of :func:`forward_kinematics`: one batched product per depth level."""
    device = local_transforms.device
    roots = torch.tensor(levels[0], device=device)
    world = local_transforms.clone()
    if root_transform is not None:
        check_shape("root_transform", root_transform, ("...", 4, 4))
        rooted = root_transform.unsqueeze(-3) @ local_transforms[..., roots, :, :]
        world = world.expand(rooted.shape[:-3] + world.shape[-3:]).clone()
        world[..., roots, :, :] = rooted
    for level in levels[1:]:
        index = torch.tensor(level, device=device)
        parent_index = torch.tensor([plist[j] for j in level], device=device)
        world[..., index, :, :] = (
            world[..., parent_index, :, :] @ local_transforms[..., index, :, :]
        )
    return world


def skinning_transforms(
    world_transforms: torch.Tensor,
    inverse_bind_matrices: torch.Tensor,
    joint_index: torch.Tensor | None = None,
) -> torch.Tensor:
    """Skinning transforms ``T_j = G_j B_j^-1``.

    Args:
        world_transforms: ``(..., N, 4, 4)`` posed world matrices of the skeleton's nodes.
        inverse_bind_matrices: ``(J, 4, 4)`` or ``(..., J, 4, 4)``, ``B_j^-1``.
        joint_index: optional ``(J,)`` long, which node each skin joint is; default all ``N``.

    Returns:
        ``(..., J, 4, 4)``.

    Raises:
        ShapeError, DTypeError: on inconsistent shapes, dtypes or devices.
        SkeletonError: if ``joint_index`` is out of range.
    """
    sizes = check_shape("world_transforms", world_transforms, ("...", "N", 4, 4))
    check_same_float(world_transforms=world_transforms, inverse_bind_matrices=inverse_bind_matrices)
    if joint_index is not None:
        check_shape("joint_index", joint_index, ("J",))
        if joint_index.dtype.is_floating_point or joint_index.dtype == torch.bool:
            raise SkeletonError(f"`joint_index` must hold integers, got dtype {joint_index.dtype}")
        if joint_index.numel() and not (
            0 <= int(joint_index.min()) and int(joint_index.max()) < sizes["N"]
        ):
            raise SkeletonError(
                f"`joint_index` must lie in [0, {sizes['N'] - 1}], got values in "
                f"[{int(joint_index.min())}, {int(joint_index.max())}]"
            )
        world_transforms = world_transforms[..., joint_index, :, :]
        sizes = {"J": joint_index.shape[0]}
    else:
        sizes = {"J": sizes["N"]}
    check_shape("inverse_bind_matrices", inverse_bind_matrices, ("...", "J", 4, 4), sizes)
    return world_transforms @ inverse_bind_matrices
