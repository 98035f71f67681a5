"""The eight tests of Chung & Ooi (2011), each run, compared and checked.

Every ``testN(steps_per_contact)`` returns a JSON-ready dict: the per-case results, the
analytical references, and ``checks`` (name, value, reference, deviation, tolerance, passed).
Arrays needed only for the figures sit under ``"_plot"`` (dropped from the JSON).

Conventions (all tests): the normal is +z (plane to sphere, or sphere 0 below to sphere 1),
tangential motion is along +x and spins are about y, reported in the *rolling sense* for a
sphere on a plane (a positive spin is the one a sphere sliding along +x acquires from friction;
for test 6 it is the sense that drives the contact point along +x). Angles are from the
normal, in degrees; test 4's ``rebound_angle_deg`` is Chung & Ooi's contact-patch angle
atan((v'_t - w' r) / v'_n), negative when the contact point recoils backwards, and
``rebound_angle_com_deg`` the centre-of-mass angle atan(v'_t / v'_n) that Kharaz et al. plot.
Tests 4-8 use the no-tension variant (``tension="clamp"``, with the exact
inverse map for e): the total normal force never pulls, so a contact sliding throughout
transmits exactly mu times the normal impulse m (1 + e) v_n, which is what the rigid-body
formulas assume. Tests 1-3 use tension "allow"; test 3 runs both variants.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from diffdem.materials import sphere_mass
from diffdem.verification import literature as lit
from diffdem.verification.impacts import Case, hertz_reference, plan_steps, run_impacts

HERTZ_TOL = 0.005  # tests 1-3: peak force, peak overlap, duration vs Hertz
RESTITUTION_TOL = 0.005  # test 3: relative error of the returned restitution
SLIDING_TOL = 0.01  # tests 4-8: gross-sliding regime vs the rigid-body result
ROLLING = 5.0 / 7.0  # e_t of a rigid sphere that ends rolling (no tangential compliance)


def check(name, value, reference, tol, relative=True, gate=True, note="") -> dict:
    """A compared number. ``gate=False`` marks a comparison that is reported, not required
    (``note`` says why); ``passed`` is still computed against ``tol``."""
    dev = abs(value - reference) / (abs(reference) if relative else 1.0)
    return {"name": name, "value": float(value), "reference": float(reference),
            "deviation": float(dev), "tolerance": tol,
            "kind": "relative" if relative else "absolute", "passed": bool(dev <= tol),
            "gate": gate, "note": note}


def check_true(name, condition, detail, gate=True, note="") -> dict:
    return {"name": name, "value": detail, "reference": "", "deviation": 0.0,
            "tolerance": "", "kind": "behaviour", "passed": bool(condition), "gate": gate,
            "note": note}


def _worst(name, values, refs, tol, floor=0.0, gate=True, note="") -> dict:
    """The case with the largest relative deviation (|ref| floored at ``floor``)."""
    values, refs = np.asarray(values, float), np.asarray(refs, float)
    dev = np.abs(values - refs) / np.maximum(np.abs(refs), floor)
    k = int(np.argmax(dev))
    out = check(name, values[k], refs[k], tol, gate=gate, note=note)
    out["deviation"] = float(dev[k])
    out["passed"] = bool(dev[k] <= tol)
    return out


def failed(result: dict) -> list[dict]:
    """The gated checks of one test result that did not pass."""
    return [c for c in result["checks"] if c["gate"] and not c["passed"]]


# ---------------------------------------------------------------------------------------------
# tests 1-3: normal impacts vs Hertz
# ---------------------------------------------------------------------------------------------

def _hertz_rows(cases, kind, res):
    rows, checks = [], []
    for i, c in enumerate(cases):
        h = hertz_reference(c, kind)
        v_in = float(-c.velocity[0][2] if kind == "wall"
                     else c.velocity[0][2] - c.velocity[1][2])
        sep = (res.velocity[i, 0, 2] if kind == "wall"
               else res.velocity[i, 1, 2] - res.velocity[i, 0, 2])
        row = {
            "material": c.material.name,
            "radius_m": c.radius[0],
            "impact_speed_m_s": v_in,
            "max_force_N": float(res.max_force[i]),
            "max_overlap_m": float(res.max_overlap[i]),
            "duration_s": float(res.duration[i]),
            "hertz_max_force_N": float(h.force_max),
            "hertz_max_overlap_m": float(h.delta_max),
            "hertz_duration_s": float(h.duration),
            "restitution_out": float(sep / v_in),
            "steps_per_contact": float(res.steps_per_contact[i]),
        }
        rows.append(row)
        m = c.material.name
        checks += [check(f"{m}: peak force vs Hertz", row["max_force_N"], h.force_max, HERTZ_TOL),
                   check(f"{m}: peak overlap vs Hertz", row["max_overlap_m"], h.delta_max,
                         HERTZ_TOL),
                   check(f"{m}: contact duration vs Hertz", row["duration_s"], h.duration,
                         HERTZ_TOL),
                   check(f"{m}: restitution (elastic)", row["restitution_out"], 1.0, 1e-4)]
    return rows, checks


def _plot_traces(cases, kind, res):
    out = []
    for i, c in enumerate(cases):
        t, d, f = res.trace[i].T
        keep = d > 0
        h = hertz_reference(c, kind)
        out.append({"material": c.material.name, "time": t[keep] - t[keep][0],
                    "overlap": d[keep], "force": f[keep], "hertz": h})
    return out


def test1(steps_per_contact: int = 300) -> dict:
    """Elastic normal impact of two identical spheres (glass, limestone; r = 10 mm; each sphere
    at 10 m/s towards the other)."""
    cases = [Case(m, m, (0.010, 0.010), ((0, 0, 10.0), (0, 0, -10.0)), ((0, 0, 0),) * 2,
                  1.0, 0.0) for m in (lit.GLASS, lit.LIMESTONE)]
    dt, n = plan_steps(cases, "pair", steps_per_contact)
    res = run_impacts(cases, "pair", dt=dt, n_steps=n, tension="allow", record=True)
    rows, checks = _hertz_rows(cases, "pair", res)
    return {"title": "Elastic normal impact of two identical spheres", "cases": rows,
            "checks": checks, "_plot": _plot_traces(cases, "pair", res)}


def test2(steps_per_contact: int = 300) -> dict:
    """Elastic normal impact of a sphere on a rigid plane (aluminium and magnesium alloys;
    r = 0.1 m; 0.2 m/s)."""
    cases = [Case(m, lit.RIGID, (0.10,), ((0, 0, -0.2),), ((0, 0, 0),), 1.0, 0.0)
             for m in (lit.AL_ALLOY_T2, lit.MG_ALLOY)]
    dt, n = plan_steps(cases, "wall", steps_per_contact)
    res = run_impacts(cases, "wall", dt=dt, n_steps=n, tension="allow", record=True)
    rows, checks = _hertz_rows(cases, "wall", res)
    return {"title": "Elastic normal impact of a sphere with a rigid plane", "cases": rows,
            "checks": checks, "_plot": _plot_traces(cases, "wall", res)}


TEST3_RESTITUTION = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


def test3(steps_per_contact: int = 300) -> dict:
    """Normal impact on a rigid plane with the restitution varied (aluminium oxide, cast iron;
    r = 2.5 mm; 3.9 m/s), in both tension variants."""
    mats = (lit.AL_OXIDE, lit.CAST_IRON)
    rows, checks = [], []
    for tension in ("allow", "clamp"):
        cases = [Case(m, lit.RIGID, (0.0025,), ((0, 0, -3.9),), ((0, 0, 0),), e, 0.0)
                 for m in mats for e in TEST3_RESTITUTION]
        # low e with tension allowed: the pull at the end makes the contact last longer
        dt, n = plan_steps(cases, "wall", steps_per_contact, margin=2.5)
        res = run_impacts(cases, "wall", dt=dt, n_steps=n, tension=tension)
        e_out = res.velocity[:, 0, 2] / 3.9
        for k, m in enumerate(mats):
            sl = slice(k * len(TEST3_RESTITUTION), (k + 1) * len(TEST3_RESTITUTION))
            rows.append({"material": m.name, "tension": tension,
                         "restitution_in": list(TEST3_RESTITUTION),
                         "restitution_out": [float(x) for x in e_out[sl]],
                         "max_force_N": [float(x) for x in res.max_force[sl]],
                         "duration_s": [float(x) for x in res.duration[sl]],
                         "steps_per_contact": [float(x) for x in res.steps_per_contact[sl]]})
            checks.append(_worst(f"{m.name}, tension {tension}: restitution out vs in",
                                 e_out[sl], TEST3_RESTITUTION, RESTITUTION_TOL))
            if tension == "allow":  # the undamped member of the family is a Hertz impact
                i = sl.stop - 1
                h = hertz_reference(cases[i], "wall")
                checks += [
                    check(f"{m.name}, e = 1: peak force vs Hertz", res.max_force[i],
                          h.force_max, HERTZ_TOL),
                    check(f"{m.name}, e = 1: peak overlap vs Hertz", res.max_overlap[i],
                          h.delta_max, HERTZ_TOL),
                    check(f"{m.name}, e = 1: duration vs Hertz", res.duration[i], h.duration,
                          HERTZ_TOL)]
    return {"title": "Normal impact with different coefficients of restitution",
            "cases": rows, "checks": checks}


# ---------------------------------------------------------------------------------------------
# tests 4-5: oblique impacts on a rigid plane
# ---------------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=64)
def force_weighted_overlap(e: float, tension: str = "clamp") -> float:
    """<delta>_F / delta*, delta* = (m v^2 / k_n)^{2/5}: the normal-force-weighted mean overlap
    of an isolated Tsuji-Hertz impact (scipy, rtol 1e-10). diffdem puts the contact point in
    the middle of the overlap, so friction's torque arm is r - delta/2 and a sliding contact
    spins the sphere by 5 mu (1 + e) v_n / (2 r) * (1 - <delta>_F / (2 r))."""
    from scipy.integrate import solve_ivp

    from diffdem.restitution import damping_alpha

    alpha = float(damping_alpha(e, tension))

    def force(u, up):
        f = u**1.5 + alpha * u**0.25 * up if u > 0 else 0.0
        return max(f, 0.0) if tension == "clamp" else f

    def rhs(_t, y):
        f = force(y[0], y[1])
        return [y[1], -f, f, f * y[0]]

    def separated(_t, y):
        return y[0]

    separated.terminal, separated.direction = True, -1
    sol = solve_ivp(rhs, (0.0, 100.0), [1e-14, 1.0, 0.0, 0.0], method="DOP853",
                    events=separated, rtol=1e-10, atol=1e-14)
    return float(sol.y[3, -1] / sol.y[2, -1])


def lever_factor(case: Case, tension: str = "clamp") -> float:
    """1 - <delta>_F / (2 r): the rigid-body spin correction of the middle-of-overlap arm."""
    h = hertz_reference(case, "wall")
    scale = h.delta_max / 1.25**0.4  # (m v^2 / k)^{2/5}
    return 1.0 - force_weighted_overlap(case.restitution, tension) * scale / (2 * case.radius[0])

def _oblique(cases, steps_per_contact):
    dt, n = plan_steps(cases, "wall", steps_per_contact)
    res = run_impacts(cases, "wall", dt=dt, n_steps=n, tension="clamp")
    v, w = res.velocity[:, 0], res.spin[:, 0]
    return res, v, w


#: test 4: (material, normal restitution, friction). The paper's Table gives e_n = 0.98 for the
#: aluminium oxide and 0.5 for the aluminium alloy as read here; Yade's Test4.py uses 0.98 for
#: both. The rigid-body references below use whichever e_n is simulated.
TEST4_MATERIALS = ((lit.AL_OXIDE, 0.98, 0.092), (lit.AL_ALLOY, 0.5, 0.092))
TEST4_ANGLES = tuple(float(a) for a in np.arange(2.0, 89.0, 1.0))
TEST4_SPEED = 3.9
TEST4_RADIUS = 0.0025


def test4(steps_per_contact: int = 300, angles=TEST4_ANGLES) -> dict:
    """Oblique impact on a rigid plane at constant speed (3.9 m/s), incident angle varied."""
    cases = []
    for m, e, mu in TEST4_MATERIALS:
        for a in angles:
            th = math.radians(a)
            vel = (TEST4_SPEED * math.sin(th), 0.0, -TEST4_SPEED * math.cos(th))
            cases.append(Case(m, lit.RIGID, (TEST4_RADIUS,), (vel,), ((0, 0, 0),), e, mu))
    res, v, w = _oblique(cases, steps_per_contact)
    r = TEST4_RADIUS
    out, checks, plot = [], [], []
    na = len(angles)
    for k, (m, e, mu) in enumerate(TEST4_MATERIALS):
        sl = slice(k * na, (k + 1) * na)
        th = np.radians(np.asarray(angles))
        vt0, vn0 = TEST4_SPEED * np.sin(th), TEST4_SPEED * np.cos(th)
        vt, vn, wy = v[sl, 0], v[sl, 2], w[sl, 1]
        et = vt / vt0
        en = vn / vn0
        patch = np.degrees(np.arctan2(vt - wy * r, vn))  # contact-point rebound angle
        com = np.degrees(np.arctan2(vt, vn))
        et_rb = 1.0 - mu * (1.0 + e) / np.tan(th)
        w_rb = 5.0 * mu * (1.0 + e) * vn0 / (2.0 * r)
        lever = np.array([lever_factor(c) for c in cases[sl]])
        impacts = [{"angle_deg": float(a), "tangential_restitution": float(et[i]),
                    "normal_restitution": float(en[i]), "angular_velocity_rad_s": float(wy[i]),
                    "rebound_angle_deg": float(patch[i]), "rebound_angle_com_deg": float(com[i]),
                    "steps_per_contact": float(res.steps_per_contact[sl][i])}
                   for i, a in enumerate(angles)]
        out.append({"material": m.name, "normal_restitution": e, "friction": mu,
                    "impacts": impacts})
        sliding = np.tan(th) >= 1.8 * 3.5 * mu * (1.0 + e)
        checks.append(_worst(f"{m.name}: e_t vs rigid-body sliding (theta >= "
                             f"{angles[int(np.argmax(sliding))]:g} deg)",
                             et[sliding], et_rb[sliding], SLIDING_TOL))
        checks.append(_worst(f"{m.name}: spin vs 5 mu (1+e) v_n / (2 r) (sliding)",
                             wy[sliding], w_rb[sliding], SLIDING_TOL))
        checks.append(_worst(f"{m.name}: spin vs rigid body with arm r - delta/2 (sliding)",
                             wy[sliding], (w_rb * lever)[sliding], 0.002))
        checks.append(_worst(f"{m.name}: normal restitution", en, np.full(na, e), 0.005))
        # micro-slip regime (Maw, Barber & Fawcett; Chung & Ooi Figs. 7-9)
        small = np.asarray(angles) <= 5.0
        checks.append(check_true(
            f"{m.name}: no more tangential loss than rolling at small angles (e_t >= 5/7)",
            bool(np.all(et[small] > ROLLING - 0.005)), f"e_t(<=5 deg) min {et[small].min():.3f}"))
        if e >= 0.9:  # nearly elastic: the tangential spring gives its energy back
            checks.append(check_true(
                f"{m.name}: e_t recovers towards 1 at small angles (tangential compliance)",
                bool(np.all(et[small] > 0.85)), f"e_t(<=5 deg) min {et[small].min():.3f}"))
        imin = int(np.argmin(et))
        checks.append(check_true(
            f"{m.name}: e_t minimum below 5/7, before gross sliding sets in",
            bool(et[imin] < ROLLING and not sliding[imin]),
            f"min e_t {et[imin]:.3f} at {angles[imin]:g} deg"))
        checks.append(check_true(
            f"{m.name}: contact point recoils backwards (negative rebound angle) at small "
            "angles", bool(np.any(patch[np.asarray(angles) <= 20.0] < 0)),
            f"min rebound angle {patch.min():.2f} deg"))
        plot.append({"material": m.name, "angle": np.asarray(angles), "et": et, "w": wy,
                     "patch": patch, "com": com, "et_rb": et_rb, "w_rb": w_rb, "e": e, "mu": mu})
    # comparison with the measurements of Kharaz et al. (Al2O3 on glass): reported, not gated
    ox = plot[0]
    kh = {}
    for key, (xa, ya), sim in (("tangential_restitution", lit.KHARAZ_TANGENTIAL_RESTITUTION,
                                ox["et"]),
                               ("angular_velocity_rad_s", lit.KHARAZ_SPIN, ox["w"]),
                               ("rebound_angle_com_deg", lit.KHARAZ_REBOUND_ANGLE, ox["com"])):
        xa, ya = np.asarray(xa), np.asarray(ya)
        ok = (xa >= angles[0]) & (xa <= angles[-1])
        model = np.interp(xa[ok], ox["angle"], sim)
        kh[key] = {"angle_deg": xa[ok].tolist(), "measured": ya[ok].tolist(),
                   "diffdem": model.tolist(),
                   "rms_difference": float(np.sqrt(np.mean((model - ya[ok]) ** 2)))}
    return {"title": "Oblique impact with a rigid plane at constant speed, varying angle",
            "speed_m_s": TEST4_SPEED, "radius_m": r, "materials": out,
            "kharaz_comparison": kh, "checks": checks, "_plot": plot}


#: test 5 (as Kratos and PySPH set it): steel and polyethylene, r = 10 um, v_n = 5 m/s,
#: mu = 0.3, e = 1 (the reference is Thornton's elastic FEM / Maw et al.). Every result is
#: normalised and the Hertz-Mindlin impact is scale-free, so the radius does not matter.
TEST5_MATERIALS = (lit.STEEL, lit.POLYETHYLENE)
TEST5_PSI = tuple(float(x) for x in np.arange(0.25, 14.01, 0.25))


def test5(steps_per_contact: int = 300, psi=TEST5_PSI) -> dict:
    """Oblique impact on a rigid plane at constant normal speed, tangential speed varied."""
    vn0, mu, e, r = 5.0, 0.3, 1.0, 1e-5
    cases = [Case(m, lit.RIGID, (r,), ((p * mu * vn0, 0.0, -vn0),), ((0, 0, 0),), e, mu)
             for m in TEST5_MATERIALS for p in psi]
    res, v, w = _oblique(cases, steps_per_contact)
    psi = np.asarray(psi)
    out, checks, plot = [], [], []
    for k, m in enumerate(TEST5_MATERIALS):
        sl = slice(k * len(psi), (k + 1) * len(psi))
        vt, vn, wy = v[sl, 0], v[sl, 2], w[sl, 1]
        psi2 = (vt - wy * r) / (mu * vn)  # V'_st / (mu V'_cn): contact-point recoil
        spin = -wy * r / (mu * vn0)  # r w' / (mu V_cn), negative in the paper's sign
        psi2_rb = (psi - 3.5 * (1 + e)) / e
        spin_rb = np.full_like(psi, -2.5 * (1 + e))
        lam = lever_factor(cases[sl.start])  # the same for every psi (same v_n)
        psi2_arm = (psi - (1 + e) * (1 + 2.5 * lam)) / e
        out.append({"material": m.name, "normal_restitution": e, "friction": mu,
                    "impacts": [{"psi_in": float(p), "psi_out": float(psi2[i]),
                                 "normalised_spin": float(spin[i]),
                                 "tangential_restitution": float(vt[i] / (p * mu * vn0))}
                                for i, p in enumerate(psi)]})
        sliding = psi >= 1.5 * 3.5 * (1 + e)
        d_r = hertz_reference(cases[sl.start], "wall").delta_max / r
        stiff = d_r <= 0.01
        note = "" if stiff else (
            f"delta_max / r = {100 * d_r:.2f} %: friction's arm r - delta/2 is that much "
            "shorter than the rigid body's r; the arm-corrected checks below are the gate")
        checks.append(_worst(f"{m.name}: recoil V'_st/(mu V'_cn) vs rigid-body sliding",
                             psi2[sliding], psi2_rb[sliding], SLIDING_TOL, floor=1.0,
                             gate=stiff, note=note))
        checks.append(_worst(f"{m.name}: spin r w'/(mu V_cn) vs -5/2 (1 + e) (sliding)",
                             spin[sliding], spin_rb[sliding], SLIDING_TOL, gate=stiff,
                             note=note))
        checks.append(_worst(f"{m.name}: recoil vs rigid body with arm r - delta/2 (sliding)",
                             psi2[sliding], psi2_arm[sliding], 0.002, floor=1.0))
        checks.append(_worst(f"{m.name}: spin vs rigid body with arm r - delta/2 (sliding)",
                             spin[sliding], lam * spin_rb[sliding], 0.002))
        micro = (psi > 1.0) & (psi < 3.5 * (1 + e))
        low = int(np.argmin(psi2[micro]))
        checks.append(check_true(
            f"{m.name}: contact point recoils backwards in the micro-slip range (psi_out < 0)",
            bool(psi2[micro][low] < -1.0),
            f"min psi_out {psi2[micro][low]:.3f} at psi_in {psi[micro][low]:g}"))
        checks.append(check_true(
            f"{m.name}: below the sliding limit the spin stays under the sliding value",
            bool(np.all(spin[~sliding] >= spin_rb[~sliding] - 0.02)),
            f"min normalised spin {spin.min():.3f}"))
        out[-1]["lever_factor"] = lam
        plot.append({"material": m.name, "psi": psi, "psi2": psi2, "spin": spin,
                     "psi2_rb": psi2_rb, "spin_rb": spin_rb})
    return {"title": "Oblique impact with a rigid plane at constant normal speed, varying "
            "tangential speed", "normal_speed_m_s": vn0, "radius_m": r, "materials": out,
            "checks": checks, "_plot": plot}


# ---------------------------------------------------------------------------------------------
# tests 6-8: spinning spheres (r = 0.1 m, v_n = 0.2 m/s, mu = 0.4, e = 0.5)
# ---------------------------------------------------------------------------------------------

SPIN_R, SPIN_VN, SPIN_MU, SPIN_E = 0.1, 0.2, 0.4, 0.5
#: x = 3.5 mu (1 + e) V_cn / V_s, V_s the initial slip of the contact point
SPIN_X = tuple(float(x) for x in np.geomspace(0.12, 30.0, 40))


CT_NOTE = ("diffdem damps the tangential spring with c_t = c_n while sticking; with e = 0.5 "
           "that damps out the tangential oscillation, so the reversal at large x that the "
           "paper's codes show (beta -> -0.34) is gone; the elastic (e = 1) run keeps it")


def _beta_checks(name, x, beta, tan_in, tan_out, e):
    sliding = x <= 0.6
    checks = [_worst(f"{name}: beta vs rigid-body sliding x - 1", beta[sliding],
                     x[sliding] - 1.0, SLIDING_TOL),
              _worst(f"{name}: tan(recoil) vs rigid-body sliding", tan_out[sliding],
                     (tan_in[sliding] - 3.5 * SPIN_MU * (1 + e)) / e, SLIDING_TOL)]
    stick = (x > 1.0) & (x < 3.0)
    checks.append(check_true(f"{name}: beta turns positive just past the end of sliding "
                             "(tangential elastic rebound)", bool(beta[stick].max() > 0.02),
                             f"max beta for 1 < x < 3: {beta[stick].max():.3f}"))
    big = x > 8
    if e >= 1.0:
        checks.append(check_true(f"{name}: beta negative again at large x (reversal)",
                                 bool(np.all(beta[big] < -0.3)),
                                 f"max beta for x > 8: {beta[big].max():.3f}"))
    else:
        checks.append(check_true(f"{name}: beta negative again at large x (reversal)",
                                 bool(np.all(beta[big] < -0.1)),
                                 f"beta at x = {x[-1]:.1f}: {beta[-1]:.3f}", gate=False,
                                 note=CT_NOTE))
    return checks


def test6(steps_per_contact: int = 300, x=SPIN_X) -> dict:
    """Impact of a spinning sphere on a rigid plane at constant normal speed, spin varied
    (aluminium alloy, nylon)."""
    x = np.asarray(x)
    mats = (lit.AL_ALLOY, lit.NYLON)
    # spin -V_s/r about y makes the contact point (at -r z) slide along +x
    # the paper's e = 0.5 and, to show the tangential reversal undamped, e = 1
    runs = [(m, e) for e in (SPIN_E, 1.0) for m in mats]
    cases = [Case(m, lit.RIGID, (SPIN_R,), ((0, 0, -SPIN_VN),), ((0, -s / SPIN_R, 0),),
                  e, SPIN_MU) for m, e in runs for s in 3.5 * SPIN_MU * (1 + e) * SPIN_VN / x]
    res, v, w = _oblique(cases, steps_per_contact)
    out, checks, plot = [], [], []
    for k, (m, e) in enumerate(runs):
        sl = slice(k * len(x), (k + 1) * len(x))
        slip = v[sl, 0] - w[sl, 1] * SPIN_R
        vs = 3.5 * SPIN_MU * (1 + e) * SPIN_VN / x
        beta = -slip / vs
        tan_in, tan_out = vs / SPIN_VN, slip / v[sl, 2]
        out.append({"material": m.name, "normal_restitution": e, "friction": SPIN_MU,
                    "impacts": [{"spin_in_rad_s": float(vs[i] / SPIN_R), "x": float(x[i]),
                                 "beta": float(beta[i]), "tan_incident": float(tan_in[i]),
                                 "tan_recoil": float(tan_out[i]),
                                 "spin_out_rad_s": float(-w[sl, 1][i]),
                                 "velocity_out_m_s": float(v[sl, 0][i])}
                                for i in range(len(x))]})
        checks += _beta_checks(f"{m.name}, e = {e:g}", x, beta, tan_in, tan_out, e)
        plot.append({"material": m.name, "e": e, "x": x, "beta": beta, "tan_in": tan_in,
                     "tan_out": tan_out})
    ref = np.interp(np.log(lit.CHUNG_OOI_T6_BETA[0]), np.log(x), plot[0]["beta"])
    return {"title": "Impact of a spinning sphere with a rigid plane", "materials": out,
            "paper_curve_rms_difference": float(np.sqrt(np.mean(
                (ref - np.asarray(lit.CHUNG_OOI_T6_BETA[1])) ** 2))),
            "checks": checks, "_plot": plot}


TEST7_SPIN = tuple(float(s) for s in np.linspace(0.25, 25.0, 34))


def test7(steps_per_contact: int = 300, spins=TEST7_SPIN) -> dict:
    """Two identical spheres (aluminium alloy, copper) meet head-on at 0.2 m/s each, spinning.

    The paper's layout, as Kratos and PySPH set it up: spins w and -w about the same axis, so
    at the contact both surfaces move the same way, there is no slip, and the spins must come
    out unchanged with no tangential velocity. Because that layout exercises no friction,
    the same-sense layout (both spins +w, surfaces sliding past each other at 2 w r) is run as
    well and compared with the rigid-body result.
    """
    mats = (lit.AL_ALLOY, lit.COPPER)
    spins = np.asarray(spins)
    vel = ((0, 0, SPIN_VN), (0, 0, -SPIN_VN))
    paper = [Case(m, m, (SPIN_R, SPIN_R), vel, ((0, s, 0), (0, -s, 0)), SPIN_E, SPIN_MU)
             for m in mats for s in spins]
    same = [Case(m, m, (SPIN_R, SPIN_R), vel, ((0, s, 0), (0, s, 0)), SPIN_E, SPIN_MU)
            for m in mats for s in spins]
    dt, n = plan_steps(paper, "pair", steps_per_contact)
    res = run_impacts(paper + same, "pair", dt=dt, n_steps=n, tension="clamp")
    npap = len(paper)
    impulse = SPIN_MU * (1 + SPIN_E) * SPIN_VN  # mu J_n / m for each sphere
    w_crit = 3.5 * impulse / SPIN_R
    out, checks, plot = [], [], []
    for k, m in enumerate(mats):
        sl = slice(k * len(spins), (k + 1) * len(spins))
        sl2 = slice(npap + sl.start, npap + sl.stop)
        pv, pw = res.velocity[sl, 0, 0], res.spin[sl, 0, 1]
        vt, wy = res.velocity[sl2, 0, 0], res.spin[sl2, 0, 1]
        en = (res.velocity[sl, 1, 2] - res.velocity[sl, 0, 2]) / (2 * SPIN_VN)
        sliding = spins >= 1.5 * w_crit
        vt_rb = np.where(spins >= w_crit, -impulse, -spins * SPIN_R / 3.5)
        w_rb = np.where(spins >= w_crit, spins - 2.5 * impulse / SPIN_R, spins * 2.0 / 7.0)
        out.append({"material": m.name, "normal_restitution": SPIN_E, "friction": SPIN_MU,
                    "impacts": [{"spin_in_rad_s": float(s), "spin_out_rad_s": float(pw[i]),
                                 "tangential_velocity_out_m_s": float(pv[i]),
                                 "same_sense_spin_out_rad_s": float(wy[i]),
                                 "same_sense_tangential_velocity_out_m_s": float(vt[i])}
                                for i, s in enumerate(spins)]})
        checks.append(check(f"{m.name}: paper layout, spin unchanged (max |w' - w|, rad/s)",
                            np.abs(pw - spins).max(), 0.0, 1e-9, relative=False))
        checks.append(check(f"{m.name}: paper layout, no tangential velocity (max |v'|, m/s)",
                            np.abs(pv).max(), 0.0, 1e-9, relative=False))
        checks.append(_worst(f"{m.name}: normal restitution", en, np.full(len(spins), SPIN_E),
                             0.005))
        checks.append(_worst(f"{m.name}: same-sense spins, tangential velocity vs rigid-body "
                             "sliding", vt[sliding], vt_rb[sliding], SLIDING_TOL))
        checks.append(_worst(f"{m.name}: same-sense spins, spin vs w - 5 mu (1+e) v_n / (2 r)",
                             wy[sliding], w_rb[sliding], SLIDING_TOL))
        mom = np.abs(res.velocity[sl2, 0, 0] + res.velocity[sl2, 1, 0]).max()
        checks.append(check(f"{m.name}: tangential momentum conserved (|v0 + v1|, m/s)",
                            mom, 0.0, 1e-9, relative=False))
        plot.append({"material": m.name, "spin": spins, "vt": vt, "w": wy, "vt_rb": vt_rb,
                     "w_rb": w_rb, "w_crit": w_crit, "paper_vt": pv, "paper_w": pw})
    return {"title": "Impact of two identical spheres with spin", "normal_speed_m_s": SPIN_VN,
            "critical_spin_rad_s": w_crit, "materials": out, "checks": checks, "_plot": plot}


TEST8_RADIUS_RATIO = 5.0


def test8(steps_per_contact: int = 300, x=SPIN_X) -> dict:
    """A spinning sphere (r = 0.1 m, 0.2 m/s) hits a resting sphere of the same material and
    five times its radius (aluminium alloy, nylon). For any two solid spheres the slip changes
    by 3.5 mu J_n / m_eq per unit normal impulse, so the rigid-body result is that of test 6,
    and in this contact model the whole curve beta(x) is test 6's: checked."""
    x = np.asarray(x)
    vs = 3.5 * SPIN_MU * (1 + SPIN_E) * SPIN_VN / x
    mats = (lit.AL_ALLOY, lit.NYLON)
    r1 = TEST8_RADIUS_RATIO * SPIN_R
    # sphere 0 below moving +z; its contact point (at +r z) slides along +x for spin +V_s/r
    cases = [Case(m, m, (SPIN_R, r1), ((0, 0, SPIN_VN), (0, 0, 0)),
                  ((0, s / SPIN_R, 0), (0, 0, 0)), SPIN_E, SPIN_MU) for m in mats for s in vs]
    dt, n = plan_steps(cases, "pair", steps_per_contact)
    res = run_impacts(cases, "pair", dt=dt, n_steps=n, tension="clamp")
    t6 = test6(steps_per_contact, x)
    out, checks, plot = [], [], []
    for k, m in enumerate(mats):
        sl = slice(k * len(x), (k + 1) * len(x))
        v0, v1 = res.velocity[sl, 0], res.velocity[sl, 1]
        w0, w1 = res.spin[sl, 0], res.spin[sl, 1]
        slip = (v0[:, 0] + w0[:, 1] * SPIN_R) - (v1[:, 0] - w1[:, 1] * r1)
        beta = -slip / vs
        vn_out = v1[:, 2] - v0[:, 2]
        tan_in, tan_out = vs / SPIN_VN, slip / vn_out
        m0 = float(sphere_mass(SPIN_R, m.density))
        m1 = float(sphere_mass(r1, m.density))
        out.append({"material": m.name, "normal_restitution": SPIN_E, "friction": SPIN_MU,
                    "radius_ratio": TEST8_RADIUS_RATIO, "mass_ratio": m1 / m0,
                    "impacts": [{"spin_in_rad_s": float(vs[i] / SPIN_R), "x": float(x[i]),
                                 "beta": float(beta[i]), "tan_incident": float(tan_in[i]),
                                 "tan_recoil": float(tan_out[i]),
                                 "spin_out_rad_s": float(w0[i, 1])} for i in range(len(x))]})
        checks += _beta_checks(m.name, x, beta, tan_in, tan_out, SPIN_E)
        b6 = t6["_plot"][k]["beta"]  # the e = 0.5 run of the same material
        checks.append(check(f"{m.name}: beta(x) equals test 6's (max |difference|)",
                            np.abs(beta - b6).max(), 0.0, 0.01, relative=False))
        plot.append({"material": m.name, "x": x, "beta": beta, "beta6": b6,
                     "tan_in": tan_in, "tan_out": tan_out})
    return {"title": "Impact of two differently sized spheres with spin", "materials": out,
            "checks": checks, "_plot": plot}


TESTS = {f"test{i}": f for i, f in enumerate(
    (test1, test2, test3, test4, test5, test6, test7, test8), start=1)}
