"""The ``Point`` structure that carries a batch of point clouds through the PTv3 backbone.

A batch of B variable-size clouds is one flat set of N points with clouds contiguous and in ascending order
(``batch`` non-decreasing; ``offset`` = cumulative counts, PTv3 style). Each level of the encoder has its own
Point; pooling links the coarse Point to its parent (``pooling_parent``, ``pooling_inverse``) so unpooling can
return to the parent's points in their original order. Per-level caches (the sparse-conv rulebook, the
attention patch partition) live in ``cache`` and are shared by every block at that level, encoder and decoder.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from .serialization import MAX_DEPTH, ORDERS, encode_orders, sort_codes


@dataclass(eq=False)
class Point:
    """A flat batch of point clouds at one resolution level.

    Attributes:
        coord: (N, 3) float coordinates, metres (pooled levels: cluster means).
        grid_coord: (N, 3) int64 voxel coordinates, non-negative, per cloud (origin at the cloud's minimum).
        batch: (N,) int64 cloud index, non-decreasing.
        offset: (B,) int64 cumulative point counts (``offset[-1] == N``).
        feat: (N, C) features.
        grid_size: voxel edge of level 0, metres (level s voxels are ``grid_size * 2**s`` for stride 2).
        depth: bits per axis of the serialization codes at this level.
        orders: names of the rows of ``code`` (after any shuffle).
        code / order / inverse: (k, N) int64 serialization codes, the point indices sorted by code, and the
            inverse permutation (``inverse[r, order[r, j]] == j``).
        pooling_parent / pooling_inverse: for pooled levels, the finer Point and the (N_parent,) cluster index
            of each parent point.
        cache: per-level tensors shared by all blocks (rulebook, patch partitions).
    """

    coord: torch.Tensor
    grid_coord: torch.Tensor
    batch: torch.Tensor
    offset: torch.Tensor
    feat: torch.Tensor
    grid_size: float
    depth: int
    orders: tuple[str, ...] = ()
    code: torch.Tensor | None = None
    order: torch.Tensor | None = None
    inverse: torch.Tensor | None = None
    pooling_parent: "Point | None" = None
    pooling_inverse: torch.Tensor | None = None
    cache: dict = field(default_factory=dict)

    @property
    def num_points(self) -> int:
        return int(self.coord.shape[0])

    @property
    def num_clouds(self) -> int:
        return int(self.offset.shape[0])

    @property
    def counts(self) -> torch.Tensor:
        """(B,) points per cloud."""
        return torch.diff(self.offset, prepend=self.offset.new_zeros(1))

    @staticmethod
    def build(
        coord: torch.Tensor,
        batch: torch.Tensor,
        num_clouds: int,
        feat: torch.Tensor,
        grid_size: float,
        depth: int | None = 16,
        orders: tuple[str, ...] = ORDERS,
        grid_coord: torch.Tensor | None = None,
        tiebreak: torch.Tensor | None = None,
        shuffle_orders: bool = False,
    ) -> "Point":
        """Voxelise and serialize a flat batch.

        Args:
            coord: (N, 3) float coordinates, metres.
            batch: (N,) int cloud index in [0, num_clouds), non-decreasing (clouds contiguous, ascending).
            num_clouds: B (clouds may not be empty).
            feat: (N, C) input features.
            grid_size: voxel edge, metres.
            depth: serialization bits per axis; None = the reference's adaptive depth (bit length of the largest
                grid coordinate in the whole batch; note this makes Hilbert orders depend on batch companions).
            orders: serialization orders, one per code row.
            grid_coord: optional (N, 3) int voxel coordinates; default ``floor((coord - cloud_min) / grid_size)``
                with the minimum taken per cloud (a cloud's voxels never depend on its batch companions).
            tiebreak: optional (N,) permutation ranking points that share a voxel (see ``sort_codes``).
            shuffle_orders: permute the order rows (training-time augmentation; global torch RNG).
        """
        if coord.ndim != 2 or coord.shape[1] != 3:
            raise ValueError(f"coord must be (N, 3), got {tuple(coord.shape)}")
        n = coord.shape[0]
        if batch.shape != (n,) or feat.shape[0] != n:
            raise ValueError(f"batch {tuple(batch.shape)} / feat {tuple(feat.shape)} do not match coord (N={n})")
        if not grid_size > 0:
            raise ValueError(f"grid_size must be > 0, got {grid_size}")
        batch = batch.long()
        counts = torch.bincount(batch, minlength=num_clouds)
        if counts.shape[0] != num_clouds:
            raise ValueError(f"batch indices must lie in [0, {num_clouds}), got max {int(batch.max())}")
        offset = torch.cumsum(counts, 0)
        if grid_coord is None:
            cmin = torch.full((num_clouds, 3), float("inf"), dtype=coord.dtype, device=coord.device)
            cmin = cmin.scatter_reduce(0, batch[:, None].expand(n, 3), coord.detach(), reduce="amin", include_self=True)
            grid_coord = torch.floor((coord.detach() - cmin[batch]) / grid_size).long()
        else:
            grid_coord = grid_coord.long()
        if n == 0:
            raise ValueError("a Point needs at least one point")
        # one host sync for all checks: empty clouds, batch order, grid range
        unsorted = (batch[1:] < batch[:-1]).any() if n > 1 else torch.zeros((), dtype=torch.bool, device=batch.device)
        empty, unsorted, gmin, gmax = torch.stack([(counts == 0).any().long(), unsorted.long(), grid_coord.min(),
                                                   grid_coord.max()]).tolist()
        if empty:
            raise ValueError(f"every cloud index in [0, {num_clouds}) needs at least one point, got counts {counts.tolist()}")
        if unsorted:
            raise ValueError("batch must be non-decreasing (clouds contiguous and in ascending order)")
        if gmin < 0:
            raise ValueError("grid_coord must be non-negative")
        if depth is None:
            depth = max(1, int(gmax).bit_length())
        if depth > MAX_DEPTH:
            raise ValueError(f"serialization depth {depth} > {MAX_DEPTH}: use a larger grid_size or crop the clouds")
        if gmax >= (1 << depth):
            raise ValueError(
                f"a cloud spans {gmax + 1} voxels of {grid_size} m along one axis, more than 2**depth = {1 << depth}: "
                "use a larger grid_size or serialization depth, or crop the clouds"
            )
        point = Point(coord=coord, grid_coord=grid_coord, batch=batch, offset=offset, feat=feat,
                      grid_size=float(grid_size), depth=int(depth))
        point.serialize(orders, tiebreak=tiebreak, shuffle=shuffle_orders)
        return point

    def serialize(self, orders: tuple[str, ...], tiebreak: torch.Tensor | None = None, shuffle: bool = False) -> None:
        """Compute ``code``, ``order`` and ``inverse`` for the given orders at this level's depth."""
        if not orders:
            raise ValueError("need at least one serialization order")
        code = encode_orders(self.grid_coord, self.batch, self.depth, orders, num_clouds=self.num_clouds)
        order, inverse = sort_codes(code, tiebreak)
        self.orders, self.code, self.order, self.inverse = tuple(orders), code, order, inverse
        if shuffle:
            self.shuffle_orders()

    def shuffle_orders(self) -> None:
        """Permute the order rows (global torch RNG, as the reference's ``torch.randperm``)."""
        perm = torch.randperm(len(self.orders))
        self.orders = tuple(self.orders[i] for i in perm.tolist())
        dev = perm.to(self.code.device)
        self.code, self.order, self.inverse = self.code[dev], self.order[dev], self.inverse[dev]
