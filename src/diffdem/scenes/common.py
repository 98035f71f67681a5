"""What the many-particle scenes declare alike: the paper's two materials and the time-step
keys, each a function of the words that name the scene's own parts (the keys, units, defaults
and bounds are the same, so the docs of every scene state them the same way)."""

from __future__ import annotations

from diffdem.schema import INTEGER, NUMBER, Key

#: what the input check of the time step calls a dt the config did not give
DEFAULT_DT = ("the default run.dt (run.dt_fraction r_min √(ρ/(s E)) of ceramic.density, "
              "ceramic.youngs_modulus and run.stiffness_scale)")


def dt_name(run: dict) -> str:
    """How a message names the run's time step: ``run.dt``, or where it comes from."""
    return "run.dt" if run.get("dt") else DEFAULT_DT


#: the most spheres a scene is built with: a config beyond it is a unit mistake far more often
#: than a run anyone has memory for (each sphere's lists take a few kB)
MAX_SPHERES = 5_000_000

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
        "unstable_retries": Key(INTEGER, 3, "–", "a chunk the health checks refuse (a state "
                                "gone non-finite, energy or speed the run cannot make, deep "
                                "overlaps, too few steps per contact) is redone from the last "
                                "good state at half the time step, and the run goes on at "
                                "that step, at most this many times; every such event is "
                                "reported; 0: exit 3 at once", lo=0),
    }


def replica_keys() -> dict:
    """``run.replicas``, ``run.replica_speed``, ``run.seed``, ``run.first_replica``: the
    independent replicas of a run (:class:`diffdem.scene.Replicas`)."""
    return {
        "replicas": Key(INTEGER, 1, "–", "independent replicas of the run, one vmapped batch: "
                        "replica 0 starts at rest, the others with random velocities, so they "
                        "settle into different beds; the mean's standard error then comes from "
                        "their scatter too", lo=1),
        "replica_speed": Key(NUMBER, 0.01, "m/s", "root-mean-square start speed of the "
                             "spheres of replicas 1, 2, ... (a random direction each)", **POSITIVE),
        "seed": Key(INTEGER, 0, "–", "seed of the replicas' random start velocities", lo=0),
        "first_replica": Key(INTEGER, 0, "–", "index of this run's first replica in the "
                             "ensemble: the run holds replicas first_replica, ..., "
                             "first_replica + replicas - 1, each with the start velocities it "
                             "has in one batch, so an ensemble can be split over processes or "
                             "machines", lo=0),
    }


def replicas_of(run: dict):
    """The :class:`diffdem.scene.Replicas` of a validated ``[run]`` table."""
    from diffdem.scene import Replicas

    return Replicas(run["replicas"], run["replica_speed"], run["seed"], run["first_replica"])
