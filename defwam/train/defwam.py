"""DefWAM's training recipe: :func:`train` on a play dataset through the one loop (:func:`defwam.train.loop.fit`).

``train(TrainConfig(...), dataset_train, dataset_val, out_dir)`` takes any torch-style map dataset yielding the
sample dicts of ``defwam.data`` (``robot_hist`` (2, N_r, 3), ``scene_hist`` (2, N_s, 3), ``goal`` (N_g, 3),
``robot_flow`` (H, N_r, 3), ``scene_flow`` (H, N_s, 3), optional ``scene_valid`` (N_s,) / ``goal_valid`` (N_g,)
bool; other keys are ignored).

Recipe: AdamW (:func:`~defwam.train.loop.make_optimizer`), linear warm-up then cosine decay to
``min_lr_ratio * lr``, gradient-norm clipping, bf16 autocast on CUDA, augmentation by a random rotation about z
around the workspace centre plus a small xy translation of the WHOLE sample (history, goal, obstacle points and
flows transformed consistently; z and the table plane are kept), an optional EMA of the weights
(:class:`~defwam.train.ema.WeightEMA`), the validation loss as the ``checkpoint_best`` criterion and, for the
``wta`` head, optional classifier-only steps at the end (:func:`finetune_mode_head`). Batches and augmentations are
pure functions of (seed, step) and the global torch RNG state (dropout, drop path, order shuffles) is
checkpointed, so a resumed run equals an uninterrupted one on CPU.

Outputs under ``out_dir``: ``log.csv`` (one row per logged step; validation columns on validation steps),
``tb/`` (TensorBoard), ``curves.png`` (train / val loss), ``summary.json``, ``checkpoint_last/`` and
``checkpoint_best/`` (safetensors weights + optimizer state + RNG state + config.json with model, data and train
configs, step and code version; see ``defwam.model.checkpoint``), ``checkpoint_ema/`` with an EMA.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader

from defwam.model import DefWAM, DefWAMConfig
from defwam.model.checkpoint import load_optimizer_state, read_info, save_checkpoint

from .batches import augment_batch, to_device
from .config import TrainConfig
from .distributed import DDPLoss, distributed_setup
from .ema import WeightEMA
from .loop import Recipe, RunState, fit, make_optimizer, rng_state

__all__ = ["LOG_FIELDS", "DefWAMRecipe", "train", "evaluate", "finetune_mode_head"]

LOG_FIELDS = ["step", "lr", "loss", "loss_robot", "loss_scene", "robot_l2", "scene_l2", "grad_norm",
              "val_loss", "val_loss_robot", "val_loss_scene", "val_robot_l2", "val_scene_l2", "elapsed_s", "samples_per_s"]


def _check_sample(sample: dict, horizon: int) -> None:
    for k in ("robot_hist", "scene_hist", "goal", "robot_flow", "scene_flow"):
        if k not in sample:
            raise ValueError(f"training samples need key {k!r} (got {sorted(sample)})")
    if sample["robot_flow"].shape[0] != horizon or sample["scene_flow"].shape[0] != horizon:
        raise ValueError(f"sample flows have horizon {sample['robot_flow'].shape[0]}, model horizon is {horizon}")


def evaluate(model, dataset, cfg, device) -> dict:
    """Mean validation loss and parts over up to ``cfg.val_batches`` batches (dataset order, no augmentation)."""
    loader = DataLoader(dataset, batch_size=cfg.batch_size, shuffle=False, num_workers=cfg.num_workers)
    was = model.training
    model.eval()
    tot, n = {}, 0
    use_amp = cfg.amp and str(device).startswith("cuda")
    with torch.no_grad():
        for i, batch in enumerate(loader):
            if i >= cfg.val_batches:
                break
            batch = to_device(batch, device)
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=use_amp):
                loss, parts = model.loss(batch)
            bs = batch["robot_hist"].shape[0]
            for k, v in {"loss": float(loss), **parts}.items():
                tot[k] = tot.get(k, 0.0) + v * bs
            n += bs
    model.train(was)
    return {k: v / max(n, 1) for k, v in tot.items()}


class DefWAMRecipe(Recipe):
    """DefWAM through the loop: builds (or resumes) the model, AdamW, the EMA and, under torchrun, the DDP loss.

    config: a :class:`~defwam.train.config.TrainConfig` (on resume the checkpoint's model config wins);
    dataset_train: for the sample check and the mode-head finetune; out: the run directory;
    data_config: JSON-able description of the data (on resume default: the checkpoint's).
    """

    log_fields = LOG_FIELDS
    tensorboard = True

    def __init__(self, config: TrainConfig, dataset_train, out: Path, resume: bool = False,
                 data_config: dict | None = None):
        if not isinstance(config, TrainConfig):
            raise ValueError(f"config must be a TrainConfig, got {type(config).__name__}")
        if torch.device(config.device).type == "cuda" and not torch.cuda.is_available():
            raise ValueError("device 'cuda' requested but CUDA is not available")
        self.rank, self.world, self.device, self.own_group = distributed_setup(config.device)
        if config.batch_size % self.world:
            raise ValueError(f"batch_size {config.batch_size} must be divisible by the number of processes {self.world}")
        last_dir = out / "checkpoint_last"
        if resume:
            if not (last_dir / "config.json").is_file():
                raise FileNotFoundError(f"--resume: no checkpoint at {last_dir}")
            info = read_info(last_dir)
            mcfg = DefWAMConfig.from_dict(info["model_config"])
            if mcfg.to_dict() != config.model.to_dict():
                print(f"resume: using the checkpoint's model config (preset {mcfg.preset}), not the one passed",
                      file=sys.stderr)
                config = TrainConfig.from_dict({**config.to_dict(), "model": mcfg.to_dict()})
            self.start_step = int(info["step"])
            self.best_val = float(info.get("best_val", float("inf")))
            data_config = data_config if data_config is not None else info.get("data_config")
        self.config, self.out = config, out
        self.tensorboard = config.tensorboard
        self.amp, self.compile = config.amp, config.compile
        _check_sample(dataset_train[0], config.model.horizon)

        torch.manual_seed(config.seed)
        model = DefWAM(config.model)
        if resume:
            model.load_state_dict(load_file(str(last_dir / "model.safetensors"), device="cpu"), strict=True)
        model.to(self.device).train()
        self.model = model
        self.optimizer = make_optimizer(model, config.lr, config.weight_decay, config.betas)
        if resume:
            load_optimizer_state(last_dir, self.optimizer)
        if config.ema_decay > 0:
            saved = None
            if resume and (out / "checkpoint_ema" / "model.safetensors").is_file():
                saved = load_file(str(out / "checkpoint_ema" / "model.safetensors"), device="cpu")
            self.ema = WeightEMA(model, config.ema_decay, saved)
        self._loss = model.loss
        if self.world > 1:
            dev = self.device
            self._loss = DistributedDataParallel(DDPLoss(model), device_ids=[dev.index] if dev.type == "cuda" else None)
        self.center_xy = config.aug_center or config.model.center[:2]
        per_rank = config.batch_size // self.world
        self.aug_slice = (self.rank * per_rank, config.batch_size) if self.world > 1 else None
        self.extra = {"train_config": config.to_dict(), "data_config": data_config}

    def loss(self, batch, step):
        return self._loss(batch)

    def transform(self, batch, step):
        cfg = self.config
        if not cfg.augment:
            return batch
        return augment_batch(batch, cfg.seed, step, cfg.rot_max_deg, cfg.translate_max, self.center_xy,
                             sample_slice=self.aug_slice)

    def validate(self, dataset) -> dict:
        return evaluate(self.model, dataset, self.config, self.device)

    def save(self, target, extra, last):
        if self.ema is not None and last:  # the average first: a crash between the two leaves it ahead
            with self.ema.applied(self.model):
                save_checkpoint(self.out / "checkpoint_ema", self.model, extra={**extra, "ema_decay": self.config.ema_decay})
        save_checkpoint(target, self.model, extra=extra, optimizer=self.optimizer, rng=rng_state(self.device))

    def finish(self, state: RunState, dataset_train) -> None:
        cfg = self.config
        if (cfg.mode_finetune_steps and self.rank == 0 and state.step == cfg.steps
                and getattr(self.model, "mode_head", None) is not None):
            ft = finetune_mode_head(self.model, dataset_train, cfg.mode_finetune_steps,
                                    batch_size=max(1, cfg.batch_size // self.world), seed=cfg.seed, device=str(self.device))
            self.model.train()
            self.extra["mode_finetune"] = {"steps": int(cfg.mode_finetune_steps), **ft}
            state.checkpoint(state.last_dir, state.last_val)

    def summary(self, state: RunState) -> dict:
        return {**super().summary(state), "world_size": self.world}


def train(config, dataset_train, dataset_val=None, out_dir="runs/defwam", resume: bool = False,
          data_config: dict | None = None, stop_after: int | None = None, stop_check=None):
    """Train DefWAM.

    Args:
        config: a ``TrainConfig``.
        dataset_train: map-style dataset of sample dicts (see the module docstring).
        dataset_val: optional validation dataset (same format).
        out_dir: output directory (logs, plots, checkpoints).
        resume: continue from ``out_dir/checkpoint_last`` (model config, weights, optimizer, RNG and step come
            from it; ``config`` supplies the rest, e.g. a larger ``steps``).
        data_config: JSON-able description of the data, saved in checkpoints.
        stop_after: stop after this many steps of this call (writing ``checkpoint_last``), as if interrupted;
            the schedule still spans ``config.steps`` and ``resume=True`` continues (time-limited jobs).
        stop_check: optional callable ``(steps_done) -> bool`` asked after every step (single process only); True
            writes ``checkpoint_last`` at that step and returns, as ``stop_after`` does (a time budget, a signal).

    Data parallel: launched by ``torchrun --nproc-per-node N`` (``WORLD_SIZE`` > 1), every process runs this
    function; DistributedDataParallel averages gradients (NCCL on CUDA, each process on ``cuda:LOCAL_RANK``; gloo
    on the CPU). ``batch_size`` is the GLOBAL batch (divisible by N): every step each rank takes its slice of the
    same seeded global batch (with the same augmentation as a single process), so a step equals the
    single-process step whenever the loss normaliser is the same on every rank (equal valid point counts); the
    global RNG (drop path, shuffles) is reseeded per (seed, rank, step). Only rank 0 writes logs, TensorBoard,
    plots and checkpoints; resume reads ``checkpoint_last`` on every rank.
    Returns:
        (model, summary dict with ``step``, ``final_train_loss``, ``val`` (last validation), ``best_val``,
        ``out_dir``, ``world_size``).
    """
    out = Path(out_dir)
    recipe = DefWAMRecipe(config, dataset_train, out, resume=resume, data_config=data_config)
    out.mkdir(parents=True, exist_ok=True)
    if dataset_val is not None and len(dataset_val) == 0:
        dataset_val = None
    return fit(recipe, dataset_train, dataset_val, out, resume=resume, stop_after=stop_after, stop_check=stop_check)


def finetune_mode_head(model, dataset, steps: int, batch_size: int = 16, lr: float = 2e-3, seed: int = 0,
                       device: str = "cpu", log_every: int = 0) -> dict:
    """Train only the ``wta`` head's mode classifier (``mode_head``) for ``steps`` steps, everything else frozen.

    Joint WTA training leaves the classifier behind the hypotheses it picks between: its winner targets keep
    changing while the hypotheses move. Measured on bench/learn.py's 8 episodes (RESULTS.md): after 3,500 joint
    steps the most likely mode at the rest start was the wrong one in 3 of 8 episodes although the right one
    was 0.2-0.4 cm from the data at h = 2; 300 classifier-only steps made it 8 of 8. Returns {"loss_mode",
    "mode_acc"} of the last step. The model is left in eval mode on ``device``.
    """
    if getattr(model, "mode_head", None) is None:
        raise ValueError("finetune_mode_head needs a multimodal (head='wta') model")
    dev = torch.device(device)
    model.to(dev)
    was = {n: p.requires_grad for n, p in model.named_parameters()}
    params = []
    for n, p in model.named_parameters():
        p.requires_grad_(n.startswith("mode_head."))
        if p.requires_grad:
            params.append(p)
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=0.0)
    rng = np.random.default_rng([int(seed), 4711])
    model.train()
    parts: dict = {}
    try:
        for s in range(int(steps)):
            idx = rng.choice(len(dataset), size=min(batch_size, len(dataset)), replace=False)
            items = [dataset[int(j)] for j in idx]
            batch = to_device({k: torch.stack([it[k] for it in items]) for k in items[0]}, dev)
            loss, parts = model.loss(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if log_every and s % log_every == 0:
                print(f"mode finetune {s}: loss_mode {parts.get('loss_mode', float('nan')):.3f} "
                      f"acc {parts.get('mode_acc', float('nan')):.3f}", flush=True)
    finally:
        for n, p in model.named_parameters():
            p.requires_grad_(was[n])
        model.eval()
    return {k: float(parts[k]) for k in ("loss_mode", "mode_acc") if k in parts}
