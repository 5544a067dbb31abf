"""Does DefWAM learn at data scale? Held-out closed loop after a fixed training budget (issue 30), CPU, one thread.

    python bench/scale.py                                   # 160 + 100 episodes, <= 60 min of training on one core
    python bench/scale.py --quick                           # smoke run (~1 min)
    python bench/scale.py --phase eval --checkpoint DIR     # evaluate checkpoints trained elsewhere (GPU, a campaign)

Makes rope play data (``--train-episodes`` for training, ``--heldout-episodes`` from other seeds; 40-step
episodes, 96 robot points; existing data in ``--workdir`` is reused), trains one ``tiny`` DefWAM with the recipe
of ``bench/learn.py`` (every recipe flag of that bench is accepted here too) for ``--steps`` steps or until
``--train-minutes`` of training wall time, whichever comes first, then measures:

- ``heldout_final_over_init_median`` (the headline): closed loop (real XPBD rope simulator, DLS IK, grasp
  extraction) from every held-out episode's exact start toward its final state; median over pairs of final /
  initial per-particle L2. Target <= 0.6. Over 100 held-out pairs by default: the issue's 30 (seeds
  10000-10029, reported beside it as ``heldout_first30_median``) proved too few to judge a recipe (2026-12-22:
  0.596 on the first 30 and 0.978 on the next 70 for the same weights; RESULTS.md). Beside it ``heldout_mean_init_l2_cm`` / ``heldout_mean_final_l2_cm``
  (held-out play pairs start only ~4.5 cm from their goal) and ``heldout_grasp_rate`` (target >= 0.6).
- ``train_final_over_init_median``: the same on the first ``--train-pairs`` training episodes. Target <= 0.5.
- ``goal_swap_sensitivity``: on held-out samples, how much the predicted robot motion changes when the goal is
  swapped for another episode's (``bench/learn.py``). Target >= 0.5.
- ``heldout_rest_direction_cos`` / ``train_rest_direction_cos``: open loop at each episode's start (history
  [P_0, P_0]): cosine between the predicted and recorded robot motion at step H (does it know where to go?).
- per pair: the ratio, initial / final L2 and the failure class (``no_grasp``, ``held`` to the end, ``released``).

Prints a table and, as the last line, one JSON object (``samples_seen``, ``train_s``, per-pair values, settings).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

_HERE = Path(__file__).resolve().parent
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]
sys.path.insert(0, str(_HERE.parent))
sys.path.insert(1, str(_HERE))

import learn  # noqa: E402  (bench/learn.py: the recipe's flags, data, training, closed loop, probes)

#: Scale-bench defaults that differ from bench/learn.py's small-data ones.
#: The recipe that generalises at 160 episodes (RESULTS.md, "Learning at data scale", 2026-12-22 second session):
#: change features + whole-sample augmentation, EMA evaluated beside the last weights. On 8 episodes
#: (bench/learn.py) augmentation hurts, so that bench keeps its own defaults.
#: Batch 16 / lr 2e-3 (the recipe's, 17,000 nominal steps = 272k samples) with the cosine paced by wall time too
#: (--time-schedule): tried on 2026-12-22 (third session), batch 64 / lr 3e-3 gave 283k samples in the hour and
#: held-out 0.595 (EMA, 30 pairs; 0.753 on 100) with its cosine cut at 67 %, but annealed at the same 191k samples
#: as batch 16 (both on a busy machine, ~53 samples/s) it scored 1.000 against batch 16's 0.773: fewer steps.
SCALE_DEFAULTS = dict(train_episodes=160, heldout_episodes=100, steps=17000, batch=16, heads="wta",
                      change_features=True, augment=True, ema_decay=0.999)


def build_parser():
    ap = learn.build_parser(__doc__)
    ap.set_defaults(**SCALE_DEFAULTS)
    ap.add_argument("--train-minutes", type=float, default=60.0,
                    help="training wall-time cap in minutes (the run stops there, checkpointed, even before --steps)")
    ap.add_argument("--auto-steps", action="store_true",
                    help="set --steps from the measured speed so the cosine schedule ends at --train-minutes: a "
                         "--probe-seconds run measures steps/s on this machine (beside whatever else runs on it), then "
                         "training starts afresh with steps = speed x remaining time x 0.95 (for a GPU lease or a "
                         "shared machine whose speed is not known in advance; the chosen steps are in the JSON line)")
    ap.add_argument("--probe-seconds", type=float, default=45.0, help="--auto-steps: length of the speed probe")
    ap.add_argument("--time-schedule", action=argparse.BooleanOptionalAction, default=True,
                    help="pace the cosine by wall time too (TrainConfig.schedule_seconds = the time left to the "
                         "--train-minutes deadline): on a shared machine whose speed drops after the probe the "
                         "learning rate still reaches its floor at the deadline instead of being cut mid-schedule")
    ap.add_argument("--train-pairs", type=int, default=32, help="training pairs evaluated in closed loop (the first N)")
    ap.add_argument("--checkpoint", default=None,
                    help="--phase eval: comma-separated checkpoint dirs to evaluate (default WORKDIR/run_TAG)")
    ap.add_argument("--data-seed", type=int, default=0, help="seed of the training episodes (held-out: + 10000)")
    ap.add_argument("--train-data", default=None,
                    help="training dataset (directory or .npz pack) instead of WORKDIR/trainN (made when missing)")
    ap.add_argument("--heldout-data", default=None, help="held-out dataset (directory or .npz pack) instead of WORKDIR/heldoutN")
    return ap


def _pairs(cl: dict) -> list[dict]:
    return [{"final_over_init": round(r, 3), "init_l2_cm": round(100 * a, 2), "final_l2_cm": round(100 * b, 2),
             "failure_class": c} for r, a, b, c in zip(cl["final_over_init"], cl["init_l2"], cl["final_l2"],
                                                         cl["failure_class"])]


def evaluate(model, tr: Path, ho: Path, args) -> dict:
    """Closed loop on held-out and training pairs, plus the goal-swap probe (held-out samples)."""
    held = learn.closed_loop(model, ho, args)
    own = learn.closed_loop(model, tr, args, limit=args.train_pairs)
    pr = learn.probes(model, ho, args)
    from defwam.campaign import rest_direction

    rest_h, rest_t = rest_direction(model, ho, args.horizon), rest_direction(model, tr, args.horizon, limit=64)
    classes = {c: held["failure_class"].count(c) for c in ("no_grasp", "held", "released")}
    return {"heldout_final_over_init_median": held["final_over_init_median"],
            "heldout_grasp_rate": held["grasp_success_rate"],
            "heldout_share_le_0_5": float(np.mean(np.asarray(held["final_over_init"]) <= 0.5)),
            "heldout_first30_median": float(np.median(np.asarray(held["final_over_init"])[:30])),
            "heldout_mean_init_l2_cm": float(100 * np.mean(held["init_l2"])),
            "heldout_mean_final_l2_cm": float(100 * np.mean(held["final_l2"])),
            "heldout_failure_classes": classes,
            "train_final_over_init_median": own["final_over_init_median"],
            "train_grasp_rate": own["grasp_success_rate"],
            "train_share_le_0_5": float(np.mean(np.asarray(own["final_over_init"]) <= 0.5)),
            "heldout_rest_direction_cos": rest_h["cos_median"], "train_rest_direction_cos": rest_t["cos_median"],
            "heldout_rest_err_cm": rest_h["err_cm_median"],
            **pr, "heldout_pairs": _pairs(held), "train_pairs": _pairs(own),
            "rollout_s": round(held["rollout_s"] + own["rollout_s"], 1)}


def choose_steps(head: str, tr: Path, probe_dir: Path, args, deadline: float) -> int:
    """--auto-steps: train a throwaway copy for ``--probe-seconds`` and return the step count whose schedule ends
    at ``deadline`` at the measured speed (x 0.95 for the slower start of a fresh process)."""
    import copy
    import shutil

    p = copy.copy(args)
    p.steps, p.mode_finetune_steps, p.ema_decay = 1_000_000, 0, 0.0
    t0 = time.perf_counter()
    stop = t0 + args.probe_seconds
    ticks: list[tuple[int, float]] = []  # (steps done, time) after every probe step

    def probe_check(step: int) -> bool:
        ticks.append((step, time.perf_counter()))
        return ticks[-1][1] > stop

    p.stop_check = probe_check
    learn.train_head(head, tr, probe_dir, p)
    late = [t for t in ticks if t[1] >= t0 + 0.5 * (ticks[-1][1] - t0)] if ticks else []
    done = ticks[-1][0] if ticks else 0
    # the speed of the probe's second half (start-up, first allocations and warm-up kernels left out)
    rate = (late[-1][0] - late[0][0]) / max(late[-1][1] - late[0][1], 1e-6) if len(late) >= 2 else 1.0
    shutil.rmtree(probe_dir, ignore_errors=True)
    steps = max(10, int(rate * max(0.0, deadline - time.perf_counter()) * 0.95))
    print(f"auto-steps: {done} probe steps at {rate:.2f} steps/s -> --steps {steps}", flush=True)
    return steps


def main() -> int:
    args = build_parser().parse_args()
    args.velocity_feature = args.velocity_feature or args.history_tokens == 1  # the settings say what runs
    if args.quick:
        args.steps, args.train_episodes, args.heldout_episodes, args.probe_samples = 40, 3, 2, 16
        args.batch = min(args.batch, 16)
        args.rollout_steps, args.patience, args.train_pairs, args.train_minutes = 8, 0, 2, 5.0
    args.seed = 0 if args.seed is None else args.seed
    import torch

    torch.set_num_threads(args.threads)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    work = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="defwam-scale-"))
    work.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    tr = Path(args.train_data) if args.train_data else work / f"train{args.train_episodes}"
    ho = Path(args.heldout_data) if args.heldout_data else work / f"heldout{args.heldout_episodes}"
    gen_s = 0.0
    if not args.train_data and not (tr / "meta.json").exists():
        gen_s += learn.make_data(tr, args.train_episodes, args.episode_steps, args.data_seed, args.action_noise, 8,
                                 args.robot_points)
    if not args.heldout_data and not (ho / "meta.json").exists():
        gen_s += learn.make_data(ho, args.heldout_episodes, args.episode_steps, args.data_seed + 10_000, 0.0, 8,
                                 args.robot_points)
    head = args.heads.split(",")[0]
    tag = args.tag or head
    from defwam.model import load_checkpoint, read_info

    results = {}
    if args.phase in ("all", "train"):
        t_start = time.perf_counter()
        deadline = t_start + 60.0 * args.train_minutes
        if args.auto_steps:
            args.steps = choose_steps(head, tr, work / f"probe_{tag}", args, deadline)
        args.stop_check = lambda step: time.perf_counter() > deadline
        args.schedule_seconds = max(1.0, deadline - time.perf_counter()) if args.time_schedule else 0.0
        model, train_s, tinfo = learn.train_head(head, tr, work / f"run_{tag}", args)
        step = int(read_info(work / f"run_{tag}" / "checkpoint_last")["step"])
        meta = {"train_s": round(train_s, 1), "steps_done": step, "samples_seen": step * args.batch, **tinfo}
        ckpts = {tag: (model, meta)}
        ema = work / f"run_{tag}" / "checkpoint_ema"
        if (ema / "config.json").is_file():  # the weight average is evaluated beside the last weights
            ckpts[f"{tag}_ema"] = (load_checkpoint(ema, device="cpu")[0].eval(), dict(meta))
    else:
        dirs = args.checkpoint.split(",") if args.checkpoint else [str(work / f"run_{tag}" / "checkpoint_last")]
        dirs += [str(Path(d).parent / "checkpoint_ema") for d in dirs
                 if Path(d).name == "checkpoint_last" and (Path(d).parent / "checkpoint_ema" / "config.json").is_file()]
        ckpts = {}
        for d in dirs:
            model, info = load_checkpoint(d, device="cpu")
            tc = info.get("train_config") or {}
            step = int(info.get("step") or 0)
            name = Path(d).parent.name if Path(d).name.startswith("checkpoint") else Path(d).name
            ckpts[name + ("_ema" if Path(d).name == "checkpoint_ema" else "")] = (
                model.eval(), {"steps_done": step, "samples_seen": step * int(tc.get("batch_size") or 0),
                               "trained_on": tc.get("device"), "checkpoint": str(d)})
    if args.phase == "train":
        for name, (_, meta) in ckpts.items():
            print(json.dumps({"tag": name, **meta}), flush=True)
        return 0
    for name, (model, meta) in ckpts.items():
        ev = evaluate(model.cpu().eval(), tr, ho, args)
        results[name] = {**{k: v for k, v in ev.items() if not k.endswith("_pairs")}, **meta,
                         "heldout_pairs": ev["heldout_pairs"], "train_pairs": ev["train_pairs"]}
    print()
    print(f"{'run':<22}{'samples':>9}{'held-out med':>14}{'first 30':>10}{'mean L2 cm':>14}{'grasp':>7}{'train med':>11}"
          f"{'goal-swap':>11}  failure classes (held-out)")
    for name, r in results.items():
        fc = r["heldout_failure_classes"]
        print(f"{name:<22}{r['samples_seen']:>9}{r['heldout_final_over_init_median']:>14.3f}{r['heldout_first30_median']:>10.3f}"
              f"{r['heldout_mean_init_l2_cm']:>6.2f} ->{r['heldout_mean_final_l2_cm']:>5.2f}"
              f"{r['heldout_grasp_rate']:>7.2f}{r['train_final_over_init_median']:>11.3f}"
              f"{r['goal_swap_sensitivity']:>11.3f}  no grasp {fc['no_grasp']}, held {fc['held']}, released {fc['released']}")
    # the headline is the weights a campaign deploys: the EMA when one was kept (the last weights stay in "runs")
    head_name = next((n for n in results if n.endswith("_ema")), next(iter(results)))
    first = results[head_name]
    met = (first["heldout_final_over_init_median"] <= 0.6 and first["heldout_grasp_rate"] >= 0.6
           and first["goal_swap_sensitivity"] >= 0.5 and first["train_final_over_init_median"] <= 0.5)
    print(f"headline ({head_name}): issue-30 targets (held-out <= 0.6, grasps >= 0.6, goal-swap >= 0.5, "
          f"training pairs <= 0.5) {'met' if met else 'not met'}")
    settings = {k: v for k, v in vars(args).items() if k not in ("workdir", "seed", "stop_check")}
    out = {"bench": "scale", "device": "cpu", "threads": args.threads, "datagen_s": round(gen_s, 1),
           "total_s": round(time.perf_counter() - t_all, 1), "settings": settings, "runs": results,
           "headline": head_name, "targets_met": bool(met),
           **{k: first[k] for k in ("heldout_final_over_init_median", "heldout_first30_median", "heldout_grasp_rate", "train_final_over_init_median",
                                    "goal_swap_sensitivity", "samples_seen", "heldout_mean_init_l2_cm",
                                    "heldout_mean_final_l2_cm")},
           "train_s": first.get("train_s")}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
