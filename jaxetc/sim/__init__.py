"""The JAX hybrid simulator (never imports cvxpy).

- the rules (rule (14), periodic, PETC, decentralised, quadratic, dynamic, Tabuada's) are `jaxetc.rules`, each
  owning its trigger's quadratic forms, reset mask, default step, homogeneity and memory; the channel (lost
  packets) is `jaxetc.channel`;
- `tables`: host-side tables (the series of the flow, the trigger's polynomial, Bernstein and shift
  matrices, Van Loan integrals);
- `system`: `HybridSystem`, the one NumPy -> JAX crossing;
- `parts`: the jittable pieces (Horner, Newton, Bernstein exclusion, fast and slow localisation, the
  state inside a step, the jump);
- `accumulators`: the figures computed as the simulation runs (transmission statistics, histograms,
  the first-K buffer, cost, decay rate), each with its host-side merge;
- `loop`: the kernel that assembles them over a typed lane state; `run`: compilation, devices, slices.
One trajectory (`simulate`) is the driver's run of one condition: `jaxetc.stats.simulate`.

Importing this package changes nothing in JAX or the environment. JAX is configured by one explicit call,
`jaxconf.configure()` (float64, one XLA host device per CPU core, the persistent compilation cache), made once
before the first simulation: by `jaxconf.devices()` and `run.run_batch`, which every run goes through (the driver,
the workers of a cluster, the bench). The device count is read by XLA when its backend starts (the first array
or `jax.devices()`): a caller who uses JAX before jaxetc keeps the device count it started with.
"""
