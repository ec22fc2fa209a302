"""Reading the runs: generic measures (`stats`), the paper's claims (`claims`) and the
greedy policies' optimality on the true MDP (`optimality`)."""
