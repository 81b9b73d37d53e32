"""The SkinnedNormals wrapper layer."""

from __future__ import annotations

import pytest
import torch

from tests.functional.test_normals import bend, grid_mesh, smooth_weights
from torchskin.errors import TorchskinError
from torchskin.functional import normals as fn
from torchskin.functional.weights import dense_to_sparse
from torchskin.nn import (
    DualQuaternionSkinning,
    LinearBlendSkinning,
    LinearDualQuaternionMix,
    SkinnedNormals,
)
from torchskin.testing import assert_close


@pytest.fixture
def mesh() -> dict:
    verts, faces = grid_mesh(7)
    weights = smooth_weights(verts, 3)
    return {"verts": verts, "faces": faces, "weights": weights}


def _surface(mesh: dict) -> fn.SkinnedSurface:
    return fn.skinned_surface(mesh["verts"], mesh["faces"], mesh["weights"])


@pytest.mark.parametrize("kind", ["classic", "correct", "exact", "recomputed"])
@pytest.mark.parametrize("batch", [(), (2, 3)])
def test_lbs_layer_kinds_match_the_functional(mesh: dict, kind: str, batch: tuple) -> None:
    layer = LinearBlendSkinning(mesh["verts"], mesh["weights"])
    wrapped = SkinnedNormals(layer, mesh["faces"], kind=kind)
    transforms = bend(3, 0.6, torch.float64, batch)
    posed, normals = wrapped(transforms)
    assert_close(posed, layer(transforms))
    assert normals.shape == batch + mesh["verts"].shape
    s = _surface(mesh)
    if kind == "classic":
        expected = fn.lbs_classic_normals(s.normals, s.weights, transforms, s.indices)
    elif kind == "recomputed":
        expected = fn.vertex_normals(posed, mesh["faces"], index_map=s.index_map)
    else:  # correct, and exact: the closed form's Jacobian with the edge terms
        expected = fn.lbs_correct_normals(
            mesh["verts"], s.normals, s.weights, s.gradients, transforms, s.indices, s.edge_terms
        )
    atol = 1e-9
    assert_close(normals, expected, atol=atol, rtol=0)


def test_dqs_and_mix_layers(mesh: dict) -> None:
    indices, weights = dense_to_sparse(mesh["weights"], 2)
    weights = weights / weights.sum(-1, keepdim=True)
    transforms = bend(3, 0.6, torch.float64, (2,))
    v, f = mesh["verts"], mesh["faces"]
    s = fn.skinned_surface(v, f, weights, indices)
    dqs = DualQuaternionSkinning(v, weights, indices, pivot="first")
    posed, normals = SkinnedNormals(dqs, f)(transforms)
    assert_close(posed, dqs(transforms))
    args = (v, s.normals, s.weights, s.gradients, transforms, s.indices, "first")
    correct = fn.dqs_correct_normals(*args, edge_terms=s.edge_terms)
    assert_close(normals, correct)
    _, exact = SkinnedNormals(dqs, f, kind="exact")(transforms)
    assert_close(exact, correct)
    mix = torch.linspace(0, 1, v.shape[0], dtype=torch.float64)
    layer = LinearDualQuaternionMix(v, weights, mix, indices)
    posed, classic = SkinnedNormals(layer, f, kind="classic")(transforms)
    assert_close(posed, layer(transforms))
    assert_close(
        classic, fn.blended_classic_normals(s.normals, s.weights, transforms, mix, s.indices)
    )
    _, correct = SkinnedNormals(layer, f, kind="correct")(transforms)
    expected = fn.blended_correct_normals(
        v, s.normals, s.weights, s.gradients, transforms, mix, s.indices, edge_terms=s.edge_terms
    )
    assert_close(correct, expected)
    _, exact = SkinnedNormals(layer, f, kind="exact")(transforms)
    assert_close(exact, expected)


def test_method_names_and_gradients(mesh: dict) -> None:
    transforms = bend(3, 0.4, torch.float64, (2,)).requires_grad_(True)
    wrapped = SkinnedNormals(
        "log-blend", mesh["faces"], mesh["verts"], mesh["weights"], kind="exact"
    )
    posed, normals = wrapped(transforms)
    _, recomputed = SkinnedNormals(
        "log-blend", mesh["faces"], mesh["verts"], mesh["weights"], kind="recomputed"
    )(transforms)
    assert fn.angle_between(normals, recomputed).median() < 5.0  # a coarse 7 x 7 sheet
    normals.sum().backward()
    assert torch.isfinite(transforms.grad).all() and transforms.grad.abs().sum() > 0
    single = SkinnedNormals("dqs", mesh["faces"], mesh["verts"], mesh["weights"])
    assert single(transforms[0])[1].shape == mesh["verts"].shape


def test_buffers_move_with_to(mesh: dict) -> None:
    layer = LinearBlendSkinning(mesh["verts"].float(), mesh["weights"].float())
    wrapped = SkinnedNormals(layer, mesh["faces"]).to(torch.float64)
    assert wrapped.weight_gradients.dtype == torch.float64
    assert wrapped.rest_normals.dtype == torch.float64


def test_errors(mesh: dict) -> None:
    args = (mesh["faces"], mesh["verts"], mesh["weights"])
    with pytest.raises(TorchskinError, match="apply to lbs, dqs and dqs-lbs-mix"):
        SkinnedNormals("log-blend", *args, kind="classic")
    with pytest.raises(TorchskinError, match="unknown normal kind"):
        SkinnedNormals("lbs", *args, kind="smooth")
    with pytest.raises(TorchskinError, match="unknown method"):
        SkinnedNormals("nope", *args)
    with pytest.raises(TorchskinError, match="needs `rest_vertices`"):
        SkinnedNormals("lbs", mesh["faces"])
    with pytest.raises(TorchskinError, match="wraps LinearBlendSkinning"):
        SkinnedNormals(torch.nn.Linear(2, 2), mesh["faces"])
