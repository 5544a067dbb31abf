"""Drawing a session into a viser scene: table, workspace, robot meshes, particles, obstacles, goal, futures.

:class:`SceneView` is used by the interactive UI (one per browser client, on ``client.scene``) and by the
headless screenshot renderer, so both draw exactly the same picture. Colours (RGB uint8) are fixed so a
screenshot can be checked for them:

- goal: magenta :data:`GOAL_RGB`; current rope: blue; current sand: tan
- imagined futures: pale lilac (translucent look: small, light points); colliding imagined points: red;
  the chosen (executed) future: green; obstacles: slate grey; robot: light grey meshes.
"""

from __future__ import annotations

import functools
import threading

import numpy as np

GOAL_RGB = (230, 30, 200)
ROPE_RGB = (40, 110, 230)
SAND_RGB = (200, 160, 90)
FUTURE_RGB = (196, 178, 226)
COLLIDE_RGB = (235, 30, 30)
CHOSEN_RGB = (20, 190, 60)
OBSTACLE_RGB = (110, 120, 135)
ROBOT_RGB = (205, 208, 215)


def _wxyz_from_matrix(R: np.ndarray) -> np.ndarray:
    import viser.transforms as vtf

    return vtf.SO3.from_matrix(np.asarray(R, dtype=np.float64)).wxyz


def look_at_wxyz(position, look_at, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera orientation (wxyz) for viser (OpenCV convention: +z forward, +y down) looking at ``look_at``."""
    p, t, u = (np.asarray(v, dtype=np.float64) for v in (position, look_at, up))
    f = t - p
    f /= np.linalg.norm(f)
    r = np.cross(f, u)
    if np.linalg.norm(r) < 1e-9:
        r = np.cross(f, [0.0, 1.0, 0.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    return _wxyz_from_matrix(np.stack([r, d, f], axis=1))


@functools.lru_cache(maxsize=4)
def robot_link_meshes(kind: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per link: (vertices (V, 3) float32, faces (F, 3) int32) of its collision geometry, in the link frame."""
    import trimesh
    from defwam.robot.assets import PADDLE_URDF, panda_urdf_path, parse_collisions

    urdf = panda_urdf_path() if kind == "gripper" else PADDLE_URDF
    out = {}
    for link, geoms in parse_collisions(urdf).items():
        if not geoms:
            continue
        mesh = trimesh.util.concatenate([g.to_trimesh() for g in geoms])
        out[link] = (np.asarray(mesh.vertices, dtype=np.float32), np.asarray(mesh.faces, dtype=np.int32))
    return out


class RobotPoser:
    """Link poses from joint values via ``defwam.robot.RobotModel.link_poses`` (cached model per kind)."""

    _models: dict = {}
    _lock = threading.Lock()

    @classmethod
    def model(cls, kind: str):
        with cls._lock:
            if kind not in cls._models:
                from defwam.robot import RobotConfig, RobotModel

                cls._models[kind] = RobotModel(RobotConfig(kind=kind))
            return cls._models[kind]

    @classmethod
    def poses(cls, kind: str, joints: np.ndarray) -> dict[str, np.ndarray]:
        import torch

        m = cls.model(kind)
        with torch.no_grad():
            P = m.link_poses(torch.as_tensor(np.asarray(joints, dtype=np.float32))[None])
        return {k: v[0].double().cpu().numpy() for k, v in P.items()}


def _colors(n: int, rgb) -> np.ndarray:
    return np.tile(np.asarray(rgb, dtype=np.uint8), (n, 1))


class SceneView:
    """Everything of one session drawn under ``root`` in a viser ``SceneApi`` (server or client scene).

    Args:
        scene: ``server.scene`` or ``client.scene``.
        root: scene-tree prefix for all nodes.
        robot_meshes: draw robot link meshes (else the robot's surface points).
    """

    def __init__(self, scene, root: str = "/defwam", robot_meshes: bool = True) -> None:
        self.scene = scene
        self.root = root.rstrip("/")
        self.robot_meshes = robot_meshes
        self._robot_kind: str | None = None
        self._link_frames: dict[str, object] = {}
        self._nodes: dict[str, object] = {}
        self.task = "rope"
        self.particle_size = 0.01

    def _n(self, name: str) -> str:
        return f"{self.root}/{name}"

    def _points(self, key: str, points: np.ndarray, colors, size: float, visible: bool = True, shape: str = "circle"):
        """Create or update a point cloud node (same handle when the point count is unchanged)."""
        points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        col = np.asarray(colors, dtype=np.uint8)
        if col.ndim == 1:
            col = _colors(len(points), col)
        h = self._nodes.get(key)
        if h is not None and getattr(h, "_n", None) == len(points) and getattr(h, "_size", None) == size:
            h.points = points
            h.colors = col
            h.visible = visible
            return h
        if h is not None:
            h.remove()
        h = self.scene.add_point_cloud(self._n(key), points, col, point_size=size, point_shape=shape, visible=visible)
        h._n, h._size = len(points), size
        self._nodes[key] = h
        return h

    def _remove(self, key: str) -> None:
        h = self._nodes.pop(key, None)
        if h is not None:
            h.remove()

    # --- static parts ----------------------------------------------------------------------------------
    def setup(self, task: str, obstacles: list[dict], workspace: np.ndarray, particle_radius: float) -> None:
        """Table grid, workspace outline, obstacles (re)drawn for ``task``."""
        self.task = task
        self.particle_size = float(max(2.2 * particle_radius, 0.006))
        if "grid" not in self._nodes:
            self._nodes["grid"] = self.scene.add_grid(self._n("table"), width=1.6, height=1.6, cell_size=0.1,
                                                      section_size=0.5, position=(0.4, 0.0, 0.0), plane="xy")
        lo, hi = np.asarray(workspace[0]), np.asarray(workspace[1])
        c = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
        segs = np.array([[[*c[i], 0.0005], [*c[(i + 1) % 4], 0.0005]] for i in range(4)], dtype=np.float32)
        self._remove("workspace")
        self._nodes["workspace"] = self.scene.add_line_segments(self._n("workspace"), segs, colors=(150, 150, 150), thickness=2.0, thickness_units="screen")
        for k in [k for k in self._nodes if k.startswith("obstacle/")]:
            self._remove(k)
        for i, o in enumerate(obstacles or []):
            self._add_obstacle(i, o)

    def _add_obstacle(self, i: int, o: dict) -> None:
        kind = o.get("type") or o.get("kind")
        pos = tuple(float(v) for v in o.get("position", (0, 0, 0)))
        wxyz = tuple(float(v) for v in o.get("quat_wxyz", (1, 0, 0, 0)))
        key = f"obstacle/{i}"
        name = self._n(key)
        if kind == "box":
            he = np.asarray(o["half_extents"], dtype=np.float64)
            h = self.scene.add_box(name, color=OBSTACLE_RGB, dimensions=tuple(2 * he), position=pos, wxyz=wxyz)
        elif kind in ("cylinder", "capsule"):
            r, hl = float(o["radius"]), float(o["half_length"])
            h = self.scene.add_cylinder(name, radius=r, height=max(2 * hl, 1e-4), color=OBSTACLE_RGB, position=pos, wxyz=wxyz)
            if kind == "capsule":
                for s, sign in (("a", 1), ("b", -1)):
                    self.scene.add_icosphere(f"{name}/cap_{s}", radius=r, color=OBSTACLE_RGB, position=(0.0, 0.0, sign * hl))
        else:
            return
        self._nodes[key] = h

    # --- dynamic parts ---------------------------------------------------------------------------------
    def show_robot(self, kind: str, joints: np.ndarray | None, points: np.ndarray | None = None) -> None:
        """Robot meshes posed at ``joints (dof,)`` (or ``points (N_r, 3)`` when meshes are unavailable)."""
        if self.robot_meshes and joints is not None:
            try:
                if kind != self._robot_kind:
                    for h in self._link_frames.values():
                        h.remove()
                    self._link_frames = {}
                    for link, (v, f) in robot_link_meshes(kind).items():
                        fr = self.scene.add_frame(self._n(f"robot/{link}"), show_axes=False)
                        self.scene.add_mesh_simple(self._n(f"robot/{link}/mesh"), v, f, color=ROBOT_RGB, flat_shading=False)
                        self._link_frames[link] = fr
                    self._robot_kind = kind
                poses = RobotPoser.poses(kind, joints)
                for link, fr in self._link_frames.items():
                    T = poses.get(link)
                    if T is not None:
                        fr.position = T[:3, 3]
                        fr.wxyz = _wxyz_from_matrix(T[:3, :3])
                self._remove("robot_points")
                return
            except Exception:  # fall back to points if meshes / FK are unavailable
                self.robot_meshes = False
        if points is not None:
            self._points("robot_points", points, ROBOT_RGB, 0.006)

    def show_particles(self, points: np.ndarray) -> None:
        rgb = SAND_RGB if self.task == "granular" else ROPE_RGB
        self._points("particles", points, rgb, self.particle_size)

    def show_goal(self, points: np.ndarray | None, visible: bool = True) -> None:
        if points is None:
            self._remove("goal")
            return
        self._points("goal", points, GOAL_RGB, self.particle_size * 0.9, visible=visible)

    def show_obstacle_points(self, points: np.ndarray | None, visible: bool) -> None:
        if points is None or len(points) == 0:
            self._remove("obstacle_points")
            return
        self._points("obstacle_points", points, (60, 60, 70), 0.004, visible=visible)

    def show_futures(self, scene_futures: np.ndarray | None, collide: np.ndarray | None = None, chosen: int = 0,
                     robot_futures: np.ndarray | None = None, only_chosen: bool = False) -> None:
        """K imagined futures at one imagination frame: ``scene_futures (K, N_s, 3)``, ``collide (K, N_s)``.

        Non-chosen samples are pale (small light points), colliding points red, the chosen sample green;
        ``robot_futures (K, N_r, 3)`` draws the chosen sample's imagined robot points (green).
        """
        keys = [k for k in self._nodes if k.startswith("future/")]
        if scene_futures is None:
            for k in keys:
                self._remove(k)
            return
        K, N = scene_futures.shape[:2]
        if collide is None:
            collide = np.zeros((K, N), bool)
        want = set()
        for k in range(K):
            if only_chosen and k != chosen:
                continue
            is_c = k == chosen
            col = _colors(N, CHOSEN_RGB if is_c else FUTURE_RGB)
            col[np.asarray(collide[k], bool)] = COLLIDE_RGB
            size = self.particle_size * (0.85 if is_c else 0.6)
            key = f"future/scene_{k}"
            want.add(key)
            self._points(key, scene_futures[k], col, size)
        if robot_futures is not None:
            key = "future/robot"
            want.add(key)
            self._points(key, robot_futures[chosen], CHOSEN_RGB, 0.004)
        for k in keys:
            if k not in want:
                self._remove(k)

    def clear(self) -> None:
        for k in list(self._nodes):
            if k != "grid":
                self._remove(k)
        for h in self._link_frames.values():
            h.remove()
        self._link_frames, self._robot_kind = {}, None
