"""One recording model for the whole project: a table of samples with units.

Simulator output, the lab's real CSVs, bags and emulator streams all become a `Recording`.
CSV format (the lab's, see ../shared/real/README.md): required `t, ia, ib, va, vb, theta_e, omega`
(s, A, V, rad, rpm); optional columns below; any order; extra columns are ignored.
"""

from __future__ import annotations

import csv
import io
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REQUIRED = ("t", "ia", "ib", "va", "vb", "theta_e", "omega")
OPTIONAL = ("r", "iq", "id", "vq", "vd", "omega_obs", "omega_ekf", "omega_meta")
UNITS = {"t": "s", "ia": "A", "ib": "A", "va": "V", "vb": "V", "theta_e": "rad", "omega": "rpm",
         "r": "rpm", "iq": "A", "id": "A", "vq": "V", "vd": "V", "omega_obs": "rpm",
         "omega_ekf": "rpm", "omega_meta": "rpm"}


class RecordingError(ValueError):
    """A recording file that cannot be used; the message names the file, the field and the fix."""


@dataclass
class Recording:
    columns: dict[str, np.ndarray]
    name: str = "recording"
    meta: dict = field(default_factory=dict)

    def __getitem__(self, key: str) -> np.ndarray:
        return self.columns[key]

    def __contains__(self, key: str) -> bool:
        return key in self.columns

    def __len__(self) -> int:
        return len(self.columns["t"])

    @property
    def ts_s(self) -> float:
        return float(np.median(np.diff(self.columns["t"]))) if len(self) > 1 else float("nan")

    def slice(self, start: int, stop: int) -> "Recording":
        return Recording({k: v[start:stop] for k, v in self.columns.items()}, self.name, dict(self.meta))


def read_csv(path: str | os.PathLike, required=REQUIRED, keep_extra: bool = False) -> Recording:
    """Read a lab CSV; `keep_extra` keeps unknown numeric columns too (e.g. estimate files)."""
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"{path}: no such file")
    text = path.read_text()
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        raise RecordingError(f"{path}: empty file; expected a header row with {', '.join(REQUIRED)}")
    header = [h.strip() for h in rows[0]]
    missing = [c for c in required if c not in header]
    if missing:
        raise RecordingError(f"{path}: missing required column(s) {', '.join(missing)}; "
                             f"the lab CSV format needs {', '.join(REQUIRED)} (units {', '.join(UNITS[c] for c in REQUIRED)})")
    body = rows[1:]
    if not body:
        raise RecordingError(f"{path}: header only, no samples")
    cols = {}
    wanted = [c for c in header if c in UNITS or keep_extra]
    for c in wanted:
        j = header.index(c)
        vals = np.empty(len(body))
        for i, row in enumerate(body):
            try:
                vals[i] = float(row[j])
            except (ValueError, IndexError):
                raise RecordingError(f"{path}: column {c!r} row {i + 2}: non-numeric value "
                                     f"{row[j] if j < len(row) else '<missing>'!r}; expected a number in "
                                     f"{UNITS.get(c, 'the column unit')}") from None
        if c in required and not np.all(np.isfinite(vals)):
            bad = int(np.flatnonzero(~np.isfinite(vals))[0])
            raise RecordingError(f"{path}: column {c!r} row {bad + 2}: NaN/inf in a required column")
        cols[c] = vals
    if np.any(np.diff(cols["t"]) <= 0):
        bad = int(np.flatnonzero(np.diff(cols["t"]) <= 0)[0])
        raise RecordingError(f"{path}: column 't' must increase strictly; row {bad + 3} does not")
    return Recording(cols, name=path.stem)


def write_csv(rec: Recording, path: str | os.PathLike, precision: int = 6) -> Path:
    """Write atomically: a reader never sees a half-written file under the final name."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    order = [c for c in REQUIRED + OPTIONAL if c in rec.columns] + \
            [c for c in rec.columns if c not in REQUIRED + OPTIONAL]
    data = np.column_stack([np.asarray(rec.columns[c], dtype=float) for c in order])
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(",".join(order) + "\n")
            np.savetxt(f, data, delimiter=",", fmt=f"%.{precision}g")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def load_recording(path: str | os.PathLike) -> Recording:
    """Any recording file the project knows (CSV now; bags register a reader later)."""
    p = Path(path)
    if p.suffix.lower() == ".csv":
        return read_csv(p)
    reader = _READERS.get(p.suffix.lower())
    if reader is None:
        raise RecordingError(f"{p}: unknown recording format {p.suffix!r}; use .csv "
                             + " or ".join(sorted(_READERS)))
    return reader(p)


_READERS: dict = {}


def register_reader(suffix: str, fn) -> None:
    _READERS[suffix.lower()] = fn
