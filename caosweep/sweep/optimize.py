"""Bounded scalar minimisation of a gain (golden-section search, ask / tell).

The sweep's objective (the WFE of a job as a function of one gain) costs a simulation per
evaluation, and the evaluations of many flux points run in parallel: the optimiser is
therefore written as a state machine, :meth:`GoldenSection.ask` gives the next gain to
evaluate (None when done) and :meth:`GoldenSection.tell` takes its value.  Every job of a
sweep shares one turbulence and noise seed (common random numbers, sweep.expand), so the
objective is a deterministic function of the gain and the search is reproducible: a resumed
sweep asks for the same gains and finds their jobs finished.

Golden-section search (Kiefer 1953; Press et al., Numerical Recipes 3rd ed., Sec. 10.2) on
``[lo, hi]``: two interior points at the golden ratio; after each evaluation the bracket
shrinks by 0.618, keeping the side of the lower value, until it is narrower than ``xtol``;
``2 + ceil(log(xtol / (hi - lo)) / log(0.618))`` evaluations (9 for [0, 1] and xtol 0.05).
It finds the minimum of a unimodal function; on a function with several local minima it
finds one of them.  A non-finite value (a diverged loop) counts as +inf.  Evaluated points are
rounded to ``1e-4`` (stable job keys).  The result is the best of all the points told,
including any told from outside (e.g. stage 2 "off" at gain 0, :meth:`tell_extra`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

#: (sqrt(5) - 1) / 2
INV_PHI = (math.sqrt(5.0) - 1.0) / 2.0
#: Decimals of the evaluated gains.
GAIN_DECIMALS = 4


def n_evaluations(lo: float, hi: float, xtol: float) -> int:
    """Evaluations a golden-section search on [lo, hi] to ``xtol`` makes."""
    if hi - lo <= xtol:
        return 1
    return 2 + math.ceil(math.log(xtol / (hi - lo)) / math.log(INV_PHI))


@dataclass
class GoldenSection:
    """Golden-section search for the minimum of f on [lo, hi] (module docstring)."""

    lo: float
    hi: float
    xtol: float = 0.05
    points: list[tuple[float, float]] = field(default_factory=list)   # (x, f) told
    extra: list[tuple[float, float]] = field(default_factory=list)    # told from outside

    def __post_init__(self):
        if not (math.isfinite(self.lo) and math.isfinite(self.hi) and self.hi > self.lo):
            raise ValueError(f"GoldenSection: need lo < hi, got [{self.lo}, {self.hi}]")
        if not self.xtol > 0:
            raise ValueError(f"GoldenSection: xtol must be > 0, got {self.xtol}")
        self._a, self._b = float(self.lo), float(self.hi)
        self._c = self._d = None           # interior points
        self._fc = self._fd = None
        self._pending: float | None = None
        self._which = ""

    @staticmethod
    def _r(x: float) -> float:
        return round(x, GAIN_DECIMALS)

    @property
    def done(self) -> bool:
        return self._pending is None and self._next() is None

    def _next(self) -> tuple[str, float] | None:
        a, b = self._a, self._b
        if self._c is None:
            return "c", self._r(b - INV_PHI * (b - a))
        if self._d is None:
            return "d", self._r(a + INV_PHI * (b - a))
        if b - a < self.xtol:
            return None
        if self._fc <= self._fd:           # minimum in [a, d]: d <- c, new c
            return "c<", self._r(self._d - INV_PHI * (self._d - a))
        return "d>", self._r(self._c + INV_PHI * (b - self._c))

    def ask(self) -> float | None:
        """The next gain to evaluate, or None when the search is done.  Asking again
        before :meth:`tell` returns the same gain."""
        if self._pending is not None:
            return self._pending
        nxt = self._next()
        if nxt is None:
            return None
        self._which, self._pending = nxt
        return self._pending

    def tell(self, x: float, value: float) -> None:
        """The objective at the gain ``x`` last asked (non-finite: +inf)."""
        if self._pending is None or x != self._pending:
            raise ValueError(f"GoldenSection.tell: {x} was not asked (pending "
                             f"{self._pending})")
        f = float(value) if math.isfinite(value) else math.inf
        self.points.append((x, f))
        w, self._pending = self._which, None
        if w == "c":
            self._c, self._fc = x, f
        elif w == "d":
            self._d, self._fd = x, f
        elif w == "c<":                   # bracket [a, d_old], d <- c_old
            self._b, self._d, self._fd = self._d, self._c, self._fc
            self._c, self._fc = x, f
        else:                              # bracket [c_old, b], c <- d_old
            self._a, self._c, self._fc = self._c, self._d, self._fd
            self._d, self._fd = x, f

    def tell_extra(self, x: float, value: float) -> None:
        """A value of the objective known from outside (e.g. gain 0 = stage 2 off); it
        does not steer the search but may be the best point."""
        self.extra.append((float(x), float(value) if math.isfinite(value) else math.inf))

    def best(self) -> tuple[float, float]:
        """(x, f) of the lowest value told (search points first on ties); (NaN, NaN)
        if none is finite."""
        pts = [p for p in self.points + self.extra if math.isfinite(p[1])]
        if not pts:
            return math.nan, math.nan
        return min(pts, key=lambda p: p[1])

    @property
    def bracket(self) -> tuple[float, float]:
        return self._a, self._b

    def asks(self) -> list[float]:
        """The gains to evaluate now (one at a time: each depends on the last value)."""
        x = self.ask()
        return [] if x is None else [x]


@dataclass
class GridSearch:
    """The same interface over a fixed list of gains (``sweep.gain_search1/2``): all of
    them at once, the best is the lowest value."""

    gains: tuple[float, ...]
    points: list[tuple[float, float]] = field(default_factory=list)
    extra: list[tuple[float, float]] = field(default_factory=list)

    def asks(self) -> list[float]:
        told = {x for x, _ in self.points}
        return [float(g) for g in self.gains if g not in told]

    def tell(self, x: float, value: float) -> None:
        self.points.append((float(x), float(value) if math.isfinite(value) else math.inf))

    tell_extra = GoldenSection.tell_extra
    best = GoldenSection.best


def minimize_scalar(f: Callable[[float], float], lo: float, hi: float,
                    xtol: float = 0.05) -> GoldenSection:
    """Run a :class:`GoldenSection` on ``f`` to the end (for tests and scripts)."""
    g = GoldenSection(lo, hi, xtol)
    while (x := g.ask()) is not None:
        g.tell(x, f(x))
    return g
