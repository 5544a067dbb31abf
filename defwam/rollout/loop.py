"""The closed loop: ``run_rollout`` / ``run_rollouts`` drive a policy in a simulator env and record each episode.

The policy acts for all E environments of the env together (one ``policy.act`` per env step). Each
environment's episode accumulates in its own :class:`EnvBuffer` (frames, actions, goal distances, plans),
which also decides when that environment stops: when its goal distance has not improved for
``RolloutConfig.patience`` steps or its step budget ran out; then, for tasks with ``release_at_end``
(rope-hang), it opens the gripper and holds the arm for ``settle_steps`` while the rope settles. Finished
environments hold still with the gripper open (their frames are no longer recorded) until all are done. The
final full state is measured (:func:`final_metrics`, the task's success check: rope-hang's hang) and every buffer becomes a
:class:`~defwam.rollout.record.RolloutRecord`.

The loop starts from an observation: by default it resets the env with ``seed`` / ``scene_config``; a caller
that has already started the env (an exact held-out start, :mod:`defwam.rollout.trial`) passes that
observation as ``start`` and the env is not reset.

Resumable (:mod:`defwam.rollout.resume`): with ``checkpointer=`` the loop hands its state (the buffers so far,
the env's and the policy's state, step and clocks) to the checkpointer every few steps; ``resume=`` such a
state continues from its step after the usual reset (same seed / scene / goal) instead of from step 0.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field, fields

import numpy as np

from defwam import code_version
from defwam.config import Config
from defwam.metrics import shape_metrics
from defwam.sim.types import Action
from defwam.tasks import get_task

from .record import RolloutRecord
from .resume import NotResumable

__all__ = ["RolloutConfig", "EnvBuffer", "run_rollout", "run_rollouts", "final_metrics", "env_obstacle_points",
           "loop_state_of"]

FRAME_KEYS = ("robot_points", "scene_points", "visible", "joints", "grasp_state", "held")


@dataclass
class RolloutConfig(Config):
    """How a closed-loop rollout runs and ends.

    max_steps: env step budget for the policy (None = the task's default, ``Task.max_steps``).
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


@dataclass
class EnvBuffer:
    """One environment's episode while the loop runs: what it saw, did and planned, and where it stands.

    goal: (N_g, 3) float32 validated goal; seed: its env seed (provenance, EMD subsampling);
    settle_left: settle steps still to run once the policy stops.
    phase: "policy" (the policy acts), "settle" (gripper open, arm held) or "done" (``final`` holds the last
    observation, leading axis 1). Per frame (T+1): ``frames[k]`` for :data:`FRAME_KEYS`, ``distances``;
    per step (T): ``action_joints``, ``action_grasp``, ``settling``, ``pred_index``, ``plan_step``;
    per replan (P): ``preds`` (the plan, this environment's slice), ``pred_t`` (policy step it was made at).
    """

    goal: np.ndarray
    seed: int
    settle_left: int
    frames: dict[str, list] = field(default_factory=lambda: {k: [] for k in FRAME_KEYS})
    distances: list[float] = field(default_factory=list)
    best: float = float("inf")
    since_best: int = 0
    action_joints: list[np.ndarray] = field(default_factory=list)
    action_grasp: list[bool] = field(default_factory=list)
    settling: list[bool] = field(default_factory=list)
    pred_index: list[int] = field(default_factory=list)
    plan_step: list[int] = field(default_factory=list)
    preds: list[dict] = field(default_factory=list)
    pred_t: list[int] = field(default_factory=list)
    policy_steps: int = 0
    phase: str = "policy"
    stop_reason: str = "max_steps"
    final: object = None

    @property
    def acting(self) -> bool:
        return self.phase == "policy"

    @property
    def done(self) -> bool:
        return self.phase == "done"

    def start(self, obs, e: int, distance: float) -> None:
        """Book the start frame: environment ``e`` of ``obs``, its goal distance (metres)."""
        self._frame(obs, e, distance)
        self.best = distance

    def _frame(self, obs, e: int, distance: float) -> None:
        f = self.frames
        f["robot_points"].append(np.asarray(obs.robot_points[e], np.float32))
        f["scene_points"].append(np.asarray(obs.scene_points[e], np.float32))
        f["visible"].append(np.asarray(obs.visible[e], bool))
        f["joints"].append(np.asarray(obs.joints[e], np.float32))
        f["grasp_state"].append(bool(np.asarray(obs.grasp)[e]))
        f["held"].append(np.asarray(obs.held[e], bool))
        self.distances.append(distance)

    def step(self, obs, e: int, q: np.ndarray, grasp: bool, distance: float, info: dict, cfg: RolloutConfig,
             max_steps: int) -> None:
        """Book one env step: the action sent (joint targets ``q`` (dof,), ``grasp``), the frame it led to (``obs``,
        environment ``e``) with its goal distance, the policy's ``info`` (plan on replans); then advance the phase."""
        self._frame(obs, e, distance)
        self.action_joints.append(np.array(q, np.float32, copy=True))
        self.action_grasp.append(bool(grasp))
        if self.phase == "policy":
            if info.get("replanned") and "plan" in info:
                self.preds.append(_plan_slice(info["plan"], e))
                self.pred_t.append(self.policy_steps)
            self.settling.append(False)
            self.pred_index.append(len(self.preds) - 1 if self.preds else -1)
            self.plan_step.append(int(info.get("plan_step", -1)))
            self.policy_steps += 1
            if distance < self.best - cfg.min_improvement:
                self.best, self.since_best = distance, 0
            else:
                self.since_best += 1
            if cfg.patience and self.since_best >= cfg.patience:
                self.stop_reason = "patience"
                self.phase = "settle" if self.settle_left > 0 else "done"
            elif self.policy_steps >= max_steps:
                self.phase = "settle" if self.settle_left > 0 else "done"
        else:  # settling
            self.settling.append(True)
            self.pred_index.append(-1)
            self.plan_step.append(-1)
            self.settle_left -= 1
            if self.settle_left <= 0:
                self.phase = "done"
        if self.done:
            self.final = obs[e].copy()

    def arrays(self, goal_model: np.ndarray, record_imagined: bool) -> dict[str, np.ndarray]:
        """The record's arrays (layout: :mod:`defwam.rollout.record`) of the finished episode."""
        a: dict[str, np.ndarray] = {k: (np.stack(v) if k != "grasp_state" else np.asarray(v, bool))
                                    for k, v in self.frames.items()}
        a["obstacle_points"] = np.asarray(env_obstacle_points(self.final), np.float32)
        a["goal"] = self.goal
        a["goal_model"] = np.asarray(goal_model, np.float32)
        a["goal_distance"] = np.asarray(self.distances, np.float32)
        a["action_joints"] = np.asarray(self.action_joints, np.float32).reshape(-1, a["joints"].shape[1])
        a["action_grasp"] = np.asarray(self.action_grasp, bool)
        a["settling"] = np.asarray(self.settling, bool)
        a["pred_index"] = np.asarray(self.pred_index, np.int64)
        a["plan_step"] = np.asarray(self.plan_step, np.int64)
        a.update(_stack_predictions(self.preds, self.pred_t, record_imagined))
        return a


def final_metrics(task, scene_points: np.ndarray, goal: np.ndarray, seed: int = 0) -> dict[str, float]:
    """Every shape metric of the final full state against the goal (see ``defwam.metrics``)."""
    t = get_task(task)
    return shape_metrics(scene_points, goal, correspondence=t.correspondence, seed=seed)


def run_rollout(env, policy, goal, *, task=None, cfg: RolloutConfig | None = None, seed: int = 0,
                scene_config: dict | None = None, config: dict | None = None, callback=None,
                start=None, checkpointer=None, resume: dict | None = None) -> RolloutRecord:
    """Run one closed-loop episode on environment ``env`` (``num_envs == 1``) and record it.

    env: a ``defwam.sim`` Env; policy: any :class:`~defwam.policy.policy.Policy`; goal: (N_g, 3) metres
    (validated against the env); task: Task or name (default: the env's task); seed / scene_config:
    passed to ``env.reset`` (and recorded); config: extra provenance merged into ``record.config``; callback:
    called as ``callback(step, observation, info)`` after every env step (progress bars, live views);
    start: an observation of the already started env (then it is not reset; seed / scene_config are only
    recorded). checkpointer: a :class:`~defwam.rollout.resume.Checkpointer` (save the loop state every few
    steps); resume: a loop state it saved, to continue from (the env is reset as usual first).

    Ends when the goal distance stopped improving (``cfg.patience``) or the budget ran out; then, for
    tasks with ``release_at_end``, opens the gripper and holds the arm for ``settle_steps`` env steps.
    """
    obs = start if start is not None else _reset(env, seed, scene_config)
    if obs.robot_points.shape[0] != 1:
        raise ValueError(f"run_rollout drives one environment, got {obs.robot_points.shape[0]}; use run_rollouts")
    return _run(env, policy, obs, [goal], task=task, cfg=cfg, seeds=[int(seed)], scene_configs=[scene_config],
                configs=[config or {}], callback=callback, checkpointer=checkpointer, resume=resume)[0]


def run_rollouts(env, policy, goals, *, task=None, cfg: RolloutConfig | None = None, seeds=None,
                 scene_config: dict | None = None, configs: list[dict] | None = None, callback=None,
                 start=None, checkpointer=None, resume: dict | None = None) -> list[RolloutRecord]:
    """E closed-loop episodes at once on a batched env (``num_envs == E == len(goals)``): one record each.

    The policy acts for all E environments together (one batched prediction per replan); each environment
    stops and settles on its own. seeds: list of E ints for ``env.reset`` (default 0..E-1); scene_config: one
    dict for ``env.reset`` (per-env arrays such as ``particles`` (E, N_s, 3) / ``q`` (E, dof) allowed);
    configs: per-env provenance dicts; start: an observation of the already started env (not reset then);
    checkpointer / resume: as for :func:`run_rollout`.
    """
    E = len(goals)
    seeds = list(range(E)) if seeds is None else [int(x) for x in seeds]
    if len(seeds) != E:
        raise ValueError(f"run_rollouts: {len(seeds)} seeds for {E} goals")
    obs = start if start is not None else _reset(env, seeds, scene_config)
    if obs.robot_points.shape[0] != E:
        raise ValueError(f"run_rollouts: env has {obs.robot_points.shape[0]} environments, got {E} goals")
    return _run(env, policy, obs, goals, task=task, cfg=cfg, seeds=seeds, scene_configs=[None] * E,
                configs=configs or [{} for _ in range(E)], callback=callback, checkpointer=checkpointer, resume=resume)


def _reset(env, seed, scene_config):
    return env.reset(seed, scene_config) if scene_config is not None else env.reset(seed)


def _run(env, policy, obs, goals, *, task, cfg, seeds, scene_configs, configs, callback, checkpointer=None,
         resume=None) -> list[RolloutRecord]:
    """The loop proper, from the start observation ``obs`` (E environments) to one record per environment."""
    cfg = cfg or RolloutConfig()
    task = get_task(task or _env_task(env))
    t_start = time.perf_counter()
    E = obs.robot_points.shape[0]
    goals = [task.validate_goal(g, obs.scene_points.shape[1]) for g in goals]
    if len({g.shape for g in goals}) != 1:
        raise ValueError(f"batched goals must have one shape, got {sorted({g.shape for g in goals})}")
    policy.reset(obs, np.stack(goals) if E > 1 else goals[0])
    max_steps = int(cfg.max_steps or task.max_steps)
    settle = task.settle_steps if cfg.settle_steps is None else int(cfg.settle_steps)
    if not task.release_at_end and cfg.settle_steps is None:
        settle = 0
    is_gripper = bool(getattr(env, "is_gripper", obs.joints.shape[1] == 8))
    policy_s = env_s = 0.0
    n_policy_calls = 0
    step = 0
    ident = {"task": task.name, "num_envs": E, "seeds": [int(s) for s in seeds], "max_steps": max_steps,
             "settle": settle, "patience": int(cfg.patience), "min_improvement": float(cfg.min_improvement),
             "goals": [hashlib.sha1(np.ascontiguousarray(g, np.float32).tobytes()).hexdigest() for g in goals]}
    if resume is not None:
        bufs, obs, clocks = _restore(resume, ident, env, policy)
        step, policy_s, env_s, n_policy_calls = clocks["step"], clocks["policy_s"], clocks["env_s"], clocks["n_policy_calls"]
        t_start -= clocks["elapsed_s"]
    else:
        bufs = [EnvBuffer(goal=goals[e], seed=seeds[e], settle_left=settle) for e in range(E)]
        for e, b in enumerate(bufs):
            b.start(obs, e, task.goal_distance(obs.scene_points[e], b.goal))
    if checkpointer is not None:
        checkpointer.start(step)
    while not all(b.done for b in bufs):
        active = [e for e, b in enumerate(bufs) if not b.done]
        info: dict = {}
        if any(b.acting for b in bufs):
            t0 = time.perf_counter()
            action, info = policy.act(obs)
            policy_s += time.perf_counter() - t0
            n_policy_calls += 1
            q = np.array(action.joint_targets, np.float32, copy=True)
            g = np.array(action.grasp, bool, copy=True)
        else:
            q = np.array(obs.joints, np.float32, copy=True)
            g = np.zeros(E, bool)
        hold = [e for e, b in enumerate(bufs) if not b.acting]
        if hold:
            q[hold] = _open_finger(obs.joints[hold], is_gripper)
            g[hold] = False
        t1 = time.perf_counter()
        obs = env.step(Action(joint_targets=q, grasp=g))
        env_s += time.perf_counter() - t1
        for e in active:
            bufs[e].step(obs, e, q[e], g[e], task.goal_distance(obs.scene_points[e], bufs[e].goal), info, cfg, max_steps)
        if callback is not None:
            callback(step, obs, info)
        step += 1
        if checkpointer is not None and not all(b.done for b in bufs):
            clocks = {"step": step, "policy_s": policy_s, "env_s": env_s, "n_policy_calls": n_policy_calls,
                      "elapsed_s": time.perf_counter() - t_start}
            checkpointer.after_step(step, lambda: loop_state_of(ident, clocks, bufs, env, policy))

    clock = {"total_s": time.perf_counter() - t_start, "policy_s": policy_s, "env_s": env_s, "num_envs": E,
             "policy_step_ms": 1e3 * policy_s / max(n_policy_calls, 1)}
    gm = getattr(policy, "goal_model", None)
    obstacles = getattr(env, "obstacles", None)
    return [_record(b, env, policy, task, cfg, settle, clock, gm[e] if gm is not None else b.goal,
                    _per_env(obstacles, e), scene_configs[e], configs[e]) for e, b in enumerate(bufs)]


def loop_state_of(ident: dict, clocks: dict, bufs: list[EnvBuffer], env, policy) -> dict:
    """The loop's state (see :mod:`defwam.rollout.resume`): which rollout it is (``ident``), step and clocks,
    the buffers so far, the env's and the policy's state. NotResumable when env or policy cannot give theirs."""
    for what, obj in (("env", env), ("policy", policy)):
        if not callable(getattr(obj, "loop_state", None)) or not callable(getattr(obj, "load_loop_state", None)):
            raise NotResumable(f"the {what} ({type(obj).__name__}) has no loop_state(): its rollouts cannot be resumed")
    return {"ident": ident, "clocks": dict(clocks),
            "bufs": [{f.name: getattr(b, f.name) for f in fields(b)} for b in bufs],
            "env": env.loop_state(), "policy": policy.loop_state()}


def _restore(state: dict, ident: dict, env, policy):
    """(buffers, observation, clocks) of the saved loop ``state`` after restoring env and policy into it;
    NotResumable when it is the state of another rollout or cannot be restored."""
    if not isinstance(state, dict) or state.get("ident") != ident:
        got = state.get("ident") if isinstance(state, dict) else None
        diff = sorted(k for k in ident if not isinstance(got, dict) or got.get(k) != ident[k])
        raise NotResumable(f"the loop state is of another rollout (differs in {diff})")
    for what, obj in (("env", env), ("policy", policy)):
        if not callable(getattr(obj, "load_loop_state", None)):
            raise NotResumable(f"the {what} ({type(obj).__name__}) cannot load a loop state")
    try:
        clocks = state["clocks"]
        clocks = {"step": int(clocks["step"]), "policy_s": float(clocks["policy_s"]), "env_s": float(clocks["env_s"]),
                  "n_policy_calls": int(clocks["n_policy_calls"]), "elapsed_s": float(clocks["elapsed_s"])}
        names = {f.name for f in fields(EnvBuffer)}
        bufs = []
        for d in state["bufs"]:
            if set(d) != names:
                raise NotResumable(f"loop state: buffer fields {sorted(set(d) ^ names)} differ")
            bufs.append(EnvBuffer(**d))
        if len(bufs) != ident["num_envs"]:
            raise NotResumable("loop state: wrong number of buffers")
        env.load_loop_state(state["env"])
        policy.load_loop_state(state["policy"])
    except NotResumable:
        raise
    except (KeyError, TypeError, ValueError, AttributeError, RuntimeError) as exc:
        raise NotResumable(f"loop state cannot be restored: {type(exc).__name__}: {exc}"[:300]) from None
    return bufs, env.observe(), clocks


def _record(b: EnvBuffer, env, policy, task, cfg: RolloutConfig, settle: int, clock: dict, goal_model,
            obstacles: list, scene_config, config) -> RolloutRecord:
    """The finished buffer ``b`` as a record: arrays, summary (final metrics, task success, timings), config."""
    arrays = b.arrays(goal_model, cfg.record_imagined)
    fo = b.final
    success = success_details = None
    if task.has_success:
        try:
            success, success_details = task.success(fo.scene_points[0], obstacles, env.cfg, held=fo.held[0])
        except (ValueError, AttributeError) as exc:
            success_details = {"error": str(exc)}
    fm = final_metrics(task, fo.scene_points[0], b.goal, seed=b.seed)
    timings = {
        **clock,
        "predict_ms": 1e3 * float(np.median(arrays["predict_s"])) if b.preds else float("nan"),
        "ik_ms": 1e3 * float(np.median(arrays["ik_s"])) if b.preds else float("nan"),
    }
    d = b.distances
    summary = {
        "task": task.name,
        "seed": int(b.seed),
        "steps": b.policy_steps,
        "settle_steps": settle,
        "stop_reason": b.stop_reason,
        "initial_distance": float(d[0]),
        "final_distance": float(d[-1]),
        "best_distance": float(min(d)),
        "final_metrics": fm,
        "success": success,
        "success_details": success_details,
        "num_predictions": len(b.preds),
        "fallbacks": int(arrays["steer_fallback"].sum()) if "steer_fallback" in arrays else 0,
        "timings": timings,
    }
    rec_cfg = {
        "task": task.name,
        "seed": int(b.seed),
        "scene_config": scene_config,
        "rollout": cfg.to_dict(),
        "policy": policy.cfg.to_dict() if hasattr(getattr(policy, "cfg", None), "to_dict") else {},
        "env": env.cfg.to_dict() if hasattr(getattr(env, "cfg", None), "to_dict") else {},
        "obstacles": [o if isinstance(o, dict) else o.to_dict() for o in obstacles],
    }
    try:
        rec_cfg["code_version"] = code_version()
    except Exception:  # pragma: no cover - provenance only
        pass
    rec_cfg.update(config or {})
    return RolloutRecord(config=rec_cfg, summary=summary, arrays=arrays)


def _env_task(env) -> str:
    cfg = getattr(env, "cfg", None) or getattr(env, "config", None)
    return str(getattr(cfg, "task", ""))


def _open_finger(robot_dof_q: np.ndarray, is_gripper: bool, finger_open: float = 0.04) -> np.ndarray:
    q = np.array(robot_dof_q, dtype=np.float32, copy=True)
    if is_gripper:
        q[:, -1] = finger_open
    return q


def _per_env(items, e: int):
    """Environment e's entry of a per-env list of lists (or the list itself when flat)."""
    items = list(items or [])
    if items and isinstance(items[0], (list, tuple)):
        return list(items[e])
    return items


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
