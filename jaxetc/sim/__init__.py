"""The JAX hybrid simulator (never imports cvxpy).

- the rules (rule (14), periodic, PETC, decentralised, quadratic, dynamic) are `jaxetc.rules`, each owning its
  trigger's quadratic forms, reset mask, default step, homogeneity and memory; the channel (lost packets) is
  `jaxetc.channel`;
- `tables`: host-side tables (the series of the flow, the trigger's polynomial, Bernstein and shift
  matrices, Van Loan integrals);
- `system`: `HybridSystem`, the one NumPy -> JAX crossing;
- `parts`: the jittable pieces (Horner, Newton, Bernstein exclusion, fast and slow localisation, the
  state inside a step, the jump);
- `accumulators`: the figures computed as the simulation runs (transmission statistics, histograms,
  the first-K buffer, cost, decay rate), each with its host-side merge;
- `loop`: the kernel that assembles them over a typed lane state; `run`: compilation, devices, slices.
One trajectory (`simulate`) is the driver's run of one condition: `jaxetc.stats.simulate`.

Importing this package configures JAX once (`jaxconf`): float64, one XLA host device per CPU core (set
before JAX loads), and the persistent compilation cache.
"""

from . import jaxconf as _jaxconf

_jaxconf.configure()
