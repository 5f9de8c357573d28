"""The benchmark's implementations agree; the NumPy baseline's hand-written α̇_v is right."""

import os

import numpy as np
import pytest
from ftdo_jax.experiments import bench
from ftdo_jax.experiments.baselines_numpy import (
    PaperCase,
    dsig,
    rollout_numpy,
    rollout_scipy,
    sig,
    vector_field,
)

from ftdo_jax import Gains, TwoLinkArm


def test_implementations_agree_short_horizon():
    """The check ``ftdo bench`` prints: batched JAX, NumPy and SciPy equal simulate to 1e-6."""
    rep = bench.check_agreement(n_samples=2, t_final=0.1)
    assert rep["ok"], rep["max_abs_diff"]
    # the fixed-step implementations run the same arithmetic: far tighter than 1e-6
    assert rep["max_abs_diff"]["jax_batch_float64"] < 1e-10
    assert rep["max_abs_diff"]["numpy"] < 1e-10
    assert rep["max_abs_diff"]["jax_batch_float32"] < 1e-2


def test_paper_case_matches_core_defaults():
    assert PaperCase.from_core(TwoLinkArm(), Gains(), 1e-4) == PaperCase()


@pytest.mark.parametrize("eps", [0.0, 1e-3])
@pytest.mark.parametrize("p", [9 / 13, 2 - 9 / 13, 0.6, 2.0])
def test_dsig_is_derivative_of_sig(p, eps):
    x = np.concatenate([np.linspace(-2, 2, 41), [-3e-4, 2e-4, 5e-4, -2e-3]])
    x = x[np.abs(x) > 1e-6]
    h = 1e-7
    fd = (sig(x + h, p, eps) - sig(x - h, p, eps)) / (2 * h)
    np.testing.assert_allclose(dsig(x, p, eps), fd, rtol=1e-5, atol=1e-6)


def test_alpha_v_rate_matches_finite_difference_along_motion():
    """α̇_v (by hand) against a central difference of α_v along (t, q + t q̇)."""
    c = PaperCase()
    q = np.array([0.3, 0.7])
    dq = np.array([-0.4, 0.9])
    gamma = dq.copy()
    hi, lo = 2 - c.m / c.n, c.m / c.n

    def alpha_v(t, qq):
        from ftdo_jax.experiments.baselines_numpy import reference

        qd, vd, _ = reference(c, t)
        e1 = qq - qd
        return vd - c.alpha * sig(e1, hi, c.eps) - c.beta * sig(e1, lo, c.eps) - c.k0 * e1

    t, h = 0.37, 1e-6
    fd = (alpha_v(t + h, q + h * dq) - alpha_v(t - h, q - h * dq)) / (2 * h)
    # recover α̇_v from the vector field: with Γ = q̇, ω̂ = 0, so the bracket of eq. (38)
    # is −k1 e2 − α sig(e2) − β sig(e2) + α̇_v = M⁻¹(τ − C q̇ − G) = Γ̇ − ω̂ = Γ̇.
    _, _, dgamma = vector_field(c, t, q, dq, gamma)
    e2 = dq - alpha_v(t, q)
    bracket_wo_rate = -c.k1 * e2 - c.alpha * sig(e2, hi, c.eps) - c.beta * sig(e2, lo, c.eps)
    np.testing.assert_allclose(dgamma - bracket_wo_rate, fd, rtol=1e-6, atol=1e-6)


def test_numpy_batch_equals_one_at_a_time_and_scipy_is_close():
    c = PaperCase()
    q0 = np.array([[0.2, 0.2], [0.4, -0.1]])
    yb = rollout_numpy(c, q0, t_final=0.05)
    for i in range(2):
        yi = rollout_numpy(c, q0[i:i + 1], t_final=0.05)
        for a, b in zip(yb, yi, strict=True):
            np.testing.assert_allclose(a[i], b[0], rtol=0, atol=1e-14)
    ys, nfev = rollout_scipy(c, q0, t_final=0.05, rtol=1e-9, atol=1e-12)
    assert nfev > 0
    for a, b in zip(yb, ys, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-7)


def test_ratios_and_table():
    res = [
        {"impl": "jax", "dtype": "float64", "batch": 64, "steps": 100, "steps_per_s": 2e6, "compile_s": 1.0},
        {"impl": "study", "dtype": "float64", "batch": 64, "steps": 100, "steps_per_s": 3e6,
         "compile_s": 1.0, "n_devices": 2, "cpu_ns_per_step": 700.0,
         "cpu_ns_per_step_with_compile": 900.0, "wall_s_with_compile": 4.0},
        {"impl": "numpy", "dtype": "float64", "batch": 64, "steps": 10, "steps_per_s": 1e5},
        {"impl": "scipy", "dtype": "float64", "batch": 1, "steps": 10, "steps_per_s": 1e3,
         "nfev": 100, "rtol": 1e-6},
    ]
    r = bench.ratios(res)
    assert r["jax_over_numpy"]["64"] == pytest.approx(20.0)
    assert r["jax_over_scipy"]["64"] == pytest.approx(2000.0)
    rep = {"results": res, "ratios": r,
           "agreement": {"n_samples": 2, "t_final": 0.1, "max_abs_diff": {"numpy": 1e-15}, "ok": True,
                         "tol": 1e-6, "checked": ["numpy"]},
           "machine": {"cores": 2, "cpu": "x", "backend": "cpu", "n_devices": 2, "jax": "0", "numpy": "0",
                       "scipy": "0", "load_average": [0, 0, 0]}}
    text = bench.format_table(rep)
    assert "study" in text and "900 CPU ns/step with compile" in text
    assert "20x" in text and "OK" in text


def test_cli_rejects_directory_out(tmp_path, capsys):
    from ftdo_jax.cli import main

    assert main(["bench", "--quick", "--out", str(tmp_path)]) == 2
    assert "out" in capsys.readouterr().err


def test_signed_powers_share_log_in_compiled_kernel():
    """One log|x| per signed-power variable (e1, e2, E per joint) per RK4 stage,
    two exps per variable, and the jvp that gives α̇_v adds none. The program
    holds the vector field twice (the first stage, and the scanned body of
    stages 2-4: ``integrate.rk4_step``), so 2 x 6 logs (ftdo_jax.logarithm's
    primitive, which XLA sees as its polynomial: no XLA log is left) and
    2 x 12 exps."""
    counts = bench.hlo_op_counts(batch=8)
    assert counts["ftdo_log_calls"] == 2 * 6
    assert counts["xla_log_calls"] == 0
    assert counts["log"] == 0
    assert counts["exponential"] == 2 * 12
    # the batched sin and cos are ftdo_jax.trig.sincos's polynomials, not XLA's
    assert counts["sine"] == counts["cosine"] == 0


@pytest.mark.parametrize("compact", [False, True])
def test_rk4_layout_wrapper_overrides_the_callers_layout(compact):
    """``ftdo bench --rk4-layouts`` compares two programs, not one twice: its step
    takes its own layout even when the caller (``integrate.rollout``) passes one.
    The peeled layout traces the vector field twice (stage 1, then the scan of
    stages 2-4), the compact one once."""
    import jax
    import jax.numpy as jnp

    calls = []

    def f(t, y, args):
        calls.append(1)
        return -y, ()

    step = bench.rk4_with_layout(compact)
    y_next, _ = jax.jit(lambda y: step(f, 0.0, y, 0.1, (), compact=not compact))(jnp.ones(2))
    assert len(calls) == (1 if compact else 2)
    np.testing.assert_allclose(y_next, np.exp(-0.1) * np.ones(2), rtol=1e-6)


def test_one_exp_pair_equals_sig_powers():
    """``ftdo bench --pair``'s alternative is the same pair of signed powers, values
    and slopes (the C¹ polynomial inside eps, the powers outside)."""
    import jax
    import jax.numpy as jnp

    from ftdo_jax.powers import sig_powers

    x = jnp.concatenate([jnp.linspace(-3.0, 3.0, 61), jnp.array([0.0, 5e-5, -1e-4, 1e-4])])
    p = 9.0 / 13.0
    for k in (0, 1):
        got, want = (f(x, (2.0 - p, p), bench.EPS)[k] for f in (bench.one_exp_pair, sig_powers))
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-16)
        dg, dw = (jax.vmap(jax.grad(lambda s, f=f: f(s, (2.0 - p, p), bench.EPS)[k]))(x)
                  for f in (bench.one_exp_pair, sig_powers))
        np.testing.assert_allclose(dg, dw, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="eps"):
        bench.one_exp_pair(x, (2.0 - p, p), 0.0)


def test_per_stage_inputs_is_the_unmarked_closed_loop():
    """``ftdo bench --stage-inputs``'s alternative: the closed loop without the
    time_inputs mark, the same step to rounding. Traces of the force: with the mark
    three (t, t + dt/2, t + dt, all outside RK4's stage scan); without it two (stage
    1, and the scan body that runs stages 2-4, so four evaluations per step)."""
    from unittest import mock

    import jax
    import jax.numpy as jnp

    import ftdo_jax.closed_loop as closed_loop
    from ftdo_jax import Gains, LoopArgs, SinusoidForce, TwoLinkArm
    from ftdo_jax.controllers import BFTTC_FTDO
    from ftdo_jax.integrate import rk4_step
    from ftdo_jax.reference import as_reference

    calls = []

    class Counted(SinusoidForce):
        def __call__(self, t):
            calls.append(1)
            return super().__call__(t)

    from ftdo_jax._pytree import as_arrays

    arm = as_arrays(TwoLinkArm())
    args = LoopArgs(arm, arm, as_arrays(Gains()), as_arrays(as_reference(None)), Counted())
    y = closed_loop.LoopState(jnp.asarray([0.3, -0.2]), jnp.zeros(2),
                              BFTTC_FTDO.init(Gains(), jnp.asarray([0.3, -0.2]), jnp.zeros(2)))
    steps, counts = [], []
    for mark in (closed_loop.time_inputs, bench.per_stage_inputs):
        with mock.patch.object(closed_loop, "time_inputs", mark):
            f = closed_loop.make_vector_field(BFTTC_FTDO, bench.EPS)
        assert hasattr(f, "time_inputs") == (mark is closed_loop.time_inputs)
        calls.clear()
        steps.append(jax.jit(lambda y, f=f: rk4_step(f, 0.1, y, 1e-3, args)[0])(y))
        counts.append(len(calls))
    assert counts == [3, 2]
    for a, b in zip(*(jax.tree_util.tree_leaves(s) for s in steps), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-14, atol=1e-16)


def test_study_vs_rollout_runs_in_a_one_device_child(monkeypatch):
    """``ftdo bench --study-vs-rollout`` measures in a child process with the
    one-device settings (the ``jax`` row's), and prints one line with every program."""
    seen = {}

    def child(code, tag, env, *argv):
        seen.update(tag=tag, env=env, argv=argv)
        return {"batch": int(argv[1]), "t_final": float(argv[2]), "repeats": int(argv[3]),
                **{name: {"cpu_ns_per_step": 100.0 + i} for i, name in
                   enumerate(("rollout", *bench.STUDY_VS_ROLLOUT))}}

    monkeypatch.setattr(bench, "_child_json", child)
    costs = bench.study_rollout_costs(64, 0.01, 2)
    assert seen["tag"] == "COSTS"
    assert seen["argv"] == ("study_rollout_costs_here", "64", "0.01", "2")
    assert seen["env"]["NPROC"] == "1"
    assert "xla_force_host_platform_device_count=1" in seen["env"]["XLA_FLAGS"]
    line = bench.format_study_rollout_costs(costs)
    assert line == ("B=64, 0.01 s, one device, CPU ns/step: rollout 100, study_no_force 101, "
                    "study_nominal 102, study 103")


def test_vector_width_compares_both_widths_in_a_one_device_child(monkeypatch):
    """``ftdo bench --vector-width``: the child runs ``vector_width_costs_here`` with
    the one-device settings and no compilation cache; one line per program."""
    seen = {}

    def child(code, tag, env, *argv):
        seen.update(tag=tag, env=env, argv=argv)
        return {"batch": int(argv[1]), "t_final": float(argv[2]), "repeats": int(argv[3]),
                "widths": list(bench.VECTOR_WIDTHS),
                **{name: {"max_abs_difference": 0.0,
                          **{str(b): {"cpu_ns_per_step": 100.0 + i + b / 256,
                                      "compile_cpu_s": 1.0} for b in bench.VECTOR_WIDTHS}}
                   for i, name in enumerate(("rollout", "study", "study_nominal"))}}

    monkeypatch.setattr(bench, "_child_json", child)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    costs = bench.vector_width_costs(64, 0.01, 2)
    assert seen["tag"] == "COSTS"
    assert seen["argv"] == ("vector_width_costs_here", "64", "0.01", "2")
    assert seen["env"]["NPROC"] == "1" and "JAX_COMPILATION_CACHE_DIR" not in seen["env"]
    lines = bench.format_vector_width_costs(costs).splitlines()
    assert lines[0] == ("rollout       B=64, 0.01 s, one device, CPU ns/step: 512-bit 102 "
                        "(compile 1.00 CPU s), 256-bit 101 (compile 1.00 CPU s); outputs within 0")
    assert [ln.split()[0] for ln in lines] == ["rollout", "study", "study_nominal"]


def test_vector_width_costs_here_runs_every_program_at_both_widths():
    costs = bench.vector_width_costs_here(8, 0.004, 1)
    for name in ("rollout", "study", "study_nominal"):
        assert costs[name]["max_abs_difference"] == 0.0
        for bits in bench.VECTOR_WIDTHS:
            assert costs[name][str(bits)]["cpu_ns_per_step"] > 0


def test_flag_comparison_interleaves_rounds_and_reports_medians(monkeypatch):
    """``ftdo bench --xla-flags``: round r starts at the r-th variant; medians per case."""
    import json
    import subprocess
    import types

    order = []
    names = list(bench.XLA_FLAG_VARIANTS)

    def fake_run(cmd, env, **kw):
        name = next(k for k in names if bench.XLA_FLAG_VARIANTS[k] == env["XLA_FLAGS"])
        order.append(name)
        if name == "fusion_emitters_off":
            return types.SimpleNamespace(returncode=1, stdout="", stderr="boom\nUnknown flag")
        v = float(len(order))
        case = {"cpu_ns_per_step": v, "compile_cpu_s": v / 10, "checksum": 1.0}
        return types.SimpleNamespace(returncode=0, stdout=json.dumps({"nominal": case}),
                                     stderr="")

    monkeypatch.setattr(subprocess, "run", fake_run)
    out = bench.xla_flag_costs(rounds=3)
    k = len(names)
    assert order[:k] == names and order[k:2 * k] == names[1:] + names[:1]
    assert order[2 * k:] == names[2:] + names[:2]
    first = names[0]
    calls = [i + 1 for i, n in enumerate(order) if n == first]
    assert out[first]["nominal"]["rounds_cpu_ns"] == calls
    assert out[first]["nominal"]["cpu_ns_per_step"] == float(np.median(calls))
    assert out["fusion_emitters_off"] == {"error": ["Unknown flag"]}
    assert "XLA_FLAGS fusion_emitters_off: ['Unknown flag']" in bench.format_flag_costs(out)


def test_side_by_side_rounds_rotate_and_ratios_pair_rounds():
    """Gradient and forward programs are timed in alternating rounds; a ratio is
    the median of the per-round ratios, so a slow round slows both sides."""
    order = []
    fns = {name: (lambda name=name: order.append(name)) for name in "abc"}
    times = bench.time_side_by_side(fns, 4)
    assert order == list("abc") + list("abc") + list("bca") + list("cab") + list("abc")
    assert all(len(times[k]["walls"]) == len(times[k]["cpus"]) == 4 for k in "abc")
    synthetic = {"g": {"walls": [2.0, 9.0, 3.0]}, "f": {"walls": [1.0, 3.0, 1.0]}}
    # rounds 2, 3 and 3 times: median 3; the ratio of the medians would be 3 / 1
    assert bench.paired_ratio(synthetic, "g", "f") == 3.0
    synthetic["f"]["walls"] = [1.0, 3.0, 2.0]
    assert bench.paired_ratio(synthetic, "g", "f") == 2.0  # 2, 3, 1.5; medians give 3 / 2


def test_compile_profile_report_sums_the_processes(tmp_path):
    """``python -m ftdo_jax.experiments.compile_profile``: phases and programs summed
    over the per-worker files, tests ordered by wall time."""
    import json

    from ftdo_jax.experiments import compile_profile

    backend = "/jax/core/compile/backend_compile_duration"
    for worker, test, wall in (("gw0", "a", 1.0), ("gw1", "b", 3.0)):
        (tmp_path / f"compile_profile_{worker}.json").write_text(json.dumps({
            "phases": {test: {"wall": wall, backend: wall / 2}},
            "programs": {test: [["jit(block)", wall / 2]]}}))
    text = compile_profile.report(str(tmp_path), top=5)
    assert "     2.0  " + backend in text
    assert "     2.0     2  jit(block)" in text
    tests = [line.split()[-1] for line in text.splitlines()[-2:]]
    assert tests == ["b", "a"]
    assert compile_profile.report(str(tmp_path / "none")).startswith("no compile_profile")


def test_one_device_rows_run_with_the_one_device_commands_settings():
    env = bench.one_device_environ({"XLA_FLAGS": "--xla_force_host_platform_device_count=2 "
                                                 "--xla_cpu_opt_preset=DEFAULT", "NPROC": "4"})
    flags = env["XLA_FLAGS"].split()
    assert "--xla_force_host_platform_device_count=1" in flags
    assert "--xla_force_host_platform_device_count=2" not in flags
    assert "--xla_cpu_opt_preset=DEFAULT" in flags  # the user's flags are kept
    assert env["NPROC"] == "1"


def test_a_child_process_returns_its_tagged_json_or_fails_loudly():
    code = "import sys; print('noise'); print('TAG ' + sys.argv[1])"
    assert bench._child_json(code, "TAG", dict(os.environ), '{"a": [1, 2]}') == {"a": [1, 2]}
    with pytest.raises(RuntimeError, match="tag process failed"):
        bench._child_json("print('no tag')", "TAG", dict(os.environ))
    with pytest.raises(RuntimeError, match="exit status 3"):
        bench._child_json("print('TAG {}'); raise SystemExit(3)", "TAG", dict(os.environ))


# ------------------------------------------------- hand-written references (c_ref, numba)

#: Agreement of the hand-written C and Numba references with the library on the
#: same fixed-step loop. The arithmetic differs only by rounding (fast math may
#: reorder it; |x|^(2-p) is taken as |x|²/|x|^p; α̇_v by hand): the final state
#: differs by a few 1e-15.
NATIVE_TOL = 1e-12


@pytest.fixture(scope="module")
def library_finals():
    """Final (q, q̇, Γ) of batch_rollout (64 samples) and of simulate (the first 2
    of them), 0.5 s, paper case."""
    import jax.numpy as jnp

    from ftdo_jax import simulate
    from ftdo_jax.batch import batch_rollout

    q0 = bench.initial_states(64)
    r = batch_rollout(q0=jnp.asarray(q0), t_final=0.5, dt=bench.DT, eps=bench.EPS)
    batch = tuple(np.asarray(x) for x in (r.q, r.dq, r.ctrl))
    sims = [simulate(TwoLinkArm(), Gains(), q, t_final=0.5, dt=bench.DT, eps=bench.EPS)
            for q in q0[:2]]
    sim = tuple(np.stack([np.asarray(getattr(tr, f)[-1]) for tr in sims])
                for f in ("q", "dq", "ctrl_state"))
    return q0, batch, sim


def _max_diff(a, b):
    return max(float(np.max(np.abs(x - y))) for x, y in zip(a, b, strict=True))


def _check_reference(mod, library_finals):
    q0, batch, sim = library_finals
    case = PaperCase(eps=bench.EPS)
    y = mod.rollout(case, q0, t_final=0.5, dt=bench.DT)
    assert _max_diff(y, batch) < NATIVE_TOL
    assert _max_diff(tuple(x[:2] for x in y), sim) < NATIVE_TOL
    # the divergence freeze: a sample beyond q_bound, or not finite, keeps its state
    bad = np.array([[0.2, 0.2], [50.0, 0.0], [np.nan, 0.1]])
    state = mod.run(case, bad, t_final=0.05, dt=bench.DT, q_bound=40.0)
    np.testing.assert_array_equal(state[6], [0.0, 1.0, 1.0])
    np.testing.assert_array_equal(state[0:2, 1], [50.0, 0.0])
    alone = mod.rollout(case, bad[:1], t_final=0.05, dt=bench.DT)[0][0]
    np.testing.assert_allclose(state[0:2, 0], alone, rtol=0, atol=1e-14)  # undisturbed


def test_c_ref_equals_the_library(library_finals):
    from ftdo_jax.experiments import c_ref

    why = c_ref.unavailable()
    if why:
        pytest.skip(f"c_ref: {why}")
    _check_reference(c_ref, library_finals)


def test_numba_equals_the_library(library_finals):
    pytest.importorskip("numba")
    from ftdo_jax.experiments import numba_ref

    _check_reference(numba_ref, library_finals)


def test_c_ref_without_a_working_compiler_is_skipped_with_its_reason(monkeypatch):
    from ftdo_jax.experiments import c_ref, numba_ref

    kernel, why = c_ref.build(compiler="/bin/false")
    assert kernel is None and why.startswith("false failed:")
    monkeypatch.setattr(c_ref, "find_compiler", lambda: None)
    assert c_ref.build() == (None, "no C compiler (cc, gcc, clang) on the PATH")
    monkeypatch.setattr(c_ref, "unavailable", lambda: "no C compiler")
    monkeypatch.setattr(numba_ref, "unavailable", lambda: "numba is not installed")
    lines = []
    assert bench.native_rollouts(lines.append) == {}
    assert lines == ["  c_ref: skipped (no C compiler)", "  numba: skipped (numba is not installed)"]
