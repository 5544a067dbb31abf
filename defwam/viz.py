"""One palette and the viser drawing calls shared by recordings, the inspector and its screenshots.

``defwam.sim.record`` (the ``.viser`` recordings of ``defwam sim --record`` and the PNG snapshots) and
``app.scene.SceneView`` (the inspector's scene, also drawn by the headless screenshot renderer) both draw
through this module, so the same kind of thing has the same colour everywhere. Colours are RGB uint8 tuples,
fixed so a screenshot can be checked for them (tests pin :data:`GOAL_RGB` and :data:`COLLIDE_RGB`).

The ``add_*`` functions take a viser ``SceneApi`` (``server.scene`` or ``client.scene``) and return the
node's handle; they never import viser themselves.
"""

from __future__ import annotations

import numpy as np

# --- palette ---------------------------------------------------------------------------------------------
GOAL_RGB = (230, 30, 200)
"""Goal points and sketched goal strokes: magenta."""
ROPE_RGB = (40, 110, 230)
"""Rope beads now: blue."""
SAND_RGB = (200, 160, 90)
"""Sand particles now: tan (recordings shade it darker towards the table)."""
HELD_RGB = (250, 220, 40)
"""Rope beads held by the gripper (recordings): yellow."""
HIDDEN_RGB = (170, 170, 170)
"""Particles the depth camera does not see (recordings of partial views): light grey."""
ROBOT_RGB = (205, 208, 215)
"""Robot meshes and robot points: light grey."""
FINGER_RGB = (95, 100, 115)
"""Gripper finger points (recordings): dark slate, so the fingers stand out of the robot."""
OBSTACLE_RGB = (110, 120, 135)
"""Obstacle shapes (stand, peg, tray): slate grey."""
OBSTACLE_POINTS_RGB = (60, 60, 70)
"""Obstacle surface points (the collision checker's view): near black."""
WORKSPACE_RGB = (150, 150, 150)
"""Workspace outline on the table: grey."""
FUTURE_RGB = (196, 178, 226)
"""Imagined futures and ghosted robots: pale lilac."""
CHOSEN_RGB = (20, 190, 60)
"""The chosen (executed) imagined future: green."""
COLLIDE_RGB = (235, 30, 30)
"""Colliding imagined points (robot or scene): red."""
START_RGB = (125, 125, 135)
"""Rollout comparison: start state, grey."""
FINAL_RGB = (245, 140, 20)
"""Rollout comparison: final state, orange."""
COMPARE_RGB = (0, 150, 150)
"""Rollout comparison: the other rollout, teal."""
GHOST_OPACITY = 0.35
"""Opacity of the ghosted (imagined) robot meshes."""

PALETTE: dict[str, tuple[int, int, int]] = {
    "goal": GOAL_RGB, "rope": ROPE_RGB, "sand": SAND_RGB, "held": HELD_RGB, "hidden": HIDDEN_RGB,
    "robot": ROBOT_RGB, "finger": FINGER_RGB, "obstacle": OBSTACLE_RGB, "obstacle_points": OBSTACLE_POINTS_RGB,
    "workspace": WORKSPACE_RGB, "future": FUTURE_RGB, "chosen": CHOSEN_RGB, "collide": COLLIDE_RGB,
    "start": START_RGB, "final": FINAL_RGB, "compare": COMPARE_RGB,
}
"""Every named colour above by kind."""

MATERIALS = ("rope", "sand")
"""The deformable materials :func:`particle_rgb` colours."""

ROBOT_POINT_SIZE = 0.006
"""Point size (metres) of robot points."""
OBSTACLE_POINT_SIZE = 0.004
"""Point size (metres) of obstacle surface points."""


# --- colours per kind ------------------------------------------------------------------------------------
def colors(n: int, rgb) -> np.ndarray:
    """``(n, 3)`` uint8: ``rgb`` repeated."""
    return np.tile(np.asarray(rgb, dtype=np.uint8), (n, 1))


def particle_rgb(material: str) -> tuple[int, int, int]:
    """The colour of the deformable ``material`` (one of :data:`MATERIALS`)."""
    if material not in MATERIALS:
        raise ValueError(f"unknown material {material!r}; choose one of {MATERIALS}")
    return SAND_RGB if material == "sand" else ROPE_RGB


def particle_size(radius: float) -> float:
    """Point size (metres) of particles of ``radius`` metres: a little over their diameter, at least 6 mm."""
    return float(max(2.2 * radius, 0.006))


def particle_colors(n: int, material: str, *, held=None, hidden=None) -> np.ndarray:
    """``(n, 3)`` uint8 colours of ``n`` particles of ``material``; ``held (n,)`` bool -> :data:`HELD_RGB`,
    ``hidden (n,)`` bool (not seen by the camera) -> :data:`HIDDEN_RGB`."""
    col = colors(n, particle_rgb(material))
    if held is not None:
        col[np.asarray(held, bool)] = HELD_RGB
    if hidden is not None:
        col[np.asarray(hidden, bool)] = HIDDEN_RGB
    return col


def robot_point_colors(n: int, finger_mask=None) -> np.ndarray:
    """``(n, 3)`` uint8 colours of ``n`` robot points; ``finger_mask (n,)`` bool -> :data:`FINGER_RGB`."""
    col = colors(n, ROBOT_RGB)
    if finger_mask is not None:
        col[np.asarray(finger_mask, bool)] = FINGER_RGB
    return col


# --- drawing ---------------------------------------------------------------------------------------------
def add_points(scene, name: str, points: np.ndarray, rgb, size: float, *, shape: str = "circle", visible: bool = True):
    """A point cloud ``name`` of ``points (N, 3)`` metres coloured ``rgb`` (one (3,) colour or (N, 3) uint8)."""
    points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    col = np.asarray(rgb, dtype=np.uint8)
    if col.ndim == 1:
        col = colors(len(points), col)
    return scene.add_point_cloud(name, points, col, point_size=size, point_shape=shape, visible=visible)


def add_table(scene, name: str):
    """The table: a 1.6 m grid at z = 0 (0.1 m cells, 0.5 m sections) centred in front of the robot."""
    return scene.add_grid(name, width=1.6, height=1.6, cell_size=0.1, section_size=0.5, position=(0.4, 0.0, 0.0), plane="xy")


def add_workspace(scene, name: str, workspace):
    """The outline of ``workspace`` (``(2, 3)`` [[lo], [hi]] metres) on the table, in :data:`WORKSPACE_RGB`."""
    lo, hi = np.asarray(workspace[0], dtype=np.float64), np.asarray(workspace[1], dtype=np.float64)
    c = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    segs = np.array([[[*c[i], 0.0005], [*c[(i + 1) % 4], 0.0005]] for i in range(4)], dtype=np.float32)
    return scene.add_line_segments(name, segs, colors=WORKSPACE_RGB, thickness=2.0, thickness_units="screen")


def add_obstacle(scene, name: str, o: dict):
    """One obstacle in :data:`OBSTACLE_RGB` from its description (``defwam.sim.Obstacle.to_dict()``: ``type``
    box | cylinder | capsule, ``position``, ``quat_wxyz``, ``half_extents`` or ``radius`` + ``half_length``).

    Returns the handle, or None for an unknown type (nothing drawn)."""
    kind = o.get("type") or o.get("kind")
    pos = tuple(float(v) for v in o.get("position", (0, 0, 0)))
    wxyz = tuple(float(v) for v in o.get("quat_wxyz", (1, 0, 0, 0)))
    if kind == "box":
        he = np.asarray(o["half_extents"], dtype=np.float64)
        return scene.add_box(name, color=OBSTACLE_RGB, dimensions=tuple(2 * he), position=pos, wxyz=wxyz)
    if kind in ("cylinder", "capsule"):
        r, hl = float(o["radius"]), float(o["half_length"])
        h = scene.add_cylinder(name, radius=r, height=max(2 * hl, 1e-4), color=OBSTACLE_RGB, position=pos, wxyz=wxyz)
        if kind == "capsule":
            for s, sign in (("a", 1), ("b", -1)):
                scene.add_icosphere(f"{name}/cap_{s}", radius=r, color=OBSTACLE_RGB, position=(0.0, 0.0, sign * hl))
        return h
    return None
