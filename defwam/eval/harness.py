"""Seeded closed-loop evaluation on held-out start/goal pairs (``defwam eval``).

Protocol. The evaluation tasks are the validation-split episodes of a play dataset
(:func:`defwam.rollout.trial_specs`, same split rule and seed as training, so no goal was seen in
training): each gives a start (the env seed / scene config the episode was reset with, plus its first
recorded frame's joints and particles) and a goal (its final scene state, hindsight relabelling). Trial i
uses held-out pair ``i mod P``; when N > P the pairs repeat with a different policy seed (steering offsets,
point subsampling), as the paper's Table II (10 starts x 3 trials). The harness is the env runner: it builds
the env once and runs the trials on it, ``cfg.batch`` at a time (:func:`defwam.rollout.run_trial` /
``run_trials``: reset the env exactly to the start, run the closed loop from there, measure the final full
state); then it aggregates and writes the outputs.

Outputs in ``out``: ``trials.csv`` (one row per trial, metres / fractions), ``results.md`` (mean +- std,
granular metrics also x1e2 as the paper's Table I, success rate), ``summary.json``, ``box_l2.png``
(Fig. 3-style: per-particle L2 at the start ("Init L2") and at the end) or ``box_chamfer.png``
(granular), ``filmstrip.png`` (top-down views of the first few trials), and ``records/trial_XXX/``
(each trial's :class:`~defwam.rollout.RolloutRecord`, imagined futures stored as float16).
"""

from __future__ import annotations

import csv
import io
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from defwam.config import Config
from defwam.io import atomic_write_json, atomic_write_text
from defwam.metrics import chamfer, per_particle_l2
from defwam.rollout import RolloutConfig
from defwam.rollout.trial import TrialSpec, prepare_start, prepare_starts, run_trial, run_trials, trial_specs  # noqa: F401 (public here too)
from defwam.tasks import get_task, task_names

from . import plots

__all__ = ["EvalConfig", "TrialSpec", "trial_specs", "hung_goal_specs", "select_specs", "prepare_start", "prepare_starts", "run_eval", "summarize", "results_markdown",
           "COLUMNS"]

COLUMNS = ["trial", "episode_id", "env_seed", "policy_seed", "init_l2", "final_l2", "init_chamfer", "chamfer",
           "chamfer_sum", "emd", "hausdorff", "hausdorff_sum", "iou", "success", "steps", "stop_reason",
           "fallbacks", "start_mismatch", "policy_step_ms", "wall_s"]


@dataclass
class EvalConfig(Config):
    """Settings of one evaluation run.

    task: a task name (``defwam.tasks.task_names()``).
    trials: N, number of closed-loop trials (>= 1).
    seed: base policy seed; trial i uses seed + i.
    data: play dataset root whose validation split supplies the held-out start/goal pairs.
    val_fraction, split_seed: the dataset split (must equal the training run's; None = read from the
        checkpoint info, else 0.1 / 0).
    pairs: use only the first ``pairs`` held-out pairs (None = all); e.g. 10 pairs x 3 trials as Table II.
    hung_goals_only: tasks with a success check (rope-hang): keep only pairs whose goal itself succeeds
        (``Task.success``: a hung rope on the episode's stand); None = True for such tasks, ignored otherwise.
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
        try:
            get_task(self.task)
        except ValueError:
            raise ValueError(f"EvalConfig.task must be one of {task_names()}, got {self.task!r}") from None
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


def hung_goal_specs(env, specs: list[TrialSpec]) -> list[TrialSpec]:
    """The pairs whose goal itself passes the task's success check on the episode's own scene (rope-hang: the
    goal rope hangs on the episode's peg; the stand is rebuilt from the episode seed by ``env.reset``);
    goals that merely lie near the stand are dropped."""
    task = get_task(env.cfg.task)
    keep = []
    for s in specs:
        env.reset(int(s.env_seed), s.scene_config)
        ok, _ = task.success(s.goal, env.obstacles[0], env.cfg)
        if ok:
            keep.append(s)
    return keep


def select_specs(env, specs: list[TrialSpec], cfg: "EvalConfig") -> list[TrialSpec]:
    """Apply ``cfg.hung_goals_only`` (tasks with a success check: rope-hang) and ``cfg.pairs`` to the pairs."""
    task = get_task(cfg.task)
    hung = cfg.hung_goals_only if cfg.hung_goals_only is not None else task.has_success
    if hung and task.has_success:
        n = len(specs)
        specs = hung_goal_specs(env, specs)
        if not specs:
            raise ValueError(f"none of the {n} held-out {task.name} goals succeeds itself (a hung rope); pass hung_goals_only=False")
    if cfg.pairs is not None:
        specs = specs[: cfg.pairs]
    return specs


def _row(trial: int, spec: TrialSpec, policy_seed: int, rec, mismatch: float, wall: float) -> dict:
    s = rec.summary
    fm = s["final_metrics"]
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

    if get_task(task).correspondence:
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

    if not specs:
        raise ValueError("no held-out start/goal pairs to evaluate")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rollout_cfg = rollout_cfg or RolloutConfig()
    task = get_task(cfg.task)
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
        if task.correspondence:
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
            rec, mismatch = run_trial(env, make_policy(pseed), spec, task=cfg.task, cfg=rollout_cfg,
                                      config=trial_config(c0, spec, pseed))
            finish(c0, spec, pseed, rec, mismatch, time.perf_counter() - t0)
            continue
        padded = chunk + [chunk[-1]] * (E - len(chunk))          # the padding's results are discarded
        recs, mism = run_trials(env, make_policy(pseed), padded, task=cfg.task, cfg=rollout_cfg,
                                configs=[trial_config(c0 + j, s, pseed) for j, s in enumerate(padded)])
        wall = time.perf_counter() - t0
        for j, i in enumerate(idx):
            finish(i, chunk[j], pseed, recs[j], float(mism[j]), wall)
    bar.close()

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
    if task.correspondence:
        plots.box_plot({"Init L2": [r["init_l2"] for r in rows], "DefWAM": [r["final_l2"] for r in rows]},
                       out / "box_l2.png", title=f"{cfg.task}: per-particle L2, {len(rows)} trials")
    else:
        plots.box_plot({"Init CD": [r["init_chamfer"] for r in rows], "DefWAM": [r["chamfer"] for r in rows]},
                       out / "box_chamfer.png", ylabel="Chamfer distance to goal (m, mean conv.)",
                       title=f"{cfg.task}: Chamfer, {len(rows)} trials")
    if film:
        plots.filmstrip(film, out / "filmstrip.png", labels=[f"trial {i}" for i in range(len(film))])
    md = results_markdown(summary, title=f"DefWAM on {cfg.task}")
    atomic_write_text(out / "results.md", md)
    atomic_write_json(out / "summary.json", summary, sort_keys=True, strict=True)
    return summary
