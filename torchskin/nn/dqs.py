"""Dual quaternion skinning and the per-vertex LBS/DQS mix."""

from __future__ import annotations

import torch
from torch import nn

from .. import _kernels
from .._utils import check_finite, check_shape, checks_enabled, eps_for
from ..errors import WeightsError
from ..functional.dqs import (
    NONRIGID_RULES,
    PIVOTS,
    _check_option,
    _pivot_joints,
    blended_skinning,
    dual_quaternion_skinning,
    fused_with_gradients,
)
from ..functional.weights import check_weights, nonzero_influences
from ._common import _as_float_tensor, kernel_transforms, rederive_after_load, unflatten_posed

__all__ = ["DualQuaternionSkinning", "LinearDualQuaternionMix"]


class DualQuaternionSkinning(nn.Module):
    """Dual quaternion skinning of a fixed rest mesh (see :mod:`torchskin.functional.dqs`).

    Args:
        rest_vertices: ``(V, 3)`` rest positions.
        weights: ``(V, J)`` dense weights, or ``(V, K)`` values of the sparse form with ``indices``.
        indices: optional ``(V, K)`` joint indices of sparse weights.
        pivot: antipodality rule, ``"max_weight"`` (default), ``"first"`` or ``"running"``.
        nonrigid: rule for scaled or sheared bones, ``"blender"`` (default) or ``"two_phase"``.
        bind_matrices: optional ``(J, 4, 4)`` bone rest frames for the ``"blender"`` rule.

    Shape:
        - forward input ``transforms``: ``(..., J, 4, 4)`` skinning transforms ``G_j B_j^-1``;
        - output: ``(..., V, 3)``.

    Example:
        >>> import torch
        >>> from torchskin.nn import DualQuaternionSkinning
        >>> layer = DualQuaternionSkinning(torch.zeros(5, 3), torch.full((5, 2), 0.5))
        >>> layer(torch.eye(4).expand(3, 2, 4, 4)).shape
        torch.Size([3, 5, 3])
    """

    def __init__(
        self,
        rest_vertices: torch.Tensor,
        weights: torch.Tensor,
        indices: torch.Tensor | None = None,
        pivot: str = "max_weight",
        nonrigid: str = "blender",
        bind_matrices: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        rest_vertices = _as_float_tensor(rest_vertices)
        weights = _as_float_tensor(weights, rest_vertices.dtype)
        sizes = check_shape("rest_vertices", rest_vertices, ("V", 3))
        check_shape("weights", weights, ("V", "K"), sizes)
        check_weights(weights, indices)
        if checks_enabled():
            check_finite("rest_vertices", rest_vertices)
        _check_option("pivot", pivot, PIVOTS)
        _check_option("non-rigid rule", nonrigid, NONRIGID_RULES)
        self.pivot = pivot
        self.nonrigid = nonrigid
        rest_vertices, weights = rest_vertices.contiguous(), weights.contiguous()
        self.register_buffer("rest_vertices", rest_vertices)
        self.register_buffer("weights", weights)
        self.register_buffer(
            "indices", None if indices is None else torch.as_tensor(indices).long().contiguous()
        )
        self.register_buffer(
            "bind_matrices",
            None if bind_matrices is None else _as_float_tensor(bind_matrices, weights.dtype),
        )
        self.num_joints = weights.shape[-1] if self.indices is None else None
        for name in ("kernel_indices", "kernel_weights", "pivot_joints"):
            self.register_buffer(name, None)
        self._derive_tables()
        # A loaded state dict brings its own rest data: derive the tables from it again.
        self.register_load_state_dict_post_hook(rederive_after_load)

    def _derive_tables(self) -> None:
        """The kernel's influences (dense weights: their non-zero entries in joint order, which
        keeps every pivot rule), the pivot joints and the index range."""
        if self.indices is None:
            full, values = nonzero_influences(self.weights)
        else:
            full, values = self.indices, self.weights
        self.kernel_indices, self.kernel_weights = full, values
        pivots = None if self.pivot == "running" else _pivot_joints(values, full, self.pivot)
        self.pivot_joints = pivots
        self.max_joint_index = int(full.max()) if full.numel() else -1

    def _kernel_forward(self, transforms: torch.Tensor) -> torch.Tensor | None:
        """The fused kernels' result over the layer's influence tables (inference, or with
        gradients for the transforms and rest vertices), or ``None`` where the functional path
        must run (weights that want gradients need every dense entry's)."""
        # The buffers from the module's dict at once (an attribute lookup of each goes through
        # nn.Module.__getattr__, about 1 us of a one-pose call's 50-60).
        buffers = self._buffers
        rest = buffers["rest_vertices"]
        if self.nonrigid != "blender" or buffers["bind_matrices"] is not None:
            return None
        if _kernels.wants_grad(buffers["weights"]) or not _kernels.available(rest, transforms):
            return None
        joints, flat = kernel_transforms(rest, transforms)
        if self.num_joints is not None and joints != self.num_joints:
            return None  # dense weights with another J: the functional names the problem
        if joints <= self.max_joint_index:
            raise WeightsError(
                f"joint indices need at least {self.max_joint_index + 1} transforms, got J={joints}"
            )
        if checks_enabled():
            check_finite("transforms", transforms)
        tables = (rest, buffers["kernel_weights"], buffers["kernel_indices"])
        pivots = buffers["pivot_joints"]
        if _kernels.wants_grad(rest, transforms):
            posed = fused_with_gradients(*tables, flat, self.pivot, pivots)
        else:
            posed = _kernels.dqs_forward(*tables, pivots, flat, eps_for(flat.dtype))
        return unflatten_posed(posed, flat, transforms)

    def forward(self, transforms: torch.Tensor) -> torch.Tensor:
        """Posed vertices ``(..., V, 3)`` for skinning transforms ``(..., J, 4, 4)``."""
        posed = self._kernel_forward(transforms)
        if posed is not None:
            return posed
        return dual_quaternion_skinning(
            self.rest_vertices,
            self.weights,
            transforms,
            self.indices,
            self.pivot,
            self.nonrigid,
            self.bind_matrices,
        )


class LinearDualQuaternionMix(nn.Module):
    """Per-vertex mix ``(1 - m) LBS + m DQS`` of a fixed rest mesh (Maya's weight-blended mode).

    Args:
        rest_vertices: ``(V, 3)`` rest positions.
        weights: ``(V, J)`` dense weights, or ``(V, K)`` values of the sparse form with ``indices``.
        mix: ``(V,)`` factors in [0, 1] (0 = LBS, 1 = DQS), or one float for every vertex.
        indices: optional ``(V, K)`` joint indices of sparse weights.
        learnable_mix: make the mix a parameter: ``mix = sigmoid(mix_logits)``, so it stays in
            (0, 1) while fitted (initial values are clamped to [1e-6, 1 - 1e-6]).
        pivot: as :class:`DualQuaternionSkinning`.
        nonrigid: as :class:`DualQuaternionSkinning`.
        bind_matrices: as :class:`DualQuaternionSkinning`.

    Shape:
        - forward input ``transforms``: ``(..., J, 4, 4)``;
        - output: ``(..., V, 3)``.

    Example:
        >>> import torch
        >>> from torchskin.nn import LinearDualQuaternionMix
        >>> layer = LinearDualQuaternionMix(torch.zeros(5, 3), torch.full((5, 2), 0.5), 0.3)
        >>> layer(torch.eye(4).expand(3, 2, 4, 4)).shape
        torch.Size([3, 5, 3])
    """

    def __init__(
        self,
        rest_vertices: torch.Tensor,
        weights: torch.Tensor,
        mix: torch.Tensor | float,
        indices: torch.Tensor | None = None,
        learnable_mix: bool = False,
        pivot: str = "max_weight",
        nonrigid: str = "blender",
        bind_matrices: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        self.skin = DualQuaternionSkinning(
            rest_vertices, weights, indices, pivot, nonrigid, bind_matrices
        )
        count = self.skin.rest_vertices.shape[0]
        mix = _as_float_tensor(mix, self.skin.rest_vertices.dtype)
        mix = mix.expand(count).clone() if mix.dim() == 0 else mix
        check_shape("mix", mix, (count,))
        self.learnable_mix = learnable_mix
        if learnable_mix:
            self.mix_logits = nn.Parameter(torch.logit(mix.clamp(1e-6, 1.0 - 1e-6)))
        else:
            self.register_buffer("fixed_mix", mix)

    @property
    def mix(self) -> torch.Tensor:
        """The current per-vertex mix, ``(V,)``."""
        return torch.sigmoid(self.mix_logits) if self.learnable_mix else self.fixed_mix

    def forward(self, transforms: torch.Tensor) -> torch.Tensor:
        """Posed vertices ``(..., V, 3)`` for skinning transforms ``(..., J, 4, 4)``."""
        skin = self.skin
        return blended_skinning(
            skin.rest_vertices,
            skin.weights,
            transforms,
            self.mix,
            skin.indices,
            skin.pivot,
            skin.nonrigid,
            skin.bind_matrices,
        )
