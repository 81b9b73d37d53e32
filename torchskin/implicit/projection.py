"""Per-frame projection of implicit skinning (Vaillant et al. 2013; tracking from 2014).

Starting from geometric skinning (LBS or DQS), each vertex is marched along the gradient of the
composed field ``f`` to the iso-value ``iso_i`` it had at rest:

1. **Projection** (damped Newton): ``v <- v + sigma (iso - f(v)) g / |g|^2``, the step clamped to
   ``max_step`` in length.
2. **Stopping**, per vertex: ``|f - iso| < tolerance`` freezes it as *converged*; a gradient that
   turned by more than ``contact_angle`` since the previous iteration freezes it as a *contact*
   (the vertex reached the crease where two parts' fields meet).
3. **Tangential relaxation** of the vertices still moving: ``v_i <- (1 - mu_i) v_i + mu_i sum_j
   Phi_ij q_ij`` with the rest mean-value weights ``Phi`` and the neighbours ``q_ij`` projected
   on the plane through ``v_i`` normal to ``g``; ``mu_i = max(0, 1 - (1 - |f - iso|)^p)`` is 0 at
   convergence. Updates are Jacobi (all vertices from the previous iterate), batched.
4. After the loop, **contact smoothing**: the contact indicator is diffused over the rings and
   the band is pulled towards its ring centroids
   (:func:`~torchskin.implicit.mesh_ops.smooth_contacts`).

The loop runs under ``no_grad`` with per-vertex boolean masks (no Python loops over vertices);
each iteration evaluates the field only at the vertices still moving, gathered into one padded
``(B, P, 3)`` batch. The result does not depend on which other poses share the batch.

**Status of each vertex** (:data:`STATUS_NAMES`): ``CONVERGED``, ``CONTACT``, ``MAX_ITERATIONS``
(still moving when the iteration budget ran out; it keeps its last position) and two fallbacks,
which keep the *base* position (the input, or ``fallback`` when given) and are excluded from
relaxation and smoothing:

- ``OUTSIDE``: the vertex is outside every field's support (``|g|^2 < min_gradient``, value 0),
  so it cannot move;
- ``DIVERGED``: a non-finite value, gradient or position, or a residual that grew above
  ``divergence * |f(v_0) - iso| + tolerance`` (``v_0`` the start).

The output never contains NaN where the input has none.

**Tracking (2014).** :func:`carry_vertices` moves the previous frame's result by each vertex's
blended bone motion since the previous frame; projecting from there instead of from LBS/DQS
makes the result depend on history (skin slides elastically). A vertex whose blended matrix is
singular is carried as its base position.

References:
    Vaillant, Barthe, Guennebaud, Cani, Rohmer, Wyvill, Gourmel, Paulin 2013. Implicit skinning:
    real-time skin deformation with contact modeling. ACM TOG 32(4).
    Vaillant, Guennebaud, Barthe, Wyvill, Cani 2014. Robust iso-surface tracking for interactive
    character skinning. ACM TOG 33(6).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch

from .._utils import check_shape
from ..errors import ValueCheckError
from ..functional.lbs import apply_affine, blend_transforms
from .mesh_ops import RestNeighbourhood, relax_tangential, smooth_contacts

__all__ = [
    "CONVERGED",
    "CONTACT",
    "MAX_ITERATIONS",
    "OUTSIDE",
    "DIVERGED",
    "STATUS_NAMES",
    "DEFAULTS",
    "ProjectionResult",
    "FieldFunction",
    "project_to_iso",
    "carry_vertices",
    "status_counts",
]

CONVERGED = 0
CONTACT = 1
MAX_ITERATIONS = 2
OUTSIDE = 3
DIVERGED = 4
STATUS_NAMES = ("converged", "contact", "max_iterations", "outside", "diverged")

# Defaults of the notes (section 4): sigma 0.35, 55 degrees, eps 1e-4, mu exponent 4, 3 diffusion
# passes, 1 smoothing pass; 60 iterations as the prototype.
DEFAULTS: dict[str, object] = {
    "step": 0.35,
    "iterations": 60,
    "tolerance": 1e-4,
    "contact_angle": 55.0,
    "relax_exponent": 4.0,
    "relax": True,
    "diffusion": 3,
    "smoothing": 1,
    "max_step": None,
    "min_gradient": 1e-10,
    "divergence": 4.0,
    "contact_rollback": "auto",
}

FieldFunction = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
"""``points (B, P, 3) -> (values (B, P), gradients (B, P, 3))``, pose ``b``'s field at row ``b``."""


class ProjectionResult(NamedTuple):
    """What :func:`project_to_iso` returns.

    Attributes:
        vertices: ``(B, V, 3)`` projected positions.
        status: ``(B, V)`` int8 status codes (:data:`STATUS_NAMES`).
        residual: ``(B, V)`` ``|f - iso|`` at the returned positions (after smoothing); a vertex
            outside every support reports ``iso`` (its field value is 0).
        initial_residual: ``(B, V)`` ``|f - iso|`` at the start positions.
        iterations: number of iterations run (the loop stops when no vertex moves).
        band: ``(B, V)`` the diffused contact indicator used by the smoothing.
    """

    vertices: torch.Tensor
    status: torch.Tensor
    residual: torch.Tensor
    initial_residual: torch.Tensor
    iterations: int
    band: torch.Tensor

    @property
    def flagged(self) -> torch.Tensor:
        """``(B, V)`` bool: the fallbacks (outside every support or diverged)."""
        return self.status >= OUTSIDE


def status_counts(status: torch.Tensor) -> dict[str, int]:
    """How many entries of ``status`` carry each status name."""
    return {name: int((status == code).sum()) for code, name in enumerate(STATUS_NAMES)}


def _check_options(options: dict) -> dict:
    unknown = sorted(set(options) - set(DEFAULTS))
    if unknown:
        raise ValueCheckError(
            f"unknown projection option {unknown[0]!r}; options: {', '.join(DEFAULTS)}"
        )
    merged = {**DEFAULTS, **{k: v for k, v in options.items() if v is not None}}
    step = merged["step"]
    if not (isinstance(step, int | float) and 0 < step <= 1):
        raise ValueCheckError(f"step must lie in (0, 1], got {step!r}")
    iterations = merged["iterations"]
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0:
        raise ValueCheckError(f"iterations must be a non-negative integer, got {iterations!r}")
    for name in ("tolerance", "relax_exponent", "min_gradient", "divergence"):
        value = merged[name]
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise ValueCheckError(f"{name} must be a positive number, got {value!r}")
    angle = merged["contact_angle"]
    if not (isinstance(angle, int | float) and 0 < angle <= 180):
        raise ValueCheckError(f"contact_angle must lie in (0, 180] degrees, got {angle!r}")
    for name in ("diffusion", "smoothing"):
        value = merged[name]
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueCheckError(f"{name} must be a non-negative integer, got {value!r}")
    if merged["contact_rollback"] not in (True, False, "auto"):
        raise ValueCheckError(
            f"contact_rollback must be True, False or 'auto', got {merged['contact_rollback']!r}"
        )
    return merged


def _evaluate_active(
    field: FieldFunction, vertices: torch.Tensor, active: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Field values and gradients at the active vertices, scattered into ``(B, V)`` arrays.

    The active vertices of each pose are gathered first (a stable sort puts them in front; one
    pose takes its active indices directly), so the field sees ``(B, P, 3)`` with ``P`` the
    largest active count; the padding rows evaluate inactive vertices and are ignored.
    """
    batch, count, _ = vertices.shape
    active_count = int(active.sum(-1).max()) if active.numel() else 0
    values = torch.zeros(batch, count, dtype=vertices.dtype, device=vertices.device)
    gradients = torch.zeros_like(vertices)
    if active_count == 0:
        return values, gradients, active
    if active_count == count:
        f, g = field(vertices)
        return f.to(vertices.dtype), g.to(vertices.dtype), active
    if batch == 1:  # one pose: its active indices directly (the sort cost 0.6 ms at 30k)
        order = active[0].nonzero().T
    else:
        order = torch.argsort((~active).to(torch.int8), dim=-1, stable=True)[:, :active_count]
    points = vertices.gather(1, order.unsqueeze(-1).expand(-1, -1, 3))
    f, g = field(points)
    values = values.scatter(1, order, f.to(vertices.dtype))
    gradients = gradients.scatter(1, order.unsqueeze(-1).expand(-1, -1, 3), g.to(vertices.dtype))
    return values, gradients, active


def _loop(
    field: FieldFunction,
    v: torch.Tensor,
    iso: torch.Tensor,
    opts: dict,
    rings_t: RestNeighbourhood | None,
    normals: torch.Tensor | None,
    max_step: torch.Tensor | float | None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """The iteration loop of :func:`project_to_iso` (PyTorch): ``(v, status, initial residual,
    last values, iterations run)``; ``v`` the finite start, ``iso (B, V)``, ``max_step``
    expanded. ``last values (B, V)``: the field value at each vertex's last evaluation, NaN where
    a rollback moved the vertex since (so the final residual needs only the moved vertices)."""
    dtype, device = v.dtype, v.device
    tiny = torch.finfo(dtype).tiny
    status = torch.full(v.shape[:2], MAX_ITERATIONS, dtype=torch.int8, device=device)
    active = torch.ones(v.shape[:2], dtype=torch.bool, device=device)
    previous_direction = torch.zeros_like(v)
    previous_v = v
    cos_contact = math.cos(math.radians(opts["contact_angle"]))
    initial_residual = None
    last = torch.full(v.shape[:2], math.nan, dtype=dtype, device=device)
    done = 0
    for iteration in range(opts["iterations"] + 1):
        f, g, _ = _evaluate_active(field, v, active)
        last = torch.where(active, f, last)
        residual = iso - f
        absolute = residual.abs()
        gradient_sq = (g * g).sum(-1)
        if initial_residual is None:
            initial_residual = absolute.clone()
        finite = torch.isfinite(f) & torch.isfinite(g).all(-1) & torch.isfinite(v).all(-1)
        diverged = active & (
            ~finite | (absolute > opts["divergence"] * initial_residual + opts["tolerance"])
        )
        converged = active & ~diverged & (absolute < opts["tolerance"])
        outside = active & ~diverged & ~converged & (gradient_sq < opts["min_gradient"])
        direction = g * torch.rsqrt(gradient_sq.clamp_min(tiny)).unsqueeze(-1)
        contact = (
            active
            & ~diverged
            & ~converged
            & ~outside
            & (iteration > 0)
            & ((direction * previous_direction).sum(-1) < cos_contact)
        )
        status = torch.where(converged, torch.full_like(status, CONVERGED), status)
        status = torch.where(contact, torch.full_like(status, CONTACT), status)
        status = torch.where(outside, torch.full_like(status, OUTSIDE), status)
        status = torch.where(diverged, torch.full_like(status, DIVERGED), status)
        rollback = opts["contact_rollback"]
        if rollback is True:
            # A contact is detected after the step that crossed the crease: undo that step.
            v = torch.where(contact.unsqueeze(-1), previous_v, v)
            last = torch.where(contact, math.nan, last)
        elif rollback == "auto" and normals is not None:
            # Undo the crossing step only when it left the side whose gradient agrees with
            # the vertex's own (base) normal: the gradient points inward, so -g ~ n there.
            before = -(previous_direction * normals).sum(-1)
            after = -(direction * normals).sum(-1)
            undo = contact & (after < before)
            v = torch.where(undo.unsqueeze(-1), previous_v, v)
            last = torch.where(undo, math.nan, last)
        active = active & ~(converged | contact | outside | diverged)
        if iteration == opts["iterations"] or not bool(active.any()):
            break
        done = iteration + 1
        # a. damped Newton step along the gradient, clamped in length
        scale = opts["step"] * residual / gradient_sq.clamp_min(tiny)
        step = scale.unsqueeze(-1) * g
        if max_step is not None:
            length = step.norm(dim=-1)
            limit = torch.as_tensor(max_step, dtype=dtype, device=device)
            shrink = torch.where(
                length > limit, limit / length.clamp_min(tiny), torch.ones_like(length)
            )
            step = step * shrink.unsqueeze(-1)
        moved = v + torch.where(active.unsqueeze(-1), step, torch.zeros_like(step))
        # c. tangential relaxation of the moving vertices (Jacobi, from the stepped mesh)
        if rings_t is not None and opts["relax"]:
            mu = 1 - (1 - absolute).clamp(0, 1) ** opts["relax_exponent"]
            mu = torch.where(active, mu.clamp(0, 1), torch.zeros_like(mu))
            moved = relax_tangential(moved, direction, mu, rings_t)
        previous_v = v
        v = torch.where(active.unsqueeze(-1), moved, v)
        previous_direction = torch.where(active.unsqueeze(-1), direction, previous_direction)
    return v, status, initial_residual, last, done


def project_to_iso(
    field: FieldFunction,
    vertices: torch.Tensor,
    iso: torch.Tensor,
    rings: RestNeighbourhood | None = None,
    fallback: torch.Tensor | None = None,
    normals: torch.Tensor | None = None,
    **options,  # noqa: ANN003
) -> ProjectionResult:
    """Project skinned vertices onto their rest iso-values of a composed field.

    Args:
        field: ``points (B, P, 3) -> (values (B, P), gradients (B, P, 3))`` of the posed,
            composed field (values in [0, 1], larger inside); see :data:`FieldFunction`. A
            field with ``loop`` and ``finish`` methods
            (:class:`~torchskin.implicit.fused.FusedField`) runs the iteration loop, and the
            fallbacks, smoothing and final residual after it, itself, in two fused calls.
        vertices: ``(B, V, 3)`` start positions (LBS/DQS, or carried, see :func:`carry_vertices`).
        iso: ``(V,)`` or ``(B, V)`` rest iso-values.
        rings: the rest one-rings and relaxation weights; None skips relaxation and smoothing.
        fallback: ``(B, V, 3)`` positions for the flagged vertices; default ``vertices``.
        **options: ``step`` (sigma, 0.35), ``iterations`` (60), ``tolerance`` (1e-4),
            ``contact_angle`` (degrees, 55), ``relax_exponent`` (4), ``relax`` (True),
            ``diffusion`` (3), ``smoothing`` (1), ``max_step`` (a length, a ``(V,)`` or
            ``(B, V)`` tensor of lengths, or None for no clamp), ``min_gradient`` (1e-10),
            ``divergence`` (4), ``contact_rollback`` (``"auto"``, see below); see the module
            docstring.
        normals: optional ``(B, V, 3)`` unit normals of the start mesh, for
            ``contact_rollback="auto"``.

    A contact is seen one step late, after the step that crossed the crease. With
    ``contact_rollback=False`` the vertex stays there; ``True`` undoes that step; ``"auto"``
    (with ``normals``) undoes it only when the step left the side whose gradient agrees better
    with the vertex's own normal (``-g . n`` dropped across the crease), so that a vertex
    leaving its own part stops on its side of the crease while one that started inside the other
    part (an LBS/DQS penetration) keeps the step that brought it out. On the bent tube this
    removes most of the fold along the crease (``experiments/implicit_cylinder.py``). Without
    ``normals``, ``"auto"`` acts as False.

    Returns:
        A :class:`ProjectionResult`.

    Raises:
        ShapeError: on mismatched shapes.
        ValueCheckError: on an unknown or out-of-range option.
    """
    opts = _check_options(options)
    sizes = check_shape("vertices", vertices, ("B", "V", 3))
    if iso.dim() == 1:
        check_shape("iso", iso, ("V",), sizes)
    else:
        check_shape("iso", iso, ("B", "V"), sizes)
    if fallback is None:
        fallback = vertices
    check_shape("fallback", fallback, ("B", "V", 3), sizes)
    if normals is not None:
        check_shape("normals", normals, ("B", "V", 3), sizes)
        normals = normals.to(vertices.dtype)
    dtype, device = vertices.dtype, vertices.device
    max_step = opts["max_step"]
    if isinstance(max_step, torch.Tensor):
        max_step = max_step.to(device=device, dtype=dtype).expand(vertices.shape[:2])
    rings_t = None if rings is None else rings.to(device=device, dtype=dtype)
    with torch.no_grad():
        iso = iso.to(dtype).expand(vertices.shape[:2])
        v = torch.where(torch.isfinite(vertices), vertices, fallback)  # a new tensor
        loop = getattr(field, "loop", None)  # a fused loop and finish (torchskin.implicit.fused)
        if loop is not None:
            v, status, initial_residual, last, done = loop(v, iso, opts, rings_t, normals, max_step)
            v, band, final_residual = field.finish(v, fallback, status, iso, last, rings_t, opts)
            return ProjectionResult(v, status, final_residual, initial_residual, done, band)
        v, status, initial_residual, last, done = _loop(
            field, v, iso, opts, rings_t, normals, max_step
        )
        evaluated = v
        flagged = status >= OUTSIDE
        v = torch.where(flagged.unsqueeze(-1), fallback, v)
        band = torch.zeros(vertices.shape[:2], dtype=dtype, device=device)
        if rings_t is not None and (opts["smoothing"] > 0):
            contact_indicator = (status == CONTACT).to(dtype)
            smoothed, band = smooth_contacts(
                v, contact_indicator, rings_t, opts["diffusion"], opts["smoothing"], flagged
            )
            v = torch.where(torch.isfinite(smoothed), smoothed, v)
        # The final residual: the loop's last values where the vertex has not moved since (most
        # of them); the field again only at the rolled-back, fallback and smoothed vertices.
        stale = torch.isnan(last) | flagged | (v != evaluated).any(-1)
        f_stale, _, _ = _evaluate_active(field, v, stale)
        f_final = torch.where(stale, f_stale, last)
        final_residual = torch.where(
            torch.isfinite(f_final), (iso - f_final).abs(), torch.full_like(f_final, math.inf)
        )
    return ProjectionResult(v, status, final_residual, initial_residual, done, band)


def carry_vertices(
    previous: torch.Tensor,
    previous_transforms: torch.Tensor,
    transforms: torch.Tensor,
    weights: torch.Tensor,
    indices: torch.Tensor | None = None,
    fallback: torch.Tensor | None = None,
) -> torch.Tensor:
    """The previous frame's vertices moved by each vertex's blended bone motion since then.

    ``v_t = A_t A_{t-1}^-1 v_{t-1}`` with ``A = sum_j w_j T_j`` the LBS matrix of the vertex; for
    a vertex that moves rigidly this is that rigid motion, and from the rest pose it gives LBS.

    Args:
        previous: ``(B, V, 3)`` the previous frame's result.
        previous_transforms: ``(B, J, 4, 4)`` its skinning transforms.
        transforms: ``(B, J, 4, 4)`` this frame's skinning transforms.
        weights: ``(V, J)`` dense or ``(V, K)`` with ``indices``.
        indices: optional ``(V, K)``.
        fallback: ``(B, V, 3)`` positions for vertices whose previous blended matrix is singular
            (typically this frame's base skinning); default ``previous`` itself.

    Returns:
        ``(B, V, 3)`` start positions of this frame.
    """
    with torch.no_grad():
        before = blend_transforms(weights, previous_transforms, indices)  # (B, V, 3, 4)
        after = blend_transforms(weights, transforms, indices)
        linear = before[..., :3].to(torch.float64)
        offset = (previous - before[..., 3]).to(torch.float64)
        det = torch.linalg.det(linear)
        scale = linear.flatten(-2).abs().amax(-1).clamp_min(1e-300) ** 3
        regular = det.abs() > 1e-8 * scale
        safe = torch.where(
            regular[..., None, None], linear, torch.eye(3, dtype=linear.dtype, device=linear.device)
        )
        rest = torch.linalg.solve(safe, offset.unsqueeze(-1)).squeeze(-1).to(previous.dtype)
        carried = apply_affine(after, rest)
        base = previous if fallback is None else fallback
        ok = regular.unsqueeze(-1) & torch.isfinite(carried)
        return torch.where(ok, carried, base)
