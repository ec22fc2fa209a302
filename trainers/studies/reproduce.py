"""`kshare reproduce`, the main job: the paper's cases 1-9 and the control case 10 (plus
step against trial mode), then the studies (the sensitivity of p, eta and H,
trainers/studies/sensitivity.py; claim 5 under the open readings, readings.py; the
share-delay study, share_delay.py; the changing-world study, world_change.py; the
what-to-share study, what_to_share.py), then the figures and REPORT.md (`kshare_torch.report`).

A second call keeps what is complete (cases and study folders with the same settings) and
trains the rest; --force retrains everything.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from kshare_torch.analysis.cases import EARLY_SNAPSHOTS, MODE_PAIRS, TRIAL_MODE_CASES
from kshare_torch.report import render_report
from kshare_torch.report.layout import CERTAINTY_CSV, OPTIMALITY_CSV, TIMINGS_JSON
from kshare_torch.runs import is_complete
from trainers.checkpoint import Checkpointing
from trainers.config import CASES, ResolvedConfig, default_snapshots
from trainers.folders import check_folder_path, make_folder
from trainers.run import train_many
from trainers.studies.common import CHECKPOINT_MINUTES, interrupted, study_base
from trainers.studies.readings import run_readings
from trainers.studies.sensitivity import run_sensitivity
from trainers.studies.share_delay import run_share_delay
from trainers.studies.what_to_share import run_what_to_share
from trainers.studies.world_change import run_world_change
from trainers.tracking import Logger, check_logger, log_reproduction

QUICK = {
    "runs": 4,
    "trials": 30,
    "step_cap": 500,
    "sensitivity_runs": 2,
    "sensitivity_trials": 20,
    "readings_runs": 2,
    "readings_trials": 20,
    "share_delay_runs": 2,
    "share_delay_trials": 20,
    "world_change_runs": 2,
    "world_change_steps": 1000,
    "what_to_share_runs": 2,
    "what_to_share_trials": 20,
}
"""--quick: enough to see every part work; its numbers are not the paper's experiment."""


@dataclass(frozen=True)
class ReproduceConfig:
    """The paper's experiments: every case, one folder each, then figures and REPORT.md."""

    runs: int = 64
    """Independent runs per case (64: about 4.5 min here with the fused engine, before the
    studies; twice the 32 the torch engine could afford, for tighter intervals on claims 3
    and 4)."""
    trials: int = 500
    """Real trials per agent."""
    out: Path = Path("results")
    """Results folder: one run folder per case, figures/, REPORT.md."""
    seed: int = 0
    """Seed of the random streams (run r of every case shares its streams: common numbers)."""
    quick: bool = False
    """A small version (4 runs x 30 trials, step cap 500; the sensitivity study at 2 runs x 20
    trials) that shows every part working."""
    trial_mode: bool = True
    """Also run cases 3 and 6 in trial mode, for the step-against-trial figure."""
    step_cap: int = 5000
    """Steps after which a trial is cut off (small values make a fast smoke test)."""
    device: str = "cpu"
    """Torch device: cpu or cuda."""
    engine: str = "auto"
    """auto, torch or fused (see kshare run --help): auto is the fused engine on the CPU."""
    workers: int = 0
    """Cores that train cases side by side (0: one per CPU core, at most 4): threads of the
    fused engine, processes of the torch engine."""
    force: bool = False
    """Retrain every case, even those whose folders are complete."""
    sensitivity: bool = True
    """Also run the sensitivity study: cases 3 and 6 with p, eta and H varied one at a time
    around their defaults (the values: trainers/studies/sensitivity.py; folders under
    --out/sensitivity; about 2 min at the default size here)."""
    sensitivity_runs: int = 16
    """Runs per point of the sensitivity study (at most --runs)."""
    sensitivity_trials: int = 300
    """Real trials per agent at each point of the sensitivity study (at most --trials)."""
    readings: bool = True
    """Also run claim 5's study of the open readings: cases 1, 3 and 6 under Table 3's alpha =
    0.5 and the other readings of the step size and the imaginary update
    (trainers/studies/readings.py), with Q snapshots, scored by exact policy evaluation
    (folders under --out/readings; about 2 min at the default size here with the fused
    engine)."""
    readings_runs: int = 16
    """Runs per reading and case of the readings study (at most --runs)."""
    readings_trials: int = 300
    """Real trials per agent in the readings study (at most --trials)."""
    share_delay: bool = True
    """Also run the share-delay study: cases 6 and 5 with the group's model exchanged every K
    ticks (K = 1 up to 10^5) and never (each agent alone), against one plateau level per
    case, the K = 1 arm's (folders under --out/share_delay; trainers/studies/share_delay.py;
    `kshare share-delay` runs it alone)."""
    share_delay_runs: int = 16
    """Runs per case and arm of the share-delay study (at most --runs)."""
    share_delay_trials: int = 300
    """Real trials per agent in the share-delay study (at most --trials)."""
    world_change: bool = True
    """Also run the changing-world study: cases 3 and 6 with the proposed method, with its
    exploration bonus and with prioritized sweeping, in a puddle world that changes under
    them halfway (folders under --out/world_change; trainers/studies/world_change.py)."""
    world_change_runs: int = 12
    """Runs per arm and case of the changing-world study (at most --runs)."""
    world_change_steps: int = 40_000
    """Real steps per agent before the world changes; each agent makes twice as many."""
    what_to_share: bool = True
    """Also run the what-to-share study: Q-learning and the proposed method sharing nothing,
    their real transitions (experience), the model or the mean of their Q-tables, for Table
    1's agents in the partitions of cases 4-6 and for four agents with one task (folders
    under --out/what_to_share; trainers/studies/what_to_share.py; `kshare what-to-share`
    runs it alone)."""
    what_to_share_runs: int = 16
    """Runs per arm of the what-to-share study (at most --runs)."""
    what_to_share_trials: int = 300
    """Real trials per agent in the what-to-share study (at most --trials)."""
    optimality_episodes: int = 200
    """Monte Carlo trials per (case, run, agent) for the epsilon-greedy gains of the report."""
    progress: bool = True
    """Show a progress bar."""
    logger: Logger = "none"
    """Send every case and the claims' verdicts to a TorchRL logger, after the report."""
    logger_dir: Path | None = None
    """Where the logger writes (default: --out/logs)."""

    def sized(self) -> ReproduceConfig:
        """The config at the size it runs: QUICK's under --quick."""
        if not self.quick:
            return self
        return ReproduceConfig(**{**self.__dict__, **QUICK})


def reproduce_snapshots(trials: int) -> tuple[int, ...]:
    """The trials at which `kshare reproduce` snapshots visit counts: the early ones of
    Fig. 13 (`analysis.cases.EARLY_SNAPSHOTS`) and the usual 5%, 20% and 100%."""
    return tuple(
        sorted({t for t in EARLY_SNAPSHOTS if t <= trials} | set(default_snapshots(trials)))
    )


def case_configs(cfg: ReproduceConfig) -> dict[str, ResolvedConfig]:
    """Folder name -> resolved config, for every case the report reads."""
    base = study_base(cfg, cfg.runs, cfg.trials, snapshot_trials=reproduce_snapshots(cfg.trials))
    cases = {f"case{c}": dataclasses.replace(base, case=c) for c in CASES}
    if cfg.trial_mode:
        for c, (_, folder) in zip(TRIAL_MODE_CASES, MODE_PAIRS, strict=True):
            cases[folder] = dataclasses.replace(base, case=c, mode="trial")
    return {name: c.resolved() for name, c in cases.items()}


@dataclass(frozen=True)
class Study:
    """A study after the cases: the ReproduceConfig flag that runs it, its function
    (cfg, out, workers) -> folders trained, what an interruption keeps, and its timings.json
    label with {n} for the folders trained."""

    flag: str
    run: Callable[[ReproduceConfig, Path, int], int]
    kept: str
    label: str


STUDIES = (
    Study("sensitivity", run_sensitivity, "sensitivity points",
          "sensitivity study, training {n} run folders, wall clock"),
    Study("readings", run_readings, "readings folders",
          "readings study (claim 5), training {n} run folders and scoring their Q snapshots, "
          "wall clock"),
    Study("share_delay", run_share_delay, "share-delay folders",
          "share-delay study, training {n} run folders, wall clock"),
    Study("world_change", run_world_change, "changing-world folders",
          "changing-world study, training {n} run folders, wall clock"),
    Study("what_to_share", run_what_to_share, "what-to-share folders",
          "what-to-share study, training {n} run folders, wall clock"),
)  # fmt: skip
"""The studies after the cases, in order."""


def reproduce(cfg: ReproduceConfig) -> Path:
    """Train what is missing, then write figures and REPORT.md into cfg.out."""
    check_logger(cfg.logger)  # a missing extra fails before any case is trained
    cfg = cfg.sized()
    out = Path(cfg.out)
    check_folder_path(out)
    make_folder(out)
    configs = case_configs(cfg)
    todo = {n: c for n, c in configs.items() if cfg.force or not is_complete(out / n)}
    skipped = sorted(set(configs) - set(todo))
    if skipped:
        print(f"already complete, kept: {', '.join(skipped)} (pass --force to retrain)")
    timings_path = out / TIMINGS_JSON
    timings = json.loads(timings_path.read_text()) if timings_path.is_file() else {}
    workers = cfg.workers or min(os.cpu_count() or 1, 4)
    if todo:
        names = list(todo)
        t_train = time.perf_counter()
        try:
            train_many(
                [todo[n] for n in names],
                [out / n for n in names],
                cfg.progress,
                desc="reproduce",
                checkpoints=Checkpointing(out, 0, CHECKPOINT_MINUTES),
                workers=workers,
            )
        except KeyboardInterrupt:
            raise interrupted("cases", "reproduce") from None
        cases = "case" if len(names) == 1 else "cases"
        timings[f"training {len(names)} {cases}, wall clock ({workers} workers)"] = round(
            time.perf_counter() - t_train, 1
        )
        for stale in (OPTIMALITY_CSV, CERTAINTY_CSV):  # stale once any case is retrained
            (out / stale).unlink(missing_ok=True)
    for study in STUDIES:
        if not getattr(cfg, study.flag):
            continue
        t_study = time.perf_counter()
        try:
            trained = study.run(cfg, out, workers)
        except KeyboardInterrupt:
            raise interrupted(study.kept, "reproduce") from None
        if trained:
            timings[study.label.format(n=trained)] = round(time.perf_counter() - t_study, 1)
    t0 = time.perf_counter()
    timings_path.write_text(json.dumps(timings, indent=2, sort_keys=True) + "\n")
    path = render_report(out, episodes=cfg.optimality_episodes)
    print(f"report: {path} (figures and report took {time.perf_counter() - t0:.0f} s)")
    settings = {k: v for k, v in cfg.__dict__.items() if k not in ("logger", "logger_dir")}
    logs = log_reproduction(out, cfg.logger, cfg.logger_dir, settings)
    if logs is not None:
        print(f"{cfg.logger} logs: {logs}")
    return path
