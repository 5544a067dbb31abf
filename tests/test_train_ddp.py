"""Data-parallel training (issue 12): a real 2-process gloo job on the CPU, launched the way torchrun launches it
(RANK / WORLD_SIZE / LOCAL_RANK / MASTER_ADDR / MASTER_PORT in the environment, one thread each), checked
against the single-process run of the same global batches: the DDP job stopped after 2 steps and resumed to
step 4 ends with the same parameters and logs the same losses as 4 uninterrupted single-process steps, and only
rank 0 writes files."""

from __future__ import annotations

import csv
import os
import socket
import subprocess
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
STEPS, BATCH = 4, 4


def _dataset(n: int = 8) -> list[dict]:
    """Small fixed samples (32 robot, 24 scene, 24 goal points; horizon 8), every point valid (equal loss
    normalisers on every rank, the condition for DDP == single process)."""
    g = torch.Generator().manual_seed(123)
    out = []
    for _ in range(n):
        robot = torch.tensor([0.5, 0.0, 0.15]) + (torch.rand(32, 3, generator=g) - 0.5) * 0.1
        scene = torch.tensor([0.5, 0.0, 0.01]) + (torch.rand(24, 3, generator=g) - 0.5) * torch.tensor([0.3, 0.3, 0.01])
        v = (torch.rand(3, generator=g) - 0.5) * 0.02
        out.append({
            "robot_hist": torch.stack([robot - v, robot]),
            "scene_hist": torch.stack([scene, scene]),
            "goal": scene + (torch.rand(24, 3, generator=g) - 0.5) * 0.05,
            "robot_flow": torch.arange(1, 9).float()[:, None, None] * v.expand(1, 32, 3),
            "scene_flow": (torch.rand(8, 24, 3, generator=g) - 0.5) * 0.01,
        })
    return out


def _config():
    from defwam.model import DefWAMConfig
    from defwam.train import TrainConfig

    # no order shuffles and no drop path: the only randomness left is the (rank-sliced) batch and augmentation
    return TrainConfig(model=DefWAMConfig(preset="tiny", shuffle_orders=False, drop_path=0.0), steps=STEPS,
                       batch_size=BATCH, lr=3e-3, warmup_steps=1, val_every=0, ckpt_every=0, log_every=1,
                       seed=0, device="cpu", tensorboard=False, progress=False, augment=True)


def _worker(out_dir: str, stop_after: int, resume: bool) -> None:
    torch.set_num_threads(1)
    from defwam.train import train

    train(_config(), _dataset(), None, out_dir, resume=resume, stop_after=stop_after)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(out_dir: Path, stop_after: int, resume: bool, world: int = 2) -> None:
    port = _free_port()
    procs = []
    for rank in range(world):
        env = {**os.environ, "RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": str(world),
               "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "OMP_NUM_THREADS": "1"}
        procs.append(subprocess.Popen(
            [sys.executable, __file__, "--worker", str(out_dir), str(stop_after), str(int(resume))], env=env,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    outs = []
    for p in procs:
        try:
            outs.append(p.communicate(timeout=120)[0])
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
    for p, o in zip(procs, outs):
        assert p.returncode == 0, o[-3000:]


def _losses(path: Path) -> dict[int, float]:
    with open(path, newline="") as f:
        return {int(r["step"]): float(r["loss"]) for r in csv.DictReader(f) if r["loss"]}


def test_two_process_gloo_equals_single_process_and_resumes(tmp_path):
    from safetensors.torch import load_file

    from defwam.train import train

    torch.set_num_threads(1)
    single = tmp_path / "single"
    train(_config(), _dataset(), None, single)
    ddp = tmp_path / "ddp"
    _launch(ddp, stop_after=2, resume=False)
    info = (ddp / "checkpoint_last" / "config.json").read_text()
    assert '"step": 2' in info
    _launch(ddp, stop_after=STEPS, resume=True)
    a = load_file(str(single / "checkpoint_last" / "model.safetensors"))
    b = load_file(str(ddp / "checkpoint_last" / "model.safetensors"))
    assert a.keys() == b.keys()
    # The two runs sum the same gradients in another order (per-rank halves, then gloo's all-reduce); Adam's
    # normalisation amplifies that float noise where a gradient is near zero: one weight of 27,648 differed by
    # 2.2e-5 on a 2-core machine (2026-12-21). 1e-4 is still 30x below one Adam step of these runs (lr 3e-3
    # per step), so wrong slicing or averaging still fails, as do the loss checks below.
    for k in a:
        torch.testing.assert_close(b[k], a[k], rtol=1e-3, atol=1e-4, msg=lambda m: f"{k}: {m}")
    # the parameters did move (the comparison is not between two untouched initialisations)
    from defwam.model import DefWAM

    torch.manual_seed(0)
    init = DefWAM(_config().model).state_dict()
    moved = sum(int(not torch.allclose(init[k], a[k])) for k in a)
    assert moved > len(a) // 2
    la, lb = _losses(single / "log.csv"), _losses(ddp / "log.csv")
    assert sorted(lb) == list(range(1, STEPS + 1)) and sorted(la) == sorted(lb)
    for s in la:
        assert abs(la[s] - lb[s]) <= 1e-4 * max(1.0, abs(la[s])), (s, la[s], lb[s])
    # rank 0 alone writes: one log, one summary saying world_size 2
    assert '"world_size": 2' in (ddp / "summary.json").read_text()


if __name__ == "__main__" and len(sys.argv) > 1 and sys.argv[1] == "--worker":
    _worker(sys.argv[2], int(sys.argv[3]), bool(int(sys.argv[4])))
