"""``defwam train``: train DefWAM on a play dataset.

    defwam train --data DIR --out DIR [--preset tiny|small|base] [--steps N] [--batch-size B]
                 [--device cpu|cuda] [--resume] ...

Also usable from Python: ``train(TrainConfig(...), dataset_train, dataset_val, out_dir)`` with any torch-style
map dataset yielding the sample dicts of ``defwam.data`` (``robot_hist`` (2, N_r, 3), ``scene_hist`` (2, N_s, 3),
``goal`` (N_g, 3), ``robot_flow`` (H, N_r, 3), ``scene_flow`` (H, N_s, 3), optional ``scene_valid`` (N_s,) /
``goal_valid`` (N_g,) bool; other keys are ignored).

Training: AdamW, linear warm-up then cosine decay to ``min_lr_ratio * lr``, gradient-norm clipping, bf16
autocast on CUDA, augmentation by a random rotation about z around the workspace centre plus a small xy
translation of the WHOLE sample (history, goal, obstacle points and flows transformed consistently; z and the
table plane are kept). Batches and augmentations are pure functions of (seed, step) and the global torch RNG
state (dropout, drop path, order shuffles) is checkpointed, so a resumed run equals an uninterrupted one on CPU.

Outputs under ``out_dir``: ``log.csv`` (one row per logged step; validation columns on validation steps),
``tb/`` (TensorBoard), ``curves.png`` (train / val loss), ``checkpoint_last/`` and ``checkpoint_best/``
(safetensors weights + optimizer state + RNG state + config.json with model, data and train configs, step and
code version; see ``defwam.model.checkpoint``).
"""

from __future__ import annotations

import argparse

LOG_FIELDS = ["step", "lr", "loss", "loss_robot", "loss_scene", "robot_l2", "scene_l2", "grad_norm",
              "val_loss", "val_loss_robot", "val_loss_scene", "val_robot_l2", "val_scene_l2", "elapsed_s", "samples_per_s"]


def _train_config_cls():
    from dataclasses import dataclass, field

    from defwam.config import Config
    from defwam.model.config import DefWAMConfig

    @dataclass
    class TrainConfig(Config):
        """Training options (saved in every checkpoint).

        Attributes:
            model: the DefWAM model configuration.
            steps: total optimisation steps.
            batch_size: samples per step.
            lr: peak learning rate (AdamW).
            weight_decay: AdamW decoupled weight decay.
            betas: AdamW betas.
            warmup_steps: linear warm-up steps (capped at ``steps``).
            min_lr_ratio: final learning rate of the cosine decay, as a fraction of ``lr``.
            grad_clip: maximum global gradient norm (0 = no clipping).
            val_every: validate every this many steps (and at the end); 0 = only at the end.
            val_batches: maximum validation batches per validation (taken in dataset order).
            ckpt_every: write ``checkpoint_last`` every this many steps (and at the end).
            log_every: write a CSV / TensorBoard row every this many steps.
            seed: seed of initialisation, batch sampling, augmentation and the global RNG.
            device: "cpu", "cuda" or "cuda:N".
            amp: bf16 autocast on CUDA (ignored on CPU).
            compile: ``torch.compile`` the backbone's per-level dense work (``PTv3.compile_blocks``; shapes vary per
                batch, so it is compiled with dynamic shapes); off by default (compile time; CPU needs a C++ compiler).
            num_workers: DataLoader worker processes.
            augment: enable the rotation / translation augmentation.
            rot_max_deg: rotation about z drawn uniformly in [-rot_max_deg, rot_max_deg] degrees.
            translate_max: xy translation drawn uniformly in [-translate_max, translate_max] metres per axis.
            aug_center: (x, y) rotation centre in metres (None = the model's workspace centre).
            tensorboard: write TensorBoard event files.
            progress: show a tqdm progress bar.
            ema_decay: keep an exponential moving average of the weights with this decay per step (0 = none);
                written beside ``checkpoint_last`` as ``checkpoint_ema`` (a complete model checkpoint, loadable
                like any other) and resumed exactly. The average starts at step 0 with bias correction
                (decay_t = min(ema_decay, (1 + t) / (10 + t))), as timm's ModelEmaV2 with warm-up.
            mode_finetune_steps: ``wta`` head: after the last step, this many classifier-only steps
                (:func:`finetune_mode_head`; checkpoint_last is written again); 0 = none.
        """

        model: DefWAMConfig = field(default_factory=DefWAMConfig)
        steps: int = 20000
        batch_size: int = 16
        lr: float = 1e-3
        weight_decay: float = 0.05
        betas: tuple = (0.9, 0.999)
        warmup_steps: int = 500
        min_lr_ratio: float = 0.01
        grad_clip: float = 1.0
        val_every: int = 500
        val_batches: int = 20
        ckpt_every: int = 1000
        log_every: int = 10
        seed: int = 0
        device: str = "cpu"
        amp: bool = True
        compile: bool = False
        num_workers: int = 0
        augment: bool = True
        rot_max_deg: float = 45.0
        translate_max: float = 0.05
        aug_center: tuple | None = None
        tensorboard: bool = True
        progress: bool = True
        mode_finetune_steps: int = 0
        ema_decay: float = 0.0

        def __post_init__(self):
            if isinstance(self.model, dict):
                self.model = DefWAMConfig.from_dict(self.model)
            if not isinstance(self.model, DefWAMConfig):
                raise ValueError(f"model must be a DefWAMConfig, got {type(self.model).__name__}")
            for name in ("steps", "batch_size"):
                v = getattr(self, name)
                if not isinstance(v, int) or v < 1:
                    raise ValueError(f"{name} must be an int >= 1, got {v!r}")
            for name in ("warmup_steps", "val_every", "ckpt_every", "num_workers", "mode_finetune_steps"):
                v = getattr(self, name)
                if not isinstance(v, int) or v < 0:
                    raise ValueError(f"{name} must be an int >= 0, got {v!r}")
            for name in ("log_every", "val_batches"):
                v = getattr(self, name)
                if not isinstance(v, int) or v < 1:
                    raise ValueError(f"{name} must be an int >= 1, got {v!r}")
            if not self.lr > 0:
                raise ValueError(f"lr must be > 0, got {self.lr!r}")
            if self.weight_decay < 0:
                raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay!r}")
            self.betas = tuple(float(b) for b in self.betas)
            if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
                raise ValueError(f"betas must be two numbers in [0, 1), got {self.betas!r}")
            if not 0 <= self.min_lr_ratio <= 1:
                raise ValueError(f"min_lr_ratio must be in [0, 1], got {self.min_lr_ratio!r}")
            if not 0 <= self.ema_decay < 1:
                raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay!r}")
            if self.grad_clip < 0:
                raise ValueError(f"grad_clip must be >= 0, got {self.grad_clip!r}")
            if not 0 <= self.rot_max_deg <= 180:
                raise ValueError(f"rot_max_deg must be in [0, 180], got {self.rot_max_deg!r}")
            if self.translate_max < 0:
                raise ValueError(f"translate_max must be >= 0, got {self.translate_max!r}")
            if self.aug_center is not None:
                self.aug_center = tuple(float(c) for c in self.aug_center)
                if len(self.aug_center) != 2:
                    raise ValueError(f"aug_center must be (x, y) or None, got {self.aug_center!r}")
            if not (self.device == "cpu" or self.device == "cuda" or self.device.startswith("cuda:")):
                raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:N', got {self.device!r}")

    return TrainConfig


_TC = None


def __getattr__(name):  # TrainConfig is built lazily so that importing this module stays argparse-only
    global _TC
    if name == "TrainConfig":
        if _TC is None:
            _TC = _train_config_cls()
        return _TC
    raise AttributeError(f"module 'defwam.train' has no attribute {name!r}")


# ---------------------------------------------------------------------- helpers
def lr_at(step: int, cfg) -> float:
    """Learning rate for optimisation step ``step`` (0-based): linear warm-up, then cosine to min_lr_ratio."""
    import math

    warm = min(cfg.warmup_steps, cfg.steps)
    if warm > 0 and step < warm:
        return cfg.lr * (step + 1) / warm
    span = max(1, cfg.steps - warm)
    prog = min(1.0, (step - warm) / span)
    lo = cfg.lr * cfg.min_lr_ratio
    return lo + 0.5 * (cfg.lr - lo) * (1.0 + math.cos(math.pi * prog))


class StepBatchSampler:
    """Batch indices as a pure function of (seed, step): consecutive slices of per-epoch permutations."""

    def __init__(self, n: int, batch_size: int, seed: int, start_step: int, end_step: int, rank: int = 0,
                 world_size: int = 1):
        if n < 1:
            raise ValueError("the training dataset is empty")
        if world_size < 1 or not 0 <= rank < world_size or batch_size % world_size:
            raise ValueError(f"batch_size {batch_size} must be divisible by world_size {world_size} (rank {rank})")
        self.n, self.b, self.seed, self.start, self.end = n, batch_size, seed, start_step, end_step
        self.rank, self.world = rank, world_size  # data parallel: each rank yields its slice of the global batch
        self._perm_epoch, self._perm = -1, None
        self.with_epoch = False  # yield (index, epoch) pairs, for datasets wrapped in _EpochItems

    def _perm_for(self, epoch: int):
        import torch

        if epoch != self._perm_epoch:
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
            self._perm, self._perm_epoch = torch.randperm(self.n, generator=g), epoch
        return self._perm

    def indices(self, step: int) -> list[int]:
        return [i for i, _ in self.indices_with_epoch(step)]

    def indices_with_epoch(self, step: int) -> list[tuple[int, int]]:
        """(sample index, epoch) for every item of batch ``step``."""
        out = []
        for pos in range(step * self.b, (step + 1) * self.b):
            epoch, i = divmod(pos, self.n)
            out.append((int(self._perm_for(epoch)[i]), epoch))
        return out

    def __iter__(self):
        per = self.b // self.world
        lo = self.rank * per
        for s in range(self.start, self.end):
            items = self.indices_with_epoch(s)[lo: lo + per]
            yield items if self.with_epoch else [i for i, _ in items]

    def __len__(self) -> int:
        return max(0, self.end - self.start)


class _EpochItems:
    """Map-style view indexed by (index, epoch) that sets the dataset's subsampling epoch per item.

    DataLoader workers hold their own copies of the dataset, so calling ``set_epoch`` on the main process's
    copy never reached them (point subsets stayed at epoch 0 with ``num_workers > 0``); carrying the epoch
    with each index makes every worker, and the main process, draw the subsets of the right epoch.
    """

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key):
        i, epoch = key
        self.dataset.set_epoch(int(epoch))
        return self.dataset[int(i)]


POSITION_KEYS = ("robot_hist", "scene_hist", "goal", "obstacle")
FLOW_KEYS = ("robot_flow", "scene_flow")


def augment_batch(batch: dict, seed: int, step: int, rot_max_deg: float, translate_max: float, center_xy,
                  sample_slice: tuple | None = None) -> dict:
    """Rotate every sample about the vertical axis through ``center_xy`` and shift it in xy (seeded by step).

    Positions p (any of ``POSITION_KEYS``, (B, ..., 3)) map to R (p - c) + c + t; flows (``FLOW_KEYS``) to R f.
    ``sample_slice=(start, total)``: ``batch`` holds samples start.. of a global batch of ``total`` (data-parallel
    ranks), so each sample gets the same transform as in a single-process run.
    """
    import math

    import torch

    b = batch["robot_hist"].shape[0]
    lo, total = (0, b) if sample_slice is None else (int(sample_slice[0]), int(sample_slice[1]))
    g = torch.Generator().manual_seed(seed * 7_919 + 104_729 * step + 1)
    ang = ((torch.rand(total, generator=g) * 2 - 1) * math.radians(rot_max_deg))[lo: lo + b]
    tr = ((torch.rand(total, 2, generator=g) * 2 - 1) * translate_max)[lo: lo + b]
    dev = batch["robot_hist"].device
    cos, sin = torch.cos(ang), torch.sin(ang)
    rot = torch.zeros(b, 3, 3)
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = cos, -sin, sin, cos, 1.0
    rot = rot.to(dev)
    c = torch.tensor([center_xy[0], center_xy[1], 0.0], device=dev)
    t = torch.cat([tr, torch.zeros(b, 1)], dim=1).to(dev)
    out = dict(batch)
    for k in POSITION_KEYS:
        if k in batch:
            x = batch[k].float()
            shape = x.shape
            x = x.reshape(b, -1, 3)
            out[k] = (torch.bmm(x - c, rot.transpose(1, 2)) + c + t[:, None]).reshape(shape)
    for k in FLOW_KEYS:
        if k in batch:
            x = batch[k].float()
            shape = x.shape
            out[k] = torch.bmm(x.reshape(b, -1, 3), rot.transpose(1, 2)).reshape(shape)
    return out


def make_optimizer(model, lr: float, weight_decay: float, betas=(0.9, 0.999)):
    """AdamW with decoupled weight decay on matrices only (biases, norms and embeddings undecayed)."""
    import torch

    decay, no_decay = [], []
    for name, p in model.named_parameters():
        (no_decay if p.ndim < 2 or "embedding" in name else decay).append(p)
    # fused: one multi-tensor kernel for the update (CPU and CUDA, torch >= 2.4) instead of ~10 ops per tensor
    return torch.optim.AdamW([{"params": decay, "weight_decay": weight_decay},
                              {"params": no_decay, "weight_decay": 0.0}], lr=lr, betas=tuple(betas), fused=True)


def train_step(model, opt, device, amp: bool = False, compile: bool = False, grad_clip: float = 1.0,
               loss_fn=None):
    """The optimisation step of the training loop as a callable ``step(batch) -> (loss, parts, grad_norm)``.

    ``loss`` and ``grad_norm`` are detached 0-dim tensors on ``device`` (reading them is the caller's host
    sync); ``parts`` is what ``DefWAM.loss`` returns. ``amp``: bf16 autocast (CUDA only). ``compile``: compile
    the backbone's per-level dense work with ``torch.compile`` (see ``PTv3.compile_blocks``). ``loss_fn(batch)``
    defaults to ``model.loss`` (pass a DistributedDataParallel wrapper's forward for DDP, see ``train``).
    """
    import torch

    device = torch.device(device)
    use_amp = bool(amp) and device.type == "cuda"
    if compile:
        core = getattr(model, "module", model)
        core.backbone.compile_blocks()
    loss_fn = loss_fn or model.loss
    params = [p for p in model.parameters() if p.requires_grad]
    clip = float(grad_clip) if grad_clip and grad_clip > 0 else float("inf")

    def step(batch):
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=use_amp):
            loss, parts = loss_fn(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gn = torch.nn.utils.clip_grad_norm_(params, clip)  # foreach by default on CUDA
        opt.step()
        return loss.detach(), parts, gn.detach()

    return step


def _to_device(batch: dict, device) -> dict:
    import torch

    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}


def _check_sample(sample: dict, horizon: int) -> None:
    for k in ("robot_hist", "scene_hist", "goal", "robot_flow", "scene_flow"):
        if k not in sample:
            raise ValueError(f"training samples need key {k!r} (got {sorted(sample)})")
    if sample["robot_flow"].shape[0] != horizon or sample["scene_flow"].shape[0] != horizon:
        raise ValueError(f"sample flows have horizon {sample['robot_flow'].shape[0]}, model horizon is {horizon}")


def _rng_state(device) -> dict:
    import torch

    s = {"torch_cpu": torch.get_rng_state()}
    if str(device).startswith("cuda") and torch.cuda.is_available():
        s["torch_cuda"] = torch.cuda.get_rng_state(torch.device(device))
    return s


def _set_rng_state(state: dict, device) -> None:
    import torch

    if "torch_cpu" in state:
        torch.set_rng_state(state["torch_cpu"])
    if "torch_cuda" in state and str(device).startswith("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["torch_cuda"], torch.device(device))


def plot_curves(csv_path, png_path) -> None:
    """PNG of train loss (every logged step) and validation loss from ``log.csv``."""
    import csv

    try:
        import matplotlib
    except ImportError:  # a bare GPU image: the CSV log has the same numbers
        return
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps, loss, vsteps, vloss = [], [], [], []
    with open(csv_path, newline="") as f:
        for row in csv.DictReader(f):
            if row.get("loss"):
                steps.append(int(row["step"]))
                loss.append(float(row["loss"]))
            if row.get("val_loss"):
                vsteps.append(int(row["step"]))
                vloss.append(float(row["val_loss"]))
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    if steps:
        ax.plot(steps, loss, label="train", lw=1)
    if vsteps:
        ax.plot(vsteps, vloss, "o-", label="val", lw=1.5, ms=3)
    ax.set_xlabel("step")
    ax.set_ylabel("Huber flow loss")
    if any(v > 0 for v in loss + vloss):
        ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(png_path)
    plt.close(fig)


def evaluate(model, dataset, cfg, device) -> dict:
    """Mean validation loss and parts over up to ``cfg.val_batches`` batches (dataset order, no augmentation)."""
    import torch
    from torch.utils.data import DataLoader

    loader = DataLoader(dataset, batch_size=cfg.batch_size, shuffle=False, num_workers=cfg.num_workers)
    was = model.training
    model.eval()
    tot, n = {}, 0
    use_amp = cfg.amp and str(device).startswith("cuda")
    with torch.no_grad():
        for i, batch in enumerate(loader):
            if i >= cfg.val_batches:
                break
            batch = _to_device(batch, device)
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=use_amp):
                loss, parts = model.loss(batch)
            bs = batch["robot_hist"].shape[0]
            for k, v in {"loss": float(loss), **parts}.items():
                tot[k] = tot.get(k, 0.0) + v * bs
            n += bs
    model.train(was)
    return {k: v / max(n, 1) for k, v in tot.items()}


def _distributed_setup(device_str: str):
    """(rank, world_size, device, initialised_here) from the torchrun environment (WORLD_SIZE, RANK, LOCAL_RANK).

    world_size 1 (no torchrun): nothing happens. Otherwise the default process group is initialised (unless it
    already is): NCCL on CUDA, with each process on ``cuda:LOCAL_RANK``; gloo on the CPU."""
    import os

    import torch

    device = torch.device(device_str)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1, device, False
    import torch.distributed as dist

    rank = int(os.environ["RANK"])
    if device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", rank)))
        torch.cuda.set_device(device)
    mine = False
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
        mine = True
    if dist.get_world_size() != world or dist.get_rank() != rank:
        raise RuntimeError(f"process group (rank {dist.get_rank()}/{dist.get_world_size()}) does not match "
                           f"RANK={rank} WORLD_SIZE={world}")
    return rank, world, device, mine


def _rank_step_seed(seed: int, rank: int, step: int) -> int:
    """Global-RNG seed of (seed, rank, step) for data-parallel runs (drop path, order shuffles): per rank, and
    resumable without saving every rank's RNG state."""
    return (seed * 1_000_003 + 104_729 * step + 7_919 * rank + 17) % (2**63)


# ---------------------------------------------------------------------- train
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
        ``out_dir``).
    """
    import csv
    import json
    import time
    from pathlib import Path

    import torch
    from torch.utils.data import DataLoader

    from defwam.model import DefWAM
    from defwam.model.checkpoint import (load_optimizer_state, load_rng_state, read_info, save_checkpoint)
    from safetensors.torch import load_file

    TrainConfig = __getattr__("TrainConfig")
    if not isinstance(config, TrainConfig):
        raise ValueError(f"config must be a TrainConfig, got {type(config).__name__}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if torch.device(config.device).type == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested but CUDA is not available")
    rank, world, device, own_group = _distributed_setup(config.device)
    is_main = rank == 0
    if config.batch_size % world:
        raise ValueError(f"batch_size {config.batch_size} must be divisible by the number of processes {world}")
    last_dir, best_dir = out / "checkpoint_last", out / "checkpoint_best"

    start_step, best_val = 0, float("inf")
    if resume:
        if not (last_dir / "config.json").is_file():
            raise FileNotFoundError(f"--resume: no checkpoint at {last_dir}")
        info = read_info(last_dir)
        from defwam.model import DefWAMConfig

        mcfg = DefWAMConfig.from_dict(info["model_config"])
        if mcfg.to_dict() != config.model.to_dict():
            import sys

            print(f"resume: using the checkpoint's model config (preset {mcfg.preset}), not the one passed",
                  file=sys.stderr)
            config = TrainConfig.from_dict({**config.to_dict(), "model": mcfg.to_dict()})
        start_step = int(info["step"])
        best_val = float(info.get("best_val", float("inf")))
        data_config = data_config if data_config is not None else info.get("data_config")
    _check_sample(dataset_train[0], config.model.horizon)
    if dataset_val is not None and len(dataset_val) == 0:
        dataset_val = None

    torch.manual_seed(config.seed)
    model = DefWAM(config.model)
    if resume:
        model.load_state_dict(load_file(str(last_dir / "model.safetensors"), device="cpu"), strict=True)
    model.to(device).train()
    opt = make_optimizer(model, config.lr, config.weight_decay, config.betas)
    if resume:
        load_optimizer_state(last_dir, opt)
    ema = None
    if config.ema_decay > 0:
        ema = {k: v.detach().clone().float() for k, v in model.state_dict().items()}
        if resume and (out / "checkpoint_ema" / "model.safetensors").is_file():
            saved = load_file(str(out / "checkpoint_ema" / "model.safetensors"), device="cpu")
            ema = {k: saved[k].to(device).float() for k in ema}
        live_sd = model.state_dict()
        keys = [k for k, v in live_sd.items() if v.is_floating_point() and v.dtype == torch.float32]
        ema_dst, ema_src = [ema[k] for k in keys], [live_sd[k] for k in keys]
    loss_fn = model.loss
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        class _Loss(torch.nn.Module):  # DDP hooks run through forward(): forward = DefWAM.loss
            def __init__(self, m):
                super().__init__()
                self.m = m

            def forward(self, batch):
                return self.m.loss(batch)

        loss_fn = DistributedDataParallel(_Loss(model), device_ids=[device.index] if device.type == "cuda" else None)
    step_fn = train_step(model, opt, device, amp=config.amp, compile=config.compile, grad_clip=config.grad_clip,
                         loss_fn=loss_fn)

    csv_path = out / "log.csv"
    rows = []
    if is_main and resume and csv_path.is_file():  # keep rows up to the resumed step (a crash may have logged beyond it)
        with open(csv_path, newline="") as f:
            rows = [r for r in csv.DictReader(f) if int(r["step"]) <= start_step]
    if is_main:
        with open(csv_path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=LOG_FIELDS)
            w.writeheader()
            w.writerows({k: r.get(k, "") for k in LOG_FIELDS} for r in rows)
    writer = None
    if config.tensorboard and is_main:
        try:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(out / "tb"), purge_step=start_step + 1 if resume else None)
        except ImportError:  # pragma: no cover - tensorboard is a dependency
            writer = None

    sampler = StepBatchSampler(len(dataset_train), config.batch_size, config.seed, start_step, config.steps,
                               rank=rank, world_size=world)
    source = dataset_train
    if callable(getattr(dataset_train, "set_epoch", None)):
        sampler.with_epoch, source = True, _EpochItems(dataset_train)
    loader = DataLoader(source, batch_sampler=sampler, num_workers=config.num_workers,
                        pin_memory=device.type == "cuda", persistent_workers=False)
    batches = iter(loader)  # creating the iterator draws from the global RNG: do it before restoring the state
    if resume and world == 1:
        _set_rng_state(load_rng_state(last_dir), device)
    center_xy = config.aug_center or config.model.center[:2]
    per_rank = config.batch_size // world
    aug_slice = (rank * per_rank, config.batch_size) if world > 1 else None
    extra_base = {"train_config": config.to_dict(), "data_config": data_config}

    def checkpoint(step: int, target: Path, val: dict | None) -> None:
        if not is_main:
            return
        extra = {**extra_base, "step": step, "best_val": best_val, "val": val,
                 "saved_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        if ema is not None and target == last_dir:  # the average first: a crash between the two leaves it ahead
            core = getattr(model, "module", model)
            live = {k: v.detach().clone() for k, v in core.state_dict().items()}
            core.load_state_dict({k: v.to(live[k].dtype) for k, v in ema.items()})
            try:
                save_checkpoint(out / "checkpoint_ema", core, extra={**extra, "ema_decay": config.ema_decay})
            finally:
                core.load_state_dict(live)
        save_checkpoint(target, model, extra=extra, optimizer=opt, rng=_rng_state(device))

    def log(row: dict) -> None:
        if not is_main:
            return
        with open(csv_path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=LOG_FIELDS).writerow({k: row.get(k, "") for k in LOG_FIELDS})
        if writer is not None:
            for k, v in row.items():
                if k != "step" and v != "" and v is not None:
                    writer.add_scalar(("val/" + k[4:]) if k.startswith("val_") else f"train/{k}", float(v), row["step"])

    bar = None
    if config.progress and is_main:
        from tqdm import tqdm

        bar = tqdm(total=config.steps, initial=start_step, desc="train", dynamic_ncols=True, mininterval=1.0)
    t0 = time.perf_counter()
    step = start_step
    last_loss, last_val = float("nan"), None
    end_step = config.steps if stop_after is None else min(config.steps, start_step + max(0, int(stop_after)))
    for indices_step, batch in zip(range(start_step, end_step), batches):
        step = indices_step
        lr = lr_at(step, config)
        for gr in opt.param_groups:
            gr["lr"] = lr
        if world > 1:
            torch.manual_seed(_rank_step_seed(config.seed, rank, step))
        batch = _to_device(batch, device)
        if config.augment:
            batch = augment_batch(batch, config.seed, step, config.rot_max_deg, config.translate_max, center_xy,
                                  sample_slice=aug_slice)
        loss, parts, gn = step_fn(batch)  # autocast, forward, backward, clip, AdamW (DDP: gradients averaged)
        if ema is not None:  # one fused lerp over every float tensor (the optimizer updates them in place)
            with torch.no_grad():
                torch._foreach_lerp_(ema_dst, ema_src, 1.0 - min(config.ema_decay, (1.0 + step) / (10.0 + step)))
        last_loss = float(loss)
        if last_loss != last_loss or abs(last_loss) == float("inf"):
            raise FloatingPointError(f"non-finite loss {last_loss} at step {step}")
        step += 1  # steps completed
        row = None
        if world > 1 and (step % config.log_every == 0 or step == config.steps):
            import torch.distributed as dist

            keys = list(parts)
            vals = torch.tensor([last_loss] + [float(parts[k]) for k in keys], dtype=torch.float64, device=device)
            dist.all_reduce(vals)  # logged numbers: means over ranks
            vals = (vals / world).tolist()
            last_loss, parts = vals[0], dict(zip(keys, vals[1:]))
        if step % config.log_every == 0 or step == config.steps:
            el = time.perf_counter() - t0
            row = {"step": step, "lr": lr, "loss": last_loss, **parts, "grad_norm": float(gn), "elapsed_s": round(el, 3),
                   "samples_per_s": round((step - start_step) * config.batch_size / max(el, 1e-9), 3)}
        do_val = is_main and dataset_val is not None and ((config.val_every and step % config.val_every == 0) or step == config.steps)
        if do_val:
            last_val = evaluate(model, dataset_val, config, device)
            row = row or {"step": step, "lr": lr, "loss": last_loss, **parts, "grad_norm": float(gn)}
            row.update({f"val_{k}": v for k, v in last_val.items()})
            if last_val["loss"] < best_val:
                best_val = last_val["loss"]
                checkpoint(step, best_dir, last_val)
        if row is not None:
            log(row)
        if do_val:
            plot_curves(csv_path, out / "curves.png")
        stopping = stop_check is not None and world == 1 and step < end_step and bool(stop_check(step))
        if (config.ckpt_every and step % config.ckpt_every == 0) or step == end_step or stopping:
            checkpoint(step, last_dir, last_val)
        if bar is not None:
            bar.update(1)
            post = {"loss": f"{last_loss:.4f}"}
            if last_val:
                post["val"] = f"{last_val['loss']:.4f}"
            bar.set_postfix(post, refresh=False)
        if stopping:
            break
    if bar is not None:
        bar.close()
    if writer is not None:
        writer.close()
    if (config.mode_finetune_steps and is_main and step == config.steps
            and getattr(getattr(model, "module", model), "mode_head", None) is not None):
        core = getattr(model, "module", model)
        ft = finetune_mode_head(core, dataset_train, config.mode_finetune_steps, batch_size=max(1, per_rank),
                                seed=config.seed, device=str(device))
        core.train()
        extra_base["mode_finetune"] = {"steps": int(config.mode_finetune_steps), **ft}
        checkpoint(step, last_dir, last_val)
    summary = {"step": step, "final_train_loss": last_loss, "val": last_val,
               "best_val": best_val if best_val < float("inf") else None, "out_dir": str(out),
               "world_size": world}
    if is_main:
        plot_curves(csv_path, out / "curves.png")
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if world > 1:
        import torch.distributed as dist

        dist.barrier()  # rank 0's files are complete before any process returns
        if own_group:
            dist.destroy_process_group()
    return model, summary


def finetune_mode_head(model, dataset, steps: int, batch_size: int = 16, lr: float = 2e-3, seed: int = 0,
                       device: str = "cpu", log_every: int = 0) -> dict:
    """Train only the ``wta`` head's mode classifier (``mode_head``) for ``steps`` steps, everything else frozen.

    Joint WTA training leaves the classifier behind the hypotheses it picks between: its winner targets keep
    changing while the hypotheses move. Measured on bench/learn.py's 8 episodes (RESULTS.md): after 3,500 joint
    steps the most likely mode at the rest start was the wrong one in 3 of 8 episodes although the right one
    was 0.2-0.4 cm from the data at h = 2; 300 classifier-only steps made it 8 of 8. Returns {"loss_mode",
    "mode_acc"} of the last step. The model is left in eval mode on ``device``.
    """
    import numpy as np
    import torch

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
            batch = _to_device({k: torch.stack([it[k] for it in items]) for k in items[0]}, dev)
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


# ---------------------------------------------------------------------- CLI
#: ``defwam train``'s own defaults where they differ from the dataclasses' (the paper's settings): what
#: measured best (issue 11, RESULTS.md): the wta head, its loss terms, step-scaled flow, Fourier features of the
#: coordinates, nearest-point contact features and the relabelling.
MODEL_CLI_DEFAULTS = dict(head="wta", robot_relative_weight=4.0, global_context=True, mode_loss_weight=0.5,
                          step_scaled_flow=True, coord_fourier=6, contact_features=True)
# goal_final_prob 1.0 (the paper's final-frame relabelling; the evaluations' goals are final states too): on
# bench/learn.py it beat the 0.5 mixture on both the closed loop and goal-swap (RESULTS.md, 2026-12-21)
DATA_CLI_DEFAULTS = dict(goal_final_prob=1.0, goal_release_prob=0.5, rest_start=True, history_dropout=0.2)
_MODEL_FLAGS = ("preset", "horizon", "grid_size", "flow_scale", "robot_only_loss", "velocity_feature", "head",
                "num_modes", "huber_delta", "robot_loss_weight", "robot_relative_weight", "global_context",
                "mode_loss_weight", "step_scaled_flow", "coord_fourier", "contact_features")
_TRAIN_FLAGS = ("steps", "batch_size", "lr", "warmup_steps", "val_every", "val_batches", "ckpt_every", "log_every",
                "seed", "device", "num_workers", "augment", "compile", "amp", "progress", "mode_finetune_steps",
                "ema_decay")
_DATA_FLAGS = ("num_scene_points", "num_goal_points", "visible_only", "goal_final_prob", "goal_release_prob",
               "rest_start", "history_dropout", "approach_history_dropout", "pad_end")  # horizon and seed: the model's / the run's


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from defwam.config import add_config_args
    from defwam.data.dataset import PlayDatasetConfig
    from defwam.model.config import DefWAMConfig

    parser.add_argument("--data", required=True, help="play dataset root (written by `defwam datagen`)")
    parser.add_argument("--out", required=True, help="output directory (logs, plots, checkpoints)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint_last")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--stop-after", type=int, default=None,
                        help="stop after N steps of this call (checkpointed; continue with --resume)")
    add_config_args(parser, __getattr__("TrainConfig"), only=_TRAIN_FLAGS, group="training (TrainConfig)",
                    names={"num_workers": "--workers", "augment": "--no-augment", "amp": "--no-amp",
                           "progress": "--no-progress"},
                    help={"augment": "disable rotation/translation augmentation", "amp": "no bf16 autocast on CUDA",
                          "progress": "no progress bar", "device": "cpu | cuda | cuda:N"})
    add_config_args(parser, DefWAMConfig, only=_MODEL_FLAGS, group="model (DefWAMConfig)",
                    defaults=MODEL_CLI_DEFAULTS, choices={"preset": ["tiny", "small", "base"],
                                                          "head": ["regression", "wta"]})
    add_config_args(parser, PlayDatasetConfig, only=_DATA_FLAGS, group="training samples (PlayDatasetConfig)",
                    defaults=DATA_CLI_DEFAULTS)
    from defwam.baselines.train import add_method_arguments  # --method and the diffusion baselines' options (issue 14)

    add_method_arguments(parser)


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    import torch

    from defwam.config import config_from_args
    from defwam.data import PlayDataset, PlayDatasetConfig
    from defwam.model import DefWAMConfig

    if args.threads:
        torch.set_num_threads(args.threads)
    from defwam.baselines.train import dispatch_method, stamp_checkpoints

    rc = dispatch_method(args)  # diffusion baselines train in defwam.baselines; ablations set their flags
    if rc is not None:
        return rc
    root = Path(args.data)
    if not root.is_dir():
        raise FileNotFoundError(f"--data: no such directory: {root}")
    for name in ("steps", "batch_size", "horizon"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    mcfg = config_from_args(args, DefWAMConfig)
    cfg = config_from_args(args, __getattr__("TrainConfig"), model=mcfg)
    dcfg = config_from_args(args, PlayDatasetConfig, horizon=mcfg.horizon, seed=cfg.seed)
    kw = {k: getattr(dcfg, k) for k in ("horizon", "num_scene_points", "num_goal_points", "seed", "visible_only")}
    learn = {k: getattr(dcfg, k) for k in ("goal_final_prob", "goal_release_prob", "rest_start", "history_dropout", "approach_history_dropout", "pad_end")}
    ds_train = PlayDataset(root, "train", **kw, **learn)
    ds_val = PlayDataset(root, "val", **kw, rest_start=dcfg.rest_start)  # validation: the paper's final-frame goals
    data_config = {"root": str(root.resolve()), **ds_train.cfg.to_dict(), "meta": getattr(ds_train, "meta", None)}
    data_config.pop("split", None)
    print(f"train: {len(ds_train)} samples, val: {len(ds_val)} samples, preset {args.preset}, device {args.device}")
    _, summary = train(cfg, ds_train, ds_val if len(ds_val) else None, args.out, resume=args.resume,
                       data_config=json.loads(json.dumps(data_config, default=str)), stop_after=args.stop_after)
    stamp_checkpoints(args.out, args)
    print(json.dumps(summary))
    return 0
