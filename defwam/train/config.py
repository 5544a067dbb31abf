"""``TrainConfig``: DefWAM's training options (saved in every checkpoint as ``train_config``).

Torch-free (stdlib + ``defwam.config`` + ``defwam.model.config``), so ``defwam train``'s flags are generated
from it without importing torch.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from defwam.config import Config
from defwam.model.config import DefWAMConfig

__all__ = ["TrainConfig"]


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
        schedule_seconds: > 0 paces the cosine by wall time too: its progress is the larger of
            ``step / steps`` and ``elapsed / schedule_seconds`` (after warm-up), so a run with a time budget on a
            machine whose speed changes still ends annealed at its deadline (the scale bench on a shared core;
            not bit-reproducible, so campaigns leave it 0).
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
    schedule_seconds: float = 0.0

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
        if not self.schedule_seconds >= 0:
            raise ValueError(f"schedule_seconds must be >= 0, got {self.schedule_seconds!r}")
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
