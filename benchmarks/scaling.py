"""Scaling of the many-particle engine: particle-steps per second for a settling column.

N spheres (r = 3 mm +- 5 %, ceramic softened to E = 0.77 GPa, dt = 2 us) start on a loose
lattice in a square box (floor + four side planes, steel) and settle under gravity. For each N
the script times, after compilation:

* forward: a jitted chunk of ``--steps`` steps (cell list + Verlet list with rebuilds,
  all contacts, walls) -> particle-steps/s = N * steps / seconds;
* forward + gradient: d(mean height after ``--grad-steps`` steps)/d(E, e, mu) by reverse mode
  through the same chunk with checkpointed segments.

Runs that would exceed the time budget are shortened or skipped, and the results file says so.
The script runs unchanged on CPU or GPU (whatever jax.devices() gives) and writes
``benchmarks/results/scaling_<platform>.json``, ``.md`` and ``.png`` (particle-steps/s against N)
with the machine and the command; ``--report-only`` redraws the chart from the JSON.

    python benchmarks/scaling.py                      # N = 1e2 .. 1e5, ~10 min budget on CPU
    python benchmarks/scaling.py --budget 120 --sizes 100 1000
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import diffdem  # noqa: F401  (float64 unless DIFFDEM_PRECISION=float32)
from diffdem import compilation, engine
from diffdem import neighbors as nb
from diffdem.integrate import Model, Params
from diffdem.materials import Material
from diffdem.walls import Plane

R = 3e-3
#: the paper's ceramic and steel softened x0.01 (a larger time step)
SOFT = (Material(7.7e8, 0.19, 2656.0, name="ceramic"), Material(2.1e9, 0.3, 7610.0, name="steel"))


def column(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    side = max(2, int(np.ceil((n / 4) ** (1 / 3))))
    layers = int(np.ceil(n / side**2))
    g = np.stack(np.meshgrid(np.arange(side), np.arange(side), np.arange(layers),
                             indexing="ij"), -1).reshape(-1, 3)[:n]
    spacing = 2.3 * R
    x = (g + 0.5) * spacing + rng.uniform(-0.05, 0.05, (n, 3)) * R
    x[:, 2] += R
    width = side * spacing
    r = rng.uniform(0.95, 1.05, n) * R
    walls = (Plane.make(), Plane.make((0, 0, 0), (1, 0, 0)), Plane.make((width, 0, 0), (-1, 0, 0)),
             Plane.make((0, 0, 0), (0, 1, 0)), Plane.make((0, width, 0), (0, -1, 0)))
    params = Params.of(r, SOFT, [[0.86, 0.68], [0.68, 0.68]], [[0.34, 0.28], [0.28, 0.28]],
                       walls=walls)
    domain = ((0.0, 0.0, 0.0), (width, width, (layers + 2) * spacing))
    v = rng.normal(0, 0.01, (n, 3))
    return x, v, params, domain


def _block(tree):
    jax.tree_util.tree_map(lambda a: a.block_until_ready() if hasattr(a, "block_until_ready")
                           else a, tree)


def bench(n: int, steps: int, grad_steps: int, budget: float, log, repeats: int = 3) -> dict:
    # each timing the median of ``repeats``: one timing of a short run moves by tens of per
    # cent on a shared machine
    from harness import median_time

    out = {"N": n}
    t0 = time.perf_counter()
    x, v, params, domain = column(n)
    model = Model(dt=2e-6)
    sim = engine.setup(x, params, np.zeros(n, int), [1] * 5, model, velocity=v, domain=domain,
                       skin=0.3 * R)
    out["setup_s"] = time.perf_counter() - t0
    out["pair_capacity"] = sim.spec.lists.pair_capacity
    fwd = compilation.jit(engine.rollout, static_argnames=("n_records", "record_every",
                                                           "checkpoint"))

    def run(k, state, nbrs):
        end, rec = fwd(replace(sim, state=state, nbrs=nbrs), params, 1, k, checkpoint=False)
        _block((end, rec))
        return end.state, end.nbrs, rec

    # probe: compile + a short run to extrapolate
    t0 = time.perf_counter()
    probe = min(steps, 20)
    s, nbrs, _ = run(probe, sim.state, sim.nbrs)
    out["compile_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    s, nbrs, _ = run(probe, s, nbrs)
    per_step = (time.perf_counter() - t0) / probe
    k = steps
    if per_step * steps > budget:
        k = max(probe, int(budget / per_step))
        out["note"] = f"forward shortened to {k} steps (budget)"
    if k != probe:
        run(k, s, nbrs)  # compile for k
    # the same chunk, from the same start, each time
    dt_fwd, times = median_time(lambda: run(k, s, nbrs), repeats, warm=False)
    s2, n2, _ = run(k, s, nbrs)
    out.update(forward_steps=k, forward_s=dt_fwd, forward_times_s=times,
               forward_particle_steps_per_s=n * k / dt_fwd,
               overflow=bool(n2.overflow), rebuilds=int(n2.builds) - int(nbrs.builds))
    log(f"N={n}: forward {n * k / dt_fwd:.3g} particle-steps/s ({k} steps, {dt_fwd:.2f} s, "
        f"compile {out['compile_s']:.1f} s, {out['rebuilds']} rebuilds)")
    # one list build (cell list + Verlet list), timed alone: the runs above rarely rebuild
    t0 = time.perf_counter()
    _block(nb._jit_build(sim.spec.lists, s2.position, params.radius, params.walls, 0.0))
    out["build_compile_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    _block(nb._jit_build(sim.spec.lists, s2.position, params.radius, params.walls, 0.0))
    out["build_s"] = time.perf_counter() - t0
    log(f"N={n}: one list build {out['build_s']:.3g} s ({out['build_s'] / per_step:.1f} steps)")
    # forward + gradient
    est = per_step * grad_steps * 4
    if est > budget:
        out["gradient"] = f"skipped: estimated {est:.0f} s > budget {budget:.0f} s"
        log(f"N={n}: gradient {out['gradient']}")
        return out
    seg = max(1, int(np.sqrt(grad_steps)))
    recs = max(1, grad_steps // seg)

    def loss(young, e, mu):
        p = replace(params, youngs_modulus=params.youngs_modulus.at[0].set(young),
                    restitution=params.restitution.at[0, 0].set(e),
                    friction=params.friction.at[0, 0].set(mu))
        end, _ = engine.rollout(replace(sim, state=s, nbrs=nbrs), p, recs, seg,
                                checkpoint=True)
        return jnp.mean(end.state.position[:, 2])

    g = compilation.jit(jax.value_and_grad(loss, argnums=(0, 1, 2)))
    a = (7.7e8, 0.86, 0.34)
    t0 = time.perf_counter()
    _block(g(*a))
    out["grad_compile_s"] = time.perf_counter() - t0
    dt_g, times = median_time(lambda: _block(g(*a)), repeats, warm=False)
    val, grads = g(*a)
    out.update(gradient_steps=recs * seg, gradient_s=dt_g, gradient_times_s=times,
               gradient_particle_steps_per_s=n * recs * seg / dt_g,
               gradient_finite=bool(all(np.isfinite(float(q)) for q in grads)))
    log(f"N={n}: forward+gradient {n * recs * seg / dt_g:.3g} particle-steps/s "
        f"({recs * seg} steps, {dt_g:.2f} s)")
    return out


def plot(info: dict, path: Path) -> None:
    """Particle-steps/s against N, forward and forward+gradient (the chart of the results)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in info["results"] if r.get("forward_particle_steps_per_s")]
    fig, ax = plt.subplots(figsize=(5.5, 4))
    ax.loglog([r["N"] for r in rows], [r["forward_particle_steps_per_s"] for r in rows], "o-",
              label="forward")
    grad = [r for r in rows if r.get("gradient_particle_steps_per_s")]
    ax.loglog([r["N"] for r in grad], [r["gradient_particle_steps_per_s"] for r in grad],
              "s-", label="forward + reverse-mode gradient (checkpointed)")
    ax.set_xlabel("particles N")
    ax.set_ylabel("particle-steps per second")
    ax.set_title(f"settling column, {info['device']}, {info['precision']}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 10000, 100000])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--grad-steps", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3,
                    help="timings of each run, the median reported (default 3)")
    ap.add_argument("--budget", type=float, default=None,
                    help="seconds allowed per timed run (default 60 on CPU, 300 otherwise)")
    ap.add_argument("--total", type=float, default=None,
                    help="stop starting new sizes after this many seconds (default 540 on CPU)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    ap.add_argument("--report-only", action="store_true",
                    help="redraw scaling_<platform>.png from the JSON a run wrote")
    args = ap.parse_args(argv)
    dev = jax.devices()[0]
    if args.report_only:
        stem = Path(args.out) / f"scaling_{dev.platform}"
        plot(json.loads(stem.with_suffix(".json").read_text()), stem.with_suffix(".png"))
        print(f"wrote {stem}.png")
        return
    cpu = dev.platform == "cpu"
    budget = args.budget if args.budget is not None else (60.0 if cpu else 300.0)
    total = args.total if args.total is not None else (540.0 if cpu else 1e9)
    lines = []

    def log(msg):
        print(msg, flush=True)
        lines.append(msg)

    info = {"command": " ".join([Path(sys.executable).name] + sys.argv),
            "device": f"{dev.platform}: {getattr(dev, 'device_kind', '')}",
            "host": platform.node(), "cpu_count": os.cpu_count(),
            "processor": platform.processor() or platform.machine(),
            "jax": jax.__version__, "precision": diffdem.PRECISION,
            "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
            "budget_s": budget, "steps": args.steps, "grad_steps": args.grad_steps,
            "repeats": args.repeats}
    log(f"device {info['device']}, {info['cpu_count']} cpus, jax {info['jax']}, "
        f"{info['precision']}")
    results, skipped = [], []
    start = time.perf_counter()
    for n in args.sizes:
        if time.perf_counter() - start > total:
            skipped.append(n)
            log(f"N={n}: skipped (total time limit {total:.0f} s reached)")
            continue
        try:
            results.append(bench(n, args.steps, args.grad_steps, budget, log, args.repeats))
        except Exception as exc:  # report, don't hide: e.g. out of memory at large N
            log(f"N={n}: failed: {type(exc).__name__}: {str(exc).splitlines()[0][:200]}")
            results.append({"N": n, "error": f"{type(exc).__name__}: {exc}"[:500]})
    info["results"], info["skipped_sizes"] = results, skipped
    outdir = Path(args.out)
    outdir.mkdir(parents=True, exist_ok=True)
    stem = outdir / f"scaling_{dev.platform}"
    stem.with_suffix(".json").write_text(json.dumps(info, indent=2) + "\n")
    md = [f"# Scaling: settling column ({info['device']})", "",
          f"- command: `{info['command']}`", f"- host: {info['host']}, {info['cpu_count']} cpus "
          f"({info['processor']}), jax {info['jax']}, {info['precision']}, {info['date_utc']} UTC",
          f"- timed runs capped at {budget:.0f} s each, each timed {args.repeats} times (the "
          f"median reported); skipped sizes: {skipped or 'none'}", "",
          "- the timed chunks are short (0.4 ms of settling) and rarely rebuild the lists; the"
          " cost of one build is timed alone (last column but one)", "",
          "| N | forward particle-steps/s | steps | fwd+grad particle-steps/s | steps | "
          "one build (s) | notes |",
          "|---|---|---|---|---|---|---|"]
    for r in results:
        fw = r.get("forward_particle_steps_per_s")
        gr = r.get("gradient_particle_steps_per_s")
        note = "; ".join(str(r[k]) for k in ("note", "error") if k in r)
        if isinstance(r.get("gradient"), str):
            note = "; ".join(filter(None, [note, "gradient " + r["gradient"]]))
        build = f"{r['build_s']:.3g}" if "build_s" in r else "-"
        md.append(f"| {r['N']} | {fw:.3g} | {r.get('forward_steps')} | "
                  + (f"{gr:.3g} | {r.get('gradient_steps')}" if gr else "- | -")
                  + f" | {build} | {note} |" if fw else
                  f"| {r['N']} | - | - | - | - | - | {note} |")
    md += ["", "Log:", "", "```", *lines, "```", ""]
    stem.with_suffix(".md").write_text("\n".join(md))
    plot(info, stem.with_suffix(".png"))
    print(f"wrote {stem}.json, .md and .png")


if __name__ == "__main__":
    main()
