"""Reused memory for the fused kernels' large outputs.

A fresh output of the size of a batch of poses (100k vertices x 128 poses: 150 MB) is mapped
afresh by the C allocator (glibc maps every block over 32 MB on its own and unmaps it on free),
so each call pays a page fault per 4 kB on first touch: on this project's VMs as much as the
skinning itself, or 3.5x it (LBS at 100k x 128: 103 Mvp/s fresh against 369 into a reused
buffer). Like PyTorch's CUDA caching allocator, this module keeps the blocks of freed outputs
and hands them out again:

- Only outputs of at least :data:`MIN_BYTES` (below, the C allocator reuses freed blocks).
- A block is reused only when no tensor uses it any more (its reference count, which every
  tensor, view or storage over it raises), for an output of exactly its size.
- The cached blocks hold at most :func:`limit` bytes in all (default 1 GiB, environment
  ``TORCHSKIN_OUTPUT_CACHE_MB``; 0 turns the cache off). Blocks beyond it are not kept.
- :func:`clear` releases the idle blocks.

The outputs are ordinary CPU tensors over an anonymous memory map, except that their storage
cannot be resized in place (``resize_`` raises).
"""

from __future__ import annotations

import math
import mmap
import os
import sys
import threading
import warnings

import torch

__all__ = ["MIN_BYTES", "empty", "clear", "limit", "set_limit", "cached_bytes"]

MIN_BYTES = 32 << 20
_LOCK = threading.Lock()
_BLOCKS: list[mmap.mmap] = []
_LIMIT = [max(0, int(os.environ.get("TORCHSKIN_OUTPUT_CACHE_MB", "1024"))) << 20]


def limit() -> int:
    """The most bytes the cached blocks may hold."""
    return _LIMIT[0]


def set_limit(nbytes: int) -> None:
    """Set :func:`limit` (0: no cache); idle blocks beyond it are released."""
    if nbytes < 0:
        raise ValueError(f"the output cache limit must be >= 0 bytes, got {nbytes}")
    with _LOCK:
        _LIMIT[0] = int(nbytes)
        _release_idle(keep=_LIMIT[0])


def cached_bytes() -> int:
    """Bytes held by the cached blocks, in use or idle."""
    with _LOCK:
        return sum(len(block) for block in _BLOCKS)


def clear() -> None:
    """Release every idle cached block (blocks still under a tensor stay until it is freed)."""
    with _LOCK:
        _release_idle(keep=0)


def _idle(index: int) -> bool:
    """Whether no tensor uses block ``index``: then only the cache's list, the local name and
    sys.getrefcount's argument refer to it (a tensor, view or storage over it adds one)."""
    block = _BLOCKS[index]
    return sys.getrefcount(block) <= 3


def _release_idle(keep: int) -> None:
    """Drop idle blocks, oldest first, until the cache holds at most ``keep`` bytes."""
    total = sum(len(block) for block in _BLOCKS)
    index = 0
    while index < len(_BLOCKS) and total > keep:
        if _idle(index):
            block = _BLOCKS.pop(index)
            total -= len(block)
            block.close()
        else:
            index += 1


def _tensor(block: mmap.mmap, shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    with warnings.catch_warnings():  # a writable map: torch's non-writable warning never applies
        warnings.simplefilter("ignore")
        flat = torch.frombuffer(block, dtype=dtype, count=math.prod(shape))
    return flat.view(shape)


def empty(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor | None:
    """An uninitialised CPU tensor for an output the caller overwrites in full, on a reused
    block where one is idle; None where the cache does not apply (small outputs, a limit below
    the size): then allocate as usual."""
    size = math.prod(shape) * dtype.itemsize
    if size < MIN_BYTES or size > _LIMIT[0]:
        return None
    with _LOCK:
        for index in range(len(_BLOCKS)):
            if len(_BLOCKS[index]) == size and _idle(index):
                _BLOCKS.append(_BLOCKS.pop(index))  # most recently used last
                return _tensor(_BLOCKS[-1], shape, dtype)
        _release_idle(keep=_LIMIT[0] - size)
        if sum(len(block) for block in _BLOCKS) + size > _LIMIT[0]:
            return None  # the blocks in use fill the cache
        block = mmap.mmap(-1, size, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
        _BLOCKS.append(block)
        return _tensor(block, shape, dtype)
