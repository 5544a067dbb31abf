"""The one training loop: :func:`fit` drives a method's :class:`Recipe` (model, optimizer, loss, validation,
checkpoint files) through seeded batches, for DefWAM (:mod:`defwam.train.defwam`) and the diffusion baselines
(:mod:`defwam.baselines.train`).

Every step: learning rate from :func:`lr_at` (linear warm-up, cosine to ``min_lr_ratio * lr``; a param group's
``lr_scale`` multiplies it), the batch of :class:`~defwam.train.batches.StepBatchSampler` (a pure function of
(seed, step)) moved to the device and passed through ``Recipe.transform`` (augmentation), the step of
:func:`train_step` (autocast, forward, backward, gradient clipping, optimizer), the EMA's ``update``, a finite-loss
check. Then, as the config says: a ``log.csv`` row (and TensorBoard), a validation (``checkpoint_best`` when its
``Recipe.best_key`` improves), ``checkpoint_last`` (every ``ckpt_every`` steps, at the end, when ``stop_check``
says so). ``checkpoint_last`` carries the global RNG state, restored on resume, so a resumed run equals an
uninterrupted one on the CPU. Data parallel (``Recipe.world`` > 1): each rank takes its slice of the global
batch, the global RNG is reseeded per (seed, rank, step), logged numbers are means over ranks and rank 0 alone
writes files.
"""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from defwam.model.checkpoint import load_rng_state

from .batches import EpochItems, StepBatchSampler, to_device
from .distributed import finish, mean_over_ranks, rank_step_seed
from .plots import plot_curves

__all__ = ["Recipe", "RunState", "fit", "lr_at", "make_optimizer", "train_step", "rng_state", "set_rng_state"]


def lr_at(step: int, cfg, elapsed: float | None = None) -> float:
    """Learning rate for optimisation step ``step`` (0-based): linear warm-up over ``cfg.warmup_steps`` (capped at
    ``cfg.steps``), then cosine decay to ``cfg.min_lr_ratio * cfg.lr`` at ``cfg.steps``. With
    ``cfg.schedule_seconds > 0`` and ``elapsed`` (seconds of training so far) the cosine's progress is the larger of
    the step's and the time's: it reaches its floor by ``schedule_seconds`` even when steps come slower than planned."""
    warm = min(cfg.warmup_steps, cfg.steps)
    if warm > 0 and step < warm:
        return cfg.lr * (step + 1) / warm
    span = max(1, cfg.steps - warm)
    prog = min(1.0, (step - warm) / span)
    budget = float(getattr(cfg, "schedule_seconds", 0.0) or 0.0)
    if budget > 0 and elapsed is not None:
        prog = max(prog, min(1.0, elapsed / budget))
    lo = cfg.lr * cfg.min_lr_ratio
    return lo + 0.5 * (cfg.lr - lo) * (1.0 + math.cos(math.pi * prog))


def make_optimizer(model, lr: float, weight_decay: float, betas=(0.9, 0.999)):
    """AdamW with decoupled weight decay on matrices only (biases, norms and embeddings undecayed)."""
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        (no_decay if p.ndim < 2 or "embedding" in name else decay).append(p)
    # fused: one multi-tensor kernel for the update (CPU and CUDA, torch >= 2.4) instead of ~10 ops per tensor
    return torch.optim.AdamW([{"params": decay, "weight_decay": weight_decay},
                              {"params": no_decay, "weight_decay": 0.0}], lr=lr, betas=tuple(betas), fused=True)


def train_step(model, opt, device, amp: bool = False, compile: bool = False, grad_clip: float = 1.0,
               loss_fn=None):
    """The optimisation step of the training loop as a callable ``step(batch, *args) -> (loss, parts, grad_norm)``.

    ``loss`` and ``grad_norm`` are detached 0-dim tensors on ``device`` (reading them is the caller's host
    sync); ``parts`` is what the loss returns. ``amp``: bf16 autocast (CUDA only). ``compile``: compile the
    DefWAM backbone's per-level dense work with ``torch.compile`` (see ``PTv3.compile_blocks``).
    ``loss_fn(batch, *args) -> (loss, parts)`` defaults to ``model.loss`` (:func:`fit` passes ``Recipe.loss``
    with the step index; DDP: the wrapper's forward). Gradients are clipped to ``grad_clip`` (0: no clipping)
    over the parameters that require them.
    """
    device = torch.device(device)
    use_amp = bool(amp) and device.type == "cuda"
    if compile:
        core = getattr(model, "module", model)
        core.backbone.compile_blocks()
    loss_fn = loss_fn or model.loss
    params = [p for p in model.parameters() if p.requires_grad]
    clip = float(grad_clip) if grad_clip and grad_clip > 0 else float("inf")

    def step(batch, *args):
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=use_amp):
            loss, parts = loss_fn(batch, *args)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gn = torch.nn.utils.clip_grad_norm_(params, clip)  # foreach by default on CUDA
        opt.step()
        return loss.detach(), parts, gn.detach()

    return step


def rng_state(device) -> dict:
    """The global torch RNG states (CPU, and the CUDA device's) as uint8 tensors, for ``rng.safetensors``."""
    s = {"torch_cpu": torch.get_rng_state()}
    if str(device).startswith("cuda") and torch.cuda.is_available():
        s["torch_cuda"] = torch.cuda.get_rng_state(torch.device(device))
    return s


def set_rng_state(state: dict, device) -> None:
    """Restore what :func:`rng_state` saved (missing entries are left alone)."""
    if "torch_cpu" in state:
        torch.set_rng_state(state["torch_cpu"])
    if "torch_cuda" in state and str(device).startswith("cuda") and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["torch_cuda"], torch.device(device))


class Recipe:
    """One method's side of a training run. A subclass's constructor builds (or resumes, from
    ``out_dir/checkpoint_last``) the model and optimizer and sets:

    config: the method's train config; :func:`fit` reads ``steps``, ``batch_size``, ``seed``, ``lr``,
        ``warmup_steps``, ``min_lr_ratio``, ``grad_clip``, ``log_every``, ``val_every``, ``ckpt_every``,
        ``num_workers``, ``progress``.
    model: the module being optimised; optimizer: its optimizer (param groups may carry ``lr_scale``);
    device: torch device; ema: None or an EMA (:mod:`defwam.train.ema`) updated after every step;
    start_step / best_val: where a resumed run stands (0 / inf for a new one);
    extra: JSON-able metadata of every checkpoint (train and data configs, ...), before step / best_val / val;
    rank / world / own_group: data parallel (:func:`defwam.train.distributed.distributed_setup`).

    Class attributes: ``log_fields`` (log.csv columns), ``best_key`` (the validation figure whose minimum is
    ``checkpoint_best``), ``progress_desc`` / ``progress_val`` (progress bar: its label, and (name, key, format)
    of the validation figure shown), ``tensorboard``, ``amp``, ``compile`` (see :func:`train_step`),
    ``curve_panels`` (:func:`~defwam.train.plots.plot_curves`).
    """

    log_fields: list = ["step", "lr", "loss", "grad_norm", "val_loss", "elapsed_s", "samples_per_s"]
    best_key = "loss"
    progress_desc = "train"
    progress_val = ("val", "loss", ".4f")
    tensorboard = False
    amp = False
    compile = False
    curve_panels = None

    config = model = optimizer = device = ema = None
    start_step, best_val, extra = 0, float("inf"), {}
    rank, world, own_group = 0, 1, False

    def loss(self, batch: dict, step: int):
        """(loss tensor, {name: float}) of ``batch`` at optimisation step ``step``."""
        return self.model.loss(batch)

    def transform(self, batch: dict, step: int) -> dict:
        """The batch on the device before the step (augmentation); default: as it is."""
        return batch

    def validate(self, dataset) -> dict:
        """Validation figures {name: float} (must hold ``best_key``)."""
        raise NotImplementedError

    def save(self, target: Path, extra: dict, last: bool) -> None:
        """Write a checkpoint to ``target`` (``last``: checkpoint_last, with everything needed to resume)."""
        raise NotImplementedError

    def finish(self, state: "RunState", dataset_train) -> None:
        """After the last step of this call (before the summary); ``state.checkpoint`` writes more."""

    def summary(self, state: "RunState") -> dict:
        return {"step": state.step, "final_train_loss": state.last_loss, "val": state.last_val,
                "best_val": state.best_val if state.best_val < float("inf") else None, "out_dir": str(state.out)}

    def result(self):
        """What :func:`fit` returns beside the summary (the trained model)."""
        return self.model


class RunState:
    """Where a run stands: ``step`` (steps done), ``last_loss``, ``last_val``, ``best_val``, the directories
    (``out``, ``last_dir``, ``best_dir``) and :meth:`checkpoint`."""

    def __init__(self, recipe: Recipe, out: Path):
        self.recipe, self.out = recipe, out
        self.last_dir, self.best_dir = out / "checkpoint_last", out / "checkpoint_best"
        self.step, self.best_val = recipe.start_step, recipe.best_val
        self.last_loss, self.last_val = float("nan"), None

    def checkpoint(self, target: Path, val: dict | None) -> None:
        """Write checkpoint ``target`` at the current step (rank 0 only)."""
        if self.recipe.rank != 0:
            return
        extra = {**self.recipe.extra, "step": self.step, "best_val": self.best_val, "val": val,
                 "saved_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        self.recipe.save(target, extra, last=target == self.last_dir)


class _Log:
    """``log.csv`` (the rows up to the resumed step kept; a crash may have logged beyond it) and TensorBoard."""

    def __init__(self, out: Path, fields: list, resume: bool, start_step: int, tensorboard: bool, enabled: bool):
        self.path, self.fields, self.enabled, self.writer = out / "log.csv", list(fields), enabled, None
        if not enabled:
            return
        rows = []
        if resume and self.path.is_file():
            with open(self.path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["step"]) <= start_step]
        with open(self.path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.fields)
            w.writeheader()
            w.writerows({k: r.get(k, "") for k in self.fields} for r in rows)
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.writer = SummaryWriter(str(out / "tb"), purge_step=start_step + 1 if resume else None)
            except ImportError:  # pragma: no cover - tensorboard is a dependency
                self.writer = None

    def write(self, row: dict) -> None:
        if not self.enabled:
            return
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, fieldnames=self.fields).writerow({k: row.get(k, "") for k in self.fields})
        if self.writer is not None:
            for k, v in row.items():
                if k != "step" and v != "" and v is not None:
                    self.writer.add_scalar(("val/" + k[4:]) if k.startswith("val_") else f"train/{k}", float(v), row["step"])

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def _plot(recipe: Recipe, csv_path: Path, png_path: Path) -> None:
    try:
        if recipe.curve_panels is None:
            plot_curves(csv_path, png_path)
        else:
            plot_curves(csv_path, png_path, recipe.curve_panels)
    except Exception as e:  # pragma: no cover - plotting is a convenience; log.csv has the numbers
        print(f"curves.png not written: {e}", file=sys.stderr)


def fit(recipe: Recipe, dataset_train, dataset_val=None, out_dir="runs/defwam", resume: bool = False,
        stop_after: int | None = None, stop_check=None):
    """Train ``recipe`` (module docstring) on ``dataset_train`` (map-style; datasets with ``set_epoch`` get the
    epoch of every item), validating on ``dataset_val`` (None: no validation).

    resume: the recipe resumed from ``out_dir/checkpoint_last`` (the RNG state is restored, ``log.csv`` cut back to
        the resumed step). stop_after: stop after this many steps of this call (writing ``checkpoint_last``), as
        if interrupted; the schedule still spans ``config.steps``. stop_check: ``(steps_done) -> bool`` asked after
        every step (single process); True writes ``checkpoint_last`` at that step and returns.
    Returns ``(recipe.result(), summary)``; the summary is also ``out_dir/summary.json``.
    """
    cfg, device = recipe.config, recipe.device
    out = Path(out_dir)
    rank, world = recipe.rank, recipe.world
    is_main = rank == 0
    state = RunState(recipe, out)
    start_step = state.step
    step_fn = train_step(recipe.model, recipe.optimizer, device, amp=recipe.amp, compile=recipe.compile,
                         grad_clip=cfg.grad_clip, loss_fn=recipe.loss)
    log = _Log(out, recipe.log_fields, resume, start_step, recipe.tensorboard, enabled=is_main)
    end_step = cfg.steps if stop_after is None else min(cfg.steps, start_step + max(0, int(stop_after)))
    sampler = StepBatchSampler(len(dataset_train), cfg.batch_size, cfg.seed, start_step, end_step, rank=rank,
                               world_size=world)
    sampler.with_epoch = True
    loader = DataLoader(EpochItems(dataset_train), batch_sampler=sampler, num_workers=cfg.num_workers,
                        pin_memory=torch.device(device).type == "cuda", persistent_workers=False)
    batches = iter(loader)  # creating the iterator draws from the global RNG: do it before restoring the state
    if resume and world == 1:
        set_rng_state(load_rng_state(state.last_dir), device)
    opt, ema = recipe.optimizer, recipe.ema
    ema_col = "ema_decay" in recipe.log_fields

    bar = None
    if cfg.progress and is_main:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=start_step, desc=recipe.progress_desc, dynamic_ncols=True, mininterval=1.0)
    t0 = time.perf_counter()
    for step, batch in zip(range(start_step, end_step), batches):
        lr = lr_at(step, cfg, time.perf_counter() - t0)
        for gr in opt.param_groups:
            gr["lr"] = lr * gr.get("lr_scale", 1.0)
        if world > 1:
            torch.manual_seed(rank_step_seed(cfg.seed, rank, step))
        batch = recipe.transform(to_device(batch, device), step)
        loss, parts, gn = step_fn(batch, step)  # autocast, forward, backward, clip, optimizer (DDP: gradients averaged)
        if ema is not None:
            ema.update(step)
        last_loss = float(loss)
        if last_loss != last_loss or abs(last_loss) == float("inf"):
            raise FloatingPointError(f"non-finite loss {last_loss} at step {step}")
        state.step = done = step + 1
        row = None
        log_now = done % cfg.log_every == 0 or done == cfg.steps
        if world > 1 and log_now:
            last_loss, parts = mean_over_ranks(last_loss, parts, device)
        state.last_loss = last_loss
        if log_now:
            el = time.perf_counter() - t0
            row = {"step": done, "lr": lr, "loss": last_loss, **parts, "grad_norm": float(gn)}
            if ema_col:
                row["ema_decay"] = ema.decay if ema is not None else ""
            row.update(elapsed_s=round(el, 3), samples_per_s=round((done - start_step) * cfg.batch_size / max(el, 1e-9), 3))
        do_val = is_main and dataset_val is not None and ((cfg.val_every and done % cfg.val_every == 0) or done == cfg.steps)
        if do_val:
            state.last_val = recipe.validate(dataset_val)
            row = row or {"step": done, "lr": lr, "loss": last_loss, **parts, "grad_norm": float(gn)}
            row.update({f"val_{k}": v for k, v in state.last_val.items()})
            if state.last_val[recipe.best_key] < state.best_val:
                state.best_val = state.last_val[recipe.best_key]
                state.checkpoint(state.best_dir, state.last_val)
        if row is not None:
            log.write(row)
        if do_val:
            _plot(recipe, log.path, out / "curves.png")
        stopping = stop_check is not None and world == 1 and done < end_step and bool(stop_check(done))
        if (cfg.ckpt_every and done % cfg.ckpt_every == 0) or done == end_step or stopping:
            state.checkpoint(state.last_dir, state.last_val)
        if bar is not None:
            bar.update(1)
            post = {"loss": f"{last_loss:.4f}"}
            if state.last_val:
                name, key, fmt = recipe.progress_val
                post[name] = format(state.last_val[key], fmt)
            bar.set_postfix(post, refresh=False)
        if stopping:
            break
    if bar is not None:
        bar.close()
    log.close()
    recipe.finish(state, dataset_train)
    summary = recipe.summary(state)
    if is_main:
        _plot(recipe, log.path, out / "curves.png")
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if world > 1:
        finish(recipe.own_group)
    return recipe.result(), summary
