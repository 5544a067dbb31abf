"""One trial: a held-out start/goal pair (``TrialSpec``), the env started exactly at it, the loop run from there.

A trial spec comes from a play dataset's validation split (:func:`trial_specs`: the episode's env seed and
scene config, its first recorded frame's joints and particles, and its final scene state as the goal,
hindsight relabelling). :func:`prepare_start` / :func:`prepare_starts` reset an env to such starts;
:func:`run_trial` / :func:`run_trials` hand the started env to :func:`~defwam.rollout.loop.run_rollout` /
:func:`~defwam.rollout.loop.run_rollouts`. ``defwam rollout --data`` runs one trial; ``defwam eval``
(:mod:`defwam.eval.harness`) runs N of them and measures them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from defwam.data import goals_from_dataset
from defwam.sim.types import Action

from .loop import run_rollout, run_rollouts

__all__ = ["TrialSpec", "trial_specs", "prepare_start", "prepare_starts", "run_trial", "run_trials"]


@dataclass
class TrialSpec:
    """One held-out start/goal pair. goal: (N_g, 3) metres; start_joints (dof,) / start_scene (N_s, 3) or None."""

    episode_id: int
    env_seed: int
    scene_config: dict | None
    goal: np.ndarray
    start_joints: np.ndarray | None = None
    start_scene: np.ndarray | None = None


def trial_specs(data: str | Path, val_fraction: float = 0.1, split_seed: int = 0, task: str | None = None) -> list[TrialSpec]:
    """The validation episodes of a play dataset as :class:`TrialSpec` s (raises if none / wrong task)."""
    root = Path(data)
    if not root.exists():
        raise FileNotFoundError(f"dataset not found: {root}")
    specs = goals_from_dataset(root, split="val", val_fraction=val_fraction, split_seed=split_seed)
    if not specs:
        raise ValueError(f"{root}: the validation split has no episodes")
    if task is not None and specs[0].task and specs[0].task != task:
        raise ValueError(f"{root} holds {specs[0].task!r} episodes, not {task!r}")
    return [TrialSpec(episode_id=s.episode_id, env_seed=int(s.seed), scene_config=s.scene_config,
                      goal=np.asarray(s.goal_points, np.float32), start_joints=np.asarray(s.start_joints, np.float32),
                      start_scene=np.asarray(s.start_scene_points, np.float32)) for s in specs]


def prepare_start(env, spec: TrialSpec, max_steps: int = 40):
    """Reset ``env`` to the episode's start; returns ``(observation, scene mismatch in metres)``.

    The play data's recorded frame 0 comes after an unrecorded prelude that moved the robot from home to a
    random start pose, so ``reset(seed)`` alone does not reproduce it. The env is reset with the episode's
    seed (which also rebuilds the same rope-hang stand) and ``scene_config`` extended by the recorded start
    particles (``"particles"``) and joints (``"q"``), which ``Env.reset`` places exactly (velocities zero;
    granular sand then settles for ``granular.settle_frames``). Envs without those keys (a ValueError on
    them) are reset plainly and the arm is driven to the start joints for up to ``max_steps`` steps. The
    mismatch is the mean per-particle distance between the resulting and the recorded start scene.
    """
    sc = dict(spec.scene_config or {})
    exact = dict(sc)
    if spec.start_scene is not None:
        exact["particles"] = np.asarray(spec.start_scene, np.float64)
    if spec.start_joints is not None:
        exact["q"] = np.asarray(spec.start_joints, np.float64)
    try:
        obs = env.reset(int(spec.env_seed), exact)
    except ValueError:
        obs = env.reset(int(spec.env_seed), sc or None)
        if spec.start_joints is not None:
            target = np.asarray(spec.start_joints, np.float32)[None]
            for _ in range(max_steps):
                if np.abs(obs.joints - target).max() < 1e-3:
                    break
                obs = env.step(Action(joint_targets=target, grasp=np.zeros(1, bool)))
    mismatch = 0.0
    if spec.start_scene is not None and spec.start_scene.shape == obs.scene_points[0].shape:
        mismatch = float(np.linalg.norm(obs.scene_points[0] - spec.start_scene, axis=1).mean())
    return obs, mismatch


def prepare_starts(env, specs: list[TrialSpec]):
    """Batched :func:`prepare_start` for an env with ``num_envs == len(specs)``: one reset with per-env
    seeds, start particles (E, N_s, 3) and joints (E, dof). Returns ``(observation, mismatches (E,))``.
    The specs' other scene_config keys must agree (they are shared by the batched reset)."""
    shared = [{k: v for k, v in (s.scene_config or {}).items() if k not in ("particles", "q")} for s in specs]
    if any(json.dumps(d, sort_keys=True, default=str) != json.dumps(shared[0], sort_keys=True, default=str) for d in shared):
        raise ValueError("batched starts need identical scene_config keys other than particles / q; use batch=1")
    sc = dict(shared[0])
    if all(s.start_scene is not None for s in specs):
        sc["particles"] = np.stack([np.asarray(s.start_scene, np.float64) for s in specs])
    if all(s.start_joints is not None for s in specs):
        sc["q"] = np.stack([np.asarray(s.start_joints, np.float64) for s in specs])
    obs = env.reset([int(s.env_seed) for s in specs], sc)
    mism = np.zeros(len(specs))
    for e, s in enumerate(specs):
        if s.start_scene is not None and s.start_scene.shape == obs.scene_points[e].shape:
            mism[e] = float(np.linalg.norm(obs.scene_points[e] - s.start_scene, axis=1).mean())
    return obs, mism


def run_trial(env, policy, spec: TrialSpec, *, task=None, cfg=None, config: dict | None = None, callback=None):
    """Start ``env`` (one environment) at ``spec`` and run the closed loop to its goal.

    Returns ``(RolloutRecord, start mismatch in metres)``; the record's config has the spec's env seed and
    scene config plus ``config``; task / cfg / callback as :func:`~defwam.rollout.loop.run_rollout`.
    """
    obs, mismatch = prepare_start(env, spec)
    rec = run_rollout(env, policy, spec.goal, task=task, cfg=cfg, seed=spec.env_seed, scene_config=spec.scene_config,
                      config=config, callback=callback, start=obs)
    return rec, mismatch


def run_trials(env, policy, specs: list[TrialSpec], *, task=None, cfg=None, configs: list[dict] | None = None,
               callback=None):
    """:func:`run_trial` for E specs at once on a batched env (``num_envs == len(specs)``, one prediction per
    replan for all). Returns ``(records, start mismatches (E,))``."""
    obs, mism = prepare_starts(env, specs)
    recs = run_rollouts(env, policy, [s.goal for s in specs], task=task, cfg=cfg, seeds=[s.env_seed for s in specs],
                        configs=configs, callback=callback, start=obs)
    return recs, mism
