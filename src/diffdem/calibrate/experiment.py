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
import numpy as np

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


def rename(experiment: Experiment, names: Mapping[str, str]) -> Experiment:
    """The experiment with parameters renamed (``names``: old -> new), so that a parameter
    one experiment calls by its own name (the drop's ``e_n``) is shared with another's
    (the bowl's ``contact.restitution_cs``)."""
    def new(k):
        return names.get(k, k)

    def residuals(theta):
        return experiment.residuals({k: theta[new(k)] for k in experiment.bounds})

    return Experiment(experiment.name, {new(k): b for k, b in experiment.bounds.items()},
                      {new(k): v for k, v in experiment.start.items()}, residuals,
                      frozenset(new(k) for k in experiment.shared),
                      frozenset(new(k) for k in experiment.fixed))


def fit(experiment: Experiment, *, iterations: int = 40,
        max_chi2_red: float = 4.0) -> least_squares.Result:
    """Fit an experiment (or a :func:`joint` of several) by :func:`least_squares.fit`."""
    return least_squares.fit(experiment.residuals, experiment.start, experiment.bounds,
                             fixed=experiment.fixed, iterations=iterations,
                             max_chi2_red=max_chi2_red)


def components(experiments) -> list[list[Experiment]]:
    """The experiments grouped so that no two groups share a parameter."""
    groups: list[list[Experiment]] = []
    for e in experiments:
        touching = [g for g in groups if any(e.shared & other.shared for other in g)]
        merged = [e] + [x for g in touching for x in g]
        groups = [g for g in groups if all(g is not t for t in touching)] + [merged]
    return [list(reversed(g)) for g in groups]


def fit_all(*experiments: Experiment, iterations: int = 40,
            max_chi2_red: float = 4.0) -> least_squares.Result:
    """Fit several experiments together: those that share parameters as one :func:`joint`
    fit, the groups that share none apart (their likelihoods are independent, so this is the
    same optimum, found without one group's curvature damping the other's steps). One Result
    over every parameter: covariance block-diagonal, each group's error bars Birge-scaled by
    its own misfit, chi^2 and dof summed; a value only if
    every group converged and the whole's reduced chi^2 is below ``max_chi2_red``."""
    parts = []
    for g in components(experiments):
        e = g[0] if len(g) == 1 else joint(*g, name="+".join(x.name for x in g))
        if len(experiments) > 1 and len(g) == 1:  # a nuisance's name says its experiment
            e = joint(e, name=e.name)
        parts.append(fit(e, iterations=iterations, max_chi2_red=max_chi2_red))
    if len(parts) == 1:
        return parts[0]
    names = tuple(k for r in parts for k in r.names)
    cov = np.zeros((len(names), len(names)))
    i = 0
    for r in parts:
        n = len(r.names)
        cov[i:i + n, i:i + n] = r.covariance
        i += n
    chi2 = sum(r.chi2 for r in parts)
    dof = sum(r.dof for r in parts)
    chi2_red = chi2 / max(dof, 1.0)
    reasons = [why for r in parts for why in r.reasons if not why.startswith("reduced chi^2")]
    if chi2_red > max_chi2_red:
        reasons.append(f"reduced chi^2 = {chi2_red:.3g} > max_chi2_red = {max_chi2_red:g}: "
                       "the model does not describe the data")
    return least_squares.Result(
        {k: v for r in parts for k, v in r.values.items()},
        {k: v for r in parts for k, v in r.std.items()}, cov, names, chi2, dof, chi2_red,
        max(r.decrement for r in parts), not reasons, reasons,
        np.concatenate([r.losses for r in parts]))
