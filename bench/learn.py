"""Does DefWAM learn from play data? Small-data, closed-loop proof (issue 11), CPU, one thread.

    python bench/learn.py                       # both heads, the default (<= 20 min on the 2-core sandbox)
    python bench/learn.py --seeds 0,1,2,3 --steps 3500   # seeds pooled (4 models per head, ~35 min)
    python bench/learn.py --heads wta --steps 600 --quick

Builds its own data (rope play, ``--train-episodes`` episodes for training + ``--heldout-episodes`` for the
goal-swap probe), trains a ``tiny`` DefWAM per head and training seed (``--seeds``, default 0: one model per head,
7,000 steps, the two heads in parallel processes), then measures for each model, and pooled over each head's seeds
when there are several (median over all their pairs):

- ``overfit_final_over_init_median``: closed loop (the real rope simulator, IK, grasp extraction) on the
  training episodes' own start/goal pairs (exact starts; 3 plan steps executed per prediction); median over
  pairs of final / initial per-particle L2 to the goal. Target <= 0.4.
- ``goal_swap_sensitivity``: on held-out samples, mean |predicted 8-step robot motion (own goal) -
  motion (another episode's goal)| / mean |motion (own goal)|; motion = the mean robot-point displacement
  at step H. Target >= 0.5.
- ``grasp_success_rate``: share of those closed-loop runs in which the gripper held a bead at some step.
- ``velocity_dependence``: mean |motion(history [P_{t-1}, P_t]) - motion(history [P_t, P_t])| / mean |motion|
  on held-out samples (how much the prediction rests on the velocity it sees).
- ``close_height_abs_err_cm`` (diagnostic): mean over the closed-loop pairs of |height of the lowest robot point
  when the gripper is first commanded closed - the same in the recorded episode| (per pair: ``close_z_cm``,
  ``data_close_z_cm``); a closed gripper holds a bead on the table only within ~0.5 cm of the data's height.

Prints a table and, as the last line, one JSON object with every figure per head.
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
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != _HERE]  # bench/*.py must not shadow stdlib modules
sys.path.insert(0, str(_HERE.parent))


def make_data(root: Path, episodes: int, steps: int, seed: int, noise: float, batch: int, robot_points: int,
              noise_seed_offset: int = 0) -> float:
    from defwam.data.generate import DatagenConfig, generate

    t0 = time.perf_counter()
    generate(DatagenConfig(task="rope", episodes=episodes, steps=steps, out=str(root), seed=seed, batch=batch,
                           action_noise=noise, noise_seed_offset=noise_seed_offset,
                           env_overrides={"robot_num_points": robot_points}), progress=False)
    return time.perf_counter() - t0


class _Concat:
    """Several PlayDatasets as one (train() needs len, getitem and set_epoch)."""

    def __init__(self, parts):
        self.parts = parts
        self.offsets = np.cumsum([0] + [len(p) for p in parts])

    def __len__(self):
        return int(self.offsets[-1])

    def __getitem__(self, i):
        k = int(np.searchsorted(self.offsets, i, side="right") - 1)
        return self.parts[k][i - int(self.offsets[k])]

    def set_epoch(self, epoch):
        for p in self.parts:
            p.set_epoch(epoch)


def train_head(head: str, data: Path, out: Path, args) -> tuple[object, float, dict]:
    import torch

    from defwam.data import PlayDataset
    from defwam.model import DefWAMConfig
    from defwam.train import TrainConfig, train

    mcfg = DefWAMConfig(preset=args.preset, horizon=args.horizon, head=head, num_modes=args.num_modes,
                        step_scaled_flow=args.step_scaled, robot_loss_weight=args.robot_loss_weight,
                        huber_delta=args.huber_delta, global_context=args.global_context,
                        mode_loss_weight=args.mode_loss_weight, robot_relative_weight=args.robot_relative_weight,
                        coord_fourier=args.coord_fourier, contact_features=args.contact_features,
                        change_features=args.change_features,
                        history_tokens=getattr(args, "history_tokens", 2),
                        velocity_feature=getattr(args, "velocity_feature", False) or getattr(args, "history_tokens", 2) == 1,
                        **({"backbone_overrides": json.loads(args.backbone)} if args.backbone else {}))
    cfg = TrainConfig(model=mcfg, steps=args.steps, batch_size=args.batch, lr=args.lr,
                      warmup_steps=min(100, args.steps // 10) if getattr(args, "warmup", None) is None else args.warmup,
                      weight_decay=getattr(args, "weight_decay", 0.05), min_lr_ratio=getattr(args, "min_lr_ratio", 0.01),
                      rot_max_deg=getattr(args, "aug_rot_deg", 45.0), translate_max=getattr(args, "aug_shift", 0.05),
                      val_every=0, ckpt_every=min(args.steps, 400), log_every=max(1, args.steps // 20), seed=args.seed,
                      augment=args.augment, tensorboard=False, progress=False, device=args.device, amp=args.amp,
                      ema_decay=args.ema_decay, schedule_seconds=getattr(args, "schedule_seconds", 0.0))
    kw = dict(horizon=args.horizon, seed=args.seed, goal_final_prob=args.goal_final_prob,
              goal_release_prob=args.goal_release_prob, rest_start=args.rest_start,
              history_dropout=args.history_dropout, pad_end=args.pad_end,
              approach_history_dropout=args.approach_history_dropout)
    ds = PlayDataset(data, "all", **kw)
    roots = [data] + [data.parent / f"{data.name}_noise{k}" for k in range(1, args.noise_variants + 1)]
    train_ds = ds if len(roots) == 1 else _Concat([PlayDataset(r, "all", **kw) for r in roots])
    torch.manual_seed(args.seed)
    t0 = time.perf_counter()
    model, summary = train(cfg, train_ds, None, str(out), data_config={"root": [str(r) for r in roots], **ds.cfg.to_dict()},
                           stop_check=getattr(args, "stop_check", None))
    if args.mode_finetune_steps and head == "wta":  # the regression head has no classifier
        from defwam.model import read_info, save_checkpoint
        from defwam.train import finetune_mode_head

        ft = finetune_mode_head(model, train_ds, args.mode_finetune_steps, batch_size=args.batch, seed=args.seed,
                                device=args.device)
        info = read_info(out / "checkpoint_last")
        info = {k: v for k, v in info.items() if k not in ("format", "format_version", "model_config", "code_version")}
        save_checkpoint(out / "checkpoint_last", model, extra={**info, "mode_finetune": {"steps": args.mode_finetune_steps, **ft}})
    return model.cpu().eval(), time.perf_counter() - t0, {"dataset_samples": len(train_ds), **{k: summary.get(k) for k in ("final_loss", "samples_per_s") if k in summary}}


def _drop_options(argv: list[str], names: set[str]) -> list[str]:
    """argv without the options in ``names`` (and their values; both ``--opt v`` and ``--opt=v``)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        name = a.split("=", 1)[0]
        if name in names:
            skip = "=" not in a
            continue
        out.append(a)
    return out


def train_parallel(runs: list[tuple[str, int, str]], work: Path, jobs: int) -> dict:
    """Train each (head, training seed, tag) in its own process (this script with ``--phase train``, one thread
    each), ``jobs`` at a time; returns {tag: its JSON line}. The data is already in ``work``."""
    import subprocess

    base = _drop_options(sys.argv[1:], {"--phase", "--heads", "--workdir", "--tag", "--jobs", "--seed", "--seeds"})
    env = dict(os.environ, OMP_NUM_THREADS="1")
    out, pending = {}, list(runs)
    running: list[tuple[str, subprocess.Popen]] = []
    while pending or running:
        while pending and len(running) < jobs:
            h, sd, tag = pending.pop(0)
            cmd = [sys.executable, str(Path(__file__).resolve()), *base, "--phase", "train", "--heads", h,
                   "--seed", str(sd), "--seeds", str(sd), "--tag", tag, "--workdir", str(work)]
            running.append((tag, subprocess.Popen(cmd, stdout=subprocess.PIPE, env=env, text=True)))
        tag, p = running.pop(0)
        stdout, _ = p.communicate()
        if p.returncode != 0:
            raise RuntimeError(f"training {tag} failed (exit {p.returncode})")
        out[tag] = json.loads([ln for ln in stdout.splitlines() if ln.startswith('{"tag"')][-1])
    return out


def first_close_height(robot_points, action_grasp) -> float | None:
    """Height (m) of the lowest robot point at the frame from which the gripper was first commanded closed
    (``robot_points`` (T, N, 3) frames, ``action_grasp`` (T-1,) commands); None if it never closes. The grasp
    of a bead on the table needs this within ~0.5 cm of the data's (RESULTS.md)."""
    g = np.asarray(action_grasp, bool).reshape(-1)
    if not g.any():
        return None
    return float(np.asarray(robot_points)[int(np.argmax(g))][..., 2].min())


def _fmt(v, spec: str = ".2f") -> str:
    return "-" if v is None else format(v, spec)


def closed_loop(model, data: Path, args, limit: int | None = None) -> dict:
    """Closed loop on the dataset's own start/goal pairs (the first ``limit`` episodes, default all), batched in one env.

    Per pair also the failure class: ``no_grasp`` (never held a bead), ``held`` (still holding at the end),
    ``released`` (held, then let go).
    """
    import torch

    from defwam.data import goals_from_dataset
    from defwam.policy import DefWAMPolicy, PolicyConfig
    from defwam.rollout import RolloutConfig, run_rollouts
    from defwam.tasks import make_env

    specs = goals_from_dataset(data, split="all", limit=limit)
    E = len(specs)
    env = make_env("rope", num_envs=E, robot_num_points=args.robot_points)
    pol = DefWAMPolicy(model, env.robot, PolicyConfig(execute_steps=args.execute_steps, seed=args.seed, min_robot_z=args.min_robot_z,
                                                     mode_select=args.mode_select, mode_min_prob=args.mode_min_prob,
                                                     mode_switch_margin=args.mode_switch_margin))
    sc = {"particles": np.stack([s.start_scene_points for s in specs]).astype(np.float64),
          "q": np.stack([s.start_joints for s in specs]).astype(np.float64)}
    t0 = time.perf_counter()
    with torch.no_grad():
        recs = run_rollouts(env, pol, np.stack([s.goal_points for s in specs]), task="rope",
                            cfg=RolloutConfig(max_steps=args.rollout_steps, patience=args.patience),
                            seeds=[s.seed for s in specs], scene_config=sc)
    from defwam.data import storage

    ratio, init, final, grasped, close_z, data_close_z, classes = [], [], [], [], [], [], []
    for r, spec in zip(recs, specs):
        s = r.summary
        init.append(float(s["initial_distance"]))
        final.append(float(s["final_distance"]))
        ratio.append(final[-1] / max(init[-1], 1e-9))
        held = np.asarray(r["held"]).reshape(len(r["held"]), -1).any(axis=1)
        grasped.append(bool(held.any()))
        classes.append("no_grasp" if not held.any() else ("held" if held[-1] else "released"))
        close_z.append(first_close_height(r["robot_points"], r["action_grasp"]))
        ep = storage.open_episode(data, spec.episode_id)
        data_close_z.append(first_close_height(ep["robot_points"][:], ep["action_grasp"][:]))
    errs = [a - b for a, b in zip(close_z, data_close_z) if a is not None and b is not None]
    return {"final_over_init": ratio, "init_l2": init, "final_l2": final, "grasped": grasped,
            "final_over_init_median": float(np.median(ratio)), "grasp_success_rate": float(np.mean(grasped)),
            "close_z": close_z, "data_close_z": data_close_z, "failure_class": classes,
            "close_height_err_cm": float(100 * np.mean(errs)) if errs else None,
            "close_height_abs_err_cm": float(100 * np.mean(np.abs(errs))) if errs else None,
            "rollout_s": time.perf_counter() - t0}


def probes(model, heldout: Path, args) -> dict:
    """Goal-swap sensitivity and velocity dependence on held-out samples."""
    import torch

    from defwam.data import PlayDataset

    ds = PlayDataset(heldout, "all", horizon=args.horizon, seed=123)
    rng = np.random.default_rng(0)
    idx = rng.choice(len(ds), size=min(args.probe_samples, len(ds)), replace=False)
    samples = [ds[int(i)] for i in idx]
    rh = torch.stack([s["robot_hist"] for s in samples])
    sh = torch.stack([s["scene_hist"] for s in samples])
    goal = torch.stack([s["goal"] for s in samples])
    ep = np.array([int(s["episode"]) for s in samples])
    # swapped goal: the goal of a sample from another episode
    perm = np.array([next(j for j in np.roll(np.arange(len(ep)), -k - 1) if ep[j] != ep[k]) if (ep != ep[k]).any() else k
                     for k in range(len(ep))])
    with torch.no_grad():
        def motion(r, s, g):
            out = []
            for a in range(0, len(r), 16):
                f, _ = model.predict(r[a:a + 16], s[a:a + 16], g[a:a + 16])
                out.append(f[:, -1].mean(dim=1))  # (B, 3) mean robot displacement at step H
            return torch.cat(out)

        own = motion(rh, sh, goal)
        swap = motion(rh, sh, goal[perm])
        still = motion(torch.stack([rh[:, 1], rh[:, 1]], 1), torch.stack([sh[:, 1], sh[:, 1]], 1), goal)
        gt = torch.stack([s["robot_flow"][-1].mean(dim=0) for s in samples])
    mag = own.norm(dim=1).mean()
    return {"goal_swap_sensitivity": float((own - swap).norm(dim=1).mean() / mag.clamp(min=1e-9)),
            "velocity_dependence": float((own - still).norm(dim=1).mean() / mag.clamp(min=1e-9)),
            "motion_cm": float(mag) * 100, "motion_gt_cm": float(gt.norm(dim=1).mean()) * 100,
            "motion_err_cm": float((own - gt).norm(dim=1).mean()) * 100}


def build_parser(description: str | None = None) -> argparse.ArgumentParser:
    """The recipe's options (model, training samples, training, policy), shared with ``bench/scale.py``."""
    ap = argparse.ArgumentParser(description=description or __doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--heads", default="wta,regression")
    ap.add_argument("--train-episodes", type=int, default=8)
    ap.add_argument("--heldout-episodes", type=int, default=16)
    ap.add_argument("--episode-steps", type=int, default=40)
    ap.add_argument("--robot-points", type=int, default=96,
                    help="robot surface points of the env (the minimum: 32 per link on hand + fingers; 256 by default elsewhere)")
    ap.add_argument("--action-noise", type=float, default=0.0, help="corrective-data noise of the training data (m)")
    ap.add_argument("--steps", type=int, default=7000,
                    help="training steps per model (7000: half the loss of 3500 and a lower closed-loop median, RESULTS.md)")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--horizon", type=int, default=8)
    ap.add_argument("--num-modes", type=int, default=6)
    ap.add_argument("--mode-loss-weight", type=float, default=0.5)
    ap.add_argument("--robot-relative-weight", type=float, default=4.0)
    ap.add_argument("--huber-delta", type=float, default=1.0)
    ap.add_argument("--robot-loss-weight", type=float, default=1.0)
    ap.add_argument("--step-scaled", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--coord-fourier", type=int, default=6,
                    help="octave bands of Fourier features of the input coordinates (DefWAMConfig.coord_fourier)")
    ap.add_argument("--contact-features", action=argparse.BooleanOptionalAction, default=True,
                    help="nearest-point offsets robot<->scene and to the goal as input features (DefWAMConfig.contact_features)")
    ap.add_argument("--change-features", action=argparse.BooleanOptionalAction, default=False,
                    help="offsets to where the scene differs from the goal and where the goal lacks scene (DefWAMConfig.change_features)")
    ap.add_argument("--global-context", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--velocity-feature", action=argparse.BooleanOptionalAction, default=False,
                    help="each robot / scene point's t-1 -> t displacement as 3 input channels (DefWAMConfig)")
    ap.add_argument("--history-tokens", type=int, default=2, choices=[1, 2],
                    help="DefWAMConfig.history_tokens: 2 = tokens at t-1 and t (the paper), 1 = at t only, the t-1 "
                         "frame as velocity features (implies --velocity-feature; ~1.3x samples per CPU-second)")
    ap.add_argument("--backbone", default=None, help="JSON of PTv3Config overrides, e.g. '{\"enc_channels\": [32, 64, 128]}'")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--goal-final-prob", type=float, default=1.0,
                    help="share of samples whose goal is the episode's final frame (the paper's relabelling; 1.0 "
                         "measured best here: goal-swap 0.60-0.96 against 0.41-0.51 at 0.5, RESULTS.md)")
    ap.add_argument("--goal-release-prob", type=float, default=0.5)
    ap.add_argument("--rest-start", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--history-dropout", type=float, default=0.2)
    ap.add_argument("--approach-history-dropout", type=float, default=None,
                    help="history dropout before the first gripper close (PlayDatasetConfig.approach_history_dropout)")
    ap.add_argument("--mode-finetune-steps", type=int, default=0,
                    help="after training, this many classifier-only steps (defwam.train.finetune_mode_head)")
    ap.add_argument("--noise-variants", type=int, default=0,
                    help="add this many noisy variants (--action-noise, other noise seeds) of the training episodes")
    ap.add_argument("--pad-end", action=argparse.BooleanOptionalAction, default=False,
                    help="also train on the last H frames with the future held at the final frame (\"stop at the goal\")")
    ap.add_argument("--augment", action=argparse.BooleanOptionalAction, default=False)
    ap.add_argument("--aug-rot-deg", type=float, default=45.0,
                    help="--augment: planar rotation drawn in [-deg, deg] about the table centre (TrainConfig.rot_max_deg)")
    ap.add_argument("--aug-shift", type=float, default=0.05,
                    help="--augment: xy shift drawn in [-m, m] per axis (TrainConfig.translate_max)")
    ap.add_argument("--warmup", type=int, default=None,
                    help="linear warm-up steps before the cosine (default min(100, steps / 10))")
    ap.add_argument("--weight-decay", type=float, default=0.05, help="AdamW weight decay (TrainConfig.weight_decay)")
    ap.add_argument("--min-lr-ratio", type=float, default=0.01, help="final lr of the cosine as a fraction of --lr")
    ap.add_argument("--ema-decay", type=float, default=0.0,
                    help="EMA of the weights (TrainConfig.ema_decay; 0 = none); saved as RUN/checkpoint_ema")
    ap.add_argument("--execute-steps", type=int, default=3,
                    help="plan steps executed per prediction (3: a lower closed-loop median than 2 over 16 models, RESULTS.md)")
    ap.add_argument("--rollout-steps", type=int, default=60)
    ap.add_argument("--min-robot-z", type=float, default=0.0, help="policy table constraint (m)")
    ap.add_argument("--mode-select", default="consistent", choices=["consistent", "likely"])
    ap.add_argument("--mode-min-prob", type=float, default=0.3)
    ap.add_argument("--mode-switch-margin", type=float, default=None,
                    help="policy: switch to an allowed mode predicted closer to the goal by this many metres")
    ap.add_argument("--patience", type=int, default=40)
    ap.add_argument("--probe-samples", type=int, default=96)
    ap.add_argument("--seed", type=int, default=None,
                    help="seed of the data and, without --seeds, the one training seed (default: data 0, --seeds 0)")
    ap.add_argument("--seeds", default=None,
                    help="training seeds, comma-separated (default 0, or --seed when given): one model per head and "
                         "seed; with several, the headline figures pool each head's seeds (median over all their "
                         "pairs): single runs vary by more than some settings differ (RESULTS.md)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--jobs", type=int, default=2, help="models (head x training seed) trained in parallel, one process (and thread) each")
    ap.add_argument("--workdir", default=None, help="keep data and runs here (default: a temp dir); existing data is reused")
    ap.add_argument("--device", default="cpu", help="training device (closed loop and probes run on the CPU)")
    ap.add_argument("--amp", action=argparse.BooleanOptionalAction, default=False,
                    help="bf16 autocast when training on CUDA (off: the overfit check needs sub-millimetre fits)")
    ap.add_argument("--phase", default="all", choices=["all", "train", "eval"],
                    help="train: only train (checkpoints in WORKDIR/run_TAG); eval: only evaluate those checkpoints")
    ap.add_argument("--tag", default=None, help="run name (default: the head); one head per run when given")
    ap.add_argument("--quick", action="store_true", help="tiny settings for a smoke run")
    return ap


def main() -> int:
    args = build_parser().parse_args()
    args.velocity_feature = args.velocity_feature or args.history_tokens == 1  # the settings say what runs
    explicit_seed = args.seed is not None
    args.seed = 0 if args.seed is None else args.seed
    if args.quick:
        args.steps, args.train_episodes, args.heldout_episodes, args.probe_samples = 60, 2, 2, 16
        args.rollout_steps, args.patience = 10, 0
    import torch

    torch.set_num_threads(args.threads)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    work = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="defwam-learn-"))
    work.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    tr, ho = work / "train", work / "heldout"
    gen_s = 0.0
    if not (tr / "meta.json").exists():
        gen_s += make_data(tr, args.train_episodes, args.episode_steps, args.seed,
                           0.0 if args.noise_variants else args.action_noise, args.train_episodes, args.robot_points)
    for k in range(1, args.noise_variants + 1):  # noisy variants of the training episodes (same plans)
        if not (work / f"train_noise{k}" / "meta.json").exists():
            gen_s += make_data(work / f"train_noise{k}", args.train_episodes, args.episode_steps, args.seed,
                               args.action_noise, args.train_episodes, args.robot_points, noise_seed_offset=1000 * k)
    if not (ho / "meta.json").exists():
        gen_s += make_data(ho, args.heldout_episodes, args.episode_steps, args.seed + 10_000, 0.0, min(8, args.heldout_episodes),
                           args.robot_points)
    results = {}
    heads = [h for h in args.heads.split(",") if h]
    if args.tag or (args.seeds is None and explicit_seed):
        seeds = [args.seed]
    else:
        seeds = [int(x) for x in str(args.seeds or "0").split(",") if x != ""]
    runs = [(h, sd, args.tag or (h if len(seeds) == 1 else f"{h}_s{sd}")) for h in heads for sd in seeds]
    trained = {}
    if args.phase == "all" and args.jobs > 1 and len(runs) > 1 and not args.tag:
        trained = train_parallel(runs, work, args.jobs)  # one process per run, then evaluate here
    per_run = {}
    for head, sd, tag in runs:
        args.seed = sd  # the training seed (the data was made with the first --seed)
        if tag in trained or args.phase == "eval":  # trained by a child process, or earlier
            from defwam.model import load_checkpoint

            model, info = load_checkpoint(work / f"run_{tag}" / "checkpoint_last", device="cpu")
            if tag in trained:
                train_s, tinfo = trained[tag]["train_s"], {k: v for k, v in trained[tag].items() if k not in ("tag", "train_s")}
            else:
                train_s, tinfo = float("nan"), {"trained_on": info.get("train_config", {}).get("device")}
        else:
            model, train_s, tinfo = train_head(head, tr, work / f"run_{tag}", args)
            if args.phase == "train":
                print(json.dumps({"tag": tag, "train_s": round(train_s, 1), **tinfo}), flush=True)
                continue
        cl = closed_loop(model, tr, args)
        pr = probes(model, ho, args)
        per_run[tag] = (head, cl)
        results[tag] = {"overfit_final_over_init_median": cl["final_over_init_median"],
                        "grasp_success_rate": cl["grasp_success_rate"], **pr, "seed": sd,
                        "final_over_init": [round(v, 3) for v in cl["final_over_init"]],
                        "init_l2_cm": [round(100 * v, 2) for v in cl["init_l2"]],
                        "final_l2_cm": [round(100 * v, 2) for v in cl["final_l2"]],
                        "close_z_cm": [None if v is None else round(100 * v, 2) for v in cl["close_z"]],
                        "data_close_z_cm": [None if v is None else round(100 * v, 2) for v in cl["data_close_z"]],
                        "close_height_err_cm": cl["close_height_err_cm"],
                        "close_height_abs_err_cm": cl["close_height_abs_err_cm"],
                        "train_s": round(train_s, 1), "rollout_s": round(cl["rollout_s"], 1), **tinfo}
        r = results[tag]
        print(f"[{tag}] final/init median {r['overfit_final_over_init_median']:.3f}  grasp {r['grasp_success_rate']:.2f}  "
              f"goal-swap {r['goal_swap_sensitivity']:.3f}  velocity-dep {r['velocity_dependence']:.3f}  "
              f"motion {r['motion_cm']:.2f} cm (gt {r['motion_gt_cm']:.2f}, err {r['motion_err_cm']:.2f})  "
              f"first-close height err {_fmt(r['close_height_abs_err_cm'])} cm  "
              f"train {train_s:.0f} s  rollout {cl['rollout_s']:.0f} s", flush=True)
    pooled = {}  # per head over its seeds: pairs pooled (median over all seeds' pairs), probes averaged
    for head in heads:
        tags = [t for t, (h, _) in per_run.items() if h == head]
        if len(tags) > 1:
            ratios = [v for t in tags for v in per_run[t][1]["final_over_init"]]
            pooled[head] = {"overfit_final_over_init_median": float(np.median(ratios)),
                            "grasp_success_rate": float(np.mean([g for t in tags for g in per_run[t][1]["grasped"]])),
                            **{k: float(np.mean([results[t][k] for t in tags]))
                               for k in ("goal_swap_sensitivity", "velocity_dependence", "motion_err_cm")},
                            "runs": tags}
    print()
    print(f"{'run':<20}{'final/init med':>16}{'grasp':>8}{'goal-swap':>11}{'vel-dep':>9}{'motion err cm':>15}")
    for head, r in list(results.items()) + [(f"{h} (pooled)", r) for h, r in pooled.items()]:
        print(f"{head:<20}{r['overfit_final_over_init_median']:>16.3f}{r['grasp_success_rate']:>8.2f}"
              f"{r['goal_swap_sensitivity']:>11.3f}{r['velocity_dependence']:>9.3f}{r['motion_err_cm']:>15.2f}")
    out = {"bench": "learn", "device": "cpu", "threads": args.threads, "datagen_s": round(gen_s, 1),
           "total_s": round(time.perf_counter() - t_all, 1),
           "settings": {k: v for k, v in vars(args).items() if k not in ("workdir", "seed")}, "heads": results,
           "pooled": pooled}
    for head, r in list(results.items()) + list(pooled.items()):  # flat headline figures (pooled per head)
        for k in ("overfit_final_over_init_median", "goal_swap_sensitivity", "grasp_success_rate"):
            out[f"{k}_{head}"] = r[k]
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
