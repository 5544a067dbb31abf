"""Robot model: URDF surface points, batched FK points, collision boxes, gripper width and grasp.

``RobotModel`` is the one place that knows the robot's geometry. Every other module (simulator, data,
model, IK, UI) gets robot points from ``fk_points`` and so sees the same N_r points in the same order.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from defwam.config import Config
from defwam.robot.assets import PADDLE_URDF, Geometry, panda_mesh_dir, panda_urdf_path, parse_collisions, parse_mimic
from defwam.robot.ik import DLSIK, IKConfig
from defwam.robot.kinematics import KinematicTree, PointKinematics, TreeJoint

KINDS = ("gripper", "paddle")
DEFAULT_LINKS = {
    "gripper": ("panda_hand", "panda_leftfinger", "panda_rightfinger"),
    "paddle": ("panda_paddle",),
}
TCP_FRAME = {"gripper": "panda_hand_tcp", "paddle": "panda_paddle_tcp"}
LEFT_FINGER, RIGHT_FINGER = "panda_leftfinger", "panda_rightfinger"
FINGER_MAX = 0.04  # metres, travel of ONE finger (URDF limit of panda_finger_joint1)

# Home: hand pointing straight down (hand z = world -z), hand x = world +x (fingers close along world y),
# TCP at HOME_TCP. The joint values were found with ``solve_tcp`` from franka's "ready" pose
# (0, -pi/4, 0, -3pi/4, 0, pi/2, pi/4) and are checked by tests/test_robot.py.
HOME_TCP = (0.5, 0.0, 0.25)
_HOME_ARM = {
    "gripper": (0.0, -0.04176, 0.0, -2.33427, 0.0, 2.29251, 0.785398),
    "paddle": (0.0, -0.09372, 0.0, -2.29107, 0.0, 2.19736, 0.785398),
}


@dataclass
class RobotConfig(Config):
    """Which robot, and how it is turned into points.

    kind: "gripper" (Franka Panda + hand + two fingers, franka_ros' URDF from example-robot-data) or
        "paddle" (the Panda arm with our paddle, ``defwam/robot/assets/panda_paddle.urdf``).
    links: links that carry robot points, in this order (points are contiguous per link). None -> the
        hand and both fingers (gripper) or the paddle (paddle). Arm links (e.g. "panda_link7") may be added.
    num_points: N_r, total number of robot points, split across ``links`` by surface area (largest
        remainder), with at least ``min_points_per_link`` per link; the two fingers get equal counts and the
        right finger's points are the left finger's turned by pi about z (the URDF's mirror), so the
        pair is exactly symmetric.
    min_points_per_link: floor of the area-weighted split (the fingers are small but carry the grasp).
    seed: seed of the surface sampling; same seed -> same points, always.
    grasp_threshold: metres; a gripper width (distance between the finger pads, = 2 x finger joint, range
        0..0.08) below this means "closed". Default 0.04 = half of the full opening: the open gripper
        measures 0.08 and a closed grasp on the rope measures at most the rope's diameter (<= 0.02 m in
        our tasks), so the midpoint leaves >= 0.02 m margin to both clusters of predicted widths. The
        paper's threshold is "empirically set"; ``calibrate_grasp_threshold`` re-derives it from
        measured open/closed widths (midpoint of the two clusters).
    """

    kind: str = "gripper"
    links: tuple[str, ...] | None = None
    num_points: int = 256
    min_points_per_link: int = 32
    seed: int = 0
    grasp_threshold: float = 0.04

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"RobotConfig.kind must be one of {KINDS}, got {self.kind!r}")
        if self.links is not None:
            if isinstance(self.links, str):
                raise ValueError(f"RobotConfig.links must be a sequence of link names, got the string {self.links!r}")
            self.links = tuple(self.links)
            if len(self.links) == 0 or len(set(self.links)) != len(self.links):
                raise ValueError(f"RobotConfig.links must be non-empty and without duplicates, got {self.links!r}")
        if not isinstance(self.num_points, int) or self.num_points < 8 or self.num_points > 100_000:
            raise ValueError(f"RobotConfig.num_points must be an int in [8, 100000], got {self.num_points!r}")
        if not isinstance(self.min_points_per_link, int) or self.min_points_per_link < 1:
            raise ValueError(f"RobotConfig.min_points_per_link must be an int >= 1, got {self.min_points_per_link!r}")
        if not isinstance(self.seed, int):
            raise ValueError(f"RobotConfig.seed must be an int, got {self.seed!r}")
        if not (isinstance(self.grasp_threshold, (int, float)) and 0.0 < self.grasp_threshold < 2 * FINGER_MAX):
            raise ValueError(f"RobotConfig.grasp_threshold must be in (0, {2 * FINGER_MAX}) m, got {self.grasp_threshold!r}")
        self.grasp_threshold = float(self.grasp_threshold)

    @property
    def point_links(self) -> tuple[str, ...]:
        """The links that carry points (``links`` or the kind's default)."""
        return self.links if self.links is not None else DEFAULT_LINKS[self.kind]


def calibrate_grasp_threshold(open_widths, closed_widths) -> float:
    """Grasp threshold from measured widths: midpoint between the smallest 'open' and largest 'closed' width.

    open_widths, closed_widths: 1-D arrays (metres) of gripper widths observed (or predicted) while the
    gripper was open resp. closed on an object. Raises ValueError if the two sets overlap.
    """
    o = np.asarray(open_widths, dtype=np.float64).ravel()
    c = np.asarray(closed_widths, dtype=np.float64).ravel()
    if o.size == 0 or c.size == 0 or not (np.isfinite(o).all() and np.isfinite(c).all()):
        raise ValueError("calibrate_grasp_threshold needs non-empty, finite open and closed widths")
    lo, hi = c.max(), o.min()
    if lo >= hi:
        raise ValueError(f"open and closed widths overlap (max closed {lo:.4f} m >= min open {hi:.4f} m)")
    return float(0.5 * (lo + hi))


def _allocate(areas: list[float], total: int, floors: list[int]) -> list[int]:
    """Split ``total`` by area on top of per-item floors (largest remainder); floors shrink if too large."""
    fl = np.asarray(floors, dtype=np.int64)
    while fl.sum() > total:
        fl = fl // 2
    rest = total - int(fl.sum())
    a = np.asarray(areas, dtype=np.float64)
    share = a / a.sum() * rest
    counts = np.floor(share).astype(int)
    for i in np.argsort(-(share - counts))[: rest - counts.sum()]:
        counts[i] += 1
    return [int(f + c) for f, c in zip(fl, counts)]


def _mesh_of(geoms: list[Geometry]):
    import trimesh

    meshes = [g.to_trimesh() for g in geoms]
    return meshes[0] if len(meshes) == 1 else trimesh.util.concatenate(meshes)


def _rz(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class RobotModel:
    """Robot points and kinematics for one robot (see ``RobotConfig``).

    Attributes (torch, on ``device``):
        dof: 8 for the gripper (7 arm joints + ONE finger joint = opening of one finger, 0..0.04 m; the
            second finger mimics it), 7 for the paddle.
        joint_names: names of the dof joints; lower, upper, home_q: (dof,) joint limits and home pose.
        num_points: N_r. link_names: the point links (cfg order). point_link: (N_r,) long, index into
            link_names. local_points: (N_r, 3) each point in its link's frame (metres).
        finger_mask, left_finger_mask, right_finger_mask: (N_r,) bool (all False for the paddle).
        tcp_frame: name of the tool frame (gripper: "panda_hand_tcp", between the fingertips; paddle:
            "panda_paddle_tcp", centre of the blade's lower edge).
    """

    def __init__(self, cfg: RobotConfig | None = None, device="cpu", dtype=torch.float32):
        import pytorch_kinematics as pk  # parse once; ~1 s import

        self.cfg = cfg = cfg or RobotConfig()
        self.kind = cfg.kind
        self.urdf_path: Path = panda_urdf_path() if cfg.kind == "gripper" else PADDLE_URDF
        urdf_text = self.urdf_path.read_text()
        import contextlib
        import io

        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            self.pk_chain = pk.build_chain_from_urdf(urdf_text)  # kept for reference checks (tests)
        self.mimic = parse_mimic(self.urdf_path)
        self._build_tree()
        self._sample_points()
        self._build_boxes()
        self.tcp_frame = TCP_FRAME[cfg.kind]
        self._rigid_tcp = None
        self.device = torch.device("cpu")
        self.dtype = dtype
        self._home64 = torch.tensor(list(_HOME_ARM[cfg.kind]) + ([FINGER_MAX] if cfg.kind == "gripper" else []), dtype=torch.float64)
        self.to(device, dtype)

    # ------------------------------------------------------------------ construction
    def _build_tree(self):
        names, parents, offsets, frames = [], [], [], []
        root = self.pk_chain._root
        stack = [(root, -1)]
        while stack:  # pre-order (parents before children)
            fr, p = stack.pop()
            idx = len(names)
            names.append(fr.name)
            parents.append(p)
            jo = fr.joint.offset.get_matrix()[0].double() if fr.joint.offset is not None else torch.eye(4, dtype=torch.float64)
            if fr.link.offset is not None:
                lo = fr.link.offset.get_matrix()[0].double()
                if not torch.allclose(lo, torch.eye(4, dtype=torch.float64)):
                    raise ValueError(f"{self.urdf_path}: link {fr.name} has a non-identity link offset; unsupported")
            offsets.append(jo)
            frames.append(fr)
            for ch in reversed(fr.children):
                stack.append((ch, idx))
        # actuated joints: every non-fixed, non-mimic joint, in pytorch-kinematics' order
        order = [n for n in self.pk_chain.get_joint_parameter_names() if n not in self.mimic]
        dof_of = {n: i for i, n in enumerate(order)}
        lower, upper = [0.0] * len(order), [0.0] * len(order)
        joints = []
        for idx, fr in enumerate(frames):
            j = fr.joint
            if j.joint_type == "fixed":
                continue
            kind = {"revolute": "revolute", "prismatic": "prismatic"}.get(j.joint_type)
            if kind is None:
                raise ValueError(f"{self.urdf_path}: joint {j.name} of type {j.joint_type} is unsupported")
            axis = tuple(float(v) for v in j.axis.tolist())
            if j.name in self.mimic:
                src, mult, off = self.mimic[j.name]
                joints.append(TreeJoint(j.name, idx, kind, axis, dof_of[src], mult, off))
            else:
                joints.append(TreeJoint(j.name, idx, kind, axis, dof_of[j.name]))
                lo, hi = (float(v) for v in j.limits)
                lower[dof_of[j.name]], upper[dof_of[j.name]] = lo, hi
        self.joint_names = order
        self.dof = len(order)
        self._lower64 = torch.tensor(lower, dtype=torch.float64)
        self._upper64 = torch.tensor(upper, dtype=torch.float64)
        self.tree = KinematicTree(names, parents, torch.stack(offsets), joints, self.dof)
        self.frame_names = names

    def _sample_points(self):
        cfg = self.cfg
        links = list(cfg.point_links)
        collisions = parse_collisions(self.urdf_path)
        for name in links:
            if name not in self.tree.index:
                raise ValueError(f"RobotConfig.links: unknown link {name!r} for kind {cfg.kind!r}; links: {self.frame_names}")
        geoms: dict[str, list[Geometry]] = {}
        for name in links:
            if name in (LEFT_FINGER, RIGHT_FINGER):
                # franka_ros models the finger's collision as four overlapping boxes; sample the closed
                # finger collision mesh (finger.stl, same shape as the visual finger) instead.
                geoms[name] = [Geometry("mesh", np.eye(4), {"path": panda_mesh_dir() / "finger.stl", "scale": (1, 1, 1)})]
            else:
                if not collisions.get(name):
                    raise ValueError(f"RobotConfig.links: link {name!r} has no collision geometry to sample points on")
                geoms[name] = collisions[name]
        meshes = {n: _mesh_of(g) for n, g in geoms.items()}
        both = LEFT_FINGER in links and RIGHT_FINGER in links
        units: list[list[str]] = []
        for n in links:
            if both and n == RIGHT_FINGER:
                continue
            units.append([LEFT_FINGER, RIGHT_FINGER] if both and n == LEFT_FINGER else [n])
        areas = [sum(meshes[n].area for n in u) for u in units]
        counts = _allocate(areas, cfg.num_points, [cfg.min_points_per_link * len(u) for u in units])
        per_link: dict[str, int] = {}
        for u, c in zip(units, counts):
            if len(u) == 2:
                per_link[u[0]] = per_link[u[1]] = c // 2
            else:
                per_link[u[0]] = c
        deficit = cfg.num_points - sum(per_link.values())  # odd finger-pair count: give it to the largest link
        if deficit:
            big = max((n for n in links if n not in (LEFT_FINGER, RIGHT_FINGER)), key=lambda n: meshes[n].area, default=None)
            if big is None:
                raise ValueError(f"RobotConfig.num_points must be even when only the two fingers carry points, got {cfg.num_points}")
            per_link[big] += deficit
        import trimesh

        pts, owner = {}, {}
        for i, n in enumerate(links):
            if both and n == RIGHT_FINGER:
                continue
            rng = np.random.default_rng([cfg.seed, i])
            p, _ = trimesh.sample.sample_surface(meshes[n], per_link[n], seed=rng)
            pts[n] = np.asarray(p, dtype=np.float64)
        if both:
            pts[RIGHT_FINGER] = pts[LEFT_FINGER] @ _rz(math.pi).T
        local, point_link = [], []
        for i, n in enumerate(links):
            local.append(pts[n])
            point_link.append(np.full(len(pts[n]), i))
        self.link_names = links
        self._local64 = torch.from_numpy(np.concatenate(local))
        self._point_link_np = np.concatenate(point_link)
        self.num_points = int(self._local64.shape[0])
        self.meshes = meshes  # link name -> trimesh.Trimesh in the link frame (what the points lie on)
        self._link_frame_idx = [self.tree.index[n] for n in links]
        self.fast = PointKinematics(self.tree, self._local64, [self._link_frame_idx[k] for k in self._point_link_np])
        self._link_slices = []
        start = 0
        for n in links:
            self._link_slices.append(slice(start, start + len(pts[n])))
            start += len(pts[n])
        lf = np.array([self.link_names[k] == LEFT_FINGER for k in self._point_link_np])
        rf = np.array([self.link_names[k] == RIGHT_FINGER for k in self._point_link_np])
        self._left_np, self._right_np = lf, rf
        # constants for gripper_width: c = mean(left local, in hand frame at q_f=0) - mean(right, same)
        if lf.any() and rf.any():
            hand_T = {}
            for n in (LEFT_FINGER, RIGHT_FINGER):
                f = self.tree.index[n]
                hand_T[n] = self.tree._offsets64[f]  # hand -> finger at zero opening
            def mean_in_hand(n, mask):
                T = hand_T[n]
                p = self._local64[torch.from_numpy(mask)]
                return (p @ T[:3, :3].T + T[:3, 3]).mean(0)
            self._width_c = (mean_in_hand(LEFT_FINGER, lf) - mean_in_hand(RIGHT_FINGER, rf)).tolist()
            left_axis = [j for j in self.tree.joints if self.tree.frame_names[j.frame] == LEFT_FINGER][0]
            right_axis = [j for j in self.tree.joints if self.tree.frame_names[j.frame] == RIGHT_FINGER][0]
            # closing axis in the hand frame: direction left moves minus direction right moves (unit)
            ax = np.array(left_axis.axis) * left_axis.multiplier - np.array(right_axis.axis) * right_axis.multiplier
            self._close_axis = (ax / np.linalg.norm(ax)).tolist()
            self._close_rate = float(np.linalg.norm(np.array(left_axis.axis) * left_axis.multiplier - np.array(right_axis.axis) * right_axis.multiplier))
        else:
            self._width_c = None

    def _build_boxes(self):
        """Collision boxes: each finger's rubber pad (URDF box with the largest z) or the paddle blade."""
        collisions = parse_collisions(self.urdf_path)
        boxes = []
        if self.kind == "gripper":
            for n, label in ((LEFT_FINGER, "left_finger_pad"), (RIGHT_FINGER, "right_finger_pad")):
                cand = [g for g in collisions[n] if g.kind == "box"]
                pad = max(cand, key=lambda g: g.origin[2, 3])
                boxes.append((label, n, pad.origin, np.asarray(pad.params["size"]) / 2))
        else:
            blade = [g for g in collisions["panda_paddle"] if g.kind == "box"][0]
            boxes.append(("paddle_blade", "panda_paddle", blade.origin, np.asarray(blade.params["size"]) / 2))
        self._boxes64 = boxes

    # ------------------------------------------------------------------ device
    def to(self, device=None, dtype=None) -> "RobotModel":
        """Move every tensor to ``device`` (and ``dtype``), in place; returns self."""
        device = torch.device(device) if device is not None else self.device
        dtype = dtype or self.dtype
        self.device, self.dtype = device, dtype
        self.tree.to(device, dtype)
        self.fast.to(device, dtype)
        kw = dict(device=device, dtype=dtype)
        self.lower = self._lower64.to(**kw)
        self.upper = self._upper64.to(**kw)
        self.lower_eps, self.upper_eps = self.lower + 1e-6, self.upper - 1e-6  # "on the limit" (IK active set)
        self.home_q = self._home64.to(**kw)
        self.local_points = self._local64.to(**kw)
        self.point_link = torch.from_numpy(self._point_link_np).to(device=device, dtype=torch.long)
        self.left_finger_mask = torch.from_numpy(self._left_np).to(device)
        self.right_finger_mask = torch.from_numpy(self._right_np).to(device)
        self.finger_mask = self.left_finger_mask | self.right_finger_mask
        self._left_idx = torch.nonzero(self.left_finger_mask).squeeze(1)
        self._right_idx = torch.nonzero(self.right_finger_mask).squeeze(1)
        self._box_consts = [(label, self.tree.index[link], torch.as_tensor(origin, **kw), torch.as_tensor(he, **kw))
                            for label, link, origin, he in self._boxes64]
        # point Jacobian mask: (N, J) point n moved by tree joint k
        anc = self.tree.ancestor[torch.tensor(self._link_frame_idx, device=device)]  # (L, J)
        self._pt_anc = anc[self.point_link].to(dtype)  # (N, J)
        J = len(self.tree.joints)
        jmap = torch.zeros(J, self.dof, dtype=dtype, device=device)
        for k, j in enumerate(self.tree.joints):
            jmap[k, j.dof] = j.multiplier
        self._mask_map = self._pt_anc[:, :, None] * jmap[None]  # (N, J, dof)
        self._rev = torch.tensor([j.kind == "revolute" for j in self.tree.joints], device=device)
        self._joint_frames = [j.frame for j in self.tree.joints]
        self._needed_frames = sorted(set(self._link_frame_idx) | set(self._joint_frames) | {self.tree.index[self.tcp_frame]})
        self._tcp_idx = self.tree.index[self.tcp_frame]
        if self._width_c is not None:
            self._wc = torch.tensor(self._width_c, **kw)
        return self

    # ------------------------------------------------------------------ validation
    def check_q(self, q, name: str = "q") -> torch.Tensor:
        """Validate joint angles: (dof,) or (B, dof), finite -> (B, dof) tensor on device/dtype."""
        if not isinstance(q, torch.Tensor):
            try:
                q = torch.as_tensor(np.asarray(q, dtype=np.float64))
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{name} must be a numeric array of shape (dof={self.dof},) or (B, {self.dof})") from exc
        if q.dim() == 1:
            q = q[None]
        if q.dim() != 2 or q.shape[1] != self.dof or q.shape[0] == 0:
            raise ValueError(f"{name} must have shape ({self.dof},) or (B, {self.dof}) with B >= 1, got {tuple(q.shape)}")
        if not q.is_floating_point():
            q = q.to(self.dtype)
        if not bool(torch.isfinite(q).all()):
            raise ValueError(f"{name} contains NaN or inf")
        return q.to(device=self.device, dtype=self.dtype)

    def check_points(self, points, name: str = "points", lead: int = 1) -> torch.Tensor:
        """Validate robot points: (..., N_r, 3) with ``lead`` leading dims (a missing batch dim is added)."""
        if not isinstance(points, torch.Tensor):
            points = torch.as_tensor(np.asarray(points, dtype=np.float64))
        if points.dim() == lead + 1:
            points = points[None]
        if points.dim() != lead + 2 or points.shape[-2:] != (self.num_points, 3) or points.shape[0] == 0:
            want = ", ".join(["B"] + ["H"] * (lead - 1) + [str(self.num_points), "3"])
            raise ValueError(f"{name} must have shape ({want}), got {tuple(points.shape)}")
        if not bool(torch.isfinite(points).all()):
            raise ValueError(f"{name} contains NaN or inf")
        return points.to(device=self.device, dtype=self.dtype)

    def clamp(self, q: torch.Tensor) -> torch.Tensor:
        """Clamp joint angles (B, dof) into [lower, upper]."""
        return torch.maximum(torch.minimum(q, self.upper), self.lower)

    # ------------------------------------------------------------------ kinematics
    def _points_from_frames(self, T: list[torch.Tensor]) -> torch.Tensor:
        parts = []
        for sl, f in zip(self._link_slices, self._link_frame_idx):
            Tf = T[f]
            parts.append(torch.matmul(self.local_points[sl], Tf[:, :3, :3].transpose(1, 2)) + Tf[:, None, :3, 3])
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)

    def fk_points(self, q) -> torch.Tensor:
        """Robot points in the world frame. q: (dof,) or (B, dof) -> (B, N_r, 3), metres; differentiable."""
        q = self.check_q(q)
        if self.fast.supported:
            return self.fast.points(q)
        return self._points_from_frames(self.tree.forward(q, self._link_frame_idx))

    def points_and_jacobian(self, q) -> tuple[torch.Tensor, torch.Tensor]:
        """Points (B, N_r, 3) and their analytic Jacobian d points / d q, (B, N_r, 3, dof).

        Revolute joint with world axis w through o moves point p by w x (p - o) per radian; a prismatic
        one by its world axis per metre; mimic joints add their column (times the multiplier) to the
        mimicked dof.
        """
        q = self.check_q(q)
        P, J = self._points_jac(q)
        return P, J.transpose(2, 3)

    def _points_jac(self, q: torch.Tensor):
        """(P (B, N, 3), J (B, N, dof, 3)); q already validated (the IK's inner loop)."""
        if self.fast.supported:
            return self.fast.points_and_jacobian(q)
        T = self.tree.forward(q, self._needed_frames)
        P = self._points_from_frames(T)
        Tj = torch.stack([T[f] for f in self._joint_frames], dim=1)  # (B, J, 4, 4)
        axes = torch.matmul(Tj[:, :, :3, :3], self.tree.axes[None, :, :, None]).squeeze(-1)  # (B, J, 3)
        org = Tj[:, :, :3, 3]
        lin = torch.linalg.cross(axes[:, None].expand(-1, P.shape[1], -1, -1), P[:, :, None] - org[:, None])
        cols = torch.where(self._rev[None, None, :, None], lin, axes[:, None].expand_as(lin))
        return P, torch.einsum("bnjc,njd->bndc", cols, self._mask_map)

    def gauss_newton_terms(self, q: torch.Tensor, target: torch.Tensor):
        """For the IK: residual r = target - p (B, N, 3), E = mean |r|^2 (B,), J^T J / N (B, dof, dof),
        J^T r / N (B, dof), and aux (a tuple of (B, ...) tensors for ``retarget``). q (B, dof) and target
        (B, N, 3) must be validated already. Computed from per-link point moments (no explicit Jacobian)
        where the kinematics allow, else from the explicit Jacobian; both agree (tests)."""
        if self.fast.supported and self.fast.moments_ok:
            return self.fast.gauss_newton_terms(q, target)
        return self._gauss_newton_terms_explicit(q, target)

    def retarget(self, aux, target: torch.Tensor):
        """(r, E, J^T r / N) for a new target at the q that produced ``aux`` (J^T J is unchanged)."""
        if self.fast.supported and self.fast.moments_ok:
            return self.fast.retarget(aux, target)
        P, J = aux
        r = target - P
        N = P.shape[1]
        return r, (r * r).sum((1, 2)) / N, torch.einsum("bndx,bnx->bd", J, r) / N

    def _gauss_newton_terms_explicit(self, q: torch.Tensor, target: torch.Tensor):
        """Reference for ``gauss_newton_terms``: the same terms from the explicit Jacobian."""
        P, J = self._points_jac(q)
        N = P.shape[1]
        r = target - P
        E = (r * r).sum((1, 2)) / N
        JtJ = torch.einsum("bndx,bnex->bde", J, J) / N
        Jtr = torch.einsum("bndx,bnx->bd", J, r) / N
        return r, E, JtJ, Jtr, (P, J)

    def link_poses(self, q) -> dict[str, torch.Tensor]:
        """World pose (B, 4, 4) of every frame of the URDF (links and fixed frames such as the TCP)."""
        q = self.check_q(q)
        T = self.tree.forward(q)
        return {n: T[i] for i, n in enumerate(self.frame_names)}

    def tcp_pose(self, q) -> torch.Tensor:
        """World pose (B, 4, 4) of the tool frame ``tcp_frame``."""
        q = self.check_q(q)
        return self.tree.forward(q, [self._tcp_idx])[self._tcp_idx]

    def collision_boxes(self, q) -> list[tuple[str, torch.Tensor, torch.Tensor]]:
        """Boxes for contact, in world frame: [(name, pose (B, 4, 4), half_extents (3,) metres)].

        Gripper: "left_finger_pad", "right_finger_pad" (the URDF's rubber fingertip boxes, 17.5 x 15.2 x
        18.5 mm; their inner faces are at the finger joint's origin plane, so the gap between the two
        pads equals 2 x finger joint, to 0.04 mm). Paddle: "paddle_blade" (0.12 x 0.02 x 0.06 m).
        """
        q = self.check_q(q)
        T = self.tree.forward(q, [c[1] for c in self._box_consts])
        return [(label, torch.matmul(T[f], origin), he.clone()) for label, f, origin, he in self._box_consts]

    # ------------------------------------------------------------------ grasp
    def gripper_width(self, points) -> torch.Tensor:
        """Distance between the finger pads (metres, = 2 x finger joint on FK points) from robot points.

        points: (N_r, 3) or (B, N_r, 3) (e.g. predicted). Uses only the finger points: with d the
        difference of the mean left and mean right finger point, and (c_x, c_y, c_z) the same difference
        at zero opening expressed in the hand frame (a constant of the sampled points; c_x = c_z = 0 for
        the mirrored default sampling), ``|d|^2 = c_perp^2 + (w + c_axis)^2`` gives w. Averaging tens
        of points per finger makes it robust to per-point noise; exact (to float precision) on FK points.
        Raises ValueError for the paddle (no fingers).
        """
        if self._width_c is None:
            raise ValueError(f"gripper_width needs both fingers among the point links; this model ({self.kind}, links {self.link_names}) has none")
        p = self.check_points(points)
        d = p[:, self._left_idx].mean(1) - p[:, self._right_idx].mean(1)
        ax = torch.tensor(self._close_axis, device=p.device, dtype=p.dtype)
        c = self._wc
        c_axis = (c * ax).sum()
        c_perp2 = (c * c).sum() - c_axis**2
        s = torch.sqrt(torch.clamp((d * d).sum(-1) - c_perp2, min=0.0))
        # s = |c_axis + rate*q_f| along the closing axis; rate = 2 for the mirrored Panda fingers
        width_per_q = self._close_rate
        return (s - c_axis) * (2.0 / width_per_q)

    def grasp_closed(self, points) -> torch.Tensor:
        """(B,) bool: gripper width below ``cfg.grasp_threshold``."""
        return self.gripper_width(points) < self.cfg.grasp_threshold

    def width_to_opening(self, width) -> torch.Tensor:
        """Gripper width (metres, between pads) -> finger joint value (one finger), clamped to its limits."""
        w = torch.as_tensor(width, device=self.device, dtype=self.dtype)
        return torch.clamp(w / 2.0, 0.0, FINGER_MAX)

    # ------------------------------------------------------------------ scripted-policy helpers
    def _rigid_to_tcp(self) -> bool:
        tcp_anc = self.tree.ancestor[self._tcp_idx]
        for f in self._link_frame_idx:
            extra = self.tree.ancestor[f] & ~tcp_anc
            for k in torch.nonzero(extra).flatten().tolist():
                if self.tree.joints[k].dof != self.dof - 1 or self.kind != "gripper":
                    return False
            if bool((tcp_anc & ~self.tree.ancestor[f]).any()):
                return False
        return True

    def points_at_tcp(self, T, opening=None) -> torch.Tensor:
        """Robot points if the tool frame were at world pose T.

        T: (4, 4) or (B, 4, 4); opening: finger joint value (ONE finger, 0..0.04 m), scalar or (B,), or
        None (fully open). -> (B, N_r, 3). Only for point links rigidly attached to the TCP (hand,
        fingers, paddle, panda_link7/8); raises ValueError otherwise.
        """
        T = torch.as_tensor(T, device=self.device, dtype=self.dtype)
        if T.dim() == 2:
            T = T[None]
        if T.dim() != 3 or T.shape[1:] != (4, 4):
            raise ValueError(f"T must have shape (4, 4) or (B, 4, 4), got {tuple(T.shape)}")
        if not bool(torch.isfinite(T).all()):
            raise ValueError("T contains NaN or inf")
        if self._rigid_tcp is None:
            self._rigid_tcp = self._rigid_to_tcp()
        if not self._rigid_tcp:
            raise ValueError(f"points_at_tcp: point links {self.link_names} are not all rigidly attached to {self.tcp_frame}")
        B = T.shape[0]
        q = self.home_q.expand(B, -1).clone()
        if self.kind == "gripper":
            if opening is None:
                q[:, -1] = FINGER_MAX
            else:
                o = torch.as_tensor(opening, device=self.device, dtype=self.dtype).reshape(-1)
                if o.numel() not in (1, B) or not bool(torch.isfinite(o).all()):
                    raise ValueError(f"opening must be a finite scalar or shape ({B},), got {tuple(o.shape)}")
                q[:, -1] = torch.clamp(o.expand(B), 0.0, FINGER_MAX)
        elif opening is not None:
            raise ValueError("opening is only defined for the gripper")
        Tf = self.tree.forward(q, self._link_frame_idx + [self._tcp_idx])
        inv_tcp = torch.linalg.inv(Tf[self._tcp_idx])
        rel = [torch.matmul(T, torch.matmul(inv_tcp, Tf[f])) for f in range(len(Tf))]
        return self._points_from_frames(rel)

    def tcp_target(self, pos, yaw, pitch_down: bool = True, base: torch.Tensor | None = None) -> torch.Tensor:
        """TCP pose (B, 4, 4) at pos (B, 3): pitch_down -> z axis down, x axis at angle yaw (B,) from world x
        about world z; else base's (B, 4, 4) rotation turned by yaw about world z."""
        pos = torch.as_tensor(pos, device=self.device, dtype=self.dtype)
        if pos.dim() == 1:
            pos = pos[None]
        B = pos.shape[0]
        yaw = torch.as_tensor(yaw, device=self.device, dtype=self.dtype).reshape(-1).expand(B)
        c, s = torch.cos(yaw), torch.sin(yaw)
        z, o = torch.zeros_like(c), torch.ones_like(c)
        Rz = torch.stack([torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)], -2)
        if pitch_down:
            down = torch.tensor([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]], device=self.device, dtype=self.dtype)
            R = torch.matmul(Rz, down)
        else:
            if base is None:
                raise ValueError("pitch_down=False needs a base orientation")
            R = torch.matmul(Rz, base[:, :3, :3])
        T = torch.eye(4, device=self.device, dtype=self.dtype).repeat(B, 1, 1)
        T[:, :3, :3] = R
        T[:, :3, 3] = pos
        return T

    def solve_tcp(self, pos, yaw, q_init, opening=None, pitch_down: bool = True, ik=None) -> torch.Tensor:
        """Joint angles (B, dof) putting the TCP at pos (B, 3) with the tool pointing down, turned by yaw.

        pos: (B, 3) or (3,) metres; yaw: (B,) or scalar, radians about world z (yaw 0: the hand's x axis
        along world +x, so the fingers close along world y; the paddle blade lies along world x);
        q_init: (B, dof) or (dof,) warm start; opening: finger joint (ONE finger, 0..0.04 m), scalar or
        (B,), None -> keep q_init's; pitch_down False -> keep q_init's tool orientation, turned by yaw
        about world z. ik: a ``DLSIK`` (default: one with ``IKConfig()`` defaults). Solved by the
        same point-matching IK on ``points_at_tcp`` targets.
        """
        q0 = self.check_q(q_init, "q_init")
        pos = torch.as_tensor(pos, device=self.device, dtype=self.dtype)
        if pos.dim() == 1:
            pos = pos[None]
        if pos.dim() != 2 or pos.shape[1] != 3 or not bool(torch.isfinite(pos).all()):
            raise ValueError(f"pos must be finite with shape (B, 3) or (3,), got {tuple(pos.shape)}")
        B = max(pos.shape[0], q0.shape[0])
        if pos.shape[0] not in (1, B) or q0.shape[0] not in (1, B):
            raise ValueError(f"pos (B={pos.shape[0]}) and q_init (B={q0.shape[0]}) batch sizes differ")
        pos, q0 = pos.expand(B, 3), q0.expand(B, self.dof)
        yaw_t = torch.as_tensor(yaw, device=self.device, dtype=self.dtype).reshape(-1)
        if yaw_t.numel() not in (1, B) or not bool(torch.isfinite(yaw_t).all()):
            raise ValueError(f"yaw must be a finite scalar or shape ({B},), got {tuple(yaw_t.shape)}")
        base = None if pitch_down else self.tcp_pose(q0)
        T = self.tcp_target(pos, yaw_t.expand(B), pitch_down, base)
        if self.kind == "gripper" and opening is None:
            opening = q0[:, -1]
        targets = self.points_at_tcp(T, opening)
        ik = ik or DLSIK(self, IKConfig(max_iterations=60))
        return ik.solve(targets, q0).q[:, 0]

    # ------------------------------------------------------------------ misc
    def summary(self) -> str:
        """Human-readable description (used by ``defwam robot``)."""
        counts = {n: int((self.point_link == i).sum()) for i, n in enumerate(self.link_names)}
        lines = [
            f"robot kind: {self.kind}   urdf: {self.urdf_path}",
            f"dof: {self.dof}   joints: {', '.join(self.joint_names)}",
            f"lower: {[round(v, 4) for v in self.lower.tolist()]}",
            f"upper: {[round(v, 4) for v in self.upper.tolist()]}",
            f"home_q: {[round(v, 4) for v in self.home_q.tolist()]}",
            f"tcp frame: {self.tcp_frame}   home tcp: {[round(v, 4) for v in self.tcp_pose(self.home_q)[0, :3, 3].tolist()]}",
            f"points: N_r = {self.num_points} (seed {self.cfg.seed}) per link: {counts}",
            f"collision boxes: {[(b[0], [round(2 * v, 4) for v in b[3].tolist()]) for b in self._boxes64]}",
        ]
        if self.kind == "gripper":
            lines.append(f"grasp threshold: width < {self.cfg.grasp_threshold} m -> closed (full opening {2 * FINGER_MAX} m)")
        return "\n".join(lines)
