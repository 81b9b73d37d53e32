"""The fused implicit-skinning kernels (torchskin.implicit.fused) against the PyTorch path."""

from __future__ import annotations

import copy
import math

import pytest
import torch

from torchskin import _kernels
from torchskin.errors import ValueCheckError
from torchskin.functional.lbs import linear_blend_skinning
from torchskin.implicit.bounds import field_lipschitz, field_rounding
from torchskin.implicit.compose import compose_tree
from torchskin.implicit.fields import fit_skinning_field
from torchskin.implicit.fused import FusedField, _posed_table, fused_field
from torchskin.implicit.mesh_ops import smooth_contacts, vertex_normals
from torchskin.implicit.methods import implicit_rig, implicit_skinning
from torchskin.implicit.projection import CONTACT, OUTSIDE, project_to_iso

pytestmark = pytest.mark.skipif(
    _kernels._library() is None, reason=f"fused kernels unavailable: {_kernels._STATE['error']}"
)

BONES = 4


def _tube(rings: int = 41, segments: int = 16, bones: int = BONES) -> tuple[torch.Tensor, ...]:
    """A closed-ended tube along x in [0, bones], radius 0.3, one bone per unit, soft weights."""
    x = torch.linspace(0.0, float(bones), rings, dtype=torch.float64)
    angle = 2 * math.pi * torch.arange(segments, dtype=torch.float64) / segments
    xs, ang = torch.meshgrid(x, angle, indexing="ij")
    side = torch.stack([xs, 0.3 * torch.cos(ang), 0.3 * torch.sin(ang)], -1).reshape(-1, 3)
    caps = torch.tensor([[0.0, 0, 0], [float(bones), 0, 0]], dtype=torch.float64)
    verts = torch.cat([side, caps])
    i = torch.arange(rings - 1)[:, None]
    j = torch.arange(segments)[None, :]
    a, b = i * segments + j, i * segments + (j + 1) % segments
    faces = torch.stack([torch.stack([a, b + segments, a + segments], -1),
                         torch.stack([a, b, b + segments], -1)], 2).reshape(-1, 3)  # fmt: skip
    start, end = rings * segments, rings * segments + 1
    ring0 = torch.arange(segments)
    last = (rings - 1) * segments + ring0
    cap0 = torch.stack([torch.full_like(ring0, start), (ring0 + 1) % segments, ring0], -1)
    cap1 = torch.stack([torch.full_like(ring0, end), last, last.roll(-1)], -1)
    faces = torch.cat([faces, cap0, cap1])
    centres = torch.arange(bones, dtype=torch.float64) + 0.5
    logits = -((verts[:, :1] - centres) ** 2) / 0.08
    weights = torch.softmax(logits, dim=1)
    top = weights.topk(2, dim=1)
    w = top.values / top.values.sum(1, keepdim=True)
    parents = torch.arange(bones) - 1
    joints = torch.stack([torch.arange(bones, dtype=torch.float64),
                          torch.zeros(bones, dtype=torch.float64),
                          torch.zeros(bones, dtype=torch.float64)], 1)  # fmt: skip
    return verts, faces, w, top.indices, parents, joints


def _bend(angles: list[list[float]], dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """``(B, bones, 4, 4)``: joint j (at x = j) turned about z by angles[b][j - 1], chained;
    ``bones = len(angles[0]) + 1``."""
    bones = len(angles[0]) + 1
    out = torch.eye(4, dtype=torch.float64).repeat(len(angles), bones, 1, 1)
    for b, row in enumerate(angles):
        world = torch.eye(4, dtype=torch.float64)
        for j in range(1, bones):
            c, s = math.cos(row[j - 1]), math.sin(row[j - 1])
            local = torch.eye(4, dtype=torch.float64)
            local[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
            pivot = torch.tensor([float(j), 0, 0], dtype=torch.float64)
            local[:3, 3] = pivot - local[:3, :3] @ pivot
            world = world @ local
            out[b, j] = world
    return out.to(dtype)


@pytest.fixture(scope="module")
def rig():  # noqa: ANN201
    verts, faces, weights, indices, parents, joints = _tube()
    return implicit_rig(verts, faces, weights, indices, parents, joints, seed=0), weights, indices


POSES = [[0.6, -0.5, 0.9], [1.2, 0.8, -1.0]]


def _both(rig, dtype=torch.float64, **options):  # noqa: ANN001, ANN003, ANN202
    rig_, weights, indices = rig
    transforms = _bend(POSES, dtype)
    base = linear_blend_skinning(rig_.rest.to(dtype), weights.to(dtype), transforms, indices)
    fused = implicit_skinning(rig_, base, transforms, **options)
    with _kernels.use_kernels(False):
        plain = implicit_skinning(rig_, base, transforms, **options)
    return fused, plain


def test_fused_path_is_taken_for_inference_on_cpu(rig) -> None:  # noqa: ANN001
    field = rig[0].field
    points = torch.zeros(1, 3, 3, dtype=torch.float64)
    transforms = _bend(POSES[:1])
    assert isinstance(fused_field(field, points, transforms), FusedField)
    with _kernels.use_kernels(False):
        assert fused_field(field, points, transforms) is None
    assert fused_field(field, points.requires_grad_(), transforms) is None  # autograd: PyTorch
    assert fused_field(field, points.float(), transforms) is None  # mixed dtypes: PyTorch


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"contact_rollback": True},
        {"contact_rollback": False},
        {"relax": False},
        {"max_step": None, "smoothing": 0},
        {"max_step": 0.05, "iterations": 3},
        {"iterations": 0},
    ],
)
def test_fused_projection_equals_pytorch_in_float64(rig, options) -> None:  # noqa: ANN001
    (v1, r1), (v2, r2) = _both(rig, **options)
    assert torch.equal(r1.status, r2.status)
    assert r1.iterations == r2.iterations
    torch.testing.assert_close(v1, v2, rtol=0, atol=1e-11)
    torch.testing.assert_close(r1.residual, r2.residual, rtol=0, atol=1e-11)
    torch.testing.assert_close(r1.initial_residual, r2.initial_residual, rtol=0, atol=1e-12)
    torch.testing.assert_close(r1.band, r2.band, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "options",
    [
        {"contact_rollback": True},
        {"contact_rollback": "auto"},
        {"contact_rollback": True, "smoothing": 0},
    ],
)
@pytest.mark.parametrize("kernels", [True, False])
def test_final_residual_is_the_field_at_the_returned_vertices(rig, options, kernels) -> None:  # noqa: ANN001
    """The final residual reuses the loop's last values where a vertex has not moved since; the
    rolled-back contacts and the smoothed band must be evaluated again."""
    rig_, weights, indices = rig
    transforms = _bend(POSES)
    base = linear_blend_skinning(rig_.rest.double(), weights.double(), transforms, indices)
    with _kernels.use_kernels(kernels):
        _, result = implicit_skinning(rig_, base, transforms, **options)
    assert int((result.status == CONTACT).sum()) > 0
    assert (float(result.band.max()) > 0) == (options.get("smoothing") != 0)
    with _kernels.use_kernels(False):
        values, _ = rig_.field.evaluate(result.vertices, transforms)
    expected = (rig_.iso.double() - values).abs()
    # 1e-12: the fused path inverts the bone frames itself (adjugate, not LU)
    torch.testing.assert_close(result.residual, expected, rtol=0, atol=1e-12)


def test_fused_projection_float32_is_float32_round_off(rig) -> None:  # noqa: ANN001
    (v1, r1), (v2, r2) = _both(rig, torch.float32)
    assert (r1.status == r2.status).float().mean() > 0.99
    assert float((v1 - v2).norm(dim=-1).max()) < 1e-4 * BONES  # iterated float32 round-off
    (v64, _), _ = _both(rig)
    assert float((v1.double() - v64).norm(dim=-1).median()) < 1e-5


def _scaled(transforms: torch.Tensor) -> torch.Tensor:
    """Each bone after the first also stretched along its own x by 1.3 and shrunk in y by 0.8
    about its joint: non-rigid frames, whose inverse lengthens the Lipschitz bounds."""
    out = transforms.clone()
    for j in range(1, out.shape[1]):
        stretch = torch.eye(4, dtype=out.dtype)
        stretch[0, 0], stretch[1, 1] = 1.3, 0.8
        stretch[0, 3] = -0.3 * j  # about x = j
        out[:, j] = out[:, j] @ stretch
    return out


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("pose", ["bent", "scaled", "grids"])
def test_lipschitz_bounds_change_nothing(rig, dtype, pose) -> None:  # noqa: ANN001
    """The loop skips fields by their Lipschitz bounds; visiting every field gives the same
    vertices, statuses, residuals and iteration counts, bit for bit."""
    rig_, weights, indices = rig
    field = rig_.field
    transforms = _bend(POSES, dtype)
    if pose == "scaled":
        transforms = _scaled(transforms)
    if pose == "grids":
        field = copy.deepcopy(field)
        field.build_grids(12, fields=[1, 2])
    base = linear_blend_skinning(rig_.rest.to(dtype), weights.to(dtype), transforms, indices)
    start = base[:, rig_.first]
    fused = fused_field(field, start, transforms)
    results = []
    for bounds in (True, False):
        fused.bounds = bounds
        results.append(
            project_to_iso(
                fused,
                start,
                rig_.iso.to(dtype),
                rig_.rings.to(dtype=dtype),
                fallback=start,
                normals=vertex_normals(start, rig_.faces),
                max_step=rig_.max_step.to(dtype),
            )  # fmt: skip
        )
    with_bounds, without = results
    assert with_bounds.iterations == without.iterations > 3
    for name in ("vertices", "status", "residual", "initial_residual", "band"):
        assert torch.equal(getattr(with_bounds, name), getattr(without, name)), name


def test_field_bounds_hold_for_every_field() -> None:
    """|f_k(x) - f_k(y)| <= L_k |x - y| in the rest frame, over random pairs of nearby points
    in each support capsule's box, for exact and gridded fields; the gradient norms the
    PyTorch path reports stay below L_k for the exact ones; float32 values stay within the
    rounding bound of the float64 ones."""
    verts, faces, weights, indices, parents, joints = _tube(21, 12)
    field = fit_skinning_field(verts, faces, weights, indices, parents, joints, seed=0)
    gridded = copy.deepcopy(field)
    gridded.build_grids(10)
    bones = field.num_fields
    identity = torch.eye(4, dtype=torch.float64).expand(1, bones, 4, 4)
    g = torch.Generator().manual_seed(3)
    points = torch.rand(1, 20000, 3, generator=g, dtype=torch.float64)
    points = points * torch.tensor([bones + 2.0, 2.0, 2.0], dtype=torch.float64) - 1.0
    nearby = points + 0.02 * torch.randn(points.shape, generator=g, dtype=torch.float64)
    for each in (field, gridded):
        bound = field_lipschitz(each)
        assert bool((bound > 0).all()) and bool(torch.isfinite(bound).all())
        with _kernels.use_kernels(False):
            values, grads = each.bone_fields(points, identity)
            others, _ = each.bone_fields(nearby, identity)
        steps = (points - nearby).norm(dim=-1)[..., None]
        assert bool((values > 0).any(1).all())  # every field is sampled inside its support
        assert bool(((values - others).abs() <= bound * steps + 1e-12).all())
        if each is field:
            assert bool((grads.norm(dim=-1) <= bound).all())
            # and the bound is not loose by much more than its margin
            assert bool((grads.norm(dim=-1).amax(1)[0] * 4 > bound).all())
        # float32 evaluations lie within half the rounding bound of the float64 ones
        rounding = field_rounding(each, torch.float32)
        single, _ = copy.deepcopy(each).float().bone_fields(points.float(), identity.float())
        assert bool(((single.double() - values).abs() <= rounding / 2).all())
        assert bool((field_rounding(each, torch.float64) < rounding * 1e-7).all())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_posed_table_equals_the_pytorch_bone_data(rig, dtype) -> None:  # noqa: ANN001
    """The C posed table (adjugate inverse, shift, capsule sphere) against _posed_bones, for
    rigid and stretched frames; a singular frame is the PyTorch path's named error."""
    field = rig[0].field
    for transforms in (_bend(POSES, dtype), _scaled(_bend(POSES, dtype))):
        table = _posed_table(field, transforms, dtype)
        inverse, shift, middle, reach = field._posed_bones(transforms, dtype)
        expected = torch.cat([inverse.flatten(-2), shift, middle, (reach * reach)[..., None]], -1)
        tolerance = 1e-5 if dtype == torch.float32 else 1e-12
        torch.testing.assert_close(table, expected, rtol=tolerance, atol=tolerance)
    singular = _bend(POSES, dtype)
    singular[1, 2, :3, :3] = 0
    with pytest.raises(ValueCheckError, match=r"transforms\[1, 2\]"):
        _posed_table(field, singular, dtype)


def test_fused_field_equals_composition_everywhere(rig) -> None:  # noqa: ANN001
    field = rig[0].field
    transforms = _bend(POSES)
    g = torch.Generator().manual_seed(0)
    points = torch.rand(2, 500, 3, generator=g, dtype=torch.float64)
    points = points * torch.tensor([BONES + 2.0, 3.0, 3.0], dtype=torch.float64) - 1.0
    values, grads = fused_field(field, points, transforms)(points)
    with _kernels.use_kernels(False):
        per_bone = field.bone_fields(points, transforms)
        ref_v, ref_g = compose_tree(*per_bone, field.pairs, field.codes, field.thetas)
    assert bool((values == 0).any()) and bool((values > 0.5).any())  # outside and inside
    torch.testing.assert_close(values, ref_v, rtol=0, atol=1e-12)
    torch.testing.assert_close(grads, ref_g, rtol=0, atol=1e-10)
    torch.testing.assert_close(field.evaluate(points, transforms)[0], ref_v, rtol=0, atol=1e-12)


def test_fused_field_with_grids_equals_the_grid_lookup() -> None:
    verts, faces, weights, indices, parents, joints = _tube(21, 12)
    field = fit_skinning_field(verts, faces, weights, indices, parents, joints, seed=0)
    field.build_grids(16, fields=[0, 2])  # a mix of grids and exact HRBFs
    transforms = _bend(POSES)
    points = verts[None].expand(2, -1, -1) * 1.02  # on and near the surface
    fused = fused_field(field, points, transforms)(points)
    with _kernels.use_kernels(False):
        reference = field.evaluate(points, transforms)
    torch.testing.assert_close(fused[0], reference[0], rtol=0, atol=1e-12)
    torch.testing.assert_close(fused[1], reference[1], rtol=0, atol=1e-10)
    field.build_grids(8)  # the cached tables follow a rebuild
    with _kernels.use_kernels(False):
        reference = field.evaluate(points, transforms)
    torch.testing.assert_close(
        field.evaluate(points, transforms)[0], reference[0], atol=1e-12, rtol=0
    )


def test_more_fields_than_one_bone_block() -> None:
    """18 fields: the capsule test runs over two blocks of 16 bones, the second one padded."""
    bones = 18
    verts, faces, weights, indices, parents, joints = _tube(73, 10, bones)
    rig_ = implicit_rig(verts, faces, weights, indices, parents, joints, seed=0)
    angles = [[0.35 * math.sin(j) for j in range(1, bones)]]
    transforms = _bend(angles)
    g = torch.Generator().manual_seed(1)
    base = linear_blend_skinning(rig_.rest, weights, transforms, indices)
    points = base + 0.3 * torch.randn(base.shape, generator=g, dtype=torch.float64)
    field = rig_.field
    values, grads = fused_field(field, points, transforms)(points)
    with _kernels.use_kernels(False):
        ref_v, ref_g = field.evaluate(points, transforms)
    assert bool((values == 0).any()) and bool((values > 0.5).any())  # outside and inside
    touched = field.bone_values(points, transforms)[0] > 0
    assert bool(touched[:, :16].any()) and bool(touched[:, 16:].any())
    torch.testing.assert_close(values, ref_v, rtol=0, atol=1e-12)
    torch.testing.assert_close(grads, ref_g, rtol=0, atol=1e-10)
    fused = implicit_skinning(rig_, base, transforms)
    with _kernels.use_kernels(False):
        plain = implicit_skinning(rig_, base, transforms)
    torch.testing.assert_close(fused[0], plain[0], rtol=0, atol=1e-10)
    assert torch.equal(fused[1].status, plain[1].status)


def test_non_max_operators_take_the_pytorch_path() -> None:
    verts, faces, weights, indices, parents, joints = _tube(21, 12)
    field = fit_skinning_field(verts, faces, weights, indices, parents, joints, operator="bulge")
    points = verts[None]
    assert fused_field(field, points, _bend(POSES[:1])) is None


def test_nan_and_far_points_match_pytorch_and_never_give_nan(rig) -> None:  # noqa: ANN001
    field = rig[0].field
    transforms = _bend(POSES[:1])
    points = torch.tensor([[[math.nan, 0.0, 0.0], [0.5, 0.3, 0.0], [50.0, 0.0, 0.0]]],
                          dtype=torch.float64)  # fmt: skip
    values, _ = fused_field(field, points, transforms)(points)
    assert math.isnan(values[0, 0]) and values[0, 1] > 0 and values[0, 2] == 0
    iso = torch.full((3,), 0.5, dtype=torch.float64)
    fallback = torch.zeros_like(points)
    fused = fused_field(field, points, transforms)
    result = project_to_iso(fused, points, iso, fallback=fallback)
    assert int(result.status[0, 2]) == OUTSIDE  # the NaN vertex starts from its fallback
    assert torch.isfinite(result.vertices).all()
    with _kernels.use_kernels(False):
        plain = project_to_iso(
            lambda p: field.evaluate(p, transforms), points, iso, fallback=fallback
        )
    assert torch.equal(result.status, plain.status)


@pytest.mark.parametrize("smoothing", [1, 0])
def test_fused_finish_equals_pytorch_with_fallbacks(rig, smoothing: int) -> None:  # noqa: ANN001
    """After the loop (C, FusedField.finish): the flagged vertices take their fallback, the band
    is smoothed and the moved vertices are evaluated again, as in the PyTorch path; here the
    start differs from the fallback (tracking) and two vertices start far outside every field."""
    rig_, weights, indices = rig
    transforms = _bend(POSES)
    base = linear_blend_skinning(rig_.rest.double(), weights.double(), transforms, indices)
    start = base[:, rig_.first] * 1.01
    start[:, 3] = 50.0
    start[1, 7] = math.nan
    options = {"start": start, "smoothing": smoothing}
    v1, r1 = implicit_skinning(rig_, base, transforms, **options)
    with _kernels.use_kernels(False):
        v2, r2 = implicit_skinning(rig_, base, transforms, **options)
    assert int(r1.status[0, 3]) == OUTSIDE and int(r1.status[1, 3]) == OUTSIDE
    assert torch.equal(r1.status, r2.status)
    assert torch.equal(r1.vertices[:, 3], base[:, rig_.first[3]])  # its fallback
    torch.testing.assert_close(v1, v2, rtol=0, atol=1e-11)
    torch.testing.assert_close(r1.residual, r2.residual, rtol=0, atol=1e-11)
    torch.testing.assert_close(r1.band, r2.band, rtol=0, atol=1e-12)
    assert (float(r1.band.max()) > 0) == (smoothing > 0)


def test_fused_smoothing_equals_pytorch(rig) -> None:  # noqa: ANN001
    rings = rig[0].rings
    g = torch.Generator().manual_seed(1)
    count = rings.neighbours.shape[0]
    vertices = torch.randn(2, count, 3, generator=g, dtype=torch.float64)
    contact = (torch.rand(2, count, generator=g) < 0.05).double()
    frozen = torch.rand(2, count, generator=g) < 0.1
    fused = smooth_contacts(vertices, contact, rings, 3, 2, frozen)
    with _kernels.use_kernels(False):
        plain = smooth_contacts(vertices, contact, rings, 3, 2, frozen)
    torch.testing.assert_close(fused[0], plain[0], rtol=0, atol=1e-13)
    torch.testing.assert_close(fused[1], plain[1], rtol=0, atol=1e-14)
    assert not torch.equal(fused[0], vertices)


@pytest.mark.parametrize(
    ("count", "centres"), [(1, 20), (7, 20), (64, 20), (7, 5), (7, 16), (7, 52)]
)
def test_hrbf_kernel_equals_pytorch_for_odd_and_even_point_counts(count: int, centres: int) -> None:
    """Points in pairs and alone; centres in blocks of 16, a last half block of 8, or both."""
    from torchskin.implicit import HRBF, hrbf_evaluate

    g = torch.Generator().manual_seed(count)
    hrbf = HRBF(
        torch.rand(3, centres, 3, generator=g, dtype=torch.float64),
        torch.randn(3, centres, generator=g, dtype=torch.float64),
        torch.randn(3, centres, 3, generator=g, dtype=torch.float64),
        torch.randn(3, 4, generator=g, dtype=torch.float64),
    )
    points = torch.rand(3, count, 3, generator=g, dtype=torch.float64)
    fused = hrbf_evaluate(points, hrbf)
    with _kernels.use_kernels(False):
        plain = hrbf_evaluate(points, hrbf, exact=True)
    torch.testing.assert_close(fused[0], plain[0], rtol=0, atol=1e-12)
    torch.testing.assert_close(fused[1], plain[1], rtol=0, atol=1e-12)


@pytest.mark.parametrize("count", [1, 5, 8, 9, 16, 23, 24, 25, 32, 33, 47, 57])
def test_hrbf_kernel_float32_in_any_part_of_a_block(count: int) -> None:
    """float32 blocks of 32 points run as four 8-lane parts with AVX2 (fewer when the block's
    points fit in fewer): every count gives the float64 values to float32 round-off."""
    from torchskin.implicit import HRBF, hrbf_evaluate

    g = torch.Generator().manual_seed(100 + count)
    hrbf = HRBF(
        torch.rand(2, 52, 3, generator=g, dtype=torch.float64),
        torch.randn(2, 52, generator=g, dtype=torch.float64),
        torch.randn(2, 52, 3, generator=g, dtype=torch.float64),
        torch.randn(2, 4, generator=g, dtype=torch.float64),
    )
    points = torch.rand(2, count, 3, generator=g, dtype=torch.float64) * 1.2 - 0.1
    value, grad = hrbf_evaluate(points.float(), HRBF(*(t.float() for t in hrbf)))
    with _kernels.use_kernels(False):
        ref_value, ref_grad = hrbf_evaluate(points, hrbf, exact=True)
    scale = float(ref_value.abs().max()), float(ref_grad.abs().max())
    assert float((value.double() - ref_value).abs().max()) < 1e-5 * scale[0]
    assert float((grad.double() - ref_grad).abs().max()) < 1e-5 * scale[1]


def test_fused_tables_follow_in_place_edits() -> None:
    verts, faces, weights, indices, parents, joints = _tube(21, 12)
    field = fit_skinning_field(verts, faces, weights, indices, parents, joints, seed=0)
    transforms = _bend(POSES[:1])
    points = verts[None] * 1.01
    before = field.evaluate(points, transforms)[0]
    with torch.no_grad():
        field.radius.mul_(1.2)  # in place: the cached tables must be rebuilt
    after = field.evaluate(points, transforms)[0]
    with _kernels.use_kernels(False):
        reference = field.evaluate(points, transforms)[0]
    assert not torch.allclose(before, after)
    torch.testing.assert_close(after, reference, rtol=0, atol=1e-12)


def test_ring_rows_follow_in_place_edits(rig) -> None:  # noqa: ANN001
    """The loop's compressed rings are cached; an in-place edit of the ring weights rebuilds
    them, and the tensors themselves carry nothing extra (nothing leaks into a state dict)."""
    rig_, weights, indices = rig
    transforms = _bend(POSES)
    base = linear_blend_skinning(rig_.rest, weights, transforms, indices)
    before = implicit_skinning(rig_, base, transforms)[0]
    rings = rig_.rings
    saved = rings.weights.clone()
    try:
        with torch.no_grad():  # uniform weights over each vertex's real neighbours
            uniform = rings.mask.to(saved.dtype) / rings.mask.sum(1, keepdim=True).clamp_min(1)
            rings.weights.copy_(torch.where(rings.relaxable[:, None], uniform, saved))
        after = implicit_skinning(rig_, base, transforms)[0]
        with _kernels.use_kernels(False):
            reference = implicit_skinning(rig_, base, transforms)[0]
    finally:
        with torch.no_grad():
            rings.weights.copy_(saved)
    assert not torch.allclose(before, after)
    torch.testing.assert_close(after, reference, rtol=0, atol=1e-10)
    assert not any(name.startswith("_torchskin") for name in vars(rings.neighbours))
