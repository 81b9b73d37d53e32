"""Linear layers: linear blend skinning and the general linear form ``v' = X t``."""

from __future__ import annotations

import torch
from torch import nn

from .. import _kernels, _precision
from .._utils import check_finite, check_shape, checks_enabled
from ..errors import DTypeError, ShapeError, ValueCheckError, WeightsError
from ..functional.lbs import (
    compact_coefficients,
    compact_skinning,
    general_linear_skinning,
    linear_blend_skinning,
    skinning_matrix,
)
from ..functional.weights import check_weights, nonzero_influences
from ._common import _as_float_tensor, kernel_transforms, rederive_after_load, unflatten_posed

__all__ = ["LinearBlendSkinning", "GeneralLinearSkinning"]


class LinearBlendSkinning(nn.Module):
    """Linear blend skinning of a fixed rest mesh.

    Args:
        rest_vertices: ``(V, 3)`` rest positions.
        weights: ``(V, J)`` dense weights, or ``(V, K)`` values of the sparse form with ``indices``.
        indices: optional ``(V, K)`` joint indices of sparse weights.
        learnable_weights: make the weights a parameter on the simplex: each vertex's weights are
            the softmax of learnable logits over its influences (the non-zero entries of the
            initial weights), so they stay non-negative and sum to one while being fitted.
            With fixed sparse weights the compact LBS matrix is built once here, so the rest
            data must not be changed in place afterwards (build a new layer instead).

    Shape:
        - forward input ``transforms``: ``(..., J, 4, 4)`` skinning transforms ``G_j B_j^-1``;
        - output: ``(..., V, 3)``.

    Example:
        >>> import torch
        >>> from torchskin.nn import LinearBlendSkinning
        >>> layer = LinearBlendSkinning(torch.zeros(5, 3), torch.full((5, 2), 0.5))
        >>> layer(torch.eye(4).expand(3, 2, 4, 4)).shape
        torch.Size([3, 5, 3])
    """

    def __init__(
        self,
        rest_vertices: torch.Tensor,
        weights: torch.Tensor,
        indices: torch.Tensor | None = None,
        learnable_weights: bool = False,
    ) -> None:
        super().__init__()
        rest_vertices = _as_float_tensor(rest_vertices)
        weights = _as_float_tensor(weights, rest_vertices.dtype)
        sizes = check_shape("rest_vertices", rest_vertices, ("V", 3))
        check_shape("weights", weights, ("V", "K"), sizes)
        check_weights(weights, indices)
        if checks_enabled():
            check_finite("rest_vertices", rest_vertices)
        # Contiguous once here: the kernels would otherwise copy a strided buffer every call.
        rest_vertices, weights = rest_vertices.contiguous(), weights.contiguous()
        self.register_buffer("rest_vertices", rest_vertices)
        if indices is not None:
            self.register_buffer("indices", torch.as_tensor(indices).long().contiguous())
            self.num_joints = None
        else:
            self.indices = None
            self.num_joints = weights.shape[-1]
        self.learnable_weights = learnable_weights
        for name in ("kernel_indices", "kernel_weights", "compact_values", "compact_columns"):
            self.register_buffer(name, None)
        if learnable_weights:
            support = weights > 0
            if not bool(support.any(-1).all()):
                raise WeightsError("every vertex needs a positive weight to learn its weights")
            # Logits whose softmax over the support is the initial (normalised) weights.
            logits = torch.log(torch.where(support, weights, torch.ones_like(weights)))
            self.register_buffer("support", support)
            self.weight_logits = nn.Parameter(logits)
        else:
            self.register_buffer("fixed_weights", weights)
            self._derive_tables()
            # A loaded state dict brings its own rest data: derive the tables from it again.
            self.register_load_state_dict_post_hook(rederive_after_load)

    def _derive_tables(self) -> None:
        """The fixed-weight tables: the influences (dense weights: their non-zero entries, in
        joint order) for the kernels, and the compact matrix for the PyTorch path."""
        if self.indices is not None:
            indices, weights = self.indices, self.fixed_weights
        else:
            indices, weights = nonzero_influences(self.fixed_weights)
        self.kernel_indices, self.kernel_weights = indices, weights
        self.compact_values, self.compact_columns = compact_coefficients(
            self.rest_vertices, weights, indices
        )
        self.max_joint_index = int(indices.max()) if indices.numel() else -1

    @property
    def weights(self) -> torch.Tensor:
        """The current weights, ``(V, J)`` or ``(V, K)``."""
        if not self.learnable_weights:
            return self.fixed_weights
        masked = self.weight_logits.masked_fill(~self.support, float("-inf"))
        return torch.softmax(masked, dim=-1)

    def forward(self, transforms: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
        """Posed vertices ``(..., V, 3)`` for skinning transforms ``(..., J, 4, 4)``.

        ``out``: an optional ``(..., V, 3)`` tensor to write the result into and return, e.g.
        one buffer reused over the frames of an animation (a fresh 100 MB output costs about as
        much in page faults as the skinning). Not differentiable: ``out`` is refused while
        autograd records.
        """
        if out is not None:
            return self._forward_into(transforms, out)
        posed = self._kernel_forward(transforms)
        if posed is not None:
            return posed
        if self._fixed_path(transforms):
            return compact_skinning(self.compact_values, self.compact_columns, transforms)
        return linear_blend_skinning(self.rest_vertices, self.weights, transforms, self.indices)

    def _fixed_path(self, transforms: torch.Tensor, rest: torch.Tensor | None = None) -> bool:
        """Fixed weights, the layer's own J (dense weights with another J go to the functional,
        which names the problem) and no float16/bfloat16 or autocast (the functional applies the
        precision policy). ``rest``: the rest vertices, if the caller has them at hand."""
        same_joints = self.num_joints is None or (
            transforms.dim() >= 3 and transforms.shape[-3] == self.num_joints
        )
        return (
            self._buffers["compact_values"] is not None
            and same_joints
            and not _precision.needs_upcast(
                self.rest_vertices if rest is None else rest, transforms
            )
        )

    def _kernel_forward(
        self, transforms: torch.Tensor, out: torch.Tensor | None = None
    ) -> torch.Tensor | None:
        """The fused kernel's result (into a contiguous ``out`` if given), or None."""
        # The buffers from the module's dict at once: each attribute lookup of a buffer goes
        # through nn.Module.__getattr__ (about 1 us; a one-pose SMPL call is about 60).
        buffers = self._buffers
        rest = buffers["rest_vertices"]
        extra = () if out is None else (out,)
        if not self._fixed_path(transforms, rest):
            return None
        if not _kernels.available(rest, transforms, *extra):
            return None
        # Fixed rest data was checked at construction: only the transforms are checked.
        joints, flat = kernel_transforms(rest, transforms)
        if joints <= self.max_joint_index:
            raise WeightsError(
                f"joint indices need at least {self.max_joint_index + 1} transforms, got J={joints}"
            )
        target = None if out is None else out.view(flat.shape[0], -1, 3)
        weights, indices = buffers["kernel_weights"], buffers["kernel_indices"]
        posed = _kernels.lbs_forward(rest, weights, indices, flat, out=target)
        return unflatten_posed(posed, flat, transforms)

    def _forward_into(self, transforms: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
        if not isinstance(out, torch.Tensor):
            raise ShapeError(f"`out` must be a torch.Tensor, got {type(out).__name__}")
        if _kernels.wants_grad(transforms, self.rest_vertices, self.weights):
            raise ValueCheckError(
                "`out=` does not support autograd: call the layer without it when gradients "
                "are needed, or under torch.no_grad()"
            )
        check_shape("transforms", transforms, ("...", "J", 4, 4))
        expected = tuple(transforms.shape[:-3]) + tuple(self.rest_vertices.shape)
        if tuple(out.shape) != expected:
            raise ShapeError(
                f"`out` must have shape {expected} (the transforms' batch dims, V, 3), "
                f"got {tuple(out.shape)}"
            )
        if out.dtype != self.rest_vertices.dtype or out.device != self.rest_vertices.device:
            raise DTypeError(
                f"`out` must be {self.rest_vertices.dtype} on {self.rest_vertices.device}, "
                f"got {out.dtype} on {out.device}"
            )
        if out.is_contiguous() and self._kernel_forward(transforms, out) is not None:
            return out
        return out.copy_(self.forward(transforms))


class GeneralLinearSkinning(nn.Module):
    """Skinning by a general linear matrix: ``v' = X t`` with ``X`` of size ``(3V, 12J)``.

    LBS is the case built by :meth:`from_lbs`; multi-weight enveloping and Animation Space fill
    ``X`` with more weights per vertex-bone.

    Args:
        matrix: ``(3V, 12J)`` sparse or dense ``X``.

    Shape:
        - forward input ``transforms``: ``(..., J, 4, 4)``;
        - output: ``(..., V, 3)``.
    """

    def __init__(self, matrix: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer(
            "matrix", matrix.coalesce() if matrix.layout == torch.sparse_coo else matrix
        )

    @classmethod
    def from_lbs(
        cls,
        rest_vertices: torch.Tensor,
        weights: torch.Tensor,
        indices: torch.Tensor | None = None,
        num_joints: int | None = None,
    ) -> GeneralLinearSkinning:
        """The layer whose ``X`` reproduces LBS with these rest vertices and weights."""
        return cls(skinning_matrix(rest_vertices, weights, indices, num_joints))

    def forward(self, transforms: torch.Tensor) -> torch.Tensor:
        """Posed vertices ``(..., V, 3)`` for transforms ``(..., J, 4, 4)``."""
        return general_linear_skinning(self.matrix, transforms)
