"""Bowl forward speed: particle-steps/s on the paper's bowl, and what each engine choice costs.

The scene is `diffdem bowl`'s default (1422 spheres, stiffness x0.01, dt = 0.25 r_min
sqrt(rho/(sE)) = 1.47 us, settle 0.25 s, then 1.25 revolutions of the rod: 436 400 steps).

1. ``whole``: the whole scene through the command's own library path (chunks, overflow checks,
   tunnelling census), float64: wall time, particle-steps/s for the settle and the drag apart,
   and the window-mean F_n with its block-averaged standard error (the physics must not move
   while the speed does).
2. ``variants``: from the state at the end of that run (the dragged bed, rod turning), each
   engine choice timed over ``--steps`` steps, best of ``--repeats`` interleaved calls (this
   machine is shared: ratios come from one run, interleaved, never from two runs):
   the engine as shipped; compiled with XLA's default CPU fusions (YNNPACK); analytic walls
   evaluated against every sphere instead of listed; the dashpots at the half-step velocity;
   the contact law on every listed pair instead of the touching ones only; float32 (a
   subprocess, DIFFDEM_PRECISION=float32). Each starts from the lists refit to 1.15x their
   counts, as the command runs its drag.
   With ``--float32`` the whole scene runs again in float32: its speed and its F_n beside
   float64's (the accuracy cost, as far as the statistics resolve it).
   Each whole run records its compile time apart (tracing, lowering, compiling: every list size
   it grows through is a program of its own), and its rate without it. With ``--warm`` the
   whole scene runs a second time in a new process that reads the programs the first run left
   in a persistent compilation cache, as a user's second `diffdem bowl` of the scene does.
3. ``peers`` (``--peers``): the same whole scene, same dt, in LIGGGHTS and Yade
   (benchmarks/peers/run.py, one thread each), right after diffdem's run in the same
   invocation. (A speed-only run of a few thousand steps from the loose start says little: the
   spheres are still falling, with few contacts.)

Writes benchmarks/results/bowl_speed_<platform>.json (and .md), with the machine, versions and
command, after every phase (``"complete": false`` until the last).

    python benchmarks/bowl_speed.py                 # ~10 min on 2 CPU cores
    python benchmarks/bowl_speed.py --peers         # and the peers (~15 min more)
    python benchmarks/bowl_speed.py --float32       # and the whole scene in float32 (~5 min)
    python benchmarks/bowl_speed.py --warm          # and again, compiled programs cached
    python benchmarks/bowl_speed.py --warm --peers --rounds 3  # cached run and peers alternating
    python benchmarks/bowl_speed.py --settle-time 0.02 --revolutions 0.05 --steps 500  # quick
"""

from __future__ import annotations

import argparse
import atexit
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from harness import child_json, float32_env

HERE = Path(__file__).resolve().parent
#: the state at the end of the whole run, where the variants start (ignored by git)
STATE = HERE / "results" / "bowl_speed_state.npz"


def _setup(state_npz, list_walls=True, model_kw=None, every_pair=False, factor=1.15):
    """The engine at a saved state of the bowl, its lists refit to ``factor`` times their
    counts (1.15 as `diffdem bowl` does after settling): (params, run, state, model).
    ``every_pair``: the contact law on every listed pair instead of the touching ones only."""
    import numpy as np

    from diffdem import engine
    from diffdem.config import load_bowl_config
    from diffdem.integrate import Model
    from diffdem.scenes import bowl

    d = np.load(state_npz)
    cfg = load_bowl_config(None, {("run", "stiffness_scale"): float(d["stiffness_scale"])})
    x, r = d["position"], d["radius"]
    params, wall_material, _, _ = bowl.build(cfg, x, r)
    model = Model(dt=float(d["dt"]), **(model_kw or {}))
    sim = engine.setup(x, params, np.zeros(len(r), int), list(wall_material), model,
                       velocity=d["velocity"], spin=d["spin"], domain=bowl.domain(cfg, r),
                       list_walls=list_walls, time=float(d["time"]), overlap_tolerance=0.5)
    sim = engine.refit(sim, params, factor)
    if every_pair:
        sim = replace(sim, spec=replace(sim.spec, lists=replace(sim.spec.lists,
                                                                contact_capacity=0)))
    return params, sim, sim.state, model


def _timer(state_npz, steps, list_walls=True, model_kw=None, options=None, every_pair=False):
    """A function that runs ``steps`` steps from the saved state and returns the seconds, the
    number of spheres and steps, and the refit factor the lists needed: 1.15 as `diffdem bowl`
    refits, times 1.15 again while the untimed first run overflowed them (the touching pairs
    of a stirred bed fluctuate by ~10 %; the command would grow the lists and redo)."""
    import jax

    from diffdem import compilation, engine

    records = max(1, steps // 100)
    opts = compilation.xla_options() if options is None else options
    factor = 1.15
    while True:
        params, sim, state, model = _setup(state_npz, list_walls, model_kw, every_pair, factor)
        run = jax.jit(lambda s, n, sim=sim, params=params: engine.rollout(
            replace(sim, state=s, nbrs=n), params, records, steps // records, False, False)[0],
            compiler_options=opts or None)
        first = run(state, sim.nbrs)  # compiles
        jax.block_until_ready(first.state.position)
        if not engine.overflowed(first):
            break
        if factor > 2.0:
            raise RuntimeError("the lists overflowed even at twice their counts")
        factor *= 1.15

    def timed():
        t0 = time.perf_counter()
        end = run(state, sim.nbrs)
        jax.block_until_ready(end.state.position)
        if engine.overflowed(end):
            raise RuntimeError("the lists overflowed during a timed run")
        return time.perf_counter() - t0

    return timed, len(params.radius), steps // records * records, factor


def variants(state_npz, steps, repeats, log):
    timers = {
        "engine (as shipped)": {},
        "XLA default CPU fusions (YNNPACK)": {"options": {}},
        "analytic walls against every sphere": {"list_walls": False},
        "dashpots at the half-step velocity": {"model_kw": {"damping_velocity": "half-step"}},
        "contact law on every listed pair": {"every_pair": True},
    }
    from diffdem import compilation

    if not compilation.xla_options():  # a GPU, or an XLA without the option: no variant
        timers.pop("XLA default CPU fusions (YNNPACK)")
    made = {k: _timer(state_npz, steps, **kw) for k, kw in timers.items()}
    best = dict.fromkeys(made, math.inf)
    for _ in range(repeats):
        for k, (timed, *_) in made.items():
            best[k] = min(best[k], timed())
    out = {}
    for k, (_, n, s, factor) in made.items():
        out[k] = {"seconds": best[k], "steps": s, "particle_steps_per_s": n * s / best[k],
                  "refit_factor": factor}
        log(f"  {k}: {n * s / best[k]:.3g} particle-steps/s")
    cmd = [sys.executable, __file__, "--float32-child", str(state_npz), "--steps", str(steps),
           "--repeats", str(repeats)]
    out["float32"] = child_json(cmd, env=float32_env(), soft=True)
    if "error" not in out["float32"]:
        log(f"  float32: {out['float32']['particle_steps_per_s']:.3g} particle-steps/s")
    base = out["engine (as shipped)"]["particle_steps_per_s"]
    for v in out.values():
        if "particle_steps_per_s" in v:
            v["relative_to_engine"] = v["particle_steps_per_s"] / base
    return out


def _rate(particle_steps, seconds):
    """particle-steps/s, or None where a phase fell inside one chunk (too short to time)."""
    return particle_steps / seconds if seconds > 0 and particle_steps > 0 else None


def _g(x) -> str:
    return "–" if x is None else f"{x:.3g}"


def whole(args, log, save_state=True):
    """The whole scene, as `diffdem bowl` runs it; saves the final state for the variants."""
    import numpy as np

    from diffdem import driver
    from diffdem.compilation import compile_clock, enable_persistent_cache
    from diffdem.config import load_bowl_config
    from diffdem.observables import summarise
    from diffdem.scenes import bowl

    if args.cache_dir:  # a persistent compilation cache (empty for the cold run)
        enable_persistent_cache(args.cache_dir)
    over = {("run", "stiffness_scale"): args.stiffness_scale,
            ("run", "revolutions"): args.revolutions, ("run", "window_end"): args.revolutions,
            ("run", "window_start"): min(0.25, args.revolutions / 4)}
    if args.settle_time is not None:
        over[("run", "settle_time")] = args.settle_time
    cfg = load_bowl_config(None, over)
    settle = cfg["run"]["settle_time"]
    marks = []

    def progress(p):
        marks.append((p.sim_time, p.steps_done, p.wall_seconds))

    t0, compiling = time.perf_counter(), compile_clock()
    scene = bowl.scene(cfg)
    res = driver.run(scene, progress=progress)
    wall = time.perf_counter() - t0
    compile_s = compiling()
    n = len(res["r"])
    # settle and drag apart, from the chunk marks nearest the end of the settle
    k = min(range(len(marks)), key=lambda i: abs(marks[i][0] - settle))
    _, s_steps, s_wall = marks[k]
    # the first chunk holds the compilation: its time is reported apart
    first = marks[0]
    summary = summarise(scene, res)
    summary.pop("series")
    state = res["state"]
    # the end state beside the results (the default, STATE, is where profile_bowl_step looks)
    npz = Path(args.out_dir) / STATE.name if save_state else None
    if save_state:
        np.savez(npz, position=np.asarray(state.position), velocity=np.asarray(state.velocity),
                 spin=np.asarray(state.spin), time=float(state.time), radius=res["r"],
                 dt=res["dt"], stiffness_scale=args.stiffness_scale)
    out = {"particles": n, "steps": res["steps"], "dt_s": res["dt"], "wall_time_s": wall,
           "particle_steps_per_s": n * res["steps"] / wall,
           "compile_s": compile_s,
           "particle_steps_per_s_excluding_compile": n * res["steps"] / (wall - compile_s),
           "first_chunk_s (compile + run)": first[2],
           "settle_particle_steps_per_s": _rate(n * (s_steps - first[1]), s_wall - first[2]),
           "drag_particle_steps_per_s": _rate(n * (res["steps"] - s_steps), wall - s_wall),
           "F_n_mean_N": summary["F_n_mean_N"], "F_n_sem_N": summary["F_n_sem_N"],
           "window_s": summary["window_s"], "in_bowl": summary["in_bowl"],
           # each enlargement or refit compiles the step again (~15 s on a CPU core)
           "list_enlargements": res["list_enlargements"], "list_builds": res["list_builds"],
           "capacities_at_end": {k: getattr(res["run"].spec.lists, k) for k in (
               "cell_capacity", "pair_capacity", "facet_capacity", "contact_capacity")},
           "revolutions": args.revolutions, "stiffness_scale": args.stiffness_scale,
           "cores_available": len(os.sched_getaffinity(0))}
    log(f"whole scene: {res['steps']} steps in {wall:.0f} s ({compile_s:.0f} s compiling) = "
        f"{out['particle_steps_per_s']:.3g} particle-steps/s; F_n = {out['F_n_mean_N']:.3f} "
        f"+/- {out['F_n_sem_N']:.3f} N")
    return out, npz


def peers(args, log):
    """The whole scene in LIGGGHTS and Yade (benchmarks/peers/run.py, one thread each), right
    after diffdem's run in this invocation; their entries of peers_cpu.json, summarised."""
    cmd = [sys.executable, str(HERE / "peers" / "run.py"), "--codes", *args.peer_codes,
           "--revolutions", str(args.revolutions), "--stiffness-scale", str(args.stiffness_scale)]
    log(f"peers: {' '.join(cmd)}")
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        log(f"  peers failed: {done.stderr.strip()[-300:]}")
        return {"error": done.stderr.strip()[-300:], "command": " ".join(cmd)}
    runs = json.loads((HERE / "results" / "peers_cpu.json").read_text())["runs"]
    out = {"command": " ".join(cmd), "codes": {}}
    for code in args.peer_codes:
        c = runs[f"{code}_s{args.stiffness_scale:g}_rev{args.revolutions:g}"]
        out["codes"][code] = {k: c.get(k) for k in (
            "version", "particle_steps_per_s", "particle_steps_per_s_settle",
            "particle_steps_per_s_drag", "run_s", "F_n_mean_N", "F_n_sem_N", "threads",
            "pair_share_settle", "pair_share_drag")}
        log(f"  {code}: {c['particle_steps_per_s']:.3g} particle-steps/s, F_n = "
            f"{c['F_n_mean_N']:.3f} +/- {c['F_n_sem_N']:.3f} N")
    return out


def round_summary(warm: dict, peer: dict) -> dict:
    """One round of the alternation: diffdem's cached whole run and each peer's, and their
    ratios (whole scene, settle, drag) within the round."""
    keys = {"whole": ("particle_steps_per_s", "particle_steps_per_s"),
            "settle": ("settle_particle_steps_per_s", "particle_steps_per_s_settle"),
            "drag": ("drag_particle_steps_per_s", "particle_steps_per_s_drag")}
    out = {"diffdem": {k: warm.get(a) for k, (a, _) in keys.items()}, "codes": {}}
    for code, c in peer.get("codes", {}).items():
        out["codes"][code] = {k: c.get(b) for k, (_, b) in keys.items()}
        out["codes"][code]["ratio"] = {
            k: (out["diffdem"][k] / c[b] if out["diffdem"][k] and c.get(b) else None)
            for k, (_, b) in keys.items()}
    return out


def _rounds_lines(rounds) -> list:
    codes = sorted({c for r in rounds for c in r["codes"]})
    lines = [f"{len(rounds)} rounds, alternating: diffdem's whole scene with its programs "
             "cached, then each peer, again and again (the machine's speed drifts over minutes, "
             "so each ratio is taken within its round; the first round is the runs above, with "
             "the variants between them):", "",
             "| round | diffdem (cached) | " + " | ".join(
                 f"{c} | diffdem / {c}: whole, settle, drag" for c in codes) + " |",
             "|---|---|" + "---|---|" * len(codes)]
    for k, r in enumerate(rounds, 1):
        cells = [f"{k}", _g(r["diffdem"]["whole"])]
        for c in codes:
            cr = r["codes"].get(c, {})
            rat = cr.get("ratio", {})
            cells += [_g(cr.get("whole")), ", ".join(
                "–" if rat.get(x) is None else f"{rat[x]:.2f}" for x in ("whole", "settle",
                                                                          "drag"))]
        lines.append("| " + " | ".join(cells) + " |")
    for c in codes:
        got = {x: [r["codes"][c]["ratio"][x] for r in rounds
                   if c in r["codes"] and r["codes"][c]["ratio"].get(x) is not None]
               for x in ("whole", "settle", "drag")}
        if got["whole"]:
            med = {x: (f"{statistics.median(v):.2f}" if v else "–") for x, v in got.items()}
            lines += ["", f"Median over the rounds, diffdem (cached) / {c}: whole scene "
                      f"{med['whole']}, settle {med['settle']}, drag {med['drag']}."]
    return lines + [""]


def write(path: Path, doc: dict):
    path.write_text(json.dumps(doc, indent=2))
    lines = [f"# Bowl speed ({doc['provenance']['machine']['platform']}, written by "
             "benchmarks/bowl_speed.py; do not edit)", "",
             f"`{doc['provenance']['command']}`, {doc['provenance']['utc']}, "
             f"{doc['provenance']['machine']['cpu']}, {doc['provenance']['machine']['cpu_count']} "
             f"CPUs, jax {doc['provenance']['versions']['jax']}, device {doc.get('device')}",
             ""]
    w = doc.get("whole")
    if w:
        lines += [f"Whole scene ({w['particles']} spheres, {w['steps']} steps, dt {w['dt_s']:.4g} "
                  f"s): {w['wall_time_s']:.0f} s, **{w['particle_steps_per_s']:.3g} "
                  f"particle-steps/s** (settle {_g(w['settle_particle_steps_per_s'])}, drag "
                  f"{_g(w['drag_particle_steps_per_s'])}); F_n = {w['F_n_mean_N']:.3f} ± "
                  f"{w['F_n_sem_N']:.3f} N (standard error)."]
        if "compile_s" in w:
            lines += [f"Of the {w['wall_time_s']:.0f} s, {w['compile_s']:.0f} s went to "
                      f"compiling ({w['list_enlargements']} list enlargements, each a new "
                      f"program): without it {w['particle_steps_per_s_excluding_compile']:.3g} "
                      "particle-steps/s."]
        lines.append("")
    warm = doc.get("whole_warm")
    if warm and w and "wall_time_s" in warm:
        lines += [f"The whole scene again, in a new process reading the compiled programs from "
                  f"the first run's persistent cache: {warm['wall_time_s']:.0f} s "
                  f"({warm['compile_s']:.0f} s compiling), **{warm['particle_steps_per_s']:.3g} "
                  f"particle-steps/s**; F_n = {warm['F_n_mean_N']:.3f} ± "
                  f"{warm['F_n_sem_N']:.3f} N.", ""]
    f32 = doc.get("whole_float32")
    if f32 and w and "F_n_mean_N" in f32:
        diff = f32["F_n_mean_N"] - w["F_n_mean_N"]
        err = math.hypot(f32["F_n_sem_N"], w["F_n_sem_N"])
        lines += [f"The whole scene in float32: {f32['wall_time_s']:.0f} s, "
                  f"{f32['particle_steps_per_s']:.3g} particle-steps/s "
                  f"({f32['particle_steps_per_s'] / w['particle_steps_per_s']:.2f}x float64); "
                  f"F_n = {f32['F_n_mean_N']:.3f} ± {f32['F_n_sem_N']:.3f} N, float32 - float64 "
                  f"= {diff:.3f} ± {err:.3f} N (combined standard error; the flow is chaotic, so "
                  "only a difference beyond it would be a cost of float32).", ""]
    if doc.get("variants"):
        lines += ["From the saved drag state, each variant's lists refit as the command refits "
                  "them (1.15x the counts; more where its first, untimed run overflowed them):",
                  "", "| variant | particle-steps/s | relative | lists refit to |",
                  "|---|---|---|---|"]
        for k, v in doc["variants"].items():
            if "particle_steps_per_s" in v:
                lines.append(f"| {k} | {v['particle_steps_per_s']:.3g} | "
                             f"{v['relative_to_engine']:.2f} | "
                             f"{v.get('refit_factor', 1.15):.3g}x |")
        lines.append("")
    p = doc.get("peers")
    if p and "codes" in p and w:
        cores = w.get("cores_available")
        where = (f"on the {cores} core(s) the process was given" if cores else
                 "on the cores the process was given")
        when = ("one after another in this invocation" if
                w.get("provenance", {}).get("utc") in (None, doc["provenance"]["utc"]) else
                f"diffdem's runs from the invocation of {w['provenance']['utc']}, the peers' "
                "from this one")
        rows = [("diffdem", w)]
        if warm and "wall_time_s" in warm:
            rows.append(("diffdem, compiled programs cached", warm))
        lines += [f"The whole scene, same dt, {when} (diffdem: float64, XLA's threads {where}; "
                  "the peers one thread each, their own facet walls, see "
                  "benchmarks/results/peers_cpu.md):", "",
                  "| code | particle-steps/s | settle / drag | F_n [N] | diffdem / code |",
                  "|---|---|---|---|---|"]
        for name, r in rows:
            lines.append(f"| {name} | {r['particle_steps_per_s']:.3g} | "
                         f"{_g(r['settle_particle_steps_per_s'])} / "
                         f"{_g(r['drag_particle_steps_per_s'])} | {r['F_n_mean_N']:.3f} ± "
                         f"{r['F_n_sem_N']:.3f} | |")
        for code, c in p["codes"].items():
            ratios = " / ".join(f"{r['particle_steps_per_s'] / c['particle_steps_per_s']:.2f}"
                                for _, r in rows)
            lines.append(f"| {code} | {c['particle_steps_per_s']:.3g} | "
                         f"{c['particle_steps_per_s_settle']:.3g} / "
                         f"{c['particle_steps_per_s_drag']:.3g} | {c['F_n_mean_N']:.3f} ± "
                         f"{c['F_n_sem_N']:.3f} | {ratios} |")
        lines.append("")
        for code, c in p["codes"].items():
            if c.get("pair_share_drag") is not None:
                lines.append(f"{code} spent {100 * c['pair_share_settle']:.0f} % (settle) and "
                             f"{100 * c['pair_share_drag']:.0f} % (drag) of its loops on the "
                             "sphere-sphere pairs, the rest on its fixes (mesh walls, the rod's "
                             "force, integration).")
                lines.append("")
    if doc.get("rounds"):
        lines += _rounds_lines(doc["rounds"])
    path.with_suffix(".md").write_text("\n".join(lines))


def _whole_child(args, extra=(), env=None):
    """The whole scene in a new process (``--whole-child``): its result, or {"error": ...}."""
    cmd = [sys.executable, __file__, "--whole-child", "--revolutions", str(args.revolutions),
           "--stiffness-scale", str(args.stiffness_scale), *extra]
    if args.settle_time is not None:
        cmd += ["--settle-time", str(args.settle_time)]
    return child_json(cmd, env=env, soft=True)


def whole_float32(args, log):
    """The whole scene again in float32 (a subprocess): its speed, and its F_n beside float64's.
    The flow is chaotic, so the two runs differ by their statistics at least; the difference
    with its combined standard error is what the accuracy cost can be said to be."""
    out = _whole_child(args, env=dict(os.environ, DIFFDEM_PRECISION="float32"))
    if "error" not in out:
        log(f"  float32 whole scene: {out['particle_steps_per_s']:.3g} particle-steps/s, F_n = "
            f"{out['F_n_mean_N']:.3f} +/- {out['F_n_sem_N']:.3f} N")
    return out


def whole_warm(args, log):
    """The whole scene again in a new process, reading the compiled programs the first run left
    in ``args.cache_dir``: what a second `diffdem bowl` of the same scene costs."""
    out = _whole_child(args, ("--cache-dir", args.cache_dir))
    if "error" not in out:
        log(f"  warm whole scene: {out['wall_time_s']:.0f} s ({out['compile_s']:.0f} s "
            f"compiling), {out['particle_steps_per_s']:.3g} particle-steps/s")
    return out


def float32_child(args):
    import jax.numpy as jnp

    timed, n, s, factor = _timer(args.float32_child, args.steps)
    best = min(timed() for _ in range(args.repeats))
    print(json.dumps({"seconds": best, "steps": s, "particle_steps_per_s": n * s / best,
                      "refit_factor": factor, "dtype": str(jnp.asarray(1.0).dtype)}))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--revolutions", type=float, default=1.25)
    ap.add_argument("--stiffness-scale", type=float, default=0.01)
    ap.add_argument("--settle-time", type=float, help="s (default: the scene's 0.25)")
    ap.add_argument("--steps", type=int, default=5000, help="steps per timed variant call")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--peers", action="store_true", help="also run LIGGGHTS and Yade")
    ap.add_argument("--peer-codes", nargs="+", default=["liggghts", "yade"])
    ap.add_argument("--rounds", type=int, default=1,
                    help="with --warm --peers: rounds of the cached run and the peers, "
                         "alternating (the ratios taken within each round)")
    ap.add_argument("--out-dir", default=str(HERE / "results"), help="where the results go")
    ap.add_argument("--reuse-whole", action="store_true",
                    help="keep the whole-scene run of the last invocation (and its end state)")
    ap.add_argument("--float32", action="store_true",
                    help="also run the whole scene in float32 (its speed and F_n)")
    ap.add_argument("--warm", action="store_true",
                    help="also run the whole scene again with its compiled programs cached")
    ap.add_argument("--whole-child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--cache-dir", help=argparse.SUPPRESS)
    ap.add_argument("--float32-child", metavar="STATE", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.rounds > 1 and not (args.warm and args.peers):
        ap.error("--rounds needs --warm and --peers (it alternates the cached run and the peers)")
    if args.float32_child:
        return float32_child(args)
    if args.whole_child:
        import jax.numpy as jnp

        import diffdem  # noqa: F401  (the precision DIFFDEM_PRECISION asks for)

        res, _ = whole(args, lambda m: None, save_state=False)
        res["dtype"] = str(jnp.asarray(1.0).dtype)
        print(json.dumps(res))
        return None

    import jax

    import diffdem  # noqa: F401  (float64)
    from diffdem.provenance import provenance

    out = Path(args.out_dir) / f"bowl_speed_{jax.default_backend()}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    dev = jax.devices()[0]
    doc = {"complete": False, "provenance": provenance(argv if argv is not None else sys.argv),
           "device": f"{dev.platform}: {getattr(dev, 'device_kind', '')}"}

    def log(msg):
        print(msg, flush=True)

    if args.reuse_whole:  # the whole run of the last invocation, with its own provenance,
        last = json.loads(out.read_text())  # and its peers' and float32 runs unless rerun
        doc["whole"], npz = last["whole"], out.parent / STATE.name
        doc["whole"].setdefault("provenance", last["provenance"])
        for phase in ("peers", "whole_float32", "whole_warm"):
            if phase in last:
                doc[phase] = last[phase]
                doc[phase].setdefault("provenance", last["provenance"])
    else:
        if args.warm:  # the cold run fills an empty cache for the warm one
            args.cache_dir = tempfile.mkdtemp(prefix="bowl_speed_cache_")
            # removed at exit: this process keeps writing the later phases' programs there
            atexit.register(shutil.rmtree, args.cache_dir, ignore_errors=True)
        doc["whole"], npz = whole(args, log)
        doc["whole"]["provenance"] = doc["provenance"]
    write(out, doc)
    if args.warm and args.cache_dir:
        doc["whole_warm"] = whole_warm(args, log)
        doc["whole_warm"]["provenance"] = doc["provenance"]
        write(out, doc)
    doc["variants"] = variants(npz, args.steps, args.repeats, log)
    write(out, doc)
    if args.float32:
        doc["whole_float32"] = whole_float32(args, log)
        doc["whole_float32"]["provenance"] = doc["provenance"]
        write(out, doc)
    if args.peers:
        doc["peers"] = peers(args, log)
        doc["peers"]["provenance"] = doc["provenance"]
    if args.peers and args.warm and args.cache_dir and args.rounds > 1:
        # the machine's speed drifts over minutes: more rounds of the cached run and the peers,
        # alternating, each ratio taken within its round (the first is the runs above)
        doc["rounds"] = [round_summary(doc["whole_warm"], doc["peers"])]
        write(out, doc)
        for _ in range(args.rounds - 1):
            warm, peer = whole_warm(args, log), peers(args, log)
            doc["rounds"].append(round_summary(warm, peer))
            write(out, doc)
    doc["complete"] = True
    write(out, doc)
    log(f"wrote {out}")


if __name__ == "__main__":
    main()
