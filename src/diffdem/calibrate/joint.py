"""One fit of contact parameters to several experiments at once: the joint calibration's
TOML schema, its experiments (drop-test records, whose e_n is the bowl's
``contact.restitution_cs``, and the bowl's measured mean force, one parameter fitted through a
line of bowl runs, :mod:`diffdem.calibrate.bowl`), the bowl runs it makes, reads and resumes,
and the fit (:func:`calibrate`). ``diffdem calibrate`` is its command; every key:
docs/calibrate.md.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from diffdem.errors import InputError, plain
from diffdem.schema import INTEGER, NUMBER, NUMBERS, STRING, STRINGS, Key

DROP_RESTITUTION = "contact.restitution_cs"


def _bowl_parameters() -> tuple:
    from diffdem.sensitivity.bowl import BOWL_PARAMETERS, ROD_SPEED

    return (*BOWL_PARAMETERS, ROD_SPEED)


TABLES = {
    "fit": {
        "iterations": Key(INTEGER, 40, "–", "Levenberg-Marquardt iterations of the joint fit",
                          lo=5),
        "max_chi2_red": Key(NUMBER, 4.0, "–", "largest reduced χ² of the joint fit that still "
                            "reports values", lo=1.0),
    },
    "drop": {
        "configs": Key(STRINGS, ["sample"], "–", "drop-test TOMLs (docs/drop.md; paths relative "
                       "to this file), each one record; `\"sample\"` is the packaged record. "
                       "Their e_n is fitted as `contact.restitution_cs`"),
    },
    "bowl": {
        "config": Key(STRING, None, "–", "the bowl scene's TOML (docs/bowl.md; relative to "
                      "this file)", default_text="the paper's scene"),
        "measured_F_n_N": Key(NUMBER, -2.59, "N", "measured mean normal force on the rod "
                              "(default: the paper's)"),
        "measured_sigma_N": Key(NUMBER, 0.66, "N", "its uncertainty (the paper's ± 0.66 N, the "
                                "spread of the measured force, is used as the uncertainty of "
                                "the mean: a conservative choice)", lo=0.0, open=(True, False)),
        "parameter": Key(STRING, "contact.friction_cs", "–", "the bowl parameter fitted "
                         "(`table.key` of docs/bowl.md, or `rod.speed`); the measured mean is "
                         "one number and fixes one parameter",
                         choices=_bowl_parameters()),
        "values": Key(NUMBERS, None, "as the parameter", "the parameter's values at which the "
                      "bowl is run; the line through the mean forces of these runs and of "
                      "`extra_runs` (at least two distinct values) is the model",
                      default_text="the configured value ± 0.1 (dimensionless) or ± 20 %"),
        "runs": Key(STRING, None, "–", "folder of the bowl runs (relative to this file): "
                    "`PARAMETER_VALUE.h5` as `diffdem bowl --out` writes them",
                    default_text="`calibrate_runs`"),
        "extra_runs": Key(STRINGS, [], "–", "further `diffdem bowl --out` files of the same "
                          "scene (differing only in the parameter) added to the line"),
        "restitution_tolerance": Key(NUMBER, 0.01, "–", "with a drop record, the bowl runs' "
                                     "`contact.restitution_cs` may differ from the drop's e_n "
                                     "by this much; more, and the fit reports no value", lo=0.0),
    },
}


def load(path: str | None) -> dict:
    """The calibration's tables (defaults filled in), the experiments it names and its folder."""
    from diffdem.config import read_toml
    from diffdem.schema import validate

    doc = {"drop": {}, "bowl": {}} if path is None else read_toml(path)
    source = "<defaults>" if path is None else str(path)
    values = validate(doc, TABLES, source, docs="docs/calibrate.md")
    base = Path.cwd() if path is None else Path(path).resolve().parent
    if "drop" not in doc and "bowl" not in doc:
        raise InputError(f"{source}: names no experiment: give a [drop] table, a [bowl] table "
                         "or both")
    return {"values": values, "drop": "drop" in doc, "bowl": "bowl" in doc, "base": base,
            "source": source}


def _path(base: Path, name: str) -> Path:
    p = Path(name)
    return p if p.is_absolute() else base / p


# ---------------------------------------------------------------- drop records
def drop_experiments(spec: dict) -> tuple[list, list]:
    """The drop records' experiments (e_n as contact.restitution_cs) and their fit reports."""
    from dataclasses import replace

    from diffdem.calibrate.drop import drop_experiment
    from diffdem.calibrate.drop.plan import SAMPLE_CONFIG, plan, run_plans, summary
    from diffdem.calibrate.experiment import rename
    from diffdem.compilation import enable_persistent_cache
    from diffdem.config import load_drop_config

    plans, names = [], []
    for c in spec["values"]["drop"]["configs"]:
        if c == "sample":
            cfg = replace(load_drop_config(SAMPLE_CONFIG), source=f"<sample> {SAMPLE_CONFIG.name}")
            name = "sample"
        else:
            cfg = load_drop_config(_path(spec["base"], c))
            name = Path(c).stem
        plans.append(plan(cfg))
        names.append(name if name not in names else f"{name}{len(names) + 1}")
    enable_persistent_cache()
    outs, _ = run_plans(plans)
    reports = [summary(p, o) for p, o in zip(plans, outs, strict=True)]
    exps = [rename(drop_experiment(p, o, f"drop_{n}"), {"e_n": DROP_RESTITUTION})
            for p, o, n in zip(plans, outs, names, strict=True)]
    return exps, reports


# ---------------------------------------------------------------- the bowl

def _same(a, b) -> bool:
    if isinstance(a, int | float) and isinstance(b, int | float):
        return math.isclose(float(a), float(b), rel_tol=1e-12, abs_tol=0.0)
    return str(a) == str(b)


def read_run(path: Path, cfg, parameter: str):
    """A `diffdem bowl --out` file as a :class:`~diffdem.calibrate.bowl.Run`; InputError if it
    is not a run of ``cfg``'s scene with only ``parameter`` changed."""
    import h5py
    import numpy as np

    from diffdem.calibrate.bowl import Run
    from diffdem.scenes.bowl import stored_parameters

    try:
        with h5py.File(path, "r") as fh:
            stored = {k: (v.decode() if isinstance(v, bytes) else
                          v.item() if isinstance(v, np.generic) else v)
                      for k, v in fh["parameters"].attrs.items()}
            summary = json.loads(fh.attrs["summary_json"])
    except (OSError, KeyError, ValueError) as err:
        raise InputError(f"{path}: not a `diffdem bowl --out` file ({err})") from None
    want = stored_parameters(cfg)
    for k, v in want.items():
        if k == parameter:
            continue
        if k not in stored or not _same(stored[k], v):
            raise InputError(f"{path}: {k} = {plain(stored.get(k))} in this run but "
                             f"{plain(v)} in the bowl scene ({cfg.source}): a run of another "
                             f"scene (only {parameter} may differ)")
    if parameter not in stored:
        raise InputError(f"{path}: has no value of {parameter}")
    return Run(float(stored[parameter]), float(summary["F_n_mean_N"]),
               float(summary["F_n_sem_N"]), str(path)), summary


def default_values(key: Key, centre: float) -> list[float]:
    """Where the bowl is run when ``bowl.values`` is not given: centre ± 0.1 for a
    dimensionless parameter, ± 20 % otherwise, kept inside the key's bounds."""
    step = 0.1 if key.unit == "–" else 0.2 * abs(centre)
    lo, hi = centre - step, centre + step
    if key.lo is not None:
        lo = max(lo, key.lo + 0.5 * (centre - key.lo))
    if key.hi is not None:
        hi = min(hi, key.hi - 0.5 * (key.hi - centre))
    return [round(lo, 12), round(hi, 12)]


def run_file(folder: Path, parameter: str, value: float) -> Path:
    """Where the bowl run at ``parameter = value`` lives in a runs folder."""
    return folder / f"{parameter}_{value:g}.h5"


def make_run(config: Path | None, parameter: str, value: float, folder: Path,
             progress: bool = True) -> Path:
    """The bowl scene ``config`` run at ``parameter = value`` into ``folder`` (read if its file
    exists, resumed if a run was killed); its path."""
    from diffdem import study
    from diffdem.config import load_bowl_config
    from diffdem.scenes import bowl

    out = run_file(folder, parameter, value)
    if not out.is_file():
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise InputError(f"bowl.runs {folder}: cannot write ({err})") from None
        table, key = parameter.split(".")
        scene = bowl.scene(load_bowl_config(config, {(table, key): value}))
        study.simulate(scene, out=out,
                       progress=study.progress_line("bowl", sys.stderr) if progress else None)
    return out


def bowl_runs(spec: dict, progress: bool):
    """The bowl scene, the fitted parameter's schema key and configured value, and its runs
    (made where missing)."""
    from diffdem.config import load_bowl_config
    from diffdem.scenes.bowl import BOWL_TABLES
    from diffdem.sensitivity.bowl import parameter_values

    b = spec["values"]["bowl"]
    config = None if b.get("config") is None else _path(spec["base"], b["config"])
    if config is not None and not config.is_file():
        raise InputError(f"bowl.config = {plain(b['config'])}: {config} is not a file")
    cfg = load_bowl_config(config)
    parameter = b["parameter"]
    table, key = parameter.split(".")
    schema_key = BOWL_TABLES[table][key]
    centre = parameter_values(cfg, [parameter])[parameter]
    values = b["values"] if "values" in b else default_values(schema_key, centre)
    for i, v in enumerate(values):  # the scene's reader checks each (bounds, the dt, the rod)
        try:
            load_bowl_config(config, {(table, key): v})
        except InputError as err:
            raise InputError(f"{spec['source']}: bowl.values[{i}] = {plain(v)}: {err}") from None
    folder = _path(spec["base"], b.get("runs") or "calibrate_runs")
    runs, summaries = [], []
    for p in b["extra_runs"]:
        run, s = read_run(_path(spec["base"], p), cfg, parameter)
        runs.append(run)
        summaries.append(s)
    for i, v in enumerate(values):
        if progress and not run_file(folder, parameter, v).is_file():
            print(f"calibrate: bowl run {i + 1} of {len(values)}: {parameter} = {v:g} -> "
                  f"{run_file(folder, parameter, v)}", file=sys.stderr, flush=True)
        out = make_run(config, parameter, v, folder, progress)
        run, s = read_run(out, cfg, parameter)
        runs.append(run)
        summaries.append(s)
    return cfg, schema_key, centre, runs, summaries


# ---------------------------------------------------------------- the fit
def calibrate(spec: dict, progress: bool = True) -> dict:
    """Build the experiments, fit them jointly, and the report (a JSON-able dict)."""
    from diffdem.calibrate import bowl as bowl_exp
    from diffdem.calibrate.experiment import fit_all

    experiments, report = [], {"config": spec["source"]}
    reasons: dict[str, list] = {}  # parameter -> why it gets no value
    drop_reports = []
    if spec["drop"]:
        exps, drop_reports = drop_experiments(spec)
        experiments += exps
        for r in drop_reports:
            if not r["converged"]:
                why = [w for w in r["warnings"] if w.startswith("NOT CONVERGED")]
                reasons.setdefault(DROP_RESTITUTION, []).append(
                    f"the drop record {r['data']} has no e_n of its own"
                    + (f" ({why[0]})" if why else ""))
        report["drop"] = drop_reports
    resp = None
    if spec["bowl"]:
        b = spec["values"]["bowl"]
        cfg, schema_key, centre, runs, summaries = bowl_runs(spec, progress)
        resp = bowl_exp.response(b["parameter"], centre, runs)
        span = max(resp.hi - resp.lo, 1e-12)
        experiments.append(bowl_exp.bowl_experiment(
            "bowl", resp, b["measured_F_n_N"], b["measured_sigma_N"],
            bowl_exp.bound(schema_key, centre, span)))
        e_bowl = cfg["contact"]["restitution_cs"]
        if spec["drop"] and b["parameter"] != DROP_RESTITUTION:
            for r in drop_reports:
                e = r.get("e_n_last_iterate")
                if e is not None and abs(e - e_bowl) > b["restitution_tolerance"]:
                    reasons.setdefault(b["parameter"], []).append(
                        f"the bowl runs use contact.restitution_cs = {e_bowl:g}, the drop "
                        f"record {r['data']} gives e_n = {e:.4g} (more than "
                        f"bowl.restitution_tolerance = {b['restitution_tolerance']:g} apart): "
                        "set contact.restitution_cs in the bowl's TOML")
        report["bowl"] = {
            "config": cfg.source, "parameter": b["parameter"], "configured_value": centre,
            "measured_F_n_N": b["measured_F_n_N"], "measured_sigma_N": b["measured_sigma_N"],
            "runs": [{"value": r.value, "F_n_mean_N": r.F_n, "F_n_sem_N": r.sem,
                      "file": r.source, "sem_levelled_off": s.get("F_n_sem_converged"),
                      "warnings": s.get("warnings", [])}
                     for r, s in zip(runs, summaries, strict=True)],
            "response": {"F_n_at_configured_N": float(resp.coef[0]),
                         "F_n_at_configured_std_N": math.sqrt(resp.cov[0, 0]),
                         "slope_N_per_unit": float(resp.coef[1]),
                         "slope_std_N_per_unit": resp.slope_std,
                         "chi2": resp.chi2, "dof": resp.dof,
                         "linearity_p": resp.linearity_p}}
    r = fit_all(*experiments, iterations=spec["values"]["fit"]["iterations"],
                max_chi2_red=spec["values"]["fit"]["max_chi2_red"])
    physical = sorted(set().union(*(e.shared for e in experiments)))
    for k in physical:  # the fit's own verdict holds for every parameter
        reasons[k] = list(r.reasons) + reasons.get(k, [])
    if resp is not None:
        value = r.values[resp.parameter]
        reasons[resp.parameter] += [why for why, applies in bowl_exp.checks(
            resp, value, spec["values"]["bowl"]["measured_F_n_N"],
            spec["values"]["bowl"]["measured_sigma_N"]).items() if applies]
        pred, pred_std = resp.predict(value)
        report["bowl"]["predicted_F_n_N"] = pred
        report["bowl"]["predicted_F_n_std_N"] = pred_std
    ok = {k: not reasons[k] for k in physical}
    if resp is not None and not ok[resp.parameter]:  # no prediction from a refused value
        report["bowl"].update(predicted_F_n_N=None, predicted_F_n_std_N=None)
    report.update({
        "converged": all(ok.values()),
        "reasons": list(dict.fromkeys(w for k in physical for w in reasons[k])),
        "parameters": {k: {"value": r.values[k] if ok[k] else None,
                           "std": r.std[k] if ok[k] else None, "last_iterate": r.values[k],
                           "reasons": reasons[k]} for k in physical},
        # a refused fit's nuisances are the last iterate's, with no error bar of its own
        "nuisances": {k: {"value": r.values[k], "std": r.std[k] if all(ok.values()) else None}
                      for k in r.names if k not in physical},
        "chi2": r.chi2, "dof": r.dof, "chi2_red": r.chi2_red})
    return report
