"""A user's measurements in, estimates out: CSV or NPZ files (``jaxobs estimate``).

CSV: a header row naming ``t``, the outputs (any names, in order) and optionally the inputs
(``u1..us`` or the system's input names); one row per sample, every cell a number; lines
starting with ``#`` before the header are comments. An output cell that is empty or ``nan`` is a
missing sample of that output (every estimator skips it: the Kalman-type filters' update, MHE's
window cost, the NLPV observer's injection; the other outputs of the row are used); ``t`` and
the inputs must be complete, and no output may be missing everywhere.

    t,y1,y2
    0.000,1.02,0.97
    0.001,1.01,0.99

NPZ: arrays ``t`` (N+1,), ``y`` (N+1, p) or (S, N+1, p) for S series, optional ``u`` (N+1, s)
(``jaxobs simulate`` writes such a file). Estimates are written by the extension: CSV (columns
``t`` and the state names, one series) or NPZ (``t`` (M,), ``x_hat`` (M, n) or (S, M, n),
``state_names``), whole or not at all (a temporary file renamed over the target). A NaN in
``y`` is a missing sample, as in a CSV.
"""

from __future__ import annotations

import csv
import io
import os
import tempfile
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jaxobs._validation import JaxobsError


class Measurements(NamedTuple):
    """t (N+1,), y (S, N+1, p), u (N+1, s) or None; the output and input column names."""

    t: np.ndarray
    y: np.ndarray
    u: np.ndarray | None
    output_names: tuple[str, ...]
    input_names: tuple[str, ...]


def _input_columns(header: list[str], input_names) -> list[str]:
    named = [h for h in header if h in tuple(input_names or ())]
    if named:
        return named
    return [h for h in header if h.startswith("u") and h[1:].isdigit()]


def _read_csv(path: Path, what: str, input_names) -> Measurements:
    src = f"{what} {str(path)!r}"
    try:
        text = path.read_text(encoding="utf-8-sig")  # a spreadsheet's byte-order mark is dropped
    except UnicodeDecodeError as exc:
        raise JaxobsError(f"{src}: not a UTF-8 text file ({exc.reason} at byte {exc.start})"
                          ) from None
    lines = [(i + 1, ln) for i, ln in enumerate(text.splitlines())
             if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise JaxobsError(f"{src}: the file is empty (expected a header naming t and the outputs)")
    rows = list(csv.reader(io.StringIO("\n".join(ln for _, ln in lines))))
    header = [h.strip() for h in rows[0]]
    if "t" not in header:
        raise JaxobsError(f"{src}: no column 't' in the header {','.join(header)}")
    dup = sorted({h for h in header if header.count(h) > 1})
    if dup:
        raise JaxobsError(f"{src}: column {dup[0]!r} appears twice in the header")
    if len(rows) < 2:
        raise JaxobsError(f"{src}: a header and no data rows")
    values = np.empty((len(rows) - 1, len(header)))
    complete = {header.index(h) for h in ("t", *_input_columns(header, input_names))}
    for r, row in enumerate(rows[1:]):
        line = lines[r + 1][0]
        if len(row) != len(header):
            raise JaxobsError(f"{src}: line {line} has {len(row)} cells, the header has "
                              f"{len(header)}")
        for c, cell in enumerate(row):
            try:
                values[r, c] = float(cell) if cell.strip() or c in complete else np.nan
            except ValueError:
                raise JaxobsError(f"{src}: line {line}, column {header[c]!r}: expected a number, "
                                  f"got {cell.strip()!r}") from None
    inputs = _input_columns(header, input_names)
    outputs = [h for h in header if h != "t" and h not in inputs]
    if not outputs:
        raise JaxobsError(f"{src}: no output column in the header {','.join(header)}")
    col = {h: i for i, h in enumerate(header)}
    u = values[:, [col[h] for h in inputs]] if inputs else None
    y = values[:, [col[h] for h in outputs]]
    return Measurements(values[:, col["t"]], y[None], u, tuple(outputs), tuple(inputs))


def _read_npz(path: Path, what: str) -> Measurements:
    src = f"{what} {str(path)!r}"
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: np.asarray(z[k]) for k in z.files}
    except (OSError, ValueError) as exc:
        raise JaxobsError(f"{src}: not a readable .npz file ({exc})") from None
    for key in ("t", "y"):
        if key not in arrays:
            found = ", ".join(sorted(arrays)) or "none"
            raise JaxobsError(f"{src}: no array {key!r} (found: {found})")
    t, y, u = arrays["t"], arrays["y"], arrays.get("u")
    for key, a in (("t", t), ("y", y), ("u", u)):
        if a is not None and not np.issubdtype(a.dtype, np.number):
            raise JaxobsError(f"{src}: array {key!r} is {a.dtype}, expected numbers")
    if t.ndim != 1:
        raise JaxobsError(f"{src}: array 't' expected shape (N+1,), got {t.shape}")
    if y.ndim == 1:
        y = y[:, None]
    if y.ndim == 2:
        y = y[None]
    if y.ndim != 3 or y.shape[1] != t.shape[0]:
        raise JaxobsError(f"{src}: array 'y' expected shape ({t.shape[0]}, p) or (S, "
                          f"{t.shape[0]}, p) to match 't', got {arrays['y'].shape}")
    if u is not None:
        u = u[:, None] if u.ndim == 1 else u
        if u.ndim != 2 or u.shape[0] != t.shape[0]:
            raise JaxobsError(f"{src}: array 'u' expected shape ({t.shape[0]}, s), got {u.shape}")
        u = u if u.shape[1] else None
    names = tuple(f"y{i + 1}" for i in range(y.shape[2]))
    inputs = () if u is None else tuple(f"u{i + 1}" for i in range(u.shape[1]))
    return Measurements(t.astype(float), y.astype(float), None if u is None else
                        u.astype(float), names, inputs)


def read_measurements(path: str | os.PathLike, system=None, *, what: str = "--data",
                      missing: bool = False) -> Measurements:
    """Read a CSV or NPZ measurement file (module docstring) and check it against ``system``
    (its number of outputs and inputs) if given: one-line errors name the file and the column
    or array. ``missing``: allow missing output samples (NaN in y); otherwise refused."""
    path = Path(path)
    src = f"{what} {str(path)!r}"
    if not path.is_file():
        raise JaxobsError(f"{src}: no such file")
    ext = path.suffix.lower()
    if ext == ".csv":
        data = _read_csv(path, what, None if system is None else system.input_names)
    elif ext == ".npz":
        data = _read_npz(path, what)
    else:
        raise JaxobsError(f"{src}: expected a .csv or .npz file, got {ext or 'no extension'!r}")
    if data.t.shape[0] < 2:
        raise JaxobsError(f"{src}: expected at least 2 samples, got {data.t.shape[0]}")
    check_complete(data, src)
    if not missing and np.isnan(data.y).any():
        s, k, j = (int(i) for i in np.argwhere(np.isnan(data.y))[0])
        raise JaxobsError(f"{src}: output {data.output_names[j]!r} is missing (empty or nan) at "
                          f"t = {data.t[k]:g}; every sample needs every output here")
    if system is not None:
        if data.y.shape[2] != system.n_outputs:
            raise JaxobsError(f"{src}: the system has {system.n_outputs} output(s), the file "
                              f"has {data.y.shape[2]} ({', '.join(data.output_names)})")
        s = 0 if data.u is None else data.u.shape[1]
        if s not in (0, system.n_inputs):
            raise JaxobsError(f"{src}: the system has {system.n_inputs} input(s), the file has "
                              f"{s} ({', '.join(data.input_names)})")
    return data


def check_complete(data: Measurements, src: str) -> None:
    """Raise unless t and u are finite and y is finite or NaN (a missing sample), with no output
    missing at every sample of a series."""
    for name, a in (("t", data.t), ("u", data.u)):
        if a is not None and not np.all(np.isfinite(a)):
            k = int(np.argwhere(~np.isfinite(a))[0][0])
            raise JaxobsError(f"{src}: {name} at sample {k} is not a finite number (only outputs "
                              "may be missing; t and the inputs must be complete)")
    if np.isinf(data.y).any():
        s, k, j = (int(i) for i in np.argwhere(np.isinf(data.y))[0])
        raise JaxobsError(f"{src}: output {data.output_names[j]!r} is {data.y[s, k, j]} at "
                          f"t = {data.t[k]:g}, expected a number or NaN (missing)")
    empty = np.isnan(data.y).all(axis=1)  # (S, p)
    if empty.any():
        s, j = (int(i) for i in np.argwhere(empty)[0])
        series = f" of series {s}" if data.y.shape[0] > 1 else ""
        raise JaxobsError(f"{src}: output {data.output_names[j]!r}{series} is missing (NaN) at "
                          "every sample")


def uniform_step(t, *, what: str = "--data", needs: str = "the estimator") -> float:
    """The sample time of an increasing, uniform grid t (N+1,); else a one-line error naming
    the first offending sample (``needs`` says who requires a uniform grid)."""
    t = np.asarray(t, dtype=float)
    d = np.diff(t)
    bad = np.flatnonzero(d <= 0)
    if bad.size:
        k = int(bad[0])
        raise JaxobsError(f"{what}: t must increase, but t[{k + 1}] = {t[k + 1]:g} follows "
                          f"t[{k}] = {t[k]:g}")
    dt = (t[-1] - t[0]) / (t.size - 1)
    off = np.abs(d - dt)
    if off.max() > 1e-6 * dt:
        k = int(np.argmax(off))
        raise JaxobsError(f"{what}: t is not uniform (step {d[k]:g} from t[{k}] = {t[k]:g}, "
                          f"mean step {dt:g}); {needs} needs a uniform sample time")
    return float(dt)


def write_estimates(path: str | os.PathLike, t, x_hat, state_names, *,
                    what: str = "--out") -> Path:
    """Write t (M,) and x_hat (M, n) or (S, M, n) as CSV or NPZ by the extension, atomically
    (a temporary file in the same directory, renamed; file mode from the umask)."""
    path = Path(path)
    t = np.asarray(t, dtype=float)
    x = np.asarray(x_hat, dtype=float)
    names = [str(s) for s in state_names]
    ext = path.suffix.lower()
    if ext not in (".csv", ".npz"):
        raise JaxobsError(f"{what}: expected a .csv or .npz file, got {ext or 'no extension'!r}")
    if ext == ".csv":
        if x.ndim == 3 and x.shape[0] != 1:
            raise JaxobsError(f"{what}: a CSV holds one series, the data has {x.shape[0]} "
                              "(write .npz)")
        x2 = x.reshape(x.shape[-2], x.shape[-1])
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["t", *names])
        for tk, xk in zip(t, x2, strict=True):
            w.writerow([repr(float(tk)), *(repr(float(v)) for v in xk)])
        payload = buf.getvalue().encode()
    else:
        buf = io.BytesIO()
        np.savez(buf, t=t, x_hat=x, state_names=np.asarray(names))
        payload = buf.getvalue()
    fd, tmp = tempfile.mkstemp(dir=path.parent if str(path.parent) else ".",
                               prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(payload)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path
