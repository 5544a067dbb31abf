"""Goal point clouds: loading (``.npy``) and checking against a task's environment (numpy).

Goals come from held-out episodes (``defwam.data.goals_from_dataset``), from a task's presets
(``Task.make_preset`` / ``Task.default_goal``) or from a ``.npy`` file of shape (N, 3).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["load_goal", "validate_goal"]


def load_goal(path: str | Path) -> np.ndarray:
    """Load a goal point cloud from a ``.npy`` file holding an (N, 3) float array (metres)."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"goal file not found: {p}")
    if p.suffix != ".npy":
        raise ValueError(f"goal file must be a .npy array of shape (N, 3), got {p.name}")
    arr = np.load(p, allow_pickle=False)
    return np.asarray(arr, dtype=np.float32)


def validate_goal(goal, task, num_particles: int, max_points: int = 200_000) -> np.ndarray:
    """Check a goal against the environment; returns it as (N_g, 3) float32.

    task: a ``Task`` or its name. Tasks with correspondence (rope) need exactly ``num_particles`` points
    (one per bead, same order); the others (granular) accept any count in [1, max_points]. Raises
    ValueError naming the problem (shape, NaN/inf, size, range).
    """
    from defwam.tasks.base import get_task

    task = get_task(task)
    g = np.asarray(goal)
    if g.ndim != 2 or g.shape[1] != 3:
        raise ValueError(f"goal must have shape (N, 3), got {g.shape}")
    if not np.issubdtype(g.dtype, np.number):
        raise ValueError(f"goal must be numeric, got dtype {g.dtype}")
    g = g.astype(np.float32)
    if not np.all(np.isfinite(g)):
        raise ValueError("goal contains NaN or inf")
    if task.correspondence and g.shape[0] != num_particles:
        raise ValueError(f"{task.name} goal must have one point per particle ({num_particles}), got {g.shape[0]}")
    if not 1 <= g.shape[0] <= max_points:
        raise ValueError(f"goal must have between 1 and {max_points} points, got {g.shape[0]}")
    if np.abs(g).max() > 5.0:
        raise ValueError(f"goal coordinates must be metres in the workspace (|x| <= 5 m), got max {np.abs(g).max():.3g}")
    return g
