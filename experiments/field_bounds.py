"""How far the fused loop's field bounds can be trusted: the sampled maxima on a finer lattice.

The fused projection loop skips a field at a vertex while the field's last value there, plus a
Lipschitz bound times the distance moved and a rounding bound, cannot reach the best value
(``torchskin/implicit/bounds.py``). Both bounds are maxima sampled on a 20^3 lattice over each
support capsule's box, times a margin. For each model this script samples them again on a finer
lattice and reports, over the fields, the largest ratio fine / 20^3 next to the margin: a margin
above every ratio leaves room for what even the fine lattice misses.

Models: the bench's two 20-bone tubes (7.2k and 30k vertices) and every shared model with a
skin. Usage: python experiments/field_bounds.py [--quick] [--fine N] [--out-json J].
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _rigs  # noqa: E402

from torchskin.implicit import bounds  # noqa: E402
from torchskin.implicit.methods import prepare  # noqa: E402
from torchskin.io import load  # noqa: E402
from torchskin.nn import ImplicitSkinning  # noqa: E402

SHARED = _rigs.ROOT.parent / "shared" / "data"
MODELS = [
    "RiggedSimple/RiggedSimple.glb",
    "SimpleSkin/SimpleSkin.gltf",
    "RiggedFigure/RiggedFigure.glb",
    "CesiumMan/CesiumMan.glb",
    "Fox/Fox.glb",
    "RobotExpressive/RobotExpressive.glb",
    "MakeHuman/MakeHuman.glb",
]
# A 96^3 lattice over MakeHuman's 119 fields takes over a minute; 64^3 there.
_MANY_FIELDS = 60


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="the small tube only, a 32^3 lattice")
    p.add_argument("--fine", type=int, default=96, help="points per axis of the fine lattice")
    p.add_argument(
        "--out-json",
        default=str(_rigs.ROOT / "experiments" / "results" / "field_bounds.json"),
        help="numbers path",
    )
    return p.parse_args(argv)


def _tube_field(rings: int, segments: int):  # noqa: ANN202 - SkinningField
    """The fields of the bench's tube (experiments/bench.py, _implicit_variants)."""
    rig = _rigs.tube_rig(rings=rings, segments=segments, bones=20, length=4.0, dtype=torch.float32)
    layer = ImplicitSkinning(
        "dqs", rig.verts, torch.as_tensor(rig.faces), rig.weights, None,
        torch.tensor(rig.parents), rig.joints,
    )  # fmt: skip
    return layer.field


def _fields(quick: bool) -> list[tuple[str, object]]:
    out = [("tube 7.2k", _tube_field(201, 36))]
    if quick:
        return out
    out.append(("tube 30k", _tube_field(401, 76)))
    for name in MODELS:
        path = SHARED / name
        if path.exists():
            out.append((Path(name).stem, prepare(load(str(path)))["rig"].field))
    return out


def _sampled(field, lattice: int) -> tuple[torch.Tensor, torch.Tensor]:  # noqa: ANN001
    """The sampled maxima (without the margins) on a ``lattice^3`` lattice."""
    saved = bounds._LATTICE
    bounds._LATTICE = lattice
    try:
        lipschitz, rounding = bounds.field_bounds(field, torch.float32)
        lipschitz = lipschitz / bounds._LIPSCHITZ_MARGIN
        rounding = rounding / bounds._ROUNDING_MARGIN
    finally:
        bounds._LATTICE = saved
    return lipschitz, rounding


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    fine = 32 if args.quick else args.fine
    rows = []
    with torch.no_grad():
        for name, field in _fields(args.quick):
            start = time.perf_counter()
            coarse = _sampled(field, bounds._LATTICE)
            lattice = fine if field.num_fields < _MANY_FIELDS else min(fine, 64)
            finer = _sampled(field, lattice)
            exact = field.grid_index < 0  # gridded fields' Lipschitz bounds are not sampled
            lipschitz = float((finer[0][exact] / coarse[0][exact]).max())
            # fields whose float32 rounding stays at the floor of 64 epsilons have no ratio
            floor = 64 * torch.finfo(torch.float32).eps / bounds._ROUNDING_MARGIN
            above = coarse[1] > floor
            ratios = finer[1][above] / coarse[1][above]
            rounding = float(ratios.max()) if bool(above.any()) else 1.0
            rows.append(
                {
                    "model": name,
                    "fields": field.num_fields,
                    "fine_lattice": lattice,
                    "lipschitz_ratio": lipschitz,
                    "rounding_ratio": rounding,
                    "largest_float32_error": float(coarse[1].max() / 2),
                    "seconds": time.perf_counter() - start,
                }
            )
            r = rows[-1]
            print(
                f"{name}: {r['fields']} fields, {lattice}^3 against {bounds._LATTICE}^3: "
                f"Lipschitz x{r['lipschitz_ratio']:.3f} (margin {bounds._LIPSCHITZ_MARGIN}), "
                f"rounding x{r['rounding_ratio']:.3f} (margin {bounds._ROUNDING_MARGIN}); "
                f"largest float32 error {r['largest_float32_error']:.2e}",
                flush=True,
            )
    payload = {
        "lattice": bounds._LATTICE,
        "lipschitz_margin": bounds._LIPSCHITZ_MARGIN,
        "rounding_margin": bounds._ROUNDING_MARGIN,
        "rows": rows,
        "meta": _rigs.metadata("field_bounds", args, torch.float64),
    }
    _rigs.write_json(Path(args.out_json), payload)
    return payload


if __name__ == "__main__":
    main()
