"""The minimisers of bladder4d.tracking.optimise on functions whose minimum is known."""

import math

import numpy as np
import pytest

from bladder4d.tracking import optimise


def _rosenbrock(x):
    value = (1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2
    grad = np.array([-2 * (1 - x[0]) - 400 * x[0] * (x[1] - x[0] ** 2),
                     200 * (x[1] - x[0] ** 2)])
    return value, grad


def test_lbfgs_reaches_rosenbrocks_minimum_descending_at_every_step():
    values = []

    def recorded(x):
        value, grad = _rosenbrock(x)
        values.append(value)
        return value, grad

    result = optimise.lbfgs(recorded, np.array([-1.2, 1.0]), max_iterations=200,
                            max_evaluations=400, tolerance=0.0)
    assert np.allclose(result.x, [1.0, 1.0], atol=1e-6)
    assert result.value < 1e-12
    assert result.evaluations == len(values)
    # a descent method: what it returns is the lowest value it ever saw, and it took
    # about one evaluation a step (the line search's first trial mostly accepted)
    assert result.value == min(values)
    assert result.evaluations < 1.6 * result.iterations


def test_lbfgs_on_an_ill_conditioned_quadratic_keeps_pace_with_scipys():
    """Condition number 1e3 in 40 dimensions: the error after as many iterations as scipy's
    L-BFGS-B (same history) is of the same order as scipy's, and it converges."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(3)
    basis, _ = np.linalg.qr(rng.normal(size=(40, 40)))
    hessian = basis @ np.diag(np.geomspace(1.0, 1e3, 40)) @ basis.T
    centre = rng.normal(size=40)

    def quadratic(x):
        r = x - centre
        return 0.5 * float(r @ hessian @ r), hessian @ r

    for iterations in (40, 120):
        ours = optimise.lbfgs(quadratic, np.zeros(40), max_iterations=iterations,
                              max_evaluations=10 * iterations, tolerance=0.0)
        scipys = minimize(quadratic, np.zeros(40), jac=True, method="L-BFGS-B",
                          options={"maxiter": iterations, "maxcor": optimise.HISTORY,
                                   "gtol": 0.0, "ftol": 0.0})
        ours_error = np.abs(ours.x - centre).max()
        assert ours_error < 2 * np.abs(scipys.x - centre).max()
        assert ours.evaluations < 1.2 * iterations
    converged = optimise.lbfgs(quadratic, np.zeros(40), max_iterations=300,
                               max_evaluations=600, tolerance=0.0)
    assert np.abs(converged.x - centre).max() < 1e-6


def test_lbfgs_stops_after_its_budget_and_on_a_stalled_decrease():
    def bowl(x):
        return float(x @ x), 2 * x

    capped = optimise.lbfgs(_rosenbrock, np.array([-1.2, 1.0]), max_iterations=4,
                            max_evaluations=100, tolerance=0.0)
    assert capped.iterations == 4
    counted = optimise.lbfgs(_rosenbrock, np.array([-1.2, 1.0]), max_iterations=100,
                             max_evaluations=7, tolerance=0.0)
    assert counted.evaluations <= 7
    # a bowl is solved in one step; then no direction descends and it stops early
    solved = optimise.lbfgs(bowl, np.array([3.0, -4.0]), max_iterations=50,
                            max_evaluations=100, tolerance=1e-3)
    assert solved.iterations < 5 and solved.value < 1e-20


def test_lbfgs_takes_non_finite_values_for_too_long_a_step():
    """A function undefined beyond x = 4: a first step landing there is shortened, and the
    minimum at 3 is still found."""

    def partial(x):
        if x[0] > 4:
            return math.nan, np.array([math.nan])
        return float((x[0] - 3) ** 2), np.array([2 * (x[0] - 3)])

    result = optimise.lbfgs(partial, np.array([0.0]), max_iterations=50, max_evaluations=100,
                            tolerance=0.0, first_step=10.0)
    assert result.x[0] == pytest.approx(3.0, abs=1e-6)
    with pytest.raises(FloatingPointError):
        optimise.lbfgs(partial, np.array([5.0]), max_iterations=5, max_evaluations=10,
                       tolerance=0.0)


def test_adam_approaches_the_minimum_and_raises_on_a_non_finite_value():
    centre = np.array([1.0, -2.0, 0.5])
    weights = np.array([1.0, 4.0, 9.0])

    def bowl(x):
        return float(((x - centre) ** 2 * weights).sum()), 2 * (x - centre) * weights

    result = optimise.adam(bowl, np.zeros(3), max_iterations=3000, tolerance=1e-12,
                           learning_rate=0.01)
    assert np.abs(result.x - centre).max() < 0.02

    def root(x):  # sqrt(x): Adam steps below 0, where it is undefined
        return (math.sqrt(x[0]) if x[0] >= 0 else math.nan), np.array([0.5 / math.sqrt(
            max(x[0], 1e-12))])

    with pytest.raises(FloatingPointError):
        optimise.adam(root, np.array([0.01]), max_iterations=100, tolerance=0.0,
                      learning_rate=0.1)
