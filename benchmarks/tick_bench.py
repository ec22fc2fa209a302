"""Tick-time benchmark and bitwise regression check of the tabular trainer.

    python benchmarks/tick_bench.py record   # run the small configs to completion, save refs
    python benchmarks/tick_bench.py check    # rerun them, compare bitwise against the refs
    python benchmarks/tick_bench.py time     # us/tick of the benchmark configs
    python benchmarks/tick_bench.py all      # check, then time

The references (batch.metrics, batch.q and the model's counts per config) live in
--ref (default /tmp/ref_outputs.pt). Timings: `--ticks` timed ticks after `--warmup` ticks,
best of `--repeat`, on the threads torch picks (set OMP_NUM_THREADS / --threads to pin).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

# --root DIR imports the trainer from another checkout (e.g. a copy of the old code), so a
# baseline can be timed in the same conditions as the new code.
_ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
if "--root" in sys.argv:
    _ROOT = sys.argv[sys.argv.index("--root") + 1]
sys.path.insert(0, _ROOT)

import torch  # noqa: E402

from trainers.config import ResolvedConfig, TrainConfig  # noqa: E402

try:  # an older checkout (--root) has the engine in trainers/tabular.py
    from trainers.tabular import TabularBatch as Batch  # noqa: E402
except ImportError:
    from trainers.engine import Batch  # noqa: E402

MAZE_AGENTS = "0,0:8,8;8,8:0,0;0,8:8,0;8,0:0,8"


def ref_configs() -> dict[str, tuple[list[ResolvedConfig], int | None]]:
    """Small batches for the bitwise check: (configs of one batch, ticks or None = to the end).

    Short step caps keep every batch to a few thousand ticks; the maze9 ones reach goals.
    """
    small = dict(runs=2, trials=3, step_cap=100, seed=1)
    maze = dict(map="maze9", agents=MAZE_AGENTS, runs=2, trials=3, step_cap=300, seed=4)
    out = {f"case{c}": ([TrainConfig(case=c, **small).resolved()], None) for c in (1, 2, 3, 6, 7)}
    out["case3_trial"] = ([TrainConfig(case=3, mode="trial", **small).resolved()], None)
    out["case6_dense"] = (
        [TrainConfig(case=6, model="dense", runs=1, trials=2, step_cap=100, seed=2).resolved()],
        None,
    )
    out["maze_kshare"] = ([TrainConfig(learner="kshare", groups="all", **maze).resolved()], None)
    out["maze_trial"] = (
        [TrainConfig(learner="kshare", groups="1,2;3,4", mode="trial", **maze).resolved()],
        None,
    )
    out["maze_q"] = ([TrainConfig(learner="q", **maze).resolved()], None)
    out["maze_dyna"] = ([TrainConfig(learner="dyna", **maze).resolved()], None)
    # A mixed batch: Q-learning, kshare step and trial mode, different budgets, in one batch.
    out["mixed"] = (
        [
            TrainConfig(case=1, runs=1, trials=4, step_cap=80, seed=3).resolved(),
            TrainConfig(case=4, runs=2, trials=2, step_cap=80, seed=3).resolved(),
            TrainConfig(case=6, mode="trial", runs=1, trials=3, step_cap=80, seed=3).resolved(),
        ],
        None,
    )
    out["big_300"] = (bench_configs()["big_mixed"], 300)
    return out


def _parts(batch):
    """(q, shared model or None, Dyna-Q model or None, trials done) of a batch: the engine's
    learner, or the attributes of the older TabularBatch (`--root` baselines)."""
    learner = getattr(batch, "learner", None)
    if learner is None:
        return batch.q, batch.model, batch.dyna_model, batch.trials_done
    model = getattr(learner, "model", None)
    dyna = model if hasattr(model, "draw_flat") else None
    return learner.q, None if dyna is not None else model, dyna, batch.state["trials_done"]


def _export(model) -> dict:
    return model.export() if hasattr(model, "export") else model.state_dict()


def outputs(batch: Batch) -> dict[str, torch.Tensor]:
    # Dummy entries (the metrics column max_trials, the models' last rows) take the writes
    # of rows that did not act; they are never read, so they are not compared.
    q, model, dyna, trials_done = _parts(batch)
    out = {
        "metrics": batch.metrics[:, :-1].clone(),
        "q": q.clone(),
        "trials_done": trials_done.clone(),
        "n_real": batch.n_real.clone(),
        "n_imag": batch.n_imag.clone(),
        "visits": batch.visits[:-1].clone(),
    }  # not the dummy
    if model is not None:
        if model.n_pairs * model.n_states < 10**8:  # the dense view fits
            out["counts"] = model.counts().clone()
        for k, v in _export(model).items():
            out["model_" + k] = v.clone()
        out["common"] = model.common[:-1].clone()
        out["task"] = model.task[:-1].clone()
    if dyna is not None:
        for k, v in _export(dyna).items():
            out["dyna_" + k] = v.clone()
    return out


def run_refs(names=None) -> dict[str, dict[str, torch.Tensor]]:
    res = {}
    for name, (cfgs, ticks) in ref_configs().items():
        if names and name not in names:
            continue
        t0 = time.perf_counter()
        batch = Batch(cfgs)
        if ticks is None:
            batch.run()
        else:
            for _ in range(ticks):
                batch.step()
        res[name] = outputs(batch)
        print(f"  {name}: {batch.tick} ticks, {time.perf_counter() - t0:.1f} s", flush=True)
    return res


def check(ref_path: str, names=None) -> bool:
    ref = torch.load(ref_path)
    new = run_refs(names)
    ok = True
    for name, outs in new.items():
        for k, v in ref[name].items():
            w = outs.get(k)
            same = w is not None and w.dtype == v.dtype and w.shape == v.shape and torch.equal(w, v)
            if not same:
                ok = False
                print(f"  MISMATCH {name}.{k}")
    print("bitwise equal: " + ("YES" if ok else "NO"))
    return ok


def bench_configs() -> dict[str, list[ResolvedConfig]]:
    big = [
        TrainConfig(case=c, runs=32, trials=500).resolved() for c in (1, 3, 4, 5, 6, 7, 8, 9)
    ] + [TrainConfig(case=c, mode="trial", runs=32, trials=500).resolved() for c in (3, 6)]
    return {
        "case3_r2": [TrainConfig(case=3, runs=2, trials=500).resolved()],
        "case1_r2": [TrainConfig(case=1, runs=2, trials=500).resolved()],
        "case2_r32": [TrainConfig(case=2, runs=32, trials=500).resolved()],
        "big_mixed": big,
    }


def time_config(cfgs, ticks: int, warmup: int, repeat: int, **kw) -> tuple[float, int, float]:
    t0 = time.perf_counter()
    batch = Batch(cfgs, **kw)
    for _ in range(warmup):
        batch.step()
    setup = time.perf_counter() - t0
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(ticks):
            batch.step()
        int(batch.n_real)  # sync (matters on CUDA)
        best = min(best, (time.perf_counter() - t0) / ticks * 1e6)
    return best, batch.n_rows, setup


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("what", choices=["record", "check", "time", "all"])
    ap.add_argument("--ref", default="/tmp/ref_outputs.pt")
    ap.add_argument("--only", nargs="*", help="names of configs to check/time")
    ap.add_argument("--ticks", type=int, default=2000)
    ap.add_argument("--warmup", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    ap.add_argument("--root", default=None, help="import trainers/ and kshare_torch/ from here")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    import trainers.engine

    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"code {os.path.dirname(trainers.engine.__file__)}"
    )
    if args.what == "record":
        torch.save(run_refs(args.only), args.ref)
        print(f"saved {args.ref}")
    if args.what in ("check", "all"):
        if not check(args.ref, args.only):
            sys.exit(1)
    if args.what in ("time", "all"):
        for name, cfgs in bench_configs().items():
            if args.only and name not in args.only:
                continue
            us, n, setup = time_config(cfgs, args.ticks, args.warmup, args.repeat)
            print(
                f"  {name:10s} rows={n:5d}  {us:8.1f} us/tick  (setup+warmup {setup:.1f} s)",
                flush=True,
            )


if __name__ == "__main__":
    main()
