"""Monte Carlo statistics: `sampling` (initial conditions), `driver` (chunks, devices, the queue, the merge
of partial results, the chunk store; chunks run where an `jaxetc.executors.Executor` says), `result`
(`MonteCarloResult`, data only), `simulate` (one trajectory and its sampled states), `export` (CSV, JSON).
What merges exactly is `jaxetc.summaries` (below the simulator, which uses it too); plots are `jaxetc.plots`."""
