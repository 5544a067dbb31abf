"""Reading a ``RolloutRecord``'s arrays for display: the executed frame and the imagined futures at step t.

Pure numpy over the record layout of ``defwam/rollout/record.py``. Frame ``t`` (0..T) is the state after t env
steps; the imagination shown at frame t is that of the plan that chose action t (``pred_index[t]``), so the
futures start where the robot is at frame t. The imagination depth index ``f`` runs over the D*H imagined
frames of one sample (depth ``f // H``, horizon step ``f % H + 1``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Futures:
    """Imagined futures at one executed frame and one imagination frame.

    scene: (K, S, 3) imagined scene points (S = the model's scene points), metres.
    collide: (K, S) bool, per-point collision flags (all False without steering).
    robot: (K, N_r, 3) imagined robot points.
    chosen: executed sample index; fallback: every sample collided.
    num_frames: F = D*H imagination frames available; frame: the clamped index used.
    plan: index of the prediction; made_at: env step the prediction was made at.
    collision_count: (K,) colliding (point, depth, step) triples per sample over all D*H frames, robot and
        scene points together (the steering criterion; zeros without steering).
    robot_collide: (K, N_r) bool, per-point robot collision flags at this frame.
    frame_counts: (K,) colliding points (robot + scene) of each sample at this frame.
    counts_per_frame: (K, F) colliding points (robot + scene) of each sample at every imagination frame;
        ``counts_per_frame.sum(1) == collision_count``.
    q: (dof,) the recorded IK solution (``ik_q``) of the chosen sample at this frame where the record has
        one (first imagination depth only: the executed plan), else None (the ghost solves IK itself).
    horizon: H (imagination frame f = depth * H + h).
    """

    scene: np.ndarray
    collide: np.ndarray
    robot: np.ndarray
    chosen: int
    fallback: bool
    num_frames: int
    frame: int
    plan: int
    made_at: int
    collision_count: np.ndarray
    robot_collide: np.ndarray | None = None
    frame_counts: np.ndarray | None = None
    counts_per_frame: np.ndarray | None = None
    q: np.ndarray | None = None
    horizon: int = 1

    def __post_init__(self) -> None:
        K = len(self.scene)
        if self.robot_collide is None:
            self.robot_collide = np.zeros(self.robot.shape[:2], bool)
        if self.frame_counts is None:
            self.frame_counts = (np.asarray(self.collide, bool).sum(1) + np.asarray(self.robot_collide, bool).sum(1)).astype(np.int64)
        if self.counts_per_frame is None:
            self.counts_per_frame = np.zeros((K, self.num_frames), np.int64)
            self.counts_per_frame[:, self.frame] = self.frame_counts

    @property
    def colliding(self) -> np.ndarray:
        """(K,) bool: the sample has colliding points (robot or scene) at this frame."""
        return np.asarray(self.frame_counts) > 0

    def first_collision_frame(self, k: int) -> int | None:
        """The first imagination frame at which sample ``k`` collides, or None."""
        nz = np.flatnonzero(np.asarray(self.counts_per_frame[k]) > 0)
        return int(nz[0]) if len(nz) else None

    def preselect_frame(self, k: int) -> int | None:
        """The imagination frame to show when sample ``k`` is picked: its first colliding frame when steering
        rejected it for collisions (so its red is on screen at once), else None (keep the frame)."""
        if not 0 <= k < len(self.scene) or k == self.chosen or int(np.asarray(self.collision_count)[k]) <= 0:
            return None
        return self.first_collision_frame(k)

    def reason(self, k: int) -> str:
        """Why sample ``k`` was chosen or rejected (steering picks the first collision-free sample in index
        order, else the least colliding one)."""
        cc = np.asarray(self.collision_count)
        if len(cc) <= 1:
            return "chosen: the only future (no steering)" if k == self.chosen else "not executed"
        n = int(cc[k])
        if k == self.chosen:
            if self.fallback:
                return f"chosen (fallback): every sample collides; fewest collisions ({n})"
            return "chosen: first collision-free sample" if n == 0 else f"chosen ({n} collisions)"
        if n > 0:
            return f"rejected: {n} collisions"
        return f"rejected: collision-free, but sample {self.chosen} comes first"


def _counts_per_frame(rc: np.ndarray | None, sc: np.ndarray | None, K: int, D: int, H: int) -> np.ndarray:
    """(K, D*H) colliding points per sample per imagination frame from (K, D, H, N) flag arrays."""
    out = np.zeros((K, D * H), np.int64)
    for c in (rc, sc):
        if c is not None:
            out += np.asarray(c, bool).reshape(K, D * H, -1).sum(-1)
    return out


def num_frames(arrays: dict) -> int:
    """Executed frames T+1."""
    return int(arrays["scene_points"].shape[0])


def frame(arrays: dict, t: int) -> dict:
    """Executed frame ``t`` (clamped): scene (N_s, 3), robot (N_r, 3), joints (dof,), distance (float)."""
    t = int(np.clip(t, 0, num_frames(arrays) - 1))
    out = {"t": t, "scene": arrays["scene_points"][t], "robot": arrays["robot_points"][t], "joints": arrays["joints"][t]}
    gd = arrays.get("goal_distance")
    out["distance"] = float(gd[t]) if gd is not None and t < len(gd) else float("nan")
    return out


def imagination_frames(arrays: dict) -> int:
    """F = D*H for steered records, H for plain ones, 0 without predictions."""
    if "imagined_scene" in arrays:
        s = arrays["imagined_scene"].shape  # (P, K, D, H, S, 3)
        return int(s[2] * s[3])
    if "pred_scene" in arrays:
        return int(arrays["pred_scene"].shape[1])
    return 0


def plan_at(arrays: dict, t: int) -> int:
    """Prediction index behind action ``t`` (the last action's plan for the final frame); -1 if none."""
    pi = arrays.get("pred_index")
    if pi is None or len(pi) == 0:
        return -1
    t = int(np.clip(t, 0, len(pi) - 1))
    p = int(pi[t])
    if p < 0:  # a settle step: show the last plan before it
        prior = pi[: t + 1][pi[: t + 1] >= 0]
        p = int(prior[-1]) if len(prior) else -1
    return p


def futures(arrays: dict, t: int, f: int) -> Futures | None:
    """The imagined futures at executed frame ``t`` and imagination frame ``f`` (clamped); None if none."""
    p = plan_at(arrays, t)
    F = imagination_frames(arrays)
    if p < 0 or F == 0:
        return None
    f = int(np.clip(f, 0, F - 1))
    made_at = int(arrays["pred_t"][p]) if "pred_t" in arrays else -1
    if "imagined_scene" in arrays:
        im_s = arrays["imagined_scene"][p]  # (K, D, H, S, 3)
        H = im_s.shape[2]
        d, h = divmod(f, H)
        scene = np.asarray(im_s[:, d, h], dtype=np.float32)
        robot = np.asarray(arrays["imagined_robot"][p][:, d, h], dtype=np.float32)
        sc = arrays.get("scene_collision")
        rc = arrays.get("robot_collision")
        K, D = im_s.shape[:2]
        collide = np.asarray(sc[p][:, d, h], bool) if sc is not None else np.zeros(scene.shape[:2], bool)
        rcol = np.asarray(rc[p][:, d, h], bool) if rc is not None else np.zeros(robot.shape[:2], bool)
        chosen = int(arrays["steer_chosen"][p])
        fallback = bool(arrays["steer_fallback"][p])
        cpf = _counts_per_frame(None if rc is None else rc[p], None if sc is None else sc[p], K, D, H)
        cc = np.asarray(arrays["steer_collision_count"][p]) if "steer_collision_count" in arrays else cpf.sum(1)
        q = None
        if d == 0 and "ik_q" in arrays:
            q = np.asarray(arrays["ik_q"][p][h], np.float32)
        return Futures(scene, collide, robot, chosen, fallback, F, f, p, made_at, cc, rcol, cpf[:, f], cpf, q, H)
    scene = np.asarray(arrays["pred_scene"][p][f], dtype=np.float32)[None]
    robot = np.asarray(arrays["pred_robot"][p][f], dtype=np.float32)[None]
    q = np.asarray(arrays["ik_q"][p][f], np.float32) if "ik_q" in arrays else None
    return Futures(scene, np.zeros(scene.shape[:2], bool), robot, 0, False, F, f, p, made_at, np.zeros(1, np.int64),
                   q=q, horizon=F)


def preview_futures(info: dict, f: int) -> Futures:
    """Futures from a one-shot steering preview (``SteeringResult.info``: (K, D, H, ...) arrays)."""
    im_s = np.asarray(info["imagined_scene"])
    K, D, H = im_s.shape[:3]
    F = D * H
    f = int(np.clip(f, 0, F - 1))
    d, h = divmod(f, H)
    im_r = np.asarray(info["imagined_robot"])
    sc = np.asarray(info["scene_collision"]).astype(bool)
    rc = np.asarray(info["robot_collision"]).astype(bool) if info.get("robot_collision") is not None else None
    cpf = _counts_per_frame(rc, sc, K, D, H)
    return Futures(
        scene=im_s[:, d, h].astype(np.float32),
        collide=sc[:, d, h],
        robot=im_r[:, d, h].astype(np.float32),
        chosen=int(info["chosen"]), fallback=bool(info["fallback"]), num_frames=F, frame=f, plan=0, made_at=0,
        collision_count=np.asarray(info.get("collision_count", cpf.sum(1))),
        robot_collide=rc[:, d, h] if rc is not None else None, frame_counts=cpf[:, f], counts_per_frame=cpf, horizon=H,
    )


def collision_marks(arrays: dict) -> list[int]:
    """Executed steps whose plan had at least one colliding imagined sample (slider marks / jump targets)."""
    if "steer_collision_count" not in arrays or "pred_index" not in arrays:
        return []
    bad = np.asarray(arrays["steer_collision_count"]).sum(1) > 0
    out = []
    for p in np.flatnonzero(bad):
        steps = np.flatnonzero(np.asarray(arrays["pred_index"]) == p)
        if len(steps):
            out.append(int(steps[0]))
    return out


def axis_range(values, min_span: float = 0.004, pad: float = 0.08) -> tuple[float, float]:
    """A y-axis range for ``values`` whose ticks read as distinct numbers: at least ``min_span`` wide (metres),
    padded by ``pad`` of the span, rounded outwards to 1e-3. A near-constant series (e.g. 0.16649..0.16651)
    otherwise gets an axis a few micrometres tall whose 3-decimal tick labels all read "0.167"."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    if len(v) == 0:
        return 0.0, 1.0
    lo, hi = float(v.min()), float(v.max())
    span = max(hi - lo, min_span)
    mid = 0.5 * (lo + hi)
    lo, hi = mid - 0.5 * span * (1 + 2 * pad), mid + 0.5 * span * (1 + 2 * pad)
    lo = np.floor(lo * 1e3) / 1e3
    hi = np.ceil(hi * 1e3) / 1e3
    if lo < 0 <= float(v.min()):
        lo, hi = 0.0, max(hi, span)
    return float(lo), float(hi)


def axis_ticks(lo: float, hi: float, target: int = 5) -> list[float]:
    """Nice tick values (1/2/5 x 10^k steps) within [lo, hi]; what the plot's y axis shows."""
    if not hi > lo:
        return [lo]
    raw = (hi - lo) / max(target, 1)
    mag = 10 ** np.floor(np.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    first = np.ceil(lo / step - 1e-9) * step
    return [float(round(x, 10)) for x in np.arange(first, hi + 1e-12, step)]


def tick_labels(ticks: list[float]) -> list[str]:
    """Labels for ``ticks`` with just enough decimals that neighbours differ."""
    if len(ticks) < 2:
        return [f"{t:.3f}" for t in ticks]
    step = min(abs(b - a) for a, b in zip(ticks, ticks[1:]))
    dec = max(0, int(np.ceil(-np.log10(step) - 1e-9)))
    return [f"{t:.{dec}f}" for t in ticks]


# ---------------------------------------------------------------------- signals on the step axis (issue 26)
@dataclass
class Signals:
    """The rollout's signals on one step axis, frame ``t`` = 0..T (what the inspector's timeline plots).

    steps: (T+1,) float64, 0..T.
    distance: (T+1,) goal distance, metres (NaN where the record has none).
    width: (T+1,) gripper width between the finger pads (2 x the finger joint), metres; None for the paddle.
    grasp_command: (T+1,) 1.0 = the action at step t closes the gripper, 0.0 = opens it; NaN at the final
        frame (no action follows it).
    grasp_state: (T+1,) 1.0 where the gripper holds the rope after step t, else 0.0.
    joints: (T+1, dof) joint positions (rad; the finger joint in metres).
    joint_names: dof labels ("q1".."q7", "finger").
    collisions: (T+1, K) colliding (point, depth, step) triples of each imagined sample of the plan behind
        action t (the steering criterion, :attr:`Futures.collision_count`); None without steering.
    chosen: (T+1,) executed sample of that plan (-1 without steering).
    fallback: (T+1,) bool, every sample of that plan collided.
    settling: (T+1,) bool, the action after frame t is a settle step (the policy stopped at its ``max_steps`` or
        patience; tasks that release at the end, rope-hang, then open the gripper and hold the arm).
    """

    steps: np.ndarray
    distance: np.ndarray
    width: np.ndarray | None
    grasp_command: np.ndarray
    grasp_state: np.ndarray
    joints: np.ndarray
    joint_names: list
    collisions: np.ndarray | None
    chosen: np.ndarray
    fallback: np.ndarray
    settling: np.ndarray | None = None

    @property
    def num_steps(self) -> int:
        """T+1 frames."""
        return len(self.steps)

    @property
    def policy_steps(self) -> int:
        """Steps the policy acted (the rest are settle steps)."""
        return self.num_steps - 1 - (int(self.settling.sum()) if self.settling is not None else 0)


def signals(arrays: dict, kind: str = "gripper") -> Signals:
    """The signals of a record (:class:`Signals`); ``kind`` is the robot ("gripper": its last joint is the
    finger opening, so the width is twice it; "paddle": no width)."""
    n = num_frames(arrays)
    steps = np.arange(n, dtype=np.float64)

    def per_frame(key, fill=np.nan):
        out = np.full(n, fill, np.float64)
        v = arrays.get(key)
        if v is not None:
            v = np.asarray(v, np.float64).reshape(len(v), -1)[:, 0]
            out[: min(n, len(v))] = v[:n]
        return out

    joints = np.asarray(arrays["joints"], np.float64)[:n]
    dof = joints.shape[1]
    names = [f"q{i + 1}" for i in range(dof)]
    width = None
    if kind == "gripper" and dof >= 8:
        names[-1] = "finger"
        width = 2.0 * joints[:, -1]
    cmd = per_frame("action_grasp")
    state = per_frame("grasp_state", 0.0)
    chosen = np.full(n, -1, np.int64)
    fallback = np.zeros(n, bool)
    collisions = None
    if "steer_collision_count" in arrays and "pred_index" in arrays:
        cc = np.asarray(arrays["steer_collision_count"], np.float64)  # (P, K)
        collisions = np.full((n, cc.shape[1]), np.nan)
        for t in range(n):
            p = plan_at(arrays, t)
            if p >= 0:
                collisions[t] = cc[p]
                chosen[t] = int(arrays["steer_chosen"][p])
                fallback[t] = bool(arrays["steer_fallback"][p])
    settling = per_frame("settling", 0.0) > 0.5
    return Signals(steps, per_frame("goal_distance"), width, cmd, state, joints, names, collisions, chosen, fallback,
                   settling)


def events(sig: Signals, max_per_kind: int = 6) -> list[tuple[int, str]]:
    """Steps worth jumping to, ``[(step, label)]`` sorted by step: start and end, the closest approach to the
    goal, every change of the grasp command (at most ``max_per_kind`` of each), the first step whose
    imagined futures collide, the step with the most collisions, the first step where every sample collided, the
    first settle step."""
    out: list[tuple[int, str]] = [(0, "start")]
    d = sig.distance
    if np.isfinite(d).any():
        k = int(np.nanargmin(d))
        out.append((k, f"closest to the goal ({d[k]:.4f} m)"))
    cmd = sig.grasp_command
    ok = np.isfinite(cmd)
    if ok.any():
        c = cmd[ok] > 0.5
        idx = np.flatnonzero(ok)
        changes = [int(idx[i]) for i in range(len(c)) if (i == 0 and c[0]) or (i > 0 and c[i] != c[i - 1])]
        closes = [t for t in changes if cmd[t] > 0.5][:max_per_kind]
        opens = [t for t in changes if cmd[t] <= 0.5][:max_per_kind]
        out += [(t, "grasp closes") for t in closes] + [(t, "grasp opens") for t in opens]
    if sig.collisions is not None:
        m = np.nan_to_num(sig.collisions, nan=0.0).max(1)
        if (m > 0).any():
            first = int(np.flatnonzero(m > 0)[0])
            out.append((first, "first imagined collision"))
            top = int(np.argmax(m))
            k = int(np.nanargmax(sig.collisions[top]))
            out.append((top, f"most imagined collisions ({int(m[top])}, sample {k})"))
        if sig.fallback.any():
            out.append((int(np.flatnonzero(sig.fallback)[0]), "every sample collides (fallback)"))
    if sig.settling is not None and sig.settling.any():
        out.append((int(np.flatnonzero(sig.settling)[0]), "policy stops: settle steps (gripper open, arm held)"))
    out.append((sig.num_steps - 1, "end"))
    seen, uniq = set(), []
    for t, lab in sorted(out, key=lambda x: x[0]):
        if (t, lab) not in seen:
            seen.add((t, lab))
            uniq.append((t, lab))
    return uniq
