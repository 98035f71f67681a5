"""Where the bowl's time step spends its time: a jax.profiler trace, per compiled thunk.

Starts from the state benchmarks/bowl_speed.py saved at the end of its whole-scene run
(benchmarks/results/bowl_speed_state.npz: the dragged bed, rod turning), runs ``--steps`` steps
of the engine's chunk under the profiler and sums the trace's events by thunk name (XLA
fusions, scatters, sorts, the list-rebuild conditional). For the largest fusions it counts the
HLO operations they hold: a fusion over (P, 3) elements with hundreds of operations is a chain
of scalar work the CPU loop emitter evaluates again for every output element. Writes
benchmarks/results/profile_bowl_step_<platform>.{json,md} with the machine and the command.

    python benchmarks/bowl_speed.py           # once: the state to start from
    python benchmarks/profile_bowl_step.py [--steps 1000] [--top 25]
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import re
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from harness import heading, saved

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def hlo_ops(hlo: str, thunk: str) -> dict:
    """Operation counts of the fused computation a fusion thunk calls (empty if not found)."""
    m = re.search(r"\n\s+%" + re.escape(thunk) + r" = (\S+) fusion\([^\n]*calls=(%[\w.\-]+)",
                  hlo)
    if not m:
        return {}
    body = re.search(r"\n" + re.escape(m.group(2)) + r" \(.*?\n}", hlo, re.S)
    ops = collections.Counter(re.findall(r"= \S+ (\w[\w\-]*)\(", body.group(0) if body else ""))
    ops.pop("parameter", None)
    return {"shape": m.group(1), "operations": sum(ops.values()),
            "most": dict(ops.most_common(5))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--top", type=int, default=25)
    args = ap.parse_args(argv)

    import jax
    from bowl_speed import STATE, _setup

    from diffdem import compilation, engine

    if not STATE.is_file():
        sys.exit(f"{STATE} is missing: run benchmarks/bowl_speed.py first")
    params, sim, state, _ = _setup(STATE)
    records = max(1, args.steps // 100)
    run = jax.jit(lambda s, n: engine.rollout(replace(sim, state=s, nbrs=n), params, records,
                                              args.steps // records, False, False)[0],
                  compiler_options=compilation.xla_options() or None)
    jax.block_until_ready(run(state, sim.nbrs))
    t0 = time.perf_counter()
    jax.block_until_ready(run(state, sim.nbrs))
    plain_s = time.perf_counter() - t0
    logdir = Path(tempfile.mkdtemp())
    jax.profiler.start_trace(str(logdir))
    jax.block_until_ready(run(state, sim.nbrs).state.position)
    jax.profiler.stop_trace()
    trace = next(logdir.rglob("*.trace.json.gz"))
    events = json.load(gzip.open(trace))["traceEvents"]
    shutil.rmtree(logdir, ignore_errors=True)
    per = collections.defaultdict(lambda: [0, 0.0])
    for e in events:
        if e.get("ph") == "X" and not e["name"].startswith(("$", "ThunkExecutor", "while")):
            per[e["name"]][0] += 1
            per[e["name"]][1] += e["dur"]
    hlo = run.lower(state, sim.nbrs).compile().as_text()
    steps = records * (args.steps // records)
    rows = []
    for name, (count, us) in sorted(per.items(), key=lambda kv: -kv[1][1])[:args.top]:
        rows.append({"thunk": name, "calls": count, "us_per_step": us / steps,
                     **hlo_ops(hlo, name)})
    total = sum(us for _, us in per.values()) / steps
    n_part = len(params.radius)
    doc = {"steps": steps, "particles": n_part, "pair_capacity": sim.spec.lists.pair_capacity,
           "wall_capacities": list(sim.spec.lists.facet_capacity),
           "us_per_step_unprofiled": plain_s / steps * 1e6,
           "us_per_step_in_thunks": total, "note": "the trace records a bounded number of "
           "events: calls < steps means the later steps were not recorded (per-step times "
           "divide by all steps, so they are then low by the same factor for every thunk)",
           "thunks": rows}
    saved(doc, f"profile_bowl_step_{jax.default_backend()}", write)


def write(doc: dict) -> str:
    lines = heading("Bowl step profile", "profile_bowl_step.py", doc) + [
             f"{doc['particles']} spheres, {doc['pair_capacity']} pair slots, wall lists "
             f"{doc['wall_capacities']}; {doc['us_per_step_unprofiled']:.0f} us/step "
             "without the profiler.", "",
             "| thunk | us/step | calls | shape | HLO ops | most frequent |",
             "|---|---|---|---|---|---|"]
    for r in doc["thunks"]:
        lines.append(f"| {r['thunk']} | {r['us_per_step']:.1f} | {r['calls']} | "
                     f"{r.get('shape', '')} | {r.get('operations', '')} | "
                     f"{r.get('most', '')} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
