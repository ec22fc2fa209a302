"""The start method of the worker processes (the ranks of a distributed run, the torch
engine's lanes)."""

from __future__ import annotations

import multiprocessing as mp

PRELOAD = ["trainers.engine", "trainers.distributed", "trainers.run"]
"""What the fork server imports once: torch, tensordict (which imports torch._dynamo) and
the engine take 5-8 s to import here, more than a small rank's training."""


def worker_context():
    """A forkserver context: each worker forks from one server that has imported `PRELOAD`
    and started no thread (no OpenMP, no numba threads), instead of importing them again
    as a spawned process would. The server starts on first use and lives as long as this
    process. Workers get their arguments pickled, as with spawn, and the server's
    environment of when it started."""
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(PRELOAD)
    return ctx
