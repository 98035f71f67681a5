"""The rotating drum: the standard calibration experiment of granular flow (the dynamic angle
of repose), written against the public API of the scene, the driver and the observables.

Geometry (z up, SI; every number a key of :data:`DRUM_TABLES`): a horizontal cylinder of
inner radius ``drum.radius`` whose axis is the y axis, closed by two flat end walls at
y = ± ``drum.length`` / 2, partly filled with the paper's ceramic spheres. The spheres start on
a loose lattice in the lower part of the drum, settle under gravity with the drum at rest for
``run.settle_time``, then the drum turns about +y at omega = sqrt(Fr g / R) (Froude number
``drum.froude`` = omega^2 R / g). Turning about +y carries the bed's bottom towards -x, so the
bed climbs on the -x side and its free surface falls towards +x.

Observables (inside the scan, at every record): the free surface's angle, the slope of the
least-squares line through the highest sphere top in each bin one sphere diameter wide over
the middle of the surface (:func:`diffdem.observables.free_surface`), positive as the bed
climbs; the surface velocity, the mean velocity of those top spheres along the surface,
downhill positive; on the host, the torque of the media on the drum about its axis (the drive
supplies its opposite).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from diffdem.errors import InputError, plain
from diffdem.materials import Material
from diffdem.restitution import TENSION_VARIANTS
from diffdem.scales import check_time_step
from diffdem.scenes.common import (
    MAX_SPHERES,
    dt_name,
    material_tables,
    replica_keys,
    replicas_of,
    time_step_keys,
)
from diffdem.schema import INTEGER, NUMBER, STRING, Key

_POS = dict(lo=0.0, open=(True, False))
_MATERIAL_TABLES = ("ceramic", "steel")

#: the TOML tables of the drum scene (keys, units, defaults, bounds: the same source as the docs)
DRUM_TABLES = {
    "drum": {
        "radius": Key(NUMBER, 0.050, "m", "inner radius of the drum", **_POS),
        "length": Key(NUMBER, 0.025, "m", "inner length of the drum, end wall to end wall",
                      **_POS),
        "fill": Key(NUMBER, 0.35, "–", "share of the drum's volume the settled bed takes "
                    "(at a solid fraction of `media.solid_fraction`)", lo=0.0, hi=0.8,
                    open=(True, False)),
        "froude": Key(NUMBER, 0.01, "–", "Froude number omega² R / g of the rotation (1e-4 to "
                      "1e-2: rolling; above ~0.1 cascading and cataracting, above 1 "
                      "centrifuging)", lo=0.0, hi=100.0, open=(True, False)),
    },
    "media": {
        "radius": Key(NUMBER, 0.003, "m", "mean sphere radius", **_POS),
        "spread": Key(NUMBER, 0.05, "–", "radii uniform in mean × (1 ± spread): a monodisperse "
                      "bed crystallises against flat walls", lo=0.0, hi=0.5),
        "count": Key(INTEGER, None, "–", "number of spheres", lo=1,
                     default_text="as many as make the fill at the solid fraction"),
        "solid_fraction": Key(NUMBER, 0.6, "–", "solid fraction of the settled bed that the "
                              "default count assumes", lo=0.3, hi=0.74),
        "seed": Key(INTEGER, 0, "–", "seed of the radii and of the start lattice's jitter",
                    lo=0),
    },
    **material_tables("drum and end walls'"),
    "contact": {
        "restitution_cc": Key(NUMBER, 0.86, "–", "restitution ceramic-ceramic", lo=0.0, hi=1.0,
                              open=(True, False)),
        "restitution_cs": Key(NUMBER, 0.68, "–", "restitution ceramic-steel (drum and end "
                              "walls)", lo=0.0, hi=1.0, open=(True, False)),
        "friction_cc": Key(NUMBER, 0.34, "–", "Coulomb friction ceramic-ceramic", lo=0.0),
        "friction_cs": Key(NUMBER, 0.28, "–", "Coulomb friction ceramic-drum (the curved wall)",
                           lo=0.0),
        "friction_end": Key(NUMBER, None, "–", "Coulomb friction ceramic-end walls", lo=0.0,
                            default_text="`friction_cs`"),
        "tension": Key(STRING, "allow", "–", "normal-force variant (both give the requested "
                       "restitution exactly)", choices=TENSION_VARIANTS),
    },
    "run": {
        "stiffness_scale": Key(NUMBER, 0.01, "–", "factor on both Young's moduli (1: physical; "
                               "the default time step grows as its -1/2 power). "
                               "calibration/drum compares the angle at x0.001, x0.01 and "
                               "x0.1: x0.001 lowered it beyond its errors, x0.01 and x0.1 "
                               "agreed within theirs", lo=0.0, hi=1.0,
                               open=(True, False)),
        **time_step_keys(),
        "settle_time": Key(NUMBER, 0.3, "s", "settling under gravity with the drum at rest",
                           lo=0.0),
        "revolutions": Key(NUMBER, 1.5, "–", "revolutions of the drum after settling", **_POS),
        "window_start": Key(NUMBER, 0.5, "rev", "averaging window: start, in revolutions "
                            "after the drum starts", lo=0.0),
        "window_end": Key(NUMBER, 1.5, "rev", "averaging window: end (at most `revolutions`)",
                          **_POS),
        "record_interval": Key(NUMBER, 2e-3, "s", "records: the angle and the surface velocity "
                               "at the end of each interval, the torque its mean over it",
                               **_POS),
        "gravity": Key(NUMBER, 9.81, "m/s²", "gravitational acceleration (along -z)", **_POS),
        **replica_keys(),
    },
    "walls": {
        "model": Key(STRING, "analytic", "–", "`\"analytic\"`: a concave cylinder and two "
                     "planes; `\"facets\"`: the same surfaces as triangles (what a mesh-based "
                     "code such as LIGGGHTS runs)", choices=("analytic", "facets")),
        "segments": Key(INTEGER, 64, "–", "flat sides around the drum (model = \"facets\"); "
                        "they lie inside the circle by at most R (1 - cos(π/segments))", lo=8,
                        hi=100_000),
    },
}

#: simulated seconds per chunk (progress, checks, a resume save after each)
CHUNK_SECONDS = 0.05
#: keys a resume file need not match: the run's length and its window do not change the
#: trajectory up to where the shorter run ends, so a finished run is continued by the same
#: drum asked for more revolutions
EXTENDABLE = (("run", "revolutions"), ("run", "window_start"), ("run", "window_end"),
              ("run", "unstable_retries"))


@dataclass(frozen=True)
class DrumConfig:
    values: dict  # table -> key -> value (validated, defaults filled)
    source: str

    def __getitem__(self, table: str) -> dict:
        return self.values[table]


def load(path, overrides: dict | None = None) -> DrumConfig:
    """Load a drum TOML (``None``: the default drum); ``overrides`` = {(table, key): value}
    (command-line options) are validated like the file's own values."""
    from diffdem.config import read_toml
    from diffdem.schema import validate

    doc = {} if path is None else read_toml(path)
    source = "<defaults>" if path is None else str(path)
    for (table, key), value in (overrides or {}).items():
        doc.setdefault(table, {})[key] = value
    return DrumConfig(validate(doc, DRUM_TABLES, source, docs="docs/drum.md"), source)


def omega(cfg: DrumConfig) -> float:
    """The drum's angular speed (rad/s) from its Froude number."""
    return math.sqrt(cfg["drum"]["froude"] * cfg["run"]["gravity"] / cfg["drum"]["radius"])


def packing(cfg: DrumConfig) -> tuple[np.ndarray, np.ndarray]:
    """(positions (N, 3), radii (N,)): the spheres on a cubic lattice 2.2 largest radii apart
    (jittered by a twentieth of a radius), the lowest N sites that keep every sphere clear of
    the drum's walls; InputError when the drum cannot hold them so."""
    d, m = cfg["drum"], cfg["media"]
    R, L, r0 = d["radius"], d["length"], m["radius"]
    rng = np.random.default_rng(m["seed"])
    n = m.get("count")
    try:
        sites = (2 * R / (2.2 * r0)) ** 2 * max(L / (2.2 * r0), 1.0)
        if n is None:
            volume = d["fill"] * math.pi * R ** 2 * L * m["solid_fraction"]
            n = volume / (4 / 3 * math.pi * r0 ** 3)
    except OverflowError:
        sites = n = math.inf
    if not (n <= MAX_SPHERES and sites <= 4 * MAX_SPHERES):
        raise InputError(f"drum.radius = {plain(R)} m, drum.length = {plain(L)} m, "
                         f"media.radius = {plain(r0)} m give a drum of about {n:.3g} spheres "
                         f"({sites:.3g} lattice sites); diffdem builds at most {MAX_SPHERES} "
                         "(check the units: m)")
    n = max(1, round(n))
    radius = r0 * (1 + m["spread"] * rng.uniform(-1.0, 1.0, n))
    r_max = float(radius.max())
    if L < 2.2 * r_max:
        raise InputError(f"{cfg.source}: drum.length = {plain(L)} m is shorter than a sphere "
                         f"(largest diameter {plain(round(2 * r_max, 9))} m, with 10 % room)")
    a = 2.2 * r_max
    xs = np.arange(-R + a / 2, R, a)
    ys = np.arange(-L / 2 + a / 2, L / 2 - a / 2 + 1e-12, a)
    ys = ys if len(ys) else np.zeros(1)
    ys = ys - (ys.mean() if len(ys) else 0.0)
    gx, gy, gz = np.meshgrid(xs, ys, xs, indexing="ij")
    sites = np.column_stack([gx.ravel(), gy.ravel(), gz.ravel()])
    room = 0.05 * r_max
    sites = sites + rng.uniform(-room, room, sites.shape)
    keep = ((np.hypot(sites[:, 0], sites[:, 2]) < R - 1.1 * r_max)
            & (np.abs(sites[:, 1]) < L / 2 - 1.1 * r_max))
    sites = sites[keep]
    if len(sites) < n:
        raise InputError(f"{cfg.source}: {n} spheres do not fit in the drum on the start "
                         f"lattice ({len(sites)} sites): lower drum.fill or media.count")
    sites = sites[np.argsort(sites[:, 2], kind="stable")[:n]]
    return sites, radius


def time_step(cfg: DrumConfig, r: np.ndarray) -> tuple[float, float]:
    """(dt, steps per shortest contact): the configured or default dt, refused (InputError)
    when it resolves a ceramic sphere hitting steel at the larger of 0.5 m/s and twice the
    drum's rim speed with fewer than 10 steps."""
    from diffdem.contact import hertz_stiffness
    from diffdem.materials import effective_modulus, sphere_mass
    from diffdem.scales import hertz_impact

    s = cfg["run"]["stiffness_scale"]
    c, st = cfg["ceramic"], cfg["steel"]
    r_min = float(np.min(r))
    dt = cfg["run"].get("dt") or (cfg["run"]["dt_fraction"] * r_min
                                  * math.sqrt(c["density"] / (s * c["youngs_modulus"])))
    e_eq = float(effective_modulus(s * c["youngs_modulus"], c["poisson_ratio"],
                                   s * st["youngs_modulus"], st["poisson_ratio"]))
    speed = max(2.0 * omega(cfg) * cfg["drum"]["radius"], 0.5)
    t_c = hertz_impact(float(sphere_mass(r_min, c["density"])),
                       float(hertz_stiffness(e_eq, r_min)), speed).duration
    return dt, check_time_step(dt, t_c, what=dt_name(cfg["run"]))


def _to_drum_axis(corners: np.ndarray) -> np.ndarray:
    """Triangles made about the z axis turned so that their axis is y (a proper rotation:
    the winding, and so the side the normals face, is kept)."""
    turn = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    return corners @ turn.T


def _disc(radius: float, segments: int, z: float, up: bool) -> np.ndarray:
    """A flat disc at height z (the polygon of the side's ``segments`` rim vertices) as
    triangles (T, 3, 3), normal +z if ``up``: strips between the chords that join vertex k to
    vertex n - k. A fan from the centre would have a sphere near the centre list every one of
    its triangles (the cost of a mesh wall grows with the entries of its list: the facet
    drum's first run with fans stepped at 3.5e5 particle-steps/s against 2.5e6 analytic);
    a strip is a sphere radius or so high, so a sphere lists a few."""
    a = 2 * np.pi * np.arange(segments) / segments
    rim = np.column_stack([radius * np.cos(a), radius * np.sin(a), np.full_like(a, z)])
    order = [0]  # the zigzag 0, 1, n-1, 2, n-2, ...: each triangle two neighbouring chords
    lo, hi = 1, segments - 1
    while lo <= hi:
        order.append(lo)
        if hi != lo:
            order.append(hi)
        lo, hi = lo + 1, hi - 1
    tri = [order[i:i + 3] for i in range(segments - 2)]
    out = rim[np.asarray(tri)]
    normal_z = np.cross(out[:, 1] - out[:, 0], out[:, 2] - out[:, 0])[:, 2]
    flip = (normal_z < 0) if up else (normal_z > 0)
    out[flip] = out[flip][:, ::-1]
    return out


def surface_triangles(cfg: DrumConfig) -> dict:
    """{"drum": side, "end_front": y = -L/2, "end_back": y = +L/2}: the drum's surfaces as the
    facet model's triangles (T, 3, 3) in the lab frame at the start, normals into the drum."""
    from diffdem.mesh import cylinder_mesh

    d = cfg["drum"]
    R, L, n = d["radius"], d["length"], cfg["walls"]["segments"]
    side = np.asarray(cylinder_mesh(R, -L / 2, L / 2, n, 1, inside=True).triangle_corners)
    # the turn takes the body's z to the lab's y: the disc at z = -L/2 (normal +z) is the
    # front end wall at y = -L/2 (normal +y), the one at z = +L/2 the back
    return {"drum": _to_drum_axis(side),
            "end_front": _to_drum_axis(_disc(R, n, -L / 2, up=True)),
            "end_back": _to_drum_axis(_disc(R, n, L / 2, up=False))}


def walls_of(cfg: DrumConfig, turn):
    """(drum side, front end wall, back end wall), each turning with ``turn``."""
    from diffdem.mesh import Mesh
    from diffdem.walls import Cylinder, Moving, Plane

    d = cfg["drum"]
    R, L = d["radius"], d["length"]
    if cfg["walls"]["model"] == "facets":
        return tuple(Moving(Mesh.from_soup(t, source=f"drum {name}"), turn)
                     for name, t in surface_triangles(cfg).items())
    return (Moving(Cylinder.make(R, axis=(0.0, 1.0, 0.0), lower=-L / 2, upper=L / 2,
                                 inside=True), turn),
            Moving(Plane.make(point=(0.0, -L / 2, 0.0), normal=(0.0, 1.0, 0.0)), turn),
            Moving(Plane.make(point=(0.0, L / 2, 0.0), normal=(0.0, -1.0, 0.0)), turn))


def _observe(lo: float, hi: float, bins: int):
    """The in-scan observable: angle (deg, positive as the bed climbs) and downhill surface
    velocity (m/s) of the free surface seen along the drum's axis."""
    import jax.numpy as jnp

    from diffdem.observables import free_surface

    def observe(state, params):
        slope, v_across, v_up, used = free_surface(state.position, state.velocity,
                                                   params.radius, across=0, up=2, bins=bins,
                                                   lo=lo, hi=hi)
        angle = -slope  # the bed climbs on the -x side for a turn about +y
        downhill = v_across * jnp.cos(angle) - v_up * jnp.sin(angle)  # towards +x, down
        return {"angle_deg": jnp.degrees(angle), "surface_velocity_m_s": downhill,
                "surface_bins": used}

    return observe


def scene(cfg: DrumConfig):
    """The drum as a :class:`diffdem.scene.Scene`, built once from its validated config."""
    import hashlib
    import json

    import jax

    from diffdem import __version__
    from diffdem.integrate import Model, Params
    from diffdem.scene import Scene, Schedule
    from diffdem.walls import Rotation

    d, run = cfg["drum"], cfg["run"]
    R, L = d["radius"], d["length"]
    x, r = packing(cfg)
    dt, steps = time_step(cfg, r)
    w = omega(cfg)
    settle = run["settle_time"]
    if run["window_end"] > run["revolutions"] or run["window_start"] >= run["window_end"]:
        raise InputError(f"{cfg.source}: the window [{plain(run['window_start'])}, "
                         f"{plain(run['window_end'])}] rev must lie inside the "
                         f"{plain(run['revolutions'])} revolutions run")
    walls = walls_of(cfg, Rotation.make(omega=w, axis=(0.0, 1.0, 0.0), start_time=settle))
    s, k = run["stiffness_scale"], cfg["contact"]
    c, st = cfg["ceramic"], cfg["steel"]
    end = k["friction_cs"] if k.get("friction_end") is None else k["friction_end"]
    materials = (Material(s * c["youngs_modulus"], c["poisson_ratio"], c["density"],
                          name="ceramic"),
                 Material(s * st["youngs_modulus"], st["poisson_ratio"], name="steel"),
                 Material(s * st["youngs_modulus"], st["poisson_ratio"], name="end walls"))
    e_s = k["restitution_cs"]
    e = [[k["restitution_cc"], e_s, e_s], [e_s, e_s, e_s], [e_s, e_s, e_s]]
    mu = [[k["friction_cc"], k["friction_cs"], end], [k["friction_cs"], 0.0, 0.0],
          [end, 0.0, 0.0]]
    params = Params.of(r, materials, e, mu, (0.0, 0.0, -run["gravity"]), walls)
    period = 2 * math.pi / w
    record_every = max(1, round(run["record_interval"] / dt))
    schedule = Schedule(
        dt=dt, t_end=settle + run["revolutions"] * period, record_every=record_every,
        chunk_records=max(1, round(CHUNK_SECONDS / (dt * record_every))), settle_time=settle,
        window=(settle + run["window_start"] * period, settle + run["window_end"] * period),
        refit_times=(settle, settle + run["window_start"] * period), unit="rev",
        unit_seconds=period)
    # the free surface's middle: half the chord of the level surface at this fill
    fill = float(np.sum(r ** 3) * 4 / 3 * math.pi / (cfg["media"]["solid_fraction"]
                                                     * math.pi * R ** 2 * L))
    theta = _segment_angle(min(fill, 0.95))
    half_chord = R * math.sin(theta / 2)
    r0 = cfg["media"]["radius"]
    bins = max(3, int(half_chord / (2 * r0)))
    margin = 2.0 * float(r.max())
    kept = {t: dict(v) for t, v in cfg.values.items()}
    for table, key in EXTENDABLE:
        kept[table].pop(key, None)
    blob = json.dumps(kept, sort_keys=True, default=str).encode()
    geometry = b"".join(np.asarray(a).tobytes() for a in jax.tree_util.tree_leaves(walls))
    identity = hashlib.sha256(blob + x.tobytes() + r.tobytes() + geometry
                              + __version__.encode()).hexdigest()
    triangles = surface_triangles(cfg)
    motion = walls[0].motion

    def series(scene, rec):
        obs = rec.observed
        torque = rec.wall_torque_mean[:, :3, 1].sum(axis=1)  # about y, every wall of the drum
        return {"time_s": rec.time, "angle_deg": np.asarray(obs["angle_deg"]),
                "surface_velocity_m_s": np.asarray(obs["surface_velocity_m_s"]),
                "torque_Nm": torque}

    def census(pos, rad):
        out = (np.hypot(pos[:, 0], pos[:, 2]) > R) | (np.abs(pos[:, 1]) > L / 2)
        return {"in_drum": int((~out).sum()), "out_of_drum": int(out.sum())}

    def escaped(before, after):
        def inside(p):
            return (np.hypot(p[:, 0], p[:, 2]) <= R) & (np.abs(p[:, 1]) <= L / 2)
        return np.flatnonzero(inside(before) & ~inside(after))

    def surfaces(t):
        rot, c0 = (np.asarray(a) for a in motion.pose(t))
        return {name: tri @ rot.T + c0 for name, tri in triangles.items()}

    def outline(axes, snap):
        import matplotlib.pyplot as plt

        axes[0].add_patch(plt.Circle((0, 0), 1e3 * R, fill=False, color="0.3"))
        axes[0].set(xlim=(-1.05e3 * R, 1.05e3 * R), ylim=(-1.05e3 * R, 1.05e3 * R))
        axes[1].add_patch(plt.Rectangle((-1e3 * L / 2, -1e3 * R), 1e3 * L, 2e3 * R,
                                        fill=False, color="0.3"))
        axes[1].set(xlim=(-0.6e3 * L - 5, 0.6e3 * L + 5), ylim=(-1.05e3 * R, 1.05e3 * R))

    def warn(summary):
        out = []
        if summary["out_of_drum"] or summary["through_wall"]:
            out.append(f"{summary['out_of_drum']} sphere(s) out of the drum "
                       f"({summary['through_wall']} through its walls): the time step or the "
                       "stiffness does not hold the walls")
        return out

    return Scene(
        name="drum", source=cfg.source, position=x, radius=r, params=params,
        wall_material=(1, 2, 2), model=Model(dt=dt, tension=k["tension"]),
        domain=((-R - margin, -L / 2 - margin, -R - margin),
                (R + margin, L / 2 + margin, R + margin)),
        schedule=schedule, steps_per_contact=steps, wall_speed=w * R, identity=identity,
        parameters={f"{t}.{key}": v for t, keys in cfg.values.items()
                    for key, v in keys.items() if v is not None},
        series=series, observe=_observe(-0.6 * half_chord, 0.6 * half_chord, bins),
        census=census, escaped=escaped, surfaces=surfaces,
        moving_surfaces=tuple(triangles),
        replicas=replicas_of(run), facts={"omega": w, "period_s": period},
        summarised=(("angle", "deg"), ("surface_velocity", "m_s"), ("torque", "Nm")),
        window_hint="lengthen run.revolutions or shorten run.record_interval",
        lab_forces={"drum_N": 0},
        views=((0, 2, "along the axis (the drum turns counter-clockwise seen from +y)"),
               (1, 2, "from the side")),
        outline=outline, census_warnings=warn,
        reported={"walls": cfg["walls"]["model"], "stiffness_scale": s,
                  "froude": d["froude"], "omega_rad_s": w, "fill": d["fill"]},
        retries=cfg["run"]["unstable_retries"])


def _segment_angle(fill: float) -> float:
    """The central angle theta of the circular segment that holds ``fill`` of the circle's
    area: (theta - sin theta) / (2 pi) = fill (bisection)."""
    lo, hi = 0.0, 2 * math.pi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if (mid - math.sin(mid)) / (2 * math.pi) < fill:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
