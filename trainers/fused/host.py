"""The fused engine's host: runs a `Batch` in compiled calls of many ticks (trainers/fused/
kernel.py), in place on the batch's own tensors, bitwise equal to the torch engine.

Per call it hands the kernel numpy views of the batch's per-row state and tables (`Rows`,
`Ticking`), the world's tables and the learner's (`Learner.kernel_tables`), deals the blocks
of rows to threads, and gives the learner its turn between calls (`Learner.after_kernel`:
the DQN learner's gradient steps, the exchanges of groups that have finished when the model
is shared every K ticks). Calls are sized to about CHUNK_SECONDS, in whole syncs
(engine.SYNC_EVERY), so the progress bar, checkpoints and Ctrl-C act between them, and both
engines end (and checkpoint) on the same ticks.
"""

from __future__ import annotations

import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch

from envs.world import kernel_tables
from kshare_torch.compiled import entry_for, numpy_view
from kshare_torch.learners import registry
from kshare_torch.learners.teams import MODEL
from trainers.engine import COVERAGE, SYNC_EVERY, Batch
from trainers.fused.kernel import Constants, Rows, Ticking, run_blocks

CHUNK_SECONDS = 1.0
"""Wall time a kernel call aims at: progress, checkpoints and Ctrl-C happen between calls."""

TASKS_PER_THREAD = 4
"""Blocks are dealt to the threads in this many tasks per thread (blocks finish at different
ticks: smaller tasks balance better, each costs a call)."""

THREADS_FROM = 8192
"""Row-ticks from which a call is dealt to threads: a shorter one (the DQN learner's calls
run up to the next training tick) costs less in one thread than the dealing does."""


@dataclass
class KernelCall:
    """What one kernel call did, for `Learner.after_kernel`."""

    tick0: int
    """The batch's tick before the call."""
    tick: int
    """Its tick after the call."""
    last: np.ndarray
    """[blocks] 1 + the last tick a row of each block acted in (tick0: none did)."""
    block_rows: list[torch.Tensor]
    """Each block's batch rows, in agent order."""
    finished_rows: np.ndarray
    """[N] bool: the rows whose last trial ended in the call (`finished`: as a tensor)."""
    acted_at_end: bool
    """Some row acted in the call's last tick."""
    order: np.ndarray
    """[N] the batch rows block by block, in agent order (`block_rows` as one array) ..."""
    blocks: np.ndarray
    """[blocks + 1] ... block b being order[blocks[b]:blocks[b + 1]]."""
    coverage: np.ndarray
    """[N, T + 1] the trials' coverage column of `Batch.metrics` (a view): a learner whose
    coverage is final only after its turn writes it here (a distributed run's exchange)."""
    trials_done: np.ndarray
    """[N] each row's trials done (a view)."""

    @property
    def finished(self) -> torch.Tensor:
        return torch.from_numpy(self.finished_rows)


def supports(batch: Batch) -> str | None:
    """Why the fused engine cannot run this batch, or None when it can
    (`registry.fused_reason` of its configs)."""
    why = registry.fused_reason(batch.cfg)
    return f"{why}; use --engine torch" if why else None


class FusedEngine:
    """Runs a `Batch` in compiled chunks of ticks; the batch's tensors are the state.

    Args:
        batch: a batch built by `Batch(cfgs)` on the CPU, not compacted.
        threads: threads over the blocks (0: one per core).

    Examples:
        >>> from trainers.config import TrainConfig
        >>> batch = Batch([TrainConfig(case=6, runs=2, trials=5).resolved()])
        >>> FusedEngine(batch, threads=1).run()  # doctest: +SKIP
    """

    def __init__(self, batch: Batch, threads: int = 0):
        why = supports(batch)
        if why:
            raise ValueError(why)
        batch.expand()  # the kernel skips finished rows itself; it needs every row
        self.batch, self.threads = batch, threads or os.cpu_count() or 1
        learner, st, n = batch.learner, batch.state, batch.n_rows
        # Blocks are the rows that share tables (a group's); in agent order inside a block.
        block = learner.kernel_blocks()
        if batch.teams.code != MODEL:  # a team's rows touch one another's Q-tables
            block = batch.teams.team.numpy()
        self.order = np.lexsort((np.arange(n), block)).astype(np.int64)
        starts = np.flatnonzero(np.diff(block[self.order])) + 1
        self.blocks = np.concatenate([[0], starts, [n]]).astype(np.int64)
        self.block_rows = [
            torch.from_numpy(self.order[a:b])
            for a, b in zip(self.blocks[:-1], self.blocks[1:], strict=True)
        ]
        v = numpy_view
        self.R = Rows(
            v(st["stream_key"]),
            v(st["start"]),
            v(st["goal"]),
            v(st["p"]),
            v(st["trial_mode"]),
            v(st["horizon"]),
            v(st["budget"]),
            v(st["real_budget"]),
            v(batch.visit_bases),
            v(batch.streams.purpose_key),
        )
        self.X = Ticking(
            v(st["s"]),
            v(st["im_s"]),
            v(st["im_len"]),
            v(st["trial_real"]),
            v(st["trial_acc"]),
            v(st["trials_done"]),
            v(st["active"]),
            v(st["real_steps"]),
            v(st["imag_steps"]),
            v(batch.known_goal),
            v(batch.metrics),
            v(batch.visits),
        )
        cfg = batch.cfg
        eps = np.float32(cfg.epsilon)
        self.C = Constants(batch.n_states, batch.max_trials + 1, cfg.step_cap, eps)
        self.world_tables = [kernel_tables(w) for _, w in batch.worlds]
        self.W = self.world_tables[batch.world_index(batch.tick)]
        self.L = learner.kernel_tables(st, batch.tick)
        self.H = batch.teams.kernel_tables(getattr(learner, "q", None))
        self._coverage = self.X.metrics[:, :, COVERAGE]
        n_blocks = len(self.block_rows)
        n_tasks = min(n_blocks, TASKS_PER_THREAD * self.threads)
        # Interleaved, so that each task holds blocks of every config and run.
        self.tasks = [np.arange(i, n_blocks, n_tasks, dtype=np.int64) for i in range(n_tasks)]
        self._pool: ThreadPoolExecutor | None = None
        self._every_block = np.arange(n_blocks)
        self._entry = None  # run_blocks' compiled entry for these tables (`_kernel`)

    def kernel_name(self) -> str:
        """The composition the kernel is compiled for: the learner tables' classes."""
        names, todo = [], [self.L]
        while todo:
            t = todo.pop(0)
            if hasattr(t, "_fields"):
                if type(t).__name__ not in names:
                    names.append(type(t).__name__)
                todo.extend(getattr(t, f) for f in t._fields)
        return "/".join(names)

    def compile(self) -> None:
        """Compile the kernel for this batch's tables, or load it from numba's cache (so
        that a first call's time is its ticks' alone)."""
        from numba import typeof

        b = self.batch
        args = (self.order, self.blocks, np.arange(len(self.block_rows)), b.tick, 1)
        sig = tuple(typeof(a) for a in args + (self.R, self.X, self.C, self.W, self.L, self.H))
        if sig not in run_blocks.overloads:
            run_blocks.compile(sig)

    def _kernel(self, n_ticks: int) -> np.ndarray:
        """One kernel call of n_ticks ticks over every block: [blocks] 1 + each block's last
        acting tick (the batch's tick moves by n_ticks, as n_ticks torch steps would)."""
        b = self.batch
        args = (b.tick, n_ticks, self.R, self.X, self.C, self.W, self.L, self.H)
        if self._entry is None:  # a distributed run calls once per tick: no type dispatch
            self._entry = entry_for(run_blocks, self.order, self.blocks, self._every_block, *args)
        run = self._entry
        if self.threads == 1 or len(self.tasks) == 1 or n_ticks * b.n_rows < THREADS_FROM:
            last = run(self.order, self.blocks, self._every_block, *args)
        else:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="fused")
            last = np.empty(len(self.block_rows), np.int64)
            done = self._pool.map(
                lambda which: (which, run(self.order, self.blocks, which, *args)),
                self.tasks,
            )
            for which, got in done:
                last[which] = got
        b.tick += n_ticks
        return last

    def _advance(self, n_ticks: int, align: bool) -> int:
        """n_ticks ticks, in the kernel calls the learner allows, with its turn after each;
        returns 1 + the last tick any row acted in. align: when the last row finished, the
        batch's tick moves to the sync after it, where the torch engine stops."""
        b, st = self.batch, self.batch.state
        active = self.X.active  # numpy: a distributed run's calls may be one tick each
        start, end, last_any = b.tick, b.tick + n_ticks, b.tick
        while b.tick < end:
            b.note_changes()  # calls never cross a change: this is the tick it happens
            tick0, was = b.tick, active.copy()
            n = self.batch.learner.kernel_ticks(tick0, end - tick0)
            change = b.next_change(tick0)  # a call runs on one map (`--world-change`)
            if change is not None:
                n = min(n, change - tick0)
            self.W = self.world_tables[b.world_index(tick0)]
            last = self._kernel(n)
            last_max = int(last.max())
            last_any = max(last_any, last_max)
            stop = None
            if align and not active.any():
                # The torch engine stops at the first sync after the last row finished: the
                # learner's turn must not see the ticks of the call past it (a sharing period
                # that ends there is not exchanged).
                stop = start + SYNC_EVERY * math.ceil((last_any - start) / SYNC_EVERY)
                b.tick = min(b.tick, stop)
            self._after(tick0, last, was & ~active, last_max)
            if stop is not None:
                if b.tick < stop:  # the ticks up to the sync, in which no row acts: idle
                    tick0, b.tick = b.tick, stop
                    self._after(tick0, np.full(len(self.block_rows), tick0), np.zeros_like(was))
                break
        b.note_changes()
        # The next torch step reads visit_base (the visit band of each row's trial count).
        st["visit_base"] = b.visit_bases.index_select(0, st["row_trials"] + st["trials_done"])
        return last_any

    def _after(self, tick0: int, last: np.ndarray, finished: np.ndarray, last_max=None) -> None:
        """The learner's turn after a call from tick0 to the batch's tick (finished [N];
        last_max: last.max(), when known)."""
        b = self.batch
        last_max = int(last.max()) if last_max is None else last_max
        call = KernelCall(
            tick0, b.tick, last, self.block_rows, finished, last_max == b.tick, self.order,
            self.blocks, self._coverage, self.X.trials_done,
        )  # fmt: skip
        if b.learner.after_kernel(b.state, call):
            self.L = b.learner.kernel_tables(b.state, b.tick)
            self._entry = None

    def ticks(self, n_ticks: int) -> int:
        """Advance the batch by n_ticks ticks (as n_ticks torch steps would); returns 1 + the
        last tick any row acted in."""
        return self._advance(n_ticks, align=False)

    def run(self, progress=None) -> None:
        """Tick until every agent has its trials, as `Batch.run` does (the same final tick);
        `progress(done, real, imag)` runs between chunks."""
        b = self.batch
        if b.exchange.distributed:
            self._run_rank(progress)
            return
        chunk = SYNC_EVERY
        while b.any_active:
            t0 = time.perf_counter()
            self._advance(chunk, align=True)
            b.learner.check()
            if progress is not None:
                progress(int(b.n_trials), int(b.n_real), int(b.n_imag))
            seconds = time.perf_counter() - t0
            # Aim at CHUNK_SECONDS per call, in whole syncs, growing at most 4x at a time.
            scale = CHUNK_SECONDS / max(seconds, 1e-3)
            chunk = SYNC_EVERY * max(
                1, min(4 * chunk // SYNC_EVERY, int(chunk * scale) // SYNC_EVERY)
            )

    def _run_rank(self, progress) -> None:
        """`run` of one rank of a distributed run (trainers/distributed.py): sync by sync, as
        `Batch.run`, with one collective per sync (the counts), so that every rank stops at
        the first sync after the last row of any rank finished, as one process does.
        progress runs where any rank's clock says CHUNK_SECONDS have passed, and at the
        first sync where a checkpoint by trials is due (`trials_due(done)` of a
        `Checkpointer`: the trials of every rank, so the same syncs on every rank, whatever
        the clocks; its checkpoints are collective)."""
        b = self.batch
        reported = time.perf_counter()
        trials_due = getattr(progress, "trials_due", None)
        while True:
            self._advance(SYNC_EVERY, align=False)
            b.learner.check()
            due = time.perf_counter() - reported >= CHUNK_SECONDS
            counts = torch.stack([b.n_trials, b.n_real, b.n_imag, b.state["active"].sum(),
                                  torch.tensor(int(due))])  # fmt: skip
            done, real, imag, n_active, due = b.exchange.total(counts).tolist()
            if trials_due is not None and n_active and trials_due(done):
                due = True
            if progress is not None and (due or not n_active):
                progress(done, real, imag)
                reported = time.perf_counter()
            if not n_active:
                break
