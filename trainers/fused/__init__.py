"""The fused CPU engine: many ticks of a `Batch` per call, in compiled code (numba), bitwise
equal to the torch engine (trainers/engine.py).

- `kernel.py`: the tick of `Batch.step`, parts 1-7 with the same numbers, for any learner:
  the learner's parts are its compiled pieces (kshare_torch.learners), which numba picks by
  the class of the learner's tables when it compiles the kernel.
- `host.py`: `FusedEngine`, which runs a batch in chunks of ticks: views of its tensors,
  blocks of rows dealt to threads, the learner's turn between calls.

To stay bitwise equal, every compiled twin keeps its torch function's float32 operation
order (each names the other): the uniforms (`kshare_torch.compiled`), the world's step
(`envs.world.world_step`), epsilon-greedy, the target rule and the step size
(`kshare_torch.learners.base`), the model's samples and eq. 4 in closed form
(`kshare_torch.model.counts`, `kshare_torch.model.delay`), the networks' values and the
replay rings (`kshare_torch.nets.qnet`). tests/test_fused.py holds the two engines to the
same trials.csv and final.pt, byte for byte.
"""

from __future__ import annotations

import time

from kshare_torch.compiled import uniforms_block
from trainers.fused.host import CHUNK_SECONDS, FusedEngine, KernelCall, supports

__all__ = ["CHUNK_SECONDS", "FusedEngine", "KernelCall", "supports", "uniforms_block", "warm_up"]


def warm_up() -> float:
    """Compile the kernel for every composition of learner tables that the test suite and the
    main job run, a distributed run's rank included (or load them from numba's cache), on tiny
    batches; seconds taken. numba
    compiles the kernel once per composition (learner x step size x target rule x model),
    about 20 s each here. `make test` calls it once before its two workers start, so no test
    compiles, and the workers never write numba's cache index at the same time."""
    from kshare_torch.model.exchange import Loopback
    from trainers.config import TrainConfig, dqn_config
    from trainers.engine import SYNC_EVERY, Batch

    t0 = time.perf_counter()
    tiny = dict(runs=1, trials=1, step_cap=5, map="maze9", agents="0,0:8,8;8,8:0,0")
    share = dict(case=6, groups="all", **tiny)
    tabular = [
        TrainConfig(**share),
        TrainConfig(learner="q", **tiny),
        TrainConfig(learner="q", alpha_schedule="visits", **tiny),
        TrainConfig(learner="dyna", **tiny),
        TrainConfig(model="dense", **share),
        TrainConfig(backup="expected", **share),
        TrainConfig(alpha_schedule="visits", **share),
        TrainConfig(backup="expected", alpha_schedule="visits", **share),
        TrainConfig(share_every=10, **share),
        TrainConfig(learner="expected-sarsa", groups="all", **tiny),
        TrainConfig(
            learner="expected-sarsa", groups="all", alpha_schedule="visits", share_every=7, **tiny
        ),
        TrainConfig(learner="dyna-plus", **tiny),
        TrainConfig(learner="prioritized", groups="all", **tiny),
        TrainConfig(learner="prioritized", backup="expected", groups="all", **tiny),
        TrainConfig(kappa=0.5, **share),
        TrainConfig(kappa=0.5, share_every=7, **share),
    ]
    cfgs = [cfg.resolved() for cfg in tabular] + [dqn_config(**share), dqn_config(p=1.0, **share)]
    for cfg in cfgs:
        FusedEngine(Batch([cfg]), threads=1).ticks(SYNC_EVERY)
    # A rank of a distributed run (its replica's tables and its exchange), in one process.
    rank = Batch([TrainConfig(**share).resolved()])
    rank.exchange = rank.learner.exchange = Loopback(rank.n_rows)
    FusedEngine(rank, threads=1).ticks(SYNC_EVERY)
    return time.perf_counter() - t0
