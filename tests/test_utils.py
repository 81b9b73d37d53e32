"""Internal helpers (torchskin._utils)."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from torchskin._utils import broadcast_shapes

SHAPES = [
    [(), ()],
    [(3,), ()],
    [(2, 1), (1, 4)],
    [(5, 1, 3), (4, 1), (3,)],
    [(0,), (1,)],
    [(2, 0, 1), (7,)],
    [(1, 1), (1,), (6, 1, 1)],
]


@pytest.mark.parametrize("shapes", SHAPES)
def test_broadcast_shapes_equals_torch(shapes) -> None:  # noqa: ANN001
    assert broadcast_shapes(*shapes) == torch.broadcast_shapes(*shapes)


@pytest.mark.parametrize("shapes", [[(2,), (3,)], [(2, 3), (4, 3)], [(0,), (2,)]])
def test_broadcast_shapes_mismatch_raises_like_torch(shapes) -> None:  # noqa: ANN001
    with pytest.raises(RuntimeError):
        torch.broadcast_shapes(*shapes)
    with pytest.raises(RuntimeError, match="cannot be broadcast"):
        broadcast_shapes(*shapes)


def test_first_skinning_call_does_not_import_sympy() -> None:
    """torch.broadcast_shapes imports sympy (0.4-0.7 s) on its first call; ours must not."""
    code = (
        "import sys, torch\n"
        "from torchskin.functional import dual_quaternion_skinning, linear_blend_skinning\n"
        "v, w = torch.zeros(5, 3), torch.full((5, 2), 0.5)\n"
        "t = torch.eye(4).expand(3, 2, 4, 4)\n"
        "linear_blend_skinning(v, w, t); dual_quaternion_skinning(v, w, t)\n"
        "print('sympy' in sys.modules)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "False"
