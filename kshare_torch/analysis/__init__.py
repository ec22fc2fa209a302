"""Reading the runs: generic measures (`stats`), the paper's claims (`claims`), the numbers
behind the cases' figures (`cases`), the greedy policies' optimality on the true MDP
(`optimality`), and one module per study (`sensitivity`, `readings`, `share_delay`,
`world_change`, `what_to_share`). The report (`kshare_torch.report`) only formats what
these compute."""
