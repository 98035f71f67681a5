"""The whole machine on an ensemble of bowls: diffdem's vmapped batch against LIGGGHTS run as one
process per core, each at its best, in one invocation.

    python benchmarks/ensemble.py                       # K = all cores, 0.25 rev after settling
    python benchmarks/ensemble.py --replicas 2 --revolutions 0.05 --settle-time 0.02  # quick

K replicas of the paper's bowl scene (1422 spheres, stiffness x0.01, the command's dt), each the
settle and then ``--revolutions`` of the rod, run three ways one after another:

1. ``liggghts``: K LIGGGHTS processes at once, one thread each (OMP_NUM_THREADS=1), process k
   pinned to core k (benchmarks/peers/run.py's input: the same scene as the peers' runs; every
   process starts from the same packing, so the K runs are copies of one: the same work);
2. ``diffdem_batch``: one ``diffdem bowl --replicas K`` process, the K replicas one vmapped
   batch, XLA's threads over all cores;
3. ``diffdem_processes``: K ``diffdem bowl`` processes at once, process k pinned to core k and
   holding replica k alone (``run.first_replica = k``: the split ensemble of docs/bowl.md).

Throughput = K x 1422 x steps / wall seconds, with the wall time of the slowest process of the
way (each process's own: LIGGGHTS' loop times, diffdem's run without start-up), and diffdem's
also without its compile time (a second run of the scene reads its programs from the persistent
cache). The machine must be otherwise idle: the load average before and after each way is
written beside it. Writes benchmarks/results/ensemble_cpu.json and .md (machine, versions,
command).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"
sys.path.insert(0, str(HERE / "peers"))


def _pinned(core: int, fn, *args):
    """``fn(*args)`` in a thread pinned to ``core`` (its child processes inherit the pin)."""
    out = {}

    def body():
        os.sched_setaffinity(0, {core})
        try:
            out["value"] = fn(*args)
        except Exception as err:  # reported by the caller
            out["error"] = err

    t = threading.Thread(target=body)
    t.start()
    return t, out


def liggghts(k: int, revolutions: float, settle: float) -> dict:
    import run as peers  # benchmarks/peers/run.py

    sc = peers.scene(0.01, revolutions, None, overrides={("run", "settle_time"): settle,
                                                         ("run", "window_start"): 0.0})
    jobs = []
    for core in range(k):
        work = peers.RUNS / f"ensemble_{core}"
        work.mkdir(parents=True, exist_ok=True)
        for stale in work.glob("plan.json"):
            stale.unlink()
        jobs.append(_pinned(core, peers.run_liggghts, sc, work))
    runs = []
    for t, out in jobs:
        t.join()
        if "error" in out:
            raise out["error"]
        r = out["value"]
        runs.append({"loop_s": r["settle_s"] + r["drag_s"], "process_wall_s": r["wall_s"],
                     "steps": r["steps_done"], "version": r["version"],
                     "command": r["command"]})
    return {"steps": sc["steps"], "runs": runs,
            "wall_s": max(r["loop_s"] for r in runs),
            "process_wall_s": max(r["process_wall_s"] for r in runs)}


def _toml(folder: Path, name: str, revolutions: float, settle: float, replicas: int,
          first: int) -> Path:
    p = folder / f"{name}.toml"
    p.write_text(f"[run]\nrevolutions = {revolutions!r}\nwindow_start = 0.0\n"
                 f"window_end = {revolutions!r}\nsettle_time = {settle!r}\n"
                 f"replicas = {replicas}\nfirst_replica = {first}\n")
    return p


def _diffdem(toml: Path, out: Path) -> dict:
    exe = str(Path(sys.executable).with_name("diffdem"))
    done = subprocess.run([exe, "bowl", str(toml), "--json", "--quiet", "--out", str(out)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"diffdem bowl {toml} exited {done.returncode}: "
                           f"{done.stderr.strip()[-400:]}")
    s = json.loads(done.stdout)
    return {"wall_s": s["wall_time_s"], "compile_s": s["compile_time_s"], "steps": s["steps"],
            "replicas": s.get("replicas", 1), "F_n_mean_N": s["F_n_mean_N"]}


def diffdem_batch(k: int, revolutions: float, settle: float, folder: Path) -> dict:
    r = _diffdem(_toml(folder, "batch", revolutions, settle, k, 0), folder / "batch.h5")
    return {"steps": r["steps"], "runs": [r], "wall_s": r["wall_s"],
            "compile_s": r["compile_s"]}


def diffdem_processes(k: int, revolutions: float, settle: float, folder: Path) -> dict:
    jobs = [_pinned(core, _diffdem, _toml(folder, f"replica{core}", revolutions, settle, 1,
                                          core), folder / f"replica{core}.h5")
            for core in range(k)]
    runs = []
    for t, out in jobs:
        t.join()
        if "error" in out:
            raise out["error"]
        runs.append(out["value"])
    slowest = max(runs, key=lambda r: r["wall_s"])
    return {"steps": runs[0]["steps"], "runs": runs, "wall_s": slowest["wall_s"],
            "compile_s": slowest["compile_s"]}


def throughput(k: int, n: int, way: dict) -> dict:
    rate = k * n * way["steps"] / way["wall_s"]
    warm = (None if way.get("compile_s") is None else
            k * n * way["steps"] / (way["wall_s"] - way["compile_s"]))
    return {"particle_steps_per_s": rate, "without_compile": warm}


def write_markdown(doc: dict, path: Path):
    prov = doc["provenance"]
    k, n = doc["replicas"], doc["particles"]
    lines = ["# The machine on an ensemble of bowls (written by benchmarks/ensemble.py; do not "
             "edit)", "", f"`{prov['command']}`, {prov['utc']}, {prov['machine']['cpu']}, "
             f"{prov['machine']['cpu_count']} CPUs, jax {prov['versions']['jax']}", "",
             f"{k} replicas of the paper's bowl ({n} spheres, stiffness x0.01, dt "
             f"{doc['dt_s']:.4g} s), settle {doc['settle_s']:g} s then {doc['revolutions']:g} "
             "revolutions each; throughput = replicas x spheres x steps / wall s of the slowest "
             "process.", "",
             "| way | steps | wall [s] | particle-steps/s | without compiling | vs LIGGGHTS | "
             "load before / after |", "|---|---|---|---|---|---|---|"]
    base = doc["ways"].get("liggghts", {}).get("throughput", {}).get("particle_steps_per_s")
    for name, w in doc["ways"].items():
        t = w["throughput"]
        warm = "–" if t["without_compile"] is None else f"{t['without_compile']:.3g}"
        rel = ("–" if base is None or name == "liggghts" else
               f"{t['particle_steps_per_s'] / base:.2f}"
               + ("" if t["without_compile"] is None else
                  f" / {t['without_compile'] / base:.2f}"))
        lines.append(f"| {name} | {w['steps']} | {w['wall_s']:.1f} | "
                     f"{t['particle_steps_per_s']:.3g} | {warm} | {rel} | "
                     f"{w['load'][0]:.2f} / {w['load'][1]:.2f} |")
    lines += ["", "liggghts: K processes, one thread each, pinned one per core, wall = the "
              "slowest one's loop time. diffdem_batch: one process, the replicas one vmapped "
              "batch over all cores. diffdem_processes: one process per core, replica k alone "
              "(run.first_replica). 'vs LIGGGHTS': the ratio of throughputs (with / without "
              "diffdem's compile time). The load average is the 1-minute one: above the "
              "number of processes running, other work competed."]
    if "liggghts" in doc["ways"]:
        lines += ["", f"LIGGGHTS: {doc['ways']['liggghts']['runs'][0]['version']}."]
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--replicas", type=int, default=len(os.sched_getaffinity(0)),
                    help="K: replicas, one per core (default: the cores this process may use)")
    ap.add_argument("--revolutions", type=float, default=0.25)
    ap.add_argument("--settle-time", type=float, default=0.25)
    ap.add_argument("--ways", nargs="+", default=["liggghts", "diffdem_batch",
                                                   "diffdem_processes"],
                    choices=["liggghts", "diffdem_batch", "diffdem_processes"])
    args = ap.parse_args(argv)
    from diffdem.config import load_bowl_config
    from diffdem.provenance import provenance
    from diffdem.scenes import bowl

    cfg = load_bowl_config(None)
    x, r = bowl.read_packing(bowl.packaged_packing(), None)
    dt, _ = bowl.time_step(cfg, r)
    k = args.replicas
    doc = {"provenance": provenance(argv if argv is not None else sys.argv), "replicas": k,
           "particles": len(r), "dt_s": dt, "settle_s": args.settle_time,
           "revolutions": args.revolutions, "ways": {}}
    out = RESULTS / "ensemble_cpu.json"
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.ways:
            load0 = os.getloadavg()[0]
            print(f"ensemble: {name} ({k} replicas)", file=sys.stderr, flush=True)
            t0 = time.perf_counter()
            if name == "liggghts":
                way = liggghts(k, args.revolutions, args.settle_time)
            elif name == "diffdem_batch":
                way = diffdem_batch(k, args.revolutions, args.settle_time, Path(tmp))
            else:
                way = diffdem_processes(k, args.revolutions, args.settle_time, Path(tmp))
            way["elapsed_s"] = time.perf_counter() - t0
            way["load"] = [load0, os.getloadavg()[0]]
            way["throughput"] = throughput(k, len(r), way)
            doc["ways"][name] = way
            print(f"  {way['throughput']['particle_steps_per_s']:.3g} particle-steps/s",
                  file=sys.stderr, flush=True)
            out.write_text(json.dumps(doc, indent=1) + "\n")  # after every way
    write_markdown(doc, out.with_suffix(".md"))
    print(out.with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
