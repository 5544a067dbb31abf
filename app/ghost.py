"""The ghosted robot: imagined robot futures drawn as the IK solution's link meshes, semi-transparent.

The model predicts robot *points* (``imagined_robot (K, N_r, 3)`` at one imagination frame). To show them
as a robot, :class:`GhostSolver` fits joint values to each sample's points with the project's own
``defwam.robot.DLSIK`` (the same IK the policy runs, warm-started from the joints the plan was made at) and
turns them into link poses with ``RobotModel.link_poses``; :meth:`app.scene.SceneView.show_ghost` draws
one batched, translucent mesh per link with one instance per sample. Where the record already holds the
executed plan's IK solution (``ik_q``: the chosen sample, first imagination depth), that is used as is.

Solutions are cached per key (rollout, plan, imagination frame), so scrubbing back and forth costs one IK
solve per new frame (~2 ms for one sample, ~20 ms for K = 8 on one CPU core).
"""

from __future__ import annotations

import threading
from collections import OrderedDict

import numpy as np

# Links that carry robot points (hand + fingers / paddle) are ghosted for every sample; the rest of the arm
# only for the chosen (or isolated) sample, so K ghosts do not bury the scene under K arms.


class GhostSolver:
    """IK joints ``(K, dof)`` for imagined robot point clouds, and their link poses.

    Args:
        kind: robot kind, ``"gripper"`` or ``"paddle"``.
        num_points: robot surface points of the imagined clouds (None: the env default; a checkpoint may observe
            fewer, e.g. 96, and its futures carry that many).
        cache_size: number of solved (key -> joints) entries kept.
    """

    _lock = threading.Lock()

    def __init__(self, kind: str, *, num_points: int | None = None, cache_size: int = 256) -> None:
        from app.scene import RobotPoser
        from defwam.robot import DLSIK, IKConfig, RobotConfig, RobotModel

        self.kind = kind
        self.model = RobotPoser.model(kind)
        if num_points is not None and int(num_points) != self.model.num_points:
            self.model = RobotModel(RobotConfig(kind=kind, num_points=int(num_points)))
        self.ik = DLSIK(self.model, IKConfig(max_iterations=30))
        self.cache_size = int(cache_size)
        self._cache: OrderedDict = OrderedDict()

    @property
    def point_links(self) -> list[str]:
        """Links that carry robot points (ghosted for every sample)."""
        return list(self.model.link_names)

    def link_collisions(self, robot_collide: np.ndarray) -> dict[str, np.ndarray]:
        """{point link: (K,) bool} whether any of the link's robot points collides, from per-point flags
        ``robot_collide (K, N_r)`` (the imagined robot's points, in the model's point order)."""
        rc = np.asarray(robot_collide, dtype=bool)
        if rc.ndim != 2 or rc.shape[1] != self.model.num_points:
            raise ValueError(f"robot_collide must be (K, {self.model.num_points}), got {rc.shape}")
        owner = self.model.point_link.cpu().numpy()
        return {name: rc[:, owner == i].any(axis=1) for i, name in enumerate(self.model.link_names)}

    def solve(self, points: np.ndarray, q_init: np.ndarray, key=None) -> np.ndarray:
        """Joints ``(K, dof) float32`` whose FK points best match ``points (K, N_r, 3)`` (metres), warm-started
        from ``q_init (dof,)``; cached under ``key`` when given."""
        if key is not None and key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        import torch

        pts = np.asarray(points, dtype=np.float32)
        if pts.ndim != 3 or pts.shape[1:] != (self.model.num_points, 3):
            raise ValueError(f"points must be (K, {self.model.num_points}, 3), got {pts.shape}")
        if not np.isfinite(pts).all():
            raise ValueError("points contain NaN/inf")
        with self._lock, torch.no_grad():
            res = self.ik.solve(torch.as_tensor(pts), torch.as_tensor(np.asarray(q_init, np.float32)))
        q = res.q[:, 0].cpu().numpy().astype(np.float32)
        if key is not None:
            self._cache[key] = q
            while len(self._cache) > self.cache_size:
                self._cache.popitem(last=False)
        return q

    def link_poses(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """World poses ``{link: (K, 4, 4) float64}`` of every URDF frame at joints ``q (K, dof)``."""
        import torch

        with self._lock, torch.no_grad():
            P = self.model.link_poses(torch.as_tensor(np.asarray(q, np.float32)).reshape(-1, self.model.dof))
        return {k: v.double().cpu().numpy() for k, v in P.items()}

    def fk_points(self, q: np.ndarray) -> np.ndarray:
        """Robot points ``(K, N_r, 3)`` at joints ``q (K, dof)`` (to check a ghost against its target)."""
        import torch

        with self._lock, torch.no_grad():
            return self.model.fk_points(torch.as_tensor(np.asarray(q, np.float32)).reshape(-1, self.model.dof)).cpu().numpy()


_solvers: dict[tuple, GhostSolver] = {}
_solvers_lock = threading.Lock()


def solver(kind: str, num_points: int | None = None) -> GhostSolver:
    """The shared :class:`GhostSolver` for ``kind`` and clouds of ``num_points`` robot points."""
    key = (kind, None if num_points is None else int(num_points))
    with _solvers_lock:
        if key not in _solvers:
            _solvers[key] = GhostSolver(kind, num_points=num_points)
        return _solvers[key]


def ghost_instances(kind: str, fut, q_init: np.ndarray, *, key=None, shown: list[int] | None = None,
                    main: int | None = None) -> tuple[dict, dict, float]:
    """What :meth:`app.scene.SceneView.show_ghost` draws for ``fut`` (an :class:`app.timeline.Futures`).

    Joints per sample by IK on its imagined robot points (warm-started from ``q_init (dof,)``, the joints the
    plan was made at), the record's own IK solution for the chosen sample where it has one (``fut.q``).
    ``shown`` samples get their point-carrying links (hand + fingers / paddle), ``main`` (default: the
    chosen sample) the whole arm. Colours per link and sample: red where the link's imagined points collide with an
    obstacle at this frame (``fut.robot_collide``, the flags steering counted), else green for the chosen sample
    and lilac for the others; links without robot points (the arm) take their sample's colour. Returns (poses
    {link: (M, 4, 4)}, colours {link: (M, 3) uint8}, mean distance in metres between the ghosts' FK points and the
    imagined points of the shown samples).
    """
    from app.scene import CHOSEN_RGB, COLLIDE_RGB, FUTURE_RGB, robot_link_meshes

    gs = solver(kind, np.asarray(fut.robot).shape[1])  # the checkpoint's robot point count, not the env default
    K = len(fut.robot)
    shown = list(range(K)) if shown is None else [int(k) for k in shown]
    main = fut.chosen if main is None else int(main)
    q = gs.solve(fut.robot, q_init, key=key).copy()
    if fut.q is not None:
        q[fut.chosen] = fut.q
    err = float(np.linalg.norm(gs.fk_points(q[shown]) - fut.robot[shown], axis=-1).mean())
    poses = gs.link_poses(q)
    base = np.array([CHOSEN_RGB if k == fut.chosen else FUTURE_RGB for k in range(K)], np.uint8)
    hit = gs.link_collisions(fut.robot_collide)
    out_p, out_c = {}, {}
    for link in robot_link_meshes(kind):
        if link not in poses:
            continue
        idx = shown if link in hit else [main]
        cols = base.copy()
        if link in hit:
            cols[hit[link]] = COLLIDE_RGB
        out_p[link] = poses[link][idx]
        out_c[link] = cols[idx]
    return out_p, out_c, err
