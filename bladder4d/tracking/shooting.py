"""Hamiltonian geodesic shooting of control points and momenta (LDDMM), integrated by torchdiffeq.

With H(q, mu) = 1/2 sum_ij mu_i . mu_j K(q_i, q_j) and the Gaussian kernel
K = exp(-|q_i - q_j|^2 / sigma^2):

    dq_i/dt  =  dH/dmu_i = sum_j K_ij mu_j
    dmu_i/dt = -dH/dq_i  = (2 / sigma^2) sum_j (mu_i . mu_j) K_ij (q_i - q_j)

Points x are carried by the velocity v(x, t) = sum_i K(x, q_i(t)) mu_i(t). The right-hand
side is the hot loop: :class:`ShootingRHS` computes it and its vector-Jacobian product in
closed form (one autograd node per step instead of ~20, ~1.3x faster shooting with gradients);
tests check both against autograd of the plain expressions.
"""

from __future__ import annotations

import torch
from torchdiffeq import odeint

from bladder4d.tracking.kernels import gaussian

METHODS = ("euler", "midpoint", "rk4")


def hamiltonian(q: torch.Tensor, mu: torch.Tensor, sigma: float) -> torch.Tensor:
    """H = 1/2 mu^T K(q, q) mu for q, mu (N, 3); a scalar."""
    return 0.5 * (gaussian(q, q, sigma) * (mu @ mu.T)).sum()


def hamiltonian_rhs(q: torch.Tensor, mu: torch.Tensor, sigma: float):
    """(dq/dt, dmu/dt), each (N, 3), in closed form for the Gaussian kernel."""
    _, _, dq, dmu = _rhs_terms(q, mu, sigma)
    return dq, dmu


def _rhs_terms(q: torch.Tensor, mu: torch.Tensor, sigma: float):
    """K(q, q), W = K * (mu mu^T), dq/dt = K mu and dmu/dt = (2 / sigma^2)(diag(W 1) q - W q)."""
    k = gaussian(q, q, sigma)
    w = k * (mu @ mu.T)
    dmu = (2.0 / sigma**2) * (w.sum(1, keepdim=True) * q - w @ q)
    return k, w, k @ mu, dmu


class ShootingRHS(torch.autograd.Function):
    """(dq/dt, dmu/dt, dx/dt) of the geodesic for q, mu (N, 3) and carried points x (M, 3),
    with the backward pass written out for the Gaussian kernel (s = 1 / sigma^2):

    for cotangents (a, b, c) of the three outputs, with K = K(q, q), G = K(x, q),
    W = K * (mu mu^T), P = K * (a mu^T), D_ij = b_i . (q_i - q_j), R = G * (c mu^T):
      d/dmu = K a + 2s (K*D + (K*D)^T) mu + G^T c
      d/dx  = -2s (diag(R 1) x - R q)
      d/dq  = 2s (diag(W 1) b - W b) - 2s (diag(S 1) q - S q) + 2s (R^T x - diag(R^T 1) q),
              S = P + P^T + 2s (W*D + (W*D)^T).
    """

    @staticmethod
    def forward(ctx, q, mu, x, sigma):
        k, w, dq, dmu = _rhs_terms(q, mu, sigma)
        g = gaussian(x, q, sigma)
        ctx.save_for_backward(q, mu, x, k, w, g)
        ctx.s = 1.0 / sigma**2
        return dq, dmu, g @ mu

    @staticmethod
    def backward(ctx, a, b, c):
        q, mu, x, k, w, g = ctx.saved_tensors
        s2 = 2 * ctx.s
        d = (b * q).sum(1, keepdim=True) - b @ q.T          # D_ij = b_i.q_i - b_i.q_j
        kd = k * d
        grad_mu = k @ a + s2 * ((kd + kd.T) @ mu) + g.T @ c
        p = k * (a @ mu.T)
        wd = w * d
        sym = p + p.T + s2 * (wd + wd.T)
        r = g * (c @ mu.T)
        grad_q = (s2 * (w.sum(1, keepdim=True) * b - w @ b)
                  - s2 * (sym.sum(1, keepdim=True) * q - sym @ q)
                  + s2 * (r.T @ x - r.sum(0)[:, None] * q))
        grad_x = -s2 * (r.sum(1, keepdim=True) * x - r @ q)
        return grad_q, grad_mu, grad_x, None


class _Geodesic(torch.nn.Module):
    """The geodesic's right-hand side on one stacked state (N + N + M, 3) = [q; mu; x]:
    a single tensor spares torchdiffeq the per-step packing of a tuple state."""

    def __init__(self, sigma: float, n_controls: int):
        super().__init__()
        self.sigma = sigma
        self.n = n_controls

    def forward(self, t, state):
        n = self.n
        dq, dmu, dx = ShootingRHS.apply(state[:n], state[n : 2 * n], state[2 * n :],
                                        self.sigma)
        return torch.cat([dq, dmu, dx])


def shoot(
    q0: torch.Tensor,
    mu0: torch.Tensor,
    sigma: float,
    time_points: int = 15,
    method: str = "rk4",
    points: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Integrate the geodesic from t = 0 to 1 on ``time_points`` fixed steps.

    q0, mu0: (N, 3) control points (mm) and momenta; points: optional (M, 3) points (mm) flowed
    by the velocity field. Returns q(1), mu(1) and the flowed points (or None).
    """
    if method not in METHODS:
        raise ValueError(f"unknown integration method {method!r}; choose from {METHODS}")
    t = torch.linspace(0.0, 1.0, time_points, dtype=q0.dtype, device=q0.device)
    n = len(q0)
    x0 = points if points is not None else q0[:0]
    end = odeint(_Geodesic(sigma, n), torch.cat([q0, mu0, x0]), t, method=method)[-1]
    return end[:n], end[n : 2 * n], (end[2 * n :] if points is not None else None)


class _GeodesicWithJacobians(torch.nn.Module):
    """The geodesic's right-hand side with points x (M, 3) and their flow Jacobians J (M, 3, 3):
    dJ/dt = Dv(x) J, Dv(x) = -(2 / sigma^2) sum_i K(x, q_i) mu_i (x - q_i)^T. State
    [q; mu; x; J as (3M, 3) rows]."""

    def __init__(self, sigma: float, n_controls: int, n_points: int):
        super().__init__()
        self.sigma, self.n, self.m = sigma, n_controls, n_points

    def forward(self, t, state):
        n, m = self.n, self.m
        q, mu, x = state[:n], state[n : 2 * n], state[2 * n : 2 * n + m]
        jac = state[2 * n + m :].view(m, 3, 3)
        dq, dmu, dx = ShootingRHS.apply(q, mu, x, self.sigma)
        g = gaussian(x, q, self.sigma)
        moments = g @ (mu[:, :, None] * q[:, None, :]).reshape(n, 9)      # sum K mu q^T
        grad_v = (-2.0 / self.sigma**2) * (dx[:, :, None] * x[:, None, :] - moments.view(m, 3, 3))
        return torch.cat([dq, dmu, dx, (grad_v @ jac).reshape(3 * m, 3)])


def shoot_jacobians(
    q0: torch.Tensor,
    mu0: torch.Tensor,
    sigma: float,
    points: torch.Tensor,
    time_points: int = 3,
    method: str = "midpoint",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Flow ``points`` (M, 3) mm along the geodesic of (q0, mu0) (N, 3) from t = 0 to 1, with
    the Jacobians (M, 3, 3) of the flow at them (identity at t = 0). Returns (x(1), J(1))."""
    if method not in METHODS:
        raise ValueError(f"unknown integration method {method!r}; choose from {METHODS}")
    t = torch.linspace(0.0, 1.0, time_points, dtype=q0.dtype, device=q0.device)
    n, m = len(q0), len(points)
    eye = torch.eye(3, dtype=q0.dtype, device=q0.device).expand(m, 3, 3).reshape(3 * m, 3)
    end = odeint(_GeodesicWithJacobians(sigma, n, m), torch.cat([q0, mu0, points, eye]), t,
                 method=method)[-1]
    return end[2 * n : 2 * n + m], end[2 * n + m :].view(m, 3, 3)
