"""Training campaigns (``defwam campaign``): one named training job whose compute adds up across shells,
sessions, machines and devices.

    defwam campaign start rope-scale --task rope --train-episodes 160 --target-samples 1000000
    defwam campaign start rope-dp3 --task rope --method gc-dp3 --target-samples 1000000   # any registered method
    defwam campaign status rope-scale          # samples seen, rate, compute per device, ETA, loss trend, evaluations
    defwam campaign stop rope-scale            # checkpoint now and exit (SIGTERM to the worker)
    defwam campaign resume rope-scale          # on this or a fresh machine (data regenerated from its seeds)
    defwam campaign resume rope-scale --device cuda --batch 256 --minutes 25 --foreground --no-eval   # a GPU lease
    defwam campaign eval rope-scale            # evaluate the current state now (closed loop, held-out pairs)
    defwam campaign ship rope-scale            # replace static/checkpoints/rope only if it beats it on held-out pairs

Layout. ``campaigns/NAME/`` is the part committed to the repository (size-capped, ``MAX_COMMIT_BYTES``):
``campaign.json`` (the :class:`CampaignConfig`: task, data seeds, recipe, target), ``state/`` (the latest
training state: ``checkpoint_last/`` with model, optimizer, RNG and step, and ``log.csv``), ``progress.json``
(samples seen, compute seconds per device, segments, the worker's pid and heartbeat) and ``evals.jsonl`` (one
closed-loop evaluation per line). Old states are not kept. ``data/campaigns/NAME/`` (ignored) holds the play
data, regenerated deterministically from the seeds when missing, each split also as a one-file pack (``.npz``)
that travels to a GPU machine, and the live training directory.

The worker (``start`` / ``resume``) runs detached from the shell (its own process session, one torch thread,
``nice``), trains in slices of ``slice_minutes`` (each ends with an atomic checkpoint, copied to ``state/``) and
stops exactly at every ``eval_every_samples`` mark, where it starts a closed-loop evaluation in a separate
``nice 19`` process that training never waits for. A resumed campaign continues bit for bit on the same device
and batch size (``defwam.train.train`` resumes exactly); a different batch size (a GPU lease) starts a new
segment: the step counter is re-expressed in samples and the learning rate scaled by sqrt(batch ratio), so the
cosine schedule, which spans ``target_samples``, carries on where it was.

Methods. ``--method`` names any method of the registry (``defwam.policy.methods``) with a training plan
(``Method.training``, :mod:`defwam.train.plans`): the campaign's ``model`` / ``train`` fields become that method's
model and train configs, its worker trains it through the one loop (``defwam.train.loop.fit``) and its
evaluations roll out that method's policy (``Method.policy_class()``) on the same play data and pairs; a plan's
``defaults`` fill the fields ``start`` is not given (the baselines: DP3's learning rate, 8 executed steps). ``ship``
of a method other than DefWAM writes ``static/checkpoints/TASK-METHOD``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

from defwam.config import Config
from defwam.data import PlayDataset, goals_from_dataset, storage
from defwam.data.dataset import PlayDatasetConfig
from defwam.data.generate import DatagenConfig, generate
from defwam.io import atomic_write_json, atomic_write_text, publish_dir, read_json, to_jsonable
from defwam.model.config import DefWAMConfig
from defwam.policy.factory import CheckpointInfo
from defwam.policy.methods import get_method
from defwam.rollout import RolloutConfig, run_rollouts
from defwam.tasks import get_task, make_env, task_names

CAMPAIGNS_DIR = Path("campaigns")
DATA_DIR = Path("data") / "campaigns"
#: What a campaign may add to the repository (everything under campaigns/NAME/).
MAX_COMMIT_BYTES = 10 * 2**20
COMMITTED = ("campaign.json", "progress.json", "evals.jsonl", "state")
#: The method a campaign trains unless told (campaign.json files written before methods existed are DefWAM's).
DEFAULT_METHOD = "defwam"
#: What an evaluation or a shipped copy of a checkpoint leaves out: resume state (optimizer, RNG, raw weights).
RESUME_FILES = ("optimizer*", "rng*", "train_state*")


@dataclass
class CampaignConfig(Config):
    """A campaign: task, data, recipe and budget (``campaigns/NAME/campaign.json``).

    Attributes:
        name: the campaign's name (a folder name: letters, digits, ``-``, ``_``, ``.``).
        task: the task whose play data trains the model (rope).
        train_episodes: play episodes for training (seed ``data_seed``).
        heldout_episodes: play episodes for evaluation, from other seeds (``data_seed + 10000``).
        episode_steps: control steps per play episode.
        data_seed: seed of the training episodes.
        robot_points: robot surface points of the observation (also recorded in the checkpoint).
        target_samples: training samples the campaign runs to; the cosine schedule spans them.
        batch_size: samples per step on the CPU (a GPU segment may use another, see ``resume --batch``).
        lr: peak learning rate at ``batch_size``.
        warmup_steps: linear warm-up steps.
        min_lr_ratio: final learning rate as a fraction of ``lr``.
        augment: rotation / translation augmentation of whole samples.
        model: DefWAMConfig fields (the recipe; defaults: ``bench/learn.py``'s).
        samples: PlayDataset fields for the training samples (goal relabelling, rest starts, history dropout).
        seed: training seed.
        slice_minutes: minutes between checkpoints (each slice ends with one).
        eval_every_samples: evaluate at every multiple of this many samples.
        eval_train_pairs: training pairs in each evaluation (the first N episodes; all held-out pairs always).
        eval_presets: also roll out toward the task's goal presets (two starts each).
        execute_steps: plan steps executed per prediction in evaluation (recorded in the checkpoint).
        rollout_steps: control steps per evaluation rollout.
        ema_decay: EMA of the weights (TrainConfig.ema_decay; 0 = none); evaluated and shipped when kept.
        commit_cap_mb: the most the committed state may take (MB); above it the committed copy drops the
            optimizer state (a resume from it restarts AdamW's moments) and then stores the weights as fp16.
        method: the registry's method trained (``defwam``, ``defwam-grip``, ``gc-dp3``, ``sculptdiff``); ``model``
            holds that method's model-config fields (DefWAMConfig or DiffusionConfig).
        train: more fields of the method's train config (TrainConfig / BaselineTrainConfig, e.g. the baselines'
            ``pretrain_steps`` or ``ema``).
        datagen: more DatagenConfig fields for the play data (e.g. rope-hang's ``hang_share``).
        policy: more fields of the method's policy config in evaluation, recorded in a shipped checkpoint's
            ``policy`` (e.g. DefWAM's ``subgoal_distance``).
    """

    name: str = "campaign"
    task: str = "rope"
    train_episodes: int = 160
    heldout_episodes: int = 30
    episode_steps: int = 40
    data_seed: int = 0
    robot_points: int = 96
    target_samples: int = 1_000_000
    batch_size: int = 16
    lr: float = 2e-3
    warmup_steps: int = 500
    min_lr_ratio: float = 0.01
    augment: bool = False
    model: dict = field(default_factory=dict)
    samples: dict = field(default_factory=dict)
    seed: int = 0
    slice_minutes: float = 3.0
    eval_every_samples: int = 100_000
    eval_train_pairs: int = 16
    eval_presets: bool = True
    execute_steps: int = 3
    rollout_steps: int = 60
    ema_decay: float = 0.0
    commit_cap_mb: float = MAX_COMMIT_BYTES / 2**20
    datagen: dict = field(default_factory=dict)
    policy: dict = field(default_factory=dict)
    method: str = DEFAULT_METHOD
    train: dict = field(default_factory=dict)

    def __post_init__(self):
        import re

        if not isinstance(self.name, str) or not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}", self.name):
            raise ValueError(f"name must be 1-64 letters, digits, '.', '_' or '-', got {self.name!r}")
        for k in ("train_episodes", "heldout_episodes", "episode_steps", "robot_points", "target_samples", "batch_size",
                  "eval_every_samples", "rollout_steps", "execute_steps"):
            v = getattr(self, k)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{k} must be an int >= 1, got {v!r}")
        for k in ("warmup_steps", "eval_train_pairs", "data_seed", "seed"):
            v = getattr(self, k)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"{k} must be an int >= 0, got {v!r}")
        if not (isinstance(self.lr, (int, float)) and self.lr > 0):
            raise ValueError(f"lr must be > 0, got {self.lr!r}")
        if not 0 <= self.min_lr_ratio <= 1:
            raise ValueError(f"min_lr_ratio must be in [0, 1], got {self.min_lr_ratio!r}")
        if not 0 < self.commit_cap_mb <= MAX_COMMIT_BYTES / 2**20:
            raise ValueError(f"commit_cap_mb must be in (0, {MAX_COMMIT_BYTES / 2**20:g}], got {self.commit_cap_mb!r}")
        if not self.slice_minutes > 0:
            raise ValueError(f"slice_minutes must be > 0, got {self.slice_minutes!r}")
        if not isinstance(self.model, dict) or not isinstance(self.samples, dict) or not isinstance(self.train, dict):
            raise ValueError("model, samples and train must be JSON objects")
        if self.task not in task_names():
            raise ValueError(f"task must be one of {task_names()}, got {self.task!r}")
        m = self.method_spec()  # UnknownMethod (a ValueError) lists the registered names
        if m.training is None:
            raise ValueError(f"method {self.method!r} has no training plan (Method.training)")
        if m.partial:
            raise ValueError(f"method {self.method!r}: campaigns of partial-view methods need partial play data "
                             "and partial evaluation views, which campaigns do not make yet")
        if not isinstance(self.datagen, dict):
            raise ValueError("datagen must be a JSON object")
        own = {"task", "episodes", "steps", "out", "seed"}  # the campaign's own fields decide these
        bad = sorted(set(self.datagen) - ({f.name for f in fields(DatagenConfig)} - own))
        if bad:
            raise ValueError(f"datagen: not DatagenConfig fields a campaign may set: {bad}")
        if self.datagen:
            DatagenConfig(**{**self.datagen, "task": self.task})  # its own checks (e.g. hang_share in [0, 1])
        if not isinstance(self.policy, dict):
            raise ValueError("policy must be a JSON object")
        pc = m.config_class()
        bad = sorted(set(self.policy) - ({f.name for f in fields(pc)} - {"execute_steps", "seed", "device"}))
        if bad:
            raise ValueError(f"policy: not {pc.__name__} fields a campaign may set: {bad}")
        pc(**self.policy)  # its own checks
        self.model_config()  # validates the recipe's fields now, not an hour into a run
        self.dataset_kwargs()
        self.train_config()

    # ------------------------------------------------------------------ recipe
    def method_spec(self):
        """The registry's :class:`~defwam.policy.methods.Method` of ``method``."""
        return get_method(self.method)

    def plan(self):
        """The method's training plan (:mod:`defwam.train.plans`)."""
        return self.method_spec().training_plan()

    def model_config(self):
        """The method's model config: the plan's base recipe under ``model`` (DefWAM: ``bench/learn.py``'s)."""
        return self.plan().model_config(self.method_spec(), self.model)

    def horizon(self) -> int:
        """H of the training samples (the model's)."""
        return self.plan().horizon(self.model_config())

    def dataset_kwargs(self) -> dict:
        base = dict(goal_final_prob=1.0, goal_release_prob=0.5, rest_start=True, history_dropout=0.2, pad_end=False)
        kw = {**base, **self.samples}
        bad = sorted(set(kw) - set(PlayDatasetConfig.__dataclass_fields__) | ({"split", "horizon", "seed"} & set(kw)))
        if bad:
            raise ValueError(f"samples: unknown or reserved fields {bad}")
        return kw

    def train_config(self, batch_size: int | None = None, device: str = "cpu"):
        """The method's train config of a segment at ``batch_size`` (lr scaled by sqrt(batch / batch_size); the
        cosine schedule spans ``target_samples``; no validation; checkpoints when the worker stops a slice)."""
        b = int(batch_size or self.batch_size)
        return self.plan().train_config(self.model_config(), steps=max(1, math.ceil(self.target_samples / b)),
                                        batch_size=b, lr=float(self.lr) * math.sqrt(b / self.batch_size),
                                        warmup_steps=max(1, round(self.warmup_steps * self.batch_size / b)),
                                        min_lr_ratio=self.min_lr_ratio, seed=self.seed, device=device,
                                        augment=self.augment, ema_decay=self.ema_decay, extra=self.train)


# ---------------------------------------------------------------------- paths
class Campaign:
    """Paths and state of one campaign (``root``: the folder holding ``campaigns/`` and ``data/``)."""

    def __init__(self, name: str, root: str | os.PathLike = "."):
        CampaignConfig(name=name)  # validates the name
        self.name = name
        self.root = Path(root)
        self.dir = self.root / CAMPAIGNS_DIR / name
        self.data = self.root / DATA_DIR / name

    spec_path = property(lambda self: self.dir / "campaign.json")
    progress_path = property(lambda self: self.dir / "progress.json")
    evals_path = property(lambda self: self.dir / "evals.jsonl")
    state = property(lambda self: self.dir / "state")
    run_dir = property(lambda self: self.data / "run")
    train_pack = property(lambda self: self.data / "train.npz")
    heldout_pack = property(lambda self: self.data / "heldout.npz")
    stop_path = property(lambda self: self.data / "STOP")
    log_path = property(lambda self: self.data / "worker.log")

    def exists(self) -> bool:
        return self.spec_path.is_file()

    def config(self) -> CampaignConfig:
        if not self.exists():
            raise FileNotFoundError(f"no campaign {self.name!r} (no {self.spec_path})")
        return CampaignConfig.from_dict(read_json(self.spec_path))

    def progress(self) -> dict:
        return read_json(self.progress_path, default=None) or {
            "samples_seen": 0, "step": 0, "batch_size": None, "compute_s": {}, "segments": [], "status": "new",
            "evaluated_marks": []}

    def write_progress(self, p: dict) -> None:
        atomic_write_json(self.progress_path, p)

    def evals(self) -> list[dict]:
        if not self.evals_path.is_file():
            return []
        out = []
        for line in self.evals_path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except ValueError:  # a line cut by a crash: skip it, keep the rest
                continue
        return out

    def commit_bytes(self) -> int:
        """Bytes the campaign adds to the repository (the files under campaigns/NAME/ that are committed)."""
        total = 0
        for name in COMMITTED:
            p = self.dir / name
            if p.is_file():
                total += p.stat().st_size
            elif p.is_dir():
                total += sum(f.stat().st_size for f in p.rglob("*") if f.is_file())
        return total


# ---------------------------------------------------------------------- data
def ensure_data(c: Campaign, cfg: CampaignConfig, progress=print, splits=("train", "heldout")) -> dict:
    """Play data for training and evaluation, made when missing (resumable: finished episodes are kept) and
    packed into one file per split. Where only the packs exist (a GPU machine without the simulator), they are
    used as they are."""
    out = {}
    for split, n, seed, pack in (("train", cfg.train_episodes, cfg.data_seed, c.train_pack),
                                 ("heldout", cfg.heldout_episodes, cfg.data_seed + 10_000, c.heldout_pack)):
        if split not in splits:
            continue
        d = c.data / split
        if pack.is_file() and not d.is_dir():
            have = len(storage.list_episodes(pack))
            if have != n:
                raise ValueError(f"{pack}: {have} episodes, the campaign needs {n}")
            out[split] = pack
            continue
        done = len(storage.list_episodes(d)) if (d / "meta.json").is_file() else 0
        if done < n:
            progress(f"campaign {c.name}: play data {split}: {done}/{n} episodes, generating")
            generate(DatagenConfig(**{"batch": 8, **cfg.datagen, "task": cfg.task, "episodes": n,
                                      "steps": cfg.episode_steps, "out": str(d), "seed": seed,
                                      "env_overrides": {**cfg.datagen.get("env_overrides", {}),
                                                        "robot_num_points": cfg.robot_points}}), progress=False)
        if not pack.is_file() or pack.stat().st_mtime < (d / "meta.json").stat().st_mtime:
            storage.pack_dataset(d, pack)
        out[split] = pack
    return out


# ---------------------------------------------------------------------- worker
def _alive(pid, host: str | None = None) -> bool:
    """The worker ``pid`` runs (on this machine: a pid recorded on another ``host`` is not ours to judge)."""
    import socket

    if not pid or (host is not None and host != socket.gethostname()):
        return False
    try:
        os.kill(int(pid), 0)
    except (OSError, ValueError):
        return False
    try:  # a zombie (exited, not reaped) counts as dead
        with open(f"/proc/{int(pid)}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return True


def _step_of(ckpt: Path) -> int:
    """The step a checkpoint directory was written at (config.json's ``step``; any method's format)."""
    return int(json.loads((Path(ckpt) / "config.json").read_text()).get("step", 0))


def _dir_bytes(d: Path) -> int:
    return sum(f.stat().st_size for f in d.rglob("*") if f.is_file())


def _sync_state(c: Campaign, cap_bytes: int | None = None) -> dict:
    """Copy the live training state (checkpoint_last, checkpoint_ema when kept, log.csv) to
    ``campaigns/NAME/state`` atomically, within ``cap_bytes`` (the whole committed campaign): over it, the copy
    drops the optimizer state, then stores weights as fp16. Returns {"optimizer": bool, "dtype": str}."""
    src = c.run_dir / "checkpoint_last"
    kept = {"optimizer": True, "dtype": "float32"}
    if not (src / "config.json").is_file():
        return kept
    cap = MAX_COMMIT_BYTES if cap_bytes is None else int(cap_bytes)
    tmp = c.dir / f".state.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    shutil.copytree(src, tmp / "checkpoint_last")
    if (c.run_dir / "checkpoint_ema" / "config.json").is_file():
        shutil.copytree(c.run_dir / "checkpoint_ema", tmp / "checkpoint_ema")
    if (c.run_dir / "log.csv").is_file():
        shutil.copy2(c.run_dir / "log.csv", tmp / "log.csv")
    others = sum((c.dir / n).stat().st_size for n in COMMITTED[:-1] if (c.dir / n).is_file())
    if others + _dir_bytes(tmp) > cap:  # 1. no optimizer state
        from safetensors.torch import load_file, save_file

        for f in (tmp / "checkpoint_last").glob("optimizer*"):
            f.unlink()
        ts = tmp / "checkpoint_last" / "train_state.safetensors"  # the baselines keep it beside their raw weights
        if ts.is_file():
            save_file({k: v for k, v in load_file(str(ts)).items() if not k.startswith("opt.")}, str(ts))
        kept["optimizer"] = False
    if others + _dir_bytes(tmp) > cap:  # 2. fp16 weights (loading casts them back to the model's fp32)
        from safetensors.torch import load_file, save_file

        for d in (tmp / "checkpoint_last", tmp / "checkpoint_ema"):
            for name in ("model.safetensors", "train_state.safetensors"):
                if (d / name).is_file():
                    w = load_file(str(d / name))
                    save_file({k: v.half() if v.is_floating_point() else v for k, v in w.items()}, str(d / name))
        kept["dtype"] = "float16"
    if others + _dir_bytes(tmp) > cap:
        shutil.rmtree(tmp)
        raise ValueError(f"campaign {c.name}: the state does not fit {cap} bytes even without optimizer state in fp16")
    publish_dir(tmp, c.state)
    return kept


def _restore_state(c: Campaign) -> None:
    """Before resuming: take the committed state when the live one is missing or behind it (a fresh machine)."""
    committed = c.state / "checkpoint_last"
    if not (committed / "config.json").is_file():
        return
    live = c.run_dir / "checkpoint_last"
    live_step = _step_of(live) if (live / "config.json").is_file() else -1
    if live_step < _step_of(committed):
        if c.run_dir.exists():
            shutil.rmtree(c.run_dir)
        c.run_dir.mkdir(parents=True)
        shutil.copytree(committed, live)
        if (c.state / "checkpoint_ema" / "config.json").is_file():
            shutil.copytree(c.state / "checkpoint_ema", c.run_dir / "checkpoint_ema")
        if (c.state / "log.csv").is_file():
            shutil.copy2(c.state / "log.csv", c.run_dir / "log.csv")


def _samples_at(segments: list[dict], step: int) -> int:
    """Samples seen at ``step`` of the current (last) segment."""
    if not segments:
        return 0
    g = segments[-1]
    return int(g["start_samples"]) + (int(step) - int(g["start_step"])) * int(g["batch_size"])


def _rebatch(c: Campaign, samples: int, batch: int) -> int:
    """Re-express the live checkpoint's step at a new batch size (a new segment); returns the new step."""
    path = c.run_dir / "checkpoint_last" / "config.json"
    info = json.loads(path.read_text())
    step = samples // batch
    info["step"] = step
    info.setdefault("train_config", {})["batch_size"] = batch
    atomic_write_text(path, json.dumps(info, indent=2))
    return step


def work(c: Campaign, *, device: str = "cpu", batch_size: int | None = None, minutes: float | None = None,
         evaluate: bool = True, max_slices: int | None = None, log=print) -> dict:
    """Train campaign ``c`` until its target, a STOP file, SIGTERM/SIGINT, ``minutes`` or ``max_slices`` training
    slices (a slice ends at ``slice_minutes`` or at an evaluation mark); returns the progress dict."""
    import torch

    cfg = c.config()
    plan = cfg.plan()
    if device == "cpu":
        torch.set_num_threads(1)
    packs = ensure_data(c, cfg, progress=log, splits=("train", "heldout") if evaluate else ("train",))
    ds = PlayDataset(packs["train"], "all", horizon=cfg.horizon(), seed=cfg.seed, **cfg.dataset_kwargs())
    stop = {"flag": False}

    def _on_signal(signum, frame):  # checkpoint at the next step and exit
        stop["flag"] = True

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    deadline = None if minutes is None else time.monotonic() + 60.0 * minutes
    batch = int(batch_size or cfg.batch_size)
    c.stop_path.unlink(missing_ok=True)
    _restore_state(c)
    p = c.progress()
    import socket

    p.update(status="running", pid=os.getpid(), host=socket.gethostname(), device=device, batch_size=batch,
             heartbeat=time.time())
    c.write_progress(p)
    slices = 0
    try:
        while True:
            p = c.progress()
            live = c.run_dir / "checkpoint_last"
            resume = (live / "config.json").is_file()
            info = json.loads((live / "config.json").read_text()) if resume else {}
            step0 = int(info.get("step", 0))
            segs = p.setdefault("segments", [])
            samples = _samples_at(segs, step0)
            if resume and int((info.get("train_config") or {}).get("batch_size") or batch) != batch:
                step0 = _rebatch(c, samples, batch)
                log(f"campaign {c.name}: new segment at {samples} samples, batch {batch}")
            if not segs or segs[-1]["device"] != device or segs[-1]["batch_size"] != batch:
                segs.append({"device": device, "batch_size": batch, "start_samples": samples, "start_step": step0,
                             "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
            p.update(samples_seen=samples, step=step0, segments=segs)
            c.write_progress(p)
            if samples >= cfg.target_samples:
                p["status"] = "finished"
                break
            if (stop["flag"] or c.stop_path.exists() or (deadline is not None and time.monotonic() > deadline)
                    or (max_slices is not None and slices >= max_slices)):
                p["status"] = "stopped"
                break
            slices += 1
            tcfg = cfg.train_config(batch, device)
            mark = (samples // cfg.eval_every_samples + 1) * cfg.eval_every_samples
            slice_end = time.monotonic() + 60.0 * cfg.slice_minutes

            def stop_check(step, step0=step0, samples=samples, mark=mark, slice_end=slice_end):
                now = time.monotonic()
                return (stop["flag"] or now > slice_end or samples + (step - step0) * batch >= mark
                        or (deadline is not None and now > deadline))

            t0 = time.monotonic()
            plan.fit(tcfg, ds, str(c.run_dir), resume=resume, stop_check=stop_check, task=cfg.task,
                     data_config={**ds.cfg.to_dict(), "campaign": c.name, "root": str(packs["train"]),
                                  "robot_num_points": cfg.robot_points})
            dt = time.monotonic() - t0
            step1 = _step_of(live)
            samples = _samples_at(segs, step1)
            kept = _sync_state(c, int(cfg.commit_cap_mb * 2**20))
            p = c.progress()
            p["committed_state"] = kept
            last_rate = (step1 - step0) * batch / max(dt, 1e-9)
            p.update(samples_seen=samples, step=step1, heartbeat=time.time(), samples_per_s=round(last_rate, 2),
                     segments=segs)
            p["compute_s"][device] = round(float(p["compute_s"].get(device, 0.0)) + dt, 1)
            c.write_progress(p)
            log(f"campaign {c.name}: {samples} samples ({last_rate:.1f}/s on {device})")
            if evaluate and eval_due(samples, cfg.eval_every_samples, p.get("evaluated_marks", [])):
                spawn_eval(c, samples)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        p = {**c.progress(), **{k: p[k] for k in ("status",) if k in p}}
        if p.get("status") == "running":
            p["status"] = "failed"  # an exception is on its way out
        p["pid"] = None
        p["heartbeat"] = time.time()
        c.write_progress(p)
    return p


def deployed(d: Path) -> Path:
    """The weights a training directory ``d`` deploys: ``checkpoint_ema`` when it keeps an EMA, else
    ``checkpoint_last`` (what campaigns evaluate and ship)."""
    ema = d / "checkpoint_ema"
    return ema if (ema / "config.json").is_file() else d / "checkpoint_last"


def eval_due(samples: int, every: int, evaluated: list) -> bool:
    """Whether the state at ``samples`` is the first one past an evaluation mark (a multiple of ``every``) that no
    evaluation in ``evaluated`` (the sample counts evaluated so far) has covered. A slice stops at the first step
    at or past a mark, so ``samples`` lands on the mark only where the batch divides it (250,000 at batch 64 does
    not: 250,048); a mark passed while the worker was stopped is evaluated at the next slice's end."""
    hit = int(samples) // int(every) * int(every)
    return hit > 0 and hit > max((int(m) // int(every) * int(every) for m in evaluated), default=0)


def spawn_eval(c: Campaign, samples: int) -> subprocess.Popen:
    """Evaluate the state at ``samples`` in a detached ``nice 19`` process on a copy of the checkpoint."""
    snap = c.data / "evals" / f"ckpt_{samples}"
    if snap.exists():
        shutil.rmtree(snap)
    src = deployed(c.run_dir)
    shutil.copytree(src, snap, ignore=shutil.ignore_patterns(*RESUME_FILES))
    p = c.progress()
    p.setdefault("evaluated_marks", []).append(samples)
    c.write_progress(p)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    cmd = ["nice", "-n", "19", sys.executable, "-m", "defwam.campaign", "_eval", c.name, str(snap), str(samples),
           "--root", str(c.root), "--weights", _weights_of(src)]
    with open(c.data / "eval.log", "a") as f:
        return subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                start_new_session=True)


# ---------------------------------------------------------------------- evaluation
def make_policy(model, robot, cfg: CampaignConfig, method: str | None = None):
    """The policy of ``method`` (default: the campaign's) over ``model``, as campaigns evaluate it:
    ``cfg.execute_steps`` plan steps per prediction, seed ``cfg.seed``, ``cfg.policy``'s fields (those of this
    method's policy config), everything else the policy's defaults."""
    m = get_method(method or cfg.method)
    pc = m.config_class()
    extra = {k: v for k, v in cfg.policy.items() if k in {f.name for f in fields(pc)}}
    return m.policy_class()(model, robot, pc(**{**extra, "execute_steps": cfg.execute_steps, "seed": cfg.seed}))


def closed_loop_pairs(model, data, cfg: CampaignConfig, limit: int | None = None, method: str | None = None) -> dict:
    """Closed loop of ``method``'s policy (default: the campaign's; :func:`make_policy`) from each episode's exact
    start toward its final state (all batched in one env): per pair final / initial per-particle L2 and the
    failure class (``no_grasp``, ``held`` to the end, ``released``)."""
    import numpy as np
    import torch

    specs = goals_from_dataset(data, split="all", limit=limit)
    env = make_env(cfg.task, num_envs=len(specs), robot_num_points=cfg.robot_points)
    pol = make_policy(model, env.robot, cfg, method)
    sc = {"particles": np.stack([s.start_scene_points for s in specs]).astype(np.float64),
          "q": np.stack([s.start_joints for s in specs]).astype(np.float64)}
    with torch.no_grad():
        recs = run_rollouts(env, pol, np.stack([s.goal_points for s in specs]), task=cfg.task,
                            cfg=RolloutConfig(max_steps=cfg.rollout_steps, patience=40), seeds=[s.seed for s in specs],
                            scene_config=sc)
    return _pair_summary(recs)


def _pair_summary(recs) -> dict:
    import numpy as np

    rows = []
    for r in recs:
        s = r.summary
        held = np.asarray(r["held"]).reshape(len(r["held"]), -1).any(axis=1)
        cls = "no_grasp" if not held.any() else ("held" if held[-1] else "released")
        init, final = float(s["initial_distance"]), float(s["final_distance"])
        rows.append({"ratio": round(final / max(init, 1e-9), 4), "init_cm": round(100 * init, 2),
                     "final_cm": round(100 * final, 2), "class": cls})
    ratios = [q["ratio"] for q in rows]
    return {"median": float(np.median(ratios)), "grasp_rate": float(np.mean([q["class"] != "no_grasp" for q in rows])),
            "share_le_0_5": float(np.mean(np.asarray(ratios) <= 0.5)),
            "mean_init_cm": float(np.mean([q["init_cm"] for q in rows])),
            "mean_final_cm": float(np.mean([q["final_cm"] for q in rows])), "pairs": rows}


def rest_direction(model, data, horizon: int, limit: int | None = None) -> dict:
    """Open-loop probe of the decision made at rest: on each episode's t = 0 sample (history [P_0, P_0], the
    final frame as goal), the cosine between the predicted and the recorded mean robot displacement at step H
    and the error of that displacement. Low cosine = the model does not know where to go from the goal alone
    (mid-episode the velocity in the history gives the direction away)."""
    import numpy as np
    import torch

    ds = PlayDataset(data, "all", horizon=horizon, seed=0, goal_final_prob=1.0, rest_start=True, history_dropout=0.0)
    idx = [i for i, (_, t) in enumerate(ds.index) if t == 0][:limit]
    cos, err = [], []
    with torch.no_grad():
        for a in range(0, len(idx), 16):
            b = [ds[i] for i in idx[a:a + 16]]
            f, _ = model.predict(torch.stack([x["robot_hist"] for x in b]), torch.stack([x["scene_hist"] for x in b]),
                                 torch.stack([x["goal"] for x in b]))
            pr, gt = f[:, -1].mean(dim=1).cpu(), torch.stack([x["robot_flow"][-1].mean(dim=0) for x in b])
            cos += torch.nn.functional.cosine_similarity(pr, gt, dim=1).tolist()
            err += (pr - gt).norm(dim=1).tolist()
    return {"cos_median": float(np.median(cos)), "err_cm_median": float(100 * np.median(err)), "samples": len(idx)}


def preset_rollouts(model, cfg: CampaignConfig, starts: int = 2, method: str | None = None) -> dict:
    """Closed loop of ``method``'s policy toward each goal preset of the task from ``starts`` random starts (env
    seeds 0..starts-1)."""
    import numpy as np
    import torch

    task = get_task(cfg.task)
    names = task.preset_names()
    env = make_env(cfg.task, num_envs=len(names) * starts, robot_num_points=cfg.robot_points)
    seeds = [k for _ in names for k in range(starts)]
    obs = env.reset(seeds)
    goals = np.stack([task.default_goal(env, n, i) for i, n in enumerate(x for x in names for _ in range(starts))])
    pol = make_policy(model, env.robot, cfg, method)
    with torch.no_grad():
        recs = run_rollouts(env, pol, goals, task=cfg.task, cfg=RolloutConfig(max_steps=cfg.rollout_steps, patience=40),
                            seeds=seeds, start=obs)
    out = _pair_summary(recs)
    out["per_preset"] = {n: float(np.median([q["ratio"] for q in out["pairs"][i * starts:(i + 1) * starts]]))
                         for i, n in enumerate(names)}
    return out


def _weights_of(d: Path) -> str:
    """Which weights a checkpoint directory holds: "ema" (an EMA checkpoint: its config says so, or its name) or "last"."""
    d = Path(d)
    if d.name == "checkpoint_ema":
        return "ema"
    try:
        return "ema" if json.loads((d / "config.json").read_text()).get("ema_decay") is not None else "last"
    except (OSError, ValueError):
        return "last"


def weights_dir(d: Path, weights: str = "deployed") -> Path:
    """``d``'s checkpoint of the chosen weights: "deployed" (:func:`deployed`), "last" or "ema"."""
    if weights == "deployed":
        return deployed(d)
    if weights not in ("last", "ema"):
        raise ValueError(f"weights must be 'deployed', 'last' or 'ema', got {weights!r}")
    out = d / f"checkpoint_{weights}"
    if not (out / "config.json").is_file():
        raise FileNotFoundError(f"{d}: no checkpoint_{weights}")
    return out


def evaluate_checkpoint(c: Campaign, ckpt, samples: int, weights: str | None = None) -> dict:
    """Held-out pairs, training pairs and goal presets for the checkpoint ``ckpt`` (the campaign's method: its
    loader and policy); appended to evals.jsonl with ``weights`` ("last" / "ema": which of the campaign's weights
    ``ckpt`` holds; default from the directory). The rest-direction probe needs flow predictions
    (``model.predict``): rows of methods without them have none."""
    import torch

    torch.set_num_threads(1)
    cfg = c.config()
    packs = {"train": c.train_pack, "heldout": c.heldout_pack}
    if not all(p.is_file() for p in packs.values()):
        packs = ensure_data(c, cfg)
    model, info = cfg.method_spec().load(ckpt, device="cpu")
    model.eval()
    t0 = time.perf_counter()
    row = {"samples": int(samples), "step": int(info.get("step", 0)), "weights": weights or _weights_of(Path(ckpt)),
           "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    if cfg.policy:  # the evaluation's policy settings (CampaignConfig.policy) when not the defaults
        row["policy"] = dict(cfg.policy)
    held = closed_loop_pairs(model, packs["heldout"], cfg)
    row["heldout"] = held
    h = model.cfg.horizon
    if callable(getattr(model, "predict", None)):
        row["rest_direction"] = {"heldout": rest_direction(model, packs["heldout"], h),
                                 "train": rest_direction(model, packs["train"], h, limit=64)}
    if cfg.eval_train_pairs:
        row["train"] = closed_loop_pairs(model, packs["train"], cfg, limit=cfg.eval_train_pairs)
    if cfg.eval_presets:
        row["presets"] = preset_rollouts(model, cfg)
    row["eval_s"] = round(time.perf_counter() - t0, 1)
    with open(c.evals_path, "a") as f:
        f.write(json.dumps(row) + "\n")
    return row


# ---------------------------------------------------------------------- shipping
def _better(new: dict, old: dict) -> bool:
    """Held-out closed loop: a lower median final / initial L2, or the same median and a lower mean final L2."""
    if abs(new["median"] - old["median"]) > 1e-6:
        return new["median"] < old["median"]
    return new["mean_final_cm"] < old["mean_final_cm"] - 1e-6


def ship(c: Campaign, target: str | os.PathLike | None = None, force: bool = False, log=print,
         weights: str = "deployed") -> dict:
    """Replace the shipped checkpoint of the campaign's task and method (:func:`ship_dir`:
    ``static/checkpoints/TASK``, ``TASK-METHOD`` for other methods than DefWAM) with the campaign's current state,
    only when its held-out closed loop beats the shipped one's on the same pairs (``force``: regardless; the
    shipped one rolls out its own method's policy). The shipped ``config.json`` carries what it observes
    (``observation``), how it acts (``policy``), its evaluation (``eval``) and where it came from (``campaign``).
    Returns the comparison."""
    cfg = c.config()
    target = Path(target) if target is not None else ship_dir(c, cfg)
    live = weights_dir(c.state, weights) if weights != "deployed" else deployed(c.state)
    if not (live / "config.json").is_file():
        raise FileNotFoundError(f"campaign {c.name}: no state to ship")
    wname = _weights_of(live)
    # a snapshot first: a running worker swaps the state every slice, and what is shipped must be what was evaluated
    snap = c.data / "ship_snapshot"
    if snap.exists():
        shutil.rmtree(snap)
    shutil.copytree(live, snap, ignore=shutil.ignore_patterns(*RESUME_FILES))
    state = snap
    step = int(json.loads((state / "config.json").read_text())["step"])
    segs = c.progress().get("segments") or []
    samples = _samples_at(segs, step) if segs else int(c.progress()["samples_seen"])
    # an evaluation of these weights at this step (rows written before "weights" was recorded were of the deployed ones)
    ev = next((e for e in reversed(c.evals()) if e.get("step") == step and e.get("policy", {}) == cfg.policy
               and e.get("weights", _weights_of(deployed(c.state))) == wname), None)
    if ev is None:
        log(f"campaign {c.name}: evaluating the current state ({samples} samples, {wname} weights) first")
        ev = evaluate_checkpoint(c, state, samples, weights=wname)
    packs = ensure_data(c, cfg)
    old = None
    if (target / "config.json").is_file():
        oi = CheckpointInfo.load(target)
        om, _ = get_method(oi.method).load(target, device="cpu")
        ocfg = CampaignConfig.from_dict({**cfg.to_dict(), "robot_points": oi.robot_num_points or 256,
                                         "execute_steps": oi.execute_steps or get_method(oi.method).execute_steps,
                                         "policy": {} if oi.subgoal_distance is None else
                                         {"subgoal_distance": oi.subgoal_distance}})
        old = closed_loop_pairs(om.eval(), packs["heldout"], ocfg, method=oi.method)
    new = ev["heldout"]
    better = old is None or _better(new, old)
    out = {"campaign": c.name, "samples": samples, "new": {k: new[k] for k in ("median", "grasp_rate", "mean_init_cm", "mean_final_cm")},
           "old": None if old is None else {k: old[k] for k in ("median", "grasp_rate", "mean_init_cm", "mean_final_cm")},
           "better": bool(better), "shipped": False, "target": str(target)}
    if not (better or force):
        log(f"campaign {c.name}: not shipped: held-out median {new['median']:.3f} (mean final {new['mean_final_cm']:.2f} cm) "
            f"does not beat the shipped {old['median']:.3f} ({old['mean_final_cm']:.2f} cm)")
        return out
    info = json.loads((state / "config.json").read_text())
    p = c.progress()
    info["observation"] = {"robot_num_points": cfg.robot_points}
    info["policy"] = {"execute_steps": cfg.execute_steps, **cfg.policy}
    info["task"] = cfg.task
    info["eval"] = to_jsonable({
        "protocol": f"closed loop on {len(new['pairs'])} held-out play pairs (seeds {cfg.data_seed + 10_000}+, "
                    f"{cfg.episode_steps}-step episodes), exact starts, final frame as goal",
        "heldout_final_over_init_median": new["median"], "heldout_grasp_rate": new["grasp_rate"],
        "heldout_mean_init_l2_cm": new["mean_init_cm"], "heldout_mean_final_l2_cm": new["mean_final_cm"],
        **({"train_final_over_init_median": ev["train"]["median"]} if "train" in ev else {}),
        **({"presets_final_over_init_median": ev["presets"]["median"],
            "presets": ev["presets"].get("per_preset")} if "presets" in ev else {}),
        "previous_heldout_final_over_init_median": None if old is None else old["median"],
        "samples_seen": samples, "compute_s": p.get("compute_s", {}), "evaluated_at": ev.get("at")})
    info["campaign"] = {"name": c.name, "samples_seen": samples, "segments": p.get("segments", []), "weights": wname}
    tmp = target.with_name(f".{target.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    shutil.copy2(state / "model.safetensors", tmp / "model.safetensors")
    (tmp / "config.json").write_text(json.dumps(info, indent=2))
    cfg.method_spec().load(tmp, device="cpu")  # it loads before it replaces anything
    publish_dir(tmp, target)
    out["shipped"] = True
    log(f"campaign {c.name}: shipped to {target}: held-out median {new['median']:.3f} (was "
        f"{'none' if old is None else format(old['median'], '.3f')}), mean final L2 {new['mean_final_cm']:.2f} cm")
    return out


def ship_dir(c: Campaign, cfg: CampaignConfig | None = None) -> Path:
    """Where ``ship`` writes by default: ``static/checkpoints/TASK`` for DefWAM (the inspector's and the demos'
    model), ``static/checkpoints/TASK-METHOD`` for every other method."""
    cfg = cfg or c.config()
    name = cfg.task if cfg.method == DEFAULT_METHOD else f"{cfg.task}-{cfg.method}"
    return c.root / "static" / "checkpoints" / name


def adopt(c: Campaign, run_dir: str | os.PathLike, overrides: dict | None = None, log=print) -> dict:
    """Create campaign ``c`` from a training run made elsewhere (a GPU lease's ``bench/scale.py`` run, brought back
    as ``RUN/checkpoint_last`` [+ ``checkpoint_ema``, ``log.csv``]): the recipe (model, sample settings,
    augmentation, EMA) is read from the run's checkpoint, so the campaign trains and evaluates the same thing; the
    run becomes the campaign's first segment (the run's device and batch size; samples = step x batch; compute =
    the run's training seconds from its log). ``overrides``: CampaignConfig fields the run does not fix (data
    episodes and seed, target samples, the CPU batch size and lr of later segments, evaluation settings). Then
    ``campaign eval`` / ``ship`` / ``resume`` work as for any campaign. The run's optimizer state, when absent,
    restarts (AdamW's moments) at the first resumed step. Returns the progress dict."""
    import csv

    from defwam.model.checkpoint import read_info  # lazy: torch; `defwam campaign --help` / `status` import this module
    run = Path(run_dir)
    last = run / "checkpoint_last"
    if c.exists():
        raise ValueError(f"campaign {c.name!r} exists ({c.spec_path}); adopt creates a new one")
    if not (last / "config.json").is_file() or not (last / "model.safetensors").is_file():
        raise FileNotFoundError(f"{run}: no checkpoint_last/model.safetensors + config.json to adopt")
    info = read_info(last)
    tc, mc, dc = info.get("train_config") or {}, info.get("model_config") or {}, info.get("data_config") or {}
    batch, step = int(tc.get("batch_size") or 0), int(info.get("step") or 0)
    if batch < 1 or step < 1 or not mc:
        raise ValueError(f"{run}: the checkpoint records no train_config.batch_size / step / model_config")
    reserved = {"split", "horizon", "seed"}
    samples_kw = {k: v for k, v in dc.items() if k in PlayDatasetConfig.__dataclass_fields__ and k not in reserved}
    kw = dict(overrides or {})
    cfg = CampaignConfig(name=c.name, augment=bool(tc.get("augment", False)), ema_decay=float(tc.get("ema_decay") or 0.0),
                         model=dict(mc), samples=samples_kw, **kw)
    if cfg.model_config().to_dict() != DefWAMConfig.from_dict(mc).to_dict():
        raise ValueError(f"{run}: the campaign's recipe would not be the run's model")
    samples = step * batch
    if samples >= cfg.target_samples:
        raise ValueError(f"{run}: the run saw {samples} samples, not fewer than target_samples {cfg.target_samples}")
    device = str(tc.get("device") or "cpu").split(":")[0]
    secs = 0.0
    if (run / "log.csv").is_file():
        with open(run / "log.csv", newline="") as f:
            rows = [r for r in csv.DictReader(f) if r.get("elapsed_s")]
        secs = float(rows[-1]["elapsed_s"]) if rows else 0.0
    c.dir.mkdir(parents=True, exist_ok=True)
    if c.run_dir.exists():
        shutil.rmtree(c.run_dir)
    c.run_dir.mkdir(parents=True)
    shutil.copytree(last, c.run_dir / "checkpoint_last")
    if ((run / "checkpoint_ema") / "model.safetensors").is_file():
        shutil.copytree(run / "checkpoint_ema", c.run_dir / "checkpoint_ema")
    if (run / "log.csv").is_file():
        shutil.copy2(run / "log.csv", c.run_dir / "log.csv")
    atomic_write_json(c.spec_path, cfg.to_dict())
    p = c.progress()
    p.update(samples_seen=samples, step=step, batch_size=batch, status="stopped", device=device,
             compute_s={device: round(secs, 1)},
             segments=[{"device": device, "batch_size": batch, "start_samples": 0, "start_step": 0,
                        "started": info.get("saved_at") or time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                        "adopted_from": str(run), "data_root": dc.get("root")}])
    c.write_progress(p)
    p["committed_state"] = _sync_state(c, int(cfg.commit_cap_mb * 2**20))
    c.write_progress(p)
    log(f"campaign {c.name}: adopted {run} ({samples:,} samples at batch {batch} on {device}, {secs / 60:.1f} min)")
    return p


# ---------------------------------------------------------------------- status
def _loss_trend(log_csv: Path, windows: int = 4) -> list[float]:
    import csv

    if not log_csv.is_file():
        return []
    with open(log_csv, newline="") as f:
        losses = [float(r["loss"]) for r in csv.DictReader(f) if r.get("loss")]
    if not losses:
        return []
    import statistics

    k = max(1, len(losses) // windows)  # medians: single batches of play data differ by 3x
    return [round(statistics.median(losses[i:i + k]), 3) for i in range(0, len(losses), k)][-windows:]


def status(c: Campaign) -> dict:
    cfg = c.config()
    p = c.progress()
    alive = _alive(p.get("pid"), p.get("host"))
    rate = p.get("samples_per_s") or 0
    left = max(0, cfg.target_samples - int(p["samples_seen"]))
    state = p.get("status", "new")
    if state == "running" and not alive:
        state = "dead (worker gone; resume it)"
    samples_seen, step = int(p["samples_seen"]), p.get("step", 0)
    if alive and p.get("segments"):  # between checkpoints: the live log's last row
        import csv

        try:
            with open(c.run_dir / "log.csv", newline="") as f:
                last = list(csv.DictReader(f))[-1]
            step = max(int(step), int(last["step"]))
            samples_seen = max(samples_seen, _samples_at(p["segments"], step))
            rate = float(last.get("samples_per_s") or rate)
        except (OSError, IndexError, KeyError, ValueError):
            pass
        left = max(0, cfg.target_samples - samples_seen)
    return {"name": c.name, "task": cfg.task, "method": cfg.method, "status": state, "alive": alive, "pid": p.get("pid") if alive else None,
            "samples_seen": samples_seen, "target_samples": cfg.target_samples, "step": step,
            "samples_per_s": rate, "compute_s": p.get("compute_s", {}),
            "core_hours_cpu": round(float(p.get("compute_s", {}).get("cpu", 0.0)) / 3600, 3),
            "eta_s": round(left / rate) if rate else None, "loss_trend": _loss_trend(c.state / "log.csv"),
            "segments": p.get("segments", []), "evals": [
                {"samples": e["samples"], "heldout_median": round(e["heldout"]["median"], 3),
                 "heldout_grasp_rate": round(e["heldout"]["grasp_rate"], 3),
                 "heldout_l2_cm": [round(e["heldout"]["mean_init_cm"], 2), round(e["heldout"]["mean_final_cm"], 2)],
                 **({"train_median": round(e["train"]["median"], 3)} if "train" in e else {}),
                 **({"rest_cos_heldout": round(e["rest_direction"]["heldout"]["cos_median"], 2)} if "rest_direction" in e else {}),
                 **({"presets_median": round(e["presets"]["median"], 3)} if "presets" in e else {})}
                for e in c.evals()][-8:],
            "commit_bytes": c.commit_bytes()}


def _print_status(s: dict) -> None:
    def dur(x):
        return "-" if x is None else f"{x / 3600:.1f} h" if x >= 3600 else f"{x / 60:.0f} min"

    print(f"campaign {s['name']} ({s['task']}, {s['method']}): {s['status']}" + (f", pid {s['pid']}" if s["pid"] else ""))
    print(f"  samples {s['samples_seen']:,} / {s['target_samples']:,} ({100 * s['samples_seen'] / s['target_samples']:.1f} %), "
          f"step {s['step']}, {s['samples_per_s']} samples/s, ETA {dur(s['eta_s'])}")
    print("  compute: " + (", ".join(f"{k} {dur(v)}" for k, v in s["compute_s"].items()) or "none yet"))
    print(f"  loss trend (medians of the log's quarters): {s['loss_trend']}")
    print(f"  committed state: {s['commit_bytes'] / 2**20:.1f} MB (cap {MAX_COMMIT_BYTES / 2**20:.0f} MB)")
    if s["evals"]:
        print(f"  {'samples':>9} {'held-out med':>13} {'grasp':>6} {'L2 cm (start -> end)':>21} {'train med':>10} {'presets':>8}"
              f" {'rest cos':>9}")
        for e in s["evals"]:
            print(f"  {e['samples']:>9} {e['heldout_median']:>13.3f} {e['heldout_grasp_rate']:>6.2f} "
                  f"{e['heldout_l2_cm'][0]:>10.2f} -> {e['heldout_l2_cm'][1]:<7.2f} {e.get('train_median', float('nan')):>10.3f} "
                  f"{e.get('presets_median', float('nan')):>8.3f} {e.get('rest_cos_heldout', float('nan')):>9.2f}")
    else:
        print("  no evaluations yet")


# ---------------------------------------------------------------------- commands
def _launch_worker(c: Campaign, extra: list[str]) -> int:
    c.data.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    cmd = ["nice", "-n", "5", sys.executable, "-m", "defwam.campaign", "_work", c.name, "--root", str(c.root), *extra]
    with open(c.log_path, "a") as f:
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                start_new_session=True, cwd=str(Path.cwd()))
    return proc.pid


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="campaign_cmd", metavar="ACTION", required=True)
    st = sub.add_parser("start", help="create a campaign and start its worker (detached)")
    st.add_argument("name")
    for f, kw in (("task", {}), ("train_episodes", {"type": int}), ("heldout_episodes", {"type": int}),
                  ("target_samples", {"type": int}), ("batch_size", {"type": int}), ("lr", {"type": float}),
                  ("eval_every_samples", {"type": int}), ("slice_minutes", {"type": float}), ("seed", {"type": int}),
                  ("data_seed", {"type": int}), ("ema_decay", {"type": float}), ("episode_steps", {"type": int}),
                  ("robot_points", {"type": int}), ("rollout_steps", {"type": int})):
        st.add_argument("--" + f.replace("_", "-"), dest=f, default=None, **kw,
                        help=f"CampaignConfig.{f} (default {getattr(CampaignConfig, f, None) if f != 'model' else ''})")
    st.add_argument("--augment", action="store_true", help="rotation / translation augmentation")
    st.add_argument("--method", default=None, help="the method trained (the registry's names; default "
                    f"{DEFAULT_METHOD}); its plan's defaults fill lr / execute steps not given")
    st.add_argument("--execute-steps", dest="execute_steps", type=int, default=None,
                    help="CampaignConfig.execute_steps: plan steps executed per prediction in evaluation")
    st.add_argument("--train", default=None, metavar="JSON", help="more fields of the method's train config "
                    "(e.g. {\"pretrain_steps\": 2000} for sculptdiff)")
    st.add_argument("--model", default=None, metavar="JSON", help="the method's model-config fields of the recipe "
                    "(DefWAMConfig / DiffusionConfig)")
    st.add_argument("--samples", default=None, metavar="JSON", help="PlayDataset fields (goal relabelling, ...)")
    st.add_argument("--policy", default=None, metavar="JSON", help="policy-config fields in evaluation and in a "
                    "shipped checkpoint (e.g. {\"subgoal_distance\": 0.045})")
    st.add_argument("--datagen", default=None, metavar="JSON", help="DatagenConfig fields of the play data "
                    "(e.g. {\"hang_share\": 1.0} for rope-hang)")
    for name, helptext in (("status", "samples, rate, compute, ETA, loss trend, evaluations"),
                           ("stop", "checkpoint now and stop the worker"), ("eval", "evaluate the current state now")):
        q = sub.add_parser(name, help=helptext)
        q.add_argument("name")
        if name == "status":
            q.add_argument("--json", action="store_true")
        if name == "eval":
            q.add_argument("--weights", choices=("deployed", "last", "ema"), default="deployed",
                           help="which weights: the deployed ones (EMA when kept), the last or the EMA")
    rs = sub.add_parser("resume", help="continue a campaign (this machine or a fresh one)")
    rs.add_argument("name")
    rs.add_argument("--device", default="cpu")
    rs.add_argument("--batch", type=int, default=None, help="batch size of this segment (a GPU: e.g. 256)")
    rs.add_argument("--minutes", type=float, default=None, help="stop after this many minutes")
    rs.add_argument("--foreground", action="store_true", help="run in this process (a GPU lease, a test)")
    rs.add_argument("--no-eval", action="store_true", help="no evaluation processes (a machine without the simulator)")
    sh = sub.add_parser("ship", help="replace static/checkpoints/TASK when the campaign's held-out closed loop beats it")
    sh.add_argument("name")
    sh.add_argument("--to", default=None, help="checkpoint directory to replace (default static/checkpoints/TASK)")
    sh.add_argument("--force", action="store_true", help="ship even when it does not beat the shipped one")
    sh.add_argument("--weights", choices=("deployed", "last", "ema"), default="deployed",
                    help="which of the campaign's weights to ship (default: the EMA when kept, else the last)")
    ad = sub.add_parser("adopt", help="create a campaign from a run trained elsewhere (a GPU lease): its recipe and "
                                      "state become the campaign's first segment")
    ad.add_argument("name")
    ad.add_argument("run_dir", help="the run's folder (checkpoint_last [+ checkpoint_ema, log.csv])")
    for f in ("task", "train_episodes", "heldout_episodes", "target_samples", "batch_size", "lr", "eval_every_samples",
              "data_seed", "episode_steps", "robot_points", "execute_steps"):
        ad.add_argument("--" + f.replace("_", "-"), dest=f, default=None, type=str if f == "task" else (float if f == "lr" else int),
                        help=f"CampaignConfig.{f} (default {getattr(CampaignConfig, f, None)})")
    sub.add_parser("list", help="every campaign and its status")
    for name in ("_work", "_eval"):  # internal: the detached worker and evaluation processes
        q = sub.add_parser(name)
        q.add_argument("name")
        if name == "_eval":
            q.add_argument("ckpt")
            q.add_argument("samples", type=int)
            q.add_argument("--weights", default=None)
        q.add_argument("--root", default=".")
        q.add_argument("--device", default="cpu")
        q.add_argument("--batch", type=int, default=None)
        q.add_argument("--minutes", type=float, default=None)
        q.add_argument("--no-eval", action="store_true")


def _json_arg(s, what):
    if s is None:
        return {}
    try:
        v = json.loads(s)
    except ValueError as exc:
        raise ValueError(f"--{what}: not JSON ({exc})") from None
    if not isinstance(v, dict):
        raise ValueError(f"--{what} must be a JSON object")
    return v


def run(args: argparse.Namespace) -> int:
    act = args.campaign_cmd
    if act == "list":
        base = CAMPAIGNS_DIR
        names = sorted(p.name for p in base.iterdir() if (p / "campaign.json").is_file()) if base.is_dir() else []
        for n in names:
            s = status(Campaign(n))
            print(f"{n}: {s['status']}, {s['samples_seen']:,} / {s['target_samples']:,} samples")
        return 0
    c = Campaign(args.name, getattr(args, "root", "."))
    if act == "adopt":
        kw = {k: getattr(args, k) for k in ("task", "train_episodes", "heldout_episodes", "target_samples", "batch_size",
                                            "lr", "eval_every_samples", "data_seed", "episode_steps", "robot_points",
                                            "execute_steps") if getattr(args, k) is not None}
        p = adopt(c, args.run_dir, kw)
        print(f"campaign {c.name}: {p['samples_seen']:,} samples adopted; `defwam campaign eval {c.name}`, then "
              f"`ship` or `resume`")
        return 0
    if act == "start":
        if c.exists():
            raise ValueError(f"campaign {c.name!r} exists ({c.spec_path}); use `defwam campaign resume {c.name}`")
        kw = {k: getattr(args, k) for k in ("task", "train_episodes", "heldout_episodes", "target_samples", "batch_size",
                                            "lr", "eval_every_samples", "slice_minutes", "seed", "data_seed", "ema_decay",
                                            "execute_steps", "episode_steps", "robot_points", "rollout_steps")
              if getattr(args, k) is not None}
        method = args.method or DEFAULT_METHOD
        kw = {**get_method(method).training_plan().defaults, **kw}  # the method's defaults where none was given
        cfg = CampaignConfig(name=c.name, augment=bool(args.augment), model=_json_arg(args.model, "model"),
                             samples=_json_arg(args.samples, "samples"), method=method,
                             train=_json_arg(args.train, "train"), datagen=_json_arg(args.datagen, "datagen"),
                             policy=_json_arg(args.policy, "policy"), **kw)
        c.dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(c.spec_path, cfg.to_dict())
        c.write_progress(c.progress())
        pid = _launch_worker(c, [])
        print(f"campaign {c.name}: worker {pid} started (log {c.log_path}); `defwam campaign status {c.name}`")
        return 0
    if not c.exists():
        raise FileNotFoundError(f"no campaign {c.name!r} (no {c.spec_path})")
    if act == "status":
        s = status(c)
        print(json.dumps(s)) if args.json else _print_status(s)
        return 0
    if act == "stop":
        p = c.progress()
        c.data.mkdir(parents=True, exist_ok=True)
        c.stop_path.touch()
        if _alive(p.get("pid"), p.get("host")):
            os.kill(int(p["pid"]), signal.SIGTERM)
            for _ in range(600):
                if not _alive(p["pid"]):
                    break
                time.sleep(0.1)
        print(f"campaign {c.name}: {c.progress().get('status')} at {c.progress()['samples_seen']:,} samples")
        return 0
    if act == "eval":
        ck = weights_dir(c.state, args.weights) if args.weights != "deployed" else deployed(c.state)
        if not (ck / "config.json").is_file():
            raise FileNotFoundError(f"campaign {c.name}: no state to evaluate yet")
        row = evaluate_checkpoint(c, ck, c.progress()["samples_seen"], weights=_weights_of(ck))
        print(json.dumps({k: (v["median"] if isinstance(v, dict) and "median" in v else v) for k, v in row.items()}))
        return 0
    if act == "ship":
        out = ship(c, args.to, force=args.force, weights=args.weights)
        print(json.dumps(out))
        return 0 if out["shipped"] else 1
    if act == "resume":
        if _alive(c.progress().get("pid"), c.progress().get("host")):
            raise ValueError(f"campaign {c.name} is running (pid {c.progress()['pid']})")
        if args.foreground:
            work(c, device=args.device, batch_size=args.batch, minutes=args.minutes, evaluate=not args.no_eval)
            _print_status(status(c))
            return 0
        extra = ["--device", args.device] + (["--batch", str(args.batch)] if args.batch else []) + (
            ["--minutes", str(args.minutes)] if args.minutes else []) + (["--no-eval"] if args.no_eval else [])
        pid = _launch_worker(c, extra)
        print(f"campaign {c.name}: worker {pid} resumed (log {c.log_path})")
        return 0
    if act == "_work":
        work(c, device=args.device, batch_size=args.batch, minutes=args.minutes, evaluate=not args.no_eval)
        return 0
    if act == "_eval":
        try:
            evaluate_checkpoint(c, args.ckpt, args.samples, weights=args.weights)
        finally:
            shutil.rmtree(args.ckpt, ignore_errors=True)
        return 0
    raise ValueError(f"unknown action {act!r}")


if __name__ == "__main__":
    p = argparse.ArgumentParser(prog="defwam campaign")
    add_arguments(p)
    raise SystemExit(run(p.parse_args()))
