"""The performance suite of issue 8: peers and our paths, in one process, one table.

Sections (float32, CPU, ``--threads`` torch threads, OpenBLAS pinned to 1 thread):

- ``bandwidth``: a STREAM-like copy of 256 MiB, measured in this run (the output-write bound);
- ``lbs``: SMPL size (6890 x 24) and 100k x 64, 4 influences, B = 1, 16, 128: smplx's skinning
  step, libigl's ``lbs_matrix`` as scipy CSR and torch CSR (the best peer of
  shared/notes/performance.md), our layer (fused kernel; fresh output, and ``out=`` a reused
  buffer) and our PyTorch path (kernels off);
- ``dqs``: our DQS layer (fused kernel) and its PyTorch path, with the DQS/LBS time ratio;
- ``backward``: gradients for transforms and weights through our LBS (learnable weights off:
  the weights are a leaf tensor), fused and PyTorch, as a ratio to the forward;
- ``fk``: forward kinematics of 1024 poses of the 24-joint SMPL tree, ours against smplx's
  ``batch_rigid_transform`` (when smplx is installed);
- ``hrbf``: HRBF value + gradient (float32) at the sizes of shared/notes/performance.md, the
  fused kernel against the eager matrix form, in G (point, centre) pairs/s;
- ``implicit``: implicit skinning of a 20-bone tube at about 7k and 30k vertices, bent at every
  joint: field fit time, then LBS, DQS and implicit (from DQS) per frame in one run, with the
  fields baked into grids and with full Newton steps (``step=1``) as variants;
- ``memory``: the peak resident growth of one forward at 100k x 64, B = 64, beyond its output,
  for our paths and the smplx-style per-influence peer, each in a fresh process.

Timing: every variant of one configuration round-robin (``experiments/_bench.py``), warm-up,
medians; each variant is first checked against a float64 reference. Mvp/s = 1e6 vertex-poses per
second. ``--json`` writes everything (default ``experiments/results/bench.json``).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time

import numpy as np
import torch

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, _HERE)
sys.path.append(os.path.dirname(_HERE))
from _bench import machine_info, pin_threads, round_robin  # noqa: E402
from bench_lbs import igl_stack, make_rig, reference, smplx_style  # noqa: E402

from torchskin import _kernels  # noqa: E402
from torchskin.functional import forward_kinematics  # noqa: E402
from torchskin.nn import DualQuaternionSkinning, LinearBlendSkinning  # noqa: E402
from torchskin.testing import random_rigid  # noqa: E402

try:
    import igl
    import scipy.sparse
except ImportError:  # pragma: no cover - optional peer
    igl = None
try:
    from smplx.lbs import batch_rigid_transform
except ImportError:  # pragma: no cover - optional peer
    batch_rigid_transform = None

SIZES = {"smpl": (6890, 24), "large": (100_000, 64)}
SMPL_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sections", default="bandwidth,lbs,dqs,backward,fk,hrbf,implicit,memory")
    p.add_argument("--sizes", default="smpl,large")
    p.add_argument("--poses", default="1,16,128")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--min-sample", type=float, default=0.05)
    p.add_argument("--quick", action="store_true", help="small sizes, few rounds (a smoke run)")
    p.add_argument("--json", default=os.path.join(_HERE, "results", "bench.json"))
    args = p.parse_args(argv)
    args.sections = [s for s in args.sections.split(",") if s]
    args.sizes = [s for s in args.sizes.split(",") if s]
    args.poses = [int(b) for b in args.poses.split(",") if b]
    if args.quick:
        SIZES.update(smpl=(689, 24), large=(5000, 64))
        args.rounds, args.min_sample = 2, 0.005
    return args


def _median_table(fns: dict, args: argparse.Namespace) -> dict[str, float]:
    samples = round_robin(fns, args.rounds, args.min_sample)
    return {name: s.median for name, s in samples.items()}


def _torch_path(fn):  # noqa: ANN001, ANN202
    def run():  # noqa: ANN202
        with _kernels.use_kernels(False):
            return fn()

    return run


def bandwidth(args: argparse.Namespace) -> dict:
    count = (8 << 20) if args.quick else (64 << 20)  # floats: 32 or 256 MiB
    a = torch.ones(count)
    b = torch.empty(count)
    seconds = _median_table({"copy": lambda: b.copy_(a)}, args)["copy"]
    gbs = 2 * a.numel() * 4 / seconds / 1e9
    print(
        f"\n## bandwidth: copy {gbs:.1f} GB/s (read + write); output-write bound "
        f"{gbs / 2 / 12 * 1e3:.0f} Mvp/s at 12 B/vp"
    )
    return {"copy_gbs": gbs, "write_bound_mvps": gbs / 2 / 12 * 1e3}


def _check(name: str, out: torch.Tensor, ref: torch.Tensor) -> float:
    out = torch.as_tensor(out).double()
    err = float((out - ref).abs().max())
    scale = float(ref.abs().max())
    if not err <= 1e-4 * max(scale, 1.0):
        raise AssertionError(f"{name}: max error {err:.3g} against the float64 reference")
    return err


def _variants(rig: dict, sections: set[str]) -> dict:
    """The timed closures of one LBS/DQS configuration."""
    verts, w, idx, dense, T = (rig[k] for k in ("verts", "weights", "indices", "dense", "T"))
    layer = LinearBlendSkinning(verts, w, idx)
    buffer = torch.empty(T.shape[0], verts.shape[0], 3)  # reused output: no page faults
    fns: dict = {
        "ours_lbs": lambda: layer(T),
        "ours_lbs_out": lambda: layer(T, out=buffer),
        "ours_lbs_torch": _torch_path(lambda: layer(T)),
    }
    fns["smplx_style"] = lambda: smplx_style(verts, dense, T)
    if igl is not None:
        m64 = igl.lbs_matrix(verts.double().numpy(), dense.double().numpy())
        m32 = np.ascontiguousarray(m64, np.float32)
        m_scipy = scipy.sparse.csr_matrix(m32)
        m_torch = torch.from_numpy(m32).to_sparse_csr()
        fns["igl_torch_csr"] = lambda: m_torch @ igl_stack(T)
        fns["igl_scipy_csr"] = lambda: m_scipy @ igl_stack(T).numpy()
    if "dqs" in sections:
        dqs = DualQuaternionSkinning(verts, w, idx)
        fns["ours_dqs"] = lambda: dqs(T)
        fns["ours_dqs_torch"] = _torch_path(lambda: dqs(T))
    return fns


def lbs_and_dqs(args: argparse.Namespace, sections: set[str]) -> list[dict]:
    rows = []
    for size in args.sizes:
        count, joints = SIZES[size]
        for poses in args.poses:
            rig = make_rig(count, joints, poses, 4, seed=poses + joints)
            fns = _variants(rig, sections)
            ref = reference(rig)
            for name, fn in fns.items():
                if name.startswith("ours_dqs"):
                    continue  # checked against its own PyTorch path below
                out = fn()
                if name.startswith("igl"):
                    out = torch.as_tensor(out).view(count, poses, 3).transpose(0, 1)
                _check(name, out, ref)
            if "dqs" in sections:
                _check("ours_dqs", fns["ours_dqs"](), fns["ours_dqs_torch"]().double())
            with torch.no_grad():
                medians = _median_table(fns, args)
            vp = count * poses
            peers = {n: t for n, t in medians.items() if n.startswith(("igl", "smplx"))}
            best_peer = min(peers, key=peers.get) if peers else None
            row = {"size": size, "V": count, "J": joints, "B": poses, "median_s": medians}
            row["mvps"] = {n: vp / t / 1e6 for n, t in medians.items()}
            if best_peer:
                row["best_peer"] = best_peer
                row["lbs_vs_best_peer"] = peers[best_peer] / medians["ours_lbs"]
                row["lbs_out_vs_best_peer"] = peers[best_peer] / medians["ours_lbs_out"]
            if "ours_dqs" in medians:
                row["dqs_over_lbs"] = medians["ours_dqs"] / medians["ours_lbs"]
            rows.append(row)
            text = ", ".join(f"{n} {v:.0f}" for n, v in row["mvps"].items())
            print(f"{size} B={poses}: Mvp/s {text}")
            if best_peer:
                print(
                    f"    best peer {best_peer}: ours_lbs {row['lbs_vs_best_peer']:.2f}x as fast "
                    f"(into a reused buffer {row['lbs_out_vs_best_peer']:.2f}x); "
                    f"one call {medians['ours_lbs'] * 1e6:.0f} us"
                )
            if "dqs_over_lbs" in row:
                print(f"    DQS / LBS time: {row['dqs_over_lbs']:.2f}")
    return rows


# DQS through the PyTorch path with gradients costs about 0.5 s at SMPL x 128 (and minutes at
# 100k x 128): it is timed up to this many vertex-poses.
_DQS_TORCH_BACKWARD_MAX = 6890 * 128


def _backward_variants(rig: dict) -> dict:
    """The functional's forward, and forward + backward for the weights and transforms, fused
    and PyTorch (the layer's forward, which skips the per-call input checks, for reference);
    the same for DQS."""
    from torchskin.functional import dual_quaternion_skinning, linear_blend_skinning

    verts, idx = rig["verts"], rig["indices"]
    weights = rig["weights"].clone().requires_grad_()
    T = rig["T"].clone().requires_grad_()
    layer = LinearBlendSkinning(verts, rig["weights"], idx)
    upstream = torch.randn(T.shape[0], verts.shape[0], 3)

    def step():  # noqa: ANN202
        out = linear_blend_skinning(verts, weights, T, idx)
        return torch.autograd.grad(out, (weights, T), upstream)

    def forward():  # noqa: ANN202 - the same call without gradients
        return linear_blend_skinning(verts, weights.detach(), T.detach(), idx)

    def dqs_step():  # noqa: ANN202
        out = dual_quaternion_skinning(verts, weights, T, idx)
        return torch.autograd.grad(out, (weights, T), upstream)

    def dqs_forward():  # noqa: ANN202
        return dual_quaternion_skinning(verts, weights.detach(), T.detach(), idx)

    fns = {
        "forward": forward,
        "forward_backward": step,
        "forward_backward_torch": _torch_path(step),
        "forward_torch": _torch_path(forward),
        "layer_forward": lambda: layer(T.detach()),
        "dqs_forward": dqs_forward,
        "dqs_forward_backward": dqs_step,
    }
    if verts.shape[0] * T.shape[0] <= _DQS_TORCH_BACKWARD_MAX:
        fns["dqs_forward_backward_torch"] = _torch_path(dqs_step)
        fns["dqs_forward_torch"] = _torch_path(dqs_forward)
    return fns


def backward(args: argparse.Namespace) -> list[dict]:
    rows = []
    for size in args.sizes:
        count, joints = SIZES[size]
        for poses in args.poses:
            fns = _backward_variants(make_rig(count, joints, poses, 4, seed=poses))
            medians = _median_table(fns, args)
            row = {"size": size, "B": poses, "median_s": medians}
            row["backward_over_forward"] = (
                medians["forward_backward"] - medians["forward"]
            ) / medians["forward"]
            row["backward_over_forward_torch"] = (
                medians["forward_backward_torch"] - medians["forward_torch"]
            ) / medians["forward_torch"]
            row["dqs_backward_over_forward"] = (
                medians["dqs_forward_backward"] - medians["dqs_forward"]
            ) / medians["dqs_forward"]
            text = ""
            if "dqs_forward_backward_torch" in medians:
                row["dqs_backward_over_forward_torch"] = (
                    medians["dqs_forward_backward_torch"] - medians["dqs_forward_torch"]
                ) / medians["dqs_forward_torch"]
                text = (
                    f", {row['dqs_backward_over_forward_torch']:.2f} (PyTorch path); fwd+bwd "
                    f"{medians['dqs_forward_backward'] * 1e3:.2f} ms vs "
                    f"{medians['dqs_forward_backward_torch'] * 1e3:.2f} ms"
                )
            rows.append(row)
            print(
                f"backward {size} B={poses}: backward/forward {row['backward_over_forward']:.2f} "
                f"(fused), {row['backward_over_forward_torch']:.2f} (PyTorch path); "
                f"fwd+bwd {medians['forward_backward'] * 1e3:.2f} ms vs "
                f"{medians['forward_backward_torch'] * 1e3:.2f} ms\n"
                f"  DQS: backward/forward {row['dqs_backward_over_forward']:.2f} (fused){text}"
            )
    return rows


def fk(args: argparse.Namespace) -> dict:
    poses = 64 if args.quick else 1024
    parents = torch.tensor(SMPL_PARENTS)
    g = torch.Generator().manual_seed(0)
    local = random_rigid(poses, 24, generator=g)
    fns = {"ours_fk": lambda: forward_kinematics(local, parents)}
    if batch_rigid_transform is not None:
        rot = local[..., :3, :3].contiguous()
        rest_joints = torch.randn(poses, 24, 3, generator=g)
        fns["smplx_batch_rigid_transform"] = lambda: batch_rigid_transform(
            rot, rest_joints, parents
        )
    medians = _median_table(fns, args)
    row = {"poses": poses, "median_s": medians}
    text = f"fk {poses} poses x 24 joints: ours {medians['ours_fk'] * 1e3:.3f} ms"
    if "smplx_batch_rigid_transform" in medians:
        row["speedup_vs_smplx"] = medians["smplx_batch_rigid_transform"] / medians["ours_fk"]
        text += (
            f", smplx {medians['smplx_batch_rigid_transform'] * 1e3:.3f} ms "
            f"({row['speedup_vs_smplx']:.1f}x)"
        )
    print(text)
    return row


_GRID_RESOLUTION = 32


def _implicit_variants(rings: int, segments: int, bones: int) -> tuple[dict, dict]:
    """LBS, DQS and implicit closures for one bent tube, and the fit time."""
    from _rigs import skinning_transforms, tube_rig

    from torchskin.implicit.projection import CONTACT
    from torchskin.nn import ImplicitSkinning

    rig = tube_rig(rings=rings, segments=segments, bones=bones, length=4.0, dtype=torch.float32)
    weights = rig.weights
    g = torch.Generator().manual_seed(1)
    bend = torch.zeros(1, bones, 3)
    bend[0, 1:, 2] = 0.35 + 0.1 * torch.rand(bones - 1, generator=g)  # each joint bent ~22 deg
    transforms = skinning_transforms(rig, bend.double()).float()
    start = time.perf_counter()
    layer = ImplicitSkinning(
        "dqs", rig.verts, torch.as_tensor(rig.faces), weights, None,
        torch.tensor(rig.parents), rig.joints,
    )  # fmt: skip
    fit_s = time.perf_counter() - start
    # The same fields baked into 32^3 grids of [h, grad h] (the research code bakes 64^3
    # textures; here 64^3 grids miss the 2 MB L2 and are slower than the exact HRBFs).
    field = copy.deepcopy(layer.field)
    start = time.perf_counter()
    field.build_grids(_GRID_RESOLUTION)
    grid_s = time.perf_counter() - start
    gridded = ImplicitSkinning(
        "dqs", rig.verts, torch.as_tensor(rig.faces), weights, None,
        torch.tensor(rig.parents), rig.joints, field=field,
    )  # fmt: skip
    # Full Newton steps (sigma = 1) instead of the notes' damped 0.35: the same fields, about
    # 4 iterations instead of 17-20; a different schedule, so slightly different vertices.
    newton = ImplicitSkinning(
        "dqs", rig.verts, torch.as_tensor(rig.faces), weights, None,
        torch.tensor(rig.parents), rig.joints, field=layer.field, step=1.0,
    )  # fmt: skip
    with torch.no_grad():
        exact, exact_result = layer.project(transforms)
        offset = (gridded(transforms) - exact).norm(dim=-1)
        newton_vertices, newton_result = newton.project(transforms)
        newton_offset = (newton_vertices - exact).norm(dim=-1)
    lbs = LinearBlendSkinning(rig.verts, weights)
    dqs = DualQuaternionSkinning(rig.verts, weights)
    fns = {
        "lbs": lambda: lbs(transforms),
        "dqs": lambda: dqs(transforms),
        "implicit": lambda: layer(transforms),
        f"implicit_grid{_GRID_RESOLUTION}": lambda: gridded(transforms),
        "implicit_newton": lambda: newton(transforms),
    }
    row = {
        "vertices": rig.verts.shape[0],
        "bones": bones,
        "fit_s": fit_s,
        "grid_resolution": _GRID_RESOLUTION,
        "grid_build_s": grid_s,
        # grid against exact result, per vertex, in tube radii (0.2)
        "grid_offset_mean_radii": float(offset.mean()) / 0.2,
        "grid_offset_max_radii": float(offset.max()) / 0.2,
        "iterations": exact_result.iterations,
        "contacts": int((exact_result.status == CONTACT).sum()),
        "newton_iterations": newton_result.iterations,
        "newton_contacts": int((newton_result.status == CONTACT).sum()),
        "newton_offset_mean_radii": float(newton_offset.mean()) / 0.2,
        "newton_offset_max_radii": float(newton_offset.max()) / 0.2,
    }
    return fns, row


def _implicit_character(path: str) -> tuple[dict, dict]:
    """Implicit skinning (from DQS) of a shared model at the middle of its first clip."""
    from torchskin.functional.dqs import dual_quaternion_skinning
    from torchskin.implicit.methods import implicit_skinning, prepare
    from torchskin.io import load

    character = load(path)
    start = time.perf_counter()
    rig = prepare(character)["rig"]  # fitted once, then read from the torchskin cache
    fit_s = time.perf_counter() - start
    clip = character.clips[0]
    transforms = character.skinning_transforms(clip, torch.tensor([clip.duration / 2])).float()
    rest, weights = character.rest_vertices.float(), character.joint_weights.float()
    indices = character.joint_indices

    def frame():  # noqa: ANN202
        base = dual_quaternion_skinning(rest, weights, transforms, indices)
        return implicit_skinning(rig, base, transforms)

    row = {
        "model": os.path.basename(path),
        "vertices": int(rest.shape[0]),
        "fields": int(rig.field.num_fields),
        "fit_or_cache_s": fit_s,
        "iterations": int(frame()[1].iterations),
    }
    return {"implicit": frame}, row


_IMPLICIT_MODEL = os.path.join(os.path.dirname(_HERE), "..", "shared", "data", "MakeHuman",
                               "MakeHuman.glb")  # fmt: skip


def implicit(args: argparse.Namespace) -> list[dict]:
    sizes = [(21, 16, 20)] if args.quick else [(201, 36, 20), (401, 76, 20)]
    rows = []
    if not args.quick and os.path.exists(_IMPLICIT_MODEL):
        fns, row = _implicit_character(_IMPLICIT_MODEL)
        with torch.no_grad():
            medians = round_robin(fns, args.rounds, args.min_sample)
        row["median_s"] = {name: s.median for name, s in medians.items()}
        rows.append(row)
        print(
            f"implicit {row['model']} ({row['vertices']} vertices, {row['fields']} fields, "
            f"mid-clip, {row['iterations']} iterations): "
            f"{row['median_s']['implicit'] * 1e3:.1f} ms per frame"
        )
    for rings, segments, bones in sizes:
        fns, row = _implicit_variants(rings, segments, bones)
        with torch.no_grad():
            medians = round_robin(fns, args.rounds, args.min_sample)
        row["median_s"] = {name: s.median for name, s in medians.items()}
        rows.append(row)
        ms = {name: f"{t * 1e3:.1f} ms" for name, t in row["median_s"].items()}
        print(
            f"implicit tube {row['vertices']} vertices, {bones} bones: fit {row['fit_s']:.2f} s "
            f"(+ {row['grid_build_s']:.2f} s for {row['grid_resolution']}^3 grids, which move "
            f"vertices by {row['grid_offset_mean_radii']:.4f} radii on average, "
            f"{row['grid_offset_max_radii']:.3f} at most); {row['iterations']} iterations, "
            f"{row['contacts']} contacts; newton (step 1): {row['newton_iterations']} "
            f"iterations, {row['newton_contacts']} contacts, vertices moved by "
            f"{row['newton_offset_mean_radii']:.4f} radii on average, "
            f"{row['newton_offset_max_radii']:.3f} at most; per frame {ms}"
        )
    return rows


# HRBF sizes of shared/notes/performance.md section 6: (centres, query points).
_HRBF_SIZES = ((100, 6890), (500, 6890), (500, 30000), (2000, 30000))


def hrbf(args: argparse.Namespace) -> list[dict]:
    """HRBF value + gradient (float32): the fused kernel and the eager matrix form, G pairs/s."""
    from torchskin.implicit import HRBF, hrbf_evaluate

    rows = []
    sizes = ((100, 689), (500, 3000)) if args.quick else _HRBF_SIZES
    for centres, count in sizes:
        g = torch.Generator().manual_seed(centres)
        hrbf_ = HRBF(
            torch.rand(centres, 3, generator=g),
            torch.randn(centres, generator=g),
            torch.randn(centres, 3, generator=g),
            torch.randn(4, generator=g),
        )
        points = torch.rand(count, 3, generator=g) * 1.2 - 0.1
        fns = {
            "ours_kernel": lambda p=points, h=hrbf_: hrbf_evaluate(p, h),
            "ours_torch": _torch_path(lambda p=points, h=hrbf_: hrbf_evaluate(p, h)),
        }
        with torch.no_grad():
            value = fns["ours_kernel"]()[0].double()
            ref = hrbf_evaluate(points.double(), HRBF(*(t.double() for t in hrbf_)))[0]
            error = float((value - ref).abs().max() / ref.abs().max())
            medians = _median_table(fns, args)
        pairs = centres * count
        row = {"centres": centres, "points": count, "median_s": medians, "max_rel_error": error}
        row["gpairs"] = {n: pairs / t / 1e9 for n, t in medians.items()}
        rows.append(row)
        text = ", ".join(f"{n} {v:.2f}" for n, v in row["gpairs"].items())
        print(f"HRBF {centres} centres x {count} points: G pairs/s {text} (rel. error {error:.1e})")
    return rows


# Variants of the memory section: the layers' paths and the smplx-style per-influence peer.
_MEMORY_VARIANTS = ("ours_lbs", "ours_lbs_torch", "ours_dqs", "ours_dqs_torch", "smplx_style")


def _status_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


def _memory_child(variant: str, count: int, joints: int, poses: int) -> dict:
    """Peak resident growth of one forward call in this (fresh) process, in bytes: the
    high-water mark is reset just before the call (Linux ``clear_refs`` 5), so setup does not
    mask it."""
    rig = make_rig(count, joints, poses, 4, seed=poses + joints)
    verts, w, idx, dense, T = (rig[k] for k in ("verts", "weights", "indices", "dense", "T"))
    lbs, dqs = LinearBlendSkinning(verts, w, idx), DualQuaternionSkinning(verts, w, idx)
    fns = {
        "ours_lbs": lambda: lbs(T),
        "ours_lbs_torch": _torch_path(lambda: lbs(T)),
        "ours_dqs": lambda: dqs(T),
        "ours_dqs_torch": _torch_path(lambda: dqs(T)),
        "smplx_style": lambda: smplx_style(verts, dense, T),
    }
    small = make_rig(64, joints, 2, 4, seed=0)  # warm up the code paths on a tiny rig
    LinearBlendSkinning(small["verts"], small["weights"], small["indices"])(small["T"])
    with torch.no_grad():
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # reset the peak resident size to the current one
        before = _status_kib("VmRSS") * 1024
        out = fns[variant]()
        after = _status_kib("VmHWM") * 1024
    output = out.numel() * out.element_size()
    return {"peak_growth": after - before, "output": output}


def memory(args: argparse.Namespace) -> list[dict]:
    """Peak extra memory of one forward beyond its output, each variant in a fresh process."""
    import subprocess

    count, joints = SIZES["large"]
    poses = 8 if args.quick else 64
    rows = []
    for variant in _MEMORY_VARIANTS:
        code = (
            f"import sys, json; sys.path.insert(0, {_HERE!r}); import bench; "
            f"print(json.dumps(bench._memory_child({variant!r}, {count}, {joints}, {poses})))"
        )
        done = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, timeout=600
        )
        if done.returncode != 0:
            raise RuntimeError(f"memory child {variant} failed: {done.stderr[-2000:]}")
        row = json.loads(done.stdout.strip().splitlines()[-1])
        row.update(variant=variant, V=count, J=joints, B=poses)
        row["extra_over_output"] = max(row["peak_growth"] - row["output"], 0) / row["output"]
        rows.append(row)
        print(
            f"{variant} {count}x{joints} B={poses}: peak growth {row['peak_growth'] / 2**20:.0f} "
            f"MiB for a {row['output'] / 2**20:.0f} MiB output; extra / output "
            f"{row['extra_over_output']:.2f}"
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    threads = pin_threads(args.threads, blas_threads=1)
    meta = machine_info(threads, extra={"quick": args.quick, "argv": sys.argv[1:]})
    meta["kernels"] = _kernels._library() is not None
    print(
        f"# {meta['cpu_model']}, {meta['cores']} cores, torch {torch.__version__}, "
        f"threads {threads.torch_threads}, fused kernels {'on' if meta['kernels'] else 'OFF'}"
    )
    report: dict = {"meta": meta}
    start = time.perf_counter()
    sections = set(args.sections)
    if "bandwidth" in sections:
        report["bandwidth"] = bandwidth(args)
    if sections & {"lbs", "dqs"}:
        print("\n## LBS and DQS")
        report["lbs"] = lbs_and_dqs(args, sections)
    if "backward" in sections:
        print("\n## backward")
        report["backward"] = backward(args)
    if "fk" in sections:
        print("\n## forward kinematics")
        report["fk"] = fk(args)
    if "implicit" in sections:
        print("\n## implicit skinning")
        report["implicit"] = implicit(args)
    if "hrbf" in sections:
        print("\n## HRBF evaluation (value + gradient)")
        report["hrbf"] = hrbf(args)
    if "memory" in sections:
        print("\n## memory (peak resident growth of one forward, fresh process per variant)")
        report["memory"] = memory(args)
    meta["wall_s"] = time.perf_counter() - start
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump(report, f, indent=1)
        os.replace(tmp, args.json)
        print(f"\n# wrote {args.json} ({meta['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
