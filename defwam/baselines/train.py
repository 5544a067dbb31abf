"""The diffusion baselines' training recipe (GC-DP3, SculptDiff) on the play dataset, run by the one training loop
(:func:`defwam.train.loop.fit`).

``defwam train --method gc-dp3|sculptdiff ...`` lands in :func:`run_cli` (its flags: :mod:`defwam.baselines.cli`);
from Python: ``train_baseline(BaselineTrainConfig(model=DiffusionConfig(...), ...), ds_train, ds_val, out_dir)``
with any map dataset of ``PlayDataset`` sample dicts (keys ``robot_hist``, ``scene_hist``, ``goal``,
``joints_hist``, ``grasp_hist``, ``action_joints (H, dof)``, ``action_grasp (H,)``; the dataset's ``horizon`` = the
model's H).

Recipe (DP3): AdamW (lr 1e-4 in DP3, weight decay 1e-6), linear warm-up + cosine decay, gradient clipping,
an EMA of the weights (power schedule 0.75, max 0.9999, :class:`~defwam.train.ema.ModuleEMA`) that is what
checkpoints hold for inference; denoising loss with ``diffusers``' DDPM noise schedule. Batches, noise and
timesteps are pure functions of (seed, step), so ``--resume`` continues the same stream (raw weights, EMA,
optimizer and RNG state are saved). The action normaliser (per-joint min / max over the training samples' joint
targets and states) is computed once at the start (``normalizer_samples`` samples) and saved in the weights.

SculptDiff: before the policy is trained, its PointBERT encoder is pretrained for ``pretrain_steps`` by
masked point modelling (Point-MAE style, :class:`~defwam.baselines.nets.PointMAE`) on the training
samples' scene clouds (frame t) and goal clouds (``out/pretrain/`` keeps its log and weights; a resumed run
reuses them). Then the whole network is trained, the encoder with ``encoder_lr_scale`` x the learning rate
(or frozen with ``freeze_encoder``).

Validation (every ``val_every`` steps, EMA weights, fixed noise): denoising loss on up to ``val_batches``
batches, and closed-form action errors of DDIM samples for up to ``val_sample_count`` samples:
``val_joint_err`` (mean |q_pred - q_true| over joints and the first ``execute_steps`` steps, radians) and
``val_grasp_acc``, beside the same errors of holding the current joints and grasp state
(``val_hold_joint_err``, ``val_hold_grasp_acc``: the figure to beat). ``checkpoint_best`` = lowest ``val_joint_err``
(without validation data: the final weights).

Outputs in ``out_dir``: ``log.csv``, ``curves.png``, ``summary.json``, ``checkpoint_last/``, ``checkpoint_best/``
(see :mod:`defwam.baselines.checkpoint`).
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch.utils.data import DataLoader

from defwam.config import Config
from defwam.data import PlayDataset
from defwam.train.batches import EpochItems, StepBatchSampler, to_device
from defwam.train.cli import add_method_arguments, dispatch_method, stamp_checkpoints
from defwam.train.ema import ModuleEMA
from defwam.train.loop import Recipe, RunState, fit, rng_state, train_step
from defwam.train.plans import check_extra
from defwam.policy.methods import method_names

from .checkpoint import load_baseline_checkpoint, load_train_state, save_baseline_checkpoint
from .cli import add_train_arguments as add_baseline_arguments
from .model import DiffusionConfig, GoalDiffusionPolicy
from .nets import PointMAE

__all__ = ["BaselineTrainConfig", "DiffusionRecipe", "DiffusionTraining", "TRAINING", "train_baseline", "pretrain_point_mae", "action_ranges",
           "evaluate", "run_cli", "LOG_FIELDS", "METHOD_CHOICES", "add_method_arguments", "add_baseline_arguments",
           "dispatch_method", "stamp_checkpoints"]

LOG_FIELDS = ["step", "lr", "loss", "loss_joints", "loss_grasp", "grad_norm", "ema_decay", "val_loss", "val_joint_err",
              "val_grasp_acc", "val_hold_joint_err", "val_hold_grasp_acc", "elapsed_s", "samples_per_s"]

METHOD_CHOICES = method_names()
"""The ``--method`` choices: every method in the registry (``defwam.policy.methods``)."""


@dataclass
class BaselineTrainConfig(Config):
    """Training options of a diffusion baseline (saved in every checkpoint).

    model: a :class:`~defwam.baselines.model.DiffusionConfig` (or its dict).
    steps: optimisation steps; batch_size: samples per step.
    lr: peak learning rate (AdamW); weight_decay: AdamW weight decay; betas: AdamW betas.
    warmup_steps: linear warm-up steps; min_lr_ratio: final cosine learning rate / lr.
    grad_clip: maximum gradient norm (0 = none).
    ema: keep an EMA of the weights (saved as the inference weights); ema_power, ema_max: its decay
        1 - (1 + step) ** -ema_power, capped at ema_max.
    val_every: validate every this many steps (and at the end; 0 = only at the end); val_batches: batches
        of the denoising validation loss; val_sample_count: samples whose actions are sampled for the action errors.
    execute_steps: plan steps compared in ``val_joint_err`` (the executed part, DP3: 8).
    ckpt_every: write checkpoint_last every this many steps (and at the end); log_every: CSV row interval.
    seed: initialisation, batches, noise; device: "cpu" | "cuda" | "cuda:N"; num_workers: DataLoader workers.
    normalizer_samples: training samples read to fit the per-joint action range.
    pretrain_steps: SculptDiff masked-point-modelling pretraining steps (0 = none; ignored for gc-dp3).
    pretrain_lr, pretrain_batch_size, mask_ratio: its learning rate, batch size (clouds) and masked share.
    encoder_lr_scale: SculptDiff encoder learning rate relative to ``lr`` after pretraining.
    freeze_encoder: SculptDiff: keep the pretrained encoder fixed.
    progress: tqdm progress bar.
    """

    model: object = None
    steps: int = 20000
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 1e-6
    betas: tuple = (0.95, 0.999)
    warmup_steps: int = 500
    min_lr_ratio: float = 0.0
    grad_clip: float = 1.0
    ema: bool = True
    ema_power: float = 0.75
    ema_max: float = 0.9999
    val_every: int = 500
    val_batches: int = 10
    val_sample_count: int = 32
    execute_steps: int = 8
    ckpt_every: int = 1000
    log_every: int = 10
    seed: int = 0
    device: str = "cpu"
    num_workers: int = 0
    normalizer_samples: int = 2048
    pretrain_steps: int = 0
    pretrain_lr: float = 1e-3
    pretrain_batch_size: int = 32
    mask_ratio: float = 0.6
    encoder_lr_scale: float = 0.1
    freeze_encoder: bool = False
    progress: bool = True

    def __post_init__(self):
        if self.model is None:
            self.model = DiffusionConfig()
        if isinstance(self.model, dict):
            self.model = DiffusionConfig.from_dict(self.model)
        if not isinstance(self.model, DiffusionConfig):
            raise ValueError(f"BaselineTrainConfig.model must be a DiffusionConfig, got {type(self.model).__name__}")
        for name in ("steps", "batch_size", "log_every", "val_batches", "val_sample_count", "execute_steps",
                     "normalizer_samples", "pretrain_batch_size"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"BaselineTrainConfig.{name} must be an int >= 1, got {v!r}")
        for name in ("warmup_steps", "val_every", "ckpt_every", "num_workers", "pretrain_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"BaselineTrainConfig.{name} must be an int >= 0, got {v!r}")
        for name in ("lr", "pretrain_lr", "ema_power"):
            if not getattr(self, name) > 0:
                raise ValueError(f"BaselineTrainConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if self.weight_decay < 0 or self.grad_clip < 0 or not 0 <= self.min_lr_ratio <= 1:
            raise ValueError(f"BaselineTrainConfig: weight_decay ({self.weight_decay}) and grad_clip ({self.grad_clip}) "
                             f"must be >= 0, min_lr_ratio ({self.min_lr_ratio}) in [0, 1]")
        if not 0 < self.ema_max < 1:
            raise ValueError(f"BaselineTrainConfig.ema_max must be in (0, 1), got {self.ema_max!r}")
        if not 0 < self.mask_ratio < 1:
            raise ValueError(f"BaselineTrainConfig.mask_ratio must be in (0, 1), got {self.mask_ratio!r}")
        if not self.encoder_lr_scale >= 0:
            raise ValueError(f"BaselineTrainConfig.encoder_lr_scale must be >= 0, got {self.encoder_lr_scale!r}")
        self.betas = tuple(float(b) for b in self.betas)
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"BaselineTrainConfig.betas must be two numbers in [0, 1), got {self.betas!r}")
        if not (self.device == "cpu" or self.device == "cuda" or self.device.startswith("cuda:")):
            raise ValueError(f"BaselineTrainConfig.device must be 'cpu', 'cuda' or 'cuda:N', got {self.device!r}")
        if self.execute_steps > self.model.horizon:
            raise ValueError(f"BaselineTrainConfig.execute_steps ({self.execute_steps}) exceeds the horizon ({self.model.horizon})")


# ---------------------------------------------------------------------- helpers
REQUIRED_KEYS = ("robot_hist", "scene_hist", "goal", "joints_hist", "grasp_hist", "action_joints", "action_grasp")


def check_sample(sample: dict, cfg) -> None:
    for k in REQUIRED_KEYS:
        if k not in sample:
            raise ValueError(f"baseline training samples need key {k!r} (got {sorted(sample)})")
    H, dof = tuple(sample["action_joints"].shape)
    if H != cfg.horizon:
        raise ValueError(f"samples have {H} action steps, the model horizon is {cfg.horizon} (PlayDataset(horizon=...))")
    if dof != cfg.dof:
        raise ValueError(f"samples have {dof} joints, the model dof is {cfg.dof}")


def action_ranges(dataset, max_samples: int = 2048):
    """Per-joint ``(lo, hi, delta_lo, delta_hi)`` (dof,) each: min / max over ``action_joints`` and
    ``joints_hist``, and over the offsets ``action_joints - joints_hist[-1]``, of up to ``max_samples`` evenly
    spaced samples."""
    n = len(dataset)
    idx = np.unique(np.linspace(0, n - 1, min(n, max_samples)).round().astype(int))
    r = [None] * 4
    for i in idx:
        s = dataset[int(i)]
        aj = torch.as_tensor(s["action_joints"]).float()
        jh = torch.as_tensor(s["joints_hist"]).float()
        q = torch.cat([aj, jh], 0)
        d = aj - jh[-1]
        for k, v in enumerate((q.min(0).values, q.max(0).values, d.min(0).values, d.max(0).values)):
            r[k] = v if r[k] is None else (torch.minimum if k % 2 == 0 else torch.maximum)(r[k], v)
    if not all(torch.isfinite(v).all() for v in r):
        raise ValueError("non-finite joint values in the training data")
    return tuple(r)


def evaluate(model, dataset, cfg: BaselineTrainConfig, device) -> dict:
    """Validation figures (module docstring) with fixed noise (generator seeded by ``cfg.seed``)."""
    was = model.training
    model.eval()
    g = torch.Generator().manual_seed(cfg.seed + 12345)
    losses = []
    loader = DataLoader(dataset, batch_size=cfg.batch_size, shuffle=False)
    with torch.no_grad():
        for i, b in enumerate(loader):
            if i >= cfg.val_batches:
                break
            loss, _ = model.loss(to_device(b, device), generator=g)
            losses.append(float(loss))
        n = len(dataset)
        idx = np.unique(np.linspace(0, n - 1, min(n, cfg.val_sample_count)).round().astype(int)).tolist()
        items = [dataset[i] for i in idx]
        b = to_device({k: torch.stack([torch.as_tensor(it[k]) for it in items]) for k in REQUIRED_KEYS}, device)
        q, grasp = model.predict_actions(b, generator=torch.Generator().manual_seed(cfg.seed))
        k = cfg.execute_steps
        true_q, true_g = b["action_joints"][:, :k].float(), b["action_grasp"][:, :k] > 0.5
        err = (q[:, :k] - true_q).abs().mean()
        acc = (grasp[:, :k] == true_g).float().mean()
        # reference: holding the current joints and grasp state
        hold_err = (b["joints_hist"][:, -1:].float() - true_q).abs().mean()
        hold_acc = ((b["grasp_hist"][:, -1:] > 0.5) == true_g).float().mean()
    model.train(was)
    return {"loss": float(np.mean(losses)) if losses else float("nan"), "joint_err": float(err), "grasp_acc": float(acc),
            "hold_joint_err": float(hold_err), "hold_grasp_acc": float(hold_acc)}


# ---------------------------------------------------------------------- pretraining
def pretrain_point_mae(encoder, dataset, cfg: BaselineTrainConfig, out_dir, device) -> dict:
    """Masked point modelling of ``encoder`` (a PointBERTEncoder) on scene (frame t) and goal clouds.

    Writes ``out_dir/pretrain_log.csv`` and ``out_dir/encoder.safetensors`` + ``pretrain.json``; when those
    exist already (a resumed run), loads the weights instead. Returns the pretraining summary dict.
    """
    out = Path(out_dir)
    done = out / "pretrain.json"
    if done.is_file() and (out / "encoder.safetensors").is_file():
        encoder.load_state_dict(load_file(str(out / "encoder.safetensors"), device="cpu"))
        return json.loads(done.read_text())
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed + 1)
    mae = PointMAE(encoder, mask_ratio=cfg.mask_ratio).to(device).train()
    opt = torch.optim.AdamW(mae.parameters(), lr=cfg.pretrain_lr, weight_decay=0.05)
    half = max(1, cfg.pretrain_batch_size // 2)  # each sample gives its scene (frame t) and its goal cloud
    sampler = StepBatchSampler(len(dataset), half, cfg.seed + 7, 0, cfg.pretrain_steps)
    sampler.with_epoch = True
    loader = DataLoader(EpochItems(dataset), batch_sampler=sampler, num_workers=cfg.num_workers)
    step_fn = train_step(mae, opt, device, grad_clip=1.0, loss_fn=lambda clouds, g: (mae.loss(clouds, generator=g), {}))
    t0 = time.perf_counter()
    rows, first = [], None
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.pretrain_steps, desc="pretrain (masked points)", dynamic_ncols=True, mininterval=1.0)
    for step, b in enumerate(loader):
        lr = cfg.pretrain_lr * min(1.0, (step + 1) / max(1, cfg.pretrain_steps // 10))
        for gr in opt.param_groups:
            gr["lr"] = lr
        scene = b["scene_hist"][:, 1].float()
        goal = b["goal"].float()
        n = min(scene.shape[1], goal.shape[1])
        clouds = torch.cat([scene[:, :n], goal[:, :n]], 0).to(device)
        clouds = (clouds - torch.tensor((0.5, 0.0, 0.2), device=device)) / 0.3
        loss, _, _ = step_fn(clouds, torch.Generator().manual_seed(cfg.seed * 7919 + step))
        v = float(loss)
        first = v if first is None else first
        if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.pretrain_steps:
            rows.append({"step": step + 1, "lr": lr, "loss": v, "elapsed_s": round(time.perf_counter() - t0, 3)})
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{v:.4f}", refresh=False)
    if bar is not None:
        bar.close()
    with open(out / "pretrain_log.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["step", "lr", "loss", "elapsed_s"])
        w.writeheader()
        w.writerows(rows)
    save_file({k: v.detach().cpu().contiguous() for k, v in encoder.state_dict().items()}, str(out / "encoder.safetensors"))
    summary = {"steps": cfg.pretrain_steps, "mask_ratio": cfg.mask_ratio, "first_loss": first,
               "final_loss": rows[-1]["loss"] if rows else None, "wall_s": time.perf_counter() - t0,
               "method": "Point-MAE-style masked point modelling on the play scenes (departure: SculptDiff uses a "
                         "ShapeNet-pretrained PointBERT)"}
    done.write_text(json.dumps(summary, indent=2))
    return summary


# ---------------------------------------------------------------------- the recipe
class DiffusionRecipe(Recipe):
    """A diffusion baseline through the loop: builds (or resumes, from ``out/checkpoint_last``) the policy network,
    fits the action normaliser and (SculptDiff) pretrains the encoder, AdamW with an encoder group at
    ``encoder_lr_scale``, the EMA. ``task``: recorded in every checkpoint (on resume default: the checkpoint's)."""

    log_fields = LOG_FIELDS
    best_key = "joint_err"
    progress_val = ("val_err", "joint_err", ".3f")
    curve_panels = (("loss", (("loss", "loss"), ("val_loss", "val_loss"))),
                    ("val joint error (rad)", (("val_joint_err", "val joint error (rad)"),)))

    def __init__(self, config: BaselineTrainConfig, dataset_train, out: Path, resume: bool = False,
                 data_config: dict | None = None, task: str | None = None, validated: bool = True):
        if not isinstance(config, BaselineTrainConfig):
            raise ValueError(f"config must be a BaselineTrainConfig, got {type(config).__name__}")
        if len(dataset_train) == 0:
            raise ValueError("the training dataset is empty")
        mcfg = config.model
        check_sample(dataset_train[0], mcfg)
        self.config, self.out, self.validated = config, out, validated
        self.progress_desc = f"train {mcfg.method}"
        device = self.device = torch.device(config.device)
        if device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError("device 'cuda' requested but CUDA is not available")
        last_dir = out / "checkpoint_last"

        torch.manual_seed(config.seed)
        model = GoalDiffusionPolicy(mcfg)
        pre_summary = opt_state = ema_state = None
        if resume:
            if not (last_dir / "config.json").is_file():
                raise FileNotFoundError(f"--resume: no checkpoint at {last_dir}")
            ema_model, info = load_baseline_checkpoint(last_dir)
            if ema_model.cfg.to_dict() != mcfg.to_dict():  # compared after defaults are filled in
                raise ValueError(f"resume: {last_dir} has a different model config than the one passed")
            raw, opt_state = load_train_state(last_dir)
            ema_state = ema_model.state_dict()
            if raw is not None:  # older runs lack the (unused) relative-frame range: take it from the EMA model
                raw = {**{k: v for k, v in ema_state.items() if k in ("delta_lo", "delta_hi")}, **raw}
            model.load_state_dict(raw if raw is not None else ema_state)
            self.start_step = int(info["step"])
            self.best_val = float(info.get("best_val") or float("inf"))
            pre_summary = info.get("pretrain")
            data_config = data_config if data_config is not None else info.get("data_config")
            task = task or info.get("task")
        else:
            model.set_normalizer(*action_ranges(dataset_train, config.normalizer_samples))
            if mcfg.method == "sculptdiff" and config.pretrain_steps > 0:
                pre_summary = pretrain_point_mae(model.point_encoder, dataset_train, config, out / "pretrain", device)
        model.to(device).train()
        self.model, self.pretrain = model, pre_summary

        enc_params = list(model.point_encoder.parameters()) if mcfg.method == "sculptdiff" else []
        enc_ids = {id(p) for p in enc_params}
        if config.freeze_encoder and enc_params:
            for p in enc_params:
                p.requires_grad_(False)
        rest = [p for p in model.parameters() if id(p) not in enc_ids]
        groups = [{"params": rest, "lr_scale": 1.0}]
        if enc_params and not config.freeze_encoder:
            scale = config.encoder_lr_scale if pre_summary else 1.0  # from scratch: full learning rate
            groups.append({"params": enc_params, "lr_scale": scale})
        self.optimizer = torch.optim.AdamW(groups, lr=config.lr, betas=config.betas, weight_decay=config.weight_decay)
        if opt_state is not None:
            self.optimizer.load_state_dict(opt_state)
        self.ema = ModuleEMA(model, config.ema_power, config.ema_max) if config.ema else None
        if self.ema is not None and ema_state is not None:
            self.ema.model.load_state_dict(ema_state)
        self.extra = {"task": task, "train_config": config.to_dict(), "data_config": data_config, "pretrain": pre_summary}

    def result(self):
        """The inference model: the EMA copy when kept, else the trained one."""
        return self.ema.model if self.ema is not None else self.model

    def loss(self, batch, step):
        g = torch.Generator().manual_seed(self.config.seed * 1_000_003 + 7 * step + 1)  # noise and timesteps
        return self.model.loss(batch, generator=g)

    def validate(self, dataset) -> dict:
        return evaluate(self.result(), dataset, self.config, self.device)

    def save(self, target, extra, last):
        save_baseline_checkpoint(target, self.result(), extra=extra, raw_state=self.model.state_dict() if last else None,
                                 optimizer=self.optimizer if last else None, rng=rng_state(self.device) if last else None)

    def finish(self, state: RunState, dataset_train) -> None:
        if not self.validated and not state.best_dir.exists() and state.step == self.config.steps:
            state.checkpoint(state.best_dir, None)

    def summary(self, state: RunState) -> dict:
        return {"method": self.config.model.method, "step": state.step, "final_train_loss": state.last_loss,
                "val": state.last_val, "best_val_joint_err": state.best_val if state.best_val < float("inf") else None,
                "pretrain": self.pretrain, "out_dir": str(state.out)}


def train_baseline(config: BaselineTrainConfig, dataset_train, dataset_val=None, out_dir="runs/gc-dp3",
                   resume: bool = False, data_config: dict | None = None, stop_after: int | None = None,
                   task: str | None = None, stop_check=None):
    """Train a diffusion baseline (module docstring) through the one loop. Returns ``(model with EMA weights,
    summary)``; summary: ``method``, ``step``, ``final_train_loss``, ``val``, ``best_val_joint_err`` (lowest val
    joint error), ``pretrain``, ``out_dir``. ``stop_after`` / ``stop_check``: as for ``defwam.train.train`` (a
    time-limited slice that ``resume=True`` continues exactly)."""
    if dataset_val is not None and len(dataset_val) == 0:
        dataset_val = None
    out = Path(out_dir)
    recipe = DiffusionRecipe(config, dataset_train, out, resume=resume, data_config=data_config, task=task,
                             validated=dataset_val is not None)
    out.mkdir(parents=True, exist_ok=True)
    return fit(recipe, dataset_train, dataset_val, out, resume=resume, stop_after=stop_after, stop_check=stop_check)


class DiffusionTraining:
    """The baselines' training plan (``Method.training``; see :mod:`defwam.train.plans`): a campaign's ``model``
    fields are :class:`~defwam.baselines.model.DiffusionConfig` fields over ``MODEL_BASE``, its ``train`` fields
    :class:`BaselineTrainConfig` fields (``pretrain_steps``, ``ema``, ``encoder_lr_scale``, ...); ``defaults``: DP3's
    learning rate and cosine floor, 8 executed steps per sampled plan. The joint dimension comes from the data."""

    defaults = {"lr": 1e-4, "min_lr_ratio": 0.0, "execute_steps": 8}
    MODEL_BASE = {"preset": "tiny"}

    def model_config(self, method, fields: dict) -> DiffusionConfig:
        if fields.get("method", method.name) != method.name:
            raise ValueError(f"model.method is {fields['method']!r}, the campaign's method is {method.name!r}")
        return DiffusionConfig.from_dict({**self.MODEL_BASE, **fields, "method": method.name})

    def horizon(self, model_cfg: DiffusionConfig) -> int:
        return int(model_cfg.horizon)

    def train_config(self, model_cfg, *, steps, batch_size, lr, warmup_steps, min_lr_ratio, seed, device, augment,
                     ema_decay, extra=None) -> BaselineTrainConfig:
        if augment:
            raise ValueError("augment: the rotation / translation augmentation is DefWAM's (joint-space actions do "
                             "not rotate with the points)")
        if ema_decay:
            raise ValueError("ema_decay is DefWAM's weight average; the baselines keep DP3's (train fields ema, "
                             "ema_power, ema_max)")
        kw = {"execute_steps": min(8, model_cfg.horizon), **check_extra(BaselineTrainConfig, extra)}
        return BaselineTrainConfig(model=model_cfg, steps=steps, batch_size=batch_size, lr=lr, warmup_steps=warmup_steps,
                                   min_lr_ratio=min_lr_ratio, val_every=0, ckpt_every=0, log_every=50, seed=seed,
                                   device=device, progress=False, **kw)

    def fit(self, train_cfg, dataset, out_dir, *, resume, stop_check=None, data_config=None, task=None):
        dof = int(dataset[0]["action_joints"].shape[1])  # the task's robot: gripper 8, paddle 7
        if train_cfg.model.dof != dof:
            train_cfg = train_cfg.replace(model=train_cfg.model.replace(dof=dof))
        return train_baseline(train_cfg, dataset, None, out_dir, resume=resume, data_config=data_config, task=task,
                              stop_check=stop_check)


TRAINING = DiffusionTraining()
"""The plan of ``gc-dp3`` and ``sculptdiff`` (``Method.training``)."""


# ---------------------------------------------------------------------- CLI (through `defwam train --method`)
def run_cli(args) -> int:
    """``defwam train --method gc-dp3|sculptdiff``: PlayDataset(horizon=--action-horizon) -> train_baseline."""
    if getattr(args, "threads", None):
        torch.set_num_threads(args.threads)
    root = Path(args.data)
    if not root.is_dir():
        raise FileNotFoundError(f"--data: no such directory: {root}")
    for name in ("steps", "batch_size", "action_horizon", "inference_steps", "train_timesteps"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.pretrain_steps < 0:
        raise ValueError(f"--pretrain-steps must be >= 0, got {args.pretrain_steps}")
    kw = dict(horizon=args.action_horizon, num_scene_points=args.num_scene_points, num_goal_points=args.num_goal_points,
              seed=args.seed, visible_only=bool(getattr(args, "visible_only", False)))
    learn = {k: getattr(args, k) for k in ("goal_final_prob", "goal_release_prob", "rest_start", "history_dropout")
             if getattr(args, k, None) is not None}  # the same goal relabelling / history options as DefWAM's run
    ds_train = PlayDataset(root, "train", **kw, **learn)
    ds_val = PlayDataset(root, "val", **kw, **({"rest_start": learn["rest_start"]} if "rest_start" in learn else {}))
    if len(ds_train) == 0:
        raise ValueError(f"{root}: no training samples with horizon {args.action_horizon} (episodes too short?)")
    dof = int(ds_train[0]["action_joints"].shape[1])
    mcfg = DiffusionConfig(method=args.method, preset=args.preset, dof=dof, horizon=args.action_horizon,
                           num_inference_steps=args.inference_steps, num_train_timesteps=args.train_timesteps,
                           action_frame=args.action_frame)
    cfg = BaselineTrainConfig(model=mcfg, steps=args.steps, batch_size=args.batch_size,
                              lr=args.baseline_lr if args.baseline_lr is not None else args.lr,
                              warmup_steps=args.warmup_steps, val_every=args.val_every, val_batches=args.val_batches,
                              ckpt_every=args.ckpt_every, log_every=args.log_every, seed=args.seed, device=args.device,
                              num_workers=args.workers, pretrain_steps=args.pretrain_steps if args.method == "sculptdiff" else 0,
                              freeze_encoder=args.freeze_encoder, ema=not args.no_ema, progress=not args.no_progress,
                              execute_steps=min(8, args.action_horizon))
    meta = getattr(ds_train, "meta", None) or {}
    data_config = {"root": str(root.resolve()), **ds_train.cfg.to_dict(), "meta": meta}
    data_config.pop("split", None)
    print(f"train {args.method}: {len(ds_train)} samples, val: {len(ds_val)} samples, preset {args.preset}, "
          f"H={args.action_horizon}, dof={dof}, device {args.device}")
    _, summary = train_baseline(cfg, ds_train, ds_val if len(ds_val) else None, args.out, resume=args.resume,
                                data_config=json.loads(json.dumps(data_config, default=str)),
                                stop_after=args.stop_after, task=meta.get("task"))
    print(json.dumps(summary))
    return 0
