"""What ``engine.simulate``'s automatic refit (``refit_at="auto"``, the default) gives a user.

    python benchmarks/auto_refit.py [--sizes 10000] [--rounds 2]   # ~20 min

``engine.setup`` sizes the lists 1.5x what they hold at the start, and an overflow grows them
1.5x: every padding slot costs a step about as much as a pair. ``simulate`` now cuts them
(``engine.refit``, padding only) after a chunk where the counts held still and the work saved
over the steps left outweighs a compilation. Each case runs the same ``simulate`` call twice,
each in a process of its own pinned to one core (as a user's first call: compilation
included), once with ``refit_at=None`` (the lists as setup and overflows leave them) and once
with the default, taking turns for ``--rounds`` rounds:

* a resting stack: N equal spheres (r = 3 mm, ceramic softened to E = 0.77 GPa, dt = 2 us) in
  a simple cubic stack, side by side in contact, on the floor of a box (the contact law on
  every listed pair); the stack settles onto its contacts in the first chunk;
* the settling column of benchmarks/scaling.py at the smallest size, at most 1e4 (a loose
  lattice falling: its contacts keep forming, where a cut would be outgrown).

Reports the call's wall time, the steady chunks' particle-steps/s (the median over the
chunks after the last compilation), the refits and redos, the lists' slots at the end, and
that both calls end at the same positions. Writes benchmarks/results/auto_refit_<platform>.
{json,md} with the machine and the command.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from harness import child_json, provenance_line, saved

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
WAYS = ("never", "auto")


def stack(n: int):
    """(positions, velocities, params, domain) of a simple cubic stack of about ``n`` equal
    spheres in contact, on the floor of a box that holds it."""
    from scaling import SOFT, R

    from diffdem.integrate import Params
    from diffdem.walls import Plane

    side = max(2, int(round((n / 4) ** (1 / 3))))
    layers = int(np.ceil(n / side**2))
    g = np.stack(np.meshgrid(np.arange(side), np.arange(side), np.arange(layers),
                             indexing="ij"), -1).reshape(-1, 3)[:n]
    x = (g + 0.5) * 2 * R
    width = side * 2 * R
    walls = (Plane.make(), Plane.make((0, 0, 0), (1, 0, 0)), Plane.make((width, 0, 0), (-1, 0, 0)),
             Plane.make((0, 0, 0), (0, 1, 0)), Plane.make((0, width, 0), (0, -1, 0)))
    params = Params.of(np.full(n, R), SOFT, [[0.86, 0.68], [0.68, 0.68]],
                       [[0.34, 0.28], [0.28, 0.28]], walls=walls)
    domain = ((0.0, 0.0, 0.0), (width, width, (layers + 2) * 2 * R))
    return x, np.zeros_like(x), params, domain


def cases(sizes):
    """(name, scene builder, N, records, record_every, chunk_records) of every case."""
    out = []
    for n in sizes:
        # long enough for a cut to pay (a stack of 1e5 spheres kept forming contacts over its
        # first 4200 steps: an overflow then, and no chunk left after it to earn a cut back)
        steps = 50_000 if n <= 10_000 else 20_000
        out.append((f"resting stack, N = {n}", "stack", n, 100, steps // 100, 10))
    n = min(min(sizes), 10_000)
    out.append((f"settling column, N = {n}", "column", n, 100, 200, 10))
    return out


def child(args) -> dict:
    from scaling import R, column

    import diffdem  # noqa: F401  (float64)
    from diffdem import engine
    from diffdem import neighbors as nb
    from diffdem.integrate import Model

    name, scene, n, records, every, chunk = cases(args.sizes)[args.case]
    x, v, params, domain = (stack if scene == "stack" else column)(n)
    sim = engine.setup(x, params, np.zeros(n, int), [1] * 5, Model(dt=2e-6), velocity=v,
                       domain=domain, skin=0.3 * R)
    chunks, refits, caps = [], 0, [sim.spec.lists.pair_capacity]
    last = [0.0]

    def progress(p):
        chunks.append({"wall_s": p.wall_seconds - last[0], "redone": p.redone})
        last[0] = p.wall_seconds

    def on_chunk(run, _rec):
        nonlocal refits
        if run.spec.lists.pair_capacity < caps[-1]:
            refits += 1
        caps.append(run.spec.lists.pair_capacity)

    t0 = time.perf_counter()
    end, rec = engine.simulate(sim, params, records, every, chunk_records=chunk,
                               progress=progress, on_chunk=on_chunk,
                               refit_at=None if args.child == "never" else "auto")
    wall = time.perf_counter() - t0
    lists = end.spec.lists
    # the steady chunks: after the last one that compiled (the first, a refit's, a redo's)
    compiled = [0] + [k + 1 for k in range(len(chunks) - 1)
                      if caps[k + 1] != caps[k] or chunks[k + 1]["redone"] > chunks[k]["redone"]]
    steady = [c["wall_s"] for c in chunks[max(compiled) + 1:]] or [chunks[-1]["wall_s"]]
    np.save(args.arrays, np.asarray(end.state.position))
    return {"case": name, "particles": n, "steps": records * every,
            "steps_per_chunk": chunk * every, "wall_s": wall,
            "steady_chunk_s": float(np.median(steady)), "steady_chunks": len(steady),
            "refits": refits, "redone": chunks[-1]["redone"],
            "pair_capacity_start": caps[0], "pair_capacity_end": lists.pair_capacity,
            "contact_slots_end": int(lists.contact_capacity or lists.pair_capacity),
            "pairs_held_end": int(np.sum(np.asarray(end.nbrs.pair_i)
                                         != np.asarray(end.nbrs.pair_j))),
            "step_slots_start": engine.step_slots(sim.spec.lists, n),
            "step_slots_end": engine.step_slots(lists, n),
            "step_slots_cut": engine.step_slots(nb.shrink(lists, nb.worst(end.nbrs), 1.15), n),
            "min_radius": float(np.min(np.asarray(params.radius))),
            "rebuilds": int(np.max(end.nbrs.builds)), "overflowed": engine.overflowed(end)}


def run_child(args, case: int, way: str, arrays: Path) -> dict:
    cmd = [sys.executable, __file__, "--child", way, "--case", str(case), "--arrays",
           str(arrays), "--sizes", *map(str, args.sizes)]
    return child_json(cmd, pin=True, cwd=HERE, what=f"case {case}, {way!r}")


def write(r: dict) -> str:
    md = ["# Automatic refit of the lists (written by benchmarks/auto_refit.py; do not edit)",
          "", provenance_line(r), "",
          "The same `engine.simulate` call in a process of its own pinned to one core, "
          "compilation included, with `refit_at=None` (**never**: the lists as setup and "
          "overflows size them) and with the default `refit_at=\"auto\"` (**auto**), "
          f"taking turns, {r['rounds']} rounds (medians over the rounds). Steady: "
          "particle-steps/s of the chunks after the last compilation.", "",
          "| case | spheres | steps | way | call [s] | steady particle-steps/s | refits | "
          "redos | pair slots start → end | pairs held | step slots start → end (a cut at the "
          "end) | auto / never, call | auto / never, steady | positions differ by [radii] |",
          "|---" * 14 + "|"]
    for row in r["rows"]:
        for way in WAYS:
            w = row[way]
            ratio = (f"{row['never']['wall_s'] / row['auto']['wall_s']:.2f} | "
                     f"{row['auto']['steady'] / row['never']['steady']:.2f} | "
                     f"{row['max_position_difference_per_radius']:.1g}") if way == "auto" \
                else "| |"
            md.append(f"| {row['case']} | {row['particles']} | {row['steps']} | {way} | "
                      f"{w['wall_s']:.3g} | {w['steady']:.3g} | {w['refits']} | "
                      f"{w['redone']} | {w['pair_capacity_start']} → "
                      f"{w['pair_capacity_end']} | {w['pairs_held_end']} | "
                      f"{w['step_slots_start']} → {w['step_slots_end']} ({w['step_slots_cut']}) | "
                      f"{ratio} |")
    md += ["", "auto / never, call: how many times faster the whole call ran with the "
           "automatic refit (it pays one more compilation); steady: the steps after it. A "
           "cut drops padding only, so both calls end at the same positions.", ""]
    return "\n".join(md)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=[10_000])
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--child", choices=WAYS, help=argparse.SUPPRESS)
    ap.add_argument("--case", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--arrays", help=argparse.SUPPRESS)
    args = ap.parse_args()
    sys.path.insert(0, str(HERE))
    if args.child:
        print(json.dumps(child(args)))
        return
    start = os.getloadavg()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for c, (name, *_rest) in enumerate(cases(args.sizes)):
            runs = {w: [] for w in WAYS}
            for k in range(args.rounds):
                for way in (WAYS if k % 2 == 0 else WAYS[::-1]):
                    runs[way].append(run_child(args, c, way, Path(tmp) / f"{c}_{way}.npy"))
                    print(f"{name}, round {k + 1}, {way}: {runs[way][-1]['wall_s']:.3g} s",
                          file=sys.stderr, flush=True)
            first = runs["never"][0]
            row = {k: first[k] for k in ("case", "particles", "steps", "steps_per_chunk")}
            for way in WAYS:
                w = dict(runs[way][0])
                w["wall_s"] = float(np.median([x["wall_s"] for x in runs[way]]))
                w["steady"] = float(np.median([x["particles"] * x["steps_per_chunk"]
                                               / x["steady_chunk_s"] for x in runs[way]]))
                w["rounds"] = runs[way]
                row[way] = w
            a, b = (np.load(Path(tmp) / f"{c}_{w}.npy") for w in WAYS)
            row["max_position_difference_per_radius"] = float(np.max(np.abs(a - b))
                                                              / first["min_radius"])
            rows.append(row)
    import jax

    saved({"rows": rows, "rounds": args.rounds}, f"auto_refit_{jax.devices()[0].platform}",
          write, start)

if __name__ == "__main__":
    main()
