"""Where each method fails, and how diffdem reports it: the stability map.

    python benchmarks/stability.py [--quick] [--report-only]

Every case is one ceramic sphere (r = 3 mm) hitting a steel plane with no gravity, run by the
general engine (``engine.simulate``) in 20 chunks with ``health.check`` after each (against the
start state), as ``diffdem bowl`` checks its chunks; the records of every step give what the
checks do not see (the largest overlap between chunk ends, a centre past the plane). Panels:

* **time step**: dt = t_c / n for n from 200 down to 0.2 (1 m/s, e = 0.68), the restitution
  error against n, and what stopped the run. ``scales.check_time_step`` already refuses n < 10
  at input (commands) and warns under 40; the panel shows what the engine does past that.
* **soft contacts**: Young's moduli scaled by 1 ... 1e-8 at 0.1, 1 and 3 m/s (dt = t_c / 50):
  the largest overlap against the undamped Hertz closed form, and where ``health`` refuses it
  (over ``health.MAX_OVERLAP`` of a radius).
* **restitution e -> 0 and e -> 1**: the measured restitution against the target from 0.001 to
  0.999 at 50 and 200 steps per contact, with tension allowed and clamped (each variant maps e
  to its own damping coefficient, ``diffdem.restitution``).
* **float32 positions**: the relative error of the Hertz force k delta^1.5 of a sphere resting
  at depth delta on a plane at height x above the origin, float32 against float64 (a child
  process with DIFFDEM_PRECISION=float32), against ``Health.overlap_ulps``: where the warning under
  ``health.MIN_OVERLAP_ULPS`` sits.
* **list overflow**: a 4 x 4 x 4 lattice falling onto the plane from lists sized for the
  loose start (capacity 1.0x): the engine's overflow flag and redone chunks, and the end state
  against lists with room to spare (3x).
* **gradient horizon**: read from benchmarks/results/gradient_horizon_cpu.json (written by
  benchmarks/gradient_horizon.py, not rerun here): the naive reverse-mode derivative of the
  bowl's mean force against central differences as the horizon grows.

Writes benchmarks/results/stability_cpu.{json,md,png} with the machine, versions and command.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from harness import child_json, float32_env

RESULTS = Path(__file__).resolve().parent / "results"
R = 3e-3
CHUNKS = 20
#: steps per contact time of the time-step panel
CONTACT_STEPS = (200, 100, 50, 20, 10, 5, 3, 2, 1, 0.5, 0.2)
SCALES = (1.0, 1e-2, 1e-4, 1e-6, 1e-8)
SPEEDS = (0.1, 1.0, 3.0)
RESTITUTIONS = (0.001, 0.01, 0.05, 0.1, 0.3, 0.68, 0.9, 0.99, 0.999)
#: depths and plane heights (distances from the origin) of the float32 panel
DEPTHS = tuple(10.0 ** k for k in (-9.5, -9, -8.5, -8, -7.5, -7, -6.5, -6, -5.5, -5))
DISTANCES = (0.01, 0.05, 0.25)


def _materials(scale: float):
    from diffdem.materials import CERAMIC, STEEL, Material

    return tuple(Material(m.youngs_modulus * scale, m.poisson_ratio, m.density, name=m.name)
                 for m in (CERAMIC, STEEL))


def _impact(scale: float, speed: float):
    """The undamped Hertz impact of the sphere on the plane (closed form: duration, overlap)."""
    from diffdem.contact import hertz_stiffness
    from diffdem.materials import effective_modulus, sphere_mass
    from diffdem.scales import hertz_impact

    c, s = _materials(scale)
    kn = hertz_stiffness(effective_modulus(c.youngs_modulus, c.poisson_ratio,
                                           s.youngs_modulus, s.poisson_ratio), R)
    return hertz_impact(sphere_mass(R, c.density), kn, speed)


def contact_time(scale: float = 1.0, speed: float = 1.0) -> float:
    """Undamped Hertz contact time of the sphere on the plane, s."""
    return float(_impact(scale, speed).duration)


def hertz_overlap(scale: float, speed: float) -> float:
    """Undamped Hertz largest overlap, m."""
    return float(_impact(scale, speed).delta_max)


def _verdict(err) -> str:
    text = str(err)
    for key, name in (("non-finite", "non-finite state"), ("energy grew", "energy growth"),
                      ("moves at", "speed beyond the run's scale"),
                      ("overlap of", "overlap too large"),
                      ("resolves the shortest contact", "contact under-resolved")):
        if key in text:
            return name
    return "refused: " + text.splitlines()[0][:80]


def impact(dt: float, speed: float = 1.0, scale: float = 1.0, restitution: float = 0.68,
           tension: str = "allow", contact_times: float = 2.0) -> dict:
    """One sphere onto the plane, checked every chunk; what it measured and what stopped it."""
    import numpy as np

    from diffdem import engine, health
    from diffdem.errors import InputError, SimulationError
    from diffdem.integrate import Model, Params
    from diffdem.walls import Plane

    tc = contact_time(scale, speed)
    e = restitution
    gap = 0.25 * speed * tc  # the contact begins a quarter of a contact time in
    steps = max(CHUNKS * 2, math.ceil((gap / speed + contact_times * tc) / dt))
    per = math.ceil(steps / CHUNKS)
    row = {"dt_s": dt, "steps_per_contact": tc / dt, "speed_m_s": speed, "stiffness_scale": scale,
           "restitution": e, "tension": tension, "contact_time_s": tc}
    try:
        params = Params.of([R], _materials(scale), [[e, e], [e, e]], [[0.3, 0.3], [0.3, 0.3]],
                           gravity=(0.0, 0.0, 0.0), walls=(Plane.make(),))
        run = engine.setup(np.array([[0.0, 0.0, R + gap]]), params, [0], [1],
                           Model(dt=dt, tension=tension),
                           velocity=np.array([[0.0, 0.0, -speed]]))
    except (InputError, ValueError) as err:
        row.update(verdict="refused at input: " + str(err).splitlines()[0][:100], detected=True)
        return row
    start = health.health(run, params)
    z, vz, verdict, chunk = [], [], "passed", None
    for k in range(CHUNKS):
        run, rec = engine.simulate(run, params, per, 1)
        z.append(np.asarray(rec.position)[:, 0, 2])
        vz.append(np.asarray(rec.velocity)[:, 0, 2])
        try:
            health.check(run, params, reference=start)
        except SimulationError as err:
            verdict, chunk = _verdict(err), k
            break
    z, vz = np.concatenate(z), np.concatenate(vz)
    finite = np.isfinite(z) & np.isfinite(vz)
    zf = z[finite]
    overlap = float(max(0.0, np.max(R - zf))) / R if zf.size else float("nan")
    row.update(verdict=verdict, detected=verdict != "passed", stopped_at_chunk=chunk,
               max_overlap=overlap, centre_past_plane=bool(zf.size and np.min(zf) < 0),
               restitution_measured=_rebound(z, vz, speed))
    row["restitution_error"] = (None if row["restitution_measured"] is None
                                else row["restitution_measured"] / e - 1)
    return row


def _rebound(z, vz, speed):
    """Rebound speed / impact speed: the velocity one record after the centre first rises
    past z = r after the contact (no force acts from then on); None without a rebound."""
    import numpy as np

    touched = np.nonzero(z < R)[0]
    if not touched.size:
        return None
    after = touched[0] + np.nonzero((z[touched[0]:] >= R) & (vz[touched[0]:] > 0))[0]
    if not after.size or after[0] + 1 >= len(z) or not np.isfinite(vz[after[0] + 1]):
        return None
    return float(vz[after[0] + 1] / speed)


def time_step_rows(quick: bool) -> list[dict]:
    tc = contact_time()
    ns = CONTACT_STEPS[::3] if quick else CONTACT_STEPS
    return [impact(tc / n) for n in ns]


def soft_rows(quick: bool) -> list[dict]:
    rows = []
    for s in (SCALES[::2] if quick else SCALES):
        for v in (SPEEDS[1:2] if quick else SPEEDS):
            row = impact(contact_time(s, v) / 50, speed=v, scale=s)
            row["hertz_overlap"] = hertz_overlap(s, v) / R
            rows.append(row)
    return rows


def restitution_rows(quick: bool) -> list[dict]:
    tc = contact_time()
    rows = []
    for tension in ("allow", "clamp"):
        for n in (50, 200):
            for e in (RESTITUTIONS[::4] if quick else RESTITUTIONS):
                rows.append(impact(tc / n, restitution=e, tension=tension, contact_times=6.0))
    return rows


def float32_child(quick: bool) -> None:
    """In a DIFFDEM_PRECISION=float32 process: the wall overlap and overlap_ulps of a sphere
    placed at depth d in a plane at height x (the positions as float32)."""
    import numpy as np

    from diffdem import engine, health
    from diffdem.integrate import Model, Params
    from diffdem.walls import Plane

    out = []
    for x0 in DISTANCES:
        params = Params.of([R], _materials(1.0), [[0.68, 0.68], [0.68, 0.68]],
                           [[0.3, 0.3], [0.3, 0.3]], walls=(Plane.make(point=(0.0, 0.0, x0)),))
        for d in (DEPTHS[::3] if quick else DEPTHS):
            pos = np.array([[0.0, 0.0, x0 + R - d]])
            run = engine.setup(pos, params, [0], [1], Model(dt=1e-8))
            h = health.health(run, params)
            delta = float(np.asarray(params.walls[0].contact(
                run.state.position, params.radius * np.ones(1, np.float32), 0.0).delta)[0])
            out.append({"distance_m": x0, "depth_m": d, "delta_float32_m": delta,
                        "overlap_ulps": h.overlap_ulps,
                        "dtype": str(np.asarray(run.state.position).dtype)})
    print(json.dumps(out))


def float32_rows(quick: bool) -> list[dict]:
    cmd = [sys.executable, __file__, "--child-float32"] + (["--quick"] if quick else [])
    rows = child_json(cmd, env=float32_env())
    from diffdem.health import MIN_OVERLAP_ULPS

    for row in rows:  # the exact depth is the float64 one asked for
        row["force_error"] = (max(row["delta_float32_m"], 0.0) / row["depth_m"]) ** 1.5 - 1
        row["warned"] = row["overlap_ulps"] < MIN_OVERLAP_ULPS
    return rows


def overflow_row() -> dict:
    """A 4x4x4 lattice (gaps 0.2 r) falling 5 mm onto the plane at the drop's stiffness x0.01:
    lists sized 1.0x the loose start's counts against 3x."""
    import numpy as np

    from diffdem import engine
    from diffdem.integrate import Model, Params
    from diffdem.walls import Plane

    g = np.arange(4) * 2.2 * R
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + [0, 0, R + 5e-3]
    rng = np.random.default_rng(0)
    x = x + rng.uniform(-0.05 * R, 0.05 * R, x.shape)
    params = Params.of(np.full(len(x), R), _materials(0.01), [[0.68, 0.68], [0.68, 0.68]],
                       [[0.3, 0.3], [0.3, 0.3]], walls=(Plane.make(),))
    dt = contact_time(0.01, 1.0) / 50
    steps = int(0.06 / dt)  # until the lattice has landed and collapsed
    out = {}
    for name, factor in (("tight", 1.0), ("ample", 3.0)):
        run = engine.setup(x, params, np.zeros(len(x), int), [1], Model(dt=dt),
                           capacity_factor=factor)
        cap0 = run.spec.lists.pair_capacity
        t = time.perf_counter()
        end, _, redone = engine.advance(run, params, steps, 1, particles=False)
        out[name] = {"capacity_factor": factor, "pair_capacity_start": int(cap0),
                     "pair_capacity_end": int(end.spec.lists.pair_capacity),
                     "redone_chunks": int(redone), "wall_s": time.perf_counter() - t,
                     "position": np.asarray(end.state.position)}
    diff = float(np.max(np.abs(out["tight"]["position"] - out["ample"]["position"])))
    for v in out.values():
        del v["position"]
    return {"dt_s": dt, "steps": steps, "spheres": len(x), **out,
            "max_position_difference_m": diff,
            "verdict": "detected and redone" if out["tight"]["redone_chunks"] else "no overflow"}


def horizon_rows() -> dict | None:
    path = RESULTS / "gradient_horizon_cpu.json"
    if not path.is_file():
        return None
    d = json.loads(path.read_text())
    return {"source": "benchmarks/results/gradient_horizon_cpu.json ("
                      + d.get("command", "benchmarks/gradient_horizon.py") + ")",
            "dt_s": d["dt_s"],
            "naive": [{k: r[k] for k in ("horizon_steps", "reverse_mode", "central_difference")}
                      for r in d["naive"]]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer cases (a smoke test)")
    ap.add_argument("--report-only", action="store_true",
                    help="rewrite the .md and .png from benchmarks/results/stability_cpu.json")
    ap.add_argument("--child-float32", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child_float32:
        float32_child(args.quick)
        return
    if args.report_only:
        write(json.loads((RESULTS / "stability_cpu.json").read_text()))
        return
    import diffdem  # noqa: F401  (float64)
    from diffdem import health
    from diffdem.provenance import provenance
    from diffdem.scales import check_time_step

    t0 = time.perf_counter()
    result = {"provenance": provenance(), "command": " ".join([Path(sys.executable).name,
                                                                *sys.argv]),
              "scene": f"one ceramic sphere (r = {R * 1e3:g} mm) onto a steel plane, no gravity",
              "checks": {"max_overlap": health.MAX_OVERLAP,
                         "min_overlap_ulps": health.MIN_OVERLAP_ULPS,
                         "energy_slack": health.ENERGY_SLACK,
                         "input_refuses_below_steps_per_contact":
                             check_time_step.__kwdefaults__["refuse_below"],
                         "input_warns_below_steps_per_contact":
                             check_time_step.__kwdefaults__["warn_below"]}}
    for key, fn in (("time_step", time_step_rows), ("soft", soft_rows),
                    ("restitution", restitution_rows), ("float32", float32_rows)):
        result[key] = fn(args.quick)
        print(f"{key}: {len(result[key])} cases", flush=True)
    result["overflow"] = overflow_row()
    result["gradient_horizon"] = horizon_rows()
    result["wall_s"] = time.perf_counter() - t0
    write(result)


def _fmt(x, spec=".3g", missing="-"):
    return missing if x is None else format(x, spec)


def write(result: dict) -> None:
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "stability_cpu.json").write_text(json.dumps(result, indent=2) + "\n")
    plot(result, RESULTS / "stability_cpu.png")
    c = result["checks"]
    md = ["# Where methods fail, and how diffdem reports it", "",
          f"Written by `{result['command']}` ({result['wall_s']:.0f} s). Scene: "
          f"{result['scene']}; `health.check` after each of {CHUNKS} chunks. Chart: "
          "`stability_cpu.png`.", "",
          "## Time step (1 m/s, e = 0.68)", "",
          f"Input checks (commands) refuse fewer than {c['input_refuses_below_steps_per_contact']}"
          f" steps per contact and warn under {c['input_warns_below_steps_per_contact']}; the "
          "engine itself:", "",
          "| steps per contact | restitution error | largest overlap / r | verdict |",
          "|---|---|---|---|"]
    for r in result["time_step"]:
        md.append(f"| {r['steps_per_contact']:.3g} | {_fmt(r.get('restitution_error'), '.2e')} "
                  f"| {_fmt(r.get('max_overlap'))} | {r['verdict']} |")
    md += ["", f"## Soft contacts (dt = t_c / 50; refused over {c['max_overlap']:g} of a radius)",
           "", "| stiffness scale | speed [m/s] | overlap / r | Hertz closed form | centre past "
           "plane | verdict |", "|---|---|---|---|---|---|"]
    for r in result["soft"]:
        md.append(f"| {r['stiffness_scale']:g} | {r['speed_m_s']:g} | {_fmt(r.get('max_overlap'))}"
                  f" | {r['hertz_overlap']:.3g} | {r.get('centre_past_plane', '-')} | "
                  f"{r['verdict']} |")
    md += ["", "## Restitution from 0.001 to 0.999", "",
           "| tension | steps per contact | target e | measured e | relative error | verdict |",
           "|---|---|---|---|---|---|"]
    for r in result["restitution"]:
        md.append(f"| {r['tension']} | {r['steps_per_contact']:.0f} | {r['restitution']:g} | "
                  f"{_fmt(r.get('restitution_measured'), '.5g', 'no rebound')} | "
                  f"{_fmt(r.get('restitution_error'), '.2e')} | {r['verdict']} |")
    md += ["", "\"no rebound\": the sphere had not left the plane within six contact times "
           "(the clamped law near its largest damping coefficient holds it far longer)."]
    md += ["", f"## Float32 positions (warned under {c['min_overlap_ulps']:g} ulps)", "",
           "| plane height [m] | depth [m] | overlap [ulps] | force error | warned |",
           "|---|---|---|---|---|"]
    for r in result["float32"]:
        md.append(f"| {r['distance_m']:g} | {r['depth_m']:.3g} | {r['overlap_ulps']:.3g} | "
                  f"{r['force_error']:.2e} | {r['warned']} |")
    o = result["overflow"]
    md += ["", "## List overflow", "",
           f"{o['spheres']} spheres, {o['steps']} steps of {o['dt_s']:.3g} s: lists at 1.0x the "
           f"start's counts ({o['tight']['pair_capacity_start']} pair slots) overflowed and were "
           f"redone {o['tight']['redone_chunks']} time(s), ending at "
           f"{o['tight']['pair_capacity_end']} slots; the end positions differ from a run with 3x "
           f"room by at most {o['max_position_difference_m']:.3g} m ({o['verdict']})."]
    gh = result.get("gradient_horizon")
    if gh:
        md += ["", "## Gradient horizon (bowl, from " + gh["source"] + ")", "",
               "| horizon [steps] | reverse mode | central difference |", "|---|---|---|"]
        for r in gh["naive"]:
            cd = r["central_difference"]
            cd = ", ".join(f"{k}: {v:.3g}" for k, v in cd.items()) if isinstance(cd, dict) \
                else _fmt(cd)
            md.append(f"| {r['horizon_steps']} | {r['reverse_mode']:.3g} | {cd} |")
    md += ["", f"Machine: {result['provenance']['machine']}", "",
           f"Versions: {result['provenance']['versions']}", ""]
    (RESULTS / "stability_cpu.md").write_text("\n".join(md))
    print("\n".join(md))


COLOURS = {"passed": "tab:green", "energy growth": "tab:red", "non-finite state": "black",
           "overlap too large": "tab:orange", "speed beyond the run's scale": "tab:purple",
           "contact under-resolved": "tab:blue"}


def _colour(verdict: str) -> str:
    return COLOURS.get(verdict, "tab:gray")


def _label(ax, xlabel: str, ylabel: str, title: str, legend: bool = False) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    if legend:
        ax.legend(fontsize=7)


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = result["checks"]
    fig, axes = plt.subplots(2, 3, figsize=(13, 7.5))
    ax = axes[0, 0]
    for r in result["time_step"]:
        err = r.get("restitution_error")
        y = abs(err) if err is not None else 1.0
        ax.loglog(r["steps_per_contact"], max(y, 1e-6), "o" if err is not None else "x",
                  color=_colour(r["verdict"]))
    ax.axvspan(1e-1, c["input_refuses_below_steps_per_contact"], color="0.9")
    ax.text(0.15, 0.3, "refused at input", fontsize=7)
    _label(ax, "steps per contact time t_c / dt", "|restitution error| (x: no rebound)",
           "time step (1 m/s, e = 0.68)")
    ax = axes[0, 1]
    for r in result["soft"]:
        ax.loglog(r["hertz_overlap"], max(r.get("max_overlap") or 1e-6, 1e-6),
                  "s" if r.get("centre_past_plane") else "o", color=_colour(r["verdict"]))
    lim = [min(r["hertz_overlap"] for r in result["soft"]) / 2,
           max(r["hertz_overlap"] for r in result["soft"]) * 2]
    ax.loglog(lim, lim, "k:", lw=0.8, label="undamped Hertz")
    ax.axhline(c["max_overlap"], color="tab:orange", lw=0.8, label="refused above")
    _label(ax, "Hertz largest overlap / r (closed form)", "largest overlap / r (records)",
           "soft contacts (square: centre past the plane)", legend=True)
    ax = axes[0, 2]
    for (tension, n), mk in ((("allow", 50), "o-"), (("allow", 200), "o--"),
                             (("clamp", 50), "s-"), (("clamp", 200), "s--")):
        rows = [r for r in result["restitution"] if r["tension"] == tension
                and round(r["steps_per_contact"]) == n and r.get("restitution_error") is not None]
        ax.loglog([r["restitution"] for r in rows],
                  [max(abs(r["restitution_error"]), 1e-7) for r in rows], mk, ms=4,
                  label=f"{tension}, {n} steps")
    _label(ax, "target restitution e", "|measured / target - 1|",
           "restitution e -> 0 and e -> 1", legend=True)
    ax = axes[1, 0]
    for x0 in sorted({r["distance_m"] for r in result["float32"]}):
        rows = [r for r in result["float32"] if r["distance_m"] == x0]
        ax.loglog([r["overlap_ulps"] for r in rows],
                  [max(abs(r["force_error"]), 1e-9) for r in rows], "o", ms=4,
                  label=f"plane at z = {x0:g} m")
    u = [1.0, 1e6]
    ax.loglog(u, [0.75 / v for v in u], "k:", lw=0.8, label="0.75 / ulps (half-ulp rounding)")
    ax.axvline(c["min_overlap_ulps"], color="tab:orange", lw=0.8, label="warned below")
    _label(ax, "overlap in float32 spacings (Health.overlap_ulps)",
           "|Hertz force error| float32 vs float64", "float32 overlap resolution", legend=True)
    ax = axes[1, 1]
    o = result["overflow"]
    names = ["tight", "ample"]
    ax.bar(names, [o[k]["pair_capacity_start"] for k in names], label="pair slots at start")
    ax.bar(names, [o[k]["pair_capacity_end"] - o[k]["pair_capacity_start"] for k in names],
           bottom=[o[k]["pair_capacity_start"] for k in names], label="grown after overflow")
    ax.set_title(f"list overflow: redone {o['tight']['redone_chunks']}x, end states differ by "
                 f"{o['max_position_difference_m']:.2g} m", fontsize=8)
    ax.set_ylim(0, 1.15 * max(max(o[k]["pair_capacity_end"], o[k]["pair_capacity_start"])
                              for k in names))
    ax.set_ylabel("pair capacity")
    ax.legend(fontsize=7)
    ax = axes[1, 2]
    gh = result.get("gradient_horizon")
    if gh:
        h = [r["horizon_steps"] for r in gh["naive"]]
        ax.loglog(h, [abs(r["reverse_mode"]) for r in gh["naive"]], "o-", label="reverse mode")
        cds = [r["central_difference"] for r in gh["naive"]]
        if cds and isinstance(cds[0], dict):
            for key in cds[0]:
                ax.loglog(h, [abs(cd[key]) for cd in cds], "s--", ms=4,
                          label=f"central difference, h = {key}")
        ax.set_xlabel("horizon [steps]")
        ax.set_ylabel("|d mean F_n / d mu_cs| [N]")
        ax.set_title("bowl gradient vs horizon (gradient_horizon.py)", fontsize=9)
        ax.legend(fontsize=7)
    else:
        ax.axis("off")
    handles = [plt.Line2D([], [], marker="o", ls="", color=col, label=name)
               for name, col in COLOURS.items()]
    fig.legend(handles=handles, loc="lower center", ncol=6, fontsize=8)
    fig.suptitle("Where methods fail, and what diffdem reports (colour: verdict of "
                 "health.check / input)", fontsize=10)
    fig.tight_layout(rect=(0, 0.04, 1, 0.97))
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
