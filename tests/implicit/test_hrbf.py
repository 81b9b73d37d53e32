"""HRBF fit and evaluation: interpolation to round-off, gradients, fallbacks (notes §2, §8.1)."""

from __future__ import annotations

import pytest
import torch

from torchskin.errors import ShapeError, ValueCheckError
from torchskin.implicit.hrbf import HRBF, fit_hrbf, hrbf_evaluate, hrbf_system


def sphere_samples(count: int = 60, radius: float = 1.3, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    normals = torch.randn(count, 3, generator=g, dtype=torch.float64)
    normals = normals / normals.norm(dim=1, keepdim=True)
    return radius * normals + torch.tensor([0.2, -0.1, 0.4], dtype=torch.float64), normals


def world(fit, points, exact=True):
    value, grad = hrbf_evaluate((points - fit.offset) / fit.scale, fit.hrbf, exact=exact)
    return value * fit.scale, grad


@pytest.mark.parametrize("polynomial", [False, True])
def test_hrbf_interpolates_values_and_normals_to_round_off(polynomial):
    points, normals = sphere_samples()
    fit = fit_hrbf(points, normals, polynomial=polynomial)
    assert fit.ridge == 0.0 and fit.residual < 1e-12
    value, grad = world(fit, points)
    assert value.abs().max() < 1e-12
    assert (grad - normals).abs().max() < 1e-12
    value, grad = world(fit, points, exact=False)  # the matrix form: sqrt(eps) in r
    assert value.abs().max() < 1e-12
    assert (grad - normals).abs().max() < 1e-8


@pytest.mark.parametrize("polynomial, centre", [(False, -0.49), (True, -0.73)])
def test_hrbf_sphere_is_negative_inside_positive_outside(polynomial, centre):
    points, normals = sphere_samples()
    fit = fit_hrbf(points, normals, polynomial=polynomial)
    middle = points.mean(0, keepdim=True) * 0 + torch.tensor([[0.2, -0.1, 0.4]]).double()
    inside = world(fit, middle)[0]
    assert inside.item() == pytest.approx(centre, rel=0.2)  # the notes' prototype numbers
    outside = world(fit, middle + 1.3 * 1.5 * normals)[0]
    assert bool((outside > 0).all())


def test_hrbf_polynomial_makes_the_gradient_norm_closer_to_one():
    points, normals = sphere_samples()
    g = torch.Generator().manual_seed(1)
    dirs = torch.randn(500, 3, generator=g, dtype=torch.float64)
    dirs = dirs / dirs.norm(dim=1, keepdim=True)
    centre = torch.tensor([0.2, -0.1, 0.4], dtype=torch.float64)
    spread = {}
    for polynomial in (False, True):
        fit = fit_hrbf(points, normals, polynomial=polynomial)
        norms = [world(fit, centre + 1.3 * f * dirs)[1].norm(dim=1).mean() for f in (0.8, 1.2)]
        spread[polynomial] = float(norms[1] - norms[0])
    assert spread[True] < 0.5 * spread[False]  # notes: 0.66..1.46 without, 0.87..1.07 with


def test_hrbf_system_shapes():
    points, normals = sphere_samples(10)
    assert hrbf_system(points, normals, False)[0].shape == (40, 40)
    matrix, rhs = hrbf_system(points, normals, True)
    assert matrix.shape == (44, 44) and rhs.shape == (44,)


def random_hrbf(fields=3, count=20, dtype=torch.float64):
    g = torch.Generator().manual_seed(3)
    return HRBF(
        torch.randn(fields, count, 3, generator=g, dtype=dtype),
        torch.randn(fields, count, generator=g, dtype=dtype),
        torch.randn(fields, count, 3, generator=g, dtype=dtype),
        torch.randn(fields, 4, generator=g, dtype=dtype),
    )


def test_hrbf_gradient_matches_finite_differences():
    hrbf = random_hrbf()
    g = torch.Generator().manual_seed(4)
    x = torch.randn(3, 50, 3, generator=g, dtype=torch.float64)
    _, grad = hrbf_evaluate(x, hrbf)
    step = 1e-6
    for axis in range(3):
        shift = torch.zeros(3, dtype=torch.float64)
        shift[axis] = step
        plus = hrbf_evaluate(x + shift, hrbf)[0]
        minus = hrbf_evaluate(x - shift, hrbf)[0]
        fd = (plus - minus) / (2 * step)
        torch.testing.assert_close(fd, grad[..., axis], rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("exact", [False, True])
def test_hrbf_autograd_equals_analytic_gradient(exact):
    hrbf = random_hrbf()
    x = torch.randn(3, 40, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    x.requires_grad_(True)
    value, grad = hrbf_evaluate(x, hrbf, exact=exact)
    (auto,) = torch.autograd.grad(value.sum(), x)
    torch.testing.assert_close(auto, grad, rtol=1e-10, atol=1e-10)
    assert torch.autograd.gradcheck(
        lambda p: hrbf_evaluate(p, hrbf, exact=exact), (x[:, :5].detach().requires_grad_(),)
    )


def test_hrbf_gradient_is_finite_at_a_centre():
    hrbf = random_hrbf(1, 5)
    x = hrbf.centers[:, :2].clone().requires_grad_(True)
    value, grad = hrbf_evaluate(x, hrbf)
    (auto,) = torch.autograd.grad(value.sum(), x)
    assert bool(torch.isfinite(grad).all() & torch.isfinite(auto).all())


def test_hrbf_chunking_and_forms_agree(dtype):
    hrbf = HRBF(*(t.to(dtype) for t in random_hrbf()))
    x = torch.randn(1, 300, 3, generator=torch.Generator().manual_seed(6)).to(dtype)
    big = hrbf_evaluate(x, hrbf)
    small = hrbf_evaluate(x, hrbf, max_elements=100)
    exact = hrbf_evaluate(x, hrbf, exact=True, max_elements=1000)
    scale = big[0].abs().max()
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    assert (small[0] - big[0]).abs().max() <= tol * scale
    assert (exact[0] - big[0]).abs().max() <= tol * scale
    assert (exact[1] - big[1]).abs().max() <= tol * big[1].abs().max()


def test_hrbf_float32_evaluation_of_a_float64_fit():
    points, normals = sphere_samples()
    fit = fit_hrbf(points, normals)
    query = points + 0.1 * normals
    v64, g64 = world(fit, query)
    f32 = HRBF(*(t.float() for t in fit.hrbf))
    v32, g32 = hrbf_evaluate(((query - fit.offset) / fit.scale).float(), f32)
    assert (v32.double() * fit.scale - v64).abs().max() < 1e-4
    assert (g32.double() - g64).abs().max() < 1e-3


def test_hrbf_coincident_samples_are_dropped():
    points, normals = sphere_samples(30)
    doubled = torch.cat([points, points[:5]])
    fit = fit_hrbf(doubled, torch.cat([normals, -normals[:5]]))
    assert fit.kept.tolist() == list(range(30))
    assert fit.residual < 1e-12
    value, grad = world(fit, points)
    assert value.abs().max() < 1e-10 and (grad - normals).abs().max() < 1e-10


def test_hrbf_ridge_fallback_on_a_singular_system():
    # all samples on one line with the polynomial: the system is singular, the ridge kicks in
    t = torch.linspace(0, 1, 8, dtype=torch.float64)[:, None]
    points = torch.cat([t, torch.zeros(8, 2, dtype=torch.float64)], 1)
    normals = torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64).expand(8, 3)
    fit = fit_hrbf(points, normals, polynomial=True)
    assert all(bool(torch.isfinite(x).all()) for x in fit.hrbf)
    value, grad = world(fit, points)
    assert bool(torch.isfinite(value).all() & torch.isfinite(grad).all())
    assert fit.residual < 1e-3


def test_hrbf_regularization_is_reported():
    points, normals = sphere_samples(20)
    fit = fit_hrbf(points, normals, regularization=1e-6)
    assert fit.ridge > 0 and 0 < fit.residual < 1e-2


def test_hrbf_too_few_samples():
    one = torch.zeros(1, 3, dtype=torch.float64)
    with pytest.raises(ValueCheckError, match="at least 2 distinct samples"):
        fit_hrbf(one, torch.tensor([[1.0, 0, 0]], dtype=torch.float64))
    with pytest.raises(ValueCheckError, match="non-finite"):
        fit_hrbf(torch.full((3, 3), float("nan")), torch.ones(3, 3))


def test_hrbf_evaluate_shape_errors():
    hrbf = random_hrbf()
    with pytest.raises(ValueCheckError, match="F=3"):
        hrbf_evaluate(torch.zeros(2, 4, 3, dtype=torch.float64), hrbf)
    with pytest.raises(ShapeError, match="alpha"):
        hrbf_evaluate(torch.zeros(3, 4, 3, dtype=torch.float64), hrbf._replace(alpha=hrbf.beta))
    with pytest.raises(ShapeError, match="points"):
        hrbf_evaluate(torch.zeros(3, 4, 2, dtype=torch.float64), hrbf)
    with pytest.raises(ShapeError, match="points"):
        hrbf_evaluate([[0.0, 0.0, 0.0]], hrbf)
    single = HRBF(*(t[0] for t in hrbf))
    points = torch.rand(4, 3, dtype=torch.float64)
    value, grad = hrbf_evaluate(points, single)
    assert value.shape == (4,) and grad.shape == (4, 3)
    batched = hrbf_evaluate(points[None], HRBF(*(t[:1] for t in hrbf)))
    assert torch.equal(value, batched[0][0]) and torch.equal(grad, batched[1][0])
    shared = hrbf_evaluate(points[None], hrbf)  # (1, M, 3): the same points for every HRBF
    assert shared[0].shape == (3, 4)
    assert torch.equal(shared[0][0], value) and torch.equal(shared[1][0], grad)
