"""Which samples make each step's batch, and what happens to a batch before the step.

- :class:`StepBatchSampler`: batch indices as a pure function of (seed, step): consecutive slices of per-epoch
  seeded permutations (data parallel: each rank takes its slice of the global batch), so a resumed run draws the
  batches an uninterrupted one would.
- :class:`EpochItems`: the map-style view the loader reads through: each index carries its epoch, so datasets
  that subsample points per epoch (``set_epoch``) draw the right subsets in every DataLoader worker.
- :func:`augment_batch`: DefWAM's augmentation (a rotation about z and an xy shift of the whole sample).
- :func:`to_device`: every tensor of a batch dict to the device.
"""

from __future__ import annotations

import math

import torch

__all__ = ["StepBatchSampler", "EpochItems", "augment_batch", "to_device", "POSITION_KEYS", "FLOW_KEYS"]


class StepBatchSampler:
    """Batch indices as a pure function of (seed, step): consecutive slices of per-epoch permutations.

    n: dataset size; batch_size: the global batch; steps ``start_step`` .. ``end_step - 1`` are yielded;
    rank / world_size: data parallel, each rank yields its ``batch_size // world_size`` slice of the global batch.
    ``with_epoch``: yield (index, epoch) pairs (for :class:`EpochItems`) instead of indices.
    """

    def __init__(self, n: int, batch_size: int, seed: int, start_step: int, end_step: int, rank: int = 0,
                 world_size: int = 1):
        if n < 1:
            raise ValueError("the training dataset is empty")
        if world_size < 1 or not 0 <= rank < world_size or batch_size % world_size:
            raise ValueError(f"batch_size {batch_size} must be divisible by world_size {world_size} (rank {rank})")
        self.n, self.b, self.seed, self.start, self.end = n, batch_size, seed, start_step, end_step
        self.rank, self.world = rank, world_size
        self._perm_epoch, self._perm = -1, None
        self.with_epoch = False

    def _perm_for(self, epoch: int):
        if epoch != self._perm_epoch:
            g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
            self._perm, self._perm_epoch = torch.randperm(self.n, generator=g), epoch
        return self._perm

    def indices(self, step: int) -> list[int]:
        return [i for i, _ in self.indices_with_epoch(step)]

    def indices_with_epoch(self, step: int) -> list[tuple[int, int]]:
        """(sample index, epoch) for every item of batch ``step``."""
        out = []
        for pos in range(step * self.b, (step + 1) * self.b):
            epoch, i = divmod(pos, self.n)
            out.append((int(self._perm_for(epoch)[i]), epoch))
        return out

    def __iter__(self):
        per = self.b // self.world
        lo = self.rank * per
        for s in range(self.start, self.end):
            items = self.indices_with_epoch(s)[lo: lo + per]
            yield items if self.with_epoch else [i for i, _ in items]

    def __len__(self) -> int:
        return max(0, self.end - self.start)


class EpochItems:
    """Map-style view indexed by (index, epoch) that sets the dataset's subsampling epoch per item (datasets with
    ``set_epoch``; others are read as they are).

    DataLoader workers hold their own copies of the dataset, so calling ``set_epoch`` on the main process's
    copy never reached them (point subsets stayed at epoch 0 with ``num_workers > 0``); carrying the epoch
    with each index makes every worker, and the main process, draw the subsets of the right epoch.
    """

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key):
        i, epoch = key
        set_epoch = getattr(self.dataset, "set_epoch", None)
        if callable(set_epoch):
            set_epoch(int(epoch))
        return self.dataset[int(i)]


POSITION_KEYS = ("robot_hist", "scene_hist", "goal", "obstacle")
FLOW_KEYS = ("robot_flow", "scene_flow")


def augment_batch(batch: dict, seed: int, step: int, rot_max_deg: float, translate_max: float, center_xy,
                  sample_slice: tuple | None = None) -> dict:
    """Rotate every sample about the vertical axis through ``center_xy`` and shift it in xy (seeded by step).

    Positions p (any of ``POSITION_KEYS``, (B, ..., 3)) map to R (p - c) + c + t; flows (``FLOW_KEYS``) to R f.
    ``sample_slice=(start, total)``: ``batch`` holds samples start.. of a global batch of ``total`` (data-parallel
    ranks), so each sample gets the same transform as in a single-process run.
    """
    b = batch["robot_hist"].shape[0]
    lo, total = (0, b) if sample_slice is None else (int(sample_slice[0]), int(sample_slice[1]))
    g = torch.Generator().manual_seed(seed * 7_919 + 104_729 * step + 1)
    ang = ((torch.rand(total, generator=g) * 2 - 1) * math.radians(rot_max_deg))[lo: lo + b]
    tr = ((torch.rand(total, 2, generator=g) * 2 - 1) * translate_max)[lo: lo + b]
    dev = batch["robot_hist"].device
    cos, sin = torch.cos(ang), torch.sin(ang)
    rot = torch.zeros(b, 3, 3)
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = cos, -sin, sin, cos, 1.0
    rot = rot.to(dev)
    c = torch.tensor([center_xy[0], center_xy[1], 0.0], device=dev)
    t = torch.cat([tr, torch.zeros(b, 1)], dim=1).to(dev)
    out = dict(batch)
    for k in POSITION_KEYS:
        if k in batch:
            x = batch[k].float()
            shape = x.shape
            x = x.reshape(b, -1, 3)
            out[k] = (torch.bmm(x - c, rot.transpose(1, 2)) + c + t[:, None]).reshape(shape)
    for k in FLOW_KEYS:
        if k in batch:
            x = batch[k].float()
            shape = x.shape
            out[k] = torch.bmm(x.reshape(b, -1, 3), rot.transpose(1, 2)).reshape(shape)
    return out


def to_device(batch: dict, device) -> dict:
    """Every tensor of ``batch`` on ``device`` (non-blocking); other values as they are."""
    return {k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()}
