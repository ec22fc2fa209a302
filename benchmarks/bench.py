"""The benchmark of the tabular learners: throughput, baselines, memory and scaling of the
torch engine, and the fused CPU engine.

    python benchmarks/bench.py            # the full bench (a few minutes on the 2-core box)
    python benchmarks/bench.py --quick    # fewer R values, world sizes and ticks (~1 min)
    python benchmarks/bench.py --out benchmarks/results.md
    python benchmarks/bench.py --device cuda   # the library on the GPU, plus R = 4096, 32768

Every configuration runs one after another in this process (each is built, timed and
freed); its peak resident memory is the kernel's VmHWM mark, reset before it is built
(/proc/self/clear_refs), so it includes what the process already held (torch, torchrl; the
`rss_before` figure). The 4 GiB target runs in a fresh subprocess (its ru_maxrss), and
`--isolate` does that for every configuration. Every ratio comes from one invocation on the
same machine state. Throughput is learning updates per second, real plus imaginary:
(delta batch.n_real + delta batch.n_imag) / seconds over a fixed number of ticks after a
warm-up; imaginary updates are Dyna-Q's planning updates and the proposed method's imaginary
steps that made an update.

Baselines:
- A, `benchmarks/plain_loop.py`: a plain per-agent NumPy loop (dense model). Its cost per
  update does not depend on R (it loops over every agent), so it is timed at R = 1 (and,
  in the full bench, Q-learning at R = 8 to show it), and the ratios divide by its best
  updates/s for the same learner.
- B, `EnvBatch` below: the library's trainer with its real step driven through
  `PuddleWorldEnv.step` (TorchRL EnvBase) instead of the kernel; bitwise the same results.

The fused engine (`trainers/fused/`, numba, CPU only), section "fused": every
tabular learner at each R, one thread, on the same window of ticks as the torch rows (the
same warm-up, the same ticks). One window of the fused engine takes about a millisecond at
R = 1, so it is repeated on fresh batches (seeds seed, seed + 1, ...) until the fused time
adds up to `min_seconds` (at most `max_repeats` windows), and updates/s is the sum of the
updates over the sum of the seconds; a longer window at small R would time a later stage of
learning than the plain loop's and the torch engine's. The torch engine runs the first
repeat's batch (same seed, same window) right before it, in the same process; the two engines
are bitwise equal, so the report warns if they made different numbers of updates there. The
ratio is per update. The
compile (or the load from numba's cache) happens before any timing. `--device cuda` skips
the section (the fused engine runs on the CPU only).

`--device cuda` runs the library's configurations on the GPU (the plain loop stays NumPy on
the CPU, as a researcher's script would), adds R = 4096 and 32768 to the throughput rows and
reports each configuration's peak GPU memory (torch.cuda.max_memory_allocated).
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import os
import resource
import subprocess
import sys
import time

_ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, _ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from plain_loop import PlainLoop, time_plain  # noqa: E402
from tensordict import TensorDict  # noqa: E402

from envs import PuddleWorldEnv, World, load_map, validate_agents  # noqa: E402
from envs.world import FREE, PUDDLE  # noqa: E402
from trainers.config import ResolvedConfig, TrainConfig  # noqa: E402
from trainers.engine import Batch  # noqa: E402

CASE_NAMES = {
    1: "Q-learning (case 1)",
    2: "Dyna-Q (case 2)",
    3: "proposed, no sharing (3)",
    6: "proposed, full sharing (6)",
}
LEARNER_OF_CASE = {1: "q", 2: "dyna", 3: "kshare", 6: "kshare"}
TRIALS = 400
"""Real-trial budget of the timed configs: large enough that no agent finishes while timed."""


# --- baseline B: the trainer through TorchRL's EnvBase ---------------------------------------


class EnvBatch(Batch):
    """Batch whose real step goes through `PuddleWorldEnv.step` (batch [R, A]).

    One config only (rows are its runs x agents). The kernel's uniforms go in as "noise",
    so the results are bitwise those of Batch.
    """

    def __init__(self, cfgs, world=None):
        super().__init__(cfgs, world)
        if len(self.members) != 1:
            raise ValueError("EnvBatch takes one config")
        m = self.members[0]
        self.shape = (m.cfg.runs, m.n_agents)
        self.env = PuddleWorldEnv(
            world=self.world,
            agents=m.cfg.specs,
            runs=m.cfg.runs,
            step_cap=m.cfg.step_cap,
            device=self.world.device,
            seed=0,
        )
        # The trainer keeps its own step counts; the env only needs a valid input.
        self._step_count = torch.zeros((*self.shape, 1), dtype=torch.long, device=self.world.device)

    def compact(self) -> None:
        """Never: the env steps its whole [R, A] batch, so every row stays in the tick."""

    def world_step(self, s, a, u):
        R, A = self.shape
        td = TensorDict(
            observation=s.view(R, A),
            action=a.view(R, A),
            noise=u.reshape(R, A, -1),
            step_count=self._step_count,
            batch_size=[R, A],
            device=self.world.device,
        )
        nxt = self.env.step(td)["next"]
        return (
            nxt["observation"].reshape(-1),
            nxt["reward_kinds"].reshape(R * A, -1),
            nxt["terminated"].reshape(-1),
        )


# --- worlds of any size ------------------------------------------------------------------------


def blob_world(size: int, seed: int = 0, fraction: float = 0.2) -> World:
    """A size x size world with round puddle blobs (radius 1..size/10) at seeded random
    centres, added until `fraction` of the cells are puddle."""
    rng = np.random.default_rng(seed)
    cells = np.full((size, size), FREE, dtype=np.int8)
    ys, xs = np.mgrid[0:size, 0:size]
    while (cells == PUDDLE).mean() < fraction:
        cx, cy = rng.integers(size, size=2)
        r = rng.integers(1, max(2, size // 10) + 1)
        cells[(xs - cx) ** 2 + (ys - cy) ** 2 <= r * r] = PUDDLE
    return World.from_cells(cells, name=f"blobs{size}")


def place_agents(world: World, n: int, seed: int = 1) -> tuple:
    """n agents with start and goal on distinct free cells (seeded), checked by validate_agents."""
    rng = np.random.default_rng(seed)
    free = np.flatnonzero(world.cells.cpu().numpy() == FREE)
    picks = rng.choice(free, size=2 * n, replace=False)
    agents = tuple((world.xy(int(picks[2 * i])), world.xy(int(picks[2 * i + 1]))) for i in range(n))
    validate_agents(world, agents)
    return agents


def agents_text(agents) -> str:
    return ";".join(f"{s[0]},{s[1]}:{g[0]},{g[1]}" for s, g in agents)


def groups_text(n_agents: int, n_groups: int) -> str:
    size = n_agents // n_groups
    return ";".join(",".join(str(g * size + i + 1) for i in range(size)) for g in range(n_groups))


# --- one measurement ----------------------------------------------------------------------------


def _rss_now_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _peak_rss_mib() -> float:
    """The peak RSS since the last `_reset_peak` (VmHWM), else since the process began."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def _reset_peak() -> bool:
    """Reset the kernel's peak-RSS mark of this process (Linux >= 4.0: clear_refs 5)."""
    gc.collect()
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _tensor_bytes(obj) -> int:
    return sum(v.nbytes for v in vars(obj).values() if isinstance(v, torch.Tensor))


def _world_and_cfg(spec: dict) -> tuple[World, ResolvedConfig]:
    device = spec.get("device", "cpu") if spec["impl"] != "plain" else "cpu"
    kw = dict(
        runs=spec["runs"],
        trials=spec.get("trials", TRIALS),
        seed=spec.get("seed", 0),
        device=device,
    )
    if spec.get("size"):
        world = blob_world(spec["size"]).to(device)
        agents = place_agents(world, spec.get("agents", 8))
        n_groups = spec.get("groups", 1)
        groups = "all" if n_groups == 1 else groups_text(len(agents), n_groups)
        if LEARNER_OF_CASE[spec["case"]] != "kshare":
            groups = "none"
        cfg = TrainConfig(
            learner=LEARNER_OF_CASE[spec["case"]], agents=agents_text(agents), groups=groups, **kw
        )
    else:
        world = load_map("puddle25", device=torch.device(device))
        cfg = TrainConfig(case=spec["case"], **kw)
    return world, cfg.resolved()


def measure(spec: dict) -> dict:
    """Run one configuration in this process. spec keys: impl (library, env, plain, fused),
    case, runs, ticks, warmup, optionally size / agents / groups (a blob world), trials;
    fused: see `measure_fused`."""
    if spec["impl"] == "fused":
        return measure_fused(spec)
    torch.set_num_threads(1)
    cuda = spec.get("device", "cpu") == "cuda" and spec["impl"] != "plain"
    if cuda:
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()
    reset = _reset_peak()
    rss0 = _rss_now_mib()
    world, cfg = _world_and_cfg(spec)
    ticks, warmup = spec["ticks"], spec["warmup"]
    out = dict(spec)
    t_build = time.perf_counter()
    if spec["impl"] == "plain":
        loop = PlainLoop(
            world,
            cfg.specs,
            list(cfg.group_ids),
            cfg.learner,
            runs=cfg.runs,
            trials=cfg.trials,
            seed=cfg.seed,
            alpha=cfg.alpha,
            gamma=cfg.gamma,
            eta=cfg.eta,
            epsilon=cfg.epsilon,
            p=cfg.p,
            horizon=cfg.horizon,
            step_cap=cfg.step_cap,
            planning_steps=cfg.planning_steps,
        )
        out.update(time_plain(loop, ticks, warmup))
        rows = len(loop.agents)
        out["model_bytes_per_agent"] = loop.model_bytes() / rows
        out["q_bytes_per_agent"] = loop.q_bytes() / rows
        out["all_active"] = not any(len(ag.trials) >= ag.budget for ag in loop.agents)
    else:
        cls = EnvBatch if spec["impl"] == "env" else Batch
        batch = cls([cfg], world=world)
        updates, seconds = _torch_window(batch, warmup, ticks)
        rows = batch.n_rows
        model = batch.learner.model if batch.learner.model is not None else batch.learner.model
        out.update(
            updates=updates,
            seconds=seconds,
            ups=updates / seconds,
            model_bytes_per_agent=(_tensor_bytes(model) / rows if model else 0.0),
            q_bytes_per_agent=batch.learner.q.nbytes / rows,
            batch_bytes_per_agent=_tensor_bytes(batch) / rows,
            all_active=bool(batch.state["active"].all()),
        )
    out.update(
        rows=rows,
        states=world.n_states,
        us_per_tick=out["seconds"] / ticks * 1e6,
        ns_per_update=out["seconds"] / max(out["updates"], 1) * 1e9,
        rss_before_mib=rss0,
        peak_rss_mib=_peak_rss_mib(),
        peak_reset=reset,
        build_and_run_s=time.perf_counter() - t_build,
        peak_gpu_mib=torch.cuda.max_memory_allocated() / 2**20 if cuda else None,
    )
    return out


def _torch_window(batch: Batch, warmup: int, ticks: int) -> tuple:
    """The torch engine (`batch.step()` per tick): `warmup` ticks, then `ticks` timed ones:
    (updates, seconds)."""
    for _ in range(warmup):
        batch.step()
    n0 = int(batch.n_real + batch.n_imag)
    t0 = time.perf_counter()
    for _ in range(ticks):
        batch.step()
    n1 = int(batch.n_real + batch.n_imag)  # also a sync point
    return n1 - n0, time.perf_counter() - t0


def _fused_window(
    cfg: ResolvedConfig, world: World, warmup: int, ticks: int, threads: int
) -> tuple:
    """The fused engine on a fresh batch, `warmup` ticks in one call and then `ticks` timed
    in one call: (updates, seconds, rows, all rows still active)."""
    from trainers.fused import FusedEngine

    batch = Batch([cfg], world=world)
    engine = FusedEngine(batch, threads=threads)
    engine.ticks(warmup)
    n0 = int(batch.n_real + batch.n_imag)
    t0 = time.perf_counter()
    engine.ticks(ticks)
    seconds = time.perf_counter() - t0
    n1 = int(batch.n_real + batch.n_imag)
    return n1 - n0, seconds, batch.n_rows, bool(batch.state["active"].all())


def measure_fused(spec: dict) -> dict:
    """The fused engine on one configuration (CPU). spec keys: case, runs, ticks, warmup as
    for the library rows; threads (numba thread counts, default [1]; the first one sets the
    repeats); min_seconds, max_repeats (the window is repeated on fresh batches with seeds
    seed, seed + 1, ... until the first thread count's fused time reaches min_seconds, at
    most max_repeats times; each repeat runs every thread count, one after another);
    torch (default true: first time the torch engine on the seed's batch, same window)."""
    from trainers.fused import warm_up

    torch.set_num_threads(1)
    compile_s = warm_up()  # compiled, or loaded from numba's cache: never timed below
    world, cfg = _world_and_cfg(spec)
    ticks, warmup = spec["ticks"], spec["warmup"]
    threads = [int(t) for t in spec.get("threads", [1])]
    out = dict(spec, compile_s=compile_s)
    torch_updates = None
    if spec.get("torch", True):
        torch_updates, seconds = _torch_window(Batch([cfg], world=world), warmup, ticks)
        out.update(
            torch_updates=torch_updates,
            torch_seconds=seconds,
            torch_ups=torch_updates / seconds,
            torch_ns_per_update=seconds / max(torch_updates, 1) * 1e9,
        )
        gc.collect()
    total = {t: [0, 0.0] for t in threads}
    first, all_active, repeats = {}, True, 0
    min_seconds, max_repeats = spec.get("min_seconds", 0.5), max(1, spec.get("max_repeats", 1))
    while True:
        c = cfg if repeats == 0 else dataclasses.replace(cfg, seed=cfg.seed + repeats)
        for t in threads:
            updates, seconds, rows, active = _fused_window(c, world, warmup, ticks, t)
            total[t][0] += updates
            total[t][1] += seconds
            all_active &= active
            first.setdefault(t, updates)
        repeats += 1
        if total[threads[0]][1] >= min_seconds or repeats >= max_repeats:
            break
    by_threads = {
        str(t): dict(updates=u, seconds=sec, ups=u / sec, ns_per_update=sec / max(u, 1) * 1e9)
        for t, (u, sec) in total.items()
    }
    out.update(
        by_threads[str(threads[0])],
        by_threads=by_threads,
        repeats=repeats,
        rows=rows,
        states=world.n_states,
        all_active=all_active,
        us_per_tick=total[threads[0]][1] / (ticks * repeats) * 1e6,
    )
    if torch_updates is not None:
        # Bitwise equal engines: the same seed and window make the same number of updates.
        out.update(
            same_updates=all(u == torch_updates for u in first.values()),
            x_torch=out["ups"] / out["torch_ups"],
        )
    return out


def run_isolated(spec: dict, inline: bool = False) -> dict:
    """`measure(spec)` in a fresh subprocess (its own ru_maxrss), or here if inline (the
    peak is then the VmHWM mark reset before the config, which includes what the process
    already held: rss_before_mib)."""
    if inline:
        out = measure(spec)
        gc.collect()
        return out
    proc = subprocess.run(
        [sys.executable, os.path.abspath(__file__), "--one", json.dumps(spec)],
        capture_output=True,
        text=True,
        check=False,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"{spec}: failed\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# --- the plan ----------------------------------------------------------------------------------


def plan(quick: bool, device: str = "cpu") -> dict[str, list[dict]]:
    """The specs of every section, each on `device` (the plain loop always on the CPU)."""
    r_values = (1, 8, 64) if quick else (1, 8, 64, 512)
    if device == "cuda":
        r_values += (4096, 32768)
    # One window for every R and for the plain loop: the proposed method's updates per tick
    # grow as its model fills (fewer rollouts end at unobserved pairs), so comparing
    # different windows would favour the longer one.
    window = 400 if quick else 1500
    ticks_of = {R: window for R in (1, 8, 64, 512, 4096, 32768)}
    warmup = 200
    thr = []
    for case in (1, 2, 6):
        for R in r_values:
            ticks = ticks_of[R] // (2 if case == 2 else 1)
            thr.append(dict(impl="library", case=case, runs=R, ticks=ticks, warmup=warmup))
    plain = [
        dict(
            impl="plain",
            case=case,
            runs=1,
            warmup=warmup,
            ticks=ticks_of[1] // (2 if case == 2 else 1),
        )
        for case in (1, 2, 3, 6)
    ]
    if not quick:
        plain.append(dict(impl="plain", case=1, runs=8, ticks=ticks_of[8], warmup=warmup))
    env = [
        dict(impl=impl, case=case, runs=8, ticks=ticks_of[8], warmup=warmup)
        for case in (1, 6)
        for impl in ("library", "env")
    ]
    sizes = (25, 50, 100) if quick else (25, 50, 100, 200)
    world = [
        dict(impl="library", case=case, runs=8, size=n, ticks=ticks_of[8] // 2, warmup=warmup)
        for case in ((6,) if quick else (1, 6))
        for n in sizes
    ]
    target = [
        dict(
            impl="library",
            case=6,
            runs=16,
            size=100,
            agents=64,
            groups=8,
            ticks=100 if quick else 300,
            warmup=50,
            trials=100,
        )
    ]
    out = {"throughput": thr, "plain": plain, "env": env, "world": world, "target": target}
    if device == "cpu":  # the fused engine runs on the CPU only
        repeat = (
            dict(min_seconds=0.1, max_repeats=50)
            if quick
            else dict(min_seconds=0.5, max_repeats=400)
        )
        fused = [
            dict(
                impl="fused",
                case=case,
                runs=R,
                ticks=window // (2 if case == 2 else 1),
                warmup=warmup,
                threads=[1],
                **repeat,
            )
            for case in (1, 2, 3, 6)
            for R in ((1, 64) if quick else (1, 8, 64, 512))
        ]
        fused += [
            dict(
                impl="fused",
                case=6,
                runs=R,
                ticks=window,
                warmup=warmup,
                threads=[1, 2],
                torch=False,
                **repeat,
            )
            for R in ((64,) if quick else (64, 512))
        ]
        out["fused"] = fused
    for spec in (s for specs in out.values() for s in specs):
        spec["device"] = device
    return out


# --- the report --------------------------------------------------------------------------------


def _fmt(x: float) -> str:
    return f"{x:,.0f}" if x >= 100 else f"{x:.1f}"


def _mib(b: float) -> str:
    return f"{b / 2**20:.2f}" if b < 2**30 else f"{b / 2**30:.2f} Gi"


def report(res: dict[str, list[dict]], quick: bool, wall: float, device: str = "cpu") -> str:
    lines = []
    add = lines.append
    plain_best = {}
    for r in res["plain"]:
        plain_best[r["case"]] = max(plain_best.get(r["case"], 0.0), r["ups"])
    add("## The benchmark (`benchmarks/bench.py" + (" --quick" if quick else "") + "`)")
    add("")
    add(
        f"torch {torch.__version__}, 1 intra-op thread, {os.cpu_count()} cores shared with "
        f"other jobs (expect +-10% or more); every figure below comes from one invocation "
        f"({wall:.0f} s), configurations one after another. Updates = real steps + "
        "imaginary updates (Dyna-Q planning updates, imaginary steps that made an update); "
        "map puddle25 with Table 1's agents unless a size is given; every throughput row "
        "times the same window of ticks (after a 200-tick warm-up) whatever R, so the "
        "proposed method's rows are at the same stage of learning."
    )
    if device == "cuda":
        add("")
        add(
            f"The library's configurations ran on **{torch.cuda.get_device_name()}** "
            "(`--device cuda`); the plain loop ran on the CPU."
        )
    add("")
    add("### Throughput (updates per second) and memory")
    add("")
    gpu = device == "cuda"
    add(
        "| learner | impl | R | rows | ticks | us/tick | updates/s | ns/update | x plain | "
        "peak RSS MiB | growth MiB | "
        + ("peak GPU MiB | " if gpu else "")
        + "model B/agent | Q B/agent |"
    )
    add("|---|---|---|---|---|---|---|---|---|---|---|---|---|" + ("---|" if gpu else ""))
    for r in res["throughput"] + res["plain"]:
        ratio = r["ups"] / plain_best[r["case"]]
        gpu_mib = r.get("peak_gpu_mib")
        add(
            f"| {CASE_NAMES[r['case']]} | {'plain loop' if r['impl'] == 'plain' else 'library'}"
            f" | {r['runs']} | {r['rows']} | {r['ticks']} | {_fmt(r['us_per_tick'])} | "
            f"{_fmt(r['ups'])} | {_fmt(r['ns_per_update'])} | {ratio:.1f} | "
            f"{r['peak_rss_mib']:.0f} | {r['peak_rss_mib'] - r['rss_before_mib']:.0f} | "
            + (f"{'-' if gpu_mib is None else f'{gpu_mib:.0f}'} | " if gpu else "")
            + f"{_fmt(r['model_bytes_per_agent'])} | {_fmt(r['q_bytes_per_agent'])} |"
        )
    add("")
    add(
        "The plain loop's cost per update does not depend on R; `x plain` divides by its best "
        "updates/s for the same learner. Peak RSS is the process's peak while the "
        "configuration was built and run; it includes the interpreter, torch and torchrl "
        "and what earlier configurations left allocated (`growth` = peak minus the RSS "
        "before the configuration was built). Model B/agent: the model's tensors (slot "
        "model, Dyna-Q's last-observation model; the plain loop's dense counts and R_hat "
        "arrays) divided by the agents."
    )
    add("")
    add("### Baseline B: the kernel against the TorchRL EnvBase path (R = 8)")
    add("")
    add(
        "| learner | kernel updates/s | EnvBase updates/s | kernel us/tick | EnvBase us/tick | "
        "ratio |"
    )
    add("|---|---|---|---|---|---|")
    env_ratio = {}
    for case in sorted({r["case"] for r in res["env"]}):
        k = next(r for r in res["env"] if r["case"] == case and r["impl"] == "library")
        e = next(r for r in res["env"] if r["case"] == case and r["impl"] == "env")
        env_ratio[case] = k["ups"] / e["ups"]
        add(
            f"| {CASE_NAMES[case]} | {_fmt(k['ups'])} | {_fmt(e['ups'])} | "
            f"{_fmt(k['us_per_tick'])} | {_fmt(e['us_per_tick'])} | {env_ratio[case]:.2f} |"
        )
    add("")
    add("### Scaling with the world (R = 8 runs of 8 seeded agents, blob puddles)")
    add("")
    add(
        "| learner | world | states | us/tick | ns/update | peak RSS MiB | growth MiB | "
        "model per agent |"
    )
    add("|---|---|---|---|---|---|---|---|")
    for r in res["world"]:
        add(
            f"| {CASE_NAMES[r['case']]} | {r['size']}x{r['size']} | {r['states']:,} | "
            f"{_fmt(r['us_per_tick'])} | {_fmt(r['ns_per_update'])} | "
            f"{r['peak_rss_mib']:.0f} | {r['peak_rss_mib'] - r['rss_before_mib']:.0f} | "
            f"{_mib(r['model_bytes_per_agent'])} MiB |"
        )
    add("")
    add("Scaling with R is the ns/update column of the throughput table.")
    add("")
    t = res["target"][0]
    ok = t["peak_rss_mib"] <= 4096
    add("### Target: 100x100 world, 64 agents in 8 groups, 16 runs")
    add("")
    add(
        f"{t['rows']} rows, {t['warmup'] + t['ticks']} ticks, {_fmt(t['us_per_tick'])} us/tick, "
        f"{_fmt(t['ups'])} updates/s; peak RSS **{t['peak_rss_mib']:.0f} MiB** "
        f"({'within' if ok else 'OVER'} the 4 GiB target; a fresh process, of which "
        f"{t['rss_before_mib']:.0f} MiB were resident before the batch was built); model "
        f"{_mib(t['model_bytes_per_agent'])} MiB per agent, the trainer's other tensors (Q, "
        f"visit counts, trial records) {_mib(t['batch_bytes_per_agent'])} MiB per agent."
    )
    add("")
    add("### Ratios against the targets")
    add("")
    add("| ratio | measured | target | met |")
    add("|---|---|---|---|")

    def lib(case, R):
        return next((r for r in res["throughput"] if r["case"] == case and r["runs"] == R), None)

    for R, goal in ((64, 20), (512, 100)):
        r = lib(6, R)
        if r is None:
            add(f"| case 6 at R = {R} vs the plain loop | not run (--quick) | {goal}x | - |")
            continue
        x = r["ups"] / plain_best[6]
        add(
            f"| case 6 at R = {R} vs the plain loop | {x:.1f}x | {goal}x | "
            f"{'yes' if x >= goal else 'NO'} |"
        )
    for case, x in env_ratio.items():
        add(
            f"| kernel vs EnvBase path, {CASE_NAMES[case]}, R = 8 | {x:.2f}x | 3x | "
            f"{'yes' if x >= 3 else 'NO'} |"
        )
    add(
        f"| peak RSS of the 100x100 target | {t['peak_rss_mib']:.0f} MiB | 4096 MiB | "
        f"{'yes' if ok else 'NO'} |"
    )
    lines += report_fused(res, plain_best, quick, device)
    inactive = [r for sec in res.values() for r in sec if not r.get("all_active", True)]
    if inactive:
        add("")
        add(
            f"Note: in {len(inactive)} configuration(s) some agent finished its budget while "
            "timed, so the batch had idle rows."
        )
    add("")
    return "\n".join(lines)


def report_fused(
    res: dict[str, list[dict]], plain_best: dict, quick: bool, device: str = "cpu"
) -> list[str]:
    """The fused engine's section: its rows, threads, and its targets."""
    lines = ["", "### Fused engine (`trainers/fused/`, numba, CPU)", ""]
    add = lines.append
    if device != "cpu":
        add(
            "Skipped: the fused engine runs on the CPU only, and this bench ran with "
            f"`--device {device}`."
        )
        return lines
    if not res.get("fused"):
        add("Not run.")
        return lines
    rows = [r for r in res["fused"] if r.get("torch", True)]
    duo = [r for r in res["fused"] if len(r.get("threads", [1])) > 1]
    r0 = res["fused"][0]
    add(
        f"One numba thread unless said; the same window as the torch rows ({r0['warmup']} "
        "warm-up ticks, then the timed ticks; Dyna-Q half as many), repeated on fresh batches "
        "(seeds 0, 1, ...) until the fused time adds up to "
        f"{r0.get('min_seconds', 0.5)} s or {r0.get('max_repeats', 1)} windows; updates/s = "
        "summed updates / summed seconds. `torch` is the torch engine on the seed-0 batch, "
        "same window, timed right before in this process (it must make exactly the "
        "updates the fused engine makes on that batch: the engines are bitwise equal); "
        "`x plain` divides by the plain loop's best updates/s for the same learner. The "
        f"kernels were compiled or loaded from numba's cache before any timing "
        f"({r0['compile_s']:.1f} s)."
    )
    add("")
    add(
        "| learner | R | rows | ticks | repeats | fused updates/s | fused ns/update | "
        "torch updates/s | torch ns/update | x torch | x plain |"
    )
    add("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        plain = plain_best.get(r["case"])
        x_plain = "-" if plain is None else f"{r['ups'] / plain:.0f}"
        add(
            f"| {CASE_NAMES[r['case']]} | {r['runs']} | {r['rows']} | {r['ticks']} | "
            f"{r['repeats']} | {_fmt(r['ups'])} | {_fmt(r['ns_per_update'])} | "
            f"{_fmt(r['torch_ups'])} | {_fmt(r['torch_ns_per_update'])} | "
            f"{r['x_torch']:.0f} | {x_plain} |"
        )
    odd = [r for r in rows if not r.get("same_updates", True)]
    if odd:
        add("")
        add(
            "WARNING: the torch and fused engines made different numbers of updates on "
            + ", ".join(f"case {r['case']} R = {r['runs']}" for r in odd)
            + " (they should be bitwise equal)."
        )
    if duo:
        add("")
        add(
            "Threads (numba threads over the blocks of groups; each repeat runs 1 then 2 "
            f"threads, back to back; {os.cpu_count()} cores, shared):"
        )
        add("")
        add(
            "| learner | R | repeats | 1 thread updates/s | 2 threads updates/s | "
            "1 thread ns/update | 2 threads ns/update | 2 vs 1 |"
        )
        add("|---|---|---|---|---|---|---|---|")
        for r in duo:
            one, two = r["by_threads"]["1"], r["by_threads"]["2"]
            add(
                f"| {CASE_NAMES[r['case']]} | {r['runs']} | {r['repeats']} | "
                f"{_fmt(one['ups'])} | {_fmt(two['ups'])} | {_fmt(one['ns_per_update'])} | "
                f"{_fmt(two['ns_per_update'])} | {two['ups'] / one['ups']:.2f}x |"
            )
    add("")
    add("### Fused engine against the targets")
    add("")
    add("| measure | value | target | met |")
    add("|---|---|---|---|")

    def fused(case, R):
        return next((r for r in rows if r["case"] == case and r["runs"] == R), None)

    for R, goal in ((1, 100), (64, 200)):
        r = fused(6, R)
        if r is None or 6 not in plain_best:
            add(f"| case 6 at R = {R}, fused vs the plain loop | not run | >= {goal}x | - |")
            continue
        x = r["ups"] / plain_best[6]
        add(
            f"| case 6 at R = {R}, fused vs the plain loop | {x:.0f}x | >= {goal}x | "
            f"{'yes' if x >= goal else 'NO'} |"
        )
    six = [r for r in rows if r["case"] == 6]
    if six:
        good = [r["runs"] for r in six if r["ns_per_update"] <= 75]
        met = (
            "yes"
            if len(good) == len(six)
            else f"at R = {', '.join(map(str, good))} only"
            if good
            else "NO"
        )
        add(
            "| ns per update, case 6, one thread (R = "
            + " / ".join(str(r["runs"]) for r in six)
            + ") | "
            + " / ".join(_fmt(r["ns_per_update"]) for r in six)
            + f" | <= 75 ns | {met} |"
        )
    for r in duo:
        x = r["by_threads"]["2"]["ups"] / r["by_threads"]["1"]["ups"]
        add(f"| fused 2 threads vs 1 thread, case 6, R = {r['runs']} | {x:.2f}x | none set | - |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer R values, sizes and ticks")
    ap.add_argument(
        "--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results.md")
    )
    ap.add_argument("--only", nargs="*", help="sections: throughput plain env world target fused")
    ap.add_argument(
        "--isolate",
        action="store_true",
        help="run every configuration in its own subprocess (the target always is)",
    )
    ap.add_argument(
        "--device",
        default="cpu",
        choices=["cpu", "cuda"],
        help="where the library's configurations run (the plain loop: the CPU)",
    )
    ap.add_argument("--one", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.device == "cuda" and not torch.cuda.is_available():
        sys.exit("error: --device cuda: no CUDA device here; run on a machine with a GPU")
    torch.set_num_threads(1)
    if args.one:
        print(json.dumps(measure(json.loads(args.one))))
        return
    t0 = time.perf_counter()
    res: dict[str, list[dict]] = {}
    for section, specs in plan(args.quick, args.device).items():
        if args.only and section not in args.only:
            continue
        res[section] = []
        for spec in specs:
            r = run_isolated(spec, inline=not (args.isolate or section == "target"))
            res[section].append(r)
            if section == "fused":
                print(
                    f"  {section:10s} {r['impl']:7s} case {r['case']} R={r['runs']:3d}"
                    + "".join(
                        f"  {t} thr {v['ups']:12,.0f} updates/s {v['ns_per_update']:6.0f} ns/update"
                        for t, v in r["by_threads"].items()
                    )
                    + (f"  torch {r['torch_ups']:10,.0f} updates/s" if "torch_ups" in r else "")
                    + f"  x{r['repeats']}",
                    flush=True,
                )
                continue
            print(
                f"  {section:10s} {r['impl']:7s} case {r['case']} R={r['runs']:3d}"
                + (f" {r['size']}x{r['size']}" if r.get("size") else "")
                + f"  {r['ups']:12,.0f} updates/s  {r['us_per_tick']:9.0f} us/tick"
                f"  peak {r['peak_rss_mib']:6.0f} MiB",
                flush=True,
            )
    if args.only:
        return
    text = report(res, args.quick, time.perf_counter() - t0, args.device)
    print()
    print(text)
    with open(args.out, "w") as f:
        f.write(text)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
