"""On-disk play dataset: one zarr v3 group per episode under a root zarr group, plus ``meta.json``.

Layout (``root/`` is itself a zarr v3 group, so ``zarr.open(root)`` works without our code)::

    root/
      zarr.json                      root group
      meta.json                      dataset metadata (env config, seeds, counts, code version, ...)
      ep_000000/                     one complete episode (zarr group)
        zarr.json                    attrs: episode_id, seed, task, num_frames, grasp/release counts,
                                     init_l2, scene_config, ..., and ``complete: true`` (written last)
        joints           (T, dof)    float32  joint state per frame (rad; the gripper's finger in metres)
        grasp            (T,)        bool     gripper closed state per frame (always False for the paddle)
        held             (T, N_s)    bool     privileged: particle held by the gripper per frame
        action_joints    (T-1, dof)  float32  joint targets sent after observing frame t
        action_grasp     (T-1,)      bool     grasp command sent after observing frame t
        phase            (T-1,)      int8     scripted-policy primitive id that produced action t
        robot_points     (T, N_r, 3) float32  metres, world frame, fixed robot surface-point order
        scene_points     (T, N_s, 3) float32  metres, world frame, fixed particle order
        visible          (T, N_s)    bool     per-frame visibility (all True for full observations)
        obstacle_points  (N_o, 3) if static, else (T, N_o, 3)  float32 (N_o may be 0)
        goal             (N_s, 3)    float32  hindsight goal = scene_points[T-1]
      ep_000001.tmp-4242/            an episode being written (ignored by every reader)

Atomicity: an episode is written into ``ep_XXXXXX.tmp-<pid>`` and renamed to ``ep_XXXXXX`` only after every
array and finally the ``complete`` attribute have been written, so an interrupted run leaves at most a tmp
directory (removed on the next run) and never a readable half episode. Readers list only names matching
``ep_\\d{6}`` whose attrs say ``complete: true``.

Why zarr: the standard container of diffusion_policy / DP3 replay buffers, readable from any language
with a zarr v3 implementation, chunked (here along time, 16 frames per chunk, so a training sample that
spans frames ``t-1 .. t+H`` touches one or two chunks per array) and compressed (Blosc/zstd with
bit-shuffle: float32 point clouds that move smoothly compress ~2-4x), and a directory per episode makes
the atomic rename trivial.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from defwam.io import atomic_write_bytes, atomic_write_json

EPISODE_RE = re.compile(r"^ep_(\d{6})$")
TMP_RE = re.compile(r"^ep_\d{6}\.tmp-\d+$")
META_NAME = "meta.json"
TIME_CHUNK = 16
FORMAT_VERSION = 1


def episode_name(episode_id: int) -> str:
    """Directory name of an episode: ``ep_`` + six-digit zero-padded id."""
    if not isinstance(episode_id, (int, np.integer)) or episode_id < 0 or episode_id > 999_999:
        raise ValueError(f"episode_id must be an int in [0, 999999], got {episode_id!r}")
    return f"ep_{int(episode_id):06d}"


def _compressor():
    from zarr.codecs import BloscCodec

    return BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")


@dataclass
class EpisodeData:
    """One play episode in memory (T frames, T-1 actions).

    Attributes:
        joints: (T, dof) float32 joint state per frame.
        grasp: (T,) bool gripper-closed state per frame.
        action_joints: (T-1, dof) float32 joint targets applied after frame t.
        action_grasp: (T-1,) bool grasp command applied after frame t.
        robot_points: (T, N_r, 3) float32 metres.
        scene_points: (T, N_s, 3) float32 metres.
        visible: (T, N_s) bool per-frame visibility.
        obstacle_points: (N_o, 3) (static) or (T, N_o, 3) float32 metres.
        held: (T, N_s) bool privileged held-particle mask, or None.
        phase: (T-1,) int8 primitive ids, or None.
        attrs: JSON-serialisable episode attributes (seed, task, scene_config, ...).
    """

    joints: np.ndarray
    grasp: np.ndarray
    action_joints: np.ndarray
    action_grasp: np.ndarray
    robot_points: np.ndarray
    scene_points: np.ndarray
    visible: np.ndarray
    obstacle_points: np.ndarray
    held: np.ndarray | None = None
    phase: np.ndarray | None = None
    attrs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.joints = np.asarray(self.joints, dtype=np.float32)
        self.grasp = np.asarray(self.grasp, dtype=bool)
        self.action_joints = np.asarray(self.action_joints, dtype=np.float32)
        self.action_grasp = np.asarray(self.action_grasp, dtype=bool)
        self.robot_points = np.asarray(self.robot_points, dtype=np.float32)
        self.scene_points = np.asarray(self.scene_points, dtype=np.float32)
        self.visible = np.asarray(self.visible, dtype=bool)
        self.obstacle_points = np.asarray(self.obstacle_points, dtype=np.float32)
        T = self.scene_points.shape[0]
        if T < 2:
            raise ValueError(f"scene_points must have at least 2 frames, got shape {self.scene_points.shape}")
        checks = {
            "scene_points": (self.scene_points, 3, (T, None, 3)),
            "robot_points": (self.robot_points, 3, (T, None, 3)),
            "joints": (self.joints, 2, (T, None)),
            "grasp": (self.grasp, 1, (T,)),
            "action_joints": (self.action_joints, 2, (T - 1, self.joints.shape[-1] if self.joints.ndim == 2 else None)),
            "action_grasp": (self.action_grasp, 1, (T - 1,)),
            "visible": (self.visible, 2, (T, self.scene_points.shape[1])),
        }
        if self.held is not None:
            self.held = np.asarray(self.held, dtype=bool)
            checks["held"] = (self.held, 2, (T, self.scene_points.shape[1]))
        if self.phase is not None:
            self.phase = np.asarray(self.phase, dtype=np.int8)
            checks["phase"] = (self.phase, 1, (T - 1,))
        for name, (arr, ndim, shape) in checks.items():
            if arr.ndim != ndim or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
                raise ValueError(f"{name} must have shape {shape} (None = any), got {arr.shape}")
        op = self.obstacle_points
        if not ((op.ndim == 2 and op.shape[1] == 3) or (op.ndim == 3 and op.shape[0] == T and op.shape[2] == 3)):
            raise ValueError(f"obstacle_points must be (N_o, 3) or (T, N_o, 3) with T={T}, got {op.shape}")
        for name in ("joints", "action_joints", "robot_points", "scene_points", "obstacle_points"):
            if not np.isfinite(getattr(self, name)).all():
                raise ValueError(f"{name} contains NaN or inf")

    @property
    def num_frames(self) -> int:
        return int(self.scene_points.shape[0])

    @property
    def goal(self) -> np.ndarray:
        """Hindsight goal: the final scene points, (N_s, 3) float32."""
        return self.scene_points[-1]


def count_grasp_events(grasp: np.ndarray) -> tuple[int, int]:
    """(grasp events, release events) = number of False->True and True->False transitions in a (T,) bool."""
    g = np.asarray(grasp, dtype=bool)
    d = np.diff(g.astype(np.int8))
    return int((d == 1).sum()), int((d == -1).sum())


def init_l2(scene_points: np.ndarray) -> float:
    """The paper's "Init L2": mean over particles of ||p_start - p_goal|| (metres) for (T, N_s, 3)."""
    return float(np.linalg.norm(scene_points[0] - scene_points[-1], axis=-1).mean())


def ensure_root(root: str | os.PathLike) -> Path:
    """Create the root directory and its zarr root group (idempotent); remove stale tmp episodes
    whose writing process no longer exists."""
    import zarr

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    if not (root / "zarr.json").exists():
        zarr.open_group(str(root), mode="a")
    clean_tmp(root)
    return root


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_tmp(root: str | os.PathLike, force: bool = False) -> list[str]:
    """Remove ``ep_*.tmp-<pid>`` directories left by dead writers (all of them with ``force``).
    Returns the removed names."""
    root = Path(root)
    removed = []
    if not root.is_dir():
        return removed
    for name in os.listdir(root):
        if TMP_RE.match(name):
            pid = int(name.rsplit("-", 1)[1])
            if force or pid == os.getpid() or not _pid_alive(pid):
                shutil.rmtree(root / name, ignore_errors=True)
                removed.append(name)
    return removed


def write_episode(root: str | os.PathLike, episode_id: int, ep: EpisodeData) -> Path:
    """Write one episode atomically: tmp directory, arrays, attrs with ``complete: true`` last, rename.

    Overwrites nothing: raises FileExistsError when the episode already exists.
    Returns the final episode path.
    """
    import zarr

    root = Path(root)
    name = episode_name(episode_id)
    final = root / name
    if final.exists():
        raise FileExistsError(f"episode {name} already exists in {root}")
    tmp = root / f"{name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    g = zarr.open_group(str(tmp), mode="w")
    comp = _compressor()

    def put(key: str, arr: np.ndarray, time_axis: bool = True) -> None:
        chunks = (min(TIME_CHUNK, arr.shape[0]),) + arr.shape[1:] if (time_axis and arr.ndim >= 1 and arr.shape[0] > 0) else arr.shape
        chunks = tuple(max(1, c) for c in chunks)
        g.create_array(key, data=arr, chunks=chunks, compressors=comp)

    put("joints", ep.joints)
    put("grasp", ep.grasp)
    put("action_joints", ep.action_joints)
    put("action_grasp", ep.action_grasp)
    put("robot_points", ep.robot_points)
    put("scene_points", ep.scene_points)
    put("visible", ep.visible)
    put("obstacle_points", ep.obstacle_points, time_axis=ep.obstacle_points.ndim == 3)
    put("goal", ep.goal, time_axis=False)
    if ep.held is not None:
        put("held", ep.held)
    if ep.phase is not None:
        put("phase", ep.phase)
    n_grasp, n_release = count_grasp_events(ep.grasp)
    attrs = dict(ep.attrs)
    attrs.update(
        episode_id=int(episode_id),
        num_frames=ep.num_frames,
        num_scene_points=int(ep.scene_points.shape[1]),
        num_robot_points=int(ep.robot_points.shape[1]),
        num_obstacle_points=int(ep.obstacle_points.shape[-2]),
        obstacle_static=bool(ep.obstacle_points.ndim == 2),
        dof=int(ep.joints.shape[1]),
        grasp_events=n_grasp,
        release_events=n_release,
        init_l2=init_l2(ep.scene_points),
        format_version=FORMAT_VERSION,
    )
    json.dumps(attrs)  # fail early (before anything is visible) on non-JSON attrs
    g.attrs.update(attrs)
    g.attrs["complete"] = True  # the marker, written last
    os.rename(tmp, final)
    return final


def is_complete(path: str | os.PathLike) -> bool:
    """True when ``path`` is a finished episode group (name pattern and ``complete`` attribute)."""
    path = Path(path)
    if not EPISODE_RE.match(path.name):
        return False
    zj = path / "zarr.json"
    try:
        with open(zj) as f:
            meta = json.load(f)
    except (OSError, ValueError):
        return False
    return bool(meta.get("attributes", {}).get("complete", False))


def list_episodes(root: str | os.PathLike) -> list[int]:
    """Sorted ids of the complete episodes under ``root`` (tmp and unfinished groups are skipped)."""
    root = Path(root)
    if is_pack(root):
        return sorted(_open_pack(root).attrs)
    if not root.is_dir():
        raise FileNotFoundError(f"dataset directory not found: {root}")
    ids = []
    for name in os.listdir(root):
        m = EPISODE_RE.match(name)
        if m and is_complete(root / name):
            ids.append(int(m.group(1)))
    return sorted(ids)


def open_episode(root: str | os.PathLike, episode_id: int):
    """The zarr group of a complete episode (read-only); raises FileNotFoundError otherwise."""
    if is_pack(root):
        return _open_pack(root).group(int(episode_id))
    import zarr

    path = Path(root) / episode_name(episode_id)
    if not is_complete(path):
        raise FileNotFoundError(f"no complete episode {path.name} in {root}")
    return zarr.open_group(str(path), mode="r")


def read_episode(root: str | os.PathLike, episode_id: int) -> EpisodeData:
    """Load a whole episode into memory."""
    g = open_episode(root, episode_id)
    keys = set(g.array_keys())
    attrs = dict(g.attrs)
    return EpisodeData(
        joints=g["joints"][:],
        grasp=g["grasp"][:],
        action_joints=g["action_joints"][:],
        action_grasp=g["action_grasp"][:],
        robot_points=g["robot_points"][:],
        scene_points=g["scene_points"][:],
        visible=g["visible"][:],
        obstacle_points=g["obstacle_points"][:],
        held=g["held"][:] if "held" in keys else None,
        phase=g["phase"][:] if "phase" in keys else None,
        attrs=attrs,
    )


def episode_attrs(root: str | os.PathLike, episode_id: int) -> dict[str, Any]:
    """The attributes of a complete episode (cheap: reads only its zarr.json)."""
    if is_pack(root):
        return dict(_open_pack(root).group(int(episode_id)).attrs)
    path = Path(root) / episode_name(episode_id)
    if not is_complete(path):
        raise FileNotFoundError(f"no complete episode {path.name} in {root}")
    with open(path / "zarr.json") as f:
        return dict(json.load(f).get("attributes", {}))


def write_meta(root: str | os.PathLike, meta: dict[str, Any]) -> Path:
    """Write ``meta.json`` atomically (tmp file + rename)."""
    root = Path(root)
    path = root / META_NAME
    return atomic_write_json(path, meta, sort_keys=True)


def read_meta(root: str | os.PathLike) -> dict[str, Any]:
    """Read ``meta.json`` ({} when absent)."""
    if is_pack(root):
        return dict(_open_pack(root).meta)
    path = Path(root) / META_NAME
    if not path.exists():
        return {}
    with open(path) as f:
        return json.load(f)


def summarize(root: str | os.PathLike) -> dict[str, Any]:
    """Counts over the complete episodes: episodes, frames, grasp/release events, ids."""
    ids = list_episodes(root)
    frames = grasps = releases = 0
    for i in ids:
        a = episode_attrs(root, i)
        frames += int(a.get("num_frames", 0))
        grasps += int(a.get("grasp_events", 0))
        releases += int(a.get("release_events", 0))
    return {
        "episodes": len(ids),
        "frames": frames,
        "grasp_events": grasps,
        "release_events": releases,
        "updated": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


# ---------------------------------------------------------------------- packs
# A pack is a whole dataset in ONE compressed ``.npz`` file (arrays ``ep_NNNNNN/<key>`` + the meta and every
# episode's attributes as JSON bytes), read-only, loaded without pickle. It exists so a dataset travels as one
# file (a GPU machine without zarr, a 64 MiB transfer); every reader of this module accepts a pack path where it
# accepts a dataset directory. ``pack_dataset`` writes one; ``defwam datagen --pack`` is its command line.
PACK_SUFFIX = ".npz"
_PACKS: dict[str, "_Pack"] = {}


def is_pack(root: str | os.PathLike) -> bool:
    p = Path(root)
    return p.suffix == PACK_SUFFIX and p.is_file()


class _PackGroup:
    """One episode of a pack: ``attrs``, ``g[key]`` (numpy arrays; ``[:]`` and slices as with zarr), ``array_keys()``."""

    def __init__(self, arrays: dict, attrs: dict):
        self._arrays, self.attrs = arrays, attrs

    def __getitem__(self, key: str):
        return self._arrays[key]

    def __contains__(self, key: str) -> bool:
        return key in self._arrays

    def array_keys(self):
        return list(self._arrays)


class _Pack:
    def __init__(self, path: Path):
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
        self.meta = json.loads(bytes(data.pop("__meta__")).decode())
        self.attrs = {int(k): v for k, v in json.loads(bytes(data.pop("__attrs__")).decode()).items()}
        self.groups: dict[int, _PackGroup] = {}
        arrays: dict[int, dict] = {}
        for k, v in data.items():
            m = EPISODE_RE.match(k.split("/", 1)[0])
            if m is None or "/" not in k:
                raise ValueError(f"{path}: not a dataset pack (unexpected entry {k!r})")
            arrays.setdefault(int(m.group(1)), {})[k.split("/", 1)[1]] = v
        for e, a in self.attrs.items():
            self.groups[e] = _PackGroup(arrays.get(e, {}), a)

    def group(self, e: int) -> _PackGroup:
        if e not in self.groups:
            raise FileNotFoundError(f"no episode {episode_name(e)} in this pack")
        return self.groups[e]


def _open_pack(root) -> _Pack:
    path = Path(root).resolve()
    key = f"{path}:{path.stat().st_mtime_ns}"
    if key not in _PACKS:
        _PACKS.clear()
        _PACKS[key] = _Pack(path)
    return _PACKS[key]


def pack_dataset(root: str | os.PathLike, out: str | os.PathLike, episodes: list[int] | None = None) -> dict[str, Any]:
    """Write the complete episodes of dataset ``root`` (or the ids in ``episodes``) as one pack ``out`` (.npz,
    atomic). Returns {"episodes", "bytes", "path"}."""
    import io as _io

    out = Path(out)
    if out.suffix != PACK_SUFFIX:
        raise ValueError(f"a pack's file name must end in {PACK_SUFFIX}, got {out.name!r}")
    ids = list_episodes(root) if episodes is None else [int(e) for e in episodes]
    arrays: dict[str, np.ndarray] = {}
    attrs = {}
    for e in ids:
        g = open_episode(root, e)
        attrs[str(e)] = dict(g.attrs)
        for k in g.array_keys():
            arrays[f"{episode_name(e)}/{k}"] = np.asarray(g[k][:])
    arrays["__meta__"] = np.frombuffer(json.dumps(read_meta(root)).encode(), dtype=np.uint8)
    arrays["__attrs__"] = np.frombuffer(json.dumps(attrs, default=str).encode(), dtype=np.uint8)
    buf = _io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(out, buf.getvalue())
    return {"episodes": len(ids), "bytes": out.stat().st_size, "path": str(out)}


def merge_packs(inputs: list[str | os.PathLike], out: str | os.PathLike) -> dict[str, Any]:
    """Write the episodes of several packs of ONE dataset (the same meta but for counts, e.g. episodes 0-159 and
    160-639 packed apart to travel under a transfer limit) as one pack ``out``. Numpy only (no zarr), so it runs on
    a machine that has only the training stack. Refuses overlapping episode ids or packs of different datasets
    (task, env config or play config differ). Returns {"episodes", "bytes", "path"}."""
    import io as _io

    out = Path(out)
    if out.suffix != PACK_SUFFIX or len(inputs) < 1:
        raise ValueError(f"merge_packs needs input packs and an output ending in {PACK_SUFFIX}")
    arrays: dict[str, np.ndarray] = {}
    attrs: dict[str, Any] = {}
    meta: dict[str, Any] | None = None
    totals: dict[str, int] = {}
    same = ("task", "env_config", "play_config", "steps", "format_version")
    for p in inputs:
        with np.load(p, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
        m = json.loads(bytes(data.pop("__meta__")).decode())
        a = json.loads(bytes(data.pop("__attrs__")).decode())
        if meta is None:
            meta = m
        else:
            diff = [k for k in same if m.get(k) != meta.get(k)]
            if diff:
                raise ValueError(f"{p}: not a part of the same dataset ({', '.join(diff)} differ)")
            meta.setdefault("episode_seeds", {}).update(m.get("episode_seeds") or {})
        overlap = sorted(set(a) & set(attrs), key=int)
        if overlap:
            raise ValueError(f"{p}: episodes {overlap[:5]} are already in an earlier pack")
        attrs.update(a)
        arrays.update(data)
        for k, v in (m.get("counts") or {}).items():
            if isinstance(v, int):
                totals[k] = totals.get(k, 0) + v
    assert meta is not None
    meta["counts"] = {**totals, "episodes": len(attrs)}
    arrays["__meta__"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    arrays["__attrs__"] = np.frombuffer(json.dumps(attrs, default=str).encode(), dtype=np.uint8)
    buf = _io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(out, buf.getvalue())
    return {"episodes": len(attrs), "bytes": out.stat().st_size, "path": str(out)}
