"""Mesh pieces of implicit skinning: rest one-rings, relaxation weights, contact smoothing, welding
and the generalised winding number.

Everything here is computed once on the rest mesh (:func:`rest_neighbourhood`) or is a batched
tensor operation over poses (:func:`relax_tangential`, :func:`smooth_contacts`,
:func:`winding_number`). Rings are stored padded: ``(V, M)`` neighbour indices with a validity
mask, ``M`` the largest valence, so the per-frame loop works with masks and gathers, never with
Python loops over vertices.

**Relaxation weights** are Floater's mean-value coordinates (Floater 2003) of the one-ring,
projected onto the rest tangent plane (the plane through the vertex with its area-weighted rest
normal): ``Phi_ij ∝ (tan(a_{j-1} / 2) + tan(a_j / 2)) / |q_j - v_i|`` with ``a`` the angles at
the vertex between consecutive projected neighbours, normalised to sum to 1. They are assembled
face by face (each incident triangle adds ``tan(a / 2) / r`` to both of its other corners, which
sums to the ring formula without ordering the ring). A vertex gets all-zero weights (it is never
relaxed nor smoothed) when it lies on a boundary or a non-manifold edge, has a null normal, or
its ring has a negative weight or a non-positive sum.

**Winding number** (Jacobson et al. 2013): ``w(p) = sum_f Omega_f(p) / (4 pi)`` with the solid
angle of each triangle by Van Oosterom and Strackee (1983),
``tan(Omega / 2) = a.(b x c) / (|a||b||c| + (a.b)|c| + (b.c)|a| + (c.a)|b|)``. It is 1 inside a
closed outward-wound mesh and 0 outside. :func:`inside_count` counts the vertices of a posed
mesh that lie inside the mesh itself (penetrations): each vertex is offset slightly outward along
its posed normal first, so that a vertex on the surface reads 0 and one that passed through
another part of the skin reads about 1.

References:
    Floater 2003, Mean value coordinates, CAGD 20(1).
    Jacobson, Kavan, Sorkine-Hornung 2013, Robust inside-outside segmentation using generalized
    winding numbers, ACM TOG 32(4).
    Van Oosterom, Strackee 1983, The solid angle of a plane triangle, IEEE TBME 30(2).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

from .. import _kernels
from .._utils import broadcast_shapes, check_shape
from ..errors import ShapeError
from ..functional.normals import vertex_normals  # re-exported: the mesh helpers use it

__all__ = [
    "RestNeighbourhood",
    "weld_vertices",
    "vertex_normals",
    "rest_neighbourhood",
    "relax_tangential",
    "ring_average",
    "diffuse",
    "smooth_contacts",
    "winding_number",
    "inside_count",
    "inside_mask",
]


class RestNeighbourhood(NamedTuple):
    """Padded one-rings of a mesh with their rest relaxation weights.

    Attributes:
        neighbours: ``(V, M)`` long neighbour indices; padding entries point at the vertex itself.
        mask: ``(V, M)`` bool, True for real neighbours.
        weights: ``(V, M)`` mean-value relaxation weights (rows sum to 1, or are all 0 for a vertex
            that is never relaxed), in the dtype of the rest vertices.
        valence: ``(V,)`` long number of neighbours.
        relaxable: ``(V,)`` bool, the vertices with valid weights (relaxed and smoothed).
    """

    neighbours: torch.Tensor
    mask: torch.Tensor
    weights: torch.Tensor
    valence: torch.Tensor
    relaxable: torch.Tensor

    def to(self, device=None, dtype=None) -> RestNeighbourhood:  # noqa: ANN001
        """The same rings with the weights moved to ``device`` and cast to ``dtype``."""
        return RestNeighbourhood(
            self.neighbours.to(device),
            self.mask.to(device),
            self.weights.to(device=device, dtype=dtype),
            self.valence.to(device),
            self.relaxable.to(device),
        )


def weld_vertices(
    vertices: torch.Tensor, faces: torch.Tensor, tolerance: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Merge vertices at one position (UV seams) into one.

    Args:
        vertices: ``(V, 3)`` positions.
        faces: ``(F, 3)`` vertex indices.
        tolerance: 0 merges exactly equal positions; a positive value snaps to a grid of that
            spacing first.

    Returns:
        ``(welded (W, 3), welded_faces (F, 3) long, index_map (V,) long)``: welded vertices keep
        their first occurrence's position, in first-occurrence order; ``welded[index_map]`` is
        every original vertex's welded position.
    """
    check_shape("vertices", vertices, ("V", 3))
    check_shape("faces", faces, ("F", 3))
    positions = vertices.detach().cpu().double().numpy()
    keys = positions if tolerance <= 0 else np.floor(positions / tolerance + 0.5)
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    index_map = torch.from_numpy(rank[inverse.reshape(-1)].astype(np.int64)).to(vertices.device)
    keep = torch.from_numpy(first[order].astype(np.int64)).to(vertices.device)
    return vertices[keep], index_map[faces.long()], index_map


def _edge_face_counts(faces: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges ``(E, 2)`` and how many faces use each."""
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges = np.sort(edges, axis=1)
    keys = edges[:, 0] * count + edges[:, 1]
    unique, uses = np.unique(keys, return_counts=True)
    return np.stack([unique // count, unique % count], axis=1), uses


def rest_neighbourhood(vertices: torch.Tensor, faces: torch.Tensor) -> RestNeighbourhood:
    """Padded one-rings and mean-value relaxation weights of a (welded) rest mesh.

    Args:
        vertices: ``(V, 3)`` rest positions (weld seams first, see :func:`weld_vertices`).
        faces: ``(F, 3)`` triangles.

    Returns:
        A :class:`RestNeighbourhood`; the weights are computed in float64 and returned in the
        dtype of ``vertices``.

    Raises:
        ShapeError: on bad shapes or a face index out of range.
    """
    check_shape("vertices", vertices, ("V", 3))
    check_shape("faces", faces, ("F", 3))
    count = vertices.shape[0]
    f = faces.detach().cpu().long().numpy()
    if f.size and (f.min() < 0 or f.max() >= count):
        raise ShapeError(f"faces index vertices 0..{count - 1}, got indices {f.min()}..{f.max()}")
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    v = vertices.detach().cpu().double()
    edges, uses = _edge_face_counts(f, count) if f.size else (np.zeros((0, 2), np.int64), [])
    # Boundary (one face) or non-manifold (> 2 faces) edges disqualify both of their ends.
    bad_edges = edges[np.asarray(uses) != 2]
    bad = np.zeros(count, dtype=bool)
    bad[bad_edges.reshape(-1)] = True
    # Padded rows of the directed edge list (both directions of each unique edge).
    directed = np.concatenate([edges, edges[:, ::-1]])
    directed = directed[np.lexsort((directed[:, 1], directed[:, 0]))]
    valence = np.bincount(directed[:, 0], minlength=count)
    width = max(1, int(valence.max()) if valence.size else 1)
    start = np.concatenate([[0], np.cumsum(valence)[:-1]])
    slot = np.arange(directed.shape[0]) - start[directed[:, 0]]
    neighbours = np.repeat(np.arange(count)[:, None], width, axis=1)
    neighbours[directed[:, 0], slot] = directed[:, 1]
    mask = np.zeros((count, width), dtype=bool)
    mask[directed[:, 0], slot] = True
    neighbours_t = torch.from_numpy(neighbours)
    mask_t = torch.from_numpy(mask)

    # Mean-value weights, face by face, with neighbours projected on the rest tangent plane.
    normals = vertex_normals(v, torch.from_numpy(f))
    # (vertex, neighbour) -> slot through one sorted key array (directed is sorted by key).
    keys = directed[:, 0] * count + directed[:, 1]
    dense_slot = (keys, slot)
    raw = torch.zeros(count, width, dtype=torch.float64)
    ft = torch.from_numpy(f)
    for corner in range(3):
        i, j, k = ft[:, corner], ft[:, (corner + 1) % 3], ft[:, (corner + 2) % 3]
        n = normals[i]
        dj, dk = v[j] - v[i], v[k] - v[i]
        dj = dj - (dj * n).sum(-1, keepdim=True) * n
        dk = dk - (dk * n).sum(-1, keepdim=True) * n
        rj, rk = dj.norm(dim=-1), dk.norm(dim=-1)
        cos = (dj * dk).sum(-1) / (rj * rk).clamp_min(1e-300)
        angle = torch.arccos(cos.clamp(-1.0, 1.0))
        half = torch.tan(angle / 2)
        for other, r in ((j, rj), (k, rk)):
            contribution = torch.where(r > 0, half / r.clamp_min(1e-300), torch.zeros_like(r))
            where = np.searchsorted(dense_slot[0], (i * count + other).numpy())
            raw.index_put_(
                (i, torch.from_numpy(dense_slot[1][where])), contribution, accumulate=True
            )
    total = raw.sum(-1)
    null = normals.norm(dim=-1) == 0
    valid = (
        ~torch.from_numpy(bad)
        & ~null
        & (total > 0)
        & torch.isfinite(total)
        & ~((raw < 0) & mask_t).any(-1)
        & (torch.from_numpy(valence) > 0)
    )
    weights = torch.where(
        valid[:, None], raw / total.clamp_min(1e-300)[:, None], torch.zeros_like(raw)
    )
    device = vertices.device
    return RestNeighbourhood(
        neighbours_t.to(device),
        mask_t.to(device),
        weights.to(device=device, dtype=vertices.dtype),
        torch.from_numpy(valence).long().to(device),
        valid.to(device),
    )


def _gather_rings(values: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
    """``values (..., V, C)`` at each ring entry: ``(..., V, M, C)``."""
    flat = neighbours.reshape(-1)
    return values[..., flat, :].reshape(*values.shape[:-2], *neighbours.shape, values.shape[-1])


def relax_tangential(
    vertices: torch.Tensor,
    normals: torch.Tensor,
    amount: torch.Tensor,
    rings: RestNeighbourhood,
) -> torch.Tensor:
    """One Jacobi pass of tangential relaxation towards the rest mean-value configuration.

    ``v_i <- (1 - mu_i) v_i + mu_i sum_j Phi_ij q_ij`` with ``q_ij`` neighbour ``j`` projected on
    the plane through ``v_i`` with unit normal ``n_i``. Vertices that are not relaxable are left
    unchanged.

    Args:
        vertices: ``(..., V, 3)`` current positions.
        normals: ``(..., V, 3)`` unit plane normals (field gradient directions).
        amount: ``(..., V)`` relaxation factors ``mu`` in [0, 1].
        rings: from :func:`rest_neighbourhood`.

    Returns:
        ``(..., V, 3)`` relaxed positions.
    """
    ring = _gather_rings(vertices, rings.neighbours)  # (..., V, M, 3)
    offset = ring - vertices.unsqueeze(-2)
    offset = offset - (offset * normals.unsqueeze(-2)).sum(-1, keepdim=True) * normals.unsqueeze(-2)
    target = vertices + (rings.weights.unsqueeze(-1) * offset).sum(-2)
    mu = torch.where(rings.relaxable, amount, torch.zeros_like(amount)).unsqueeze(-1)
    return vertices + mu * (target - vertices)


def ring_average(values: torch.Tensor, rings: RestNeighbourhood) -> torch.Tensor:
    """Uniform mean of ``values (..., V, C)`` over each vertex's ring (the vertex's own value if it
    has no neighbours)."""
    ring = _gather_rings(values, rings.neighbours)
    mask = rings.mask.to(values.dtype).unsqueeze(-1)
    total = (ring * mask).sum(-2)
    count = mask.sum(-2)
    return torch.where(count > 0, total / count.clamp_min(1), values)


def diffuse(values: torch.Tensor, rings: RestNeighbourhood, passes: int) -> torch.Tensor:
    """``passes`` rounds of ``b_i <- (b_i + sum_ring b_j) / (1 + valence_i)`` on ``(..., V)``."""
    mask = rings.mask.to(values.dtype)
    for _ in range(passes):
        ring = values[..., rings.neighbours.reshape(-1)].reshape(*values.shape[:-1], *mask.shape)
        values = (values + (ring * mask).sum(-1)) / (1 + mask.sum(-1))
    return values


def smooth_contacts(
    vertices: torch.Tensor,
    contact: torch.Tensor,
    rings: RestNeighbourhood,
    diffusion: int = 3,
    passes: int = 1,
    frozen: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Smooth the band around contact vertices (Vaillant et al. 2013, step 2).

    The contact indicator is diffused ``diffusion`` times over the rings, then each relaxable
    vertex moves ``passes`` times towards its ring centroid by its diffused value:
    ``v_i <- (1 - b_i) v_i + b_i centroid_i``.

    Args:
        vertices: ``(..., V, 3)``.
        contact: ``(..., V)`` 1 at contact vertices, 0 elsewhere.
        rings: from :func:`rest_neighbourhood`.
        diffusion: diffusion passes of the indicator.
        passes: smoothing passes.
        frozen: optional ``(..., V)`` bool of vertices never moved (flagged fallbacks).

    Returns:
        ``(smoothed (..., V, 3), band (..., V))``, the band being the diffused indicator.
    """
    if vertices.dim() == 3 and _kernels.inference_available(vertices, contact, rings.weights):
        return _kernels.smooth_contacts(vertices, contact, rings, diffusion, passes, frozen)
    band = diffuse(contact.to(vertices.dtype), rings, diffusion)
    amount = torch.where(rings.relaxable, band, torch.zeros_like(band))
    if frozen is not None:
        amount = torch.where(frozen, torch.zeros_like(amount), amount)
    amount = amount.unsqueeze(-1)
    for _ in range(passes):
        vertices = vertices + amount * (ring_average(vertices, rings) - vertices)
    return vertices, band


def winding_number(
    points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor, chunk: int = 1 << 18
) -> torch.Tensor:
    """Generalised winding number of a triangle mesh at query points.

    Args:
        points: ``(..., P, 3)`` query points.
        vertices: ``(..., V, 3)`` mesh vertices (batch dims broadcast with ``points``).
        faces: ``(F, 3)`` triangles.
        chunk: largest number of (point, face) pairs held at once.

    Returns:
        ``(..., P)``: about 1 inside a closed outward-wound mesh, 0 outside; a point on a
        triangle gets that triangle's contribution as 0.
    """
    check_shape("points", points, ("...", "P", 3))
    check_shape("vertices", vertices, ("...", "V", 3))
    check_shape("faces", faces, ("F", 3))
    batch = broadcast_shapes(points.shape[:-2], vertices.shape[:-2])
    points = points.expand(*batch, *points.shape[-2:])
    tri = vertices.expand(*batch, *vertices.shape[-2:])[..., faces.long(), :]  # (..., F, 3, 3)
    # Corner coordinates as separate (..., 1, F) arrays: elementwise arithmetic on (..., p, F)
    # blocks, no (p, F, 3, 3) intermediates.
    corner = [[tri[..., k, c].unsqueeze(-2) for c in range(3)] for k in range(3)]
    count = points.shape[-2]
    step = max(1, chunk // max(1, faces.shape[0]))
    out = []
    for begin in range(0, count, step):
        p = [points[..., begin : begin + step, c].unsqueeze(-1) for c in range(3)]
        (ax, ay, az), (bx, by, bz), (cx, cy, cz) = (
            [corner[k][c] - p[c] for c in range(3)] for k in range(3)
        )
        det = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)
        la = torch.sqrt(ax * ax + ay * ay + az * az)
        lb = torch.sqrt(bx * bx + by * by + bz * bz)
        lc = torch.sqrt(cx * cx + cy * cy + cz * cz)
        den = (
            la * lb * lc
            + (ax * bx + ay * by + az * bz) * lc
            + (bx * cx + by * cy + bz * cz) * la
            + (cx * ax + cy * ay + cz * az) * lb
        )
        out.append(torch.atan2(det, den).sum(-1) / (2 * math.pi))
    return torch.cat(out, dim=-1)


def inside_mask(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    offset: float = 0.1,
    chunk: int = 1 << 18,
    welded: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """Which vertices of a posed mesh lie inside the mesh itself (self-penetration).

    Each vertex is moved outward along its posed area-weighted normal by ``offset`` times the
    mean edge length of the mesh, then the winding number of the mesh is evaluated there: a
    vertex on the free surface reads about 0, one that passed into another part about 1. The
    threshold is 0.5.

    Args:
        vertices: ``(..., V, 3)`` posed vertices.
        faces: ``(F, 3)`` triangles (closed, outward wound).
        offset: the outward offset in mean edge lengths.
        chunk: see :func:`winding_number`.
        welded: optional ``(index_map (V,), welded_faces (F, 3))`` from :func:`weld_vertices`, so
            that normals are shared across seams.

    Returns:
        ``(..., V)`` bool.
    """
    if welded is not None:
        index_map, welded_faces = welded
        count = int(index_map.max()) + 1 if index_map.numel() else 0
        first = torch.full((count,), -1, dtype=torch.long, device=index_map.device)
        first.scatter_reduce_(
            0,
            index_map,
            torch.arange(index_map.numel(), device=index_map.device),
            "amin",
            include_self=False,
        )
        normals = vertex_normals(vertices[..., first, :], welded_faces)[..., index_map, :]
    else:
        normals = vertex_normals(vertices, faces)
    f = faces.long()
    edges = vertices[..., f[:, [1, 2, 0]], :] - vertices[..., f, :]
    mean_edge = edges.norm(dim=-1).mean((-1, -2))[..., None, None]  # (..., 1, 1)
    query = vertices + offset * mean_edge * normals
    return winding_number(query, vertices, faces, chunk) > 0.5


def inside_count(vertices: torch.Tensor, faces: torch.Tensor, **kwargs) -> torch.Tensor:  # noqa: ANN003
    """Number of vertices inside the mesh, ``(...,)`` long; see :func:`inside_mask`."""
    return inside_mask(vertices, faces, **kwargs).sum(-1)
