"""Play data: scripted play policies, episode generation with hindsight relabelling, the zarr dataset.

Public API:
    PlayDataset, PlayDatasetConfig        training samples read lazily (``dataset.py``)
    goals_from_dataset, GoalSpec          held-out final states as evaluation goals
    EpisodeData, write_episode, read_episode, list_episodes, read_meta   storage (``storage.py``)
    DatagenConfig, generate               episode generation (``generate.py``; needs defwam.sim / robot)
    dataset_stats, plot_init_l2           statistics (``stats.py``)
"""

from defwam._lazy import lazy_exports
from defwam.data.dataset import GoalSpec, PlayDataset, PlayDatasetConfig, goals_from_dataset, split_episodes
from defwam.data.storage import (EpisodeData, list_episodes, read_episode, read_meta, write_episode,
                                 count_grasp_events, init_l2)

# lazy: generation loads the tasks, worlds and play programs, which readers of a dataset (training) do not need
__getattr__, __dir__ = lazy_exports(__name__, {"DatagenConfig": "generate", "generate": "generate",
                                               "dataset_stats": "stats", "plot_init_l2": "stats"})


__all__ = [
    "PlayDataset", "PlayDatasetConfig", "GoalSpec", "goals_from_dataset", "split_episodes",
    "EpisodeData", "write_episode", "read_episode", "list_episodes", "read_meta", "count_grasp_events",
    "init_l2", "DatagenConfig", "generate", "dataset_stats", "plot_init_l2",
]
