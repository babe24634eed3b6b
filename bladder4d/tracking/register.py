"""One registration: an affine start, then momenta at the control points whose geodesic flow
carries the reference contour onto a frame's contour (and the mesh vertices with it)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from bladder4d.errors import RunFailed
from bladder4d.tracking import optimise
from bladder4d.tracking.attachments import ATTACHMENTS, Target, transported
from bladder4d.tracking.kernels import gaussian, symmetric_matmul
from bladder4d.tracking.shooting import shoot, shoot_jacobians


def grid_control_points(vertices: np.ndarray, spacing: float, margin: float) -> np.ndarray:
    """(C, 3) regular grid of control points (mm) over the vertices' box grown by ``margin``."""
    lo, hi = vertices.min(0) - margin, vertices.max(0) + margin
    counts = np.maximum(np.ceil((hi - lo) / spacing).astype(int), 1) + 1
    centre = (lo + hi) / 2
    axes = [centre[d] + (np.arange(counts[d]) - (counts[d] - 1) / 2) * spacing for d in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def spread_vertices(vertices: np.ndarray, count: int) -> np.ndarray:
    """Indices (C,) ascending of ``count`` vertices (N, 3) mm spread over them (all when
    N <= ``count``): farthest-point sampling from vertex 0, each next vertex the one
    farthest from those chosen, so that the chosen lie about evenly apart and every vertex
    is near one. The same vertices give the same subset. A greedy choice (one step per
    chosen vertex, each vectorised over all of them), made once per tracking run."""
    vertices = np.asarray(vertices, dtype=np.float64)
    if len(vertices) <= count:
        return np.arange(len(vertices))
    chosen = np.zeros(count, dtype=np.int64)
    nearest = np.linalg.norm(vertices - vertices[0], axis=1)  # mm to the nearest chosen
    for k in range(1, count):
        chosen[k] = int(nearest.argmax())
        np.minimum(nearest, np.linalg.norm(vertices - vertices[chosen[k]], axis=1),
                   out=nearest)
    return np.sort(chosen)


@dataclass
class Registration:
    """Result of :func:`register`: the affine start ``affine`` (4, 4) (in the registration's
    coordinates), ``momenta`` (C, 3) at the affinely moved control points, the carried
    ``points`` (N, 3) mm at t = 1, and the optimisation's figures (``attachment`` in mm^2 at
    the finest width, ``iterations`` of both stages, ``retries`` after a divergence)."""

    affine: torch.Tensor
    momenta: torch.Tensor
    points: torch.Tensor
    loss: float
    attachment: float
    iterations: int
    seconds: float
    retries: int


# The optimisers tried in turn when one diverges (NaN or exploding loss): each retry changes the
# step, a shorter first step of the line search and then plain Adam, rather than repeating it.
ATTEMPTS = (("lbfgs", 1.0), ("lbfgs", 0.1), ("adam", 0.05))


def minimise(objective: Callable[[torch.Tensor], torch.Tensor], start: torch.Tensor, *,
             max_iterations: int, tolerance: float, optimizer: str = "lbfgs",
             step: float = 1.0, chunk: int = 5, floor: float = 1e-5,
             first: float | None = None) -> tuple[torch.Tensor, int]:
    """Minimise a scalar ``objective(x)`` (torch, differentiable) from ``start`` until its
    relative decrease over ``chunk`` iterations is below ``tolerance`` or ``max_iterations``
    are spent; a start whose objective is below ``floor`` (mm^2: the round-off of an exact
    match, an offset of ~0.003 mm) is returned as it is. ``first``: the objective at
    ``start``, where the caller has it already.

    ``optimizer`` "lbfgs" (strong-Wolfe line search whose first trial step is ``step``; at
    most ``max_iterations`` + 1 evaluations, the start's included) or "adam" (learning rate
    ``step``, in the units of x): :mod:`bladder4d.tracking.optimise`, on float64 copies of
    x. Returns (x, iterations). Raises FloatingPointError on a non-finite objective at the
    start, or (Adam) a non-finite or exploding one later. No point is evaluated twice.
    """
    if first is not None and not math.isfinite(first):
        raise FloatingPointError
    if first is not None and first < floor:
        return start.detach().clone(), 0

    def value_and_gradient(flat: np.ndarray) -> tuple[float, np.ndarray]:
        x = torch.as_tensor(flat, dtype=start.dtype, device=start.device)
        x = x.view(start.shape).requires_grad_(True)
        with torch.enable_grad():
            loss = objective(x)
            (grad,) = torch.autograd.grad(loss, x)
        return float(loss.detach()), grad.reshape(-1).double().cpu().numpy()

    x0 = start.detach().reshape(-1).double().cpu().numpy()
    at_start = value_and_gradient(x0)
    if not math.isfinite(at_start[0]):
        raise FloatingPointError
    if at_start[0] < floor:
        return start.detach().clone(), 0
    if optimizer == "lbfgs":
        result = optimise.lbfgs(value_and_gradient, x0, max_iterations=max_iterations,
                                max_evaluations=max_iterations, tolerance=tolerance,
                                first_step=step, block=chunk, start=at_start)
    else:
        result = optimise.adam(value_and_gradient, x0, max_iterations=max_iterations,
                               tolerance=tolerance, learning_rate=step, block=chunk,
                               start=at_start)
    x = torch.as_tensor(result.x, dtype=start.dtype, device=start.device).view(start.shape)
    return x, result.iterations


def _solve(objective: Callable[[torch.Tensor], torch.Tensor],
           candidates: Sequence[torch.Tensor], what: str, **options) -> tuple:
    """:func:`minimise` from the best of the ``candidates`` starts, retried with the next of
    :data:`ATTEMPTS` on a divergence. Returns (x, iterations, retries)."""
    start, first = (_best_start(objective, candidates) if len(candidates) > 1
                    else (candidates[0], None))
    for retry, (optimizer, step) in enumerate(ATTEMPTS):
        try:
            return (*minimise(objective, start, optimizer=optimizer, step=step, first=first,
                              **options), retry)
        except FloatingPointError:
            continue
    raise RunFailed(f"{what} diverged (NaN or exploding loss) with every optimiser tried "
                    f"({', '.join(f'{o} step {s}' for o, s in ATTEMPTS)})")


def _as_matrix(params: torch.Tensor, radius: float) -> torch.Tensor:
    """params = [M (9), b (3)] -> the (4, 4) affine x -> x + M x / radius + b (all twelve in
    mm at the organ's radius, so that one step size suits them all)."""
    top = torch.cat([torch.eye(3, dtype=params.dtype, device=params.device)
                     + params[:9].view(3, 3) / radius, params[9:, None]], 1)
    bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=params.dtype, device=params.device)
    return torch.cat([top, bottom])


def _as_params(matrix: torch.Tensor, radius: float) -> torch.Tensor:
    eye = torch.eye(3, dtype=matrix.dtype, device=matrix.device)
    return torch.cat([((matrix[:3, :3] - eye) * radius).reshape(9), matrix[:3, 3]])


# Tukey's biweight of the robust affine refinement: the residual scale is this many times the
# median absolute point-to-plane distance (4.685 for a normal error's MAD, x 1.4826), and at
# least ROBUST_FLOOR_MM, so that a contour's staircase is never taken for an outlier
ROBUST_MADS = 6.9
ROBUST_FLOOR_MM = 1.0
# the refit's prior on scaling, shear and translation, relative to the rotation's: nearly
# free, as the contours settle them (a strong prior shrinks a real scaling)
ROBUST_PRIOR = 0.01


def _biweight(residual: torch.Tensor, scale: float) -> torch.Tensor:
    """Tukey's biweight (1 - (r / scale)^2)^2 of residuals r, 0 beyond ``scale``."""
    return (1 - (residual / scale) ** 2).clamp_min(0) ** 2


def unseen_rotations(source: Target, *, radius: float, threshold: float) -> torch.Tensor:
    """(K, 3) unit axes (0 <= K <= 3) of the rotations about the origin that ``source``'s
    contour barely shows: those under which the mean square motion of its cells across the
    surface is below ``threshold`` times a shift's of the same arc length at ``radius`` mm
    (the area-weighted mean of (n . (axis x x))^2 against radius^2 / 3, the mean of
    (n . e)^2 radius^2). A ball has three such axes, a spheroid one (its own), the frog's
    heart, kidney or spleen none (smallest 0.16-0.32); its eye one (0.05)."""
    x = source.cell_centres.double()
    normals = source.cell_normals.double()
    area = normals.norm(dim=1)
    unit = normals / area[:, None].clamp_min(1e-12)
    arm = torch.cross(x, unit, dim=1)  # n . (w x x) = w . (x x n)
    sensitivity = (arm.T * (area / area.sum())) @ arm
    values, axes = torch.linalg.eigh(sensitivity / (radius**2 / 3))
    return axes[:, values < threshold].T.to(source.cell_centres.dtype)


def _without_rotations(params: torch.Tensor, axes: torch.Tensor) -> torch.Tensor:
    """``params`` (12, :func:`_as_matrix`) without their rotation about ``axes`` (K, 3,
    orthonormal): the antisymmetric part [w]x of the linear map less (axis . w) [axis]x."""
    if not len(axes):
        return params
    p = params[:9].view(3, 3)
    skew = (p - p.T) / 2
    w = torch.stack([skew[2, 1], skew[0, 2], skew[1, 0]])
    keep = p - sum((a @ w) * _cross_matrix(a) for a in axes)
    return torch.cat([keep.reshape(9), params[9:]])


def _turn(x: torch.Tensor, d: torch.Tensor, axes: torch.Tensor, rounds: int = 10
          ) -> torch.Tensor:
    """(3,) rotation vector w (rad) within the span of ``axes`` (K, 3, orthonormal) of the
    turn of the bulk of points ``x`` (N, 3) mm displaced by ``d`` (N, 3) mm: d ~ b + w x x
    in least squares, the points weighted by Tukey's biweight of their residual (scale
    :data:`ROBUST_MADS` median residuals) and refitted, so that a part that moved on its
    own (a bump carried along the surface) does not turn the rest."""
    weight = torch.ones(len(x), dtype=x.dtype, device=x.device)
    w = torch.zeros(3, dtype=x.dtype, device=x.device)
    for _ in range(rounds):
        share = weight / weight.sum()
        centre = share @ x
        y, shift = x - centre, share @ d
        inertia = (share @ y.pow(2).sum(1)) * torch.eye(3, dtype=x.dtype, device=x.device) \
            - (y.T * share) @ y
        moment = share @ torch.cross(y, d - shift, dim=1)
        w = axes.T @ torch.linalg.solve(axes @ inertia @ axes.T, axes @ moment)
        residual = (d - shift - torch.cross(w.expand_as(y), y, dim=1)).norm(dim=1)
        scale = ROBUST_MADS * float(residual.median())
        if scale < 1e-9:
            break
        weight = _biweight(residual, scale)
    return w


def _rotation(w: torch.Tensor) -> torch.Tensor:
    """(3, 3) rotation matrix of the rotation vector ``w`` (rad; Rodrigues)."""
    angle = w.norm()
    if float(angle) < 1e-12:
        return torch.eye(3, dtype=w.dtype, device=w.device)
    k = _cross_matrix(w / angle)
    return (torch.eye(3, dtype=w.dtype, device=w.device) + torch.sin(angle) * k
            + (1 - torch.cos(angle)) * k @ k)


def _cross_matrix(a: torch.Tensor) -> torch.Tensor:
    """(3, 3) [a]x, the matrix of x -> a x x."""
    zero = torch.zeros((), dtype=a.dtype, device=a.device)
    return torch.stack([torch.stack([zero, -a[2], a[1]]), torch.stack([a[2], zero, -a[0]]),
                        torch.stack([-a[1], a[0], zero])])


def robust_affine(source: Target, target: Target, params: torch.Tensor, *, radius: float,
                  rotation_prior: float, prior: float, rounds: int = 40,
                  tolerance_mm: float = 1e-3, fixed_axes: torch.Tensor | None = None
                  ) -> torch.Tensor:
    """Refit the affine ``params`` (12: :func:`_as_matrix` at ``radius`` mm) of ``source``'s
    cells onto ``target``'s so that a local change of shape does not bend it.

    A least-squares fit of the contours trades a local push against the whole organ (a
    sphere pushed in at one end comes out shorter and shifted, which on a round organ is an
    error along its surface that no later step sees). Here each source cell's distance to
    the plane of its nearest target cell is weighted by Tukey's biweight (scale
    :data:`ROBUST_MADS` median distances, at least :data:`ROBUST_FLOOR_MM`), so that where
    the organ changed shape counts little, and the affine is solved in closed form, then
    the cells matched again (iteratively reweighted least squares, until no number changes
    by ``tolerance_mm`` or after ``rounds``; the scale shrinks as the fit settles). The
    prior: ``rotation_prior`` times the mean square of the rotation's change from ``params``
    (what a round organ's contours cannot settle is kept as the first fit found it) and
    ``prior`` times the mean square of the other numbers (mm, as in :func:`_as_matrix`).
    ``fixed_axes`` (K, 3): rotations about these are held at none (:func:`unseen_rotations`).
    """
    dtype = torch.float64  # 12 x 12 normal equations
    x = source.cell_centres.to(dtype)
    area = source.cell_normals.to(dtype).norm(dim=1)
    area = area / area.sum()
    c_t = target.cell_centres.to(dtype)
    n_t = target.cell_normals.to(dtype)
    n_t = n_t / n_t.norm(dim=1, keepdim=True).clamp_min(1e-12)
    tree = cKDTree(c_t.cpu().numpy())
    eye = torch.eye(9, dtype=dtype, device=x.device)
    swap = eye[[3 * (k % 3) + k // 3 for k in range(9)]]  # vec(P) -> vec(P^T)
    rot = (eye - swap) / 2  # projector on the antisymmetric part
    penalty = torch.zeros((12, 12), dtype=dtype, device=x.device)
    penalty[:9, :9] = rotation_prior / 12 * rot + prior / 12 * (eye - rot)
    penalty[9:, 9:] = prior / 12 * torch.eye(3, dtype=dtype, device=x.device)
    start = params.detach().to(dtype)
    if fixed_axes is not None:  # held at no rotation about these
        fixed_axes = fixed_axes.to(dtype)
        for axis in fixed_axes:
            row = _cross_matrix(axis).reshape(9)  # row . vec(P) = 2 axis . w for P = [w]x
            penalty[:9, :9] += 1e3 * torch.outer(row, row)
        start = _without_rotations(start, fixed_axes)
    pull = torch.zeros(12, dtype=dtype, device=x.device)
    pull[:9] = rotation_prior / 12 * (rot @ start[:9])
    theta = start.clone()
    for _ in range(rounds):
        matrix = _as_matrix(theta, radius)
        moved = x @ matrix[:3, :3].T + matrix[:3, 3]
        nearest = torch.as_tensor(tree.query(moved.cpu().numpy())[1], device=x.device)
        normal = n_t[nearest]
        residual = (normal * (moved - c_t[nearest])).sum(1)
        scale = max(ROBUST_FLOOR_MM, ROBUST_MADS * float(residual.abs().median()))
        weight = area * _biweight(residual, scale)
        weight = weight / weight.sum().clamp_min(1e-300)
        # r = n . (x - c) + n . (P x) / radius + n . b, linear in theta = [vec P, b]
        rows = torch.cat([(normal[:, :, None] * x[:, None, :]).reshape(-1, 9) / radius,
                          normal], 1)
        offset = (normal * (x - c_t[nearest])).sum(1)
        lhs = rows.T @ (weight[:, None] * rows) + penalty
        rhs = pull - rows.T @ (weight * offset)
        new = torch.linalg.solve(lhs, rhs)
        done = float((new - theta).abs().max()) < tolerance_mm
        theta = new
        if done:
            break
    return theta.to(params.dtype)


def _centre_of_area(summary: Target) -> torch.Tensor:
    """(3,) mm: the area-weighted mean of a contour summary's cell centres."""
    area = summary.cell_normals.norm(dim=1)
    return (area @ summary.cell_centres) / area.sum().clamp_min(1e-12)


def _best_start(objective, candidates: Sequence[torch.Tensor]) -> tuple[torch.Tensor, float]:
    """The candidate start with the lowest objective, and that objective: a warm start is used
    only where it beats the identity, so that a frame equal to the reference comes back to
    rest exactly."""
    with torch.no_grad():
        losses = [float(objective(c)) for c in candidates]
    finite = [(v, i) for i, v in enumerate(losses) if math.isfinite(v)]
    best = min(finite)[1] if finite else 0
    return candidates[best], losses[best]


def register(
    source: Target | Sequence[Target],
    target: Target | Sequence[Target],
    *,
    controls: torch.Tensor,
    points: torch.Tensor | None = None,
    kernel_width_mm: float = 12.0,
    regularity: float = 3e-2,
    time_points: int = 2,
    method: str = "midpoint",
    attachment: str = "varifold",
    attachment_widths_mm: Sequence[float] = (8.0, 4.0),
    affine_start: bool = True,
    affine_regularity: float = 0.1,
    affine_robust: bool = True,
    unseen_rotation: float = 0.075,
    max_iterations: int = 10,
    tolerance: float = 1e-3,
    momenta: torch.Tensor | None = None,
    affine: torch.Tensor | None = None,
    refine_warm_start: bool = True,
) -> Registration:
    """Register the reference contour ``source`` onto ``target``, both cell summaries in the
    same mm coordinates and on the same absolute cells (:class:`Target`); or one pair of
    summaries per attachment width (coarser cells for the wider kernels).

    1. Affine start (``affine_start``): x -> A x + b minimising the attachment at the widest
       of ``attachment_widths_mm`` plus ``affine_regularity`` times the mean square of its
       twelve numbers in mm (the columns of A - I scaled by the organ's rms radius, and b):
       the prior that settles what the attachment cannot see, such as a rotation of a nearly
       round organ. From the identity, the warm start ``affine`` (4, 4) or, where the
       contour's centre of area moved by more than that width, that shift, whichever fits
       best. With ``affine_robust``, then refit so that a local change of shape does not
       bend it (:func:`robust_affine`). Rotations about the axes that the reference contour
       barely shows (:func:`unseen_rotations` at ``unseen_rotation``; 0: none) are held at
       none: the affine has none about them, and the flow's net turn about them is undone at
       the end (what a round organ's contours cannot show is left at rest, not taken from
       the contours' voxel-scale differences).
    2. LDDMM: momenta at the moved ``controls`` (C, 3) mm minimising
       attachment(flow(A source + b), target) + ``regularity`` * mu^T K(q, q) mu / C, with the
       Gaussian deformation kernel of ``kernel_width_mm`` (K = exp(-|x-y|^2 / sigma^2)) and the
       geodesic shot on ``time_points`` steps of ``method``; from zero or the warm start
       ``momenta`` (C, 3), whichever fits better. The source's cells ride on the flow, their
       varifold tensors carried by its Jacobians (:func:`transported`).

    The LDDMM runs over ``attachment_widths_mm``, coarse to fine; each stage and level until
    the relative decrease of the loss is below ``tolerance`` or after ``max_iterations``
    L-BFGS iterations. With ``refine_warm_start``, warm ``momenta`` that fit the finest
    level better than zero are refined at the finest level only. ``points`` (N, 3) mm
    (default: the controls) are carried by the final flow.
    When the two contours are equal, the identity is the optimum, and the result.
    """
    attach = ATTACHMENTS[attachment]
    started = time.perf_counter()
    n_levels = len(attachment_widths_mm)
    sources = [source] * n_levels if isinstance(source, Target) else list(source)
    targets = [target] * n_levels if isinstance(target, Target) else list(target)
    if len(sources) != n_levels or len(targets) != n_levels:
        raise ValueError("one source and one target summary per attachment width")
    dtype, device = sources[0].cell_centres.dtype, sources[0].cell_centres.device
    radius = float(sources[-1].cell_centres.norm(dim=1).pow(2).mean().sqrt())
    identity = torch.zeros(12, dtype=dtype, device=device)
    params, iterations, retries = identity, 0, 0
    stop = {"max_iterations": max_iterations, "tolerance": tolerance}

    def affinely(p, level):
        matrix = _as_matrix(p, radius)
        c0 = sources[level].cell_centres
        return (c0 @ matrix[:3, :3].T + matrix[:3, 3],
                *transported(sources[level].cell_tensors, sources[level].cell_normals,
                             matrix[:3, :3].expand(len(c0), 3, 3)))

    unseen = (unseen_rotations(sources[-1], radius=radius, threshold=unseen_rotation)
              if unseen_rotation > 0 else torch.zeros((0, 3), dtype=dtype, device=device))
    if affine_start:
        # at the widest attachment only: the global motion; at the finest (the voxel scale of
        # a small organ) twelve numbers would also follow the contour's staircase, a shear or
        # turn along the surface (docs/choices.md: measured on 50 cases)
        def fit(p):
            centres, tensors, _ = affinely(_without_rotations(p, unseen), 0)
            return (attach(centres, tensors, targets[0], attachment_widths_mm[0])
                    + affine_regularity * p.pow(2).mean())

        candidates = [identity] + ([_as_params(affine.to(dtype), radius)]
                                   if affine is not None else [])
        # an organ whose contour's centre of area moved by more than the widest attachment
        # kernel (a patient's move between frames) lies beyond the fit's reach from the
        # identity, which folded the mesh up on the overlap: that shift is a start too
        shift = identity.clone()
        shift[9:] = _centre_of_area(targets[0]) - _centre_of_area(sources[0])
        if float(shift[9:].norm()) > attachment_widths_mm[0]:
            candidates.append(shift)
        params, iterations, retries = _solve(fit, candidates, "the affine start", **stop)
        params = _without_rotations(params, unseen)
        if affine_robust:
            params = robust_affine(sources[-1], targets[-1], params, radius=radius,
                                   rotation_prior=affine_regularity,
                                   prior=ROBUST_PRIOR * affine_regularity,
                                   fixed_axes=unseen)
    with torch.no_grad():
        matrix = _as_matrix(params, radius)
        moved_sources = [affinely(params, lv) for lv in range(n_levels)]
        q0 = controls @ matrix[:3, :3].T + matrix[:3, 3]
        carried = None if points is None else points @ matrix[:3, :3].T + matrix[:3, 3]
        k0 = gaussian(q0, q0, kernel_width_mm)
        scale = float(k0.sum(1).mean())  # u = mu * scale reads in mm of displacement

    def data_term(mu, level):
        y0, ty, ny = moved_sources[level]
        centres, jac = shoot_jacobians(q0, mu, kernel_width_mm, y0, time_points, method)
        return attach(centres, transported(ty, ny, jac)[0], targets[level],
                      attachment_widths_mm[level])

    def energy(mu):  # mu^T K mu, K symmetric
        return (mu * symmetric_matmul(k0, mu)).sum() / len(q0) * scale

    def objective_at(level):
        def objective(v):
            mu = v / scale
            return data_term(mu, level) + regularity * energy(mu)
        return objective

    u = torch.zeros_like(q0)
    candidates, first_level = [u], 0
    if momenta is not None:
        warm = momenta.to(dtype) * scale
        candidates = [u, warm]
        if refine_warm_start:
            # a warm start that fits the finest level better than none is within that
            # level's reach: refined there alone, in about a third fewer iterations and,
            # on known motions of real organs, to a lower error than after another coarse
            # pass (docs/choices.md)
            best, _ = _best_start(objective_at(n_levels - 1), candidates)
            if best is warm:
                candidates, first_level = [warm], n_levels - 1
    for level in range(first_level, n_levels):
        u, its, tries = _solve(objective_at(level), candidates if level == first_level
                               else [u], "the registration", **stop)
        iterations, retries = iterations + its, retries + tries
    with torch.no_grad():
        mu = u / scale
        moved = shoot(q0, mu, kernel_width_mm, time_points, method, points=carried)
        final = moved[0] if points is None else moved[2]
        if len(unseen):
            # no net turn about an axis the contour cannot show: the flow's turn of the bulk
            # of the points about it (:func:`_turn`) is undone, the same rotation R folded
            # into the affine and the momenta (R phi R^-1 is the flow of R mu at R q: the
            # kernel is rigid-invariant), so that the stored transform still gives the points
            base = q0 if points is None else carried
            centre = base.mean(0)
            turn = _rotation(-_turn(base - centre, final - base, unseen))
            final = (final - centre) @ turn.T + centre
            about = torch.eye(4, dtype=dtype, device=device)
            about[:3, :3], about[:3, 3] = turn, centre - turn @ centre
            matrix, mu = about @ matrix, mu @ turn.T
            q0 = q0 @ about[:3, :3].T + about[:3, 3]
            # only the finest level is read again (the attachment reported)
            moved_sources[-1] = affinely(_as_params(matrix, radius), n_levels - 1)
        data = float(data_term(mu, n_levels - 1))
        loss = data + regularity * float(energy(mu))
    if not torch.isfinite(final).all() or not math.isfinite(loss):
        raise RunFailed("the registration gave non-finite points")
    return Registration(matrix, mu, final, loss, data, iterations,
                        time.perf_counter() - started, retries)
