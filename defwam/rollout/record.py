"""The rollout record (``RolloutRecord``): its file format, save and load.

A record holds everything one closed-loop rollout (:mod:`defwam.rollout.loop`) saw, did and imagined:
``config`` (how it was made), ``summary`` (final metrics) and ``arrays`` (the layout below).

On disk a record is a directory with two files:

- ``record.json``: ``{"format": "defwam-rollout", "version": 1, "config": {...}, "summary": {...},
  "arrays": {name: {"shape": [...], "dtype": "..."}}}`` (the array index is informational).
- ``record.npz``: the arrays below (``numpy.savez_compressed``, loaded with ``allow_pickle=False``).

Each file is written atomically (:mod:`defwam.io`: a temporary name in the same directory, fsync,
``os.replace``; npz first, JSON last), so a reader never sees a half-written file. The JSON is strict
(NaN / inf stored as null, keys sorted).

Array layout (T = executed env steps incl. settling, P = predictions (replans), H = horizon,
N_r robot points, N_s all scene particles, S = scene points given to the model, N_g goal points,
N_o obstacle points, K steering samples, D steering depth; metres, world frame)::

    robot_points      (T+1, N_r, 3) float32   observed robot points, frame 0 = after reset
    scene_points      (T+1, N_s, 3) float32   all particles (full state), fixed order
    visible           (T+1, N_s) bool         camera visibility (all True without partial views)
    joints            (T+1, dof) float32      joint positions
    grasp_state       (T+1,) bool             observed grasp command state
    held              (T+1, N_s) bool         particles attached to the gripper
    obstacle_points   (N_o, 3) float32        obstacle surface points (frame 0; static obstacles)
    goal              (N_g, 3) float32        the full goal cloud (metrics use it)
    goal_model        (G, 3) float32          the (subsampled) goal the model saw
    goal_distance     (T+1,) float32          per-frame goal distance (task metric: per-particle L2 for
                                              rope tasks, Chamfer (mean convention) for granular)
    action_joints     (T, dof) float32        joint targets sent at step i (obs i -> obs i+1)
    action_grasp      (T,) bool               grasp command sent at step i
    settling          (T,) bool               True for the post-rollout release/settle steps
    pred_index        (T,) int64              index into the P predictions of the plan step i came from
                                              (-1 for settle steps)
    plan_step         (T,) int64              which step of that plan was executed (0..k-1; -1 settle)
    pred_t            (P,) int64              env step at which prediction p was made
    pred_robot        (P, H, N_r, 3) float32  predicted robot points P_t + flow (the IK targets)
    pred_scene        (P, H, S, 3) float32    predicted scene points (for the S model points)
    scene_index       (P, S) int64            particle indices (into N_s) of the model's scene points
    pred_grasp        (P, H) bool             grasp from the predicted finger width
    pred_width        (P, H) float32          predicted gripper width (NaN for the paddle)
    ik_q              (P, H, dof) float32     IK solutions for every horizon step
    ik_error          (P, H) float32          mean IK point error per step, metres
    predict_s, ik_s   (P,) float32            wall time of prediction (incl. steering) / IK, seconds

  with steering (``config["policy"]["steer"]`` true) also:

    steer_deltas          (P, K, 3) float32          offsets of the previous robot frame (row 0 zero)
    steer_chosen          (P,) int64                 executed sample
    steer_fallback        (P,) bool                  all samples collided; least-colliding executed
    steer_collision_count (P, K) int64               colliding (point, depth, step) triples per sample
    imagined_robot        (P, K, D, H, N_r, 3)       imagined absolute robot points (float32, or float16
                                                     when saved with ``imagined_float16``)
    imagined_scene        (P, K, D, H, S, 3)         imagined absolute scene points (same dtype)
    robot_collision       (P, K, D, H, N_r) bool     per-point collision flags
    scene_collision       (P, K, D, H, S) bool
"""

from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from defwam.io import atomic_write_bytes, atomic_write_json

__all__ = ["RolloutRecord", "FORMAT", "VERSION"]

FORMAT = "defwam-rollout"
VERSION = 1
_IMAGINED = ("imagined_robot", "imagined_scene")


@dataclass
class RolloutRecord:
    """A rollout: ``config`` (how it was made), ``summary`` (final metrics), ``arrays`` (layout above)."""

    config: dict = field(default_factory=dict)
    summary: dict = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)

    def __getitem__(self, key: str) -> np.ndarray:
        return self.arrays[key]

    @property
    def num_steps(self) -> int:
        return int(self.arrays["action_joints"].shape[0]) if "action_joints" in self.arrays else 0

    @property
    def steered(self) -> bool:
        return "steer_chosen" in self.arrays

    def save(self, out_dir: str | os.PathLike, imagined_float16: bool = False) -> Path:
        """Write ``record.npz`` and ``record.json`` into ``out_dir`` (created) atomically; returns the dir.

        imagined_float16: store ``imagined_robot`` / ``imagined_scene`` as float16 (~0.25 mm resolution at
        0.5 m; halves the file) - loading returns exactly the stored float16 values.
        """
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        arrays = {}
        for k, v in self.arrays.items():
            a = np.asarray(v)
            if a.dtype == object:
                raise ValueError(f"record array {k!r} has dtype object; only numeric/bool arrays are stored")
            if imagined_float16 and k in _IMAGINED:
                a = a.astype(np.float16)
            arrays[k] = a
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        atomic_write_bytes(out / "record.npz", buf.getvalue())
        meta = {
            "format": FORMAT,
            "version": VERSION,
            "config": self.config,
            "summary": self.summary,
            "arrays": {k: {"shape": list(a.shape), "dtype": str(a.dtype)} for k, a in arrays.items()},
        }
        atomic_write_json(out / "record.json", meta, sort_keys=True, strict=True)
        return out

    @classmethod
    def load(cls, path: str | os.PathLike) -> "RolloutRecord":
        """Read a record directory (or its ``record.json`` / ``record.npz``)."""
        p = Path(path)
        if p.is_file():
            p = p.parent
        jpath, npath = p / "record.json", p / "record.npz"
        if not jpath.exists() or not npath.exists():
            raise FileNotFoundError(f"no rollout record in {p} (need record.json and record.npz)")
        meta = json.loads(jpath.read_text())
        if meta.get("format") != FORMAT:
            raise ValueError(f"{jpath}: not a {FORMAT} record (format={meta.get('format')!r})")
        if int(meta.get("version", 0)) > VERSION:
            raise ValueError(f"{jpath}: record version {meta.get('version')} is newer than supported {VERSION}")
        with np.load(npath, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        return cls(config=meta.get("config", {}), summary=meta.get("summary", {}), arrays=arrays)
