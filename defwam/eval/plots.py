"""Evaluation plots (matplotlib, Agg backend): Fig. 3-style box plot and rollout filmstrips."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["box_plot", "box_plot_from_csvs", "filmstrip"]


def _save(fig, path) -> Path:
    """Write ``fig`` to ``path`` (parent folders created), close it, return the path."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def box_plot(groups: dict[str, np.ndarray], path: str | Path, ylabel: str = "per-particle L2 to goal (m)",
             title: str = "") -> Path:
    """Box plot of one value per trial for each named group (e.g. {"Init L2": ..., "DefWAM": ...}),
    with the individual trials overlaid as jittered dots (as the paper's Fig. 3). Returns the PNG path."""
    plt = _plt()
    names = list(groups)
    data = [np.asarray(groups[n], dtype=float) for n in names]
    data = [d[np.isfinite(d)] for d in data]
    fig, ax = plt.subplots(figsize=(1.6 + 1.4 * len(names), 4.0), dpi=120)
    ax.boxplot(data, showfliers=False, widths=0.55)
    ax.set_xticks(range(1, len(names) + 1), names)
    rng = np.random.default_rng(0)
    for i, d in enumerate(data):
        ax.scatter(i + 1 + rng.uniform(-0.12, 0.12, len(d)), d, s=10, alpha=0.6, color="k", zorder=3)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def filmstrip(records: list, path: str | Path, num_frames: int = 5, labels: list[str] | None = None) -> Path:
    """Top-down (x-y) views of a few rollouts: one row per record, ``num_frames`` evenly spaced frames from
    the first to the last (blue = scene, green = goal, grey = robot points, red = obstacle points).

    records: ``RolloutRecord`` objects (or dicts of arrays with ``scene_points``, ``robot_points``,
    ``goal`` and optionally ``obstacle_points``, ``goal_distance``). Returns the PNG path.
    """
    plt = _plt()
    if not records:
        raise ValueError("filmstrip needs at least one record")
    rows = len(records)
    fig, axes = plt.subplots(rows, num_frames, figsize=(2.3 * num_frames, 2.3 * rows), dpi=110, squeeze=False)
    for r, rec in enumerate(records):
        arr = rec.arrays if hasattr(rec, "arrays") else rec
        scene, robot, goal = arr["scene_points"], arr["robot_points"], arr["goal"]
        obst = arr.get("obstacle_points", np.zeros((0, 3)))
        dist = arr.get("goal_distance")
        T = scene.shape[0]
        idx = np.unique(np.linspace(0, T - 1, num_frames).round().astype(int))
        allp = np.concatenate([scene.reshape(-1, 3), goal.reshape(-1, 3)])
        lo, hi = allp[:, :2].min(0), allp[:, :2].max(0)
        c, half = (lo + hi) / 2, max((hi - lo).max() / 2, 0.05) * 1.15
        for j in range(num_frames):
            ax = axes[r, j]
            ax.set_xticks([]), ax.set_yticks([])
            ax.set_aspect("equal")
            ax.set_xlim(c[0] - half, c[0] + half)
            ax.set_ylim(c[1] - half, c[1] + half)
            if j >= len(idx):
                ax.axis("off")
                continue
            t = idx[j]
            if len(obst):
                ax.scatter(obst[:, 0], obst[:, 1], s=2, c="tab:red", alpha=0.3, lw=0)
            ax.scatter(goal[:, 0], goal[:, 1], s=4, c="tab:green", alpha=0.5, lw=0)
            ax.scatter(robot[t, :, 0], robot[t, :, 1], s=1, c="0.55", alpha=0.35, lw=0)
            ax.scatter(scene[t, :, 0], scene[t, :, 1], s=4, c="tab:blue", lw=0)
            title = f"t={t}"
            if dist is not None:
                title += f"  d={float(dist[t]) * 100:.1f}cm"
            ax.set_title(title, fontsize=8)
        if labels:
            axes[r, 0].set_ylabel(labels[r], fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def box_plot_from_csvs(runs: dict[str, str | Path], path: str | Path, column: str = "final_l2",
                       init_column: str | None = "init_l2", ylabel: str = "per-particle L2 to goal (m)",
                       title: str = "") -> Path:
    """Fig. 3-style comparison of several ``defwam eval`` runs: one box per run (``{label: trials.csv}``),
    plus an "Init" box of ``init_column`` from the first run (None to omit)."""
    import csv

    groups: dict[str, list[float]] = {}
    for i, (label, p) in enumerate(runs.items()):
        with open(p, newline="") as f:
            rows = list(csv.DictReader(f))
        if not rows or column not in rows[0]:
            raise ValueError(f"{p}: no column {column!r}")
        if i == 0 and init_column:
            groups["Init"] = [float(r[init_column]) for r in rows if r.get(init_column, "") != ""]
        groups[label] = [float(r[column]) for r in rows if r.get(column, "") != ""]
    return box_plot(groups, path, ylabel=ylabel, title=title)
