"""Drop-test speed and accuracy: forward vs gradient, steps per contact, float32 vs float64.

    python benchmarks/drop_speed.py [--repeats N]

Writes benchmarks/results/drop_speed.json (and drop_speed_accuracy.png): times of one
3-impact drop (forward) and of its gradient w.r.t. (e_n, E, r), their ratio measured in the
same run; the error of peak force / restitution / second impact time against a 20000-step
reference for several steps_per_contact (speed vs accuracy); the float32 error, measured
in a subprocess with DIFFDEM_PRECISION=float32; and the same timings in a subprocess with
DIFFDEM_XLA_DEFAULTS=1 (XLA's own line for compiling a loop into one kernel, which leaves the
contact loops' derivatives in the thunk runtime: diffdem.compilation). Absolute times are of
this machine only.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from harness import child_json

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"


def features_and_timings(steps: int, repeats: int) -> dict:
    import jax
    import numpy as np

    from diffdem.scenes.drop import DropParams, DropSetup, simulate_drop

    setup = DropSetup(impacts=3, steps_per_contact=steps)
    base = DropParams()

    def feats(x):
        p = base.replace(restitution=x[0], youngs_modulus=x[1], radius=x[2])
        r = simulate_drop(p, setup)
        return jax.numpy.stack([r.peak_force[0], r.restitution[0], r.impact_time[1],
                                r.peak_force[2]])

    x0 = jax.numpy.array([0.68, 77e9, 3e-3])
    fwd = jax.jit(feats)
    grad = jax.jit(jax.jacrev(feats))
    grad_fwd_mode = jax.jit(jax.jacfwd(feats))

    def timeit(fn):
        fn(x0).block_until_ready()  # compile
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn(x0).block_until_ready()
            ts.append(time.perf_counter() - t)
        return float(np.median(ts))

    t_fwd, t_grad, t_jf = timeit(fwd), timeit(grad), timeit(grad_fwd_mode)
    return {"steps_per_contact": steps, "forward_s": t_fwd, "gradient_s": t_grad,
            "gradient_over_forward": t_grad / t_fwd,
            "forward_mode_jacobian_s": t_jf, "forward_mode_over_forward": t_jf / t_fwd,
            "features": [float(v) for v in fwd(x0)]}


def in_child(env: dict, repeats: int) -> dict:
    """features_and_timings(1000, repeats) in a new process with ``env`` added."""
    return child_json([sys.executable, __file__, "--child", str(repeats)],
                      env=dict(os.environ, **env))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        print(json.dumps(features_and_timings(1000, args.child)))
        return

    import diffdem  # noqa: F401  (float64)
    from diffdem.provenance import provenance

    names = ["peak_force_1_N", "restitution_1", "impact_time_2_s", "peak_force_3_N"]
    ref = features_and_timings(20000, 1)["features"]
    sweep = []
    for steps in (50, 100, 200, 500, 1000, 2000, 5000):
        row = features_and_timings(steps, args.repeats)
        row["relative_error"] = {n: abs(v / r - 1) for n, v, r in
                                 zip(names, row["features"], ref, strict=True)}
        sweep.append(row)
        print(f"steps {steps:5d}: forward {row['forward_s'] * 1e3:8.3f} ms, reverse jacobian "
              f"{row['gradient_s'] * 1e3:8.3f} ms (x{row['gradient_over_forward']:.1f}), "
              f"forward-mode x{row['forward_mode_over_forward']:.1f}, "
              f"max rel err {max(row['relative_error'].values()):.2e}")
    default = next(r for r in sweep if r["steps_per_contact"] == 1000)

    f32 = in_child({"DIFFDEM_PRECISION": "float32"}, 3)
    f64 = default["features"]
    f32_err = {n: abs(a / b - 1) for n, a, b in zip(names, f32["features"], f64, strict=True)}
    print(f"float32 vs float64 (1000 steps): {f32_err}")
    xla = in_child({"DIFFDEM_XLA_DEFAULTS": "1"}, args.repeats)
    xla = {k: v for k, v in xla.items() if k.endswith(("_s", "_over_forward"))}
    print(f"XLA's default loop compilation (1000 steps): reverse x"
          f"{xla['gradient_over_forward']:.1f}, "
          f"forward-mode x{xla['forward_mode_over_forward']:.1f}")

    result = {
        "provenance": provenance(),
            "what": "one 3-impact drop (paper's test), jitted; gradient = jacobian of 4 features "
                "w.r.t. (e_n, E, r) by reverse mode (jacrev) and by forward mode (jacfwd); "
                "median of repeats",
        "default_steps_per_contact": 1000,
        "forward_s": default["forward_s"],
        "gradient_s": default["gradient_s"],
        "gradient_over_forward": default["gradient_over_forward"],
        "forward_mode_jacobian_s": default["forward_mode_jacobian_s"],
        "forward_mode_over_forward": default["forward_mode_over_forward"],
        "accuracy_reference_steps": 20000,
        "feature_names": names,
        "speed_vs_accuracy": sweep,
        "float32": {"forward_s": f32["forward_s"], "relative_error_vs_float64": f32_err},
        "xla_default_small_loops": {
            "what": "the default case in a process with DIFFDEM_XLA_DEFAULTS=1 (XLA's 1 KiB line "
                    "for compiling a while loop into one kernel)", **xla},
    }
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "drop_speed.json").write_text(json.dumps(result, indent=2) + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for n in names:
        ax.loglog([r["forward_s"] * 1e3 for r in sweep],
                  [max(r["relative_error"][n], 1e-16) for r in sweep], "o-", label=n)
    for r in sweep:
        ax.annotate(str(r["steps_per_contact"]), (r["forward_s"] * 1e3,
                    max(r["relative_error"]["peak_force_1_N"], 1e-16)), fontsize=7)
    ax.set_xlabel("forward time of a 3-impact drop [ms] (this CPU)")
    ax.set_ylabel("relative error vs 20000 steps/contact")
    ax.set_title("drop scene: speed vs accuracy (labels: steps per contact)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(RESULTS / "drop_speed_accuracy.png", dpi=120)
    print(f"wrote {RESULTS / 'drop_speed.json'}")


if __name__ == "__main__":
    main()
