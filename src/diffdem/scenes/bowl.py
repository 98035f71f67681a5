"""The small-scale drag-finishing bowl: ceramic media in a steel bowl, a steel rod dragged
through them, the force on the rod in the workpiece frame.

Geometry (z up, SI; every number a key of :data:`BOWL_TABLES`): a vertical cylindrical bowl
with a flat floor at z = 0, open at the top; a vertical solid rod with a flat bottom cap whose
axis stands at distance ``rod.axis_distance`` from the bowl's axis, at (d, 0) at the start of
the drag. The media (1422 spheres of mean radius 3.27 mm in the packaged packing) start at rest
and settle under gravity for ``run.settle_time`` with the rod at rest; then the rod turns about
the bowl's axis at omega = v / d (counter-clockwise seen from above) at full speed.

Reported (:func:`workpiece_forces`): the total force of the media on the rod, in the frame of
the rod at angle theta = omega (t - settle): F_n = F . (-sin theta, cos theta, 0) along the
rod's velocity (negative: the media resist), F_t = F . (cos theta, sin theta, 0) (radial,
outward positive) and F_z.

A stiffness scale s multiplies both Young's moduli (s = 1 is the physical model); the default
time step is a fraction of r_min sqrt(rho / (s E)) of the ceramic, the rule Yade's
``PWaveTimeStep`` uses, so that the peers can run the same dt.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from diffdem.contact import hertz_stiffness
from diffdem.errors import InputError, plain
from diffdem.materials import Material, effective_modulus, sphere_mass
from diffdem.observables import in_frame
from diffdem.restitution import TENSION_VARIANTS
from diffdem.scales import check_time_step, hertz_impact
from diffdem.scenes.common import (
    dt_name,
    material_tables,
    replica_keys,
    replicas_of,
    time_step_keys,
)
from diffdem.schema import INTEGER, NUMBER, STRING, Key
from diffdem.walls import Cylinder, Moving, Plane, Rotation, SolidCylinder

_POS = dict(lo=0.0, open=(True, False))

#: named models (`run.preset`, `diffdem bowl --preset`): each sets these keys unless the file
#: or the command line sets them. "physical": the materials' own moduli, the reference;
#: "fast": the cheapest model whose mean F_n on the paper's bowl is shown, resolved, within 5 %
#: of "physical" (calibration/bowl/run.py pools each scene's replicas and compares them;
#: tests/test_bowl.py holds the preset to that comparison)
PRESETS = {"physical": {("run", "stiffness_scale"): 1.0, ("run", "dt_fraction"): 0.25},
           "fast": {("run", "stiffness_scale"): 0.01, ("run", "dt_fraction"): 0.25}}

#: the TOML tables of the bowl scene (keys, units, defaults, bounds: the same source as the docs)
BOWL_TABLES = {
    "bowl": {
        "radius": Key(NUMBER, 0.050, "m", "inner radius of the bowl's cylindrical wall", **_POS),
        "height": Key(NUMBER, 0.100, "m", "height of the wall above the floor (z = 0); open "
                      "top", **_POS),
    },
    "rod": {
        "radius": Key(NUMBER, 0.005, "m", "rod (workpiece) radius", **_POS),
        "bottom": Key(NUMBER, 0.015, "m", "height of the rod's flat bottom cap above the floor",
                      **_POS),
        "top": Key(NUMBER, 0.115, "m", "height of the rod's top", **_POS),
        "axis_distance": Key(NUMBER, 0.025, "m", "distance of the rod's axis from the bowl's "
                             "axis", **_POS),
        "speed": Key(NUMBER, 0.5, "m/s", "speed of the rod's axis during the drag (drag "
                     "finishing: 0.1 to a few m/s)", lo=0.0, hi=100.0, open=(True, False)),
    },
    "media": {
        "packing": Key(STRING, None, "–", "CSV of the initial packing, columns x_m, y_m, z_m, "
                       "radius_m (relative to the TOML file)",
                       default_text="the packaged 1422-ball packing"),
        "count": Key(INTEGER, None, "–", "use only the first N spheres of the packing (the "
                     "lowest first: a smaller bed)", lo=1, default_text="all"),
    },
    **material_tables("bowl and rod"),
    "contact": {
        "restitution_cc": Key(NUMBER, 0.86, "–", "restitution ceramic-ceramic", lo=0.0, hi=1.0,
                              open=(True, False)),
        "restitution_cs": Key(NUMBER, 0.68, "–", "restitution ceramic-steel (the drop fit)",
                              lo=0.0, hi=1.0, open=(True, False)),
        "friction_cc": Key(NUMBER, 0.34, "–", "Coulomb friction ceramic-ceramic", lo=0.0),
        "friction_cs": Key(NUMBER, 0.28, "–", "Coulomb friction ceramic-steel", lo=0.0),
        "tension": Key(STRING, "allow", "–", "normal-force variant (both give the requested "
                       "restitution exactly)", choices=TENSION_VARIANTS),
    },
    "run": {
        "preset": Key(STRING, None, "–", "a named model, setting these keys where they are "
                      "not set: " + "; ".join(
                          f'`"{name}"` (' + ", ".join(f"{k} {v:g}" for (_, k), v in keys.items())
                          + ")" for name, keys in PRESETS.items())
                      + "; fast is the cheapest model shown within 5 % of physical on the "
                      "mean F_n", choices=tuple(PRESETS)),
        "stiffness_scale": Key(NUMBER, 0.01, "–", "factor on both Young's moduli (1: physical; "
                               "the default time step grows as its -1/2 power)", lo=0.0, hi=1.0,
                               open=(True, False)),
        **time_step_keys(),
        "settle_time": Key(NUMBER, 0.25, "s", "settling under gravity with the rod at rest",
                           lo=0.0),
        "revolutions": Key(NUMBER, 1.25, "–", "revolutions of the rod after settling", **_POS),
        "window_start": Key(NUMBER, 0.25, "rev", "averaging window: start, in revolutions "
                            "after the rod starts", lo=0.0),
        "window_end": Key(NUMBER, 1.25, "rev", "averaging window: end (at most `revolutions`)",
                          **_POS),
        "record_interval": Key(NUMBER, 1e-4, "s", "force records: each is the mean over this "
                               "interval", **_POS),
        "lowpass_hz": Key(NUMBER, 100.0, "Hz", "cutoff of the low-pass filter (4th-order "
                          "Butterworth, zero phase) for the sensor-like standard deviation",
                          **_POS),
        "gravity": Key(NUMBER, 9.81, "m/s²", "gravitational acceleration (along -z)", lo=0.0),
        **replica_keys(),
    },
    "walls": {
        "model": Key(STRING, "analytic", "–", "`\"analytic\"`: floor plane, concave cylinder, "
                     "solid rod with a rounded rim; `\"facets\"`: the same surfaces as "
                     "triangles (flat facets: R_eq = r on every face); `\"stl\"`: the bowl "
                     "and the rod from the STL files `bowl_stl` and `rod_stl`",
                     choices=("analytic", "facets", "stl")),
        "bowl_stl": Key(STRING, None, "–", "with model = \"stl\": the bowl (floor and wall, "
                        "one surface) as an STL file, lab frame, z up, fixed (relative to the "
                        "TOML file)", default_text="none"),
        "rod_stl": Key(STRING, None, "–", "with model = \"stl\": the rod (workpiece) as an STL "
                       "file, in the lab frame where it stands when the drag starts; it turns "
                       "about the z axis at rod.speed / rod.axis_distance", default_text="none"),
        "stl_scale": Key(NUMBER, 1.0, "–", "factor from the STL files' units to metres "
                         "(0.001 for files in mm)", **_POS),
        "segments": Key(INTEGER, 96, "–", "facets around the bowl's circle (model = "
                        "\"facets\"); the flats lie inside it by at most R (1 - cos(π/segments))",
                        lo=8, hi=100_000),
        "rod_segments": Key(INTEGER, None, "–", "facets around the rod (model = \"facets\")",
                            lo=8, hi=100_000, default_text="as many as make the rod's flats "
                            "as deep as the bowl's (at least 8)"),
    },
    "surface": {
        "map": Key(STRING, "off", "–", "`\"on\"`: tally the contacts on the rod's surface, "
                   "patch by patch, over the averaging window (contact intensities: "
                   "docs/surface.md); `diffdem bowl --surface-map` sets it",
                   choices=("off", "on")),
        "angle_bins": Key(INTEGER, 24, "–", "patches around the rod (angle from its direction "
                          "of motion, towards the bowl's wall)", lo=4, hi=720),
        "height_step": Key(NUMBER, 0.005, "m", "height of a side patch (the side from "
                           "rod.bottom to rod.top is cut into equal bins at most this high)",
                           **_POS),
        "cap_rings": Key(INTEGER, 2, "–", "rings of equal area on the rod's bottom cap (times "
                         "the angle bins)", lo=1, hi=100),
        "impact_speed": Key(NUMBER, 0.05, "m/s", "a contact is an impact when its normal "
                            "approach speed at the first touch exceeds this", lo=0.0),
        "assignment": Key(STRING, "nearest", "–", "`\"nearest\"`: a contact counts on the patch "
                          "it lies on; `\"smooth\"`: shared between the four nearest patch "
                          "centres with linear weights (differentiable maps); `\"facets\"`: "
                          "the patches are a mesh rod's own triangles (walls.model \"facets\"; "
                          "an STL rod is always mapped so)",
                          choices=("nearest", "smooth", "facets")),
        "histogram_bins": Key(INTEGER, 30, "–", "bins of each impact histogram (speeds, "
                              "angle, energy, peak force, duration)", lo=4, hi=1000),
        "probe_angle": Key(NUMBER, 0.0, "deg", "the virtual probe's centre: angle around the "
                           "rod (0: the front)", lo=0.0, hi=360.0, open=(False, True)),
        "probe_height": Key(NUMBER, 0.03, "m", "the virtual probe's centre: height above the "
                            "floor", lo=0.0),
        "probe_radius": Key(NUMBER, 0.002, "m", "the virtual probe's radius (a laser probe's "
                            "spot): it reads the patches whose centres lie within it", **_POS),
    },
}

PACKING_COLUMNS = ("x_m", "y_m", "z_m", "radius_m")
#: N, mean and standard deviation of the measured normal force on the rod (Uhlmann et al. 2015)
MEASURED_F_N = (-2.59, 0.66)
#: N, the same from the paper's own Yade model
PAPER_DEM_F_N = (-1.99, 0.63)


@dataclass(frozen=True)
class BowlConfig:
    values: dict  # table -> key -> value (validated, defaults filled)
    packing: Path | None  # None: the packaged packing
    source: str

    def __getitem__(self, table: str) -> dict:
        return self.values[table]


def packaged_packing() -> Path:
    return Path(str(resources.files("diffdem") / "data" / "bowl_initial_packing.csv"))


def read_packing(path: Path, count: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, 3) and radii (N,) from a packing CSV; InputError naming the file, line or
    column for anything malformed."""
    try:
        with open(path, newline="") as fh:
            header = fh.readline().strip().split(",")
            missing = [c for c in PACKING_COLUMNS if c not in header]
            if missing:
                raise InputError(f"{path}: missing column(s) {', '.join(missing)} (the header "
                                 f"has: {', '.join(header)})")
            cols = [header.index(c) for c in PACKING_COLUMNS]
            rows = []
            for line_no, line in enumerate(fh, start=2):
                if not line.strip():
                    continue
                cells = line.strip().split(",")
                try:
                    rows.append([float(cells[c]) for c in cols])
                except (ValueError, IndexError):
                    raise InputError(f"{path}: line {line_no}: not four numbers in the columns "
                                     f"{', '.join(PACKING_COLUMNS)}") from None
                if not all(math.isfinite(v) for v in rows[-1]):
                    raise InputError(f"{path}: line {line_no}: a non-finite value "
                                     f"({', '.join(plain(v) for v in rows[-1])})")
    except OSError as err:
        raise InputError(f"media.packing {path}: cannot read the packing ({err.strerror})"
                         ) from None
    if not rows:
        raise InputError(f"{path}: the packing has no spheres")
    data = np.asarray(rows)
    if np.any(data[:, 3] <= 0):
        k = int(np.argmax(data[:, 3] <= 0))
        raise InputError(f"{path}: sphere {k} has radius {plain(data[k, 3])} (must be > 0)")
    if count is not None:
        if count > len(data):
            raise InputError(f"media.count = {count} exceeds the {len(data)} spheres of {path}")
        data = data[np.argsort(data[:, 2], kind="stable")[:count]]
    return data[:, :3], data[:, 3]


def stl_walls(cfg: BowlConfig):
    """(bowl mesh, rod mesh) of walls.model = "stl" (InputError naming a missing key or a file
    that is not STL); :func:`scene` reads them once and hands them to the helpers below."""
    from diffdem.mesh import load_stl

    w = cfg["walls"]
    for key in ("bowl_stl", "rod_stl"):
        if not w.get(key):
            raise InputError(f"{cfg.source}: walls.model = \"stl\" needs walls.{key} (an STL "
                             "file)")
    return load_stl(w["bowl_stl"], w["stl_scale"]), load_stl(w["rod_stl"], w["stl_scale"])


def _meshes(cfg: BowlConfig, meshes):
    """The STL meshes given, or read (walls.model = "stl" only)."""
    return meshes if meshes is not None else stl_walls(cfg)


def extent(cfg: BowlConfig, meshes=None) -> tuple[float, float, float]:
    """(radius, floor z, rim z) of the bowl: the keys, or an STL bowl's bounding cylinder about
    the z axis (its radius that of the vertices above the lowest level)."""
    if cfg["walls"]["model"] != "stl":
        return cfg["bowl"]["radius"], 0.0, cfg["bowl"]["height"]
    v = np.asarray(_meshes(cfg, meshes)[0].vertices)
    floor, rim = float(v[:, 2].min()), float(v[:, 2].max())
    # the wall's vertices (above the floor's level) bound the bowl: a floor may overhang it
    wall = v[v[:, 2] > floor + 1e-6 * (rim - floor)]
    wall = wall if len(wall) else v
    return float(np.max(np.hypot(wall[:, 0], wall[:, 1]))), floor, rim


def rod_reach(cfg: BowlConfig, meshes=None) -> float:
    """The rod's largest distance from the bowl's axis (m): its rim moves at omega times it."""
    if cfg["walls"]["model"] != "stl":
        return cfg["rod"]["axis_distance"] + cfg["rod"]["radius"]
    v = np.asarray(_meshes(cfg, meshes)[1].vertices)
    return float(np.max(np.hypot(v[:, 0], v[:, 1])))


def _check_stl_geometry(cfg: BowlConfig, x: np.ndarray, r: np.ndarray, meshes=None):
    """STL walls: the rod's circle stays inside the bowl's bounding cylinder and every sphere
    starts inside it (overlaps with the meshes are the engine's start check)."""
    meshes = _meshes(cfg, meshes)
    R, floor, rim = extent(cfg, meshes)
    reach = rod_reach(cfg, meshes)
    if reach >= R:
        raise InputError(f"{cfg.source}: the rod does not fit in the bowl: its STL reaches "
                         f"{plain(round(reach, 6))} m from the axis, the bowl's STL "
                         f"{plain(round(R, 6))} m")
    rho = np.hypot(x[:, 0], x[:, 1])
    for bad, what in ((rho + r > R, "reaches outside the bowl's STL"),
                      (x[:, 2] - r < floor, "reaches below the bowl's STL"),
                      (x[:, 2] - r > rim, "starts above the bowl's STL")):
        if bad.any():
            k = int(np.argmax(bad))
            raise InputError(f"{cfg.source}: sphere {k} at "
                             f"({', '.join(plain(round(c, 6)) for c in x[k])}) m, radius "
                             f"{plain(r[k])} m, {what}")


def check_geometry(cfg: BowlConfig, x: np.ndarray, r: np.ndarray, meshes=None):
    """The rod must fit in the bowl and every sphere start inside the bowl, clear of its walls
    and of the rod (InputError naming the sphere otherwise)."""
    bowl, rod = cfg["bowl"], cfg["rod"]
    src = cfg.source
    if rod["axis_distance"] + rod["radius"] >= bowl["radius"]:
        raise InputError(f"{src}: the rod does not fit in the bowl: rod.axis_distance + "
                         f"rod.radius = {plain(rod['axis_distance'] + rod['radius'])} m >= "
                         f"bowl.radius = {plain(bowl['radius'])} m")
    if rod["top"] <= rod["bottom"]:
        raise InputError(f"{src}: rod.top ({plain(rod['top'])} m) must exceed rod.bottom "
                         f"({plain(rod['bottom'])} m)")
    w = cfg["run"]
    if w["window_end"] > w["revolutions"] or w["window_start"] >= w["window_end"]:
        raise InputError(f"{src}: the window [{plain(w['window_start'])}, "
                         f"{plain(w['window_end'])}] rev must lie inside the "
                         f"{plain(w['revolutions'])} revolutions run")
    if cfg["walls"]["model"] == "stl":
        _check_stl_geometry(cfg, x, r, meshes)
        return
    rho = np.hypot(x[:, 0], x[:, 1])
    checks = [
        (rho + r > bowl["radius"], "reaches through the bowl's wall"),
        (x[:, 2] - r < 0.0, "reaches through the floor"),
        (x[:, 2] - r > bowl["height"], "starts above the bowl's rim"),
        ((np.hypot(x[:, 0] - rod["axis_distance"], x[:, 1]) < rod["radius"] + r)
         & (x[:, 2] + r > rod["bottom"]), "overlaps the rod"),
    ]
    for bad, what in checks:
        if bad.any():
            k = int(np.argmax(bad))
            raise InputError(f"{src}: sphere {k} at ({', '.join(plain(round(v, 6)) for v in x[k])})"
                             f" m, radius {plain(r[k])} m, {what}")


def moduli(cfg: BowlConfig) -> tuple[float, float]:
    s = cfg["run"]["stiffness_scale"]
    return cfg["ceramic"]["youngs_modulus"] * s, cfg["steel"]["youngs_modulus"] * s


def default_dt(cfg: BowlConfig, r_min: float) -> float:
    e_c, _ = moduli(cfg)
    return cfg["run"]["dt_fraction"] * r_min * math.sqrt(cfg["ceramic"]["density"] / e_c)


def shortest_contact(cfg: BowlConfig, r_min: float, speed: float) -> float:
    """Undamped Hertz duration of a ceramic sphere of radius r_min hitting steel at ``speed``
    (the stiffest, shortest contact of the scene)."""
    e_c, e_s = moduli(cfg)
    c = cfg["ceramic"]
    e_eq = float(effective_modulus(e_c, c["poisson_ratio"], e_s, cfg["steel"]["poisson_ratio"]))
    m = float(sphere_mass(r_min, c["density"]))
    return hertz_impact(m, float(hertz_stiffness(e_eq, r_min)), speed).duration


def time_step(cfg: BowlConfig, r: np.ndarray) -> tuple[float, float]:
    """(dt, steps per shortest contact): the configured or default dt, refused (InputError)
    when it resolves the stiffest contact at twice the rod speed with fewer than 10 steps."""
    r_min = float(np.min(r))
    dt = cfg["run"].get("dt") or default_dt(cfg, r_min)
    speed = max(2.0 * cfg["rod"]["speed"], 0.5)
    try:
        steps = check_time_step(dt, shortest_contact(cfg, r_min, speed),
                                what=dt_name(cfg["run"]))
    except InputError as err:
        raise InputError(f"{err} (the shortest contact: a ceramic sphere against the steel at "
                         f"{plain(speed)} m/s, twice rod.speed = "
                         f"{plain(cfg['rod']['speed'])} m/s)") from None
    return dt, steps


def walls_of(cfg: BowlConfig, meshes=None):
    """(walls, index of the rod): analytic floor, bowl wall and rod; or floor, bowl wall and
    rod as facets (:func:`facet_walls`); or the bowl and the rod of the STL files."""
    bowl, rod = cfg["bowl"], cfg["rod"]
    turn = Rotation.make(omega=rod["speed"] / rod["axis_distance"],
                         start_time=cfg["run"]["settle_time"])
    centre = (rod["axis_distance"], 0.0, 0.0)
    if cfg["walls"]["model"] == "stl":
        bowl_mesh, rod_mesh = _meshes(cfg, meshes)
        return (bowl_mesh, Moving(rod_mesh, turn)), 1
    if cfg["walls"]["model"] == "facets":
        return facet_walls(cfg, turn), 2
    return (Plane.make(),
            Cylinder.make(bowl["radius"], lower=0.0, upper=bowl["height"], inside=True),
            Moving(SolidCylinder.make(rod["radius"], rod["bottom"], rod["top"], center=centre),
                   turn)), 2


def check_size(cfg: BowlConfig, r: np.ndarray, meshes=None):
    """InputError, naming the keys, for a bowl whose cell grid (cells 2.3 largest radii wide,
    the neighbour lists' own) would exceed diffdem.neighbors.MAX_CELLS: a size in mm typed as m
    is the usual cause, and the walls' triangles, the grid and the pictures would all be built
    before the lists refused it."""
    from diffdem.neighbors import MAX_CELLS, grid_cells

    cells = grid_cells(*domain(cfg, r, meshes), 2.3 * float(np.max(r)))
    if not cells <= MAX_CELLS:
        raise InputError(f"bowl.radius = {plain(cfg['bowl']['radius'])} m, bowl.height = "
                         f"{plain(cfg['bowl']['height'])} m, rod.top = "
                         f"{plain(cfg['rod']['top'])} m make a grid of {cells:.3g} cells "
                         f"around spheres of {plain(float(np.max(r)))} m (at most {MAX_CELLS}):"
                         " check the units (m)")


def rod_segments(cfg: BowlConfig) -> int:
    """Facets around the rod: ``walls.rod_segments``, or as many as make the rod's flats lie as
    deep inside its circle as the bowl's flats inside the bowl's (equal sagitta,
    R (1 - cos(pi / n)); at least 8)."""
    walls = cfg["walls"]
    if walls.get("rod_segments"):
        return walls["rod_segments"]
    depth = cfg["bowl"]["radius"] * (1.0 - math.cos(math.pi / walls["segments"]))
    ratio = 1.0 - depth / cfg["rod"]["radius"]
    if ratio <= -1.0:  # a rod thinner than half the bowl's sagitta: any flats are as deep
        return 8
    return max(8, math.ceil(math.pi / math.acos(ratio)))


def facet_walls(cfg: BowlConfig, turn):
    """Floor, bowl wall and rod (side and bottom cap) as triangles, as few as the surfaces
    need: the cost of a mesh wall grows with the (sphere, triangle) entries of its list, and a
    sphere lists every triangle within its radius plus the skin. The floor is one square of two
    triangles (a flat surface's contacts are the plane's whatever the triangles' size); the
    bowl's wall and the rod's side are one ring of full-height flats (the curvature is around
    the axis only), ``walls.segments`` around the bowl and :func:`rod_segments` around the rod.
    On the dragged bed this lists several times fewer entries than rings and floor cells one
    sphere radius wide, for the same forces (benchmarks/facet_walls.py measures both)."""
    from diffdem.mesh import cylinder_mesh, rectangle

    bowl, rod = cfg["bowl"], cfg["rod"]
    R = bowl["radius"]
    centre = (rod["axis_distance"], 0.0, 0.0)
    return (rectangle((-R, -R), (R, R), 1, 1),
            cylinder_mesh(R, 0.0, bowl["height"], cfg["walls"]["segments"], 1, inside=True),
            Moving(cylinder_mesh(rod["radius"], rod["bottom"], rod["top"], rod_segments(cfg),
                                 1, inside=False, cap_lower=True, center=centre), turn))


def surface_parts(cfg: BowlConfig, meshes=None):
    """(bowl triangles (T, 3, 3), rod triangles in the rod's body frame, the rod's motion):
    floor and wall and the rod as the facet model's (or the STL files') triangles, for
    pictures and VTK files (:func:`scene` makes them once)."""
    from dataclasses import replace

    if cfg["walls"]["model"] == "stl":
        walls, _ = walls_of(cfg, meshes)
    else:
        facets = replace(cfg, values={**cfg.values, "walls": {**cfg["walls"], "model": "facets"}})
        walls, _ = walls_of(facets)
    rod = walls[-1]
    return (np.concatenate([np.asarray(w.triangle_corners) for w in walls[:-1]]),
            np.asarray(rod.mesh.triangle_corners), rod.motion)


def build(cfg: BowlConfig, x: np.ndarray, r: np.ndarray, meshes=None):
    """(Params, wall materials, omega, index of the rod wall): material 0 ceramic, 1 steel."""
    from diffdem.integrate import Params

    c, s, k = cfg["ceramic"], cfg["steel"], cfg["contact"]
    e_c, e_s = moduli(cfg)
    omega = cfg["rod"]["speed"] / cfg["rod"]["axis_distance"]
    walls, rod_wall = walls_of(cfg, meshes)
    e = [[k["restitution_cc"], k["restitution_cs"]], [k["restitution_cs"], k["restitution_cs"]]]
    mu = [[k["friction_cc"], k["friction_cs"]], [k["friction_cs"], k["friction_cs"]]]
    ceramic = Material(e_c, c["poisson_ratio"], c["density"], name="ceramic")
    steel = Material(e_s, s["poisson_ratio"], name="steel")  # prescribed walls: no mass
    params = Params.of(r, (ceramic, steel), e, mu, (0.0, 0.0, -cfg["run"]["gravity"]), walls)
    return params, (1,) * len(walls), omega, rod_wall


#: the most patches and histogram cells a surface map may hold (each patch's sums and
#: histograms ride in the scan's carry: a height step typed in mm as m would ask for millions)
MAX_PATCHES = 100_000
MAX_HISTOGRAM_CELLS = 50_000_000


def check_surface(cfg: BowlConfig):
    """InputError for a ``[surface]`` table the rod cannot take: facets without a mesh rod,
    more patches or histogram cells than a run can carry, a probe off the rod's side."""
    srf, rod = cfg["surface"], cfg["rod"]
    if srf["map"] != "on":
        return
    if srf["assignment"] == "facets" and cfg["walls"]["model"] == "analytic":
        raise InputError(f"{cfg.source}: surface.assignment = \"facets\" maps a mesh rod's "
                         "triangles: it needs walls.model = \"facets\" or \"stl\"")
    heights = math.ceil((rod["top"] - rod["bottom"]) / srf["height_step"] - 1e-9)
    patches = srf["angle_bins"] * (heights + srf["cap_rings"])
    if patches > MAX_PATCHES:
        raise InputError(f"{cfg.source}: surface.angle_bins = {srf['angle_bins']}, "
                         f"surface.height_step = {plain(srf['height_step'])} m and "
                         f"surface.cap_rings = {srf['cap_rings']} make {patches} patches on "
                         f"the rod (at most {MAX_PATCHES}): check the units (m)")
    cells = 2 * patches * 6 * srf["histogram_bins"]
    if cells > MAX_HISTOGRAM_CELLS:
        raise InputError(f"{cfg.source}: surface.histogram_bins = {srf['histogram_bins']} on "
                         f"{patches} patches make {cells} histogram cells (at most "
                         f"{MAX_HISTOGRAM_CELLS}): fewer bins or coarser patches")
    if cfg["walls"]["model"] != "stl" and not rod["bottom"] <= srf["probe_height"] <= rod["top"]:
        raise InputError(f"{cfg.source}: surface.probe_height = {plain(srf['probe_height'])} m "
                         f"is not on the rod's side ({plain(rod['bottom'])} to "
                         f"{plain(rod['top'])} m)")


def surface_patches(cfg: BowlConfig, r: np.ndarray, record_dt: float, rod_wall: int,
                    rod=None):
    """The rod's patches (:class:`diffdem.surface.Patches`) of the ``[surface]`` table, or
    None when it is off: angle x height bins and cap rings, or the mesh rod's own triangles
    (``rod``, the rod's wall, with assignment "facets" or an STL rod; their body frame is the
    lab frame where the rod stands at the start); the impact histograms' ranges from the
    scene's scales: speeds up to three times the rod's, peak forces and durations from the
    Hertz impact of a mean sphere on the rod between the impact threshold and that speed."""
    from diffdem.surface import Bins, Patches

    srf = cfg["surface"]
    if srf["map"] != "on":
        return None
    rod_mesh = rod
    rod, c = cfg["rod"], cfg["ceramic"]
    e_c, e_s = moduli(cfg)
    e_eq = float(effective_modulus(e_c, c["poisson_ratio"], e_s, cfg["steel"]["poisson_ratio"]))
    r_mean = float(np.mean(r))
    m = float(sphere_mass(r_mean, c["density"]))
    kn = float(hertz_stiffness(e_eq, r_mean * rod["radius"] / (r_mean + rod["radius"])))
    v_max = 3.0 * max(rod["speed"], 0.1)
    v_low = max(srf["impact_speed"], 0.01 * v_max)
    slow, fast = hertz_impact(m, kn, v_low), hertz_impact(m, kn, v_max)
    b = srf["histogram_bins"]
    bins = (Bins(0.0, v_max, b), Bins(0.0, v_max, b), Bins(0.0, 90.0, b),
            Bins(0.5 * m * v_low**2 / 10, 0.5 * m * v_max**2, b, True),
            Bins(0.3 * slow.force_max, 3.0 * fast.force_max, b, True),
            Bins(0.3 * fast.duration, 1000.0 * slow.duration, b, True))
    facets, centre, radius, bottom, top = (), (rod["axis_distance"], 0.0), rod["radius"], \
        rod["bottom"], rod["top"]
    if srf["assignment"] == "facets" or cfg["walls"]["model"] == "stl":
        corners = np.asarray(rod_mesh.mesh.triangle_corners, float)
        facets = tuple(corners.reshape(-1).tolist())
        v = corners.reshape(-1, 3)
        if cfg["walls"]["model"] == "stl":  # the rod's bounding cylinder about its centre
            centre = tuple(0.5 * (v[:, :2].min(0) + v[:, :2].max(0)))
            radius = float(np.max(np.hypot(*(v[:, :2] - centre).T)))
            bottom, top = float(v[:, 2].min()), float(v[:, 2].max())
    span = top - bottom
    return Patches(wall=rod_wall, center=tuple(float(c) for c in centre), forward=(0.0, 1.0),
                   radius=radius, bottom=bottom, top=top, facets=facets,
                   angles=srf["angle_bins"], heights=max(1, math.ceil(span / srf["height_step"]
                                                                       - 1e-9)),
                   rings=srf["cap_rings"], impact_speed=srf["impact_speed"],
                   record_dt=record_dt, bins=bins, smooth=srf["assignment"] == "smooth",
                   probe=(srf["probe_angle"], srf["probe_height"], srf["probe_radius"]))


def domain(cfg: BowlConfig, r: np.ndarray, meshes=None):
    """Corners of the cell grid: the bowl plus a margin (spheres thrown out stay correct)."""
    R, floor, rim = extent(cfg, meshes)
    top = rim
    if cfg["walls"]["model"] == "stl":
        top = max(top, float(np.asarray(_meshes(cfg, meshes)[1].vertices)[:, 2].max()))
    else:
        top = max(top, cfg["rod"]["top"])
    m = 2.0 * float(np.max(r))
    return (-R - m, -R - m, floor - m), (R + m, R + m, top + m)


def workpiece_forces(time, force, omega: float, start: float):
    """(F_n, F_t, F_z) from lab-frame forces (T, 3) on the rod at ``time`` (T,): the force in
    the frame of the rod (:func:`diffdem.observables.in_frame`)."""
    return in_frame(time, force, omega, start)


def census(cfg: BowlConfig, x: np.ndarray, r: np.ndarray, meshes=None) -> dict:
    """Where the spheres are: in the bowl, out of it (thrown over the rim, or through its wall:
    :func:`escaped_through_wall` tells those apart chunk by chunk), or under the floor
    (tunnelled: a failure of the time step or the stiffness); and the settled bed height, the
    95th percentile of the tops of the spheres in the bowl (an STL bowl: its bounding cylinder
    about the z axis)."""
    R, floor, _ = extent(cfg, meshes)
    return bed_census(R, floor, x, r)


def bed_census(R: float, floor: float, x: np.ndarray, r: np.ndarray) -> dict:
    """:func:`census` of a bowl of radius ``R`` with its floor at ``floor`` (m)."""
    outside = np.hypot(x[:, 0], x[:, 1]) > R
    below = x[:, 2] < floor - r
    inside = ~outside & ~below
    tops = (x[:, 2] + r)[inside]
    return {"in_bowl": int(inside.sum()), "out_of_bowl": int((outside & ~below).sum()),
            "under_floor": int(below.sum()),
            "bed_height_m": float(np.percentile(tops, 95)) if tops.size else 0.0}


def left_bowl(R: float, floor: float, x: np.ndarray, r: np.ndarray) -> np.ndarray:
    """(N,) bool: the spheres that have left a bowl of radius ``R`` for good: wholly outside
    its wall (thrown over the rim, or through it) or wholly under its floor. The driver takes
    them out of the run where they are (diffdem.engine.parked), as LIGGGHTS deletes what
    leaves its box: they would otherwise roll about the floor outside or, beside a facet floor,
    fall without end; the census still counts them."""
    return (np.hypot(x[:, 0], x[:, 1]) > R + r) | (x[:, 2] < floor - r)


def escaped_through_wall(cfg: BowlConfig, x_before: np.ndarray, x_after: np.ndarray,
                         meshes=None):
    """Spheres that went from inside the bowl to outside it between two states while staying
    below the rim (they cannot have gone over it): tunnelled through the wall."""
    R, _, h = extent(cfg, meshes)
    return through_wall(R, h, x_before, x_after)


def through_wall(R: float, rim: float, x_before: np.ndarray, x_after: np.ndarray):
    """:func:`escaped_through_wall` of a bowl of radius ``R`` with its rim at ``rim`` (m)."""
    h = rim
    was_in = np.hypot(x_before[:, 0], x_before[:, 1]) <= R
    now_out = np.hypot(x_after[:, 0], x_after[:, 1]) > R
    low = (x_before[:, 2] < h) & (x_after[:, 2] < h)
    return np.flatnonzero(was_in & now_out & low)


#: simulated seconds per chunk: progress, overflow check and a resumable save after each
CHUNK_SECONDS = 0.005
#: simulated seconds of rod motion before the stirred bed's refit. The rod's start loosens the
#: bed at once: on the packaged scene the touching pairs fell to about half within the first
#: chunk after it (measured per chunk, 2026-12-21), and stayed there; the refit used to wait
#: for the averaging window (53 000 steps later at stiffness x0.01, each running the contact
#: law on slots sized for the bed at rest)
STIR_SECONDS = 2 * CHUNK_SECONDS
#: config keys a resume file need not match: the run's length and the averaging window do not
#: change the trajectory up to where the shorter run ends, so a finished run's resume file is
#: continued by the same scene asked for more revolutions; the retries of a refused chunk
#: steer only a run that has not yet been refused, and its resume file keeps what happened
EXTENDABLE = (("run", "revolutions"), ("run", "window_start"), ("run", "window_end"),
              ("run", "unstable_retries"))


def fingerprint(cfg: BowlConfig, x, r, walls) -> str:
    """What a resume file must match: the config but for :data:`EXTENDABLE`, the packing, the
    version and the walls' geometry itself (a tessellation that changed between versions of
    the same scene must not continue a run started on the other)."""
    import hashlib
    import json

    import jax

    from diffdem import __version__

    values = {t: dict(v) if isinstance(v, dict) else v for t, v in cfg.values.items()}
    for table, key in EXTENDABLE:
        values.get(table, {}).pop(key, None)
    values.get("run", {}).pop("preset", None)  # it only sets keys that are here themselves
    blob = json.dumps(values, sort_keys=True, default=str).encode()
    geometry = b"".join(np.asarray(a).tobytes() for a in jax.tree_util.tree_leaves(walls))
    return hashlib.sha256(blob + x.tobytes() + r.tobytes() + geometry
                          + __version__.encode()).hexdigest()


def stored_parameters(cfg: BowlConfig) -> dict:
    """The scene's parameters as ``--out`` stores them (``table.key`` and ``packing``)."""
    out = {f"{table}.{k}": v for table, keys in cfg.values.items() for k, v in keys.items()}
    out["packing"] = str(cfg.packing or "packaged")
    return out


def _outline(cfg: BowlConfig, R: float, h: float, omega: float):
    """The network picture's walls: the bowl from above and from the side, the analytic rod
    where it stands (an STL rod is not drawn)."""
    rod, settle = dict(cfg["rod"]), cfg["run"]["settle_time"]  # numbers, read at the build
    analytic_rod = cfg["walls"]["model"] != "stl"

    def draw(axes, snap):
        import matplotlib.pyplot as plt

        theta = omega * max(snap.time - settle, 0.0)
        rx, ry = rod["axis_distance"] * math.cos(theta), rod["axis_distance"] * math.sin(theta)
        axes[0].add_patch(plt.Circle((0, 0), 1e3 * R, fill=False, color="0.3"))
        if analytic_rod:
            axes[0].add_patch(plt.Circle((1e3 * rx, 1e3 * ry), 1e3 * rod["radius"], color="C0",
                                         alpha=0.5))
        axes[0].set(xlim=(-1.05e3 * R, 1.05e3 * R), ylim=(-1.05e3 * R, 1.05e3 * R))
        axes[1].plot([-1e3 * R, -1e3 * R, 1e3 * R, 1e3 * R], [1e3 * h, 0, 0, 1e3 * h],
                     color="0.3")
        if analytic_rod:
            axes[1].add_patch(plt.Rectangle((1e3 * (rx - rod["radius"]), 1e3 * rod["bottom"]),
                                            2e3 * rod["radius"],
                                            1e3 * (rod["top"] - rod["bottom"]), color="C0",
                                            alpha=0.3))
        zmax = max(float(np.max(snap.position[:, 2])), rod["bottom"]) + 0.01
        axes[1].set(xlim=(-1.05e3 * R, 1.05e3 * R), ylim=(-2, 1e3 * min(h, zmax)))

    return draw


def scene(cfg: BowlConfig):
    """The bowl as a :class:`diffdem.scene.Scene`, built once from its validated config:
    packing, geometry checks, time step, walls (STL files read once), schedule (settling, the
    revolutions, the window; refits when the bed has settled, once the rod has stirred it and
    where the window starts), replicas, and the observables: the force on the rod in its own
    frame (F_n, F_t, F_z), the census of the bed."""
    from diffdem.integrate import Model
    from diffdem.scene import Scene, Schedule

    check_surface(cfg)
    meshes = stl_walls(cfg) if cfg["walls"]["model"] == "stl" else None
    x, r = read_packing(cfg.packing or packaged_packing(), cfg["media"].get("count"))
    check_geometry(cfg, x, r, meshes)
    check_size(cfg, r, meshes)
    dt, steps_per_contact = time_step(cfg, r)
    params, wall_material, omega, rod_wall = build(cfg, x, r, meshes)
    run = cfg["run"]
    settle = run["settle_time"]
    record_every = max(1, round(run["record_interval"] / dt))
    period = 2 * math.pi / omega
    schedule = Schedule(
        dt=dt, t_end=settle + run["revolutions"] * 2 * math.pi / omega,
        record_every=record_every,
        chunk_records=max(1, round(CHUNK_SECONDS / (dt * record_every))),
        settle_time=settle,
        window=(settle + run["window_start"] * period, settle + run["window_end"] * period),
        # the lists cut to size when the bed has settled (the settling grew them with room to
        # spare), once the rod has stirred it (the stirred bed touches less than the bed at
        # rest) and where the window starts (by then it has loosened further)
        refit_times=(settle, settle + STIR_SECONDS,
                     settle + run["window_start"] * 2 * math.pi / omega),
        unit="rev", unit_seconds=period, lowpass_hz=run["lowpass_hz"])
    R, floor, rim = extent(cfg, meshes)
    bowl_corners, rod_body, motion = surface_parts(cfg, meshes)

    def series(scene, rec):
        t = rec.time - 0.5 * dt * record_every  # mid-interval of each mean
        fn, ft, fz = workpiece_forces(t, rec.wall_force_mean[:, rod_wall], omega, settle)
        return {"time_s": t, "F_n_N": fn, "F_t_N": ft, "F_z_N": fz}

    def surfaces(t):
        rot, c = (np.asarray(a) for a in motion.pose(t))
        return {"bowl": bowl_corners, "rod": rod_body @ rot.T + c}

    return Scene(
        name="bowl", source=cfg.source, position=x, radius=r, params=params,
        wall_material=wall_material, model=Model(dt=dt, tension=cfg["contact"]["tension"]),
        domain=domain(cfg, r, meshes), schedule=schedule, steps_per_contact=steps_per_contact,
        wall_speed=omega * rod_reach(cfg, meshes),
        identity=fingerprint(cfg, x, r, params.walls), parameters=stored_parameters(cfg),
        series=series, census=lambda pos, rad: bed_census(R, floor, pos, rad),
        escaped=lambda before, after: through_wall(R, rim, before, after),
        lost=lambda pos, rad: left_bowl(R, floor, pos, rad),
        surfaces=surfaces, moving_surfaces=("rod",),
        replicas=replicas_of(run),
        facts={"omega": omega, "rod_wall": rod_wall}, series_group="force",
        summarised=(("F_n", "N"), ("F_t", "N"), ("F_z", "N")), census_means=("bed_height_m",),
        window_hint="lengthen run.revolutions or shorten run.record_interval",
        lab_forces={"lab_N": rod_wall},
        references={"F_n": (("measured (Uhlmann et al. 2015)",) + MEASURED_F_N,
                            ("paper's Yade model", PAPER_DEM_F_N[0], None))},
        outline=_outline(cfg, R, rim, omega), census_warnings=census_warnings,
        tally=surface_patches(cfg, r, dt * record_every, rod_wall, params.walls[rod_wall]),
        reported={"walls": cfg["walls"]["model"],
                  "stiffness_scale": cfg["run"]["stiffness_scale"],
                  "rod_speed_m_s": cfg["rod"]["speed"]},
        retries=cfg["run"]["unstable_retries"])


def census_warnings(summary: dict) -> list[str]:
    """Spheres under the floor or through the bowl's wall (the time step or the stiffness does
    not hold the walls), and spheres that left over the rim."""
    out = []
    if summary["under_floor"] or summary["through_wall"]:
        out.append(f"{summary['under_floor']} sphere(s) under the floor and "
                   f"{summary['through_wall']} through the bowl's wall: the time step or "
                   "the stiffness does not hold the walls")
    if summary["out_of_bowl"]:
        out.append(f"{summary['out_of_bowl']} sphere(s) left the bowl (over the rim: taken out "
                   "of the run where they went; the mean is that of the bed left, compare it "
                   "with runs over the same window)")
    return out
