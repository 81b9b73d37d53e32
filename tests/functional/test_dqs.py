"""Tests of torchskin.functional.dqs: DQS against loop references, pivots, non-rigid rules, mix."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from reference import naive

import torchskin
from torchskin.errors import DTypeError, ShapeError, TorchskinError, ValueCheckError, WeightsError
from torchskin.functional import dqs as dqs_module
from torchskin.functional.dqs import (
    GENERAL,
    RIGID,
    SIMILARITY,
    blended_skinning,
    classify_transforms,
    dual_quaternion_skinning,
)
from torchskin.functional.kinematics import trs_to_matrix
from torchskin.functional.lbs import linear_blend_skinning
from torchskin.functional.rotation import axis_angle_to_quaternion
from torchskin.functional.weights import sparse_to_dense
from torchskin.testing import assert_close, random_quaternion, random_rigid, random_weights

F64 = torch.float64
PIVOTS = ["max_weight", "first", "running"]
RULES = ["blender", "two_phase"]


def _rig(generator: torch.Generator, count: int = 9, joints: int = 5, k: int = 3):
    """Rest vertices, sparse (indices, values), the same weights dense, rigid transforms."""
    verts = torch.randn(count, 3, dtype=F64, generator=generator)
    indices, values = random_weights(count, joints, k, dtype=F64, generator=generator)
    dense = sparse_to_dense(indices, values, joints)
    transforms = random_rigid(joints, dtype=F64, generator=generator)
    return verts, indices, values, dense, transforms


def _rotation_z(degrees: float, translation=(0.0, 0.0, 0.0)) -> torch.Tensor:
    q = axis_angle_to_quaternion(torch.tensor([0.0, 0.0, math.radians(degrees)], dtype=F64))
    return trs_to_matrix(torch.tensor(translation, dtype=F64), q, torch.ones(3, dtype=F64))


def _affine(*size: int, generator: torch.Generator, low: float = 0.5) -> torch.Tensor:
    q = random_quaternion(*size, dtype=F64, generator=generator)
    t = torch.randn(*size, 3, dtype=F64, generator=generator)
    s = low + torch.rand(*size, 3, dtype=F64, generator=generator)
    return trs_to_matrix(t, q, s)


# --------------------------------------------------------------------------- references


@pytest.mark.parametrize("pivot", PIVOTS)
@pytest.mark.parametrize("sparse", [False, True], ids=["dense", "sparse"])
def test_matches_naive_loop(pivot, sparse, generator):
    verts, indices, values, dense, transforms = _rig(generator)
    if sparse:
        out = dual_quaternion_skinning(verts, values, transforms, indices, pivot=pivot)
        expected = naive.dual_quaternion_skinning(verts, values, transforms, indices, pivot)
    else:
        out = dual_quaternion_skinning(verts, dense, transforms, pivot=pivot)
        expected = naive.dual_quaternion_skinning(verts, dense, transforms, None, pivot)
    assert_close(out, expected, rtol=0, atol=1e-13)


@pytest.mark.parametrize("rule", RULES)
def test_rigid_bones_give_plain_dqs_under_every_rule(rule, generator):
    verts, indices, values, _, transforms = _rig(generator)
    expected = naive.dual_quaternion_skinning(verts, values, transforms, indices)
    out = dual_quaternion_skinning(verts, values, transforms, indices, nonrigid=rule)
    assert_close(out, expected, rtol=0, atol=1e-13)


def test_running_pivot_matches_igl_closed_form(generator):
    verts, _, _, dense, transforms = _rig(generator, count=12, joints=6, k=4)
    out = dual_quaternion_skinning(verts, dense, transforms, pivot="running")
    assert_close(out, naive.igl_dqs(verts, dense, transforms), rtol=0, atol=1e-13)


def test_two_phase_matches_naive_loop(generator):
    verts, _, _, dense, _ = _rig(generator)
    transforms = _affine(5, generator=generator)
    out = dual_quaternion_skinning(verts, dense, transforms, nonrigid="two_phase")
    assert_close(out, naive.two_phase_dqs(verts, dense, transforms), rtol=0, atol=1e-12)


def _tube_rig(shear: bool) -> tuple[torch.Tensor, ...]:
    """The two-bone tube of direct-skinning notes section 6, with bone frames (Y along +x)."""
    rings = torch.linspace(0, 2, 21, dtype=F64)
    angles = torch.arange(8, dtype=F64) * (2 * math.pi / 8)
    x = rings[:, None].expand(21, 8)
    verts = torch.stack(
        [x, 0.2 * angles.cos().expand(21, 8), 0.2 * angles.sin().expand(21, 8)], -1
    ).reshape(-1, 3)
    u = ((verts[:, 0] - 0.6) / 0.8).clamp(0, 1)
    w_b = u * u * (3 - 2 * u)
    weights = torch.stack([1 - w_b, w_b], -1)
    frame = torch.eye(4, dtype=F64)
    frame[:3, :3] = torch.tensor([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]], dtype=F64)
    frame_b = frame.clone()
    frame_b[0, 3] = 1.0

    def local(rotvec, scale=(1.0, 1.0, 1.0)) -> torch.Tensor:
        q = axis_angle_to_quaternion(torch.tensor(rotvec, dtype=F64))
        return trs_to_matrix(torch.zeros(3, dtype=F64), q, torch.tensor(scale, dtype=F64))

    if shear:  # a non-uniformly scaled parent and a rotated child: the child's matrix is sheared
        pose_a = frame @ local([0.0, 0.0, 0.0], (1.5, 1.0, 0.6))
        pose_b = pose_a @ torch.linalg.inv(frame) @ frame_b @ local([0.0, 0.0, 0.9])
    else:  # A twisted 20 degrees; B bent 90 degrees with pose scale (1.6, 1, 0.7)
        pose_a = frame @ local([math.radians(20), 0.0, 0.0])
        pose_b = (
            pose_a
            @ torch.linalg.inv(frame)
            @ frame_b
            @ local([0.0, 0.0, math.radians(90)], (1.6, 1.0, 0.7))
        )
    transforms = torch.stack([pose_a @ torch.linalg.inv(frame), pose_b @ torch.linalg.inv(frame_b)])
    return verts, weights, transforms, torch.stack([frame, frame_b])


@pytest.mark.parametrize("shear", [False, True], ids=["bone-scale", "inherited-shear"])
def test_blender_rule_matches_transcribed_preserve_volume(shear):
    verts, weights, transforms, frames = _tube_rig(shear)
    expected = naive.blender_preserve_volume(verts, weights, transforms, frames)
    out = dual_quaternion_skinning(verts, weights, transforms, bind_matrices=frames)
    assert_close(out, expected, rtol=0, atol=1e-12)


def test_blender_rule_without_frames_is_exact_for_scale_along_bone_axes():
    """Polar rotation = Blender's Y-keeping rotation when A_j B_j has orthogonal columns."""
    verts, weights, transforms, frames = _tube_rig(shear=False)
    expected = naive.blender_preserve_volume(verts, weights, transforms, frames)
    assert_close(dual_quaternion_skinning(verts, weights, transforms), expected, atol=1e-12)


def test_blender_rule_without_frames_differs_under_shear():
    """Documented: with inherited shear the polar and Y-keeping rotations differ."""
    verts, weights, transforms, frames = _tube_rig(shear=True)
    expected = naive.blender_preserve_volume(verts, weights, transforms, frames)
    error = (dual_quaternion_skinning(verts, weights, transforms) - expected).abs().max()
    assert 1e-4 < error < 0.05


def test_blender_rule_one_bone_carries_vertex_to_matrix_image(generator):
    verts, _, _, _, _ = _rig(generator)
    transforms = _affine(5, generator=generator)
    bone = torch.randint(0, 5, (9,), generator=generator)
    one_hot = torch.nn.functional.one_hot(bone, 5).to(F64)
    for rule in RULES:
        out = dual_quaternion_skinning(verts, one_hot, transforms, nonrigid=rule)
        assert_close(out, linear_blend_skinning(verts, one_hot, transforms))


# --------------------------------------------------------------------------- properties


@pytest.mark.parametrize("pivot", PIVOTS)
@pytest.mark.parametrize("rule", RULES)
def test_antipodal_invariance(pivot, rule, generator, monkeypatch):
    """Negating any bone's quaternion changes nothing (q and -q are one rotation)."""
    verts, indices, values, _, transforms = _rig(generator, joints=6)
    transforms = torch.stack([transforms, random_rigid(6, dtype=F64, generator=generator)])
    expected = dual_quaternion_skinning(verts, values, transforms, indices, pivot, rule)
    flip = torch.tensor([1.0, -1.0, -1.0, 1.0, -1.0, 1.0], dtype=F64)[:, None]
    original = dqs_module.matrix_to_quaternion
    monkeypatch.setattr(dqs_module, "matrix_to_quaternion", lambda m: flip * original(m))
    out = dual_quaternion_skinning(verts, values, transforms, indices, pivot, rule)
    assert_close(out, expected)


def test_one_hot_weights_give_exact_rigid_motion(generator):
    verts, _, _, _, transforms = _rig(generator)
    bone = torch.randint(0, 5, (9,), generator=generator)
    one_hot = torch.nn.functional.one_hot(bone, 5).to(F64)
    for pivot in PIVOTS:
        out = dual_quaternion_skinning(verts, one_hot, transforms, pivot=pivot)
        assert_close(out, linear_blend_skinning(verts, one_hot, transforms), atol=1e-13, rtol=0)


@pytest.mark.parametrize("sparse", [False, True], ids=["dense", "sparse"])
def test_rest_pose_returns_rest_mesh(sparse, dtype, generator):
    verts, indices, values, dense, _ = _rig(generator)
    identity = torch.eye(4, dtype=dtype).expand(5, 4, 4)
    for rule in RULES:
        out = dual_quaternion_skinning(
            verts.to(dtype),
            (values if sparse else dense).to(dtype),
            identity,
            indices if sparse else None,
            nonrigid=rule,
        )
        assert_close(out, verts)


def test_equal_transforms_blend_to_that_transform(generator):
    verts, indices, values, _, _ = _rig(generator)
    motion = random_rigid(dtype=F64, generator=generator)
    out = dual_quaternion_skinning(verts, values, motion.expand(5, 4, 4), indices)
    assert_close(out, verts @ motion[:3, :3].T + motion[:3, 3])


def test_global_rigid_motion_commutes(generator):
    verts, indices, values, _, transforms = _rig(generator)
    motion = random_rigid(dtype=F64, generator=generator)
    out = dual_quaternion_skinning(verts, values, transforms, indices)
    moved = dual_quaternion_skinning(verts, values, motion @ transforms, indices)
    assert_close(moved, out @ motion[:3, :3].T + motion[:3, 3])


@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("scale", [0.01, 2.5, 100.0])
def test_uniform_scale_is_exact(rule, scale, generator):
    """All bones scaled by s: the result is s times the DQS of (R_j, t_j / s)."""
    verts, indices, values, _, transforms = _rig(generator)
    scaled = transforms.clone()
    scaled[:, :3, :3] *= scale
    rigid = transforms.clone()
    rigid[:, :3, 3] /= scale
    out = dual_quaternion_skinning(verts, values, scaled, indices, nonrigid=rule)
    expected = scale * naive.dual_quaternion_skinning(verts, values, rigid, indices)
    assert_close(out, expected, atol=1e-12 * max(scale, 1.0), rtol=0)


def test_two_phase_with_scale_only_bones_is_lbs_of_the_scales(generator):
    verts, indices, values, _, _ = _rig(generator)
    diagonal = 0.5 + torch.rand(5, 3, dtype=F64, generator=generator)
    scales = torch.diag_embed(torch.cat([diagonal, torch.ones(5, 1, dtype=F64)], -1))
    out = dual_quaternion_skinning(verts, values, scales, indices, nonrigid="two_phase")
    assert_close(out, linear_blend_skinning(verts, values, scales, indices))


def test_weights_need_not_sum_to_one(generator):
    verts, indices, values, _, transforms = _rig(generator)
    out = dual_quaternion_skinning(verts, values, transforms, indices)
    assert_close(dual_quaternion_skinning(verts, 3.0 * values, transforms, indices), out)


def test_zero_weight_rows_stay_at_rest_without_nan(generator):
    verts, indices, values, _, transforms = _rig(generator)
    values = values.clone()
    values[:2] = 0.0
    transforms = transforms.clone().requires_grad_(True)
    verts = verts.clone().requires_grad_(True)
    for pivot in PIVOTS:
        out = dual_quaternion_skinning(verts, values, transforms, indices, pivot=pivot)
        assert torch.isfinite(out).all()
        assert_close(out[:2], verts[:2])
        gv, gt = torch.autograd.grad(out.sum(), (verts, transforms))
        assert torch.isfinite(gv).all() and torch.isfinite(gt).all()


def _three_bones(angles: tuple[float, float, float]) -> torch.Tensor:
    return torch.stack([_rotation_z(a, (0.1 * i, 0.0, 0.2)) for i, a in enumerate(angles)])


def test_pivot_rules_agree_within_90_degrees(generator):
    verts = torch.randn(30, 3, dtype=F64, generator=generator)
    indices, values = random_weights(30, 6, 4, dtype=F64, generator=generator)
    rotvec = torch.randn(6, 3, dtype=F64, generator=generator)
    rotvec = rotvec / rotvec.norm(dim=-1, keepdim=True) * (0.7 * torch.rand(6, 1, dtype=F64))
    t = torch.randn(6, 3, dtype=F64, generator=generator)
    # every rotation within 40 degrees of identity, so any two are within 80 degrees
    transforms = trs_to_matrix(t, axis_angle_to_quaternion(rotvec), torch.ones(6, 3, dtype=F64))
    outs = [dual_quaternion_skinning(verts, values, transforms, indices, pivot=p) for p in PIVOTS]
    assert_close(outs[1], outs[0])
    assert_close(outs[2], outs[0])


def test_pivot_rules_differ_beyond_180_degrees():
    """Rotations 0, 100, 200 degrees, max weight on the middle: the first-influence pivot flips
    the third bone (100 degrees past 180 from the first), max_weight and running do not."""
    verts = torch.tensor([[1.0, 0.5, 0.0]], dtype=F64)
    weights = torch.tensor([[0.2, 0.5, 0.3]], dtype=F64)
    transforms = _three_bones((0.0, 100.0, 200.0))
    out = {p: dual_quaternion_skinning(verts, weights, transforms, pivot=p) for p in PIVOTS}
    assert_close(out["running"], out["max_weight"])
    assert (out["first"] - out["max_weight"]).abs().max() > 0.5


def test_max_weight_pivot_is_independent_of_influence_order(generator):
    verts = torch.randn(40, 3, dtype=F64, generator=generator)
    indices, values = random_weights(40, 6, 4, dtype=F64, generator=generator)
    values[::3, 1] = values[::3, 0]  # ties go to the lowest joint index, whatever the slot
    transforms = random_rigid(6, dtype=F64, generator=generator)  # far apart: signs matter
    order = torch.stack([torch.randperm(4, generator=generator) for _ in range(40)])
    out = dual_quaternion_skinning(verts, values, transforms, indices)
    permuted = dual_quaternion_skinning(
        verts, values.gather(1, order), transforms, indices.gather(1, order)
    )
    assert_close(permuted, out)
    dense = sparse_to_dense(indices, values, 6)
    assert_close(dual_quaternion_skinning(verts, dense, transforms), out)


@pytest.mark.parametrize("pivot", PIVOTS)
def test_180_degree_flip_pinned(pivot):
    """Notes section 5: weights 0.5/0.5, bone 2 at 179.9 vs 180.1 degrees about z."""
    verts = torch.tensor([[1.0, 0.5, 0.0]], dtype=F64)
    weights = torch.tensor([[0.5, 0.5]], dtype=F64)
    before = torch.stack([torch.eye(4, dtype=F64), _rotation_z(179.9)])
    after = torch.stack([torch.eye(4, dtype=F64), _rotation_z(180.1)])
    out_before = dual_quaternion_skinning(verts, weights, before, pivot=pivot)
    out_after = dual_quaternion_skinning(verts, weights, after, pivot=pivot)
    assert_close(out_before, torch.tensor([[-0.49913, 1.00044, 0.0]]), atol=1e-5, rtol=0)
    assert_close(out_after, torch.tensor([[0.50087, -0.99956, 0.0]]), atol=1e-5, rtol=0)


def test_classify_transforms():
    rigid = _rotation_z(30.0, (1.0, 2.0, 3.0))
    similar = rigid.clone()
    similar[:3, :3] *= 100.0
    stretched = rigid @ torch.diag(torch.tensor([1.6, 1.0, 0.7, 1.0], dtype=F64))
    mirrored = rigid @ torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=F64))
    kinds = classify_transforms(torch.stack([rigid, similar, stretched, mirrored]))
    assert kinds.tolist() == [RIGID, SIMILARITY, GENERAL, GENERAL]
    noisy = (similar + 1e-6 * torch.randn(4, 4, dtype=F64)).float()
    assert int(classify_transforms(noisy)) == SIMILARITY


# --------------------------------------------------------------------------- routes and shapes


@pytest.mark.parametrize("shape", [(), (1,), (7,), (2, 3)])
@pytest.mark.parametrize("sparse", [False, True], ids=["dense", "sparse"])
def test_batch_equals_loop(shape, sparse, generator):
    verts, indices, values, dense, _ = _rig(generator)
    transforms = _affine(*shape, 5, generator=generator, low=0.8)
    weights, idx = (values, indices) if sparse else (dense, None)
    out = dual_quaternion_skinning(verts, weights, transforms, idx)
    assert out.shape == shape + (9, 3)
    poses = transforms.reshape(-1, 5, 4, 4)
    expected = torch.stack([dual_quaternion_skinning(verts, weights, p, idx) for p in poses])
    assert_close(out, expected.reshape(out.shape))


@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("pivot", ["max_weight", "first"])
def test_gather_route_equals_sparse_product_route(rule, pivot, generator):
    """Batched rest data takes the per-vertex gather; it must agree with the CSR route."""
    verts, indices, values, _, _ = _rig(generator)
    transforms = _affine(3, 5, generator=generator, low=0.8)
    out = dual_quaternion_skinning(verts, values, transforms, indices, pivot, rule)
    batched = dual_quaternion_skinning(
        verts.expand(3, 9, 3), values.expand(3, 9, 3), transforms, indices, pivot, rule
    )
    assert_close(batched, out)


def test_batched_verts_and_weights_broadcast(generator):
    verts, _, _, dense, transforms = _rig(generator)
    batched_verts = verts + torch.randn(2, 1, 9, 3, dtype=F64, generator=generator)
    batched_weights = torch.stack([dense, dense.flip(-1), dense.roll(1, -1)])
    out = dual_quaternion_skinning(batched_verts, batched_weights, transforms)
    assert out.shape == (2, 3, 9, 3)
    expected = naive.dual_quaternion_skinning(batched_verts[1, 0], batched_weights[2], transforms)
    assert_close(out[1, 2], expected)


# Stated bound: float32 DQS agrees with float64 to 2e-6 of the result's extent for |v| ~ 3,
# rigid transforms with unit-scale translations, rotations under 180 degrees apart per vertex
# (so both precisions choose the same signs), 24 joints, 4 influences.
FLOAT32_TOLERANCE = 2e-6


@pytest.mark.parametrize("sparse", [False, True], ids=["dense", "sparse"])
def test_float32_within_tolerance_of_float64(sparse, generator):
    verts = 3.0 * torch.randn(500, 3, dtype=F64, generator=generator)
    indices, values = random_weights(500, 24, 4, dtype=F64, generator=generator)
    rotvec = torch.randn(8, 24, 3, dtype=F64, generator=generator)
    rotvec = rotvec / rotvec.norm(dim=-1, keepdim=True) * 1.5
    t = torch.randn(8, 24, 3, dtype=F64, generator=generator)
    transforms = trs_to_matrix(t, axis_angle_to_quaternion(rotvec), torch.ones_like(t))
    weights, idx = (values, indices) if sparse else (sparse_to_dense(indices, values, 24), None)
    out64 = dual_quaternion_skinning(verts, weights, transforms, idx)
    out32 = dual_quaternion_skinning(verts.float(), weights.float(), transforms.float(), idx)
    assert out32.dtype == torch.float32
    assert (out32.double() - out64).abs().max() <= FLOAT32_TOLERANCE * out64.abs().max()


def test_output_follows_input_device_and_dtype(device, dtype, generator):
    verts, indices, values, _, transforms = _rig(generator)
    args = [x.to(device=device, dtype=dtype) for x in (verts, values, transforms)]
    out = dual_quaternion_skinning(*args, indices.to(device))
    assert out.device == args[0].device and out.dtype == dtype


# --------------------------------------------------------------------------- gradients


def _near_half_turn_rig() -> tuple[torch.Tensor, ...]:
    """Two bones 179 degrees apart (and one at 90), non-uniformly scaled a little."""
    generator = torch.Generator().manual_seed(5)
    verts = torch.randn(4, 3, dtype=F64, generator=generator)
    indices = torch.tensor([[0, 1], [1, 2], [0, 2], [2, 0]])
    values = torch.tensor([[0.55, 0.45], [0.3, 0.7], [0.5, 0.5], [0.8, 0.2]], dtype=F64)
    transforms = _three_bones((0.0, 179.0, 90.0))
    transforms = transforms @ torch.diag(torch.tensor([1.1, 0.9, 1.0, 1.0], dtype=F64))
    return verts, indices, values, transforms


@pytest.mark.parametrize("pivot", PIVOTS)
@pytest.mark.parametrize("rule", RULES)
@pytest.mark.parametrize("sparse", [False, True], ids=["dense", "sparse"])
def test_gradcheck_near_half_turn(pivot, rule, sparse):
    if pivot == "running" and not sparse:
        pytest.skip(
            "running signs jump when a zero weight stored before the first non-zero one is "
            "perturbed (it joins the running sum); libigl and Blender share this"
        )
    verts, indices, values, transforms = _near_half_turn_rig()
    weights = values if sparse else sparse_to_dense(indices, values, 3)
    idx = indices if sparse else None
    inputs = tuple(x.clone().requires_grad_(True) for x in (verts, weights, transforms))

    def fn(v: torch.Tensor, w: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return dual_quaternion_skinning(v, w, t, idx, pivot, rule)

    assert torch.autograd.gradcheck(fn, inputs)


def test_gradcheck_with_bind_matrices_and_batched_rest_data():
    verts, weights, transforms, frames = _tube_rig(shear=True)
    verts, weights = verts[::23], weights[::23]
    inputs = tuple(x.clone().requires_grad_(True) for x in (verts, weights, transforms, frames))

    def fn(v: torch.Tensor, w: torch.Tensor, t: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return dual_quaternion_skinning(v.expand(2, -1, -1), w, t, bind_matrices=b)

    assert torch.autograd.gradcheck(fn, inputs)


def test_gradcheck_blended_skinning():
    verts, indices, values, transforms = _near_half_turn_rig()
    mix = torch.tensor([0.0, 0.3, 0.7, 1.0], dtype=F64)
    inputs = tuple(x.clone().requires_grad_(True) for x in (verts, values, transforms, mix))

    def fn(v: torch.Tensor, w: torch.Tensor, t: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
        return blended_skinning(v, w, t, m, indices)

    assert torch.autograd.gradcheck(fn, inputs)


# --------------------------------------------------------------------------- LBS/DQS mix


def test_mix_endpoints_and_linearity(generator):
    verts, indices, values, _, _ = _rig(generator)
    transforms = _affine(2, 5, generator=generator)
    lbs = linear_blend_skinning(verts, values, transforms, indices)
    dqs = dual_quaternion_skinning(verts, values, transforms, indices)
    assert_close(blended_skinning(verts, values, transforms, 0.0, indices), lbs)
    assert_close(blended_skinning(verts, values, transforms, 1.0, indices), dqs)
    mix = torch.rand(9, dtype=F64, generator=generator)
    expected = (1 - mix[:, None]) * lbs + mix[:, None] * dqs
    assert_close(blended_skinning(verts, values, transforms, mix, indices), expected)


def test_mix_errors(generator):
    verts, indices, values, _, transforms = _rig(generator)
    with pytest.raises(ShapeError, match=r"`mix` must have shape \(\.\.\., 9\), got \(8,\)"):
        blended_skinning(verts, values, transforms, torch.zeros(8, dtype=F64), indices)
    with torchskin.enable_checks(), pytest.raises(ValueCheckError, match=r"\[0, 1\]"):
        blended_skinning(verts, values, transforms, torch.full((9,), 1.5, dtype=F64), indices)


# --------------------------------------------------------------------------- bad input


def test_unknown_pivot_and_rule(generator):
    verts, indices, values, _, transforms = _rig(generator)
    with pytest.raises(TorchskinError, match=r"unknown pivot 'median'; choose from 'max_weight'"):
        dual_quaternion_skinning(verts, values, transforms, indices, pivot="median")
    with pytest.raises(TorchskinError, match=r"unknown non-rigid rule 'maya'; choose from"):
        dual_quaternion_skinning(verts, values, transforms, indices, nonrigid="maya")


def test_non_finite_transforms_rejected_under_checks(generator):
    verts, indices, values, _, transforms = _rig(generator)
    transforms = transforms.clone()
    transforms[2, 0, 0] = float("nan")
    with torchskin.enable_checks(), pytest.raises(ValueCheckError, match="`transforms` holds 1"):
        dual_quaternion_skinning(verts, values, transforms, indices)


def test_weight_vertex_count_mismatch(generator):
    verts, indices, values, dense, transforms = _rig(generator)
    with pytest.raises(ShapeError, match=r"`weights` must have shape \(\.\.\., V, K\) with V=9"):
        dual_quaternion_skinning(verts, dense[:8], transforms)
    with pytest.raises(WeightsError, match=r"with J=4, got \(9, 5\)"):
        dual_quaternion_skinning(verts, dense, transforms[:4])
    with pytest.raises(WeightsError, match=r"`indices` must lie in \[0, 1\]"):
        dual_quaternion_skinning(verts, values, transforms[:2], indices)


def test_shape_and_dtype_errors(generator):
    verts, indices, values, _, transforms = _rig(generator)
    with pytest.raises(ShapeError, match=r"`transforms` must have shape \(\.\.\., J, 4, 4\)"):
        dual_quaternion_skinning(verts, values, transforms[:, :3], indices)
    with pytest.raises(DTypeError, match="`weights` has dtype torch.float32"):
        dual_quaternion_skinning(verts, values.float(), transforms, indices)
    with pytest.raises(ShapeError, match=r"`bind_matrices` must have shape \(\.\.\., 5, 4, 4\)"):
        dual_quaternion_skinning(
            verts, values, transforms, indices, bind_matrices=torch.eye(4, dtype=F64)[None]
        )


# --------------------------------------------------------------------------- shared models

BIND_DEFAULT_MODELS = [
    "SimpleSkin/SimpleSkin.gltf",
    "RiggedSimple/RiggedSimple.glb",
    "Fox/Fox.glb",
    "CesiumMan/CesiumMan.glb",
]


def _diagonal(points: torch.Tensor) -> float:
    return float((points.amax(0) - points.amin(0)).norm())


def _shared_models():
    from shared_models import SKINNED_MODELS

    return SKINNED_MODELS


@pytest.mark.filterwarnings("ignore:.*renormalised")
@pytest.mark.parametrize("model", _shared_models())
def test_shared_model_bind_pose_returns_rest_mesh(shared_data: Path, model: str):
    from torchskin.io import load

    character = load(shared_data / model)
    rest = character.rest_vertices.double()
    inverse_bind = character.inverse_bind_matrices.double()
    bind = torch.linalg.inv(inverse_bind) @ inverse_bind
    posed = dual_quaternion_skinning(
        rest, character.joint_weights.double(), bind, character.joint_indices
    )
    torch.testing.assert_close(posed, rest, atol=1e-6 * _diagonal(rest), rtol=0)


@pytest.mark.parametrize("model", BIND_DEFAULT_MODELS)
def test_shared_model_default_pose_equals_lbs(shared_data: Path, model: str):
    """These files are posed at bind (one common rigid motion), where DQS equals LBS."""
    from torchskin.io import load

    character = load(shared_data / model)
    transforms = character.skinning_transforms(None, None, torch.float64)[0]
    args = (character.rest_vertices.double(), character.joint_weights.double(), transforms)
    dqs = dual_quaternion_skinning(*args, character.joint_indices)
    lbs = linear_blend_skinning(*args, character.joint_indices)
    diagonal = _diagonal(character.rest_vertices.double())
    torch.testing.assert_close(dqs, lbs, atol=2e-5 * diagonal, rtol=0)


@pytest.mark.filterwarnings("ignore:.*renormalised")
@pytest.mark.parametrize("rule", RULES)
def test_robot_expressive_100x_armature_scale_is_exact(shared_data: Path, rule: str):
    """RobotExpressive's bones are all scaled by 100 (to 4e-6): DQS = 100 x DQS of the rigid
    parts with translations / 100."""
    from torchskin.io import load

    character = load(shared_data / "RobotExpressive/RobotExpressive.glb")
    clip = character.clips[0]
    times = clip.key_times[:3].double() + 0.01
    transforms = character.skinning_transforms(clip, times, torch.float64)
    scales = torch.linalg.det(transforms[..., :3, :3]).abs().pow(1 / 3)
    assert bool(((scales - 100).abs() < 1e-3).all())
    rigid = transforms.clone()
    rigid[..., :3, :3] /= scales[..., None, None]
    rigid[..., :3, 3] /= 100.0
    rest = character.rest_vertices.double()
    args = (character.joint_weights.double(),)
    out = dual_quaternion_skinning(rest, *args, transforms, character.joint_indices, nonrigid=rule)
    expected = 100.0 * dual_quaternion_skinning(rest, *args, rigid, character.joint_indices)
    diagonal = _diagonal(out.reshape(-1, 3))
    torch.testing.assert_close(out, expected, atol=1e-5 * diagonal, rtol=0)


def test_a_rest_mesh_expanded_over_poses_matches_batched_rest(generator, monkeypatch):
    verts, indices, values, _, _ = _rig(generator)
    transforms = random_rigid(4, 5, dtype=torch.float64, generator=generator)
    expected = dual_quaternion_skinning(
        verts.expand(4, -1, -1).contiguous(), values, transforms, indices
    )
    seen = []
    unbatched = dqs_module.dual_quaternion_skinning

    def spy(verts, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        seen.append(verts.dim())
        return unbatched(verts, *args, **kwargs)

    monkeypatch.setattr(dqs_module, "dual_quaternion_skinning", spy)
    rest = verts.clone().requires_grad_(True)
    posed = spy(rest.expand(4, -1, -1), values, transforms, indices)
    assert seen == [3, 2]  # the expanded call hands the unbatched rest on
    assert_close(posed, expected)
    posed.sum().backward()
    assert rest.grad.shape == verts.shape and torch.isfinite(rest.grad).all()
