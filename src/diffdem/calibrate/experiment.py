"""The calibration interface: an experiment maps named parameters to residuals.

An :class:`Experiment` is a measurement with its model: the parameters it depends on (each with
the map that keeps it in bounds), a start, and ``residuals(theta) = (data - model) / sigma``.
Its ``shared`` parameters are physical (a restitution, a friction coefficient) and mean the
same in every experiment; the others are its own nuisances (a sensor offset, a release height).
:func:`joint` merges experiments into one whose shared parameters are fitted once and whose
nuisances keep the experiment's name as a prefix, so a drop record and a bowl force, or two
drop records, are calibrated together by the same :func:`fit` as one of them alone.

>>> import jax.numpy as jnp
>>> from diffdem.calibrate.least_squares import Interval, Shifted
>>> line = lambda name, x, y: Experiment(
...     name, {"slope": Shifted(0.0, 1.0), "offset": Shifted(0.0, 1.0)},
...     {"slope": 0.0, "offset": 0.0},
...     lambda th: (y - th["slope"] * x - th["offset"]) / 0.1, frozenset({"slope"}))
>>> both = joint(line("a", jnp.array([0., 1., 2.]), jnp.array([1., 3., 5.])),
...              line("b", jnp.array([0., 1.]), jnp.array([-1., 1.])))
>>> sorted(both.bounds)
['a.offset', 'b.offset', 'slope']
>>> r = fit(both)
>>> round(r.values["slope"], 6), round(r.values["a.offset"], 6), round(r.values["b.offset"], 6)
(2.0, 1.0, -1.0)
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import NamedTuple

import jax.numpy as jnp

from diffdem.calibrate import least_squares


class Experiment(NamedTuple):
    name: str
    bounds: Mapping  # parameter name -> bound map (least_squares.Interval, Around, ...)
    start: Mapping  # parameter name -> initial value
    residuals: Callable  # dict of parameter values -> (data - model) / sigma, 1-D
    shared: frozenset = frozenset()  # physical parameters (the rest are nuisances)
    fixed: frozenset = frozenset()  # parameters held at their start


def joint(*experiments: Experiment, name: str = "joint") -> Experiment:
    """One experiment from several: shared parameters once, nuisances as ``name.parameter``.

    A shared parameter takes the first experiment's bound and the mean of the starts; it is
    fixed only if every experiment fixes it.
    """
    names = [e.name for e in experiments]
    if len(set(names)) != len(names):
        raise ValueError(f"experiments need distinct names, got {names}")

    def key(e: Experiment, k: str) -> str:
        return k if k in e.shared else f"{e.name}.{k}"

    bounds, starts, fixed_by = {}, {}, {}
    for e in experiments:
        for k, b in e.bounds.items():
            bounds.setdefault(key(e, k), b)
            starts.setdefault(key(e, k), []).append(e.start[k])
            fixed_by.setdefault(key(e, k), []).append(k in e.fixed)
    start = {k: sum(v) / len(v) for k, v in starts.items()}
    fixed = frozenset(k for k, flags in fixed_by.items() if all(flags))

    def residuals(theta):
        return jnp.concatenate([e.residuals({k: theta[key(e, k)] for k in e.bounds})
                                for e in experiments])

    shared = frozenset().union(*(e.shared for e in experiments))
    return Experiment(name, bounds, start, residuals, shared, fixed)


def fit(experiment: Experiment, *, iterations: int = 40,
        max_chi2_red: float = 4.0) -> least_squares.Result:
    """Fit an experiment (or a :func:`joint` of several) by :func:`least_squares.fit`."""
    return least_squares.fit(experiment.residuals, experiment.start, experiment.bounds,
                             fixed=experiment.fixed, iterations=iterations,
                             max_chi2_red=max_chi2_red)
