"""What the many-particle scenes declare alike: the paper's two materials and the time-step
keys, each a function of the words that name the scene's own parts (the keys, units, defaults
and bounds are the same, so the docs of every scene state them the same way)."""

from __future__ import annotations

from diffdem.schema import NUMBER, Key

POSITIVE = dict(lo=0.0, open=(True, False))


def material_tables(walls: str) -> dict:
    """``[ceramic]`` (the media) and ``[steel]`` (``walls``: what is made of it)."""
    return {
        "ceramic": {
            "youngs_modulus": Key(NUMBER, 77e9, "Pa", "media Young's modulus", **POSITIVE),
            "poisson_ratio": Key(NUMBER, 0.19, "–", "media Poisson ratio", lo=-1.0, hi=0.5,
                                 open=(True, True)),
            "density": Key(NUMBER, 2656.0, "kg/m³", "media density", **POSITIVE),
        },
        "steel": {
            "youngs_modulus": Key(NUMBER, 210e9, "Pa", f"{walls} Young's modulus", **POSITIVE),
            "poisson_ratio": Key(NUMBER, 0.30, "–", f"{walls} Poisson ratio", lo=-1.0, hi=0.5,
                                 open=(True, True)),
        },
    }


def time_step_keys() -> dict:
    """``run.dt`` and ``run.dt_fraction``: the time step, by default a fraction of
    r_min sqrt(rho / (s E)) of the ceramic (Yade's PWaveTimeStep)."""
    return {
        "dt": Key(NUMBER, None, "s", "time step", lo=0.0, open=(True, False),
                  default_text="`dt_fraction` r_min √(ρ/(s E)) of the ceramic"),
        "dt_fraction": Key(NUMBER, 0.25, "–", "the default time step as a fraction of "
                           "r_min √(ρ/(s E)) (Yade's PWaveTimeStep)", lo=0.0, hi=1.0,
                           open=(True, False)),
    }
