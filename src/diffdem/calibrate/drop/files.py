"""The files of a drop fit (``diffdem fit-restitution --out``): fit.json, fitted_force.csv
and fit.png, each whole or not at all, the JSON last (its presence marks a complete set)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from diffdem.io._atomic import replacing


def write_outputs(folder: Path, plan, out, report: dict) -> None:
    """fit.json, fitted_force.csv (window samples: measured vs fitted) and fit.png."""
    from diffdem.calibrate.drop.plots import plot_fit
    from diffdem.outputs import write_json

    folder.mkdir(parents=True, exist_ok=True)
    prep = plan.prep
    rows = []
    fitted = np.asarray(out.sim_samples)
    for k in range(prep.times.shape[0]):
        n = int(prep.mask[k].sum())
        t = prep.times[k, :n] + prep.t_ref
        rows.append(np.column_stack([np.full(n, k + 1), t, prep.values[k, :n], fitted[k, :n]]))
    table = np.concatenate(rows)
    header = ("impact,time_s,force_measured_N,force_fitted_N\n# samples of the record in the "
              f"fitted windows; fitted = simulation (e_n = {report['e_n_last_iterate']:.6g}, "
              f"tension '{report['tension']}') + fitted offset")
    with replacing(folder / "fitted_force.csv") as tmp:
        np.savetxt(tmp, table, delimiter=",", fmt=["%d", "%.9f", "%.6g", "%.6g"],
                   header=header, comments="")
    with replacing(folder / "fit.png") as tmp:
        plot_fit(plan, out, report, tmp)
    write_json(folder / "fit.json", report)
