"""A wrapper layer that returns skinned normals with the posed vertices.

:class:`SkinnedNormals` wraps a skinning layer (:class:`~torchskin.nn.LinearBlendSkinning`,
:class:`~torchskin.nn.DualQuaternionSkinning`, :class:`~torchskin.nn.LinearDualQuaternionMix`)
or a method of :data:`torchskin.posing.METHODS` by name, and holds the rest data the normals need
(:func:`~torchskin.functional.normals.skinned_surface`) as buffers. It is a wrapper, not a mixin:
the wrapped layer is unchanged and stays a submodule.
"""

from __future__ import annotations

import torch
from torch import nn

from ..errors import TorchskinError
from ..functional import normals as fn
from ..functional.dqs import blended_skinning, dual_quaternion_skinning
from ..functional.lbs import linear_blend_skinning
from ._common import _as_float_tensor
from .dqs import DualQuaternionSkinning, LinearDualQuaternionMix
from .linear import LinearBlendSkinning

__all__ = ["SkinnedNormals"]

_ANALYTIC = ("lbs", "dqs", "dqs-lbs-mix")


class SkinnedNormals(nn.Module):
    """Posed vertices and their normals, ``forward(transforms) -> (vertices, normals)``.

    Kinds (:mod:`torchskin.functional.normals`): ``"classic"`` and ``"correct"`` for LBS, DQS and
    their mix; ``"exact"`` (two forward-mode Jacobian-vector products) and ``"recomputed"`` (from
    the posed mesh) for any of them and for every registry method.

    The rest data is read once, at construction (a layer's learnable weights or mix are taken at
    their current values; build a new wrapper after changing them).

    Args:
        skinning: a :class:`~torchskin.nn.LinearBlendSkinning`,
            :class:`~torchskin.nn.DualQuaternionSkinning` or
            :class:`~torchskin.nn.LinearDualQuaternionMix` layer, or a method name of
            :data:`torchskin.posing.METHODS` (then give ``rest_vertices`` and ``weights``).
        faces: ``(F, 3)`` triangles.
        rest_vertices: ``(V, 3)``, with a method name only.
        weights: ``(V, K)`` with ``indices``, or ``(V, J)`` dense; with a method name only.
        indices: ``(V, K)`` joint indices; with a method name only.
        kind: ``"classic"``, ``"correct"`` (default), ``"exact"`` or ``"recomputed"``.
        normals: ``(V, 3)`` rest normals (e.g. the file's); default computed from the welded
            rest mesh.
        weld: weld duplicated positions (seams) for the gradients and computed normals.
        options: keyword options of a method name (``{"pivot": "first"}``, ``{"mix": 0.3}``);
            methods that need character inputs (``differential``'s ``rig`` and ``pose``) take
            them here too.

    Shape:
        - forward input ``transforms``: ``(..., J, 4, 4)``;
        - output: ``(vertices (..., V, 3), normals (..., V, 3))``.

    Example:
        >>> import torch
        >>> from torchskin.nn import LinearBlendSkinning, SkinnedNormals
        >>> verts = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
        >>> layer = LinearBlendSkinning(verts, torch.tensor([[1.0, 0], [0.5, 0.5], [0, 1]]))
        >>> wrapped = SkinnedNormals(layer, torch.tensor([[0, 1, 2]]))
        >>> posed, normals = wrapped(torch.eye(4).expand(7, 2, 4, 4))
        >>> normals.shape
        torch.Size([7, 3, 3])
    """

    def __init__(
        self,
        skinning: nn.Module | str,
        faces: torch.Tensor,
        rest_vertices: torch.Tensor | None = None,
        weights: torch.Tensor | None = None,
        indices: torch.Tensor | None = None,
        kind: str = "correct",
        normals: torch.Tensor | None = None,
        weld: bool = True,
        options: dict | None = None,
    ) -> None:
        super().__init__()
        fn._check_option("normal kind", kind, fn.NORMAL_KINDS)
        self.kind = kind
        self.options = dict(options or {})
        self.layer: nn.Module | None = None
        if isinstance(skinning, str):
            from ..posing import METHODS

            if skinning not in METHODS:
                raise TorchskinError(f"unknown method {skinning!r}; choose from {sorted(METHODS)}")
            if rest_vertices is None or weights is None:
                raise TorchskinError("a method name needs `rest_vertices` and `weights`")
            self.method = skinning
            rest_vertices = _as_float_tensor(rest_vertices)
            weights = _as_float_tensor(weights, rest_vertices.dtype)
        else:
            if rest_vertices is not None or weights is not None or indices is not None:
                raise TorchskinError("give rest data with a method name, not with a layer")
            self.method, rest_vertices, weights, indices = self._read_layer(skinning)
            self.layer = skinning
        if kind in ("classic", "correct") and self.method not in _ANALYTIC:
            raise TorchskinError(
                f"{kind!r} normals apply to lbs, dqs and dqs-lbs-mix, not {self.method!r}; use "
                "'exact' or 'recomputed'"
            )
        rest_vertices = rest_vertices.detach()
        surface = fn.skinned_surface(
            rest_vertices, faces, weights.detach(), indices, normals=normals, weld=weld
        )
        self.register_buffer("rest_vertices", rest_vertices)
        self.register_buffer("faces", torch.as_tensor(faces).long())
        self.register_buffer("rest_normals", surface.normals)
        self.register_buffer("surface_weights", surface.weights)
        self.register_buffer("surface_indices", surface.indices)
        self.register_buffer("weight_gradients", surface.gradients)
        self.register_buffer("edge_terms", surface.edge_terms)
        self.register_buffer("index_map", surface.index_map)

    def _read_layer(self, layer: nn.Module) -> tuple:
        if isinstance(layer, LinearBlendSkinning):
            return "lbs", layer.rest_vertices, layer.weights, layer.indices
        if isinstance(layer, DualQuaternionSkinning):
            self.options.update(
                pivot=layer.pivot, nonrigid=layer.nonrigid, bind_matrices=layer.bind_matrices
            )
            return "dqs", layer.rest_vertices, layer.weights, layer.indices
        if isinstance(layer, LinearDualQuaternionMix):
            skin = layer.skin
            self.options.update(
                mix=layer.mix.detach(),
                pivot=skin.pivot,
                nonrigid=skin.nonrigid,
                bind_matrices=skin.bind_matrices,
            )
            return "dqs-lbs-mix", skin.rest_vertices, skin.weights, skin.indices
        raise TorchskinError(
            "SkinnedNormals wraps LinearBlendSkinning, DualQuaternionSkinning or "
            f"LinearDualQuaternionMix layers, or a method name; got {type(layer).__name__}"
        )

    def _deform(self, transforms: torch.Tensor):  # noqa: ANN202
        """``deform(verts, weights)`` over the extended support, for the exact normals."""
        idx, opts = self.surface_indices, self.options
        if self.layer is None:
            from ..posing import METHODS

            skin = METHODS[self.method]
            return lambda v, w: skin(v, w, idx, transforms, **opts)
        if self.method == "lbs":
            return lambda v, w: linear_blend_skinning(v, w, transforms, idx)
        dqs = (opts["pivot"], opts["nonrigid"], opts["bind_matrices"])
        if self.method == "dqs":
            return lambda v, w: dual_quaternion_skinning(v, w, transforms, idx, *dqs)
        return lambda v, w: blended_skinning(v, w, transforms, opts["mix"], idx, *dqs)

    def forward(self, transforms: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(vertices (..., V, 3), normals (..., V, 3))`` for transforms ``(..., J, 4, 4)``."""
        n, w, idx = self.rest_normals, self.surface_weights, self.surface_indices
        g, rest, edges = self.weight_gradients, self.rest_vertices, self.edge_terms
        batch = transforms.shape[:-3]
        flat = transforms.reshape((-1,) + transforms.shape[-3:])  # registry methods: (N, J, 4, 4)
        shape = batch + rest.shape
        verts = rest.expand(flat.shape[:1] + rest.shape)
        if self.kind == "exact":
            normals, posed = fn.exact_normals(
                self._deform(flat), verts, n, w, g, return_positions=True, edge_terms=edges
            )
            return posed.reshape(shape), normals.reshape(shape)
        if self.layer is not None:
            posed = self.layer(transforms)
        else:
            posed = self._deform(flat)(verts, w).reshape(shape)
        if self.kind == "recomputed":
            return posed, fn.vertex_normals(posed, self.faces, index_map=self.index_map)
        opts = self.options
        dqs = {k: opts[k] for k in ("pivot", "nonrigid", "bind_matrices") if k in opts}
        if self.method == "lbs":
            if self.kind == "classic":
                return posed, fn.lbs_classic_normals(n, w, transforms, idx)
            return posed, fn.lbs_correct_normals(rest, n, w, g, transforms, idx, edges)
        if self.method == "dqs":
            if self.kind == "classic":
                return posed, fn.dqs_classic_normals(n, w, transforms, idx, **dqs)
            return posed, fn.dqs_correct_normals(
                rest, n, w, g, transforms, idx, edge_terms=edges, **dqs
            )
        mix = opts.get("mix", 0.5)
        if self.kind == "classic":
            return posed, fn.blended_classic_normals(n, w, transforms, mix, idx, **dqs)
        return posed, fn.blended_correct_normals(
            rest, n, w, g, transforms, mix, idx, edge_terms=edges, **dqs
        )
