"""LBS forward throughput: torchskin's three routes against smplx-style and libigl's formulation.

Variants (float32, k influences per vertex, every variant computes the same posed vertices):

- ``smplx_style``: smplx.lbs's blend, written out: W expanded to (B, V, J) @ A (B, J, 16), then a
  (B, V, 4, 4) @ (B, V, 4, 1) matvec (dense weights; the rest vertices expanded to (B, V, 3) as
  smplx's ``v_posed``).
- ``ts_dense``: ``linear_blend_skinning`` with dense (V, J) weights (the top-k scattered).
- ``ts_topk``: ``linear_blend_skinning`` with (V, k) weights and indices (builds the compact
  matrix each call).
- ``ts_layer_topk``: ``nn.LinearBlendSkinning`` with the same sparse weights, built once (its
  compact matrix is precomputed, as libigl's is), then called.
- ``ts_X_coo``: ``general_linear_skinning`` with ``X = skinning_matrix(...)`` built once, as
  returned (an uncoalesced sparse COO tensor).
- ``ts_X_coo_coalesced``: the same X, ``.coalesce()``-d once.
- ``ts_X_csr``: the same X converted once with ``.to_sparse_csr()``.
- ``igl_scipy_csr`` / ``igl_torch_dense`` / ``igl_torch_csr``: libigl's ``igl.lbs_matrix(V, W)``
  (V x 4J, float64, dense, cast to float32 once) times the stacked transforms (4J x 3B), as a
  scipy CSR matrix, a dense ``torch.mm`` and a torch sparse CSR matrix. Stacking the transforms
  is inside the timed call; building ``lbs_matrix`` (and the conversions) is reported separately.

Output layouts (``--layout native``, the default, times each variant's natural output):
smplx_style (B, V, 3) strided view of (B, V, 4, 1); ts_dense, ts_topk and ts_layer_topk (B, V, 3)
contiguous;
ts_X_* a (B, V, 3) view of the (3V, B) product; igl_* (V, B, 3), i.e. (V, 3B) row-major.
``--layout bvc`` adds a ``.contiguous()`` (B, V, 3) copy to every variant that lacks it.

Every variant is checked once against a float64 reference (the same float32 inputs, cast); a
variant whose max abs error exceeds 1e-4 times the diagonal of the posed bounding box is
reported as FAILED and not timed.

Timing: one process, round-robin over variants with a rotating start, warm-up, samples of at
least ``--min-sample`` seconds (50 ms), median of ``--rounds`` samples (experiments/_bench.py).
torch threads are set to ``--threads`` and numpy/scipy's OpenBLAS is pinned to one thread with
threadpoolctl (performance.md, section 8).

Usage:
    python experiments/bench_lbs.py --json /tmp/bench_lbs.json
    python experiments/bench_lbs.py --quick --sizes smpl --poses 1
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import time
import warnings
from collections.abc import Callable

import numpy as np
import scipy
import scipy.sparse
import torch

try:
    import igl
except ImportError:  # pragma: no cover - libigl is a test extra
    igl = None

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, _HERE)  # experiments/_bench.py
sys.path.append(os.path.dirname(_HERE))  # a source checkout, when torchskin is not installed
from _bench import CpuMonitor, machine_info, pin_threads, round_robin, wait_until_quiet  # noqa: E402

from torchskin.functional import (  # noqa: E402
    general_linear_skinning,
    linear_blend_skinning,
    skinning_matrix,
    sparse_to_dense,
)
from torchskin.nn import LinearBlendSkinning  # noqa: E402
from torchskin.testing import random_rigid, random_weights  # noqa: E402

# torch warns once that sparse CSR is beta; the variants use it on purpose.
warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")

SIZES = {"smpl": (6890, 24), "large": (100_000, 64)}
IGL_VARIANTS = ("igl_scipy_csr", "igl_torch_dense", "igl_torch_csr")
REL_TOLERANCE = 1e-4
BUSY_THRESHOLD = 0.05  # share of the cores used by other processes while timing


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", default="smpl,large", help=f"comma list of {sorted(SIZES)}")
    p.add_argument("--poses", default="1,16,128", help="comma list of batch sizes B")
    p.add_argument("--k", type=int, default=4, help="influences per vertex")
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    p.add_argument("--rounds", type=int, default=None, help="samples per variant (7; quick 3)")
    p.add_argument(
        "--min-sample", type=float, default=None, help="s per sample (0.05; quick 0.005)"
    )
    p.add_argument("--layout", choices=("native", "bvc"), default="native")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--retry-busy",
        type=int,
        default=0,
        help="re-time a configuration up to this many times while other processes were busy "
        "during its timing; the quietest attempt is reported",
    )
    p.add_argument("--quick", action="store_true", help="short samples, for a smoke test")
    p.add_argument("--json", default=None, help="write results to this path")
    p.add_argument(
        "--wait-quiet",
        type=float,
        default=0.0,
        help="before each configuration, wait up to this many s for other processes to go idle",
    )
    args = p.parse_args(argv)
    args.sizes = [s.strip() for s in args.sizes.split(",") if s.strip()]
    for s in args.sizes:
        if s not in SIZES:
            p.error(f"unknown size {s!r}; choose from {sorted(SIZES)}")
    args.poses = [int(b) for b in args.poses.split(",") if b.strip()]
    if args.rounds is None:
        args.rounds = 3 if args.quick else 7
    if args.min_sample is None:
        args.min_sample = 0.005 if args.quick else 0.05
    return args


def make_rig(num_verts: int, num_joints: int, batch: int, k: int, seed: int) -> dict:
    """Seeded float32 rig: rest verts in [-1, 1]^3, top-k weights, random rigid transforms."""
    g = torch.Generator().manual_seed(seed)
    verts = torch.rand(num_verts, 3, generator=g) * 2 - 1
    indices, weights = random_weights(num_verts, num_joints, k, generator=g)
    transforms = random_rigid(batch, num_joints, generator=g)
    dense = sparse_to_dense(indices, weights, num_joints)
    return {"verts": verts, "indices": indices, "weights": weights, "dense": dense, "T": transforms}


def reference(rig: dict, chunk: int = 8) -> torch.Tensor:
    """float64 posed vertices, (B, V, 3), by an independent einsum over the top-k influences."""
    verts = rig["verts"].double()
    vbar = torch.cat([verts, torch.ones_like(verts[:, :1])], dim=-1)  # (V, 4)
    w = rig["weights"].double()
    idx = rig["indices"]
    T = rig["T"].double()[..., :3, :]  # (B, J, 3, 4)
    out = []
    for start in range(0, T.shape[0], chunk):
        gathered = T[start : start + chunk][:, idx]  # (b, V, k, 3, 4)
        out.append(torch.einsum("vk,bvkrc,vc->bvr", w, gathered, vbar))
    return torch.cat(out)


def smplx_style(
    verts: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor
) -> torch.Tensor:
    """smplx.lbs's skinning step: (B, V, J) @ (B, J, 16), then a (B, V, 4, 4) matvec."""
    batch = transforms.shape[0]
    v_posed = verts.expand(batch, -1, -1)
    W = weights.unsqueeze(0).expand(batch, -1, -1)
    T = torch.matmul(W, transforms.reshape(batch, -1, 16)).view(batch, -1, 4, 4)
    homogen = torch.ones(batch, v_posed.shape[1], 1, dtype=verts.dtype)
    v_posed_homo = torch.cat([v_posed, homogen], dim=2)
    v_homo = torch.matmul(T, v_posed_homo.unsqueeze(-1))
    return v_homo[:, :, :3, 0]


def igl_stack(transforms: torch.Tensor) -> torch.Tensor:
    """libigl's stacked transforms for ``lbs_matrix``: (B, J, 4, 4) -> (4J, 3B).

    Row ``4 j + c``, column ``3 b + r`` holds ``T_bj[r, c]`` (``lbs_matrix`` column ``4 j + c`` is
    ``W_ij * vbar_ic``), so the product is (V, 3B) = (V, B, 3) row-major.
    """
    batch, joints = transforms.shape[:2]
    return transforms[..., :3, :].permute(1, 3, 0, 2).reshape(4 * joints, 3 * batch)


def timed(fn: Callable[[], object], reps: int) -> tuple[object, float]:
    """``fn()``'s result and its median wall time over ``reps`` calls (seconds)."""
    times, result = [], None
    for _ in range(reps):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return result, float(np.median(times))


def build_variants(rig: dict, setup_reps: int, layout: str) -> tuple[dict, dict, dict]:
    """The timed closures, their converters to (B, V, 3), and the setup times (ms)."""
    verts, idx, w, dense, T = rig["verts"], rig["indices"], rig["weights"], rig["dense"], rig["T"]
    num_verts, num_joints = dense.shape
    batch = T.shape[0]
    setup: dict[str, float] = {}

    X, t = timed(lambda: skinning_matrix(verts, w, idx, num_joints), setup_reps)
    setup["skinning_matrix"] = t
    X_coalesced, setup["X_coalesce"] = timed(X.coalesce, setup_reps)
    X_csr, setup["X_to_sparse_csr"] = timed(X.to_sparse_csr, setup_reps)
    layer, setup["ts_layer_build"] = timed(lambda: LinearBlendSkinning(verts, w, idx), setup_reps)

    fns: dict[str, Callable[[], torch.Tensor | np.ndarray]] = {
        "smplx_style": lambda: smplx_style(verts, dense, T),
        "ts_dense": lambda: linear_blend_skinning(verts, dense, T),
        "ts_topk": lambda: linear_blend_skinning(verts, w, T, indices=idx),
        "ts_layer_topk": lambda: layer(T),
        "ts_X_coo": lambda: general_linear_skinning(X, T),
        "ts_X_coo_coalesced": lambda: general_linear_skinning(X_coalesced, T),
        "ts_X_csr": lambda: general_linear_skinning(X_csr, T),
    }
    to_bvc: dict[str, Callable] = {name: (lambda out: out) for name in fns}

    if igl is not None:
        V64, W64 = verts.double().numpy(), dense.double().numpy()
        M64, setup["igl_lbs_matrix_f64"] = timed(lambda: igl.lbs_matrix(V64, W64), setup_reps)
        M32, setup["igl_cast_f32"] = timed(
            lambda: np.ascontiguousarray(M64, np.float32), setup_reps
        )
        M_scipy, setup["igl_to_scipy_csr"] = timed(lambda: scipy.sparse.csr_matrix(M32), setup_reps)
        M_torch = torch.from_numpy(M32)
        M_torch_csr, setup["igl_to_torch_csr"] = timed(M_torch.to_sparse_csr, setup_reps)
        setup["igl_nnz_fraction"] = M_scipy.nnz / M32.size
        fns["igl_scipy_csr"] = lambda: M_scipy @ igl_stack(T).numpy()
        fns["igl_torch_dense"] = lambda: torch.mm(M_torch, igl_stack(T))
        fns["igl_torch_csr"] = lambda: M_torch_csr @ igl_stack(T)

        def igl_to_bvc(out: torch.Tensor | np.ndarray) -> torch.Tensor:
            out = torch.as_tensor(out)
            return out.view(num_verts, batch, 3).transpose(0, 1)

        for name in IGL_VARIANTS:
            to_bvc[name] = igl_to_bvc

    if layout == "bvc":
        fns = {
            name: (lambda fn=fn, conv=to_bvc[name]: conv(fn()).contiguous())
            for name, fn in fns.items()
        }
        to_bvc = {name: (lambda out: out) for name in fns}
    setup_ms = {k: (v * 1e3 if not k.endswith("fraction") else v) for k, v in setup.items()}
    return fns, to_bvc, setup_ms


def check(fns: dict, to_bvc: dict, ref: torch.Tensor) -> dict[str, dict]:
    """Max abs error of each variant against the float64 reference, and over the bbox diagonal."""
    diag = float((ref.flatten(0, 1).amax(0) - ref.flatten(0, 1).amin(0)).norm())
    results = {}
    for name, fn in fns.items():
        out = to_bvc[name](fn())
        out = torch.as_tensor(out).double()
        if out.shape != ref.shape:
            results[name] = {
                "ok": False,
                "error": f"shape {tuple(out.shape)} != {tuple(ref.shape)}",
            }
            continue
        err = float((out - ref).abs().max())
        results[name] = {
            "ok": err <= REL_TOLERANCE * diag,
            "max_abs_err": err,
            "rel_err": err / diag,
        }
    return results


def fmt_ms(seconds: float) -> str:
    ms = seconds * 1e3
    return f"{ms:10.3f}" if ms < 100 else f"{ms:10.1f}"


def run_config(size: str, batch: int, args: argparse.Namespace) -> dict:
    num_verts, num_joints = SIZES[size]
    seed = args.seed + 1000 * batch + num_joints
    rig = make_rig(num_verts, num_joints, batch, args.k, seed)
    ref = reference(rig)
    fns, to_bvc, setup_ms = build_variants(rig, 1 if args.quick else 3, args.layout)
    checks = check(fns, to_bvc, ref)
    del ref
    gc.collect()
    passing = {name: fn for name, fn in fns.items() if checks[name]["ok"]}
    attempts = []
    for _ in range(1 + args.retry_busy):
        before = wait_until_quiet(args.wait_quiet) if args.wait_quiet > 0 else None
        monitor = CpuMonitor()
        monitor.start()
        samples = round_robin(passing, args.rounds, args.min_sample, warmup=1 if args.quick else 2)
        load = monitor.stop()
        load["foreign_before"] = before
        attempts.append((load, samples))
        if load["foreign"] <= BUSY_THRESHOLD:
            break
    load, samples = min(attempts, key=lambda a: a[0]["foreign"])  # the quietest attempt
    load["attempts"] = [a[0]["foreign"] for a in attempts]
    del attempts

    vp = num_verts * batch
    medians = {name: s.median for name, s in samples.items()}
    igl_times = [medians[n] for n in IGL_VARIANTS if n in medians]
    best_igl = min(igl_times) if igl_times else None
    smplx = medians.get("smplx_style")

    rows = []
    for name in fns:
        row: dict = {"variant": name, **checks[name]}
        if name in samples:
            s = samples[name]
            row.update(
                median_s=s.median,
                min_s=s.min,
                iqr_s=s.iqr,
                samples_s=s.times,
                calls_per_sample=s.number,
                mvps=vp / s.median / 1e6,
                speed_vs_best_igl=best_igl / s.median if best_igl else None,
                speed_vs_smplx=smplx / s.median if smplx else None,
            )
            row["status"] = "ok"
        else:
            row["status"] = "FAILED check"
        rows.append(row)

    # table
    print(
        f"\n== {size}: V={num_verts} J={num_joints} B={batch} k={args.k} float32 | "
        f"torch threads {torch.get_num_threads()}, OpenBLAS 1 thread | layout {args.layout} =="
    )
    setup_txt = ", ".join(
        f"{k} {v:.3g}" + ("" if k.endswith("fraction") else " ms") for k, v in setup_ms.items()
    )
    print(f"setup (excluded from throughput): {setup_txt}")
    warn = (
        "  WARNING: other processes were busy, times are inflated"
        if load["foreign"] > BUSY_THRESHOLD
        else ""
    )
    print(
        f"timing {load['wall_s']:.1f} s; CPU used by other processes meanwhile "
        f"{100 * load['foreign']:.1f}% of the cores (attempt {len(load['attempts'])}){warn}"
    )
    print(
        f"{'variant':<20}{'median ms':>10}{'min ms':>10}{'IQR %':>7}{'Mvp/s':>9}"
        f"{'x best-igl':>11}{'x smplx':>9}{'max|err|':>10}{'rel err':>9}"
    )
    for row in rows:
        if row["status"] != "ok":
            err = row.get("max_abs_err", float("nan"))
            detail = row.get("error", "")
            print(f"{row['variant']:<20}{'FAILED check':>20}  max|err| {err:.2e} {detail}")
            continue
        vs_igl = f"{row['speed_vs_best_igl']:11.2f}" if row["speed_vs_best_igl"] else f"{'-':>11}"
        vs_smplx = f"{row['speed_vs_smplx']:9.2f}" if row["speed_vs_smplx"] else f"{'-':>9}"
        print(
            f"{row['variant']:<20}{fmt_ms(row['median_s'])}{fmt_ms(row['min_s'])}"
            f"{100 * row['iqr_s'] / row['median_s']:7.1f}{row['mvps']:9.1f}{vs_igl}{vs_smplx}"
            f"{row['max_abs_err']:10.1e}{row['rel_err']:9.1e}"
        )
    sys.stdout.flush()
    result = {
        "size": size,
        "V": num_verts,
        "J": num_joints,
        "B": batch,
        "k": args.k,
        "seed": seed,
        "setup_ms": setup_ms,
        "load": load,
        "variants": rows,
    }
    del fns, samples, rig
    gc.collect()
    return result


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    threads = pin_threads(args.threads, blas_threads=1)
    meta = machine_info(
        threads,
        extra={
            "dtype": "float32",
            "layout": args.layout,
            "rounds": args.rounds,
            "min_sample_s": args.min_sample,
            "quick": args.quick,
            "argv": sys.argv[1:] if argv is None else argv,
            "mvps": "1e6 vertex-poses per second, from the median",
            "speed_vs": "reference median time / variant median time (>1 = faster)",
        },
    )
    print(
        f"# {meta['cpu_model']}, {meta['cores']} cores, torch {torch.__version__}, numpy "
        f"{np.__version__}, scipy {scipy.__version__}, igl {meta['versions'].get('igl')}; "
        f"torch threads {threads.torch_threads}, OpenBLAS pinned to {threads.blas_limit} "
        "(threadpoolctl)"
    )
    if igl is None:
        print("# libigl not installed: igl_* variants skipped")
    report = {"meta": meta, "configs": []}
    start = time.perf_counter()
    for size in args.sizes:
        for batch in args.poses:
            report["configs"].append(run_config(size, batch, args))
            if args.json:
                os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
                with open(args.json, "w") as f:
                    json.dump(report, f, indent=1)
    report["meta"]["wall_s"] = time.perf_counter() - start
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
        print(f"\n# wrote {args.json}")
    print(f"# total {report['meta']['wall_s']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
