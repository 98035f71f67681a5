"""Memory of a reverse-mode gradient through the engine against the number of steps, with and
without checkpointing.

The settling column of benchmarks/scaling.py (N spheres, five walls) runs S steps; the loss is
the mean height at the end, differentiated with respect to (E, e, mu) by reverse mode through
``engine.rollout``. Two layouts of the same S steps:

* **stored**: ``rollout(..., n_records=S, record_every=1, checkpoint=False)``: reverse mode
  keeps what every step needs for its backward pass, O(S);
* **checkpointed**: ``n_records = record_every = sqrt(S)`` with ``checkpoint=True``: one state
  per record is kept, the states inside a record are recomputed in the backward pass and
  each step's intermediates from its state, O(sqrt(S)).

The memory is XLA's own account of the compiled gradient program (``memory_analysis()``: the
temporary buffers it allocates, the arguments and outputs apart), so no program has to run
for it; the largest S of each layout is also run once and timed (the recomputation costs the
checkpointed layout about one more forward pass) at the largest S whose stored layout needs
under 1 GiB. Writes
benchmarks/results/memory_<platform>.{json,md,png} with the machine and the command.

    python benchmarks/memory.py [--particles 1000] [--steps 64 256 1024 4096]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

from harness import heading, saved

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
#: the programs run (timed, gradients compared) at the largest S whose stored layout needs less
RUN_LIMIT = 2**30


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=1000)
    ap.add_argument("--steps", type=int, nargs="+", default=[64, 256, 1024, 4096])
    args = ap.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np
    from scaling import column

    from diffdem import engine
    from diffdem.integrate import Model

    n = args.particles
    x, v, params, domain = column(n)
    sim = engine.setup(x, params, np.zeros(n, int), [1] * 5, Model(dt=2e-6), velocity=v,
                       domain=domain, skin=0.3 * float(np.max(params.radius)))

    def gradient(records, every, checkpoint):
        def loss(young, e, mu):
            p = replace(params, youngs_modulus=params.youngs_modulus.at[0].set(young),
                        restitution=params.restitution.at[0, 0].set(e),
                        friction=params.friction.at[0, 0].set(mu))
            end, _ = engine.rollout(sim, p, records, every, checkpoint=checkpoint)
            return jnp.mean(end.state.position[:, 2])

        return jax.jit(jax.grad(loss, argnums=(0, 1, 2)))

    a = (7.7e8, 0.86, 0.34)
    rows, compiled_at = [], {}
    for s in args.steps:
        root = max(1, round(math.sqrt(s)))
        for layout, (records, every, ck) in (("stored", (s, 1, False)),
                                             ("checkpointed", (max(1, s // root), root, True))):
            t0 = time.perf_counter()
            compiled = gradient(records, every, ck).lower(*a).compile()
            mem = compiled.memory_analysis()
            row = {"steps": records * every, "layout": layout, "records": records,
                   "record_every": every, "compile_s": time.perf_counter() - t0,
                   "temp_bytes": int(mem.temp_size_in_bytes),
                   "argument_bytes": int(mem.argument_size_in_bytes),
                   "output_bytes": int(mem.output_size_in_bytes)}
            compiled_at[(s, layout)] = (compiled, row)
            rows.append(row)
            print(f"{layout:>12} S={row['steps']:>6}: temporaries "
                  f"{row['temp_bytes'] / 2**20:9.1f} MiB", flush=True)
    # run both layouts once at the largest S whose stored program needs under RUN_LIMIT
    fits = [s for s in args.steps if compiled_at[(s, "stored")][1]["temp_bytes"] < RUN_LIMIT]
    if fits:
        for layout in ("stored", "checkpointed"):
            compiled, row = compiled_at[(max(fits), layout)]
            jax.block_until_ready(compiled(*a))
            t0 = time.perf_counter()
            g = jax.block_until_ready(compiled(*a))
            row["run_s"] = time.perf_counter() - t0
            row["gradient"] = [float(q) for q in g]
    doc = {"particles": n, "pair_capacity": sim.spec.lists.pair_capacity, "rows": rows}
    name = f"memory_{jax.default_backend()}"
    saved(doc, name, lambda d: write_report(d, HERE / "results" / name))


def _slope(rows, layout):
    """The exponent p of temporaries ~ S^p between the smallest and the largest S."""
    import math

    r = sorted((x for x in rows if x["layout"] == layout), key=lambda x: x["steps"])
    return math.log(r[-1]["temp_bytes"] / r[0]["temp_bytes"]) / math.log(
        r[-1]["steps"] / r[0]["steps"])


def write_report(doc: dict, out: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = doc["rows"]
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for layout, mark in (("stored", "o-"), ("checkpointed", "s-")):
        r = sorted((x for x in rows if x["layout"] == layout), key=lambda x: x["steps"])
        ax.loglog([x["steps"] for x in r], [x["temp_bytes"] / 2**20 for x in r], mark,
                  label=f"{layout} (~S^{_slope(rows, layout):.2f})")
    ax.set_xlabel("steps S")
    ax.set_ylabel("temporary memory of the gradient program [MiB]")
    ax.set_title(f"reverse mode through {doc['particles']} spheres")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=120)
    plt.close(fig)
    lines = heading("Gradient memory against steps", "memory.py", doc) + [
             f"Reverse mode through the settling column ({doc['particles']} spheres, "
             f"{doc['pair_capacity']} pair slots); XLA's memory analysis of the compiled "
             "gradient program (temporary buffers):", "",
             "| steps | layout | records x steps each | temporaries [MiB] | run [s] |",
             "|---|---|---|---|---|"]
    for x in sorted(rows, key=lambda x: (x["steps"], x["layout"])):
        run = f"{x['run_s']:.2f}" if "run_s" in x else "–"
        lines.append(f"| {x['steps']} | {x['layout']} | {x['records']} x {x['record_every']} | "
                     f"{x['temp_bytes'] / 2**20:.1f} | {run} |")
    lines += ["", f"Growth with S: stored ~S^{_slope(rows, 'stored'):.2f}, checkpointed "
              f"~S^{_slope(rows, 'checkpointed'):.2f} (0.5 is the sqrt(S) of two-level "
              "checkpointing)."]
    big = [x for x in rows if "run_s" in x]
    if len(big) == 2:
        st, ck = sorted(big, key=lambda x: x["layout"] != "stored")
        agree = max(abs(a - b) / max(abs(a), 1e-300)
                    for a, b in zip(st["gradient"], ck["gradient"], strict=True))
        lines.append(f"At S = {st['steps']} (both run): checkpointed "
                     f"{st['temp_bytes'] / ck['temp_bytes']:.0f}x less memory, "
                     f"{ck['run_s'] / st['run_s']:.2f}x the time; the gradients agree to "
                     f"{agree:.1e} relative.")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
