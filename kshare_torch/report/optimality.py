"""The report's optimality section: each case's final policies scored on the true MDP
(`kshare_torch.analysis.optimality.optimality_table`), the table claim 5 is tested on."""

from __future__ import annotations

import pandas as pd

from kshare_torch.analysis import stats
from kshare_torch.analysis.claims import OPTIMALITY_TOLERANCE, ordered_cases
from kshare_torch.report import markdown as md


def optimality_section(
    optimality: pd.DataFrame | None, certainty: pd.DataFrame | None = None
) -> str:
    """ "## Optimality of the learned policies": per case and agent, V_pi/V* and the
    epsilon-greedy gains, with intervals over runs, or why it was not computed; then claim
    5's certainty-equivalence control (`certainty_section`) when given."""
    out = ["## Optimality of the learned policies", ""]
    if optimality is None or optimality.empty:
        out.append(
            "Not computed (no optimality table: the true-MDP tools or the maps were not "
            "available, or it was not asked for)."
        )
        return "\n".join(out)
    out += [
        "Per case and agent: V_pi(start) / V*(start), the exact discounted value of the "
        "final greedy policy (ties split evenly) on the true MDP over the optimum from value "
        "iteration; and the mean gain of the final epsilon-greedy policy against the "
        "optimal epsilon-greedy one (Monte Carlo). Intervals are over runs.",
        "",
    ]
    rows = []
    order = {c: i for i, c in enumerate(ordered_cases(list(optimality["case"].unique())))}
    df = optimality.assign(_o=optimality["case"].map(order)).sort_values(["_o", "agent", "run"])
    for (_case, agent), grp in df.groupby(["_o", "agent"], sort=True):
        g = grp.sort_values("run")
        rows.append(
            [
                g["case"].iloc[0],
                agent + 1,
                len(g),
                md.boot(g["value_ratio"].to_numpy()),
                md.num(g["v_star"].iloc[0]),
                md.boot(g["gain_pi"].to_numpy()),
                md.num(g["gain_opt"].iloc[0]),
                md.boot(g["gain_ratio"].to_numpy()),
            ]
        )
    out.append(
        md.table(
            [
                "case",
                "agent",
                "runs",
                "V_pi/V* [95% CI]",
                "V*(start)",
                "eps-greedy gain of learned q",
                "optimal eps-greedy gain",
                "gain ratio",
            ],
            rows,
        )
    )
    if certainty is not None and not certainty.empty:
        out += ["", certainty_section(certainty)]
    return "\n".join(out)


CONTROL_ROWS = (
    ("ratio_q", "the learned Q-values' greedy policy"),
    ("ratio_model", "value iteration on the learned model, R_hat as learned"),
    ("ratio_model_corrected", "value iteration on the learned model, R_hat corrected"),
)


def certainty_section(table: pd.DataFrame) -> str:
    """ "### What limits optimality: a certainty-equivalence control" (claim 5): V_pi / V*
    of three policies per run (mean over agents), the paired differences, and the computed
    reading."""
    per_run = table.groupby("run")[[c for c, _ in CONTROL_ROWS]].mean().sort_index()
    case = table["case"].iloc[0]
    level = 1 - OPTIMALITY_TOLERANCE
    out = [
        "### What limits optimality: a certainty-equivalence control",
        "",
        f"{case}'s agents each learn their own model. Value iteration on an agent's final "
        "model (P_hat from its counts, R_hat the sum of its reward averages; pairs it never "
        "tried stay in place with reward 0), and the greedy policy of the result scored on "
        "the true MDP, separates 'the model is wrong' from 'the Q-values have not converged "
        "to the model'. R_hat starts at 0 and eq. 4 keeps a share eta^n of that start after n "
        "observations, so the corrected model divides each average by 1 - eta^n. V_pi/V* from "
        f"the agent's start, mean over agents per run, {len(per_run)} runs, 95% bootstrap "
        f"intervals; {level:.2f} is claim 5's bar (about one extra expected step of the 19 "
        "of a route here).",
        "",
        md.table(
            ["policy", "V_pi/V* [95% CI]"],
            [[words, md.boot(per_run[col].to_numpy())] for col, words in CONTROL_ROWS],
        ),
        "",
    ]
    gaps = [
        ("ratio_model", "ratio_q", "planning to convergence on the same model"),
        ("ratio_model_corrected", "ratio_model", "correcting R_hat's zero start"),
    ]
    for a, b, what in gaps:
        est, low, high = stats.bootstrap_diff_ci(per_run[a].to_numpy(), per_run[b].to_numpy())
        side = stats.interval_direction((est, low, high))
        verb = {1: "raises", -1: "lowers", 0: "does not separably change"}[side]
        out.append(f"- {what[0].upper() + what[1:]} {verb} V_pi/V* by {md.ci(est, low, high)}.")
    corrected = stats.bootstrap_ci(per_run["ratio_model_corrected"].to_numpy())
    reach = "reaches" if corrected[1] >= level else "stays below" if corrected[2] < level else (
        "is not separated from")  # fmt: skip
    out.append(
        f"- Planned on the corrected model the policy {reach} {level:.2f} "
        f"({md.ci(*corrected)}). The plan is exact for its model, so the rest of the gap is "
        "the model's own error: P_hat and R_hat away from the world's, and the pairs never "
        "tried."
    )
    return "\n".join(out)
