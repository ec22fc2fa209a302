"""`kshare reproduce`: the paper's cases 1-9 (plus step against trial mode), the sensitivity
study of p, eta and H (cases 3 and 6), claim 5 under the open readings of the update
(cases 1, 3 and 6), the share-delay study (cases 6 and 5, trainers/studies/share_delay.py), figures,
report."""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from kshare_torch.runs import is_complete
from trainers.checkpoint import Checkpointing
from trainers.config import ConfigError, ResolvedConfig, TrainConfig, default_snapshots
from trainers.run import Interrupted, make_folder, train_many
from trainers.tracking import Logger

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
}
"""--quick: enough to see every part work; its numbers are not the paper's experiment."""
CHECKPOINT_MINUTES = 3.0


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
    """Also run the sensitivity study, cases 3 and 6, one field at a time: p 0.05, 1/11, 0.2,
    0.5; eta 0.5, 0.7, 0.9, 0.99; H 10, 25, 50, 100 (folders under --out/sensitivity; about
    2 min at the default size here)."""
    sensitivity_runs: int = 16
    """Runs per point of the sensitivity study (at most --runs)."""
    sensitivity_trials: int = 300
    """Real trials per agent at each point of the sensitivity study (at most --trials)."""
    readings: bool = True
    """Also run claim 5's study of the open readings: cases 1, 3 and 6 under Table 3's alpha =
    0.5, alpha = 0.1, the visits step size 1/n and n^-0.7, and the expected backup, with Q
    snapshots, scored by exact policy evaluation (folders under --out/readings; about 2 min
    at the default size here with the fused engine)."""
    readings_runs: int = 16
    """Runs per reading and case of the readings study (at most --runs)."""
    readings_trials: int = 300
    """Real trials per agent in the readings study (at most --trials)."""
    share_delay: bool = True
    """Also run the share-delay study (issue 14): cases 6 and 5 with the group's model
    exchanged every K = 1, 10, 100, 1000, 10^4 and 10^5 ticks, and never (each agent alone),
    against one plateau level per case, the K = 1 arm's (folders under --out/share_delay;
    trainers/studies/share_delay.py; `kshare share-delay` runs it alone; about 7 min at the default
    size here, most of it the K = 10^5 arms)."""
    share_delay_runs: int = 16
    """Runs per case and arm of the share-delay study (at most --runs)."""
    share_delay_trials: int = 300
    """Real trials per agent in the share-delay study (at most --trials)."""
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


SENSITIVITY_CASES = (3, 6)
SENSITIVITY_VALUES: dict[str, tuple[float, ...]] = {
    "p": (0.05, 1 / 11, 0.2, 0.5),
    "eta": (0.5, 0.7, 0.9, 0.99),
    "horizon": (10, 25, 50, 100),
}
"""The values of each field in the sensitivity study, around the defaults: Table 3's
eta = 0.9, and p = 1/11 and H = 50 (the paper gives neither, SPEC 4). One field varies at a
time, the others keep their defaults."""
SENSITIVITY_DIR = "sensitivity"
SENSITIVITY_JSON = "sensitivity.json"


def sensitivity_points(cfg: ReproduceConfig) -> tuple[dict[str, ResolvedConfig], list[dict]]:
    """The sensitivity study's run folders and its points.

    Returns (folder -> resolved config, one folder per distinct config: the defaults are
    one folder, "case6/base", shared by the three fields), and the points in table order:
    {"case", "field", "value", "default", "folder"}, folders relative to --out/sensitivity.
    Each field's values go through `kshare sweep`'s parser and checks (`sweep.grid`).
    """
    from trainers.studies import sweep

    base = TrainConfig(
        runs=min(cfg.sensitivity_runs, cfg.runs),
        trials=min(cfg.sensitivity_trials, cfg.trials),
        seed=cfg.seed,
        device=cfg.device,
        step_cap=cfg.step_cap,
        engine=cfg.engine,
    )
    folders: dict[str, ResolvedConfig] = {}
    points = []
    for case in SENSITIVITY_CASES:
        case_base = dataclasses.replace(base, case=case)
        for field, values in SENSITIVITY_VALUES.items():
            default = getattr(case_base, field)
            texts = ",".join(repr(v) for v in values)
            for (point, resolved), name in zip(
                grid := sweep.grid(case_base, [f"{field}={texts}"]),
                sweep.folder_names(grid),
                strict=True,
            ):
                value = point[field]
                is_default = value == default
                folder = f"case{case}/" + ("base" if is_default else name)
                folders[folder] = resolved
                points.append(
                    {
                        "case": f"case{case}",
                        "field": field,
                        "value": value,
                        "default": is_default,
                        "folder": folder,
                    }
                )
    return folders, points


def _train_missing(folders: dict, root: Path, cfg, desc: str, workers: int) -> list[str]:
    """Train the study's folders (name -> config) that are not complete with the same
    settings (all with --force) in one batched call; returns their names."""
    from trainers.studies import sweep

    todo = [
        f
        for f, c in folders.items()
        if cfg.force or not (is_complete(root / f) and sweep._matches(root / f, c))
    ]
    if todo:
        make_folder(root)
        train_many(
            [folders[f] for f in todo],
            [root / f for f in todo],
            cfg.progress,
            desc=desc,
            checkpoints=Checkpointing(root, 0, CHECKPOINT_MINUTES),
            workers=workers,
        )
    return todo


def run_sensitivity(cfg: ReproduceConfig, out: Path, workers: int) -> int:
    """Train the sensitivity study's missing folders under out/sensitivity (all in one
    `train_many` call, so points batch and share the cores), then write its table
    (`sensitivity.csv`: one row per point and run, `kshare sweep`'s measures) and
    `sensitivity.json` (sizes, values, defaults). Returns how many folders it trained."""
    import pandas as pd

    from kshare_torch.report import SENSITIVITY_CSV
    from trainers.studies import sweep

    root = out / SENSITIVITY_DIR
    folders, points = sensitivity_points(cfg)
    todo = _train_missing(folders, root, cfg, "sensitivity", workers)
    measures = {f: sweep.point_measures(root / f) for f in folders}
    rows = [
        measures[pt["folder"]].assign(**{k: pt[k] for k in ("case", "field", "value", "default")})
        for pt in points
    ]
    table = pd.concat(rows, ignore_index=True)
    first = ["case", "field", "value", "default"]
    table = table[first + [c for c in table.columns if c not in first]]
    make_folder(root)
    table.to_csv(root / SENSITIVITY_CSV, index=False)
    any_cfg = next(iter(folders.values()))
    (root / SENSITIVITY_JSON).write_text(
        json.dumps(
            {
                "cases": [f"case{c}" for c in SENSITIVITY_CASES],
                "values": {k: list(v) for k, v in SENSITIVITY_VALUES.items()},
                "defaults": {k: getattr(TrainConfig(), k) for k in SENSITIVITY_VALUES},
                "runs": any_cfg.runs,
                "trials": any_cfg.trials,
                "step_cap": any_cfg.step_cap,
                "folders": len(folders),
            },
            indent=2,
        )
        + "\n"
    )
    return len(todo)


READINGS: dict[str, tuple[str, dict]] = {
    "alpha0.5": ("Table 3: alpha = 0.5, sampled backup (the paper's setting)", {}),
    "alpha0.1": ("alpha = 0.1, sampled backup", {"alpha": 0.1}),
    "visits": ("alpha_n = min(0.5, 1/n(s,a)), sampled backup", {"alpha_schedule": "visits"}),
    "visits0.7": (
        "alpha_n = min(0.5, n(s,a)^-0.7), sampled backup",
        {"alpha_schedule": "visits", "alpha_power": 0.7},
    ),
    "expected": ("alpha = 0.5, expected backup of eq. 16", {"backup": "expected"}),
}
"""Claim 5's readings (issue 15): folder name -> (words, the config fields it sets)."""
READING_CASES = (1, 3, 6)
READINGS_DIR = "readings"
READINGS_JSON = "readings.json"
READING_SNAPSHOTS = (1, 2, 5, 10, 20, 50, 100, 200, 300, 500)
"""Trials at which the readings study snapshots Q (those within its budget, and its last)."""


def reading_snapshots(trials: int) -> tuple[int, ...]:
    return tuple(sorted({t for t in READING_SNAPSHOTS if t <= trials} | {trials}))


def reading_configs(cfg: ReproduceConfig) -> dict[str, ResolvedConfig]:
    """Folder (relative to --out/readings) -> resolved config of the readings study. The
    expected backup leaves case 1 out: Q-learning has no imaginary update, so there it is
    the sampled reading's run (alpha0.5/case1) exactly."""
    trials = min(cfg.readings_trials, cfg.trials)
    base = dict(
        runs=min(cfg.readings_runs, cfg.runs),
        trials=trials,
        seed=cfg.seed,
        device=cfg.device,
        step_cap=cfg.step_cap,
        engine=cfg.engine,
        q_snapshot_trials=reading_snapshots(trials),
    )
    out = {}
    for name, (_, fields) in READINGS.items():
        for case in READING_CASES:
            if fields.get("backup") == "expected" and case == 1:
                continue
            out[f"{name}/case{case}"] = TrainConfig(case=case, **base, **fields).resolved()
    return out


def run_readings(cfg: ReproduceConfig, out: Path, workers: int) -> int:
    """Train the readings study's missing folders under out/readings (one `train_many`
    call), then write its table (`readings.csv`: V_pi/V* per reading, case, run, agent and
    snapshot trial, `kshare_torch.analysis.optimality.snapshot_value_ratios`) and `readings.json`
    (sizes and the readings' words). Returns how many folders it trained."""
    import pandas as pd

    from kshare_torch.analysis.optimality import snapshot_value_ratios
    from kshare_torch.report import READINGS_CSV
    from kshare_torch.runs import load_run

    root = out / READINGS_DIR
    folders = reading_configs(cfg)
    todo = _train_missing(folders, root, cfg, "readings", workers)
    if todo or not (root / READINGS_CSV).is_file():
        parts = []
        for f in folders:
            reading, case = f.split("/")
            parts.append(
                snapshot_value_ratios(load_run(root / f)).assign(reading=reading, case=case)
            )
        table = pd.concat(parts, ignore_index=True)
        first = ["reading", "case"]
        table = table[first + [c for c in table.columns if c not in first]]
        table.to_csv(root / READINGS_CSV, index=False)
    any_cfg = next(iter(folders.values()))
    (root / READINGS_JSON).write_text(
        json.dumps(
            {
                "readings": {k: v[0] for k, v in READINGS.items()},
                "cases": [f"case{c}" for c in READING_CASES],
                "runs": any_cfg.runs,
                "trials": any_cfg.trials,
                "step_cap": any_cfg.step_cap,
                "snapshot_trials": list(any_cfg.q_snapshot_trials),
                "engines": {f: c.engine for f, c in folders.items()},
            },
            indent=2,
        )
        + "\n"
    )
    return len(todo)


def _studies() -> list[tuple[str, Callable, str, str]]:
    """The studies after the cases, in order: (the ReproduceConfig flag that runs it, its
    function (cfg, out, workers) -> folders trained, what an interruption keeps, its
    timings.json label with {n} for the folders trained)."""
    from trainers.studies.share_delay import run_share_delay

    return [
        ("sensitivity", run_sensitivity, "sensitivity points",
         "sensitivity study, training {n} run folders, wall clock"),
        ("readings", run_readings, "readings folders",
         "readings study (claim 5), training {n} run folders and scoring their Q snapshots, "
         "wall clock"),
        ("share_delay", run_share_delay, "share-delay folders",
         "share-delay study (issue 14), training {n} run folders, wall clock"),
    ]  # fmt: skip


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
            raise Interrupted(
                "interrupted; finished cases and the last checkpoint are kept: "
                "run the same kshare reproduce command to continue"
            ) from None
        timings[f"training {len(names)} cases, wall clock ({workers} workers)"] = round(
            time.perf_counter() - t_train, 1
        )
        (out / OPTIMALITY_CSV).unlink(missing_ok=True)  # stale once any case is retrained
    for flag, run_study, kept, label in _studies():
        if not getattr(cfg, flag):
            continue
        t_study = time.perf_counter()
        try:
            trained = run_study(cfg, out, workers)
        except KeyboardInterrupt:
            raise Interrupted(
                f"interrupted; finished {kept} and the last checkpoint are kept: "
                "run the same kshare reproduce command to continue"
            ) from None
        if trained:
            timings[label.format(n=trained)] = round(time.perf_counter() - t_study, 1)
    t0 = time.perf_counter()
    timings_path.write_text(json.dumps(timings, indent=2, sort_keys=True) + "\n")
    path = render_report(out, episodes=cfg.optimality_episodes)
    print(f"report: {path} (figures and report took {time.perf_counter() - t0:.0f} s)")
    settings = {k: v for k, v in cfg.__dict__.items() if k not in ("logger", "logger_dir")}
    logs = log_reproduction(out, cfg.logger, cfg.logger_dir, settings)
    if logs is not None:
        print(f"{cfg.logger} logs: {logs}")
    return path
