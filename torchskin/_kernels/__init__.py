"""Fused CPU kernels (``skinning.c``, ``implicit.c``), compiled on first use, with the plain PyTorch
path beside.

The C source ships with the package and is compiled once per machine with the system C compiler
(``cc``/``gcc``, ``-O3 -march=native -fopenmp``) into the torchskin cache
(``$TORCHSKIN_KERNEL_CACHE``, else ``$TORCHSKIN_CACHE/kernels``, else
``~/.cache/torchskin/kernels``), under a name hashed from the source, the flags, the compiler and
the CPU, and loaded with :mod:`ctypes` (no torch headers, about a second to build). The library
links ``libgomp.so.1``, the soname of the OpenMP runtime torch itself loads, so both share one
thread pool instead of two spinning against each other.

The kernels are used only where they are exact replacements: CPU tensors of dtype float32 or
float64, unbatched rest data, outside ``torch.func`` transforms and ``torch.compile`` tracing.
Everything else, and every machine without a compiler, takes the PyTorch path, which gives the
same results to round-off (tests compare the two). ``TORCHSKIN_KERNELS=0`` turns them off;
:func:`use_kernels` does the same in a ``with`` block.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import weakref
from collections.abc import Iterator
from pathlib import Path

import torch

from . import output_cache

__all__ = [
    "available",
    "inference_available",
    "wants_grad",
    "use_kernels",
    "kernels_enabled",
    "lbs_forward",
    "dqs_forward",
    "dqs_blend",
    "dqs_bone_terms",
    "dqs_bone_terms_backward",
    "formula_backward",
    "fk_forward",
    "hrbf_table",
    "hrbf_forward",
    "implicit_field",
    "implicit_project",
    "posed_table",
    "smooth_contacts",
    "vertex_normals",
]

_HERE = Path(__file__).parent
_SOURCES = (_HERE / "skinning.c", _HERE / "implicit.c", _HERE / "mesh.c")
_HEADERS = (_HERE / "implicit_body.h",)
_FLAGS = (
    "-O3",
    "-march=native",
    "-fno-math-errno",
    # -std=c11 alone turns contraction off: fused multiply-adds are 1.1-1.2x on the LBS loops.
    "-ffp-contract=fast",
    # No floating-point traps are ever enabled, and without this GCC keeps every loop with a
    # comparison (clamps, the DQS sign test) scalar on AVX2: DQS 3x, its backward 2.5x on Zen 3.
    "-fno-trapping-math",
    "-fopenmp",
    "-shared",
    "-fPIC",
    "-std=c11",
    "-lm",
)
if platform.machine().lower() in ("x86_64", "amd64"):
    # GCC and clang default to 256-bit vectors even on AVX-512 parts; the pose loops of 16 and
    # 32 floats fill 512-bit ones (1.1-1.2x measured); a no-op without AVX-512.
    _FLAGS = (*_FLAGS[:-1], "-mprefer-vector-width=512", _FLAGS[-1])
_LOCK = threading.Lock()
_STATE: dict = {"loaded": False, "library": None, "error": None}
_ENABLED = [os.environ.get("TORCHSKIN_KERNELS", "1").strip().lower() not in ("0", "false", "no")]
# Below this many multiply-adds a call runs on one thread: a fork/join costs a few microseconds.
_PARALLEL_MIN_WORK = 1 << 16
# Below this many poses the forward blends each vertex's 3x4 matrix first (pose-major layout);
# from it on it vectorises across poses.
_FEW_POSES = 4
# Bones whose 3x3 differs from its polar rotation by at most this many ulps count as rigid.
_RIGID_ROUNDING = 16


def _cache_dir() -> Path:
    if os.environ.get("TORCHSKIN_KERNEL_CACHE"):
        return Path(os.environ["TORCHSKIN_KERNEL_CACHE"])
    if os.environ.get("TORCHSKIN_CACHE"):
        return Path(os.environ["TORCHSKIN_CACHE"]) / "kernels"
    return Path.home() / ".cache" / "torchskin" / "kernels"


def _cpu_signature() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor()


def _build(compiler: str) -> Path:
    source = b"\0".join(path.read_bytes() for path in (*_SOURCES, *_HEADERS))
    version = subprocess.run(
        [compiler, "--version"], capture_output=True, text=True, timeout=30
    ).stdout
    key = hashlib.sha256(
        b"\0".join([source, " ".join(_FLAGS).encode(), version.encode(), _cpu_signature().encode()])
    ).hexdigest()[:16]
    target = _cache_dir() / f"torchskin_kernels_{key}.so"
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".build.", suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        result = subprocess.run(
            [compiler, *_FLAGS, "-o", tmp, *(str(path) for path in _SOURCES)],
            capture_output=True,
            text=True,
            timeout=120,
        )
        if result.returncode != 0:
            raise OSError(f"compiling the kernels failed: {result.stderr.strip()[:500]}")
        os.replace(tmp, target)  # atomic: concurrent builders never see a partial library
    finally:
        Path(tmp).unlink(missing_ok=True)
    return target


def _declare(library: ctypes.CDLL) -> None:
    i64, ptr, cint = ctypes.c_int64, ctypes.c_void_p, ctypes.c_int
    for suffix, real in (("f32", ctypes.c_float), ("f64", ctypes.c_double)):
        getattr(library, f"lbs_forward_{suffix}").argtypes = [i64] * 5 + [ptr] * 5 + [cint]
        getattr(library, f"lbs_forward_few_{suffix}").argtypes = [i64] * 4 + [ptr] * 5 + [cint]
        getattr(library, f"lbs_backward_{suffix}").argtypes = [i64] * 5 + [ptr] * 9 + [cint]
        getattr(library, f"lbs_backward_few_{suffix}").argtypes = [i64] * 4 + [ptr] * 9 + [cint]
        getattr(library, f"dqs_forward_{suffix}").argtypes = (
            [i64] * 5 + [ptr] * 4 + [cint] + [ptr] * 2 + [real] + [ptr] + [cint]
        )
        getattr(library, f"dqs_bone_terms_{suffix}").argtypes = [i64] * 3 + [ptr] * 3 + [cint] * 2
        getattr(library, f"dqs_forward_few_{suffix}").argtypes = (
            [i64] * 4 + [ptr] * 4 + [cint] + [ptr] * 2 + [real] + [ptr] + [cint]
        )
        getattr(library, f"dqs_backward_{suffix}").argtypes = (
            [i64] * 5 + [ptr] * 4 + [cint] + [ptr] * 2 + [cint] + [real] + [ptr] * 5 + [cint]
        )
        getattr(library, f"dqs_backward_{suffix}").restype = None
        getattr(library, f"dqs_bone_terms_backward_{suffix}").argtypes = (
            [i64] * 2 + [ptr] * 5 + [cint]
        )
        getattr(library, f"dqs_bone_terms_backward_{suffix}").restype = None
        getattr(library, f"fk_forward_{suffix}").argtypes = [i64] * 2 + [ptr] * 3 + [cint]
        getattr(library, f"hrbf_eval_{suffix}").argtypes = (
            [i64] * 3 + [ptr] * 3 + [real] + [ptr] * 2 + [cint]
        )
        getattr(library, f"hrbf_eval_{suffix}").restype = None
        getattr(library, f"hrbf_eval_coefficients_{suffix}").argtypes = (
            [i64] * 3 + [ptr] * 5 + [real] + [ptr] * 2 + [cint]
        )
        getattr(library, f"hrbf_eval_coefficients_{suffix}").restype = cint
        getattr(library, f"hrbf_pack_{suffix}").argtypes = [i64] * 2 + [ptr] * 4
        getattr(library, f"hrbf_pack_{suffix}").restype = None
        getattr(library, f"fk_forward_{suffix}").restype = None
        getattr(library, f"dqs_forward_rigid_{suffix}").argtypes = getattr(
            library, f"dqs_forward_{suffix}"
        ).argtypes
        getattr(library, f"dqs_forward_few_rigid_{suffix}").argtypes = getattr(
            library, f"dqs_forward_few_{suffix}"
        ).argtypes
        getattr(library, f"dqs_forward_few_auto_{suffix}").argtypes = (
            [i64] * 4 + [ptr] * 4 + [cint] + [ptr] + [real, ctypes.c_double] + [ptr] + [cint]
        )
        getattr(library, f"dqs_forward_few_auto_{suffix}").restype = cint
        kinds = (
            "lbs_forward",
            "lbs_forward_few",
            "lbs_backward",
            "lbs_backward_few",
            "dqs_forward",
            "dqs_forward_rigid",
            "dqs_forward_few",
            "dqs_forward_few_rigid",
        )
        for kind in kinds:
            getattr(library, f"{kind}_{suffix}").restype = None
        getattr(library, f"dqs_bone_terms_{suffix}").restype = ctypes.c_double
        getattr(library, f"implicit_field_{suffix}").argtypes = (
            [i64] * 5 + [ptr] * 6 + [real] * 2 + [ptr] * 3 + [cint]
        )
        getattr(library, f"implicit_field_{suffix}").restype = None
        getattr(library, f"implicit_project_{suffix}").argtypes = (
            [i64] * 5 + [ptr] * 6 + [real] + [ptr] * 14 + [cint]
        )
        getattr(library, f"implicit_project_{suffix}").restype = cint
        getattr(library, f"implicit_finish_{suffix}").argtypes = (
            [i64] * 5 + [ptr] * 6 + [real] * 2 + [ptr] * 8 + [i64] * 2 + [ptr] * 2 + [cint]
        )
        getattr(library, f"implicit_finish_{suffix}").restype = cint
        getattr(library, f"posed_table_{suffix}").argtypes = [i64] * 3 + [ptr] * 6
        getattr(library, f"posed_table_{suffix}").restype = i64
        getattr(library, f"smooth_contacts_{suffix}").argtypes = (
            [i64] * 2 + [ptr] * 6 + [i64] * 2 + [ptr] + [cint]
        )
        getattr(library, f"smooth_contacts_{suffix}").restype = cint
        getattr(library, f"vertex_normals_{suffix}").argtypes = (
            [i64] * 4 + [ptr] * 3 + [real] + [ptr] + [cint]
        )
        getattr(library, f"vertex_normals_{suffix}").restype = None


def _declare_helpers(library: ctypes.CDLL) -> None:
    library.advise_huge_pages.argtypes = [ctypes.c_void_p, ctypes.c_int64]
    library.advise_huge_pages.restype = None


def _library() -> ctypes.CDLL | None:
    if _STATE["loaded"]:
        return _STATE["library"]
    with _LOCK:
        if not _STATE["loaded"]:
            compiler = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
            try:
                if compiler is None:
                    raise OSError("no C compiler (cc or gcc) on PATH")
                library = ctypes.CDLL(str(_build(compiler)))
                _declare(library)
                _declare_helpers(library)
                _STATE["library"] = library
            except (OSError, subprocess.SubprocessError, AttributeError) as error:
                _STATE["error"] = str(error)
            _STATE["loaded"] = True
    return _STATE["library"]


def kernels_enabled() -> bool:
    """Whether the fused kernels may be used (``TORCHSKIN_KERNELS`` and :func:`use_kernels`)."""
    return _ENABLED[0]


@contextlib.contextmanager
def use_kernels(enabled: bool) -> Iterator[None]:
    """Turn the fused kernels on or off inside a ``with`` block (e.g. to compare the paths)."""
    previous = _ENABLED[0]
    _ENABLED[0] = bool(enabled)
    try:
        yield
    finally:
        _ENABLED[0] = previous


def _in_transform() -> bool:
    if torch.compiler.is_compiling():
        return True
    try:
        return torch._C._functorch.peek_interpreter_stack() is not None
    except AttributeError:  # pragma: no cover - older torch
        return False


def available(*tensors: torch.Tensor) -> bool:
    """Whether the fused kernels can replace the PyTorch path for these tensors."""
    if not _ENABLED[0] or _in_transform():
        return False
    for tensor in tensors:  # is_cpu, not .device: a one-pose call is ~70 us, each check counts
        if not tensor.is_cpu:
            return False
        if tensor.dtype.is_floating_point and tensor.dtype not in _KERNEL_FLOATS:
            return False
    return _library() is not None


_KERNEL_FLOATS = (torch.float32, torch.float64)
# Outputs from this size on ask for transparent huge pages (see advise_huge_pages in the C file).
_HUGE_OUTPUT_BYTES = 16 << 20


def _empty_output(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """An output buffer the kernel overwrites in full: a large one from the output cache (the
    block of a freed output of the same size, its pages already mapped) or on huge pages, so
    first touches fault 512x less."""
    out = output_cache.empty(shape, dtype)
    if out is None:
        out = torch.empty(shape, dtype=dtype)
    size = out.numel() * out.element_size()
    if size >= _HUGE_OUTPUT_BYTES:
        _library().advise_huge_pages(out.data_ptr(), size)
    return out


def wants_grad(*tensors: torch.Tensor) -> bool:
    """Whether autograd would record a call on these tensors."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def inference_available(*tensors: torch.Tensor) -> bool:
    """:func:`available`, for the kernels without a backward: no gradient wanted either."""
    return not wants_grad(*tensors) and available(*tensors)


def _threads(work: int) -> int:
    return 1 if work < _PARALLEL_MIN_WORK else torch.get_num_threads()


def _suffix(dtype: torch.dtype) -> str:
    return "f32" if dtype == torch.float32 else "f64"


# Poses per block of the pose-vectorised kernels (PB in skinning.c): a block's per-joint table
# (J x 12 x 32 floats) stays in cache while the vertices gather from it.
_POSE_BLOCK = 32


# DQS keeps 8 accumulators per pose: at 32 poses they and the loaded rows overflow the 32 vector
# registers; 16 fit (SMPL x 128: 1.4x faster measured, 100k x 128 the same).
_DQS_POSE_BLOCK = 16


def _pose_width(poses: int, block: int = _POSE_BLOCK) -> int:
    return min(poses, block)


def _blocked(x: torch.Tensor, width: int) -> torch.Tensor:
    """``(B, J, C) -> (ceil(B / width), J, C, width)``, zero-padded: poses innermost, in blocks."""
    poses, joints, channels = x.shape
    blocks = -(-poses // width)
    if blocks * width != poses:
        x = torch.cat([x, x.new_zeros(blocks * width - poses, joints, channels)])
    return x.reshape(blocks, width, joints, channels).permute(0, 2, 3, 1).contiguous()


def _unblocked(x: torch.Tensor, poses: int) -> torch.Tensor:
    """The inverse of :func:`_blocked`: ``(blocks, J, C, width) -> (B, J, C)``."""
    blocks, joints, channels, width = x.shape
    return x.permute(0, 3, 1, 2).reshape(blocks * width, joints, channels)[:poses]


def _pose_minor_affine(transforms: torch.Tensor) -> torch.Tensor:
    """``(B, J, 4, 4) -> (blocks, J, 12, width)``: each top 3x4 block row-major, poses blocked."""
    count, joints = transforms.shape[:2]
    affine = transforms[:, :, :3, :].reshape(count, joints, 12)
    return _blocked(affine, _pose_width(count))


class _NoContext:
    """Stands in for the autograd context when the forward runs without autograd."""

    reference = None

    @staticmethod
    def save_for_backward(*tensors: torch.Tensor) -> None:
        pass


class _FusedLBS(torch.autograd.Function):
    """LBS over each vertex's influences; backward for the vertices, weights and transforms."""

    @staticmethod
    def forward(ctx, verts, weights, indices, transforms, out=None):  # noqa: ANN001, ANN205
        poses, joints = transforms.shape[:2]
        count, k = weights.shape
        if out is None:
            out = _empty_output((poses, count, 3), verts.dtype)
        dims: tuple[int, ...] = (count, k, joints, poses)
        if poses < _FEW_POSES:
            affine = transforms.contiguous()  # (B, J, 4, 4): the kernel reads the 3x4 part
            kernel = "lbs_forward_few"
        else:
            affine = _pose_minor_affine(transforms)  # (blocks, J, 12, width)
            kernel = "lbs_forward"
            dims = dims + (affine.shape[-1],)
        getattr(_library(), f"{kernel}_{_suffix(verts.dtype)}")(
            *dims,
            verts.data_ptr(),
            weights.data_ptr(),
            indices.data_ptr(),
            affine.data_ptr(),
            out.data_ptr(),
            _threads(count * k * poses * 12),
        )
        ctx.save_for_backward(verts, weights, indices, transforms)
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):  # noqa: ANN001, ANN205
        verts, weights, indices, transforms = ctx.saved_tensors
        need_verts, need_weights, _, need_affine = ctx.needs_input_grad
        poses, joints = transforms.shape[:2]
        count, k = weights.shape
        few = poses < _FEW_POSES
        if few:
            affine = transforms[:, :, :3, :].contiguous()  # (B, J, 12)
            dims: tuple[int, ...] = (count, k, joints, poses)
        else:
            affine = _pose_minor_affine(transforms)  # (blocks, J, 12, width)
            dims = (count, k, joints, poses, affine.shape[-1])
        grad = grad.contiguous()
        threads = _threads(count * k * poses * 36)
        grad_verts = torch.empty_like(verts) if need_verts else None
        grad_weights = torch.empty_like(weights) if need_weights else None
        grad_affine = torch.empty_like(affine) if need_affine else None
        scratch = torch.empty((threads * affine.numel()) if need_affine else 1, dtype=verts.dtype)

        def pointer(tensor: torch.Tensor | None) -> int | None:
            return None if tensor is None else tensor.data_ptr()

        kernel = "lbs_backward_few" if few else "lbs_backward"
        getattr(_library(), f"{kernel}_{_suffix(verts.dtype)}")(
            *dims,
            verts.data_ptr(),
            weights.data_ptr(),
            indices.data_ptr(),
            affine.data_ptr(),
            grad.data_ptr(),
            pointer(grad_affine),
            pointer(grad_weights),
            pointer(grad_verts),
            scratch.data_ptr(),
            threads,
        )
        grad_transforms = None
        if need_affine:
            blocks = grad_affine if few else _unblocked(grad_affine, poses)
            grad_transforms = torch.zeros_like(transforms)
            grad_transforms[:, :, :3, :] = blocks.reshape(poses, joints, 3, 4)
        return grad_verts, grad_weights, None, grad_transforms


def lbs_forward(
    verts: torch.Tensor,
    weights: torch.Tensor,
    indices: torch.Tensor,
    transforms: torch.Tensor,
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """Fused LBS: ``verts (V, 3)``, ``weights (V, K)``, ``indices (V, K)``, ``transforms
    (B, J, 4, 4)`` -> ``(B, V, 3)``; differentiable (single order) in all but ``indices``.

    ``out``: a contiguous ``(B, V, 3)`` CPU buffer of the same dtype to write into (inference
    only: no autograd through it), which saves the page faults of a fresh output.
    Callers check the inputs (shapes, dtypes, index range, ``out``) before; see
    :func:`available`.
    """
    inputs = (verts.contiguous(), weights.contiguous(), indices.long().contiguous(), transforms)
    if wants_grad(verts, weights, transforms):
        return _FusedLBS.apply(*inputs)
    # inference: no autograd node, no saved tensors
    return _FusedLBS.forward(_NoContext, *inputs, out)


def dqs_forward(
    verts: torch.Tensor,
    weights: torch.Tensor,
    indices: torch.Tensor,
    pivots: torch.Tensor | None,
    transforms: torch.Tensor | None,
    eps: float,
    terms: tuple[torch.Tensor, torch.Tensor] | None = None,
    rigid: bool = False,
) -> torch.Tensor:
    """Fused DQS with the ``blender`` rule (no autograd: see :func:`dqs_blend` for gradients).

    Args:
        verts: ``(V, 3)``; weights, indices: ``(V, K)``.
        pivots: ``(V,)`` pivot joint per vertex, or ``None`` for the running pivot.
        transforms: ``(B, J, 4, 4)`` skinning transforms; their bone terms (polar rotation, its
            quaternion and ``G_j``) are computed by the kernel unless ``terms`` are given (then
            ``transforms`` may be None).
        eps: clamp of the squared real-part norm.
        terms: optional ``(real (B, J, 4), dual (B, J, 16))`` of
            :func:`torchskin.functional.dqs._bone_terms` (e.g. with bind frames).
        rigid: with ``terms``, blend only each ``G_j``'s translation column (every bone a
            rotation to round-off, as :func:`dqs_bone_terms` reports).

    Returns:
        ``(B, V, 3)``.
    """
    poses, joints = (transforms if terms is None else terms[0]).shape[:2]
    count, k = weights.shape
    suffix = _suffix(verts.dtype)
    library = _library()
    # Every tensor whose pointer goes to C is held by a name until the call returns: a temporary
    # (x.contiguous().data_ptr()) would be freed before the kernel reads it.
    few = poses < _FEW_POSES
    verts, weights = verts.contiguous(), weights.contiguous()
    indices = indices.long().contiguous()
    running = pivots is None
    pivots = indices[:, 0].contiguous() if running else pivots.long().contiguous()
    out = _empty_output((poses, count, 3), verts.dtype)
    if terms is None and few:  # bone terms and blend in one call (a third of one pose's time)
        transforms = transforms.contiguous()
        code = getattr(library, f"dqs_forward_few_auto_{suffix}")(
            count, k, joints, poses, verts.data_ptr(), weights.data_ptr(), indices.data_ptr(),
            pivots.data_ptr(), int(running), transforms.data_ptr(), eps, float(_RIGID_ROUNDING),
            out.data_ptr(), _threads(count * k * poses * 28),
        )  # fmt: skip
        if code != 0:
            raise MemoryError("dqs_forward: out of memory for the bone terms")
        return out
    width = _pose_width(poses, _DQS_POSE_BLOCK)
    kernel = "dqs_forward_few" if few else "dqs_forward"
    if terms is None:
        real_t, dual_t, rigid = dqs_bone_terms(transforms, width)
    elif few:
        real_t, dual_t = terms[0].contiguous(), terms[1].contiguous()
    else:
        real_t, dual_t = _blocked(terms[0], width), _blocked(terms[1], width)
    if rigid:  # rotations to rounding (A - R ~ 0): G_j is its translation column, 4 of 16
        dual_t = (dual_t[:, :, 3::4] if few else dual_t[:, :, 3::4, :]).contiguous()
        kernel = "dqs_forward_few_rigid" if few else "dqs_forward_rigid"
    dims = (count, k, joints, poses) + (() if few else (width,))
    getattr(library, f"{kernel}_{suffix}")(
        *dims,
        verts.data_ptr(),
        weights.data_ptr(),
        indices.data_ptr(),
        pivots.data_ptr(),
        int(running),
        real_t.data_ptr(),
        dual_t.data_ptr(),
        eps,
        out.data_ptr(),
        _threads(count * k * poses * 28),
    )
    return out


def dqs_bone_terms(
    transforms: torch.Tensor, width: int | None = None
) -> tuple[torch.Tensor, torch.Tensor, bool]:
    """The ``blender`` rule's bone terms of ``(B, J, 4, 4)`` transforms in C, as
    :func:`torchskin.functional.dqs._bone_terms` (up to each quaternion's sign, which DQS does
    not see): ``(real, dual, rigid)``, ``(B, J, 4)`` and ``(B, J, 16)``, or with ``width`` in
    the kernels' pose blocks, ``(blocks, J, 4, width)`` and ``(blocks, J, 16, width)``;
    ``rigid`` when every bone is a rotation to round-off (its ``G_j`` is its translation
    column). No autograd."""
    poses, joints = transforms.shape[:2]
    transforms = transforms.contiguous()
    if width is None:
        shapes = ((poses, joints, 4), (poses, joints, 16))
    else:
        blocks = -(-poses // width)
        shapes = ((blocks, joints, 4, width), (blocks, joints, 16, width))
    real = torch.zeros(shapes[0], dtype=transforms.dtype)  # zeros: finite padding lanes
    dual = torch.zeros(shapes[1], dtype=transforms.dtype)
    offset = getattr(_library(), f"dqs_bone_terms_{_suffix(transforms.dtype)}")(
        poses,
        joints,
        width or 1,
        transforms.data_ptr(),
        real.data_ptr(),
        dual.data_ptr(),
        int(width is None),
        _threads(poses * joints * 400),  # a polar decomposition is a few hundred flops
    )
    return real, dual, offset <= _RIGID_ROUNDING * torch.finfo(transforms.dtype).eps


def dqs_bone_terms_backward(
    transforms: torch.Tensor,
    real: torch.Tensor,
    grad_real: torch.Tensor | None,
    grad_dual: torch.Tensor | None,
) -> torch.Tensor:
    """The gradient ``(B, J, 4, 4)`` of the transforms through :func:`dqs_bone_terms`, from the
    gradients of its ``real (B, J, 4)`` and ``dual (B, J, 16)`` (None: zero)."""
    poses, joints = transforms.shape[:2]
    transforms, real = transforms.contiguous(), real.contiguous()
    grad_real = None if grad_real is None else grad_real.contiguous()
    grad_dual = None if grad_dual is None else grad_dual.contiguous()
    grad = torch.empty_like(transforms)
    getattr(_library(), f"dqs_bone_terms_backward_{_suffix(transforms.dtype)}")(
        poses,
        joints,
        transforms.data_ptr(),
        real.data_ptr(),
        _pointer(grad_real),
        _pointer(grad_dual),
        grad.data_ptr(),
        _threads(poses * joints * 400),
    )
    return grad


def formula_backward(ctx, formula, inputs: tuple, grads: tuple, extra: int) -> tuple:  # noqa: ANN001
    """A backward that differentiates ``formula`` (the PyTorch path's, on the saved inputs) with
    a graph, for double backward (``create_graph=True``), where the C backward has none. The
    gradients of the inputs that need one, then ``extra`` Nones (the non-tensor arguments)."""
    needs = ctx.needs_input_grad[: len(inputs)]
    wanted = [x for x, need in zip(inputs, needs, strict=True) if need]
    outputs = formula(*inputs)
    outputs = outputs if isinstance(outputs, tuple) else (outputs,)
    pairs = [(o, g) for o, g in zip(outputs, grads, strict=True) if g is not None]
    got = iter(
        torch.autograd.grad(
            [o for o, _ in pairs], wanted, [g for _, g in pairs], create_graph=True,
            allow_unused=True,
        )
    )  # fmt: skip
    return tuple(next(got) if need else None for need in needs) + (None,) * extra


class _FusedDQSBlend(torch.autograd.Function):
    """DQS (``blender`` rule) from given bone terms; backward for the rest vertices, the weights
    and the terms (PyTorch differentiates the terms' own formula, :func:`_bone_terms`). A double
    backward differentiates ``formula`` (the PyTorch blend) instead."""

    @staticmethod
    def forward(ctx, verts, weights, real, dual, indices, pivots, eps, rigid, formula):  # noqa: ANN001, ANN205
        ctx.save_for_backward(verts, weights, real, dual, indices, pivots)
        ctx.eps, ctx.rigid, ctx.formula = eps, rigid, formula
        return dqs_forward(verts, weights, indices, pivots, None, eps, (real, dual), rigid)

    @staticmethod
    def backward(ctx, grad):  # noqa: ANN001, ANN205
        verts, weights, real, dual, indices, pivots = ctx.saved_tensors
        if torch.is_grad_enabled():  # create_graph=True
            return formula_backward(ctx, ctx.formula, (verts, weights, real, dual), (grad,), 5)
        need_verts, need_weights, need_real, need_dual = ctx.needs_input_grad[:4]
        poses, joints = real.shape[:2]
        count, k = weights.shape
        width = _pose_width(poses, _DQS_POSE_BLOCK)
        real_t, dual_t = _blocked(real, width), _blocked(dual, width)
        running = pivots is None
        pivot_rows = indices[:, 0].contiguous() if running else pivots
        grad = grad.contiguous()
        threads = _threads(count * k * poses * 80)
        need_terms = need_real or need_dual
        grad_terms = None
        if need_terms:
            grad_terms = torch.empty(real_t.shape[:2] + (20, width), dtype=verts.dtype)
        grad_verts = torch.empty_like(verts) if need_verts else None
        grad_weights = torch.empty_like(weights) if need_weights else None
        size = threads * (grad_terms.numel() if need_terms else 0)
        scratch = torch.empty(max(size, 1), dtype=verts.dtype)
        getattr(_library(), f"dqs_backward_{_suffix(verts.dtype)}")(
            count,
            k,
            joints,
            poses,
            width,
            verts.data_ptr(),
            weights.data_ptr(),
            indices.data_ptr(),
            pivot_rows.data_ptr(),
            int(running),
            real_t.data_ptr(),
            dual_t.data_ptr(),
            int(ctx.rigid),
            ctx.eps,
            grad.data_ptr(),
            _pointer(grad_terms),
            _pointer(grad_weights),
            _pointer(grad_verts),
            scratch.data_ptr(),
            threads,
        )
        grad_real = grad_dual = None
        if need_terms:
            grad_real = _unblocked(grad_terms[:, :, :4], poses) if need_real else None
            grad_dual = _unblocked(grad_terms[:, :, 4:], poses) if need_dual else None
        return grad_verts, grad_weights, grad_real, grad_dual, None, None, None, None, None


def dqs_blend(
    verts: torch.Tensor,
    weights: torch.Tensor,
    indices: torch.Tensor,
    pivots: torch.Tensor | None,
    real: torch.Tensor,
    dual: torch.Tensor,
    eps: float,
    rigid: bool,
    formula,  # noqa: ANN001 - (verts, weights, real, dual) -> (B, V, 3), the PyTorch blend
) -> torch.Tensor:
    """Fused DQS (``blender`` rule) from the bone terms of
    :func:`torchskin.functional.dqs._bone_terms`, ``real (B, J, 4)`` and ``dual (B, J, 16)``:
    ``(B, V, 3)``, differentiable (single order) in ``verts (V, 3)``, ``weights (V, K)`` and the
    terms. ``pivots`` as :func:`dqs_forward`; the signs get no gradient, as in PyTorch.
    ``rigid``: the forward blends only the translation columns of the ``G_j`` (as inference
    does for rotations to round-off); the backward differentiates all 16 entries. ``formula``
    is the same blend in PyTorch, differentiated for a double backward."""
    inputs = (verts.contiguous(), weights.contiguous(), real.contiguous(), dual.contiguous())
    pivots = None if pivots is None else pivots.long().contiguous()
    indices = indices.long().contiguous()
    return _FusedDQSBlend.apply(*inputs, indices, pivots, eps, rigid, formula)


class _FusedFK(torch.autograd.Function):
    """Forward kinematics in C; the backward differentiates the PyTorch path (``reference``)."""

    @staticmethod
    def forward(ctx, local, parents, reference):  # noqa: ANN001, ANN205
        poses, joints = local.shape[:2]
        world = torch.empty_like(local)
        getattr(_library(), f"fk_forward_{_suffix(local.dtype)}")(
            poses,
            joints,
            parents.data_ptr(),
            local.data_ptr(),
            world.data_ptr(),
            _threads(poses * joints * 64),
        )
        ctx.save_for_backward(local)
        ctx.reference = reference
        return world

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):  # noqa: ANN001, ANN205
        (local,) = ctx.saved_tensors
        with torch.enable_grad(), use_kernels(False):
            leaf = local.detach().requires_grad_()
            (grad_local,) = torch.autograd.grad(ctx.reference(leaf), leaf, grad)
        return grad_local, None, None


def fk_forward(local: torch.Tensor, parents: torch.Tensor, reference) -> torch.Tensor:  # noqa: ANN001
    """World transforms ``(B, J, 4, 4)`` of local ones in topological order (``parents[j] < j``).

    ``reference(local)`` is the PyTorch implementation; its gradient is the backward.
    """
    local = local.contiguous()
    parents = parents.long().contiguous()
    if wants_grad(local):
        return _FusedFK.apply(local, parents, reference)
    return _FusedFK.forward(_NoContext, local, parents, reference)


def hrbf_table(centers: torch.Tensor, alpha: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """The kernels' HRBF centre table ``(F, 8, N)``: rows ``cx, cy, cz, alpha, 3 alpha,
    3 beta`` of centres ``(F, N, 3)``, ``alpha (F, N)``, ``beta (F, N, 3)`` (``hrbf_pack`` in
    implicit_body.h, which ``hrbf_forward``'s C call also uses)."""
    fields, count = alpha.shape
    inputs = [t.contiguous() for t in (centers, alpha, beta)]
    table = torch.empty((fields, 8, count), dtype=alpha.dtype)
    getattr(_library(), f"hrbf_pack_{_suffix(alpha.dtype)}")(
        fields, count, *(t.data_ptr() for t in inputs), table.data_ptr()
    )
    return table


def hrbf_forward(
    points: torch.Tensor,
    centers: torch.Tensor,
    alpha: torch.Tensor,
    beta: torch.Tensor,
    poly: torch.Tensor,
    tiny: float,
    unbatched: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Values ``(F, M)`` and gradients ``(F, M, 3)`` of ``F`` HRBFs (``phi = r^3``) at
    ``points (F, M, 3)``; centres ``(F, N, 3)``, ``alpha (F, N)``, ``beta (F, N, 3)``, ``poly
    (F, 4)``. Explicit differences (exact near centres); no autograd. ``unbatched`` (F = 1):
    ``(M,)`` and ``(M, 3)``, the same memory without a view per output."""
    fields, count = points.shape[:2]
    centres = centers.shape[1]
    inputs = [t.contiguous() for t in (points, centers, alpha, beta, poly)]
    lead = () if unbatched else (fields,)
    value = torch.empty(lead + (count,), dtype=points.dtype)
    grad = torch.empty(lead + (count, 3), dtype=points.dtype)
    status = getattr(_library(), f"hrbf_eval_coefficients_{_suffix(points.dtype)}")(
        fields,
        count,
        centres,
        *(t.data_ptr() for t in inputs),
        tiny,
        value.data_ptr(),
        grad.data_ptr(),
        _threads(fields * count * centres * 4),
    )
    if status != 0:
        raise MemoryError("hrbf_evaluate: no memory for the kernel's centre table")
    return value, grad


def _pointer(tensor: torch.Tensor | None) -> int | None:
    return None if tensor is None else tensor.data_ptr()


def _field_arguments(tables: dict, posed: torch.Tensor) -> tuple:
    """The field's leading C arguments (implicit_body.h, field_data): F, N, n, then the tables'
    pointers and the HRBF floor."""
    soa, grids = tables["soa"], tables["grids"]
    return (
        soa.shape[0],
        soa.shape[2],
        grids.shape[-2],
        tables["params"].data_ptr(),
        posed.data_ptr(),
        tables["grid_index"].data_ptr(),
        soa.data_ptr(),
        tables["poly"].data_ptr(),
        grids.data_ptr(),
        tables["hrbf_tiny"],
    )


def posed_table(
    transforms: torch.Tensor, bones: torch.Tensor, start: torch.Tensor, end: torch.Tensor,
    outer: torch.Tensor,
) -> tuple[torch.Tensor, int]:  # fmt: skip
    """The kernels' per-pose bone data ``(B, F, 16)`` (``A^-1``, ``shift``, the capsule
    sphere's middle and squared reach; implicit_body.h, ``posed_table``) from ``transforms
    (B, J, 4, 4)``, the fields' joints ``bones (F,)``, their segments ``(F, 3)`` and outer radii
    ``(F,)``, all in the transforms' dtype; and ``1 + b F + k`` of the first singular or
    non-finite block ``(b, bones[k])``, or 0."""
    dtype = transforms.dtype
    transforms = transforms.contiguous()
    bones = bones.long().contiguous()
    start, end, outer = (t.to(dtype).contiguous() for t in (start, end, outer))
    out = torch.empty((transforms.shape[0], bones.shape[0], 16), dtype=dtype)
    bad = getattr(_library(), f"posed_table_{_suffix(dtype)}")(
        transforms.shape[0], transforms.shape[1], bones.shape[0], transforms.data_ptr(),
        bones.data_ptr(), start.data_ptr(), end.data_ptr(), outer.data_ptr(), out.data_ptr(),
    )  # fmt: skip
    return out, int(bad)


def implicit_field(
    points: torch.Tensor, tables: dict, posed: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The composed field (every operator ``max``) at ``points (B, P, 3)``: ``(values (B, P),
    gradients (B, P, 3))``. ``tables``: the field's static arrays in the points' dtype
    (:func:`torchskin.implicit.fused.field_tables`), ``posed (B, F, 16)`` the pose's bone data.
    No autograd."""
    points = points.contiguous()
    batch, count = points.shape[:2]
    value = torch.empty((batch, count), dtype=points.dtype)
    grad = torch.empty((batch, count, 3), dtype=points.dtype)
    fields = tables["soa"].shape[0]
    keep = (points, posed)  # held by name: ctypes gets raw pointers
    getattr(_library(), f"implicit_field_{_suffix(points.dtype)}")(
        batch,
        count,
        *_field_arguments(tables, posed),
        tables["tiny"],
        points.data_ptr(),
        value.data_ptr(),
        grad.data_ptr(),
        _threads(batch * count * fields * 64),
    )
    del keep
    return value, grad


# _ring_rows's cache: id(neighbours) -> (weakref to it, the other tensors, versions, rows). Kept
# here, not on the tensors: an attribute would travel into users' saved state dicts.
_RING_ROWS: dict = {}


def _ring_rows(rings, dtype: torch.dtype) -> tuple[torch.Tensor, ...]:  # noqa: ANN001
    """The padded rings as compressed rows for the projection loop: ``(offsets (V + 1),
    neighbours (E,), weights (E,), relaxable (V,) uint8)`` of the real neighbours (``rings.mask``),
    in their row order. Cached per neighbour tensor, rebuilt when a tensor is replaced or edited
    in place."""
    others = (rings.mask, rings.weights, rings.relaxable)  # held, not their ids (ids recur)
    versions = (dtype, rings.neighbours._version, *(t._version for t in others))
    cached = _RING_ROWS.get(id(rings.neighbours))
    if cached is not None and cached[0]() is rings.neighbours and cached[2] == versions:
        if all(a is b for a, b in zip(cached[1], others, strict=True)):
            return cached[3]
    mask = rings.mask.bool()
    offsets = torch.zeros(mask.shape[0] + 1, dtype=torch.int64)
    offsets[1:] = mask.sum(1).cumsum(0)
    rows = (
        offsets,
        rings.neighbours.long()[mask].contiguous(),
        rings.weights.to(dtype)[mask].contiguous(),
        rings.relaxable.to(torch.uint8).contiguous(),
    )
    for key in [k for k, entry in _RING_ROWS.items() if entry[0]() is None]:
        del _RING_ROWS[key]  # rings that are gone
    _RING_ROWS[id(rings.neighbours)] = (weakref.ref(rings.neighbours), others, versions, rows)
    return rows


def implicit_project(
    vertices: torch.Tensor,
    iso: torch.Tensor,
    tables: dict,
    posed: torch.Tensor,
    options: dict,
    normals: torch.Tensor | None,
    max_step: torch.Tensor | None,
    rings,  # noqa: ANN001 - RestNeighbourhood or None
    rollback: int,
    bounds: bool = True,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """The iteration loop of :func:`torchskin.implicit.projection.project_to_iso` for a field of
    :func:`implicit_field`: ``(vertices (B, V, 3), status (B, V) int8, initial residual (B, V),
    last values (B, V), iterations run)``, the last values NaN where the returned position is not
    the one last evaluated. ``options`` are the checked projection options; ``rollback`` 0 (never),
    1 (always), 2 (auto, with ``normals``); ``bounds`` False visits every field at every
    evaluation (the same result, slower: for tests). No autograd."""
    dtype = vertices.dtype
    batch, count = vertices.shape[:2]
    v = vertices.contiguous().clone()
    iso = iso.to(dtype).expand(batch, count).contiguous()
    if normals is not None:
        normals = normals.to(dtype).contiguous()
    if max_step is not None:
        max_step = max_step.to(dtype).expand(batch, count).contiguous()
    offsets = neighbours = ring_weights = relaxable = None
    if rings is not None:
        offsets, neighbours, ring_weights, relaxable = _ring_rows(rings, dtype)
    numbers = torch.tensor(
        [
            options["step"],
            options["tolerance"],
            options["cos_contact"],
            options["relax_exponent"],
            options["min_gradient"],
            options["divergence"],
            torch.finfo(dtype).tiny,
        ],
        dtype=torch.float64,
    )
    flags = torch.tensor(
        [options["iterations"], int(bool(options["relax"])), rollback, int(bounds)],
        dtype=torch.int64,
    )
    status = torch.empty((batch, count), dtype=torch.int8)
    initial = torch.empty((batch, count), dtype=dtype)
    last = torch.empty((batch, count), dtype=dtype)
    done = torch.zeros(batch, dtype=torch.int64)
    fields = tables["soa"].shape[0]
    keep = (posed, iso, normals, max_step, offsets, neighbours, ring_weights, relaxable)
    keep += (numbers, flags)
    code = getattr(_library(), f"implicit_project_{_suffix(dtype)}")(
        batch,
        count,
        *_field_arguments(tables, posed),
        v.data_ptr(),
        iso.data_ptr(),
        _pointer(normals),
        _pointer(max_step),
        _pointer(offsets),
        _pointer(neighbours),
        _pointer(ring_weights),
        _pointer(relaxable),
        numbers.data_ptr(),
        flags.data_ptr(),
        status.data_ptr(),
        initial.data_ptr(),
        last.data_ptr(),
        done.data_ptr(),
        _threads(count * fields * 64),
    )
    del keep
    if code != 0:
        raise MemoryError("implicit_project: out of memory for the work buffers")
    return v, status, initial, last, int(done.max()) if batch else 0


def implicit_finish(
    vertices: torch.Tensor,
    fallback: torch.Tensor,
    status: torch.Tensor,
    iso: torch.Tensor,
    last: torch.Tensor,
    tables: dict,
    posed: torch.Tensor,
    rings,  # noqa: ANN001 - RestNeighbourhood or None
    diffusion: int,
    passes: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """What :func:`torchskin.implicit.projection.project_to_iso` does after its loop, for a field
    of :func:`implicit_field`, in one call: ``(vertices (B, V, 3), band (B, V), residual (B, V))``
    from the loop's ``vertices`` (overwritten), ``status``, ``last`` values and the ``fallback``
    positions; ``iso (B, V)``. The flagged vertices take their fallback, the contact band is
    smoothed (with ``rings`` and ``passes`` > 0), and the field is evaluated again only where a
    vertex moved since its last evaluation. No autograd."""
    dtype = vertices.dtype
    batch, count = vertices.shape[:2]
    v = vertices.contiguous()
    fallback = fallback.to(dtype).contiguous()
    status, iso, last = status.contiguous(), iso.to(dtype).contiguous(), last.contiguous()
    offsets = neighbours = relaxable = None
    if rings is not None:
        offsets, neighbours, _, relaxable = _ring_rows(rings, dtype)
    band = torch.empty((batch, count), dtype=dtype)
    residual = torch.empty((batch, count), dtype=dtype)
    keep = (fallback, status, iso, last, offsets, neighbours, relaxable, posed)
    code = getattr(_library(), f"implicit_finish_{_suffix(dtype)}")(
        batch,
        count,
        *_field_arguments(tables, posed),
        tables["tiny"],
        v.data_ptr(),
        fallback.data_ptr(),
        status.data_ptr(),
        iso.data_ptr(),
        last.data_ptr(),
        _pointer(offsets),
        _pointer(neighbours),
        _pointer(relaxable),
        diffusion,
        passes,
        band.data_ptr(),
        residual.data_ptr(),
        _threads(count * tables["soa"].shape[0] * 64),
    )
    del keep
    if code != 0:
        raise MemoryError("implicit_finish: out of memory for the work buffers")
    return v, band, residual


def smooth_contacts(
    vertices: torch.Tensor,
    contact: torch.Tensor,
    rings,  # noqa: ANN001 - RestNeighbourhood
    diffusion: int,
    passes: int,
    frozen: torch.Tensor | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`torchskin.implicit.mesh_ops.smooth_contacts` on ``(B, V, 3)`` vertices:
    ``(smoothed (B, V, 3), band (B, V))``. No autograd."""
    dtype = vertices.dtype
    batch, count = vertices.shape[:2]
    v = vertices.contiguous().clone()
    contact = contact.to(dtype).expand(batch, count).contiguous()
    offsets, neighbours, _, relaxable = _ring_rows(rings, dtype)
    if frozen is not None:
        frozen = frozen.expand(batch, count).to(torch.uint8).contiguous()
    band = torch.empty((batch, count), dtype=dtype)
    keep = (contact, frozen)
    code = getattr(_library(), f"smooth_contacts_{_suffix(dtype)}")(
        batch,
        count,
        v.data_ptr(),
        contact.data_ptr(),
        offsets.data_ptr(),
        neighbours.data_ptr(),
        relaxable.data_ptr(),
        _pointer(frozen),
        diffusion,
        passes,
        band.data_ptr(),
        _threads(neighbours.shape[0] * 4),
    )
    del keep
    if code != 0:
        raise MemoryError("smooth_contacts: out of memory for the work buffers")
    return v, band


def vertex_normals(
    vertices: torch.Tensor, faces: torch.Tensor, targets: torch.Tensor, slots: int, eps: float
) -> torch.Tensor:
    """:func:`torchskin.functional.normals.vertex_normals` with area weighting on ``(B, V, 3)``
    vertices: ``(B, slots, 3)``, face ``f``'s cross product added to the slots ``targets[f]``
    (``(F, 3)``, checked) and each sum divided by ``max(|sum|, eps)``. No autograd."""
    dtype = vertices.dtype
    batch, count = vertices.shape[:2]
    v = vertices.contiguous()
    faces = faces.long().contiguous()
    targets = targets.long().contiguous()
    out = torch.empty((batch, slots, 3), dtype=dtype)
    getattr(_library(), f"vertex_normals_{_suffix(dtype)}")(
        batch,
        count,
        faces.shape[0],
        slots,
        v.data_ptr(),
        faces.data_ptr(),
        targets.data_ptr(),
        eps,
        out.data_ptr(),
        _threads(batch * faces.shape[0] * 16) if batch > 1 else 1,
    )
    return out
