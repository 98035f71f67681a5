"""The tornado chart of normalised sensitivities (matplotlib, Agg)."""

from __future__ import annotations


def plot_tornado(report: dict, path, outputs=None, title: str = "") -> None:
    """One panel per output: the parameters' ∂ln y/∂ln θ as horizontal bars, largest on top."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    norm = report["normalised"]
    outputs = list(outputs or norm)
    cols = min(3, len(outputs))
    rows = -(-len(outputs) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 0.45 * len(
        next(iter(norm.values()))) * rows + 1.2 * rows), squeeze=False)
    for ax, out in zip(axes.flat, outputs, strict=False):
        items = sorted(((k, v) for k, v in norm[out].items() if v is not None),
                       key=lambda kv: abs(kv[1]))
        ax.barh([k for k, _ in items], [v for _, v in items],
                color=["tab:red" if v < 0 else "tab:blue" for _, v in items])
        ax.axvline(0.0, color="k", lw=0.6)
        ax.set_title(out, fontsize=9)
        ax.set_xlabel("∂ln y / ∂ln θ", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(outputs):]:
        ax.set_visible(False)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
