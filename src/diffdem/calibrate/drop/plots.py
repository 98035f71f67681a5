"""The fit report picture: measured vs fitted force around each impact, loss per iteration."""

from __future__ import annotations

import numpy as np


def plot_fit(plan, out, report: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from diffdem.calibrate.drop.plan import sample_force_curve

    prep = plan.prep
    K = prep.times.shape[0]
    fig, axes = plt.subplots(1, K + 1, figsize=(3.6 * (K + 1), 3.4), squeeze=False)
    axes = axes[0]
    fitted = np.asarray(out.sim_samples)
    for k in range(K):
        ax = axes[k]
        n = int(prep.mask[k].sum())
        t0 = prep.impacts[k].peak_time
        t = prep.times[k, :n] + prep.t_ref
        ax.plot((t - t0) * 1e6, prep.values[k, :n], ".", ms=3, color="0.35", label="measured")
        tc, fc = sample_force_curve(plan, out, k)
        ax.plot((tc - t0) * 1e6, fc, "-", lw=1.2, color="C0", label="fitted model")
        ax.plot((t - t0) * 1e6, fitted[k, :n], "x", ms=3, color="C3",
                label="fitted at sample times")
        ax.set_title(f"impact {k + 1}")
        ax.set_xlabel("time from measured peak [µs]")
        if k == 0:
            ax.set_ylabel("plate force [N]")
            ax.legend(fontsize=7, loc="upper right")
    ax = axes[K]
    losses = np.asarray(out.losses)
    nf = plan.opts.feature_iterations
    it = np.arange(1, losses.size + 1)
    ax.semilogy(it[:nf], np.maximum(losses[:nf], 1e-300), color="C1", label="features")
    ax.semilogy(it[nf:], np.maximum(losses[nf:], 1e-300), color="C0",
                label="samples, best start (chi²/2)")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    ax.set_title("loss per iteration")
    ax.legend(fontsize=7)
    e = report["e_n"]
    head = (f"e_n = {e:.5f} ± {report['e_n_std']:.2g}" if e is not None
            else "NOT CONVERGED (no e_n)")
    fig.suptitle(f"{head}   [{report['tension']}: {report['tension_variant'].split(' (')[0]}]"
                 f"   {report['data']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)
