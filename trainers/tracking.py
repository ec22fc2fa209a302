"""Experiment tracking: a finished run folder (or results folder) sent to a TorchRL logger.

Everything is read back from the folders after training, so trials.csv stays the source of
truth and a tracker only ever holds a copy of it.

Tags (step = trial index, 0-based as in trials.csv; agents numbered from 1 as in the paper):
    {gain,steps,coverage,imaginary_steps}/mean      mean over runs and agents
    {gain,steps,coverage,imaginary_steps}/agent{k}  mean over runs, agent k
    claims/{1a,1b,...} and claims/{1,...}           1 holds, 0 not shown, -1 contradicted
                                                    (kshare reproduce; parts not evaluated
                                                    are left out)
    text "verdicts"                                 the claim table, in markdown

Examples:
    >>> log_run("runs/case6__seed0__20250101-120000", "csv")  # doctest: +SKIP
"""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path
from typing import Any, Literal, get_args

import pandas as pd

from kshare_torch.analysis.claims import claim_verdicts, evaluate_claims
from kshare_torch.report import load_results
from kshare_torch.report.layout import OPTIMALITY_CSV
from kshare_torch.runs import load_run
from trainers.config import ConfigError

Logger = Literal["none", "csv", "tensorboard", "wandb", "mlflow"]
"""--logger: a TorchRL logger; tensorboard, wandb and mlflow are optional extras."""
LOGGERS = get_args(Logger)
METRICS = ("gain", "steps", "coverage", "imaginary_steps")
EXTRA = {"tensorboard": "tensorboard", "wandb": "wandb", "mlflow": "mlflow"}
"""Logger kind -> the module its optional extra installs (csv needs nothing beyond torchrl)."""


def check_logger(kind: str) -> None:
    """Raise ConfigError for an unknown kind or a missing extra; call it before training."""
    if kind not in LOGGERS:
        raise ConfigError(f"--logger {kind}: choose one of {', '.join(LOGGERS)}")
    module = EXTRA.get(kind)
    if module is not None and importlib.util.find_spec(module) is None:
        raise ConfigError(f"--logger {kind}: needs the {kind} extra; pip install -e .[{kind}]")


def make_logger(kind: str, logger_dir: str | Path, name: str):
    """A TorchRL logger writing experiment `name` under `logger_dir` (None for "none")."""
    check_logger(kind)
    if kind == "none":
        return None
    from torchrl.record.loggers import get_logger  # torchrl's loggers load only when used

    logger_dir = Path(logger_dir)
    if kind == "mlflow":
        # MLflow's plain-file store is retired (it refuses to open unless told to): the
        # runs go to a SQLite file in logger_dir, their artifacts beside it.
        from torchrl.record.loggers.mlflow import MLFlowLogger

        logger_dir.mkdir(parents=True, exist_ok=True)
        root = logger_dir.resolve()
        return MLFlowLogger(exp_name=name, tracking_uri=mlflow_uri(logger_dir),
                            artifact_location=(root / "artifacts").as_uri())  # fmt: skip
    if kind in ("csv", "tensorboard"):
        # The logs are a copy of the folder, so a rerun replaces its experiment whole:
        # the CSV logger appends, and a second copy would double every point.
        shutil.rmtree(logger_dir / name, ignore_errors=True)
    logger_dir.mkdir(parents=True, exist_ok=True)
    return get_logger(kind, str(logger_dir), name)


def mlflow_uri(logger_dir: str | Path) -> str:
    """The MLflow tracking URI of a --logger-dir: its SQLite file (`mlflow ui
    --backend-store-uri` takes it)."""
    return f"sqlite:///{(Path(logger_dir).resolve() / 'mlflow.db')}"


def trial_scalars(trials) -> dict[str, list[tuple[int, float]]]:
    """Tag -> [(trial, value)] from a trials table (columns of kshare_torch.runs)."""
    out = {}
    for metric in METRICS:
        mean = trials.groupby("trial")[metric].mean()
        out[f"{metric}/mean"] = [(int(t), float(v)) for t, v in mean.items()]
        per_agent = trials.groupby(["agent", "trial"])[metric].mean()
        for (agent, t), v in per_agent.items():
            out.setdefault(f"{metric}/agent{int(agent) + 1}", []).append((int(t), float(v)))
    return out


def hparams(config: dict) -> dict[str, Any]:
    """config.json flattened to what every tracker accepts: nested keys joined by '.', lists
    and None as JSON text (TensorBoard's hparams take only numbers, text and bools)."""
    out = {}
    for key, value in config.items():
        if isinstance(value, dict):
            out.update({f"{key}.{k}": v for k, v in hparams(value).items()})
        elif isinstance(value, bool | int | float | str):
            out[key] = value
        else:
            out[key] = json.dumps(value, default=str)
    return out


def _send_run(logger, run) -> None:
    for tag, points in trial_scalars(run.trials).items():
        for step, value in points:
            logger.log_scalar(tag, value, step=step)
    logger.log_hparams(hparams(run.config))


def _log_text(logger, tag: str, text: str) -> None:
    # The Logger base class has no text method; each backend spells it its own way.
    if hasattr(logger, "log_str"):
        logger.log_str(tag, text)
    elif hasattr(logger.experiment, "add_text"):  # CSV and TensorBoard
        logger.experiment.add_text(tag, text, global_step=0)
    else:  # MLflow
        import mlflow  # an optional extra

        mlflow.log_text(text, f"{tag}.md")


def _close(logger, kind: str) -> None:
    # Flush now: the TensorBoard writer otherwise buffers until it is garbage-collected.
    logger.close()
    if kind == "mlflow":  # its run is still the active one after close
        import mlflow  # an optional extra

        mlflow.end_run()


def log_run(
    folder: str | Path, kind: str, logger_dir: str | Path | None = None, name: str | None = None
) -> Path | None:
    """Log a complete run folder: per-trial scalars and config.json as hyperparameters.

    logger_dir defaults to the folder's logs/, name to the folder's name. Returns the
    experiment's folder for csv and tensorboard, logger_dir for wandb (its wandb/ folder)
    and mlflow (its mlflow.db), None for "none".
    """
    if kind == "none":
        return None
    folder = Path(folder)
    run = load_run(folder)
    logger_dir = Path(logger_dir) if logger_dir is not None else folder / "logs"
    name = name or folder.name
    logger = make_logger(kind, logger_dir, name)
    _send_run(logger, run)
    _close(logger, kind)
    return logger_dir / name if kind in ("csv", "tensorboard") else logger_dir


def claim_scalars(claims) -> dict[str, float]:
    """claims/{label} and claims/{number} -> 1.0 holds, 0.0 not shown, -1.0 contradicted;
    not evaluated: left out."""
    score = {"holds": 1.0, "not shown": 0.0, "contradicted": -1.0}
    out = {f"claims/{c.label}": score[c.verdict] for c in claims if c.verdict in score}
    out.update({f"claims/{n}": score[v] for n, v in claim_verdicts(claims).items() if v in score})
    return out


def verdict_table(claims) -> str:
    """The claims as a markdown table, the same verdicts REPORT.md shows."""
    rows = ["| claim | verdict | estimate [95% CI] | statement |", "|---|---|---|---|"]
    for c in claims:
        rows.append(
            f"| {c.label} | {c.verdict} | {c.estimate:.3g} [{c.low:.3g}, {c.high:.3g}] | {c.text} |"
        )
    return "\n".join(rows)


def log_reproduction(
    results_dir: str | Path,
    kind: str,
    logger_dir: str | Path | None = None,
    settings: dict | None = None,
) -> Path | None:
    """Log a `kshare reproduce` results folder: one experiment per case folder (named after
    it, so a tracker overlays the cases' curves) and one named "claims" with the verdicts.

    settings (the reproduce flags) become the claims experiment's hyperparameters.
    Returns logger_dir (default results_dir/logs), or None for "none".
    """
    if kind == "none":
        return None
    results_dir = Path(results_dir)
    logger_dir = Path(logger_dir) if logger_dir is not None else results_dir / "logs"
    runs = load_results(results_dir)
    for name, run in runs.items():
        logger = make_logger(kind, logger_dir, name)
        _send_run(logger, run)
        _close(logger, kind)
    csv = results_dir / OPTIMALITY_CSV
    # The same inputs as the report's, so the logged verdicts are REPORT.md's.
    claims = evaluate_claims(runs, pd.read_csv(csv) if csv.is_file() else None)
    logger = make_logger(kind, logger_dir, "claims")
    for tag, value in claim_scalars(claims).items():
        logger.log_scalar(tag, value, step=0)
    _log_text(logger, "verdicts", verdict_table(claims))
    if settings:
        logger.log_hparams(hparams(settings))
    _close(logger, kind)
    return logger_dir
