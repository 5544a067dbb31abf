"""Closed-loop rollouts (``run_rollout``) and their record (``RolloutRecord``: npz + JSON, atomic).

``run_rollout(env, policy, goal)`` resets the env, steps ``policy.act`` until the goal distance stops
improving (``RolloutConfig.patience``) or the step budget runs out, then (rope-hang) opens the gripper and
lets the rope settle, measures the final full state (``defwam.eval.metrics.shape_metrics``, rope-hang
success) and returns a ``RolloutRecord``: everything the rollout saw, did and imagined.

On disk a record is a directory with two files:

- ``record.json``: ``{"format": "defwam-rollout", "version": 1, "config": {...}, "summary": {...},
  "arrays": {name: {"shape": [...], "dtype": "..."}}}`` (the array index is informational).
- ``record.npz``: the arrays below (``numpy.savez_compressed``, loaded with ``allow_pickle=False``).

Each file is written to a temporary name in the same directory and moved into place with ``os.replace``
(npz first, JSON last), so a reader never sees a half-written file.

Array layout (T = executed env steps incl. settling, P = predictions (replans), H = horizon,
N_r robot points, N_s all scene particles, S = scene points given to the model, N_g goal points,
N_o obstacle points, K steering samples, D steering depth; metres, world frame)::

    robot_points      (T+1, N_r, 3) float32   observed robot points, frame 0 = after reset
    scene_points      (T+1, N_s, 3) float32   all particles (full state), fixed order
    visible           (T+1, N_s) bool         camera visibility (all True without partial views)
    joints            (T+1, dof) float32      joint positions
    grasp_state       (T+1,) bool             observed grasp command state
    held              (T+1, N_s) bool         particles attached to the gripper
    obstacle_points   (N_o, 3) float32        obstacle surface points (frame 0; static obstacles)
    goal              (N_g, 3) float32        the full goal cloud (metrics use it)
    goal_model        (G, 3) float32          the (subsampled) goal the model saw
    goal_distance     (T+1,) float32          per-frame goal distance (task metric: per-particle L2 for
                                              rope tasks, Chamfer (mean convention) for granular)
    action_joints     (T, dof) float32        joint targets sent at step i (obs i -> obs i+1)
    action_grasp      (T,) bool               grasp command sent at step i
    settling          (T,) bool               True for the post-rollout release/settle steps
    pred_index        (T,) int64              index into the P predictions of the plan step i came from
                                              (-1 for settle steps)
    plan_step         (T,) int64              which step of that plan was executed (0..k-1; -1 settle)
    pred_t            (P,) int64              env step at which prediction p was made
    pred_robot        (P, H, N_r, 3) float32  predicted robot points P_t + flow (the IK targets)
    pred_scene        (P, H, S, 3) float32    predicted scene points (for the S model points)
    scene_index       (P, S) int64            particle indices (into N_s) of the model's scene points
    pred_grasp        (P, H) bool             grasp from the predicted finger width
    pred_width        (P, H) float32          predicted gripper width (NaN for the paddle)
    ik_q              (P, H, dof) float32     IK solutions for every horizon step
    ik_error          (P, H) float32          mean IK point error per step, metres
    predict_s, ik_s   (P,) float32            wall time of prediction (incl. steering) / IK, seconds

  with steering (``config["policy"]["steer"]`` true) also:

    steer_deltas          (P, K, 3) float32          offsets of the previous robot frame (row 0 zero)
    steer_chosen          (P,) int64                 executed sample
    steer_fallback        (P,) bool                  all samples collided; least-colliding executed
    steer_collision_count (P, K) int64               colliding (point, depth, step) triples per sample
    imagined_robot        (P, K, D, H, N_r, 3)       imagined absolute robot points (float32, or float16
                                                     when saved with ``imagined_float16``)
    imagined_scene        (P, K, D, H, S, 3)         imagined absolute scene points (same dtype)
    robot_collision       (P, K, D, H, N_r) bool     per-point collision flags
    scene_collision       (P, K, D, H, S) bool
"""

from __future__ import annotations

import io
import json
import time
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from defwam.config import Config
from defwam.io import atomic_write_bytes, atomic_write_json, to_jsonable

__all__ = ["RolloutRecord", "RolloutConfig", "run_rollout", "run_rollouts", "final_metrics", "FORMAT", "VERSION"]

FORMAT = "defwam-rollout"
VERSION = 1
_IMAGINED = ("imagined_robot", "imagined_scene")


@dataclass
class RolloutRecord:
    """A rollout: ``config`` (how it was made), ``summary`` (final metrics), ``arrays`` (layout above)."""

    config: dict = field(default_factory=dict)
    summary: dict = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    def __getitem__(self, key: str) -> np.ndarray:
        return self.arrays[key]

    @property
    def num_steps(self) -> int:
        return int(self.arrays["action_joints"].shape[0]) if "action_joints" in self.arrays else 0

    @property
    def steered(self) -> bool:
        return "steer_chosen" in self.arrays

    def save(self, out_dir: str | os.PathLike, imagined_float16: bool = False) -> Path:
        """Write ``record.npz`` and ``record.json`` into ``out_dir`` (created) atomically; returns the dir.

        imagined_float16: store ``imagined_robot`` / ``imagined_scene`` as float16 (~0.25 mm resolution at
        0.5 m; halves the file) - loading returns exactly the stored float16 values.
        """
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        arrays = {}
        for k, v in self.arrays.items():
            a = np.asarray(v)
            if a.dtype == object:
                raise ValueError(f"record array {k!r} has dtype object; only numeric/bool arrays are stored")
            if imagined_float16 and k in _IMAGINED:
                a = a.astype(np.float16)
            arrays[k] = a
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        atomic_write_bytes(out / "record.npz", buf.getvalue())
        meta = {
            "format": FORMAT,
            "version": VERSION,
            "config": to_jsonable(self.config, strict=True),
            "summary": to_jsonable(self.summary, strict=True),
            "arrays": {k: {"shape": list(a.shape), "dtype": str(a.dtype)} for k, a in arrays.items()},
        }
        atomic_write_json(out / "record.json", meta, sort_keys=True, strict=True)
        return out

    @classmethod
    def load(cls, path: str | os.PathLike) -> "RolloutRecord":
        """Read a record directory (or its ``record.json`` / ``record.npz``)."""
        p = Path(path)
        if p.is_file():
            p = p.parent
        jpath, npath = p / "record.json", p / "record.npz"
        if not jpath.exists() or not npath.exists():
            raise FileNotFoundError(f"no rollout record in {p} (need record.json and record.npz)")
        meta = json.loads(jpath.read_text())
        if meta.get("format") != FORMAT:
            raise ValueError(f"{jpath}: not a {FORMAT} record (format={meta.get('format')!r})")
        if int(meta.get("version", 0)) > VERSION:
            raise ValueError(f"{jpath}: record version {meta.get('version')} is newer than supported {VERSION}")
        with np.load(npath, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        return cls(config=meta.get("config", {}), summary=meta.get("summary", {}), arrays=arrays)


# ====================================================================== the closed loop


@dataclass
class RolloutConfig(Config):
    """How a closed-loop rollout runs and ends.

    max_steps: env step budget for the policy (None = the task's default, ``TaskSpec.max_steps``).
    patience: stop when the goal distance has not improved by ``min_improvement`` for this many env steps
        (0 disables early stopping). Keep it above the time the arm needs to reach the object from its
        start pose (the goal distance does not change while it approaches): default 40 steps = 4 s.
    min_improvement: metres; an improvement smaller than this does not reset the patience counter.
    settle_steps: env steps after the policy stops, with the gripper opened and the arm held (None = the
        task's default: 10 for rope-hang, else 0); final metrics are measured after them.
    record_imagined: keep the steering's imagined futures and collision flags in the record.
    """

    max_steps: int | None = None
    patience: int = 40
    min_improvement: float = 1e-3
    settle_steps: int | None = None
    record_imagined: bool = True

    def __post_init__(self):
        if self.max_steps is not None and (int(self.max_steps) != self.max_steps or self.max_steps < 1):
            raise ValueError(f"RolloutConfig.max_steps must be None or an integer >= 1, got {self.max_steps}")
        if int(self.patience) != self.patience or self.patience < 0:
            raise ValueError(f"RolloutConfig.patience must be an integer >= 0, got {self.patience}")
        if not (np.isfinite(self.min_improvement) and self.min_improvement >= 0):
            raise ValueError(f"RolloutConfig.min_improvement must be finite and >= 0, got {self.min_improvement}")
        if self.settle_steps is not None and (int(self.settle_steps) != self.settle_steps or self.settle_steps < 0):
            raise ValueError(f"RolloutConfig.settle_steps must be None or an integer >= 0, got {self.settle_steps}")


def final_metrics(task, scene_points: np.ndarray, goal: np.ndarray, seed: int = 0) -> dict[str, float]:
    """Every shape metric of the final full state against the goal (see ``defwam.eval.metrics``)."""
    from defwam.eval.metrics import shape_metrics

    from .tasks import get_task

    t = get_task(task) if isinstance(task, str) else task
    return shape_metrics(scene_points, goal, correspondence=t.correspondence, seed=seed)


def _env_task(env) -> str:
    cfg = getattr(env, "cfg", None) or getattr(env, "config", None)
    return str(getattr(cfg, "task", ""))


def _open_finger(robot_dof_q: np.ndarray, is_gripper: bool, finger_open: float = 0.04) -> np.ndarray:
    q = np.array(robot_dof_q, dtype=np.float32, copy=True)
    if is_gripper:
        q[:, -1] = finger_open
    return q


def run_rollout(env, policy, goal, *, task=None, cfg: RolloutConfig | None = None, seed: int = 0,
                scene_config: dict | None = None, config: dict | None = None, callback=None) -> RolloutRecord:
    """Run one closed-loop episode on environment ``env`` (``num_envs == 1``) and record it.

    env: a ``defwam.sim`` Env; policy: any :class:`~defwam.policy.policy.Policy`; goal: (N_g, 3) metres
    (validated against the env); task: TaskSpec or name (default: the env's task); seed / scene_config:
    passed to ``env.reset``; config: extra provenance merged into ``record.config``; callback: called as
    ``callback(step, observation, info)`` after every env step (progress bars, live views).

    Ends when the goal distance stopped improving (``cfg.patience``) or the budget ran out; then, for
    tasks with ``release_at_end``, opens the gripper and holds the arm for ``settle_steps`` env steps.
    """
    obs = env.reset(seed, scene_config) if scene_config is not None else env.reset(seed)
    if obs.robot_points.shape[0] != 1:
        raise ValueError(f"run_rollout drives one environment, got {obs.robot_points.shape[0]}; use run_rollouts")
    return _rollout_loop(env, policy, obs, [goal], task=task, cfg=cfg, seeds=[int(seed)],
                         scene_configs=[scene_config], configs=[config or {}], callback=callback)[0]


def run_rollouts(env, policy, goals, *, task=None, cfg: RolloutConfig | None = None, seeds=None,
                 scene_config: dict | None = None, configs: list[dict] | None = None, callback=None) -> list[RolloutRecord]:
    """E closed-loop episodes at once on a batched env (``num_envs == E == len(goals)``): one record each.

    The policy acts for all E environments together (one batched prediction per replan). Each
    environment stops on its own (patience / budget), then settles (rope-hang) and is measured; finished
    environments hold still with the gripper open (their frames are no longer recorded) until all are done.
    seeds: list of E ints for ``env.reset`` (default 0..E-1); scene_config: one dict for ``env.reset`` (per-env
    arrays such as ``particles`` (E, N_s, 3) / ``q`` (E, dof) allowed); configs: per-env provenance dicts.
    """
    E = len(goals)
    seeds = list(range(E)) if seeds is None else [int(x) for x in seeds]
    if len(seeds) != E:
        raise ValueError(f"run_rollouts: {len(seeds)} seeds for {E} goals")
    obs = env.reset(seeds, scene_config) if scene_config is not None else env.reset(seeds)
    if obs.robot_points.shape[0] != E:
        raise ValueError(f"run_rollouts: env has {obs.robot_points.shape[0]} environments, got {E} goals")
    return _rollout_loop(env, policy, obs, goals, task=task, cfg=cfg, seeds=seeds, scene_configs=[None] * E,
                         configs=configs or [{} for _ in range(E)], callback=callback)


def _per_env(items, e: int):
    """Environment e's entry of a per-env list of lists (or the list itself when flat)."""
    items = list(items or [])
    if items and isinstance(items[0], (list, tuple)):
        return list(items[e])
    return items


def _rollout_loop(env, policy, obs, goals, *, task, cfg, seeds, scene_configs, configs, callback) -> list[RolloutRecord]:
    from defwam.sim.types import Action

    from .tasks import find_peg, get_task, goal_distance, rope_hang_success, validate_goal

    cfg = cfg or RolloutConfig()
    task = get_task(task or _env_task(env)) if not hasattr(task, "distance") else task
    t_start = time.perf_counter()
    E = obs.robot_points.shape[0]
    goals = [validate_goal(g, task, obs.scene_points.shape[1]) for g in goals]
    if len({g.shape for g in goals}) != 1:
        raise ValueError(f"batched goals must have one shape, got {sorted({g.shape for g in goals})}")
    policy.reset(obs, np.stack(goals) if E > 1 else goals[0])
    max_steps = int(cfg.max_steps or task.max_steps)
    settle = task.settle_steps if cfg.settle_steps is None else int(cfg.settle_steps)
    if not task.release_at_end and cfg.settle_steps is None:
        settle = 0
    is_gripper = bool(getattr(env, "is_gripper", obs.joints.shape[1] == 8))
    keys = ("robot_points", "scene_points", "visible", "joints", "grasp_state", "held")
    frames = [{k: [] for k in keys} for _ in range(E)]

    def push(o, e):
        f = frames[e]
        f["robot_points"].append(np.asarray(o.robot_points[e], np.float32))
        f["scene_points"].append(np.asarray(o.scene_points[e], np.float32))
        f["visible"].append(np.asarray(o.visible[e], bool))
        f["joints"].append(np.asarray(o.joints[e], np.float32))
        f["grasp_state"].append(bool(np.asarray(o.grasp)[e]))
        f["held"].append(np.asarray(o.held[e], bool))

    dists, best = [], []
    for e in range(E):
        push(obs, e)
        d0 = goal_distance(task, obs.scene_points[e], goals[e])
        dists.append([d0])
        best.append(d0)
    act_q = [[] for _ in range(E)]
    act_g = [[] for _ in range(E)]
    settling = [[] for _ in range(E)]
    pred_index = [[] for _ in range(E)]
    plan_step = [[] for _ in range(E)]
    preds: list[list[dict]] = [[] for _ in range(E)]
    pred_t: list[list[int]] = [[] for _ in range(E)]
    since_best = [0] * E
    stop_reason = ["max_steps"] * E
    phase = ["policy"] * E
    settle_left = [settle] * E
    policy_steps = [0] * E
    final_obs = [None] * E
    policy_s = env_s = 0.0
    n_policy_calls = 0
    step = 0
    while any(p != "done" for p in phase):
        active = [e for e in range(E) if phase[e] != "done"]
        info: dict = {}
        if any(p == "policy" for p in phase):
            t0 = time.perf_counter()
            action, info = policy.act(obs)
            policy_s += time.perf_counter() - t0
            n_policy_calls += 1
            q = np.array(action.joint_targets, np.float32, copy=True)
            g = np.array(action.grasp, bool, copy=True)
        else:
            q = np.array(obs.joints, np.float32, copy=True)
            g = np.zeros(E, bool)
        hold = [e for e in range(E) if phase[e] != "policy"]
        if hold:
            q[hold] = _open_finger(obs.joints[hold], is_gripper)
            g[hold] = False
        a = Action(joint_targets=q, grasp=g)
        t1 = time.perf_counter()
        obs = env.step(a)
        env_s += time.perf_counter() - t1
        for e in active:
            push(obs, e)
            act_q[e].append(q[e].copy())
            act_g[e].append(bool(g[e]))
            d = goal_distance(task, obs.scene_points[e], goals[e])
            dists[e].append(d)
            if phase[e] == "policy":
                if info.get("replanned") and "plan" in info:
                    preds[e].append(_plan_slice(info["plan"], e))
                    pred_t[e].append(policy_steps[e])
                settling[e].append(False)
                pred_index[e].append(len(preds[e]) - 1 if preds[e] else -1)
                plan_step[e].append(int(info.get("plan_step", -1)))
                policy_steps[e] += 1
                if d < best[e] - cfg.min_improvement:
                    best[e], since_best[e] = d, 0
                else:
                    since_best[e] += 1
                stop = False
                if cfg.patience and since_best[e] >= cfg.patience:
                    stop_reason[e], stop = "patience", True
                elif policy_steps[e] >= max_steps:
                    stop = True
                if stop:
                    phase[e] = "settle" if settle > 0 else "done"
            else:  # settling
                settling[e].append(True)
                pred_index[e].append(-1)
                plan_step[e].append(-1)
                settle_left[e] -= 1
                if settle_left[e] <= 0:
                    phase[e] = "done"
            if phase[e] == "done":
                final_obs[e] = obs[e].copy()
        if callback is not None:
            callback(step, obs, info)
        step += 1

    total_s = time.perf_counter() - t_start
    records = []
    gm = getattr(policy, "goal_model", None)
    all_obstacles = getattr(env, "obstacles", None)
    for e in range(E):
        fo = final_obs[e]
        fr = frames[e]
        arrays: dict[str, np.ndarray] = {k: (np.stack(v) if k != "grasp_state" else np.asarray(v, bool)) for k, v in fr.items()}
        arrays["obstacle_points"] = np.asarray(env_obstacle_points(fo), np.float32)
        arrays["goal"] = goals[e]
        arrays["goal_model"] = np.asarray(gm[e] if gm is not None else goals[e], np.float32)
        arrays["goal_distance"] = np.asarray(dists[e], np.float32)
        dof = arrays["joints"].shape[1]
        arrays["action_joints"] = np.asarray(act_q[e], np.float32).reshape(-1, dof)
        arrays["action_grasp"] = np.asarray(act_g[e], bool)
        arrays["settling"] = np.asarray(settling[e], bool)
        arrays["pred_index"] = np.asarray(pred_index[e], np.int64)
        arrays["plan_step"] = np.asarray(plan_step[e], np.int64)
        arrays.update(_stack_predictions(preds[e], pred_t[e], cfg.record_imagined))
        success = success_details = None
        if task.name == "rope-hang":
            try:
                peg = find_peg(_per_env(all_obstacles, e))
                success, success_details = rope_hang_success(fo.scene_points[0], peg, float(env.cfg.rope.radius), held=fo.held[0])
            except (ValueError, AttributeError) as exc:
                success_details = {"error": str(exc)}
        fm = final_metrics(task, fo.scene_points[0], goals[e], seed=seeds[e])
        timings = {
            "total_s": total_s,
            "policy_s": policy_s,
            "env_s": env_s,
            "num_envs": E,
            "policy_step_ms": 1e3 * policy_s / max(n_policy_calls, 1),
            "predict_ms": 1e3 * float(np.median(arrays["predict_s"])) if preds[e] else float("nan"),
            "ik_ms": 1e3 * float(np.median(arrays["ik_s"])) if preds[e] else float("nan"),
        }
        d = dists[e]
        summary = {
            "task": task.name,
            "seed": int(seeds[e]),
            "steps": policy_steps[e],
            "settle_steps": settle,
            "stop_reason": stop_reason[e],
            "initial_distance": float(d[0]),
            "final_distance": float(d[-1]),
            "best_distance": float(min(d)),
            "final_metrics": fm,
            "success": success,
            "success_details": success_details,
            "num_predictions": len(preds[e]),
            "fallbacks": int(arrays["steer_fallback"].sum()) if "steer_fallback" in arrays else 0,
            "timings": timings,
        }
        rec_cfg = {
            "task": task.name,
            "seed": int(seeds[e]),
            "scene_config": scene_configs[e],
            "rollout": cfg.to_dict(),
            "policy": policy.cfg.to_dict() if hasattr(getattr(policy, "cfg", None), "to_dict") else {},
            "env": env.cfg.to_dict() if hasattr(getattr(env, "cfg", None), "to_dict") else {},
            "obstacles": [o if isinstance(o, dict) else o.to_dict() for o in _per_env(all_obstacles, e)],
        }
        try:
            from defwam import code_version

            rec_cfg["code_version"] = code_version()
        except Exception:  # pragma: no cover - provenance only
            pass
        rec_cfg.update(configs[e] or {})
        records.append(RolloutRecord(config=rec_cfg, summary=summary, arrays=arrays))
    return records


def _plan_slice(plan: dict, e: int) -> dict:
    """Environment e's part of a policy plan dict (arrays keep a leading axis of 1)."""
    out = {}
    for k, v in plan.items():
        if k == "steering":
            out[k] = [v[e]]
        elif isinstance(v, np.ndarray):
            out[k] = v[e:e + 1]
        else:
            out[k] = v
    return out


def env_obstacle_points(obs) -> np.ndarray:
    """(N_o, 3) obstacle points of environment 0 (zeros((0, 3)) when none)."""
    o = getattr(obs, "obstacle_points", None)
    if o is None:
        return np.zeros((0, 3), np.float32)
    o = np.asarray(o)
    return o[0] if o.ndim == 3 else o.reshape(-1, 3)


def _stack_predictions(preds: list[dict], pred_t: list[int], record_imagined: bool) -> dict[str, np.ndarray]:
    """Stack per-replan plan dicts (env 0) into the record's ``pred_*`` / ``steer_*`` arrays."""
    out: dict[str, np.ndarray] = {"pred_t": np.asarray(pred_t, np.int64)}
    if not preds:
        return out
    take = lambda k: np.stack([p[k][0] for p in preds])  # noqa: E731
    out["pred_robot"] = take("pred_robot").astype(np.float32)
    out["pred_scene"] = take("pred_scene").astype(np.float32)
    out["scene_index"] = take("scene_index").astype(np.int64)
    out["pred_grasp"] = take("grasp").astype(bool)
    out["pred_width"] = take("width").astype(np.float32)
    out["ik_q"] = take("q").astype(np.float32)
    out["ik_error"] = take("ik_error").astype(np.float32)
    out["predict_s"] = np.asarray([p["predict_s"] for p in preds], np.float32)
    out["ik_s"] = np.asarray([p["ik_s"] for p in preds], np.float32)
    if "steering" in preds[0]:
        st = [p["steering"][0] for p in preds]
        out["steer_deltas"] = np.stack([s["deltas"] for s in st]).astype(np.float32)
        out["steer_chosen"] = np.asarray([s["chosen"] for s in st], np.int64)
        out["steer_fallback"] = np.asarray([s["fallback"] for s in st], bool)
        out["steer_collision_count"] = np.stack([s["collision_count"] for s in st]).astype(np.int64)
        if record_imagined:
            out["imagined_robot"] = np.stack([s["imagined_robot"] for s in st]).astype(np.float32)
            out["imagined_scene"] = np.stack([s["imagined_scene"] for s in st]).astype(np.float32)
            out["robot_collision"] = np.stack([s["robot_collision"] for s in st]).astype(bool)
            out["scene_collision"] = np.stack([s["scene_collision"] for s in st]).astype(bool)
    return out
