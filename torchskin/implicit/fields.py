"""Per-bone compact fields that move with their bones, composed into one skinning field.

**Field of bone k** (notes §1-§2): ``f_k(x) = tf(h_k(y) / R_k) w_k(y)`` with ``y = M_k^-1 x`` the
point in the bone's rest frame (``M_k`` its skinning transform, rest -> posed), ``h_k`` the bone's
HRBF (:mod:`torchskin.implicit.hrbf`, negative inside), ``R_k`` the support radius (largest
distance from the part's vertices to the bone segment) and the quintic

``tf(h) = -(3/16) x^5 + (5/8) x^3 - (15/16) x + 1/2``, ``x = clamp(h / R, -1, 1)``,

so that ``tf(-R) = 1``, ``tf(0) = 0.5``, ``tf(R) = 0``, ``tf' = tf'' = 0`` at ``+-R`` and ``tf`` is
monotone (:func:`compact_map`). ``f_k`` is 1 inside, 0.5 on the part's HRBF surface and 0 far out.

**Window.** An r^3 HRBF is not guaranteed to stay above ``R`` far from its samples, so ``f_k``
is multiplied by ``w_k = 1 - smoothstep5((d - a R) / ((b - a) R))``, ``d`` the distance from ``y``
to the bone segment and ``(a, b) = window`` (default ``(2, 3)``): 1 within ``a R`` of the bone
(where every vertex of the part lies, at most ``R`` from it), 0 beyond ``b R``, C2 in between.
So each field's support lies in the capsule of radius ``b R`` around its bone.

**Evaluation** (``sparse=True``, the default): the (point, bone) candidates inside each bone's
posed bounding sphere of the capsule (one ``cdist``), then those within ``b R`` of the segment in
the bone's rest frame, are evaluated grouped by bone (one matrix-form HRBF evaluation per bone
with pairs); every other pair is exactly 0 with a zero gradient (a point outside every support
gets value 0 and gradient 0, never NaN). ``sparse=False`` evaluates every pair, batched over
bones (GEMM-shaped, for accelerators). Both chunk over the points to bound memory.

**Transforms.** ``transforms`` are applied as affine maps: ``y = A^-1 (x - t)``, the gradient is
``A^-T`` times the rest-frame gradient. For rigid transforms the field moves rigidly; a uniform
scale (RobotExpressive's armature) scales the field with the mesh (the iso-surface is carried
exactly, gradient magnitudes change by ``1/s``); any invertible ``A`` is accepted, a singular one
raises :class:`~torchskin.errors.ValueCheckError` naming the joint.

**Grids** (optional, per bone): ``h_k`` and its gradient precomputed on a ``n^3`` grid over the
bone's support box (in unit HRBF coordinates) and interpolated **trilinearly, value and analytic
gradient separately** (like the research code's float4 3D textures): both are continuous, the
gradient is the interpolated analytic gradient (not the derivative of the interpolated value,
which autograd returns instead, so the two differ by the interpolation error).

**Composition** (:mod:`torchskin.implicit.compose`): one operator per joint between a bone with
a field and its nearest ancestor with a field (default ``max``), then the union (max) of all of
them and of every single field.

**Storage.** Buffers are float64; evaluation casts them to the points' dtype and device.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from .._utils import check_float, check_shape
from ..errors import ShapeError, ValueCheckError
from .compose import OPERATORS, compose_tree, operator_code
from .fused import fused_field
from .hrbf import HRBF, fit_hrbf, hrbf_evaluate
from .parts import character_skeleton, segment_parts

__all__ = [
    "SkinningField",
    "compact_map",
    "fit_skinning_field",
    "fit_character_field",
    "save_skinning_field",
    "load_skinning_field",
]

_BUFFERS = (
    "bones",
    "centers",
    "alpha",
    "beta",
    "poly",
    "offset",
    "scale",
    "radius",
    "seg_start",
    "seg_end",
    "window",
    "pairs",
    "codes",
    "thetas",
    "grid_index",
    "grid_values",
    "grid_lo",
    "grid_hi",
)


def compact_map(h: torch.Tensor, radius: torch.Tensor | float) -> tuple[torch.Tensor, torch.Tensor]:
    """The quintic ``tf(h)`` of the module docstring and its derivative ``d tf / d h``.

    Args:
        h: ``(...,)`` HRBF values (negative inside).
        radius: support radius ``R`` (broadcast with ``h``), positive.

    Returns:
        ``(tf (...,), tf' (...,))``: 1 at ``h <= -R``, 0.5 at 0, 0 at ``h >= R``.
    """
    x = (h / radius).clamp(-1.0, 1.0)
    x2 = x * x
    value = x * (x2 * (-(3.0 / 16.0) * x2 + 5.0 / 8.0) - 15.0 / 16.0) + 0.5
    slope = -(15.0 / 16.0) * (1 - x2) ** 2 / radius
    return value, slope


def _segment_distance(
    y: torch.Tensor, start: torch.Tensor, end: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance ``(...,)`` from ``y (..., 3)`` to segments and its gradient ``(..., 3)``."""
    axis = end - start
    t = ((y - start) * axis).sum(-1, keepdim=True) / (axis * axis).sum(-1, keepdim=True)
    diff = y - (start + t.clamp(0.0, 1.0) * axis)
    dist = diff.norm(dim=-1)
    tiny = torch.finfo(y.dtype).tiny
    return dist, diff / dist.clamp_min(tiny)[..., None]


def _window(
    dist: torch.Tensor, inner: torch.Tensor, outer: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``1 - smoothstep5`` from ``inner`` to ``outer`` and its derivative wrt ``dist``."""
    u = ((dist - inner) / (outer - inner)).clamp(0.0, 1.0)
    value = 1 - u**3 * (u * (6 * u - 15) + 10)
    slope = -30 * u**2 * (1 - u) ** 2 / (outer - inner)
    return value, slope


class SkinningField(torch.nn.Module):
    """The composed implicit field of a skinned character (see the module docstring).

    Build one with :func:`fit_skinning_field`; save and load with :meth:`save` / :meth:`load`
    (``.npz``) or :meth:`state_dict` / :meth:`from_state_dict`.

    Buffers (``F`` fields, ``N`` padded centres, ``Q`` joint pairs, ``G`` grids of ``n^3``):
        bones: ``(F,)`` long joint index of each field.
        centers, alpha, beta, poly: the HRBFs in unit coordinates, ``(F, N, 3)``, ``(F, N)``,
            ``(F, N, 3)``, ``(F, 4)`` (padding has zero coefficients).
        offset, scale: ``(F, 3)``, ``(F,)``: unit coordinates are ``(y - offset) / scale``.
        radius: ``(F,)`` support radii ``R`` (rest units).
        seg_start, seg_end: ``(F, 3)`` the bone segments in the rest frame.
        window: ``(2,)`` the window's ``(a, b)`` in multiples of ``R``.
        pairs, codes, thetas: ``(Q, 2)`` field pairs (parent, child), ``(Q,)`` operator codes,
            ``(Q,)`` opening angles.
        grid_index: ``(F,)`` long grid of each field, ``-1`` for exact evaluation.
        grid_values: ``(G, 4, n, n, n)`` ``[h, dh/dq]`` in unit coordinates on each grid.
        grid_lo, grid_hi: ``(F, 3)`` each grid's box in unit coordinates.

    Attributes:
        report: the fit report (a dict; empty after :meth:`from_state_dict`).
        sparse: evaluate only the (point, bone) pairs inside the bone's support capsule, grouped
            by bone (default True); False evaluates every pair, batched over bones.
        exact: evaluate the HRBFs of the pairs in the exact form (explicit differences, ~3x
            slower; round-off accurate near the samples) instead of the matrix form
            (:func:`~torchskin.implicit.hrbf.hrbf_evaluate`); default False.
        max_elements: bound on the intermediates of one evaluation chunk.
    """

    def __init__(self, report: dict | None = None, **buffers: torch.Tensor) -> None:
        super().__init__()
        missing = [name for name in _BUFFERS if name not in buffers]
        extra = sorted(set(buffers) - set(_BUFFERS))
        if missing or extra:
            raise ValueCheckError(f"SkinningField: missing buffers {missing}, unexpected {extra}")
        for name in _BUFFERS:
            self.register_buffer(name, buffers[name])
        sizes = check_shape("bones", self.bones, ("F",))
        check_shape("centers", self.centers, ("F", "N", 3), sizes)
        check_shape("alpha", self.alpha, ("F", "N"), sizes)
        check_shape("beta", self.beta, ("F", "N", 3), sizes)
        check_shape("poly", self.poly, ("F", 4), sizes)
        check_shape("offset", self.offset, ("F", 3), sizes)
        check_shape("scale", self.scale, ("F",), sizes)
        check_shape("radius", self.radius, ("F",), sizes)
        check_shape("seg_start", self.seg_start, ("F", 3), sizes)
        check_shape("seg_end", self.seg_end, ("F", 3), sizes)
        check_shape("window", self.window, (2,))
        check_shape("pairs", self.pairs, ("Q", 2), sizes)
        check_shape("codes", self.codes, ("Q",), sizes)
        check_shape("thetas", self.thetas, ("Q",), sizes)
        check_shape("grid_index", self.grid_index, ("F",), sizes)
        check_shape("grid_values", self.grid_values, ("G", 4, "n", "n", "n"), sizes)
        check_shape("grid_lo", self.grid_lo, ("F", 3), sizes)
        check_shape("grid_hi", self.grid_hi, ("F", 3), sizes)
        self.report = report or {}
        self.sparse = True
        self.exact = False
        self.max_elements = 1 << 22

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_state_dict(cls, state: dict, report: dict | None = None) -> SkinningField:
        """A field from :meth:`state_dict` (shapes are taken from the tensors)."""
        return cls(report=report, **{name: state[name] for name in _BUFFERS})

    def save(self, path: str | Path) -> None:
        """Write the buffers (and the report as JSON) to an ``.npz`` file, atomically."""
        from ..cli import _write_npz

        arrays = {name: getattr(self, name).detach().cpu().numpy() for name in _BUFFERS}
        arrays["report"] = np.array(json.dumps(self.report, default=str))
        _write_npz(Path(path), **arrays)

    @classmethod
    def load(cls, path: str | Path) -> SkinningField:
        """Read a field written by :meth:`save`."""
        with np.load(Path(path), allow_pickle=False) as data:
            buffers = {name: torch.from_numpy(data[name].copy()) for name in _BUFFERS}
            report = json.loads(str(data["report"])) if "report" in data else {}
        return cls(report=report, **buffers)

    @property
    def num_fields(self) -> int:
        """``F``, the number of bones with a field."""
        return int(self.bones.shape[0])

    # ------------------------------------------------------------------ evaluation
    def _check(self, points: torch.Tensor, transforms: torch.Tensor) -> None:
        sizes = check_shape("points", points, ("B", "P", 3))
        check_shape("transforms", transforms, ("B", "J", 4, 4), sizes)
        check_float("points", points)
        check_float("transforms", transforms)
        if self.num_fields and int(self.bones.max()) >= transforms.shape[1]:
            raise ShapeError(
                f"`transforms` must have shape (B, J, 4, 4) with J > {int(self.bones.max())} "
                f"(the largest joint with a field), got {tuple(transforms.shape)}"
            )

    def _inverse(self, linear: torch.Tensor) -> torch.Tensor:
        """``A^-1`` of ``(B, F, 3, 3)`` blocks; ValueCheckError naming a singular bone."""
        inverse, info = torch.linalg.inv_ex(linear)
        bad = (info != 0) | ~torch.isfinite(inverse).flatten(-2).all(-1)
        if bool(bad.any()):
            batch, position = (int(i) for i in bad.nonzero()[0])
            joint = int(self.bones[position])
            raise ValueCheckError(
                f"`transforms[{batch}, {joint}]` has a singular or non-finite 3x3 block: the "
                "field of that joint cannot be moved"
            )
        return inverse

    def _rest_frame(
        self, points: torch.Tensor, transforms: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Points in each bone's rest frame ``(B, F, P, 3)`` and ``A^-1`` ``(B, F, 3, 3)``."""
        frames = transforms[:, self.bones]  # (B, F, 4, 4)
        inverse = self._inverse(frames[..., :3, :3])
        local = torch.einsum("bfij,bpj->bfpi", inverse, points)
        shift = (inverse @ frames[..., :3, 3:]).squeeze(-1)  # (B, F, 3)
        return local - shift[:, :, None, :], inverse

    def _posed_bones(
        self, transforms: torch.Tensor, dtype: torch.dtype
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Each field's posed frame: ``A^-1 (B, F, 3, 3)`` and ``shift (B, F, 3)`` with
        ``y = A^-1 x - shift`` (differentiable), and the bounding sphere of its support capsule,
        ``middle (B, F, 3)`` (the posed middle of the segment) and ``reach (B, F)`` =
        ``(|e - s| / 2 + b R)`` times a bound of ``||A||_2`` (exact for rotations and uniform
        scales, without an SVD), slightly enlarged for round-off."""
        frames = transforms.to(dtype)[:, self.bones]  # (B, F, 4, 4)
        linear = frames[..., :3, :3]
        inverse = self._inverse(linear)
        shift = (inverse @ frames[..., :3, 3:]).squeeze(-1)
        start, end = self.seg_start.to(dtype), self.seg_end.to(dtype)
        radius, window = self.radius.to(dtype), self.window.to(dtype)
        with torch.no_grad():
            linear = linear.detach()
            middle = (linear @ ((start + end) / 2)[None, :, :, None]).squeeze(-1)
            middle = middle + frames[..., :3, 3].detach()
            # ||A||_2 = sqrt(lambda_max(A^T A)) <= sqrt(largest absolute row sum of A^T A)
            # (Gershgorin): exactly 1 for rotations, where the Frobenius norm gives sqrt(3).
            # Both bounds hold; the smaller is taken (an SVD costs 0.2 ms for 119 bones).
            gram = linear.double().transpose(-1, -2) @ linear.double()
            gershgorin = gram.abs().sum(-1).amax(-1).sqrt()
            stretch = torch.minimum(gershgorin, torch.linalg.matrix_norm(linear.double()))
            stretch = stretch.to(dtype)
            reach = ((end - start).norm(dim=-1) / 2 + window[1] * radius) * stretch
            reach = reach * (1 + 1e-6) + 1e-12
        return inverse, shift, middle, reach

    def _hrbf(self, q: torch.Tensor, select: torch.Tensor | None) -> tuple[torch.Tensor, ...]:
        """HRBF value and unit-coordinate gradient at unit points ``q (F', M, 3)``."""
        dtype = q.dtype
        fields = self.bones.shape[0] if select is None else select.shape[0]
        value = q.new_zeros(fields, q.shape[1])
        grad = q.new_zeros(fields, q.shape[1], 3)
        index = self.grid_index if select is None else self.grid_index[select]
        exact = index < 0
        ids = torch.arange(fields, device=q.device)
        if bool(exact.any()):
            rows = ids[exact]
            sel = rows if select is None else select[rows]
            hrbf = HRBF(
                self.centers[sel].to(dtype),
                self.alpha[sel].to(dtype),
                self.beta[sel].to(dtype),
                self.poly[sel].to(dtype),
            )
            v, g = hrbf_evaluate(q[rows], hrbf, self.max_elements)
            value = value.index_put((rows,), v)
            grad = grad.index_put((rows,), g)
        if bool((~exact).any()):
            rows = ids[~exact]
            sel = rows if select is None else select[rows]
            v, g = self._grid_lookup(q[rows], sel)
            value = value.index_put((rows,), v)
            grad = grad.index_put((rows,), g)
        return value, grad

    def _grid_lookup(self, q: torch.Tensor, fields: torch.Tensor) -> tuple[torch.Tensor, ...]:
        lo = self.grid_lo[fields].to(q)[:, None, :]
        hi = self.grid_hi[fields].to(q)[:, None, :]
        coords = (2 * (q - lo) / (hi - lo) - 1).flip(-1)  # grid_sample wants (x=W, y=H, z=D)
        grids = self.grid_values[self.grid_index[fields]].to(q)  # (F', 4, n, n, n)
        sample = torch.nn.functional.grid_sample(
            grids, coords[:, :, None, None, :], mode="bilinear", align_corners=True
        )  # (F', 4, M, 1, 1)
        sample = sample[..., 0, 0]
        return sample[:, 0], sample[:, 1:].transpose(1, 2)

    def bone_fields(
        self, points: torch.Tensor, transforms: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-bone compact values ``(B, P, F)`` and their gradients ``(B, P, F, 3)``.

        Args:
            points: ``(B, P, 3)`` posed points.
            transforms: ``(B, J, 4, 4)`` skinning transforms (rest -> posed) of all joints.
        """
        self._check(points, transforms)
        batch, count = points.shape[:2]
        fields = self.num_fields
        if fields == 0:
            return points.new_zeros(batch, count, 0), points.new_zeros(batch, count, 0, 3)
        chunk = max(1, self.max_elements // ((4 if self.sparse else 8) * batch * fields))
        if count > chunk:
            parts = [
                self.bone_fields(points[:, s : s + chunk], transforms)
                for s in range(0, count, chunk)
            ]
            return torch.cat([p[0] for p in parts], 1), torch.cat([p[1] for p in parts], 1)
        if self.sparse:
            return self._pair_fields(points, transforms)
        return self._dense_fields(points, transforms)

    def _dense_fields(
        self, points: torch.Tensor, transforms: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Every (point, field) pair, HRBFs in the matrix form (the GEMM-friendly path)."""
        batch, count = points.shape[:2]
        fields = self.num_fields
        dtype = points.dtype
        y, inverse = self._rest_frame(points, transforms)  # (B, F, P, 3)
        radius = self.radius.to(dtype)[None, :, None]  # (1, F, 1)
        window = self.window.to(dtype)
        start = self.seg_start.to(dtype)[None, :, None, :]
        end = self.seg_end.to(dtype)[None, :, None, :]
        dist, ddist = _segment_distance(y, start, end)  # (B, F, P), (B, F, P, 3)
        wv, wd = _window(dist, window[0] * radius, window[1] * radius)
        scale = self.scale.to(dtype)
        q = (y - self.offset.to(dtype)[None, :, None, :]) / scale[None, :, None, None]
        flat = q.transpose(0, 1).reshape(fields, batch * count, 3)
        h_unit, g_unit = self._hrbf(flat, None)
        h = (h_unit * scale[:, None]).view(fields, batch, count).transpose(0, 1)  # (B, F, P)
        gh = g_unit.view(fields, batch, count, 3).transpose(0, 1)  # rest-frame grad of h
        tv, td = compact_map(h, radius)
        value = tv * wv
        grad_rest = (td * wv)[..., None] * gh + (tv * wd)[..., None] * ddist
        grad = torch.einsum("bfji,bfpj->bfpi", inverse, grad_rest)  # A^-T g
        return value.transpose(1, 2), grad.transpose(1, 2)

    def _pair_fields(
        self, points: torch.Tensor, transforms: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Only the (point, field) pairs inside the field's support capsule.

        Candidates come from the posed bounding sphere of each capsule (:meth:`_posed_bones`),
        then the rest-frame
        distance to the segment keeps those within ``b R``; all other pairs are exactly 0.
        The HRBFs are evaluated per bone on its pairs (matrix form), or per pair in the exact
        form with :attr:`exact`.
        """
        batch, count = points.shape[:2]
        fields = self.num_fields
        dtype = points.dtype
        inverse, shift, middle, reach = self._posed_bones(transforms, dtype)
        start, end = self.seg_start.to(dtype), self.seg_end.to(dtype)
        radius, window = self.radius.to(dtype), self.window.to(dtype)
        with torch.no_grad():
            near = torch.cdist(points.detach(), middle) < reach[:, None, :]  # (B, P, F)
            b, p, k = near.nonzero(as_tuple=True)
        value = points.new_zeros(batch, count, fields)
        grad = points.new_zeros(batch, count, fields, 3)
        if b.numel() == 0:
            return value, grad
        x = points[b, p]  # (M, 3)
        y = (inverse[b, k] @ x[:, :, None]).squeeze(-1) - shift[b, k]
        dist, ddist = _segment_distance(y, start[k], end[k])
        inside = (dist < window[1] * radius[k]).nonzero().squeeze(1)  # the support capsule
        if inside.numel() < b.numel():
            b, p, k = b[inside], p[inside], k[inside]
            y, dist, ddist = y[inside], dist[inside], ddist[inside]
        if b.numel() == 0:
            return value, grad
        wv, wd = _window(dist, window[0] * radius[k], window[1] * radius[k])
        scale = self.scale.to(dtype)[k]
        q = (y - self.offset.to(dtype)[k]) / scale[:, None]
        h_unit, g_unit = self._pair_hrbf(q, k)
        tv, td = compact_map(h_unit * scale, radius[k])
        pair_value = tv * wv
        grad_rest = (td * wv)[:, None] * g_unit + (tv * wd)[:, None] * ddist
        pair_grad = (inverse[b, k].transpose(-1, -2) @ grad_rest[:, :, None]).squeeze(-1)
        value = value.index_put((b, p, k), pair_value)
        grad = grad.index_put((b, p, k), pair_grad)
        return value, grad

    def _pair_hrbf(self, q: torch.Tensor, fields: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """HRBF value ``(M,)`` and unit gradient ``(M, 3)`` of field ``fields[m]`` at ``q[m]``."""
        dtype = q.dtype
        value = q.new_zeros(q.shape[0])
        grad = q.new_zeros(q.shape[0], 3)
        gridded = self.grid_index[fields] >= 0
        exact = (~gridded).nonzero().squeeze(1)
        if self.exact:
            centres = self.centers.shape[1]
            chunk = max(1, self.max_elements // (3 * centres))
            for first in range(0, exact.numel(), chunk):
                rows = exact[first : first + chunk]
                f = fields[rows]
                hrbf = HRBF(
                    self.centers.to(dtype)[f],
                    self.alpha.to(dtype)[f],
                    self.beta.to(dtype)[f],
                    self.poly.to(dtype)[f],
                )
                v, g = hrbf_evaluate(q[rows, None, :], hrbf, exact=True)
                value = value.index_put((rows,), v[:, 0])
                grad = grad.index_put((rows,), g[:, 0])
        elif exact.numel():
            # group the pairs by field: one matrix-form evaluation per field with pairs
            order = exact[torch.argsort(fields[exact], stable=True)]
            counts = torch.bincount(fields[order], minlength=self.num_fields).tolist()
            first = 0
            values, grads = [], []
            for f, n in enumerate(counts):
                if n == 0:
                    continue
                rows = order[first : first + n]
                first += n
                hrbf = HRBF(
                    self.centers[f : f + 1].to(dtype),
                    self.alpha[f : f + 1].to(dtype),
                    self.beta[f : f + 1].to(dtype),
                    self.poly[f : f + 1].to(dtype),
                )
                v, g = hrbf_evaluate(q[None, rows], hrbf, self.max_elements)
                values.append(v[0])
                grads.append(g[0])
            value = value.index_put((order,), torch.cat(values))
            grad = grad.index_put((order,), torch.cat(grads))
        if bool(gridded.any()):
            rows = gridded.nonzero().squeeze(1)
            v, g = self._grid_pairs(q[rows], fields[rows])
            value = value.index_put((rows,), v)
            grad = grad.index_put((rows,), g)
        return value, grad

    def _grid_pairs(self, q: torch.Tensor, fields: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Trilinear interpolation of ``[h, grad h]`` at ``q (M, 3)`` on each pair's grid."""
        dtype = q.dtype
        n = self.grid_values.shape[-1]
        lo = self.grid_lo.to(dtype)[fields]
        hi = self.grid_hi.to(dtype)[fields]
        u = ((q - lo) / (hi - lo)).clamp(0.0, 1.0) * (n - 1)
        cell = u.detach().floor().clamp(0, n - 2).long()
        frac = u - cell
        table = self.grid_values.flatten(2)  # (G, 4, n^3), a view: gather, then cast
        grid = self.grid_index[fields]
        out = q.new_zeros(q.shape[0], 4)
        for corner in range(8):
            offset = torch.tensor([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
            index = cell + offset.to(cell.device)
            flat = (index[:, 0] * n + index[:, 1]) * n + index[:, 2]
            weight = torch.where(offset.to(cell.device).bool(), frac, 1 - frac).prod(-1)
            out = out + weight[:, None] * table[grid, :, flat].to(dtype)
        return out[:, 0], out[:, 1:]

    def bone_values(self, points: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
        """Per-bone compact values ``(B, P, F)`` at posed ``points (B, P, 3)``."""
        return self.bone_fields(points, transforms)[0]

    def evaluate(
        self, points: torch.Tensor, transforms: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Composed field at posed points.

        Args:
            points: ``(B, P, 3)`` points in posed world space.
            transforms: ``(B, J, 4, 4)`` skinning transforms (rest -> posed) of all ``J`` joints.

        Returns:
            ``(values (B, P), gradients (B, P, 3))``: values in ``[0, 1]`` (0.5 on the surface,
            larger inside), gradients of the value with respect to the points. Differentiable.
        """
        self._check(points, transforms)
        fused = fused_field(self, points, transforms)  # the C path, for inference on CPU
        if fused is not None:
            return fused(points)
        values, grads = self.bone_fields(points, transforms)
        return compose_tree(values, grads, self.pairs, self.codes, self.thetas)

    def forward(
        self, points: torch.Tensor, transforms: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Alias of :meth:`evaluate`."""
        return self.evaluate(points, transforms)

    # ------------------------------------------------------------------ grids
    @torch.no_grad()
    def build_grids(self, resolution: int = 64, fields: Sequence[int] | None = None) -> None:
        """Precompute ``h`` and its gradient on ``resolution^3`` grids for some fields.

        Args:
            resolution: grid points per axis.
            fields: field positions (indices into :attr:`bones`) to grid; default all. The
                others keep exact evaluation.
        """
        selected = list(range(self.num_fields)) if fields is None else list(fields)
        index = torch.full((self.num_fields,), -1, dtype=torch.long)
        lo = torch.zeros(self.num_fields, 3, dtype=torch.float64)
        hi = torch.ones(self.num_fields, 3, dtype=torch.float64)
        grids = []
        axis = torch.linspace(0.0, 1.0, resolution, dtype=torch.float64)
        mesh = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).view(-1, 3)
        reach = self.window[1].double() * self.radius.double()
        start, end = self.seg_start.double(), self.seg_end.double()
        for position in selected:
            box_lo = torch.minimum(start[position], end[position]) - reach[position]
            box_hi = torch.maximum(start[position], end[position]) + reach[position]
            unit_lo = (box_lo - self.offset[position].double()) / self.scale[position].double()
            unit_hi = (box_hi - self.offset[position].double()) / self.scale[position].double()
            q = unit_lo + mesh * (unit_hi - unit_lo)
            hrbf = HRBF(
                self.centers[position].double(),
                self.alpha[position].double(),
                self.beta[position].double(),
                self.poly[position].double(),
            )
            v, g = hrbf_evaluate(q, hrbf, self.max_elements)
            block = torch.cat([v[:, None], g], 1).T.reshape(4, resolution, resolution, resolution)
            index[position] = len(grids)
            lo[position], hi[position] = unit_lo, unit_hi
            grids.append(block)
        self.grid_index = index.to(self.bones.device)
        self.grid_lo = lo.to(self.bones.device)
        self.grid_hi = hi.to(self.bones.device)
        if grids:
            self.grid_values = torch.stack(grids).to(self.bones.device)
        else:
            self.grid_values = torch.zeros(0, 4, 1, 1, 1, dtype=torch.float64)


def fit_skinning_field(
    rest_vertices: torch.Tensor,
    faces: torch.Tensor,
    weights: torch.Tensor,
    indices: torch.Tensor,
    parents: torch.Tensor,
    rest_joints: torch.Tensor,
    *,
    polynomial: bool = True,
    regularization: float = 0.0,
    operator: str = "max",
    theta: float = math.pi / 10,
    joint_operators: dict[int, str | tuple[str, float]] | None = None,
    window: tuple[float, float] = (2.0, 3.0),
    radius_scale: float = 1.0,
    grid_resolution: int | None = None,
    grid_joints: Sequence[int] | None = None,
    **sampling: object,
) -> SkinningField:
    """Fit the per-bone HRBF fields of a rest mesh and build their composition.

    Args:
        rest_vertices: ``(V, 3)`` rest vertices.
        faces: ``(F, 3)`` triangles (welded by position internally).
        weights: ``(V, K)`` skinning weights.
        indices: ``(V, K)`` joint indices.
        parents: ``(J,)`` long parent joint (``-1`` for roots).
        rest_joints: ``(J, 3)`` joint positions at rest.
        polynomial: fit the HRBFs with the linear polynomial term.
        regularization: ridge of the HRBF solves (0: exact interpolation, ridge only as fallback).
        operator: operator at every joint: ``"max"``, ``"clean_union"``, ``"bulge"``, ``"blend"``.
        theta: opening angle of ``clean_union`` / ``bulge``.
        joint_operators: per-joint overrides ``{child joint: name or (name, theta)}``.
        window: the window ``(a, b)`` in multiples of ``R``.
        radius_scale: factor on every support radius ``R``.
        grid_resolution: precompute grids of this resolution (None: exact evaluation).
        grid_joints: the joints to grid (default all, when ``grid_resolution`` is set).
        **sampling: options of :func:`~torchskin.implicit.parts.segment_parts`
            (``samples_per_bone``, ``sampling``, ``cull``, ``cull_free_ends``, ``caps``,
            ``cap_free_ends``, ``cap_minimum``, ``min_vertices``, ``min_samples``,
            ``oversample``, ``seed``).

    Returns:
        A :class:`SkinningField` with float64 buffers on the device of ``rest_vertices``; its
        ``report`` lists per field the joint, sample count, caps, radius, residual and
        ridge, and the joints without a field (no vertex, or skipped with the reason).

    Raises:
        ValueError: on an unknown operator or option.
    """
    operator_code(operator)
    if not 0 <= window[0] < window[1]:
        raise ValueError(f"`window` must be (a, b) with 0 <= a < b, got {window}")
    device = rest_vertices.device
    seg = segment_parts(rest_vertices, faces, weights, indices, parents, rest_joints, **sampling)
    fits = []
    report_fields = []
    skipped = dict(seg.skipped)
    parts = []
    for part in seg.parts:
        try:
            fit = fit_hrbf(part.points, part.normals, polynomial, regularization)
        except ValueCheckError as error:
            skipped[part.joint] = str(error)
            continue
        parts.append(part)
        fits.append(fit)
        report_fields.append(
            {
                "joint": part.joint,
                "samples": int(fit.kept.numel()),
                "caps": part.caps,
                "radius": part.radius * radius_scale,
                "residual": fit.residual,
                "ridge": fit.ridge,
                "flipped": part.flipped,
            }
        )
    count = len(parts)
    width = max([int(fit.kept.numel()) for fit in fits], default=1)
    f64 = torch.float64
    centers = torch.zeros(count, width, 3, dtype=f64)
    alpha = torch.zeros(count, width, dtype=f64)
    beta = torch.zeros(count, width, 3, dtype=f64)
    poly = torch.zeros(count, 4, dtype=f64)
    for k, fit in enumerate(fits):
        n = fit.hrbf.alpha.shape[0]
        centers[k, :n] = fit.hrbf.centers
        centers[k, n:] = fit.hrbf.centers[:1]  # padding: a real centre with zero coefficients
        alpha[k, :n] = fit.hrbf.alpha
        beta[k, :n] = fit.hrbf.beta
        poly[k] = fit.hrbf.poly
    bones = torch.tensor([p.joint for p in parts], dtype=torch.long)
    position = {p.joint: k for k, p in enumerate(parts)}
    parent_list = [int(p) for p in parents.tolist()]
    overrides = dict(joint_operators or {})
    pairs, codes, thetas = [], [], []
    for k, part in enumerate(parts):
        ancestor = parent_list[part.joint]
        seen = set()
        while ancestor >= 0 and ancestor not in position and ancestor not in seen:
            seen.add(ancestor)
            ancestor = parent_list[ancestor]
        if ancestor < 0 or ancestor not in position:
            continue
        choice = overrides.get(part.joint, operator)
        name, angle = (choice, theta) if isinstance(choice, str) else choice
        pairs.append((position[ancestor], k))
        codes.append(operator_code(name))
        thetas.append(float(angle))
    no_part = sorted(set(range(len(parent_list))) - set(seg.labels.tolist()))
    report = {
        "fields": report_fields,
        "skipped": {int(k): v for k, v in skipped.items()},
        "no_part": no_part,
        "unculled": {int(k): v for k, v in seg.relaxed.items()},
        "operators": sorted({list(OPERATORS)[c] for c in codes}),
    }
    field = SkinningField(
        report=report,
        bones=bones,
        centers=centers,
        alpha=alpha,
        beta=beta,
        poly=poly,
        offset=torch.stack([f.offset for f in fits]) if fits else torch.zeros(0, 3, dtype=f64),
        scale=torch.stack([f.scale for f in fits]) if fits else torch.zeros(0, dtype=f64),
        radius=torch.tensor([p.radius * radius_scale for p in parts], dtype=f64),
        seg_start=torch.stack([p.start for p in parts]) if parts else torch.zeros(0, 3, dtype=f64),
        seg_end=torch.stack([p.end for p in parts]) if parts else torch.zeros(0, 3, dtype=f64),
        window=torch.tensor(window, dtype=f64),
        pairs=torch.tensor(pairs, dtype=torch.long).view(-1, 2),
        codes=torch.tensor(codes, dtype=torch.long),
        thetas=torch.tensor(thetas, dtype=f64),
        grid_index=torch.full((count,), -1, dtype=torch.long),
        grid_values=torch.zeros(0, 4, 1, 1, 1, dtype=f64),
        grid_lo=torch.zeros(count, 3, dtype=f64),
        grid_hi=torch.ones(count, 3, dtype=f64),
    )
    if grid_resolution is not None:
        chosen = None
        if grid_joints is not None:
            chosen = [position[j] for j in grid_joints if j in position]
        field.build_grids(grid_resolution, chosen)
    return field.to(device)


def fit_character_field(character, **options: object) -> SkinningField:  # noqa: ANN001
    """:func:`fit_skinning_field` on a loaded :class:`torchskin.io.Character`'s rest mesh.

    The joint tree and rest joint positions come from
    :func:`~torchskin.implicit.parts.character_skeleton`; the rest vertices are used in float64.

    Args:
        character: the character.
        **options: options of :func:`fit_skinning_field`.
    """
    parents, rest_joints = character_skeleton(character)
    return fit_skinning_field(
        character.rest_vertices.to(torch.float64),
        character.faces,
        character.joint_weights,
        character.joint_indices,
        parents,
        rest_joints,
        **options,
    )


def save_skinning_field(field: SkinningField, path: str | Path) -> None:
    """Write ``field`` to an ``.npz`` file (see :meth:`SkinningField.save`)."""
    field.save(path)


def load_skinning_field(path: str | Path) -> SkinningField:
    """Read a field written by :func:`save_skinning_field`."""
    return SkinningField.load(path)
