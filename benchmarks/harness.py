"""What every benchmark needs and none should write again: a child process (pinned to one core
or not, with its own XLA flags) that answers with one JSON line, timers, and the results
writer (JSON and Markdown beside it, with the machine, the versions, the command and the load
average before and after, each file whole or not at all).

A benchmark script then holds only what it measures::

    from harness import child_json, clocked, saved

    def child(args) -> dict: ...           # the measurement, in a process of its own
    r = child_json([sys.executable, __file__, "--child", way], pin=True)
    saved(r, "name_cpu", write_markdown, start)   # results/name_cpu.json and .md
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results"


def pin_to_one_core():
    """In a child before it starts: one core, the lowest the process may use (a single-core
    timing the machine's other work does not share)."""
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})


def child_json(cmd: list[str], *, env: dict | None = None, pin: bool = False,
               cwd: Path | None = None, what: str | None = None, soft: bool = False):
    """Run ``cmd`` (a benchmark's ``--child`` mode) and return the JSON value its last line
    of stdout holds. If it failed: exit with a message naming ``what`` (or the command), or
    with ``soft`` return ``{"error": [its last line of stderr]}`` (a variant that may fail,
    as float32 may, is then a row that says so)."""
    out = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, text=True, cwd=cwd,
                         stderr=subprocess.PIPE if soft else None,
                         preexec_fn=pin_to_one_core if pin else None)
    if out.returncode:
        if soft:
            return {"error": out.stderr.strip().splitlines()[-1:]}
        sys.exit(f"{what or ' '.join(cmd)}: the process failed (exit {out.returncode})")
    return json.loads(out.stdout.strip().splitlines()[-1])


def float32_env() -> dict:
    """The environment of a child that runs diffdem in float32 (set before it imports)."""
    return dict(os.environ, DIFFDEM_PRECISION="float32")


def with_xla_flags(*flags: str) -> dict:
    """The environment with ``flags`` added to XLA_FLAGS (a child's, before JAX starts)."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = " ".join([env.get("XLA_FLAGS", ""), *flags]).strip()
    return env


def clocked(go, repeats: int):
    """``go()`` once (compiling: its time) and ``repeats`` times more: (the first call's
    seconds, the others', the last result)."""
    t0 = time.perf_counter()
    go()
    first = time.perf_counter() - t0
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = go()
        times.append(time.perf_counter() - t0)
    return first, times, out


def in_turn(calls: dict, repeats: int) -> dict:
    """Each of ``calls`` (name -> a function that blocks on its result), ``repeats`` rounds of
    one call each in turn (a shared machine's slow spells then fall on every variant alike):
    name -> its seconds per call."""
    times = {name: [] for name in calls}
    for _ in range(repeats):
        for name, go in calls.items():
            t0 = time.perf_counter()
            go()
            times[name].append(time.perf_counter() - t0)
    return times


def median_time(fn, repeats: int, warm: bool = True) -> tuple[float, list]:
    """The median of ``repeats`` timings of ``fn()`` (which blocks on its result) and all of
    them, after one untimed call (``warm``: the compilation) unless the caller made it."""
    import numpy as np

    if warm:
        fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)), ts


def provenance_line(r: dict) -> str:
    """One Markdown line: the command, when, the CPU, its count, the JAX version and the load
    average before and after (the machine is shared)."""
    p = r["provenance"]
    load = ""
    if "load_average_at_start" in r:
        load = (f"; 1-minute load average {r['load_average_at_start'][0]:.2f} at the start, "
                f"{r['load_average_at_end'][0]:.2f} at the end (a shared machine)")
    return (f"`{r['command']}`, {p['utc']}, {p['machine']['cpu']}, "
            f"{p['machine']['cpu_count']} CPUs, jax {p['versions']['jax']}{load}.")


def heading(title: str, script: str, r: dict) -> list[str]:
    """The first lines of a results page: its title, who wrote it, :func:`provenance_line`."""
    return [f"# {title} (written by benchmarks/{script}; do not edit)", "", provenance_line(r),
            ""]


def saved(r: dict, name: str, write, start=None) -> None:
    """``r`` with what produced it (machine, versions, command, the load average at ``start``
    and now) written to results/``name``.json and, through ``write(r)`` (Markdown text),
    ``name``.md; the Markdown is printed too."""
    from diffdem.io._atomic import replacing
    from diffdem.provenance import provenance

    r["provenance"] = provenance(sys.argv)
    if start is not None:
        r["load_average_at_start"] = start
    r["load_average_at_end"] = os.getloadavg()
    r["command"] = " ".join([Path(sys.executable).name, *sys.argv])
    RESULTS.mkdir(exist_ok=True)
    stem = RESULTS / name
    with replacing(stem.with_suffix(".json")) as tmp:
        tmp.write_text(json.dumps(r, indent=2) + "\n")
    md = write(r)
    with replacing(stem.with_suffix(".md")) as tmp:
        tmp.write_text(md)
    print(md)
