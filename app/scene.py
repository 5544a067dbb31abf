"""Drawing a session into a viser scene: table, workspace, robot meshes, particles, obstacles, goal, futures.

:class:`SceneView` is used by the interactive UI (one per browser client, on ``client.scene``) and by the
headless screenshot renderer, so both draw exactly the same picture. Colours (RGB uint8) are the palette of
:mod:`defwam.viz` (shared with ``defwam sim --record`` recordings), fixed so a screenshot can be checked for them:

- goal: magenta :data:`GOAL_RGB`; current rope: blue; current sand: tan
- imagined futures: pale lilac (translucent look: small, light points); colliding imagined points (robot or
  scene): red; the chosen (executed) future: green; obstacles: slate grey; robot: light grey meshes.
- ghosted robot futures: the same colours as translucent meshes (a link whose imagined points collide at the
  shown frame red and nearly opaque).
- rollout comparison overlays: start state grey, final state orange, the compared rollout teal.

Every node belongs to one *layer* (:data:`LAYERS`); ``SceneView.set_layer(name, visible)`` hides or shows a
layer, and nodes created later honour it.
"""

from __future__ import annotations

import contextlib
import functools
import threading

import numpy as np

from defwam import viz
from defwam.robot.assets import PADDLE_URDF, panda_urdf_path, parse_collisions
from defwam.tasks import get_task
from defwam.viz import (CHOSEN_RGB, COLLIDE_RGB, COMPARE_RGB, FINAL_RGB, FUTURE_RGB, GHOST_OPACITY, GOAL_RGB,
                        OBSTACLE_POINT_SIZE, OBSTACLE_POINTS_RGB, OBSTACLE_RGB, ROBOT_POINT_SIZE, ROBOT_RGB, ROPE_RGB,
                        SAND_RGB, START_RGB)

NEAR_DEFAULT = 0.01
"""viser's default near clipping plane (metres)."""

COLLIDE_GHOST_OPACITY = 0.85
"""Opacity of a ghost link drawn red (colliding): at :data:`GHOST_OPACITY` its red reads as pale pink."""

LAYERS = ("robot", "scene", "goal", "obstacles", "futures", "ghost", "table", "compare")
"""Layer names of :meth:`SceneView.set_layer`."""

LEGEND = (
    ("goal", GOAL_RGB), ("rope / sand now", ROPE_RGB), ("imagined future", FUTURE_RGB), ("chosen future", CHOSEN_RGB),
    ("colliding (robot or scene)", COLLIDE_RGB), ("obstacle", OBSTACLE_RGB), ("start (compare)", START_RGB),
    ("final (compare)", FINAL_RGB), ("other rollout", COMPARE_RGB),
)
"""(label, RGB) pairs shown in the inspector's legend."""


def layer_of(key: str) -> str:
    """The layer of a :class:`SceneView` node key."""
    head = key.split("/", 1)[0]
    return {"particles": "scene", "goal": "goal", "robot_points": "robot", "robot": "robot", "obstacle": "obstacles",
            "obstacle_points": "obstacles", "future": "futures", "ghost": "ghost", "grid": "table",
            "workspace": "table", "compare": "compare"}.get(head, "scene")


def camera_preset(name: str, points: np.ndarray, *, fov_deg: float = 50.0, tcp=None, margin: float = 1.4,
                  avoid: np.ndarray | None = None) -> dict:
    """Camera ``{position, look_at}`` (metres) for preset ``name`` framing ``points (N, 3)``.

    ``top``: straight down onto the points' centre, with ``near`` (the near clipping plane,
    metres from the camera) just above the points' highest z, so the arm over the workspace is cut away;
    ``side``: level, from -y; ``frame``: the default oblique
    view direction, far enough that the points' bounding sphere fills the view (with ``avoid``, points of the
    arm, the direction of :func:`default_view` instead: the arm kept off the points); ``gripper``: looking at
    ``tcp (3,)`` from the oblique direction, close up.
    """
    if name == "frame" and avoid is not None:
        return default_view(points, avoid, fov_deg=fov_deg, margin=margin)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts) == 0:
        pts = np.array([[0.5, 0.0, 0.05]])
    lo, hi = pts.min(0), pts.max(0)
    c = 0.5 * (lo + hi)
    r = max(0.5 * float(np.linalg.norm(hi - lo)), 0.08)
    dist = margin * r / np.tan(np.radians(fov_deg) / 2)
    oblique = np.array([0.9, -0.47, 0.28]) - np.array([0.5, 0.02, 0.1])
    oblique /= np.linalg.norm(oblique)
    near = NEAR_DEFAULT
    if name == "top":
        # the near clipping plane just above the highest point of interest: a cutaway that removes the arm
        # over the workspace (it would hide the rope / sand / goal from straight above)
        # a hair off vertical (orbit controls need a defined azimuth), towards -y: the picture's up is +y, so goal
        # letters (x right, y up) read upright; towards -x (before) they lay on their side
        pos = c + np.array([0.0, -1e-3, dist])
        near = max(dist - (hi[2] - c[2]) - 0.06, NEAR_DEFAULT)
    elif name == "side":
        pos = c + np.array([0.0, -dist, 0.02])
    elif name == "frame":
        pos = c + oblique * dist
    elif name == "gripper":
        if tcp is None:
            raise ValueError("camera preset 'gripper' needs the tcp position")
        c = np.asarray(tcp, dtype=np.float64).reshape(3)
        above = np.array([0.55, -0.6, 0.58]) / np.linalg.norm([0.55, -0.6, 0.58])  # higher than the arm's elbow
        pos = c + above * 0.6
    else:
        raise ValueError(f"unknown camera preset {name!r}; choose top, side, frame or gripper")
    return {"position": pos.tolist(), "look_at": c.tolist(), "near": float(near)}


VIEW_ELEVATIONS_DEG = (55.0, 45.0, 35.0, 25.0)
VIEW_AZIMUTHS_DEG = (-25.0, 25.0, 0.0, -50.0, 50.0)
"""Candidate directions of :func:`default_view`, in order of preference: azimuth about z from +x (the side
facing the robot's base, so the arm reaches away from the camera), elevation above the table."""


def _frame_from(direction: np.ndarray, pts: np.ndarray, fov_deg: float, margin: float) -> dict:
    lo, hi = pts.min(0), pts.max(0)
    c = 0.5 * (lo + hi)
    r = max(0.5 * float(np.linalg.norm(hi - lo)), 0.08)
    dist = margin * r / np.tan(np.radians(fov_deg) / 2)
    d = np.asarray(direction, np.float64)
    return {"position": (c + d / np.linalg.norm(d) * dist).tolist(), "look_at": c.tolist(), "near": NEAR_DEFAULT}


def view_obstruction(cam: dict, points: np.ndarray, occluders: np.ndarray, *, fov_deg: float = 50.0,
                     aspect: float = 1.0, grid: tuple[int, int] = (64, 64)) -> tuple[float, float]:
    """How much ``occluders (M, 3)`` (dense surface samples, e.g. of the arm) get in the way of camera ``cam``
    ({position, look_at}): (fraction of ``points (N, 3)`` they hide, fraction of the image they cover). A coarse
    depth buffer of the occluders (``grid`` cells over the image, each sample grown by one cell) in front of a
    point's depth at its cell hides it; points outside the image count as hidden (the view must frame them).
    ``fov_deg`` is vertical; the default square image (``aspect`` 1) is what fits any landscape canvas."""
    p = np.asarray(cam["position"], np.float64)
    f = np.asarray(cam["look_at"], np.float64) - p
    f /= np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r = r / np.linalg.norm(r) if np.linalg.norm(r) > 1e-9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(r, f)
    ty = np.tan(np.radians(fov_deg) / 2)
    W, H = grid

    def project(x):
        q = np.asarray(x, np.float64).reshape(-1, 3) - p
        z = q @ f
        zs = np.where(z > 1e-6, z, np.nan)
        ix = np.floor(((q @ r) / (zs * ty * aspect) * 0.5 + 0.5) * W)
        iy = np.floor(((q @ u) / (zs * ty) * 0.5 + 0.5) * H)
        ok = np.isfinite(ix) & np.isfinite(iy) & (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
        return np.nan_to_num(ix).astype(int), np.nan_to_num(iy).astype(int), z, ok

    pts = np.asarray(points, np.float64).reshape(-1, 3)
    depth = np.full((H + 2, W + 2), np.inf)
    ox, oy, oz, ook = project(occluders)
    for dx in (0, 1, 2):  # one cell of growth: surface samples leave gaps between them
        for dy in (0, 1, 2):
            np.minimum.at(depth, (oy[ook] + dy, ox[ook] + dx), oz[ook])
    covered = float(np.isfinite(depth[1:-1, 1:-1]).mean())
    if len(pts) == 0:
        return 0.0, covered
    px, py, pz, pok = project(pts)
    hidden = ~pok
    hidden[pok] |= depth[py[pok] + 1, px[pok] + 1] < pz[pok] - 0.01
    return float(hidden.mean()), covered


def default_view(points: np.ndarray, arm: np.ndarray, *, fov_deg: float = 50.0, margin: float = 1.4,
                 max_hidden: float = 0.02, max_covered: float = 0.1) -> dict:
    """A camera ``{position, look_at, near, hidden, covered}`` framing ``points (N, 3)`` (rope / sand and goal)
    with the arm out of the way: the first direction of :data:`VIEW_ELEVATIONS_DEG` x :data:`VIEW_AZIMUTHS_DEG`
    (highest elevation first) from which the ``arm (M, 3)`` surface samples hide at most ``max_hidden`` of the
    points and cover at most ``max_covered`` of the image (:func:`view_obstruction`), else the direction where
    hidden + covered is least."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts) == 0:
        pts = np.array([[0.5, 0.0, 0.05]])
    best = None
    for el in VIEW_ELEVATIONS_DEG:
        for az in VIEW_AZIMUTHS_DEG:
            e, a = np.radians(el), np.radians(az)
            cam = _frame_from(np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)]), pts, fov_deg, margin)
            hid, cov = view_obstruction(cam, pts, arm, fov_deg=fov_deg)
            if hid <= max_hidden and cov <= max_covered:
                return {**cam, "hidden": hid, "covered": cov}
            if best is None or hid + cov < best["hidden"] + best["covered"]:
                best = {**cam, "hidden": hid, "covered": cov}
    return best


@functools.lru_cache(maxsize=4)
def _link_surface_samples(kind: str, per_link: int = 600) -> dict[str, np.ndarray]:
    """Per link: ``(per_link, 3)`` points on its collision mesh (link frame; fixed seed)."""
    import trimesh

    out = {}
    for link, (v, f) in robot_link_meshes(kind).items():
        m = trimesh.Trimesh(v, f, process=False)
        out[link] = np.asarray(trimesh.sample.sample_surface(m, per_link, seed=0)[0], np.float64)
    return out


def arm_surface_points(kind: str, joints: np.ndarray) -> np.ndarray:
    """Surface samples ``(M, 3)`` (world frame, metres) of every robot link posed at ``joints``."""
    poses = RobotPoser.poses(kind, joints)
    out = [pts @ poses[link][:3, :3].T + poses[link][:3, 3] for link, pts in _link_surface_samples(kind).items()
           if link in poses]
    return np.concatenate(out) if out else np.zeros((0, 3))


def clip_mesh(vertices: np.ndarray, faces: np.ndarray, origin, normal) -> tuple[np.ndarray, np.ndarray] | None:
    """The part of a (world-frame) mesh on the side of the plane (``origin``, ``normal``) the normal points to,
    or None when nothing is left: what a near clipping plane at ``origin`` facing ``normal`` lets through."""
    import trimesh

    v = np.asarray(vertices, np.float64)
    n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    side = (v - np.asarray(origin, np.float64)) @ n
    if (side >= 0).all():
        return np.asarray(vertices, np.float32), np.asarray(faces, np.int32)
    if (side < 0).all():
        return None
    out = trimesh.intersections.slice_faces_plane(v, np.asarray(faces, np.int64), n, np.asarray(origin, np.float64))
    nv, nf = out[0], out[1]
    if nf is None or len(nf) == 0:
        return None
    return np.asarray(nv, np.float32), np.asarray(nf, np.int32)


def _transform(v: np.ndarray, position, wxyz) -> np.ndarray:
    import viser.transforms as vtf

    R = vtf.SO3(np.asarray(wxyz, np.float64)).as_matrix()
    return np.asarray(v, np.float64) @ R.T + np.asarray(position, np.float64)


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
                from defwam.robot.model import RobotConfig, RobotModel  # lazy: torch + pytorch-kinematics; the UI draws without them

                cls._models[kind] = RobotModel(RobotConfig(kind=kind))
            return cls._models[kind]

    @classmethod
    def poses(cls, kind: str, joints: np.ndarray) -> dict[str, np.ndarray]:
        import torch

        m = cls.model(kind)
        with torch.no_grad():
            P = m.link_poses(torch.as_tensor(np.asarray(joints, dtype=np.float32))[None])
        return {k: v[0].double().cpu().numpy() for k, v in P.items()}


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
        self._link_meshes: dict[str, object] = {}
        self._nodes: dict[str, object] = {}
        self.clip_nodes: list = []
        self.task = "rope"
        self.particle_size = 0.01
        self.layers: dict[str, bool] = {name: True for name in LAYERS}
        self._want_visible: dict[str, bool] = {}

    def set_layer(self, layer: str, visible: bool) -> None:
        """Show or hide every node of ``layer`` (one of :data:`LAYERS`), now and for nodes made later."""
        if layer not in LAYERS:
            raise ValueError(f"unknown layer {layer!r}; choose one of {LAYERS}")
        self.layers[layer] = bool(visible)
        for key, h in self._nodes.items():
            if layer_of(key) == layer:
                h.visible = bool(visible) and self._want_visible.get(key, True)
        if layer == "robot":
            for fr in self._link_frames.values():
                fr.visible = bool(visible)

    def visible_nodes(self) -> dict[str, bool]:
        """{node key: visible} of every drawn node (what a test or a screenshot check reads)."""
        out = {k: bool(h.visible) for k, h in self._nodes.items()}
        out.update({f"robot/{k}": bool(fr.visible) for k, fr in self._link_frames.items()})
        return out

    def _n(self, name: str) -> str:
        return f"{self.root}/{name}"

    def _points(self, key: str, points: np.ndarray, colors, size: float, visible: bool = True, shape: str = "circle"):
        """Create or update a point cloud node (same handle when the point count is unchanged)."""
        points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        col = np.asarray(colors, dtype=np.uint8)
        if col.ndim == 1:
            col = viz.colors(len(points), col)
        self._want_visible[key] = bool(visible)
        visible = bool(visible) and self.layers.get(layer_of(key), True)
        h = self._nodes.get(key)
        if h is not None and getattr(h, "_n", None) == len(points) and getattr(h, "_size", None) == size:
            h.points = points
            h.colors = col
            h.visible = visible
            return h
        if h is not None:
            h.remove()
        h = viz.add_points(self.scene, self._n(key), points, col, size, shape=shape, visible=visible)
        h._n, h._size = len(points), size
        self._nodes[key] = h
        return h

    def _remove(self, key: str) -> None:
        h = self._nodes.pop(key, None)
        self._want_visible.pop(key, None)
        if h is not None:
            h.remove()

    def _track(self, key: str, h):
        """Register a non-point node under ``key`` with its layer's visibility applied."""
        self._nodes[key] = h
        h.visible = self.layers.get(layer_of(key), True)
        return h

    # --- static parts ----------------------------------------------------------------------------------
    def setup(self, task: str, obstacles: list[dict], workspace: np.ndarray, particle_radius: float) -> None:
        """Table grid, workspace outline, obstacles (re)drawn for ``task``."""
        self.task = task
        self.particle_size = viz.particle_size(particle_radius)
        if "grid" not in self._nodes:
            self._track("grid", viz.add_table(self.scene, self._n("table")))
        self._remove("workspace")
        self._track("workspace", viz.add_workspace(self.scene, self._n("workspace"), workspace))
        for k in [k for k in self._nodes if k.startswith("obstacle/")]:
            self._remove(k)
        for i, o in enumerate(obstacles or []):
            h = viz.add_obstacle(self.scene, self._n(f"obstacle/{i}"), o)
            if h is not None:
                h._obstacle = dict(o)
                self._track(f"obstacle/{i}", h)

    # --- dynamic parts ---------------------------------------------------------------------------------
    def show_robot(self, kind: str, joints: np.ndarray | None, points: np.ndarray | None = None) -> None:
        """Robot meshes posed at ``joints (dof,)`` (or ``points (N_r, 3)`` when meshes are unavailable)."""
        if self.robot_meshes and joints is not None:
            try:
                if kind != self._robot_kind:
                    for h in self._link_frames.values():
                        h.remove()
                    self._link_frames, self._link_meshes = {}, {}
                    for link, (v, f) in robot_link_meshes(kind).items():
                        fr = self.scene.add_frame(self._n(f"robot/{link}"), show_axes=False, visible=self.layers["robot"])
                        self._link_meshes[link] = self.scene.add_mesh_simple(
                            self._n(f"robot/{link}/mesh"), v, f, color=ROBOT_RGB, flat_shading=False, cast_shadow=False,
                            receive_shadow=False)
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
            self._points("robot_points", points, ROBOT_RGB, ROBOT_POINT_SIZE)

    def show_particles(self, points: np.ndarray) -> None:
        rgb = SAND_RGB if get_task(self.task).material == "sand" else ROPE_RGB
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
        self._points("obstacle_points", points, OBSTACLE_POINTS_RGB, OBSTACLE_POINT_SIZE, visible=visible)

    def show_futures(self, scene_futures: np.ndarray | None, collide: np.ndarray | None = None, chosen: int = 0,
                     robot_futures: np.ndarray | None = None, only_chosen: bool = False, *,
                     robot_collide: np.ndarray | None = None, isolate: int | None = None,
                     robot_points: str = "chosen") -> None:
        """K imagined futures at one imagination frame.

        Args:
            scene_futures: ``(K, N_s, 3)`` imagined scene points (None removes every future node).
            collide: ``(K, N_s)`` bool scene collision flags at this frame (drawn red).
            chosen: index of the executed sample (drawn green).
            robot_futures: ``(K, N_r, 3)`` imagined robot points.
            only_chosen: draw only the chosen sample.
            robot_collide: ``(K, N_r)`` bool robot collision flags at this frame (drawn red).
            isolate: draw only this sample (overrides ``only_chosen``).
            robot_points: which samples' robot points to draw: ``"all"``, ``"chosen"`` (the shown chosen
                sample), or ``"colliding"`` (only the colliding points, red: the ghosted robot draws the rest).
        """
        keys = [k for k in self._nodes if k.startswith("future/")]
        if scene_futures is None:
            for k in keys:
                self._remove(k)
            return
        K, N = scene_futures.shape[:2]
        if collide is None:
            collide = np.zeros((K, N), bool)
        shown = [isolate] if isolate is not None and 0 <= isolate < K else ([chosen] if only_chosen else list(range(K)))
        want = set()
        for k in shown:
            is_c = k == chosen
            col = viz.colors(N, CHOSEN_RGB if is_c else FUTURE_RGB)
            col[np.asarray(collide[k], bool)] = COLLIDE_RGB
            size = self.particle_size * (0.85 if is_c else 0.6)
            key = f"future/scene_{k}"
            want.add(key)
            self._points(key, scene_futures[k], col, size)
        if robot_futures is not None:
            R = robot_futures.shape[1]
            rcol = np.zeros((K, R), bool) if robot_collide is None else np.asarray(robot_collide, bool)
            for k in shown:
                is_c = k == chosen
                if robot_points == "colliding":
                    pts = robot_futures[k][rcol[k]]
                    if len(pts) == 0:
                        continue
                    col = COLLIDE_RGB
                elif robot_points == "all" or (robot_points == "chosen" and (is_c or rcol[k].any() or isolate is not None)):
                    pts = robot_futures[k]
                    col = viz.colors(R, CHOSEN_RGB if is_c else FUTURE_RGB)
                    col[rcol[k]] = COLLIDE_RGB
                    if rcol[k].any():  # the colliding points again, larger, so they are not lost in the cloud
                        key = f"future/robot_hit_{k}"
                        want.add(key)
                        self._points(key, robot_futures[k][rcol[k]], COLLIDE_RGB, 0.008)
                else:
                    continue
                key = f"future/robot_{k}"
                want.add(key)
                self._points(key, pts, col, 0.0045 if robot_points != "colliding" else 0.008)
        for k in keys:
            if k not in want:
                self._remove(k)

    def show_ghost(self, kind: str, poses: dict[str, np.ndarray] | None, colors: dict[str, np.ndarray] | None = None,
                   opacity: float = GHOST_OPACITY) -> None:
        """Ghosted robots: per link ``poses[link] (M, 4, 4)`` world poses of M translucent instances coloured
        ``colors[link] (M, 3) uint8``; links missing from ``poses`` (or ``poses=None``) are removed. Instances
        coloured :data:`COLLIDE_RGB` are drawn at :data:`COLLIDE_GHOST_OPACITY` (nearly opaque, so they read red)."""
        keys = [k for k in self._nodes if k.startswith("ghost/")]
        if not poses:
            for k in keys:
                self._remove(k)
            return
        meshes = robot_link_meshes(kind)
        want = set()
        for link, T in poses.items():
            if link not in meshes or len(T) == 0:
                continue
            T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
            M = len(T)
            pos = T[:, :3, 3].astype(np.float32)
            wxyz = np.stack([_wxyz_from_matrix(R) for R in T[:, :3, :3]]).astype(np.float32)
            col = np.asarray((colors or {}).get(link, np.tile(FUTURE_RGB, (M, 1))), dtype=np.uint8).reshape(M, 3)
            top = max(float(opacity), COLLIDE_GHOST_OPACITY)
            ops = np.where((col == np.asarray(COLLIDE_RGB, np.uint8)).all(1), COLLIDE_GHOST_OPACITY, float(opacity)) / top
            ops = ops.astype(np.float32)
            key = f"ghost/{link}"
            want.add(key)
            h = self._nodes.get(key)
            if h is not None and getattr(h, "_m", None) == M and getattr(h, "_top", None) == top:
                h.batched_positions = pos
                h.batched_wxyzs = wxyz
                h.batched_colors = col
                h.batched_opacities = ops
                continue
            if h is not None:
                self._remove(key)
            v, f = meshes[link]
            h = self.scene.add_batched_meshes_simple(self._n(key), v, f, batched_wxyzs=wxyz, batched_positions=pos,
                                                     batched_colors=col, batched_opacities=ops, opacity=top, lod="off",
                                                     cast_shadow=False, receive_shadow=False)
            h._m, h._vf, h._top = M, (v, f), top
            self._track(key, h)
        for k in keys:
            if k not in want:
                self._remove(k)

    def show_stroke(self, points: np.ndarray | None) -> None:
        """A sketched goal stroke ``points (M, 3)`` (goal colour; None or M = 0 removes it)."""
        if points is None or len(points) == 0:
            self._remove("goal/stroke_pts")
            self._remove("goal/stroke")
            return
        p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        self._points("goal/stroke_pts", p, GOAL_RGB, 0.012, shape="diamond")
        self._remove("goal/stroke")
        if len(p) >= 2:
            segs = np.stack([p[:-1], p[1:]], axis=1)
            self._track("goal/stroke", self.scene.add_line_segments(self._n("goal/stroke"), segs, colors=GOAL_RGB,
                                                                     thickness=3.0, thickness_units="screen"))

    def show_overlay(self, name: str, points: np.ndarray | None, rgb, size_factor: float = 0.8) -> None:
        """A comparison overlay ``compare/<name>``: ``points (N, 3)`` in one colour (None removes it)."""
        key = f"compare/{name}"
        if points is None:
            self._remove(key)
            return
        self._points(key, points, rgb, self.particle_size * size_factor)

    def clear_overlays(self) -> None:
        for k in [k for k in self._nodes if k.startswith("compare/")]:
            self._remove(k)

    def clear(self) -> None:
        for k in list(self._nodes):
            if k != "grid":
                self._remove(k)
        for h in self._link_frames.values():
            h.remove()
        self._link_frames, self._link_meshes, self._robot_kind = {}, {}, None

    # --- a near clipping plane for captures ------------------------------------------------------------
    def _world_meshes(self):
        """(what to hide, [(vertices (V, 3) world, faces, colour, opacity)]) of every visible mesh node: robot
        links, ghost instances, obstacles (box / cylinder)."""
        import trimesh
        import viser

        out = []
        if self.layers.get("robot", True):
            for link, fr in self._link_frames.items():
                mh = self._link_meshes.get(link)
                if fr.visible and mh is not None:
                    v, f = robot_link_meshes(self._robot_kind)[link]
                    out.append((fr, [(_transform(v, fr.position, fr.wxyz), f, ROBOT_RGB, None)]))
        for key, h in self._nodes.items():
            if not h.visible:
                continue
            if isinstance(h, viser.BatchedMeshHandle) and getattr(h, "_vf", None) is not None:
                v, f = h._vf
                ops = h.batched_opacities if h.batched_opacities is not None else np.ones(len(h.batched_positions))
                parts = [(_transform(v, p, q), f, tuple(int(c) for c in col), float(h.opacity or 1.0) * float(o))
                         for p, q, col, o in zip(h.batched_positions, h.batched_wxyzs, h.batched_colors, ops)]
                out.append((h, parts))
            elif getattr(h, "_obstacle", None) is not None:
                o = h._obstacle
                kind = o.get("type") or o.get("kind")
                if kind == "box":
                    m = trimesh.creation.box(extents=2 * np.asarray(o["half_extents"], np.float64))
                elif kind == "cylinder":
                    m = trimesh.creation.cylinder(radius=float(o["radius"]), height=max(2 * float(o["half_length"]), 1e-4))
                else:
                    continue  # a capsule (with its caps as children) is drawn whole
                out.append((h, [(_transform(m.vertices, h.position, h.wxyz), m.faces, OBSTACLE_RGB, None)]))
        return out

    @contextlib.contextmanager
    def near_clipped(self, position, wxyz, near: float):
        """While inside, the scene shows what a camera at ``position`` / ``wxyz`` (viser's OpenCV convention:
        +z forward) with near clipping plane ``near`` (metres) sees: everything nearer than the plane is cut
        off (points dropped by their centres, meshes sliced). viser's ``get_render`` always renders with a
        near plane of 0.01 m; inside this context its capture matches the user's clipped view (the Top preset
        cuts the arm away). Nodes swapped for their clipped copies look the same in the live view (what was
        cut is behind that view's own near plane). Restored on exit."""
        if near <= NEAR_DEFAULT * 1.01:
            yield
            return
        import viser
        import viser.transforms as vtf

        fwd = vtf.SO3(np.asarray(wxyz, np.float64)).as_matrix()[:, 2]
        origin = np.asarray(position, np.float64) + fwd * float(near)
        hidden, temps = [], []
        self.clip_nodes = temps  # the clipped copies drawn while inside (what a test reads)
        try:
            for key, h in list(self._nodes.items()):
                if not h.visible or not isinstance(h, viser.PointCloudHandle):
                    continue
                pts = np.asarray(h.points, np.float32)
                keep = (pts - origin) @ fwd >= 0
                if keep.all():
                    continue
                h.visible = False
                hidden.append(h)
                if keep.any():
                    col = np.asarray(h.colors, np.uint8)
                    col = col[keep] if col.ndim == 2 else col
                    temps.append(self.scene.add_point_cloud(self._n(f"clip/{key}"), pts[keep], col, point_size=h.point_size,
                                                            point_shape=h.point_shape))
            for i, (h, parts) in enumerate(self._world_meshes()):
                if all((((np.asarray(v) - origin) @ fwd) >= 0).all() for v, *_rest in parts):
                    continue  # wholly beyond the plane: drawn as it is
                clipped = [(clip_mesh(v, f, origin, fwd), col, op) for v, f, col, op in parts]
                h.visible = False
                hidden.append(h)
                for j, (c, col, op) in enumerate(clipped):
                    if c is not None:
                        temps.append(self.scene.add_mesh_simple(self._n(f"clip/mesh_{i}_{j}"), c[0], c[1], color=col, opacity=op,
                                                                flat_shading=False, cast_shadow=False, receive_shadow=False))
            yield
        finally:
            for t in temps:
                t.remove()
            for h in hidden:
                h.visible = True
            self.clip_nodes = []
