"""The `jaxetc` command line. Every error is one line on stderr and a non-zero exit (2), never a traceback;
Ctrl-C and SIGTERM stop a run within a slice of the simulator (exit 130 and 143); nothing already written
is lost or half-written (`jaxetc.outputs`)."""

from __future__ import annotations

import argparse
import logging
import os
import re
import signal
import sys
import threading
import warnings

from ..errors import InputError, JaxetcError
from ..imports import import_whole
from ..outputs import release_outputs
from ..progress import line_open

EXIT_ERROR = 2

__all__ = ["main", "build_parser"]


# a value that starts with "-" but is a number or a list of numbers (`--z0 -1,0.5e-3,...`,
# `--max-decay-rate -1e-2`) is a value, not an option (argparse's own test knows only "-1" and "-.5")
_NUMBER = r"(\d+\.?\d*|\.\d+)(e[-+]?\d+)?"
_NEGATIVE_NUMBERS = re.compile(rf"^-{_NUMBER}(\s*,\s*-?{_NUMBER})*,?$", re.IGNORECASE)


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self._negative_number_matcher = _NEGATIVE_NUMBERS

    def error(self, message):  # one line, no usage dump
        raise InputError(f"{self.prog}: {message}")


def _version() -> str:
    from .. import __version__

    return f"jaxetc {__version__}"


def build_parser():
    from . import design, sim, studies

    parser = _Parser(
        prog="jaxetc",
        description="Certified co-design and fast statistical evaluation of output-feedback "
        "event-triggered controllers (Abdelrahim, Postoyan, Daafouz, Nesic, CDC 2014).",
    )
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    design.add_parsers(sub)
    sim.add_parsers(sub)
    studies.add_parsers(sub)
    return parser


def _one_line(exc: BaseException) -> str:
    # at most 1000 characters: room for optimize's account of a search that found nothing (its counts, its closest
    # trial's figures, the study's address), not for a library's dump of an array
    text = str(exc).strip().splitlines()
    return text[0][:1000] if text else type(exc).__name__


class _Terminated(Exception):
    pass


# the last resort of a process that is its own command line (`main()` without arguments): once a Ctrl-C or a
# SIGTERM has been raised, the process ends within WATCHDOG_S seconds even if the exception was swallowed
# on its way (a library's callback, a handler that catches too much): one such case in several hundred runs
# was seen to let an evaluation run on after Ctrl-C during the kernel's compilation
WATCHDOG_S = 3.0
_OWN_PROCESS = [False]
_REPORTED = [False]
# what an interrupted command adds to "jaxetc: interrupted" (evaluate --out: that rerunning it resumes)
INTERRUPT_HINT: list[str | None] = [None]


def _with_hint(line: str) -> str:
    return line + (f"; {INTERRUPT_HINT[0]}" if INTERRUPT_HINT[0] else "")


def _arm_watchdog(code: int, line: str) -> None:
    if not _OWN_PROCESS[0]:
        return

    def fire():
        if not _REPORTED[0]:
            _REPORTED[0] = True
            try:
                print(("\n" if line_open() else "") + _with_hint(line), file=sys.stderr, flush=True)
            except Exception:  # a closed stderr
                pass
        _exit_now(code)

    t = threading.Timer(WATCHDOG_S, fire)
    t.daemon = True
    t.start()


def _report(line: str) -> None:
    if not _REPORTED[0]:
        _REPORTED[0] = True
        print(("\n" if line_open() else "") + _with_hint(line), file=sys.stderr)


def _on_sigterm(signum, frame):
    _arm_watchdog(143, "jaxetc: terminated")
    raise _Terminated()


def _on_sigint(signum, frame):
    _arm_watchdog(130, "jaxetc: interrupted")
    # what libraries log while the run unwinds is not for the user's terminal: a Dask callback cancelled by the
    # interrupt (distributed.utils.sync) once logged a NameError traceback through tornado before the local
    # cluster was closed (whose close silences the rest); jaxetc's own lines are printed, not logged
    logging.disable(logging.CRITICAL)
    raise KeyboardInterrupt


def _redeliver(unraisable) -> None:
    """`sys.unraisablehook` while a command runs. A Ctrl-C or SIGTERM whose handler ran inside a garbage
    collector callback (JAX registers one) or a `__del__` is swallowed there ("Exception ignored in ...",
    with a traceback); the signal is sent again from a helper thread, so that it is raised in the main
    thread once it is out of there. Other unraisable exceptions are not for the user's terminal."""
    exc = unraisable.exc_value
    sig = (
        signal.SIGINT
        if isinstance(exc, KeyboardInterrupt)
        else signal.SIGTERM
        if isinstance(exc, _Terminated)
        else None
    )
    if sig is not None:
        t = threading.Timer(0.02, os.kill, (os.getpid(), sig))
        t.daemon = True
        _REDELIVERIES.append(t)
        t.start()


_REDELIVERIES: list = []


# the heavy libraries (jaxlib, cvxpy) are imported with Ctrl-C and SIGTERM held back: an exception raised in
# the middle of their initialisation can crash the interpreter (a segmentation fault) or leave a half-imported
# module; the signal is raised once the imports are done. design, emulate, simulate and evaluate import them
# themselves once their cheap checks have passed (a bad argument is refused in a fraction of a second); the
# other commands before they start
DESIGN_LIBS = ("scipy.linalg", "cvxpy")
SIM_LIBS = ("scipy.linalg", "jaxetc.sim.run")
_SELF_IMPORTING = ("design", "emulate", "simulate", "evaluate")


class _Held:
    """A signal handler that only records the first signal."""

    def __init__(self):
        self.signum = None

    def __call__(self, signum, frame):
        if self.signum is None:
            self.signum = signum


def shielded_import(*names: str) -> None:
    """Import modules with SIGINT and SIGTERM held until the imports are done (then raised)."""
    held = _Held()
    try:
        old = {s: signal.signal(s, held) for s in (signal.SIGINT, signal.SIGTERM)}
    except ValueError:  # not the main thread: signals are not ours to handle
        old = {}
    try:
        for name in names:
            try:
                import_whole(name)
            except ImportError:  # reported, in one line, where the command uses it
                pass
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if held.signum is not None and old.get(held.signum) is signal.SIG_IGN:  # ignored before: stays ignored
        return
    if held.signum == signal.SIGINT:
        _on_sigint(signal.SIGINT, None)
    if held.signum == signal.SIGTERM:
        _on_sigterm(signal.SIGTERM, None)


def _exit_now(code: int) -> None:
    """End this process at once after an interrupt: no interpreter finalisation while XLA's compiler threads
    may still run (that crashes with a segmentation fault). Only where `main` is the process's command line. The
    output locks go first (`os._exit` runs no `finally`: their `.NAME.jaxetc-lock` files were left behind)."""
    try:
        release_outputs()
    except Exception:  # best effort: the process ends anyway, and the kernel drops its locks
        pass
    for f in (sys.stdout, sys.stderr):
        try:
            f.flush()
        except Exception:  # a closed pipe
            pass
    os._exit(code)


def main(argv=None) -> int:
    """The command line. `argv=None`: this process's arguments (the console script, `python -m jaxetc`); an
    interrupted run then ends the process at once (exit 130 or 143). With a list, always returns the code."""
    with warnings.catch_warnings():  # NumPy/SciPy/cvxpy warnings are not for the user's terminal (nor, in a
        warnings.simplefilter("ignore")  # caller's process, is this filter left behind)
        return _main(argv)


def _main(argv) -> int:
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    own_process = argv is None
    _OWN_PROCESS[0], _REPORTED[0], INTERRUPT_HINT[0] = own_process, False, None
    old = old_int = old_hook = None
    try:
        old = signal.signal(signal.SIGTERM, _on_sigterm)
        if signal.getsignal(signal.SIGINT) is signal.default_int_handler:  # an ignored SIGINT stays ignored
            old_int = signal.signal(signal.SIGINT, _on_sigint)
    except ValueError:  # not the main thread
        pass
    old_hook, sys.unraisablehook = sys.unraisablehook, _redeliver
    try:
        try:
            os.getcwd()
        except FileNotFoundError:
            raise InputError(
                "the current folder no longer exists (it was removed while in use); cd to another"
            ) from None
        parser = build_parser()
        args = parser.parse_args(argv)
        if not getattr(args, "command", None):
            parser.print_help()
            return EXIT_ERROR
        if args.command not in _SELF_IMPORTING:
            shielded_import(*DESIGN_LIBS, *SIM_LIBS)
        return int(args.func(args) or 0)
    except JaxetcError as exc:
        print(f"jaxetc: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        _report("jaxetc: interrupted")
        if own_process:
            _exit_now(130)
        logging.disable(logging.NOTSET)  # in a caller's process (tests): its logging as it was
        return 130
    except _Terminated:
        _report("jaxetc: terminated")
        if own_process:
            _exit_now(143)
        return 143
    except BrokenPipeError:  # the reader of our output went away (`| head`): nothing to say to anyone
        if own_process:
            try:
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit
            except OSError:
                pass
            return 141
        print("jaxetc: error: the output pipe was closed", file=sys.stderr)
        return EXIT_ERROR
    except MemoryError:
        print("jaxetc: error: out of memory (a smaller --samples, --chunk-size or --first-events)", file=sys.stderr)
        return EXIT_ERROR
    except (ValueError, OSError, ArithmeticError, TypeError) as exc:
        print(f"jaxetc: error: {type(exc).__name__}: {_one_line(exc)}", file=sys.stderr)
        return EXIT_ERROR
    except SystemExit:
        raise
    except BaseException as exc:  # a solver's panic (a BaseException), anything else: one line, never a traceback
        print(f"jaxetc: error: unexpected {type(exc).__name__}: {_one_line(exc)}", file=sys.stderr)
        return EXIT_ERROR
    finally:
        release_outputs()  # the command is over: its outputs are no longer locked
        while _REDELIVERIES:  # the run is over: a signal not yet raised again is not raised after it
            _REDELIVERIES.pop().cancel()
        sys.unraisablehook = old_hook
        for sig, h in ((signal.SIGTERM, old), (signal.SIGINT, old_int)):
            if h is not None:
                try:
                    signal.signal(sig, h)
                except ValueError:
                    pass


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
