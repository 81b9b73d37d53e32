"""The fused kernels' cache of large output blocks (torchskin/_kernels/output_cache.py)."""

from __future__ import annotations

import pytest
import torch

import torchskin
from torchskin import _kernels
from torchskin._kernels import output_cache
from torchskin.nn import LinearBlendSkinning

SHAPE = (4, output_cache.MIN_BYTES // (4 * 3 * 4) + 1, 3)  # float32, just over MIN_BYTES
BYTES = 4 * SHAPE[1] * 3 * 4


@pytest.fixture(autouse=True)
def _empty_cache():
    previous = output_cache.limit()
    output_cache.set_limit(1 << 30)
    output_cache.clear()
    yield
    output_cache.clear()
    output_cache.set_limit(previous)


def test_a_freed_output_block_is_reused_and_a_live_one_never() -> None:
    first = output_cache.empty(SHAPE, torch.float32)
    assert first is not None and first.shape == SHAPE and first.dtype == torch.float32
    first.fill_(7)
    address = first.data_ptr()
    second = output_cache.empty(SHAPE, torch.float32)  # first is alive: a new block
    assert second.data_ptr() != address
    view = first[1:]
    del first
    third = output_cache.empty(SHAPE, torch.float32)  # a view still holds it
    assert third.data_ptr() not in (address, second.data_ptr())
    third.fill_(1)
    assert bool((view == 7).all())
    del view
    again = output_cache.empty(SHAPE, torch.float32)
    assert again.data_ptr() == address  # idle now: reused
    assert output_cache.cached_bytes() == 3 * BYTES


def test_small_outputs_other_sizes_and_a_zero_limit_are_not_cached() -> None:
    assert output_cache.empty((1, 1000, 3), torch.float32) is None
    block = output_cache.empty(SHAPE, torch.float32)
    address = block.data_ptr()
    del block
    other = output_cache.empty((SHAPE[0] + 1, SHAPE[1], 3), torch.float32)
    assert other.data_ptr() != address  # exact sizes only
    del other
    output_cache.set_limit(0)  # releases the idle blocks
    assert output_cache.cached_bytes() == 0
    assert output_cache.empty(SHAPE, torch.float32) is None
    with pytest.raises(ValueError, match="must be >= 0"):
        output_cache.set_limit(-1)


def test_the_limit_bounds_the_blocks_kept() -> None:
    output_cache.set_limit(2 * BYTES)
    held = [output_cache.empty(SHAPE, torch.float32) for _ in range(2)]
    assert output_cache.empty(SHAPE, torch.float32) is None  # the blocks in use fill it
    del held
    assert output_cache.empty(SHAPE, torch.float32) is not None
    output_cache.clear()
    assert output_cache.cached_bytes() == 0


@pytest.mark.skipif(not _kernels.available(torch.zeros(1)), reason="no C compiler")
def test_layer_outputs_on_reused_blocks_are_exact() -> None:
    """Repeated calls whose outputs are freed reuse one block, and every result is the same as
    with the cache off (the kernel overwrites the stale block in full)."""
    g = torch.Generator().manual_seed(0)
    poses, count = SHAPE[0] * 2, SHAPE[1] // 2 + 1  # an output over MIN_BYTES
    rest = torch.randn(count, 3, generator=g)
    weights = torch.rand(count, 2, generator=g)
    layer = LinearBlendSkinning(rest, weights / weights.sum(-1, keepdim=True))
    transforms = torch.eye(4).repeat(poses, 2, 1, 1)
    transforms[..., :3, 3] = torch.randn(poses, 2, 3, generator=g)
    output_cache.set_limit(0)
    expected = layer(transforms)
    output_cache.set_limit(1 << 30)
    addresses = set()
    for shift in (0.0, 1.0, 2.0):
        moved = transforms.clone()
        moved[..., :3, 3] += shift
        out = layer(moved)
        addresses.add(out.data_ptr())
        torch.testing.assert_close(out, expected + shift, rtol=0, atol=1e-5)
        del out
    assert len(addresses) == 1
    assert output_cache.cached_bytes() == poses * count * 3 * 4  # served by the cache


def test_public_names() -> None:
    assert torchskin.set_output_cache_limit is output_cache.set_limit
    assert torchskin.clear_output_cache is output_cache.clear
