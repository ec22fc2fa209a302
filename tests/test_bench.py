"""The benchmark's baselines do the same work as the library.

1. Baseline A (benchmarks/plain_loop.py, its own numpy random streams) learns like the
   library: per-run mean gain and mean steps per trial agree within 4 standard errors of the
   difference (16 / 12 runs, fixed seeds), for Q-learning and the proposed method.
2. Baseline B (bench.EnvBatch, the real step through PuddleWorldEnv.step) gives bitwise the
   trainer's results.
3. bench.py's measurement and report functions run on a tiny plan, the fused engine's rows
   included (no wall-time assertions: the box is shared).
"""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "benchmarks"))

import bench  # noqa: E402
from plain_loop import PlainLoop  # noqa: E402

from envs import World  # noqa: E402
from envs.maps import parse_map  # noqa: E402
from trainers.config import TrainConfig  # noqa: E402
from trainers.engine import Batch  # noqa: E402
from trainers.fused import FusedEngine  # noqa: E402

SMALL7 = ".......\n.......\n..~~~..\n..~~~..\n..~~~..\n.......\n.......\n"
"""A 7 x 7 world with a 3 x 3 puddle in the middle; agents go corner to corner across it."""


def _per_run(values: np.ndarray, runs: int) -> np.ndarray:
    return values.reshape(runs, -1).mean(1)


def _agree(lib: np.ndarray, plain: np.ndarray, what: str, k: float = 4.0) -> None:
    se = np.sqrt(lib.var(ddof=1) / len(lib) + plain.var(ddof=1) / len(plain))
    diff = lib.mean() - plain.mean()
    assert abs(diff) <= k * se, (
        f"{what}: library {lib.mean():.3f} vs plain loop "
        f"{plain.mean():.3f}, difference {diff:.3f} > {k} x {se:.3f}"
    )


@pytest.mark.parametrize("learner,p,trials,runs", [("q", 1 / 11, 30, 16), ("kshare", 0.25, 20, 12)])
def test_plain_loop_learns_like_the_library(learner, p, trials, runs):
    world = World.from_cells(parse_map(SMALL7), name="small7")
    cfg = TrainConfig(
        learner=learner,
        agents="0,0:6,6;6,6:0,0",
        groups="all",
        runs=runs,
        trials=trials,
        step_cap=300,
        p=p,
        seed=3,
    ).resolved()
    batch = Batch([cfg], world=world)
    FusedEngine(batch).run()  # the library's results, bit for bit those of the torch engine
    m = batch.metrics[:, :trials].numpy()
    loop = PlainLoop(
        world,
        cfg.agent_specs(),
        cfg.group_index(),
        learner,
        runs=runs,
        trials=trials,
        seed=3,
        p=p,
        step_cap=300,
    )
    loop.run()
    assert loop.done()
    _agree(_per_run(m[..., 1] / m[..., 0], runs), _per_run(loop.gains(), runs), "mean gain")
    _agree(
        _per_run(m[..., 0], runs), _per_run(loop.steps_per_trial(), runs), "mean steps per trial"
    )
    if learner == "kshare":
        # The same imaginary work per real step (rollouts end at the same places).
        lib_ratio = int(batch.n_imag) / int(batch.n_real)
        plain_ratio = loop.n_imag / loop.n_real
        assert abs(lib_ratio - plain_ratio) <= 0.15 * lib_ratio, (lib_ratio, plain_ratio)


@pytest.mark.parametrize("case", [1, 6])
def test_envbase_path_is_bitwise_the_kernel_path(case):
    # p = 0.5: two ticks per real step, not eleven (case 6's imaginary steps stay many).
    cfg = TrainConfig(case=case, runs=2, trials=3, step_cap=100, seed=1, p=0.5).resolved()
    kernel, env = Batch([cfg]), bench.EnvBatch([cfg])
    kernel.run(sync_every=64, compact=False)  # the env batch keeps every row too
    env.run(sync_every=64)
    assert kernel.tick == env.tick
    for name in ("metrics", "visits"):
        assert torch.equal(getattr(kernel, name), getattr(env, name)), name
    for name in ("trials_done", "real_steps", "imag_steps"):
        assert torch.equal(kernel.state[name], env.state[name]), name
    assert torch.equal(kernel.learner.q, env.learner.q)
    if case == 6:
        assert torch.equal(kernel.learner.model.count, env.learner.model.count)
        assert torch.equal(kernel.learner.model.common, env.learner.model.common)


def test_bench_functions_run_on_a_tiny_plan():
    world = bench.blob_world(30)
    assert 0.2 <= float(world.is_puddle.float().mean()) < 0.35
    agents = bench.place_agents(world, 8)
    assert len(set(agents)) == 8
    assert bench.groups_text(8, 2) == "1,2,3,4;5,6,7,8"
    tiny = dict(ticks=20, warmup=5, runs=1)
    res = {
        "throughput": [
            bench.run_isolated(dict(impl="library", case=c, **tiny), inline=True) for c in (1, 2, 6)
        ],
        "plain": [
            bench.run_isolated(dict(impl="plain", case=c, **tiny), inline=True) for c in (1, 2, 6)
        ],
        "env": [
            bench.run_isolated(dict(impl=i, case=1, **tiny), inline=True)
            for i in ("library", "env")
        ],
        "world": [bench.run_isolated(dict(impl="library", case=6, size=30, **tiny), inline=True)],
        "target": [
            bench.run_isolated(
                dict(impl="library", case=6, size=30, agents=8, groups=2, **tiny), inline=True
            )
        ],
    }
    for sec in res.values():
        for r in sec:
            assert r["updates"] > 0 and r["ups"] > 0 and r["peak_rss_mib"] > 0
    assert (
        res["plain"][2]["model_bytes_per_agent"] > res["throughput"][2]["model_bytes_per_agent"]
    )  # dense against slots
    text = bench.report(res, quick=True, wall=1.0)
    assert "### Ratios against the targets" in text and "| case 6 at R = 64" in text
    assert len(bench.plan(quick=True)["throughput"]) == 9


def test_fused_rows_are_produced_on_a_tiny_size():
    tiny = dict(impl="fused", ticks=20, warmup=5, runs=1, min_seconds=1e9, max_repeats=2)
    rows = [bench.run_isolated(dict(tiny, case=c), inline=True) for c in (1, 2, 3, 6)]
    for r in rows:
        assert r["repeats"] == 2 and r["updates"] > 0 and r["ups"] > 0 and r["torch_ups"] > 0
        assert r["same_updates"], r  # the engines are bitwise equal: same seed, same updates
        assert r["by_threads"]["1"]["updates"] == r["updates"]
    duo = bench.run_isolated(dict(tiny, case=6, runs=2, threads=[1, 2], torch=False), inline=True)
    assert set(duo["by_threads"]) == {"1", "2"} and "torch_ups" not in duo
    # Same seeds and windows: the thread count changes the speed, never the work.
    assert duo["by_threads"]["1"]["updates"] == duo["by_threads"]["2"]["updates"] > 0
    plain = [
        bench.run_isolated(dict(impl="plain", case=6, ticks=20, warmup=5, runs=1), inline=True)
    ]
    text = "\n".join(
        bench.report_fused(
            {"fused": rows + [duo], "plain": plain}, {6: plain[0]["ups"]}, quick=True
        )
    )
    assert "### Fused engine against the targets\n" in text
    assert "| case 6 at R = 1, fused vs the plain loop |" in text
    assert "| fused 2 threads vs 1 thread, case 6, R = 2 |" in text
    assert "| proposed, no sharing (3) | 1 | 8 | 20 | 2 |" in text
    assert "WARNING" not in text
    quick = bench.plan(quick=True)["fused"]
    assert {(s["case"], s["runs"]) for s in quick if s.get("torch", True)} == {
        (c, R) for c in (1, 2, 3, 6) for R in (1, 64)
    }
    assert {s["runs"] for s in bench.plan(quick=False)["fused"]} == {1, 8, 64, 512}


def test_the_cuda_plan_adds_the_large_batches_and_keeps_the_plain_loop_on_the_cpu():
    cpu, gpu = bench.plan(quick=False), bench.plan(quick=False, device="cuda")
    assert {s["runs"] for s in gpu["throughput"]} - {s["runs"] for s in cpu["throughput"]} == {
        4096,
        32768,
    }
    assert all(s["device"] == "cuda" for specs in gpu.values() for s in specs)
    world, cfg = bench._world_and_cfg(dict(gpu["plain"][0]))
    assert cfg.device == "cpu" and world.device.type == "cpu"
    assert "fused" in cpu and "fused" not in gpu  # the fused engine runs on the CPU only
    assert "Skipped: the fused engine runs on the CPU only" in "\n".join(
        bench.report_fused({}, {}, quick=False, device="cuda")
    )


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_a_benchmark_configuration_runs_on_cuda():
    r = bench.run_isolated(
        dict(impl="library", case=6, ticks=20, warmup=5, runs=2, device="cuda"), inline=True
    )
    assert r["updates"] > 0 and r["peak_gpu_mib"] > 0
