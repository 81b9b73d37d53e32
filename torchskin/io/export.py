"""Write a skinned, animated character as glTF 2.0 (``.glb``, or ``.gltf`` with an embedded buffer).

:func:`write_gltf` writes one skinned mesh (one primitive), one skin whose joints are the first
``J`` nodes in the given order, and one animation per entry of ``animations`` (one channel per
joint and animated path). Data are stored as float32 (positions, normals, weights, matrices,
animation values), u8/u16 joint indices and u16/u32 triangle indices. The file is written to a
temporary file in the destination folder and moved into place with :func:`os.replace` once
complete, so readers never see a partial file.
"""

from __future__ import annotations

import base64
import json
import os
import struct
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import GLTFError, ShapeError, SkeletonError, WeightsError
from ..functional.kinematics import topological_order
from ..functional.normals import vertex_normals
from .gltf import decompose_matrix_numpy, trs_matrix_numpy

__all__ = [
    "check_animation",
    "write_gltf",
    "write_mesh_sequence",
    "write_morph_animation",
]

_FLOAT = 5126
_UBYTE = 5121
_USHORT = 5123
_UINT = 5125
_ARRAY_BUFFER = 34962
_ELEMENT_ARRAY_BUFFER = 34963


def _numpy(value: Any, name: str) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    try:
        return np.asarray(value)
    except (TypeError, ValueError) as error:
        raise ShapeError(f"`{name}` must be an array or tensor ({error})") from None


def _shaped(value: Any, name: str, shape: Sequence[int | None], kind: str) -> np.ndarray:
    """``value`` as a NumPy array of ``shape`` (None = any size), float64 or int64."""
    array = _numpy(value, name)
    expected = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
    if array.ndim != len(shape) or any(
        s is not None and s != a for s, a in zip(shape, array.shape, strict=False)
    ):
        raise ShapeError(f"`{name}` must have shape {expected}, got {tuple(array.shape)}")
    if kind == "float":
        if array.dtype.kind not in "fiu":
            raise ShapeError(f"`{name}` must hold numbers, got dtype {array.dtype}")
        array = array.astype(np.float64)
        if not np.isfinite(array).all():
            raise GLTFError(f"cannot write `{name}`: it holds NaN or infinity")
        return array
    if array.dtype.kind not in "iu":
        if array.dtype.kind == "f" and np.array_equal(array, np.round(array)):
            return array.astype(np.int64)
        raise ShapeError(f"`{name}` must hold integers, got dtype {array.dtype}")
    return array.astype(np.int64)


class _Blob:
    """Accumulates one binary buffer plus its bufferViews and accessors."""

    def __init__(self, document: dict) -> None:
        self.document = document
        self.parts: list[bytes] = []
        self.length = 0
        document["bufferViews"] = []
        document["accessors"] = []

    def add(
        self,
        array: np.ndarray,
        component: int,
        kind: str,
        target: int | None = None,
        bounds: bool = False,
    ) -> int:
        dtype = {_FLOAT: "<f4", _UBYTE: "<u1", _USHORT: "<u2", _UINT: "<u4"}[component]
        data = np.ascontiguousarray(array, dtype=dtype)
        raw = data.tobytes()
        view: dict[str, Any] = {"buffer": 0, "byteOffset": self.length, "byteLength": len(raw)}
        if target is not None:
            view["target"] = target
        self.parts.append(raw)
        self.length += len(raw)
        padding = (-self.length) % 4
        if padding:
            self.parts.append(b"\x00" * padding)
            self.length += padding
        views = self.document["bufferViews"]
        views.append(view)
        count = data.shape[0]
        accessor: dict[str, Any] = {
            "bufferView": len(views) - 1,
            "componentType": component,
            "count": int(count),
            "type": kind,
        }
        if bounds and count:
            flat = data.reshape(count, -1).astype(np.float64)
            accessor["min"] = [float(v) for v in flat.min(axis=0)]
            accessor["max"] = [float(v) for v in flat.max(axis=0)]
        accessors = self.document["accessors"]
        accessors.append(accessor)
        return len(accessors) - 1

    def data(self) -> bytes:
        return b"".join(self.parts)


def _rest_node(matrix: np.ndarray) -> tuple[dict, bool]:
    """glTF node fields for a rest transform: TRS when it decomposes exactly, else ``matrix``."""
    fields: dict[str, Any] = {}
    linear = matrix[:3, :3]
    decomposable = bool(np.allclose(matrix[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9))
    if decomposable and np.linalg.det(linear) > 0:
        t, q, s = decompose_matrix_numpy(matrix)
        rebuilt = trs_matrix_numpy(t, q, s)
        scale = max(1.0, float(np.abs(matrix).max()))
        decomposable = bool(np.abs(rebuilt - matrix).max() <= 1e-6 * scale) and bool((s > 0).all())
    else:
        decomposable = False
    if not decomposable:
        fields["matrix"] = [float(v) for v in matrix.T.reshape(-1)]
        return fields, False
    if np.abs(t).max() > 0:
        fields["translation"] = [float(v) for v in t]
    if not np.allclose(q, [0.0, 0.0, 0.0, 1.0], atol=0.0):
        fields["rotation"] = [float(v) for v in q]
    if not np.allclose(s, 1.0, atol=0.0):
        fields["scale"] = [float(v) for v in s]
    return fields, True


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _write_atomic(path: Path, payload: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as file:
            file.write(payload)
            file.flush()
            os.fsync(file.fileno())
        os.chmod(temporary, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual mode
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def write_gltf(
    path: str | Path,
    *,
    vertices: Any,
    faces: Any,
    joint_names: Sequence[str],
    parents: Any,
    rest_local: Any,
    inverse_bind_matrices: Any,
    joint_indices: Any,
    joint_weights: Any,
    animations: Iterable[Mapping[str, Any]] = (),
    normals: Any = None,
    name: str = "torchskin",
) -> Path:
    """Write a skinned, animated character as a glTF 2.0 file.

    The container follows the suffix: ``.glb`` (binary) or ``.gltf`` (JSON with the buffer as a
    base64 ``data:`` URI). Arrays may be NumPy arrays or tensors (any float dtype; stored float32).

    Args:
        path: destination, ``*.glb`` or ``*.gltf``.
        vertices: ``(V, 3)`` rest positions.
        faces: ``(F, 3)`` triangle vertex indices.
        joint_names: ``J`` names.
        parents: ``(J,)`` parent joint of each joint, ``-1`` for roots (any order without cycles).
        rest_local: ``(J, 4, 4)`` default local transforms, written as TRS when they decompose
            exactly (else as a ``matrix``, which then cannot be animated).
        inverse_bind_matrices: ``(J, 4, 4)``.
        joint_indices: ``(V, K)`` joint index per influence; ``K`` is padded to a multiple of 4
            (index 0, weight 0) and written as ``JOINTS_n``/``WEIGHTS_n`` sets.
        joint_weights: ``(V, K)`` weights, written as given (not renormalised).
        animations: dicts with ``name``, ``times (T,)`` strictly increasing seconds, and optional
            ``rotations (T, J, 4)`` wxyz, ``translations (T, J, 3)``, ``scales (T, J, 3)`` and
            ``interpolation`` (``"LINEAR"``, the default, or ``"STEP"``).
        normals: optional ``(V, 3)``.
        name: the mesh, skinned node and scene name.

    Returns:
        The path written.

    Raises:
        ShapeError: on inconsistent shapes.
        SkeletonError: on bad parents.
        WeightsError: on joint indices out of range or negative weights.
        GLTFError: on an unsupported suffix or interpolation, non-finite values, too many joints
            or an animated joint whose rest transform is not TRS-decomposable.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".glb", ".gltf"):
        raise GLTFError(f"{path}: the suffix must be .glb or .gltf, got {path.suffix!r}")
    positions = _shaped(vertices, "vertices", (None, 3), "float")
    count = positions.shape[0]
    if count == 0:
        raise ShapeError("`vertices` is empty: a glTF mesh needs at least one vertex")
    triangles = _shaped(faces, "faces", (None, 3), "int")
    if triangles.size and (triangles.min() < 0 or triangles.max() >= count):
        raise ShapeError(
            f"`faces` must index 0..{count - 1}, got {triangles.min()}..{triangles.max()}"
        )
    parent_list = [int(p) for p in _shaped(parents, "parents", (None,), "int")]
    joints = len(parent_list)
    if joints == 0:
        raise SkeletonError("`parents` is empty: a skin needs at least one joint")
    topological_order(parent_list)  # raises SkeletonError on bad indices or cycles
    names = [str(n) for n in joint_names]
    if len(names) != joints:
        raise ShapeError(f"`joint_names` has {len(names)} names for J={joints} joints")
    local = _shaped(rest_local, "rest_local", (joints, 4, 4), "float")
    ibm = _shaped(inverse_bind_matrices, "inverse_bind_matrices", (joints, 4, 4), "float")
    index = _shaped(joint_indices, "joint_indices", (count, None), "int")
    weight = _shaped(joint_weights, "joint_weights", (count, index.shape[1]), "float")
    if index.size and (index.min() < 0 or index.max() >= joints):
        raise WeightsError(
            f"`joint_indices` must index 0..{joints - 1}, got {index.min()}..{index.max()}"
        )
    if (weight < 0).any():
        raise WeightsError(f"`joint_weights` holds {int((weight < 0).sum())} negative values")
    if joints > 65536:
        raise GLTFError(f"glTF JOINTS_n hold at most 65536 joints, got {joints}")
    normal = None if normals is None else _shaped(normals, "normals", (count, 3), "float")

    slots = max(4, -(-index.shape[1] // 4) * 4)
    padded_index = np.zeros((count, slots), dtype=np.int64)
    padded_weight = np.zeros((count, slots), dtype=np.float64)
    padded_index[:, : index.shape[1]] = index
    padded_weight[:, : weight.shape[1]] = weight

    document: dict[str, Any] = {
        "asset": {"version": "2.0", "generator": "torchskin"},
        "scene": 0,
    }
    blob = _Blob(document)
    attributes = {"POSITION": blob.add(positions, _FLOAT, "VEC3", _ARRAY_BUFFER, bounds=True)}
    if normal is not None:
        attributes["NORMAL"] = blob.add(normal, _FLOAT, "VEC3", _ARRAY_BUFFER)
    joint_type = _UBYTE if joints <= 256 else _USHORT
    for n in range(slots // 4):
        block = slice(4 * n, 4 * n + 4)
        attributes[f"JOINTS_{n}"] = blob.add(
            padded_index[:, block], joint_type, "VEC4", _ARRAY_BUFFER
        )
        attributes[f"WEIGHTS_{n}"] = blob.add(
            padded_weight[:, block], _FLOAT, "VEC4", _ARRAY_BUFFER
        )
    primitive: dict[str, Any] = {"attributes": attributes, "mode": 4}
    if triangles.size:
        index_type = _USHORT if count <= 65535 else _UINT
        primitive["indices"] = blob.add(
            triangles.reshape(-1, 1), index_type, "SCALAR", _ELEMENT_ARRAY_BUFFER
        )
    else:
        primitive["mode"] = 0  # no faces: write the vertices as points
    ibm_accessor = blob.add(ibm.transpose(0, 2, 1).reshape(joints, 16), _FLOAT, "MAT4")

    nodes: list[dict[str, Any]] = []
    trs_ok: list[bool] = []
    for j in range(joints):
        fields, is_trs = _rest_node(local[j])
        node = {"name": names[j], **fields}
        children = [c for c in range(joints) if parent_list[c] == j]
        if children:
            node["children"] = children
        nodes.append(node)
        trs_ok.append(is_trs)
    nodes.append({"name": name, "mesh": 0, "skin": 0})
    roots = [j for j in range(joints) if parent_list[j] == -1]
    document["scenes"] = [{"name": name, "nodes": roots + [joints]}]
    document["nodes"] = nodes
    document["meshes"] = [{"name": name, "primitives": [primitive]}]
    document["skins"] = [
        {
            "name": name,
            "joints": list(range(joints)),
            "skeleton": roots[0],
            "inverseBindMatrices": ibm_accessor,
        }
    ]

    written_animations = []
    for a, animation in enumerate(animations):
        written_animations.append(_animation(blob, animation, a, joints, trs_ok))
    if written_animations:
        document["animations"] = written_animations

    _write_atomic(path, _serialize(document, blob, suffix))
    return path


def _serialize(document: dict[str, Any], blob: _Blob, suffix: str) -> bytes:
    """The file bytes: GLB (JSON + BIN chunks) or ``.gltf`` JSON with a base64 buffer."""
    binary = blob.data()
    buffer: dict[str, Any] = {"byteLength": len(binary)}
    if suffix == ".gltf":
        buffer["uri"] = "data:application/octet-stream;base64," + base64.b64encode(binary).decode()
    document["buffers"] = [buffer]
    text = json.dumps(document, separators=(",", ":")).encode("utf-8")
    if suffix == ".gltf":
        return text
    text += b" " * ((-len(text)) % 4)
    chunks = struct.pack("<II", len(text), 0x4E4F534A) + text
    chunks += struct.pack("<II", len(binary), 0x004E4942) + binary
    return struct.pack("<4sII", b"glTF", 2, 12 + len(chunks)) + chunks


def _animation(
    blob: _Blob, animation: Mapping[str, Any], a: int, joints: int, trs_ok: list[bool]
) -> dict[str, Any]:
    label = f"animations[{a}]"
    if not isinstance(animation, Mapping) or "times" not in animation:
        raise ShapeError(f"{label} must be a dict with `times`")
    times = _shaped(animation["times"], f"{label}.times", (None,), "float")
    frames = times.shape[0]
    if frames == 0:
        raise ShapeError(f"{label}.times is empty")
    if frames > 1 and not (np.diff(times) > 0).all():
        raise GLTFError(f"{label}.times must be strictly increasing")
    interpolation = str(animation.get("interpolation", "LINEAR")).upper()
    if interpolation not in ("LINEAR", "STEP"):
        raise GLTFError(f"{label}: interpolation must be LINEAR or STEP, got {interpolation!r}")
    samplers: list[dict[str, Any]] = []
    channels: list[dict[str, Any]] = []
    input_accessor = blob.add(times.reshape(-1, 1), _FLOAT, "SCALAR", bounds=True)
    for key, path_name, width in (
        ("translations", "translation", 3),
        ("rotations", "rotation", 4),
        ("scales", "scale", 3),
    ):
        if animation.get(key) is None:
            continue
        values = _shaped(animation[key], f"{label}.{key}", (frames, joints, width), "float")
        if path_name == "rotation":
            norm = np.linalg.norm(values, axis=-1, keepdims=True)
            if (norm == 0).any():
                raise GLTFError(f"{label}.rotations holds zero quaternions")
            values = values / norm
            values = np.concatenate([values[..., 1:], values[..., :1]], axis=-1)  # wxyz -> xyzw
        for j in range(joints):
            if not trs_ok[j]:
                raise GLTFError(
                    f"{label} animates joint {j}, whose rest transform is not a TRS (shear or "
                    "reflection); glTF cannot animate a node given by a matrix"
                )
            output = blob.add(values[:, j], _FLOAT, "VEC4" if width == 4 else "VEC3")
            samplers.append(
                {"input": input_accessor, "output": output, "interpolation": interpolation}
            )
            channels.append(
                {"sampler": len(samplers) - 1, "target": {"node": j, "path": path_name}}
            )
    result: dict[str, Any] = {
        "name": str(animation.get("name", f"animation_{a}")),
        "samplers": samplers,
        "channels": channels,
    }
    if not channels:
        raise GLTFError(f"{label} has no rotations, translations or scales")
    return result


# ---------------------------------------------------------------------- posed animations
def _vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit area-weighted vertex normals ``(..., V, 3)`` of arrays (zero where a vertex has no
    face): :func:`torchskin.functional.normals.vertex_normals`."""
    points = torch.from_numpy(np.ascontiguousarray(vertices))
    return vertex_normals(points, torch.from_numpy(np.asarray(faces, dtype=np.int64))).numpy()


def _frames(vertices: Any, faces: Any, times: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    frames = _shaped(vertices, "vertices", (None, None, 3), "float")
    count, size = frames.shape[:2]
    if count == 0 or size == 0:
        raise ShapeError(f"`vertices` must hold at least one frame and vertex, got {frames.shape}")
    triangles = _shaped(faces, "faces", (None, 3), "int")
    if triangles.size and (triangles.min() < 0 or triangles.max() >= size):
        raise ShapeError(
            f"`faces` must index 0..{size - 1}, got {triangles.min()}..{triangles.max()}"
        )
    stamps = _shaped(times, "times", (count,), "float")
    if count > 1 and not (np.diff(stamps) > 0).all():
        raise GLTFError("`times` must be strictly increasing")
    return frames, triangles, stamps


def _interpolation(value: str) -> str:
    interpolation = str(value).upper()
    if interpolation not in ("LINEAR", "STEP"):
        raise GLTFError(f"interpolation must be LINEAR or STEP, got {value!r}")
    return interpolation


def write_morph_animation(
    path: str | Path,
    vertices: Any,
    faces: Any,
    times: Any,
    *,
    base: Any = None,
    normals: bool = True,
    interpolation: str = "LINEAR",
    skin: bool = True,
    name: str = "torchskin",
    clip_name: str = "posed",
) -> Path:
    """Write posed frames as a glTF 2.0 mesh whose morph targets replay them.

    Frame ``k`` becomes morph target ``k`` (``POSITION`` deltas from ``base``, and ``NORMAL``
    deltas with ``normals``), and one animation drives the mesh's ``weights`` with the one-hot
    vector ``e_k`` at ``times[k]``: ``LINEAR`` blends neighbouring frames linearly, ``STEP`` holds
    each frame. Only two targets are ever active, so viewers that cap the number of active
    morph targets play it too. With ``skin`` the mesh also carries a one-joint skin (an identity
    root joint, every weight on it), which changes nothing in a viewer and lets loaders that
    read skinned characters, :func:`torchskin.io.load` among them, read the file; the
    animation then comes back as :meth:`~torchskin.io.Character.rest_vertices_at`. The file is
    ``T`` times the mesh's size (plus ``T**2`` weight keys).

    Args:
        path: destination, ``*.glb`` or ``*.gltf``.
        vertices: ``(T, V, 3)`` posed positions.
        faces: ``(F, 3)`` triangles.
        times: ``(T,)`` strictly increasing seconds.
        base: ``(V, 3)`` the mesh's own positions (shown without the animation); default the
            first frame.
        normals: write area-weighted vertex normals and their per-frame deltas.
        interpolation: ``"LINEAR"`` or ``"STEP"``.
        skin: add the one-joint skin.
        name: mesh, node and scene name.
        clip_name: the animation's name.

    Returns:
        The path written (atomically).

    Raises:
        ShapeError: on inconsistent shapes.
        GLTFError: on a bad suffix or interpolation, non-finite values or times not increasing.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".glb", ".gltf"):
        raise GLTFError(f"{path}: the suffix must be .glb or .gltf, got {path.suffix!r}")
    frames, triangles, stamps = _frames(vertices, faces, times)
    interpolation = _interpolation(interpolation)
    count, size = frames.shape[:2]
    rest = frames[0] if base is None else _shaped(base, "base", (size, 3), "float")
    # Deltas are taken from the float32 values a reader sees, so base + delta rounds back to
    # (the float32 of) each frame as closely as float32 allows.
    rest32 = rest.astype(np.float32).astype(np.float64)
    document: dict[str, Any] = {"asset": {"version": "2.0", "generator": "torchskin"}, "scene": 0}
    blob = _Blob(document)
    attributes = {"POSITION": blob.add(rest32, _FLOAT, "VEC3", _ARRAY_BUFFER, bounds=True)}
    rest_normals = frame_normals = None
    if normals and triangles.size:
        rest_normals = _vertex_normals(rest32, triangles).astype(np.float32).astype(np.float64)
        frame_normals = _vertex_normals(frames, triangles)
        attributes["NORMAL"] = blob.add(rest_normals, _FLOAT, "VEC3", _ARRAY_BUFFER)
    if skin:
        attributes["JOINTS_0"] = blob.add(np.zeros((size, 4)), _UBYTE, "VEC4", _ARRAY_BUFFER)
        attributes["WEIGHTS_0"] = blob.add(
            np.tile([1.0, 0.0, 0.0, 0.0], (size, 1)), _FLOAT, "VEC4", _ARRAY_BUFFER
        )
    targets = []
    for k in range(count):
        target = {
            "POSITION": blob.add(frames[k] - rest32, _FLOAT, "VEC3", _ARRAY_BUFFER, bounds=True)
        }
        if frame_normals is not None:
            target["NORMAL"] = blob.add(frame_normals[k] - rest_normals, _FLOAT, "VEC3")
        targets.append(target)
    primitive: dict[str, Any] = {"attributes": attributes, "targets": targets, "mode": 4}
    if triangles.size:
        primitive["indices"] = blob.add(
            triangles.reshape(-1, 1),
            _USHORT if size <= 65535 else _UINT,
            "SCALAR",
            _ELEMENT_ARRAY_BUFFER,
        )
    else:
        primitive["mode"] = 0
    labels = [f"frame_{k:04d}" for k in range(count)]
    document["meshes"] = [
        {
            "name": name,
            "primitives": [primitive],
            "weights": [0.0] * count,
            "extras": {"targetNames": labels},
        }
    ]
    mesh_node: dict[str, Any] = {"name": name, "mesh": 0}
    nodes = [mesh_node]
    if skin:
        nodes.append({"name": f"{name}_root"})
        mesh_node["skin"] = 0
        ibm = blob.add(np.eye(4).reshape(1, 16), _FLOAT, "MAT4")
        document["skins"] = [{"name": name, "joints": [1], "inverseBindMatrices": ibm}]
    document["nodes"] = nodes
    document["scenes"] = [{"name": name, "nodes": list(range(len(nodes)))}]
    input_accessor = blob.add(stamps.reshape(-1, 1), _FLOAT, "SCALAR", bounds=True)
    output_accessor = blob.add(np.eye(count).reshape(-1, 1), _FLOAT, "SCALAR")
    document["animations"] = [
        {
            "name": clip_name,
            "samplers": [
                {"input": input_accessor, "output": output_accessor, "interpolation": interpolation}
            ],
            "channels": [{"sampler": 0, "target": {"node": 0, "path": "weights"}}],
        }
    ]
    _write_atomic(path, _serialize(document, blob, suffix))
    return path


def write_mesh_sequence(
    path: str | Path, vertices: Any, faces: Any, times: Any, *, name: str = "torchskin"
) -> Path:
    """Write posed frames as one glTF 2.0 file holding a mesh per frame, shown one at a time.

    Node ``k`` holds frame ``k``; a ``STEP`` animation of the nodes' scales shows node ``k``
    (scale 1) from ``times[k]`` until the next frame and hides the others (scale 0), a
    "flipbook" every viewer plays. Without the animation only frame 0 shows. Readers that take
    the meshes (``trimesh.load``) get the ``T`` frames as separate geometries.

    Args:
        path: destination, ``*.glb`` or ``*.gltf``.
        vertices: ``(T, V, 3)`` posed positions.
        faces: ``(F, 3)`` triangles, shared by the frames.
        times: ``(T,)`` strictly increasing seconds.
        name: scene name; nodes and meshes are ``{name}_frame_{k:04d}``.

    Returns:
        The path written (atomically).

    Raises:
        ShapeError: on inconsistent shapes.
        GLTFError: on a bad suffix, non-finite values or times not increasing.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".glb", ".gltf"):
        raise GLTFError(f"{path}: the suffix must be .glb or .gltf, got {path.suffix!r}")
    frames, triangles, stamps = _frames(vertices, faces, times)
    count, size = frames.shape[:2]
    document: dict[str, Any] = {"asset": {"version": "2.0", "generator": "torchskin"}, "scene": 0}
    blob = _Blob(document)
    indices = None
    if triangles.size:
        indices = blob.add(
            triangles.reshape(-1, 1),
            _USHORT if size <= 65535 else _UINT,
            "SCALAR",
            _ELEMENT_ARRAY_BUFFER,
        )
    meshes, nodes, samplers, channels = [], [], [], []
    input_accessor = blob.add(stamps.reshape(-1, 1), _FLOAT, "SCALAR", bounds=True)
    visible = np.eye(count)
    for k in range(count):
        label = f"{name}_frame_{k:04d}"
        attributes = {"POSITION": blob.add(frames[k], _FLOAT, "VEC3", _ARRAY_BUFFER, bounds=True)}
        if triangles.size:
            attributes["NORMAL"] = blob.add(
                _vertex_normals(frames[k], triangles), _FLOAT, "VEC3", _ARRAY_BUFFER
            )
        primitive: dict[str, Any] = {
            "attributes": attributes,
            "mode": 4 if indices is not None else 0,
        }
        if indices is not None:
            primitive["indices"] = indices
        meshes.append({"name": label, "primitives": [primitive]})
        node: dict[str, Any] = {"name": label, "mesh": k}
        if k:
            node["scale"] = [0.0, 0.0, 0.0]
        nodes.append(node)
        scales = np.repeat(visible[:, k : k + 1], 3, axis=1)  # (T, 3)
        samplers.append(
            {
                "input": input_accessor,
                "output": blob.add(scales, _FLOAT, "VEC3"),
                "interpolation": "STEP",
            }
        )
        channels.append({"sampler": k, "target": {"node": k, "path": "scale"}})
    document["meshes"] = meshes
    document["nodes"] = nodes
    document["scenes"] = [{"name": name, "nodes": list(range(count))}]
    document["animations"] = [{"name": "frames", "samplers": samplers, "channels": channels}]
    _write_atomic(path, _serialize(document, blob, suffix))
    return path


def check_animation(path: str | Path, vertices: Any, times: Any) -> float:
    """Read a file of :func:`write_morph_animation` back and compare it with the frames.

    Loads ``path`` with :func:`torchskin.io.load` (the file needs its one-joint skin), samples
    its first clip at ``times`` and returns the largest distance to ``vertices``.

    Args:
        path: the written ``.glb``/``.gltf``.
        vertices: ``(T, V, 3)`` the frames that were written.
        times: ``(T,)`` their times.

    Returns:
        ``max |read - vertices|`` (float32 storage: about 1e-7 of the model's size).

    Raises:
        GLTFError: when the file holds no clip or a different number of vertices.
    """
    from .character import load

    frames = _shaped(vertices, "vertices", (None, None, 3), "float")
    character = load(path)
    if not character.clips:
        raise GLTFError(f"{path}: holds no animation to check")
    if character.num_vertices != frames.shape[1]:
        raise GLTFError(
            f"{path}: holds {character.num_vertices} vertices, expected {frames.shape[1]}"
        )
    stamps = torch.as_tensor(_shaped(times, "times", (frames.shape[0],), "float"))
    read = character.rest_vertices_at(character.clips[0], stamps).to(torch.float64).numpy()
    return float(np.abs(read - frames).max())
