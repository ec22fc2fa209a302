"""The DQN tick of the first DQN trainer against today's paths, in the same process.

Paths: "today" (the first DQN trainer, the baseline below, with its settings), "new" (the
torch engine now, today's defaults), the fused engine with the first trainer's settings
(--dqn.optimizer adam --dqn.target soft --dqn.n-step 1) and "fused" (today's defaults: the
kernel ticks, the gradient steps run in torch).

    python benchmarks/dqn_bench.py                      # case 6, 4 runs (the case-6 DQN run)
    python benchmarks/dqn_bench.py --runs 1 --compile   # also time the compiled loss
    python benchmarks/dqn_bench.py --tail --runs 2 --trials 6 --step-cap 150
        # whole runs: finished agents dropped (compaction) against every network to the end
    python benchmarks/dqn_bench.py --update-variants --warmup 2000
        # the gradient step of adam / lazy-adam x soft / hard target, and the tick of
        # the defaults against lazy-adam (--dqn.optimizer lazy-adam)
    python benchmarks/dqn_bench.py --hand-step --warmup 1000 --ticks 400 --rounds 5
        # the fused engine's tick and update with the step by hand (hand_step.py) against
        # autograd's step, each option of the step's rewrite on its own

The baseline is the first DQN trainer's code (`--baseline-rev`, default abdd9f9):
kshare_torch/dqn.py and trainers/dqn.py are read from that commit with `git show` and loaded
as modules of their own, so every path runs side by side on one config. The batches start
from the same config and walk nearly the same trajectory (the fused engine's exactly the
torch engine's; today's acts on Q-values rounded in another order, so it drifts apart):
after `--warmup` ticks each, they are timed in alternating blocks of `--ticks`
ticks; the ratios of the medians (and of the minima, steadier on a loaded machine) are
printed, with the update alone (one gradient step on one sampled minibatch, the same for
both) and the new update's time by part (loss, backward, optimiser, target update).
One CPU thread (as `train_dqn` uses); prints `uptime` so a loaded machine shows.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import os
import statistics
import subprocess
import sys
import time
import types

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)

import torch  # noqa: E402

from trainers.config import dqn_config  # noqa: E402
from trainers.engine import Batch  # noqa: E402
from trainers.fused import FusedEngine  # noqa: E402

BASELINE_REV = "abdd9f9"
"""The last commit of the first DQN trainer (before the lean gradient step and the fused engine's
DQN path)."""


def load_baseline(rev: str) -> types.ModuleType:
    """trainers/dqn.py of `rev`, importing kshare_torch/dqn.py of `rev` (both from git)."""

    def source(path: str) -> str:
        return subprocess.run(
            ["git", "-C", ROOT, "show", f"{rev}:{path}"],
            check=True,
            capture_output=True,
            text=True,
        ).stdout

    def module(name: str, text: str) -> types.ModuleType:
        spec = importlib.util.spec_from_loader(name, loader=None)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        exec(compile(text, f"<{rev}:{name}>", "exec"), mod.__dict__)
        return mod

    module("_baseline_kshare_dqn", source("kshare_torch/dqn.py"))
    trainer = (
        source("trainers/dqn.py")
        .replace("from kshare_torch.dqn import", "from _baseline_kshare_dqn import")
        .replace("from trainers.tabular import", "from trainers.engine import")
        # the modules it imports, where they live today
        .replace("from kshare_torch.learners import", "from kshare_torch.learners.base import")
        .replace("from kshare_torch.models import", "from kshare_torch.model.counts import")
    )
    return module("_baseline_trainers_dqn", trainer)


def DQNBatch(cfg) -> Batch:
    return Batch([cfg])


def _states(b) -> torch.Tensor:
    """The agents' states of the baseline DQNBatch or of the engine's batch."""
    return b.state["s"] if isinstance(b, Batch) else b.s


def _net_learner(b):
    """The DQNLearner (networks, loss, optimiser) of either batch."""
    return b.learner.dqn if isinstance(b, Batch) else b.learner


def timed(fn, n: int) -> float:
    """ms per call of fn over n calls."""
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e3


def update_parts(learner, sample, rounds: int, sync, calls: int = 50) -> dict[str, list]:
    """Where an update's time goes (ms per call, one entry per round): the loss, its
    backward, the optimiser step, the target update."""
    parts = {"loss (forward)": [], "backward": [], "optimiser step": [], "target update": []}
    for _ in range(rounds):
        acc = dict.fromkeys(parts, 0.0)
        for _ in range(calls):
            t = time.perf_counter()
            loss = learner._loss_fn(*sample[:6], learner.target_params())
            sync()
            t1 = time.perf_counter()
            learner.optim.zero_grad(set_to_none=True)
            loss.backward()
            sync()
            t2 = time.perf_counter()
            learner.optim.step()
            sync()
            t3 = time.perf_counter()
            learner.update_target()
            sync()
            t4 = time.perf_counter()
            for k, d in zip(parts, (t1 - t, t2 - t1, t3 - t2, t4 - t3), strict=True):
                acc[k] += d / calls * 1e3
        for k in parts:
            parts[k].append(acc[k])
    return parts


UPDATE_VARIANTS = {
    "adam, soft target (the first trainer's)": dict(optimizer="adam", target="soft"),
    "lazy-adam, soft target": dict(optimizer="lazy-adam", target="soft"),
    "adam, hard target": dict(optimizer="adam", target="hard"),
    "lazy-adam, hard target (the default)": dict(optimizer="lazy-adam", target="hard"),
    "adam, soft target by SoftUpdate.step": dict(optimizer="adam", target="soft"),
    "lazy-adam by torch.optim.SparseAdam, soft target": dict(optimizer="lazy-adam", target="soft"),
}
"""--update-variants: the DQNSettings of each variant (the rest: the defaults). The last two
are references: adam with a soft target moved by TorchRL's `SoftUpdate.step` (as before
`DQNLearner.update_target`'s one `_foreach_lerp_`; the same values), and lazy-adam with w0
stepped by `torch.optim.SparseAdam` instead of `RowSparseAdam` (the same values)."""


def time_updates(batches: dict, sample, rounds: int, sync) -> dict[str, list[float]]:
    """Seconds per update (50 calls, `rounds` alternating rounds) of each batch's learner on
    the one minibatch `sample`."""
    updates = {name: [] for name in batches}
    for _ in range(rounds):
        for name, b in batches.items():

            def upd(b=b):
                _net_learner(b).update(*sample[:6])
                sync()

            updates[name].append(timed(upd, 50))
    return updates


def update_variants(args, sync) -> None:
    """The gradient step (`DQNLearner.update` on one sampled minibatch, the same for every
    variant) of each of UPDATE_VARIANTS, alternating, as ms and as ratios to the default;
    each variant's update by part; then the tick (Batch.step, `--ticks` per block, after
    `--warmup` ticks) of the defaults against lazy-adam, alternating. One process."""

    def config(**net):
        return dqn_config(case=args.case, runs=args.runs, trials=args.trials,
                          device=args.device, **net)  # fmt: skip

    batches = {name: DQNBatch(config(**net)) for name, net in UPDATE_VARIANTS.items()}
    first = next(iter(batches.values()))
    cfg = first.cfg
    torchrl = _net_learner(batches["adam, soft target by SoftUpdate.step"])
    torchrl.update_target = torchrl.updater.step
    sparse = _net_learner(batches["lazy-adam by torch.optim.SparseAdam, soft target"]).optim
    sparse.sparse = torch.optim.SparseAdam(sparse.sparse.param_groups[0]["params"], lr=cfg.dqn.lr)
    sparse._optims[0] = sparse.sparse
    print(
        f"case {args.case}, {args.runs} runs: {first.n_rows} networks, {first.n_states} "
        f"states, hidden {cfg.dqn.hidden}, batch {cfg.dqn.batch_size}, train_every "
        f"{cfg.dqn.train_every}, tau {cfg.dqn.tau}, target_interval {cfg.dqn.target_interval}"
        f"; torch {torch.__version__}, {args.device}, 1 thread"
    )
    ticked = list(batches)[:2]  # adam and lazy-adam (soft target)
    t0 = time.perf_counter()
    for name in ticked:
        for _ in range(args.warmup):
            batches[name].step()
        sync()
        print(f"warm-up {name}: {args.warmup} ticks, {time.perf_counter() - t0:.1f} s")
        t0 = time.perf_counter()

    def tick_block(b):
        def run():
            for _ in range(args.ticks):
                b.step()
            sync()

        return run

    ticks = {name: [] for name in ticked}
    for _ in range(args.rounds):
        for name in ticked:
            ticks[name].append(timed(tick_block(batches[name]), 1) / args.ticks)

    # One minibatch of the warmed-up default batch, for every variant's update.
    sample = first.learner.sample_batch()
    for b in batches.values():  # each optimiser's state made (the first step's cost)
        _net_learner(b).update(*sample[:6])
    updates = time_updates(batches, sample, args.rounds, sync)
    parts = {
        name: update_parts(_net_learner(b), sample, args.rounds, sync)
        for name, b in batches.items()
    }

    def stat(xs):
        return statistics.median(xs), min(xs)

    print(f"\nuptime: {subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}")
    base, base_min = stat(updates[ticked[0]])
    print(f"\nthe gradient step (ms, median (min) of {args.rounds} x 50 calls):")
    print("| variant | ms/update | ratio to adam + soft | loss | backward | optimiser | target |")
    print("|---|---|---|---|---|---|---|")
    for name in batches:
        up, up_min = stat(updates[name])
        cells = " | ".join(f"{stat(xs)[0]:.3f}" for xs in parts[name].values())
        print(
            f"| {name} | {up:.3f} ({up_min:.3f}) | {up / base:.2f}x ({up_min / base_min:.2f}x) "
            f"| {cells} |"
        )
    base, base_min = stat(ticks[ticked[0]])
    print(
        f"\nthe tick (ms, median (min) of {args.rounds} blocks of {args.ticks} ticks after "
        f"{args.warmup}; a gradient step every {cfg.dqn.train_every} ticks):"
    )
    print("| variant | ms/tick | ratio to adam + soft |")
    print("|---|---|---|")
    for name in ticked:
        tk, tk_min = stat(ticks[name])
        print(f"| {name} | {tk:.3f} ({tk_min:.3f}) | {tk / base:.2f}x ({tk_min / base_min:.2f}x) |")
    print(f"uptime: {subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}")


def hand_step_paths(args, sync) -> None:
    """The fused engine with today's defaults, its gradient step by hand (`HandStep`, the
    default) against autograd's (`DQNLearner.hand = None`), in one process: the tick in
    alternating blocks of `--ticks` after `--warmup` ticks (the two in the same state after
    every block, checked), then the update alone on one sampled minibatch, alternating, with
    the options on their way to the hand step: autograd's step with the target looked up
    once and the hard target's count without its pass (the learner's now), and the hand step
    with the first-layer / lazy-Adam part alone (the rest still measured with it)."""
    cfg = dqn_config(case=args.case, runs=args.runs, trials=args.trials, device=args.device)
    batches = {"hand step (default)": DQNBatch(cfg), "autograd step": DQNBatch(cfg)}
    batches["autograd step"].learner.dqn.hand = None
    engines = {name: FusedEngine(b, threads=1) for name, b in batches.items()}
    first = batches["hand step (default)"]
    print(
        f"case {args.case}, {args.runs} runs: {first.n_rows} networks, {first.n_states} states,"
        f" hidden {cfg.dqn.hidden}, batch {cfg.dqn.batch_size}, train_every "
        f"{cfg.dqn.train_every}; torch {torch.__version__}, {args.device}, 1 thread"
    )
    print(f"uptime: {subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}")
    for name, e in engines.items():
        t0 = time.perf_counter()
        e.ticks(args.warmup)
        print(f"warm-up {name}: {args.warmup} ticks, {time.perf_counter() - t0:.1f} s")
    ticks = {name: [] for name in engines}
    same = True
    for _ in range(args.rounds):
        for name, e in engines.items():
            ticks[name].append(timed(lambda e=e: e.ticks(args.ticks), 1) / args.ticks)
        a, b = (x.learner for x in batches.values())
        same &= all(
            torch.equal(p, q)
            for p, q in zip(a.dqn.net.parameters(), b.dqn.net.parameters(), strict=True)
        ) and torch.equal(
            _states(batches["hand step (default)"]), _states(batches["autograd step"])
        )

    # The update alone, on one minibatch of the hand batch (the learners are in one state).
    learner = first.learner
    sample = learner.sample_batch()
    args6 = (*sample[:6], sample[7])
    hand, auto = learner.dqn, batches["autograd step"].learner.dqn
    variants = {
        "hand step (default)": lambda: hand.update(*args6),
        "autograd step": lambda: auto.update(*args6),
    }
    updates = {name: [] for name in variants}
    for _ in range(args.rounds):
        for name, fn in variants.items():
            updates[name].append(timed(fn, 50))
    # The hand step by part: its compiled calls, torch's sqrt and sums, fused Adam.
    parts = hand_parts(hand, args6, args.rounds)

    def stat(xs):
        return statistics.median(xs), min(xs)

    print(f"\nuptime: {subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}")
    print(f"the two in the same state after every block: {same}")

    def ratio_table(title, unit, times):
        base, base_min = stat(times["autograd step"])
        print(f"\n{title}:")
        print(f"| path | ms/{unit} | ratio to autograd |")
        print("|---|---|---|")
        for name, xs in times.items():
            m, lo = stat(xs)
            print(f"| {name} | {m:.3f} ({lo:.3f}) | {base / m:.2f}x ({base_min / lo:.2f}x) |")

    ratio_table(
        f"the tick (ms, median (min) of {args.rounds} blocks of {args.ticks} ticks)", "tick", ticks
    )
    ratio_table(f"the update (ms, median (min) of {args.rounds} x 50 calls)", "update", updates)
    print("\nthe hand step by part (ms, median of rounds):")
    for k, xs in parts.items():
        print(f"- {k}: {statistics.median(xs):.3f}")
    print(f"uptime: {subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}")


def hand_parts(dqn, sample, rounds: int, calls: int = 50) -> dict[str, list]:
    """The hand step's time by part (ms per step): `DQNLearner.update` with its compiled
    calls timed (each round: `calls` steps on `sample`)."""
    from kshare_torch.nets import hand_step as hs

    parts = {"compiled step (forward, backward, lazy Adam's moments)": [],
             "the rows' move (move_rows)": [],
             "the rest (torch sqrt and bias sums, fused Adam, target, Python)": []}  # fmt: skip
    real = (hs.hand_step, hs.move_rows)
    acc = {}

    def wrap(fn, key):
        def run(*a, **k):
            t = time.perf_counter()
            out = fn(*a, **k)
            acc[key] = acc.get(key, 0.0) + time.perf_counter() - t
            return out

        return run

    for _ in range(rounds):
        acc.clear()
        hs.hand_step = wrap(real[0], 0)
        hs.move_rows = wrap(real[1], 1)
        t0 = time.perf_counter()
        try:
            for _ in range(calls):
                dqn.update(*sample)
        finally:
            hs.hand_step, hs.move_rows = real[0], real[1]
        total = (time.perf_counter() - t0) / calls * 1e3
        step = acc.get(0, 0.0) / calls * 1e3
        move = acc.get(1, 0.0) / calls * 1e3
        parts["compiled step (forward, backward, lazy Adam's moments)"].append(step)
        parts["the rows' move (move_rows)"].append(move)
        parts["the rest (torch sqrt and bias sums, fused Adam, target, Python)"].append(
            total - step - move
        )
    return parts


def tail(cfg, rounds: int) -> None:
    """The straggler tail: whole runs of `cfg` with finished agents dropped (the engine's
    compaction and the plug-in's `keep_layout`) against every network trained to the end
    (no compaction, nothing dropped), alternating; the results must be equal."""

    def whole(drop: bool):
        b = DQNBatch(cfg)
        if not drop:
            b.learner._drop = lambda rows: None
        t0 = time.perf_counter()
        b.run(compact=drop)
        return time.perf_counter() - t0, b

    times = {"every network to the end": [], "finished ones dropped": []}
    for _ in range(rounds):
        for name, drop in zip(times, (False, True), strict=True):
            dt, b = whole(drop)
            times[name].append(dt)
            res = b.member_results(b.members[0])
            if drop:
                dropped = res
            else:
                kept = res
    same = all(torch.equal(kept[0][k], dropped[0][k]) for k in kept[0]) and all(
        torch.equal(kept[1][k], dropped[1][k]) for k in ("q", "visits")
    )
    base = statistics.median(times["every network to the end"])
    print(
        f"\nstraggler tail: case {cfg.case}, {cfg.runs} runs x {cfg.trials} trials, step cap "
        f"{cfg.step_cap}, hidden {cfg.dqn.hidden}; {b.tick} ticks, {b.n_rows} networks, "
        f"{b.learner.held.shape[0]} held at the end"
    )
    print(f"uptime: {subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}")
    print(f"same trials and final q: {same}")
    for name, xs in times.items():
        m = statistics.median(xs)
        print(f"- {name}: {m:.1f} s (min {min(xs):.1f}), {base / m:.2f}x")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", type=int, default=6)
    ap.add_argument("--runs", type=int, default=4)
    ap.add_argument("--trials", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=400, help="ticks before timing")
    ap.add_argument("--ticks", type=int, default=200, help="ticks per timed block")
    ap.add_argument("--rounds", type=int, default=5, help="alternating blocks per path")
    ap.add_argument("--baseline-rev", default=BASELINE_REV)
    ap.add_argument("--compile", action="store_true", help="also time the compiled loss")
    ap.add_argument("--device", default="cpu")
    ap.add_argument(
        "--tail",
        action="store_true",
        help="time whole runs with and without dropping finished agents",
    )
    ap.add_argument(
        "--update-variants",
        action="store_true",
        help="time the gradient step of adam / lazy-adam x soft / hard target, and the tick "
        "of the defaults against lazy-adam",
    )
    ap.add_argument("--step-cap", type=int, default=None)
    ap.add_argument("--hidden", type=int, nargs="*", default=None)
    ap.add_argument(
        "--hand-step",
        action="store_true",
        help="the fused engine's tick and update, the step by hand against autograd's",
    )
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    sync = torch.cuda.synchronize if args.device.startswith("cuda") else (lambda: None)
    if args.hand_step:
        hand_step_paths(args, sync)
        return
    if args.update_variants:
        update_variants(args, sync)
        return
    if args.tail:
        extra = {} if args.step_cap is None else {"step_cap": args.step_cap}
        if args.hidden is not None:
            extra["hidden"] = tuple(args.hidden)
        cfg = dqn_config(case=args.case, runs=args.runs, trials=args.trials, device=args.device,
                         **extra)  # fmt: skip
        tail(cfg, args.rounds)
        return
    cfg = dqn_config(case=args.case, runs=args.runs, trials=args.trials, device=args.device)
    compiled = dataclasses.replace(cfg.dqn, compile=True)
    old_mod = load_baseline(args.baseline_rev)

    # The first trainer's settings (Adam, soft target, TD(0)): its code knows no others.
    before = dataclasses.replace(cfg.dqn, optimizer="adam", target="soft", n_step=1)
    cfg_before = dataclasses.replace(cfg, dqn=before)
    batches = {"today": old_mod.DQNBatch(cfg_before), "new": DQNBatch(cfg)}
    if args.compile:  # --dqn.compile: the same trajectory here, the last bits may differ
        batches["new+compile"] = DQNBatch(dataclasses.replace(cfg, dqn=compiled))
    # The fused engine with the first trainer's settings (Adam, soft target, TD(0)), and
    # on the same config as "new" (the same trajectory, byte for byte).
    batches["fused, adam + soft + TD(0)"] = DQNBatch(cfg_before)
    batches["fused"] = DQNBatch(cfg)
    fused = {name: FusedEngine(b) for name, b in batches.items() if name.startswith("fused")}

    def advance(name: str, n: int) -> None:
        """n ticks of path `name` (its engine)."""
        if name in fused:
            fused[name].ticks(n)
        else:
            for _ in range(n):
                batches[name].step()

    print(
        f"case {args.case}, {args.runs} runs: {batches['new'].n_rows} networks, "
        f"{batches['new'].n_states} states, hidden {cfg.dqn.hidden}, batch {cfg.dqn.batch_size}, "
        f"train_every {cfg.dqn.train_every}; torch {torch.__version__}, {args.device}, 1 thread"
    )
    t0 = time.perf_counter()
    for name in batches:
        advance(name, args.warmup)
        print(f"warm-up {name}: {time.perf_counter() - t0:.1f} s")
        t0 = time.perf_counter()

    def tick_block(name):
        def run():
            advance(name, args.ticks)
            sync()

        return run

    ticks = {name: [] for name in batches}
    for _ in range(args.rounds):
        for name in batches:
            ticks[name].append(timed(tick_block(name), 1) / args.ticks)
    same = torch.equal(_states(batches["new"]), _states(batches["fused"])) and torch.equal(
        batches["new"].learner.dqn.net.w0, batches["fused"].learner.dqn.net.w0
    )

    # The update alone, on one sampled minibatch (the same for every path).
    sample = batches["new"].learner.sample_batch()
    updates = time_updates(batches, sample, args.rounds, sync)

    # Where the new update's time goes: the loss, its backward, the optimiser, the target.
    parts = update_parts(_net_learner(batches["new"]), sample, args.rounds, sync)

    def stat(xs):
        return statistics.median(xs), min(xs)

    base_tick, base_tick_min = stat(ticks["today"])
    base_upd, base_upd_min = stat(updates["today"])
    print(f"\nuptime: {subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}")
    print(f"the torch and the fused engine in the same state after every block: {same}")
    print(
        "(today's path acts on Q-values summed in a matmul's order, the new ones in a fixed "
        "order, and today's defaults train differently: their trajectories differ)"
    )
    print(
        "| path | ms/tick median (min) | tick ratio median (min) | ms/update median (min) "
        "| update ratio median (min) |"
    )
    print("|---|---|---|---|---|")
    for name in batches:
        tk, tk_min = stat(ticks[name])
        up, up_min = stat(updates[name])
        print(
            f"| {name} | {tk:.3f} ({tk_min:.3f}) | {base_tick / tk:.2f}x "
            f"({base_tick_min / tk_min:.2f}x) | {up:.3f} ({up_min:.3f}) | "
            f"{base_upd / up:.2f}x ({base_upd_min / up_min:.2f}x) |"
        )
    print(f"\nthe new update, by part (ms, median (min) of {args.rounds} x 50):")
    for k, xs in parts.items():
        m, lo = stat(xs)
        print(f"- {k}: {m:.3f} ({lo:.3f})")
    print(f"a gradient step every {cfg.dqn.train_every} ticks")


if __name__ == "__main__":
    main()
