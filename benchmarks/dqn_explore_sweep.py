"""The sweep behind DQNSettings.explore_trials (docs/dqn.md, "Exploration").

Neural Q-learning without a model (case 1's learner, p = 1: one real step per tick, the
cheapest DQN set-up) on puddle25 with Table 1's eight agents, for several lengths of the
exploration schedule (epsilon from 1 down to 0.1 over each agent's first N real trials).
Printed per N: capped trials (hit the 5000-step cap) after trial N, mean steps of the last
10 trials, mean gain of the last 10 trials, real steps in all, wall seconds.

    python benchmarks/dqn_explore_sweep.py --runs 2 --trials 30 --explore 0 5 10 20
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from trainers.config import dqn_config  # noqa: E402
from trainers.run import train_dqn  # noqa: E402


def sweep_one(explore: int, runs: int, trials: int, seed: int, folder: Path) -> dict:
    cfg = dqn_config(case=1, runs=runs, trials=trials, seed=seed, explore_trials=explore)
    t0 = time.perf_counter()
    out = train_dqn(cfg, folder / f"explore{explore}")
    wall = time.perf_counter() - t0
    df = pd.read_csv(out / "trials.csv")
    after = df[df.trial >= explore]
    last = df[df.trial >= trials - 10]
    return {
        "explore_trials": explore,
        "capped after N": f"{int((after.reached_goal == 0).sum())} / {len(after)}",
        "steps, last 10": round(last.steps.mean(), 1),
        "gain, last 10": round(last.gain.mean(), 3),
        "real steps": int(df.steps.sum()),
        "wall s": round(wall),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--explore", type=int, nargs="+", default=[0, 5, 10, 20])
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rows = []
        for n in args.explore:
            rows.append(sweep_one(n, args.runs, args.trials, args.seed, Path(tmp)))
            print(pd.DataFrame(rows[-1:]).to_string(index=False), flush=True)
    print()
    print(pd.DataFrame(rows).to_string(index=False))


if __name__ == "__main__":
    main()
