"""``PlayDataset``: training samples (history, goal, exact flows) read lazily from the zarr play dataset.

Sample index: every (episode, t) with ``1 <= t <= T-1-H`` (T frames per episode), so the history frames
``t-1, t`` and every future frame ``t+h`` (h = 1..H) are real simulator frames and every flow target is
exact. Padding the end by repeating the last frame would invent a motionless world after the episode ends
(the simulator would not have stopped), so it is available only on request (``pad_end=True``; then
``1 <= t <= T-2`` and frames past ``T-1`` repeat the final frame).

Subsampling: scene points are subsampled to ``num_scene_points`` with ONE index set per sample, used for
both history frames and every flow step, so point i of ``scene_hist`` and of ``scene_flow`` is the same
particle. The goal is subsampled independently (``num_goal_points``), as a goal point cloud at test time
has no correspondence to the scene. Indices come from ``numpy.random.default_rng([seed, epoch, episode, t])``:
the same sample is identical on every read (and across DataLoader workers); ``set_epoch`` draws fresh
subsets per epoch. When an episode has fewer points than requested, all points are taken and the rest are
drawn with replacement (so tensors keep fixed sizes). ``None`` means "all points".
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from defwam.config import Config
from defwam.data import storage


@dataclass
class PlayDatasetConfig(Config):
    """Options of :class:`PlayDataset` (saved with checkpoints through ``to_dict``).

    Attributes:
        split: "train", "val" or "all" (episode-level split).
        horizon: H, number of future flow steps (>= 1).
        num_scene_points: scene points per sample (None = all particles of the episode).
        num_goal_points: goal points per sample (None = all).
        num_obstacle_points: obstacle points per sample (None = all; 0 = omit the key).
        val_fraction: share of episodes in the validation split (0 <= f < 1); with >= 2 episodes and f > 0
            at least one episode is held out.
        split_seed: seed of the episode permutation that defines the split.
        seed: seed of point subsampling.
        pad_end: also index the last H frames, repeating the final frame (flows then not exact physics).
        visible_only: sample scene points only among those visible at frame t and goal points among those
            visible in the final frame (partial-view training); a sample with none visible takes all.
        cache_episodes: number of whole decompressed episodes kept in an LRU cache (0 = read slices of the
            point arrays per sample). The small per-episode arrays (joints, grasp, actions, goal, obstacle
            points) are always cached after an episode's first read.
        preload: load every episode of the split into memory at construction; None (default) = do so when
            the split's point arrays take at most ``preload_max_mb`` MB uncompressed.
        preload_max_mb: size limit of the automatic preload.
        goal_final_prob: goal relabelling (hindsight). With this probability a sample's goal is the
            episode's final frame (the paper's rule); otherwise it is the scene at frame t + delta, with delta
            drawn as ``goal_release_prob`` / uniform below. 1.0 = the paper's relabelling only.
        goal_release_prob: share of the non-final goals taken as "the state after the next release": the
            first frame at least ``release_settle`` steps after the first open command following a closed one
            at or after t (the end of the current / next grasp cycle); the rest (and samples without a later
            release) draw delta uniformly in [H, T-1-t].
        release_settle: frames after a release before its sub-goal frame (the rope drops and settles).
        rest_start: also index t = 0 with the history [P_0, P_0] (the policy's first input after reset: a
            robot at rest).
        history_dropout: probability of replacing the previous frame P_{t-1} (robot and scene) by P_t (a
            zero-velocity history), so the model does not rely on the velocity it sees.
        approach_history_dropout: the same probability for the samples before the episode's first gripper
            close (the approach), when set (None: ``history_dropout`` everywhere). During the approach the
            velocity in the history gives the direction away, so the goal -> "which bead" decision is learned
            from few samples; at 160 episodes that decision is what failed (RESULTS.md, "Learning at data scale").
    """

    split: str = "train"
    horizon: int = 8
    num_scene_points: int | None = None
    num_goal_points: int | None = None
    num_obstacle_points: int | None = None
    val_fraction: float = 0.1
    split_seed: int = 0
    seed: int = 0
    pad_end: bool = False
    visible_only: bool = False
    cache_episodes: int = 0
    preload: bool | None = None
    preload_max_mb: float = 1024.0
    goal_final_prob: float = 1.0
    goal_release_prob: float = 0.5
    release_settle: int = 3
    rest_start: bool = False
    history_dropout: float = 0.0
    approach_history_dropout: float | None = None

    def __post_init__(self) -> None:
        if self.split not in ("train", "val", "all"):
            raise ValueError(f"split must be 'train', 'val' or 'all', got {self.split!r}")
        if not isinstance(self.horizon, (int, np.integer)) or self.horizon < 1:
            raise ValueError(f"horizon must be an int >= 1, got {self.horizon!r}")
        for name in ("num_scene_points", "num_goal_points"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, (int, np.integer)) or v < 1):
                raise ValueError(f"{name} must be None or an int >= 1, got {v!r}")
        v = self.num_obstacle_points
        if v is not None and (not isinstance(v, (int, np.integer)) or v < 0):
            raise ValueError(f"num_obstacle_points must be None or an int >= 0, got {v!r}")
        if not (0.0 <= float(self.val_fraction) < 1.0):
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction!r}")
        if self.cache_episodes < 0:
            raise ValueError(f"cache_episodes must be >= 0, got {self.cache_episodes!r}")
        for name in ("goal_final_prob", "goal_release_prob", "history_dropout"):
            v = float(getattr(self, name))
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)!r}")
        if self.approach_history_dropout is not None and not 0.0 <= float(self.approach_history_dropout) <= 1.0:
            raise ValueError(f"approach_history_dropout must be None or in [0, 1], got {self.approach_history_dropout!r}")
        if not isinstance(self.release_settle, (int, np.integer)) or self.release_settle < 0:
            raise ValueError(f"release_settle must be an int >= 0, got {self.release_settle!r}")


def split_episodes(episode_ids: list[int], split: str, val_fraction: float = 0.1, split_seed: int = 0) -> list[int]:
    """Episode-level train/val split: a seeded permutation of the sorted ids; the first
    ``max(1, round(f * n))`` (when n >= 2 and f > 0) are "val", the rest "train". Sorted output."""
    ids = sorted(int(i) for i in episode_ids)
    if split == "all":
        return ids
    if split not in ("train", "val"):
        raise ValueError(f"split must be 'train', 'val' or 'all', got {split!r}")
    n = len(ids)
    n_val = 0
    if n >= 2 and val_fraction > 0:
        n_val = min(n - 1, max(1, int(round(val_fraction * n))))
    perm = np.random.default_rng(split_seed).permutation(n)
    val = sorted(ids[j] for j in perm[:n_val])
    if split == "val":
        return val
    vs = set(val)
    return [i for i in ids if i not in vs]


def _choose(rng: np.random.Generator, candidates: np.ndarray, k: int | None) -> np.ndarray:
    """k indices from ``candidates`` without replacement (all + extra with replacement when too few)."""
    n = len(candidates)
    if k is None:
        return candidates
    if n >= k:
        return np.sort(rng.choice(candidates, size=k, replace=False))
    extra = rng.choice(candidates, size=k - n, replace=True)
    return np.concatenate([candidates, extra])


class PlayDataset:
    """A torch-style map dataset of DefWAM training samples (lazy zarr reads).

    ``PlayDataset(root, split="train", horizon=8, num_scene_points=None, num_goal_points=None, seed=0, **kw)``
    (``kw``: any other :class:`PlayDatasetConfig` field). ``len(ds)`` is the number of (episode, t) samples.

    ``ds[i]`` returns a dict of float32 torch tensors (int64 for indices, bool for masks)::

        robot_hist   (2, N_r, 3)   robot points at frames t-1, t (metres)
        scene_hist   (2, S, 3)     subsampled scene points at frames t-1, t
        goal         (G, 3)        independently subsampled final scene points of the episode
        robot_flow   (H, N_r, 3)   P_{t+h} - P_t, h = 1..H
        scene_flow   (H, S, 3)     same scene indices as scene_hist
        obstacle     (O, 3)        obstacle points at frame t (only when the dataset has obstacles)
        scene_visible (2, S) bool  visibility of the sampled scene points at t-1, t
        joints_hist  (2, dof)      joint states at t-1, t
        action_joints (H, dof)     joint targets applied after frames t .. t+H-1
        action_grasp (H,)          grasp commands (0./1.) after frames t .. t+H-1
        grasp_hist   (2,)          gripper closed (0./1.) at t-1, t
        episode, t   ()            int64 episode id and frame index
        scene_index  (S,)          int64 particle indices used for scene_hist / scene_flow
    """

    def __init__(self, root: str | os.PathLike, split: str = "train", horizon: int = 8,
                 num_scene_points: int | None = None, num_goal_points: int | None = None, seed: int = 0,
                 **kwargs: Any) -> None:
        self.root = Path(root)
        self.cfg = PlayDatasetConfig(split=split, horizon=horizon, num_scene_points=num_scene_points,
                                     num_goal_points=num_goal_points, seed=seed, **kwargs)
        self.meta = storage.read_meta(self.root)
        all_ids = storage.list_episodes(self.root)
        self.episodes = split_episodes(all_ids, self.cfg.split, self.cfg.val_fraction, self.cfg.split_seed)
        H = self.cfg.horizon
        self._frames: dict[int, int] = {}
        index = []
        for e in self.episodes:
            T = int(storage.episode_attrs(self.root, e)["num_frames"])
            self._frames[e] = T
            t_max = T - 2 if self.cfg.pad_end else T - 1 - H
            for t in range(0 if self.cfg.rest_start else 1, t_max + 1):
                index.append((e, t))
        self.index = np.asarray(index, dtype=np.int64).reshape(-1, 2)
        self.epoch = 0
        self._groups: dict[int, Any] = {}
        self._cache: OrderedDict[int, dict[str, np.ndarray]] = OrderedDict()
        self._preloaded: dict[int, dict[str, np.ndarray]] = {}
        self._small: dict[int, dict[str, np.ndarray]] = {}
        preload = self.cfg.preload
        if preload is None:
            nbytes = 0
            for e in self.episodes:
                a = storage.episode_attrs(self.root, e)
                nbytes += a["num_frames"] * (a["num_robot_points"] * 12 + a["num_scene_points"] * 13)
            preload = nbytes <= self.cfg.preload_max_mb * 2**20
        self.preloaded = bool(preload)
        if self.preloaded:
            for e in self.episodes:
                self._preloaded[e] = self._load_full(e)

    # ------------------------------------------------------------------ access
    def __len__(self) -> int:
        return int(self.index.shape[0])

    def set_epoch(self, epoch: int) -> None:
        """Change the subsampling stream (call once per epoch for fresh point subsets)."""
        self.epoch = int(epoch)

    def num_frames(self, episode_id: int) -> int:
        return self._frames[episode_id]

    def _group(self, e: int):
        g = self._groups.get(e)
        if g is None:
            g = storage.open_episode(self.root, e)
            self._groups[e] = g
        return g

    _BIG_KEYS = ("robot_points", "scene_points", "visible")
    _SMALL_KEYS = ("joints", "grasp", "action_joints", "action_grasp", "obstacle_points", "goal")

    def _load_full(self, e: int) -> dict[str, np.ndarray]:
        g = self._group(e)
        return {k: g[k][:] for k in self._BIG_KEYS + self._SMALL_KEYS}

    def _episode_arrays(self, e: int):
        """A dict of arrays for episode e (numpy when preloaded / cached; else zarr arrays for the point
        arrays, which are then read per sample as slices, and cached numpy for the small ones)."""
        if e in self._preloaded:
            return self._preloaded[e]
        if self.cfg.cache_episodes > 0:
            d = self._cache.get(e)
            if d is None:
                d = self._load_full(e)
                self._cache[e] = d
                while len(self._cache) > self.cfg.cache_episodes:
                    self._cache.popitem(last=False)
            else:
                self._cache.move_to_end(e)
            return d
        d = self._small.get(e)
        if d is None:  # small arrays as numpy, point arrays as (cached) zarr handles read per sample
            g = self._group(e)
            d = {k: g[k][:] for k in self._SMALL_KEYS}
            d.update({k: g[k] for k in self._BIG_KEYS})
            self._small[e] = d
        return d

    def __getstate__(self):  # zarr handles are re-opened in each DataLoader worker
        s = self.__dict__.copy()
        s["_groups"] = {}
        s["_cache"] = OrderedDict()
        s["_small"] = {}
        return s

    def rng_for(self, e: int, t: int) -> np.random.Generator:
        """The subsampling generator of sample (episode e, frame t) in the current epoch."""
        return np.random.default_rng([self.cfg.seed, self.epoch, int(e), int(t)])

    def goal_frame(self, e: int, t: int, rng: np.random.Generator) -> int:
        """The frame whose scene is sample (e, t)'s goal (see ``goal_final_prob`` / ``goal_release_prob``)."""
        T = self._frames[e]
        c = self.cfg
        if c.goal_final_prob >= 1.0 or rng.random() < c.goal_final_prob:
            return T - 1
        lo = min(t + c.horizon, T - 1)
        if rng.random() < c.goal_release_prob:
            r = self._release_frames(e)
            later = r[r >= t]
            if later.size:
                return int(min(T - 1, max(lo, later[0] + c.release_settle)))
        return int(rng.integers(lo, T)) if lo < T - 1 else T - 1

    def _release_frames(self, e: int) -> np.ndarray:
        """Frames f of episode e whose grasp command opens after a closed one (action f-1 closed, f open)."""
        cache = self.__dict__.setdefault("_releases", {})
        r = cache.get(e)
        if r is None:
            ag = np.asarray(self._episode_arrays(e)["action_grasp"][:], dtype=bool)
            r = np.flatnonzero(ag[:-1] & ~ag[1:]) + 1
            cache[e] = r
        return r

    def __getitem__(self, i: int) -> dict[str, Any]:
        import torch

        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(f"sample index {i} out of range [0, {len(self)})")
        e, t = (int(v) for v in self.index[i])
        s = self.sample_arrays(e, t)
        out = {}
        for k, v in s.items():
            out[k] = torch.from_numpy(np.ascontiguousarray(v))
        return out

    def sample_arrays(self, e: int, t: int) -> dict[str, np.ndarray]:
        """The sample of (episode e, frame t) as numpy arrays (see the class docstring)."""
        H = self.cfg.horizon
        T = self._frames[e]
        if not 0 <= t <= T - 2:
            raise IndexError(f"t={t} out of range for episode {e} with {T} frames")
        a = self._episode_arrays(e)
        rng = self.rng_for(e, t)
        # history frame t-1 (t = 0: the rest start [P_0, P_0]); history dropout also repeats P_t
        p_drop = self.cfg.history_dropout
        if self.cfg.approach_history_dropout is not None:
            g = np.asarray(a["grasp"], dtype=bool)
            if t < (int(np.argmax(g)) if g.any() else T):  # before the first close: the approach
                p_drop = self.cfg.approach_history_dropout
        drop = p_drop > 0 and rng.random() < p_drop
        prev = t if (t == 0 or drop) else t - 1
        lo, hi = prev, min(t + H, T - 1)  # frames lo..hi inclusive are read
        frames = np.concatenate([[prev], np.arange(t, t + H + 1)])
        sel = np.minimum(frames, T - 1) - lo  # indices into the read window (end padded with the final frame)

        robot = np.asarray(a["robot_points"][lo:hi + 1], dtype=np.float32)[sel]  # (H+2, N_r, 3)
        scene_all = np.asarray(a["scene_points"][lo:hi + 1], dtype=np.float32)  # (W, N_s, 3)
        vis2 = np.stack([np.asarray(a["visible"][prev], dtype=bool), np.asarray(a["visible"][t], dtype=bool)])  # (2, N_s)
        N_s = scene_all.shape[1]
        cand = np.arange(N_s)
        if self.cfg.visible_only:
            v = np.flatnonzero(vis2[1])
            if v.size:
                cand = v
        sidx = _choose(rng, cand, self.cfg.num_scene_points)
        scene = scene_all[:, sidx][sel]  # (H+2, S, 3)
        gframe = self.goal_frame(e, t, rng)
        if gframe == T - 1:
            goal_all = np.asarray(a["goal"][:], dtype=np.float32)
        else:
            goal_all = np.asarray(a["scene_points"][gframe], dtype=np.float32)
        gcand = np.arange(goal_all.shape[0])
        if self.cfg.visible_only:
            v = np.flatnonzero(np.asarray(a["visible"][gframe], dtype=bool))
            if v.size:
                gcand = v
        gidx = _choose(rng, gcand, self.cfg.num_goal_points)

        act_sel = np.minimum(np.arange(t, t + H), T - 2)
        aj = np.asarray(a["action_joints"][t:min(t + H, T - 1)], dtype=np.float32)
        ag = np.asarray(a["action_grasp"][t:min(t + H, T - 1)], dtype=bool)
        aj = aj[act_sel - t]
        ag = ag[act_sel - t]
        joints = np.asarray(a["joints"][[prev, t]], dtype=np.float32)
        grasp = np.asarray(a["grasp"][[prev, t]], dtype=bool)

        out = {
            "robot_hist": robot[:2],
            "scene_hist": scene[:2],
            "goal": goal_all[gidx],
            "robot_flow": robot[2:] - robot[1:2],
            "scene_flow": scene[2:] - scene[1:2],
            "scene_visible": vis2[:, sidx],
            "joints_hist": joints,
            "action_joints": aj,
            "action_grasp": ag.astype(np.float32),
            "grasp_hist": grasp.astype(np.float32),
            "episode": np.asarray(e, dtype=np.int64),
            "t": np.asarray(t, dtype=np.int64),
            "scene_index": sidx.astype(np.int64),
            "goal_frame": np.asarray(gframe, dtype=np.int64),
        }
        ob = a["obstacle_points"]
        n_o = ob.shape[-2]
        if n_o > 0 and self.cfg.num_obstacle_points != 0:
            obs = np.asarray(ob[t] if len(ob.shape) == 3 else ob[:], dtype=np.float32)
            if self.cfg.num_obstacle_points is not None:
                oidx = _choose(np.random.default_rng([self.cfg.seed, 7, int(e)]), np.arange(n_o), self.cfg.num_obstacle_points)
                obs = obs[oidx]
            out["obstacle"] = obs
        return out


@dataclass
class GoalSpec:
    """A held-out play episode usable as an evaluation task.

    Attributes:
        episode_id: id of the source episode.
        task: "rope" | "rope-hang" | "granular".
        seed: the env seed the episode was reset with (``Env.reset(seed, scene_config)`` reproduces the start).
        scene_config: the scene_config dict passed to ``Env.reset`` (may be None).
        goal_points: (N_s, 3) float32, the final scene points (hindsight goal).
        start_scene_points: (N_s, 3) float32, the first frame's scene points.
        start_joints: (dof,) float32, the first frame's joint state.
        obstacle_points: (N_o, 3) float32 (first frame).
        init_l2: mean per-particle distance start -> goal (metres).
    """

    episode_id: int
    task: str
    seed: int
    scene_config: dict | None
    goal_points: np.ndarray
    start_scene_points: np.ndarray
    start_joints: np.ndarray
    obstacle_points: np.ndarray
    init_l2: float


def goals_from_dataset(root: str | os.PathLike, split: str = "val", val_fraction: float = 0.1,
                       split_seed: int = 0, limit: int | None = None) -> list[GoalSpec]:
    """Held-out final states as evaluation goals (same split rule as :class:`PlayDataset`)."""
    root = Path(root)
    ids = split_episodes(storage.list_episodes(root), split, val_fraction, split_seed)
    if limit is not None:
        ids = ids[:limit]
    meta = storage.read_meta(root)
    out = []
    for e in ids:
        g = storage.open_episode(root, e)
        attrs = dict(g.attrs)
        ob = g["obstacle_points"]
        out.append(GoalSpec(
            episode_id=e,
            task=str(attrs.get("task", meta.get("task", ""))),
            seed=int(attrs.get("seed", -1)),
            scene_config=attrs.get("scene_config"),
            goal_points=np.asarray(g["goal"][:], dtype=np.float32),
            start_scene_points=np.asarray(g["scene_points"][0], dtype=np.float32),
            start_joints=np.asarray(g["joints"][0], dtype=np.float32),
            obstacle_points=np.asarray(ob[0] if len(ob.shape) == 3 else ob[:], dtype=np.float32),
            init_l2=float(attrs.get("init_l2", float("nan"))),
        ))
    return out
