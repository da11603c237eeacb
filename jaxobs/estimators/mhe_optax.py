"""The MHE window solvers as optax transformations, run by one jitted loop.

- ``scale_by_block_gauss_newton``: an optax ``GradientTransformationExtraArgs`` that turns the
  gradient g of the window cost J into the Gauss-Newton direction -(H + lambda diag H)^-1 g / 2,
  H the block-tridiagonal Gauss-Newton Hessian of J/2 at the current point, given to ``update``
  through the extra argument ``window`` (a ``WindowProblem``: the window's data and H's blocks),
  the way ``optax.lbfgs`` is given its ``value_fn``. One block-Cholesky sweep per update.
- ``gauss_newton(spec)``: that direction chained with ``optax.scale_by_backtracking_linesearch``
  (Armijo, full step first): the default MHE solver.
- ``lbfgs(spec)``: ``optax.lbfgs`` (zoom line search) in the variables w of z = z0 + L^-T w,
  L L^T the same block-tridiagonal Gauss-Newton Hessian (of J) at the warm start z0: preconditioned
  so that it converges on stiff weights (process weight 2e5 against measurement weight 10).
  ``"lbfgs-plain"`` is ``optax.lbfgs`` on z itself (no preconditioning).

``minimize`` is the loop they share: one ``lax.while_loop`` of ``opt.update`` steps that stops when
|grad J|_inf <= tol max(1, J) (converged), or when the step |dz|_inf <= step_tol max(1, |z|_inf)
(converged: the iterates stand still), or after ``max_iters`` steps (not converged).
``solve_window`` runs the chosen solver and attaches the implicit gradient of the optimum.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
from jaxtyping import Array

from jaxobs.estimators._mhe_solvers import (
    Model,
    NodeModel,
    WindowData,
    assemble,
    attach_implicit,
    block_cholesky_matvec,
    block_cholesky_solve_t,
    block_tridiag_cholesky,
    block_tridiag_solve,
    linearize,
    model_at_nodes,
    window_cost,
)


class SolverSpec(NamedTuple):
    """Static solver settings: name ('gauss-newton' | 'lbfgs' | 'lbfgs-plain'), max_iters,
    tol (on |grad J|_inf / max(1, J)), step_tol (on |dz|_inf / max(1, |z|_inf)), damping
    (Levenberg-Marquardt lambda of the Gauss-Newton direction)."""

    name: str
    max_iters: int
    tol: float
    damping: float
    step_tol: float = 1e-12


class SolveInfo(NamedTuple):
    """Per-window diagnostics: iterations (int), cost J, |grad J|_inf, converged (bool)."""

    iterations: Array
    cost: Array
    grad_norm: Array
    converged: Array


class WindowProblem(NamedTuple):
    """The extra argument ``window`` of the solvers' update: the window's data (``WindowData``)
    and the Gauss-Newton blocks of the Hessian of J/2 at the current point, diag (K, n, n) and
    off (K-1, n, n) (the line search's ``value_fn`` reads only ``data``)."""

    data: WindowData
    diag: Array
    off: Array


class BlockGaussNewtonState(NamedTuple):
    """State of ``scale_by_block_gauss_newton``: the Levenberg-Marquardt damping lambda ()."""

    damping: Array


def scale_by_block_gauss_newton(damping: float = 0.0) -> optax.GradientTransformationExtraArgs:
    """The (damped) Gauss-Newton direction of the window cost as an optax transformation.

    ``update(grad, state, params, *, window: WindowProblem, **extra)`` returns
    -(H + damping diag H)^-1 grad / 2 (K, n) with H the blocks in ``window`` (the Gauss-Newton
    Hessian of J/2, so the direction is that of J's Gauss-Newton model). H is positive definite
    (the prior term), so this is a descent direction for a line search chained after it.
    """

    def init(params):
        return BlockGaussNewtonState(jnp.asarray(damping, dtype=params.dtype))

    def update(updates, state, params=None, *, window: WindowProblem, **extra):
        del params, extra
        diag = window.diag
        if damping:
            dd = jnp.diagonal(diag, axis1=-2, axis2=-1)
            diag = diag + state.damping * jax.vmap(jnp.diag)(dd)
        return -0.5 * block_tridiag_solve(diag, window.off, updates), state

    return optax.GradientTransformationExtraArgs(init, update)


def gauss_newton(spec: SolverSpec) -> optax.GradientTransformationExtraArgs:
    """The default window solver: the Gauss-Newton direction, then Armijo backtracking from the
    full step (``increase_factor`` inf: every line search starts at step 1); the 1e-13 relative
    slack accepts a step that changes J only within round-off (near the optimum)."""
    return optax.chain(
        scale_by_block_gauss_newton(spec.damping),
        optax.scale_by_backtracking_linesearch(
            max_backtracking_steps=30, decrease_factor=0.5, increase_factor=math.inf,
            max_learning_rate=1.0, rtol=1e-13),
    )


class Evaluation(NamedTuple):
    """The loop's view of a point x (the optimizer's variables): value J, grad (d J / d x),
    z (K, n) the window states at x, grad_z (d J / d z), the update's extra arguments, and
    the model at z's nodes where the solver evaluated it (``NodeModel``, Gauss-Newton; else
    None)."""

    value: Array
    grad: Array
    z: Array
    grad_z: Array
    extra: dict
    nodes: NodeModel | None = None


def minimize(opt: optax.GradientTransformationExtraArgs, evaluate: Callable, value_fn: Callable,
             x0, spec: SolverSpec, ev0: Evaluation | None = None):
    """Run ``opt`` from x0 in one ``lax.while_loop``: (the last ``Evaluation``, SolveInfo);
    its ``z`` (K, n) is the solution.

    ``evaluate(x, opt_state)`` gives the ``Evaluation`` at x (``opt_state`` lets L-BFGS reuse its
    line search's value and gradient); ``value_fn(x, **extra)`` is the line search's objective;
    ``ev0`` the evaluation at x0 when the caller has it (else ``evaluate(x0)``).
    Stopping test: module docstring.
    """

    def test(ev: Evaluation, z_prev):
        gnorm = jnp.max(jnp.abs(ev.grad_z))
        grad_ok = gnorm <= spec.tol * jnp.maximum(1.0, ev.value)
        step = jnp.max(jnp.abs(ev.z - z_prev))
        step_ok = step <= spec.step_tol * jnp.maximum(1.0, jnp.max(jnp.abs(ev.z)))
        return gnorm, grad_ok | (step_ok & jnp.isfinite(ev.value))

    st0 = opt.init(x0)
    ev0 = evaluate(x0, st0) if ev0 is None else ev0
    _, done0 = test(ev0, ev0.z + jnp.inf)

    def cond(s):
        _, _, _, it, done = s
        return (~done) & (it < spec.max_iters)

    def body(s):
        x, ev, st, it, _ = s
        upd, st = opt.update(ev.grad, st, x, value=ev.value, grad=ev.grad, value_fn=value_fn,
                             **ev.extra)
        x_new = optax.apply_updates(x, upd)
        ev_new = evaluate(x_new, st)
        _, done = test(ev_new, ev.z)
        return x_new, ev_new, st, it + 1, done

    init = (x0, ev0, st0, jnp.asarray(0, jnp.int32), done0)
    _, ev, _, it, done = jax.lax.while_loop(cond, body, init)
    gnorm = jnp.max(jnp.abs(ev.grad_z))
    return ev, SolveInfo(it, ev.value, gnorm, done)


def _solve_gauss_newton(model: Model, spec: SolverSpec, z0, d: WindowData,
                        nodes0: NodeModel | None = None):
    """The Gauss-Newton chain from z0; ``nodes0`` the model at z0's nodes if known (the
    previous window's, shifted: then the first linearization costs no model evaluation, and
    the one ``model_at_nodes`` is that of the loop's body)."""

    def value_fn(z, window: WindowProblem):
        return window_cost(model, z, window.data)

    def evaluation(z, nodes):
        lin = assemble(model, z, d, nodes)
        g = 2.0 * lin.grad
        return Evaluation(lin.cost, g, z, g, {"window": WindowProblem(d, lin.diag, lin.off)},
                          nodes)

    def evaluate(z, _state):
        return evaluation(z, model_at_nodes(model, z, d.u))

    ev0 = None if nodes0 is None else evaluation(z0, nodes0)
    return minimize(gauss_newton(spec), evaluate, value_fn, z0, spec, ev0)


def _solve_lbfgs(model: Model, spec: SolverSpec, z0, d: WindowData, nodes0=None):
    """optax.lbfgs in w, z = z0 + L^-T w (L L^T the Gauss-Newton Hessian of J at z0)."""
    lin0 = linearize(model, z0, d)
    factor = block_tridiag_cholesky(2.0 * lin0.diag, 2.0 * lin0.off)

    def to_z(w):
        return z0 + block_cholesky_solve_t(factor, w)

    def value_fn(w):
        return window_cost(model, to_z(w), d)

    value_and_grad = optax.value_and_grad_from_state(value_fn)

    def evaluate(w, state):
        v, g = value_and_grad(w, state=state)
        return Evaluation(v, g, to_z(w), block_cholesky_matvec(factor, g), {})

    return minimize(optax.lbfgs(), evaluate, value_fn, jnp.zeros_like(z0), spec)


def _solve_lbfgs_plain(model: Model, spec: SolverSpec, z0, d: WindowData, nodes0=None):
    """optax.lbfgs (zoom line search) on J(z), no preconditioning."""

    def value_fn(z):
        return window_cost(model, z, d)

    value_and_grad = optax.value_and_grad_from_state(value_fn)

    def evaluate(z, state):
        v, g = value_and_grad(z, state=state)
        return Evaluation(v, g, z, g, {})

    return minimize(optax.lbfgs(), evaluate, value_fn, z0, spec)


SOLVERS = {"gauss-newton": _solve_gauss_newton, "lbfgs": _solve_lbfgs,
           "lbfgs-plain": _solve_lbfgs_plain}


def solve_window(model: Model, spec: SolverSpec, z0, d: WindowData):
    """Minimise the window cost from the warm start z0 (K, n): (z* (K, n), SolveInfo).

    z* is differentiable w.r.t. every leaf of ``d`` (implicit function theorem, whatever the
    solver); the warm start carries no derivative (the optimum does not depend on it).
    """
    z, info, _ = solve_window_warm(model, spec, z0, d)
    return z, info


def solve_window_warm(model: Model, spec: SolverSpec, z0, d: WindowData,
                      nodes0: NodeModel | None = None):
    """``solve_window`` given also the model at z0's nodes (``nodes0``, or None), returning
    also the model at z*'s nodes (``NodeModel``; None for the L-BFGS solvers, which do not
    evaluate it): (z*, SolveInfo, nodes*). Neither carries a derivative."""
    solver = SOLVERS[spec.name]
    stop = jax.lax.stop_gradient
    ev, info = solver(model, spec, stop(z0), stop(d), None if nodes0 is None else stop(nodes0))
    return attach_implicit(model, ev.z, d), info, ev.nodes


__all__ = [
    "BlockGaussNewtonState",
    "Evaluation",
    "SOLVERS",
    "SolveInfo",
    "SolverSpec",
    "WindowProblem",
    "gauss_newton",
    "minimize",
    "scale_by_block_gauss_newton",
    "solve_window",
    "solve_window_warm",
]
