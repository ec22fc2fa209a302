"""`kshare reproduce`: the paper's cases 1-9 (plus step against trial mode), figures, report."""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

from kshare_torch.runs import is_complete
from trainers.checkpoint import Checkpointing
from trainers.config import ConfigError, ResolvedConfig, TrainConfig, default_snapshots
from trainers.run import Interrupted, make_folder, train_many
from trainers.tracking import Logger

QUICK = {"runs": 4, "trials": 30, "step_cap": 500}
"""--quick: enough to see every part work; its numbers are not the paper's experiment."""
CHECKPOINT_MINUTES = 3.0


@dataclass(frozen=True)
class ReproduceConfig:
    """The paper's experiments: every case, one folder each, then figures and REPORT.md."""

    runs: int = 64
    """Independent runs per case (64: about 2.5 min here with the fused engine; twice the 32 the
    torch engine could afford, for tighter intervals on claims 3 and 4)."""
    trials: int = 500
    """Real trials per agent."""
    out: Path = Path("results")
    """Results folder: one run folder per case, figures/, REPORT.md."""
    seed: int = 0
    """Seed of the random streams (run r of every case shares its streams: common numbers)."""
    quick: bool = False
    """A small version (4 runs x 30 trials, step cap 500) that shows every part working."""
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
    optimality_episodes: int = 200
    """Monte Carlo trials per (case, run, agent) for the epsilon-greedy gains of the report."""
    progress: bool = True
    """Show a progress bar."""
    logger: Logger = "none"
    """Send every case and the claims' verdicts to a TorchRL logger, after the report."""
    logger_dir: Path | None = None
    """Where the logger writes (default: --out/logs)."""

    def sized(self) -> ReproduceConfig:
        if not self.quick:
            return self
        return ReproduceConfig(**{**self.__dict__, **QUICK})


EARLY_SNAPSHOTS = (1, 3, 10)
"""Visit snapshots early enough that Fig. 13 shows the model being built from one, two or
four sides (issue 15); the usual 5%, 20% and 100% of the trials come on top."""


def reproduce_snapshots(trials: int) -> tuple[int, ...]:
    """The trials at which `kshare reproduce` snapshots visit counts."""
    return tuple(
        sorted({t for t in EARLY_SNAPSHOTS if t <= trials} | set(default_snapshots(trials)))
    )


def case_configs(cfg: ReproduceConfig) -> dict[str, ResolvedConfig]:
    """Folder name -> resolved config, for every case the report reads."""
    base = dict(
        runs=cfg.runs,
        trials=cfg.trials,
        seed=cfg.seed,
        device=cfg.device,
        step_cap=cfg.step_cap,
        engine=cfg.engine,
        snapshot_trials=reproduce_snapshots(cfg.trials),
    )
    cases = {f"case{c}": TrainConfig(case=c, **base) for c in range(1, 10)}
    if cfg.trial_mode:
        for c in (3, 6):
            cases[f"case{c}_trial"] = TrainConfig(case=c, mode="trial", **base)
    return {name: c.resolved() for name, c in cases.items()}


def reproduce(cfg: ReproduceConfig) -> Path:
    """Train what is missing, then write figures and REPORT.md into cfg.out."""
    from kshare_torch.report import OPTIMALITY_CSV, TIMINGS_JSON, render_report
    from trainers.tracking import check_logger, log_reproduction

    check_logger(cfg.logger)  # a missing extra fails before any case is trained
    cfg = cfg.sized()
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: exists and is not a folder; choose another path")
    make_folder(out)
    configs = case_configs(cfg)
    todo = {n: c for n, c in configs.items() if cfg.force or not is_complete(out / n)}
    skipped = sorted(set(configs) - set(todo))
    if skipped:
        print(f"already complete, kept: {', '.join(skipped)} (pass --force to retrain)")
    timings_path = out / TIMINGS_JSON
    timings = json.loads(timings_path.read_text()) if timings_path.is_file() else {}
    if todo:
        names = list(todo)
        t_train = time.perf_counter()
        try:
            workers = cfg.workers or min(os.cpu_count() or 1, 4)
            train_many(
                [todo[n] for n in names],
                [out / n for n in names],
                cfg.progress,
                desc="reproduce",
                checkpoints=Checkpointing(out, 0, CHECKPOINT_MINUTES),
                workers=workers,
            )
        except KeyboardInterrupt:
            raise Interrupted(
                "interrupted; finished cases and the last checkpoint are kept: "
                "run the same kshare reproduce command to continue"
            ) from None
        timings[f"training {len(names)} cases, wall clock ({workers} workers)"] = round(
            time.perf_counter() - t_train, 1
        )
        (out / OPTIMALITY_CSV).unlink(missing_ok=True)  # stale once any case is retrained
    t0 = time.perf_counter()
    timings_path.write_text(json.dumps(timings, indent=2, sort_keys=True) + "\n")
    path = render_report(out, episodes=cfg.optimality_episodes)
    print(f"report: {path} (figures and report took {time.perf_counter() - t0:.0f} s)")
    settings = {k: v for k, v in cfg.__dict__.items() if k not in ("logger", "logger_dir")}
    logs = log_reproduction(out, cfg.logger, cfg.logger_dir, settings)
    if logs is not None:
        print(f"{cfg.logger} logs: {logs}")
    return path
