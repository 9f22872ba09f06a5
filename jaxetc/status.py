"""The status of one simulated initial condition: a code per condition, its message, what it implies.

The kernel writes the code (an int32 per condition), the driver adds the codes it finds on the host
(`COST_OVERFLOW`, `NON_FINITE` for a state beyond a non-homogeneous rule's range); every reader names the
codes through `Status`, never by their numbers.
"""

from __future__ import annotations

import enum

__all__ = ["Status", "STATUS"]


class Status(enum.IntEnum):
    """Why a condition's simulation ended as it did."""

    OK = 0
    NON_FINITE = 1  # the state left float64 (a diverging loop, or a scheme's squares overflowing)
    MAX_STEPS = 2  # the step limit was reached before the horizon
    EVENTS_FULL = 3  # more transmissions than the first-K buffer holds (statistics still complete)
    COST_OVERFLOW = 4  # the cost is beyond float64 at this initial size (transmissions unaffected)

    @property
    def message(self) -> str:
        return _MESSAGES[self]

    @property
    def reached_horizon(self) -> bool:
        """Whether the trajectory was simulated to the horizon (else it has no cost or decay rate)."""
        return self not in (Status.NON_FINITE, Status.MAX_STEPS)


_MESSAGES = {
    Status.OK: "ok",
    Status.NON_FINITE: "non-finite state",
    Status.MAX_STEPS: "maximum number of steps reached; increase max_steps (--max-steps)",
    Status.EVENTS_FULL: "event buffer full; increase max_events (statistics are still complete)",
    Status.COST_OVERFLOW: "cost beyond float64 at this initial size (reported as inf); transmissions unaffected",
}

STATUS = {int(s): s.message for s in Status}  # code -> message, as the outputs print it
