"""Levenberg-Marquardt as an optax gradient transformation: a least-squares step that vmaps.

Why not optax's L-BFGS: its zoom line search is a ``while_loop`` with ``cond`` branches. Under
``vmap`` every branch of every ``cond`` runs and every loop runs to the slowest member of the
batch, which made a vmapped batch of 8 drop fits 9x *slower* than fitting them one after another.
A fit of e_n has a handful of parameters and a sum-of-squares loss, the textbook case for
Levenberg-Marquardt: each iteration is one forward-mode Jacobian (the residual comes with it)
and one trial evaluation, with no data-dependent control flow, so a fixed number of iterations
in a ``lax.scan`` costs the same for every member of a batch and vmaps cleanly.

The transformation follows optax's conventions (``init``/``update`` with extra arguments, like
``optax.lbfgs`` takes ``value_fn``): ``update(grads, state, params, residual_fn=f, free=m)``
ignores ``grads`` (the Gauss-Newton step needs the Jacobian, which it computes from ``f``)
and returns the accepted step, or zeros when the trial step did not lower the loss. Apply it
with ``optax.apply_updates``. Damping follows Nielsen (1999): the gain ratio of actual to
predicted decrease scales lambda down smoothly on success and up geometrically on failure;
the damping matrix is Marquardt's diag(J^T J), floored so a flat direction stays regular.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax


class LMState(NamedTuple):
    damping: jnp.ndarray  # lambda
    growth: jnp.ndarray  # nu: factor lambda grows by on the next rejected step
    loss: jnp.ndarray  # 0.5 |r|^2 at the current parameters (inf before the first step)
    accepted: jnp.ndarray  # whether the last trial step was taken


def residual_and_jacobian(residual_fn, x):
    """(r, J) in one forward-mode pass (jacfwd carries the primal along)."""
    jac, r = jax.jacfwd(lambda y: (residual_fn(y),) * 2, has_aux=True)(x)
    return r, jac


def levenberg_marquardt(initial_damping: float = 1e-3, floor: float = 1e-9
                        ) -> optax.GradientTransformationExtraArgs:
    """Levenberg-Marquardt step for ``0.5 |residual_fn(params)|^2`` (params: a 1-D array)."""

    def init(params):
        z = jnp.zeros((), params.dtype)
        return LMState(z + initial_damping, z + 2.0, z + jnp.inf, jnp.zeros((), bool))

    def update(grads, state, params, *, residual_fn, free=None, **_):
        del grads
        free = jnp.ones_like(params) if free is None else free
        r, jac = residual_and_jacobian(residual_fn, params)
        jac = jac * free[None, :]
        loss = 0.5 * jnp.sum(r**2)
        a = jac.T @ jac
        g = jac.T @ r
        diag = jnp.diag(a)
        scale = jnp.maximum(diag, floor * jnp.maximum(jnp.max(diag), 1.0))
        lhs = a + state.damping * jnp.diag(scale) + jnp.diag(1.0 - free)
        step = -jnp.linalg.solve(lhs, g) * free
        r_new = residual_fn(params + step)
        loss_new = 0.5 * jnp.sum(r_new**2)
        predicted = -(g @ step + 0.5 * step @ (a @ step))
        rho = (loss - loss_new) / jnp.where(predicted > 0, predicted, 1.0)
        ok = jnp.isfinite(loss_new) & jnp.all(jnp.isfinite(step)) & (predicted > 0) & (rho > 1e-4)
        shrink = jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        damping = jnp.where(ok, state.damping * shrink, state.damping * state.growth)
        damping = jnp.clip(damping, 1e-12, 1e12)
        growth = jnp.where(ok, 2.0, 2.0 * state.growth)
        new = LMState(damping, jnp.minimum(growth, 1e6), jnp.where(ok, loss_new, loss), ok)
        return jnp.where(ok, step, 0.0), new

    return optax.GradientTransformationExtraArgs(init, update)


def minimize(residual_fn, x0, iterations: int, free=None, initial_damping: float = 1e-3):
    """Run ``iterations`` Levenberg-Marquardt steps from x0; returns (x, loss per iteration).

    The loss recorded for iteration i is the loss after it (accepted or not). Fixed length, no
    data-dependent control flow: vmap-safe and jit-friendly.
    """
    opt = levenberg_marquardt(initial_damping)

    def body(carry, _):
        x, state = carry
        updates, state = opt.update(None, state, x, residual_fn=residual_fn, free=free)
        return (optax.apply_updates(x, updates), state), state.loss

    (x, _), losses = jax.lax.scan(body, (x0, opt.init(x0)), None, length=iterations)
    return x, losses
