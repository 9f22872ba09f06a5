"""Monte Carlo statistics: `sampling` (initial conditions), `driver` (chunks, devices, the queue, the merge
of partial results, the chunk store), `result` (`MonteCarloResult`, data only), `summaries` (what merges
exactly), `export` (CSV, JSON). Plots are in `jaxetc.plots`."""
