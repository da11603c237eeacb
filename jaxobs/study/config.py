"""The study file (TOML): scenario, seeds, bounds, designs and estimators of a study.

The paper's study ships as ``jaxobs/study/paper.toml`` (the default of ``jaxobs reproduce``);
a user's file overrides any subset of its keys. Every table and key is checked: an unknown key or
a value of the wrong type raises ``JaxobsError`` naming the key and the file.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from importlib import resources
from pathlib import Path
from typing import Any

from jaxobs._validation import JaxobsError

ESTIMATOR_ROWS = ("nlpv", "nlpv-dmvt", "nlpv-h2", "nlpv-shared", "nlpv-paper", "ekf", "ekf-cd",
                  "ukf", "iekf", "mhe")
DESIGN_METHODS = ("nlpv", "dmvt", "qlpv")


@dataclasses.dataclass(frozen=True)
class ScenarioConfig:
    """The truth: x0, sample time, horizon, noise convention, noise maps and variance; and the
    estimators' start: ``x0_hat`` (n entries; [] = zero) and ``P0`` (1, n or n*n entries: c I,
    the diagonal, or the matrix row by row; [] = each estimator's default: [ekf] p0 I, MHE's
    prior weight)."""

    x0: list[float] = dataclasses.field(default_factory=lambda: [1.0, 1.0, 1.0, 1.0])
    x0_hat: list[float] = dataclasses.field(default_factory=list)
    P0: list[float] = dataclasses.field(default_factory=list)
    dt: float = 0.001
    t_final: float = 15.0
    noise: str = "paper"
    noise_maps: str = "separate"
    variance: float = 0.1
    windows: list[list[float]] = dataclasses.field(
        default_factory=lambda: [[0.0, 15.0], [5.0, 15.0]]
    )


@dataclasses.dataclass(frozen=True)
class SystemConfig:
    """The plant: "" for the paper's two-link arm, or ``factory = "MODULE:FACTORY"`` returning
    a user's system of the model protocol (``ControlAffineSystem``, ``StateSpaceModel``:
    continuous or discrete time, any measurement function) or ``Scenario``
    (``jaxobs.systems.loading``; [scenario]'s keys still set the grid, x0, noise and variance,
    the system keeps its own E and D)."""

    factory: str = ""


#: what needs the arm's structure (its NLPV embedding, the design inputs): refused with a factory
ARM_ONLY_ESTIMATORS = ("nlpv", "nlpv-dmvt", "nlpv-h2", "nlpv-shared", "nlpv-paper")
#: the rows that run on a continuous-time model only (refused for a discrete-time factory)
CONTINUOUS_ONLY_ESTIMATORS = ("ekf-cd",)


@dataclasses.dataclass(frozen=True)
class SeedsConfig:
    """Seed counts: ``count`` for every estimator, ``mhe_fine`` for MHE at the finest MHE dt."""

    count: int = 1000
    mhe_fine: int = 100
    single_run: int = 0


@dataclasses.dataclass(frozen=True)
class BoundsConfig:
    """Where the theta box comes from: the paper's printed bounds or simulation (empirical)."""

    source: str = "paper"
    seeds: int = 20
    margin: float = 0.0


@dataclasses.dataclass(frozen=True)
class DesignConfig:
    """Designs of Table 1 (the paper's shared noise), each solved as printed and with
    ``gain_bound``; ``observer_shared`` picks the one the "nlpv-shared" row runs. The rows on the
    study's truth ("nlpv", "nlpv-dmvt", "nlpv-h2") get their own designs, solved for the
    scenario's noise maps; ``observer`` ("bounded" or "printed") sets the gain bound of the
    Theorem 1 row; ``scheduling`` "clipped" (theta(y) clipped into the design's box, so the
    LMI covers every theta the observer uses) or "raw"."""

    methods: list[str] = dataclasses.field(default_factory=lambda: list(DESIGN_METHODS))
    sigma: float = 0.01
    gain_bound: float = 100.0
    sweep: list[float] = dataclasses.field(
        default_factory=lambda: [2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0, 1000.0, 1e4]
    )
    observer: str = "bounded"
    observer_shared: str = "printed"
    scheduling: str = "clipped"


@dataclasses.dataclass(frozen=True)
class EKFConfig:
    """Filter noise statistics as in the paper convention: per-step process covariance
    ``process_variance * dt^2 * I``, measurement covariance ``measurement_variance * I``."""

    process_variance: float = 0.1
    measurement_variance: float = 0.1
    p0: float = 1.0


@dataclasses.dataclass(frozen=True)
class MHEConfig:
    """MHE rows: one per sample time in ``dts`` (each a whole multiple of scenario.dt)."""

    dts: list[float] = dataclasses.field(default_factory=lambda: [0.1, 0.05, 0.001])
    horizon: int = 10
    arrival_weight: float = 100.0
    process_weight: float = 200.0
    measurement_weight: float = 1.0
    prior_weight: float = 1.0
    max_iters: int = 0  # 0: the solver's default
    weighting: str = "noise-model"  # or "paper": the printed weights above in every row


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """A whole study; ``estimators`` lists the Table 2 rows to run, in order."""

    system: SystemConfig = dataclasses.field(default_factory=SystemConfig)
    scenario: ScenarioConfig = dataclasses.field(default_factory=ScenarioConfig)
    seeds: SeedsConfig = dataclasses.field(default_factory=SeedsConfig)
    bounds: BoundsConfig = dataclasses.field(default_factory=BoundsConfig)
    design: DesignConfig = dataclasses.field(default_factory=DesignConfig)
    ekf: EKFConfig = dataclasses.field(default_factory=EKFConfig)
    mhe: MHEConfig = dataclasses.field(default_factory=MHEConfig)
    estimators: list[str] = dataclasses.field(default_factory=lambda: list(ESTIMATOR_ROWS))
    figures: bool = True

    def to_json(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_CHOICES = {
    "scenario.noise": ("paper", "sde", "none"),
    "scenario.noise_maps": ("separate", "shared"),
    "bounds.source": ("paper", "empirical"),
    "design.observer": ("bounded", "printed"),
    "design.observer_shared": ("bounded", "printed"),
    "design.scheduling": ("clipped", "raw"),
    "mhe.weighting": ("paper", "noise-model"),
}
_LIST_CHOICES = {"design.methods": DESIGN_METHODS, "estimators": ESTIMATOR_ROWS}


def _check_type(value, tp, key: str, src: str):
    origin = typing.get_origin(tp)
    if origin is list:
        (inner,) = typing.get_args(tp)
        if not isinstance(value, list):
            raise JaxobsError(f"{src}: key {key!r} expected a list, got {type(value).__name__}")
        return [_check_type(v, inner, f"{key}[{i}]", src) for i, v in enumerate(value)]
    if origin in (typing.Union, types.UnionType):
        raise TypeError("unions are not used in the study schema")
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise JaxobsError(f"{src}: key {key!r} expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise JaxobsError(f"{src}: key {key!r} expected an integer, got {value!r}")
        return value
    if tp is bool or tp is str:
        if not isinstance(value, tp):
            raise JaxobsError(f"{src}: key {key!r} expected a {tp.__name__}, got {value!r}")
        return value
    raise TypeError(tp)


def _build(cls, data: dict, prefix: str, src: str):
    if not isinstance(data, dict):
        raise JaxobsError(f"{src}: key {prefix.rstrip('.')!r} expected a table")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise JaxobsError(
            f"{src}: unknown key {prefix + unknown[0]!r} (known: {', '.join(sorted(names))})"
        )
    kw = {}
    for name, value in data.items():
        key = prefix + name
        tp = hints[name]
        if dataclasses.is_dataclass(tp):
            kw[name] = _build(tp, value, key + ".", src)
            continue
        value = _check_type(value, tp, key, src)
        if key in _CHOICES and value not in _CHOICES[key]:
            raise JaxobsError(f"{src}: key {key!r} expected one of {_CHOICES[key]}, got {value!r}")
        if key in _LIST_CHOICES:
            bad = [v for v in value if v not in _LIST_CHOICES[key]]
            if bad:
                raise JaxobsError(
                    f"{src}: key {key!r} has {bad[0]!r}, expected items of {_LIST_CHOICES[key]}"
                )
        kw[name] = value
    return cls(**kw)


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
    return out


def default_study_path() -> Path:
    return Path(str(resources.files("jaxobs.study") / "paper.toml"))


def _read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise JaxobsError(f"study file {str(path)!r} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise JaxobsError(f"study file {str(path)!r} is not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise JaxobsError(f"study file {str(path)!r} is not UTF-8 text (byte {exc.start}: "
                          f"{exc.reason})") from None
    except OSError as exc:
        raise JaxobsError(f"study file {str(path)!r} cannot be read: {exc.strerror or exc}") \
            from None


def load_study(path: str | Path | None = None) -> StudyConfig:
    """The paper's study, with the keys of the TOML file at ``path`` (if given) on top."""
    base = _read_toml(default_study_path())
    data = base
    src = f"study file {str(default_study_path())!r}"
    if path is not None:
        src = f"study file {str(path)!r}"
        user = _read_toml(Path(path))
        _build(StudyConfig, user, "", src)  # report the user's own key errors first
        data = _merge(base, user)
    cfg = _build(StudyConfig, data, "", src)
    validate_study(cfg, src)
    return cfg


def validate_study(cfg: StudyConfig, src: str = "study") -> None:
    """Cross-field checks: positive sizes, windows inside the horizon, MHE dts on the grid."""
    from jaxobs._validation import steps_for

    sc = cfg.scenario
    try:
        steps_for(sc.dt, sc.t_final, dt_name="scenario.dt", t_name="scenario.t_final")
    except JaxobsError as exc:
        raise JaxobsError(f"{src}: {exc}") from None
    for i, w in enumerate(sc.windows):
        if len(w) != 2 or not 0.0 <= w[0] < w[1] <= sc.t_final + 1e-12:
            raise JaxobsError(
                f"{src}: key 'scenario.windows[{i}]' expected [t0, t1] inside [0, t_final], "
                f"got {w}"
            )
    for key, val in (("seeds.count", cfg.seeds.count), ("seeds.mhe_fine", cfg.seeds.mhe_fine),
                     ("bounds.seeds", cfg.bounds.seeds), ("mhe.horizon", cfg.mhe.horizon)):
        if val < 1:
            raise JaxobsError(f"{src}: key {key!r} expected at least 1, got {val}")
    for key, val in (("scenario.variance", sc.variance), ("design.sigma", cfg.design.sigma),
                     ("design.gain_bound", cfg.design.gain_bound),
                     ("ekf.process_variance", cfg.ekf.process_variance),
                     ("ekf.measurement_variance", cfg.ekf.measurement_variance),
                     ("ekf.p0", cfg.ekf.p0)):
        if not val > 0:
            raise JaxobsError(f"{src}: key {key!r} expected a positive number, got {val}")
    if not cfg.estimators:
        raise JaxobsError(f"{src}: key 'estimators' expected at least one of {ESTIMATOR_ROWS}, "
                          "got []")
    if not all(abs(v) < float("inf") for v in sc.x0):
        raise JaxobsError(f"{src}: key 'scenario.x0' expected finite numbers, got {sc.x0}")
    if not cfg.system.factory and len(sc.x0) != 4:
        raise JaxobsError(f"{src}: key 'scenario.x0' expected 4 numbers (the arm's q1, q2, "
                          f"q1-dot, q2-dot), got {len(sc.x0)}")
    n = len(sc.x0)
    if sc.x0_hat and (len(sc.x0_hat) != n or not all(abs(v) < float("inf") for v in sc.x0_hat)):
        raise JaxobsError(f"{src}: key 'scenario.x0_hat' expected [] or {n} finite numbers (one "
                          f"per state, as scenario.x0), got {sc.x0_hat}")
    if sc.P0:
        covariance_from_entries(f"{src}: key 'scenario.P0'", sc.P0, n)
    m = cfg.mhe
    for key, val in (("mhe.arrival_weight", m.arrival_weight),
                     ("mhe.process_weight", m.process_weight),
                     ("mhe.measurement_weight", m.measurement_weight),
                     ("mhe.prior_weight", m.prior_weight)):
        if not 0 < val < float("inf"):  # checked under any weighting, before any work
            raise JaxobsError(f"{src}: key {key!r} expected a positive number, got {val}")
    if m.max_iters < 0:
        raise JaxobsError(f"{src}: key 'mhe.max_iters' expected 0 (the solver's default) or "
                          f"more, got {m.max_iters}")
    if not 0 <= cfg.bounds.margin < float("inf"):
        raise JaxobsError(f"{src}: key 'bounds.margin' expected a non-negative number, got "
                          f"{cfg.bounds.margin}")
    for i, k in enumerate(cfg.design.sweep):
        if not k > 0:
            raise JaxobsError(f"{src}: key 'design.sweep[{i}]' expected a positive gain bound, "
                              f"got {k}")
    for i, mdt in enumerate(cfg.mhe.dts):
        ratio = mdt / sc.dt
        if mdt <= 0 or abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio):
            raise JaxobsError(
                f"{src}: key 'mhe.dts[{i}]' = {mdt} is not a whole multiple of scenario.dt = "
                f"{sc.dt}"
            )
    if cfg.seeds.single_run >= cfg.seeds.count or cfg.seeds.single_run < 0:
        raise JaxobsError(f"{src}: key 'seeds.single_run' expected a seed in "
                          f"0..{cfg.seeds.count - 1} (seeds.count - 1), got {cfg.seeds.single_run}")
    if cfg.system.factory:  # a user's system: nothing that needs the arm's structure
        arm_rows = [e for e in cfg.estimators if e in ARM_ONLY_ESTIMATORS]
        if arm_rows:
            raise JaxobsError(f"{src}: key 'estimators' has {arm_rows[0]!r}, which needs the "
                              "two-link arm's NLPV embedding (an LMI design); with [system] "
                              "factory list only ekf, ekf-cd, ukf, iekf, mhe")
        for key, val in (("design.methods", cfg.design.methods),
                         ("design.sweep", cfg.design.sweep)):
            if val:
                raise JaxobsError(f"{src}: key {key!r} designs observers for the two-link arm "
                                  "only; with [system] factory set it to []")


def covariance_from_entries(what: str, values, n: int):
    """An (n, n) covariance from 1 (c I), n (the diagonal) or n*n (row by row) numbers, checked
    positive definite; errors start with ``what`` (the key or flag)."""
    import numpy as np

    from jaxobs._validation import check_pd

    vals = np.asarray(values, dtype=float).ravel()
    sizes = tuple(dict.fromkeys((1, n, n * n)))
    if vals.size not in sizes or not np.all(np.isfinite(vals)):
        want = " or ".join(str(k) for k in sizes)
        raise JaxobsError(f"{what}: expected {want} finite number(s), got "
                          f"{np.asarray(values).tolist()}")
    P0 = (vals[0] * np.eye(n) if vals.size == 1 else np.diag(vals) if vals.size == n
          else vals.reshape(n, n))
    return check_pd(what, P0)


def initial_options(cfg: StudyConfig, estimator: str) -> dict:
    """The options ``x0_hat``, ``P0`` of a row running ``estimator`` from [scenario]'s keys
    (absent when the key is []; nlpv, which has no covariance, takes no P0)."""
    import numpy as np

    sc, out = cfg.scenario, {}
    if sc.x0_hat:
        out["x0_hat"] = np.asarray(sc.x0_hat, dtype=float)
    if sc.P0 and estimator != "nlpv":
        out["P0"] = covariance_from_entries("study: key 'scenario.P0'", sc.P0, len(sc.x0))
    return out


def check_rows_for_model(cfg: StudyConfig, model, src: str = "study") -> None:
    """Refuse the rows of ``cfg.estimators`` that cannot run ``model`` ([system] factory's):
    one line naming the row (a discrete-time model: ekf-cd)."""
    from jaxobs.systems.model import is_discrete

    if is_discrete(model):
        bad = [e for e in cfg.estimators if e in CONTINUOUS_ONLY_ESTIMATORS]
        if bad:
            raise JaxobsError(f"{src}: key 'estimators' has {bad[0]!r}, which needs a "
                              f"continuous-time model; [system] factory "
                              f"{cfg.system.factory!r} is discrete-time (use ekf, ukf, iekf)")


def quick(cfg: StudyConfig) -> StudyConfig:
    """A small version of a study for smoke runs and tests: at most 8 seeds, 2 for the fine MHE,
    4 for the bounds, the first 3 gain bounds of the sweep, and without the "nlpv-h2" row (its
    design, 256 vertices, is the slowest solve); see ``config_changes`` for what it changed."""
    count = min(cfg.seeds.count, 8)
    return dataclasses.replace(
        cfg, estimators=[e for e in cfg.estimators if e != "nlpv-h2"],
        seeds=dataclasses.replace(cfg.seeds, count=count,
                                  mhe_fine=min(cfg.seeds.mhe_fine, 2),
                                  single_run=cfg.seeds.single_run if cfg.seeds.single_run < count
                                  else 0),
        bounds=dataclasses.replace(cfg.bounds, seeds=min(cfg.bounds.seeds, 4)),
        design=dataclasses.replace(cfg.design, sweep=cfg.design.sweep[:3]),
    )


def config_changes(before: StudyConfig, after: StudyConfig) -> list[str]:
    """The keys ``after`` changes, as "key old -> new" (lists of more than 4 items by length)."""
    def show(v):
        return f"{len(v)} items" if isinstance(v, list) and len(v) > 4 else repr(v)

    def walk(a: dict, b: dict, prefix: str):
        for k in a:
            if isinstance(a[k], dict):
                yield from walk(a[k], b[k], f"{prefix}{k}.")
            elif a[k] != b[k]:
                yield f"{prefix}{k} {show(a[k])} -> {show(b[k])}"

    return list(walk(before.to_json(), after.to_json(), ""))
