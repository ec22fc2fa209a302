"""The fused engine's rows of benchmarks/bench.py for this tree against another checkout (a
baseline, such as the main branch before a change), measured in one run.

    python benchmarks/fused_compare.py --baseline /path/to/checkout [--quick] [--rounds 3]

Each row (case, R, one thread, the torch window left out) runs `bench.py --one` of each tree
in a fresh process of its own, the two trees one after the other, in an order that swaps
every round, for --rounds rounds. A row's ratio is the baseline's ns per update over this
tree's (above 1: this tree is faster), the median over the rounds, so a change in the
machine's load during the run hits both trees alike. Prints one line per row and the load
average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, HERE)
sys.path.insert(0, ROOT)

from bench import plan  # noqa: E402


def ns_per_update(root: str, spec: dict) -> float:
    """One fused row of `root`'s bench.py in a fresh process: ns per update at one thread."""
    env = dict(os.environ, PYTHONPATH=root)
    script = os.path.join(root, "benchmarks", "bench.py")
    proc = subprocess.run(
        [sys.executable, script, "--one", json.dumps(spec)],
        capture_output=True,
        text=True,
        env=env,
        cwd=root,
        check=False,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"{root}: {spec}: failed\n{proc.stderr[-3000:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    return out["by_threads"]["1"]["ns_per_update"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", required=True, help="the other checkout's root folder")
    ap.add_argument("--quick", action="store_true", help="bench.py --quick's rows")
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    rows = [
        dict(spec, threads=[1], torch=False)
        for spec in plan(args.quick)["fused"]
        if spec["threads"] == [1]
    ]
    print(f"load average before: {os.getloadavg()[0]:.2f}", flush=True)
    print("| case | R | baseline ns/update | this tree ns/update | baseline / this |")
    print("|---|---|---|---|---|")
    for spec in rows:
        ratios, base_ns, new_ns = [], [], []
        for r in range(args.rounds):
            order = (args.baseline, ROOT) if r % 2 == 0 else (ROOT, args.baseline)
            got = {root: ns_per_update(root, spec) for root in order}
            base_ns.append(got[args.baseline])
            new_ns.append(got[ROOT])
            ratios.append(got[args.baseline] / got[ROOT])
        print(
            f"| {spec['case']} | {spec['runs']} | {statistics.median(base_ns):.1f} | "
            f"{statistics.median(new_ns):.1f} | {statistics.median(ratios):.3f} |",
            flush=True,
        )
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
