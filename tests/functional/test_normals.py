"""Skinned normals: classic, correct (first order), exact (jvp) and recomputed."""

from __future__ import annotations

import math

import pytest
import torch

from torchskin.errors import ShapeError, TorchskinError
from torchskin.functional.dqs import dual_quaternion_skinning
from torchskin.functional.lbs import blend_transforms, linear_blend_skinning
from torchskin.functional.lie import se3_exp
from torchskin.functional.normals import (
    angle_between,
    blended_classic_normals,
    blended_correct_normals,
    cofactor,
    dqs_classic_normals,
    dqs_correct_normals,
    exact_normals,
    lbs_classic_normals,
    lbs_correct_normals,
    skinned_surface,
    tangent_frame,
    vertex_normals,
    weight_gradients,
    weld_vertices,
)
from torchskin.functional.rotation import axis_angle_to_matrix
from torchskin.testing import assert_close, random_rigid


def grid_mesh(n: int = 9, dtype: torch.dtype = torch.float64) -> tuple[torch.Tensor, torch.Tensor]:
    """A wavy ``n x n`` height field over [-1, 1]^2, counter-clockwise seen from +z."""
    s = torch.linspace(-1.0, 1.0, n, dtype=torch.float64)
    x, y = torch.meshgrid(s, s, indexing="ij")
    z = 0.2 * torch.sin(2 * x) * torch.cos(y)
    verts = torch.stack([x, y, z], -1).reshape(-1, 3)
    idx = torch.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = torch.cat([torch.stack([a, b, c], -1), torch.stack([a, c, d], -1)]).reshape(-1, 3)
    return verts.to(dtype), faces


def smooth_weights(verts: torch.Tensor, joints: int = 3) -> torch.Tensor:
    """Dense ``(V, J)`` weights: a softmax of distances to centres spread over the grid."""
    angle = torch.arange(joints, dtype=verts.dtype) * (2 * math.pi / joints)
    centres = 0.8 * torch.stack([angle.cos(), angle.sin()], -1)
    dist = ((verts[:, None, :2] - centres) ** 2).sum(-1)
    return torch.softmax(-3.0 * dist, dim=-1)


def rig(dtype: torch.dtype = torch.float64, joints: int = 3, n: int = 9) -> dict:
    verts, faces = grid_mesh(n, dtype)
    weights = smooth_weights(verts, joints)
    surface = skinned_surface(verts, faces, weights)
    return {"verts": verts, "faces": faces, "surface": surface, "dense": weights}


def bend(joints: int, scale: float, dtype: torch.dtype, batch: tuple = ()) -> torch.Tensor:
    """Smooth poses ``exp(scale xi_j)`` with fixed twists ``xi_j``, ``(*batch, J, 4, 4)``."""
    gen = torch.Generator().manual_seed(7)
    xi = torch.randn(batch + (joints, 6), generator=gen, dtype=torch.float64)
    return se3_exp(scale * xi).to(dtype)


def kinds(r: dict, transforms: torch.Tensor) -> dict[str, torch.Tensor]:
    s, verts = r["surface"], r["verts"]
    batch = transforms.shape[:-3]
    rest = verts.expand((batch or (1,)) + verts.shape)  # batched: the jvp-able routes
    idx = s.indices

    def lbs(v: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        return linear_blend_skinning(v, w, transforms, idx)

    def dqs(v: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        return dual_quaternion_skinning(v, w, transforms, idx)

    def recomputed(posed: torch.Tensor) -> torch.Tensor:
        return vertex_normals(posed, r["faces"], index_map=s.index_map).reshape(shape)

    args = (s.normals, s.weights, transforms, idx)
    grads = (verts, s.normals, s.weights, s.gradients, transforms, idx)
    edges = {"edge_terms": s.edge_terms}
    shape = batch + verts.shape
    exact = (rest, s.normals, s.weights, s.gradients)
    return {
        "lbs classic": lbs_classic_normals(*args),
        "lbs smooth": lbs_correct_normals(*grads),
        "lbs correct": lbs_correct_normals(*grads, **edges),
        "lbs exact": exact_normals(lbs, *exact, **edges).reshape(shape),
        "dqs classic": dqs_classic_normals(*args),
        "dqs smooth": dqs_correct_normals(*grads),
        "dqs correct": dqs_correct_normals(*grads, **edges),
        "dqs exact": exact_normals(dqs, *exact, **edges).reshape(shape),
        "mix classic": blended_classic_normals(*args[:3], 0.3, idx),
        "mix correct": blended_correct_normals(*grads[:5], 0.3, idx, **edges),
        "lbs recomputed": recomputed(lbs(rest, s.weights)),
        "dqs recomputed": recomputed(dqs(rest, s.weights)),
    }


# --------------------------------------------------------------------------- mesh pieces


def test_vertex_normals_of_a_plane_point_up(dtype: torch.dtype) -> None:
    verts, faces = grid_mesh(5, dtype)
    verts = verts * torch.tensor([1.0, 1.0, 0.0], dtype=dtype)
    for weighting in ("area", "angle"):
        normals = vertex_normals(verts, faces, weighting)
        assert_close(normals, torch.tensor([0.0, 0.0, 1.0], dtype=dtype).expand_as(normals))


def test_vertex_normals_batch_and_unused_vertex() -> None:
    verts, faces = grid_mesh(5)
    verts = torch.cat([verts, torch.ones(1, 3, dtype=verts.dtype)])  # no face uses it
    gen = torch.Generator().manual_seed(1)
    rotations = axis_angle_to_matrix(torch.randn(2, 3, 3, dtype=verts.dtype, generator=gen))
    posed = verts @ rotations.transpose(-1, -2)  # (2, 3, V, 3)
    normals = vertex_normals(posed, faces, "angle")
    assert normals.shape == (2, 3, verts.shape[0], 3)
    expected = vertex_normals(verts, faces, "angle") @ rotations.transpose(-1, -2)
    assert_close(normals, expected)
    assert torch.all(normals[..., -1, :] == 0)


def test_welding_makes_seams_continuous() -> None:
    r = rig()
    verts, faces, weights = r["verts"], r["faces"], r["dense"]
    # Cut the grid along its middle column: duplicate those vertices for the faces on one side.
    n = 9
    column = torch.arange(n) * n + n // 2
    duplicate = torch.arange(verts.shape[0], verts.shape[0] + n)
    remap = torch.arange(verts.shape[0] + n)
    remap[column] = duplicate
    right = verts[faces].mean(1)[:, 1] > verts[column[0], 1]
    cut_faces = torch.where(right[:, None], remap[faces], faces)
    cut_verts = torch.cat([verts, verts[column]])
    cut_weights = torch.cat([weights, weights[column]])
    welded, welded_faces, index_map = weld_vertices(cut_verts, cut_faces)
    assert welded.shape[0] == verts.shape[0]
    assert torch.equal(index_map[column], index_map[duplicate])
    cut = skinned_surface(cut_verts, cut_faces, cut_weights)
    assert_close(cut.normals[column], r["surface"].normals[column])
    assert_close(cut.normals[duplicate], r["surface"].normals[column])
    dense = torch.zeros(cut_verts.shape[0], 3, 3, dtype=verts.dtype)
    dense.scatter_add_(1, cut.indices[..., None].expand(-1, -1, 3), cut.gradients)
    ref = torch.zeros(verts.shape[0], 3, 3, dtype=verts.dtype)
    ref.scatter_add_(1, r["surface"].indices[..., None].expand(-1, -1, 3), r["surface"].gradients)
    assert_close(dense[duplicate], ref[column])
    assert_close(dense[column], ref[column])
    unwelded = skinned_surface(cut_verts, cut_faces, cut_weights, weld=False)
    assert not torch.allclose(unwelded.normals[column], r["surface"].normals[column])


def test_weight_gradients_of_a_linear_function_are_exact(dtype: torch.dtype) -> None:
    verts, faces = grid_mesh(6, dtype)
    verts = verts * torch.tensor([1.0, 1.0, 0.0], dtype=dtype)  # a plane: linear stays linear
    a = 0.5 + 0.2 * verts[:, 0] - 0.1 * verts[:, 1]
    weights = torch.stack([a, 1 - a], -1)
    grads, ext_w, ext_i = weight_gradients(verts, faces, weights)
    assert torch.equal(ext_i, torch.tensor([0, 1]).expand(verts.shape[0], 2))
    assert_close(ext_w, weights)
    expected = torch.tensor([0.2, -0.1, 0.0], dtype=dtype)
    assert_close(grads[:, 0], expected.expand(verts.shape[0], 3), scale=10)
    assert_close(grads[:, 1], -expected.expand(verts.shape[0], 3), scale=10)


def test_weight_gradients_extend_the_support_to_neighbours() -> None:
    verts, faces = grid_mesh(5)
    # Joint 1 only on the last row: the row before gets it with weight 0 and a gradient.
    weights = torch.zeros(verts.shape[0], 2, dtype=verts.dtype)
    last = verts[:, 0] > 0.99
    weights[:, 0] = torch.where(last, 0.0, 1.0)
    weights[:, 1] = 1 - weights[:, 0]
    indices = torch.where(last[:, None], torch.tensor([1, 0]), torch.tensor([0, 1]))
    sparse_w = torch.gather(weights, 1, indices)[:, :1]
    sparse_i = indices[:, :1]
    grads, ext_w, ext_i = weight_gradients(verts, faces, sparse_w, sparse_i)
    before = (verts[:, 0] > 0.49) & ~last
    assert ext_w.shape[1] == 2
    assert torch.all(ext_i[before, 0] == 0) and torch.all(ext_i[before, 1] == 1)
    assert torch.all(ext_w[before, 1] == 0)
    assert torch.all(grads[before, 1, 0] > 0)
    assert_close(grads.sum(1), torch.zeros_like(grads[:, 0]), atol=1e-12, rtol=0)
    assert_close(torch.gather(ext_w, 1, torch.zeros_like(ext_i[:, :1])), sparse_w)


def test_tangent_frame_is_right_handed(generator: torch.Generator) -> None:
    n = torch.nn.functional.normalize(torch.randn(50, 3, generator=generator, dtype=torch.float64))
    t1, t2 = tangent_frame(n)
    assert_close(torch.linalg.cross(t1, t2), n)
    assert_close((t1 * n).sum(-1), torch.zeros(50, dtype=n.dtype), atol=1e-12, rtol=0)


def test_cofactor_is_det_times_inverse_transpose(generator: torch.Generator) -> None:
    a = torch.randn(4, 3, 3, generator=generator, dtype=torch.float64)
    expected = torch.linalg.det(a)[:, None, None] * torch.linalg.inv(a).transpose(-1, -2)
    assert_close(cofactor(a), expected)
    x, y = torch.randn(2, 4, 3, generator=generator, dtype=torch.float64)
    lhs = torch.linalg.cross(a @ x[..., None], a @ y[..., None], dim=-2)[..., 0]
    assert_close(lhs, (cofactor(a) @ torch.linalg.cross(x, y)[..., None])[..., 0])


# --------------------------------------------------------------------------- identities


@pytest.mark.parametrize("batch", [(), (2,), (2, 3)])
def test_rigid_motion_rotates_every_kind(batch: tuple, dtype: torch.dtype) -> None:
    r = rig(dtype)
    gen = torch.Generator().manual_seed(3)
    rigid = random_rigid(*batch, dtype=dtype, generator=gen)
    transforms = rigid.unsqueeze(-3).expand(batch + (3, 4, 4))
    expected = (rigid[..., None, :3, :3] @ r["surface"].normals[..., None])[..., 0]
    for name, normals in kinds(r, transforms).items():
        assert normals.shape == batch + (r["verts"].shape[0], 3), name
        assert_close(normals, expected, scale=100)


def test_constant_weights_make_classic_equal_correct(dtype: torch.dtype) -> None:
    verts, faces = grid_mesh(7, dtype)
    weights = torch.tensor([0.2, 0.5, 0.3], dtype=dtype).expand(verts.shape[0], 3)
    surface = skinned_surface(verts, faces, weights)
    assert surface.gradients.abs().max() < 1e-6
    gen = torch.Generator().manual_seed(5)
    transforms = random_rigid(4, 3, dtype=dtype, generator=gen)
    scaled = transforms.clone()
    scaled[..., :3, :3] = scaled[..., :3, :3] * torch.tensor([1.5, 0.7, 1.2], dtype=dtype)
    s = surface
    lbs_args = (s.normals, s.weights, scaled, s.indices)
    assert surface.edge_terms.abs().max() < 1e-6
    edges = {"edge_terms": s.edge_terms}
    lbs_grads = (verts, s.normals, s.weights, s.gradients, scaled, s.indices)
    expected = lbs_classic_normals(*lbs_args)
    assert_close(lbs_correct_normals(*lbs_grads, **edges), expected, scale=100)
    dqs_args = (s.normals, s.weights, transforms, s.indices)
    dqs_grads = (verts, s.normals, s.weights, s.gradients, transforms, s.indices)
    expected = dqs_classic_normals(*dqs_args)
    assert_close(dqs_correct_normals(*dqs_grads, **edges), expected, scale=100)


def test_classic_lbs_keeps_orientation_under_a_mirror() -> None:
    r = rig()
    mirror = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=torch.float64))
    transforms = mirror.expand(3, 4, 4)
    s = r["surface"]
    normals = lbs_classic_normals(s.normals, s.weights, transforms, s.indices)
    posed = linear_blend_skinning(r["verts"], s.weights, transforms, s.indices)
    recomputed = vertex_normals(posed, r["faces"])
    # The mirrored mesh's faces turn inside out; the cofactor follows them.
    assert_close(normals, recomputed)


def _deformer(
    method: str, transforms: torch.Tensor, indices: torch.Tensor, pivot: str = "max_weight"
):  # noqa: ANN202
    if method == "lbs":
        return lambda v, w: linear_blend_skinning(v, w, transforms, indices)
    return lambda v, w: dual_quaternion_skinning(v, w, transforms, indices, pivot=pivot)


@pytest.mark.parametrize("method", ["lbs", "dqs"])
@pytest.mark.parametrize("with_edges", [False, True])
def test_closed_form_correct_normals_equal_the_jvp_route(method: str, with_edges: bool) -> None:
    r = rig(joints=4)
    s, verts = r["surface"], r["verts"]
    transforms = bend(4, 0.6, torch.float64, (2,))
    edges = s.edge_terms if with_edges else None
    correct = lbs_correct_normals if method == "lbs" else dqs_correct_normals
    closed = correct(
        verts, s.normals, s.weights, s.gradients, transforms, s.indices, edge_terms=edges
    )
    deform = _deformer(method, transforms, s.indices)
    rest = verts.expand(2, -1, -1)
    exact = exact_normals(deform, rest, s.normals, s.weights, s.gradients, edge_terms=edges)
    assert_close(closed, exact, scale=100)


@pytest.mark.parametrize("pivot", ["max_weight", "first", "running"])
def test_dqs_correct_with_scaled_bones_equals_the_jvp_route(pivot: str) -> None:
    r = rig(joints=3)
    s, verts = r["surface"], r["verts"]
    base = bend(3, 0.5, torch.float64)
    base[..., :3, :3] = base[..., :3, :3] * torch.tensor([1.3, 0.8, 1.1], dtype=torch.float64)
    args = (verts, s.normals, s.weights, s.gradients, base, s.indices, pivot)
    deform = _deformer("dqs", base, s.indices, pivot)
    for edges in (None, s.edge_terms):
        closed = dqs_correct_normals(*args, edge_terms=edges)
        exact = exact_normals(deform, verts[None], *args[1:4], edge_terms=edges)[0]
        assert_close(closed, exact, scale=100)


def _step_rig(n: int = 9) -> dict:
    """A coarse sheet whose weight jumps from joint 0 to joint 1 across one column of edges."""
    verts, faces = grid_mesh(n)
    right = (verts[:, 0] > 1e-9).double()
    weights = torch.stack([1 - right, right], -1)
    return {"verts": verts, "faces": faces, "surface": skinned_surface(verts, faces, weights)}


def _flat_triangle_normals(r: dict, posed: torch.Tensor, j0: torch.Tensor) -> torch.Tensor:
    """Normals of ``J0 + avg_f (posed edges - J0 e) [e1 e2]^+`` over each vertex's corners."""
    verts, faces = r["verts"], r["faces"]
    jacobian = torch.zeros_like(j0)
    area = torch.zeros(verts.shape[0], dtype=verts.dtype)
    for c in range(3):
        i, j, k = faces[:, c], faces[:, (c + 1) % 3], faces[:, (c + 2) % 3]
        rest_edges = torch.stack([verts[j] - verts[i], verts[k] - verts[i]], -1)  # (F, 3, 2)
        posed_edges = torch.stack(
            [posed[..., j, :] - posed[..., i, :], posed[..., k, :] - posed[..., i, :]], -1
        )
        moved = posed_edges - j0[..., i, :, :] @ rest_edges
        a = 0.5 * torch.linalg.cross(rest_edges[..., 0], rest_edges[..., 1]).norm(dim=-1)
        face_jacobian = moved @ torch.linalg.pinv(rest_edges)
        jacobian = jacobian.index_add(-3, i, a[:, None, None] * face_jacobian)
        area = area.index_add(0, i, a)
    jacobian = j0 + jacobian / area[:, None, None]
    t1, t2 = tangent_frame(r["surface"].normals)
    pushed = [(jacobian @ t[..., None])[..., 0] for t in (t1, t2)]
    return torch.nn.functional.normalize(torch.linalg.cross(*pushed), dim=-1)


def test_lbs_edge_terms_reproduce_the_posed_flat_triangles() -> None:
    for r in (rig(joints=3), _step_rig()):
        s, verts = r["surface"], r["verts"]
        transforms = bend(s.indices.max() + 1, 0.6, torch.float64, (2,))
        posed = linear_blend_skinning(verts, s.weights, transforms, s.indices)
        j0 = blend_transforms(s.weights, transforms, s.indices)[..., :3]
        expected = _flat_triangle_normals(r, posed, j0)
        args = (verts, s.normals, s.weights, s.gradients, transforms, s.indices)
        assert_close(lbs_correct_normals(*args, edge_terms=s.edge_terms), expected, scale=100)
        smooth = lbs_correct_normals(*args)
        assert angle_between(smooth, expected).max() > 1.0  # the edge terms really matter


def test_edge_terms_vanish_as_the_mesh_is_refined() -> None:
    sizes = [float(rig(n=n)["surface"].edge_terms.abs().amax()) for n in (9, 17, 33)]
    assert sizes[1] < 0.6 * sizes[0] and sizes[2] < 0.6 * sizes[1]  # ~ the edge length


def test_correct_beats_classic_where_a_weight_jumps_across_one_edge() -> None:
    r = _step_rig()
    s, verts = r["surface"], r["verts"]
    x = verts[:, 0]
    mask = (x > -1e-9) & (x < 0.3)  # the two columns either side of the jump
    # Bone 1 bends the sheet about the line x = 0.125 (between the columns), as a joint does.
    angles = torch.tensor([0.5, 1.0, 1.5], dtype=torch.float64)
    axis = torch.nn.functional.normalize(torch.tensor([0.2, 1.0, 0.1], dtype=torch.float64), dim=0)
    transforms = torch.eye(4, dtype=torch.float64).repeat(3, 2, 1, 1)
    rotation = axis_angle_to_matrix(angles[:, None] * axis)
    pivot = torch.tensor([0.125, 0.0, 0.0], dtype=torch.float64)
    transforms[:, 1, :3, :3] = rotation
    transforms[:, 1, :3, 3] = pivot - rotation @ pivot
    for method in ("lbs", "dqs"):
        deform = _deformer(method, transforms, s.indices)
        posed = deform(verts.expand(3, -1, -1), s.weights)
        reference = vertex_normals(posed, r["faces"])
        classic_fn = lbs_classic_normals if method == "lbs" else dqs_classic_normals
        correct_fn = lbs_correct_normals if method == "lbs" else dqs_correct_normals
        classic = classic_fn(s.normals, s.weights, transforms, s.indices)
        args = (verts, s.normals, s.weights, s.gradients, transforms, s.indices)
        correct = correct_fn(*args, edge_terms=s.edge_terms)
        smooth = correct_fn(*args)
        errors = {
            k: angle_between(v, reference)[:, mask]
            for k, v in {"classic": classic, "correct": correct, "smooth": smooth}.items()
        }
        assert errors["correct"].median() < 0.5 * errors["classic"].median(), method
        assert errors["correct"].quantile(0.95) < 0.5 * errors["classic"].quantile(0.95), method
        # Without the edge terms the smooth-surface formula is no better than classic here.
        assert errors["smooth"].quantile(0.95) > errors["correct"].quantile(0.95), method


def test_exact_normals_match_finite_differences() -> None:
    r = rig(joints=4)
    s, verts = r["surface"], r["verts"]
    transforms = bend(4, 0.7, torch.float64)

    def deform(v: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        return dual_quaternion_skinning(v, w, transforms, s.indices)

    t1, t2 = tangent_frame(s.normals)
    h = 1e-6
    pushed = []
    for t in (t1, t2):
        tw = (s.gradients * t.unsqueeze(-2)).sum(-1)
        plus = deform((verts + h * t)[None], s.weights + h * tw)[0]
        minus = deform((verts - h * t)[None], s.weights - h * tw)[0]
        pushed.append((plus - minus) / (2 * h))
    expected = torch.nn.functional.normalize(torch.linalg.cross(*pushed), dim=-1)
    exact = exact_normals(deform, verts[None], s.normals, s.weights, s.gradients)[0]
    assert_close(exact, expected, atol=1e-7, rtol=0)
    # The edge terms: sum_c of mixed second differences along axis c and weights S t.
    h = 1e-4
    for t, first in zip((t1, t2), list(pushed), strict=True):
        moved = (s.edge_terms * t[:, None, None, :]).sum(-1)  # (V, S, 3)
        for c in range(3):
            axis = torch.zeros(3, dtype=verts.dtype)
            axis[c] = h
            y = h * moved[..., c]
            corners = [
                deform((verts + a * axis)[None], s.weights + b * y)[0]
                for a in (1, -1)
                for b in (1, -1)
            ]
            first = first + (corners[0] - corners[1] - corners[2] + corners[3]) / (4 * h * h)
        pushed.append(first)
    expected = torch.nn.functional.normalize(torch.linalg.cross(pushed[2], pushed[3]), dim=-1)
    exact = exact_normals(
        deform, verts[None], s.normals, s.weights, s.gradients, edge_terms=s.edge_terms
    )
    assert_close(exact[0], expected, atol=1e-6, rtol=0)


def test_normals_are_unit_and_finite(dtype: torch.dtype) -> None:
    r = rig(dtype, joints=4)
    transforms = bend(4, 1.5, dtype, (3,))
    for name, normals in kinds(r, transforms).items():
        assert torch.isfinite(normals).all(), name
        assert_close(normals.norm(dim=-1), torch.ones(normals.shape[:-1], dtype=dtype), scale=10)


def test_correct_beats_classic_on_a_bent_sheet() -> None:
    r = rig(joints=3, n=21)
    transforms = bend(3, 0.5, torch.float64, (2,))
    out = kinds(r, transforms)
    for method in ("lbs", "dqs"):
        classic = angle_between(out[f"{method} classic"], out[f"{method} recomputed"])
        correct = angle_between(out[f"{method} correct"], out[f"{method} recomputed"])
        assert correct.median() < 0.5 * classic.median()
        assert correct.quantile(0.95) < 0.5 * classic.quantile(0.95)


# --------------------------------------------------------------------------- autograd


def test_gradcheck_correct_normals() -> None:
    r = rig(joints=3, n=3)
    s, verts = r["surface"], r["verts"]
    transforms = bend(3, 0.5, torch.float64).requires_grad_(True)
    v = verts.clone().requires_grad_(True)
    g = s.gradients.clone().requires_grad_(True)

    e = s.edge_terms.clone().requires_grad_(True)

    def lbs(v: torch.Tensor, g: torch.Tensor, t: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        return lbs_correct_normals(v, s.normals, s.weights, g, t, s.indices, e)

    def dqs(v: torch.Tensor, g: torch.Tensor, t: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        return dqs_correct_normals(v, s.normals, s.weights, g, t, s.indices, edge_terms=e)

    assert torch.autograd.gradcheck(lbs, (v, g, transforms, e))
    assert torch.autograd.gradcheck(dqs, (v, g, transforms, e), fast_mode=True)


def test_gradcheck_classic_exact_and_surface() -> None:
    verts, faces = grid_mesh(3)
    weights = smooth_weights(verts)
    s = skinned_surface(verts, faces, weights)
    transforms = bend(3, 0.5, torch.float64).requires_grad_(True)

    def classic(t: torch.Tensor) -> torch.Tensor:
        return lbs_classic_normals(s.normals, s.weights, t, s.indices) + dqs_classic_normals(
            s.normals, s.weights, t, s.indices
        )

    def exact(t: torch.Tensor) -> torch.Tensor:
        def deform(v: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
            return dual_quaternion_skinning(v, w, t, s.indices)

        return exact_normals(deform, verts[None], s.normals, s.weights, s.gradients)

    def surface(v: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = skinned_surface(v, faces, w, weld=False)
        return out.normals, out.gradients, out.edge_terms

    assert torch.autograd.gradcheck(classic, (transforms,), fast_mode=True)
    assert torch.autograd.gradcheck(exact, (transforms,), fast_mode=True)
    v = verts.clone().requires_grad_(True)
    w = weights.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(surface, (v, w), fast_mode=True)


# --------------------------------------------------------------------------- errors


def test_errors() -> None:
    verts, faces = grid_mesh(3)
    with pytest.raises(TorchskinError, match="unknown weighting 'volume'"):
        vertex_normals(verts, faces, "volume")
    with pytest.raises(ShapeError, match="must index the 9 vertices"):
        vertex_normals(verts, faces + 5)
    with pytest.raises(ShapeError, match="integer"):
        vertex_normals(verts, faces.double())
    r = rig(n=3)
    s = r["surface"]
    transforms = bend(3, 0.1, torch.float64)
    with pytest.raises(ShapeError, match="edge_terms"):
        lbs_correct_normals(
            verts, s.normals, s.weights, s.gradients, transforms, s.indices, s.edge_terms[:, :1]
        )
    with pytest.raises(TorchskinError, match="non-rigid rule 'blender'"):
        dqs_correct_normals(
            verts, s.normals, s.weights, s.gradients, transforms, s.indices, nonrigid="two_phase"
        )

    class NoForward(torch.autograd.Function):
        @staticmethod
        def forward(ctx, x):  # noqa: ANN001, ANN205
            return x * 2

        @staticmethod
        def backward(ctx, g):  # noqa: ANN001, ANN205
            return g * 2

    def deform(v: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        return NoForward.apply(linear_blend_skinning(v, w, transforms, s.indices))

    with pytest.raises(TorchskinError, match="forward-mode AD"):
        exact_normals(deform, verts, s.normals, s.weights, s.gradients)


def test_expanded_and_batched_rest_give_the_same_normals() -> None:
    r = rig(joints=3)
    s, verts = r["surface"], r["verts"]
    transforms = bend(3, 0.5, torch.float64, (2,))
    args = (s.normals, s.weights, s.gradients, transforms, s.indices)
    for correct in (lbs_correct_normals, dqs_correct_normals):
        expanded = correct(verts.expand(2, -1, -1), *args, edge_terms=s.edge_terms)
        batched = correct(verts.expand(2, -1, -1).contiguous(), *args, edge_terms=s.edge_terms)
        assert_close(expanded, batched)
        assert expanded.shape == (2, *verts.shape)
