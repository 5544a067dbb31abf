"""Helpers for the app tests and benchmarks: a tiny random-init checkpoint and a real `defwam serve` subprocess."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent  # repository root


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tiny_checkpoint(ckpt_dir: Path, name: str = "tiny-rope", task: str = "rope") -> Path:
    """A random-init DefWAM (preset tiny, H=4) saved with defwam.model.save_checkpoint (real model forward)."""
    import torch

    from defwam.model import DefWAM, DefWAMConfig, save_checkpoint

    torch.manual_seed(0)
    return save_checkpoint(ckpt_dir / name, DefWAM(DefWAMConfig(preset="tiny", horizon=4)), extra={"task": task})


def tiny_baseline_checkpoint(ckpt_dir: Path, name: str = "tiny-dp3", task: str = "rope") -> Path:
    """A random-init GC-DP3 baseline (preset tiny, gripper dof 8) saved as a baseline checkpoint: it drives
    rollouts through ``defwam.policy.from_checkpoint`` but predicts no scene (no steering, no previews)."""
    import torch

    from defwam.baselines.checkpoint import save_baseline_checkpoint
    from defwam.baselines.model import DiffusionConfig, GoalDiffusionPolicy
    from defwam.robot import RobotConfig, RobotModel

    torch.manual_seed(0)
    model = GoalDiffusionPolicy(DiffusionConfig(method="gc-dp3", preset="tiny", dof=8))
    rm = RobotModel(RobotConfig(kind="gripper"))
    model.set_normalizer(rm.lower, rm.upper)
    return save_baseline_checkpoint(ckpt_dir / name, model, extra={"task": task})


def broken_checkpoint(ckpt_dir: Path, name: str = "broken") -> Path:
    """A directory that looks like a checkpoint but whose weights cannot be loaded (fails inside the worker)."""
    d = ckpt_dir / name
    d.mkdir(parents=True, exist_ok=True)
    (d / "config.json").write_text('{"format": "defwam-checkpoint", "format_version": 1, "model_config": {"preset": "tiny", "horizon": 4}}')
    (d / "model.safetensors").write_bytes(b"\x00" * 64)
    os.utime(d, (1, 1))  # oldest: never picked as "newest"
    return d


class Server:
    """``defwam serve`` in a subprocess on free ports; ``.api`` is an httpx client of its REST API."""

    def __init__(self, sessions: Path, ckpts: Path, screenshots: bool = False, workers: int = 1,
                 extra_args: tuple[str, ...] = ()) -> None:
        self.api_port, self.ui_port = free_port(), free_port()
        cmd = [sys.executable, "-m", "defwam.cli", "serve", "--port", str(self.ui_port), "--api-port", str(self.api_port),
               "--sessions", str(sessions), "--checkpoint-dir", str(ckpts), "--workers", str(workers), "--torch-threads", "1"]
        if not screenshots:
            cmd.append("--no-screenshots")
        else:
            cmd += ["--render-port", str(free_port())]
        cmd += list(extra_args)
        env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
        self.log_path = sessions.parent / f"serve-{self.api_port}.log"
        self._log = open(self.log_path, "w")
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=self._log, stderr=subprocess.STDOUT)
        self.base = f"http://127.0.0.1:{self.api_port}"
        self.api = httpx.Client(base_url=self.base, timeout=60.0)
        self._wait()

    def _wait(self, timeout: float = 90.0) -> None:
        t0 = time.time()
        while time.time() - t0 < timeout:
            if self.proc.poll() is not None:
                raise RuntimeError(f"defwam serve exited early:\n{self.log()}")
            try:
                if self.api.get("/api/health").status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.3)
        raise TimeoutError(f"defwam serve did not come up:\n{self.log()}")

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text()[-4000:]

    @property
    def ui_url(self) -> str:
        for line in self.log().splitlines():
            if "inspector UI:" in line:
                return line.split("UI:", 1)[1].strip()
        return f"http://127.0.0.1:{self.ui_port}/"

    def wait_job(self, job_id: str, timeout: float = 120.0) -> dict:
        t0 = time.time()
        while time.time() - t0 < timeout:
            j = self.api.get(f"/api/jobs/{job_id}").json()
            if j["status"] in ("done", "failed", "cancelled"):
                return j
            time.sleep(0.2)
        raise TimeoutError(f"job {job_id} still {j['status']}")

    def stop(self) -> None:
        self.api.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()


def wait_until(cond, timeout: float = 30.0, what: str = "condition"):
    """Poll ``cond()`` every 50 ms until it returns something truthy (returned) or ``timeout`` s pass (AssertionError)."""
    t0 = time.time()
    while time.time() - t0 < timeout:
        v = cond()
        if v:
            return v
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def read_viser(data: bytes) -> dict:
    """A ``.viser`` recording read back (viser's serializer format: an 8-byte size, then zstd of an 8-byte msgpack
    length, the msgpack payload and 8-byte aligned binary buffers): ``{"duration": s, "version": viser's,
    "messages": [(time, message dict)], "buffers": [bytes]}``; a message's binary field is ``{"__binary_index": i,
    "dtype": ...}`` into ``buffers``."""
    import msgspec
    import zstandard

    size = int.from_bytes(data[:8], "little")
    inner = zstandard.ZstdDecompressor().decompress(data[8:], max_output_size=size)
    n = int.from_bytes(inner[:8], "little")
    payload = msgspec.msgpack.decode(inner[8:8 + n])
    buffers, off = [], 8 + n
    for length in payload["binaryBufferLengths"]:
        off += (8 - off % 8) % 8
        buffers.append(inner[off:off + length])
        off += length
    return {"duration": payload["durationSeconds"], "version": payload["viserVersion"],
            "messages": [(float(t), m) for t, m in payload["messages"]], "buffers": buffers}


def viser_point_frames(rec: dict, name: str) -> list[tuple[float, "np.ndarray"]]:
    """[(time, points (N, 3))] of point-cloud node ``name`` in a :func:`read_viser` recording: its creation and
    every later points update, in order."""
    import numpy as np

    out = []
    for t, m in rec["messages"]:
        if m.get("name") != name:
            continue
        ref = (m.get("props") or {}).get("points") if m["type"] == "PointCloudMessage" else (
            (m.get("updates") or {}).get("points") if m["type"] == "SceneNodeUpdateMessage" else None)
        if isinstance(ref, dict) and "__binary_index" in ref:
            out.append((t, np.frombuffer(rec["buffers"][ref["__binary_index"]], dtype=ref["dtype"]).reshape(-1, 3)))
    return out


def read_rrd(data: bytes) -> dict:
    """A Rerun ``.rrd`` recording read back with Rerun's own reader (``rerun.chunk.RrdReader``):
    ``{entity path: {component column: [(step, value)]}}`` for the rows on the ``step`` timeline (a point cloud's
    value: its (N, 3) positions; a scalar's: a float), plus ``"static"``: {entity path: [component columns]}."""
    import tempfile

    import numpy as np
    from rerun.chunk import RrdReader

    with tempfile.NamedTemporaryFile(suffix=".rrd") as fh:
        fh.write(data)
        fh.flush()
        chunks = list(RrdReader(fh.name).stream())
    out: dict = {"static": {}}
    for ch in chunks:
        rb = ch.to_record_batch()
        cols = [c for c in rb.schema.names if ":" in c and c not in ("log_time", "step")]
        if ch.is_static:
            out["static"].setdefault(ch.entity_path, []).extend(cols)
            continue
        if "step" not in rb.schema.names:
            continue
        steps = rb.column("step").to_pylist()
        for c in cols:
            vals = rb.column(c).to_pylist()
            rows = out.setdefault(ch.entity_path, {}).setdefault(c, [])
            for s, v in zip(steps, vals):
                if v is None:
                    continue
                rows.append((int(s), np.asarray(v, np.float64) if c.endswith("positions") else float(v[0])))
    for ent in out:
        if ent != "static":
            for c in out[ent]:
                out[ent][c].sort(key=lambda x: x[0])
    return out
