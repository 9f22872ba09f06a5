"""The `jaxetc` command line. Every error is one line on stderr and a non-zero exit (2), never a traceback;
Ctrl-C and SIGTERM stop a run within a slice of the simulator (exit 130 and 143); nothing already written
is lost or half-written (`jaxetc.outputs`)."""

from __future__ import annotations

import argparse
import os
import signal
import sys
import warnings

from ..errors import InputError, JaxetcError

EXIT_ERROR = 2

__all__ = ["main", "build_parser"]


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise InputError(f"{self.prog}: {message}")


def _version() -> str:
    from .. import __version__

    return f"jaxetc {__version__}"


def build_parser():
    from . import design, sim, studies

    parser = _Parser(prog="jaxetc", description="Certified co-design and fast statistical evaluation of output-feedback "
                     "event-triggered controllers (Abdelrahim, Postoyan, Daafouz, Nesic, CDC 2014).")
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    design.add_parsers(sub)
    sim.add_parsers(sub)
    studies.add_parsers(sub)
    return parser


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0][:500] if text else type(exc).__name__


class _Terminated(Exception):
    pass


def _on_sigterm(signum, frame):
    raise _Terminated()


def main(argv=None) -> int:
    warnings.simplefilter("ignore")  # NumPy/SciPy/cvxpy warnings are not for the user's terminal
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    old = None
    try:
        old = signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread
        pass
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        if not getattr(args, "command", None):
            parser.print_help()
            return EXIT_ERROR
        return int(args.func(args) or 0)
    except JaxetcError as exc:
        print(f"jaxetc: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print("jaxetc: interrupted", file=sys.stderr)
        return 130
    except _Terminated:
        print("jaxetc: terminated", file=sys.stderr)
        return 143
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
        if old is not None:
            try:
                signal.signal(signal.SIGTERM, old)
            except ValueError:
                pass


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
