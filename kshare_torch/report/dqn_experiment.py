"""The DQN experiment's analysis: DQN.md, dqn_gain.png and dqn_experiment.json.

`dqn_report(out)` reads the three run folders that `trainers.studies.dqn_experiment.dqn_experiment`
writes (CASES: neural Q-learning without a model, with the model alone, with the model
shared by all agents) and answers whether sharing speeds up the DQN learner, and claims 1
and 3 of SPEC 6. It reads the folders only, so it can be rerun.

Nothing here is a second copy of the paper's analysis: the measures are
`kshare_torch.analysis.stats`', every verdict is `kshare_torch.analysis.claims.compare_runs`'
rule (the claims are `claims.Claim`s), the figure is `kshare_torch.report.figures.gain_figure`
and the tables are `kshare_torch.report.markdown`'s. What is the experiment's own: its case
names, its shorter early and plateau windows (the budgets are short) and the plateau level
from dqn_q (it has no case 1).

Examples:
    >>> import numpy as np
    >>> runs = np.arange(4.0)
    >>> m = {k: {"early_gain": runs, "plateau_sum": 100 + runs, "steps": 1000 + runs}
    ...      for k in CASES}
    >>> lines = sharing_section(m)
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from kshare_torch.analysis import claims, stats
from kshare_torch.report import layout
from kshare_torch.report import markdown as md
from kshare_torch.runs import load_run

CASES = ("dqn_q", "dqn_model", "dqn_shared")
"""The experiment's cases, in report order: no model (p = 1), the model alone, the model
shared by all agents. dqn_q sets the plateau levels."""

SHARING_PAIRS = (("dqn_shared", "dqn_model"), ("dqn_shared", "dqn_q"), ("dqn_model", "dqn_q"))
SHARING_MEASURES = (
    ("early_gain", "early gain", True),
    ("plateau_sum", "summed trials to plateau", False),
    ("steps", "real steps for all trials", False),
)
"""(key, name, higher is faster) of the three speed measures of the sharing section."""

CLAIMS = (
    (1, "a", "model fewer trials to plateau than no model (sum over agents)", "plateau_sum",
     "dqn_model", "dqn_q", "below"),
    (1, "b", "model early gain above no model", "early_gain", "dqn_model", "dqn_q", "above"),
    (1, "c", "model final gain at least no model's (CI above -5% of it)", "final_gain",
     "dqn_model", "dqn_q", "noninf"),
    (3, "a", "shared fewer trials to plateau than alone", "plateau_sum", "dqn_shared",
     "dqn_model", "below"),
    (3, "b", "shared early gain above alone", "early_gain", "dqn_shared", "dqn_model", "above"),
)  # fmt: skip
"""Claims 1 and 3 of SPEC 6 for the DQN learner (for 3 only its endpoints, alone against all
shared): (number, part, text, measure, case A, case B, direction of `claims.compare_runs`)."""


def windows(trials: int) -> tuple[int, int]:
    """(early-gain trials, plateau window) for a budget of `trials`: SPEC 5's 50 and 20, but
    at most a third of the trials."""
    third = max(1, trials // 3)
    return min(stats.EARLY_TRIALS, third), min(stats.PLATEAU_WINDOW, third)


def case_measures(run, levels: np.ndarray, n_early: int, window: int) -> dict[str, np.ndarray]:
    """Per-run [R] measures of one case, named as in `stats.run_measures`: early_gain,
    final_gain (means over agents), plateau_sum, plateau_censored (sums over agents, against
    `levels` [A] with a trailing `window`), and steps (real steps over all trials, summed
    over agents)."""
    g = stats.gain_matrix(run.trials)
    n, censored = stats.trials_to_plateau(g, levels, window)
    return {
        "early_gain": stats.early_gain(g, n_early).mean(1),
        "final_gain": stats.final_gain(g).mean(1),
        "plateau_sum": n.sum(1).astype(float),
        "plateau_censored": censored.sum(1),
        "steps": stats.metric_matrix(run.trials, "steps").sum((1, 2)).astype(float),
    }


def _speedup(a: np.ndarray, b: np.ndarray, higher_is_faster: bool) -> tuple[str, str, int]:
    """Difference mean(a) - mean(b) over runs, its CI, the change in % of mean(b), and the
    verdict: +1 significantly faster, -1 significantly slower, 0 no significant difference
    (the two-sided 95% interval lies above 0, below 0, or holds 0)."""
    est, lo, hi = stats.bootstrap_diff_ci(a, b)
    side = stats.interval_direction((est, lo, hi))
    faster, slower = (side > 0, side < 0) if higher_is_faster else (side < 0, side > 0)
    base = float(np.mean(b))
    pct = f"{100 * est / abs(base):+.0f}%" if base != 0 else "n/a"
    return f"{est:+.3f} [{lo:+.3f}, {hi:+.3f}]", pct, 1 if faster else -1 if slower else 0


def sharing_section(
    measures: Mapping[str, Mapping[str, np.ndarray]], pairs=SHARING_PAIRS
) -> list[str]:
    """Markdown: does sharing (and the model) speed up the DQN learner, by how much?

    measures[case] holds per-run arrays [R]: early_gain (mean gain of the early trials,
    higher is faster), plateau_sum (summed trials to plateau, lower is faster) and steps
    (real steps over all trials, summed over agents, lower is faster). Every verdict comes
    from the paired 95% bootstrap interval over runs; nothing is typed in.
    """
    words = {1: "faster", -1: "slower", 0: "no significant difference"}
    rows = []
    headline = {}
    for a, b in pairs:
        verdicts = []
        for key, name, higher in SHARING_MEASURES:
            diff, pct, v = _speedup(measures[a][key], measures[b][key], higher)
            verdicts.append(v)
            rows.append(
                [
                    f"{a} vs {b}",
                    name,
                    f"{np.mean(measures[a][key]):.3f}",
                    f"{np.mean(measures[b][key]):.3f}",
                    diff,
                    pct,
                    words[v],
                ]
            )
        headline[(a, b)] = verdicts
    out = []
    for (a, b), v in headline.items():
        n_fast, n_slow = v.count(1), v.count(-1)
        if n_fast and not n_slow:
            verdict = f"**{a} learns faster than {b}** ({n_fast} of 3 measures significant)"
        elif n_slow and not n_fast:
            verdict = f"**{a} learns slower than {b}** ({n_slow} of 3 measures significant)"
        elif n_fast and n_slow:
            verdict = f"**mixed**: {a} is faster on {n_fast} and slower on {n_slow} of 3 measures"
        else:
            verdict = f"**no significant difference** between {a} and {b} on any measure"
        out.append(f"- {verdict}.")
    header = ["A vs B", "measure", "A", "B", "A - B [95% CI]", "change", "verdict"]
    return [
        "Verdicts (95% paired bootstrap intervals over runs; 'change' is A - B in % of "
        "|B|; early gain: higher is faster, trials to plateau and real steps: lower is "
        "faster):",
        "",
        *out,
        "",
        md.table(header, rows),
        "",
    ]


def dqn_claims(measures: Mapping[str, Mapping[str, np.ndarray]]) -> list[claims.Claim]:
    """CLAIMS tested on the experiment's measures, by the paper's claims' rules."""
    return [
        claims.compare_claim(
            number, part, text, measures, key, a, b, direction, n_boot=2000, seed=0
        )
        for number, part, text, key, a, b, direction in CLAIMS
    ]


def _claims_table(tested: list[claims.Claim]) -> str:
    return md.table(
        ["claim", "estimate (difference of means over runs)", "95% bootstrap CI", "verdict"],
        [
            [
                f"{c.label}: {c.text}",
                f"{c.estimate:+.3f}",
                f"[{c.low:+.3f}, {c.high:+.3f}]",
                c.verdict,
            ]
            for c in tested
        ],
    )


def dqn_report(out: str | Path) -> Path:
    """DQN.md, dqn_gain.png and dqn_experiment.json from the experiment's three run folders
    in `out` (written by dqn_experiment; this reads them only, so it can be rerun)."""
    # matplotlib loads only when the figure is drawn
    import matplotlib.pyplot as plt

    from kshare_torch.report import figures

    out = Path(out)
    loaded = {name: load_run(out / name) for name in CASES}
    walls = {k: r.summary["wall_seconds"] for k, r in loaded.items()}
    cfg = loaded["dqn_shared"].config
    runs, trials, step_cap = cfg["runs"], cfg["trials"], cfg["step_cap"]
    train_every = cfg["dqn"]["train_every"]
    n_early, window = windows(trials)
    levels = stats.plateau_levels(stats.gain_matrix(loaded["dqn_q"].trials))
    measures = {k: case_measures(r, levels, n_early, window) for k, r in loaded.items()}
    n_agents = len(levels)
    if cfg["map"].endswith(layout.SMALL_MAP_FILE):
        world = f"11 x 11 scaled puddle world, {n_agents} agents (Table 1 scaled)"
    else:
        world = f"{cfg['map']} ({cfg['width']} x {cfg['height']}), {n_agents} agents"
    lines = [
        "## DQN learner: does sharing the model speed it up? (claims 1 and 3 of SPEC 6)",
        "",
        f"World: {world}, step cap {step_cap}; {runs} runs x {trials} trials per case; a "
        f"gradient step every {train_every} ticks; epsilon from 1 down to {cfg['epsilon']} "
        f"over each agent's first {cfg['dqn']['explore_trials']} trials. dqn_q: no model "
        "(p = 1); dqn_model: the model, each agent alone (p = 1/11); dqn_shared: one model "
        "shared by all agents. Early gain: mean gain "
        f"of the first {n_early} trials; final gain: last 20%; plateau: first trial at which "
        f"the trailing {window}-trial mean gain reaches 90% of dqn_q's final gain (per agent; "
        "agents that never do count as all trials: censored).",
        "",
        "### Sharing",
        "",
        *sharing_section(measures),
        f"![learning curves]({layout.DQN_FIGURE})",
        "",
        "### All cases",
        "",
        md.table(
            [
                "case",
                "early gain",
                "final gain",
                "summed trials to plateau (censored)",
                "real steps, all trials",
                "wall s",
            ],
            [
                [
                    k,
                    f"{m['early_gain'].mean():.3f}",
                    f"{m['final_gain'].mean():.3f}",
                    f"{m['plateau_sum'].mean():.1f} ({int(m['plateau_censored'].sum())})",
                    f"{m['steps'].mean():.0f}",
                    f"{walls[k]:.0f}",
                ]
                for k, m in measures.items()
            ],
        ),
        "",
        "### The claims",
        "",
        _claims_table(dqn_claims(measures)),
        "",
    ]
    (out / layout.DQN_MD).write_text("\n".join(lines) + "\n")
    fig = figures.gain_figure(
        loaded,
        list(CASES),
        "DQN: no model, model alone, model shared by all (95% bands over runs)",
        smooth=5,
        n_boot=500,
    )
    fig.savefig(out / layout.DQN_FIGURE, dpi=120)
    plt.close(fig)
    (out / layout.DQN_JSON).write_text(
        json.dumps(
            {
                "map": Path(cfg["map"]).name,
                "runs": runs,
                "trials": trials,
                "step_cap": step_cap,
                "train_every": train_every,
                "explore_trials": cfg["dqn"]["explore_trials"],
                "wall_seconds": walls,
            },
            indent=2,
        )
    )
    return out / layout.DQN_MD
