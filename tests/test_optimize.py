"""sweep.optimize: the golden-section gain search on functions of known minimum."""

import math

import numpy as np
import pytest

from caosweep.sweep.optimize import GoldenSection, minimize_scalar, n_evaluations


def test_finds_the_minimum_of_a_convex_function():
    g = minimize_scalar(lambda x: (x - 0.37) ** 2 + 1.0, 0.0, 1.0, xtol=0.01)
    x, f = g.best()
    assert abs(x - 0.37) < 0.01
    assert f == pytest.approx(1.0, abs=1e-4)
    assert len(g.points) == n_evaluations(0.0, 1.0, 0.01) == 12
    lo, hi = g.bracket
    assert hi - lo < 0.01 and lo <= 0.37 <= hi


@pytest.mark.parametrize("x0", [0.02, 0.5, 0.98])
def test_minimum_near_either_bound_and_inside(x0):
    g = minimize_scalar(lambda x: abs(x - x0), 0.0, 1.0, xtol=0.02)
    assert abs(g.best()[0] - x0) < 0.02


def test_a_noisy_objective_with_common_random_numbers():
    # f(x) = mean over 200 samples of (x - 0.6 + 0.3 z)^2: each call draws the same z
    # (common random numbers), so f is deterministic with its minimum at 0.6 - 0.3 mean(z)
    def f(x):
        z = np.random.default_rng(11).normal(size=200)
        return float(np.mean((x - 0.6 + 0.3 * z) ** 2))

    zbar = np.random.default_rng(11).normal(size=200).mean()
    x_true = 0.6 - 0.3 * zbar
    g = minimize_scalar(f, 0.0, 1.0, xtol=0.01)
    assert abs(g.best()[0] - x_true) < 0.01
    # the same search run twice gives the same points (deterministic objective)
    assert minimize_scalar(f, 0.0, 1.0, xtol=0.01).points == g.points


def test_diverged_values_push_the_search_down():
    # a loop diverging above gain 0.7 (NaN): the search stays below
    g = minimize_scalar(lambda x: math.nan if x > 0.7 else (x - 0.65) ** 2, 0.0, 1.0, 0.01)
    assert 0.63 < g.best()[0] <= 0.7


def test_extra_points_and_errors():
    g = GoldenSection(0.0, 1.0, 0.1)
    x = g.ask()
    assert g.ask() == x                           # asked again before tell: the same
    with pytest.raises(ValueError):
        g.tell(x + 0.1, 1.0)
    g.tell(x, 2.0)
    g.tell_extra(0.0, 1.5)                        # stage 2 off is better
    assert g.best() == (0.0, 1.5)
    with pytest.raises(ValueError):
        GoldenSection(1.0, 1.0)
