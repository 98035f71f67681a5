"""A drop-test record as an :class:`~diffdem.calibrate.experiment.Experiment`.

The record's windowed samples against the simulated sensor force (the sample stage's residuals
and offset prior, :func:`~diffdem.calibrate.drop.fit.sample_residuals`), over the named
parameters of :func:`~diffdem.calibrate.drop.fit.names` with the bounds of
:func:`~diffdem.calibrate.drop.fit.bounds`. ``e_n`` is shared (the material's restitution);
the release height, first-impact time, offset and modulus factor belong to the record. It
starts from a finished single-record fit, which is how a joint fit of several records (or of a
drop and a bowl) should start: each record's nuisances are then already near their optimum.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from diffdem.calibrate.drop.fit import FitOutput, bounds, names, sample_residuals
from diffdem.calibrate.drop.plan import Plan
from diffdem.calibrate.experiment import Experiment
from diffdem.restitution import min_restitution


def drop_experiment(p: Plan, out: FitOutput, name: str) -> Experiment:
    """The record of plan ``p``, starting from its fit ``out`` (on the fit's finer grid)."""
    d = p.data()
    theta = np.asarray(out.theta, float)
    b = bounds(d, float(theta[2]), min_restitution(p.opts.tension), p.opts)
    keys = names(p.opts)

    def residuals(th):  # on the grid the single fit reported on
        return sample_residuals(jnp.stack([th[k] for k in keys]), d, p.opts,
                                2 * p.opts.steps)[0]

    fixed = {k for k, f in zip(keys, np.asarray(out.free), strict=True) if f == 0}
    return Experiment(name, b, dict(zip(keys, theta.tolist(), strict=True)), residuals,
                      frozenset({"e_n"}), frozenset(fixed))
