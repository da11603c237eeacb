"""The measurement updates of the Kalman-type filters, per seed, written once.

    update = measurement_update(model, R, iterations=1)
    x, P, r, nis, S, step = update(x, P, y, u)     # S: the innovation covariance

- linear output y = C x (``model.C`` not None): the Kalman update in Joseph form
  (``linalg.joseph_update``); iterating changes nothing, so it is done once;
- a measurement function h(x, u): the extended update, Gauss-Newton on
  |y - h(x)|^2_{R^-1} + |x - x_pred|^2_{P^-1} from x_0 = x_pred (Bell & Cathey 1993), with
  H_i = dh/dx(x_i) (``jax.jacfwd``) and each iterate the Joseph update of the prediction with the
  linearized measurement y - h(x_i) + H_i x_i. One iteration is the EKF's update; more are the
  iterated EKF's. The innovation, its covariance S and NIS reported are those at the prediction
  (iteration 0).

``update(x, P, y, u, R_k=None, mask=None)``: ``R_k`` (p, p) replaces the configured R for this
sample; ``mask`` (p,) bool leaves out the missing outputs (``linalg.masked_rows``: the update
with those rows removed; the innovation reported is 0 there, the NIS over the present ones, S
with the identity in the missing rows' block).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from jaxobs._validation import JaxobsError
from jaxobs.estimators.integrate import check_positive_int
from jaxobs.estimators.linalg import joseph_update, masked_rows, stage


def check_measurement(model, measurement: Callable | None) -> Callable | None:
    """``measurement`` h(x) as h(x, u) after checking it maps (n,) to (p,); None stays None
    (the model's own output)."""
    if measurement is None:
        return None
    n, p = model.n_states, model.n_outputs
    try:
        shape = jax.eval_shape(measurement, jax.ShapeDtypeStruct((n,), jnp.float64)).shape
    except Exception as exc:  # noqa: BLE001 - report any failure to trace h as bad input
        raise JaxobsError(f"measurement: h(x) fails on a ({n},) state: {exc}") from None
    if tuple(shape) != (p,):
        raise JaxobsError(f"measurement: expected h(x) of shape ({p},), got {tuple(shape)}")
    return lambda x, u: measurement(x)


def output_function(model, measurement: Callable | None = None,
                    use_input: bool = True) -> tuple[Callable, jax.Array | None]:
    """(h(x, u), C or None): the output the filters update with. ``measurement`` h(x)
    overrides the model's (then C is None); a linear model output gives its C."""
    h = check_measurement(model, measurement)
    if h is not None:
        return h, None
    C = getattr(model, "C", None)
    return (lambda x, u: model.output(x, u if use_input else None)), (
        None if C is None else jnp.asarray(C))


def extended_update(x, P, y, u, h: Callable, R, iterations: int = 1, mask=None):
    """Iterated extended update of N(x (n,), P (n, n)) with y (p,) = h(x, u) + v, v ~ N(0, R):
    (x+, P+, innovation (p,), NIS (), innovation covariance S (p, p), max |x_N - x_{N-1}| ());
    ``mask`` as the module's."""
    x_i = x
    for i in range(iterations):
        hx, H = h(x_i, u), stage(jax.jacfwd(lambda z: h(z, u))(x_i))
        z, Hm, Rm = masked_rows(mask, y - hx + H @ x_i, H, R)
        x_next, P_i, r_i, nis_i, S_i = joseph_update(x, P, z, Hm, Rm)
        if i == 0:
            r, nis, S = masked_rows(mask, y - hx, H, R)[0], nis_i, S_i
        step = jnp.max(jnp.abs(x_next - x_i))
        x_i = x_next
    return x_i, P_i, r, nis, S, step


def measurement_update(model, R, iterations: int = 1, *,
                       measurement: Callable | None = None, use_input: bool = True) -> Callable:
    """update(x, P, y, u, R_k=None, mask=None) -> (x+, P+, innovation, NIS, S, last
    Gauss-Newton step size) for ``model``'s output (module docstring); R (p, p) the measurement
    covariance."""
    iterations = check_positive_int("iterations", iterations)
    h, C = output_function(model, measurement, use_input)
    R = jnp.asarray(R)

    if C is not None:
        def linear(x, P, y, u, R_k=None, mask=None):
            return (*joseph_update(x, P, *masked_rows(mask, y, C, R if R_k is None else R_k)),
                    jnp.zeros((), dtype=x.dtype))

        return linear

    def extended(x, P, y, u, R_k=None, mask=None):
        return extended_update(x, P, y, u, h, R if R_k is None else R_k, iterations, mask)

    return extended
