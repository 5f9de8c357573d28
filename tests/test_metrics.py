"""Metrics: the steady-state chattering window, the online accumulator against
trajectory_metrics, and the readable forms (str, to_dict)."""

import jax.numpy as jnp
import numpy as np
import pytest

from ftdo_jax import Gains, TwoLinkArm, simulate, trajectory_metrics
from ftdo_jax.errors import InputWarning
from ftdo_jax.metrics import Metrics
from ftdo_jax.online import accumulate, finalize, init_accumulator
from ftdo_jax.simulate import Trajectory


def _synthetic(N=400, n=2, dt=1e-2, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(N + 1) * dt
    e1 = rng.normal(size=(N + 1, n)) * np.exp(-t)[:, None] * 0.1
    tau, om, omh = (rng.normal(size=(N + 1, n)) for _ in range(3))
    z = np.zeros((N + 1, n))
    traj = Trajectory(jnp.asarray(t), jnp.asarray(e1), z, z, jnp.asarray(tau), jnp.asarray(om),
                      jnp.asarray(omh), z, False, np.inf)
    return traj, t, e1, tau, om, omh


def test_chattering_ss_is_the_mean_rate_of_the_steps_after_t_ss():
    traj, t, _, tau, _, _ = _synthetic()
    t_ss = 1.5
    m = trajectory_metrics(traj, t_ss=t_ss)
    k0 = int(np.ceil(t_ss / 1e-2 - 1e-9))  # first sample with t >= t_ss
    steps = np.abs(np.diff(tau[k0:], axis=0)).sum()
    want = steps / (t[-1] - t[k0])
    np.testing.assert_allclose(float(m.chattering_ss), want, rtol=1e-12)
    # the whole-run index is another number: it includes the samples before t_ss
    assert abs(float(m.chattering) - want) > 1e-3
    # a run that ends before t_ss has no steady state: NaN, with a warning
    with pytest.warns(InputWarning, match="chattering_ss"):
        assert np.isnan(float(trajectory_metrics(traj, t_ss=10.0).chattering_ss))


def test_chattering_ss_does_not_depend_on_the_horizon_of_a_periodic_torque():
    # τ = sin(2π t): |Δτ| per second is 4 on every whole period, whatever the horizon
    dt = 1e-3
    out = []
    for t_final in (3.0, 9.0):
        t = np.arange(int(round(t_final / dt)) + 1) * dt
        tau = np.stack([np.sin(2 * np.pi * t), np.zeros_like(t)], axis=1)
        tau[0] = 50.0  # a large initial torque, as B-FTTC's first step
        z = np.zeros_like(tau)
        traj = Trajectory(jnp.asarray(t), z, z, z, jnp.asarray(tau), z, z, z, False, np.inf)
        out.append(trajectory_metrics(traj, t_ss=1.0))
    np.testing.assert_allclose(float(out[0].chattering_ss), 4.0, rtol=1e-4)
    np.testing.assert_allclose(float(out[1].chattering_ss), 4.0, rtol=1e-4)
    assert float(out[0].chattering) > 1.5 * float(out[1].chattering)  # the whole-run index moves


def test_online_accumulator_equals_trajectory_metrics_with_a_steady_state_window():
    traj, t, e1, tau, om, omh = _synthetic(N=300)
    n = e1.shape[1]
    N = t.size - 1
    for t_ss in (0.0, 1.234, 2.5, 5.0):
        want = trajectory_metrics(traj, tol=1e-3, t_obs=0.7, t_ss=t_ss)
        acc = init_accumulator(n, jnp.float64)
        for k in range(N + 1):
            acc = accumulate(acc, k, jnp.asarray(t[k]), jnp.asarray(e1[k]), jnp.asarray(tau[k]),
                             jnp.asarray(om[k]), jnp.asarray(omh[k]), tol=1e-3, t_obs=0.7,
                             last=k == N, t_ss=t_ss)
        got = finalize(acc, n_samples=N + 1, h=1e-2, n_joints=n)
        for name in Metrics._fields:
            np.testing.assert_allclose(float(getattr(got, name)), float(getattr(want, name)),
                                       rtol=1e-12, err_msg=f"{name}, t_ss={t_ss}")


def test_a_window_that_holds_no_sample_reads_nan_in_the_library_and_the_accumulator():
    # observer RMS for t_final < t_obs, steady-state metrics for t_final < t_ss: NaN, not 0
    from ftdo_jax.metrics import empty_windows

    traj, t, e1, tau, om, omh = _synthetic(N=100)  # t_N = 1 s
    n, N = e1.shape[1], t.size - 1
    with pytest.warns(InputWarning) as rec:
        want = trajectory_metrics(traj, t_obs=2.0, t_ss=3.0)
    assert len(rec) == 1
    line = str(rec[0].message)
    assert all(k in line for k in ("observer_rms", "chattering_ss", "rmse_ss", "NaN"))
    assert empty_windows(t, 2.0, 3.0) == ("observer_rms", "chattering_ss", "rmse_ss")
    assert empty_windows(t, 0.5, 1.0) == ("chattering_ss",)  # no step starts at t >= 1
    acc = init_accumulator(n, jnp.float64)
    for k in range(N + 1):
        acc = accumulate(acc, k, jnp.asarray(t[k]), jnp.asarray(e1[k]), jnp.asarray(tau[k]),
                         jnp.asarray(om[k]), jnp.asarray(omh[k]), tol=1e-3, t_obs=2.0,
                         last=k == N, t_ss=3.0)
    got = finalize(acc, n_samples=N + 1, h=1e-2, n_joints=n)
    for name in ("observer_rms", "chattering_ss", "rmse_ss"):
        assert np.isnan(float(getattr(want, name))) and np.isnan(float(getattr(got, name))), name
    for name in ("rmse", "iae", "peak_torque", "chattering"):
        assert np.isfinite(float(getattr(want, name))), name
    # a window that holds samples warns nothing
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", InputWarning)
        trajectory_metrics(traj, t_obs=0.5, t_ss=0.5)


def test_a_study_whose_horizon_ends_before_the_windows_reads_nan_and_warns():
    from ftdo_jax import validate
    from ftdo_jax.study import LoopSpec, StudySpec, run_study, summarize

    spec = StudySpec(loop=LoopSpec(t_final=0.05, t_obs=0.5, t_ss=1.0), n=3, chunk=4, block=4)
    with pytest.warns(InputWarning, match="observer_rms.*chattering_ss.*rmse_ss"):
        r = run_study(spec)
    for name in ("observer_rms", "chattering_ss", "rmse_ss"):
        assert np.all(np.isnan(r.samples[name])), name
    s = summarize(r.samples)
    assert s["metrics"]["observer_rms"]["mean"] is None
    assert s["metrics"]["observer_rms"]["q50"] is None
    assert s["metrics"]["observer_rms"]["n_inf"] == 0
    assert s["metrics"]["rmse"]["mean"] is not None
    text = validate.dumps(s)
    assert "NaN" not in text and '"q50": null' in text


def test_metrics_print_as_numbers_and_convert_to_floats():
    traj = simulate(TwoLinkArm(), Gains(), jnp.array([0.2, 0.2]), t_final=0.2)
    m = trajectory_metrics(traj)
    d = m.to_dict()
    assert list(d) == list(Metrics._fields)
    assert all(type(v) is float for v in d.values())
    s = str(m)
    assert "Array(" not in s and "array(" not in s
    assert len(s.splitlines()) == len(Metrics._fields)
    line = next(x for x in s.splitlines() if x.startswith("peak_torque"))
    assert line.split()[-2:] == ["N", "m"]
    assert float(line.split()[1]) == float(f"{d['peak_torque']:.6g}")


def test_gains_stack_and_broadcast_batch_simulate():
    import jax
    import pytest

    from ftdo_jax.errors import ConfigError

    arm, q0 = TwoLinkArm(), jnp.array([0.2, 0.2])
    glist = [Gains(), Gains(k1=20.0, kappa4=(150.0, 800.0)), Gains(alpha=10.0)]
    batch = Gains.stack(glist)
    assert batch.k1.shape == (3,) and batch.kappa4.shape == (3, 2) and batch.m == 9
    run = jax.vmap(lambda g: simulate(arm, g, q0, t_final=0.1, check_dt=False).q[-1])
    got = run(batch)
    for i, g in enumerate(glist):
        np.testing.assert_allclose(got[i], simulate(arm, g, q0, t_final=0.1).q[-1], rtol=1e-12)
    b = Gains().broadcast(4)
    assert b.kappa1.shape == (4, 2) and b.k0.shape == (4,)
    np.testing.assert_allclose(run(b)[3], got[0], rtol=1e-12)
    with pytest.raises(ConfigError, match="gains.m"):
        Gains.stack([Gains(), Gains(m=7)])
    with pytest.raises(ConfigError, match="batch"):
        Gains().broadcast(0)


def test_float64_without_x64_is_refused_with_the_fix(tmp_path):
    import subprocess
    import sys

    code = (
        "import numpy as np\n"
        "from ftdo_jax.errors import ConfigError\n"
        "from ftdo_jax.study import LoopSpec, StudySpec, run_study\n"
        "try:\n"
        "    run_study(StudySpec(loop=LoopSpec(t_final=0.01), n=2), dtype=np.float64)\n"
        "except ConfigError as e:\n"
        "    print('REFUSED', e)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env={**__import__("os").environ, "JAX_ENABLE_X64": "0"})
    assert "REFUSED dtype = 'float64'" in r.stdout, r.stdout + r.stderr
    import re

    assert re.search(r"jax\.config\.update\(['\"]jax_enable_x64['\"], True\)", r.stdout), r.stdout
