"""Figure 2 of the paper: inter-transmission times for (x(0), e(0)) = (10, -10, 0, 0, 0, 0), for the
paper's three printed designs and ours. Writes figure2.png. `--smoke` shortens the horizon."""

import argparse

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import jaxetc  # noqa: E402
from jaxetc.examples import PAPER_ROWS  # noqa: E402

p = argparse.ArgumentParser()
p.add_argument("--smoke", action="store_true")
p.add_argument("--out", default="figure2.png")
a = p.parse_args()
horizon = 2.0 if a.smoke else 20.0

fig, axes = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
for ax, (name, row) in zip(axes, PAPER_ROWS.items()):
    printed = jaxetc.simulate(jaxetc.load_design(name), [10, -10, 0, 0, 0, 0], horizon=horizon)
    ours = jaxetc.simulate(
        jaxetc.codesign(jaxetc.donkers2012(), row["weights"], polish=True), [10, -10, 0, 0, 0, 0], horizon=horizon
    )
    ax.plot(
        printed.event_times[1:], printed.inter_event_times, ".", ms=2, label=f"{name} as printed ({printed.n_events})"
    )
    ax.plot(ours.event_times[1:], ours.inter_event_times, ".", ms=2, label=f"ours + polish ({ours.n_events})")
    ax.set_ylabel("t_i - t_(i-1) (s)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
axes[-1].set_xlabel("t (s)")
fig.tight_layout()
fig.savefig(a.out, dpi=120)
print(f"written {a.out}")
