"""The study engine: online metrics equal full-trajectory metrics, bit-identical
results across chunk sizes and device counts, resume, bounded memory, robustness."""

import hashlib
import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import subprocess_environ

from ftdo_jax import Gains, fixed_time_bounds, trajectory_metrics
from ftdo_jax.metrics import Metrics
from ftdo_jax.online import accumulate, finalize, init_accumulator
from ftdo_jax.scenarios import ScenarioConfig, draw_scenarios, simulate_scenario
from ftdo_jax.simulate import Trajectory
from ftdo_jax.study import LoopSpec, StudySpec, run_study, summarize

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RICH = ScenarioConfig(families=("sinusoid", "multisine", "pulse", "model_error", "payload",
                                "initial_state", "noise", "saturation"), tau_max=300.0)
T4 = float(fixed_time_bounds(Gains()).T4)
SPEC = StudySpec(loop=LoopSpec(t_final=0.4, t_obs=0.25), scenarios=RICH, n=10, seed=5, chunk=4,
                 block=2)


def _digest(samples):
    h = hashlib.sha256()
    for k in sorted(samples):
        h.update(k.encode())
        h.update(np.ascontiguousarray(samples[k]).tobytes())
    return h.hexdigest()


def test_online_accumulators_equal_trajectory_metrics_on_synthetic_signals():
    rng = np.random.default_rng(0)
    N, n, dt = 300, 2, 1e-2
    t = np.arange(N + 1) * dt
    e1 = rng.normal(size=(N + 1, n)) * np.exp(-t)[:, None] * 0.1
    e1[-40:] = 1e-5  # converged at the end
    tau, om, omh = (rng.normal(size=(N + 1, n)) for _ in range(3))
    z = np.zeros((N + 1, n))
    traj = Trajectory(jnp.asarray(t), jnp.asarray(e1), z, z, jnp.asarray(tau), jnp.asarray(om),
                      jnp.asarray(omh), z, False, np.inf)
    want = trajectory_metrics(traj, tol=1e-3, t_obs=1.234)
    acc = init_accumulator(n, jnp.float64)
    for k in range(N + 1):
        acc = accumulate(acc, jnp.asarray(k), jnp.asarray(k * dt), jnp.asarray(e1[k]),
                         jnp.asarray(tau[k]), jnp.asarray(om[k]), jnp.asarray(omh[k]),
                         tol=1e-3, t_obs=1.234, last=k == N)
    got = finalize(acc, n_samples=N + 1, h=dt, n_joints=n)
    for name in Metrics._fields:
        np.testing.assert_allclose(float(getattr(got, name)), float(getattr(want, name)),
                                   rtol=1e-12, err_msg=name)
    assert float(got.convergence_time) == float(want.convergence_time) > 0


def test_study_samples_equal_single_simulate_runs():
    res = run_study(SPEC)
    scen = draw_scenarios(jax.random.PRNGKey(SPEC.seed), SPEC.n, RICH)
    np.testing.assert_array_equal(res.samples["q0"], np.asarray(scen.q0))
    for i in (0, 3, 9):
        one = jax.tree_util.tree_map(lambda x: x[i], scen)
        traj = simulate_scenario(one, Gains(), t_final=SPEC.loop.t_final)
        m = trajectory_metrics(traj, tol=SPEC.loop.tol, t_obs=SPEC.loop.t_obs)
        for name in Metrics._fields:
            np.testing.assert_allclose(res.samples[name][i], float(getattr(m, name)), rtol=1e-10,
                                       atol=1e-300, err_msg=f"sample {i}: {name}")
        assert bool(res.samples["diverged"][i]) == bool(traj.diverged)


def test_unperturbed_draws_share_the_nominal_plant_with_the_same_metrics():
    """Draws without model error or payload: the block program runs every sample
    on the shared nominal plant (DrawSource.nominal_plant), with the metrics of
    the scenarios' own per-sample copies of it, to rounding (XLA folds the shared
    plant's constants into other fusions); draws that perturb it keep them."""
    from ftdo_jax import TwoLinkArm
    from ftdo_jax._pytree import as_arrays
    from ftdo_jax.reference import as_reference
    from ftdo_jax.study import DrawSource, batch_metrics

    cfg = ScenarioConfig(families=("sinusoid", "initial_state"))
    arm = as_arrays(TwoLinkArm(), jnp.float64)
    src = DrawSource(cfg)
    assert src.plant_unperturbed and not DrawSource(ScenarioConfig()).plant_unperturbed
    assert DrawSource(ScenarioConfig()).nominal_plant((None, arm)) is None
    data = (jax.random.PRNGKey(3), arm)
    scen = src(jnp.arange(6, dtype=jnp.uint32), data)
    spec = LoopSpec(t_final=0.2, model_is_plant=True)
    ref = as_arrays(as_reference(None), jnp.float64)
    gains = as_arrays(Gains(), jnp.float64)
    run = jax.jit(lambda plant: batch_metrics(scen, gains, arm, ref, spec, plant=plant))
    shared, own = run(src.nominal_plant(data)), run(None)
    for k in own:
        np.testing.assert_allclose(shared[k], own[k], rtol=1e-11, atol=1e-300, err_msg=k)


def test_horizon_tolerance_windows_and_bound_are_arguments_of_one_program():
    """A study that differs from SPEC only in LoopValues runs SPEC's compiled block
    (nothing is traced again) and still equals simulate with its own values."""
    run_study(SPEC)
    loop = LoopSpec(t_final=0.3, tol=2e-3, t_obs=0.1, t_ss=0.2, q_bound=50.0)
    spec = StudySpec(**{**SPEC.__dict__, "loop": loop})
    traced = []

    def listen(event, duration, **kw):
        if event.endswith("jaxpr_trace_duration") and "block" in str(kw.get("fun_name")):
            traced.append(kw.get("fun_name"))

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        res = run_study(spec)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert traced == []
    scen = draw_scenarios(jax.random.PRNGKey(SPEC.seed), SPEC.n, RICH)
    for i in (1, 6):
        one = jax.tree_util.tree_map(lambda x: x[i], scen)
        traj = simulate_scenario(one, Gains(), t_final=0.3, q_bound=50.0)
        m = trajectory_metrics(traj, tol=2e-3, t_obs=0.1, t_ss=0.2)
        for name in Metrics._fields:
            np.testing.assert_allclose(res.samples[name][i], float(getattr(m, name)), rtol=1e-10,
                                       atol=1e-300, err_msg=f"sample {i}: {name}")


def test_diverged_samples_match_simulate_and_are_kept_out_of_the_statistics():
    # q2(0) uniform in [0.9, 1.5] with |q| <= 1.2: about half leave the bound at once
    cfg = ScenarioConfig(families=("sinusoid", "initial_state"), q0_low=(0.0, 0.9),
                         q0_high=(0.0, 1.5), dq0_low=0.0, dq0_high=0.0)
    spec = StudySpec(loop=LoopSpec(t_final=0.2, q_bound=1.2), scenarios=cfg, n=6, seed=1, chunk=6,
                     block=2)
    res = run_study(spec)
    div = res.samples["diverged"]
    assert 0 < div.sum() < div.size
    scen = draw_scenarios(jax.random.PRNGKey(1), 6, cfg)
    for i in range(6):
        one = jax.tree_util.tree_map(lambda x: x[i], scen)
        with pytest.warns(RuntimeWarning) if div[i] else _nullcontext():
            traj = simulate_scenario(one, Gains(), t_final=0.2, q_bound=1.2)
        assert bool(traj.diverged) == bool(div[i])
        np.testing.assert_allclose(res.samples["t_diverged"][i], float(traj.t_diverged))
    s = summarize(res.samples, t5=1.7)
    assert s["n_diverged"] == int(div.sum()) == len(s["diverged"])
    assert [d["index"] for d in s["diverged"]] == np.flatnonzero(div).tolist()
    peak = res.samples["peak_torque"][~div]
    assert s["metrics"]["peak_torque"]["mean"] == pytest.approx(peak.mean())


class _nullcontext:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def test_summary_quantiles_and_infinities():
    conv = np.array([0.1, 0.2, np.inf, 0.3, 5.0])
    samples = {name: np.arange(5.0) for name in Metrics._fields}
    samples.update(convergence_time=conv, diverged=np.array([0, 0, 0, 0, 1], bool),
                   t_diverged=np.array([np.inf] * 4 + [0.5]))
    s = summarize(samples, t5=0.25)
    c = s["metrics"]["convergence_time"]
    assert c["n_inf"] == 1 and c["mean"] == pytest.approx(0.2)
    assert c["q50"] == 0.2 and c["q99"] is None  # +inf -> null
    assert s["fraction_converged_within_T5"] == pytest.approx(2 / 5)
    json.dumps(s, allow_nan=False)


def test_bit_identical_across_chunk_sizes_and_resume_after_interrupt(tmp_path):
    base = run_study(SPEC)
    for chunk in (2, 6, 10):
        other = run_study(StudySpec(**{**SPEC.__dict__, "chunk": chunk}))
        assert _digest(other.samples) == _digest(base.samples), chunk

    calls = []

    def interrupt(count):  # Ctrl-C after the second chunk
        calls.append(count)
        if len(calls) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_study(SPEC, out_dir=tmp_path, progress=interrupt)
    assert sorted(p.name for p in tmp_path.glob("chunk_*.npz")) == ["chunk_00000.npz",
                                                                    "chunk_00001.npz"]
    resumed = run_study(SPEC, out_dir=tmp_path)
    assert resumed.n_computed == SPEC.n - 8
    assert _digest(resumed.samples) == _digest(base.samples)
    with pytest.raises(Exception, match="different study"):
        run_study(StudySpec(**{**SPEC.__dict__, "seed": 6}), out_dir=tmp_path)


DEVICE_SCRIPT = textwrap.dedent("""
    import hashlib, sys
    import jax, numpy as np
    jax.config.update("jax_enable_x64", True)
    from ftdo_jax.scenarios import ScenarioConfig
    from ftdo_jax.study import LoopSpec, StudySpec, run_study
    cfg = ScenarioConfig(families=("sinusoid", "multisine", "pulse", "model_error", "payload",
                                   "initial_state", "noise", "saturation"), tau_max=300.0)
    for run in sys.argv[1:]:  # DEVICES:CHUNK
        n_dev, chunk = (int(v) for v in run.split(":"))
        spec = StudySpec(loop=LoopSpec(t_final=0.4, t_obs=0.25), scenarios=cfg, n=10, seed=5,
                         chunk=chunk, block=2)
        r = run_study(spec, devices=jax.devices()[:n_dev])
        h = hashlib.sha256()
        for k in sorted(r.samples):
            h.update(k.encode()); h.update(np.ascontiguousarray(r.samples[k]).tobytes())
        print(n_dev, h.hexdigest(), flush=True)
""")


@pytest.mark.slow  # two subprocesses, with 1 and 4 host devices
def test_bit_identical_across_1_2_4_devices(tmp_path):
    """The same study on 1, 2 and 4 devices, with ftdo's XLA flags: a process with
    one device, and one with four that runs it on two of them and then on all."""
    script = tmp_path / "dev.py"
    script.write_text(DEVICE_SCRIPT)
    procs = []
    for n_dev, runs in ((1, ["1:4"]), (4, ["2:4", "4:8"])):
        env = subprocess_environ(host_devices=n_dev, shipped=True, PYTHONPATH=ROOT)
        procs.append(subprocess.Popen([sys.executable, str(script), *runs], env=env,
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    digests = {}
    for p in procs:
        out, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-2000:]
        for line in out.splitlines():
            n_dev, digest = line.split()
            digests[int(n_dev)] = digest
    assert sorted(digests) == [1, 2, 4]
    assert digests[1] == digests[2] == digests[4]


def test_model_error_observer_on_converges_within_T5_and_off_tracks_worse():
    t5 = float(fixed_time_bounds(Gains()).T5)
    cfg = ScenarioConfig(families=("sinusoid", "model_error"), model_error_percent=20.0,
                         q0=(0.3, 0.6), dq0=(0.5, 0.0))
    loop = LoopSpec(t_final=2.5, t_obs=T4)
    on = run_study(StudySpec(loop=loop, scenarios=cfg, n=8, seed=2, chunk=8, block=8)).samples
    off = run_study(StudySpec(loop=LoopSpec(**{**loop.__dict__, "controller": "bfttc"}),
                              scenarios=cfg, n=8, seed=2, chunk=8, block=8)).samples
    assert not on["diverged"].any() and not off["diverged"].any()
    assert np.median(on["convergence_time"]) < t5
    assert np.all(on["convergence_time"] < t5)
    # same scenarios and initial error; without the observer the model error and
    # the force leave a residual error, so RMSE and ISE are larger
    assert np.median(off["rmse"]) > np.median(on["rmse"])
    assert np.mean(off["rmse"]) > np.mean(on["rmse"])
    assert np.median(off["ise"]) > np.median(on["ise"])
    assert np.median(off["convergence_time"]) > t5  # never within tol in most samples


MEMORY_SCRIPT = textwrap.dedent("""
    import resource, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    from ftdo_jax.scenarios import ScenarioConfig
    from ftdo_jax.study import LoopSpec, StudySpec, run_study
    n, t_final = int(sys.argv[1]), float(sys.argv[2])
    r = run_study(StudySpec(loop=LoopSpec(t_final=t_final), n=n, chunk=1024))
    assert r.samples["rmse"].shape == (n,)
    # VmHWM is this process's own peak; ru_maxrss also counts the forked parent's pages
    # (Linux keeps the pre-exec high-water mark), i.e. the test runner's
    try:
        hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM:")]
        print(int(hwm[0].split()[1]) / 1024)  # MiB
    except (OSError, IndexError):
        print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)  # MiB
""")

#: Stated bound on the peak resident memory of a 4096-sample study [MiB], any horizon.
RSS_BOUND_MIB = 1500


def _peak_rss(tmp_path, n, t_final):
    script = tmp_path / "mem.py"
    script.write_text(MEMORY_SCRIPT)
    env = subprocess_environ(host_devices=2, shipped=True, PYTHONPATH=ROOT)  # run-bound
    out = subprocess.run([sys.executable, str(script), str(n), str(t_final)], env=env,
                         capture_output=True, text=True, timeout=1800)
    assert out.returncode == 0, out.stderr[-2000:]
    return float(out.stdout.split()[-1])


@pytest.mark.slow
def test_memory_of_a_4096_sample_study_is_bounded_and_independent_of_the_horizon(tmp_path):
    """Four times the horizon, the same peak: nothing of size samples × steps is kept
    (a recorded trajectory of 4096 samples over 1 s, 14 float64 signals per step,
    would add about 440 MiB)."""
    short, long_ = _peak_rss(tmp_path, 4096, 0.25), _peak_rss(tmp_path, 4096, 1.0)
    assert long_ < RSS_BOUND_MIB, long_
    assert long_ < 1.1 * short + 20, (short, long_)
