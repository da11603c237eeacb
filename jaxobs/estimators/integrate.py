"""Between samples: one transition for every filter, Euler or an explicit Runge-Kutta tableau
with substeps, per seed.

    F = transition(f, dt, tableau_for("tsit5"), substeps=4)    # F(x, u) -> x after dt
    y1 = propagate(vf, y0, dt, tab, substeps)                   # any pytree y' = vf(y)

A tableau is data (``Tableau``: c, a, b), read from diffrax's solvers (``tableau_for``), the way
diffrax writes every Runge-Kutta method over one implementation; ``rk_step`` is that
implementation here: the same arithmetic as the diffrax solver's step up to the order of the
additions, without diffrax's stage loop and adjoint wrappers, so that the fast path's
entry-by-entry evaluation sees every stage (``linalg.stage`` marks each stage derivative:
computed once, not inside every later stage that uses it).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import numpy as np

from jaxobs._validation import JaxobsError
from jaxobs.estimators.linalg import stage

#: scheme name -> the name of its diffrax solver class (``solver_class``: diffrax is imported
#: only when a tableau other than Euler's is read, which keeps it out of the CLI's start-up)
SOLVERS = {
    "euler": "Euler",
    "heun": "Heun",
    "midpoint": "Midpoint",
    "ralston": "Ralston",
    "bosh3": "Bosh3",
    "tsit5": "Tsit5",
    "dopri5": "Dopri5",
}


def solver_class(name: str):
    """The diffrax solver class of the scheme ``name`` (a key of ``SOLVERS``)."""
    import diffrax

    return getattr(diffrax, SOLVERS[name])


class Tableau(NamedTuple):
    """An explicit Runge-Kutta tableau: stage i+1 at c[i] from a[i] (weights of stages 0..i);
    the step's result weights every stage by b."""

    c: tuple[float, ...]
    a: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    name: str = "rk"


EULER = Tableau((), (), (1.0,), "euler")
#: the classical fourth-order Runge-Kutta method (diffrax has no solver of that name)
RK4 = Tableau((0.5, 0.5, 1.0), ((0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)),
              (1 / 6, 1 / 3, 1 / 3, 1 / 6), "rk4")
#: every scheme a filter's transition or moment ODE can use: diffrax's solvers and "rk4"
SCHEMES = (*SOLVERS, "rk4")


def tableau_of(solver) -> Tableau:
    """The tableau of a diffrax explicit Runge-Kutta solver (``diffrax.Euler`` included)."""
    import diffrax

    if isinstance(solver, diffrax.Euler):
        return EULER
    tab = getattr(solver, "tableau", None)
    if tab is None or not hasattr(tab, "a_lower"):
        raise JaxobsError(f"solver: expected an explicit Runge-Kutta solver, got {solver!r}")
    return Tableau(
        tuple(float(v) for v in np.asarray(tab.c)),
        tuple(tuple(float(v) for v in np.asarray(row)) for row in tab.a_lower),
        tuple(float(v) for v in np.asarray(tab.b_sol)),
        type(solver).__name__.lower(),
    )


def tableau_for(name: str, label: str = "solver") -> Tableau:
    """The tableau of the scheme named ``name`` (one of ``SCHEMES``); ``label`` names the
    argument in the error."""
    if name == "rk4":
        return RK4
    if name not in SOLVERS:
        raise JaxobsError(f"{label}: expected one of {', '.join(SCHEMES)}, got {name!r}")
    if name == "euler":  # diffrax.Euler's (``tableau_of``), without importing diffrax
        return EULER
    return tableau_of(solver_class(name)())


def check_positive_int(name: str, value) -> int:
    """``value`` as an int, or a ``JaxobsError`` naming ``name`` unless it is an integer >= 1."""
    if isinstance(value, bool) or int(value) != value or value < 1:
        raise JaxobsError(f"{name}: expected a positive integer, got {value!r}")
    return int(value)


def _needed_stages(tab: Tableau) -> list[bool]:
    n = len(tab.b)
    need = [b != 0 for b in tab.b]
    for i in reversed(range(1, n)):  # stage i uses a[i-1][j] for j < i
        if need[i]:
            for j, aij in enumerate(tab.a[i - 1]):
                need[j] = need[j] or aij != 0
    return need


def _combine(y, dt, weights, ks):
    terms = [(w, k) for w, k in zip(weights, ks, strict=False) if w != 0]
    if not terms:
        return y

    def comb(y0, *kk):
        acc = terms[0][0] * kk[0]
        for (w, _), k in zip(terms[1:], kk[1:], strict=True):
            acc = acc + w * k
        return y0 + dt * acc

    return jax.tree_util.tree_map(comb, y, *[k for _, k in terms])


def rk_step(vf: Callable, y, dt: float, tab: Tableau, *, stage_all: bool = True):
    """One explicit Runge-Kutta step of the autonomous y' = vf(y) (y any pytree of arrays).

    Stages that the result does not use (the first-same-as-last stage of Tsit5, Dopri5) are
    skipped. ``stage_all`` False leaves unmarked the stage derivatives that only the result
    uses (Euler's one stage, an RK method's last): read once, a stage boundary there would only
    add a stage to the fast path (the arm's EKF: one more materialized Jacobian per step)."""
    need = _needed_stages(tab)
    later = [any(need[j] and tab.a[j - 1][i] != 0 for j in range(i + 1, len(tab.b)))
             for i in range(len(tab.b))]

    def mark(i, k):
        return stage(k) if stage_all or later[i] else k

    ks = [mark(0, vf(y))]
    for i in range(1, len(tab.b)):
        if not need[i]:
            ks.append(None)
            continue
        ks.append(mark(i, vf(_combine(y, dt, tab.a[i - 1], ks))))
    return _combine(y, dt, tab.b, ks)


def propagate(vf: Callable, y, dt: float, tab: Tableau = EULER, substeps: int = 1):
    """``substeps`` Runge-Kutta steps of size dt / substeps of y' = vf(y) (unrolled); every
    stage derivative marked (``rk_step``) except those only the last step's result reads."""
    h = dt / substeps
    for i in range(substeps):
        y = rk_step(vf, y, h, tab, stage_all=i < substeps - 1)
    return y


def transition(f: Callable, dt: float, tab: Tableau = EULER, substeps: int = 1) -> Callable:
    """F(x, u): x' = f(x, u) (u held) propagated over dt; Euler by default, x + dt f(x, u)."""
    return lambda x, u: propagate(lambda z: f(z, u), x, dt, tab, substeps)
