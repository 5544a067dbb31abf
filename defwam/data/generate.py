"""Episode generation: E batched environments driven by scripted play programs, hindsight relabelling,
atomic zarr writes, resumable multi-process runs.

One episode = a random robot start configuration (IK from the home pose to a random TCP pose above the
workspace, passed to the Env as ``scene_config={"q": ...}``) -> ``reset(seed, scene_config)`` (the seed
randomizes the rope shape / sand pile / stand placement) -> ``steps`` recorded control steps of play
(T = steps + 1 frames). The episode's final scene points are its goal (stored as ``goal``). The stored
``seed`` and ``scene_config`` reproduce the start exactly (``goals_from_dataset`` hands them to evaluation).

Seeds: episode ``i`` of a run with base seed ``S`` resets its environment with
``env_seed(S, i) = SeedSequence([S, i]).generate_state(1)[0]`` and drives its play program with
``default_rng([S, i, 1])``, so an episode's content does not depend on the worker, the batch it ran in
or the order of episodes (resuming regenerates exactly the missing ones).
"""

from __future__ import annotations

import os
import signal
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from defwam import code_version
from defwam.config import Config
from defwam.data import storage
from defwam.data.play_common import PlayPolicyConfig, ScriptedPlayPolicy, solve_tcp_q
from defwam.sim import Action
from defwam.sim.config import EnvConfig
from defwam.tasks import get_task
from defwam.tasks.play import PHASE_NAMES, PHASES


@dataclass
class DatagenConfig(Config):
    """Settings of one ``defwam datagen`` run (saved in ``meta.json``).

    Attributes:
        task: a registered task name (``defwam.tasks.task_names()``).
        episodes: total number of episodes in the dataset (ids 0 .. episodes-1).
        out: dataset directory.
        seed: base seed (see the module docstring for per-episode seeds).
        workers: processes (spawn), each generating a disjoint set of episode ids.
        device: "cpu" or "cuda[:i]" for the simulator and IK.
        steps: recorded control steps per episode (T = steps + 1 frames), 10 Hz.
        batch: E, environments stepped together per process.
        partial: record partial (camera-visible) observations: per-frame ``visible`` masks.
        random_start: start each episode from a random robot configuration (else the home pose).
        hang_share: share of rope-hang episodes running the peg program (the rest play freely near the peg).
        threads: torch threads per process.
        env_overrides: extra keyword arguments for ``defwam.tasks.make_env`` (EnvConfig fields).
        policy: overrides of the task's play-program config (RopePlayConfig / GranularPlayConfig fields).
        action_noise: corrective-data noise: std (m) of the AR(1) offset on executed TCP targets
            (``PlayPolicyConfig.tcp_noise``; 0 = none).
        action_noise_corr: its AR(1) coefficient per step.
        noise_seed_offset: added to the noise stream's seed (0 = the default stream). The play programs draw
            their choices from another stream, so datasets that differ only in this offset are noisy variants
            of the same episodes (DART-style recoveries around one plan).
    """

    task: str = "rope"
    episodes: int = 10
    out: str = "data/rope"
    seed: int = 0
    workers: int = 1
    device: str = "cpu"
    steps: int = 100
    batch: int = 1
    partial: bool = False
    random_start: bool = True
    hang_share: float = 0.7
    threads: int = 1
    env_overrides: dict = field(default_factory=dict)
    policy: dict = field(default_factory=dict)
    action_noise: float = 0.0
    action_noise_corr: float = 0.8
    noise_seed_offset: int = 0

    def __post_init__(self) -> None:
        task = get_task(self.task)
        if not isinstance(self.episodes, int) or not 1 <= self.episodes <= 1_000_000:
            raise ValueError(f"episodes must be an int in [1, 1000000], got {self.episodes!r}")
        if not isinstance(self.workers, int) or not 1 <= self.workers <= 256:
            raise ValueError(f"workers must be an int in [1, 256], got {self.workers!r}")
        if not isinstance(self.device, str) or not (self.device == "cpu" or self.device.startswith("cuda")):
            raise ValueError(f"device must be 'cpu' or 'cuda[:i]', got {self.device!r}")
        if not isinstance(self.steps, int) or not 10 <= self.steps <= 10_000:
            raise ValueError(f"steps must be an int in [10, 10000], got {self.steps!r}")
        if not isinstance(self.batch, int) or not 1 <= self.batch <= 4096:
            raise ValueError(f"batch must be an int in [1, 4096], got {self.batch!r}")
        if not 0.0 <= float(self.hang_share) <= 1.0:
            raise ValueError(f"hang_share must be in [0, 1], got {self.hang_share!r}")
        if not isinstance(self.threads, int) or self.threads < 1:
            raise ValueError(f"threads must be an int >= 1, got {self.threads!r}")
        if not (0.0 <= float(self.action_noise) <= 0.05):
            raise ValueError(f"action_noise must be in [0, 0.05] m, got {self.action_noise!r}")
        if not (0.0 <= float(self.action_noise_corr) < 1.0):
            raise ValueError(f"action_noise_corr must be in [0, 1), got {self.action_noise_corr!r}")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an int >= 0, got {self.seed!r}")
        clash = {"task", "num_envs", "device", "partial"} & set(self.env_overrides)
        if clash:
            raise ValueError(f"env_overrides must not set {sorted(clash)} (use the DatagenConfig fields), got {self.env_overrides!r}")
        try:
            task.play_config(self.policy)
        except TypeError as exc:
            raise ValueError(f"policy={self.policy!r}: {exc}") from None


#: Fields that must match between a dataset's meta.json and a run that resumes it.
RESUME_KEYS = ("task", "seed", "steps", "partial", "random_start", "hang_share", "env_overrides", "policy")


def env_seed(base_seed: int, episode_id: int) -> int:
    """The environment seed of an episode (a 31-bit int)."""
    return int(np.random.SeedSequence([int(base_seed), int(episode_id)]).generate_state(1)[0] & 0x7FFFFFFF)


def policy_rng(base_seed: int, episode_id: int) -> np.random.Generator:
    return np.random.default_rng([int(base_seed), int(episode_id), 1])


# ---------------------------------------------------------------------------------------------- helpers
def tcp_pos_yaw(robot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """TCP positions (E, 3) and yaw (E,) (angle of the tool x axis about world z) from joints (E, dof)."""
    import torch

    T = robot.tcp_pose(torch.as_tensor(np.asarray(q, dtype=np.float32), device=robot.device)).detach().cpu().numpy()
    return T[:, :3, 3].astype(np.float64), np.arctan2(T[:, 1, 0], T[:, 0, 0]).astype(np.float64)


def _env_obstacles(env, E: int) -> Callable[[int], list]:
    obs = getattr(env, "obstacles", None)

    def get(e: int) -> list:
        if obs is None:
            return []
        o = obs() if callable(obs) else obs
        if isinstance(o, (list, tuple)) and len(o) == E and all(isinstance(x, (list, tuple)) for x in o):
            return list(o[e])
        return list(o) if isinstance(o, (list, tuple)) else []

    return get


def random_start_q(robot, task, rngs: list[np.random.Generator]) -> np.ndarray:
    """Random start joint configurations (E, dof): IK from the home pose to a random TCP pose (top-down,
    random yaw) inside the task's ``start_region`` (clear of the rope / sand / stand)."""
    task = get_task(task)
    E = len(rngs)
    pos = np.zeros((E, 3))
    yaw = np.zeros(E)
    (x0, x1), (y0, y1), (z0, z1) = task.start_region
    for e, rng in enumerate(rngs):
        pos[e] = (rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(z0, z1))
        yaw[e] = rng.uniform(-1.2, 1.2)
    home = np.repeat(robot.home_q.detach().cpu().numpy()[None].astype(np.float32), E, 0)
    opening = np.full(E, 0.04, np.float32) if task.is_gripper else None
    return solve_tcp_q(robot, pos, yaw, home, opening)


class _Recorder:
    def __init__(self):
        self.frames: dict[str, list] = {k: [] for k in ("joints", "grasp", "robot_points", "scene_points", "visible", "held", "obstacle_points")}
        self.actions: dict[str, list] = {k: [] for k in ("action_joints", "action_grasp", "phase")}

    def frame(self, obs) -> None:
        for k in self.frames:
            self.frames[k].append(np.array(getattr(obs, k), copy=True))

    def action(self, q, g, ph) -> None:
        self.actions["action_joints"].append(np.array(q, copy=True))
        self.actions["action_grasp"].append(np.array(g, copy=True))
        self.actions["phase"].append(np.array(ph, copy=True))

    def stacked(self) -> dict[str, np.ndarray]:
        out = {k: np.stack(v, axis=1) for k, v in self.frames.items()}  # (E, T, ...)
        out.update({k: np.stack(v, axis=1) for k, v in self.actions.items()})  # (E, T-1, ...)
        return out


def run_batch(env, robot, cfg: DatagenConfig, episode_ids: list[int]) -> list[storage.EpisodeData | None]:
    """Generate the episodes ``episode_ids`` (len == env's E) together; returns one EpisodeData per id, or
    None where the simulation produced non-finite values."""
    E = len(episode_ids)
    seeds = [env_seed(cfg.seed, i) for i in episode_ids]
    rngs = [policy_rng(cfg.seed, i) for i in episode_ids]
    scene_config = None
    if cfg.random_start:
        q0 = random_start_q(robot, cfg.task, rngs)
        scene_config = {"q": q0.astype(np.float64)}
    obs = env.reset(seeds, scene_config)
    task = get_task(cfg.task)
    gripper = task.is_gripper
    obstacles_fn = _env_obstacles(env, E)
    # play (a task may draw its program from the episode's rng: rope-hang's peg share)
    plays = [task.play_program(rngs[e], cfg, env) for e in range(E)]
    hang_flags, programs = [p.hang for p in plays], [p.name for p in plays]
    factories = [p.make for p in plays]
    pos, yaw = tcp_pos_yaw(robot, obs.joints)
    policy = ScriptedPlayPolicy(robot, factories, rngs, obs, pos, yaw, gripper, cfg=PlayPolicyConfig(wind_down=min(10, cfg.steps // 5),
                                tcp_noise=float(cfg.action_noise), tcp_noise_corr=float(cfg.action_noise_corr),
                                noise_seed=int(seeds[0]) + int(cfg.noise_seed_offset)),
                                obstacles_fn=obstacles_fn, total_steps=cfg.steps)
    rec = _Recorder()
    rec.frame(obs)
    ok = np.ones(E, dtype=bool)
    for _ in range(cfg.steps):
        q, g, ph = policy.act(obs)
        rec.action(q, g, ph)
        obs = env.step(Action(q, g))
        rec.frame(obs)
        ok &= np.isfinite(obs.scene_points).reshape(E, -1).all(axis=1)
        ok &= np.isfinite(obs.joints).all(axis=1)
        if not ok.any():
            break
    if not ok.any():
        return [None] * E
    arr = rec.stacked()
    out: list[storage.EpisodeData | None] = []
    for e, i in enumerate(episode_ids):
        if not ok[e]:
            out.append(None)
            continue
        obst = arr["obstacle_points"][e]
        if obst.shape[1] == 0 or np.array_equal(obst.min(axis=0), obst.max(axis=0)):
            obst = obst[0]  # static: once per episode
        ph = arr["phase"][e]
        counts = {PHASE_NAMES[int(k)]: int(c) for k, c in zip(*np.unique(ph, return_counts=True))}
        attrs = {
            "task": cfg.task,
            "seed": seeds[e],
            "base_seed": cfg.seed,
            "scene_config": {"q": [float(v) for v in scene_config["q"][e]]} if scene_config else None,
            "program": programs[e],
            "scene_info": _jsonable(getattr(env, "scene_info", [{}] * E)[e]),
            "hang_program": bool(hang_flags[e]),
            "steps": cfg.steps,
            "partial": cfg.partial,
            "phase_counts": counts,
            "phase_names": {str(v): k for k, v in PHASES.items()},
            "control_hz": 10.0,
        }
        out.append(storage.EpisodeData(
            joints=arr["joints"][e], grasp=arr["grasp"][e], action_joints=arr["action_joints"][e],
            action_grasp=arr["action_grasp"][e], robot_points=arr["robot_points"][e],
            scene_points=arr["scene_points"][e], visible=arr["visible"][e], obstacle_points=obst,
            held=arr["held"][e], phase=ph, attrs=attrs,
        ))
    return out


def _jsonable(d) -> dict:
    import json

    try:
        return json.loads(json.dumps(d, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
    except Exception:
        return {}


def make_env_and_robot(cfg: DatagenConfig, num_envs: int):
    """The batched Env for ``cfg`` and a RobotModel matching it (the env's own when it exposes one)."""
    task = get_task(cfg.task)
    env = task.make_env(num_envs=num_envs, device=cfg.device, partial=cfg.partial, **cfg.env_overrides)
    robot = getattr(env, "robot", None)
    if robot is None or not hasattr(robot, "solve_tcp"):
        from defwam.robot.model import RobotConfig, RobotModel  # lazy: torch + pytorch-kinematics; `defwam datagen --help` imports this module

        robot = RobotModel(RobotConfig(kind=task.robot_kind), device=cfg.device)
    return env, robot


def generate_ids(cfg: DatagenConfig, ids: list[int], on_episode: Callable[[int, bool, dict], None] | None = None) -> dict[str, int]:
    """Generate and write the episodes ``ids`` in batches of ``cfg.batch`` (skipping finished ones).
    ``on_episode(id, ok, attrs)`` is called after each. Returns {"written", "failed", "skipped"}."""
    import torch

    torch.set_num_threads(cfg.threads)
    root = Path(cfg.out)
    done = set(storage.list_episodes(root))
    todo = [i for i in ids if i not in done]
    counts = {"written": 0, "failed": 0, "skipped": len(ids) - len(todo)}
    if not todo:
        return counts
    E = min(cfg.batch, len(todo))
    env, robot = make_env_and_robot(cfg, E)
    for k in range(0, len(todo), E):
        chunk = todo[k:k + E]
        real = len(chunk)
        chunk = chunk + [chunk[-1]] * (E - real)  # pad the last batch (padding results are discarded)
        eps = run_batch(env, robot, cfg, chunk)
        for i, ep in zip(chunk[:real], eps[:real]):
            if ep is None:
                counts["failed"] += 1
                if on_episode:
                    on_episode(i, False, {})
                continue
            storage.write_episode(root, i, ep)
            counts["written"] += 1
            if on_episode:
                on_episode(i, True, {"grasp": int(storage.count_grasp_events(ep.grasp)[0])})
    return counts


def _die_with_parent() -> None:
    """Linux: ask the kernel to SIGTERM this worker when its parent dies (a killed or timed-out
    ``defwam datagen`` must not leave workers running)."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG = 1
    except Exception:
        pass


def _worker(cfg_dict: dict, ids: list[int], queue) -> None:
    _die_with_parent()
    try:
        cfg = DatagenConfig.from_dict(cfg_dict)
        generate_ids(cfg, ids, lambda i, ok, a: queue.put(("episode", i, ok)))
        queue.put(("finished", os.getpid(), None))
    except BaseException:  # report to the parent, then die
        queue.put(("error", os.getpid(), traceback.format_exc()))
        raise


def _check_resume(meta: dict, cfg: DatagenConfig) -> None:
    old = meta.get("datagen")
    if not old:
        return
    diff = {k: (old.get(k), getattr(cfg, k)) for k in RESUME_KEYS if old.get(k) != getattr(cfg, k)}
    if diff:
        raise ValueError(f"{cfg.out} holds a dataset generated with different settings {diff} (stored, requested); "
                         "use a new --out directory or the same settings to resume")


def _env_config(cfg: DatagenConfig):
    return EnvConfig(task=cfg.task, num_envs=1, device=cfg.device, partial=cfg.partial, **cfg.env_overrides)


def _env_config_dict(cfg: DatagenConfig) -> dict | None:
    try:
        return _env_config(cfg).to_dict()
    except Exception as exc:  # the config is informational; never block generation on it
        return {"error": repr(exc)}


def _play_config_dict(cfg: DatagenConfig) -> dict | None:
    """The play-program config in effect (defaults + ``cfg.policy``), so a dataset says how it was played even
    after a default changes (e.g. RopePlayConfig.final_approach, 2026-12-21)."""
    try:
        return get_task(cfg.task).play_config(cfg.policy, env_config=_env_config(cfg)).to_dict()
    except Exception as exc:  # informational, like env_config
        return {"error": repr(exc)}


def write_run_meta(cfg: DatagenConfig, extra: dict | None = None) -> dict:
    """Create / update ``meta.json`` with the run settings and the current counts."""
    root = Path(cfg.out)
    meta = storage.read_meta(root)
    now = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    meta.setdefault("created", now)
    meta.update({
        "format_version": storage.FORMAT_VERSION,
        "task": cfg.task,
        "datagen": cfg.to_dict(),
        "env_config": _env_config_dict(cfg),
        "play_config": _play_config_dict(cfg),
        "episodes_requested": max(int(meta.get("episodes_requested", 0)), cfg.episodes),
        "steps": cfg.steps,
        "horizon": cfg.steps,
        "frames_per_episode": cfg.steps + 1,
        "control_hz": 10.0,
        "seed_rule": "env seed of episode i = SeedSequence([seed, i]).generate_state(1)[0] & 0x7FFFFFFF; "
                     "policy rng = numpy.random.default_rng([seed, i, 1])",
        "goal": "hindsight: final frame scene_points (array 'goal')",
        "code_version": code_version(),
        "counts": storage.summarize(root),
        "episode_seeds": {str(i): env_seed(cfg.seed, i) for i in storage.list_episodes(root)},
    })
    if extra:
        meta.setdefault("runs", []).append({"at": now, **extra})
    storage.write_meta(root, meta)
    return meta


def generate(cfg: DatagenConfig, progress: bool = True) -> dict[str, Any]:
    """Generate the whole dataset (resumable): returns {"written", "failed", "skipped", "seconds", "counts"}."""
    root = storage.ensure_root(cfg.out)
    _check_resume(storage.read_meta(root), cfg)
    write_run_meta(cfg)
    done = set(storage.list_episodes(root))
    todo = [i for i in range(cfg.episodes) if i not in done]
    t0 = time.perf_counter()
    totals = {"written": 0, "failed": 0, "skipped": cfg.episodes - len(todo)}
    failed_ids: list[int] = []
    procs: list = []
    old_term = None
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.episodes, initial=totals["skipped"], desc=f"datagen {cfg.task}", unit="ep", file=sys.stderr)
    try:
        if todo and cfg.workers == 1:
            def cb(i, ok, a):
                if not ok:
                    failed_ids.append(i)
                if bar:
                    bar.update(1)

            c = generate_ids(cfg, todo, cb)
            totals["written"] += c["written"]
            totals["failed"] += c["failed"]
        elif todo:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")
            q = ctx.Queue()
            W = min(cfg.workers, len(todo))

            def _term(signum, frame):  # SIGTERM (e.g. `timeout`): stop the workers too, then exit
                raise KeyboardInterrupt

            import threading

            if threading.current_thread() is threading.main_thread():
                old_term = signal.signal(signal.SIGTERM, _term)
            for w in range(W):
                p = ctx.Process(target=_worker, args=(cfg.to_dict(), todo[w::W], q), daemon=True)
                p.start()
                procs.append(p)
            finished, errors = 0, []
            while finished + len(errors) < W:
                try:
                    kind, a, b = q.get(timeout=5.0)
                except Exception:
                    if all(not p.is_alive() for p in procs) and q.empty():
                        break
                    continue
                if kind == "episode":
                    if b:
                        totals["written"] += 1
                    else:
                        totals["failed"] += 1
                        failed_ids.append(a)
                    if bar:
                        bar.update(1)
                elif kind == "finished":
                    finished += 1
                else:
                    errors.append(b)
            for p in procs:
                p.join(timeout=30)
            if errors:
                raise RuntimeError("datagen worker failed:\n" + errors[0])
            dead = [p.exitcode for p in procs if p.exitcode not in (0, None)]
            if dead:
                raise RuntimeError(f"datagen workers exited with codes {dead}")
    finally:
        if bar:
            bar.close()
        for p in procs:
            if p.is_alive():
                p.terminate()
                p.join(timeout=10)
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    secs = time.perf_counter() - t0
    meta = write_run_meta(cfg, {"written": totals["written"], "failed": totals["failed"], "failed_ids": failed_ids[:100], "seconds": round(secs, 2)})
    return {**totals, "seconds": secs, "counts": meta["counts"]}
