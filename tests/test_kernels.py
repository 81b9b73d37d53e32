"""The fused CPU kernels against the plain PyTorch paths (torchskin._kernels)."""

from __future__ import annotations

import pickle

import pytest
import torch

from torchskin import _kernels
from torchskin.functional.dqs import dual_quaternion_skinning
from torchskin.functional.lbs import linear_blend_skinning
from torchskin.nn import DualQuaternionSkinning, LinearBlendSkinning
from torchskin.testing import assert_close, random_rigid

pytestmark = pytest.mark.skipif(
    _kernels._library() is None, reason=f"fused kernels unavailable: {_kernels._STATE['error']}"
)


def _rig(count: int, joints: int, k: int, dtype: torch.dtype, generator: torch.Generator):
    verts = torch.randn(count, 3, dtype=dtype, generator=generator)
    indices = torch.randint(0, joints, (count, k), generator=generator)
    weights = torch.rand(count, k, dtype=dtype, generator=generator)
    weights[::3, -1] = 0.0  # zero weights are skipped by the kernels: results must not change
    weights = weights / weights.sum(-1, keepdim=True)
    return verts, weights, indices


def _affine(poses: int, joints: int, dtype: torch.dtype, generator: torch.Generator):
    transforms = torch.randn(poses, joints, 4, 4, dtype=dtype, generator=generator)
    transforms[..., 3, :] = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=dtype)
    return transforms


def test_kernels_load_and_share_torch_openmp() -> None:
    assert _kernels.available(torch.zeros(1))
    maps = open("/proc/self/maps").read()
    runtimes = {line.split()[-1] for line in maps.splitlines() if "libgomp" in line}
    assert len(runtimes) == 1, runtimes  # one OpenMP pool: torch's


# 16, 32, 48, 128 poses exercise the register-tile stores and the AVX2 pose blocks of 16 and
# 32 (full and partial blocks).
@pytest.mark.parametrize("poses", [1, 3, 4, 16, 37, 48, 128])
def test_lbs_kernel_matches_torch_path(poses: int, dtype: torch.dtype, generator) -> None:
    verts, weights, indices = _rig(301, 7, 4, dtype, generator)
    transforms = _affine(poses, 7, dtype, generator)
    fused = linear_blend_skinning(verts, weights, transforms, indices)
    with _kernels.use_kernels(False):
        reference = linear_blend_skinning(verts, weights, transforms, indices)
    assert fused.shape == (poses, 301, 3)
    assert_close(fused, reference)


def test_lbs_kernel_keeps_batch_dims(generator) -> None:
    verts, weights, indices = _rig(50, 5, 3, torch.float64, generator)
    transforms = _affine(6, 5, torch.float64, generator).reshape(2, 3, 5, 4, 4)
    fused = linear_blend_skinning(verts, weights, transforms, indices)
    with _kernels.use_kernels(False):
        reference = linear_blend_skinning(verts, weights, transforms, indices)
    assert fused.shape == (2, 3, 50, 3)
    assert_close(fused, reference)
    single = linear_blend_skinning(verts, weights, transforms[0, 0], indices)
    assert single.shape == (50, 3)
    assert_close(single, reference[0, 0])


@pytest.mark.parametrize("poses", [1, 5, 16, 40])
def test_lbs_kernel_gradients_match_torch_path(poses: int, dtype: torch.dtype, generator) -> None:
    verts, weights, indices = _rig(97, 6, 4, dtype, generator)
    transforms = _affine(poses, 6, dtype, generator)
    upstream = torch.randn(poses, 97, 3, dtype=dtype, generator=generator)

    def grads() -> tuple[torch.Tensor, ...]:
        inputs = [x.clone().requires_grad_() for x in (verts, weights, transforms)]
        out = linear_blend_skinning(inputs[0], inputs[1], inputs[2], indices)
        return torch.autograd.grad(out, inputs, upstream)

    fused = grads()
    with _kernels.use_kernels(False):
        reference = grads()
    for a, b in zip(fused, reference, strict=True):
        assert_close(a, b, rtol=1e-4 if dtype == torch.float32 else None)
    assert torch.all(fused[2][..., 3, :] == 0)  # the constant last row gets no gradient


def test_lbs_kernel_gradcheck(generator) -> None:
    verts, weights, indices = _rig(11, 4, 3, torch.float64, generator)
    transforms = _affine(5, 4, torch.float64, generator)
    inputs = tuple(x.clone().requires_grad_() for x in (verts, weights, transforms))
    assert torch.autograd.gradcheck(lambda v, w, t: _kernels.lbs_forward(v, w, indices, t), inputs)


def test_lbs_layer_uses_kernel_and_matches(generator) -> None:
    verts, weights, indices = _rig(200, 8, 4, torch.float32, generator)
    layer = LinearBlendSkinning(verts, weights, indices)
    transforms = _affine(9, 8, torch.float32, generator)
    fused = layer(transforms)
    with _kernels.use_kernels(False):
        reference = layer(transforms)
    assert_close(fused, reference)
    with pytest.raises(ValueError, match="transforms"):
        layer(transforms[:, :3])


def test_vmap_takes_the_torch_path(generator) -> None:
    verts, weights, indices = _rig(40, 4, 2, torch.float64, generator)
    transforms = _affine(3, 4, torch.float64, generator)
    mapped = torch.func.vmap(lambda t: linear_blend_skinning(verts, weights, t, indices))(
        transforms
    )
    assert_close(mapped, linear_blend_skinning(verts, weights, transforms, indices))


@pytest.mark.parametrize("pivot", ["max_weight", "first", "running"])
@pytest.mark.parametrize("poses", [1, 16, 33, 128])
def test_dqs_kernel_matches_torch_path(pivot: str, poses: int, dtype, generator) -> None:
    verts, weights, indices = _rig(211, 6, 4, dtype, generator)
    transforms = random_rigid(poses, 6, dtype=dtype, generator=generator)
    # Flip some bones far apart so the pivot rules differ.
    fused = dual_quaternion_skinning(verts, weights, transforms, indices, pivot=pivot)
    with _kernels.use_kernels(False):
        reference = dual_quaternion_skinning(verts, weights, transforms, indices, pivot=pivot)
    assert_close(fused, reference)


@pytest.mark.parametrize("rigid", [True, False])
@pytest.mark.parametrize("pivot", ["first", "running"])
def test_dqs_kernel_one_call_for_few_poses(rigid: bool, pivot: str, dtype, generator) -> None:
    """Below four poses the bone terms and the blend run in one C call, which picks the rigid
    blend itself: the same numbers as the two calls with the terms passed in."""
    verts, weights, indices = _rig(97, 6, 4, dtype, generator)
    if rigid:
        transforms = random_rigid(3, 6, dtype=dtype, generator=generator)
    else:
        transforms = _odd_transforms(3, 6, dtype, generator)
    real, dual, is_rigid = _kernels.dqs_bone_terms(transforms)
    assert is_rigid == rigid
    pivots = None if pivot == "running" else indices[:, 0]  # "first": the first influence
    eps = 1e-12
    one_call = _kernels.dqs_forward(verts, weights, indices, pivots, transforms, eps)
    two_calls = _kernels.dqs_forward(
        verts, weights, indices, pivots, None, eps, terms=(real, dual), rigid=is_rigid
    )
    assert torch.equal(one_call, two_calls)
    with _kernels.use_kernels(False):
        reference = dual_quaternion_skinning(verts, weights, transforms, indices, pivot=pivot)
    assert_close(one_call, reference, **({"atol": 1e-4} if dtype == torch.float32 else {}))


def test_dqs_kernel_nonrigid_blender_rule(generator) -> None:
    dtype = torch.float64
    verts, weights, indices = _rig(120, 5, 3, dtype, generator)
    transforms = random_rigid(4, 5, dtype=dtype, generator=generator)
    stretch = torch.diag_embed(torch.rand(4, 5, 3, dtype=dtype, generator=generator) + 0.5)
    transforms[..., :3, :3] = transforms[..., :3, :3] @ stretch
    bind = random_rigid(5, dtype=dtype, generator=generator)
    for bind_matrices in (None, bind):
        fused = dual_quaternion_skinning(
            verts, weights, transforms, indices, bind_matrices=bind_matrices
        )
        with _kernels.use_kernels(False):
            reference = dual_quaternion_skinning(
                verts, weights, transforms, indices, bind_matrices=bind_matrices
            )
        assert_close(fused, reference)


@pytest.mark.parametrize("case", ["mirror", "singular", "sheared"])
def test_dqs_kernel_bone_terms_match_torch_for_odd_bones(case: str, generator) -> None:
    dtype = torch.float64
    verts, weights, indices = _rig(60, 4, 3, dtype, generator)
    transforms = random_rigid(3, 4, dtype=dtype, generator=generator)
    if case == "mirror":
        transforms[:, 1, :3, 0] *= -1.0
    elif case == "singular":
        transforms[:, 2, :3, :3] = 0.0
    else:
        transforms[:, 3, 0, 1] += 0.7
    fused = dual_quaternion_skinning(verts, weights, transforms, indices)
    with _kernels.use_kernels(False):
        reference = dual_quaternion_skinning(verts, weights, transforms, indices)
    assert torch.isfinite(fused).all()
    assert_close(fused, reference, atol=1e-9)


def test_dqs_kernel_zero_weight_rows_stay_at_rest(generator) -> None:
    verts, weights, indices = _rig(30, 4, 2, torch.float32, generator)
    weights[5] = 0.0
    transforms = random_rigid(3, 4, generator=generator)
    posed = dual_quaternion_skinning(verts, weights, transforms, indices)
    assert torch.isfinite(posed).all()
    assert_close(posed[:, 5], verts[5].expand(3, 3))


def _odd_transforms(poses: int, joints: int, dtype: torch.dtype, generator) -> torch.Tensor:
    """Rigid bones, a stretched one, a sheared one and a mirrored one."""
    transforms = random_rigid(poses, joints, dtype=dtype, generator=generator)
    stretch = torch.rand(poses, 3, dtype=dtype, generator=generator) + 0.5
    transforms[:, 1, :3, :3] = transforms[:, 1, :3, :3] @ torch.diag_embed(stretch)
    transforms[:, 2, 0, 1] += 0.4
    transforms[:, 3, :3, 0] *= -1.0
    return transforms


def _graph_nodes(tensor: torch.Tensor, depth: int = 3) -> set[str]:
    """The names of the autograd nodes within ``depth`` steps of ``tensor``."""
    names, frontier = set(), [tensor.grad_fn]
    for _ in range(depth):
        frontier = [node for node in frontier if node is not None]
        names |= {node.name() for node in frontier}
        frontier = [nxt for node in frontier for nxt, _ in node.next_functions]
    return names


def _dqs_grads(verts, weights, indices, transforms, upstream, pivot, kernels):  # noqa: ANN001, ANN202
    inputs = [x.clone().requires_grad_() for x in (verts, weights, transforms)]
    with _kernels.use_kernels(kernels):
        out = dual_quaternion_skinning(inputs[0], inputs[1], inputs[2], indices, pivot=pivot)
        grads = torch.autograd.grad(out, inputs, upstream)
    return out, grads


@pytest.mark.parametrize("pivot", ["max_weight", "first", "running"])
@pytest.mark.parametrize(
    ("poses", "influences", "rigid"),
    [(1, 4, False), (3, 4, False), (16, 4, False), (21, 4, False), (17, 10, False),
     (1, 4, True), (16, 4, True), (21, 4, True)],
)  # fmt: skip
def test_dqs_kernel_gradients_match_torch_path(
    pivot: str, poses: int, influences: int, rigid: bool, dtype, generator
) -> None:
    """The fused blend's backward and the bone terms' analytic backward against autograd of the
    PyTorch path (which runs back through 12 unrolled Newton steps of the polar rotation). Ten
    influences take the kernel's path that recomputes the signs instead of storing them; rigid
    bones the one that blends only the translation columns forward."""
    joints = 12
    verts, weights, indices = _rig(83, joints, influences, dtype, generator)  # some zero weights
    if rigid:
        transforms = random_rigid(poses, joints, dtype=dtype, generator=generator)
        assert _kernels.dqs_bone_terms(transforms)[2]
    else:
        transforms = _odd_transforms(poses, joints, dtype, generator)
    upstream = torch.randn(poses, 83, 3, dtype=dtype, generator=generator)
    out, fused = _dqs_grads(verts, weights, indices, transforms, upstream, pivot, True)
    assert "_FusedDQSBlendBackward" in _graph_nodes(out)
    reference = _dqs_grads(verts, weights, indices, transforms, upstream, pivot, False)[1]
    tolerance = {"rtol": 1e-4, "atol": 1e-4} if dtype == torch.float32 else {}
    for a, b in zip(fused, reference, strict=True):
        assert_close(a, b, **tolerance)
    assert bool((fused[1][weights == 0] != 0).any())  # zero weights get their gradient too
    assert torch.all(fused[2][..., 3, :] == 0)


def test_dqs_kernel_gradients_with_bind_frames_match_torch_path(generator) -> None:
    """Bind frames keep PyTorch's bone terms (and their autograd) before the fused blend."""
    dtype = torch.float64
    verts, weights, indices = _rig(40, 5, 3, dtype, generator)
    transforms = _odd_transforms(4, 5, dtype, generator)
    bind = random_rigid(5, dtype=dtype, generator=generator)
    upstream = torch.randn(4, 40, 3, dtype=dtype, generator=generator)
    results = []
    for kernels in (True, False):
        inputs = [x.clone().requires_grad_() for x in (weights, transforms)]
        with _kernels.use_kernels(kernels):
            out = dual_quaternion_skinning(
                verts, *inputs[:1], inputs[1], indices, bind_matrices=bind
            )
            results.append((out, *torch.autograd.grad(out, inputs, upstream)))
    assert "_FusedDQSBlendBackward" in _graph_nodes(results[0][0])
    for a, b in zip(*results, strict=True):
        assert_close(a, b)


@pytest.mark.parametrize(
    "check", ["gradcheck", pytest.param("gradgradcheck", marks=pytest.mark.slow)]
)
def test_dqs_kernel_gradcheck(check: str, generator) -> None:
    """First derivatives from the C backwards; second ones (create_graph=True) from the PyTorch
    formulas (blend and bone terms) that they replace."""
    count, poses = (9, 2) if check == "gradcheck" else (4, 1)  # second order: few inputs
    verts, weights, indices = _rig(count, 4, 2, torch.float64, generator)
    transforms = _odd_transforms(poses, 4, torch.float64, generator)
    inputs = tuple(x.clone().requires_grad_() for x in (verts, weights, transforms))
    for pivot in ("max_weight", "running") if check == "gradcheck" else ("max_weight",):

        def skin(v, w, t, pivot=pivot):  # noqa: ANN001, ANN202
            return dual_quaternion_skinning(v, w, t, indices, pivot=pivot)

        assert getattr(torch.autograd, check)(skin, inputs)
        if check == "gradgradcheck":  # the formulas' first derivatives are the C backwards'
            upstream = torch.randn(poses, count, 3, dtype=torch.float64, generator=generator)
            plain = torch.autograd.grad(skin(*inputs), inputs, upstream)
            graph = torch.autograd.grad(skin(*inputs), inputs, upstream, create_graph=True)
            for a, b in zip(graph, plain, strict=True):
                assert_close(a.detach(), b)


def test_dqs_layer_gradients_take_the_kernels(generator) -> None:
    """Transforms that want gradients take the fused path over the layer's influence tables;
    weights that want them too (every dense entry's) take the functional's."""
    verts, weights, indices = _rig(25, 3, 2, torch.float64, generator)
    dense = torch.zeros(25, 3, dtype=torch.float64).scatter_add_(1, indices, weights)
    transforms = random_rigid(2, 3, dtype=torch.float64, generator=generator).requires_grad_()
    sparse_layer, dense_layer = (
        DualQuaternionSkinning(verts, weights, indices),
        DualQuaternionSkinning(verts, dense),
    )
    learnt = DualQuaternionSkinning(verts, dense)
    learnt.weights.requires_grad_()
    for layer in (sparse_layer, dense_layer, learnt):
        inputs = (transforms, layer.weights) if layer is learnt else (transforms,)
        out = layer(transforms)
        assert "_FusedDQSBlendBackward" in _graph_nodes(out)
        grads = torch.autograd.grad(out.sum(), inputs)
        with _kernels.use_kernels(False):
            reference = torch.autograd.grad(layer(transforms).sum(), inputs)
        for a, b in zip(grads, reference, strict=True):
            assert_close(a, b)
        with torch.no_grad():
            assert_close(layer(transforms), out.detach())
    assert bool((grads[1][dense == 0] != 0).any())  # learnt dense weights: every entry


def test_kernels_switch_off_by_context(generator) -> None:
    verts = torch.zeros(3, 3)
    with _kernels.use_kernels(False):
        assert not _kernels.available(verts)
    assert _kernels.available(verts)
    assert not _kernels.available(verts.half())


@pytest.mark.parametrize("batch", [(), (1,), (7,), (2, 5)])
def test_fk_kernel_matches_torch_path(batch: tuple, dtype, generator) -> None:
    from torchskin.functional import forward_kinematics
    from torchskin.testing import random_parents

    parents = random_parents(9, generator=generator)
    local = random_rigid(*batch, 9, dtype=dtype, generator=generator)
    local[..., :3, :3] *= 1.1  # not only rigid
    fused = forward_kinematics(local, parents)
    with _kernels.use_kernels(False):
        reference = forward_kinematics(local, parents)
    assert fused.shape == local.shape
    assert_close(fused, reference)


def test_fk_kernel_gradient_is_the_torch_gradient(generator) -> None:
    from torchskin.functional import forward_kinematics
    from torchskin.testing import random_parents

    parents = random_parents(6, generator=generator)
    local = random_rigid(3, 6, dtype=torch.float64, generator=generator).requires_grad_()
    assert torch.autograd.gradcheck(lambda x: forward_kinematics(x, parents), (local,))


def test_hrbf_kernel_matches_a_float64_sum(generator) -> None:
    fields, count, centres = 3, 50, 40
    points = torch.randn(fields, count, 3, generator=generator)
    centers = torch.randn(fields, centres, 3, generator=generator)
    points[0, 0] = centers[0, 0]  # a query on a centre: r is clamped, the result stays finite
    alpha = torch.randn(fields, centres, generator=generator)
    beta = torch.randn(fields, centres, 3, generator=generator)
    poly = torch.randn(fields, 4, generator=generator)
    value, grad = _kernels.hrbf_forward(points, centers, alpha, beta, poly, 1e-30)

    x = points.double().requires_grad_()
    d = x[:, :, None, :] - centers.double()[:, None]
    r = (d * d).sum(-1).clamp_min(1e-30).sqrt()
    bd = (beta.double()[:, None] * d).sum(-1)
    h = (r * (r * r * alpha.double()[:, None] + 3 * bd)).sum(-1)
    h = h + poly.double()[:, None, 0] + (x * poly.double()[:, None, 1:]).sum(-1)
    (reference_grad,) = torch.autograd.grad(h.sum(), x)
    assert torch.isfinite(grad).all()
    assert_close(value.double(), h.detach(), rtol=1e-5, atol=1e-4)
    assert_close(grad.double(), reference_grad, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("poses", [2, 40])
def test_kernels_take_non_contiguous_inputs(poses: int, generator) -> None:
    """Strided inputs are copied and kept alive for the kernel (no dangling pointers)."""
    verts, weights, indices = _rig(80, 5, 3, torch.float32, generator)
    transforms = random_rigid(5, poses, generator=generator).transpose(0, 1)  # strided
    assert not transforms.is_contiguous()
    for skin in (linear_blend_skinning, dual_quaternion_skinning):
        fused = skin(verts.T.contiguous().T, weights.T.contiguous().T, transforms, indices)
        with _kernels.use_kernels(False):
            reference = skin(verts, weights, transforms.contiguous(), indices)
        assert_close(fused, reference)
    points = torch.randn(4, 20, 3, generator=generator)
    poly = torch.randn(4, 2, generator=generator).repeat(1, 2)[:, ::1]
    centers = torch.randn(4, 6, 3, generator=generator)
    alpha, beta = torch.randn(4, 6, generator=generator), torch.randn(4, 6, 3, generator=generator)
    value, _ = _kernels.hrbf_forward(points, centers, alpha, beta, poly.T.contiguous().T, 1e-30)
    again, _ = _kernels.hrbf_forward(points, centers, alpha, beta, poly.contiguous(), 1e-30)
    assert torch.equal(value, again)


@pytest.mark.parametrize("kernels", [True, False])
def test_lbs_layer_writes_into_out(kernels: bool, generator) -> None:
    verts, weights, indices = _rig(70, 5, 3, torch.float32, generator)
    layer = LinearBlendSkinning(verts, weights, indices)
    transforms = _affine(6, 5, torch.float32, generator).reshape(2, 3, 5, 4, 4)
    expected = layer(transforms)
    with _kernels.use_kernels(kernels), torch.no_grad():
        buffer = torch.full((2, 3, 70, 3), float("nan"))
        result = layer(transforms, out=buffer)
        assert result is buffer
        assert_close(buffer, expected)
        strided = torch.full((70, 3, 2, 3), float("nan")).permute(2, 3, 0, 1)
        assert_close(layer(transforms, out=strided), expected)  # non-contiguous: copied in


def test_lbs_layer_out_errors_name_the_problem(generator) -> None:
    from torchskin.errors import DTypeError, ShapeError, ValueCheckError

    verts, weights, indices = _rig(20, 4, 2, torch.float32, generator)
    layer = LinearBlendSkinning(verts, weights, indices)
    transforms = _affine(3, 4, torch.float32, generator)
    with pytest.raises(ShapeError, match="`out` must have shape \\(3, 20, 3\\)"):
        layer(transforms, out=torch.empty(3, 21, 3))
    with pytest.raises(DTypeError, match="`out` must be torch.float32"):
        layer(transforms, out=torch.empty(3, 20, 3, dtype=torch.float64))
    with pytest.raises(ValueCheckError, match="does not support autograd"):
        layer(transforms.requires_grad_(), out=torch.empty(3, 20, 3))


@pytest.mark.parametrize("pivot", ["max_weight", "first", "running"])
def test_dense_weights_take_the_kernels_and_match_the_functionals(pivot: str, generator) -> None:
    verts, weights, indices = _rig(150, 9, 3, torch.float64, generator)
    dense = torch.zeros(150, 9, dtype=torch.float64).scatter_add_(1, indices, weights)
    transforms = random_rigid(20, 9, dtype=torch.float64, generator=generator)
    lbs, dqs = LinearBlendSkinning(verts, dense), DualQuaternionSkinning(verts, dense, pivot=pivot)
    assert lbs.kernel_indices.shape[1] <= 3 and dqs.kernel_indices.shape[1] <= 3
    with _kernels.use_kernels(False):
        lbs_ref = linear_blend_skinning(verts, dense, transforms)
        dqs_ref = dual_quaternion_skinning(verts, dense, transforms, pivot=pivot)
    assert_close(lbs(transforms), lbs_ref)
    assert_close(dqs(transforms), dqs_ref)
    assert lbs.weights.shape == (150, 9)  # the layer still reports its dense weights


def test_loaded_state_dicts_rebuild_the_derived_tables(generator) -> None:
    """The kernel tables and the compact matrix follow the loaded rest data, even when a
    checkpoint lacks them (older versions) or carries stale ones."""
    verts, weights, indices = _rig(30, 4, 3, torch.float32, generator)
    other = _rig(30, 4, 3, torch.float32, generator)
    transforms = _affine(2, 4, torch.float32, generator)
    for make in (LinearBlendSkinning, DualQuaternionSkinning):
        source = make(verts, weights, indices)
        state = source.state_dict()
        for name in ("kernel_indices", "kernel_weights", "compact_values", "compact_columns"):
            state.pop(name, None)  # a checkpoint from before these tables
        target = make(*other)  # built from other rest data: its tables are stale
        target.load_state_dict(state, strict=False)
        assert_close(target(transforms), source(transforms))
        with _kernels.use_kernels(False):
            assert_close(target(transforms), source(transforms))
        assert_close(pickle.loads(pickle.dumps(source))(transforms), source(transforms))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("welded", [False, True])
def test_vertex_normals_kernel_equals_pytorch(dtype: torch.dtype, welded: bool, generator) -> None:
    from torchskin.functional.normals import vertex_normals

    verts = torch.randn(3, 2, 40, 3, dtype=dtype, generator=generator)  # (..., V, 3) batches
    faces = torch.randint(0, 39, (70, 3), generator=generator)  # vertex 39 has no face
    index_map = torch.arange(40) // 2 if welded else None  # pairs share a welded normal
    fused = vertex_normals(verts, faces, index_map=index_map)
    with _kernels.use_kernels(False):
        plain = vertex_normals(verts, faces, index_map=index_map)
    assert fused.shape == plain.shape == verts.shape
    assert_close(fused, plain, atol=20 * torch.finfo(dtype).eps, rtol=0)
    if not welded:
        assert bool((fused[..., 39, :] == 0).all())
    # gradients wanted: the PyTorch path, and it differentiates
    leaf = verts[0, 0].clone().requires_grad_()
    vertex_normals(leaf, faces, index_map=index_map).sum().backward()
    assert leaf.grad is not None and bool(torch.isfinite(leaf.grad).all())
