"""Knowledge sharing in three parts: local rows, combined per group, then applied.

1. Local rows: every agent that took a real step emits one row (its group's model cell, its
   agent order, its common rewards). Rows of agents that did not act point at a dummy cell.
2. Combined per group: rows that hit the same cell in the same step are merged, so that the
   exponential average (eq. 4) comes out as if applied once per row in agent order. For m
   rows r_0..r_{m-1} in agent order:  new = eta^m * old + sum_j (1 - eta) eta^(m-1-j) r_j.
3. Applied: counts by a scatter-add (`index_put_(accumulate=True)`), averages by one write.

A distributed version exchanges exactly the rows of part 1 (an all-gather per group), and
every process runs parts 2 and 3 on the same rows, so all replicas of a group's model agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class CombinedRows:
    """The rows of one step, sorted by (cell, agent order) and merged per cell.

    Attributes (all [N], in sorted order):
        cell: the model cell each row hits.
        pair: the (group, s, a) pair of the row.
        decay: eta^m for the m rows of the row's cell.
        ema_sum: [N, C] the sum over the cell's rows of (1 - eta) eta^(m-1-j) r_j; every row
            of a cell carries the same value, so a plain write of duplicates is safe.
        first_of_pair: the row is the first of its pair in this step.
        valid: the row came from an agent that acted.
    """

    cell: torch.Tensor
    pair: torch.Tensor
    decay: torch.Tensor
    ema_sum: torch.Tensor
    first_of_pair: torch.Tensor
    valid: torch.Tensor


ARANGE_CACHE: dict[tuple[int, torch.device], torch.Tensor] = {}


def cached_arange(n: int, device: torch.device) -> torch.Tensor:
    """arange(n), made once per (n, device): the same N rows come every tick."""
    key = (n, device)
    if key not in ARANGE_CACHE:
        ARANGE_CACHE[key] = torch.arange(n, device=device)
    return ARANGE_CACHE[key]


def _run_bounds(sorted_key: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Start and end positions of the run of equal keys that each position belongs to."""
    n = sorted_key.shape[0]
    pos = cached_arange(n, sorted_key.device)
    is_start = torch.ones_like(sorted_key, dtype=torch.bool)
    is_start[1:] = sorted_key[1:] != sorted_key[:-1]
    is_end = torch.ones_like(is_start)
    is_end[:-1] = is_start[1:]
    start = torch.cummax(torch.where(is_start, pos, 0), 0).values
    end = torch.cummin(torch.where(is_end, pos, n).flip(0), 0).values.flip(0)
    return start, end


def combine_rows(
    cell: torch.Tensor,
    pair: torch.Tensor,
    values: torch.Tensor,
    valid: torch.Tensor,
    eta_powers: torch.Tensor,
    eta: float,
) -> CombinedRows:
    """Part 2: merge one step's rows per model cell (see the module docstring).

    Args:
        cell, pair: [N] long; row n is agent order n (rows come in agent order).
        values: [N, C] float32, the common rewards of each row.
        valid: [N] bool; invalid rows must already point at a dummy cell and pair.
        eta_powers: [N + 1] float32, eta_powers[m] = eta^m.
    """
    n = cell.shape[0]
    order = cached_arange(n, cell.device)
    # Sorting by cell then agent order gives eq. 4's sequential order inside each cell;
    # cells of one pair are contiguous because cell = pair * slots + slot.
    perm = torch.argsort(cell * n + order)
    cell_s, pair_s, values_s, valid_s = cell[perm], pair[perm], values[perm], valid[perm]
    start, end = _run_bounds(cell_s)
    pos = order
    m = end - start + 1
    weight = (1.0 - eta) * eta_powers[end - pos]  # (1-eta) eta^(m-1-j)
    ema_sum = torch.zeros_like(values_s).index_put_(
        (start,), weight[:, None] * values_s, accumulate=True
    )[start]
    pair_start, _ = _run_bounds(pair_s)
    return CombinedRows(cell_s, pair_s, eta_powers[m], ema_sum, pair_start == pos, valid_s)


def apply_ema(table: torch.Tensor, rows: CombinedRows) -> None:
    """Part 3 for the averages: table[cell] <- eta^m table[cell] + ema_sum, in place.

    table: [cells + 1, C], the last row a dummy for the rows of agents that did not act.
    """
    # Rows of one cell carry equal values, so duplicate indices write the same thing.
    table.index_copy_(
        0, rows.cell, rows.decay[:, None] * table.index_select(0, rows.cell) + rows.ema_sum
    )
