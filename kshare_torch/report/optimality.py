"""The report's optimality section: each case's final policies scored on the true MDP
(`kshare_torch.analysis.optimality.optimality_table`), the table claim 5 is tested on."""

from __future__ import annotations

import pandas as pd

from kshare_torch.analysis.claims import ordered_cases
from kshare_torch.report import markdown as md


def optimality_section(optimality: pd.DataFrame | None) -> str:
    """ "## Optimality of the learned policies": per case and agent, V_pi/V* and the
    epsilon-greedy gains, with intervals over runs; or why it was not computed."""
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
    return "\n".join(out)
