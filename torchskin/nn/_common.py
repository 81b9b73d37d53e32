"""Helpers shared by the layers: tensor coercion and the checked rest-data buffers."""

from __future__ import annotations

import torch
from torch import nn

from .._utils import check_finite, check_same_float, check_shape, checks_enabled
from ..functional.weights import check_weights


def _as_float_tensor(x: torch.Tensor | object, dtype: torch.dtype | None = None) -> torch.Tensor:
    tensor = torch.as_tensor(x)
    if not tensor.dtype.is_floating_point:
        tensor = tensor.to(torch.get_default_dtype())
    return tensor if dtype is None else tensor.to(dtype)


def _skin_buffers(
    layer: nn.Module,
    rest_vertices: torch.Tensor,
    weights: torch.Tensor,
    indices: torch.Tensor | None,
) -> None:
    """Check and register ``rest_vertices``, ``weights`` and ``indices`` as buffers."""
    rest_vertices = _as_float_tensor(rest_vertices)
    weights = _as_float_tensor(weights, rest_vertices.dtype)
    sizes = check_shape("rest_vertices", rest_vertices, ("V", 3))
    check_shape("weights", weights, ("V", "K"), sizes)
    check_weights(weights, indices)
    if checks_enabled():
        check_finite("rest_vertices", rest_vertices)
    layer.register_buffer("rest_vertices", rest_vertices)
    layer.register_buffer("weights", weights)
    layer.register_buffer("indices", None if indices is None else torch.as_tensor(indices).long())


def rederive_after_load(module: nn.Module, incompatible_keys: object) -> None:  # noqa: ARG001
    """``load_state_dict`` post hook: derive a layer's tables from the rest data just loaded.

    A module-level function (not a lambda), so the layers stay picklable.
    """
    module._derive_tables()


def kernel_transforms(
    rest_vertices: torch.Tensor, transforms: torch.Tensor
) -> tuple[int, torch.Tensor]:
    """``(J, transforms (B, J, 4, 4))`` for a kernel call: the shape and dtype checked against the
    rest data, leading dimensions flattened (the same tensor when there was one). The common
    ``(B, J, 4, 4)`` case of the rest data's dtype is checked inline: a one-pose SMPL call takes
    35-60 us, and the general checks and reshapes had added about 10."""
    shape = transforms.shape
    if len(shape) == 4 and shape[2] == 4 and shape[3] == 4:
        if transforms.dtype == rest_vertices.dtype:
            return shape[1], transforms
    joints = check_shape("transforms", transforms, ("...", "J", 4, 4))["J"]
    check_same_float(rest_vertices=rest_vertices, transforms=transforms)
    return joints, transforms.reshape((-1, joints, 4, 4))


def unflatten_posed(
    posed: torch.Tensor, flat: torch.Tensor, transforms: torch.Tensor
) -> torch.Tensor:
    """A kernel's ``(B, V, 3)`` result with the leading dimensions of ``transforms`` again."""
    if flat is transforms:
        return posed
    return posed.reshape(transforms.shape[:-3] + posed.shape[-2:])
