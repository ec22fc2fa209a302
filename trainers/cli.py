"""The `kshare` command: run, reproduce, sweep, share-delay, what-to-share, chapter8, report,
map, bench, dqn, dqn-experiment, and rank (one rank of a torchrun job). Flags come from the
dataclasses.

    torchrun --nproc-per-node N -m trainers.cli rank <kshare run flags> --out DIR
"""

from __future__ import annotations

import dataclasses
import runpy
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

from envs.agents import parse_agents
from envs.maps import MapError, load_map, validate_agents
from envs.mdp import optimal_routes
from kshare_torch.report import render_report
from kshare_torch.runs import RunFolderError
from trainers.config import ConfigError, LearnerName, TrainConfig
from trainers.distributed import RankFailed, torchrun_rank
from trainers.run import Interrupted, resume, train
from trainers.studies.chapter8 import Chapter8Job, chapter8
from trainers.studies.dqn_experiment import dqn_experiment
from trainers.studies.reproduce import QUICK, ReproduceConfig, reproduce
from trainers.studies.share_delay import SHARE_DELAY_CASES, SHARE_DELAY_PERIODS, share_delay
from trainers.studies.sweep import CSV, sweep
from trainers.studies.what_to_share import what_to_share
from trainers.tracking import Logger, check_logger, log_run


def train_config(cmd: TrainConfig) -> TrainConfig:
    """The TrainConfig part of a command that extends it (its own flags dropped)."""
    return TrainConfig(**{f.name: getattr(cmd, f.name) for f in dataclasses.fields(TrainConfig)})


@dataclass(frozen=True)
class RunCommand(TrainConfig):
    """Train one case (or any custom set-up) and write a run folder."""

    out: Path | None = None
    """Run folder to write (default: runs/{case}__seed{seed}__{time})."""
    force: bool = False
    """Overwrite a non-empty --out folder."""
    progress: bool = True
    """Show a progress bar."""
    resume: Path | None = None
    """Continue the interrupted run in this folder (its config.json; other flags ignored)."""
    checkpoint_minutes: float = 5.0
    """Write a checkpoint at least this often (0: never by time)."""
    checkpoint_trials: int = 0
    """Also write one every this many real trials per agent (0: off)."""
    logger: Logger = "none"
    """Send the finished run to a TorchRL logger (per-trial scalars, config as hparams)."""
    logger_dir: Path | None = None
    """Where the logger writes (default: the run folder's logs/)."""
    nprocs: int = 1
    """Run the agents in this many local processes that share their models through
    torch.distributed (gloo); the run folder is the same byte for byte (proposed method and
    Q-learning; trainers/distributed.py). --resume reuses the run's own count."""

    def execute(self) -> None:
        check_logger(self.logger)  # a missing extra fails now, not after hours of training
        every = (self.checkpoint_trials, self.checkpoint_minutes)
        if self.resume is not None:
            path = resume(self.resume, self.progress, *every)
        else:
            path = train(
                train_config(self), self.out, self.progress, self.force, *every, self.nprocs
            )
        print(f"run folder: {path}  (load it with kshare_torch.load_run('{path}'))")
        logs = log_run(path, self.logger, self.logger_dir)
        if logs is not None:
            print(f"{self.logger} logs: {logs}")


@dataclass(frozen=True)
class DQNCommand(RunCommand):
    """kshare run with --learner dqn as the default: a Q-network per agent (docs/dqn.md)."""

    learner: LearnerName | None = "dqn"
    """dqn (default here): a Q-network per agent; with --case 1 no model, with 3-9 the model."""


@dataclass(frozen=True)
class SweepCommand(TrainConfig):
    """Train a grid of config values (one run folder per point), then sweep.csv and a figure
    per swept field (trainers/studies/sweep.py)."""

    set: tyro.conf.UseAppendAction[tuple[str, ...]] = ()
    """FIELD=v1,v2,... (repeatable): the values of one config field; the grid is the product.
    `none` leaves case or learner to its default; split on '|' instead when a value holds
    commas (agents, groups): --set 'groups=none|all|1,2;3,4'."""
    out: Path = Path("sweep")
    """Sweep folder: one run folder per point, sweep.csv, sweep_{field}.png."""
    force: bool = False
    """Retrain every point, even those whose folders are complete."""
    progress: bool = True
    """Show a progress bar."""
    workers: int = 0
    """Cores that train the points (0: one per CPU core, at most 4)."""
    logger: Logger = "none"
    """Send every point's run folder to a TorchRL logger."""
    logger_dir: Path | None = None
    """Where the logger writes (default: each point folder's logs/)."""

    def execute(self) -> None:
        out = sweep(
            train_config(self),
            self.set,
            self.out,
            self.force,
            self.progress,
            self.workers,
            self.logger,
            self.logger_dir,
        )
        print(f"sweep: {out / CSV}  (one row per point and run; figures {out}/sweep_*.png)")


@dataclass(frozen=True)
class ReproduceCommand(ReproduceConfig):
    """Run the paper's cases 1-9 and write figures and REPORT.md."""

    def execute(self) -> None:
        reproduce(self)


@dataclass(frozen=True)
class StudyOptions:
    """What every study command takes besides its sizes (its own fields come after)."""

    seed: int = 0
    """Seed of the random streams (run r of every arm shares its streams)."""
    engine: str = "auto"
    """auto, torch or fused (see kshare run --help); auto is the fused engine on the CPU."""
    device: str = "cpu"
    """Torch device: cpu or cuda."""
    workers: int = 0
    """Cores that train the folders side by side (0: one per CPU core, at most 4)."""
    force: bool = False
    """Retrain every folder, even those that are complete."""
    progress: bool = True
    """Show a progress bar."""

    def job(self, **sizes) -> ReproduceConfig:
        """The ReproduceConfig of a study of these sizes with these options."""
        return ReproduceConfig(**sizes, seed=self.seed, engine=self.engine,
                               device=self.device, workers=self.workers, force=self.force,
                               progress=self.progress)  # fmt: skip


@dataclass(frozen=True)
class ShareDelayCommand(StudyOptions):
    """The share-delay study: cases 6 and 5 sharing every K ticks (K = 1 up to 10^5) and
    never (each agent alone); writes OUT/share_delay/ (run folders, share_delay.csv,
    share_delay.png, SHARE_DELAY.md) and prints the verdicts (trainers/studies/share_delay.py).
    `kshare reproduce` runs the same study."""

    out: Path = Path("results")
    """Results folder; the study goes under OUT/share_delay (as in kshare reproduce, so a
    later kshare report OUT shows it)."""
    runs: int = 16
    """Independent runs per case and arm."""
    trials: int = 300
    """Real trials per agent."""
    step_cap: int = 5000
    """Steps after which a trial is cut off."""
    cases: tuple[int, ...] = SHARE_DELAY_CASES
    """The cases to run (each with every period and never)."""
    periods: tuple[int, ...] = SHARE_DELAY_PERIODS
    """The sharing periods K; must include 1 (its arm sets the plateau level)."""

    def execute(self) -> None:
        cfg = self.job(runs=self.runs, trials=self.trials, share_delay_runs=self.runs,
                       share_delay_trials=self.trials, step_cap=self.step_cap)  # fmt: skip
        path, lines = share_delay(cfg, self.out, self.workers, self.cases, self.periods)
        print("\n".join(lines))
        print(f"share delay: {path}  (table {path.parent / 'share_delay.csv'})")


@dataclass(frozen=True)
class WhatToShareCommand(StudyOptions):
    """The what-to-share study: Q-learning and the proposed method sharing nothing, their real
    transitions (experience), the model or the mean of their Q-tables, for Table 1's agents
    in the partitions of cases 4-6 and for four agents with one task; writes
    OUT/what_to_share/ (run folders, what_to_share.csv, what_to_share.png, WHAT_TO_SHARE.md)
    and prints the reading (trainers/studies/what_to_share.py). `kshare reproduce` runs the
    same study."""

    out: Path = Path("results")
    """Results folder; the study goes under OUT/what_to_share (as in kshare reproduce, so a
    later kshare report OUT shows it)."""
    runs: int = 16
    """Independent runs per arm."""
    trials: int = 300
    """Real trials per agent."""
    quick: bool = False
    """A small version (kshare reproduce --quick's sizes: 2 runs x 20 trials, step cap 500)
    that shows every part working; its numbers are not the study's."""
    step_cap: int = 5000
    """Steps after which a trial is cut off."""

    def execute(self) -> None:
        runs, trials, step_cap = self.runs, self.trials, self.step_cap
        if self.quick:
            runs, trials = QUICK["what_to_share_runs"], QUICK["what_to_share_trials"]
            step_cap = QUICK["step_cap"]
        cfg = self.job(runs=runs, trials=trials, what_to_share_runs=runs,
                       what_to_share_trials=trials, step_cap=step_cap)  # fmt: skip
        path, lines = what_to_share(cfg, self.out, self.workers)
        print("\n".join(lines))
        print(f"what to share: {path}  (table {path.parent / 'what_to_share.csv'})")


@dataclass(frozen=True)
class Chapter8Command(StudyOptions):
    """Sutton & Barto's chapter 8 on their mazes: Figure 8.2 (Dyna-Q, n = 0, 5, 50), 8.4 and
    8.5 (Dyna-Q against Dyna-Q+ on the blocking and shortcut mazes) and Example 8.4
    (prioritized sweeping against Dyna-Q); writes run folders, figures and CHAPTER8.md
    (trainers/studies/chapter8.py)."""

    out: Path = Path("results-chapter8")
    """The study's folder."""
    runs: int = 20
    """Independent runs per arm."""
    episodes: int = 50
    """Episodes of Figure 8.2."""
    example_episodes: int = 150
    """Episodes of Example 8.4's runs (Q is copied after each)."""

    def execute(self) -> None:
        if self.runs < 2 or self.episodes < 10 or self.example_episodes < 1:
            raise ConfigError(
                f"--runs {self.runs} --episodes {self.episodes} --example-episodes "
                f"{self.example_episodes}: the bands need at least 2 runs, Figure 8.2's "
                "reading at least 10 episodes, Example 8.4 at least 1"
            )
        job = Chapter8Job(self.runs, self.seed, self.episodes, self.example_episodes,
                          self.engine, self.device, self.force, self.progress)  # fmt: skip
        path, lines = chapter8(job, self.out, self.workers)
        print("\n".join(lines))
        print(f"chapter 8: {path}")


@dataclass(frozen=True)
class ReportCommand:
    """Rebuild the figures and REPORT.md of a results folder without training."""

    results: tyro.conf.Positional[Path] = Path("results")
    """The results folder written by kshare reproduce."""

    def execute(self) -> None:
        if not self.results.is_dir():
            raise RunFolderError(
                f"{self.results}: no such folder; give the folder that kshare reproduce wrote"
            )
        if not any((p / "config.json").is_file() for p in self.results.iterdir()):
            raise RunFolderError(
                f"{self.results}: holds no run folders (case1, case2, ...); "
                "give the folder that kshare reproduce wrote"
            )
        print(f"report: {render_report(self.results)}")


@dataclass(frozen=True)
class MapCommand:
    """Print a map, check an agent set on it and draw each agent's optimal route."""

    map: str = "puddle25"
    """A shipped map name (puddle25, maze9) or a map file path."""
    agents: str = "table1"
    """An agent set (table1, case7, case8, case9) or 'sx,sy:gx,gy;...'."""
    out: Path | None = None
    """PNG file to draw the map and routes into."""
    slip: float = 0.2
    """Slip probability of the world used for the optimal routes."""

    def execute(self) -> None:
        run_map(self.map, self.agents, str(self.out) if self.out else None, self.slip)


def run_map(
    map: str = "puddle25", agents: str = "table1", out: str | None = None, slip: float = 0.2
) -> None:
    """Print the map and, per agent, its optimal greedy route (value iteration, gamma 0.95).

    Args:
        map: a shipped map name or a map file path.
        agents: an agent set name or 'sx,sy:gx,gy;...' (see envs.agents.parse_agents).
        out: where to save a PNG of the map with the routes; none if not given.
        slip: the slip probability of the world.
    """
    from kshare_torch.report.plots import map_text, plot_map  # matplotlib only for kshare map

    world = load_map(map, slip=slip)
    specs = parse_agents(agents)
    validate_agents(world, specs)
    print(map_text(world, specs))
    puddle = world.is_puddle.cpu().numpy()
    routes = []
    solved = optimal_routes(world, specs)
    for i, ((start, goal), (route, q)) in enumerate(zip(specs, solved, strict=True), start=1):
        g, s = world.state(*goal), world.state(*start)
        routes.append(route)
        reached = "reaches goal" if route[-1] == g else "does NOT reach goal"
        print(
            f"agent {i} {start}->{goal}: route {len(route) - 1} steps, {reached}, "
            f"{'puddle free' if not puddle[route].any() else 'crosses puddles'}, "
            f"optimal value {q[s].max():.3f}"
        )
    if out is not None:
        ax = plot_map(world, specs, routes)
        ax.figure.savefig(out, dpi=120, bbox_inches="tight")
        print(f"saved {out}")


@dataclass(frozen=True)
class BenchCommand:
    """Run the benchmark (benchmarks/bench.py of a source checkout) and write its table."""

    quick: bool = False
    """Fewer batch sizes, worlds and ticks (about 20 s instead of about a minute)."""
    device: str = "cpu"
    """cpu or cuda: where the library's configurations run (cuda adds R = 4096 and 32768)."""

    def execute(self) -> None:
        script = Path(__file__).resolve().parents[1] / "benchmarks" / "bench.py"
        if not script.is_file():
            raise ConfigError(
                f"{script}: not found; kshare bench runs from a source checkout (pip install -e .)"
            )
        if self.device not in ("cpu", "cuda"):
            raise ConfigError(f"--device {self.device}: choose cpu or cuda")
        sys.argv = [str(script), "--device", self.device] + (["--quick"] if self.quick else [])
        runpy.run_path(str(script), run_name="__main__")


@dataclass(frozen=True)
class DQNExperimentCommand:
    """DQN without a model, with the model alone and shared by all 8: claims 1 and 3."""

    out: Path = Path("results-dqn")
    """Folder for the three run folders, DQN.md and dqn_gain.png."""
    runs: int = 4
    """Runs per case."""
    trials: int = 60
    """Real trials per agent."""
    quick: bool = False
    """2 runs x 15 trials, step cap 200 (a few minutes on one CPU thread)."""
    device: str = "cpu"
    """Torch device: cpu or cuda."""
    world: Literal["small11", "puddle25"] = "small11"
    """small11: the 11 x 11 world, step cap 500 (minutes); puddle25: the paper's world and
    Table 1's agents, step cap 5000 (2-3 hours for 4 runs x 40 trials here)."""

    def execute(self) -> None:
        report = dqn_experiment(
            self.runs, self.trials, self.out, self.quick, self.device, self.world
        )
        print(f"report: {report}")


@dataclass(frozen=True)
class RankCommand(RunCommand):
    """One rank of a run started by torchrun, which sets each rank's environment:
    `torchrun --nproc-per-node N [--nnodes M ...] -m trainers.cli rank <kshare run flags>
    --out DIR`. Every rank writes the same run folder; --resume, --logger and --nprocs are
    not used here (a second torchrun with the same N continues from the checkpoints)."""

    def execute(self) -> None:
        if self.out is None:
            raise ConfigError("give --out: every rank writes to the same run folder")
        torchrun_rank(
            train_config(self),
            self.out,
            self.force,
            self.progress,
            self.checkpoint_trials,
            self.checkpoint_minutes,
        )


COMMANDS = {
    "run": RunCommand,
    "reproduce": ReproduceCommand,
    "sweep": SweepCommand,
    "share-delay": ShareDelayCommand,
    "what-to-share": WhatToShareCommand,
    "chapter8": Chapter8Command,
    "report": ReportCommand,
    "map": MapCommand,
    "bench": BenchCommand,
    "dqn": DQNCommand,
    "dqn-experiment": DQNExperimentCommand,
    "rank": RankCommand,
}


def main(argv: list[str] | None = None) -> None:
    """Entry point of `kshare`. Bad input ends with a message and exit status 2."""
    command = tyro.extras.subcommand_cli_from_dict(
        COMMANDS, args=argv, description="Multi-agent RL with knowledge sharing (kshare_torch)"
    )
    try:
        command.execute()
    except (ConfigError, MapError, RunFolderError) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)
    except OSError as err:  # a file the user named could not be read or written
        print(f"error: {err.filename or ''}: {err.strerror or err}", file=sys.stderr)
        sys.exit(2)
    except Interrupted as err:
        print(str(err), file=sys.stderr)
        sys.exit(130)
    except RankFailed as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(3)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
