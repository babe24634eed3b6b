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

from bladder4d.tracking.kernels import gaussian, symmetric_matmul, thin_matmul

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
    dmu = (2.0 / sigma**2) * (w.sum(1, keepdim=True) * q - symmetric_matmul(w, q))
    return k, w, symmetric_matmul(k, mu), dmu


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
        return dq, dmu, thin_matmul(g, mu)

    @staticmethod
    def backward(ctx, a, b, c):
        q, mu, x, k, w, g = ctx.saved_tensors
        return (*_geodesic_backward(q, mu, x, k, w, a, b, g * (c @ mu.T), thin_matmul(g.T, c),
                                    ctx.s), None)


def _with_ones(t: torch.Tensor) -> torch.Tensor:
    """[t, 1] (n, k + 1): one product with it gives a matrix's product with t and its row sums."""
    return torch.cat([t, t.new_ones((len(t), 1))], 1)


def _geodesic_backward(q, mu, x, k, w, a, b, r, g_t_c, s):
    """(d/dq, d/dmu, d/dx) of :class:`ShootingRHS` for cotangents a, b of dq, dmu, with
    R = ``r`` the factor of the derivative of G = K(x, q) (G * (c mu^T) for the cotangent c of
    dx; the Jacobians of :class:`JacobianRHS` add their own term to it), ``g_t_c`` = G^T c,
    s = 1 / sigma^2. Each (M, N) and (N, N) matrix is read by as few products as can be (one
    with [t, 1] gives M t and the row sums together), and a sum X + X^T is never formed: its
    product is X t + X^T t, the second a transposed product, which a CPU's GEMM runs as fast
    as a plain one. The passes over those matrices, not the arithmetic, are the time."""
    s2 = 2 * s
    # D_ij = b_i.q_i - b_i.q_j in one pass
    d = torch.addmm((b * q).sum(1, keepdim=True), b, q.T, alpha=-1.0)
    kd = k * d
    grad_mu = (symmetric_matmul(k, a) + s2 * (thin_matmul(kd, mu) + thin_matmul(kd.T, mu))
               + g_t_c)
    # S = X + X^T with X = P + 2s W*D, P = K * (a mu^T)
    half = torch.addcmul(k * (a @ mu.T), w, d, value=s2)
    w_b = symmetric_matmul(w, _with_ones(b))            # W b and W 1
    with_ones_q = _with_ones(q)
    sym_q = thin_matmul(half, with_ones_q) + thin_matmul(half.T, with_ones_q)
    r_t_x = thin_matmul(r.T, _with_ones(x))             # R^T x and R^T 1
    r_q = thin_matmul(r, with_ones_q)                   # R q and R 1
    grad_q = s2 * (w_b[:, 3:] * b - w_b[:, :3] - sym_q[:, 3:] * q + sym_q[:, :3]
                   + r_t_x[:, :3] - r_t_x[:, 3:] * q)
    grad_x = -s2 * (r_q[:, 3:] * x - r_q[:, :3])
    return grad_q, grad_mu, grad_x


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


class JacobianRHS(torch.autograd.Function):
    """(dq/dt, dmu/dt, dx/dt, dJ/dt) of the geodesic with carried points x (M, 3) and their flow
    Jacobians J (M, 3, 3): dJ/dt = A J, A_m = Dv(x_m) = -2s sum_i G_mi mu_i (x_m - q_i)^T,
    s = 1 / sigma^2, G = K(x, q). The kernel G is built once for both x and J, and the backward
    pass is written out: for a cotangent C (M, 3, 3) of dJ/dt, with E_m = C_m J_m^T,
    e_m = E_m x_m and H_mi = mu_i . E_m (x_m - q_i),

      d/dJ  = A^T C
      d/dmu = -2s (G^T e - (sum_m G_mi E_m) q_i)
      d/dx  = -2s E_m^T dx_m,    d/dq = 2s (sum_m G_mi E_m)^T mu_i,

    plus the kernel's own derivative, which joins that of :class:`ShootingRHS` with
    R = G * (c mu^T - 2s H) in place of G * (c mu^T). Tests check it against autograd.
    """

    @staticmethod
    def forward(ctx, q, mu, x, jac, sigma):
        n, m = len(q), len(x)
        k, w, dq, dmu = _rhs_terms(q, mu, sigma)
        g = gaussian(x, q, sigma)
        # G mu and G (mu q^T) in one product
        both = thin_matmul(g, torch.cat([mu, (mu[:, :, None] * q[:, None, :]).reshape(n, 9)], 1))
        dx, moments = both[:, :3], both[:, 3:]
        grad_v = (-2.0 / sigma**2) * (dx[:, :, None] * x[:, None, :] - moments.view(m, 3, 3))
        ctx.save_for_backward(q, mu, x, jac, k, w, g, dx, grad_v)
        ctx.s = 1.0 / sigma**2
        return dq, dmu, dx, grad_v @ jac

    @staticmethod
    def backward(ctx, a, b, c, cj):
        q, mu, x, jac, k, w, g, dx, grad_v = ctx.saved_tensors
        a, b, c, cj = (torch.zeros_like(t) if g_ is None else g_
                       for g_, t in ((a, q), (b, mu), (c, x), (cj, jac)))
        s2 = 2 * ctx.s
        n, m = len(q), len(x)
        big_e = cj @ jac.transpose(-1, -2)                                  # (M, 3, 3)
        e = (big_e @ x[:, :, None]).squeeze(-1)                             # (M, 3)
        mq = (mu[:, :, None] * q[:, None, :]).reshape(n, 9)
        # R = G * (c mu^T - 2s H) = G * ([c - 2s e, 2s E] [mu, mu q^T]^T): one product
        r = g * (torch.cat([c - s2 * e, s2 * big_e.reshape(m, 9)], 1)
                 @ torch.cat([mu, mq], 1).T)
        # G^T c, G^T e and sum_m G_mi E_m in one product
        g_t = thin_matmul(g.T, torch.cat([c, e, big_e.reshape(m, 9)], 1))
        ge = g_t[:, 6:].reshape(n, 3, 3)
        grad_q, grad_mu, grad_x = _geodesic_backward(q, mu, x, k, w, a, b, r, g_t[:, :3],
                                                     ctx.s)
        grad_mu = grad_mu - s2 * (g_t[:, 3:6] - (ge @ q[:, :, None]).squeeze(-1))
        grad_q = grad_q + s2 * (ge.transpose(-1, -2) @ mu[:, :, None]).squeeze(-1)
        grad_x = grad_x - s2 * (big_e.transpose(-1, -2) @ dx[:, :, None]).squeeze(-1)
        return grad_q, grad_mu, grad_x, grad_v.transpose(-1, -2) @ cj, None


class _GeodesicWithJacobians(torch.nn.Module):
    """The geodesic's right-hand side with points x (M, 3) and their flow Jacobians J (M, 3, 3)
    (:class:`JacobianRHS`), on one stacked state [q; mu; x; J as (3M, 3) rows]."""

    def __init__(self, sigma: float, n_controls: int, n_points: int):
        super().__init__()
        self.sigma, self.n, self.m = sigma, n_controls, n_points

    def forward(self, t, state):
        n, m = self.n, self.m
        dq, dmu, dx, djac = JacobianRHS.apply(state[:n], state[n : 2 * n],
                                              state[2 * n : 2 * n + m],
                                              state[2 * n + m :].view(m, 3, 3), self.sigma)
        return torch.cat([dq, dmu, dx, djac.reshape(3 * m, 3)])


def shoot_jacobians(
    q0: torch.Tensor,
    mu0: torch.Tensor,
    sigma: float,
    points: torch.Tensor,
    time_points: int = 2,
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
