"""Kernel throughput of two source trees, side by side: alternating child processes on this machine.

    python experiments/bench_paired.py --base /path/to/other/checkout [--pairs 3] [--samples 50000]
    python experiments/bench_paired.py --base . --this-delay 0.005    # a delay's cost against the nominal kernel
    python experiments/bench_paired.py --base . --this-disturbance gauss:std=1:hold=0.01   # a disturbance's cost
    python experiments/bench_paired.py --base /tmp/base --disturbance gauss:std=1:hold=0.01  # both trees under it
    python experiments/bench_paired.py --base /tmp/base --loss 0.2:2  # both trees with lost packets

Each pair runs the same Monte Carlo job (paper-21b, 20 s, seed 0; `--mode` another rule) once with the base
tree's `jaxetc` and once with this one's, in that order then the other (a shared, noisy machine: ratios
within one pair are what counts). Prints IC-seconds per second of each, their ratio, and `tau_avg` of both
(bit-identical figures show as equal to the last digit). Make a base tree with
`git worktree add /tmp/base <commit>`.
"""

import argparse
import json
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]

JOB = """
import json, sys
sys.path.insert(0, sys.argv[2])  # this tree first, past an editable install's finder
sys.meta_path = [f for f in sys.meta_path if "editable" not in type(f).__module__.lower()]
import jaxetc
a = json.loads(sys.argv[1])
d = jaxetc.load_design(a["design"])
kw = {"delay": a["delay"]} if a.get("delay") else {}
if a.get("disturbance"):
    kw["disturbance"] = a["disturbance"]
if a.get("radius") is not None:
    kw["radius"] = a["radius"]
if a.get("loss"):
    kw["loss"] = a["loss"]
r = jaxetc.monte_carlo(d, samples=a["samples"], horizon=a["horizon"], seed=0, mode=a["mode"], h=a["h"], **kw)
r = jaxetc.monte_carlo(d, samples=a["samples"], horizon=a["horizon"], seed=1, mode=a["mode"], h=a["h"], **kw)
print(json.dumps({"ics": r.ic_seconds_per_s, "tau_avg": r.tau_avg, "file": jaxetc.__file__}))
"""


def run(tree: Path, args, delay=None, disturbance=None) -> dict:
    job = json.dumps(
        {
            "design": args.design,
            "samples": args.samples,
            "horizon": args.horizon,
            "mode": args.mode,
            "h": args.h,
            "delay": delay,
            "disturbance": disturbance,
            "radius": args.radius,
            "loss": args.loss,
        }
    )
    out = subprocess.run([sys.executable, "-c", JOB, job, str(tree)], capture_output=True, text=True, check=True)
    res = json.loads(out.stdout.strip().splitlines()[-1])
    if not res["file"].startswith(str(tree)):
        raise SystemExit(f"bench_paired: {tree} did not provide jaxetc ({res['file']})")
    return res


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--base", required=True, type=Path)
    p.add_argument("--pairs", type=int, default=3)
    p.add_argument("--samples", type=int, default=50_000)
    p.add_argument("--horizon", type=float, default=20.0)
    p.add_argument("--design", default="paper-21b")
    p.add_argument("--mode", default=None)
    p.add_argument("--h", type=float, default=None)
    p.add_argument(
        "--radius",
        type=float,
        default=None,
        help="the ball of initial conditions (default monte_carlo's, 25): under a signal of std 1, a radius of 1 is "
        "the disturbance-dominated regime",
    )
    p.add_argument(
        "--this-delay",
        type=float,
        default=None,
        help="run this tree's job with a delay of the held values' updates (s): with --base this very tree, the "
        "ratio of the delayed to the nominal throughput",
    )
    p.add_argument(
        "--this-disturbance",
        default=None,
        metavar="SPEC",
        help="run this tree's job with a disturbance (jaxetc/environment.py): with --base this very tree, the ratio "
        "of the disturbed to the nominal throughput",
    )
    p.add_argument(
        "--disturbance",
        default=None,
        metavar="SPEC",
        help="run both trees' jobs with this disturbance (a change to the kernel under a signal, paired)",
    )
    p.add_argument(
        "--loss", default=None, metavar="P[:M]", help="run both trees' jobs with lost packets (jaxetc/channel.py)"
    )
    a = p.parse_args()
    print(f"{'pair':>4} {'base IC-s/s':>12} {'this IC-s/s':>12} {'ratio':>6}  tau_avg base / this")
    ratios = []
    for i in range(a.pairs):
        order = [(a.base.resolve(), "base"), (HERE, "this")]
        if i % 2:
            order.reverse()
        got = {
            name: run(
                tree,
                a,
                *((a.this_delay, a.this_disturbance or a.disturbance) if name == "this" else (None, a.disturbance)),
            )
            for tree, name in order
        }
        ratio = got["this"]["ics"] / got["base"]["ics"]
        ratios.append(ratio)
        print(
            f"{i:4d} {got['base']['ics']:12.0f} {got['this']['ics']:12.0f} {ratio:6.3f}  "
            f"{got['base']['tau_avg']!r} / {got['this']['tau_avg']!r}"
        )
    ratios.sort()
    print(f"median ratio {ratios[len(ratios) // 2]:.3f}")


if __name__ == "__main__":
    main()
