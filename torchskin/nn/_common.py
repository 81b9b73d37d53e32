"""Helpers shared by the layers: tensor coercion and the checked rest-data buffers."""

from __future__ import annotations

import torch
from torch import nn

from .._utils import check_finite, check_shape, checks_enabled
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
