"""A many-particle scene, declared once: what the driver runs and the writers report.

A scene module (``diffdem.scenes.bowl``, ``diffdem.scenes.drum``) turns its validated TOML into
one :class:`Scene`: the spheres and their materials, the walls with their motions (inside
``params``), the time step, the :class:`Schedule` (settling, the run's end, the averaging
window, in seconds and in the scene's own unit), the replicas, and the observables: functions
of the state evaluated inside the scan (``observe``, as diffrax's ``SaveAt(fn=...)``) and of
the records on the host (``series``: the named time series a summary averages). Everything
downstream (:mod:`diffdem.driver`, :mod:`diffdem.observables`, :mod:`diffdem.outputs`, the
commands) reads this object and never the TOML, and never calls back into the scene module:
what a piece of the pipeline needs of a scene is a field here. A new kind of scene is a module
with a table of keys and a function that returns a Scene.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from diffdem.integrate import Model, Params


@dataclass(frozen=True)
class Schedule:
    """When things happen, in seconds of simulated time, and how the run is cut into records
    and chunks. ``unit`` / ``unit_seconds``: the scene's own unit of time (a revolution: one
    period of the moving wall), in which its summaries state the window."""

    dt: float  # s
    t_end: float  # s
    record_every: int  # steps per record
    chunk_records: int  # records per chunk: progress, checks and a resume save after each
    settle_time: float  # s: the spheres settle under gravity (lists grown as compacting)
    window: tuple[float, float]  # s: the averaging window
    refit_times: tuple[float, ...] = ()  # s: where the lists are cut to size (driver's rule)
    unit: str = "s"
    unit_seconds: float = 1.0
    lowpass_hz: float = math.inf  # cutoff of the sensor-like standard deviation

    @property
    def record_dt(self) -> float:
        """Seconds per record."""
        return self.dt * self.record_every

    def records(self, t: float) -> int:
        """The number of records that reach time ``t`` (s)."""
        return math.ceil(t / self.record_dt)

    @property
    def n_records(self) -> int:
        return self.records(self.t_end)


@dataclass(frozen=True)
class Replicas:
    """Independent replicas run as one vmapped batch: replica 0 starts at rest, the others
    with random velocities of root-mean-square ``speed`` (m/s, seeded by ``seed``), so they
    settle into different beds; ``first``: the index of this run's first replica in a larger
    ensemble split over processes."""

    count: int = 1
    speed: float = 0.01
    seed: int = 0
    first: int = 0

    def velocities(self, n: int) -> np.ndarray:
        """(count, n, 3) start velocities of replicas ``first`` onwards. Replica k's do not
        depend on how the ensemble is split: the draw for replicas 0 ... k is a prefix of a
        longer one."""
        rng = np.random.default_rng(self.seed)
        v = rng.normal(0.0, self.speed / math.sqrt(3.0), (self.first + self.count, n, 3))
        v[0] = 0.0
        return v[self.first:]


def _no_census(x, r) -> dict:
    return {}


def _none_escaped(x_before, x_after) -> np.ndarray:
    return np.zeros(0, int)


@dataclass(frozen=True)
class Scene:
    """One many-particle scene, built once from its validated config (see the module
    docstring). Arrays are NumPy; the callables are pure functions of what they are given."""

    name: str  # the scene's kind ("bowl", "drum")
    source: str  # the config file it came from, or "<defaults>"
    position: np.ndarray  # (N, 3) m, the start packing
    radius: np.ndarray  # (N,) m
    params: Params  # materials, contact tables, gravity, walls with their motions
    wall_material: tuple  # material index of each wall
    model: Model  # dt, normal-force variant
    domain: tuple  # corners of the cell grid (m)
    schedule: Schedule
    steps_per_contact: float  # steps per shortest Hertz contact at the scene's top speed
    wall_speed: float  # m/s, the fastest wall surface (health checks)
    identity: str  # what a resume file must match (config, packing, walls, version)
    parameters: dict  # ``table.key`` -> value, as the HDF5 file stores them
    #: host: (scene, records of one replica) -> {name: (T,) series}, with "time_s"
    series: Callable
    #: in the scan: (state, params) -> pytree recorded at every record (None: nothing)
    observe: Callable | None = None
    #: host: (positions, radii) -> {count: int, ...} where the spheres are
    census: Callable = _no_census
    #: host: (positions before, after a chunk) -> indices of spheres that left through a wall
    escaped: Callable = _none_escaped
    #: host: (positions, radii) -> (N,) bool, the spheres that have left the scene for good
    #: (thrown out of a bowl): the driver takes them out of the run where they are (None:
    #: none can leave)
    lost: Callable | None = None
    #: host: time -> {name: (T, 3, 3) triangles} of the walls, for pictures and VTK
    surfaces: Callable | None = None
    moving_surfaces: tuple = ()  # names in ``surfaces`` written at every VTK frame
    replicas: Replicas = field(default_factory=Replicas)
    facts: dict = field(default_factory=dict)  # scene values a result carries (omega, ...)
    series_group: str = "series"  # the HDF5 group of the series
    #: (name, unit) of each series a summary averages (``series`` gives ``name_unit``)
    summarised: tuple = ()
    census_means: tuple = ()  # census entries an ensemble averages (counts are summed)
    window_hint: str = "lengthen the run or record more often"  # a window too short: what to do
    #: name -> wall index: the HDF5 file keeps that wall's lab-frame force records under it
    lab_forces: dict = field(default_factory=dict)
    #: series name -> ((label, value, standard deviation or None), ...) drawn beside it
    references: dict = field(default_factory=dict)
    #: the two views of the interaction network: (horizontal axis, vertical axis, title)
    views: tuple = ((0, 1, "from above"), (0, 2, "from the side, all depths"))
    #: (axes of the two views, snapshot) -> None: draws the walls' outline on the network picture
    outline: Callable | None = None
    #: host: summary -> [warning, ...] about where the spheres went (the census)
    census_warnings: Callable | None = None
    reported: dict = field(default_factory=dict)  # entries every summary of the scene carries
    particle_material: np.ndarray | None = None  # (N,) material index (None: all 0)
    #: the patches of a wall whose contact intensities every step tallies over the window
    #: (diffdem.surface.Patches; None: none)
    tally: object = None
    #: a chunk the health checks refuse is redone from the last good state at half the step,
    #: at most this many times (0: exit 3 at once; :func:`diffdem.driver.run`)
    retries: int = 3

    @property
    def materials(self) -> np.ndarray:
        n = len(self.radius)
        return (np.zeros(n, int) if self.particle_material is None
                else np.asarray(self.particle_material))
