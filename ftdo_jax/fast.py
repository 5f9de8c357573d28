"""A fast batched rollout of B-FTTC (+FTDO) on the two-link arm, struct-of-arrays.

``simulate`` vmapped over a batch is the reference; this module computes the
same closed loop (eqs. (8), (13)–(21), (30)–(31), (38)) with the same RK4 step,
only laid out for speed:

* **Struct of arrays.** Every joint signal is a separate ``(B,)`` array — the
  state is ``((q1, q2), (q̇1, q̇2), (Γ1, Γ2))`` — so every operation is a
  contiguous elementwise loop over the batch. ``vmap`` of the per-sample
  closed loop instead builds ``(B, 2)`` arrays and stacks/slices them, which the
  CPU backend compiles into strided, non-vectorised loops.
* **Nothing recorded.** The scan carries the state and, optionally, the
  integral of ‖e1‖² (the rectangle rule of :func:`ftdo_jax.trajectory_metrics`'s
  ``ise``), not the trajectory.
* **Sharded.** The batch is split over all local devices (on a CPU, one per
  core when ``--xla_force_host_platform_device_count`` is set, as ``ftdo`` does).
* **M·M⁻¹ cancelled** (``model_is_plant=True``, the default when ``model`` is
  the plant): with τ = M[…] + C q̇ + G (eq. 38) and the controller's model
  equal to the plant, eq. (8) gives q̈ = acc − M⁻¹Jᵀf and the observer's
  Γ̇ = acc + ω̂ exactly, so C and G drop out. With model error the full form
  is used.

The arm's M, C, G, J are the core's ``two_link_*_entries`` (eqs. (42)–(45),
the same functions ``mass_matrix`` & co. stack), the signed powers are
:func:`ftdo_jax.powers.sig_powers`, the references and forces are the core's
pytrees, and α̇_v is the forward-mode derivative of eq. (15), as in the core.
``tests/test_fast.py`` checks that the result equals ``simulate`` to 1e-10 in
float64. Other arms or controllers: use ``jax.vmap`` of ``simulate``.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from ftdo_jax._pytree import as_arrays
from ftdo_jax.arm import (
    TwoLinkArm,
    two_link_coriolis_entries,
    two_link_gravity_entries,
    two_link_jacobian_entries,
    two_link_mass_entries,
)
from ftdo_jax.controllers import get_controller
from ftdo_jax.disturbance import as_disturbance
from ftdo_jax.errors import ConfigError
from ftdo_jax.gains import Gains, validate_gains
from ftdo_jax.powers import DEFAULT_EPS, sig_powers
from ftdo_jax.reference import as_reference

#: Controllers with a struct-of-arrays closed loop here (for others, vmap ``simulate``).
SOA_CONTROLLERS = ("bfttc_ftdo", "bfttc")


class FastResult(NamedTuple):
    """Final state of a batch of rollouts (batch-leading).

    Attributes:
      q, dq: (B, 2) joint angles and rates at t_final.
      ctrl: (B, 2) the observer's Γ at t_final (``()`` for B-FTTC without it).
      ise: (B,) ∫‖e1‖² dt by the rectangle rule over the steps (the ``ise`` of
        :func:`ftdo_jax.trajectory_metrics` on a trajectory with save_every = 1).
      diverged: (B,) bool; t_diverged: (B,) time of divergence (+inf if none).
    """

    q: Any
    dq: Any
    ctrl: Any
    ise: Any
    diverged: Any
    t_diverged: Any


# ----------------------------------------------------------------- components


def _solve2(m11, m12, m21, m22, b0, b1):
    """m⁻¹ (b0, b1) for a 2×2 m, by Cramer's rule (as ``ftdo_jax.arm.solve_small``)."""
    det = m11 * m22 - m12 * m21
    return (m22 * b0 - m12 * b1) / det, (m11 * b1 - m21 * b0) / det


def _mat2(m, x0, x1):
    """(m x)_i for entries m = (m11, m12, m21, m22), summed as ``ftdo_jax.arm.matvec``."""
    return m[0] * x0 + m[1] * x1, m[2] * x0 + m[3] * x1


def _vel_tracking(g, j, e1, vd, de1, ad, eps):
    """α_v and α̇_v of joint j: eq. (15) and its derivative along (ė1, q̈_d)."""
    mn = g["mn"]

    def law(e, v):
        hi, lo = sig_powers(e, (2.0 - mn, mn), eps)
        return v - g["alpha"][j] * hi - g["beta"][j] * lo - g["k0"][j] * e

    return jax.jvp(law, (e1, vd), (de1, ad))


def _torque_acc(g, j, e2, dalpha_v, omega_hat, eps):
    """The bracket of eq. (38), joint j: −k1 e2 − α sig^{2−m/n}(e2) − β sig^{m/n}(e2) + α̇_v − ω̂."""
    mn = g["mn"]
    hi, lo = sig_powers(e2, (2.0 - mn, mn), eps)
    return -g["k1"][j] * e2 - g["alpha"][j] * hi - g["beta"][j] * lo + dalpha_v - omega_hat


def _observer(g, j, E, eps):
    """ω̂ of eq. (31), joint j."""
    p_a, p_b = sig_powers(E, (g["alpha1"][j], g["beta1"][j]), eps)
    return (g["kappa1"][j] * E + g["kappa2"][j] * p_a + g["kappa3"][j] * p_b
            + g["kappa4"][j] * jnp.tanh(E))


def signals(t, reference, disturbance, *, batched_reference=False, batched_disturbance=False):
    """The time-dependent inputs at t: ``(q_d, q̇_d, q̈_d, f)``, each a pair of
    joint components (derivatives by nested forward-mode autodiff, as the core)."""

    def ref(r, s):
        def qv(u):
            return jax.jvp(r, (u,), (jnp.ones_like(u),))

        (qd, vd), (_, ad) = jax.jvp(qv, (s,), (jnp.ones_like(s),))
        return qd, vd, ad

    qd, vd, ad = (jax.vmap(ref, in_axes=(0, None))(reference, t) if batched_reference
                  else ref(reference, t))
    f = jax.vmap(lambda d: d(t))(disturbance) if batched_disturbance else disturbance(t)
    return tuple((x[..., 0], x[..., 1]) for x in (qd, vd, ad, f))


def make_soa_vector_field(controller: str, eps: float, *, model_is_plant: bool):
    """The closed loop on struct-of-arrays state.

    Returns ``f(s, y, args) -> (dy, e1)``: ``s`` the :func:`signals` at the
    stage's time; ``y = (q, dq, ctrl)`` with each entry a pair of (B,) arrays
    (``ctrl = ()`` without an observer); ``args`` a dict with ``plant`` and
    ``model`` (two-link arms, leaves scalar or (B,)) and ``gains`` (a dict of
    joint-component pairs, :func:`gain_components`); ``e1`` is the tracking
    error at (t, y).
    """
    observer = controller == "bfttc_ftdo"

    def f(s, y, args):
        q, dq, gamma = y
        qd, vd, ad, (f0, f1) = s
        g = args["gains"]
        e1 = tuple(q[j] - qd[j] for j in range(2))
        acc, omega_hat = [], []
        for j in range(2):
            alpha_v, dalpha_v = _vel_tracking(g, j, e1[j], vd[j], dq[j] - vd[j], ad[j], eps)
            e2 = dq[j] - alpha_v
            w = _observer(g, j, dq[j] - gamma[j], eps) if observer else jnp.zeros_like(e2)
            omega_hat.append(w)
            acc.append(_torque_acc(g, j, e2, dalpha_v, w, eps))
        plant = args["plant"]
        m11, m12, m22 = two_link_mass_entries(plant, q)
        mp = (m11, m12, m12, m22)
        jac = two_link_jacobian_entries(plant, q)
        jf = _mat2((jac[0], jac[2], jac[1], jac[3]), f0, f1)  # Jᵀ f
        if model_is_plant:
            # τ − C q̇ − G = M acc exactly, so eq. (8) is q̈ = acc − M⁻¹Jᵀf.
            w0, w1 = _solve2(*mp, *jf)
            ddq = (acc[0] - w0, acc[1] - w1)
            nominal = tuple(acc)
        else:
            model = args["model"]
            c11, c12, c22 = two_link_mass_entries(model, q)
            mc = (c11, c12, c12, c22)
            cc = two_link_coriolis_entries(model, q, dq)
            gc = two_link_gravity_entries(model, q)
            ma, cv = _mat2(mc, *acc), _mat2(cc, *dq)
            tau = tuple(ma[i] + cv[i] + gc[i] for i in range(2))
            cvp = _mat2(two_link_coriolis_entries(plant, q, dq), *dq)
            gp = two_link_gravity_entries(plant, q)
            ddq = _solve2(*mp, *(tau[i] - cvp[i] - gp[i] - jf[i] for i in range(2)))
            nominal = _solve2(*mc, *(tau[i] - cv[i] - gc[i] for i in range(2)))
        dgamma = tuple(nominal[j] + omega_hat[j] for j in range(2)) if observer else ()
        return (tuple(dq), ddq, dgamma), e1

    return f


def _axpy(a, x, y):
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


def _per_sample_shape(x, batched):
    return x.shape[1:] if batched else x.shape


def gain_components(gains, batched: bool) -> dict:
    """Gains as a dict of joint-component pairs: ``{"k0": (k0_1, k0_2), ...}``.

    A scalar leaf gives the same value twice; a per-joint leaf its two entries.
    With ``batched`` each leaf has a leading batch axis.
    """
    out = {"mn": gains.m / gains.n}
    for name in ("k0", "k1", "alpha", "beta", "kappa1", "kappa2", "kappa3", "kappa4",
                 "alpha1", "beta1"):
        x = getattr(gains, name)
        shape = _per_sample_shape(x, batched)
        if shape == ():
            out[name] = (x, x)
        elif shape == (2,):
            out[name] = (x[..., 0], x[..., 1])
        else:
            raise ConfigError(f"gains.{name}", shape, "must be a scalar or one value per joint (2)")
    return out


def _finite_soa(y):
    ok = None
    for leaf in jax.tree_util.tree_leaves(y):
        fin = jnp.isfinite(leaf)
        ok = fin if ok is None else ok & fin
    return ok


#: RK4 as four identical stages: input y + a_s·k_{s−1}, weight w_s, signal time index.
_RK4_A = (0.0, 0.5, 0.5, 1.0)
_RK4_W = (1.0, 2.0, 2.0, 1.0)
_RK4_T = (0, 1, 1, 2)


def _scan_soa(f, y0, args, sig, *, dt, n_steps, q_bound, checkpoint, precompute):
    """RK4 over ``n_steps`` in ``lax.scan``; per-sample divergence freeze as
    :func:`ftdo_jax.integrate.rollout` (non-finite or |q| > q_bound).

    The four RK4 stages run as an inner ``lax.scan`` of one stage each, so each
    stage's derivative is materialised once (XLA's CPU fusion otherwise
    recomputes a stage's arithmetic inside each of the next stage's ~20 fused
    transcendental ops). The arithmetic is that of
    :func:`ftdo_jax.integrate.rk4_step`: stage inputs y + (dt/2)·k, and
    y + dt/6·(((k1 + 2 k2) + 2 k3) + k4).

    ``sig(t)`` gives the :func:`signals`. With ``precompute`` (unbatched
    reference and disturbance) they are tabulated for every stage time before
    the scan: evaluated inside, XLA fuses their sin/cos into the per-sample
    loops and computes them once per sample instead of once per step.
    """
    dtype = y0[0][0].dtype
    batch = y0[0][0].shape
    zeros = jax.tree_util.tree_map(jnp.zeros_like, y0)
    stage_a = jnp.asarray(_RK4_A, dtype) * dt
    stage_w = jnp.asarray(_RK4_W, dtype)
    stage_t = jnp.asarray(_RK4_T)

    def times(k):
        t = k.astype(dtype) * dt
        return t, t + dt / 2, t + dt

    def step(carry, xs):
        y, ise, div, t_div = carry
        k, table = xs
        t = times(k)
        s3 = table if precompute else tuple(sig(ti) for ti in t)

        def stage(c, st):
            k_prev, acc = c
            a, w, it = st
            s = jax.tree_util.tree_map(lambda *x: jnp.stack(x)[it], *s3)
            k_s, _ = f(s, _axpy(a, k_prev, y), args)
            return (k_s, jax.tree_util.tree_map(lambda u, v: u + w * v, acc, k_s)), None

        (_, acc), _ = jax.lax.scan(stage, (zeros, zeros), (stage_a, stage_w, stage_t))
        y_new = jax.tree_util.tree_map(lambda y0_, a_: y0_ + dt / 6 * a_, y, acc)
        qd = s3[0][0]
        e1 = (y[0][0] - qd[0], y[0][1] - qd[1])
        ise = ise + dt * (e1[0] ** 2 + e1[1] ** 2)
        ok = _finite_soa(y_new) & (jnp.abs(y_new[0][0]) <= q_bound) & (jnp.abs(y_new[0][1]) <= q_bound)
        newly = (~ok) & (~div)
        t_div = jnp.where(newly, t[0] + dt, t_div)
        div = div | (~ok)
        y_next = jax.tree_util.tree_map(lambda a, b: jnp.where(div, a, b), y, y_new)
        return (y_next, ise, div, t_div), None

    if checkpoint:
        step = jax.checkpoint(step)
    ks = jnp.arange(n_steps)
    table = jax.vmap(lambda k: tuple(sig(ti) for ti in times(k)))(ks) if precompute else None
    carry0 = (y0, jnp.zeros(batch, dtype), jnp.zeros(batch, bool), jnp.full(batch, jnp.inf, dtype))
    (y, ise, div, t_div), _ = jax.lax.scan(step, carry0, (ks, table))
    return y, ise, div, t_div


_LEAVES = ("arm", "model", "gains", "reference", "disturbance")


def make_fast_rollout(controller: str = "bfttc_ftdo", eps: float = DEFAULT_EPS, *, dt: float,
                      n_steps: int, q_bound: float = 100.0, model_is_plant: bool = False,
                      batched: tuple = (), checkpoint: bool = False):
    """A pure function ``run(arm, model, gains, reference, disturbance, q0, dq0) -> FastResult``.

    It is jittable and differentiable (e.g. ``jax.grad`` of ``run(...).ise.mean()``
    with respect to the gains); :func:`fast_rollout` wraps it with checks,
    ``jit`` and sharding.

    Args:
      controller: "bfttc_ftdo" or "bfttc" (see :data:`SOA_CONTROLLERS`).
      eps: signed-power regularisation (static).
      dt, n_steps: RK4 step and number of steps (static).
      q_bound: |q| beyond this counts as divergence.
      model_is_plant: cancel M·M⁻¹ (eq. 38 in eq. 8); only valid when the
        controller's model is the plant (``model`` is then not read).
      batched: names among ``("arm", "model", "gains", "reference",
        "disturbance")`` whose leaves carry a leading batch axis.
      checkpoint: wrap the step in ``jax.checkpoint`` (reverse mode stores
        only the carry of each step and recomputes the stages).

    The arrays are batch-leading: ``q0`` and ``dq0`` have shape (B, 2).
    """
    if controller not in SOA_CONTROLLERS:
        raise ConfigError("controller", controller, f"fast rollout supports {', '.join(SOA_CONTROLLERS)}")
    for name in batched:
        if name not in _LEAVES:
            raise ConfigError("batched", name, f"allowed: {', '.join(_LEAVES)}")
    observer = controller == "bfttc_ftdo"
    f = make_soa_vector_field(controller, eps, model_is_plant=model_is_plant)
    b_ref, b_dist = "reference" in batched, "disturbance" in batched

    def run(arm, model, gains, reference, disturbance, q0, dq0):
        q = (q0[:, 0], q0[:, 1])
        dq = (dq0[:, 0], dq0[:, 1])
        gamma = dq if observer else ()  # Γ(0) = q̇(0), docs/paper-notes.md, "Where the paper is silent"
        args = {"plant": arm, "model": model, "gains": gain_components(gains, "gains" in batched)}

        def sig(t):
            return signals(t, reference, disturbance, batched_reference=b_ref,
                           batched_disturbance=b_dist)

        (q, dq, gamma), ise, div, t_div = _scan_soa(
            f, (q, dq, gamma), args, sig, dt=dt, n_steps=n_steps, q_bound=q_bound,
            checkpoint=checkpoint, precompute=not (b_ref or b_dist))
        stack = lambda pair: jnp.stack(pair, axis=-1)  # noqa: E731
        return FastResult(stack(q), stack(dq), stack(gamma) if observer else (), ise, div, t_div)

    return run


def device_mesh(devices=None) -> Mesh:
    """A 1-D mesh ``("batch",)`` over ``devices`` (default: all local devices)."""
    devices = jax.local_devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), ("batch",))


def _shard_map(fn, mesh, in_specs, out_specs):
    if hasattr(jax, "shard_map"):
        return jax.shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs,
                             check_vma=False)
    from jax.experimental.shard_map import shard_map  # older JAX

    return shard_map(fn, mesh=mesh, in_specs=in_specs, out_specs=out_specs, check_rep=False)


@functools.lru_cache(maxsize=64)
def _compiled(controller, eps, dt, n_steps, q_bound, model_is_plant, batched, checkpoint, mesh):
    run = make_fast_rollout(controller, eps, dt=dt, n_steps=n_steps, q_bound=q_bound,
                            model_is_plant=model_is_plant, batched=batched, checkpoint=checkpoint)
    if mesh is None or mesh.size == 1:
        return jax.jit(run)
    P = PartitionSpec
    specs = tuple(P("batch") if name in batched else P() for name in _LEAVES)
    out = FastResult(P("batch"), P("batch"), P("batch"), P("batch"), P("batch"), P("batch"))
    if controller != "bfttc_ftdo":
        out = out._replace(ctrl=P())
    return jax.jit(_shard_map(run, mesh, specs + (P("batch"), P("batch")), out))


def _pad(tree, n_pad):
    """Append ``n_pad`` copies of the last sample along the batch axis."""
    return jax.tree_util.tree_map(
        lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], n_pad, axis=0)], axis=0), tree)


def fast_rollout(arm=None, gains=None, q0=(0.2, 0.2), dq0=None, *, t_final: float,
                 dt: float = 1e-3, controller: str = "bfttc_ftdo", eps: float = DEFAULT_EPS,
                 reference=None, disturbance=None, model=None, q_bound: float = 100.0,
                 batched: tuple = (), model_is_plant: bool | None = None, devices=None,
                 dtype=None) -> FastResult:
    """Final states of a batch of closed-loop rollouts, fast (struct of arrays, sharded).

    Equal to ``jax.vmap`` of :func:`ftdo_jax.simulate` (its last sample) to
    rounding; see the module docstring for what is done differently.

    Args:
      arm: the plant (``TwoLinkArm``; default ``TwoLinkArm()``).
      gains: ``Gains`` (default the paper's).
      q0: (B, 2) initial angles (a (2,) vector is one sample); dq0: (B, 2) or None (zeros).
      t_final, dt: horizon and RK4 step [s].
      controller: "bfttc_ftdo" or "bfttc".
      eps: signed-power regularisation (static); 0 = exact paper form.
      reference, disturbance: as in ``simulate`` (defaults: the paper's).
      model: the controller's arm (default: the plant).
      q_bound: |q| beyond this [rad] counts as divergence.
      batched: which of ``("arm", "model", "gains", "reference", "disturbance")``
        carry a leading batch axis of size B (a Monte Carlo study's draws).
      model_is_plant: cancel M·M⁻¹ in eq. (8); default True when ``model`` is
        None, False otherwise (pass True only when ``model`` equals the plant).
      devices: devices to shard the batch over (default: all local devices);
        a batch that does not divide evenly is padded and trimmed.
      dtype: floating dtype (default that of ``q0``, or JAX's default float).

    Returns:
      A :class:`FastResult` (batch-leading arrays).
    """
    arm = TwoLinkArm() if arm is None else arm
    gains = Gains() if gains is None else gains
    if model_is_plant is None:
        model_is_plant = model is None
    model = arm if model is None else model
    for name, a in (("arm", arm), ("model", model)):
        if not isinstance(a, TwoLinkArm):
            raise ConfigError(name, type(a).__name__, "fast rollout supports TwoLinkArm")
    if not isinstance(gains, Gains):
        raise ConfigError("gains", type(gains).__name__, "fast rollout takes Gains")
    if "gains" not in batched:
        validate_gains(gains, 2)
    n_steps = int(round(t_final / dt))
    if not (isinstance(t_final, (int, float)) and n_steps >= 1):
        raise ConfigError("t_final", t_final, f"must be at least one step (dt = {dt})")
    q0 = jnp.asarray(q0)
    if dtype is None:
        dtype = q0.dtype if jnp.issubdtype(q0.dtype, jnp.floating) else jnp.result_type(float)
    q0 = jnp.atleast_2d(q0.astype(dtype))
    dq0 = jnp.zeros_like(q0) if dq0 is None else jnp.broadcast_to(jnp.asarray(dq0, dtype), q0.shape)
    if q0.ndim != 2 or q0.shape[1] != 2:
        raise ConfigError("q0", q0.shape, "must have shape (B, 2)")
    leaves = {"arm": arm, "model": model, "gains": gains,
              "reference": as_reference(reference), "disturbance": as_disturbance(disturbance)}
    leaves = {k: as_arrays(v, dtype) for k, v in leaves.items()}
    batched = tuple(sorted(set(batched)))
    mesh = device_mesh(devices)
    b = q0.shape[0]
    n_pad = (-b) % mesh.size
    data = [leaves[k] for k in _LEAVES] + [q0, dq0]
    if n_pad:
        data = [_pad(x, n_pad) if (i >= len(_LEAVES) or _LEAVES[i] in batched) else x
                for i, x in enumerate(data)]
    fn = _compiled(get_controller(controller).name, float(eps), float(dt), n_steps,
                   float(q_bound), bool(model_is_plant), batched, False,
                   mesh if mesh.size > 1 else None)
    res = fn(*data)
    if n_pad:
        res = jax.tree_util.tree_map(lambda x: x[:b], res)
    return res
