"""Tests of torchskin.functional.lbs: dense, sparse and matrix-form LBS against references."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from reference import naive

from torchskin.errors import DTypeError, ShapeError, WeightsError
from torchskin.functional import lbs
from torchskin.functional.kinematics import trs_to_matrix
from torchskin.functional.weights import sparse_to_dense
from torchskin.testing import assert_close, random_quaternion, random_rigid, random_weights

F64 = torch.float64


def _affine(*size: int, generator: torch.Generator) -> torch.Tensor:
    """Random affine transforms (rotation, scale 0.5-1.5, translation), ``(*size, 4, 4)``."""
    q = random_quaternion(*size, dtype=F64, generator=generator)
    t = torch.randn(*size, 3, dtype=F64, generator=generator)
    s = 0.5 + torch.rand(*size, 3, dtype=F64, generator=generator)
    return trs_to_matrix(t, q, s)


def _rig(generator: torch.Generator, count: int = 9, joints: int = 5, k: int = 3):
    """Rest vertices, sparse (indices, values), the same weights dense, and transforms."""
    verts = torch.randn(count, 3, dtype=F64, generator=generator)
    indices, values = random_weights(count, joints, k, dtype=F64, generator=generator)
    dense = sparse_to_dense(indices, values, joints)
    transforms = _affine(joints, generator=generator)
    return verts, indices, values, dense, transforms


# --------------------------------------------------------------------------- agreement of routes


def test_dense_matches_naive_loop(generator):
    verts, _, _, dense, transforms = _rig(generator)
    expected = naive.linear_blend_skinning(verts, dense, transforms)
    assert_close(lbs.linear_blend_skinning(verts, dense, transforms), expected, rtol=0, atol=1e-13)


def test_sparse_matches_naive_loop(generator):
    verts, indices, values, _, transforms = _rig(generator)
    expected = naive.sparse_linear_blend_skinning(verts, indices, values, transforms)
    out = lbs.linear_blend_skinning(verts, values, transforms, indices)
    assert_close(out, expected, rtol=0, atol=1e-13)


def test_sparse_with_repeated_indices_matches_dense(generator):
    verts, _, _, _, transforms = _rig(generator)
    indices = torch.randint(0, 5, (9, 4), generator=generator)
    indices[:, 1] = indices[:, 0]
    values = torch.rand(9, 4, dtype=F64, generator=generator)
    values = values / values.sum(-1, keepdim=True)
    dense = sparse_to_dense(indices, values, 5)
    assert_close(
        lbs.linear_blend_skinning(verts, values, transforms, indices),
        lbs.linear_blend_skinning(verts, dense, transforms),
    )


@pytest.mark.parametrize("sparse", [False, True], ids=["dense-X", "sparse-X"])
def test_matrix_form_matches_naive_loop(sparse, generator):
    verts, indices, values, dense, transforms = _rig(generator)
    if sparse:
        x = lbs.skinning_matrix(verts, values, indices, num_joints=5)
    else:
        x = lbs.skinning_matrix(verts, dense)
    out = lbs.general_linear_skinning(x, transforms)
    expected = naive.linear_blend_skinning(verts, dense, transforms)
    assert_close(out, expected, rtol=0, atol=1e-13)


@pytest.mark.parametrize("sparse", [False, True], ids=["dense-weights", "sparse-weights"])
def test_skinning_matrix_equals_naive_x(sparse, generator):
    verts, indices, values, dense, _ = _rig(generator)
    if sparse:
        x = lbs.skinning_matrix(verts, values, indices, num_joints=5)
    else:
        x = lbs.skinning_matrix(verts, dense)
    assert x.layout == torch.sparse_coo and x.shape == (27, 60)
    assert_close(x.to_dense(), naive.skinning_matrix(verts, dense), rtol=0, atol=1e-15)


@pytest.mark.filterwarnings("ignore:Sparse CSR tensor support is in beta")
def test_general_linear_skinning_accepts_dense_and_csr(generator):
    verts, _, _, dense, transforms = _rig(generator)
    x = lbs.skinning_matrix(verts, dense)
    expected = lbs.general_linear_skinning(x, transforms)
    assert_close(lbs.general_linear_skinning(x.to_dense(), transforms), expected)
    assert_close(lbs.general_linear_skinning(x.to_sparse_csr(), transforms), expected)


def test_stack_transforms_layout_pinned(generator):
    transforms = _affine(3, generator=generator)
    t = lbs.stack_transforms(transforms)
    assert t.shape == (36,)
    for j in range(3):
        for c in range(4):
            for r in range(3):
                assert t[12 * j + 3 * c + r] == transforms[j, r, c]
    assert torch.equal(t, naive.stack_transforms(transforms))


def test_stack_transforms_keeps_batch_dims(generator):
    transforms = _affine(2, 3, 4, generator=generator)
    t = lbs.stack_transforms(transforms)
    assert t.shape == (2, 3, 48)
    assert torch.equal(t[1, 2], lbs.stack_transforms(transforms[1, 2]))


def test_blend_transforms_is_weighted_sum(generator):
    verts, indices, values, dense, transforms = _rig(generator)
    blended = lbs.blend_transforms(dense, transforms)
    assert blended.shape == (9, 3, 4)
    expected = torch.einsum("vj,jab->vab", dense, transforms[:, :3, :])
    assert_close(blended, expected)
    assert_close(lbs.blend_transforms(values, transforms, indices), expected)


def test_apply_affine_is_homogeneous_product(generator):
    m = torch.randn(5, 3, 4, dtype=F64, generator=generator)
    p = torch.randn(5, 3, dtype=F64, generator=generator)
    homogeneous = torch.cat([p, torch.ones(5, 1, dtype=F64)], dim=-1)
    assert_close(lbs.apply_affine(m, p), (m @ homogeneous.unsqueeze(-1)).squeeze(-1))


# --------------------------------------------------------------------------- libigl


def _igl_stack(transforms: torch.Tensor) -> torch.Tensor:
    """libigl's T: (4J, 3), each bone's 3x4 transform transposed, stacked bone after bone."""
    return torch.cat([tj[:3, :].T for tj in transforms], dim=0)


def test_libigl_lbs_matrix_matches(generator):
    igl = pytest.importorskip("igl")
    verts, _, _, dense, transforms = _rig(generator, count=12, joints=4)
    m = torch.from_numpy(igl.lbs_matrix(verts.numpy(), dense.numpy()))
    assert m.shape == (12, 16)
    expected = m @ _igl_stack(transforms)
    out = lbs.linear_blend_skinning(verts, dense, transforms)
    assert_close(out, expected, rtol=0, atol=1e-12)


def test_libigl_layout_permutation_pinned(generator):
    """Our X (3V x 12J) is kron(M_igl, I3) and our t is libigl's T read row by row.

    libigl's ``lbs_matrix``: ``M[i, 4 j + c] = w_ij vbar_ic`` and ``T[4 j + c, r] = T_j[r, c]``.
    Ours: ``X[3 i + r, 12 j + 3 c + r] = w_ij vbar_ic`` and ``t[12 j + 3 c + r] = T_j[r, c]``.
    """
    igl = pytest.importorskip("igl")
    verts, _, _, dense, transforms = _rig(generator, count=6, joints=3)
    m = torch.from_numpy(igl.lbs_matrix(verts.numpy(), dense.numpy()))
    x = lbs.skinning_matrix(verts, dense).to_dense()
    assert_close(x, torch.kron(m, torch.eye(3, dtype=F64)), rtol=0, atol=1e-15)
    assert torch.equal(lbs.stack_transforms(transforms), _igl_stack(transforms).reshape(-1))


def test_libigl_column_layout_permutation_pinned(generator):
    """libigl's ``lbs_matrix_column`` layout (not in the wheel; direct-skinning notes section 1).

    Row ``x n + i``, column ``x m + c 3m + j`` and ``t[x m + c 3m + j] = T_j[x, c]``: a pure
    row and column permutation of our X and t, pinned here.
    """
    verts, _, _, dense, transforms = _rig(generator, count=4, joints=3)
    n, m = 4, 3
    x = lbs.skinning_matrix(verts, dense).to_dense()
    rows = torch.tensor([3 * i + r for r in range(3) for i in range(n)])  # new row x n + i
    cols = torch.empty(12 * m, dtype=torch.long)
    for j in range(m):
        for c in range(4):
            for r in range(3):
                cols[r * m + c * 3 * m + j] = 12 * j + 3 * c + r
    x_column = x[rows][:, cols]
    t_column = lbs.stack_transforms(transforms)[cols]
    for j in range(m):
        for c in range(4):
            for r in range(3):
                assert t_column[r * m + c * 3 * m + j] == transforms[j, r, c]
    posed = lbs.linear_blend_skinning(verts, dense, transforms)
    assert_close(x_column @ t_column, posed.T.reshape(-1))  # libigl stacks x, then y, then z


# --------------------------------------------------------------------------- gradients


def _gradcheck_rig():
    generator = torch.Generator().manual_seed(3)
    verts, indices, values, dense, transforms = _rig(generator, count=4, joints=3, k=2)
    return verts, indices, values, dense, transforms


def test_dense_gradcheck():
    verts, _, _, dense, transforms = _gradcheck_rig()
    inputs = tuple(x.requires_grad_(True) for x in (verts, dense, transforms))
    assert torch.autograd.gradcheck(lbs.linear_blend_skinning, inputs)


def test_sparse_gradcheck():
    verts, indices, values, _, transforms = _gradcheck_rig()
    inputs = tuple(x.requires_grad_(True) for x in (verts, values, transforms))
    fn = lambda v, w, t: lbs.linear_blend_skinning(v, w, t, indices)  # noqa: E731
    assert torch.autograd.gradcheck(fn, inputs)


@pytest.mark.parametrize("sparse", [False, True], ids=["dense-weights", "sparse-weights"])
def test_matrix_form_gradcheck(sparse):
    verts, indices, values, dense, transforms = _gradcheck_rig()
    weights = values if sparse else dense
    inputs = tuple(x.requires_grad_(True) for x in (verts, weights, transforms))

    def fn(v: torch.Tensor, w: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        x = lbs.skinning_matrix(v, w, indices if sparse else None, num_joints=3)
        return lbs.general_linear_skinning(x, t)

    assert torch.autograd.gradcheck(fn, inputs)


# --------------------------------------------------------------------------- properties


@pytest.mark.parametrize("sparse", [False, True], ids=["dense", "sparse"])
def test_rest_pose_returns_rest_mesh(sparse, dtype, generator):
    verts, indices, values, dense, _ = _rig(generator)
    identity = torch.eye(4, dtype=dtype).expand(5, 4, 4)
    weights = values if sparse else dense
    out = lbs.linear_blend_skinning(
        verts.to(dtype), weights.to(dtype), identity, indices if sparse else None
    )
    assert_close(out, verts)


def test_one_hot_weights_give_rigid_motion_of_that_bone(generator):
    verts, _, _, _, transforms = _rig(generator)
    bone = torch.randint(0, 5, (9,), generator=generator)
    one_hot = torch.nn.functional.one_hot(bone, 5).to(F64)
    out = lbs.linear_blend_skinning(verts, one_hot, transforms)
    homogeneous = torch.cat([verts, torch.ones(9, 1, dtype=F64)], dim=-1)
    expected = (transforms[bone] @ homogeneous.unsqueeze(-1)).squeeze(-1)[:, :3]
    assert_close(out, expected)


def test_global_rigid_motion_commutes_with_skinning(generator):
    verts, _, _, dense, transforms = _rig(generator)
    motion = random_rigid(dtype=F64, generator=generator)
    moved = lbs.linear_blend_skinning(verts, dense, motion @ transforms)
    out = lbs.linear_blend_skinning(verts, dense, transforms)
    expected = out @ motion[:3, :3].T + motion[:3, 3]
    assert_close(moved, expected)


@pytest.mark.parametrize("shape", [(), (1,), (7,), (2, 3)])
@pytest.mark.parametrize("sparse", [False, True], ids=["dense", "sparse"])
def test_batch_equals_loop(shape, sparse, generator):
    verts, indices, values, dense, _ = _rig(generator)
    transforms = _affine(*shape, 5, generator=generator)
    weights = values if sparse else dense
    idx = indices if sparse else None
    out = lbs.linear_blend_skinning(verts, weights, transforms, idx)
    assert out.shape == shape + (9, 3)
    poses = transforms.reshape(-1, 5, 4, 4)
    expected = torch.stack([lbs.linear_blend_skinning(verts, weights, p, idx) for p in poses])
    assert_close(out, expected.reshape(out.shape))
    x = lbs.skinning_matrix(verts, weights, idx, num_joints=5)
    assert_close(lbs.general_linear_skinning(x, transforms), out)


def test_batched_verts_and_weights_broadcast(generator):
    verts, _, _, dense, _ = _rig(generator)
    batched_verts = verts + torch.randn(2, 1, 9, 3, dtype=F64, generator=generator)
    batched_weights = torch.stack([dense, dense.flip(-1), dense.roll(1, -1)])  # (3, V, J)
    transforms = _affine(5, generator=generator)
    out = lbs.linear_blend_skinning(batched_verts, batched_weights, transforms)
    assert out.shape == (2, 3, 9, 3)
    expected = naive.linear_blend_skinning(batched_verts[1, 0], batched_weights[2], transforms)
    assert_close(out[1, 2], expected)


# Stated tolerance: float32 LBS agrees with float64 to 1e-6 relative to the mesh's extent, for
# |v| ~ 3, affine transforms with translations ~ 3, up to 24 joints.
FLOAT32_TOLERANCE = 1e-6


@pytest.mark.parametrize("sparse", [False, True], ids=["dense", "sparse"])
def test_float32_within_tolerance_of_float64(sparse, generator):
    verts, indices, values, dense, _ = _rig(generator, count=500, joints=24, k=4)
    transforms = _affine(8, 24, generator=generator)
    weights = values if sparse else dense
    idx = indices if sparse else None
    out64 = lbs.linear_blend_skinning(verts, weights, transforms, idx)
    out32 = lbs.linear_blend_skinning(verts.float(), weights.float(), transforms.float(), idx)
    extent = out64.abs().max()
    assert (out32.double() - out64).abs().max() <= FLOAT32_TOLERANCE * extent


def test_output_follows_input_device_and_dtype(device, dtype, generator):
    verts, indices, values, _, transforms = _rig(generator)
    args = [x.to(device=device, dtype=dtype) for x in (verts, values, transforms)]
    out = lbs.linear_blend_skinning(*args, indices.to(device))
    assert out.device == args[0].device and out.dtype == dtype


@st.composite
def rigs(draw: st.DrawFn):
    """A small random rig: seed, V in [1, 8], J in [1, 5]."""
    seed = draw(st.integers(0, 2**31 - 1))
    count = draw(st.integers(1, 8))
    joints = draw(st.integers(1, 5))
    generator = torch.Generator().manual_seed(seed)
    verts = 3.0 * torch.randn(count, 3, dtype=F64, generator=generator)
    _, weights = random_weights(count, joints, dtype=F64, generator=generator)
    transforms = _affine(joints, generator=generator)
    return verts, weights, transforms, generator


@given(rigs())
def test_property_identity_pose_returns_rest_mesh(rig):
    verts, weights, _, _ = rig
    identity = torch.eye(4, dtype=F64).expand(weights.shape[-1], 4, 4)
    assert_close(lbs.linear_blend_skinning(verts, weights, identity), verts)


@given(rigs())
def test_property_rigid_equivariance(rig):
    verts, weights, transforms, generator = rig
    motion = random_rigid(dtype=F64, generator=generator)
    out = lbs.linear_blend_skinning(verts, weights, transforms)
    moved = lbs.linear_blend_skinning(verts, weights, motion @ transforms)
    assert_close(moved, out @ motion[:3, :3].T + motion[:3, 3], scale=10.0)


@given(rigs(), st.data())
def test_property_one_hot_rigidity(rig, data):
    verts, weights, _, generator = rig
    joints = weights.shape[-1]
    bone = data.draw(st.integers(0, joints - 1))
    rigid = random_rigid(joints, dtype=F64, generator=generator)
    one_hot = torch.zeros_like(weights)
    one_hot[:, bone] = 1.0
    out = lbs.linear_blend_skinning(verts, one_hot, rigid)
    expected = verts @ rigid[bone, :3, :3].T + rigid[bone, :3, 3]
    assert_close(out, expected, scale=10.0)
    # Rigid: pairwise distances are preserved.
    assert_close(torch.cdist(out, out), torch.cdist(verts, verts), scale=10.0)


# --------------------------------------------------------------------------- errors


def test_verts_shape_error_names_argument_and_shape(generator):
    _, _, _, dense, transforms = _rig(generator)
    with pytest.raises(
        ShapeError, match=r"^`verts` must have shape \(\.\.\., V, 3\), got \(2, 5, 4\)$"
    ):
        lbs.linear_blend_skinning(torch.zeros(2, 5, 4, dtype=F64), dense, transforms)


def test_weights_vertex_count_mismatch(generator):
    verts, _, _, dense, transforms = _rig(generator)
    with pytest.raises(
        ShapeError, match=r"`weights` must have shape \(\.\.\., V, K\) with V=9, got \(8, 5\)"
    ):
        lbs.linear_blend_skinning(verts, dense[:8], transforms)


def test_transforms_shape_error(generator):
    verts, _, _, dense, transforms = _rig(generator)
    with pytest.raises(
        ShapeError, match=r"`transforms` must have shape \(\.\.\., J, 4, 4\), got \(5, 3, 4\)"
    ):
        lbs.linear_blend_skinning(verts, dense, transforms[:, :3])


def test_dense_weights_joint_count_mismatch(generator):
    verts, _, _, dense, transforms = _rig(generator)
    with pytest.raises(WeightsError, match=r"with J=4, got \(9, 5\)"):
        lbs.linear_blend_skinning(verts, dense, transforms[:4])


def test_mixed_dtypes_raise_dtype_error(generator):
    verts, _, _, dense, transforms = _rig(generator)
    with pytest.raises(
        DTypeError, match="`weights` has dtype torch.float32 but `verts` has torch.float64"
    ):
        lbs.linear_blend_skinning(verts, dense.float(), transforms)
    with pytest.raises(
        DTypeError, match="`transforms` has dtype torch.float32 but `verts` has torch.float64"
    ):
        lbs.linear_blend_skinning(verts, dense, transforms.float())


def test_integer_verts_raise_dtype_error(generator):
    _, _, _, dense, transforms = _rig(generator)
    with pytest.raises(
        DTypeError, match="`verts` must be a floating-point tensor, got dtype torch.int64"
    ):
        lbs.linear_blend_skinning(torch.zeros(9, 3, dtype=torch.long), dense, transforms)


def test_skinning_matrix_requires_num_joints_with_indices(generator):
    verts, indices, values, _, _ = _rig(generator)
    with pytest.raises(ShapeError, match="`num_joints` is required when `weights` are sparse"):
        lbs.skinning_matrix(verts, values, indices)


def test_general_linear_skinning_matrix_shape_error(generator):
    verts, _, _, dense, transforms = _rig(generator)
    x = lbs.skinning_matrix(verts, dense)
    with pytest.raises(
        ShapeError, match=r"`matrix` must have shape \(3V, 12J\) with J=4, got \(27, 60\)"
    ):
        lbs.general_linear_skinning(x, transforms[:4])


def test_a_rest_mesh_expanded_over_poses_takes_the_unbatched_route(generator, monkeypatch):
    verts, indices, values, dense, _ = _rig(generator)
    transforms = _affine(4, 5, generator=generator)
    expected = lbs.linear_blend_skinning(
        verts.expand(4, -1, -1).contiguous(), values, transforms, indices
    )

    def batched_route(*args):  # noqa: ANN002, ANN202
        raise AssertionError("the per-vertex matrix fallback was taken")

    monkeypatch.setattr(lbs, "blend_transforms", batched_route)
    rest = verts.clone().requires_grad_(True)
    for weights, idx in ((values, indices), (dense, None)):
        posed = lbs.linear_blend_skinning(rest.expand(4, -1, -1), weights, transforms, idx)
        assert_close(posed, expected)
    posed.sum().backward()
    assert rest.grad.shape == verts.shape and torch.isfinite(rest.grad).all()
    # Unbatched transforms: the result keeps the rest's batch.
    single = lbs.linear_blend_skinning(verts.expand(4, -1, -1), values, transforms[0], indices)
    assert single.shape == (4, *verts.shape)
    assert_close(single[3], expected[0])
