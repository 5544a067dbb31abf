"""Dataset statistics (`defwam datagen --stats DIR`) and the Init-L2 histogram.

Init L2 (the paper's start-to-goal difficulty): for each episode, the mean over particles of
``||p_start - p_goal||`` in metres, with p_goal the final frame (hindsight goal).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from defwam.data import storage
from defwam.metrics import chamfer
from defwam.tasks import get_task

QUANTILES = (0.0, 0.1, 0.25, 0.5, 0.75, 0.9, 1.0)


def dataset_stats(root: str | os.PathLike) -> dict[str, Any]:
    """Statistics over the complete episodes of a dataset (reads only each episode's attributes).

    Returns a dict: episodes, frames, frames per episode (min/median/max), grasp_events, release_events,
    episodes_with_grasp, episodes_with_regrasp (>= 2 grasp events), init_l2 (list, metres, per episode),
    init_l2_quantiles {q: value}, init_l2_mean, init_l2_std, task, phases (counts of primitive names); for
    datasets of a task without goal correspondence (granular) also init_chamfer (list, metres: Chamfer distance, mean convention, between each
    episode's first frame and its goal) and init_chamfer_quantiles (reads those two arrays per episode).
    """
    root = Path(root)
    ids = storage.list_episodes(root)
    meta = storage.read_meta(root)
    frames, grasps, releases, l2 = [], [], [], []
    phase_counts: dict[str, int] = {}
    for e in ids:
        a = storage.episode_attrs(root, e)
        frames.append(int(a.get("num_frames", 0)))
        grasps.append(int(a.get("grasp_events", 0)))
        releases.append(int(a.get("release_events", 0)))
        l2.append(float(a.get("init_l2", np.nan)))
        for name, c in (a.get("phase_counts") or {}).items():
            phase_counts[name] = phase_counts.get(name, 0) + int(c)
    l2a = np.asarray(l2, dtype=np.float64)
    fr = np.asarray(frames)
    out: dict[str, Any] = {
        "root": str(root),
        "task": meta.get("task"),
        "episodes": len(ids),
        "frames": int(fr.sum()) if len(fr) else 0,
        "frames_per_episode": {"min": int(fr.min()), "median": float(np.median(fr)), "max": int(fr.max())} if len(fr) else {},
        "grasp_events": int(sum(grasps)),
        "release_events": int(sum(releases)),
        "episodes_with_grasp": int(sum(g > 0 for g in grasps)),
        "episodes_with_regrasp": int(sum(g > 1 for g in grasps)),
        "init_l2": [float(v) for v in l2a],
        "init_l2_mean": float(np.nanmean(l2a)) if len(l2a) else float("nan"),
        "init_l2_std": float(np.nanstd(l2a)) if len(l2a) else float("nan"),
        "init_l2_quantiles": {str(q): float(np.nanquantile(l2a, q)) for q in QUANTILES} if len(l2a) else {},
        "phase_steps": phase_counts,
    }
    if meta.get("task") and not get_task(meta["task"]).correspondence and ids:
        cd = []
        for e in ids:
            g = storage.open_episode(root, e)
            cd.append(float(chamfer(np.asarray(g["scene_points"][0], np.float64), np.asarray(g["goal"][:], np.float64))))
        cda = np.asarray(cd)
        out["init_chamfer"] = cd
        out["init_chamfer_quantiles"] = {str(q): float(np.nanquantile(cda, q)) for q in QUANTILES}
    return out


def plot_init_l2(stats: dict[str, Any], path: str | os.PathLike) -> Path:
    """Save a PNG histogram of the per-episode Init L2 (metres) to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    vals = np.asarray(stats["init_l2"], dtype=np.float64)
    vals = vals[np.isfinite(vals)]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    if len(vals):
        ax.hist(vals * 100.0, bins=min(40, max(5, len(vals) // 3)), color="#3b7dd8", edgecolor="white")
        med = float(np.median(vals)) * 100.0
        ax.axvline(med, color="#d83b3b", linestyle="--", label=f"median {med:.1f} cm")
        ax.legend()
    ax.set_xlabel("Init L2: mean per-particle ||p_start - p_goal|| (cm)")
    ax.set_ylabel("episodes")
    ax.set_title(f"{stats.get('task') or 'dataset'}: start-to-goal distance, {stats['episodes']} episodes")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def format_stats(stats: dict[str, Any]) -> str:
    """A readable multi-line summary of :func:`dataset_stats`."""
    lines = [
        f"dataset        {stats['root']}",
        f"task           {stats.get('task')}",
        f"episodes       {stats['episodes']}",
        f"frames         {stats['frames']}  (per episode {stats.get('frames_per_episode')})",
        f"grasp events   {stats['grasp_events']}  (episodes with a grasp: {stats['episodes_with_grasp']}, "
        f"with a re-grasp: {stats['episodes_with_regrasp']})",
        f"release events {stats['release_events']}",
        f"Init L2 (cm)   mean {stats['init_l2_mean'] * 100:.2f}  std {stats['init_l2_std'] * 100:.2f}",
    ]
    q = stats.get("init_l2_quantiles") or {}
    if q:
        lines.append("Init L2 quantiles (cm): " + "  ".join(f"q{float(k):.2f}={v * 100:.2f}" for k, v in q.items()))
    qc = stats.get("init_chamfer_quantiles") or {}
    if qc:
        lines.append("Init Chamfer quantiles (cm): " + "  ".join(f"q{float(k):.2f}={v * 100:.2f}" for k, v in qc.items()))
    if stats.get("phase_steps"):
        lines.append("policy steps by primitive: " + ", ".join(f"{k}={v}" for k, v in sorted(stats["phase_steps"].items())))
    return "\n".join(lines)
