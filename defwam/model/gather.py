"""Row gathers and segment sums whose backward is also a gather (no scatter-add, no atomics).

``x[idx]`` in autograd backpropagates with ``index_put_(accumulate=True)``: a scatter-add that is slow on the CPU
(the generic advanced-indexing kernel) and sort-based or atomic (order-dependent) on the GPU. The structure of every gather in the backbone is
known once per batch (serialization, patches, pooling clusters, voxels), so the transposed index table can be
built once and the backward run as a gather-sum instead:

- ``gather_rows(x, idx, back)``: ``y = x[idx]``; ``back`` (N_x, m) lists, for each row r of x, the rows of y that
  read r (padded with ``len(y)``, a zero row), so ``dx[r] = sum_j dy[back[r, j]]``.
- ``segment_sum(x, members, seg)``: ``y[v] = sum_j x[members[v, j]]`` (padded with ``len(x)``); ``seg`` (N_x,) is the
  segment of each row of x, so ``dx = dy[seg]`` (rows of x in no segment: ``seg = len(y)``).
- ``inverse_table(idx, n_src)`` builds ``back`` from ``idx`` (rows of one source row in ascending order).

On the CPU the transposed tables are not needed: ``index_add_`` is serial there (deterministic, no atomics) and
faster than a padded gather-sum, so both functions use it on CPU tensors (``use_tables(x)`` tells callers
whether to build the tables at all). ``FORCE_TABLES = True`` uses the table path on the CPU too (tests).
"""

from __future__ import annotations

import torch


FORCE_TABLES = False


def _cpu_fast(x: torch.Tensor) -> bool:
    return x.device.type == "cpu" and not FORCE_TABLES


def _pad_row(x: torch.Tensor) -> torch.Tensor:
    return torch.cat([x, x.new_zeros((1,) + tuple(x.shape[1:]))], dim=0)


def _take_sum(src: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """out[r] = sum_j src_pad[table[r, j]] (index == len(src) reads a zero row)."""
    padded = _pad_row(src)
    if table.shape[1] == 1:
        return padded.index_select(0, table[:, 0])
    g = padded.index_select(0, table.reshape(-1)).view(table.shape[0], table.shape[1], *src.shape[1:])
    return g.sum(1)


class _GatherRows(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, idx, back):
        ctx.save_for_backward(back)
        return x.index_select(0, idx)

    @staticmethod
    def backward(ctx, dy):
        (back,) = ctx.saved_tensors
        return _take_sum(dy, back), None, None


class _SegmentSum(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, members, seg):
        ctx.save_for_backward(seg)
        return _take_sum(x, members)

    @staticmethod
    def backward(ctx, dy):
        (seg,) = ctx.saved_tensors
        return _pad_row(dy).index_select(0, seg), None, None


class _GatherRowsAdd(torch.autograd.Function):  # CPU: backward by a serial index_add_
    @staticmethod
    def forward(ctx, x, idx):
        ctx.save_for_backward(idx)
        ctx.n = x.shape[0]
        return x.index_select(0, idx)

    @staticmethod
    def backward(ctx, dy):
        (idx,) = ctx.saved_tensors
        return dy.new_zeros((ctx.n,) + tuple(dy.shape[1:])).index_add_(0, idx, dy), None


class _SegmentSumAdd(torch.autograd.Function):  # CPU: forward by a serial index_add_
    @staticmethod
    def forward(ctx, x, seg, n_seg):
        ctx.save_for_backward(seg)
        return x.new_zeros((n_seg,) + tuple(x.shape[1:])).index_add_(0, seg, x)

    @staticmethod
    def backward(ctx, dy):
        (seg,) = ctx.saved_tensors
        return dy.index_select(0, seg), None, None


def use_tables(x: torch.Tensor) -> bool:
    """Whether gathers of ``x`` need transposed tables: gradients are needed and x is not on the CPU."""
    return torch.is_grad_enabled() and x.requires_grad and not _cpu_fast(x)


def gather_rows(x: torch.Tensor, idx: torch.Tensor, back: torch.Tensor | None) -> torch.Tensor:
    """``x[idx]`` (idx (M,) int64 into rows of x) with a gather-based backward through ``back`` (see module doc).

    ``back=None`` falls back to plain indexing (autograd's scatter-add backward)."""
    if not (torch.is_grad_enabled() and x.requires_grad):
        return x.index_select(0, idx)
    if _cpu_fast(x):
        return _GatherRowsAdd.apply(x, idx)
    if back is None:
        return x[idx]
    return _GatherRows.apply(x, idx, back)


def segment_sum(x: torch.Tensor, members: torch.Tensor | None, seg: torch.Tensor, n_seg: int | None = None) -> torch.Tensor:
    """Sum of the rows of x in each segment: (V, m) ``members`` padded with ``len(x)``; ``seg`` (N_x,) as above
    (on the CPU ``members`` may be None: only its row count is needed, pass ``n_seg``)."""
    if _cpu_fast(x) or members is None:
        n_seg = members.shape[0] if n_seg is None else n_seg
        if not (torch.is_grad_enabled() and x.requires_grad):
            return x.new_zeros((n_seg,) + tuple(x.shape[1:])).index_add_(0, seg, x)
        return _SegmentSumAdd.apply(x, seg, n_seg)
    if not (torch.is_grad_enabled() and x.requires_grad):
        return _take_sum(x, members)
    return _SegmentSum.apply(x, members, seg)


def inverse_table(idx: torch.Tensor, n_src: int, values: torch.Tensor | None = None, pad: int | None = None,
                  max_count: int | None = None) -> torch.Tensor:
    """(n_src, m) table: row r lists ``values[j]`` (default j) for every j with ``idx[j] == r``, ascending in j,
    padded with ``pad`` (default len(idx)).

    m = ``max_count`` if given (no host sync; entries beyond the first m of a row are dropped, so it must bound
    the multiplicity of every row that matters), else the largest multiplicity (one host sync)."""
    n = idx.shape[0]
    pad = n if pad is None else int(pad)
    values = torch.arange(n, device=idx.device) if values is None else values
    counts = torch.bincount(idx, minlength=n_src)
    m = int(max_count) if max_count is not None else (max(1, int(counts.max())) if n else 1)
    order = torch.sort(idx, stable=True).indices  # positions grouped by source row, ascending inside a group
    src = idx[order]
    start = torch.cumsum(counts, 0) - counts
    rank = torch.arange(n, device=idx.device) - start[src]
    table = torch.full((n_src * m + 1,), pad, dtype=torch.long, device=idx.device)
    dest = torch.where(rank < m, src * m + rank, torch.full_like(rank, n_src * m))  # overflow -> a trash slot
    table[dest] = values[order]
    return table[: n_src * m].view(n_src, m)
