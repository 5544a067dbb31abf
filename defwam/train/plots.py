"""``curves.png`` from a run's ``log.csv``: one panel per group of columns (train / validation curves)."""

from __future__ import annotations

import csv

__all__ = ["plot_curves"]

#: DefWAM's panel: the Huber flow loss, train and validation.
LOSS_PANEL = ("Huber flow loss", (("loss", "train"), ("val_loss", "val")))


def plot_curves(csv_path, png_path, panels=(LOSS_PANEL,)) -> None:
    """PNG of ``log.csv`` columns against step. ``panels``: ``(ylabel, ((column, label), ...))`` per panel; a
    column whose name starts with ``val`` is drawn with markers (validation steps); a panel whose values are all
    positive is log-scaled. Without matplotlib (a bare GPU image) nothing is drawn: the CSV has the numbers."""
    try:
        import matplotlib
    except ImportError:
        return
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4), dpi=100, squeeze=False)
    for ax, (ylabel, columns) in zip(axes[0], panels):
        values = []
        for col, label in columns:
            pts = [(int(r["step"]), float(r[col])) for r in rows if r.get(col) not in (None, "")]
            if pts:
                xs, ys = zip(*pts)
                values += ys
                if col.startswith("val"):
                    ax.plot(xs, ys, "o-", label=label, lw=1.5, ms=3)
                else:
                    ax.plot(xs, ys, label=label, lw=1)
        ax.set_xlabel("step")
        ax.set_ylabel(ylabel)
        if values and all(v > 0 for v in values):
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend()
    fig.tight_layout()
    fig.savefig(png_path)
    plt.close(fig)
