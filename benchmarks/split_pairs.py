"""One run on several devices: the pair list split over them (``engine.rollout_split``), or
the spheres partitioned by space (``diffdem.domains``).

    python benchmarks/split_pairs.py [--devices N] [--steps S] [--repeats R] [--rounds K]
                                     [--sizes ...]

Times the same steps, run by ``engine.advance`` (or ``domains.simulate``) after compilation,
in seven ways, each in a process of its own:

* ``default``: one device, XLA's threads on every core the process may use;
* ``single-threaded``: one device, :data:`SINGLE_THREAD` (XLA's programs on one thread);
* ``one core``: one device, the process pinned to one core (as the peers' single-thread runs);
* ``split``: ``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (a CPU then offers N host
  devices; on a GPU machine the child sees its GPUs) and ``advance(devices=...)``: each device
  the whole state, the contact law on its share of the listed pairs, one sum per step;
* ``split, single-threaded``: the same with :data:`SINGLE_THREAD` (each device's program on
  one thread of its own);
* ``domains``, ``domains, single-threaded``: N host devices as for ``split``, and
  ``domains.advance`` of a run ``domains.split`` cut beforehand: each device its slab's
  spheres and their halos, the halos exchanged after every step. The cut (on the host, and
  one list build per slab; ``domains.simulate`` cuts again after every chunk) is timed
  apart.

The cases: the paper's bowl (1422 spheres, stiffness x0.01) from its dragged bed
(calibration/bowl_sensitivity/runs/mu_cs_0.18.h5), lists refit to 1.15x as the bowl command
refits them, S steps; and the settling column of benchmarks/scaling.py at each N of
``--sizes`` (S / 10 steps beyond 1e4 spheres), its lists refit to 1.15x too (a domain's first
cut sizes its lists so: the one-device runs carry no more padding than the slabs). The seven
processes take turns, K rounds; each times its cases R times (median), and the table gives
the median over the rounds. Every run on several devices must end where the default one
ends (largest position difference against the smallest radius, largest relative difference of
the walls' forces). Writes
benchmarks/results/split_pairs_<platform>.{json,md} with the machine and the command.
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
from harness import child_json, clocked, saved, with_xla_flags

HERE = Path(__file__).resolve().parent
WAYS = ("default", "single-threaded", "one core", "split", "split, single-threaded",
        "domains", "domains, single-threaded")
#: the ways whose runs use several devices (their ends are compared with the default's)
SEVERAL = WAYS[3:]
#: XLA:CPU's flag that keeps each device's program on one thread (no Eigen thread pool)
SINGLE_THREAD = "--xla_cpu_multi_thread_eigen=false"


def slug(way: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in way)


def timed(sim, params, steps: int, repeats: int, devices) -> dict:
    """``steps`` steps of ``sim`` by ``engine.advance`` (on ``devices``): the first call
    (compiling) and the median of ``repeats`` more; the end positions and wall forces."""
    import jax

    from diffdem import engine

    record_every = max(1, steps // 4)
    records = max(1, steps // record_every)

    def go():
        end, rec, _ = engine.advance(sim, params, records, record_every, particles=False,
                                     devices=devices)
        return jax.block_until_ready(end), rec

    first, times, (end, rec) = clocked(go, repeats)
    n = int(end.state.position.shape[0])
    return {"particles": n, "steps": records * record_every, "first_call_s": first,
            "all_s": times, "median_s": float(np.median(times)),
            "pair_capacity": end.spec.lists.pair_capacity,
            "overflowed": bool(engine.overflowed(end)),
            "position": np.asarray(end.state.position),
            "wall_force": np.asarray(rec.wall_force_mean)}


def timed_domains(sim, params, steps: int, repeats: int, devices) -> dict:
    """:func:`timed` by ``domains.advance``, the spheres cut over ``devices`` by
    ``domains.split`` beforehand (as ``timed`` starts from lists ``engine.setup`` built); the
    cut, one list build per slab, timed apart (the median of ``repeats`` after its first)."""
    import jax

    from diffdem import domains

    record_every = max(1, steps // 4)
    records = max(1, steps // record_every)
    whole = domains.whole_of(sim)
    cuts = []
    for _ in range(repeats + 1):
        t0 = time.perf_counter()
        dom = domains.split(whole, sim, params, devices)
        cuts.append(time.perf_counter() - t0)

    def go():
        end, rec, redone = domains.advance(dom, whole, sim, params, records, record_every,
                                           particles=False)
        return jax.block_until_ready(end.run), rec, redone

    first, times, (end, rec, redone) = clocked(go, repeats)
    ends = domains.gather(domains.replace(dom, run=end))
    return {"particles": int(whole.rows.shape[0]), "steps": records * record_every,
            "first_call_s": first, "all_s": times, "median_s": float(np.median(times)),
            "cut_s": float(np.median(cuts[1:])), "first_cut_s": cuts[0],
            "pair_capacity": dom.run.spec.lists.pair_capacity,
            "rows_per_device": int(dom.gid.shape[1]), "halo": dom.halo, "redone": redone,
            "overflowed": False, "position": ends.position,
            "wall_force": np.asarray(rec.wall_force_mean)}


def child(args) -> dict:
    import jax

    import diffdem  # noqa: F401  (float64)
    from diffdem import engine
    from diffdem.integrate import Model
    from diffdem.scenes import bowl

    sys.path.insert(0, str(HERE))
    from capacity import dragged_bed
    from scaling import R, column

    several = args.child in SEVERAL
    devices = tuple(jax.devices()) if several else None
    clock = timed_domains if args.child.startswith("domains") else timed
    cases = {}
    x, v, r, cfg, params, wall_material, dt, t = dragged_bed()
    sim = engine.setup(x, params, np.zeros(len(r), int), list(wall_material), Model(dt=dt),
                       velocity=v, domain=bowl.domain(cfg, r), time=t, capacity_factor=1.15)
    cases["bowl, dragged bed"] = (clock(sim, params, args.steps, args.repeats, devices),
                                  float(np.min(r)))
    for n in args.sizes:
        xc, vc, pc, domain = column(n)
        sim = engine.setup(xc, pc, np.zeros(n, int), [1] * 5, Model(dt=2e-6), velocity=vc,
                           domain=domain, skin=0.3 * R)
        sim = engine.refit(sim, pc)
        steps = args.steps if n <= 10_000 else max(4, args.steps // 10)
        cases[f"settling column, N = {n}"] = (clock(sim, pc, steps, args.repeats, devices),
                                              float(np.min(np.asarray(pc.radius))))
    arrays = {}
    out = {"way": args.child, "platform": jax.devices()[0].platform,
           "device_kind": jax.devices()[0].device_kind, "devices": len(jax.devices()),
           "cpus": len(os.sched_getaffinity(0)), "cases": {}}
    for k, (row, rmin) in cases.items():
        arrays[f"{len(arrays)}_position"] = row.pop("position")
        arrays[f"{len(arrays)}_wall_force"] = row.pop("wall_force")
        out["cases"][k] = {**row, "min_radius": rmin}
    np.savez(args.arrays, **arrays)
    return out


def run_child(args, way: str, arrays: Path) -> dict:
    """One process timing every case one ``way``."""
    flags = [f"--xla_force_host_platform_device_count={args.devices}"] if way in SEVERAL else []
    if way.endswith("single-threaded"):  # one device or several, no core pinned
        flags.append(SINGLE_THREAD)
    cmd = [sys.executable, __file__, "--child", way, "--arrays", str(arrays),
           "--steps", str(args.steps), "--repeats", str(args.repeats), "--sizes",
           *map(str, args.sizes)]
    return child_json(cmd, env=with_xla_flags(*flags), pin=way == "one core",
                      what=f"the {way!r} process")


def combine(args, runs: dict, tmp: Path) -> dict:
    """The rounds' medians per case and way, and the split run against the default one."""
    rows = []
    ref = runs["default"][0]
    for c, (case, base) in enumerate(ref["cases"].items()):
        row = {"case": case, "particles": base["particles"], "steps": base["steps"],
               "pair_capacity": base["pair_capacity"], "median_s": {}, "rounds_s": {},
               "first_call_s": {}}
        for way in WAYS:
            meds = [r["cases"][case]["median_s"] for r in runs[way]]
            row["rounds_s"][way] = meds
            row["median_s"][way] = float(np.median(meds))
            row["first_call_s"][way] = [r["cases"][case]["first_call_s"] for r in runs[way]]
        row["particle_steps_per_s"] = {w: base["particles"] * base["steps"] / s
                                       for w, s in row["median_s"].items()}
        one = np.load(tmp / f"{slug('default')}_0.npz")
        dx, df = 0.0, 0.0  # the largest over the split ways
        for way in SEVERAL:
            split = np.load(tmp / f"{slug(way)}_0.npz")
            dx = max(dx, float(np.max(np.abs(one[f"{2 * c}_position"]
                                             - split[f"{2 * c}_position"]))))
            f1, f2 = one[f"{2 * c + 1}_wall_force"], split[f"{2 * c + 1}_wall_force"]
            df = max(df, float(np.max(np.abs(f1 - f2)) / max(np.max(np.abs(f1)), 1e-300)))
        row["max_position_difference_per_radius"] = dx / base["min_radius"]
        row["max_wall_force_difference_relative"] = df
        row["overflowed"] = any(r["cases"][case]["overflowed"] for w in WAYS for r in runs[w])
        cut = runs["domains"][0]["cases"][case]
        row["domains"] = {k: cut[k] for k in ("rows_per_device", "halo", "pair_capacity")}
        row["domains"]["cut_s"] = {w: float(np.median([r["cases"][case]["cut_s"]
                                                       for r in runs[w]]))
                                   for w in ("domains", "domains, single-threaded")}
        row["domains"]["redone"] = [r["cases"][case]["redone"] for w in ("domains",
                                    "domains, single-threaded") for r in runs[w]]
        rows.append(row)
    split = runs["split"][0]
    return {"single_thread_flag": SINGLE_THREAD, "platform": split["platform"],
            "device_kind": split["device_kind"],
            "devices": split["devices"], "cpus": ref["cpus"], "repeats": args.repeats,
            "rounds": args.rounds, "rows": rows}


def write(r: dict) -> str:
    d, prov = r["devices"], r["provenance"]
    md = [f"# One run on {d} devices (written by benchmarks/split_pairs.py; do not edit)",
          "", f"`{r['command']}`, {prov['utc']}, {prov['machine']['cpu']}, "
          f"{prov['machine']['cpu_count']} CPUs, jax {prov['versions']['jax']}, "
          f"{r['platform']} ({r['device_kind']}); 1-minute load average "
          f"{r['load_average_at_start'][0]:.2f} at the start, "
          f"{r['load_average_at_end'][0]:.2f} at the end (a shared machine).", "",
          "The same steps by `engine.advance` after compilation, seven ways, each in a process "
          f"of its own: **default** (one device, XLA's threads on the process's {r['cpus']} "
          f"cores), **single-threaded** (one device, `{SINGLE_THREAD}`), **one core** (one "
          "device, the process pinned to one core, as the peers' "
          f"single-thread runs), **split** ({d} devices, `advance(devices=...)`: each "
          "device holds the whole state and runs the contact law on its share of the listed "
          "pairs, one sum per step), **split, single-threaded** (the same with "
          f"`{SINGLE_THREAD}`: each device's program on one thread), **domains** ({d} devices, "
          "`diffdem.domains.advance` of a run cut beforehand: the spheres in slabs along the "
          "packing's longest extent, each device its slab and halos of its neighbours' nearest "
          "spheres, exchanged after every step; the cut, timed apart, is in its own column) "
          "and "
          "**domains, single-threaded**. Lists refit to 1.15x their entries in every way. "
          "The processes took turns, "
          f"{r['rounds']} rounds of {r['repeats']} timings each; particle-steps/s from the "
          "median over the rounds of each round's median:", "",
          "| case | spheres | steps | pair slots | " + " | ".join(WAYS) + " | best split / "
          "one core | best domains / one core | best domains / default | rows per device "
          "(halo) | pair slots per device | one cut [s] | positions differ by [radii] | wall "
          "forces differ by [relative] |",
          "|---" * (len(WAYS) + 12) + "|"]
    for row in r["rows"]:
        ps = row["particle_steps_per_s"]
        best = max(ps[w] for w in ("split", "split, single-threaded"))
        best_d = max(ps[w] for w in ("domains", "domains, single-threaded"))
        cut = row["domains"]
        md.append(f"| {row['case']} | {row['particles']} | {row['steps']} | "
                  f"{row['pair_capacity']} | " + " | ".join(f"{ps[w]:.3g}" for w in WAYS)
                  + f" | {best / ps['one core']:.2f} | {best_d / ps['one core']:.2f} | "
                  f"{best_d / ps['default']:.2f} | {cut['rows_per_device']} ({cut['halo']}) | "
                  f"{cut['pair_capacity']} | {min(cut['cut_s'].values()):.2g} | "
                  f"{row['max_position_difference_per_radius']:.1g} | "
                  f"{row['max_wall_force_difference_relative']:.1g} |")
    if any(row["overflowed"] or any(row["domains"]["redone"]) for row in r["rows"]):
        md += ["", "**A list overflowed (or a domain's halo was outrun) in one of the runs: the "
               "timings include a redo.**"]
    md += ["", "On a CPU the devices are host devices sharing its cores. Every device runs the "
           "list check, the walls and the integration of all spheres itself: the split divides "
           "the contact law and its scatter, not the rest of the step (the bowl's share of the "
           "rest: benchmarks/results/capacity_cpu.md, 'no pair forces'). The domains divide the "
           "whole step, at the cost of the halos (their rows run the step too) and of three "
           "collectives per step (two exchanges and the halo check's gather; the walls' sum is "
           "a fourth).", ""]
    return "\n".join(md)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--devices", type=int, default=2)
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--sizes", type=int, nargs="*", default=[10_000, 100_000])
    ap.add_argument("--child", choices=WAYS, help=argparse.SUPPRESS)
    ap.add_argument("--arrays", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args)))
        return
    start = os.getloadavg()
    runs = {w: [] for w in WAYS}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for k in range(args.rounds):
            for way in WAYS:
                runs[way].append(run_child(args, way, tmp / f"{slug(way)}_{k}.npz"))
                print(f"round {k + 1}, {way}: " + ", ".join(
                    f"{c} {v['median_s']:.3g} s" for c, v in runs[way][-1]["cases"].items()),
                    file=sys.stderr, flush=True)
        r = combine(args, runs, tmp)
    saved(r, f"split_pairs_{r['platform']}", write, start)


if __name__ == "__main__":
    main()
