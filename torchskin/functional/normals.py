"""Skinned normals: classical, correct (from weight gradients) and exact, for any deformer.

Notation (direct-skinning notes, section 11): ``n`` the rest normal of a vertex, ``(t1, t2)`` a
tangent frame with ``t1 x t2 = n``, ``w_j`` the weights and ``g_j`` their surface gradients at
the vertex. A deformer ``v' = f(v, w)`` has the surface Jacobian ``J = d v'/d v + sum_j
(d v'/d w_j) g_j^T = J0 + D``, and the posed normal is ``n' ~ (J t1) x (J t2) = cof(J) n``.

- **classic**: ``cof(J0) n``, the weight gradients ignored. LBS: ``J0 = M``, the blended 3x3
  (the cofactor ``det(M) M^-T``: no inverse, orientation kept when ``det M < 0``); DQS: the
  blended rotation ``R(c0) n`` (Kavan's ``dqs.cg``).
- **correct** (Merry et al. 2006, Tarini et al. 2014): ``(J t1) x (J t2)`` with ``D = sum_j u_j
  g_j^T`` (``u_j = d v'/d w_j``; LBS: ``u_j = T_j [v; 1] - v'``), computed in closed form; the
  cross term ``(D t1) x (D t2)`` that Tarini et al. drop is kept (one more cross product, and
  it matters where a weight changes fast). With **edge terms** ``S_j``
  (:func:`weight_derivatives`) ``D`` also gets ``sum_j (d u_j / d v) S_j`` (LBS: ``sum_j A_j
  S_j``): the weight change along each finite edge of the mesh. On a coarse mesh a weight can
  go from 0 to 1 across one edge, and then the posed triangles differ from the smooth-surface
  Jacobian at the vertex by as much as the gradient term itself; with the edge terms LBS
  reproduces each posed flat triangle's edges exactly (DQS to second order), and the terms
  vanish as the mesh is refined.
- **exact**: ``(J t1) x (J t2)`` for any differentiable deformer, from forward-mode
  Jacobian-vector products (``torch.func.jvp``) with tangents ``t_k`` of the positions and
  ``g . t_k`` of the weights (and nested ones for the edge terms); the reference for the
  closed forms.
- **recomputed**: :func:`vertex_normals` of the posed mesh itself.

**Weight gradients** (:func:`weight_gradients`): each weight function is extended linearly over
each triangle; its per-face gradient is averaged to the vertices with the face areas and
projected onto the vertex's tangent plane. The support of a vertex is every joint with a
non-zero weight at the vertex *or on an adjacent face* (a joint can have a zero weight at a vertex
and a non-zero gradient there), so the gradients come with **extended weights and indices**
``(V, S)``: the vertex's own influences first, in their storage order, then the neighbours'
joints with weight 0. Every deformer gives the same positions for the extended weights as for the
original ones (zero weights add nothing), and ``sum_j g_j = 0`` (and ``sum_j S_j = 0``) when the
weights sum to one.

**Seams**: vertices duplicated along UV or normal seams are welded by position
(:func:`weld_vertices`) before gradients and recomputed normals are formed, so both are continuous
across the seam. Vertices that no face uses get a zero normal from every kind.

All functions take dtype and device from their inputs and batch over leading dims; the rest data
(``verts``, ``normals``, ``weights``, ``gradients``) may be unbatched ``(V, ...)`` while the
transforms are ``(..., J, 4, 4)``.

References:
    Merry, Marais, Gain 2006. Animation space: a truly linear framework for character animation.
    ACM TOG 25(4).
    Tarini, Panozzo, Sorkine-Hornung 2014. Accurate and efficient lighting for skinned models.
    Computer Graphics Forum 33(2).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch

from .. import _kernels
from .._utils import (
    broadcast_shapes,
    check_float,
    check_same_float,
    check_shape,
    drop_broadcast_dims,
    eps_for,
)
from ..errors import ShapeError, TorchskinError
from .dqs import (
    NONRIGID_RULES,
    PIVOTS,
    _bone_terms,
    _check_option,
    _gather_joint,
    _pivot_joints,
    _running_signs,
)
from .lbs import blend_transforms
from .multilinear import animation_space_skinning
from .weights import check_weights

__all__ = [
    "WEIGHTINGS",
    "NORMAL_KINDS",
    "SkinnedSurface",
    "weld_vertices",
    "face_normals",
    "vertex_normals",
    "tangent_frame",
    "weight_gradients",
    "weight_derivatives",
    "skinned_surface",
    "cofactor",
    "lbs_classic_normals",
    "lbs_correct_normals",
    "dqs_classic_normals",
    "dqs_correct_normals",
    "blended_classic_normals",
    "blended_correct_normals",
    "exact_normals",
    "angle_between",
]

WEIGHTINGS = ("area", "angle")
NORMAL_KINDS = ("classic", "correct", "exact", "recomputed")


class SkinnedSurface(NamedTuple):
    """Rest data of the normal kinds, from :func:`skinned_surface`.

    Attributes:
        normals: ``(V, 3)`` unit rest normals (zero for vertices no face uses).
        weights: ``(V, S)`` extended weights (own influences first, then neighbours' at 0).
        indices: ``(V, S)`` long joint indices of ``weights``.
        gradients: ``(V, S, 3)`` tangent-plane gradients of the weight functions.
        index_map: ``(V,)`` long welded vertex of each vertex.
        welded_faces: ``(F, 3)`` long faces into the welded vertices.
        edge_terms: ``(V, S, 3, 3)`` the weights' edge terms (:func:`weight_derivatives`).
    """

    normals: torch.Tensor
    weights: torch.Tensor
    indices: torch.Tensor
    gradients: torch.Tensor
    index_map: torch.Tensor
    welded_faces: torch.Tensor
    edge_terms: torch.Tensor


# --------------------------------------------------------------------------- mesh helpers


def _normalize(x: torch.Tensor) -> torch.Tensor:
    """``x / |x|`` along the last dim; zero vectors stay zero (finite gradients)."""
    norm = torch.linalg.vector_norm(x, dim=-1, keepdim=True)
    return x / norm.clamp_min(eps_for(x.dtype))


def _check_faces(faces: torch.Tensor, count: int) -> torch.Tensor:
    check_shape("faces", faces, ("F", 3))
    if faces.dtype.is_floating_point or faces.dtype == torch.bool:
        raise ShapeError(f"`faces` must be an integer tensor, got {faces.dtype}")
    faces = faces.long()
    if faces.numel() and (int(faces.min()) < 0 or int(faces.max()) >= count):
        raise ShapeError(
            f"`faces` must index the {count} vertices, got indices in "
            f"[{int(faces.min())}, {int(faces.max())}]"
        )
    return faces


def weld_vertices(
    verts: torch.Tensor, faces: torch.Tensor, tolerance: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Merge vertices at equal positions (UV and normal seams).

    Args:
        verts: ``(V, 3)``.
        faces: ``(F, 3)`` integer.
        tolerance: 0 merges exactly equal positions; a positive value snaps to a grid of that
            spacing first.

    Returns:
        ``(welded (W, 3), welded_faces (F, 3) long, index_map (V,) long)``; each welded vertex
        keeps the position of its first occurrence.
    """
    check_shape("verts", verts, ("V", 3))
    faces = _check_faces(faces, verts.shape[0])
    keys = verts.detach()
    if tolerance > 0:
        keys = torch.floor(keys / tolerance + 0.5)
    _, index_map = torch.unique(keys, dim=0, return_inverse=True)
    count = int(index_map.max()) + 1 if index_map.numel() else 0
    positions = torch.arange(verts.shape[0], device=verts.device)
    first = torch.full((count,), verts.shape[0], dtype=torch.long, device=verts.device)
    first = first.scatter_reduce(0, index_map, positions, reduce="amin")
    return verts[first], index_map[faces], index_map


def face_normals(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Unnormalised face normals ``(p1 - p0) x (p2 - p0)`` (length twice the area).

    Args:
        verts: ``(..., V, 3)``.
        faces: ``(F, 3)`` integer, counter-clockwise seen from outside.

    Returns:
        ``(..., F, 3)``.
    """
    check_shape("verts", verts, ("...", "V", 3))
    faces = faces.long()
    p0, p1, p2 = (verts[..., faces[:, c], :] for c in range(3))
    return torch.linalg.cross(p1 - p0, p2 - p0)


def vertex_normals(
    verts: torch.Tensor,
    faces: torch.Tensor,
    weighting: str = "area",
    index_map: torch.Tensor | None = None,
) -> torch.Tensor:
    """Unit vertex normals of a triangle mesh, the sum of the adjacent faces' normals.

    Args:
        verts: ``(..., V, 3)``.
        faces: ``(F, 3)`` integer.
        weighting: ``"area"`` (face normals weighted by area) or ``"angle"`` (unit face normals
            weighted by the corner angle; Thurmer and Wuthrich 1998).
        index_map: optional ``(V,)`` welded vertex of each vertex (:func:`weld_vertices`): the
            faces' contributions are summed per welded vertex, so duplicates along seams get one
            normal.

    Returns:
        ``(..., V, 3)``; zero for vertices no face uses.

    Raises:
        ShapeError: on bad shapes or face indices.
        TorchskinError: on an unknown ``weighting``.
    """
    _check_option("weighting", weighting, WEIGHTINGS)
    check_shape("verts", verts, ("...", "V", 3))
    check_float("verts", verts)
    count = verts.shape[-2]
    faces = _check_faces(faces, count)
    targets = faces
    slots = count
    if index_map is not None:
        check_shape("index_map", index_map, (count,))
        if index_map.numel() and int(index_map.min()) < 0:
            raise ShapeError("`index_map` must hold welded vertex indices >= 0")
        targets = index_map.long()[faces]
        slots = int(index_map.max()) + 1 if index_map.numel() else 0
    if weighting == "area" and _kernels.inference_available(verts):
        # one fused pass per pose (7.2k vertices: 1.1 ms of gathers and scatters -> 0.1 ms)
        flat = verts.reshape(-1, count, 3)
        total = _kernels.vertex_normals(flat, faces, targets, slots, eps_for(verts.dtype))
        total = total.reshape(verts.shape[:-2] + (slots, 3))
        return total if index_map is None else total[..., index_map.long(), :]
    cross = face_normals(verts, faces)  # (..., F, 3)
    total = verts.new_zeros(verts.shape[:-2] + (slots, 3))
    if weighting == "area":
        for c in range(3):
            total = total.index_add(-2, targets[:, c], cross)
    else:
        unit = _normalize(cross)
        for c in range(3):
            a = verts[..., faces[:, (c + 1) % 3], :] - verts[..., faces[:, c], :]
            b = verts[..., faces[:, (c + 2) % 3], :] - verts[..., faces[:, c], :]
            sine = torch.linalg.vector_norm(torch.linalg.cross(a, b), dim=-1)
            angle = torch.atan2(sine, (a * b).sum(-1))
            total = total.index_add(-2, targets[:, c], unit * angle.unsqueeze(-1))
    if index_map is not None:
        total = total[..., index_map.long(), :]
    return _normalize(total)


def tangent_frame(normals: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit tangents ``(t1, t2)`` with ``t1 x t2 = n`` for unit normals.

    ``t1`` is ``n`` crossed with the coordinate axis least aligned with it; zero normals give
    zero tangents.

    Args:
        normals: ``(..., 3)`` unit (or zero) normals.

    Returns:
        ``(t1, t2)``, each ``(..., 3)``.
    """
    check_shape("normals", normals, ("...", 3))
    axis = torch.nn.functional.one_hot(normals.detach().abs().argmin(-1), 3).to(normals.dtype)
    t1 = _normalize(torch.linalg.cross(normals, axis))
    return t1, torch.linalg.cross(normals, t1)


def cofactor(matrix: torch.Tensor) -> torch.Tensor:
    """The cofactor matrix ``det(A) A^-T`` of ``(..., 3, 3)`` matrices, with no inverse.

    Its columns are ``a2 x a3, a3 x a1, a1 x a2`` for the columns ``a_k`` of ``A``, so ``cof(A)
    (x x y) = (A x) x (A y)``; defined for singular ``A`` too.
    """
    check_shape("matrix", matrix, ("...", 3, 3))
    a1, a2, a3 = matrix.unbind(-1)
    cross = _cross
    return torch.stack([cross(a2, a3), cross(a3, a1), cross(a1, a2)], dim=-1)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a x b`` along the last dim, broadcasting the others.

    Component-wise: ``torch.linalg.cross`` needs equal (expanded) shapes and is 1.6-2.3x slower
    on the ``(..., V, S, 3)`` arrays of the DQS normals.
    """
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim=-1)


def _matvec(matrix: torch.Tensor, vector: torch.Tensor) -> torch.Tensor:
    return (matrix * vector.unsqueeze(-2)).sum(-1)


def _pack(
    rows: torch.Tensor,
    joints: torch.Tensor,
    priority: torch.Tensor,
    values: torch.Tensor,
    weights: torch.Tensor,
    count: int,
    num_joints: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sum entries per (row, joint) into ``(count, S)`` slots ordered by the lowest priority.

    Returns ``(indices (count, S), weights (count, S), values (count, S, C))`` for ``values``
    ``(N, C)``.
    """
    keys = rows * num_joints + joints
    unique, inverse = torch.unique(keys, return_inverse=True)
    size = unique.shape[0]
    summed = values.new_zeros((size, values.shape[-1])).index_add(0, inverse, values)
    weight = weights.new_zeros(size).index_add(0, inverse, weights)
    big = torch.iinfo(torch.long).max
    rank = torch.full((size,), big, dtype=torch.long, device=keys.device)
    rank = rank.scatter_reduce(0, inverse, priority, reduce="amin")
    row = unique // num_joints
    order = torch.argsort(row * (int(priority.max()) + 1) + rank)
    row, unique, summed, weight = row[order], unique[order], summed[order], weight[order]
    per_row = torch.bincount(row, minlength=count)
    start = torch.cumsum(per_row, 0) - per_row
    slot = torch.arange(size, device=keys.device) - start[row]
    width = max(int(per_row.max()) if count else 0, 1)
    out_index = torch.zeros((count, width), dtype=torch.long, device=keys.device)
    out_index[row, slot] = unique % num_joints
    out_weight = weights.new_zeros((count, width)).index_put((row, slot), weight)
    out_values = values.new_zeros((count, width, values.shape[-1])).index_put((row, slot), summed)
    return out_index, out_weight, out_values


def weight_gradients(
    verts: torch.Tensor,
    faces: torch.Tensor,
    weights: torch.Tensor,
    indices: torch.Tensor | None = None,
    normals: torch.Tensor | None = None,
    index_map: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-vertex surface gradients of the weight functions, extended linearly over each face.

    Per face, the gradient of joint ``j``'s weight is ``sum_c w_j(p_c) grad(phi_c)`` with the
    hat-function gradients ``grad(phi_c) = n_f x (p_{c+2} - p_{c+1}) / |n_f|^2``; per vertex, the
    adjacent faces' gradients averaged with their areas, then projected onto the plane normal
    to ``normals``.

    Args:
        verts: ``(V, 3)`` rest vertices.
        faces: ``(F, 3)`` integer.
        weights: ``(V, K)`` sparse values with ``indices``, or ``(V, J)`` dense.
        indices: ``(V, K)`` joint indices, or ``None`` for dense weights.
        normals: ``(V, 3)`` unit normals of the tangent planes; default :func:`vertex_normals`
            (welded with ``index_map``).
        index_map: optional ``(V,)`` welded vertex of each vertex (:func:`weld_vertices`):
            gradients are then formed on the welded mesh, with the weights of each welded
            vertex's first duplicate, so they are continuous across seams.

    Returns:
        ``(gradients (V, S, 3), weights (V, S), indices (V, S) long)``: the extended support of
        the module notes (own influences first, in storage order, then the neighbours' joints with
        weight 0). Differentiable with respect to ``verts``, ``weights`` and ``normals``.

    Raises:
        ShapeError, DTypeError, WeightsError: on inconsistent inputs.
    """
    grads, _, out_weight, out_index = weight_derivatives(
        verts, faces, weights, indices, normals, index_map
    )
    return grads, out_weight, out_index


def _corner_edges(p: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Edges ``e_a = p_{c+a} - p_c`` (a = 1, 2) of each corner and the rows of ``[e1 e2]^+``.

    ``p``: the 3 corner positions ``(F, 3)``. Returns ``(edges, rows)``, each ``(F, 3 c, 2 a,
    3)``; ``[e1 e2]^+ = (E^T E)^-1 E^T`` in closed form (no SVD), a degenerate face's clamped.
    """
    edges = torch.stack(
        [torch.stack([p[(c + 1) % 3] - p[c], p[(c + 2) % 3] - p[c]], dim=1) for c in range(3)],
        dim=1,
    )
    e1, e2 = edges.unbind(2)
    a, b, c = (e1 * e1).sum(-1), (e1 * e2).sum(-1), (e2 * e2).sum(-1)
    det = (a * c - b * b).clamp_min(eps_for(edges.dtype))
    rows = torch.stack(
        [c[..., None] * e1 - b[..., None] * e2, a[..., None] * e2 - b[..., None] * e1], 2
    )
    return edges, rows / det[..., None, None]


def weight_derivatives(
    verts: torch.Tensor,
    faces: torch.Tensor,
    weights: torch.Tensor,
    indices: torch.Tensor | None = None,
    normals: torch.Tensor | None = None,
    index_map: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`weight_gradients` and the **edge terms** of the weight functions at each vertex.

    Along an edge ``e`` of a face a weight changes by ``g_f . e`` (``g_f`` its gradient on the
    face), so LBS moves the edge to ``J e + sum_j (g_jf . e) A_j e``: the second term is as large
    as the gradient term where a weight changes by O(1) across one edge. A corner's edge term of
    joint ``j`` is the linear map ``[(g_jf . e1) e1, (g_jf . e2) e2] [e1 e2]^+`` on the face plane
    (``e1, e2`` the corner's edges); per vertex, its corners' terms averaged with the face areas.
    With them the correct normals reproduce each posed flat triangle's edges (exactly for LBS);
    they vanish for weights that are constant, and shrink with the edge length on finer meshes.

    Args:
        verts, faces, weights, indices, normals, index_map: as :func:`weight_gradients`.

    Returns:
        ``(gradients (V, S, 3), edge_terms (V, S, 3, 3), weights (V, S), indices (V, S))`` on
        :func:`weight_gradients`' extended support; the edge terms are not projected.
    """
    sizes = check_shape("verts", verts, ("V", 3))
    check_shape("weights", weights, ("V", "K"), sizes)
    check_same_float(verts=verts, weights=weights)
    count, slots = weights.shape
    faces = _check_faces(faces, count)
    device = verts.device
    if indices is None:
        indices = torch.arange(slots, device=device).expand(count, slots)
    check_weights(weights, indices)
    indices = indices.long()
    num_joints = int(indices.max()) + 1 if indices.numel() else 1
    if index_map is None:
        index_map = torch.arange(count, device=device)
    check_shape("index_map", index_map, (count,))
    index_map = index_map.long()
    welded_count = int(index_map.max()) + 1 if count else 0
    if normals is None:
        normals = vertex_normals(verts, faces, index_map=index_map)
    check_shape("normals", normals, (count, 3))
    # Welded mesh: the first duplicate stands for each welded vertex.
    positions = torch.arange(count, device=device)
    first = torch.full((welded_count,), count, dtype=torch.long, device=device)
    first = first.scatter_reduce(0, index_map, positions, reduce="amin")
    wverts, wfaces = verts[first], index_map[faces]
    wweights, windices = weights[first], indices[first]
    # Hat gradients, areas and corner edges per face.
    p = [wverts[wfaces[:, c]] for c in range(3)]
    edges, edge_rows = _corner_edges(p)
    cross = torch.linalg.cross(p[1] - p[0], p[2] - p[0])  # (F, 3), |cross| = 2 area
    double_area = torch.linalg.vector_norm(cross, dim=-1)
    squared = (double_area * double_area).clamp_min(eps_for(verts.dtype))
    hats = (
        torch.stack(
            [torch.linalg.cross(cross, p[(c + 2) % 3] - p[(c + 1) % 3]) for c in range(3)], dim=1
        )
        / squared[:, None, None]
    )  # (F, 3 corners, 3)
    # Entries: target corner t, source corner c, slot k -> a_f w_c,k grad(phi_c) at joint.
    nf = wfaces.shape[0]
    src_w = wweights[wfaces]  # (F, 3c, K)
    src_j = windices[wfaces]  # (F, 3c, K)
    contrib = 0.5 * double_area[:, None, None, None] * src_w[..., None] * hats[:, :, None, :]
    shape = (nf, 3, 3, slots)  # (F, target, source, K)
    target = wfaces[:, :, None, None].expand(shape)
    joints = src_j[:, None].expand(shape)
    keep = (src_w != 0)[:, None].expand(shape)
    values = contrib[:, None].expand(shape + (3,))
    rows, joints, values = target[keep], joints[keep], values[keep]
    # Edge terms of the same entries: sum_a (value . e_a) e_a (x) row_a at the target corner.
    corner = torch.arange(3, device=device)[None, :, None, None].expand(shape)[keep]
    face = torch.arange(nf, device=device)[:, None, None, None].expand(shape)[keep]
    e, r = edges[face, corner], edge_rows[face, corner]  # (N, 2, 3)
    along = (values.unsqueeze(1) * e).sum(-1)  # (N, 2)
    edge_values = torch.einsum("na,nax,nay->nxy", along, e, r).flatten(1)
    values = torch.cat([values, edge_values], dim=1)  # (N, 3 + 9)
    area = verts.new_zeros(welded_count).index_add(
        0, wfaces.reshape(-1), (0.5 * double_area)[:, None].expand(nf, 3).reshape(-1)
    )
    values = values / area.clamp_min(eps_for(verts.dtype))[rows, None]
    # Welded-vertex gradients, then onto every duplicate with its own influences first.
    zero_w = weights.new_zeros(rows.shape[0])
    prio = joints + slots
    windex, _, wgrad = _pack(rows, joints, prio, values, zero_w, welded_count, num_joints)
    width = windex.shape[1]
    own_rows = positions[:, None].expand(count, slots).reshape(-1)
    own_prio = torch.arange(slots, device=device).expand(count, slots).reshape(-1)
    ring_rows = positions[:, None].expand(count, width).reshape(-1)
    ring_joints = windex[index_map].reshape(-1)
    ring_values = wgrad[index_map].reshape(-1, 12)
    all_rows = torch.cat([own_rows, ring_rows])
    all_joints = torch.cat([indices.reshape(-1), ring_joints])
    all_prio = torch.cat([own_prio, ring_joints + slots])
    all_values = torch.cat([verts.new_zeros((count * slots, 12)), ring_values])
    all_weights = torch.cat([weights.reshape(-1), weights.new_zeros(count * width)])
    out_index, out_weight, packed = _pack(
        all_rows, all_joints, all_prio, all_values, all_weights, count, num_joints
    )
    grads, edge_terms = packed[..., :3], packed[..., 3:].unflatten(-1, (3, 3))
    grads = grads - (grads * normals.unsqueeze(-2)).sum(-1, keepdim=True) * normals.unsqueeze(-2)
    return grads, edge_terms, out_weight, out_index


def skinned_surface(
    verts: torch.Tensor,
    faces: torch.Tensor,
    weights: torch.Tensor,
    indices: torch.Tensor | None = None,
    normals: torch.Tensor | None = None,
    weld: bool = True,
    weighting: str = "area",
    index_map: torch.Tensor | None = None,
) -> SkinnedSurface:
    """Rest normals, extended weights and weight gradients, computed once per mesh.

    Args:
        verts: ``(V, 3)`` rest vertices.
        faces: ``(F, 3)`` integer.
        weights: ``(V, K)`` with ``indices``, or ``(V, J)`` dense.
        indices: ``(V, K)`` joint indices, or ``None``.
        normals: ``(V, 3)`` rest normals (e.g. the file's, ``Character.normals``); default the
            :func:`vertex_normals` of the (welded) rest mesh. They are normalised.
        weld: weld duplicated positions (seams) first.
        weighting: of the computed rest normals, ``"area"`` or ``"angle"``.
        index_map: ``(V,)`` a welding to use instead of :func:`weld_vertices` (e.g.
            ``Character.welded()[2]``).

    Returns:
        A :class:`SkinnedSurface`.
    """
    check_shape("verts", verts, ("V", 3))
    faces = _check_faces(faces, verts.shape[0])
    if index_map is not None:
        check_shape("index_map", index_map, (verts.shape[0],))
        index_map = index_map.to(device=verts.device, dtype=torch.long)
        welded_faces = index_map[faces]
    elif weld:
        _, welded_faces, index_map = weld_vertices(verts, faces)
    else:
        index_map = torch.arange(verts.shape[0], device=verts.device)
        welded_faces = faces
    if normals is None:
        normals = vertex_normals(verts, faces, weighting, index_map)
    else:
        check_shape("normals", normals, (verts.shape[0], 3))
        normals = _normalize(normals.to(verts.dtype))
    grads, edge_terms, ext_weights, ext_indices = weight_derivatives(
        verts, faces, weights, indices, normals, index_map
    )
    return SkinnedSurface(
        normals, ext_weights, ext_indices, grads, index_map, welded_faces, edge_terms
    )


# --------------------------------------------------------------------------- Jacobian parts


def _lbs_pushforward(
    verts: torch.Tensor | None,
    weights: torch.Tensor,
    gradients: torch.Tensor | None,
    transforms: torch.Tensor,
    indices: torch.Tensor | None,
    edge_terms: torch.Tensor | None,
    tangent: torch.Tensor,
) -> torch.Tensor:
    """``J t`` of LBS, ``J = M + sum_j (T_j vbar - v') g_j^T + sum_j A_j S_j``: ``(..., V, 3)``.

    ``J t = sum_j T_j h_j`` with the 4-vectors ``h_j = [w_j t + S_j t + c_j v; c_j]``, ``c_j = g_j
    . t - (sum_k g_k . t) w_j``, so it is Animation Space skinning of rest data: for unbatched
    rest data one sparse product over the transforms, and no per-influence matrix is formed.
    Without gradients (and edge terms) it is ``M t``, for the classical normals.
    """
    linear = weights.unsqueeze(-1) * tangent.unsqueeze(-2)  # (..., V, S, 3)
    if edge_terms is not None:
        linear = linear + _matvec(edge_terms, tangent.unsqueeze(-2))
    batch = linear.shape[:-3]
    if gradients is None:
        factor = torch.zeros_like(linear[..., :1])
    else:
        verts = drop_broadcast_dims(verts, 2)  # an expanded view: one rest for all poses
        batch = broadcast_shapes(batch, verts.shape[:-2])
        along = (gradients * tangent.unsqueeze(-2)).sum(-1)  # (..., V, S): g_j . t
        factor = (along - along.sum(-1, keepdim=True) * weights).unsqueeze(-1)  # c_j
        linear = linear + factor * verts.unsqueeze(-2)
    params = torch.cat([linear, factor.expand(linear.shape[:-1] + (1,))], dim=-1)
    out = animation_space_skinning(params, transforms, indices)
    return out.expand(broadcast_shapes(batch, out.shape[:-2]) + out.shape[-2:])


def _check_surface(
    verts: torch.Tensor | None,
    normals: torch.Tensor,
    weights: torch.Tensor,
    gradients: torch.Tensor | None,
    transforms: torch.Tensor,
    edge_terms: torch.Tensor | None = None,
) -> None:
    sizes = check_shape("normals", normals, ("...", "V", 3))
    check_shape("weights", weights, ("...", sizes["V"], "S"), sizes)
    check_shape("transforms", transforms, ("...", "J", 4, 4))
    check_same_float(normals=normals, weights=weights, transforms=transforms)
    if verts is not None:
        check_shape("verts", verts, ("...", sizes["V"], 3))
        check_same_float(verts=verts, transforms=transforms)
    if gradients is not None:
        check_shape("gradients", gradients, ("...", sizes["V"], sizes["S"], 3), sizes)
        check_same_float(gradients=gradients, transforms=transforms)
    if edge_terms is not None:
        check_shape("edge_terms", edge_terms, ("...", sizes["V"], sizes["S"], 3, 3), sizes)
        check_same_float(edge_terms=edge_terms, transforms=transforms)


def lbs_classic_normals(
    normals: torch.Tensor,
    weights: torch.Tensor,
    transforms: torch.Tensor,
    indices: torch.Tensor | None = None,
) -> torch.Tensor:
    """Classical LBS normals ``cof(M) n / |cof(M) n|``, ``M = sum_j w_j A_j`` (the 3x3 blocks).

    Args:
        normals: ``(..., V, 3)`` unit rest normals.
        weights: ``(..., V, K)`` with ``indices``, or ``(..., V, J)`` dense.
        transforms: ``(..., J, 4, 4)``.
        indices: ``(V, K)`` joint indices, or ``None``.

    Returns:
        ``(..., V, 3)`` unit normals.
    """
    _check_surface(None, normals, weights, None, transforms)
    args = (None, weights, None, transforms, indices, None)
    pushed = [_lbs_pushforward(*args, tangent) for tangent in tangent_frame(normals)]
    return _normalize(_cross(*pushed))  # (M t1) x (M t2) = cof(M) n


def lbs_correct_normals(
    verts: torch.Tensor,
    normals: torch.Tensor,
    weights: torch.Tensor,
    gradients: torch.Tensor,
    transforms: torch.Tensor,
    indices: torch.Tensor | None = None,
    edge_terms: torch.Tensor | None = None,
) -> torch.Tensor:
    """Correct LBS normals ``(J t1) x (J t2)``, ``J = M + sum_j u_j g_j^T + sum_j A_j S_j``.

    Args:
        verts: ``(..., V, 3)`` rest vertices.
        normals: ``(..., V, 3)`` unit rest normals.
        weights: ``(..., V, S)`` with ``indices`` (the extended support of
            :func:`weight_gradients`), or ``(..., V, J)`` dense.
        gradients: ``(..., V, S, 3)`` weight gradients in the tangent planes.
        transforms: ``(..., J, 4, 4)``.
        indices: ``(V, S)`` joint indices, or ``None``.
        edge_terms: ``(..., V, S, 3, 3)`` the edge terms ``S_j`` (:func:`weight_derivatives`,
            ``SkinnedSurface.edge_terms``); ``None`` leaves them out (the smooth-surface
            formula, for meshes fine enough that no weight jumps across one edge).

    Returns:
        ``(..., V, 3)`` unit normals.
    """
    _check_surface(verts, normals, weights, gradients, transforms, edge_terms)
    args = (verts, weights, gradients, transforms, indices, edge_terms)
    pushed = [_lbs_pushforward(*args, tangent) for tangent in tangent_frame(normals)]
    return _normalize(_cross(*pushed))


# --------------------------------------------------------------------------- DQS


def _dqs_blend(
    weights: torch.Tensor,
    transforms: torch.Tensor,
    indices: torch.Tensor | None,
    pivot: str,
    nonrigid: str,
    bind_matrices: torch.Tensor | None,
    need_dual: bool,
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor, torch.Tensor | None]:
    """Signed per-influence terms: ``(b0 (..., V, 4), sq (..., V, S, 4), sG (..., V, S, 4, 4))``.

    ``sq = s_j q_j`` and ``sG = s_j G_j`` (the blender rule's dual term, ``G_j [v; 1]`` is the dual
    part of bone ``j`` at ``v``); ``b0 = sum_j w_j s_j q_j``.
    """
    _check_option("pivot", pivot, PIVOTS)
    _check_option("non-rigid rule", nonrigid, NONRIGID_RULES)
    joints = transforms.shape[-3]
    check_weights(weights, indices, joints)
    if indices is None:
        indices = torch.arange(joints, device=weights.device).expand(weights.shape[-2:])
    indices = indices.long()
    real, dual, _ = _bone_terms(transforms, "blender", bind_matrices)
    q = real[..., indices, :]  # (..., V, S, 4)
    if pivot == "running":
        batch = broadcast_shapes(q.shape[:-1], weights.shape)
        signs = _running_signs(q.expand(batch + (4,)), weights.expand(batch))
    else:
        p = _gather_joint(real, _pivot_joints(weights, indices, pivot))  # (..., V, 4)
        signs = torch.where((q * p.unsqueeze(-2)).sum(-1) < 0, -1.0, 1.0).to(q.dtype)
    sq = signs.unsqueeze(-1) * q
    b0 = (weights.unsqueeze(-1) * sq).sum(-2)
    sg = None
    if need_dual:
        g = dual[..., indices, :].unflatten(-1, (4, 4))
        sg = signs[..., None, None] * g
    return b0, sq, signs, sg


def _rotate(real: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``R(b0 / |b0|) x`` for unnormalised ``b0 = (a, d)``: ``x + 2 d x (d x x + a x) / |b0|^2``."""
    shape = broadcast_shapes(real.shape[:-1], x.shape[:-1])
    real, x = real.expand(shape + (4,)), x.expand(shape + (3,))
    a, d = real[..., :1], real[..., 1:]
    norm2 = (real * real).sum(-1, keepdim=True).clamp_min(eps_for(real.dtype))
    cross = _cross
    return x + 2.0 * cross(d, cross(d, x) + a * x) / norm2


def _dual_position_terms(b0: torch.Tensor, be: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``p = d0 x (d0 x v + a0 v + de) + a0 de - ae d0``: DQS is ``v' = v + 2 p / |b0|^2``.

    Linear in ``(be, v)`` together for a fixed real part ``b0 = (a0, d0)``; ``be = (ae, de)``.
    """
    a0, d0, ae, de = b0[..., :1], b0[..., 1:], be[..., :1], be[..., 1:]
    return _cross(d0, _cross(d0, v) + a0 * v + de) + a0 * de - ae * d0


def _dual_position_along_real(
    b0: torch.Tensor, q: torch.Tensor, be: torch.Tensor, v: torch.Tensor
) -> torch.Tensor:
    """The derivative of :func:`_dual_position_terms` along ``q`` in the real part ``b0``."""
    a0, d0, qa, qd = b0[..., :1], b0[..., 1:], q[..., :1], q[..., 1:]
    ae, de = be[..., :1], be[..., 1:]
    return (
        _cross(qd, _cross(d0, v) + a0 * v + de)
        + _cross(d0, _cross(qd, v) + qa * v)
        + qa * de
        - ae * qd
    )


def _axial(matrix: torch.Tensor) -> torch.Tensor:
    """``eps_ilm C_lm`` of ``(..., 3, 3)``: ``sum_k a_k x b_k`` for ``C = sum_k a_k b_k^T``."""
    c = matrix
    return torch.stack(
        [c[..., 1, 2] - c[..., 2, 1], c[..., 2, 0] - c[..., 0, 2], c[..., 0, 1] - c[..., 1, 0]], -1
    )


def _dqs_pushforward(
    verts: torch.Tensor,
    weights: torch.Tensor,
    gradients: torch.Tensor,
    transforms: torch.Tensor,
    indices: torch.Tensor | None,
    pivot: str,
    nonrigid: str,
    bind_matrices: torch.Tensor | None,
    edge_terms: torch.Tensor | None,
    tangents: tuple[torch.Tensor, ...],
) -> list[torch.Tensor]:
    """``J t = J0 t + sum_j u_j (g_j . t) + sum_j (d u_j / d v) S_j t`` of DQS per tangent.

    DQS is ``v' = v + 2 p(b0, be, v) / N`` (:func:`_dual_position_terms`, ``N = |b0|^2``) with
    ``b0 = sum_j w_j s_j q_j`` and ``be = H [v; 1]``, ``H = sum_j w_j s_j G_j``. Everything is
    linear in each bone's ``(q_j, G_j)``, so the influences are blended first:

    - ``J0 t = t + 2 p(b0; H t, t) / N`` (moving ``v`` moves ``be`` by ``H t``);
    - ``sum_j u_j c_j`` is the derivative along the blend ``(sum_j c_j s_j q_j, sum_j c_j s_j
      G_j [v; 1])`` with ``c_j = g_j . t``: ``2 (p_q + p(b0; e, 0)) / N - 4 (b0 . q) p / N^2``;
    - the edge terms, with ``y_j = S_j t`` and ``M y = d0 x y + a0 y + Hd y``: ``2 m / N - 2
      M_p(z) / N^2``, ``m = sum_j [qd_j x M y_j + d0 x (qd_j x y_j + qa_j y_j) + qa_j Hd y_j -
      (Ha . y_j) qd_j + (d0 x + a0) Gd_j y_j - (Ga_j . y_j) d0]``, ``z = sum_j 2 (a0 qa_j +
      d0 . qd_j) y_j``, ``M_p(z) = d0 x M z + a0 Hd z - (Ha . z) d0``, from the sums ``sum_j
      qd_j y_j^T``, ``sum_j qa_j y_j`` and ``sum_j G_j y_j``: no per-influence matrix.
    """
    if nonrigid != "blender":
        raise TorchskinError(
            f"correct DQS normals support the non-rigid rule 'blender', got {nonrigid!r}; use "
            "the exact normals for other rules"
        )
    b0, sq, _, sg = _dqs_blend(weights, transforms, indices, pivot, nonrigid, bind_matrices, True)
    homogeneous = torch.cat([verts, torch.ones_like(verts[..., :1])], dim=-1)
    blended = (weights[..., None, None] * sg).sum(-3)  # (..., V, 4, 4): H
    be = _matvec(blended, homogeneous)
    h = blended[..., :3]  # (..., V, 4, 3): d be / d v
    ha, hd = h[..., 0, :], h[..., 1:, :]
    a0, d0 = b0[..., :1], b0[..., 1:]
    norm2 = (b0 * b0).sum(-1, keepdim=True).clamp_min(eps_for(b0.dtype))
    p = _dual_position_terms(b0, be, verts)
    if edge_terms is not None:  # M y = d0 x y + a0 y + Hd y
        eye = torch.eye(3, dtype=b0.dtype, device=b0.device)
        m_in = _skew(d0) + a0.unsqueeze(-1) * eye + hd
    pushed = []
    for t in tangents:
        t = t.expand(verts.shape)
        out = t + (2.0 / norm2) * _dual_position_terms(b0, _matvec(h, t), t)
        along = (gradients * t.unsqueeze(-2)).sum(-1).unsqueeze(-1)  # (..., V, S, 1): g_j . t
        dq = (along * sq).sum(-2)
        de = _matvec((along.unsqueeze(-1) * sg).sum(-3), homogeneous)
        dn = 2.0 * (b0 * dq).sum(-1, keepdim=True)
        inner = _dual_position_along_real(b0, dq, be, verts) + _dual_position_terms(
            b0, de, torch.zeros_like(verts)
        )
        out = out + (2.0 / norm2) * inner - (2.0 * dn / (norm2 * norm2)) * p
        if edge_terms is not None:
            y = _matvec(edge_terms, t.unsqueeze(-2))  # (..., V, S, 3): S_j t
            outer = (sq[..., 1:].unsqueeze(-1) * y.unsqueeze(-2)).sum(-3)  # sum_j qd_j y_j^T
            qa_y = (sq[..., :1] * y).sum(-2)  # sum_j qa_j y_j
            g_y = (sg[..., :3] * y.unsqueeze(-2)).sum(-1).sum(-2)  # (..., V, 4): sum_j G_j y_j
            ga, gd = g_y[..., :1], g_y[..., 1:]
            through = outer @ m_in.transpose(-1, -2)  # sum_j qd_j (M y_j)^T
            mixed = (
                _axial(through)
                + _cross(d0, _axial(outer) + qa_y)
                + _matvec(hd, qa_y)
                - _matvec(outer, ha)
                + _cross(d0, gd)
                + a0 * gd
                - ga * d0
            )
            z = 2.0 * (a0 * qa_y + _matvec(outer.transpose(-1, -2), d0))
            m_p = _cross(d0, _matvec(m_in, z)) + a0 * _matvec(hd, z)
            m_p = m_p - (ha * z).sum(-1, keepdim=True) * d0
            out = out + (2.0 / norm2) * mixed - (2.0 / (norm2 * norm2)) * m_p
        pushed.append(out)
    return pushed


def _skew(v: torch.Tensor) -> torch.Tensor:
    """``[v]x``, ``(..., 3) -> (..., 3, 3)``."""
    zero = torch.zeros_like(v[..., 0])
    x, y, z = v.unbind(-1)
    rows = [torch.stack(r, -1) for r in ((zero, -z, y), (z, zero, -x), (-y, x, zero))]
    return torch.stack(rows, -2)


def dqs_classic_normals(
    normals: torch.Tensor,
    weights: torch.Tensor,
    transforms: torch.Tensor,
    indices: torch.Tensor | None = None,
    pivot: str = "max_weight",
    nonrigid: str = "blender",
    bind_matrices: torch.Tensor | None = None,
) -> torch.Tensor:
    """Classical DQS normals: the rest normal rotated by the blended rotation ``R(c0)``.

    Args:
        normals: ``(..., V, 3)`` unit rest normals.
        weights: ``(..., V, K)`` with ``indices``, or ``(..., V, J)`` dense.
        transforms: ``(..., J, 4, 4)``.
        indices: ``(V, K)`` joint indices, or ``None``.
        pivot: as :func:`~torchskin.functional.dqs.dual_quaternion_skinning`.
        nonrigid: as :func:`~torchskin.functional.dqs.dual_quaternion_skinning` (both rules
            rotate by the blend of the bones' rotations).
        bind_matrices: as :func:`~torchskin.functional.dqs.dual_quaternion_skinning`.

    Returns:
        ``(..., V, 3)`` unit normals.
    """
    _check_surface(None, normals, weights, None, transforms)
    if nonrigid == "two_phase":  # the rotation of two_phase is the polar one
        bind_matrices = None
    b0 = _dqs_blend(weights, transforms, indices, pivot, nonrigid, bind_matrices, False)[0]
    return _normalize(_rotate(b0, normals))


def dqs_correct_normals(
    verts: torch.Tensor,
    normals: torch.Tensor,
    weights: torch.Tensor,
    gradients: torch.Tensor,
    transforms: torch.Tensor,
    indices: torch.Tensor | None = None,
    pivot: str = "max_weight",
    nonrigid: str = "blender",
    bind_matrices: torch.Tensor | None = None,
    edge_terms: torch.Tensor | None = None,
) -> torch.Tensor:
    """Correct DQS normals ``(J t1) x (J t2)``, ``J = J0 + sum_j u_j g_j^T + (d u_j/d v) S_j``.

    ``J0`` is the Jacobian of DQS in the position with the weights fixed (the blended rotation
    for rigid bones; the blender rule's per-vertex translations add to it for scaled bones),
    ``u_j = d v' / d w_j`` the derivative of the normalised blend along bone ``j``'s signed dual
    quaternion, and ``S_j`` the edge terms.

    Args:
        verts: ``(..., V, 3)`` rest vertices.
        normals: ``(..., V, 3)`` unit rest normals.
        weights: ``(..., V, S)`` with ``indices``, or ``(..., V, J)`` dense.
        gradients: ``(..., V, S, 3)`` weight gradients in the tangent planes.
        transforms: ``(..., J, 4, 4)``.
        indices: ``(V, S)`` joint indices, or ``None``.
        pivot: as :func:`~torchskin.functional.dqs.dual_quaternion_skinning`.
        nonrigid: ``"blender"`` only (use :func:`exact_normals` for ``"two_phase"``).
        bind_matrices: as :func:`~torchskin.functional.dqs.dual_quaternion_skinning`.
        edge_terms: as :func:`lbs_correct_normals`.

    Returns:
        ``(..., V, 3)`` unit normals.

    Raises:
        TorchskinError: for ``nonrigid="two_phase"`` or unknown option names.
    """
    _check_surface(verts, normals, weights, gradients, transforms, edge_terms)
    options = (pivot, nonrigid, bind_matrices, edge_terms, tangent_frame(normals))
    pushed = _dqs_pushforward(verts, weights, gradients, transforms, indices, *options)
    return _normalize(_cross(*pushed))


def _mix_factor(mix: torch.Tensor | float, like: torch.Tensor, dims: int = 2) -> torch.Tensor:
    """``mix`` (a float or ``(..., V)``) with ``dims`` trailing dims, to scale ``like``."""
    mix = torch.as_tensor(mix, dtype=like.dtype, device=like.device)
    return mix[(..., *([None] * dims))] if mix.dim() > 0 else mix


def blended_classic_normals(
    normals: torch.Tensor,
    weights: torch.Tensor,
    transforms: torch.Tensor,
    mix: torch.Tensor | float,
    indices: torch.Tensor | None = None,
    pivot: str = "max_weight",
    nonrigid: str = "blender",
    bind_matrices: torch.Tensor | None = None,
) -> torch.Tensor:
    """Classical normals of the LBS/DQS mix: ``cof((1 - m) M + m R(c0)) n``.

    Args:
        normals: ``(..., V, 3)`` unit rest normals.
        weights: ``(..., V, K)`` with ``indices``, or ``(..., V, J)`` dense.
        transforms: ``(..., J, 4, 4)``.
        mix: ``(..., V)`` or a float, 0 = LBS, 1 = DQS.
        indices: ``(V, K)`` joint indices, or ``None``.
        pivot: as :func:`dqs_classic_normals`.
        nonrigid: as :func:`dqs_classic_normals`.
        bind_matrices: as :func:`dqs_classic_normals`.

    Returns:
        ``(..., V, 3)`` unit normals.
    """
    _check_surface(None, normals, weights, None, transforms)
    linear = blend_transforms(weights, transforms, indices)[..., :3]
    if nonrigid == "two_phase":
        bind_matrices = None
    b0 = _dqs_blend(weights, transforms, indices, pivot, nonrigid, bind_matrices, False)[0]
    eye = torch.eye(3, dtype=linear.dtype, device=linear.device)
    rotation = torch.stack(
        [_rotate(b0, eye[c].expand(b0.shape[:-1] + (3,))) for c in range(3)], dim=-1
    )
    m = _mix_factor(mix, linear)
    return _normalize(_matvec(cofactor(linear + m * (rotation - linear)), normals))


def blended_correct_normals(
    verts: torch.Tensor,
    normals: torch.Tensor,
    weights: torch.Tensor,
    gradients: torch.Tensor,
    transforms: torch.Tensor,
    mix: torch.Tensor | float,
    indices: torch.Tensor | None = None,
    pivot: str = "max_weight",
    nonrigid: str = "blender",
    bind_matrices: torch.Tensor | None = None,
    edge_terms: torch.Tensor | None = None,
) -> torch.Tensor:
    """Correct normals of the LBS/DQS mix: the mixed Jacobian ``(1 - m) J_lbs + m J_dqs``.

    Args:
        verts: ``(..., V, 3)`` rest vertices.
        normals: ``(..., V, 3)`` unit rest normals.
        weights: ``(..., V, S)`` with ``indices``, or ``(..., V, J)`` dense.
        gradients: ``(..., V, S, 3)`` weight gradients.
        transforms: ``(..., J, 4, 4)``.
        mix: ``(..., V)`` or a float, 0 = LBS, 1 = DQS.
        indices: ``(V, S)`` joint indices, or ``None``.
        pivot: as :func:`dqs_correct_normals`.
        nonrigid: as :func:`dqs_correct_normals`.
        bind_matrices: as :func:`dqs_correct_normals`.
        edge_terms: as :func:`lbs_correct_normals`.

    Returns:
        ``(..., V, 3)`` unit normals.
    """
    _check_surface(verts, normals, weights, gradients, transforms, edge_terms)
    tangents = tangent_frame(normals)
    options = (pivot, nonrigid, bind_matrices, edge_terms, tangents)
    dqs = _dqs_pushforward(verts, weights, gradients, transforms, indices, *options)
    args = (verts, weights, gradients, transforms, indices, edge_terms)
    pushed = []
    for tangent, dqs_t in zip(tangents, dqs, strict=True):
        lbs_t = _lbs_pushforward(*args, tangent)
        pushed.append(lbs_t + _mix_factor(mix, lbs_t, 1) * (dqs_t - lbs_t))
    return _normalize(_cross(*pushed))


# --------------------------------------------------------------------------- exact


def exact_normals(
    deform: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    verts: torch.Tensor,
    normals: torch.Tensor,
    weights: torch.Tensor,
    gradients: torch.Tensor,
    return_positions: bool = False,
    edge_terms: torch.Tensor | None = None,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Exact normals ``(J t1) x (J t2)`` of any differentiable deformer, by forward-mode AD.

    Two Jacobian-vector products of ``deform`` (``torch.func.jvp``) push the rest tangents
    forward: tangent ``t_k`` of the positions and ``g . t_k`` of the weights. With edge terms,
    ``sum_j d^2 v' / (d v d w_j) [S_j t_k]`` is added, by nested products (three per tangent):
    for LBS and DQS this is the Jacobian of their correct normals.

    Args:
        deform: ``deform(verts, weights) -> (..., V, 3)`` posed vertices (a closure over the
            transforms and options, e.g. ``lambda v, w: linear_blend_skinning(v, w, T, idx)``).
        verts: ``(..., V, 3)`` rest vertices, as ``deform`` takes them. Pass them batched,
            ``(1, V, 3)`` or ``(B, V, 3)``, to LBS and DQS: their unbatched routes use a CSR
            product that has no forward-mode rule.
        normals: ``(V, 3)`` unit rest normals (broadcastable to ``verts``).
        weights: ``(..., V, S)`` weights, as ``deform`` takes them (the extended support).
        gradients: ``(..., V, S, 3)`` weight gradients, the batch dims of ``weights``.
        return_positions: also return the posed vertices.
        edge_terms: ``(..., V, S, 3, 3)`` the edge terms (:func:`weight_derivatives`), or
            ``None``.

    Returns:
        ``(..., V, 3)`` unit normals, or ``(normals, positions)``.

    Raises:
        TorchskinError: when ``deform`` does not support forward-mode AD.
    """
    sizes = check_shape("normals", normals, ("...", "V", 3))
    check_shape("verts", verts, ("...", sizes["V"], 3))
    check_shape("weights", weights, ("...", sizes["V"], "S"), sizes)
    check_shape("gradients", gradients, weights.shape + (3,))
    check_same_float(verts=verts, normals=normals, weights=weights, gradients=gradients)
    if edge_terms is not None:
        check_shape("edge_terms", edge_terms, weights.shape + (3, 3))
        check_same_float(verts=verts, edge_terms=edge_terms)
    verts = verts.contiguous()  # forward-mode duals of an expanded view would share memory
    t1, t2 = tangent_frame(normals)
    pushed = []
    posed = None
    for tangent in (t1, t2):
        tangent_w = (gradients * tangent.unsqueeze(-2)).sum(-1)
        if tangent_w.shape != weights.shape:
            raise ShapeError(
                f"`normals` {tuple(normals.shape)} must not add batch dims to `weights` "
                f"{tuple(weights.shape)}"
            )
        try:
            posed, out = torch.func.jvp(
                deform, (verts, weights), (tangent.expand(verts.shape), tangent_w)
            )
            if edge_terms is not None:
                moved = _matvec(edge_terms, tangent.unsqueeze(-2))  # (..., V, S, 3): S_j t
                out = out + _mixed_pushforward(deform, verts, weights, moved)
        except (RuntimeError, NotImplementedError) as error:
            first = str(error).strip().splitlines()[0] if str(error).strip() else type(error)
            raise TorchskinError(
                f"exact normals need a deformer that supports forward-mode AD (torch.func.jvp); "
                f"it failed with: {first} (unbatched (V, 3) rest vertices take the CSR routes "
                "of LBS and DQS, which have none: pass them as (1, V, 3))"
            ) from error
        pushed.append(out)
    result = _normalize(torch.linalg.cross(pushed[0], pushed[1]))
    return (result, posed) if return_positions else result


def _mixed_pushforward(
    deform: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    verts: torch.Tensor,
    weights: torch.Tensor,
    moved: torch.Tensor,
) -> torch.Tensor:
    """``sum_j d^2 v' / (d v d w_j) [y_j]`` for ``y = moved (..., V, S, 3)``.

    ``sum_c`` of the mixed derivative along position axis ``c`` and weight direction ``y_c``.
    """
    weights = weights.contiguous()  # nested duals need their own memory
    total = torch.zeros((), dtype=verts.dtype, device=verts.device)
    no_weights = torch.zeros(weights.shape, dtype=weights.dtype, device=weights.device)
    for c in range(3):
        axis = torch.zeros(verts.shape, dtype=verts.dtype, device=verts.device)
        axis[..., c] = 1.0

        def along_axis(v: torch.Tensor, w: torch.Tensor, axis: torch.Tensor = axis) -> torch.Tensor:
            return torch.func.jvp(deform, (v, w), (axis, no_weights))[1]

        direction = moved[..., c].expand(weights.shape).contiguous()
        mixed = torch.func.jvp(along_axis, (verts, weights), (torch.zeros_like(axis), direction))
        total = total + mixed[1]
    return total


def angle_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Angle in degrees between vectors ``(..., 3)``, by ``atan2(|a x b|, a . b)``."""
    sine = torch.linalg.vector_norm(torch.linalg.cross(a, b), dim=-1)
    return torch.rad2deg(torch.atan2(sine, (a * b).sum(-1)))
