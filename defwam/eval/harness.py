"""Seeded closed-loop evaluation on held-out start/goal pairs (``defwam eval``).

Protocol. The evaluation tasks are the validation-split episodes of a play dataset
(``defwam.data.goals_from_dataset``, same split rule and seed as training, so no goal was seen in
training): each gives a start (the env seed / scene config the episode was reset with, plus its first
recorded frame's joints and particles) and a goal (its final scene state, hindsight relabelling). Trial i
uses held-out pair ``i mod P``; when N > P the pairs repeat with a different policy seed (steering offsets,
point subsampling), as the paper's Table II (10 starts x 3 trials). Each trial: reset the env to the start
(:func:`prepare_start`), run :func:`defwam.policy.rollout.run_rollout`, measure the final full state.

Outputs in ``out``: ``trials.csv`` (one row per trial, metres / fractions), ``results.md`` (mean +- std,
granular metrics also x1e2 as the paper's Table I, success rate), ``summary.json``, ``box_l2.png``
(Fig. 3-style: per-particle L2 at the start ("Init L2") and at the end) or ``box_chamfer.png``
(granular), ``filmstrip.png`` (top-down views of the first few trials), and ``records/trial_XXX/``
(each trial's :class:`~defwam.policy.rollout.RolloutRecord`, imagined futures stored as float16).
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from defwam.config import Config

__all__ = ["EvalConfig", "TrialSpec", "trial_specs", "hung_goal_specs", "select_specs", "prepare_start", "prepare_starts", "run_eval", "summarize", "results_markdown",
           "COLUMNS"]

COLUMNS = ["trial", "episode_id", "env_seed", "policy_seed", "init_l2", "final_l2", "init_chamfer", "chamfer",
           "chamfer_sum", "emd", "hausdorff", "hausdorff_sum", "iou", "success", "steps", "stop_reason",
           "fallbacks", "start_mismatch", "policy_step_ms", "wall_s"]


@dataclass
class EvalConfig(Config):
    """Settings of one evaluation run.

    task: "rope" | "rope-hang" | "granular".
    trials: N, number of closed-loop trials (>= 1).
    seed: base policy seed; trial i uses seed + i.
    data: play dataset root whose validation split supplies the held-out start/goal pairs.
    val_fraction, split_seed: the dataset split (must equal the training run's; None = read from the
        checkpoint info, else 0.1 / 0).
    pairs: use only the first ``pairs`` held-out pairs (None = all); e.g. 10 pairs x 3 trials as Table II.
    hung_goals_only: rope-hang: keep only pairs whose goal is itself a hung rope (passes
        ``rope_hang_success`` on the episode's stand); None = True for rope-hang, ignored otherwise.
    batch: E, trials run together on one batched env (one batched prediction per replan for all E;
        each trial stops on its own). Trials of one batch share the policy seed ``seed + first trial``.
    filmstrip_trials: trials drawn in ``filmstrip.png``.
    save_records: write every trial's rollout record under ``records/``.
    emd_points: EMD subsample size; voxel_size: IoU voxel edge (metres).
    """

    task: str = "rope"
    trials: int = 30
    seed: int = 0
    data: str | None = None
    val_fraction: float | None = None
    split_seed: int | None = None
    pairs: int | None = None
    hung_goals_only: bool | None = None
    batch: int = 1
    filmstrip_trials: int = 4
    save_records: bool = True
    emd_points: int = 1024
    voxel_size: float = 0.01

    def __post_init__(self):
        from defwam.policy.tasks import TASKS

        if self.task not in TASKS:
            raise ValueError(f"EvalConfig.task must be one of {sorted(TASKS)}, got {self.task!r}")
        if int(self.trials) != self.trials or self.trials < 1:
            raise ValueError(f"EvalConfig.trials must be an integer >= 1, got {self.trials}")
        if self.val_fraction is not None and not 0 < self.val_fraction < 1:
            raise ValueError(f"EvalConfig.val_fraction must be in (0, 1), got {self.val_fraction}")
        if self.pairs is not None and (int(self.pairs) != self.pairs or self.pairs < 1):
            raise ValueError(f"EvalConfig.pairs must be None or an integer >= 1, got {self.pairs}")
        if int(self.batch) != self.batch or not 1 <= self.batch <= 1024:
            raise ValueError(f"EvalConfig.batch must be an integer in [1, 1024], got {self.batch}")
        if self.filmstrip_trials < 0:
            raise ValueError(f"EvalConfig.filmstrip_trials must be >= 0, got {self.filmstrip_trials}")
        if self.emd_points < 1:
            raise ValueError(f"EvalConfig.emd_points must be >= 1, got {self.emd_points}")
        if not self.voxel_size > 0:
            raise ValueError(f"EvalConfig.voxel_size must be > 0, got {self.voxel_size}")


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
    from defwam.data import goals_from_dataset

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


def hung_goal_specs(env, specs: list[TrialSpec]) -> list[TrialSpec]:
    """The rope-hang pairs whose goal rope hangs on the episode's own peg (the stand is rebuilt from the
    episode seed by ``env.reset``); goals that merely lie near the stand are dropped."""
    from defwam.policy.tasks import find_peg, rope_hang_success

    keep = []
    for s in specs:
        env.reset(int(s.env_seed), s.scene_config)
        ok, _ = rope_hang_success(s.goal, find_peg(env.obstacles), float(env.cfg.rope.radius))
        if ok:
            keep.append(s)
    return keep


def select_specs(env, specs: list[TrialSpec], cfg: "EvalConfig") -> list[TrialSpec]:
    """Apply ``cfg.hung_goals_only`` (rope-hang) and ``cfg.pairs`` to the held-out pairs."""
    hung = cfg.hung_goals_only if cfg.hung_goals_only is not None else cfg.task == "rope-hang"
    if hung and cfg.task == "rope-hang":
        n = len(specs)
        specs = hung_goal_specs(env, specs)
        if not specs:
            raise ValueError(f"none of the {n} held-out rope-hang goals is a hung rope; pass hung_goals_only=False")
    if cfg.pairs is not None:
        specs = specs[: cfg.pairs]
    return specs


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
    from defwam.sim.types import Action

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


class _StartedEnv:
    """Wraps an env whose first ``reset`` returns a prepared observation (so run_rollout can reset it)."""

    def __init__(self, env, obs):
        self._env, self._obs = env, obs

    def reset(self, *a, **k):
        return self._obs

    def __getattr__(self, name):
        return getattr(self._env, name)


def _row(trial: int, spec: TrialSpec, policy_seed: int, rec, mismatch: float, wall: float) -> dict:
    s = rec.summary
    fm = s["final_metrics"]
    from defwam.eval.metrics import chamfer, per_particle_l2

    start = rec["scene_points"][0]
    goal = rec["goal"]
    l2_ok = start.shape == goal.shape
    return {
        "trial": trial,
        "episode_id": spec.episode_id,
        "env_seed": spec.env_seed,
        "policy_seed": policy_seed,
        "init_l2": per_particle_l2(start, goal) if l2_ok else float("nan"),
        "final_l2": fm.get("l2", float("nan")),
        "init_chamfer": chamfer(start, goal),
        "chamfer": fm["chamfer"],
        "chamfer_sum": fm["chamfer_sum"],
        "emd": fm["emd"],
        "hausdorff": fm["hausdorff"],
        "hausdorff_sum": fm["hausdorff_sum"],
        "iou": fm["iou"],
        "success": "" if s.get("success") is None else int(bool(s["success"])),
        "steps": s["steps"],
        "stop_reason": s["stop_reason"],
        "fallbacks": s.get("fallbacks", 0),
        "start_mismatch": mismatch,
        "policy_step_ms": s["timings"]["policy_step_ms"],
        "wall_s": wall,
    }


def summarize(rows: list[dict], task: str) -> dict:
    """Aggregate per-trial rows: mean / std / median of every numeric column, success rate (rope-hang)."""
    out: dict = {"task": task, "trials": len(rows)}
    for col in ("init_l2", "final_l2", "init_chamfer", "chamfer", "chamfer_sum", "emd", "hausdorff", "hausdorff_sum",
                "iou", "steps", "fallbacks", "policy_step_ms", "start_mismatch"):
        v = np.array([float(r[col]) for r in rows if r.get(col, "") != ""], dtype=float)
        v = v[np.isfinite(v)]
        if v.size:
            out[col] = {"mean": float(v.mean()), "std": float(v.std(ddof=0)), "median": float(np.median(v)), "n": int(v.size)}
    succ = [int(r["success"]) for r in rows if r.get("success", "") != ""]
    if succ:
        out["success_rate"] = float(np.mean(succ))
        out["successes"] = int(np.sum(succ))
    return out


def results_markdown(summary: dict, title: str = "") -> str:
    """The results table (markdown): metres for rope, x1e2 and % for granular (paper's Table I units)."""
    task = summary["task"]
    lines = [f"## {title or 'DefWAM evaluation'}", "", f"task `{task}`, {summary['trials']} trials", ""]

    def ms(col, scale=1.0, digits=4):
        d = summary.get(col)
        if not d:
            return "n/a"
        return f"{d['mean'] * scale:.{digits}f} ± {d['std'] * scale:.{digits}f}"

    if task in ("rope", "rope-hang"):
        lines += ["| metric | mean ± std | median |", "|---|---|---|"]
        for col, name in (("init_l2", "Init L2 (m)"), ("final_l2", "final per-particle L2 (m)"),
                          ("chamfer", "Chamfer, mean conv. (m)"), ("emd", "EMD (m)"), ("hausdorff", "Hausdorff (m)")):
            med = summary.get(col, {}).get("median")
            lines.append(f"| {name} | {ms(col)} | {'n/a' if med is None else f'{med:.4f}'} |")
    else:
        lines += ["| CD (x1e2, mean conv.) | CD (x1e2, sum conv.) | EMD (x1e2) | HD (x1e2, max) | HD (x1e2, sum) | IoU (%) |",
                  "|---|---|---|---|---|---|",
                  f"| {ms('chamfer', 100, 2)} | {ms('chamfer_sum', 100, 2)} | {ms('emd', 100, 2)} | {ms('hausdorff', 100, 2)} "
                  f"| {ms('hausdorff_sum', 100, 2)} | {ms('iou', 100, 2)} |",
                  "", f"initial Chamfer (mean conv., x1e2): {ms('init_chamfer', 100, 2)}"]
    if "success_rate" in summary:
        lines += ["", f"**success rate: {100 * summary['success_rate']:.1f}%** ({summary['successes']}/{summary['trials']})"]
    lines += ["", f"steps per trial: {ms('steps', 1, 1)}; policy time per env step: {ms('policy_step_ms', 1, 1)} ms"]
    if summary.get("fallbacks", {}).get("mean"):
        lines.append(f"steering fallbacks per trial: {ms('fallbacks', 1, 2)}")
    return "\n".join(lines) + "\n"


def run_eval(cfg: EvalConfig, specs: list[TrialSpec], make_env: Callable[[int], object],
             make_policy: Callable[[int], object], out: str | Path, rollout_cfg=None, progress: bool = True,
             config: dict | None = None) -> dict:
    """Run ``cfg.trials`` trials and write the outputs (module docstring) into ``out``; returns the summary.

    make_env(num_envs): a ``defwam.sim`` Env with ``num_envs`` = ``cfg.batch`` environments (created once,
    reset per trial / batch); make_policy(seed): a seeded policy; specs: held-out start/goal pairs.
    """
    from tqdm import tqdm

    from defwam.policy.rollout import RolloutConfig, run_rollout, run_rollouts

    from . import plots

    if not specs:
        raise ValueError("no held-out start/goal pairs to evaluate")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rollout_cfg = rollout_cfg or RolloutConfig()
    E = int(cfg.batch)
    env = make_env(E)
    n_all = len(specs)
    specs = select_specs(env, specs, cfg)
    rows, film = [], []
    bar = tqdm(total=cfg.trials, desc=f"eval {cfg.task}", disable=not progress, unit="trial")

    def trial_config(i, spec, pseed):
        return {"eval": cfg.to_dict(), "trial": i, "episode_id": spec.episode_id, "policy_seed": pseed,
                "scene_config": spec.scene_config, **(config or {})}

    def finish(i, spec, pseed, rec, mismatch, wall):
        row = _row(i, spec, pseed, rec, mismatch, wall)
        rows.append(row)
        if cfg.save_records:
            rec.save(out / "records" / f"trial_{i:03d}", imagined_float16=True)
        if len(film) < cfg.filmstrip_trials:
            film.append(rec)
        if cfg.task in ("rope", "rope-hang"):
            bar.set_postfix(l2=f"{row['final_l2']:.3f}", init=f"{row['init_l2']:.3f}")
        else:
            bar.set_postfix(cd=f"{row['chamfer']:.4f}")
        bar.update(1)

    for c0 in range(0, cfg.trials, E):
        idx = list(range(c0, min(c0 + E, cfg.trials)))
        chunk = [specs[i % len(specs)] for i in idx]
        pseed = cfg.seed + c0
        t0 = time.perf_counter()
        if E == 1:
            spec = chunk[0]
            obs, mismatch = prepare_start(env, spec)
            rec = run_rollout(_StartedEnv(env, obs), make_policy(pseed), spec.goal, task=cfg.task, cfg=rollout_cfg,
                              seed=spec.env_seed, scene_config=spec.scene_config, config=trial_config(c0, spec, pseed))
            finish(c0, spec, pseed, rec, mismatch, time.perf_counter() - t0)
            continue
        padded = chunk + [chunk[-1]] * (E - len(chunk))          # the padding's results are discarded
        obs, mism = prepare_starts(env, padded)
        recs = run_rollouts(_StartedEnv(env, obs), make_policy(pseed), [s.goal for s in padded], task=cfg.task,
                            cfg=rollout_cfg, seeds=[s.env_seed for s in padded], scene_config={},
                            configs=[trial_config(c0 + j, s, pseed) for j, s in enumerate(padded)])
        wall = time.perf_counter() - t0
        for j, i in enumerate(idx):
            finish(i, chunk[j], pseed, recs[j], float(mism[j]), wall)
    bar.close()

    import io

    from defwam.io import atomic_write_json, atomic_write_text

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS)
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    atomic_write_text(out / "trials.csv", buf.getvalue())
    summary = summarize(rows, cfg.task)
    summary["config"] = {"eval": cfg.to_dict(), "rollout": rollout_cfg.to_dict(), **(config or {})}
    summary["held_out_pairs"] = len(specs)
    summary["held_out_pairs_available"] = n_all
    if cfg.task in ("rope", "rope-hang"):
        plots.box_plot({"Init L2": [r["init_l2"] for r in rows], "DefWAM": [r["final_l2"] for r in rows]},
                       out / "box_l2.png", title=f"{cfg.task}: per-particle L2, {len(rows)} trials")
    else:
        plots.box_plot({"Init CD": [r["init_chamfer"] for r in rows], "DefWAM": [r["chamfer"] for r in rows]},
                       out / "box_chamfer.png", ylabel="Chamfer distance to goal (m, mean conv.)",
                       title=f"granular: Chamfer, {len(rows)} trials")
    if film:
        plots.filmstrip(film, out / "filmstrip.png", labels=[f"trial {i}" for i in range(len(film))])
    md = results_markdown(summary, title=f"DefWAM on {cfg.task}")
    atomic_write_text(out / "results.md", md)
    atomic_write_json(out / "summary.json", summary, sort_keys=True, strict=True)
    return summary
