"""`kshare sweep`: train a grid of TrainConfig values and tabulate and plot its measures.

    kshare sweep --set p=0.05,0.09,0.2 --set eta=0.5,0.9 --case 6 --runs 16 --trials 300 \
        --out DIR

Each `--set FIELD=v1,v2,...` sweeps one TrainConfig field (values parsed with the field's
type; `none` leaves case or learner to its default; a list holding `|` is split on `|`
instead, for agents and groups whose values hold commas). The grid is the product of the sets; every
other field is the flag's value, as in `kshare run`. All points train through
`trainers.run.train_many`, which batches the points that can share one tensor program.

DIR gets:
    {field}={value},{field}={value}/   one run folder per point (values made file-safe)
    sweep.csv                          one row per point and run: the swept fields, run,
                                       early_gain, final_gain, trials_to_plateau,
                                       plateau_censored, steps_to_plateau, folder
    sweep_{field}.png                  per swept field: the three measures against the value,
                                       mean with a 95% bootstrap band over runs, one line per
                                       combination of the other swept fields

Measures per run (`kshare_torch.analysis.stats.point_measures`): early_gain and final_gain
are the means over agents;
trials_to_plateau (and steps_to_plateau, in real steps) are summed over agents, with
plateau_censored the agents that never reach their level (they count all their trials).
A sweep has no case 1 reference, so each point's plateau level is its own: per agent 90% of
the point's final gain, mean over runs (`stats.plateau_levels` on the point's own gains).
Trials to plateau thus says how soon a point settles, not how good it settles at; read it
together with final_gain.

A second call keeps the points whose folders are complete (with the same settings) and
trains the rest; --force retrains every point.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import os
import re
import types
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import pandas as pd

from envs.maps import MapError
from kshare_torch.analysis.stats import point_measures
from kshare_torch.learners import registry
from kshare_torch.runs import FILES, is_complete, load_run
from trainers.checkpoint import Checkpointing
from trainers.config import ConfigError, ResolvedConfig, TrainConfig
from trainers.folders import check_folder_path, check_world, make_folder
from trainers.run import train_many
from trainers.studies.common import matches
from trainers.tracking import check_logger, log_run

CSV = "sweep.csv"
REFUSED = {
    "snapshot_trials": "a tuple of trials; give it as --snapshot-trials for every point",
    "dqn": "the DQN settings; the sweep trains the tabular learners only",
}

Point = tuple[dict[str, Any], ResolvedConfig]
"""The swept fields' values of one grid point and its resolved config."""


def _field_types() -> dict[str, Any]:
    return typing.get_type_hints(TrainConfig)


def _parse_value(name: str, text: str, kind: Any) -> Any:
    """One --set value parsed as the field's type (int, float, str, Literal, optional)."""
    args = typing.get_args(kind)
    if typing.get_origin(kind) in (typing.Union, types.UnionType):
        (kind,) = [a for a in args if a is not type(None)]
        if kind is not str and text.lower() == "none":  # a str keeps "none" (groups none)
            return None
        return _parse_value(name, text, kind)
    if typing.get_origin(kind) is Literal:
        choices = typing.get_args(kind)
        if text not in choices:
            raise ConfigError(f"--set {name}={text}: choose one of {', '.join(choices)}")
        return text
    try:
        if kind is int:
            return int(text)
        if kind is float:
            return float(text)
    except ValueError:
        raise ConfigError(f"--set {name}={text}: not a number ({kind.__name__})") from None
    if kind is str:
        return text
    raise ConfigError(f"--set {name}: this field cannot be swept")


def parse_sets(sets: Sequence[str]) -> dict[str, list[tuple[str, Any]]]:
    """`FIELD=v1,v2,...` texts -> field -> [(value text, parsed value)], in the given order."""
    if not sets:
        raise ConfigError("--set: give at least one, like --set p=0.05,0.2 (FIELD=v1,v2,...)")
    kinds = _field_types()
    out: dict[str, list[tuple[str, Any]]] = {}
    for item in sets:
        name, eq, values = item.partition("=")
        name = name.strip().replace("-", "_")
        if not eq or not name or not values:
            raise ConfigError(f"--set {item}: write FIELD=v1,v2,... (for example p=0.05,0.2)")
        if name in REFUSED:
            raise ConfigError(f"--set {name}: cannot be swept ({REFUSED[name]})")
        if name not in kinds:
            fields = ", ".join(f for f in kinds if f not in REFUSED)
            raise ConfigError(f"--set {name}: not a config field; choose one of {fields}")
        if name in out:
            raise ConfigError(f"--set {name}: given twice; give all its values in one --set")
        texts = [v.strip() for v in values.split("|" if "|" in values else ",")]
        parsed = [(t, _parse_value(name, t, kinds[name])) for t in texts]
        seen = [v for _, v in parsed]
        if any(v == "" for v in seen) or len({repr(v) for v in seen}) != len(seen):
            raise ConfigError(f"--set {item}: each value must be given once and not be empty")
        out[name] = parsed
    return out


def _resolve(base: TrainConfig, values: dict[str, Any], where: str) -> ResolvedConfig:
    try:
        cfg = dataclasses.replace(base, **values).resolved()
        check_world(cfg)
    except (ConfigError, MapError) as err:
        raise ConfigError(f"--set {where}: {err}") from None
    if registry.info(cfg).trains_alone:
        batched = [k for k in registry.selectable() if not registry.info_of(k).trains_alone]
        raise ConfigError(
            f"--set {where}: --learner {cfg.learner}: kshare sweep trains the tabular learners "
            f"({', '.join(batched)}); run {cfg.learner} configs with kshare run"
        )
    return cfg


def grid(base: TrainConfig, sets: Sequence[str]) -> list[Point]:
    """Every point of the grid, resolved and checked (a bad value: ConfigError naming it)."""
    parsed = parse_sets(sets)
    for name, options in parsed.items():  # name the one bad value, before the combinations
        for text, value in options:
            _resolve(base, {name: value}, f"{name}={text}")
    points = []
    for combo in itertools.product(*parsed.values()):
        values = {name: value for name, (_, value) in zip(parsed, combo, strict=True)}
        where = ",".join(f"{n}={t}" for n, (t, _) in zip(parsed, combo, strict=True))
        points.append((values, _resolve(base, values, where)))
    return points


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._+-]", "_", text)


def folder_names(points: Sequence[Point]) -> list[str]:
    """`field=value,field=value` per point, values made file-safe (unique by construction:
    a hash is added where two values map to the same safe text)."""
    names = [
        ",".join(f"{k}={_safe('none' if v is None else str(v))}" for k, v in values.items())
        for values, _ in points
    ]
    for i, name in enumerate(names):
        if names.count(name) > 1:
            text = json.dumps(points[i][0], sort_keys=True, default=str)
            names[i] = f"{name}-{hashlib.sha1(text.encode()).hexdigest()[:8]}"
    return names


def sweep(
    base: TrainConfig,
    sets: Sequence[str],
    out: str | Path,
    force: bool = False,
    progress: bool = True,
    workers: int = 0,
    logger: str = "none",
    logger_dir: str | Path | None = None,
) -> Path:
    """Train the grid `sets` over `base` into `out`; write sweep.csv and the figures.

    Everything is checked (values, maps, the folder) before anything is written. Returns
    `out`.

    Examples:
        >>> sweep(TrainConfig(case=6, runs=4, trials=50), ["p=0.05,0.2", "eta=0.5,0.9"],
        ...       "/tmp/sweep", progress=False)  # doctest: +SKIP
    """
    check_logger(logger)
    out = Path(out)
    points = grid(base, sets)
    names = folder_names(points)
    check_folder_path(out)
    folders = [out / name for name in names]
    done = [not force and is_complete(f) for f in folders]
    for folder, kept, (_, cfg) in zip(folders, done, points, strict=True):
        if kept and not matches(folder, cfg):
            raise ConfigError(
                f"{folder}: holds a finished run with other settings; pass --force to "
                "retrain it or choose another --out"
            )
    make_folder(out)
    todo = [i for i, kept in enumerate(done) if not kept]
    if len(todo) < len(points):
        print(f"{out}: {len(points) - len(todo)} of {len(points)} points are complete; kept")
    if todo:
        for i in todo:
            for name in FILES:
                (folders[i] / name).unlink(missing_ok=True)
        train_many(
            [points[i][1] for i in todo],
            [folders[i] for i in todo],
            progress,
            desc="sweep",
            checkpoints=Checkpointing(out),
            workers=workers or min(os.cpu_count() or 1, 4),
        )
    table = write_table(points, folders, out / CSV)
    for field in points[0][0]:
        save_figure(table, field, list(points[0][0]), out / f"sweep_{field}.png")
    for folder in folders:
        log_run(folder, logger, logger_dir, folder.name)
    return out


def write_table(points: Sequence[Point], folders: Sequence[Path], path: Path) -> pd.DataFrame:
    """sweep.csv: one row per point and run (swept fields first, then run and measures)."""
    frames = []
    for (values, _), folder in zip(points, folders, strict=True):
        m = point_measures(load_run(folder))
        for i, (k, v) in enumerate(values.items()):
            m.insert(i, k, "none" if v is None else v)
        m["folder"] = folder.name
        frames.append(m)
    table = pd.concat(frames, ignore_index=True)
    table.to_csv(path, index=False)
    return table


def save_figure(table: pd.DataFrame, field: str, swept: Sequence[str], path: Path) -> None:
    """sweep_{field}.png: the three measures against `field`'s value, mean over runs with a
    95% bootstrap band, one line per combination of the other swept fields
    (`kshare_torch.report.figures.sweep_figure`, which the sensitivity study shares)."""
    # matplotlib loads only when a figure is drawn
    import matplotlib.pyplot as plt

    from kshare_torch.report.figures import sweep_figure

    fig = sweep_figure(table, field, swept)
    fig.savefig(path, dpi=110)
    plt.close(fig)
