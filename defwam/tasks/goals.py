"""Goal point clouds: loading (``.npy``) and checking against a task's environment (numpy).

Goals come from held-out episodes (``defwam.data.goals_from_dataset``), from a task's presets
(``Task.make_preset`` / ``Task.default_goal``) or from a ``.npy`` file of shape (N, 3).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from defwam.tasks.base import get_task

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
    """``get_task(task).validate_goal(goal, num_particles, max_points)``: check a goal (N_g, 3) against an env
    of ``task`` (a Task or its name) with ``num_particles`` particles; returns it as float32 (ValueError names
    the problem)."""
    return get_task(task).validate_goal(goal, num_particles, max_points)
