"""What a derivative of the bowl's window-mean force costs, against the forward run alone.

From the state benchmarks/bowl_speed.py saved at the end of its whole-scene run (the dragged
bed, rod turning; benchmarks/results/bowl_speed_state.npz), the output is the window mean of
F_n, F_t, F_z on the rod over ``L`` steps (``diffdem.sensitivity.bowl.segment_outputs``, the
function `diffdem sensitivity bowl` differentiates) and the derivative is taken with respect to
contact parameters (friction_cs first) in two ways:

* forward mode (``jax.jacfwd``, one tangent per parameter, carried beside the state through the
  scan): no tape, memory independent of ``L``; its cost grows with the number of parameters;
* reverse mode (``jax.grad`` of F_n), each record of ``every`` ~ sqrt(L) steps rematerialised
  (``engine.rollout(checkpoint=True)``): one pass per output for any number of parameters.

Forward mode for one parameter and reverse mode are also timed with the contact law's
barriers off (``compilation.tangent_barriers(False)``: the pair geometry and law computed in
no cond, the walls' law without tangent barriers; the derivative as XLA:CPU fuses it by
itself, which recomputes the law's tangent per vector component), to keep what they gain
measured.

Each program is compiled first (compile time apart), then all are timed in turn, interleaved,
``--repeats`` times (the machine is shared: the ratios to the forward run come from one run);
XLA's memory analysis gives each compiled program's temporary buffers. The derivatives of
F_n with respect to friction_cs from the three programs are compared (they are one quantity).
Writes benchmarks/results/bowl_gradient_<platform>.{json,md} after every horizon, with the
machine, versions and command.

    python benchmarks/bowl_speed.py                         # once: the state to start from
    python benchmarks/bowl_gradient.py [--horizons 200 1000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

FIRST = "contact.friction_cs"
#: the parameter sets forward mode is timed with (reverse mode takes the largest)
SETS = {1: (FIRST,), 3: (FIRST, "contact.friction_cc", "contact.restitution_cs")}
NO_BARRIER = "no tangent barrier"


def unbarred(fn):
    """``fn`` traced with the contact law's tangent barriers off."""
    from diffdem import compilation

    def run(*args, **kwargs):
        with compilation.tangent_barriers(False):
            return fn(*args, **kwargs)
    return run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizons", type=int, nargs="+", default=[200, 1000])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    if min(args.horizons) < 10 or args.repeats < 1:
        ap.error("--horizons must be >= 10 steps and --repeats >= 1")

    import jax
    import jax.numpy as jnp
    import numpy as np
    from bowl_speed import STATE, _setup

    from diffdem import compilation
    from diffdem.config import load_bowl_config
    from diffdem.provenance import provenance
    from diffdem.scenes import bowl
    from diffdem.sensitivity.bowl import DEFAULT_PARAMETERS, parameter_values, segment_outputs

    if not STATE.is_file():
        sys.exit(f"{STATE} is missing: run benchmarks/bowl_speed.py first")
    d = np.load(STATE)
    scale = float(d["stiffness_scale"])
    cfg = load_bowl_config(None, {("run", "stiffness_scale"): scale})
    _, _, _, rod = bowl.build(cfg, d["position"], d["radius"])
    sets = dict(SETS)
    sets[len(DEFAULT_PARAMETERS) - 1] = tuple(p for p in DEFAULT_PARAMETERS if p != "rod.speed")
    biggest = sets[max(sets)]
    omega = cfg["rod"]["speed"] / cfg["rod"]["axis_distance"]
    opts = compilation.xla_options() or None  # the engine's (what diffdem's own programs use)
    out_json = HERE / "results" / f"bowl_gradient_{jax.default_backend()}.json"
    doc = {"provenance": provenance(argv if argv is not None else sys.argv),
           "particles": len(d["radius"]), "stiffness_scale": scale, "dt_s": float(d["dt"]),
           "parameters": {str(k): list(v) for k, v in sets.items()}, "horizons": [],
           "complete": False}

    for length in args.horizons:
        every = max(1, round(math.sqrt(length)))
        length = length // every * every
        factor = 1.15
        while True:  # lists refit as `diffdem bowl` does, with more room while they overflow
            params, sim, _, _ = _setup(STATE, factor=factor)
            theta_all = {n: jnp.asarray(v, float)
                         for n, v in parameter_values(cfg, biggest).items()}

            def fn(theta, checkpoint=False, sim=sim, params=params, length=length,
                   every=every):
                return segment_outputs(sim, params, theta, scale, omega,
                                       cfg["run"]["settle_time"], rod, length, every,
                                       checkpoint=checkpoint)

            value = jax.jit(fn, compiler_options=opts)
            t0 = time.perf_counter()
            y, over = jax.block_until_ready(value({FIRST: theta_all[FIRST]}))
            first_s = time.perf_counter() - t0
            if not bool(over):
                break
            if factor > 2.0:
                raise RuntimeError("the lists overflowed even at twice their counts")
            factor *= 1.15
        programs = {"forward": (value, {FIRST: theta_all[FIRST]})}
        for k, names in sets.items():
            programs[f"forward mode, {k} parameter{'s' if k > 1 else ''}"] = (
                jax.jit(jax.jacfwd(fn, has_aux=True), compiler_options=opts),
                {n: theta_all[n] for n in names})
        programs[f"reverse mode (checkpointed), {len(biggest)} parameters, F_n only"] = (
            jax.jit(jax.grad(lambda th: fn(th, True)[0][0]), compiler_options=opts), theta_all)
        programs[f"forward mode, 1 parameter, {NO_BARRIER}"] = (
            jax.jit(jax.jacfwd(unbarred(fn), has_aux=True), compiler_options=opts),
            {FIRST: theta_all[FIRST]})
        programs[f"reverse mode (checkpointed), {len(biggest)} parameters, F_n only, "
                 f"{NO_BARRIER}"] = (
            jax.jit(jax.grad(unbarred(lambda th: fn(th, True)[0][0])), compiler_options=opts),
            theta_all)
        rows = {}
        for name, (prog, th) in programs.items():
            t0 = time.perf_counter()
            compiled = prog.lower(th).compile()
            mem = compiled.memory_analysis()
            jax.block_until_ready(prog(th))
            rows[name] = {"compile_and_first_s": (first_s if prog is value
                                                  else time.perf_counter() - t0), "times_s": [],
                          "temp_MiB": (mem.temp_size_in_bytes / 2**20
                                       if mem is not None else None)}
        results = {}
        for _ in range(args.repeats):
            for name, (prog, th) in programs.items():
                t0 = time.perf_counter()
                res = jax.block_until_ready(prog(th))
                rows[name]["times_s"].append(time.perf_counter() - t0)
                results[name] = res
        # dF_n/dmu_cs from each derivative program: one quantity
        grads = {}
        for name, res in results.items():
            if name.startswith("forward mode"):
                jac, over = res
                if bool(over):
                    raise RuntimeError(f"{name}: the lists overflowed")
                grads[name] = float(jac[FIRST][0])
            elif name.startswith("reverse"):
                grads[name] = float(res[FIRST])
        ref = grads["forward mode, 1 parameter"]
        fwd = statistics.median(rows["forward"]["times_s"])
        for name, r in rows.items():
            r["median_s"] = statistics.median(r["times_s"])
            r["best_s"] = min(r["times_s"])
            r["vs_forward"] = r["median_s"] / fwd
            if name in grads:
                r["dFn_dmu_cs_N"] = grads[name]
                r["relative_to_forward_mode_1"] = abs(grads[name] - ref) / max(abs(ref), 1e-300)
        doc["horizons"].append({"steps": length, "every": every, "list_factor": factor,
                                "F_n_mean_N": float(y[0]), "programs": rows})
        out_json.write_text(json.dumps(doc, indent=2))
        write_markdown(doc, out_json.with_suffix(".md"))
        print(f"L = {length}: " + ", ".join(f"{n} {r['vs_forward']:.2f}x"
                                            for n, r in rows.items()), flush=True)
    doc["pair_law_tangents"] = pair_law_tangents(args.repeats)
    doc["complete"] = True
    out_json.write_text(json.dumps(doc, indent=2))
    write_markdown(doc, out_json.with_suffix(".md"))
    print(f"wrote {out_json}")
    return 0


def pair_law_tangents(repeats: int, evals: int = 100) -> dict:
    """Where a tangent of the pair forces spends its time: ``forces._listed_forces`` (the law
    on the dragged bed's touching pairs, their rows added by one scatter) evaluated ``evals``
    times in a loop, forward and with a tangent in one of the state's fields (the others
    held, so their tangents are symbolic zeros), microseconds per evaluation."""
    from dataclasses import replace

    import jax
    import jax.numpy as jnp
    import numpy as np
    from bowl_speed import STATE, _setup

    from diffdem import compilation, forces, integrate
    from diffdem import neighbors as nb

    params, sim, state, model = _setup(STATE)
    layout = nb.layout_with(sim.layout, sim.nbrs, sim.spec.lists)
    tab = integrate.material_tables(params, model)
    b0 = integrate.bodies_of(state, params, layout, model)
    i, j = np.asarray(layout.pair_i), np.asarray(layout.pair_j)
    touch = np.asarray(forces.overlap(b0, i, j)[2]) > 0
    i, j = jnp.asarray(i[touch]), jnp.asarray(j[touch])
    spring = jnp.asarray(np.asarray(state.pair_spring)[touch])
    n = state.position.shape[0]

    def law(st, sp, i, j):
        b = integrate.bodies_of(st, params, layout, model)
        pf = forces._listed_forces(b, tab, i, j, sp, model)
        rows = jnp.zeros((n, 6)).at[jnp.concatenate([k for k, _ in pf.rows])].add(
            jnp.concatenate([v for _, v in pf.rows]))
        return rows, pf.spring

    def looped(field):
        def run(st, spring, i, j):  # the list an argument, as in the engine: XLA cannot fold
            # the conds on its first index that keep the law's parts apart
            def body(_, acc):  # the state moves by a negligible amount: nothing is hoisted
                st1 = replace(st, position=st.position + 1e-300 * acc[:, :3])
                if field is None:
                    return acc + law(st1, spring, i, j)[0]
                x0 = spring if field == "pair_spring" else getattr(st1, field)

                def f(x):
                    if field == "pair_spring":
                        return law(st1, x, i, j)
                    return law(replace(st1, **{field: x}), spring, i, j)

                out, tan = jax.jvp(f, (x0,), (jnp.ones_like(x0),))
                return acc + out[0] + 1e-300 * tan[0]
            return jax.lax.fori_loop(0, evals, body, jnp.zeros((n, 6)))
        return jax.jit(run, compiler_options=compilation.xla_options() or None)

    fields = (None, "position", "velocity", "spin", "pair_spring")
    progs = {f: looped(f) for f in fields}
    with compilation.tangent_barriers(False):  # traced now, barriers off
        progs["position, " + NO_BARRIER] = looped("position")
        jax.block_until_ready(progs["position, " + NO_BARRIER](state, spring, i, j))
    for prog in progs.values():
        jax.block_until_ready(prog(state, spring, i, j))
    times = {f: [] for f in progs}
    for _ in range(repeats):
        for f, prog in progs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(prog(state, spring, i, j))
            times[f].append((time.perf_counter() - t0) / evals * 1e6)
    med = {("forward" if f is None else f): statistics.median(t) for f, t in times.items()}
    return {"touching_pairs": int(touch.sum()), "us_per_evaluation": med,
            "vs_forward": {k: v / med["forward"] for k, v in med.items()}}


def summary(h: dict) -> str:
    """One horizon's costs in words: forward mode's cost per parameter against reverse mode's."""
    progs = {n: r for n, r in h["programs"].items() if NO_BARRIER not in n}
    fm = {int(n.split(", ")[1].split()[0]): r["vs_forward"]
          for n, r in progs.items() if n.startswith("forward mode")}
    rev = next(r["vs_forward"] for n, r in progs.items() if n.startswith("reverse"))
    off = {n.split(",")[0]: r["vs_forward"] for n, r in h["programs"].items() if NO_BARRIER in n}
    k1, kn = min(fm), max(fm)
    per = (fm[kn] - fm[k1]) / (kn - k1)
    more = [k for k in range(1, 100) if fm[k1] + per * (k - k1) > rev]
    return (f"Value and derivative for one parameter by forward mode: {fm[k1]:.2f}x the "
            f"forward run; each further parameter adds ~{per:.2f}x; reverse mode "
            f"{rev:.2f}x for any number of parameters (one output). Forward mode is the "
            "cheaper below " + (f"{more[0]} parameters." if more else "100 parameters.")
            + (" Without the contact law's tangent barriers: forward mode (1 parameter) "
               f"{off['forward mode']:.2f}x, reverse mode "
               f"{off['reverse mode (checkpointed)']:.2f}x." if len(off) == 2 else ""))


def write_markdown(doc: dict, path: Path):
    p = doc["provenance"]
    lines = ["# Cost of a derivative of the bowl's window-mean force (written by "
             "benchmarks/bowl_gradient.py; do not edit)", "",
             f"`{p['command']}`, {p['utc']}, {p['machine']['cpu']}, "
             f"{p['machine']['cpu_count']} CPUs, jax {p['versions']['jax']}"
             + ("" if doc["complete"] else " (incomplete: the run has not finished)"), "",
             f"{doc['particles']} spheres at stiffness x{doc['stiffness_scale']:g}, dt "
             f"{doc['dt_s']:.4g} s, from the dragged bed; the output is the mean F_n, F_t, F_z "
             "on the rod over L steps. Times: median of the interleaved repeats, compile "
             "apart; temporaries: XLA's memory analysis of the compiled program.", ""]
    for h in doc["horizons"]:
        lines += [f"L = {h['steps']} steps (records of {h['every']}; F_n = "
                  f"{h['F_n_mean_N']:.4f} N)", "",
                  "| program | median [s] | × forward | temporaries [MiB] | compile + first [s] "
                  "| dF_n/dmu_cs [N] | vs forward mode, 1 parameter |",
                  "|---|---|---|---|---|---|---|"]
        for name, r in h["programs"].items():
            g = r.get("dFn_dmu_cs_N")
            lines.append(
                f"| {name} | {r['median_s']:.3g} | {r['vs_forward']:.2f} | "
                f"{'–' if r['temp_MiB'] is None else format(r['temp_MiB'], '.1f')} | "
                f"{r['compile_and_first_s']:.1f} | {'–' if g is None else format(g, '.6g')} | "
                f"{'–' if g is None else format(r['relative_to_forward_mode_1'], '.1e')} |")
        lines += ["", summary(h), ""]
    t = doc.get("pair_law_tangents")
    if t:
        lines += [f"The pair law alone ({t['touching_pairs']} touching pairs of the dragged bed, "
                  "its rows added by one scatter), forward and with a tangent in one field "
                  "of the state (the others held):", "",
                  "| tangent in | us per evaluation | × forward |", "|---|---|---|"]
        for k, us in t["us_per_evaluation"].items():
            lines.append(f"| {k} | {us:.0f} | {t['vs_forward'][k]:.2f} |")
        lines += ["", "A tangent in the positions reaches the contact normal and the overlap, "
                  "and through them every term of the law; one in the velocities, spins or "
                  "springs reaches fewer. Without the tangent barriers XLA:CPU fuses the law's "
                  "tangent into each consumer and recomputes it per vector component.", ""]
    path.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())
