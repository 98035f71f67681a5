"""The rotating drum against LIGGGHTS on the identical drum, and its angle against friction.

Usage:
    python calibration/drum/run.py                    # every case, two at a time (one per core)
    python calibration/drum/run.py --cases fill0.25_liggghts fill0.25_facets
    python calibration/drum/run.py --summary-only     # rewrite summary.md and the chart

Cases (each a child process pinned to one core; resumable: a diffdem case continues from its
resume file in runs/, a LIGGGHTS case is rerun whole):

* ``fill{F}_facets`` and ``fill{F}_liggghts`` at two fill levels: diffdem with facet walls
  against LIGGGHTS with the same triangles as STL meshes; the same spheres (the drum scene's
  seeded lattice: positions and radii), materials, time step, settling and rotation. LIGGGHTS
  dumps the spheres at every record and its angle is the same observable
  (``diffdem.observables.free_surface``) over the same window.
* ``mu_cc{M}`` and ``mu_end{M}``: diffdem (analytic walls) at three particle-particle and three
  end-wall frictions (the middle values are the default drum's, ``fill0.35_analytic``).

The LIGGGHTS comparison runs ``REVOLUTIONS`` revolutions after settling, the friction runs
``FRICTION_REVOLUTIONS``; each averages from ``WINDOW_START`` revolutions on. results.json
holds every case's summary with its machine, versions and command; summary.md the comparison
table (agreement within 1 degree, each angle's standard error at most 0.3 degree) and the
friction table; friction.png the chart.

How LIGGGHTS' model differs from diffdem's (as on the bowl, benchmarks/peers/run.py): normal
damping from e through its own Hertz damping coefficient (not the Tsuji alpha of diffdem's
"allow" variant, whose restitution is exact), G* by the series rule, a tangential damping
from the tangential stiffness, a spring that is displacement times current stiffness.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RUNS = HERE / "runs"
RESULTS = HERE / "results.json"
REVOLUTIONS = 3.5  # the comparison with LIGGGHTS: errors of at most 0.3 degrees asked for
FRICTION_REVOLUTIONS = 2.5  # the friction runs (their slope needs errors well below its change)
WINDOW_START = 0.5
FILLS = (0.25, 0.35)
MU_CC = (0.2, 0.34, 0.5)
MU_END = (0.1, 0.28, 0.5)
#: (stiffness scale, revolutions) of the stiffer runs (x0.1 takes 10x the steps of x0.001:
#: its window is shorter)
STIFFER = ((0.01, 2.5), (0.1, 1.5))
#: the stiffness scale of the comparison and friction runs (the drum's default when they ran;
#: the default is now x0.01, since x0.001 lowered the angle: the table of stiffnesses)
STIFFNESS = 0.001


def cases() -> dict:
    """name -> (overrides of the default drum, engine: "facets", "analytic" or "liggghts")."""
    out = {}
    for f in FILLS:
        for engine in ("facets", "liggghts"):
            out[f"fill{f:g}_{engine}"] = ({("drum", "fill"): f}, engine)
    out["fill0.35_analytic"] = ({("drum", "fill"): 0.35}, "analytic")
    for m in MU_CC:
        if m != 0.34:
            out[f"mu_cc{m:g}"] = ({("contact", "friction_cc"): m}, "analytic")
    for m in MU_END:
        if m != 0.28:
            out[f"mu_end{m:g}"] = ({("contact", "friction_end"): m}, "analytic")
    # the stiffness: x0.001 (fill0.35_analytic) against x0.01 and x0.1 (each ten times
    # stiffer, 3.2 times the steps)
    for scale, rev in STIFFER:
        out[f"stiffness{scale:g}"] = ({("drum", "fill"): 0.35, ("run", "stiffness_scale"): scale,
                                       ("run", "revolutions"): rev, ("run", "window_end"): rev},
                                      "analytic")
    return out


def config(overrides: dict, engine: str):
    from diffdem.scenes import drum

    rev = FRICTION_REVOLUTIONS if engine == "analytic" else REVOLUTIONS
    over = {("run", "revolutions"): rev, ("run", "window_start"): WINDOW_START,
            ("run", "window_end"): rev, ("run", "stiffness_scale"): STIFFNESS,
            ("walls", "model"): "analytic" if engine == "analytic" else "facets", **overrides}
    return drum.load(None, over)


# ---------------------------------------------------------------------------------------------
# diffdem


def run_diffdem(name: str, cfg) -> dict:
    from diffdem import study
    from diffdem.scenes import drum

    RUNS.mkdir(exist_ok=True)
    scene = drum.scene(cfg)
    summary, _ = study.simulate(scene, out=RUNS / f"{name}.h5")
    return summary


# ---------------------------------------------------------------------------------------------
# LIGGGHTS


def num(value) -> str:
    """A number as LIGGGHTS reads it, to full double precision."""
    return format(float(value), ".17g")


def liggghts_files(cfg, scene, work: Path) -> dict:
    """Write the drum's STL meshes, the packing and the input into ``work``; the run's facts."""
    from diffdem.io.stl import write_stl
    from diffdem.scenes import drum

    work.mkdir(parents=True, exist_ok=True)
    for part, tri in drum.surface_triangles(cfg).items():
        write_stl(work / f"{part}.stl", tri, binary=False)
    s = scene.schedule
    c, st, k = cfg["ceramic"], cfg["steel"], cfg["contact"]
    scale = cfg["run"]["stiffness_scale"]
    end = k["friction_cs"] if k.get("friction_end") is None else k["friction_end"]
    lo, hi = scene.domain
    rho = c["density"]
    head = ["LIGGGHTS data file: the drum's start lattice, written by calibration/drum/run.py",
            "", f"{len(scene.radius)} atoms", "3 atom types", ""]
    head += [f"{num(lo[i])} {num(hi[i])} {a}lo {a}hi" for i, a in enumerate("xyz")]
    atoms = [f"{i + 1} 1 {num(2 * r)} {num(rho)} {num(p[0])} {num(p[1])} {num(p[2])}"
             for i, (p, r) in enumerate(zip(scene.position, scene.radius, strict=True))]
    (work / "packing.data").write_text("\n".join(head + ["", "Atoms", ""] + atoms) + "\n")
    settle = s.records(s.settle_time) * s.record_every
    total = s.n_records * s.record_every
    e_cc, e_cs = k["restitution_cc"], k["restitution_cs"]
    mu_cc, mu_cs = k["friction_cc"], k["friction_cs"]
    E = [scale * c["youngs_modulus"], scale * st["youngs_modulus"], scale * st["youngs_modulus"]]
    nu = [c["poisson_ratio"], st["poisson_ratio"], st["poisson_ratio"]]
    rest = [e_cc, e_cs, e_cs, e_cs, e_cs, e_cs, e_cs, e_cs, e_cs]
    fric = [mu_cc, mu_cs, end, mu_cs, 0.0, 0.0, end, 0.0, 0.0]
    period = scene.facts["period_s"]
    skin = 0.1 * float(np.min(scene.radius))
    lines = [
        "# the rotating drum, written by calibration/drum/run.py (do not edit)",
        "atom_style granular", "atom_modify map array", "boundary f f f", "newton off",
        "communicate single vel yes", "units si", "read_data packing.data",
        f"neighbor {num(skin)} bin", "neigh_modify delay 0", "hard_particles yes",
        "fix m1 all property/global youngsModulus peratomtype " + " ".join(map(num, E)),
        "fix m2 all property/global poissonsRatio peratomtype " + " ".join(map(num, nu)),
        "fix m3 all property/global coefficientRestitution peratomtypepair 3 "
        + " ".join(map(num, rest)),
        "fix m4 all property/global coefficientFriction peratomtypepair 3 "
        + " ".join(map(num, fric)),
        "pair_style gran model hertz tangential history", "pair_coeff * *",
        f"timestep {num(s.dt)}",
        f"fix gravi all gravity {num(cfg['run']['gravity'])} vector 0 0 -1",
        "fix side all mesh/surface file drum.stl type 2",
        "fix front all mesh/surface file end_front.stl type 3",
        "fix back all mesh/surface file end_back.stl type 3",
        "fix walls all wall/gran model hertz tangential history mesh n_meshes 3 "
        "meshes side front back",
        "fix integr all nve/sphere",
        "thermo_style custom step atoms ke cpu", f"thermo {100 * s.record_every}",
        "thermo_modify lost ignore norm no",
        f"dump d all custom {s.record_every} spheres.dump id x y z vx vy vz radius",
        "dump_modify d sort id",
        f"run {settle}",
    ]
    for mesh in ("side", "front", "back"):
        lines.append(f"fix turn_{mesh} all move/mesh mesh {mesh} rotate origin 0. 0. 0. "
                     f"axis 0. 1. 0. period {num(period)}")
    lines.append(f"run {total - settle}")
    (work / "in.drum").write_text("\n".join(lines) + "\n")
    return {"settle_steps": settle, "steps": total}


def read_dump(path: Path):
    """(steps (T,), positions (T, N, 3), velocities (T, N, 3)) of a LIGGGHTS custom dump."""
    steps, pos, vel = [], [], []
    with open(path) as fh:
        lines = fh.read().splitlines()
    k = 0
    while k < len(lines):
        if lines[k].startswith("ITEM: TIMESTEP"):
            step = int(lines[k + 1])
            n = int(lines[k + 3])
            rows = np.array([ln.split() for ln in lines[k + 9:k + 9 + n]], dtype=float)
            rows = rows[np.argsort(rows[:, 0])]
            steps.append(step)
            pos.append(rows[:, 1:4])
            vel.append(rows[:, 4:7])
            k += 9 + n
        else:
            k += 1
    return np.asarray(steps), np.asarray(pos), np.asarray(vel)


def run_liggghts(name: str, cfg) -> dict:
    from diffdem.observables import named, window_summary
    from diffdem.provenance import provenance
    from diffdem.scenes import drum

    binary = shutil.which("liggghts")
    if binary is None:
        raise SystemExit("liggghts is not on PATH (apt-get install -y liggghts)")
    scene = drum.scene(cfg)
    work = RUNS / name
    if work.exists():
        shutil.rmtree(work)
    facts = liggghts_files(cfg, scene, work)
    t0 = time.perf_counter()
    with open(work / "out.log", "w") as fh:
        rc = subprocess.call([binary, "-in", "in.drum", "-log", "log.liggghts"], cwd=work,
                             stdout=fh, stderr=subprocess.STDOUT,
                             env=dict(os.environ, OMP_NUM_THREADS="1"))
    wall = time.perf_counter() - t0
    if rc != 0:
        raise SystemExit(f"liggghts exited with {rc}: see {work / 'out.log'}")
    steps, pos, vel = read_dump(work / "spheres.dump")  # ids 1..N: the scene's order
    angle, surface = _observed(scene, pos, vel)
    t = steps * scene.schedule.dt
    s = scene.schedule
    stats = window_summary(t, angle, s.window, 1.0 / s.record_dt,
                           hint="lengthen the run")
    version = "unknown"
    m = re.search(r"LIGGGHTS \(([^)]*)\)", (work / "log.liggghts").read_text(errors="replace"))
    if m:
        version = m.group(1)
    out = named(stats, "angle", "deg")
    out.update(named(window_summary(t, surface, s.window, 1.0 / s.record_dt,
                                    hint="lengthen the run"), "surface_velocity", "m_s"))
    out.update({"engine": "LIGGGHTS", "liggghts_version": version, "wall_time_s": wall,
                "particles": len(scene.radius), "steps": facts["steps"], "dt_s": s.dt,
                "particle_steps_per_s": len(scene.radius) * facts["steps"] / wall,
                "window_s": list(s.window), "provenance": provenance()})
    out["in_drum"] = int(np.sum(np.hypot(pos[-1][:, 0], pos[-1][:, 2])
                                 <= cfg["drum"]["radius"]))
    np.savez_compressed(work / "angle.npz", time_s=t, angle_deg=angle,
                        surface_velocity_m_s=surface)
    (work / "spheres.dump").unlink()  # hundreds of MB; the angles are kept
    return out


def _observed(scene, pos, vel) -> tuple[np.ndarray, np.ndarray]:
    """The drum scene's own in-scan observables (angle, deg; downhill surface velocity, m/s)
    on the dumped states."""
    import jax
    import jax.numpy as jnp

    def both(p, v):
        o = scene.observe(_Positions(p, v), scene.params)
        return o["angle_deg"], o["surface_velocity_m_s"]

    f = jax.jit(both)
    out = np.asarray([[float(q) for q in f(jnp.asarray(p), jnp.asarray(v))]
                      for p, v in zip(pos, vel, strict=True)])
    return out[:, 0], out[:, 1]


class _Positions:
    """What the drum's observable reads of a state: positions and velocities."""

    def __init__(self, position, velocity):
        self.position, self.velocity = position, velocity


# ---------------------------------------------------------------------------------------------
# the study


def child(name: str) -> None:
    from diffdem.provenance import provenance

    overrides, engine = cases()[name]
    cfg = config(overrides, engine)
    if engine == "liggghts":
        summary = run_liggghts(name, cfg)
    else:
        summary = run_diffdem(name, cfg)
        summary["engine"] = f"diffdem ({engine} walls)"
        summary["provenance"] = provenance(sys.argv)
    summary["overrides"] = {f"{t}.{k}": v for (t, k), v in overrides.items()}
    RUNS.mkdir(exist_ok=True)
    (RUNS / f"{name}.json").write_text(json.dumps(summary, indent=2, default=str))
    print(f"{name}: angle {summary['angle_mean_deg']:.2f} +/- {summary['angle_sem_deg']:.2f} "
          f"deg ({summary['wall_time_s']:.0f} s)", flush=True)


def collect() -> dict:
    out = {"cases": {}, "revolutions": REVOLUTIONS, "friction_revolutions": FRICTION_REVOLUTIONS,
           "window_start_rev": WINDOW_START}
    for name in cases():
        path = RUNS / f"{name}.json"
        if path.is_file():
            out["cases"][name] = json.loads(path.read_text())
    return out


def write_summary(results: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = results["cases"]
    lines = ["# The rotating drum against LIGGGHTS, and its angle against friction",
             "", "Written by `calibration/drum/run.py` (do not edit). The drum of docs/drum.md "
             f"at stiffness x{STIFFNESS:g} (the default is now x0.01; the stiffness table "
             "runs others), run "
             f"{results['revolutions']:g} revolutions after settling "
             f"against LIGGGHTS, {results['friction_revolutions']:g} for the friction runs, "
             f"averaged from {results['window_start_rev']:g} revolutions on; standard errors "
             "by block averaging.", "",
             "## diffdem (facet walls) against LIGGGHTS (the same triangles as meshes)", "",
             "| fill | diffdem angle (deg) | LIGGGHTS angle (deg) | difference | within 1 deg "
             "| both SEM <= 0.3 deg |", "|---|---|---|---|---|---|"]
    for f in FILLS:
        a, b = c.get(f"fill{f:g}_facets"), c.get(f"fill{f:g}_liggghts")
        if not (a and b):
            lines.append(f"| {f:g} | {'-' if not a else a['angle_mean_deg']} | "
                         f"{'-' if not b else b['angle_mean_deg']} | not run | | |")
            continue
        d = a["angle_mean_deg"] - b["angle_mean_deg"]
        lines.append(f"| {f:g} | {a['angle_mean_deg']:.2f} ± {a['angle_sem_deg']:.2f} | "
                     f"{b['angle_mean_deg']:.2f} ± {b['angle_sem_deg']:.2f} | {d:+.2f} | "
                     f"{'yes' if abs(d) < 1.0 else 'no'} | "
                     f"{'yes' if max(a['angle_sem_deg'], b['angle_sem_deg']) <= 0.3 else 'no'}"
                     " |")
    lines += ["", "## Speed of those runs", "", "| case | particles | steps | wall (s) | "
              "particle-steps/s |", "|---|---|---|---|---|"]
    for name, s in c.items():
        lines.append(f"| {name} | {s['particles']} | {s['steps']} | {s['wall_time_s']:.0f} | "
                     f"{s['particle_steps_per_s']:.3g} |")
    base = c.get("fill0.35_analytic")
    rows = []
    for values, label in ((MU_CC, "mu_cc"), (MU_END, "mu_end")):
        for m in values:
            s = base if m == (0.34 if label == "mu_cc" else 0.28) else c.get(f"{label}{m:g}")
            if s:
                rows.append((label, m, s["angle_mean_deg"], s["angle_sem_deg"]))
    lines += ["", "## The angle against friction (diffdem, analytic walls, fill 0.35)", "",
              "| friction | value | angle (deg) |", "|---|---|---|"]
    lines += [f"| {lab} | {m:g} | {a:.2f} ± {e:.2f} |" for lab, m, a, e in rows]
    slope, local = {}, {}
    for lab in ("mu_cc", "mu_end"):
        pts = sorted((m, a, e) for ll, m, a, e in rows if ll == lab)
        if len(pts) >= 2:
            m, a, e = (np.array(v) for v in zip(*pts, strict=True))
            w = 1 / e ** 2
            A = np.column_stack([np.ones_like(m), m])
            cov = np.linalg.inv(A.T @ (w[:, None] * A))
            coef = cov @ A.T @ (w * a)
            chi2 = float(np.sum(w * (a - A @ coef) ** 2))
            slope[lab] = (float(coef[1]), float(math.sqrt(cov[1, 1])), chi2, len(m) - 2)
            # between neighbouring runs: the curve's own slope, where the line may hide it
            step = np.diff(m)
            local[lab] = [(float(m[k]), float(m[k + 1]), float((a[k + 1] - a[k]) / step[k]),
                           float(math.hypot(e[k], e[k + 1]) / step[k]))
                          for k in range(len(m) - 1)]
    if slope:
        lines += [""]
        for lab, (v, e, chi2, dof) in slope.items():
            lines.append(f"- d(angle)/d({lab}) = {v:.1f} ± {e:.1f} degrees per unit of friction "
                         f"(weighted line through the runs; chi^2 {chi2:.1f} for {dof} degree(s) "
                         "of freedom); between neighbouring runs: " + ", ".join(
                             f"{lo:g} to {hi:g}: {d:.1f} ± {de:.1f}"
                             for lo, hi, d, de in local[lab]))
        steep = local.get("mu_cc", [])
        resolved = [d for _, _, d, de in steep if abs(d) > 2 * de]
        if steep and len(resolved) == len(steep):
            flattest = min(abs(d) for d in resolved)
            lines += ["", f"Without rolling resistance the angle rises with mu_cc between every "
                      f"pair of neighbouring runs, by {flattest:.1f} degrees per unit where it "
                      f"rises least: a drum angle measured to within 1 degree fixes mu_cc to "
                      f"within {1.0 / flattest:.2f} there (1 degree over that slope), if the "
                      "end-wall friction is known (it moves the angle as much, above) and if "
                      "the real particles roll as freely as the model's spheres. Rolling "
                      "resistance, which this model leaves out, raises the angle by itself, so "
                      "a mu_cc fitted to a real drum without it absorbs that too."]
        else:
            lines += ["", "Without rolling resistance the angle's dependence on mu_cc is not "
                      "resolved from zero between every pair of neighbouring runs: the drum "
                      "does not fix mu_cc over this range."]
    ladder = [(STIFFNESS, c.get("fill0.35_analytic"))] + [(k, c.get(f"stiffness{k:g}"))
                                                       for k, _ in STIFFER]
    ladder = [(k, v) for k, v in ladder if v]
    if len(ladder) > 1:
        lines += ["", "## The angle against the stiffness scale (fill 0.35, analytic walls)", "",
                  "| stiffness | window (s) | angle (deg) | against the next stiffer "
                  "| within 2 SE |",
                  "|---|---|---|---|---|"]
        for (k, a), nxt in zip(ladder, ladder[1:] + [None], strict=True):
            if nxt is None:
                lines.append(f"| x{k:g} | {_span(a)} | {a['angle_mean_deg']:.2f} ± "
                             f"{a['angle_sem_deg']:.2f} | | |")
                continue
            b = nxt[1]
            d = a["angle_mean_deg"] - b["angle_mean_deg"]
            e = math.hypot(a["angle_sem_deg"], b["angle_sem_deg"])
            lines.append(f"| x{k:g} | {_span(a)} | {a['angle_mean_deg']:.2f} ± "
                         f"{a['angle_sem_deg']:.2f} | {d:+.2f} ± {e:.2f} (x{nxt[0]:g}) | "
                         f"{'yes' if abs(d) <= 2 * e else 'no'} |")
    (HERE / "summary.md").write_text("\n".join(lines) + "\n")
    results["slopes_deg_per_unit"] = {k: v[:2] for k, v in slope.items()}
    results["line_chi2_dof"] = {k: v[2:] for k, v in slope.items()}
    results["neighbour_slopes_deg_per_unit"] = local
    RESULTS.write_text(json.dumps(results, indent=2, default=str))
    if rows:
        fig, ax = plt.subplots(figsize=(6, 4))
        for k, lab in enumerate(("mu_cc", "mu_end")):
            pts = [(m, a, e) for ll, m, a, e in rows if ll == lab]
            if pts:
                m, a, e = zip(*pts, strict=True)
                ax.errorbar(m, a, yerr=e, fmt="o-", color=f"C{k}", capsize=3,
                            label={"mu_cc": "particle-particle friction",
                                   "mu_end": "particle-end wall friction"}[lab])
        ax.set_xlabel("friction coefficient")
        ax.set_ylabel("dynamic angle of repose (deg)")
        ax.set_title("the drum's angle (fill 0.35, Fr 0.01, no rolling resistance)",
                     fontsize=9)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(HERE / "friction.png", dpi=120)
        plt.close(fig)


def _span(case: dict) -> str:
    lo, hi = case["window_s"]
    return f"{lo:.2f} to {hi:.2f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="*", help="case names (default: every case not yet run)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--jobs", type=int, default=2, help="cases at a time, one per core")
    ap.add_argument("--summary-only", action="store_true")
    args = ap.parse_args(argv)
    if args.child:
        child(args.child)
        return 0
    if not args.summary_only:
        names = args.cases or [n for n in cases() if not (RUNS / f"{n}.json").is_file()]
        unknown = [n for n in names if n not in cases()]
        if unknown:
            raise SystemExit(f"unknown case(s) {unknown}; known: {list(cases())}")
        cores = sorted(os.sched_getaffinity(0))
        queue, running = list(names), []
        while queue or running:
            while queue and len(running) < args.jobs:
                core = cores[len(running) % len(cores)]
                busy = {c for _, c in running}
                core = next((c for c in cores if c not in busy), core)
                name = queue.pop(0)
                cmd = ["taskset", "-c", str(core), sys.executable, __file__, "--child", name]
                running.append((subprocess.Popen(cmd), core))
            time.sleep(2)
            running = [(p, c) for p, c in running if p.poll() is None]
    write_summary(collect())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
