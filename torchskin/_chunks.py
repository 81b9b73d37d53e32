"""Pose chunks under a memory budget: the PyTorch paths' intermediates stay bounded.

The fused kernels write their output and nothing else; the PyTorch paths form per-vertex-pose
intermediates (DQS: about 25 floats per vertex and pose with 4 influences, eight times its
output). Large batches are therefore run in chunks of poses whose intermediates hold at most
:data:`ELEMENT_BUDGET` elements, each chunk written into one preallocated output (so no
concatenated copy either); autograd flows through the chunks as through one call.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = ["ELEMENT_BUDGET", "pose_step", "run_in_pose_chunks"]

# Elements the intermediates of one chunk may hold: 32 MiB of float32.
ELEMENT_BUDGET = 1 << 23


def pose_step(per_pose: int, budget: int | None = None) -> int:
    """Poses per chunk when one pose's intermediates hold ``per_pose`` elements (at least 1);
    ``budget`` defaults to :data:`ELEMENT_BUDGET`."""
    return max(1, (ELEMENT_BUDGET if budget is None else budget) // max(1, per_pose))


def run_in_pose_chunks(
    fn: Callable[[torch.Tensor], torch.Tensor], transforms: torch.Tensor, per_pose: int
) -> torch.Tensor | None:
    """``fn`` over chunks of the flattened poses of ``transforms (..., J, 4, 4)``, or None when
    one chunk holds them all (the caller then runs ``fn`` itself, unchanged).

    ``fn((b, J, 4, 4)) -> (b, ...)``; the result is ``(..., *fn's trailing shape)``.
    """
    flat = transforms.reshape((-1,) + transforms.shape[-3:])
    step = pose_step(per_pose)
    if flat.shape[0] <= step:
        return None
    first = fn(flat[:step])
    out = first.new_empty((flat.shape[0],) + first.shape[1:])
    out[:step] = first
    for start in range(step, flat.shape[0], step):
        out[start : start + step] = fn(flat[start : start + step])
    return out.reshape(transforms.shape[:-3] + first.shape[1:])
