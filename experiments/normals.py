"""Skinned normals: angle error of classic, correct and exact normals against recomputed ones.

For each model (the shared glTF models posed through their first clip, the bundled default arm,
and a two-bone tube bent 30..120 degrees) and for LBS and DQS, the posed normals of each kind
(:mod:`torchskin.functional.normals`) are compared with the area-weighted vertex normals of the
posed, welded mesh (``recomputed``): median, 95th percentile and maximum angle in degrees, over
all vertices, over the *blended* vertices (more than one joint in the vertex's 1-ring;
elsewhere the motion is rigid and every kind is exact) and over the *bending* (pose, vertex)
pairs (the joints of the 1-ring move relative to each other in that pose). Kinds: ``classic``,
``smooth`` (the correct formula without the edge terms, the smooth-surface Jacobian of Tarini
et al.), ``correct`` (with the edge terms, as ``torchskin pose --normals correct``) and
``exact`` (the jvp route with the edge terms). Rest normals are the computed ones (the
welded rest mesh's), so the error is the deformation's; the models that ship normals are also
run with the file's normals, as ``torchskin pose --normals`` does. The cost of each kind is timed
on one model (float32, 16 poses, ``torch.utils.benchmark``).

Figures: error maps of the bent tube (``--out-png``) and of one model (``--out-png-model``).

Usage: python experiments/normals.py [--quick] [--out-png P] [--out-png-model P] [--out-json J]
Uses the public API only; needs matplotlib and trimesh (not torchskin dependencies).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _rigs  # noqa: E402

from torchskin.functional import normals as fn  # noqa: E402
from torchskin.normals_cli import character_welding  # noqa: E402
from torchskin.posing import METHODS  # noqa: E402

MODELS = [
    "CesiumMan/CesiumMan.glb",
    "Fox/Fox.glb",
    "RiggedFigure/RiggedFigure.glb",
    "RiggedSimple/RiggedSimple.glb",
    "RobotExpressive/RobotExpressive.glb",
    "MakeHuman/MakeHuman.glb",
    "RecursiveSkeletons/RecursiveSkeletons.glb",
    "SimpleSkin/SimpleSkin.gltf",
]
KINDS = ["classic", "smooth", "correct", "exact"]
SKIN_METHODS = ["lbs", "dqs"]
FRAME_CHUNK = 4


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    _rigs.add_common_args(p, "normals_tube")
    p.add_argument(
        "--out-png-model",
        default=str(_rigs.ROOT / "docs" / "images" / "normals_model.png"),
        help="error-map figure of a model",
    )
    shared = os.environ.get("TORCHSKIN_SHARED")
    p.add_argument(
        "--shared",
        default=str(Path(shared) / "data" if shared else _rigs.ROOT.parent / "shared" / "data"),
        help="folder of the shared models (skipped when missing)",
    )
    p.add_argument("--frames", type=int, default=16, help="poses per clip (evenly spaced keys)")
    p.add_argument("--levels", type=int, default=2, help="subdivisions of the refined reference")
    p.add_argument(
        "--refine-max-vertices", type=int, default=5000, help="refine models up to this size"
    )
    p.add_argument("--rings", type=int, default=81)
    p.add_argument("--segments", type=int, default=48)
    args = p.parse_args(argv)
    args.out_json = args.out_json.replace("normals_tube.json", "normals.json")
    if args.quick:
        args.frames, args.rings, args.segments, args.levels = 3, 21, 16, 1
    return args


def stats(errors: np.ndarray) -> dict:
    if errors.size == 0:
        return {"median": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {
        "median": float(np.median(errors)),
        "p95": float(np.percentile(errors, 95)),
        "max": float(errors.max()),
    }


def blended_mask(surface: fn.SkinnedSurface) -> torch.Tensor:
    active = (surface.weights > 0) | (surface.gradients.abs().sum(-1) > 0)
    return active.sum(-1) > 1


def bending_mask(surface: fn.SkinnedSurface, transforms: torch.Tensor) -> torch.Tensor:
    """``(B, V)``: vertices whose weights vary over the 1-ring, with those joints moving
    relative to each other in the pose.

    Elsewhere (constant weights, or a rigid pose of the ring such as a limb the clip does not
    bend) the ring moves by one affine map and every kind is exact, which would put the median
    of a clip at zero.
    """
    active = surface.gradients.abs().sum(-1) > 0  # (V, S): the joints whose weight varies
    flat = transforms[..., :3, :].flatten(-2)[..., surface.indices, :]  # (B, V, S, 12)
    spread = (flat - flat[..., :1, :]).abs().amax(-1) * active  # (B, V, S)
    scale = 1.0 + transforms[..., :3, :].abs().amax((-1, -2, -3))  # (B,)
    return spread.amax(-1) > 1e-3 * scale[..., None]  # not float noise of equal bones


def kind_normals(kind, method, rest, surface, transforms):  # noqa: ANN001, ANN201
    n, w, idx, g = surface.normals, surface.weights, surface.indices, surface.gradients
    edges = surface.edge_terms
    if kind == "exact":

        def deform(v: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
            return METHODS[method](v, weights, idx, transforms)

        return fn.exact_normals(deform, rest, n, w, g, edge_terms=edges)
    t = transforms
    functions = {
        ("lbs", "classic"): lambda: fn.lbs_classic_normals(n, w, t, idx),
        ("lbs", "correct"): lambda: fn.lbs_correct_normals(rest, n, w, g, t, idx, edges),
        ("lbs", "smooth"): lambda: fn.lbs_correct_normals(rest, n, w, g, t, idx),
        ("dqs", "classic"): lambda: fn.dqs_classic_normals(n, w, t, idx),
        ("dqs", "correct"): lambda: fn.dqs_correct_normals(rest, n, w, g, t, idx, edge_terms=edges),
        ("dqs", "smooth"): lambda: fn.dqs_correct_normals(rest, n, w, g, t, idx),
    }
    return functions[method, kind]()


def subdivide(rest, faces, weights, indices, levels):  # noqa: ANN001, ANN201
    """Midpoint (1-to-4) subdivision with linearly interpolated weights, ``levels`` times.

    ``rest (T, W, 3)``, ``faces (F, 3)`` on welded vertices, ``weights``/``indices (W, K)``. The
    first ``W`` vertices stay the originals; each level doubles the influence slots (a midpoint
    holds both ends' influences at half weight), so the skinned positions of the refined mesh
    sample the continuous surface that the weight gradients describe.
    """
    for _ in range(levels):
        count = rest.shape[1]
        edges = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        edges, which = torch.unique(edges.sort(1).values, dim=0, return_inverse=True)
        mid = count + which.reshape(3, -1).T  # (F, 3): midpoints of edges 01, 12, 20
        a, b, c = faces.unbind(1)
        m01, m12, m20 = mid.unbind(1)
        faces = torch.cat(
            [
                torch.stack([a, m01, m20], 1),
                torch.stack([m01, b, m12], 1),
                torch.stack([m20, m12, c], 1),
                torch.stack([m01, m12, m20], 1),
            ]
        )
        rest = torch.cat([rest, 0.5 * (rest[:, edges[:, 0]] + rest[:, edges[:, 1]])], 1)
        pad = torch.zeros_like(weights)
        mid_w = 0.5 * torch.cat([weights[edges[:, 0]], weights[edges[:, 1]]], 1)
        mid_i = torch.cat([indices[edges[:, 0]], indices[edges[:, 1]]], 1)
        weights = torch.cat([torch.cat([weights, pad], 1), mid_w])
        indices = torch.cat([torch.cat([indices, torch.zeros_like(indices)], 1), mid_i])
    return rest, faces, weights, indices


def refined_reference(method, surface, faces, rest, transforms, weights, indices, levels):  # noqa: ANN001, ANN201
    """Normals of the ``levels``-times subdivided posed mesh, at the original vertices."""
    index_map = surface.index_map
    count = int(index_map.max()) + 1
    first = torch.full((count,), index_map.numel(), dtype=torch.long)
    first = first.scatter_reduce(0, index_map, torch.arange(index_map.numel()), reduce="amin")
    fine = subdivide(rest[:, first], index_map[faces], weights[first], indices[first], levels)
    posed = METHODS[method](fine[0], fine[2], fine[3], transforms)
    normals = fn.vertex_normals(posed, fine[1])[:, :count]
    return normals[:, index_map]


def evaluate(name, faces, surface, rest, transforms, kinds=KINDS, refine=None) -> tuple[dict, dict]:  # noqa: ANN001
    """Error statistics per (method, kind), and the per-vertex errors of the first pose.

    ``refine``: ``(weights, indices, levels)`` to also compare with the normals of the subdivided
    posed mesh (``"refined"``, blended vertices), including the coarse recomputed normals.
    """
    mask = blended_mask(surface).numpy()
    bending = bending_mask(surface, transforms).numpy()
    out, maps = {}, {}
    for method in SKIN_METHODS:
        errors = {kind: [] for kind in kinds}
        fine = {kind: [] for kind in [*kinds, "recomputed"]}
        for start in range(0, transforms.shape[0], FRAME_CHUNK):
            part = slice(start, start + FRAME_CHUNK)
            t, r = transforms[part], rest[part]
            posed = METHODS[method](r, surface.weights, surface.indices, t)
            reference = fn.vertex_normals(posed, faces, index_map=surface.index_map)
            smooth = None
            if refine is not None:
                smooth = refined_reference(method, surface, faces, r, t, *refine)
                fine["recomputed"].append(fn.angle_between(reference, smooth).numpy())
            for kind in kinds:
                normals = kind_normals(kind, method, r, surface, t)
                errors[kind].append(fn.angle_between(normals, reference).numpy())
                if smooth is not None:
                    fine[kind].append(fn.angle_between(normals, smooth).numpy())
        for kind in kinds:
            e = np.concatenate(errors[kind])
            out[f"{method} {kind}"] = {
                "all": stats(e),
                "blended": stats(e[:, mask]),
                "bending": stats(e[bending]),
            }
            if refine is not None:
                out[f"{method} {kind}"]["refined"] = stats(np.concatenate(fine[kind])[:, mask])
            maps[method, kind] = e
        if refine is not None:
            e = np.concatenate(fine["recomputed"])[:, mask]
            out[f"{method} recomputed"] = {"refined": stats(e)}
    return out, maps


def character_case(path: Path, frames: int, file_normals: bool = False):  # noqa: ANN201
    from torchskin.io import load

    character = load(path)
    if not character.clips:
        return None
    if file_normals and character.normals is None:
        return None
    clip = character.clips[0]
    keys = torch.as_tensor(clip.key_times, dtype=torch.float64)
    if keys.numel() > frames:  # evenly spaced keys, leaving out the ends (often the rest pose)
        pick = torch.linspace(0, keys.numel() - 1, frames + 2)[1:-1].round().long()
        times = keys[pick]
    else:  # few keys: evenly spaced times between them (interpolated poses)
        times = torch.linspace(float(keys[0]), float(keys[-1]), frames + 2, dtype=torch.float64)
        times = times[1:-1]
    transforms = character.skinning_transforms(clip, times, dtype=torch.float64)
    rest = character.rest_vertices_at(clip, times).double()
    index_map = character_welding(character)
    surface = fn.skinned_surface(
        character.rest_vertices.double(),
        character.faces,
        character.joint_weights.double(),
        character.joint_indices,
        normals=character.normals.double() if file_normals else None,
        index_map=index_map,
    )
    return character, surface, rest, transforms


def tube_case(args: argparse.Namespace, angles: list[float]):  # noqa: ANN201
    rig = _rigs.tube_rig(rings=args.rings, segments=args.segments)
    rotvecs = torch.zeros(len(angles), 2, 3, dtype=torch.float64)
    rotvecs[:, 1, 2] = torch.deg2rad(torch.tensor(angles, dtype=torch.float64))
    transforms = _rigs.skinning_transforms(rig, rotvecs)
    faces = torch.as_tensor(rig.faces)
    surface = fn.skinned_surface(rig.verts, faces, rig.weights)
    rest = rig.verts.expand(len(angles), -1, -1)
    return rig, faces, surface, rest, transforms


def timing(surface, rest, transforms, faces) -> dict:  # noqa: ANN001
    """Median seconds per call of each kind (float32), and of posing alone."""
    from torch.utils.benchmark import Timer

    s = fn.SkinnedSurface(*(x.float() if x.dtype.is_floating_point else x for x in surface))
    r, t = rest.float(), transforms.float()
    if torch.equal(r, r[:1].expand_as(r)):  # no morph targets: one rest mesh, a view as the
        r = r[:1].expand_as(r)  # loader and the layers give it
    out = {}
    for method in SKIN_METHODS:

        def pose(method: str = method) -> torch.Tensor:
            return METHODS[method](r, s.weights, s.indices, t)

        def recomputed(method: str = method) -> torch.Tensor:
            return fn.vertex_normals(pose(method), faces, index_map=s.index_map)

        jobs = {"positions": pose, "recomputed": recomputed}
        for kind in KINDS:
            jobs[kind] = lambda kind=kind, method=method: kind_normals(kind, method, r, s, t)
        for kind, job in jobs.items():
            measurement = Timer("job()", globals={"job": job}).blocked_autorange(min_run_time=0.5)
            out[f"{method} {kind}"] = measurement.median
    return out


def face_colors(errors: np.ndarray, faces: np.ndarray, vmax: float) -> np.ndarray:
    import matplotlib

    per_face = errors[faces].mean(1)
    return matplotlib.colormaps["magma"](np.clip(per_face / vmax, 0, 1))[:, :3]


def draw_maps(path: Path, panels: list, title: str, vmax: float) -> None:
    """``panels``: (label, vertices, faces, errors, blended mask, view) per panel, in a row."""
    import matplotlib.pyplot as plt
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3.8), squeeze=False)
    fig.subplots_adjust(left=0.02, right=0.86, wspace=0.05, top=0.8)
    for ax, (label, verts, faces, errors, mask, view) in zip(axes[0], panels, strict=True):
        _rigs.draw_flat(ax, verts, faces, view, face_colors(errors, faces, vmax))
        e = errors[mask]
        ax.set_title(
            f"{label}\nblended: median {np.median(e):.2f},\np95 {np.percentile(e, 95):.2f} deg",
            fontsize=9,
        )
    bar = fig.add_axes((0.89, 0.15, 0.015, 0.6))
    fig.colorbar(
        ScalarMappable(Normalize(0, vmax), "magma"), cax=bar, label="angle to recomputed (deg)"
    )
    fig.suptitle(title)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    torch.manual_seed(args.seed)
    results: dict = {"models": {}, "file_normals": {}, "skipped": {}}
    rows = []
    # The bent tube.
    angles = [60.0, 120.0] if args.quick else [30.0, 60.0, 90.0, 120.0]
    rig, tube_faces, tube_surface, tube_rest, tube_t = tube_case(args, angles)
    dense = (rig.weights, torch.arange(2).expand(rig.weights.shape), args.levels)
    tube_stats, tube_maps = evaluate(
        "tube", tube_faces, tube_surface, tube_rest, tube_t, refine=dense
    )
    results["models"]["tube"] = {"vertices": int(rig.verts.shape[0]), "bends": angles, **tube_stats}
    # The default arm and the shared models.
    cases: list[tuple[str, Path]] = []
    with tempfile.TemporaryDirectory() as tmp:
        from torchskin.assets import make_arm
        from torchskin.io.export import write_gltf

        arm = Path(tmp) / "arm.glb"
        write_gltf(arm, name="torchskin default arm", **make_arm())
        cases.append(("arm", arm))
        shared = Path(args.shared)
        models = MODELS[:1] if args.quick else MODELS
        for model in models:
            if (shared / model).is_file():
                cases.append((Path(model).stem, shared / model))
            else:
                results["skipped"][model] = "not found"
        model_maps = timing_case = None
        for name, path in cases:
            case = character_case(path, args.frames)
            if case is None:
                results["skipped"][name] = "no clip"
                continue
            character, surface, rest, transforms = case
            refine = None
            if character.num_vertices <= args.refine_max_vertices:
                refine = (character.joint_weights.double(), character.joint_indices, args.levels)
            model_stats, maps = evaluate(
                name, character.faces, surface, rest, transforms, refine=refine
            )
            results["models"][name] = {
                "vertices": character.num_vertices,
                "blended_vertices": int(blended_mask(surface).sum()),
                "frames": int(transforms.shape[0]),
                **model_stats,
            }
            case = (name, character, surface, rest, transforms, maps)
            if name in ("Fox", "arm") and (model_maps is None or name == "Fox"):
                model_maps = case  # the figure: low-poly, where the edge terms matter
            if name in ("CesiumMan", "arm") and (timing_case is None or name == "CesiumMan"):
                timing_case = case
            with_file = character_case(path, args.frames, file_normals=True)
            if with_file is not None:
                file_stats, _ = evaluate(
                    name, character.faces, with_file[1], rest, transforms, ["classic", "correct"]
                )
                results["file_normals"][name] = file_stats
    for name, entry in results["models"].items():
        for key in (f"{m} {k}" for m in SKIN_METHODS for k in KINDS):
            a, b, c = (entry[key][part] for part in ("all", "blended", "bending"))
            rows.append(
                [name, key, a["median"], a["p95"], a["max"], b["median"], b["p95"]]
                + [c["median"], c["p95"]]
            )
    print("angle error to recomputed normals (deg), computed rest normals")
    header = ["model", "method kind", "median", "p95", "max", "blended med", "blended p95"]
    header += ["bending med", "bending p95"]
    _rigs.print_table(header, rows, fmt="{:.3f}")
    rows = []
    for name, entry in results["models"].items():
        for m in SKIN_METHODS:
            if "refined" not in entry[f"{m} classic"]:
                continue
            names = ("classic", "smooth", "correct", "recomputed")
            cells = [entry[f"{m} {k}"]["refined"] for k in names]
            rows.append([name, m] + [c[q] for c in cells for q in ("median", "p95")])
    print(f"\nblended vertices: angle to the normals of the {args.levels}x subdivided posed mesh")
    header = ["model", "method", "classic med", "p95", "smooth med", "p95", "correct med", "p95"]
    header += ["coarse rec. med"]
    _rigs.print_table([*header, "p95"], rows, fmt="{:.3f}")
    # Cost, on CesiumMan when present (else the arm), 16 poses.
    name, character, surface = timing_case[:3]
    poses = 4 if args.quick else 16
    times = torch.linspace(0, character.clips[0].end, poses, dtype=torch.float64)
    t16 = character.skinning_transforms(character.clips[0], times, dtype=torch.float64)
    r16 = character.rest_vertices_at(character.clips[0], times).double()
    results["timing"] = {
        "model": name,
        "poses": poses,
        "dtype": "float32",
        "seconds": timing(surface, r16, t16, character.faces),
    }
    print(f"\nseconds per call, {name}, {poses} poses, float32")
    cost_rows = [[k, v] for k, v in results["timing"]["seconds"].items()]
    _rigs.print_table(["method kind", "seconds"], cost_rows, "{:.5f}")
    # Figures: the tube at its largest bend; the model at its first pose.
    last = len(angles) - 1
    for m in SKIN_METHODS:
        tube_posed = METHODS[m](tube_rest, tube_surface.weights, tube_surface.indices, tube_t)
        if m == "lbs":
            tube_lbs = tube_posed[last].numpy()
        else:
            tube_dqs = tube_posed[last].numpy()
    view = (25, -60)
    tmask = blended_mask(tube_surface).numpy()
    panels = []
    for m, posed in (("lbs", tube_lbs), ("dqs", tube_dqs)):
        for kind in ("classic", "correct"):
            errors = tube_maps[m, kind][last]
            panels.append((f"{m.upper()} {kind}", posed, rig.faces, errors, tmask, view))
    draw_maps(Path(args.out_png), panels, f"two-bone tube bent {angles[last]:.0f} deg", 10.0)
    name, character, surface, rest, transforms, maps = model_maps
    faces = character.faces.numpy()
    mask = blended_mask(surface).numpy()
    panels = []
    for m in SKIN_METHODS:
        posed = METHODS[m](rest[:1], surface.weights, surface.indices, transforms[:1])[0].numpy()
        posed = posed[:, [0, 2, 1]] * np.array([1.0, -1.0, 1.0])  # glTF's +Y up -> +Z up
        for kind in ("classic", "smooth", "correct"):
            panels.append((f"{m.upper()} {kind}", posed, faces, maps[m, kind][0], mask, (10, -70)))
    draw_maps(Path(args.out_png_model), panels, f"{name}, first sampled pose", 10.0)
    payload = _rigs.metadata("normals", args, torch.float64)
    payload.update(_rigs.rounded(results))
    _rigs.write_json(Path(args.out_json), payload)
    return payload


if __name__ == "__main__":
    main()
