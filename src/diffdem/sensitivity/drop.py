"""Sensitivities of the drop test: d(output)/d(parameter) through the differentiable scene.

The drop scene is smooth in every traced parameter (free flight in closed form, each contact
on a grid scaled by its own Hertz time, the separation backed out exactly), so one forward-mode
Jacobian gives every derivative at the cost of a few forward runs: no finite-difference step
to choose. tests/test_sensitivity.py checks them against central differences of the
independent scipy solve (calibrate.drop.synthetic) to 1e-4 relative.

Outputs: ``peak_force_N_k`` (the recorded peak of impact k, N), ``impact_time_s_k`` (onset of
impact k since the first onset, s; k >= 2) and ``contact_duration_s_k`` (s). Parameters are
named as the DropParams fields (the TOML keys of [ball], [contact], [test]; the plate's with a
``plate_`` prefix; the sensor's under a mass-spring sensor).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from diffdem.errors import InputError
from diffdem.scenes.drop import DropParams, DropSetup, simulate_drop

#: every parameter a drop sensitivity may be taken with respect to (DropParams fields)
DROP_PARAMETERS = ("restitution", "youngs_modulus", "poisson_ratio", "radius", "density",
                   "drop_height", "plate_youngs_modulus", "plate_poisson_ratio", "gravity",
                   "restitution_slope", "plate_mass", "sensor_stiffness",
                   "sensor_damping_ratio")
#: those taken by default (the sensor's are added under a mass-spring sensor)
DEFAULT_PARAMETERS = ("restitution", "youngs_modulus", "poisson_ratio", "radius", "density",
                      "drop_height", "plate_youngs_modulus")
SENSOR_PARAMETERS = ("plate_mass", "sensor_stiffness", "sensor_damping_ratio")


def output_names(impacts: int) -> list[str]:
    return ([f"peak_force_N_{k}" for k in range(1, impacts + 1)]
            + [f"impact_time_s_{k}" for k in range(2, impacts + 1)]
            + [f"contact_duration_s_{k}" for k in range(1, impacts + 1)])


def drop_outputs(p: DropParams, setup: DropSetup) -> jnp.ndarray:
    """The outputs of :func:`output_names`, in order, as one vector (pure, differentiable)."""
    r = simulate_drop(p, setup)
    return jnp.concatenate([r.peak_force, r.impact_time[1:] - r.impact_time[0],
                            r.contact_duration])


def check_parameters(names, setup: DropSetup) -> tuple[str, ...]:
    """The requested parameter names, validated (InputError naming an unknown one)."""
    names = tuple(names)
    for n in names:
        if n not in DROP_PARAMETERS:
            raise InputError(f"--params: unknown drop parameter {n!r} (known: "
                             f"{', '.join(DROP_PARAMETERS)})")
        if n in SENSOR_PARAMETERS and not setup.sensor:
            raise InputError(f"--params: {n} needs the mass-spring sensor ([sensor] with "
                             "plate_mass, stiffness and damping_ratio)")
        if n == "restitution_slope" and setup.restitution_law != "linear":
            raise InputError("--params: restitution_slope needs contact.restitution_law = "
                             "\"linear\"")
    if len(set(names)) != len(names):
        raise InputError(f"--params: a parameter is named twice ({', '.join(names)})")
    return names


def default_parameters(setup: DropSetup) -> tuple[str, ...]:
    extra = SENSOR_PARAMETERS if setup.sensor else ()
    slope = ("restitution_slope",) if setup.restitution_law == "linear" else ()
    return DEFAULT_PARAMETERS + slope + extra


def drop_sensitivities(p: DropParams, setup: DropSetup, names) -> dict:
    """``{"values", "sensitivities", "normalised"}``: outputs, d(output)/d(param) in SI units
    and ∂ln y/∂ln θ (``None`` where the output or the parameter is zero)."""
    names = check_parameters(names, setup)
    theta = {n: jnp.asarray(getattr(p, n), float) for n in names}

    def f(th):
        return drop_outputs(p.replace(**th), setup)

    values = np.asarray(jax.jit(f)(theta))
    jac = jax.jit(jax.jacfwd(f))(theta)
    outs = output_names(setup.impacts)
    sens = {o: {n: float(jac[n][i]) for n in names} for i, o in enumerate(outs)}
    norm = {o: {n: (float(jac[n][i]) * float(theta[n]) / values[i]
                    if values[i] != 0 and float(theta[n]) != 0 else None) for n in names}
            for i, o in enumerate(outs)}
    return {"values": {o: float(v) for o, v in zip(outs, values, strict=True)},
            "parameters": {n: float(theta[n]) for n in names},
            "sensitivities": sens, "normalised": norm}
