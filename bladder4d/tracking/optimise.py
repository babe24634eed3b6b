"""Minimisers of a smooth scalar function of one vector: L-BFGS with a strong-Wolfe line search,
and Adam as the fallback when it diverges.

Written on numpy float64 vectors, for the registrations' unknowns (12 numbers of an affine, a
few hundred to a few thousand momenta): at that size each torch operation's dispatch costs
more than its arithmetic, and a torch.optim optimizer's first construction in a process
imports torch's compiler (~1.5 s). The function itself (``fun(x) -> (value, gradient)``) may
run on any device and dtype; only the optimiser's own bookkeeping is here.

L-BFGS: Nocedal & Wright, *Numerical Optimization* (2006), algorithm 7.4 (the two-loop
recursion, the initial Hessian scaled by s.y / y.y) with the line search of algorithms 3.5
and 3.6 (bracketing, then zoom by safeguarded cubic interpolation).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

Function = Callable[[np.ndarray], tuple[float, np.ndarray]]

# strong-Wolfe constants: sufficient decrease and curvature (the usual quasi-Newton values)
WOLFE_DECREASE = 1e-4
WOLFE_CURVATURE = 0.9
MAX_LINE_SEARCH = 25  # evaluations of one line search, at most
HISTORY = 20  # (s, y) pairs kept
# a step is abandoned when its bracket is narrower than this along every coordinate, and an
# update pair kept only where its curvature s.y exceeds CURVATURE_FLOOR (round-off otherwise)
STEP_FLOOR = 1e-9
CURVATURE_FLOOR = 1e-10
EXPLODING = 1e3  # Adam has diverged where its value grew this many times over the start's


@dataclass
class Result:
    """``x`` the last accepted point, ``value`` the function there, ``iterations`` the steps
    accepted, ``evaluations`` the calls of the function made by the minimiser."""

    x: np.ndarray
    value: float
    iterations: int
    evaluations: int


@dataclass
class _Trial:
    step: float
    value: float
    grad: np.ndarray
    slope: float  # directional derivative grad . d


def _cubic_step(a: _Trial, b: _Trial, low: float, high: float) -> float:
    """The minimiser of the cubic through (a.step, a.value, a.slope) and (b.step, b.value,
    b.slope), kept within [low, high]; the middle of that interval where the cubic has no
    minimum (or the data are degenerate)."""
    width = b.step - a.step
    if width == 0:
        return (low + high) / 2
    d1 = a.slope + b.slope - 3 * (a.value - b.value) / (a.step - b.step)
    square = d1 * d1 - a.slope * b.slope
    if not square >= 0:
        return (low + high) / 2
    d2 = math.copysign(math.sqrt(square), width)
    denominator = b.slope - a.slope + 2 * d2
    if denominator == 0 or not math.isfinite(denominator):
        return (low + high) / 2
    step = b.step - width * (b.slope + d2 - d1) / denominator
    return min(max(step, low), high) if math.isfinite(step) else (low + high) / 2


def _line_search(evaluate: Callable[[float], _Trial], start: _Trial, step: float,
                 direction_size: float, budget: int) -> tuple[_Trial, int]:
    """A step along the descent direction meeting the strong Wolfe conditions, from
    ``start`` (step 0) trying ``step`` first; ``evaluate(t)`` gives the trial at step t.
    Non-finite values count as too long a step. Returns the accepted trial (``start``
    itself when no step decreased the function) and the evaluations made (<= ``budget``)."""
    decrease = WOLFE_DECREASE * start.slope
    curvature = -WOLFE_CURVATURE * start.slope
    made = 0

    def acceptable(t: _Trial) -> bool:  # sufficient decrease
        return math.isfinite(t.value) and t.value <= start.value + t.step * decrease

    previous, best = start, start
    low = high = None
    while made < budget:  # bracketing: grow the step until the minimum lies behind it
        trial = evaluate(step)
        made += 1
        if not acceptable(trial) or (made > 1 and trial.value >= previous.value):
            low, high = previous, trial
            break
        best = trial
        if abs(trial.slope) <= curvature:
            return trial, made
        if trial.slope >= 0:
            low, high = trial, previous
            break
        grown = _cubic_step(previous, trial, step + 0.01 * (step - previous.step), 10 * step)
        previous, step = trial, grown
    if low is None:
        return best, made
    while made < budget:  # zoom: shrink [low, high] around a point meeting both conditions
        width = abs(high.step - low.step)
        if width * direction_size < STEP_FLOOR:
            break
        if math.isfinite(high.value) and math.isfinite(high.slope):
            inner = (min(low.step, high.step) + 0.1 * width,
                     max(low.step, high.step) - 0.1 * width)
            step = _cubic_step(low, high, *inner)
        else:  # beyond the function's domain: bisect
            step = (low.step + high.step) / 2
        trial = evaluate(step)
        made += 1
        if not acceptable(trial) or trial.value >= low.value:
            high = trial
            continue
        if abs(trial.slope) <= curvature:
            return trial, made
        if trial.slope * (high.step - low.step) >= 0:
            high = low
        low = trial
    return (low if low.value < start.value else start), made


def lbfgs(fun: Function, x0: np.ndarray, *, max_iterations: int, max_evaluations: int,
          tolerance: float, first_step: float = 1.0, block: int = 5,
          start: tuple[float, np.ndarray] | None = None) -> Result:
    """Minimise ``fun`` (x (n,) float64 -> (value, gradient (n,))) from ``x0`` by L-BFGS.

    Stops after ``max_iterations`` accepted steps or ``max_evaluations`` calls of ``fun``
    made here (the start's included unless ``start`` is given), when the value fell by less
    than ``tolerance`` (relative) over the last ``block`` steps, or when no step along the
    direction decreases it. Each line search tries ``first_step`` first (the first one,
    ``first_step`` / the gradient's L1 norm where that is smaller, as the gradient's scale
    is unknown then). ``start``: the (value, gradient) at ``x0`` where known. Raises
    FloatingPointError where the value at ``x0`` is not finite.
    """
    x = np.array(x0, dtype=np.float64)
    value, grad = start if start is not None else fun(x)
    evaluations = 0 if start is not None else 1
    if not math.isfinite(value):
        raise FloatingPointError
    steps: deque[tuple[np.ndarray, np.ndarray, float]] = deque(maxlen=HISTORY)
    iterations, block_value = 0, value
    while iterations < max_iterations and evaluations < max_evaluations:
        if not np.abs(grad).max() > 1e-12:
            break
        direction = _two_loop(grad, steps)
        slope = float(grad @ direction)
        if not slope < -1e-14:
            break
        step = (first_step if iterations
                else first_step * min(1.0, 1.0 / float(np.abs(grad).sum())))

        def evaluate(t: float, d=direction, base=x) -> _Trial:
            f, g = fun(base + t * d)
            return _Trial(t, float(f), g, float(g @ d))

        here = _Trial(0.0, value, grad, slope)
        budget = min(MAX_LINE_SEARCH, max_evaluations - evaluations)
        accepted, made = _line_search(evaluate, here, step, float(np.abs(direction).max()),
                                      budget)
        evaluations += made
        if accepted is here:
            break
        s = accepted.step * direction
        y = accepted.grad - grad
        curvature = float(s @ y)
        if curvature > CURVATURE_FLOOR:
            steps.append((s, y, 1.0 / curvature))
        x, value, grad = x + s, accepted.value, accepted.grad
        iterations += 1
        if iterations % block == 0:
            if block_value - value <= tolerance * abs(block_value):
                break
            block_value = value
    return Result(x, value, iterations, evaluations)


def _two_loop(grad: np.ndarray, steps: deque) -> np.ndarray:
    """-H grad for the L-BFGS inverse-Hessian estimate H of the kept (s, y, 1 / s.y) pairs,
    its initial H0 = (s.y / y.y) I of the latest pair (the identity without pairs)."""
    q = -grad
    alphas = []
    for s, y, rho in reversed(steps):
        alpha = rho * float(s @ q)
        q = q - alpha * y
        alphas.append(alpha)
    if steps:
        s, y, rho = steps[-1]
        q = q / (rho * float(y @ y))
    for (s, y, rho), alpha in zip(steps, reversed(alphas), strict=True):
        beta = rho * float(y @ q)
        q = q + (alpha - beta) * s
    return q


def adam(fun: Function, x0: np.ndarray, *, max_iterations: int, tolerance: float,
         learning_rate: float, block: int = 5, betas: tuple[float, float] = (0.9, 0.999),
         eps: float = 1e-8, start: tuple[float, np.ndarray] | None = None) -> Result:
    """Minimise ``fun`` from ``x0`` by Adam (Kingma & Ba 2015) with step ``learning_rate`` (in
    the units of x): ``block`` steps at a time until the value fell by less than
    ``tolerance`` (relative) over a block, or after ``max_iterations`` steps. Raises
    FloatingPointError where a value is not finite or grew :data:`EXPLODING` times."""
    x = np.array(x0, dtype=np.float64)
    value, grad = start if start is not None else fun(x)
    evaluations = 0 if start is not None else 1
    first, second = np.zeros_like(x), np.zeros_like(x)
    iterations, block_value, ceiling = 0, value, EXPLODING * max(abs(value), 1e-12)
    while iterations < max_iterations:
        if not math.isfinite(value):
            raise FloatingPointError
        iterations += 1
        first = betas[0] * first + (1 - betas[0]) * grad
        second = betas[1] * second + (1 - betas[1]) * grad * grad
        corrected = first / (1 - betas[0] ** iterations)
        scale = np.sqrt(second / (1 - betas[1] ** iterations)) + eps
        x = x - learning_rate * corrected / scale
        value, grad = fun(x)
        evaluations += 1
        if iterations % block == 0:
            if not math.isfinite(value) or value > ceiling:
                raise FloatingPointError
            if block_value - value <= tolerance * abs(block_value):
                break
            block_value = value
    return Result(x, value, iterations, evaluations)
