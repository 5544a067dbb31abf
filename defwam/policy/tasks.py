"""Task definitions: goal distance, how a rollout ends, and the rope-hang success check.

Tasks (``TASKS``):

- ``rope``: reshape a rope on the table to a goal. Goal distance = per-particle L2 (particle i of the goal
  is particle i of the rope; goals are final rope states).
- ``rope-hang``: drape the rope over the stand's peg. Goal distance as for ``rope``; success after the
  robot lets go and the rope settles: see :func:`rope_hang_success`.
- ``granular``: shape sand with the paddle. Goal distance = Chamfer (mean convention, see
  ``defwam.metrics``), since sand particles have no meaningful correspondence to a goal cloud.

Goals come from held-out episodes (``defwam.data.goals_from_dataset``) or from a ``.npy`` file of shape
(N, 3); :func:`validate_goal` checks shape, finiteness and size against the environment.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from defwam import metrics

__all__ = ["TaskSpec", "TASKS", "get_task", "load_goal", "validate_goal", "goal_distance", "Peg", "find_peg",
           "rope_hang_success"]


@dataclass(frozen=True)
class TaskSpec:
    """What a task means for the closed loop.

    name: "rope" | "rope-hang" | "granular" (also the simulator task).
    distance: goal distance used for early stopping and per-step logging: "l2" (per-particle) or "chamfer".
    correspondence: goal points correspond one-to-one to scene particles (rope tasks).
    release_at_end: after the policy stops, open the gripper and hold the arm for ``settle_steps``.
    settle_steps: env steps simulated after release before the final metrics / success are measured.
    max_steps: default step budget of a rollout.
    """

    name: str
    distance: str
    correspondence: bool
    release_at_end: bool
    settle_steps: int
    max_steps: int


TASKS: dict[str, TaskSpec] = {
    # budgets: 1.5x the play episodes' default length (100 steps = 10 s), goals are their final states
    "rope": TaskSpec("rope", "l2", True, False, 0, 150),
    "rope-hang": TaskSpec("rope-hang", "l2", True, True, 10, 150),
    "granular": TaskSpec("granular", "chamfer", False, False, 0, 150),
}


def get_task(name: str) -> TaskSpec:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; choose one of {sorted(TASKS)}")
    return TASKS[name]


def load_goal(path: str | Path) -> np.ndarray:
    """Load a goal point cloud from a ``.npy`` file holding an (N, 3) float array (metres)."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"goal file not found: {p}")
    if p.suffix != ".npy":
        raise ValueError(f"goal file must be a .npy array of shape (N, 3), got {p.name}")
    arr = np.load(p, allow_pickle=False)
    return np.asarray(arr, dtype=np.float32)


def validate_goal(goal, task: TaskSpec | str, num_particles: int, max_points: int = 200_000) -> np.ndarray:
    """Check a goal against the environment; returns it as (N_g, 3) float32.

    Rope tasks need exactly ``num_particles`` points (one per bead, same order). Granular accepts any
    count in [1, max_points]. Raises ValueError naming the problem (shape, NaN/inf, size, range).
    """
    task = get_task(task) if isinstance(task, str) else task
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


def goal_distance(task: TaskSpec | str, scene_points: np.ndarray, goal: np.ndarray) -> float:
    """The task's goal distance (metres) between the full scene state (N_s, 3) and the goal (N_g, 3)."""
    task = get_task(task) if isinstance(task, str) else task
    if task.distance == "l2":
        return metrics.per_particle_l2(scene_points, goal)
    return metrics.chamfer(scene_points, goal, "mean")


# ------------------------------------------------------------------ rope-hang success


@dataclass
class Peg:
    """A (roughly horizontal) cylindrical peg: centre (3,), unit axis (3,), radius and half length, metres."""

    center: np.ndarray
    axis: np.ndarray
    radius: float
    half_length: float

    def __post_init__(self):
        self.center = np.asarray(self.center, dtype=np.float64).reshape(3)
        a = np.asarray(self.axis, dtype=np.float64).reshape(3)
        n = np.linalg.norm(a)
        if not np.isfinite(n) or n < 1e-9:
            raise ValueError(f"Peg.axis must be a non-zero vector, got {a}")
        self.axis = a / n
        if not self.radius > 0:
            raise ValueError(f"Peg.radius must be positive, got {self.radius}")
        if not self.half_length > 0:
            raise ValueError(f"Peg.half_length must be positive, got {self.half_length}")
        if abs(self.axis[2]) > 0.9:
            raise ValueError(f"Peg.axis {self.axis} is nearly vertical; the hang check needs a horizontal-ish peg")

    def frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(axis a, up u, side n): u = world z made perpendicular to a; n = a x u (horizontal)."""
        a = self.axis
        u = np.array([0.0, 0.0, 1.0]) - a[2] * a
        u /= np.linalg.norm(u)
        n = np.cross(a, u)
        return a, u, n


def find_peg(obstacles) -> Peg:
    """The peg among an env's obstacle descriptions (``Obstacle`` objects or their ``to_dict()``).

    Picks the obstacle named like "peg" (else the only capsule / cylinder). Raises ValueError if none.
    """
    items = list(obstacles or [])
    if items and isinstance(items[0], (list, tuple)):  # per-environment lists: take env 0
        items = list(items[0])
    cands = []
    for o in items:
        d = o if isinstance(o, dict) else o.to_dict()
        kind = d.get("type", d.get("kind"))
        if kind in ("capsule", "cylinder"):
            cands.append(d)
    named = [d for d in cands if "peg" in str(d.get("name", "")).lower()]
    pick = named or cands
    if len(pick) != 1:
        raise ValueError(f"cannot identify the peg among obstacles {[ (d.get('name'), d.get('type')) for d in cands]}")
    d = pick[0]
    return Peg(center=d["position"], axis=d["axis"], radius=float(d["radius"]), half_length=float(d["half_length"]))


def _rope_samples(p: np.ndarray, per_segment: int = 3) -> np.ndarray:
    """Bead centres plus points along each segment between consecutive beads (chain order)."""
    if p.shape[0] < 2 or per_segment <= 0:
        return p
    s = np.linspace(0, 1, per_segment + 2)[1:-1]
    seg = p[:-1, None, :] * (1 - s)[None, :, None] + p[1:, None, :] * s[None, :, None]
    return np.concatenate([p, seg.reshape(-1, 3)])


def rope_hang_success(scene_points, peg: Peg, particle_radius: float, held=None,
                      contact_tol: float = 0.004, axial_margin: float = 0.01) -> tuple[bool, dict]:
    """Is the rope hanging over the peg? Measured on the settled, released rope.

    scene_points: (N, 3) bead centres in chain order; peg: :class:`Peg`; particle_radius: bead radius (m);
    held: optional (N,) bool, beads still attached to the gripper (any -> failure).

    In the peg frame (axis a, up u = world z perpendicular to a, side n = a x u), for a bead at offset
    ``r = p - center`` with axial coordinate ``s = r.a``, radial distance ``rho = |r - s a|``:

    1. ``on_peg``: at least one bead rests on the top: ``|s| <= half_length``, ``r.u > 0`` and
       ``rho <= radius + particle_radius + contact_tol``.
    2. ``both_sides``: beads hang on both sides of the peg: at least one with ``r.n > radius`` and one with
       ``r.n < -radius``, each below the peg's axis (``r.u < 0``: hanging down) and within ``half_length +
       axial_margin + 0.2 m`` of the centre along the axis (the hanging part may swing off the end a bit).
    3. ``no_penetration``: no bead centre and no point on a segment between consecutive beads lies inside
       the peg cylinder (``rho < radius`` and ``|s| <= half_length``) - a rope "through" the peg fails.
    4. ``released``: no bead is held.

    Returns ``(success, details)`` with the four booleans and counts.
    """
    p = metrics.as_cloud(scene_points, "scene_points")
    a, u, n = peg.frame()
    rel = p - peg.center
    s = rel @ a
    perp = rel - s[:, None] * a
    rho = np.linalg.norm(perp, axis=1)
    up = rel @ u
    side = rel @ n
    within = np.abs(s) <= peg.half_length
    contact = within & (up > 0) & (rho <= peg.radius + particle_radius + contact_tol)
    near_axis = np.abs(s) <= peg.half_length + axial_margin + 0.2
    below_axis = up < 0.0
    pos_side = near_axis & below_axis & (side > peg.radius)
    neg_side = near_axis & below_axis & (side < -peg.radius)
    samples = _rope_samples(p)
    rs = samples - peg.center
    ss = rs @ a
    rho_s = np.linalg.norm(rs - ss[:, None] * a, axis=1)
    inside = (np.abs(ss) <= peg.half_length) & (rho_s < peg.radius)
    released = True if held is None else not bool(np.asarray(held, dtype=bool).any())
    details = {
        "on_peg": bool(contact.any()),
        "both_sides": bool(pos_side.any() and neg_side.any()),
        "no_penetration": not bool(inside.any()),
        "released": released,
        "num_contact": int(contact.sum()),
        "num_side_pos": int(pos_side.sum()),
        "num_side_neg": int(neg_side.sum()),
        "num_inside_samples": int(inside.sum()),
    }
    ok = details["on_peg"] and details["both_sides"] and details["no_penetration"] and released
    return bool(ok), details
