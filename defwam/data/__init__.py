"""Play data: scripted play policies, episode generation with hindsight relabelling, the zarr dataset.

Public API:
    PlayDataset, PlayDatasetConfig        training samples read lazily (``dataset.py``)
    goals_from_dataset, GoalSpec          held-out final states as evaluation goals
    EpisodeData, write_episode, read_episode, list_episodes, read_meta   storage (``storage.py``)
    DatagenConfig, generate               episode generation (``generate.py``; needs defwam.sim / robot)
    dataset_stats, plot_init_l2           statistics (``stats.py``)
"""

from defwam.data.dataset import GoalSpec, PlayDataset, PlayDatasetConfig, goals_from_dataset, split_episodes
from defwam.data.storage import (EpisodeData, list_episodes, read_episode, read_meta, write_episode,
                                 count_grasp_events, init_l2)


def __getattr__(name):  # heavy parts (simulator, plotting) load on first use
    import importlib

    if name in ("DatagenConfig", "generate"):
        # import_module, not ``from defwam.data import generate``: that re-enters this __getattr__ for the
        # not yet imported submodule named like the function and recursed without end
        return getattr(importlib.import_module("defwam.data.generate"), name)
    if name in ("dataset_stats", "plot_init_l2"):
        return getattr(importlib.import_module("defwam.data.stats"), name)
    raise AttributeError(f"module 'defwam.data' has no attribute {name!r}")


__all__ = [
    "PlayDataset", "PlayDatasetConfig", "GoalSpec", "goals_from_dataset", "split_episodes",
    "EpisodeData", "write_episode", "read_episode", "list_episodes", "read_meta", "count_grasp_events",
    "init_l2", "DatagenConfig", "generate", "dataset_stats", "plot_init_l2",
]
