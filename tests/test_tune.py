"""Tests of the gain tuner (tune/): objective, gradients, checkpointing, loop, baselines.

The expensive part is XLA compilation (tens of seconds for the gradient of a
rollout on this machine), so the fast tests share one compiled update step and
one compiled evaluation: the same static settings (CFG, OPT, PARAM) and the
same batch shapes everywhere.
"""

import dataclasses
import math
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from ftdo_jax.tune.objective import ObjectiveConfig, divisor_near_sqrt, is_feasible, loop_rates
from ftdo_jax.tune.optimise import (
    HISTORY_KEYS,
    CurvePoint,
    HeldOut,
    NonFiniteGradient,
    OptimiserConfig,
    evaluate_theta,
    make_optimiser,
    run_gradient,
    update_step,
)
from ftdo_jax.tune.params import decode, encode, flatten, make_parametrisation

from ftdo_jax import Gains, trajectory_metrics
from ftdo_jax.scenarios import ScenarioConfig, draw_scenarios, simulate_scenario
from ftdo_jax.simulate import fastest_rate

SCFG = ScenarioConfig(q0_low=(0.0, 0.0), q0_high=(0.4, 0.4), dq0_low=(-0.1, -0.1),
                      dq0_high=(0.1, 0.1))
# the tests' own objective (not the packaged defaults): costs on torque and chattering,
# a 150 N m peak limit, checkpointed (chunk 50 of 5000 steps)
CFG = ObjectiveConfig(t_final=5.0, lambda_tau=1e-4, lambda_chattering=1e-4, lambda_peak=0.0,
                      T_target=2.0, tau_max=150.0, checkpoint_chunk="auto")
OPT = OptimiserConfig(steps=4, learning_rate=0.05, warmup_steps=0)
B = 4  # scenarios in the training and the held-out batch
PARAM = make_parametrisation(False)
BASE = Gains()


@pytest.fixture(scope="module")
def train():
    return draw_scenarios(jax.random.PRNGKey(10), B, SCFG)


@pytest.fixture(scope="module")
def held():
    return draw_scenarios(jax.random.PRNGKey(11), B, SCFG)


def _base():
    from ftdo_jax._pytree import as_arrays

    return as_arrays(BASE)


def _grads(theta, scenarios, cfg=CFG):
    opt_state = make_optimiser(OPT).init(theta)
    _, _, b, grads, _ = update_step(theta, opt_state, scenarios, _base(), None, None,
                                    param=PARAM, cfg=cfg, opt_cfg=OPT)
    return b, grads


def _value(theta, scenarios):
    return float(evaluate_theta(theta, scenarios, _base(), None, None, param=PARAM,
                                cfg=CFG).objective)


# --------------------------------------------------------------------------- parametrisation


def test_decode_inverts_encode_and_always_gives_valid_gains():
    from ftdo_jax.gains import validate_gains

    param = make_parametrisation(True)
    theta = encode(BASE, param)
    g = decode(theta, BASE, param)
    for name in param.names:
        np.testing.assert_allclose(np.asarray(getattr(g, name)),
                                   np.asarray(getattr(BASE, name), float), rtol=1e-12)
    x, layout = flatten(theta)
    rng = np.random.default_rng(0)
    for _ in range(20):
        gi = decode(layout(jnp.asarray(x + rng.normal(0, 3, x.size))), BASE, param)
        validate_gains(gi, 2)  # raises on a violated constraint
        assert 0.1 < float(gi.alpha1) < 0.95 and 1.05 < float(gi.beta1) < 3.0


def test_loop_rates_max_is_fastest_rate():
    rng = np.random.default_rng(1)
    for _ in range(5):
        g = dataclasses.replace(
            BASE, k0=float(rng.uniform(0.1, 30)), k1=float(rng.uniform(1, 40)),
            alpha=float(rng.uniform(1, 50)), kappa4=tuple(rng.uniform(10, 2000, 2)),
            kappa2=tuple(rng.uniform(1, 10, 2)), alpha1=float(rng.uniform(0.2, 0.9)),
            beta1=float(rng.uniform(1.2, 2.5)))
        for eps in (1e-4, 1e-3):
            assert float(jnp.max(loop_rates(g, eps))) == pytest.approx(fastest_rate(g, eps),
                                                                       rel=1e-12)


def test_divisor_near_sqrt():
    assert divisor_near_sqrt(5000) == 50
    assert divisor_near_sqrt(40000) == 200
    assert divisor_near_sqrt(13) == 1


def test_exact_powers_refused():
    from ftdo_jax.errors import ConfigError

    with pytest.raises(ConfigError, match="eps"):
        ObjectiveConfig(eps=0.0)
    with pytest.raises(ConfigError, match="checkpoint_chunk"):
        ObjectiveConfig(t_final=1.0, checkpoint_chunk=7)


# --------------------------------------------------------------------------- objective


def test_online_terms_equal_trajectory_metrics(train):
    """The scan-carry integrals reproduce trajectory_metrics on a stored trajectory."""
    b = evaluate_theta(encode(BASE, PARAM), train, _base(), None, None, param=PARAM, cfg=CFG)
    rows = []
    for i in range(B):
        one = jax.tree_util.tree_map(lambda x, i=i: x[i], train)
        tr = simulate_scenario(one, BASE, t_final=CFG.t_final, dt=CFG.dt, eps=CFG.eps)
        m = trajectory_metrics(tr)
        tau2 = CFG.dt * np.sum(np.asarray(tr.tau[:-1]) ** 2)  # rectangle rule, as for ise
        rows.append([float(m.ise), tau2, float(m.chattering), float(m.peak_torque),
                     float(m.convergence_time)])
    rows = np.asarray(rows)
    ise, tau2, chat = rows[:, :3].mean(axis=0)
    peak = rows[:, 3].max()
    np.testing.assert_allclose([float(b.ise), float(b.tau2), float(b.chattering), float(b.peak)],
                               [ise, tau2, chat, peak], rtol=1e-9)
    cost = ise + CFG.lambda_tau * tau2 + CFG.lambda_chattering * chat
    assert float(b.cost) == pytest.approx(cost, rel=1e-9)
    assert float(b.t_conv) == pytest.approx(rows[:, 4].max(), abs=1e-12)
    assert float(b.median_ise) == pytest.approx(np.median(rows[:, 0]), rel=1e-9)


def test_cvar_is_the_mean_of_the_worst_tail():
    from ftdo_jax.tune.objective import combine

    per = jnp.asarray([3.0, 1.0, 7.0, 2.0, 5.0, 4.0, 6.0, 0.0, 9.0, 8.0])
    assert float(combine(per, CFG)) == pytest.approx(per.mean())
    cvar = dataclasses.replace(CFG, risk="cvar", cvar_level=0.8)
    assert float(combine(per, cvar)) == pytest.approx(8.5)  # the worst 2 of 10
    assert float(combine(per[:4], dataclasses.replace(CFG, risk="cvar"))) == 7.0  # at least one


def test_gradient_matches_central_differences(train):
    """The tuner's gradient (forward mode, the default) through 5 s of RK4 vs
    central differences, float64.

    Directional derivatives along the two largest coordinates and two random
    directions (each direction checks every entry of the gradient at once).
    """
    theta = encode(BASE, PARAM)
    _, grads = _grads(theta, train)
    x, layout = flatten(theta)
    g_ad = np.asarray(flatten(grads)[0])
    rng = np.random.default_rng(0)
    dirs = [np.eye(x.size)[i] for i in np.argsort(-np.abs(g_ad))[:2]]
    dirs += [v / np.linalg.norm(v) for v in rng.normal(size=(2, x.size))]
    h = 1e-5
    for v in dirs:
        d = jnp.asarray(h * v)
        fd = (_value(layout(x + d), train) - _value(layout(x - d), train)) / (2 * h)
        ad = float(g_ad @ v)
        assert abs(fd - ad) <= 1e-4 * abs(ad), (v, fd, ad)


def test_default_chattering_term_gradient_matches_central_differences():
    """The packaged objective's chattering term (λ_c > 0, with the sensor noise family
    that ``[tune] train_noise`` adds to training): its gradient in the log-gains (forward
    mode, as the tuner takes it) against central differences, float64."""
    from ftdo_jax.tune.objective import DEFAULTS, breakdown
    from ftdo_jax.tune.validate import noise_scenarios

    assert DEFAULTS["lambda_chattering"] > 0
    cfg = ObjectiveConfig(t_final=0.4, checkpoint_chunk=0)
    noisy = draw_scenarios(jax.random.PRNGKey(12), 2, noise_scenarios(SCFG))
    base = _base()

    def chattering(th):
        return breakdown(decode(th, base, PARAM), noisy, cfg).chattering

    theta = encode(BASE, PARAM)
    x, layout = flatten(theta)
    g = np.asarray(flatten(jax.jacfwd(chattering)(theta))[0])
    assert np.all(np.isfinite(g)) and np.any(g != 0)
    f = jax.jit(lambda v: chattering(layout(v)))
    rng = np.random.default_rng(3)
    h = 1e-6
    for v in (np.eye(x.size)[int(np.argmax(np.abs(g)))], rng.normal(size=x.size)):
        v = v / np.linalg.norm(v)
        fd = (float(f(x + h * v)) - float(f(x - h * v))) / (2 * h)
        assert abs(fd - float(g @ v)) <= 1e-4 * abs(float(g @ v)), (fd, float(g @ v))


# --------------------------------------------------------------------------- sampled controller

from ftdo_jax.sampled import ControlConfig  # noqa: E402

#: The objective under a sampled controller: 2 ms ticks (two plant steps), one tick of
#: delay, the backward-difference velocity and a 60 N m limit, with the steady-state
#: terms after t_ss on; a short horizon (250 ticks) keeps the compiles small.
SAMPLED = ControlConfig(period=2e-3, delay_ticks=1, velocity="difference", torque_limit=60.0)
CFG_S = dataclasses.replace(CFG, t_final=0.5, checkpoint_chunk=0, control=SAMPLED,
                            lambda_ise_ss=1e3, lambda_chattering_ss=1e-4, t_ss=0.25)


def _value_cfg(theta, scenarios, cfg):
    return float(evaluate_theta(theta, scenarios, _base(), None, None, param=PARAM,
                                cfg=cfg).objective)


def test_sampled_objective_gradient_matches_central_differences(train):
    """Gradients pass through the hold, the delay and the limit: the tuner's gradient
    (forward mode) of the objective under a sampled controller, steady-state terms
    included, against central differences along the largest coordinate and a random
    direction (float64); and the steady-state terms are trajectory_metrics' chattering
    after t_ss and the rectangle rule of ‖e1‖² over t_ss ≤ t_k < t_final."""
    theta = encode(BASE, PARAM)
    b, grads = _grads(theta, train, CFG_S)
    x, layout = flatten(theta)
    g_ad = np.asarray(flatten(grads)[0])
    assert np.all(np.isfinite(g_ad)) and np.any(g_ad != 0)
    v_rand = np.random.default_rng(1).normal(size=x.size)
    h = 1e-5
    for v in (np.eye(x.size)[int(np.argmax(np.abs(g_ad)))], v_rand / np.linalg.norm(v_rand)):
        d = jnp.asarray(h * v)
        fd = (_value_cfg(layout(x + d), train, CFG_S)
              - _value_cfg(layout(x - d), train, CFG_S)) / (2 * h)
        ad = float(g_ad @ v)
        assert abs(fd - ad) <= 1e-4 * abs(ad), (v, fd, ad)
    ise_ss, chat_ss = [], []
    for i in range(B):
        one = jax.tree_util.tree_map(lambda a, i=i: a[i], train)
        tr = simulate_scenario(one, BASE, t_final=CFG_S.t_final, dt=CFG_S.dt, eps=CFG_S.eps,
                               control=SAMPLED)
        t, e1 = np.asarray(tr.t), np.asarray(tr.q) - np.asarray(tr.q_ref)
        inside = (t >= CFG_S.t_ss) & (np.arange(t.size) < t.size - 1)
        ise_ss.append(CFG_S.dt * np.sum(e1[inside] ** 2))
        chat_ss.append(float(trajectory_metrics(tr, t_ss=CFG_S.t_ss).chattering_ss))
    np.testing.assert_allclose([float(b.ise_ss), float(b.chattering_ss)],
                               [np.mean(ise_ss), np.mean(chat_ss)], rtol=1e-9)
    assert float(b.chattering_ss) > 0


def test_quantiser_is_straight_through_forward_unchanged(train):
    """With an encoder (2^16 counts) the gradient passes the rounding straight through
    (d q_m / dq = 1): finite, and not the "zero" quantiser's; the forward value is the
    same as with quantiser_gradient = "zero" (q + (q_m − q) against q_m: equal to
    rounding), only the derivative differs."""
    enc = dataclasses.replace(SAMPLED, encoder_counts=2**16)
    st = dataclasses.replace(CFG_S, control=enc)
    zero = dataclasses.replace(st, control=dataclasses.replace(enc, quantiser_gradient="zero"))
    theta = encode(BASE, PARAM)
    b_st, g_st = _grads(theta, train, st)
    b_z, g_z = _grads(theta, train, zero)
    g_st, g_z = (np.asarray(flatten(g)[0]) for g in (g_st, g_z))
    assert np.all(np.isfinite(g_st)) and np.all(np.isfinite(g_z))
    for field in ("objective", "ise", "tau2", "chattering", "ise_ss", "chattering_ss", "peak"):
        assert float(getattr(b_st, field)) == pytest.approx(float(getattr(b_z, field)),
                                                            rel=1e-11, abs=1e-15), field
    assert not np.allclose(g_st, g_z, rtol=1e-3)
    # straight through, the encoder's gradient stays near the exact-angle one
    _, g_exact = _grads(theta, train, CFG_S)
    g_exact = np.asarray(flatten(g_exact)[0])
    cos = g_st @ g_exact / (np.linalg.norm(g_st) * np.linalg.norm(g_exact))
    assert cos > 0.9, cos


# --------------------------------------------------------------------------- the loop


def test_tuner_beats_the_paper_on_held_out_within_constraints(train, held):
    theta0 = encode(BASE, PARAM)
    ho = HeldOut(held, BASE, PARAM, CFG)
    paper = ho(theta0)
    res = run_gradient(theta0, BASE, PARAM, CFG, OPT, lambda i: train, heldout=ho, eval_every=2)
    assert res.theta is not None
    assert res.rollouts == OPT.steps * B
    tuned = ho(res.theta)
    assert float(tuned.cost) < float(paper.cost)
    assert float(tuned.T5) <= CFG.T_target
    assert float(res.train.peak) <= CFG.tau_max and float(tuned.peak) <= CFG.tau_max
    assert float(tuned.rate_dt) <= CFG.stability_margin
    assert is_feasible(tuned, CFG)
    assert len(res.history) == OPT.steps
    assert all(tuple(h) == HISTORY_KEYS for h in res.history)
    assert all(math.isfinite(h["info"]["grad_norm"]) for h in res.history)
    assert res.curve and all(isinstance(c, CurvePoint) for c in res.curve)
    assert res.curve[-1].rollouts == res.rollouts


def test_non_finite_gradient_stops_the_run(train):
    """A NaN in the scenarios at step 1 stops the run there, gains untouched by NaN."""
    poisoned = train.replace(q0=train.q0.at[1, 0].set(jnp.nan))
    batches = lambda i: poisoned if i == 1 else train  # noqa: E731
    with pytest.raises(NonFiniteGradient, match=r"non-finite gradient at step 1 in parameter "
                                                r"'(alpha|beta|k0|k1|kappa\d(\[\d\])?)'") as exc:
        run_gradient(encode(BASE, PARAM), BASE, PARAM, CFG, OPT, batches)
    hist = exc.value.history
    assert len(hist) == 2
    for h in hist:
        for v in h["gains"].values():
            assert np.all(np.isfinite(v))


def _bd(v, peak=100.0):
    """A Breakdown with objective and cost ``v``, feasible under CFG unless ``peak`` is."""
    from ftdo_jax.tune.objective import Breakdown

    return Breakdown(*(jnp.asarray(x) for x in (v, v, 0.0, 0.0, 0.0, 0.0, peak, 1.7, 0.5, 0,
                                               0.3, 0.0)))


def test_incumbent_selection():
    """Fixed set: the lowest feasible objective wins; fresh batches: the latest round's."""
    from ftdo_jax.tune.optimise import Incumbent

    bd = _bd
    best, latest = Incumbent("best"), Incumbent("latest")
    for inc in (best, latest):
        assert inc.offer("a", bd(1.0), CFG, 0)
        assert not inc.offer("x", bd(0.1, peak=CFG.tau_max + 1), CFG, 1)  # infeasible
        inc.offer("b", bd(2.0), CFG, 1)
        inc.offer("c", bd(1.5), CFG, 1)
    assert best.theta == "a" and latest.theta == "c"


def test_one_budget_loop_for_any_strategy():
    """run_budget drives any Strategy (here one whose candidate x has objective x and
    steps to x - 1): rollout budget and step cap, the incumbent, one history schema,
    one curve shape, the budget fraction, not run, and an error raised after recording."""
    from types import SimpleNamespace

    from ftdo_jax.tune.optimise import Budget, Evaluated, Strategy, run_budget

    def step(x, k, frac):
        b = _bd(x)
        return x - 1.0, Evaluated(3, [(0, [(x, b)])], [(0, b, {"k0": x}, {"frac": frac})])

    toy = Strategy(lambda: 5.0, step, 3)
    held = lambda theta, key: SimpleNamespace(cost=10 * theta)  # noqa: E731
    seen = []
    res, = run_budget("toy", toy, Budget(rollouts=10), CFG, heldout=held, eval_every=2,
                      progress=seen.append)
    assert res.ran and res.rollouts == 9 and res.theta == 3.0  # a 4th step would exceed 10
    assert [tuple(h) for h in res.history] == [HISTORY_KEYS] * 3
    assert [(h["step"], h["rollouts"], h["objective"], h["incumbent"]) for h in res.history] \
        == [(0, 3, 5.0, 5.0), (1, 6, 4.0, 4.0), (2, 9, 3.0, 3.0)]
    assert [h["info"]["frac"] for h in res.history] == [0.0, 0.5, 1.0]
    assert [h["gains"] for h in res.history] == [{"k0": 5.0}, {"k0": 4.0}, {"k0": 3.0}]
    assert seen == [[h] for h in res.history]
    assert [(c.rollouts, c.heldout_cost) for c in res.curve] == [(6, 40.0), (9, 30.0)]
    assert all(isinstance(c, CurvePoint) and c.seconds <= res.seconds for c in res.curve)
    assert len(run_budget("toy", toy, Budget(), CFG, step_cap=2)[0].history) == 2
    never, = run_budget("toy", toy, Budget(rollouts=2), CFG)
    assert not never.ran and never.history == [] and never.note.startswith("not run")

    def failing(x, k, frac):
        x, ev = step(x, k, frac)
        return x, ev._replace(error=NonFiniteGradient(k, "k0", math.nan) if k == 1 else None)

    with pytest.raises(NonFiniteGradient, match="step 1") as exc:
        run_budget("toy", Strategy(lambda: 5.0, failing, 3), Budget(), CFG, step_cap=4)
    assert [h["step"] for h in exc.value.history] == [0, 1]


# --------------------------------------------------------------------------- checkpointing


@pytest.mark.slow
def test_checkpointing_and_forward_mode_same_gradient_less_memory(train):
    """Reverse mode in one scan (each step checkpointed), reverse mode with
    jax.checkpoint on √N-step chunks too, and forward mode (the shared update
    step's): the same 5 s gradient on the training batch; the last two with far
    less temp memory.

    Measured with XLA's compiled memory analysis (temp buffers) of each
    program (5000 RK4 steps, 4 scenarios, float64): O(N) carries in one scan,
    O(√N) in chunks, O(1) in N forward; the test prints them.
    """
    from ftdo_jax.tune.optimise import value_and_grad

    theta = encode(BASE, PARAM)
    opt_state = make_optimiser(OPT).init(theta)
    step_args = (theta, opt_state, train, _base(), None, None)
    step_static = dict(param=PARAM, cfg=CFG, opt_cfg=OPT)
    grads_fwd = update_step(*step_args, **step_static)[3]  # the other tests' update step
    temp = {"forward": update_step.lower(*step_args, **step_static).compile()
            .memory_analysis().temp_size_in_bytes}
    grads = {"forward": np.asarray(flatten(grads_fwd)[0])}
    for chunk in ("auto", 0):
        cfg = dataclasses.replace(CFG, checkpoint_chunk=chunk)

        def loss(th, s, cfg=cfg):
            b = evaluate_theta(th, s, _base(), None, None, param=PARAM, cfg=cfg)
            return b.objective, b

        f = jax.jit(lambda th, s, loss=loss: value_and_grad(lambda t: loss(t, s), "reverse")(th)[1])
        compiled = f.lower(theta, train).compile()
        temp[chunk] = compiled.memory_analysis().temp_size_in_bytes
        grads[chunk] = np.asarray(flatten(compiled(theta, train))[0])
    b = grads[0]
    for key in ("auto", "forward"):
        np.testing.assert_allclose(grads[key], b, rtol=1e-10, atol=1e-14 * np.max(np.abs(b)),
                                   err_msg=str(key))
    print("5 s gradient temp memory [MiB]: "
          + ", ".join(f"{k}: {v / 2**20:.2f}" for k, v in temp.items()))
    assert temp["auto"] < 0.2 * temp[0]  # 2·√N against N carries, N = 5000
    assert temp["forward"] < 0.1 * temp[0]


@pytest.mark.shipped_compile
def test_tuner_compiler_options_change_no_bit(train):
    """Under ftdo's own XLA flags the tuner's update step compiled as the tuner
    compiles it (aot_compile, with TUNER_COMPILER_OPTIONS) and the jitted step
    called directly (no options) give the same theta, breakdown and gradient bit
    for bit (0.2 s, the training batch)."""
    from ftdo_jax.tune.optimise import aot_compile

    from ftdo_jax import runtime

    if jax.default_backend() == "cpu" and runtime.preset_supported():
        assert runtime.tuner_compiler_options() == runtime.TUNER_COMPILER_OPTIONS
    cfg = ObjectiveConfig(t_final=0.2)
    theta = encode(BASE, PARAM)
    args = (theta, make_optimiser(OPT).init(theta), train, _base(), None, None)
    static = dict(param=PARAM, cfg=cfg, opt_cfg=OPT)
    compiled, _ = aot_compile(update_step, *args, **static)
    outs = [compiled(*args), update_step(*args, **static)]
    for a, b in zip(*(jax.tree_util.tree_leaves(o) for o in outs), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_aot_call_runs_the_compiled_program_once_per_shape(train):
    """aot_call (held-out scoring, the starting gains, worst-case's Monte Carlo):
    the jitted function's values, one compiled program per shapes and static
    arguments, and the function itself under a transformation (traced arguments)."""
    from ftdo_jax.tune import optimise

    cfg = ObjectiveConfig(t_final=0.05)
    theta = encode(BASE, PARAM)
    args = (theta, train, _base(), None, None)
    n0 = len(optimise._AOT_PROGRAMS)
    got = [optimise.aot_call(evaluate_theta, *args, param=PARAM, cfg=cfg) for _ in range(2)]
    assert len(optimise._AOT_PROGRAMS) == n0 + 1
    want = evaluate_theta(*args, param=PARAM, cfg=cfg)
    for b in got:
        for u, v in zip(jax.tree_util.tree_leaves(b), jax.tree_util.tree_leaves(want), strict=True):
            np.testing.assert_allclose(np.asarray(u), np.asarray(v), rtol=1e-12, atol=0)
    traced = jax.jit(lambda th: optimise.aot_call(evaluate_theta, th, *args[1:], param=PARAM,
                                                  cfg=cfg).objective)(theta)
    assert len(optimise._AOT_PROGRAMS) == n0 + 1
    np.testing.assert_allclose(float(traced), float(want.objective), rtol=1e-12)


def test_diverged_held_out_rollouts_are_reported_not_printed_as_nan(capsys):
    """A tuner whose gains diverge on held-out scenarios (non-finite cost) gets
    'diverged' and the count in both tables and a line on stderr, never a nan."""
    from ftdo_jax.tune.cli import _print_table, markdown_table

    ok = {"cost": 0.09, "peak": 500.0, "T5": 1.6, "rate_dt": 0.8, "n_bad": 0.0}
    bad = dict(ok, cost=float("nan"), peak=float("nan"), n_bad=2.0)
    results = {name: {"train": {"cost": 0.1}, "heldout": h, "rollouts": 64, "seconds": 1.0,
                      "compile_s": 1.0} for name, h in (("gradient", ok), ("cma", bad))}
    md = markdown_table(results)
    _print_table(results)
    out, err = capsys.readouterr()
    assert "nan" not in md.lower() and "nan" not in out.lower()
    assert "| cma | 0.10000 | diverged on 2 scenarios |" in md
    assert "| gradient | 0.10000 | 0.09000 | 500.0 |" in md
    assert "diverged (2)" in out and "cma" in err and "2 held-out" in err


# --------------------------------------------------------------------------- baselines


@pytest.mark.slow
def test_baselines_respect_budget_and_never_lose_to_their_start(train, held):
    from ftdo_jax.tune.baselines import run_cma, run_random

    theta0 = encode(BASE, PARAM)
    start = _value(theta0, train)
    r = run_random(theta0, BASE, PARAM, CFG, lambda i: train, budget=2 * B, batch_size=B,
                   round_size=2, spread=0.5)
    assert r.rollouts == 2 * B and r.theta is not None
    assert [tuple(h) for h in r.history] == [HISTORY_KEYS]
    assert float(r.train.objective) <= start * (1 + 1e-12)  # θ0 is its first candidate
    c = run_cma(theta0, BASE, PARAM, CFG, lambda i: train, budget=5 * B, batch_size=B,
                popsize=2, sigma0=0.1)
    assert c.rollouts == 4 * B and len(c.history) == 2  # a third generation would exceed 5 B
    assert [tuple(h) for h in c.history] == [HISTORY_KEYS] * 2
    assert [h["rollouts"] for h in c.history] == [2 * B, 4 * B]


# --------------------------------------------------------------------------- CLI


def test_cli_toml_and_library_defaults_agree(capsys):
    """One source of the defaults: the packaged default.toml is the command's DEFAULTS,
    what `ftdo tune` runs on without --config (the parser leaves every setting to it),
    the defaults `ftdo tune --help` prints, and ObjectiveConfig()'s, on every shared key."""
    from ftdo_jax.tune.cli import DEFAULTS, load_config, objective_config

    from ftdo_jax.cli import build_parser, main

    path = Path(__file__).resolve().parents[1] / "tune" / "default.toml"
    toml = tomllib.loads(path.read_text())
    assert toml == DEFAULTS and load_config() == DEFAULTS
    library = ObjectiveConfig()
    shared = {**toml["objective"], "risk": toml["tune"]["objective"],
              "cvar_level": toml["tune"]["cvar_level"]}
    for key, value in shared.items():
        assert getattr(library, key) == value, key
    assert objective_config(load_config()) == library
    ScenarioConfig.from_dict(DEFAULTS["scenarios"])
    # [control] is empty: the continuous loop, in the command and in the library
    assert toml["control"] == {} and library.control is None
    args = build_parser().parse_args(["tune", "--out", "x"])
    from ftdo_jax.commands import CONTROL_FLAGS

    for flag in ("config", "steps", "budget", "baseline", "budget_seconds", "pareto",
                 "validate_n", "seed", *CONTROL_FLAGS):
        assert getattr(args, flag) is None, flag
    with pytest.raises(SystemExit):
        main(["tune", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    t = toml["tune"]
    for shown in (f"default {t['steps']};", f"default {','.join(t['baselines'])};",
                  f"budget_seconds = {t['budget_seconds']:g} ", f"default {t['validate_n']};"):
        assert shown in text, shown


def test_cli_bad_input_is_one_line_exit_2(tmp_path, capsys):
    from ftdo_jax.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text("[objective]\nlambda_t = 1.0\n")
    for extra, field in ((["--baseline", "nelder"], "baseline"), (["--steps", "0"], "steps"),
                         (["--config", str(bad)], "objective.lambda_t"),
                         (["--arm", "hexapod"], "arm")):
        assert main(["tune", "--out", str(tmp_path / "o"), *extra]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(f"ftdo: error: {field} = ")


@pytest.mark.slow
def test_cli_arm_option_replaces_the_config_arm(tmp_path):
    """`ftdo tune --arm planar:3` tunes the three-joint chain whatever [arm] says."""
    import json

    from ftdo_jax.cli import main

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY + "[arm]\nm1 = 2.0\n")
    out = tmp_path / "a"
    assert main(["tune", "--config", str(cfg), "--arm", "planar:3", "--steps", "1",
                 "--baseline", "none", "--no-progress", "--out", str(out)]) == 0
    gains = json.loads((out / "gains.json").read_text())["gains"]
    assert len(gains["kappa4"]) == 3


# --------------------------------------------------------------------------- budgets


def test_budget_rounds_and_not_run():
    """A round starts only if it fits; a tuner with no room for one round is not run."""
    from ftdo_jax.tune.baselines import run_cma, run_random
    from ftdo_jax.tune.optimise import Budget

    b = Budget(rollouts=10, seconds=5.0)
    assert b.allows(0, 8, 0.0, 0.0) and not b.allows(8, 8, 0.0, 0.0)
    assert not b.allows(0, 8, 4.0, 1.5) and b.allows(0, 8, 3.0, 1.5)
    assert b.over_time(5.1) and not Budget().over_time(1e9)
    theta0 = encode(BASE, PARAM)
    never = lambda i: pytest.fail("a tuner without budget must not draw a batch")  # noqa: E731
    c = run_cma(theta0, BASE, PARAM, CFG, never, budget=3 * B, batch_size=B, popsize=4)
    r = run_random(theta0, BASE, PARAM, CFG, never, budget=B - 1, batch_size=B)
    for res in (c, r):
        assert not res.ran and res.theta is None and res.rollouts == 0 and res.curve == []
        assert res.history == [] and res.note.startswith("not run")


def test_lr_schedule_follows_the_budget_fraction():
    from ftdo_jax.tune.optimise import lr_factor

    opt = OptimiserConfig(warmup_steps=0, final_lr_fraction=0.1)
    assert lr_factor(0.0, 0, opt) == pytest.approx(1.0)
    assert lr_factor(1.0, 50, opt) == pytest.approx(0.1)
    assert lr_factor(0.5, 10, opt) == pytest.approx(0.55)
    warm = dataclasses.replace(opt, warmup_steps=4)
    assert lr_factor(0.0, 0, warm) == pytest.approx(0.1)
    assert lr_factor(0.0, 4, warm) == pytest.approx(1.0)


# --------------------------------------------------------------------------- Pareto


def test_non_dominated():
    from ftdo_jax.tune.pareto import non_dominated

    pts = [{"ise": a, "peak_torque": b} for a, b in
           [(1.0, 5.0), (2.0, 4.0), (2.0, 6.0), (3.0, 3.0), (1.0, 5.0), (4.0, 3.0), (0.5, 9.0)]]
    assert non_dominated(pts, keys=("ise", "peak_torque")) == [0, 1, 3, 6]
    # the front's third axis: a point dominated in (ISE, peak) that chatters least stays
    for p, c in zip(pts, (5.0, 5.0, 1.0, 5.0, 5.0, 9.0, 5.0), strict=True):
        p["chattering"] = c
    assert non_dominated(pts) == [0, 1, 2, 3, 6]


TINY = """
[tune]
train_size = 2
heldout_size = 3
validate_n = 0
pareto_lambda_range = [1e-6, 1e-2]
[objective]
t_final = 0.05
"""


def test_cli_pareto_front_is_mutually_non_dominated(tmp_path):
    """`ftdo tune --pareto 3`: pareto.json holds mutually non-dominated points, each with
    its gains file; pareto.png is written."""
    import json

    from ftdo_jax.cli import main

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY)
    out = tmp_path / "p"
    assert main(["tune", "--config", str(cfg), "--pareto", "3", "--steps", "3", "--no-progress",
                 "--out", str(out)]) == 0
    pts = json.loads((out / "pareto.json").read_text())
    assert pts and (out / "pareto.png").is_file()
    weights = [(p["lambda_chattering"], p["lambda_tau"]) for p in pts]
    assert weights == sorted(weights)
    result = json.loads((out / "pareto_result.json").read_text())
    # K lambda_tau for each lambda_chattering of [tune] pareto_chattering (default.toml)
    from ftdo_jax.tune.cli import DEFAULTS

    assert len(result["lambda_tau"]) == 3 * len(DEFAULTS["tune"]["pareto_chattering"])
    keys = ("ise", "peak_torque", "chattering")
    for p in pts:
        assert set(p) >= {"lambda_tau", "lambda_chattering", "gains", "ise", "peak_torque",
                          "chattering", "T5", "gains_file"}
        assert (out / p["gains_file"]).is_file()
        for q in pts:
            dominates = (all(q[k] <= p[k] for k in keys) and any(q[k] < p[k] for k in keys))
            assert not dominates


@pytest.mark.slow
def test_cli_writes_one_history_schema_and_curve_shape(tmp_path):
    """`ftdo tune` with both baselines and two (m, n) pairs: every tuner's history.json
    records have the same keys, and every curve in result.json is a list of
    [rollouts, heldout_cost, seconds] starting at the paper's gains."""
    import json

    from ftdo_jax.tune.optimise import CURVE_COLUMNS

    from ftdo_jax.cli import main

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY.replace("[tune]\n", "[tune]\nmn_pairs = [[9, 13], [7, 9]]\n"))
    out = tmp_path / "t"
    assert main(["tune", "--config", str(cfg), "--steps", "2", "--baseline", "cma,random",
                 "--no-progress", "--out", str(out)]) == 0
    hist = json.loads((out / "history.json").read_text())
    result = json.loads((out / "result.json").read_text())
    assert set(hist) == {"gradient", "cma", "random"}
    for name, records in hist.items():
        assert records and all(tuple(h) == HISTORY_KEYS for h in records), name
        assert [h["rollouts"] for h in records] == sorted(h["rollouts"] for h in records)
    assert {(h["info"]["m"], h["info"]["n"]) for h in hist["gradient"]} == {(9, 13), (7, 9)}
    assert result["curve_columns"] == list(CURVE_COLUMNS)
    paper = result["results"]["paper"]["heldout"]["cost"]
    for name, curve in result["curves"].items():
        assert curve[0] == [0, paper, 0.0] and all(len(c) == 3 for c in curve), name
    if "gains" in result["results"]["gradient"]:  # the curve ends at the rollouts used
        assert result["curves"]["gradient"][-1][0] == result["results"]["gradient"]["rollouts"]


@pytest.mark.slow
def test_cli_tune_and_worst_case_run_the_sampled_controller(tmp_path):
    """`ftdo tune` under a [control] table (an option overriding one key) trains,
    validates and records the sampled controller: result.json's settings, result.md's
    first line and scenarios.toml's [control]; `ftdo worst-case --config scenarios.toml`
    searches under it and records it."""
    import json

    from ftdo_jax.cli import main

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(TINY.replace("validate_n = 0", "validate_n = 2\nvalidate_t_final = 0.1")
                   + "[control]\nperiod = 0.001\ndelay_ticks = 1\nencoder_counts = 65536\n"
                   "velocity = \"difference\"\ntorque_limit = 50.0\n")
    out = tmp_path / "t"
    assert main(["tune", "--config", str(cfg), "--steps", "2", "--torque-limit", "40",
                 "--baseline", "none", "--no-progress", "--out", str(out)]) == 0
    want = ControlConfig(period=0.001, delay_ticks=1, encoder_counts=65536,
                         velocity="difference", torque_limit=40.0)
    result = json.loads((out / "result.json").read_text())
    assert result["settings"]["control"] == want.to_dict()
    assert result["settings"]["objective"]["control"] == want.to_dict()
    val = result["validation"]["summaries"]
    for label in ("paper", "tuned (gradient)"):
        assert val[label]["metrics"]["peak_torque"]["q99"] <= 40.0, label
    md = (out / "result.md").read_text()
    assert md.startswith("Loop: the sampled controller, period = 0.001") and "chattering after T5" in md
    scen = tomllib.loads((out / "scenarios.toml").read_text())
    assert ControlConfig.from_dict(scen["control"]) == want
    wc = tmp_path / "w"
    assert main(["worst-case", "--config", str(out / "scenarios.toml"), "--metric",
                 "peak_torque", "--starts", "2", "--steps", "1", "--t-final", "0.05",
                 "--out", str(wc)]) == 0
    res = json.loads((wc / "worst_case.json").read_text())
    assert res["control"] == want.to_dict() and res["worst_found"] <= 40.0


def _study_summary(**values):
    """A held-out study summary (``validate``'s) with every metric of METRICS at 1.0
    except ``values``."""
    from ftdo_jax.tune.validate import METRICS

    metrics = {m: {"q50": 1.0, "q95": 1.0} for m, _, _ in METRICS}
    for m, v in values.items():
        metrics[m] = {"q50": v, "q95": v}
    return {"T5": 1.5, "fraction_converged_within_T5": 1.0, "n_diverged": 0,
            "metrics": metrics}


def test_heldout_table_lists_every_metric_and_marks_the_worse():
    """The held-out table has a column for every metric the study measures, the
    check table a row per metric; a tuned set that beats the paper on ISE and peak
    but chatters more is marked worse and does not pass."""
    from ftdo_jax.tune.validate import METRICS, criteria, result_table, verdict_lines

    from ftdo_jax.study import METRIC_NAMES

    assert sorted(m for m, _, _ in METRICS) == sorted(METRIC_NAMES)
    paper = _study_summary()
    better = _study_summary(ise=0.7, peak_torque=0.7)
    ok = criteria(paper, better, t5_max=1.745)
    assert ok["passed"] and ok["worse"] == []
    chatters = _study_summary(ise=0.7, peak_torque=0.7, chattering_ss=11.5)
    bad = criteria(paper, chatters, t5_max=1.745)
    assert not bad["passed"] and bad["worse"] == ["chattering_ss"]
    assert bad["checks"]["improves_by_fraction"] and not bad["checks"]["no_metric_worse"]
    assert bad["metrics"]["chattering_ss"]["change"] == pytest.approx(10.5)
    md = result_table({"paper": paper, "tuned (gradient)": chatters}, bad, n=8, seed=1,
                      t_final=5.0)
    header = md.splitlines()[2]
    for _, _, label in METRICS:
        assert label.replace("|", "\\|") in header, label
    tuned_row = next(x for x in md.splitlines() if x.startswith("| tuned"))
    assert tuned_row.count("**worse**") == 1 and "11.5 **worse**" in tuned_row
    assert "Not passed**: worse than the paper's gains in chattering_ss" in md
    lines = verdict_lines({"scenarios": ok, "noise": bad})
    assert lines[-1] == "verdict: not passed: chattering_ss worse ([scenarios] + sensor noise)"
    assert any("chattering after T5" in x and "WORSE" in x for x in lines)
    # within the tolerance is no change; a metric with no value (a window that holds no
    # sample) is left out, not judged
    from ftdo_jax.tune.validate import WORSE_TOLERANCE

    same = criteria(paper, _study_summary(ise=0.7, peak_torque=0.7,
                                          chattering_ss=1 + WORSE_TOLERANCE / 2), t5_max=1.745)
    assert same["passed"] and not same["metrics"]["chattering_ss"]["worse"]
    empty = _study_summary()
    empty["metrics"]["observer_rms"] = {"q50": None, "q95": None}
    assert "observer_rms" not in criteria(empty, better, t5_max=1.745)["metrics"]


def test_noise_study_adds_the_noise_family_once():
    from ftdo_jax.tune.validate import noise_scenarios

    base = ScenarioConfig()
    noisy = noise_scenarios(base)
    assert noisy.families == base.families + ("noise",)
    assert noise_scenarios(noisy) is None


def test_sampled_validation_judges_the_steady_state():
    """Under a sampled controller the check is the steady-state RMS error and
    chattering (both >= 30 % lower), not ISE or peak (the limit caps the peak)."""
    from ftdo_jax.tune.validate import criteria

    def summary(rmse_ss, chat_ss, ise=0.05, peak=50.0):
        q = lambda v: {"q50": v, "q95": v}  # noqa: E731
        return {"T5": 1.5, "fraction_converged_within_T5": 1.0, "n_diverged": 0,
                "metrics": {"rmse_ss": q(rmse_ss), "chattering_ss": q(chat_ss), "ise": q(ise),
                            "peak_torque": q(peak)}}

    paper = summary(1e-3, 7e4)
    ok = criteria(paper, summary(1e-4, 1e4), t5_max=1.745, sampled=True)
    assert ok["passed"] and ok["rmse_ss_median_change"] == pytest.approx(-0.9)
    assert not criteria(paper, summary(1e-4, 6e4), t5_max=1.745, sampled=True)["passed"]
    # the continuous check on the same numbers fails: same ISE, peak at the limit
    assert not criteria(paper, summary(1e-4, 1e4), t5_max=1.745)["passed"]
    assert criteria(summary(0.0, 0.0), summary(0.0, 0.0), t5_max=1.745,
                    sampled=True)["rmse_ss_median_change"] == 0.0
