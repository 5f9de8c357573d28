"""Gradients of a tracking cost with respect to the gains, against finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ftdo_jax import Gains, SinusoidReference, TwoLinkArm, simulate

ARM = TwoLinkArm()
NAMES = ("k0", "k1", "alpha", "beta", "kappa1", "kappa2", "kappa3", "kappa4")


def _arrays(g):
    return g.replace(**{k: jnp.asarray(getattr(g, k), float) for k in NAMES + ("alpha1", "beta1")})


def tracking_cost(gains, t_final, q0=(0.2, 0.2), dq0=None, eps=1e-4):
    tr = simulate(ARM, gains, jnp.asarray(q0), dq0, t_final=t_final, eps=eps, save_every=10)
    e1 = tr.q - tr.q_ref
    return jnp.sum(e1[:-1] ** 2) * (tr.t[1] - tr.t[0])


def _flat(g):
    return jnp.concatenate([jnp.ravel(getattr(g, k)) for k in NAMES])


def _unflat(g, v):
    out, i = {}, 0
    for k in NAMES:
        size = jnp.size(getattr(g, k))
        out[k] = v[i:i + size].reshape(jnp.shape(getattr(g, k)))
        i += size
    return g.replace(**out)


def _check_against_fd(t_final):
    g0 = _arrays(Gains())
    v0 = _flat(g0)
    cost = jax.jit(lambda v: tracking_cost(_unflat(g0, v), t_final))
    grad = np.asarray(jax.jit(jax.grad(lambda v: tracking_cost(_unflat(g0, v), t_final)))(v0))
    h = 1e-5 * np.abs(np.asarray(v0))
    eye = np.eye(v0.size)
    plus = jax.vmap(cost)(v0 + eye * h)
    minus = jax.vmap(cost)(v0 - eye * h)
    fd = np.asarray(plus - minus) / (2 * h)
    assert np.all(np.isfinite(grad))
    # κ3's gradient is ~1e-13, at the finite differences' round-off floor (cost·1e-16/h):
    # compare to 1e-4 relative above that floor
    floor = 1e-9 * np.max(np.abs(fd))
    np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=floor)
    assert np.sum(np.abs(fd) > 100 * floor) >= 10  # all but κ3 are tested relatively
    return grad


def test_gradient_matches_fd_2s():
    grad = _check_against_fd(2.0)
    assert np.abs(grad).max() > 0


@pytest.mark.slow
def test_gradient_matches_fd_40s():
    _check_against_fd(40.0)


def test_gradient_finite_when_starting_on_reference():
    """e1(0) = 0 and E(0) = 0: the singular points of every signed power."""
    ref = SinusoidReference()
    q0 = ref(jnp.asarray(0.0))
    dq0 = jax.jvp(ref, (jnp.asarray(0.0),), (jnp.asarray(1.0),))[1]
    g0 = _arrays(Gains())
    grad = jax.jit(jax.grad(lambda g: tracking_cost(g, 1.0, q0=q0, dq0=dq0)))(g0)
    for k in NAMES + ("alpha1", "beta1"):
        assert np.all(np.isfinite(np.asarray(getattr(grad, k)))), k
    # exact powers too: the value of the gradient is finite (though not sound)
    grad0 = jax.jit(jax.grad(lambda g: tracking_cost(g, 0.2, q0=q0, dq0=dq0, eps=0.0)))(g0)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(grad0))
