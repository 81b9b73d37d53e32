"""Smoke tests of the implicit-skinning experiments (cylinder bend, real models) in --quick mode.

Each script runs in a subprocess writing into ``tmp_path``; the test checks the exit status, the
PNG, the JSON metadata and the headline numbers (implicit skinning leaves fewer vertices inside
the bent tube than LBS and lowers the iso residual).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_quick(name: str, tmp_path: Path) -> dict:
    pytest.importorskip("matplotlib")
    pytest.importorskip("trimesh")
    pytest.importorskip("skimage")
    png, out = tmp_path / f"{name}.png", tmp_path / f"{name}.json"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "experiments" / f"{name}.py"),
            "--quick",
            "--out-png",
            str(png),
            "--out-json",
            str(out),
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert png.stat().st_size > 1000
    payload = json.loads(out.read_text())
    assert payload["experiment"] == name
    assert "torch" in payload
    return payload


def test_implicit_cylinder_quick(tmp_path: Path) -> None:
    payload = run_quick("implicit_cylinder", tmp_path)
    angles = payload["bend_deg"]
    assert angles[0] == 0.0 and angles[-1] == 150.0
    methods = payload["methods"]
    for name in ("LBS", "DQS", "IS/LBS", "IS/DQS"):
        assert methods[name]["inside"][0] == 0
        assert methods[name]["residual"][0] < 1e-9
    assert methods["IS/LBS"]["inside"][-1] < methods["LBS"]["inside"][-1]
    assert methods["IS/DQS"]["inside"][-1] < methods["DQS"]["inside"][-1]
    assert methods["IS/LBS"]["residual"][-1] < 0.5 * methods["LBS"]["residual"][-1]
    assert payload["fit_time_s"] > 0 and payload["time_per_frame_s"]["IS/DQS"] > 0


def test_implicit_models_quick(tmp_path: Path) -> None:
    payload = run_quick("implicit_models", tmp_path)
    (arm,) = payload["models"]
    assert arm["model"] == "arm"
    for base in ("LBS", "DQS"):
        before, after = arm["residual"][base], arm["residual"][f"IS/{base}"]
        assert all(a < b for a, b in zip(after, before, strict=True))
    assert arm["fit_time_s"] > 0


def test_field_bounds_quick(tmp_path: Path) -> None:
    """The bounds' margins cover what a finer lattice finds on the bench's tube."""
    pytest.importorskip("matplotlib")
    pytest.importorskip("trimesh")
    out = tmp_path / "field_bounds.json"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / "field_bounds.py"), "--quick",
         "--out-json", str(out)],
        cwd=tmp_path, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    payload = json.loads(out.read_text())
    assert payload["meta"]["experiment"] == "field_bounds"
    (row,) = payload["rows"]
    assert row["fine_lattice"] > payload["lattice"]
    assert 1 <= row["lipschitz_ratio"] < payload["lipschitz_margin"]
    assert 1 <= row["rounding_ratio"] < payload["rounding_margin"]
    assert 0 < row["largest_float32_error"] < 1e-3
