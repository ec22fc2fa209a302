"""How the rows of one batch meet when they live in several processes.

The engine asks its exchange two things:
- `total(x)`: a count summed over every process (active rows, trials done), so that every
  process ends, compacts its own rows and checkpoints at the same syncs;
- `observed(rows, values)`: the real transitions of one tick from every process, as every
  row's entry in batch-row order, so that each process applies the same rows in the same
  order to its replica of the group models (part 1 of kshare_torch.model.sharing: local rows;
  parts 2 and 3, combining and applying, then run unchanged and bit for bit alike).

`Local` is the single process (both are identities). `Collective` runs over a
torch.distributed process group (gloo on CPU, nccl on CUDA): one `all_gather` of the tick's
rows per tick, padded to the largest shard, and one `all_reduce` per sync. The fused
engine's ranks (kshare_torch/model/ranks.py) exchange into preallocated buffers instead
(`homes`, `gather_into`), one all_gather per sharing period.
"""

from __future__ import annotations

import torch


class Local:
    """One process holds every row."""

    distributed = False

    def total(self, x: torch.Tensor) -> torch.Tensor:
        return x

    def agree(self, flag: bool) -> bool:
        return flag


class Collective:
    """Rows spread over the ranks of the default torch.distributed process group.

    Args:
        n_rows: N, the rows of the whole batch.  home: [n] this rank's rows (every rank sends
        as many as the largest shard, padded, so that all_gather sees equal shapes).
        device: where the collectives' tensors live (nccl takes CUDA tensors only).
    """

    distributed = True

    def __init__(self, n_rows: int, home: torch.Tensor, device="cpu"):
        import torch.distributed as dist

        self.dist = dist
        self.device = torch.device(device)
        self.home = home
        """[n] this rank's rows."""
        shard_size = torch.tensor([len(home)], device=self.device)
        dist.all_reduce(shard_size, op=dist.ReduceOp.MAX)
        shard_size = int(shard_size)
        self.n_rows, self.shard_size = n_rows, shard_size
        self.world, self.rank = dist.get_world_size(), dist.get_rank()
        self.bytes_sent = 0
        """Bytes this rank sent in `observed` and `gather_into` calls (for the benchmark)."""
        self._homes: torch.Tensor | None = None

    def total(self, x: torch.Tensor) -> torch.Tensor:
        y = x.to(self.device, copy=True)
        self.dist.all_reduce(y)
        return y.to(x.device)

    def agree(self, flag: bool) -> bool:
        """True on every rank when it is True on any (e.g. a checkpoint is due)."""
        t = torch.tensor([int(flag)], device=self.device)
        self.dist.all_reduce(t, op=self.dist.ReduceOp.MAX)
        return bool(t.item())

    def homes(self) -> torch.Tensor:
        """[world, shard] every rank's rows (-1 beyond a shorter shard); one all_gather, the
        first time."""
        if self._homes is None:
            mine = torch.full((self.shard_size,), -1, dtype=torch.long, device=self.device)
            mine[: len(self.home)] = self.home.to(self.device)
            every = torch.empty(self.world * self.shard_size, dtype=torch.long, device=self.device)
            self.dist.all_gather_single(every, mine)
            self._homes = every.view(self.world, self.shard_size).cpu()
        return self._homes

    def gather_into(self, send: torch.Tensor, recv: torch.Tensor) -> None:
        """recv [world * shard, C] = every rank's send [shard, C], in rank order: one
        all_gather into preallocated buffers (it allocates nothing)."""
        self.dist.all_gather_single(recv, send)
        self.bytes_sent += send.numel() * send.element_size()

    def gather_tables(self, table: torch.Tensor) -> list[torch.Tensor]:
        """Every rank's copy of `table`, in rank order."""
        parts = [torch.empty_like(table) for _ in range(self.world)]
        self.dist.all_gather(parts, table.contiguous())
        return parts

    def observed(self, rows: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        """Every rank's rows of one tick, as [N, C] in batch-row order.

        Args: rows [n] long, this rank's batch rows; values [n, C] float64 (indices and
            float32 rewards are exact in float64). Rows no rank sent are zero (their valid
            column is False, so the model ignores them, as it ignores inactive rows).
        """
        n, C = values.shape
        pad = torch.zeros(self.shard_size, C + 1, dtype=torch.float64, device=values.device)
        pad[:, 0] = self.n_rows  # rows beyond n go to the dummy row N
        pad[:n, 0] = rows.to(torch.float64)
        pad[:n, 1:] = values
        parts = [torch.empty_like(pad) for _ in range(self.world)]
        self.dist.all_gather(parts, pad)
        self.bytes_sent += pad.numel() * pad.element_size()
        got = torch.cat(parts)
        out = torch.zeros(self.n_rows + 1, C, dtype=torch.float64, device=values.device)
        out.index_copy_(0, got[:, 0].long(), got[:, 1:])
        return out[:-1]


class Loopback:
    """One process that runs the ranks' code path: a world of one rank holding every row
    (the collectives are copies). It compiles the fused ranks' kernels without a process
    group (`trainers.fused.warm_up`), and a test holds that path to the one-process engine."""

    distributed = True
    world, rank = 1, 0

    def __init__(self, n_rows: int):
        self.n_rows = self.shard_size = n_rows
        self.home = torch.arange(n_rows)
        self.device = torch.device("cpu")
        self.bytes_sent = 0

    def total(self, x: torch.Tensor) -> torch.Tensor:
        return x.clone()

    def agree(self, flag: bool) -> bool:
        return flag

    def homes(self) -> torch.Tensor:
        return self.home[None]

    def gather_into(self, send: torch.Tensor, recv: torch.Tensor) -> None:
        recv.copy_(send)

    def gather_tables(self, table: torch.Tensor) -> list[torch.Tensor]:
        return [table]


class SharedMemory(Collective):
    """A `Collective` of ranks on one machine whose exchanges (`gather_into`) go through a
    file mapped into every rank's memory, not through the process group: a gloo round trip
    between local processes costs a few scheduler wake-ups (over a millisecond on a loaded
    machine), a write and a spin on a counter some tens of microseconds. The counts and the
    other collectives stay on the process group.

    Each rank writes its rows into its slot of one of two halves (exchange i uses half i % 2)
    and then bumps its counter; it reads when every counter has reached i. A rank that writes
    exchange i + 1 has seen every counter at i, so every rank has read exchange i - 1 from the
    half it overwrites. Stores are seen in program order by the other cores on x86-64 (the
    launcher uses this class only there: `usable`).

    Args: as `Collective`, and path: the file, which rank 0 makes at the first exchange (and
    removes once every rank has mapped it). timeout: seconds a rank waits for the others.
    """

    def __init__(self, n_rows: int, home: torch.Tensor, path, timeout: float = 120.0):
        super().__init__(n_rows, home)
        self.path, self.timeout = str(path), timeout
        self._map = None
        self._count = 0

    @staticmethod
    def usable() -> bool:
        import platform

        return platform.machine().lower() in ("x86_64", "amd64")

    def _open(self, width: int) -> None:
        import os

        import numpy as np

        # Counters on cache lines of their own (8 int64), then two halves of rows.
        head = self.world * 8 * 8
        size = head + 2 * self.world * self.shard_size * width * 8
        if self.rank == 0:
            with open(self.path, "wb") as f:
                f.truncate(size)
        self.dist.barrier()
        raw = np.memmap(self.path, dtype=np.uint8, mode="r+", shape=(size,))
        self.dist.barrier()
        if self.rank == 0:
            os.unlink(self.path)  # the mappings keep it; nothing is left behind
        self._seq = raw[:head].view(np.int64).reshape(self.world, 8)[:, 0]
        rows = raw[head:].view(np.float64)
        self._halves = rows.reshape(2, self.world, self.shard_size, width)
        self._map, self._width = raw, width

    def gather_into(self, send: torch.Tensor, recv: torch.Tensor) -> None:
        import os
        import time

        width = send.shape[1]
        if self._map is None:
            self._open(width)
        assert width == self._width, "one exchange width per run"
        self._count += 1
        i = self._count
        half = self._halves[i % 2]
        half[self.rank] = send.numpy()
        self._seq[self.rank] = i
        spins, deadline = 0, None
        while self._seq.min() < i:
            spins += 1
            if spins > 20:  # let the other ranks run: this machine's cores are shared
                os.sched_yield()
                if deadline is None:
                    deadline = time.monotonic() + self.timeout
                elif spins % 1024 == 0 and time.monotonic() > deadline:
                    raise RuntimeError(f"no exchange from the other ranks in {self.timeout} s")
        recv.numpy().reshape(half.shape)[:] = half
        self.bytes_sent += send.numel() * send.element_size()
