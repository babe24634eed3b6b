"""Kernel product timing: K(x, y) @ v (24 columns, the varifold's one-sided forward) from the
whole Gaussian kernel matrix against the same product made a block of rows at a time
(`bladder4d.tracking.kernels.gaussian_product`), at the sizes of tracked contours: the cell
summaries of the finest attachment level have 1,100 (the frog eye) to 2,650 (the frog liver)
cells, and the coarse level a quarter of that.

    python scripts/bench_kernels.py [--threads 1,2] [--sizes 650,1100,1500,2200,2650]

Points: a sphere's surface of the organ's size (cells ~4 mm apart), kernel width 6.5 mm
(float32). Prints, per thread count and size, the best of 5 rounds of 10 products for each
form (ms), their ratio and the largest difference relative to the largest entry.
"""

import argparse
import time

import torch

from bladder4d.tracking.kernels import gaussian, gaussian_product, thin_matmul


def best_ms(fn, *args, rounds: int = 5, reps: int = 10) -> float:
    """The best of ``rounds`` mean times (ms) of ``reps`` calls of fn(*args)."""
    fn(*args)
    best = float("inf")
    for _ in range(rounds):
        started = time.perf_counter()
        for _ in range(reps):
            fn(*args)
        best = min(best, (time.perf_counter() - started) / reps * 1e3)
    return best


def whole_product(points: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
    return thin_matmul(gaussian(points, points, 6.5), values)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--sizes", default="650,1100,1500,2200,2650")
    args = ap.parse_args()
    gen = torch.Generator().manual_seed(0)
    for threads in map(int, args.threads.split(",")):
        torch.set_num_threads(threads)
        for n in map(int, args.sizes.split(",")):
            # n cells about 4 mm apart on a sphere: radius sqrt(n * 16 / (4 pi)) mm
            points = torch.randn(n, 3, generator=gen)
            points *= (n * 16 / (4 * torch.pi)) ** 0.5 / points.norm(dim=1, keepdim=True)
            values = torch.randn(n, 24, generator=gen)
            whole = whole_product(points, values)
            blocks = gaussian_product(points, points, values, 6.5)
            diff = float((blocks - whole).abs().max() / whole.abs().max())
            t_whole = best_ms(whole_product, points, values)
            t_blocks = best_ms(gaussian_product, points, points, values, 6.5)
            print(f"{threads} thread(s)  {n:5d} x {n:5d}: whole matrix {t_whole:7.2f} ms, "
                  f"blocks of rows {t_blocks:7.2f} ms, {t_whole / t_blocks:4.2f}x "
                  f"(difference {diff:.1e})", flush=True)


if __name__ == "__main__":
    main()
