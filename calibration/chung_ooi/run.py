"""Regenerate the Chung & Ooi (2011) verification: one PNG per test, results.json, summary.md.

    python calibration/chung_ooi/run.py [--steps-per-contact 300] [--out calibration/chung_ooi]

Every number in summary.md is computed here, from this run. Besides the suite itself
(diffdem.verification) the script measures the things the summary uses to explain where
diffdem differs from its peers: the time-step convergence of the returned restitution, the
effect of the tension variant on oblique sliding, Yade's r/2 sphere-wall radius, and, with a
small stand-alone 2-D integrator of a spinning sphere on a plane (validated against diffdem),
how the tangential history law and the tangential damping set the sticking regime of test 6.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / "src"))

import diffdem  # noqa: E402
from diffdem.restitution import damping_alpha  # noqa: E402
from diffdem.scales import hertz_impact  # noqa: E402
from diffdem.verification import literature as lit  # noqa: E402
from diffdem.verification import public, run_tests  # noqa: E402
from diffdem.verification.impacts import Case, hertz_reference, run_impacts  # noqa: E402
from diffdem.verification.plots import plot_all  # noqa: E402
from diffdem.verification.suite import SPIN_MU, SPIN_R, SPIN_VN, failed  # noqa: E402

# --- side studies ------------------------------------------------------------------------------

def restitution_convergence(steps=(50, 100, 200, 400, 900, 2700), e=0.1):
    """Relative error of the returned e (Al oxide on the rigid plane) against steps/contact,
    with the dashpots at the full-step velocity estimate (diffdem's default) and at the stored
    half-step velocity (the leapfrog as Yade-like codes run it)."""
    c = Case(lit.AL_OXIDE, lit.RIGID, (0.0025,), ((0, 0, -3.9),), ((0, 0, 0),), e, 0.0)
    tc = hertz_reference(c, "wall").duration
    rows = []
    for n in steps:
        for tension in ("allow", "clamp"):
            for how in ("full-step", "half-step"):
                r = run_impacts([c], "wall", dt=tc / n, n_steps=int(2.5 * n) + 8,
                                tension=tension, damping_velocity=how)
                rows.append((n, tension, how, float(r.velocity[0, 0, 2] / 3.9 / e - 1)))
    return rows


def tension_effect_on_sliding(angles=(50.0, 60.0, 70.0), steps=300):
    """Test 4, aluminium alloy (e = 0.5): e_t and spin in the sliding regime, both variants."""
    out = {}
    for tension in ("clamp", "allow"):
        cases = []
        for a in angles:
            th = math.radians(a)
            cases.append(Case(lit.AL_ALLOY, lit.RIGID, (0.0025,),
                              ((3.9 * math.sin(th), 0, -3.9 * math.cos(th)),), ((0, 0, 0),),
                              0.5, 0.092))
        tc = min(hertz_reference(c, "wall").duration for c in cases)
        r = run_impacts(cases, "wall", dt=tc / steps, n_steps=4 * steps, tension=tension)
        th = np.radians(angles)
        et = r.velocity[:, 0, 0] / (3.9 * np.sin(th))
        et_rb = 1 - 0.092 * 1.5 / np.tan(th)
        out[tension] = float(np.max(np.abs(et / et_rb - 1)))
    return out


#: the soda-lime glass anvil of Kharaz et al. as MFIX DEM05 and Lethe model it
GLASS_ANVIL = diffdem.Material(7.0e10, 0.25, math.inf, name="soda-lime glass anvil")


def kharaz_with_glass_anvil(steps=300):
    """Test 4's aluminium oxide on an elastic glass anvil instead of the rigid plane: RMS
    differences to the Kharaz points (e_t, spin, centre-of-mass rebound angle)."""
    angles = np.arange(2.0, 89.0, 1.0)
    cases = [Case(lit.AL_OXIDE, GLASS_ANVIL, (0.0025,),
                  ((3.9 * math.sin(math.radians(a)), 0, -3.9 * math.cos(math.radians(a))),),
                  ((0, 0, 0),), 0.98, 0.092) for a in angles]
    tc = min(hertz_reference(c, "wall").duration for c in cases)
    tmax = max(hertz_reference(c, "wall").duration for c in cases)
    r = run_impacts(cases, "wall", dt=tc / steps, n_steps=int(1.6 * tmax / tc * steps) + 8)
    th = np.radians(angles)
    v, w = r.velocity[:, 0], r.spin[:, 0]
    sim = {"tangential_restitution": v[:, 0] / (3.9 * np.sin(th)),
           "angular_velocity_rad_s": w[:, 1],
           "rebound_angle_com_deg": np.degrees(np.arctan2(v[:, 0], v[:, 2]))}
    out = {}
    for key, (xa, ya) in (("tangential_restitution", lit.KHARAZ_TANGENTIAL_RESTITUTION),
                          ("angular_velocity_rad_s", lit.KHARAZ_SPIN),
                          ("rebound_angle_com_deg", lit.KHARAZ_REBOUND_ANGLE)):
        xa, ya = np.asarray(xa), np.asarray(ya)
        ok = (xa >= angles[0]) & (xa <= angles[-1])
        model = np.interp(xa[ok], angles, sim[key])
        out[key] = float(np.sqrt(np.mean((model - ya[ok]) ** 2)))
    out["min_tangential_restitution"] = float(sim["tangential_restitution"].min())
    return out


def yade_wall_radius():
    """Test 2 Hertz numbers with R_eq = r (diffdem, the paper) and r/2 (Yade's sphere-wall)."""
    rows = []
    for m in (lit.AL_ALLOY_T2, lit.MG_ALLOY):
        c = Case(m, lit.RIGID, (0.1,), ((0, 0, -0.2),), ((0, 0, 0),), 1.0, 0.0)
        h = hertz_reference(c, "wall")
        kn_half = h.force_max / h.delta_max**1.5 * math.sqrt(0.5)
        mass = h.force_max  # placeholder replaced below
        mass = float(diffdem.materials.sphere_mass(0.1, m.density))
        h2 = hertz_impact(mass, kn_half, 0.2)
        rows.append((m.name, h.force_max, h2.force_max, h.duration, h2.duration))
    return rows


def spin_beta(x, history="incremental", damp_t=True, e=0.5, steps=3000, lever_mid=True):
    """beta of test 6 (aluminium alloy on a rigid plane) from a stand-alone 2-D integrator.

    Same symplectic-Euler scheme and normal law as diffdem (Hertz + Tsuji, clamped, exact
    alpha); tangential spring either incremental (dF = -k_t v_t dt, diffdem, Yade, Kratos) or
    displacement-based (F = -k_t(delta) xi, LIGGGHTS-style history), damping c_t = c_n or none;
    Coulomb bounds the total force and the spring, as in diffdem.
    """
    E, nu, rho = lit.AL_ALLOY.youngs_modulus, lit.AL_ALLOY.poisson_ratio, lit.AL_ALLOY.density
    r, vn, mu = SPIN_R, SPIN_VN, SPIN_MU
    e_star = E / (1 - nu**2)
    g_star = E / (2 * (1 + nu)) / (2 - nu)
    m = rho * 4 / 3 * math.pi * r**3
    inertia = 0.4 * m * r * r
    kn = 4 / 3 * e_star * math.sqrt(r)
    alpha = float(damping_alpha(e, "clamp"))
    vs = 3.5 * mu * (1 + e) * vn / x
    dt = hertz_impact(m, kn, vn).duration / steps
    z, vz, vx, w = r + 2.5 * vn * dt, -vn, 0.0, -vs / r
    spring = xi = 0.0
    touched = False
    for _ in range(20 * steps):
        d = r - z
        if d <= 0:
            if touched:
                break
            z += vz * dt
            continue
        touched = True
        arm = r - 0.5 * d if lever_mid else r
        slip = vx - w * arm
        cn = alpha * math.sqrt(m * kn) * d**0.25
        fn = max(kn * d**1.5 - cn * vz, 0.0)
        kt = 8 * g_star * math.sqrt(r * d)
        if history == "incremental":
            spring = spring - kt * slip * dt
        else:
            xi += slip * dt
            spring = -kt * xi
        total = spring - (cn * slip if damp_t else 0.0)
        cap = mu * fn
        if abs(total) > cap:
            total = math.copysign(cap, total)
        if abs(spring) > cap:
            spring = math.copysign(cap, spring)
            xi = -spring / kt
        vz += fn / m * dt
        vx += total / m * dt
        w += -arm * total / inertia * dt
        z += vz * dt
    return -(vx - w * r) / vs


def tangential_law_study(steps, xs=(1.5, 3.0, 8.0, 24.0)):
    """beta of test 6 (Al alloy, e = 0.5) from diffdem and from the stand-alone variants."""
    from diffdem.verification.suite import test6

    b6 = test6(steps, x=(0.3, *xs))["_plot"][0]["beta"][1:]  # x = 0.3 feeds test 6's checks
    rows = []
    for x, b in zip(xs, b6, strict=True):
        rows.append({
            "x": x,
            "diffdem": float(b),
            "standalone_incremental_ct": spin_beta(x, "incremental", True),
            "standalone_incremental_no_ct": spin_beta(x, "incremental", False),
            "standalone_displacement_ct": spin_beta(x, "displacement", True),
            "standalone_displacement_no_ct": spin_beta(x, "displacement", False),
            "paper": float(np.interp(np.log(x), np.log(lit.CHUNG_OOI_T6_BETA[0]),
                                     lit.CHUNG_OOI_T6_BETA[1])),
        })
    return rows


# --- summary ----------------------------------------------------------------------------------

SETUP_HEADER = ("test", "bodies", "materials (E [GPa], nu, rho [kg/m3])", "r [m]", "speeds",
                "e, mu")
SETUP_ROWS = (
    ("1", "two identical spheres", "glass (48, 0.20, 2800), limestone (20, 0.25, 2500)",
     "0.010", "10 m/s each, head-on", "1, 0"),
    ("2", "sphere on rigid plane", "Al alloy (70, 0.30, 2699), Mg alloy (40, 0.35, 1800)",
     "0.10", "0.2 m/s", "1, 0"),
    ("3", "sphere on rigid plane", "Al oxide (380, 0.23, 4000), cast iron (100, 0.25, 7000)",
     "0.0025", "3.9 m/s", "0.1-1, 0"),
    ("4", "sphere on rigid plane", "Al oxide (e 0.98), Al alloy (70, 0.33, 2700; e 0.5)",
     "0.0025", "3.9 m/s at 2-88 deg", "see left, 0.092"),
    ("5", "sphere on rigid plane", "steel (208, 0.30, 7850), polyethylene (1, 0.40, 1400)",
     "1e-5", "v_n 5 m/s, V_s/(mu v_n) 0.25-14", "1, 0.3"),
    ("6", "spinning sphere on rigid plane", "Al alloy, nylon (2.5, 0.40, 1000)", "0.1",
     "v_n 0.2 m/s, spin 0.14-28 rad/s", "0.5 (and 1), 0.4"),
    ("7", "two identical spheres, spins w and -w (and w, w)",
     "Al alloy, copper (120, 0.35, 8900)", "0.1", "0.2 m/s each, spin 0.25-25 rad/s",
     "0.5, 0.4"),
    ("8", "spinning sphere on a resting sphere, r2 = 5 r1", "Al alloy, nylon", "0.1 / 0.5",
     "0.2 m/s", "0.5, 0.4"),
)
LAW_HEADER = ("x", "diffdem", "incremental, c_t = c_n", "incremental, c_t = 0",
              "displacement, c_t = c_n", "displacement, c_t = 0", "paper")
LAW_KEYS = ("diffdem", "standalone_incremental_ct", "standalone_incremental_no_ct",
            "standalone_displacement_ct", "standalone_displacement_no_ct", "paper")


def _md_table(header, rows, indent=""):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(indent + line for line in lines)

def _fmt(v):
    if isinstance(v, str):
        return v
    if v == 0:
        return "0"
    a = abs(v)
    return f"{v:.6g}" if 1e-3 <= a < 1e6 else f"{v:.5e}"


def _table(results):
    lines = ["| test | check | diffdem | reference | deviation | tolerance | result |",
             "|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        for c in r["checks"]:
            if c["kind"] == "behaviour":
                dev, tol, val, ref = "", "", c["value"], ""
            else:
                dev = f"{c['deviation']:.2e}" + (" (rel.)" if c["kind"] == "relative" else "")
                tol, val, ref = f"{c['tolerance']:g}", _fmt(c["value"]), _fmt(c["reference"])
            res = "pass" if c["passed"] else ("FAIL" if c["gate"] else "not met (reported)")
            lines.append(f"| {name[4:]} | {c['name']} | {val} | {ref} | {dev} | {tol} | {res} |")
    return "\n".join(lines)


def _hertz_rows(results):
    lines = ["| test | material | F_max [N] | Hertz | delta_max [m] | Hertz | t_c [s] | Hertz |"
             " steps/contact |", "|---|---|---|---|---|---|---|---|---|"]
    for name in ("test1", "test2"):
        for c in results.get(name, {}).get("cases", []):
            lines.append(
                f"| {name[4:]} | {c['material']} | {c['max_force_N']:.6g} | "
                f"{c['hertz_max_force_N']:.6g} | {c['max_overlap_m']:.6e} | "
                f"{c['hertz_max_overlap_m']:.6e} | {c['duration_s']:.6e} | "
                f"{c['hertz_duration_s']:.6e} | {c['steps_per_contact']:.0f} |")
    return "\n".join(lines)


def write_summary(path, results, side, meta):
    t4 = results["test4"]
    kh = t4["kharaz_comparison"]
    ox = {i["angle_deg"]: i for i in t4["materials"][0]["impacts"]}
    al = {i["angle_deg"]: i for i in t4["materials"][1]["impacts"]}
    t5 = results["test5"]["materials"]
    conv = side["restitution_convergence"]
    tens = side["tension_effect"]
    yade = side["yade_wall_radius"]
    law = side["tangential_laws"]
    t6 = results["test6"]
    b6 = {p["material"] + str(p["e"]): p for p in t6["_plot"]}
    n_gated = sum(c["gate"] for r in results.values() for c in r["checks"])
    n_fail = sum(len(failed(r)) for r in results.values())
    n_info = sum((not c["gate"]) for r in results.values() for c in r["checks"])

    conv_steps = sorted({n for n, *_ in conv})

    def conv_row(t, how):
        return " / ".join(f"{v:+.1e}" for n in conv_steps for m, tt, hh, v in conv
                          if m == n and tt == t and hh == how)

    kh_rows = []
    for key, label in (("tangential_restitution", "tangential restitution"),
                       ("angular_velocity_rad_s", "rebound spin [rad/s]"),
                       ("rebound_angle_com_deg", "rebound angle, centre of mass [deg]")):
        d = kh[key]
        pts = ", ".join(f"{a:.0f} deg: {m:.3g} / {s:.3g}" for a, m, s in
                        zip(d["angle_deg"], d["measured"], d["diffdem"], strict=True))
        kh_rows.append(f"| {label} | {d['rms_difference']:.3g} | "
                       f"{side['kharaz_glass_anvil'][key]:.3g} | {pts} |")
    law_rows = [[f"{r['x']:g}"] + [f"{r[k]:.3f}" for k in LAW_KEYS] for r in law]
    b_al, b_ny = b6["aluminium_alloy0.5"], b6["nylon0.5"]
    b_el = b6["aluminium_alloy1.0"]
    checks = [c for r in results.values() for c in r["checks"]]

    def worst(pattern, tests=None):
        return max(c["deviation"] for c in checks if pattern in c["name"]
                   and (tests is None or c in sum((results[t]["checks"] for t in tests), [])))

    hertz_dev = worst("Hertz", ("test1", "test2", "test3"))
    arm_dev = worst("arm r - delta/2")
    spin_hard = worst("spin vs 5 mu (1+e) v_n / (2 r)", ("test4",))
    beta_dev = worst("beta vs rigid-body sliding")
    pe_dr = hertz_reference(Case(lit.POLYETHYLENE, lit.RIGID, (1e-5,), ((0, 0, -5.0),),
                                 ((0, 0, 0),), 1.0, 0.3), "wall").delta_max / 1e-5
    paper_x, paper_b = lit.CHUNG_OOI_T6_BETA
    kh_small = [v for a, v in zip(*lit.KHARAZ_TANGENTIAL_RESTITUTION, strict=True) if a < 5]
    co_5 = lit.CHUNG_OOI_T4_TANGENTIAL_RESTITUTION[1][0]
    co_5a = lit.CHUNG_OOI_T4_TANGENTIAL_RESTITUTION[0][0]
    vt2 = 3.9 * math.sin(math.radians(2.0))
    t7c = results["test7"]["checks"]
    t7_paper_w = max(c["value"] for c in t7c if "paper layout, spin" in c["name"])
    t7_paper_v = max(c["value"] for c in t7c if "paper layout, no tangential" in c["name"])
    t7_slide = max(c["deviation"] for c in t7c if "same-sense" in c["name"])
    t8_same = max(c["value"] for c in results["test8"]["checks"] if "equals test 6" in c["name"])
    kh_w = kh["angular_velocity_rad_s"]
    kh_w_dev = max(abs(s / m - 1) for a, m, s in zip(kh_w["angle_deg"], kh_w["measured"],
                                                     kh_w["diffdem"], strict=True) if a >= 30)
    et_min = min(i["tangential_restitution"] for i in ox.values())
    kh_min = min(lit.KHARAZ_TANGENTIAL_RESTITUTION[1])
    co_min = min(lit.CHUNG_OOI_T4_TANGENTIAL_RESTITUTION[1])
    text = f"""# Chung & Ooi (2011) benchmark suite: diffdem results

Written by `calibration/chung_ooi/run.py` (do not edit by hand; rerun it).

- command: `{meta['command']}`
- date (UTC): {meta['date']}; wall time {meta['wall_s']:.0f} s
- machine: {meta['machine']}
- software: Python {meta['python']}, jax {meta['jax']}, numpy {meta['numpy']}, diffdem
  {meta['diffdem']} ({meta['precision']}), git {meta['git']}
- time step: {meta['steps']} steps per shortest Hertz contact of each test; symplectic Euler
  (diffdem.integrate.step, dashpots at v + a dt/2), one vmapped batch per test

**{n_gated - n_fail} of {n_gated} gated checks pass**; {n_info} further comparisons are
reported without a gate (they are explained below).

## Set-up (inputs of the paper, as the peers' scripts use them)

{_md_table(SETUP_HEADER, SETUP_ROWS)}

The rigid plane has an infinite modulus (not a 10^3 x stiffer material, as in Yade's scripts);
the tangential stiffness is Mindlin's k_t = 8 G* sqrt(R delta) with 1/G* = (2 - nu1)/G1 +
(2 - nu2)/G2 (`shear_rule="series"`, the paper's form, finite against a rigid body; the "mean"
rule of the drag-finishing paper is infinite there). Tests 4-8 use the no-tension variant with
the exact inverse map for e, so a contact that slides throughout transmits exactly mu m (1 + e)
v_n, the rigid-body assumption. Test 5's radius (10 um, as Kratos and PySPH) is immaterial: the
results are normalised and a Hertz-Mindlin impact is scale-free. Test 4's e_n for the aluminium
alloy is 0.5 as read from the paper's table; Yade's Test4.py uses 0.98 for both materials; every
reference is computed with the e_n simulated.

## Hertz (tests 1, 2)

{_hertz_rows(results)}

## All checks

{_table(results)}

## Kharaz et al. (2001): Al2O3 on soda-lime glass at 3.9 m/s (test 4, aluminium oxide)

Not a gate: the anvil was glass, not rigid, and the surfaces not ideal. Points are measured /
diffdem at the measured angles; the third column repeats the run on an elastic soda-lime glass
anvil (E 70 GPa, nu 0.25, as MFIX DEM05 and Lethe model it; minimum e_t
{side['kharaz_glass_anvil']['min_tangential_restitution']:.3f}).

| quantity | RMS difference, rigid plane | on a glass anvil | points (rigid plane) |
|---|---|---|---|
{chr(10).join(kh_rows)}

Above about 30 deg both follow rigid-body sliding (e_t = 1 - mu (1 + e)/tan theta); the
measured spin at 30-60 deg is reproduced within {kh_w_dev * 100:.1f} % (the measured points
scatter about the rigid-body curve). The dip of e_t below the rolling value 5/7 in the
micro-slip range is reproduced (diffdem minimum {et_min:.3f}, Kharaz {kh_min:.3f}, Chung &
Ooi's curve {co_min:.3f}). The largest
deviation is at the smallest angles: diffdem, like the Chung & Ooi curve ({co_5:.3f} at
{co_5a:.0f} deg), gives back the tangential elastic energy, e_t =
{ox[2.0]['tangential_restitution']:.3f} at 2 deg and {ox[5.0]['tangential_restitution']:.3f} at
5 deg, while the measurements below 5 deg are {', '.join(f'{v:.3f}' for v in kh_small)}. A real
contact micro-slips in an annulus even below mu F_n (Mindlin-Deresiewicz) and dissipates there;
the DEM spring with a Coulomb cap has no such hysteresis, so it returns what it stores. The
tangential velocity is small there ({vt2:.2f} m/s at 2 deg), which also makes the measured
ratio sensitive. The aluminium alloy (e = 0.5) keeps
e_t = {al[2.0]['tangential_restitution']:.3f} at 2 deg, the rolling value: with c_t = c_n the
tangential oscillation is damped as strongly as the normal one (below).

## Where diffdem differs from the peers, and why

- **Time step.** Peak force, overlap and duration are within {hertz_dev:.1e} of Hertz
  at {meta['steps']} steps per contact (tests 1-3). The dashpots see the velocity at the
  positions' instant, v + a dt/2 from the last step's acceleration; seen at the leapfrog's
  stored half-step velocity (as in Yade-like codes) the returned restitution converges at first
  order. For e = 0.1 (Al oxide), relative error at {' / '.join(str(n) for n in conv_steps)}
  steps per contact, tension allowed: {conv_row('allow', 'full-step')} (half-step velocity:
  {conv_row('allow', 'half-step')}); clamped: {conv_row('clamp', 'full-step')} (half-step:
  {conv_row('clamp', 'half-step')}). What is left converges faster than first order but not
  at second: the Tsuji force rises as t^(1/4) at onset, a cusp a fixed step cannot resolve
  (with tension allowed the end of the contact has the same cusp, and the error changes sign
  with the phase of the last step).
  Yade's scripts use 1 % of the Rayleigh step.
- **Tension variant and sliding.** With tension allowed the end of a damped contact pulls, which
  lowers the normal impulse but not the Coulomb bound on friction (mu max(F_n, 0)); for the
  e = 0.5 aluminium alloy at 50-70 deg e_t then departs from the rigid-body result by
  {tens['allow'] * 100:.2f} % (clamped: {tens['clamp'] * 100:.3f} %). The oblique tests therefore
  run clamped (as Yade, which never lets the normal force pull).
- **Friction's lever arm.** diffdem applies the contact force at the middle of the overlap
  (arm r - delta/2). The rigid-body spin is then low by the force-weighted mean overlap over 2r:
  at most {spin_hard * 100:.2f} % for the hard spheres of test 4, but
  {abs(t5[1]['lever_factor'] - 1) * 100:.2f} % for the soft polyethylene of test 5
  (delta_max/r = {pe_dr * 100:.1f} %), which is why its plain rigid-body checks exceed 1 % and
  are reported, not gated; with the arm included (a scipy solution of the scaled impact), every
  sliding case of tests 4 and 5 agrees to {arm_dev:.1e} or better.
- **Yade's sphere-wall radius.** Yade's wall contact takes R_eq = r/2 instead of r; for test 2
  that would give F_max {yade[0][2]:.4g} N instead of {yade[0][1]:.4g} N
  ({(yade[0][2] / yade[0][1] - 1) * 100:+.1f} %) and t_c {yade[0][4] * 1e3:.4g} ms instead of
  {yade[0][3] * 1e3:.4g} ms for the aluminium alloy. Yade's benchmark scripts overwrite kno =
  4/3 E sqrt(r) on every step to undo it; diffdem needs no patch.
- **Sticking regime of tests 6 and 8 (c_t = c_n, incremental history).** In the sliding regime
  (x < 0.6) diffdem follows beta = x - 1 within {beta_dev * 100:.2f} %, and past the end of
  sliding beta turns positive as in the paper (max {max(b_al['beta']):.3f} Al alloy,
  {max(b_ny['beta']):.3f} nylon; paper {max(paper_b):.3f}). At large x the paper's codes reverse
  again (beta = {paper_b[-1]:.2f} at x = {paper_x[-1]:.0f}); diffdem stays at
  {b_al['beta'][-1]:+.3f} (x = {b_al['x'][-1]:.0f}). diffdem damps the tangential spring with
  the normal coefficient c_t = c_n, which for e = 0.5 kills the tangential oscillation; with
  e = 1 the reversal is there (beta = {b_el['beta'][-1]:.3f} at x = {b_el['x'][-1]:.0f}).
  A stand-alone 2-D integrator of the same impact (validated: its incremental, c_t = c_n
  column reproduces diffdem) shows how the history law and the tangential damping move this regime:

{_md_table(LAW_HEADER, law_rows, indent="  ")}

  None of the four laws reproduces the paper's {paper_b[-1]:.2f} exactly (the paper's codes damp the
  tangential direction in their own ways); the regime is a property of the tangential law, not
  of the integrator. diffdem's choice (c_t = c_n, as the drag-finishing paper specifies) is one
  of the two damped variants, both of which end near beta = 0 at large x.
- **Test 7** as Kratos and PySPH set it up has spins w and -w, so at the contact both surfaces
  move the same way: no slip, no tangential force; diffdem returns the spins unchanged (max
  |w' - w| = {t7_paper_w:.1e} rad/s, max |v'_t| = {t7_paper_v:.1e} m/s). That layout exercises
  no friction, so diffdem also runs same-sense spins (surfaces sliding at 2 w r): for
  w >= {1.5 * results['test7']['critical_spin_rad_s']:.1f} rad/s (1.5 x the spin
  {results['test7']['critical_spin_rad_s']:.1f} rad/s below which the contact ends sticking)
  they match the rigid-body result to {t7_slide * 100:.2f} %.
- **Test 8.** For any two solid spheres the slip changes by 3.5 mu J_n / m_eq, so the rigid-body
  line is test 6's; in this contact law the whole beta(x) curve is too (max difference
  {t8_same:.1e}), which is what the paper's case A shows (its points coincide with test 6's
  except at the largest x). The paper's case B is not reproduced: its definition could not be
  confirmed from the sources available here.
"""
    path.write_text(text)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps-per-contact", type=int, default=300)
    p.add_argument("--out", default=str(HERE))
    args = p.parse_args(argv)
    out = Path(args.out)
    t0 = time.time()
    results = run_tests([], args.steps_per_contact)
    side = {
        "restitution_convergence": restitution_convergence(),
        "tension_effect": tension_effect_on_sliding(steps=args.steps_per_contact),
        "yade_wall_radius": yade_wall_radius(),
        "kharaz_glass_anvil": kharaz_with_glass_anvil(args.steps_per_contact),
        "tangential_laws": tangential_law_study(args.steps_per_contact),
    }
    plot_all(results, out)
    wall = time.time() - t0
    import jax

    git = os.popen(f"git -C {HERE} rev-parse --short HEAD 2>/dev/null").read().strip()
    root = HERE.parents[1]
    dirty = os.popen(f"git -C {root} status --porcelain -- src/diffdem "
                     f"calibration/chung_ooi/run.py 2>/dev/null").read().split("\n")
    dirty = [line[3:] for line in dirty if line.strip()]
    if git and dirty:
        git += " with uncommitted changes in " + ", ".join(dirty)
    meta = {
        "command": "python calibration/chung_ooi/run.py" + (
            f" --steps-per-contact {args.steps_per_contact}"
            if args.steps_per_contact != 300 else ""),
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M"),
        "wall_s": wall,
        "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}, "
                   f"{os.cpu_count()} logical CPUs, {platform.system()} {platform.release()}, "
                   f"jax backend {jax.default_backend()}",
        "python": platform.python_version(), "jax": jax.__version__,
        "numpy": np.__version__, "diffdem": diffdem.__version__,
        "precision": diffdem.PRECISION, "git": git or "unknown",
        "steps": args.steps_per_contact,
    }
    doc = public(results)
    doc["_meta"] = meta
    doc["_side_studies"] = side
    (out / "results.json").write_text(json.dumps(doc, indent=1))
    write_summary(out / "summary.md", results, side, meta)
    n_fail = sum(len(failed(r)) for r in results.values())
    print(f"wrote {out}/summary.md, results.json, test1-8.png ({wall:.0f} s); "
          f"{n_fail} gated checks failed")
    return 1 if n_fail else 0


if __name__ == "__main__":
    sys.exit(main())
