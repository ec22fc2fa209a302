"""The report of a `kshare reproduce` results folder: REPORT.md and its figures.

One module per part: `claims` (the verdicts and the figures that show them, first),
`cases` (every figure of the cases with its numbers), `optimality`, one module per study
(`sensitivity`, `readings`, `share_delay`, `world_change`, `what_to_share`; the DQN
experiment's DQN.md is `dqn_experiment`), `appendix` (configuration and timings), and
`document`, which assembles them. `layout` names every folder and file of a results
folder; `figures` and `plots` draw (matplotlib); `markdown` formats. The numbers come from
`kshare_torch.analysis`.
"""

from kshare_torch.report.document import load_results, render_report, write_report

__all__ = ["load_results", "render_report", "write_report"]
