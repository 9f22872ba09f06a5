"""Export of Monte Carlo results: the per-condition table as CSV (the `csv` module, written chunk by chunk so
that a million rows are never held twice), and the summary as JSON (`null` for NaN)."""

from __future__ import annotations

import csv
import math
import os
import tempfile
from pathlib import Path

from ..status import STATUS
from . import figures

__all__ = ["CsvWriter", "write_rows_csv"]


def _num(v):
    v = float(v)
    return repr(v) if math.isfinite(v) else ("" if math.isnan(v) else ("inf" if v > 0 else "-inf"))


class CsvWriter:
    """`per_ic.csv` written through a temporary file and renamed on `close()` (a kill leaves no half table);
    with `atomic=False` written in place (for a file inside a staging folder that is swapped in whole, see
    `outputs.OutputDir`: a rerun rewrites it from the start)."""

    def __init__(self, path, atomic: bool = True):
        self.path = Path(path)
        self.cols: list[str] | None = None
        self.fmts: dict[str, str] = {}
        self.tmp: str | None
        if atomic:
            fd, self.tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".jaxetc-tmp", dir=self.path.parent)
            from ..outputs import _umask

            os.fchmod(fd, 0o666 & ~_umask())
            self.f = os.fdopen(fd, "w", newline="")
        else:
            self.tmp = None
            self.f = open(self.path, "w", newline="")
        self.w = csv.writer(self.f, lineterminator="\n")

    def write(self, rows: dict, start: int) -> None:
        if self.cols is None:
            self.cols = [c for c in figures.csv_columns() if c == "ic" or c in rows]
            self.fmts = {f.name: f.fmt for f in figures.registered()}
            nz = rows["z0"].shape[1] if "z0" in rows else 0
            self.w.writerow(self.cols + [f"z0_{j}" for j in range(nz)])
        cols = self.cols
        n = rows["n_events"].size
        z0 = rows.get("z0")
        for i in range(n):
            out = []
            for c in cols:
                if c == "ic":
                    out.append(str(start + i))
                elif self.fmts[c] == "status":
                    out.append(STATUS[int(rows[c][i])].split(";")[0])
                elif self.fmts[c] == "int":
                    out.append(str(int(rows[c][i])))
                else:
                    out.append(_num(rows[c][i]))
            if z0 is not None:
                out += [_num(v) for v in z0[i]]
            self.w.writerow(out)

    def close(self) -> None:
        self.f.flush()
        os.fsync(self.f.fileno())
        self.f.close()
        if self.tmp is not None:
            os.replace(self.tmp, self.path)

    def abort(self) -> None:
        try:
            self.f.close()
            if self.tmp is not None:
                os.unlink(self.tmp)
        except OSError:
            pass


def write_rows_csv(path, chunks, start: int = 0) -> None:
    w = CsvWriter(path)
    try:
        for rows in chunks:
            w.write(rows, start)
            start += rows["n_events"].size
        if w.cols is None:
            w.w.writerow(figures.csv_columns())
        w.close()
    except BaseException:
        w.abort()
        raise
