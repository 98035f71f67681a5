"""The drag-finishing bowl in the peers, Yade and LIGGGHTS: the scene diffdem runs, their speed
and their force on the rod.

    python benchmarks/peers/run.py                          # both codes, 1.25 rev at s = 0.01
    python benchmarks/peers/run.py --codes liggghts         # one code (the other's entry stays)
    python benchmarks/peers/run.py --steps 20000            # speed only: no window statistics
    python benchmarks/peers/run.py --codes liggghts --procs 2   # a long LIGGGHTS run, sooner
    python benchmarks/peers/run.py --check-resume           # LIGGGHTS: stop + resume == one go?

Every number of the scene is taken from diffdem (``load_bowl_config`` with the stiffness scale
and revolutions given here, the packaged 1422-sphere packing, ``bowl.time_step``'s dt) and
written into the peers' inputs in ``benchmarks/peers/runs/<code>/`` (ignored by git). Each code
runs single-threaded (OMP_NUM_THREADS=1, Yade ``-j1``); the wall time of its settle and drag
loops (Yade: timed inside its script; LIGGGHTS: the "Loop time" lines of its log) gives
particle-steps/s = 1422 steps / s. The rod force is recorded every ``run.record_interval``
(1e-4 s) as the mean over that interval in both codes, turned into the workpiece frame by
``bowl.workpiece_forces`` with the angle counted from the step the rod starts, and its mean,
std and block-averaged standard error (``diffdem.statistics.block_sem``) over 0.25-1.25
revolutions after the start are written, with each run's code version, command, wall time, steps
and dt, to ``benchmarks/results/peers_cpu.json``, and a table to ``peers_cpu.md``. Runs merge
into those files under ``<code>_<run>`` names, so codes and speed-only runs can be run apart.
Yade's long runs survive a stop: its script saves the scene every ``--checkpoint-every`` steps
in its run directory, and the same command goes on from there; LIGGGHTS runs in segments of
``LIGGGHTS_SEGMENT_STEPS`` steps, each ending with a restart file, and the same command goes on
from the last one (bit for bit the records of a run done in one invocation). ``--procs N`` runs
a LIGGGHTS invocation under ``mpirun -np N`` (for the force of a long run, not for its speed:
such a run's particle-steps/s are marked as not one thread's; on the x1 bowl two processes ran
1.4x one, as the mesh walls, not the pairs, take most of LIGGGHTS' time there).

Both peers get the same surfaces as triangles from diffdem.mesh: a square floor of two triangles
(fewest edges), the bowl's wall and the rod's side as ``walls.segments`` (96) flats (they lie at
most R (1 - cos(pi/96)) = 27 um (bowl) / 2.7 um (rod) inside the circles) and a fan for the
rod's bottom cap. The sides are one triangle pair high for Yade and cut into rings 20 mm high
for LIGGGHTS (why: YADE_RING_HEIGHT below). diffdem's own facet model (walls.model = "facets")
cuts the same surfaces finer; its default is analytic walls. How the peers' contact models
differ from diffdem's (PHYSICS.md, tension = "allow"):

* Yade (``Ip2_FrictMat_FrictMat_MindlinPhys(en=...)`` + ``Law2_ScGeom_MindlinPhys_Mindlin``):
  a facet contact takes R_eq = 2r/3 (Ig2_Facet_Sphere_ScGeom gives the facet radius 2r), not r,
  so k_n and k_t are lower by sqrt(2/3) = 0.82 at equal overlap; every facet a sphere touches
  is a contact of its own (over a shared edge, and on the rod's fan cap near its centre, a
  sphere pushes more than once: the results give the facet contacts per sphere on the rod);
  the normal force is clamped at zero, with the damping ratio from e by Thornton et al. (2013,
  eq. B6) for that clamped law; the tangential damping c_s = 2 beta sqrt(m k_s) uses k_s
  (c_t != c_n). Spring k_t = 4 G_m/(2 - nu_m) sqrt(R_eq delta) with the means G_m, nu_m, as in
  diffdem. Its rod force is summed over the rod's facets after every step by a Python hook
  (utils.sumForces), whose own time the results give.
* LIGGGHTS (``pair_style gran model hertz tangential history``, ``fix wall/gran`` on STL
  meshes): flat facets, R_eq = r (its mesh code decides edge and corner contacts; edges between
  faces less than ``curvature`` apart are inactive, so a flat made of triangles pushes once);
  normal damping as eq. (9)-(10); gamma_t uses the tangential stiffness S_t = 8 G* sqrt(R delta)
  in place of k_n (c_t != c_n); G* by the series rule 1/G* = sum 2 (2 - nu)(1 + nu)/E (equal
  to diffdem's mean rule for ceramic-ceramic, not for ceramic-steel); the tangential spring is
  the stored displacement times the current k_t (not incremental); the normal force may turn
  tensile (limitForce off, the default; as diffdem's "allow"). ``hard_particles yes`` lets it
  take E > 1 GPa in SI units.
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
RESULTS = HERE.parent / "results"
CODES = ("yade", "liggghts")
#: Yade makes a contact of every facet a sphere touches, so its sides are one ring high (fewest
#: edges); LIGGGHTS refuses slivers (smallest angle under its curvature, 0.256 deg) and, when
#: told to tolerate the rod's one-ring sides (100 mm x 0.33 mm), gave spurious force spikes:
#: rings of 20 mm keep every angle above 0.9 deg (its soft limit is 0.5 deg)
YADE_RING_HEIGHT = math.inf
LIGGGHTS_RING_HEIGHT = 0.020
#: LIGGGHTS runs in segments of at most this many steps, each ending with a restart file, so
#: that a long run survives a stop (at physical stiffness about 5 minutes each on this machine);
#: measured: a run stopped after a segment and continued from its restart file gives the same
#: rod force records and final positions, bit for bit, as the run done in one invocation
LIGGGHTS_SEGMENT_STEPS = 500_000


class PeerError(RuntimeError):
    """A peer is missing, failed or wrote nothing usable (the message says which and where)."""


# ---------------------------------------------------------------------------------------------
# the scene, from diffdem


def scene(stiffness_scale: float, revolutions: float, steps: int | None,
          rod_speed: float | None = None, overrides: dict | None = None) -> dict:
    """Every number the peers need, taken from diffdem's bowl scene; ``steps`` (speed-only
    runs) cuts the run to that many steps in total; ``rod_speed`` (m/s) replaces rod.speed;
    ``overrides`` ({(table, key): value}) any other key of the scene."""
    from diffdem.config import load_bowl_config
    from diffdem.scenes import bowl

    cfg = load_bowl_config(None, {("run", "stiffness_scale"): stiffness_scale,
                                  ("run", "revolutions"): revolutions,
                                  ("run", "window_end"): revolutions,
                                  **({} if rod_speed is None else {("rod", "speed"): rod_speed}),
                                  **(overrides or {})})
    built = bowl.scene(cfg)  # diffdem's own scene: packing, dt, rotation, records
    x, r, dt = built.position, built.radius, built.schedule.dt
    run, k = cfg["run"], cfg["contact"]
    e_c, e_s = (float(e) for e in built.params.youngs_modulus)
    omega, period = built.facts["omega"], built.schedule.unit_seconds
    every = built.schedule.record_every
    # the settle phase ends on a record boundary, so that no record straddles the start
    settle = round(run["settle_time"] / (dt * every)) * every
    total = math.ceil((run["settle_time"] + revolutions * period) / (dt * every)) * every
    if steps is not None:
        total = steps
        settle = min(settle, steps)
    start = settle * dt
    return {
        "cfg": cfg, "x": x, "r": r, "dt": dt, "omega": omega, "period": period,
        "record_every": every, "settle_steps": settle, "drag_steps": total - settle,
        "steps": total, "rod_start_s": start, "speed_only": steps is not None,
        "window_s": [start + run["window_start"] * period, start + run["window_end"] * period],
        "ceramic": {"E": e_c, "nu": cfg["ceramic"]["poisson_ratio"],
                    "rho": cfg["ceramic"]["density"]},
        "steel": {"E": e_s, "nu": cfg["steel"]["poisson_ratio"]},  # walls: no mass
        "e_cc": k["restitution_cc"], "e_cs": k["restitution_cs"],
        "mu_cc": k["friction_cc"], "mu_cs": k["friction_cs"], "gravity": run["gravity"],
        "stiffness_scale": stiffness_scale, "revolutions": revolutions,
    }


def triangles(cfg, ring_height: float) -> dict:
    """(T, 3, 3) corners of the bowl and of the rod: the floor a square of two triangles, the
    sides ``walls.segments`` flats cut into rings at most ``ring_height`` high, the rod's
    bottom cap a fan."""
    from diffdem.mesh import cylinder_mesh, rectangle

    b, rod, n = cfg["bowl"], cfg["rod"], cfg["walls"]["segments"]
    R = b["radius"]

    def rings(height):
        return max(1, math.ceil(height / ring_height))

    meshes = (rectangle((-R, -R), (R, R), 1, 1),
              cylinder_mesh(R, 0.0, b["height"], n, rings(b["height"]), inside=True),
              cylinder_mesh(rod["radius"], rod["bottom"], rod["top"], n,
                            rings(rod["top"] - rod["bottom"]), inside=False, cap_lower=True,
                            center=(rod["axis_distance"], 0.0, 0.0)))
    corners = [np.asarray(m.triangle_corners) for m in meshes]
    return {"bowl": np.concatenate(corners[:2]), "rod": corners[2]}


# ---------------------------------------------------------------------------------------------
# running a peer


def require(binary: str) -> str:
    path = shutil.which(binary)
    if path is None:
        raise PeerError(f"{binary} is not installed (not on PATH); on Debian: "
                        f"apt-get install {binary}")
    return path


def execute(cmd: list[str], cwd: Path, log: Path) -> float:
    """Run ``cmd`` single-threaded with stdout+stderr to ``log``; the wall seconds."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("VIRTUAL_ENV", None)  # Yade's IPython warns inside this project's venv
    t0 = time.perf_counter()
    with open(log, "w") as fh:
        rc = subprocess.call(cmd, cwd=cwd, env=env, stdout=fh, stderr=subprocess.STDOUT)
    wall = time.perf_counter() - t0
    if rc != 0:
        tail = "".join(log.read_text(errors="replace").splitlines(keepends=True)[-15:])
        raise PeerError(f"{cmd[0]} exited with status {rc} (log: {log}):\n{tail}")
    return wall


def version(cmd: list[str], pattern: str, cwd: Path) -> str:
    out = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=120,
                         env=dict(os.environ, OMP_NUM_THREADS="1"))
    m = re.search(pattern, out.stdout + out.stderr)
    return m.group(0).strip() if m else "unknown"


def run_yade(sc: dict, work: Path) -> dict:
    """Yade through yade_bowl.py: records, phase times, final positions."""
    yade = require("yade")
    tri = triangles(sc["cfg"], YADE_RING_HEIGHT)
    keys = ("dt", "omega", "record_every", "settle_steps", "drag_steps", "ceramic", "steel",
            "e_cc", "e_cs", "mu_cc", "mu_cs", "gravity")
    inp = {k: sc[k] for k in keys}
    inp["checkpoint_every"] = sc.get("checkpoint_every", 100_000)
    inp.update(bowl_triangles=tri["bowl"].tolist(), rod_triangles=tri["rod"].tolist(),
               packing=np.column_stack([sc["x"], sc["r"]]).tolist())
    (work / "scene.json").write_text(json.dumps(inp))
    cmd = [yade, "-j1", "-n", "-x", str(HERE / "yade_bowl.py"), "scene.json", "out.json"]
    wall = execute(cmd, work, work / "yade.log")
    out = json.loads((work / "out.json").read_text())
    rec = np.asarray(out["records"], dtype=float).reshape(-1, 4)
    contacts = np.asarray(out["rod_contacts"], dtype=float).reshape(-1, 2)
    touching = contacts[:, 1] > 0
    return {
        "version": version([yade, "--version"], r"Yade version:\s*\S+", work),
        "command": " ".join(["OMP_NUM_THREADS=1"] + cmd), "wall_s": wall,
        "settle_s": out["settle_s"], "drag_s": out["drag_s"], "steps_done": out["steps"],
        # a resumed run's process wall time is that of its last invocation only
        "resumed": out.get("resumed", False),
        "time": rec[:, 0], "force": rec[:, 1:], "final_positions": out["final_positions"],
        "final_radii": sc["r"],
        "record": "mean over each record interval (sum of the rod facets' forces every step, "
                  "by a PyRunner with utils.sumForces)",
        "record_hook_s": out["record_hook_s"],
        "rod_facet_contacts_per_sphere": (float(contacts[touching, 0].sum()
                                                / contacts[touching, 1].sum())
                                          if touching.any() else None),
    }


def num(value) -> str:
    """A number as LIGGGHTS reads it, to full double precision."""
    return format(float(value), ".17g")


def liggghts_segments(sc: dict, size: int | None = None) -> list[tuple[str, int]]:
    """(phase, steps) of the LIGGGHTS run's segments: the settle, then the drag, each cut into
    pieces of at most ``size`` (default LIGGGHTS_SEGMENT_STEPS) steps, a multiple of the
    record interval."""
    e = sc["record_every"]
    size = LIGGGHTS_SEGMENT_STEPS if size is None else size
    size = max(e, size // e * e)
    out = []
    for phase, n in (("settle", sc["settle_steps"]), ("drag", sc["drag_steps"])):
        while n > 0:
            out.append((phase, min(size, n)))
            n -= out[-1][1]
    return out


def liggghts_input(sc: dict, skin: float, segments: list, start: int = 0,
                   records: str = "rod_force.txt", procs: int = 1) -> str:
    """The input of one LIGGGHTS invocation that runs ``segments[start:]``: from the packing
    (``start`` 0) or from the restart file the segment before ``start`` ended with. Each
    segment ends with ``restart.<k>`` (k segments done; written to a temporary name and
    renamed, so that a stop while writing leaves the previous one whole, which is removed).
    With ``procs`` > 1 the box is cut across x and y only: the bed lies on the floor, and
    LIGGGHTS' own choice (cut across z) leaves one process most of the spheres."""
    c, s, e = sc["ceramic"], sc["steel"], sc["record_every"]
    lines = ["# the drag-finishing bowl, written by benchmarks/peers/run.py (do not edit)"]
    grid = ["processors * * 1"] if procs > 1 else []
    if start == 0:
        lines += ["atom_style granular", "atom_modify map array", "boundary f f f",
                  "newton off", "communicate single vel yes", "units si", *grid,
                  "read_data packing.data"]
    else:  # the restart holds the atoms, box, time step count and contact histories
        lines += ["atom_modify map array", *grid, f"read_restart restart.{start}",
                  "communicate single vel yes", "newton off"]
    lines += [
        f"neighbor {num(skin)} bin", "neigh_modify delay 0", "hard_particles yes",
        f"fix m1 all property/global youngsModulus peratomtype {num(c['E'])} {num(s['E'])}",
        f"fix m2 all property/global poissonsRatio peratomtype {num(c['nu'])} {num(s['nu'])}",
        "fix m3 all property/global coefficientRestitution peratomtypepair 2 "
        f"{num(sc['e_cc'])} {num(sc['e_cs'])} {num(sc['e_cs'])} {num(sc['e_cs'])}",
        "fix m4 all property/global coefficientFriction peratomtypepair 2 "
        f"{num(sc['mu_cc'])} {num(sc['mu_cs'])} {num(sc['mu_cs'])} {num(sc['mu_cs'])}",
        "pair_style gran model hertz tangential history", "pair_coeff * *",
        f"timestep {num(sc['dt'])}", f"fix gravi all gravity {num(sc['gravity'])} vector 0 0 -1",
        # the rod's mesh: read as at the start; after a restart, the restart's nodes (turned)
        "fix bowl all mesh/surface file bowl.stl type 2",
        "fix rod all mesh/surface/stress file rod.stl type 2",
        "fix walls all wall/gran model hertz tangential history mesh n_meshes 2 meshes bowl rod",
        "fix integr all nve/sphere",
        # the mean of the rod force over each record interval, written at its end
        f"fix rodforce all ave/time 1 {e} {e} f_rod[1] f_rod[2] f_rod[3] file {records}",
        "thermo_style custom step atoms ke cpu", f"thermo {100 * e}",
        "thermo_modify lost ignore norm no",
    ]
    # the rod turns from the first drag segment of this invocation on: a fix is not kept in a
    # restart file, only its state where the input defines it again (the mesh's nodes, as
    # turned, are kept by the mesh's fix)
    turning = False
    for k in range(start, len(segments)):
        phase, n = segments[k]
        if phase == "drag" and not turning:
            lines.append(f"fix turn all move/mesh mesh rod rotate origin 0. 0. 0. axis 0. 0. 1. "
                         f"period {num(sc['period'])}")
            turning = True
        lines += [f"run {n}", "write_restart restart.tmp", f"shell mv restart.tmp restart.{k + 1}"]
        if k > 0:
            lines.append(f"shell rm restart.{k}")
    lines.append("write_dump all custom final.dump id x y z radius")
    return "\n".join(lines) + "\n"


def liggghts_data(sc: dict) -> str:
    from diffdem.scenes import bowl

    lo, hi = bowl.domain(sc["cfg"], sc["r"])
    rho = sc["ceramic"]["rho"]
    head = ["LIGGGHTS data file: the bowl packing, written by benchmarks/peers/run.py", "",
            f"{len(sc['r'])} atoms", "2 atom types", ""]
    head += [f"{num(lo[k])} {num(hi[k])} {a}lo {a}hi" for k, a in enumerate("xyz")]
    atoms = [f"{i + 1} 1 {num(2 * r)} {num(rho)} {num(p[0])} {num(p[1])} {num(p[2])}"
             for i, (p, r) in enumerate(zip(sc["x"], sc["r"], strict=True))]
    return "\n".join(head + ["", "Atoms", ""] + atoms) + "\n"


def loop_times(log: str) -> list[tuple[float, int, float | None]]:
    """(seconds, steps, seconds in the pair style or None) of every ``run`` in a LIGGGHTS log:
    its "Loop time" line and the "Pair time" line of the breakdown after it (the rest of a
    loop goes to the fixes: the mesh walls, their stress, the integration)."""
    out = []
    for m in re.finditer(r"Loop time of (\S+) on \d+ procs for (\d+) steps", log):
        pair = re.match(r"[^\n]*\n\s*\n\s*Pair\s+time \(%\) = (\S+)", log[m.end():])
        out.append((float(m.group(1)), int(m.group(2)), float(pair.group(1)) if pair else None))
    return out


def run_liggghts(sc: dict, work: Path, procs: int = 1) -> dict:
    """LIGGGHTS: records (fix ave/time), loop times of settle and drag, final positions. The
    run goes in segments (:func:`liggghts_segments`), each ending with a restart file; started
    again after a stop, it goes on from the last segment finished (``plan.json`` in ``work``
    keeps the invocations; a plan of another scene, or of a run that finished, starts
    afresh). ``procs`` > 1 runs this invocation under ``mpirun -np procs`` (a restart file does
    not depend on the decomposition, so a run may go on with another count; its records are
    then no longer bit for bit those of one serial run, and its loop times are not one
    thread's: each invocation's count is kept in the plan and the result)."""
    import hashlib

    from diffdem.io.stl import write_stl

    lmp = require("liggghts")
    segments = liggghts_segments(sc)
    # skin half the smallest radius, as Yade's default verletDist
    skin = 0.5 * float(np.min(sc["r"]))
    surfaces = triangles(sc["cfg"], LIGGGHTS_RING_HEIGHT)
    fingerprint = hashlib.sha256("\n".join(
        [liggghts_input(sc, skin, segments), liggghts_data(sc)]
        + [np.asarray(c).tobytes().hex() for c in surfaces.values()]).encode()).hexdigest()
    plan_file = work / "plan.json"
    plan = json.loads(plan_file.read_text()) if plan_file.is_file() else {}
    done = max((int(p.suffix[1:]) for p in work.glob("restart.*") if p.suffix[1:].isdigit()),
               default=0)
    if plan.get("fingerprint") != fingerprint or done == 0 or plan.get("complete"):
        for stale in [*work.glob("restart.*"), *work.glob("restart_forced_*"),
                      *work.glob("rod_force*.txt"), *work.glob("screen*.txt"),
                      *work.glob("log*.liggghts"), *work.glob("bowl*.in"),
                      work / "final.dump"]:
            stale.unlink(missing_ok=True)
        plan, done = {"fingerprint": fingerprint, "invocations": []}, 0
        for name, corners in surfaces.items():
            write_stl(work / f"{name}.stl", corners, binary=False, name=name)  # 3.8.0: ASCII
        (work / "packing.data").write_text(liggghts_data(sc))
    for inv in plan["invocations"]:  # one stopped: it ended when its log was last written
        if inv.get("t1") is None:
            log = work / inv["log"]
            inv["t1"] = log.stat().st_mtime if log.is_file() else inv["t0"]
    i = len(plan["invocations"])
    name, log = f"bowl.{i}.in", f"log.{i}.liggghts"
    (work / name).write_text(liggghts_input(sc, skin, segments, done, f"rod_force.{i}.txt",
                                                procs))
    plan["invocations"].append({"start": done, "t0": time.time(), "t1": None, "log": log,
                                "records": f"rod_force.{i}.txt", "procs": procs})
    plan_file.write_text(json.dumps(plan, indent=1))
    (work / "final.dump").unlink(missing_ok=True)
    # no -screen none: 3.8.0 crashes writing a mesh warning to a closed screen
    cmd = [lmp, "-in", name, "-log", log]
    if procs > 1:
        cmd = [require("mpirun"), "--allow-run-as-root", "-np", str(procs)] + cmd
    if shutil.which("stdbuf"):  # line-buffered, so that an error reaches screen.txt
        cmd = ["stdbuf", "-oL"] + cmd
    execute(cmd, work, work / f"screen.{i}.txt")
    plan["invocations"][-1]["t1"] = time.time()
    plan_file.write_text(json.dumps(plan, indent=1))
    # what each invocation did and the next did not redo: segments start .. next start
    invs = plan["invocations"]
    ends = [v["start"] for v in invs[1:]] + [len(segments)]
    before = np.concatenate([[0], np.cumsum([n for _, n in segments])])
    loops, recs = [], []
    for inv, end in zip(invs, ends, strict=True):
        loops += loop_times((work / inv["log"]).read_text())[:end - inv["start"]]
        if end > inv["start"]:
            # a stopped invocation may have left a last line half written (after its last
            # restart, so outside the rows kept): skip lines that do not parse
            rec = np.atleast_2d(np.genfromtxt(work / inv["records"], comments="#",
                                              invalid_raise=False))
            recs.append(rec[(rec[:, 0] > before[inv["start"]]) & (rec[:, 0] <= before[end])])
    if len(loops) != len(segments):
        raise PeerError(f"LIGGGHTS stopped after {len(loops)} of {len(segments)} segments "
                        f"(logs in {work}): the same command goes on from there")
    rec = np.concatenate(recs)
    dump = np.loadtxt(work / "final.dump", skiprows=9, ndmin=2)
    plan["complete"] = True  # the same command again runs it afresh
    plan_file.write_text(json.dumps(plan, indent=1))
    settle = [phase == "settle" for phase, _ in segments]
    settle_s = sum(t for (t, _, _), s in zip(loops, settle, strict=True) if s)
    pair_s = [p for _, _, p in loops]
    pair = (None if None in pair_s else  # seconds in the pair style, settle and drag
            (sum(p for p, s in zip(pair_s, settle, strict=True) if s),
             sum(p for p, s in zip(pair_s, settle, strict=True) if not s)))
    return {
        "version": version([lmp, "-log", "none", "-h"], r"LIGGGHTS \(Version [^)]*\)", work),
        "command": " ".join(["OMP_NUM_THREADS=1"] + cmd), "invocations": len(invs),
        "processes": [v.get("procs", 1) for v in invs],
        "wall_s": sum(v["t1"] - v["t0"] for v in invs),
        "settle_s": settle_s, "drag_s": sum(t for t, _, _ in loops) - settle_s,
        "pair_s": pair, "steps_done": sum(n for _, n, _ in loops), "segments": len(segments),
        "time": (rec[:, 0] - 0.5 * (sc["record_every"] - 1)) * sc["dt"], "force": rec[:, 1:4],
        "final_positions": dump[:, 1:4], "final_radii": dump[:, 4],
        "record": "mean over each record interval (fix ave/time 1 N N of fix "
                  "mesh/surface/stress's total force)",
    }


def _kill_liggghts_in(work: Path):
    """SIGKILL every LIGGGHTS process whose working directory is ``work`` (a stop without a
    word, as a killed session or a lost machine gives)."""
    import signal

    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            cwd = os.readlink(f"/proc/{pid}/cwd")
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            continue
        if cwd == str(work) and b"liggghts" in cmd:
            os.kill(int(pid), signal.SIGKILL)


def check_resume(root: Path, segment: int = 3400) -> dict:
    """Whether a LIGGGHTS run stopped and started again gives the records and end state of the
    same run done in one invocation, bit for bit: a short scene (x0.01, two settle and two drag
    segments of ``segment`` steps) run straight through in ``root/straight`` and, in
    ``root/resumed``, killed once its third segment's restart file is written (inside the drag,
    where a resume must define the rod's motion again) and run again."""
    import threading

    global LIGGGHTS_SEGMENT_STEPS
    saved, LIGGGHTS_SEGMENT_STEPS = LIGGGHTS_SEGMENT_STEPS, segment
    try:
        sc = scene(0.01, 1.25, None)
        sc.update(settle_steps=2 * segment, drag_steps=2 * segment, steps=4 * segment)
        out = {}
        for case in ("straight", "resumed"):
            work = root / case
            shutil.rmtree(work, ignore_errors=True)
            work.mkdir(parents=True)
            if case == "resumed":
                stop, killed = threading.Event(), threading.Event()

                def killer(work=work, stop=stop, killed=killed):
                    while not (work / "restart.3").is_file() and not stop.is_set():
                        time.sleep(0.02)
                    if not stop.is_set():
                        _kill_liggghts_in(work)
                        killed.set()

                thread = threading.Thread(target=killer, daemon=True)
                thread.start()
                try:
                    run_liggghts(sc, work)
                except PeerError:
                    if not killed.is_set():
                        raise
                finally:
                    stop.set()
                    thread.join()
                if not killed.is_set():
                    raise PeerError("the resume check's first invocation ended before it was "
                                    "stopped")
            out[case] = run_liggghts(sc, work)
    finally:
        LIGGGHTS_SEGMENT_STEPS = saved
    a, b = out["straight"], out["resumed"]
    same = {k: bool(np.array_equal(np.asarray(a[k]), np.asarray(b[k])))
            for k in ("time", "force", "final_positions")}
    return {"identical": all(same.values()), "fields": same,
            "invocations": [a["invocations"], b["invocations"]], "records": len(a["time"])}


# ---------------------------------------------------------------------------------------------
# what the runs give


def window_statistics(sc: dict, time_s, force) -> dict:
    """F_n, F_t, F_z over the window as diffdem's own runs summarise them
    (:func:`diffdem.observables.window_summary`: mean, std raw and low-pass, block-averaged
    SE, the halves' check; None if speed-only)."""
    from diffdem.observables import named, window_summary
    from diffdem.scenes import bowl

    fn, ft, fz = bowl.workpiece_forces(time_s, force, sc["omega"], sc["rod_start_s"])
    lo, hi = sc["window_s"]
    win = (time_s >= lo) & (time_s <= hi)
    out = {"window_s": None if sc["speed_only"] else [lo, hi], "window_records": int(win.sum())}
    rate = 1.0 / (sc["record_every"] * sc["dt"])
    for name, series in (("F_n", fn), ("F_t", ft), ("F_z", fz)):
        if sc["speed_only"]:
            out.update({f"{name}_{k}": None for k in ("mean_N", "std_N", "sem_N")})
            continue
        out.update(named(window_summary(time_s, series, (lo, hi), rate,
                                        sc["cfg"]["run"]["lowpass_hz"]), name, "N"))
    settled = time_s <= sc["rod_start_s"]
    if settled.any():  # the rod at rest: a check of signs (F_z > 0 from the bed below its cap)
        tail = settled & (time_s >= 0.8 * sc["rod_start_s"])
        out["F_lab_last_settle_N"] = force[tail].mean(axis=0).tolist() if tail.any() else None
    return out


def summarise(code: str, sc: dict, raw: dict) -> dict:
    from diffdem.scenes import bowl

    n = len(sc["r"])
    if raw["steps_done"] != sc["steps"]:
        raise PeerError(f"{code} ran {raw['steps_done']} steps, {sc['steps']} were asked for")
    run_s = raw["settle_s"] + raw["drag_s"]
    out = {"code": code, "version": raw["version"], "command": raw["command"],
           "particles": n, "dt_s": sc["dt"], "steps": sc["steps"],
           "settle_steps": sc["settle_steps"], "drag_steps": sc["drag_steps"],
           "stiffness_scale": sc["stiffness_scale"], "revolutions": sc["revolutions"],
           "rod_speed_m_s": sc["cfg"]["rod"]["speed"],
           "speed_only": sc["speed_only"], "threads": 1, "wall_s": raw["wall_s"],
           # MPI processes of each invocation (LIGGGHTS --procs); other than [1]: not one
           # thread's speed
           "processes": raw.get("processes", [1]),
           "invocations": raw.get("invocations", 1),
           "run_s": run_s, "settle_s": raw["settle_s"], "drag_s": raw["drag_s"],
           "particle_steps_per_s": n * sc["steps"] / run_s,
           "particle_steps_per_s_settle": (n * sc["settle_steps"] / raw["settle_s"]
                                           if sc["settle_steps"] else None),
           "particle_steps_per_s_drag": (n * sc["drag_steps"] / raw["drag_s"]
                                         if sc["drag_steps"] else None),
           "particle_steps_per_s_whole_process": n * sc["steps"] / raw["wall_s"],
           # LIGGGHTS: the share of its loops spent in the pair style (sphere-sphere contacts)
           "pair_share_settle": (raw["pair_s"][0] / raw["settle_s"]
                                 if raw.get("pair_s") and raw["settle_s"] else None),
           "pair_share_drag": (raw["pair_s"][1] / raw["drag_s"]
                               if raw.get("pair_s") and raw["drag_s"] else None),
           # the machine is shared: other work on it slows the peers down
           "load_average_1min_at_end": os.getloadavg()[0],
           "record_interval_s": sc["record_every"] * sc["dt"], "record": raw["record"],
           "records": len(raw["time"])}
    if "record_hook_s" in raw:  # Yade records through Python after every step
        out["record_hook_s"] = raw["record_hook_s"]
        out["particle_steps_per_s_without_hook"] = (n * sc["steps"]
                                                    / (run_s - raw["record_hook_s"]))
        out["rod_facet_contacts_per_sphere"] = raw["rod_facet_contacts_per_sphere"]
    out.update(window_statistics(sc, raw["time"], raw["force"]))
    x = np.asarray(raw["final_positions"], dtype=float).reshape(-1, 3)
    out.update(bowl.census(sc["cfg"], x, np.asarray(raw["final_radii"], dtype=float)))
    out["deleted_by_code"] = n - len(x)  # LIGGGHTS drops spheres that leave its box
    return out


def write_markdown(results: dict, path: Path):
    from diffdem.scenes import bowl

    lines = ["# Peers on the bowl scene, one CPU thread (written by benchmarks/peers/run.py; "
             "do not edit)", ""]
    for name, c in results["runs"].items():
        p = c["provenance"]
        lines.append(f"- {name}: {c['version']}; `{c['command']}` via `{p['command']}`, "
                     f"{p['utc']}, {p['machine']['cpu']}, {p['machine']['cpu_count']} CPUs")
    lines += ["", f"Measured (Uhlmann et al. 2015): F_n = {bowl.MEASURED_F_N[0]} N ± "
              f"{bowl.MEASURED_F_N[1]} N (std); the paper's Yade model: "
              f"{bowl.PAPER_DEM_F_N[0]} N ± {bowl.PAPER_DEM_F_N[1]} N.", ""]
    diffdem = HERE.parent.parent / "calibration" / "bowl" / "results.json"
    if diffdem.is_file():
        ours = {(c.get("rod_speed_m_s"), c["stiffness_scale"]) for c in results["runs"].values()}
        for case, d in json.loads(diffdem.read_text()).get("cases", {}).items():
            if (d.get("rod_speed_m_s"), d.get("stiffness_scale")) not in ours:
                continue
            lines.append(f"diffdem, {case} (calibration/bowl/results.json, analytic walls): "
                         f"F_n = {d['F_n_mean_N']:.3f} ± {d['F_n_sem_N']:.3f} N (SE), "
                         f"{d['particle_steps_per_s']:.3g} particle-steps/s.")
        lines.append("")
    lines += ["| run | steps | dt [s] | F_n mean [N] | SE (block) | std [N] | F_t [N] | F_z [N] "
              "| bed [mm] | out of bowl | p-steps/s | settle / drag p-steps/s | run / process "
              "wall [s] | load at end |", "|" + "---|" * 14]

    def num(v, f):
        return "–" if v is None else format(v, f)

    for name, c in results["runs"].items():
        lines.append(
            f"| {name} | {c['steps']} | {c['dt_s']:.4g} | {num(c['F_n_mean_N'], '.3f')} "
            f"| {num(c['F_n_sem_N'], '.3f')} | {num(c['F_n_std_N'], '.2f')} "
            f"| {num(c['F_t_mean_N'], '.3f')} | {num(c['F_z_mean_N'], '.3f')} "
            f"| {1e3 * c['bed_height_m']:.1f} | {c['out_of_bowl'] + c['under_floor']} "
            f"| {c['particle_steps_per_s']:.3g} | {num(c['particle_steps_per_s_settle'], '.3g')}"
            f" / {num(c['particle_steps_per_s_drag'], '.3g')} "
            f"| {c['run_s']:.1f} / {c['wall_s']:.1f} "
            f"| {num(c.get('load_average_1min_at_end'), '.2f')} |")
    lines += ["", "F_n = F · (-sin θ, cos θ, 0), θ = ω (t - rod start), over 0.25-1.25 revolutions "
              "after the start; each force record is the mean over its 1e-4 s interval. "
              "Particle-steps/s = 1422 × steps / seconds of the code's own loops (settle and "
              "drag timed apart); the process wall time adds start-up and input reading. The "
              "machine is shared: the 1-minute load average at the end of a run (2 CPUs) "
              "says how much other work competed with the peer's one thread.",
              ""]
    for name, c in results["runs"].items():
        if c.get("rod_facet_contacts_per_sphere") is not None:
            lines.append(f"- {name}: each sphere touching the rod had on average "
                         f"{c['rod_facet_contacts_per_sphere']:.2f} facet contacts with it "
                         "(Yade counts every touched facet).")
        if c.get("pair_share_drag") is not None:
            lines.append(f"- {name}: LIGGGHTS spent {100 * c['pair_share_settle']:.0f} % "
                         f"(settle) and {100 * c['pair_share_drag']:.0f} % (drag) of its loops "
                         "in the sphere-sphere pair style; the rest in its fixes (the mesh "
                         "walls and their contacts, the rod's force, the integration).")
        if max(c.get("processes", [1])) > 1:
            lines.append(f"- {name}: its invocations ran with {c['processes']} MPI processes "
                         "(--procs), so its particle-steps/s are not one thread's.")
        if c.get("record_hook_s") is not None:
            lines.append(f"- {name}: the Python hook that sums the rod force after every step "
                         f"took {c['record_hook_s']:.1f} s of the {c['run_s']:.1f} s; without "
                         f"it {c['particle_steps_per_s_without_hook']:.3g} particle-steps/s.")
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--codes", nargs="+", choices=CODES, default=list(CODES))
    ap.add_argument("--revolutions", type=float, default=1.25)
    ap.add_argument("--stiffness-scale", type=float, default=0.01)
    ap.add_argument("--rod-speed", type=float, default=None,
                    help="speed of the rod's axis, m/s (default: the scene's 0.5)")
    ap.add_argument("--checkpoint-every", type=int, default=100_000,
                    help="Yade saves its scene every this many steps; run again, it goes on "
                         "from there (default 100000)")
    ap.add_argument("--procs", type=int, default=1,
                    help="LIGGGHTS: MPI processes of this invocation (default 1; its speed is "
                         "then not one thread's)")
    ap.add_argument("--check-resume", action="store_true",
                    help="only check that a LIGGGHTS run stopped and resumed gives the records "
                         "of one done in one go, bit for bit (a short scene, ~1 min); exit 1 "
                         "if not")
    ap.add_argument("--steps", type=int, default=None,
                    help="run only this many steps in all (speed only: no window statistics)")
    args = ap.parse_args(argv)
    if args.steps is not None and args.steps < 1:
        ap.error("--steps must be positive")
    if args.procs < 1:
        ap.error("--procs must be positive")
    if args.checkpoint_every < 1:
        ap.error("--checkpoint-every must be positive")

    from diffdem.provenance import provenance

    if args.check_resume:
        try:
            res = check_resume(RUNS / "liggghts" / "check_resume")
        except PeerError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        print(json.dumps(res))
        print("LIGGGHTS resume: " + ("identical, bit for bit" if res["identical"] else
                                     "DIFFERS from the run done in one invocation"))
        return 0 if res["identical"] else 1
    runners = {"yade": run_yade,
               "liggghts": lambda sc, work: run_liggghts(sc, work, args.procs)}
    try:
        for code in args.codes:  # fail before any long run if one is missing
            require(code)
        sc = scene(args.stiffness_scale, args.revolutions, args.steps, args.rod_speed)
        sc["checkpoint_every"] = args.checkpoint_every
        speed = sc["cfg"]["rod"]["speed"]
        label = (f"s{args.stiffness_scale:g}_" + ("" if speed == 0.5 else f"v{speed:g}_")
                 + (f"steps{args.steps}" if args.steps else f"rev{args.revolutions:g}"))
        RESULTS.mkdir(exist_ok=True)
        out_json = RESULTS / "peers_cpu.json"
        for code in args.codes:
            work = RUNS / code / label  # runs of different cases may go on side by side
            work.mkdir(parents=True, exist_ok=True)
            print(f"{code}: {sc['steps']} steps of {sc['dt']:.4g} s (settle "
                  f"{sc['settle_steps']}, drag {sc['drag_steps']}) in {work}", flush=True)
            summary = summarise(code, sc, runners[code](sc, work))
            summary["provenance"] = provenance(argv if argv is not None else sys.argv)
            # read now, not at the start: another invocation may have added runs meanwhile
            results = (json.loads(out_json.read_text()) if out_json.is_file()
                       else {"runs": {}})
            results["runs"][f"{code}_{label}"] = summary
            results["provenance"] = summary["provenance"]  # of the last invocation
            out_json.write_text(json.dumps(results, indent=2))
            write_markdown(results, RESULTS / "peers_cpu.md")
            fn = summary["F_n_mean_N"]
            print(f"{code}: {summary['particle_steps_per_s']:.3g} particle-steps/s"
                  + ("" if fn is None else f", F_n = {fn:.3f} +/- {summary['F_n_sem_N']:.3f} N"),
                  flush=True)
    except PeerError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
