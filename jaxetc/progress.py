"""Progress on stderr (tqdm), from the first second: a status line while kernels compile, then a bar."""

from __future__ import annotations

import sys

__all__ = ["Progress", "say", "note", "line_open"]

_OPEN: set = set()  # the bars on the screen now


def line_open() -> bool:
    """Whether a bar is on the screen, its line not ended: a message written now (the interrupt's, from
    `jaxetc.cli`) has to start a new line first."""
    return bool(_OPEN)


def note(msg: str) -> None:
    """One line on stderr about something jaxetc repaired on its own (a bad chunk recomputed, a cache entry
    rebuilt): `jaxetc: note: ...`, on a line of its own even while a bar is on the screen."""
    sys.stderr.write(("\n" if line_open() else "") + f"jaxetc: note: {msg}\n")
    sys.stderr.flush()


def say(msg: str, enabled: bool = True) -> None:
    if enabled:
        sys.stderr.write(msg + "\n")
        sys.stderr.flush()


class Progress:
    """A bar over `total` items (`unit`), or nothing when not `enabled`. `status(text)` shows what is
    happening until the bar next moves (compiling, designing; the last item's result): a status that outlived
    its stage ("compiling the kernel" while the kernel ran) is cleared by the first progress after it."""

    def __init__(self, total: int, desc: str, enabled: bool = True, unit: str = "IC"):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(
                total=total,
                desc=desc,
                unit=unit,
                unit_scale=True,
                file=sys.stderr,
                dynamic_ncols=True,
                mininterval=0.5,
                leave=True,
            )
            _OPEN.add(id(self))
        self.n = 0
        self.shown = ""

    def status(self, text: str) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(text, refresh=True)
            self.shown = text

    def update_to(self, n: int) -> None:
        if self.bar is not None and n > self.n:
            if self.shown:
                self.bar.set_postfix_str("", refresh=False)
                self.shown = ""
            self.bar.update(n - self.n)
        self.n = max(self.n, n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str("", refresh=False)
            self.bar.close()
            self.bar = None
            _OPEN.discard(id(self))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
