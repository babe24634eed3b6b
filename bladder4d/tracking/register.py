"""One registration: momenta at the control points that shoot a mesh onto a contour."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from bladder4d.errors import RunFailed
from bladder4d.tracking.attachments import ATTACHMENTS, Target
from bladder4d.tracking.kernels import gaussian
from bladder4d.tracking.shooting import shoot


def grid_control_points(vertices: np.ndarray, spacing: float, margin: float) -> np.ndarray:
    """(C, 3) regular grid of control points (mm) over the vertices' box grown by ``margin``."""
    lo, hi = vertices.min(0) - margin, vertices.max(0) + margin
    counts = np.maximum(np.ceil((hi - lo) / spacing).astype(int), 1) + 1
    centre = (lo + hi) / 2
    axes = [centre[d] + (np.arange(counts[d]) - (counts[d] - 1) / 2) * spacing for d in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


@dataclass
class Registration:
    """Result: momenta (C, 3), deformed vertices (N, 3) mm, and the optimisation's figures."""

    momenta: torch.Tensor
    vertices: torch.Tensor
    loss: float
    attachment: float
    iterations: int
    seconds: float
    retries: int


def register(
    source: Target,
    target: Target,
    params: dict,
    controls: torch.Tensor | None = None,
    momenta: torch.Tensor | None = None,
) -> Registration:
    """Minimise attachment(flow(source), target) + gamma * mu^T K(q, q) mu / C over the momenta.

    ``source`` is the mesh as a surface (its points are the N vertices, mm). The geodesic from
    ``controls`` (C, 3) mm (default: the vertices themselves, as in the paper) flows the
    vertices. ``momenta`` (C, 3) warm-starts (e.g. the previous frame's). Gradients by autograd.
    Adam on
    u = mu * (mean row sum of K), which reads in mm per unit time, or L-BFGS. Stops when the
    loss fell by less than ``tolerance`` (relative) over 10 Adam steps or one L-BFGS iteration,
    or after ``max_iterations`` Adam steps / ``lbfgs_iterations`` L-BFGS iterations.
    A NaN or exploding loss is retried with a 4x smaller step, twice; then RunFailed.
    """
    vertices = source.points
    q0 = vertices if controls is None else controls
    sigma = params["kernel_width"]
    with torch.no_grad():
        k0 = gaussian(q0, q0, sigma)
        scale = float(k0.sum(1).mean())
    start = momenta.detach() * scale if momenta is not None else torch.zeros_like(q0)
    lr = params["learning_rate"]
    started = time.perf_counter()
    for retry in range(3):
        try:
            result = _optimise(source, target, params, q0, controls is not None, k0,
                               start.clone(), scale, lr)
        except FloatingPointError:
            lr /= 4
            continue
        result.seconds = time.perf_counter() - started
        result.retries = retry
        return result
    raise RunFailed("registration diverged (NaN or exploding loss) even with a 16x smaller step")


def _optimise(source, target, params, q0, separate, k0, u, scale, lr) -> Registration:
    sigma, gamma = params["kernel_width"], params["regularity"]
    attach = ATTACHMENTS[params["attachment"]]
    u.requires_grad_(True)

    def flow(mu):
        q1, _, x1 = shoot(q0, mu, sigma, params["time_points"], params["method"],
                          points=source.points if separate else None)
        return x1 if separate else q1

    def objective():
        mu = u / scale
        data = attach(flow(mu), source.tris, target)
        energy = (k0 * (mu @ mu.T)).sum() / len(q0) * scale
        return data + gamma * energy, data

    history: list[float] = []
    lbfgs = params["optimizer"] == "lbfgs"
    if lbfgs:
        opt = torch.optim.LBFGS([u], lr=1.0, max_iter=params["lbfgs_inner"],
                                line_search_fn="strong_wolfe")
    else:
        opt = torch.optim.Adam([u], lr=lr)

    def closure():
        opt.zero_grad()
        loss, _ = objective()
        loss.backward()
        return loss

    it = 0
    steps = params["lbfgs_iterations"] if lbfgs else params["max_iterations"]
    for it in range(1, steps + 1):  # noqa: B007 (it is reported)
        loss = float(opt.step(closure).detach()) if lbfgs else float(closure().detach())
        if not lbfgs:
            opt.step()
        if not math.isfinite(loss) or (history and loss > 1e3 * max(history[0], 1e-12)):
            raise FloatingPointError
        history.append(loss)
        window = 1 if lbfgs else 10
        if len(history) > window and (
            history[-1 - window] - loss < params["tolerance"] * abs(history[-1 - window])
        ):
            break
    with torch.no_grad():
        loss_t, data = objective()
        x1 = flow(u / scale)
    if not torch.isfinite(x1).all() or not math.isfinite(float(loss_t)):
        raise FloatingPointError
    return Registration((u / scale).detach(), x1.detach(), float(loss_t), float(data), it, 0.0, 0)
