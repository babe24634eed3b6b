"""Hamiltonian geodesic shooting of control points and momenta (LDDMM), integrated by torchdiffeq.

With H(q, mu) = 1/2 sum_ij mu_i . mu_j K(q_i, q_j) and the Gaussian kernel
K = exp(-|q_i - q_j|^2 / sigma^2):

    dq_i/dt  =  dH/dmu_i = sum_j K_ij mu_j
    dmu_i/dt = -dH/dq_i  = (2 / sigma^2) sum_j (mu_i . mu_j) K_ij (q_i - q_j)

Points x are carried by the velocity v(x, t) = sum_i K(x, q_i(t)) mu_i(t). The closed form of
dH/dq is the hot loop; tests check it against autograd.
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
    k = gaussian(q, q, sigma)
    w = k * (mu @ mu.T)
    dmu = (2.0 / sigma**2) * (w.sum(1, keepdim=True) * q - w @ q)
    return k @ mu, dmu


class _Geodesic(torch.nn.Module):
    def __init__(self, sigma: float, n_points: int):
        super().__init__()
        self.sigma = sigma
        self.n_points = n_points

    def forward(self, t, state):
        q, mu, x = state
        dq, dmu = hamiltonian_rhs(q, mu, self.sigma)
        dx = gaussian(x, q, self.sigma) @ mu if self.n_points else x
        return dq, dmu, dx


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
    x0 = points if points is not None else q0[:0]
    q, mu, x = odeint(_Geodesic(sigma, len(x0)), (q0, mu0, x0), t, method=method)
    return q[-1], mu[-1], (x[-1] if points is not None else None)
