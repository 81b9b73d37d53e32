"""``torchskin demo``: every skinning method on the bundled arm, as pictures and a table.

:func:`run_demo` poses the default model (:func:`torchskin.assets.default_model_path`) through its
clip with every method in :data:`torchskin.posing.METHODS` (a method that needs inputs the arm
lacks, or fails on it, is skipped with its reason), then writes into ``out``:

- ``demo_methods.png``: every method at the clip's most bent frame, side by side;
- ``demo_difference.png``: per-vertex distance of each method to LBS at that frame (heat map);
- ``demo_clip.png``: LBS and DQS through the clip;
- ``table.md`` and ``table.json``: per method, the enclosed volume relative to rest (at that frame
  and the minimum over the clip), self-penetration (the share of vertices that lie inside the
  posed surface, by the generalised winding number), the largest distance to LBS and the time
  per frame.

**Self-penetration.** Each vertex is moved outward along its area-weighted normal by
``1e-3`` of the rest bounding-box diagonal and the generalised winding number of the posed
surface (Jacobson et al. 2013: the solid angles of all triangles over ``4 pi``) is taken there;
a point outside a closed surface has winding number 0, a point inside one fold of it 1. A vertex
counts as penetrating when the number exceeds 0.5: the skin folded into itself there (LBS's
collapse at a bent elbow, a wrist twisted to a candy wrapper). It is evaluated on ``penetration_
frames`` frames spread over the clip's interior and on the shown frame (cost ``V x F`` per frame).
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .functional.normals import vertex_normals

__all__ = [
    "DemoResult",
    "run_demo",
    "self_penetration",
    "signed_volume",
    "winding_numbers",
]


def signed_volume(vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Signed enclosed volume of triangle meshes, ``(...)`` from ``vertices (..., V, 3)``.

    Positive for closed meshes wound counter-clockwise seen from outside (divergence theorem:
    ``sum det(a, b, c) / 6`` over the triangles).
    """
    tri = vertices[..., faces, :]  # (..., F, 3, 3)
    det = torch.linalg.det(tri)
    return det.sum(-1) / 6.0


def winding_numbers(
    points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor, chunk: int = 512
) -> torch.Tensor:
    """Generalised winding number of a triangle mesh at query points, ``(N,)``.

    Args:
        points: ``(N, 3)`` query points.
        vertices: ``(V, 3)`` mesh vertices.
        faces: ``(F, 3)`` triangles.
        chunk: query points evaluated together.

    Returns:
        ``(N,)``: sum over triangles of the signed solid angle (van Oosterom and Strackee 1983)
        over ``4 pi``; 1 inside and 0 outside a closed, outward-wound mesh.
    """
    tri = vertices[faces]  # (F, 3, 3)
    out = []
    for start in range(0, points.shape[0], chunk):
        rel = tri.unsqueeze(0) - points[start : start + chunk, None, None, :]  # (n, F, 3, 3)
        a, b, c = rel[..., 0, :], rel[..., 1, :], rel[..., 2, :]
        la, lb, lc = a.norm(dim=-1), b.norm(dim=-1), c.norm(dim=-1)
        numerator = (a * torch.linalg.cross(b, c)).sum(-1)
        denominator = (
            la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
        )
        out.append((2.0 * torch.atan2(numerator, denominator)).sum(-1) / (4.0 * math.pi))
    return torch.cat(out)


def self_penetration(vertices: torch.Tensor, faces: torch.Tensor, offset: float) -> torch.Tensor:
    """Share of vertices lying inside the surface, ``()``, for one posed mesh ``(V, 3)``.

    Each vertex is moved by ``offset`` along its outward normal; it counts when the generalised
    winding number there exceeds 0.5 (see the module docstring).
    """
    probe = vertices + offset * vertex_normals(vertices, faces)
    return (winding_numbers(probe, vertices, faces) > 0.5).to(vertices.dtype).mean()


@dataclass
class DemoResult:
    """What :func:`run_demo` produced."""

    rows: list[dict[str, Any]]
    skipped: dict[str, str]
    files: list[Path]
    frame_time: float
    seconds: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)


def _columns(count: int) -> int:
    """Panels per row: at most 5, rows as even as possible."""
    rows = -(-count // 5)
    return -(-count // rows)


def _fmt(value: float | None, digits: int = 1) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _markdown(rows: list[dict[str, Any]], skipped: dict[str, str], info: dict[str, Any]) -> str:
    lines = [
        f"# torchskin demo: {info['model']}, clip {info['clip']!r}, {info['frames']} frames, "
        f"{info['dtype']}",
        "",
        f"Frame shown: t = {info['frame_time']:.3f} s (smallest LBS volume). Volume relative to "
        "rest; self-penetration = share of vertices inside the posed surface (generalised "
        f"winding number > 0.5, max over t = {info['penetration_times']} s); distance to LBS "
        "relative to the model's size (rest bounding-box diagonal); time per frame of "
        "`pose_character` on the CPU, the method's own setup (e.g. fitting a field) included; "
        f"{info['threads']} torch threads.",
        "",
        "| method | volume at t (%) | min volume (%) | self-penetration (% of vertices) "
        "| max distance to LBS (%) | time / frame (ms) |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['method']} | {_fmt(row['volume_at_frame'])} | {_fmt(row['volume_min'])} "
            f"| {_fmt(row['self_penetration'], 2)} | {_fmt(row['max_distance_to_lbs'], 2)} "
            f"| {_fmt(row['ms_per_frame'], 3)} |"
        )
    if skipped:
        lines += ["", "Skipped:", ""]
        lines += [f"- {name}: {reason}" for name, reason in skipped.items()]
    return "\n".join(lines) + "\n"


def _write_text(path: Path, text: str) -> None:
    from .render import write_png

    write_png(path, text.encode("utf-8"))


def run_demo(
    out: str | Path = "torchskin-demo",
    *,
    methods: list[str] | None = None,
    fps: float = 4.0,
    penetration_frames: int = 1,
    dtype: torch.dtype = torch.float32,
    model: str | Path | None = None,
    clip: str | int | None = None,
    view: tuple[float, float] = (20.0, -20.0),
    verbose: bool = True,
) -> DemoResult:
    """Pose a model with every method and write pictures and a table (see the module docstring).

    Args:
        out: output folder (created).
        methods: method names (default every key of :data:`torchskin.posing.METHODS`).
        fps: sample rate over the clip.
        penetration_frames: frames (spread over the clip) on which self-penetration is counted.
        dtype: computation dtype.
        model: a glTF file (default the bundled arm).
        clip: clip name or index (default the first).
        view: camera ``(elevation, azimuth)`` in degrees, Y-up.
        verbose: print progress and the table.

    Returns:
        A :class:`DemoResult` with the table rows, the skipped methods and their reasons.
    """
    from .assets import default_model_path
    from .io import load
    from .posing import METHODS, pose_character, sample_times
    from .render import is_closed, method_color, render_meshes

    begin = time.perf_counter()
    say = print if verbose else (lambda *a, **k: None)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = Path(model) if model is not None else default_model_path()
    character = load(path)
    clip_obj = character.clip(clip) if clip is not None else (character.clips or [None])[0]
    times = sample_times(character, clip_obj, None, fps if clip_obj is not None else None)
    faces = character.faces
    welded_rest, welded_faces, index_map = character.welded()
    first = torch.from_numpy(np.unique(index_map.numpy(), return_index=True)[1])  # (W,)
    rest = welded_rest.to(torch.float64)  # metrics in float64
    size = float((rest.max(0).values - rest.min(0).values).norm())
    rest_volume = signed_volume(rest, welded_faces)
    closed = is_closed(welded_faces.numpy()) and bool(rest_volume > 0)
    names = list(METHODS) if methods is None else list(methods)
    say(
        f"torchskin demo: {path.name}, clip {getattr(clip_obj, 'name', None)!r}, "
        f"{times.numel()} frames, {len(names)} methods"
    )

    posed: dict[str, torch.Tensor] = {}
    timing: dict[str, float] = {}
    # Pay the process's first-call costs (lazy imports, kernel loading) before any timing; each
    # method's own setup (METHOD_PREPARE) stays in its time, since users pay it too.
    pose_character(character, clip_obj, times[:1], method="lbs", dtype=dtype)
    skipped: dict[str, str] = {}
    for name in names:
        if name not in METHODS:
            skipped[name] = "not a registered method"
            continue
        try:
            start = time.perf_counter()
            vertices, _ = pose_character(character, clip_obj, times, method=name, dtype=dtype)
            timing[name] = time.perf_counter() - start
        except Exception as error:  # noqa: BLE001 - any failure of one method skips it
            message = str(error).splitlines()[0] if str(error) else type(error).__name__
            skipped[name] = f"{type(error).__name__}: {message}"
            say(f"  skipped {name}: {skipped[name]}")
            continue
        if not torch.isfinite(vertices).all():
            skipped[name] = "non-finite vertices on this model"
            say(f"  skipped {name}: {skipped[name]}")
            continue
        posed[name] = vertices.to(torch.float64)[:, first]  # welded view (T, W, 3)
        say(f"  {name}: {1000 * timing[name] / times.numel():.3f} ms/frame")
    if not posed:
        from .errors import TorchskinError

        raise TorchskinError("no method could pose the model: " + "; ".join(skipped.values()))

    reference = "lbs" if "lbs" in posed else next(iter(posed))
    volumes = {name: signed_volume(v, welded_faces) / rest_volume for name, v in posed.items()}
    frame = int(volumes[reference].argmin()) if closed else times.numel() // 2
    # The shown frame and frames spread over the clip's interior (its ends are often the rest).
    picks = torch.linspace(0, times.numel() - 1, penetration_frames + 2)[1:-1]
    picks = sorted(set(picks.round().long().tolist()) | {frame})
    offset = 1e-3 * size
    rows = []
    for name, vertices in posed.items():
        distance = (vertices - posed[reference]).norm(dim=-1)
        penetration = None
        if closed:
            # float32 is plenty for a 0.5 threshold and halves the cost.
            penetration = max(
                float(self_penetration(vertices[i].float(), welded_faces, offset)) for i in picks
            )
        rows.append(
            {
                "method": name,
                "volume_at_frame": 100 * float(volumes[name][frame]) if closed else None,
                "volume_min": 100 * float(volumes[name].min()) if closed else None,
                "self_penetration": None if penetration is None else 100 * penetration,
                "max_distance_to_lbs": 100 * float(distance.max()) / size,
                "ms_per_frame": 1000 * timing[name] / times.numel(),
            }
        )
    info = {
        "model": path.name,
        "clip": getattr(clip_obj, "name", None),
        "frames": int(times.numel()),
        "fps": fps,
        "frame_time": float(times[frame]),
        "dtype": str(dtype).replace("torch.", ""),
        "vertices": int(character.num_vertices),
        "welded_vertices": int(rest.shape[0]),
        "faces": int(faces.shape[0]),
        "closed": closed,
        "size": size,
        "penetration_frames": len(picks),
        "penetration_times": ", ".join(f"{float(times[i]):.2f}" for i in picks),
        "reference": reference,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
    }

    shown = list(posed)
    files = [out / "demo_methods.png", out / "demo_difference.png", out / "demo_clip.png"]
    t_label = f"t = {float(times[frame]):.2f} s"
    render_meshes(
        [(posed[n][frame], welded_faces) for n in shown],
        titles=shown,
        colors=[method_color(n) for n in shown],
        view=view,
        title=f"{path.stem}, {t_label}: every method",
        columns=_columns(len(shown)),
        out=files[0],
    )
    others = [n for n in shown if n != reference] or shown
    render_meshes(
        [(posed[n][frame], welded_faces) for n in others],
        titles=[f"{n} vs {reference}" for n in others],
        values=[
            100 * (posed[n][frame] - posed[reference][frame]).norm(dim=-1) / size for n in others
        ],
        value_label=f"distance to {reference} (% of model size)",
        view=view,
        title=f"{path.stem}, {t_label}: where the methods differ from {reference}",
        columns=_columns(len(others)),
        out=files[1],
    )
    strip = [n for n in ("lbs", "dqs") if n in posed] or shown[:1]
    steps = sorted(set(torch.linspace(0, times.numel() - 1, 5).round().long().tolist()))
    render_meshes(
        [(posed[n][i], welded_faces) for n in strip for i in steps],
        titles=[f"{n}, t = {float(times[i]):.2f} s" for n in strip for i in steps],
        colors=[method_color(n) for n in strip for _ in steps],
        columns=len(steps),
        view=view,
        out=files[2],
    )
    table = _markdown(rows, skipped, info)
    _write_text(out / "table.md", table)
    payload = {"info": info, "rows": rows, "skipped": skipped}
    _write_text(out / "table.json", json.dumps(payload, indent=1) + "\n")
    files += [out / "table.md", out / "table.json"]
    seconds = time.perf_counter() - begin
    say("")
    say(table)
    say(f"wrote {', '.join(str(f) for f in files)} in {seconds:.1f} s")
    return DemoResult(rows, skipped, files, float(times[frame]), seconds, info)
