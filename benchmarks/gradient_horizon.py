"""Gradients through the chaotic bowl flow: where the naive derivative stops meaning anything,
and a truncated-window estimator that stays bounded.

    python benchmarks/gradient_horizon.py [--horizons 50,200,1000,5000,20000]
                                          [--segments 200,1000,5000] [--window 20000] [--quick]

The output y_H(mu_cs) is the mean normal force F_n on the rod over H steps (workpiece frame,
the records' means over 1e-4 s), from one dragged state of the paper's bowl (stiffness x0.01,
made once by ``diffdem bowl``'s own path: settle 0.25 s, drag 0.05 s; kept in
benchmarks/results/gradient_horizon_start.resume, ignored by git).

* **naive**: dy_H/dmu_cs by reverse mode through ``engine.rollout`` (every record segment
  rematerialised), against central finite differences from the same state at h = 1e-3 and
  1e-2. Over short horizons they agree; past the flow's Lyapunov time the derivative of one
  trajectory grows exponentially and a single finite difference depends on h: neither
  estimates how the long-time mean depends on mu.
* **truncated**: the window of ``--window`` steps cut into segments of L steps; in each, the
  derivative of the segment's mean with the state at the segment's start held fixed (reverse
  mode over L steps), averaged over the segments, with the standard error of that mean; beside
  it the same average of per-segment central differences (h = 1e-2, common start states). It
  keeps only the response within L steps of a change of mu (the force law's direct response
  and the flow's short-time one), so it is bounded by construction; what it leaves out (the
  response carried by the bed's structure over longer times) is what a long finite difference
  of independent runs measures (calibration/bowl_sensitivity/).

Writes benchmarks/results/gradient_horizon_cpu.{json,md,png}, rewritten after every horizon
(with "complete": false until the end), with the machine, versions and command.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
START = RESULTS / "gradient_horizon_start.resume"
#: 5 ms chunks of diffdem bowl: 50 of settling, 10 of dragging
START_CHUNKS = 60
MU = 0.28


def start_run():
    """(cfg, run, params, omega, settle, rod index, dt): the dragged state, made if missing."""
    import jax

    from diffdem import driver
    from diffdem.config import load_bowl_config
    from diffdem.io.checkpoint import load_checkpoint
    from diffdem.scenes import bowl

    cfg = load_bowl_config(None)
    saved = load_checkpoint(START)
    if saved is None or saved.get("done", 0) == 0:
        print(f"making the start state ({START_CHUNKS} chunks of 5 ms)", flush=True)
        try:
            driver.run(bowl.scene(cfg), resume_file=START, stop_after=START_CHUNKS)
        except KeyboardInterrupt:
            pass
        saved = load_checkpoint(START)
    x, r = bowl.read_packing(bowl.packaged_packing())
    params, _, omega, rod = bowl.build(cfg, x, r)
    run = jax.tree_util.tree_map(jax.numpy.asarray, saved["run"])
    dt = run.spec.model.dt
    return cfg, run, params, omega, cfg["run"]["settle_time"], rod, dt


def make_output(run0, params, omega, settle, rod, dt):
    """y(run, mu, H) and its compiled forms, one per horizon (the horizon is static)."""
    import jax
    import jax.numpy as jnp

    from diffdem import engine

    def with_mu(mu):
        f = params.friction
        return replace(params, friction=f.at[0, 1].set(mu).at[1, 0].set(mu))

    def y(run, mu, horizon):
        every = min(68, horizon)
        end, rec = engine.rollout(run, with_mu(mu), horizon // every, every, True, False)
        f = rec.wall_force_mean[:, rod]
        theta = omega * (rec.time - 0.5 * dt * every - settle)
        fn = -jnp.sin(theta) * f[:, 0] + jnp.cos(theta) * f[:, 1]
        return jnp.mean(fn), end.nbrs.overflow

    value = jax.jit(y, static_argnums=2)
    grad = jax.jit(jax.value_and_grad(y, argnums=1, has_aux=True), static_argnums=2)
    return value, grad


def naive(value, grad, run, horizon):
    t0 = time.perf_counter()
    (y0, over), g = grad(run, MU, horizon)
    g = float(g)
    t_grad = time.perf_counter() - t0
    t0 = time.perf_counter()
    fd, overflow = {}, bool(over)
    for h in (1e-3, 1e-2):
        (yp, op), (ym, om) = value(run, MU + h, horizon), value(run, MU - h, horizon)
        fd[f"{h:g}"] = float((yp - ym) / (2 * h))
        overflow |= bool(op) | bool(om)
    t_fd = (time.perf_counter() - t0) / 4
    return {"horizon_steps": horizon, "y_N": float(y0), "reverse_mode": g,
            "central_difference": fd, "overflow": overflow,
            "reverse_s_incl_compile": t_grad, "forward_s_incl_compile": t_fd}


def segment_starts(run, params, window, length):
    """The trajectory's Run at the start of every segment of ``length`` steps of the window."""
    from diffdem import engine

    every = min(68, length)
    starts, now = [], run
    for _ in range(window // length):
        starts.append(now)
        now, _, _ = engine.advance(now, params, length // every, every, particles=False)
    return starts


def truncated(value, grad, starts, length, h=1e-2):
    gs, fds, over = [], [], False
    t0 = time.perf_counter()
    for s in starts:
        (_, o), g = grad(s, MU, length)
        (yp, op), (ym, om) = value(s, MU + h, length), value(s, MU - h, length)
        gs.append(float(g))
        fds.append(float((yp - ym) / (2 * h)))
        over |= bool(o) | bool(op) | bool(om)
    n = len(gs)

    def stats(v):
        v = np.asarray(v)
        return float(v.mean()), float(v.std(ddof=1) / math.sqrt(n)) if n > 1 else float("nan")

    (g, g_se), (fd, fd_se) = stats(gs), stats(fds)
    return {"segment_steps": length, "segments": n, "gradient": g, "gradient_se": g_se,
            "central_difference": fd, "central_difference_se": fd_se, "h": h,
            "per_segment_gradient": gs, "per_segment_difference": fds, "overflow": over,
            "seconds": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizons", default="50,200,1000,5000,20000")
    ap.add_argument("--segments", default="200,1000,5000")
    ap.add_argument("--window", type=int, default=20000)
    ap.add_argument("--quick", action="store_true", help="horizons 50, 200; segments 200 over "
                    "a window of 1000 (a smoke test)")
    ap.add_argument("--report-only", action="store_true",
                    help="redraw the chart and table from the results file")
    args = ap.parse_args()
    if args.report_only:
        out = RESULTS / "gradient_horizon_cpu"
        write_report(json.loads(out.with_suffix(".json").read_text()), out)
        return
    if args.quick:
        args.horizons, args.segments, args.window = "50,200", "200", 1000
    horizons = [int(h) for h in args.horizons.split(",")]
    segments = [int(s) for s in args.segments.split(",")]
    import diffdem  # noqa: F401  (float64 on CPU)
    from diffdem.provenance import provenance

    out = RESULTS / ("quick" if args.quick else "") / "gradient_horizon_cpu"
    out.parent.mkdir(parents=True, exist_ok=True)
    cfg, run, params, omega, settle, rod, dt = start_run()
    value, grad = make_output(run, params, omega, settle, rod, dt)
    result = {"provenance": provenance(), "load_average_at_start": os.getloadavg(),
              "command": " ".join([Path(sys.executable).name, *sys.argv]), "complete": False,
              "start_time_s": float(run.state.time), "dt_s": dt, "mu_cs": MU,
              "particles": int(run.state.position.shape[0]),
              "stiffness_scale": cfg["run"]["stiffness_scale"], "naive": [], "truncated": []}

    def save():
        tmp = out.with_suffix(".json.partial")
        tmp.write_text(json.dumps(result, indent=2) + "\n")
        tmp.replace(out.with_suffix(".json"))

    for h in horizons:
        row = naive(value, grad, run, h)
        result["naive"].append(row)
        print(f"naive H = {h}: reverse {row['reverse_mode']:.4g}, FD {row['central_difference']}",
              flush=True)
        save()
    for length in segments:
        starts = segment_starts(run, params, args.window, length)
        row = truncated(value, grad, starts, length)
        result["truncated"].append(row)
        print(f"truncated L = {length}: {row['gradient']:.4g} +/- {row['gradient_se']:.2g}, "
              f"FD {row['central_difference']:.4g} +/- {row['central_difference_se']:.2g}",
              flush=True)
        save()
    result["complete"] = True
    save()
    write_report(result, out)


def write_report(result: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nv, tr = result["naive"], result["truncated"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    hs = [r["horizon_steps"] for r in nv]
    axes[0].plot(hs, [abs(r["reverse_mode"]) for r in nv], "o-", label="reverse mode")
    for h in ("0.001", "0.01"):
        axes[0].plot(hs, [abs(r["central_difference"][h]) for r in nv], "s--", alpha=0.7,
                     label=f"central difference, h = {h}")
    axes[0].set(xscale="log", yscale="log", xlabel="horizon (steps of %.3g µs)"
                % (1e6 * result["dt_s"]), ylabel="|d mean F_n / d mu_cs| (N)",
                title="one trajectory")
    axes[0].legend(fontsize=7)
    if tr:
        ls = [r["segment_steps"] for r in tr]
        axes[1].errorbar(ls, [r["gradient"] for r in tr], [2 * r["gradient_se"] for r in tr],
                         fmt="o-", capsize=3, label="truncated reverse mode (± 2 SE)")
        axes[1].errorbar(ls, [r["central_difference"] for r in tr],
                         [2 * r["central_difference_se"] for r in tr], fmt="s--", capsize=3,
                         alpha=0.7, label="per-segment central differences (± 2 SE)")
        axes[1].set(xscale="log", xlabel="segment length L (steps)",
                    ylabel="d mean F_n / d mu_cs (N)",
                    title=f"averaged over a {tr[0]['segments'] * tr[0]['segment_steps']}"
                          "-step window")
        axes[1].axhline(0, color="0.7", lw=0.5)
        axes[1].set_xticks(ls, [str(v) for v in ls])
        axes[1].minorticks_off()
        secant = HERE.parent / "calibration" / "bowl_sensitivity" / "results.json"
        doc = json.loads(secant.read_text()) if secant.is_file() else {}
        for colour, (key, what) in zip(("C2", "C3"), (
                ("comparison", "1.25-rev"), ("long_comparison", "9.25-rev")), strict=True):
            rows = [r for r in doc.get(key, []) if r["parameter"] == "contact.friction_cs"]
            if rows:  # the long finite difference of independent runs
                m, e = rows[0]["slope"], rows[0]["se"]
                axes[1].axhspan(m - 2 * e, m + 2 * e, color=colour, alpha=0.15,
                                label=f"independent {what} runs at mu_cs {rows[0]['from']:g} / "
                                      f"{rows[0]['to']:g} (± 2 SE)")
                axes[1].axhline(m, color=colour, lw=1)
        axes[1].legend(fontsize=7)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=120)
    plt.close(fig)
    p = result["provenance"]
    md = ["# Gradients through the chaotic bowl flow (written by benchmarks/gradient_horizon.py; "
          "do not edit)", "",
          f"`{result['command']}`, {p['utc']}, {p['machine']['cpu']}, jax "
          f"{p['versions']['jax']}; load average at start {result['load_average_at_start']}.",
          "", f"From the paper's bowl ({result['particles']} spheres, stiffness "
          f"x{result['stiffness_scale']:g}) at t = {result['start_time_s']:.4f} s (0.05 s into "
          f"the drag), mu_cs = {result['mu_cs']}; y = mean F_n on the rod over the horizon.", "",
          "| horizon [steps] | y [N] | reverse mode [N] | central diff. h=1e-3 | h=1e-2 | "
          "reverse / forward time |", "|---|---|---|---|---|---|"]
    for r in nv:
        md.append(f"| {r['horizon_steps']} | {r['y_N']:.4f} | {r['reverse_mode']:.4g} | "
                  f"{r['central_difference']['0.001']:.4g} | {r['central_difference']['0.01']:.4g}"
                  f" | {r['reverse_s_incl_compile'] / r['forward_s_incl_compile']:.1f} |")
    if tr:
        md += ["", "Truncated windows (mean over the segments ± standard error):", "",
               "| segment L [steps] | segments | truncated reverse mode [N] | per-segment "
               "central difference (h = 1e-2) [N] |", "|---|---|---|---|"]
        for r in tr:
            md.append(f"| {r['segment_steps']} | {r['segments']} | {r['gradient']:.4g} ± "
                      f"{r['gradient_se']:.2g} | {r['central_difference']:.4g} ± "
                      f"{r['central_difference_se']:.2g} |")
    md += ["", "Times include compilation (one per horizon); overflow of a list in any run: "
           f"{any(r['overflow'] for r in nv + tr)}.", ""]
    out.with_suffix(".md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    main()
