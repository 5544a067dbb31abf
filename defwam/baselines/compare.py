"""Every method on the same held-out start/goal pairs and seeds, side by side (the paper's Table I, Fig. 3,
Table II).

``compare(methods, cfg, out)`` runs :func:`defwam.eval.harness.run_eval` once per :class:`MethodSpec` (any
checkpoint: DefWAM, DefWAM-grip, DefWAM-partial, GC-DP3, SculptDiff, each optionally with steering for the
DefWAM methods) with one :class:`CompareConfig`: the same dataset split, the same pairs (trial i -> pair i mod
P), the same policy seeds (seed + trial), the same rollout budget and batch size. DefWAM-partial checkpoints are
evaluated on partial (camera) views; every metric is measured on the full final state.

Outputs in ``out``:

- ``<slug>/``: each method's ``defwam eval`` outputs (trials.csv, results.md, summary.json, plots, records);
- ``compare.md``: Markdown tables: Table I style (CD / EMD / HD x1e2, IoU %, mean +- std) for granular,
  per-particle L2 (initial and final, mean +- std, median) for rope tasks, success rate for rope-hang (Table
  II), plus the steps and policy time per method;
- ``compare.csv``: one row per method, every aggregate (mean / std / median) as columns;
- ``compare_box.png``: Fig. 3-style box plot (per-particle L2 for rope tasks with an "Init L2" box, Chamfer
  for granular with "Init CD");
- ``compare.json``: the per-method summaries.

Subcommand shape (``add_arguments(parser)`` / ``run(args) -> int``, only argparse and dataclasses imported at
top level), so ``defwam compare`` can be registered as ``compare -> defwam.baselines.compare``; until then
``python -m defwam.baselines.compare --task rope --methods DefWAM=ckpt_a,GC-DP3=ckpt_b --data DIR --out DIR``.
:func:`parse_methods` reads ``label=path[:steer]`` lists.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field

from defwam.config import Config, add_config_args, config_from_args
from defwam.eval import plots
from defwam.eval.harness import EvalConfig, run_eval
from defwam.io import atomic_write_json, atomic_write_text
from defwam.policy.config import SteeringConfig
from defwam.policy.factory import CheckpointInfo
from defwam.rollout import RolloutConfig, trial_specs
from defwam.tasks import get_task, task_names

__all__ = ["MethodSpec", "CompareConfig", "compare", "parse_methods", "comparison_markdown", "METRICS"]

# per task metric (``Task.metric``): (summary key, column label, scale, digits)
METRICS = {
    "l2": [("init_l2", "Init L2 (m)", 1, 4), ("final_l2", "final L2 (m)", 1, 4), ("chamfer", "CD (m)", 1, 4),
             ("emd", "EMD (m)", 1, 4), ("hausdorff", "HD (m)", 1, 4)],
    "chamfer": [("chamfer", "CD (x1e2)", 100, 2), ("emd", "EMD (x1e2)", 100, 2), ("hausdorff", "HD (x1e2)", 100, 2),
                 ("hausdorff_sum", "HD sum conv. (x1e2)", 100, 2), ("iou", "IoU (%)", 100, 2),
                 ("init_chamfer", "Init CD (x1e2)", 100, 2)],
}


@dataclass
class MethodSpec:
    """One row of the comparison.

    label: display name (unique; e.g. "DefWAM", "GC-DP3", "DefWAM + steering").
    checkpoint: checkpoint directory of any method.
    steer: inference-time steering (DefWAM methods only).
    steering: ``SteeringConfig`` fields overriding its defaults (samples, sigma, depth, ...).
    execute_steps: plan steps executed per prediction (None = the checkpoint's, else the method's default:
        DefWAM 2, baselines 8).
    partial: evaluate on partial views (None = the method's: only DefWAM-partial checkpoints).
    num_scene_points, num_goal_points: model point counts (None = the checkpoint's training data).
    """

    label: str
    checkpoint: str
    steer: bool = False
    steering: dict = field(default_factory=dict)
    execute_steps: int | None = None
    partial: bool | None = None
    num_scene_points: int | None = None
    num_goal_points: int | None = None

    def __post_init__(self):
        if not isinstance(self.label, str) or not self.label.strip():
            raise ValueError(f"MethodSpec.label must be a non-empty string, got {self.label!r}")
        if self.execute_steps is not None and (int(self.execute_steps) != self.execute_steps or self.execute_steps < 1):
            raise ValueError(f"MethodSpec.execute_steps must be None or >= 1, got {self.execute_steps}")
        self.checkpoint = str(self.checkpoint)


@dataclass
class CompareConfig(Config):
    """Settings shared by every method of one comparison.

    task: a task name (``defwam.tasks``).
    data: play dataset whose validation split gives the pairs.
    trials: N trials per method.
    seed: base policy seed (trial i: seed + i).
    pairs: the first P held-out pairs (None = all).
    batch: trials per batched env (the same for every method, so the seeds match).
    val_fraction, split_seed: the dataset split (None = the first checkpoint's, else 0.1 / 0).
    hung_goals_only: rope-hang pair filter (None = EvalConfig's default).
    max_steps: env step budget (``RolloutConfig``; None = the task's).
    patience: stop after this many steps without improvement (``RolloutConfig``; 0: never).
    device: model device (cpu | cuda | cuda:N).
    sim_device: simulator device (None = device).
    save_records: keep each trial's rollout record.
    filmstrip_trials: trials in each method's filmstrip.
    """

    task: str = "rope"
    data: str = ""
    trials: int = 30
    seed: int = 0
    pairs: int | None = None
    batch: int = 1
    val_fraction: float | None = None
    split_seed: int | None = None
    hung_goals_only: bool | None = None
    max_steps: int | None = None
    patience: int = 40
    device: str = "cpu"
    sim_device: str | None = None
    save_records: bool = False
    filmstrip_trials: int = 2

    def __post_init__(self):
        try:
            get_task(self.task)
        except ValueError:
            raise ValueError(f"CompareConfig.task must be one of {task_names()}, got {self.task!r}") from None
        if int(self.trials) != self.trials or self.trials < 1:
            raise ValueError(f"CompareConfig.trials must be an integer >= 1, got {self.trials}")
        if int(self.batch) != self.batch or self.batch < 1:
            raise ValueError(f"CompareConfig.batch must be an integer >= 1, got {self.batch}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"CompareConfig.max_steps must be None or >= 1, got {self.max_steps}")
        if self.patience < 0:
            raise ValueError(f"CompareConfig.patience must be >= 0, got {self.patience}")


def parse_methods(text: str) -> list[MethodSpec]:
    """``"DefWAM=runs/a/checkpoint_best,GC-DP3=runs/b/checkpoint_best,DefWAM+steer=runs/a/checkpoint_best:steer"``
    -> MethodSpecs (a bare path gets its method's display name as label)."""
    out = []
    for item in [s.strip() for s in text.split(",") if s.strip()]:
        label, _, path = item.rpartition("=")
        steer = path.endswith(":steer")
        if steer:
            path = path[: -len(":steer")]
        if not label:
            label = CheckpointInfo.load(path).label + (" + steering" if steer else "")
        out.append(MethodSpec(label=label, checkpoint=path, steer=steer))
    if not out:
        raise ValueError("no methods given")
    return out


def _slug(label: str) -> str:
    import re

    s = re.sub(r"[^a-z0-9]+", "-", label.lower()).strip("-")
    return s or "method"


def _fmt(d: dict | None, scale: float, digits: int) -> str:
    if not d:
        return "n/a"
    return f"{d['mean'] * scale:.{digits}f} ± {d['std'] * scale:.{digits}f}"


def comparison_markdown(task: str, results: dict[str, dict], title: str = "") -> str:
    """Markdown tables of per-method summaries ``{label: run_eval summary}``."""
    spec = get_task(task)
    lines = [f"## {title or f'Comparison on {task}'}", ""]
    first = next(iter(results.values()))
    lines.append(f"task `{task}`, {first['trials']} trials per method on {first.get('held_out_pairs', '?')} held-out "
                 "start/goal pairs, the same pairs and policy seeds for every method")
    lines.append("")
    cols = METRICS[spec.metric]
    lines.append("| method | " + " | ".join(c[1] for c in cols) + (" | success |" if spec.has_success else " |")
                 + " steps | policy ms/step |")
    lines.append("|---" * (len(cols) + 3 + spec.has_success) + "|")
    for label, s in results.items():
        row = [label] + [_fmt(s.get(k), sc, dg) for k, _, sc, dg in cols]
        if spec.has_success:
            row.append(f"{100 * s.get('success_rate', float('nan')):.1f}% ({s.get('successes', 0)}/{s['trials']})"
                       if "success_rate" in s else "n/a")
        row += [_fmt(s.get("steps"), 1, 1), _fmt(s.get("policy_step_ms"), 1, 1)]
        lines.append("| " + " | ".join(row) + " |")
    if spec.correspondence:
        lines += ["", "| method | final L2 median (m) | final / initial L2 (mean of per-trial ratios) |", "|---|---|---|"]
        for label, s in results.items():
            med = s.get("final_l2", {}).get("median")
            ratio = s.get("l2_ratio")
            lines.append(f"| {label} | {'n/a' if med is None else f'{med:.4f}'} | "
                         f"{'n/a' if ratio is None else f'{ratio:.3f}'} |")
    return "\n".join(lines) + "\n"


def _read_rows(path) -> list[dict]:
    import csv

    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def compare(methods: list[MethodSpec], cfg: CompareConfig, out, progress: bool = True) -> dict:
    """Run every method (see the module docstring); returns ``{"methods": {label: summary}, "config": ...}``."""
    import csv
    import io
    import time
    from pathlib import Path

    import numpy as np

    from defwam.rollout.rig import open_rig  # lazy: torch + pytorch-kinematics; `defwam compare --help` imports this module
    if not methods:
        raise ValueError("compare: no methods")
    labels = [m.label for m in methods]
    if len(set(labels)) != len(labels) or len({_slug(x) for x in labels}) != len(labels):
        raise ValueError(f"compare: method labels must be unique (also as folder names), got {labels}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    envs: dict = {}  # shared by the methods' rigs (keyed by partial views, size and robot points)
    loaded = []
    for m in methods:  # load everything first: a bad checkpoint fails before any trial runs
        rig = open_rig(m.checkpoint, cfg.task, device=cfg.device, sim_device=cfg.sim_device, partial=m.partial,
                       steer=m.steer, steering=m.steering, execute_steps=m.execute_steps,
                       num_scene_points=m.num_scene_points, num_goal_points=m.num_goal_points, envs=envs,
                       context=f"{m.label}: ")
        loaded.append((m, rig, rig.info))
    i0 = loaded[0][2]
    vf = cfg.val_fraction if cfg.val_fraction is not None else (i0.val_fraction if i0.val_fraction is not None else 0.1)
    ss = cfg.split_seed if cfg.split_seed is not None else (i0.split_seed if i0.split_seed is not None else 0)
    warnings = []
    for m, _, info in loaded[1:]:
        if (info.val_fraction not in (None, vf)) or (info.split_seed not in (None, ss)):
            warnings.append(f"{m.label}: trained with split val_fraction={info.val_fraction}, split_seed={info.split_seed}; "
                            f"evaluated on the comparison's split ({vf}, {ss}): its held-out pairs may include its training episodes")
    specs = trial_specs(cfg.data, vf, ss, task=cfg.task)
    rcfg = RolloutConfig(max_steps=cfg.max_steps, patience=cfg.patience)
    results: dict[str, dict] = {}
    rows_by: dict[str, list[dict]] = {}
    t_all = time.perf_counter()
    for m, rig, info in loaded:
        partial = rig.partial
        ecfg = EvalConfig(task=cfg.task, trials=cfg.trials, seed=cfg.seed, data=str(cfg.data), val_fraction=vf,
                          split_seed=ss, pairs=cfg.pairs, hung_goals_only=cfg.hung_goals_only, batch=cfg.batch,
                          filmstrip_trials=cfg.filmstrip_trials, save_records=cfg.save_records)
        sub = out / _slug(m.label)
        extra = {"checkpoint": m.checkpoint, "method": info.method, "label": m.label, "steer": m.steer,
                 "partial": partial, "command": "defwam.baselines.compare"}
        if progress:
            print(f"== {m.label} ({info.method}, {m.checkpoint})", flush=True)
        s = run_eval(ecfg, specs, rig.env, rig.policy, sub, rollout_cfg=rcfg, progress=progress, config=extra)
        rows = _read_rows(sub / "trials.csv")
        ratios = [float(r["final_l2"]) / float(r["init_l2"]) for r in rows
                  if r.get("final_l2") not in ("", "nan") and r.get("init_l2") not in ("", "nan") and float(r["init_l2"]) > 0]
        if ratios:
            s["l2_ratio"] = float(np.mean(ratios))
        s["method"], s["label"], s["checkpoint"] = info.method, m.label, m.checkpoint
        results[m.label] = s
        rows_by[m.label] = rows
    pair_sets = {label: [r["episode_id"] for r in rows] for label, rows in rows_by.items()}
    seeds = {label: [r["policy_seed"] for r in rows] for label, rows in rows_by.items()}
    same = len({tuple(v) for v in pair_sets.values()}) == 1 and len({tuple(v) for v in seeds.values()}) == 1
    if not same:  # pragma: no cover - run_eval is deterministic in its pairs and seeds
        warnings.append("methods did not run the same (pair, seed) sequence")

    md = comparison_markdown(cfg.task, results)
    if warnings:
        md += "\n" + "\n".join(f"- note: {w}" for w in warnings) + "\n"
    atomic_write_text(out / "compare.md", md)
    keys = ["init_l2", "final_l2", "init_chamfer", "chamfer", "chamfer_sum", "emd", "hausdorff", "hausdorff_sum", "iou",
            "steps", "policy_step_ms"]
    header = ["label", "method", "checkpoint", "trials", "held_out_pairs", "success_rate", "l2_ratio"] + \
        [f"{k}_{s}" for k in keys for s in ("mean", "std", "median")]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=header)
    w.writeheader()
    for label, s in results.items():
        row = {"label": label, "method": s["method"], "checkpoint": s["checkpoint"], "trials": s["trials"],
               "held_out_pairs": s.get("held_out_pairs", ""), "success_rate": s.get("success_rate", ""),
               "l2_ratio": s.get("l2_ratio", "")}
        for k in keys:
            for st in ("mean", "std", "median"):
                v = s.get(k, {}).get(st) if isinstance(s.get(k), dict) else None
                row[f"{k}_{st}"] = "" if v is None else f"{v:.6g}"
        w.writerow(row)
    atomic_write_text(out / "compare.csv", buf.getvalue())
    first_rows = next(iter(rows_by.values()))

    def tick(label):  # long labels wrap at " (" so box-plot ticks do not overlap
        return label.replace(" (", "\n(")

    if get_task(cfg.task).correspondence:
        groups = {"Init L2": [float(r["init_l2"]) for r in first_rows]}
        groups.update({tick(label): [float(r["final_l2"]) for r in rows] for label, rows in rows_by.items()})
        plots.box_plot(groups, out / "compare_box.png", title=f"{cfg.task}: per-particle L2, {cfg.trials} trials per method")
    else:
        groups = {"Init CD": [float(r["init_chamfer"]) for r in first_rows]}
        groups.update({tick(label): [float(r["chamfer"]) for r in rows] for label, rows in rows_by.items()})
        plots.box_plot(groups, out / "compare_box.png", ylabel="Chamfer distance to goal (m, mean conv.)",
                       title=f"{cfg.task}: Chamfer, {cfg.trials} trials per method")
    report = {"config": cfg.to_dict(), "methods": results, "warnings": warnings, "same_pairs_and_seeds": same,
              "wall_s": time.perf_counter() - t_all}
    atomic_write_json(out / "compare.json", report, sort_keys=True, strict=True)
    return report


# ---------------------------------------------------------------------- subcommand
#: ``CompareConfig`` fields that are flags (--task, --data: required flags; --all-goals sets hung_goals_only) and the
#: ``SteeringConfig`` fields that are flags (for the methods with ``:steer``)
COMPARE_FLAGS = ("trials", "seed", "pairs", "batch", "val_fraction", "split_seed", "max_steps", "patience", "device",
                 "sim_device", "save_records")
STEERING_FLAGS = ("samples", "sigma", "depth", "ignore_current_contacts")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", required=True, choices=task_names())
    p.add_argument("--methods", required=True,
                   help="comma-separated LABEL=CHECKPOINT[:steer] (or bare CHECKPOINT[:steer]: the method's name), e.g. "
                        "DefWAM=runs/a/checkpoint_best,GC-DP3=runs/b/checkpoint_best,DefWAM+steer=runs/a/checkpoint_best:steer")
    p.add_argument("--data", required=True, help="play dataset whose validation split gives the held-out pairs")
    p.add_argument("--out", required=True)
    p.add_argument("--all-goals", action="store_true", help="rope-hang: also goals that are not a hung rope")
    add_config_args(p, CompareConfig, only=COMPARE_FLAGS, names={"save_records": "--records"},
                    help={"save_records": "keep every trial's rollout record"})
    add_config_args(p, SteeringConfig, only=STEERING_FLAGS, group="steering (methods with :steer)")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--no-progress", action="store_true")


def run(args) -> int:
    import json

    if args.threads:
        import torch

        torch.set_num_threads(int(args.threads))
    methods = parse_methods(args.methods)
    for m in methods:
        if m.steer:
            m.steering = {k: getattr(args, k) for k in STEERING_FLAGS}  # the rest: SteeringConfig's defaults
    cfg = config_from_args(args, CompareConfig, task=args.task, data=str(args.data),
                           hung_goals_only=False if args.all_goals else None)
    rep = compare(methods, cfg, args.out, progress=not args.no_progress)
    from pathlib import Path

    print(Path(args.out, "compare.md").read_text())
    print(f"outputs in {args.out}: compare.md, compare.csv, compare.json, compare_box.png, one folder per method")
    last = {label: {k: v for k, v in s.items() if k != "config"} for label, s in rep["methods"].items()}
    print(json.dumps({"task": args.task, "trials": args.trials, "methods": last, "warnings": rep["warnings"]}, default=str))
    return 0


if __name__ == "__main__":
    import sys

    _p = argparse.ArgumentParser(prog="python -m defwam.baselines.compare", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(_p)
    sys.exit(run(_p.parse_args()))
