"""Pose chunks under a memory budget (torchskin._chunks) on the PyTorch paths."""

from __future__ import annotations

import pytest
import torch

from torchskin import _chunks, _kernels
from torchskin.functional.dqs import dual_quaternion_skinning
from torchskin.functional.lbs import linear_blend_skinning
from torchskin.testing import assert_close, random_rigid, random_weights


@pytest.fixture
def rig():  # noqa: ANN201
    g = torch.Generator().manual_seed(3)
    verts = torch.randn(40, 3, dtype=torch.float64, generator=g)
    indices, weights = random_weights(40, 6, 3, generator=g, dtype=torch.float64)
    dense = torch.zeros(40, 6, dtype=torch.float64).scatter_add_(1, indices, weights)
    transforms = random_rigid(14, 6, dtype=torch.float64, generator=g).reshape(2, 7, 6, 4, 4)
    return verts, weights, indices, dense, transforms


def _skin_all(rig):  # noqa: ANN001, ANN202
    verts, weights, indices, dense, transforms = rig
    with _kernels.use_kernels(False):
        return [
            linear_blend_skinning(verts, weights, transforms, indices),
            linear_blend_skinning(verts, dense, transforms),
            dual_quaternion_skinning(verts, weights, transforms, indices),
            dual_quaternion_skinning(verts, weights, transforms, indices, pivot="running"),
        ]


def test_chunked_paths_equal_one_call(rig, monkeypatch) -> None:  # noqa: ANN001
    whole = _skin_all(rig)
    calls = []
    original = _chunks.pose_step
    monkeypatch.setattr(_chunks, "ELEMENT_BUDGET", 1)  # one pose per chunk
    monkeypatch.setattr(_chunks, "pose_step", lambda *a, **k: calls.append(1) or original(*a, **k))
    chunked = _skin_all(rig)
    assert calls  # the chunked route ran
    for a, b in zip(whole, chunked, strict=True):
        assert a.shape == b.shape == (2, 7, 40, 3)
        assert_close(a, b)


def test_chunked_gradients_equal_one_call(rig, monkeypatch) -> None:  # noqa: ANN001
    verts, weights, indices, _, transforms = rig

    def grads() -> list[torch.Tensor]:
        t = transforms.clone().requires_grad_()
        w = weights.clone().requires_grad_()
        with _kernels.use_kernels(False):
            out = dual_quaternion_skinning(verts, w, t, indices)
            out = out + linear_blend_skinning(verts, w, t, indices)
        (out * torch.linspace(0, 1, out.numel(), dtype=out.dtype).view(out.shape)).sum().backward()
        return [t.grad, w.grad]

    whole = grads()
    monkeypatch.setattr(_chunks, "ELEMENT_BUDGET", 1)
    for a, b in zip(whole, grads(), strict=True):
        assert_close(a, b)


def test_small_batches_run_in_one_call() -> None:
    transforms = torch.eye(4).expand(3, 2, 4, 4)
    assert _chunks.run_in_pose_chunks(lambda t: t, transforms, per_pose=10) is None
    assert _chunks.pose_step(10, budget=35) == 3 and _chunks.pose_step(10**9) == 1
