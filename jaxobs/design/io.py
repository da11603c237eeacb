"""The saved design: plain data that joins offline design (numpy/cvxpy) and online estimation (JAX).

A design file is JSON with these keys (matrices as nested lists, row-major):

    method, status, feasible, verified, mu, sigma, system, theta_names, theta_bounds
    ({name: [lo, hi]}), gain_parameters (names of the parameters L is affine in, in order),
    gamma, E, D, C, P, M, R (list), L (list; L[0] = L0, L[j] multiplies gain_parameters[j-1]),
    max_vertex_eig, solve_seconds, gain_bound (null or K), checks ({...}), notes,
    synthesis ({...}: how it was solved; optional), noise_maps ("shared", "separate" or
    "custom": the noise model E, D were solved for; written for the reader, checked against
    E and D on load)

A method without a nonlinearity (the quasi-LPV baseline) stores gamma as [] (0 rows) and M as [].

``load_design`` validates shapes and types and raises ``JaxobsError`` naming the key.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from jaxobs._validation import JaxobsError

_MATRIX_KEYS = ("gamma", "E", "D", "C", "P", "M")
_LIST_KEYS = ("R", "L")


@dataclasses.dataclass(frozen=True)
class Design:
    """An observer design: gains L(theta) = L0 + sum_j theta_{g_j} L_j and its certificate.

    Shapes: C (p, n), E (n, q), D (p, q), P (n, n), M (m, m), gamma (m, n), R[j], L[j] (n, p).
    """

    method: str
    status: str
    feasible: bool
    verified: bool
    mu: float
    sigma: float
    theta_names: tuple[str, ...]
    theta_bounds: dict[str, tuple[float, float]]
    gain_parameters: tuple[str, ...]
    gamma: np.ndarray
    E: np.ndarray
    D: np.ndarray
    C: np.ndarray
    P: np.ndarray
    M: np.ndarray
    R: tuple[np.ndarray, ...]
    L: tuple[np.ndarray, ...]
    max_vertex_eig: float
    solve_seconds: float
    system: str = "system"
    gain_bound: float | None = None
    checks: dict[str, Any] = dataclasses.field(default_factory=dict)
    notes: str = ""
    synthesis: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def n_states(self) -> int:
        return self.C.shape[1]

    @property
    def n_outputs(self) -> int:
        return self.C.shape[0]

    @property
    def noise_maps(self) -> str:
        """The noise model of E, D (``noise_maps_name``)."""
        return noise_maps_name(self.E, self.D)

    @property
    def max_gain(self) -> float:
        """Largest |entry| over every L_j."""
        return float(max(np.max(np.abs(Lj)) for Lj in self.L)) if self.L else float("nan")

    def gain_indices(self) -> tuple[int, ...]:
        """Positions in theta of the parameters that L is affine in."""
        return tuple(self.theta_names.index(name) for name in self.gain_parameters)

    def gain_stack(self) -> np.ndarray:
        """(1 + len(gain_parameters), n, p) array [L0, L1, ...]."""
        return np.stack(self.L)

    def gain(self, theta) -> np.ndarray:
        """L(theta) for theta (n_theta,) -> (n, p) in numpy."""
        theta = np.asarray(theta, dtype=float)
        out = np.array(self.L[0], dtype=float)
        for Lj, i in zip(self.L[1:], self.gain_indices(), strict=True):
            out = out + theta[i] * Lj
        return out

    def replace(self, **changes) -> Design:
        return dataclasses.replace(self, **changes)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                v = v.tolist()
            elif f.name in _LIST_KEYS:
                v = [np.asarray(a).tolist() for a in v]
            elif f.name == "theta_bounds":
                v = {k: [float(lo), float(hi)] for k, (lo, hi) in v.items()}
            elif isinstance(v, tuple):
                v = list(v)
            out[f.name] = _plain(v)
        out["noise_maps"] = self.noise_maps
        return out


def same_noise_model(E1, D1, E2, D2) -> bool:
    """Whether (E1, D1) and (E2, D2) are the same noise channels, each up to a positive scale
    (a design solved with normalised noise, E sqrt(Sigma), is one for E)."""
    A = np.vstack([np.asarray(E1, dtype=float), np.asarray(D1, dtype=float)])
    B = np.vstack([np.asarray(E2, dtype=float), np.asarray(D2, dtype=float)])
    if A.shape != B.shape:
        return False
    for a, b in zip(A.T, B.T, strict=True):
        nb = float(b @ b)
        c = float(a @ b) / nb if nb > 0 else 0.0
        if (nb > 0 and c <= 0) or not np.allclose(a, c * b, rtol=1e-9, atol=1e-12):
            return False
    return True


def noise_maps_name(E, D) -> str:
    """"shared" for E = 1_n, D = 1_p (one scalar noise), "separate" for E = [I_n 0],
    D = [0 I_p] (process and measurement noise apart), each channel up to a positive scale;
    else "custom"."""
    E, D = np.asarray(E, dtype=float), np.asarray(D, dtype=float)
    n, p = E.shape[0], D.shape[0]
    if E.ndim == 2 and D.ndim == 2 and E.shape[1] == D.shape[1]:
        scale = np.abs(np.vstack([E, D])).max(axis=0)
        scale[scale == 0] = 1.0
        E, D = E / scale, D / scale
    if E.shape == (n, 1) and D.shape == (p, 1) and np.all(E == 1) and np.all(D == 1):
        return "shared"
    sep_e = np.hstack([np.eye(n), np.zeros((n, p))])
    sep_d = np.hstack([np.zeros((p, n)), np.eye(p)])
    if E.shape == sep_e.shape and D.shape == sep_d.shape and np.array_equal(E, sep_e) \
            and np.array_equal(D, sep_d):
        return "separate"
    return "custom"


def _plain(v):
    """JSON-safe: numpy scalars to Python, non-finite floats to strings."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return _plain(v.tolist())
    if isinstance(v, (np.bool_, bool)):
        return bool(v)
    if isinstance(v, (np.integer,)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return v if np.isfinite(v) else str(v)
    return v


def write_json_atomic(path: str | os.PathLike, data: Any) -> None:
    """Write JSON to ``path`` via a temporary file and rename: never a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(_plain(data), fh, indent=1)
            fh.write("\n")
        from jaxobs._files import umask_mode

        os.chmod(tmp, umask_mode())  # mkstemp makes 0600; the user's umask decides
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_design(design: Design, path: str | os.PathLike) -> None:
    """Write ``design`` as JSON (atomically)."""
    write_json_atomic(path, design.to_json())


def _matrix(src: str, key: str, value, ndim: int = 2) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise JaxobsError(f"{src}: key {key!r} is not a numeric matrix") from exc
    if arr.ndim != ndim:
        raise JaxobsError(f"{src}: key {key!r} expected a {ndim}-d array, got shape {arr.shape}")
    return arr


def design_from_json(data: dict[str, Any], src: str = "design") -> Design:
    """Validate a parsed design file and build a ``Design``."""
    if not isinstance(data, dict):
        raise JaxobsError(f"{src}: expected a JSON object, got {type(data).__name__}")
    required = [f.name for f in dataclasses.fields(Design) if f.default is dataclasses.MISSING
                and f.default_factory is dataclasses.MISSING]
    missing = [k for k in required if k not in data]
    if missing:
        raise JaxobsError(f"{src}: missing key(s) {', '.join(missing)}")
    kw: dict[str, Any] = {}
    for key in _MATRIX_KEYS:
        if key in ("gamma", "M") and data[key] == []:  # no nonlinearity: 0 rows
            kw[key] = np.zeros((0, np.shape(data["C"])[1] if key == "gamma" else 0))
            continue
        kw[key] = _matrix(src, key, data[key])
    for key in _LIST_KEYS:
        if not isinstance(data[key], list) or not data[key]:
            raise JaxobsError(f"{src}: key {key!r} expected a non-empty list of matrices")
        kw[key] = tuple(_matrix(src, f"{key}[{j}]", a) for j, a in enumerate(data[key]))
    names = data["theta_names"]
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise JaxobsError(f"{src}: key 'theta_names' expected a list of strings")
    kw["theta_names"] = tuple(names)
    bounds = data["theta_bounds"]
    if not isinstance(bounds, dict):
        raise JaxobsError(f"{src}: key 'theta_bounds' expected {{name: [lo, hi]}}")
    tb = {}
    for name, pair in bounds.items():
        if (not isinstance(pair, (list, tuple)) or len(pair) != 2
                or not all(isinstance(v, (int, float)) for v in pair) or pair[0] > pair[1]):
            raise JaxobsError(f"{src}: theta_bounds[{name!r}] expected [lo, hi] with lo <= hi")
        tb[name] = (float(pair[0]), float(pair[1]))
    kw["theta_bounds"] = tb
    gp = data["gain_parameters"]
    if not isinstance(gp, list) or any(g not in names for g in gp):
        raise JaxobsError(f"{src}: key 'gain_parameters' expected names from theta_names")
    kw["gain_parameters"] = tuple(gp)
    for key in ("mu", "sigma", "max_vertex_eig", "solve_seconds"):
        try:
            kw[key] = float(data[key])
        except (TypeError, ValueError) as exc:
            raise JaxobsError(f"{src}: key {key!r} expected a number, got {data[key]!r}") from exc
    for key in ("feasible", "verified"):
        if not isinstance(data[key], bool):
            raise JaxobsError(f"{src}: key {key!r} expected true or false")
        kw[key] = data[key]
    kw["method"] = str(data["method"])
    kw["status"] = str(data["status"])
    for key in ("system", "notes"):
        if key in data:
            kw[key] = str(data[key])
    if data.get("gain_bound") is not None:
        kw["gain_bound"] = float(data["gain_bound"])
    if "checks" in data:
        kw["checks"] = dict(data["checks"])
    if "synthesis" in data:
        kw["synthesis"] = dict(data["synthesis"])
    d = Design(**kw)
    n, p = d.C.shape[1], d.C.shape[0]
    q = d.E.shape[1]
    expect = {"E": (n, q), "D": (p, q), "P": (n, n)}
    for key, shape in expect.items():
        if getattr(d, key).shape != shape:
            raise JaxobsError(f"{src}: key {key!r} expected shape {shape}, got "
                              f"{getattr(d, key).shape}")
    if "noise_maps" in data and data["noise_maps"] != d.noise_maps:
        raise JaxobsError(f"{src}: key 'noise_maps' says {data['noise_maps']!r} but E, D are "
                          f"the {d.noise_maps!r} noise model")
    if len(d.L) != 1 + len(d.gain_parameters):
        raise JaxobsError(f"{src}: key 'L' expected {1 + len(d.gain_parameters)} matrices "
                          f"(L0 and one per gain parameter), got {len(d.L)}")
    for j, Lj in enumerate(d.L):
        if Lj.shape != (n, p):
            raise JaxobsError(f"{src}: key 'L[{j}]' expected shape {(n, p)}, got {Lj.shape}")
    return d


def load_design(path: str | os.PathLike) -> Design:
    """Read and validate a design file; a clear ``JaxobsError`` on any problem."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise JaxobsError(f"design file {str(path)!r} does not exist") from exc
    except json.JSONDecodeError as exc:
        raise JaxobsError(f"design file {str(path)!r} is not valid JSON: {exc}") from exc
    return design_from_json(data, src=f"design file {str(path)!r}")
