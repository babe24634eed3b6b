"""Seven-point stencils on 3D torch grids, as shifted slices (and the conv3d form they replace).

Grids are (X, Y, Z) tensors; ``spacing`` (3,) mm gives the anisotropic weights 1/dx^2.
On a CPU the slice form is several times faster than a single-channel conv3d (measured in
scripts/bench_feature.py); tests check that both give the same numbers.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def weights(spacing) -> tuple[float, float, float]:
    return tuple(1.0 / float(s) ** 2 for s in spacing)


def neighbour_sum(h: torch.Tensor, spacing) -> torch.Tensor:
    """sum_d w_d (h[x+e_d] + h[x-e_d]) on the interior (X-2, Y-2, Z-2)."""
    wx, wy, wz = weights(spacing)
    return (wx * (h[2:, 1:-1, 1:-1] + h[:-2, 1:-1, 1:-1])
            + wy * (h[1:-1, 2:, 1:-1] + h[1:-1, :-2, 1:-1])
            + wz * (h[1:-1, 1:-1, 2:] + h[1:-1, 1:-1, :-2]))


def laplacian(h: torch.Tensor, spacing) -> torch.Tensor:
    """Discrete Laplacian (mm^-2) of ``h`` on the interior (X-2, Y-2, Z-2)."""
    return neighbour_sum(h, spacing) - 2 * sum(weights(spacing)) * h[1:-1, 1:-1, 1:-1]


def neighbour_sum_conv3d(h: torch.Tensor, spacing) -> torch.Tensor:
    """The same neighbour sum as :func:`neighbour_sum`, written as a conv3d."""
    wx, wy, wz = weights(spacing)
    k = torch.zeros((1, 1, 3, 3, 3), dtype=h.dtype, device=h.device)
    k[0, 0, 0, 1, 1] = k[0, 0, 2, 1, 1] = wx
    k[0, 0, 1, 0, 1] = k[0, 0, 1, 2, 1] = wy
    k[0, 0, 1, 1, 0] = k[0, 0, 1, 1, 2] = wz
    return F.conv3d(h[None, None], k)[0, 0]
