"""Tests run in float64 (turned on here, never on import of the library).

Compiled programs are shared through JAX's persistent compilation cache, in
one folder for every test process (xdist workers and the CLI subprocesses,
which inherit ``JAX_COMPILATION_CACHE_DIR``), and every program is kept,
however fast it compiled: a program that several tests compile with the same
shapes is compiled once, and later runs load it instead of compiling it. Set
``JAX_COMPILATION_CACHE_DIR`` to choose the folder.

Tests compile with the CPU preset ``ftdo`` itself uses
(:func:`ftdo_jax.runtime.configure_xla`; ``XLA_FLAGS`` is inherited by the
subprocesses) plus :data:`TEST_XLA_FLAGS`: XLA's lowest backend optimisation
level and its other CPU fusion emitters. The programs compute the same
equations; XLA compiles them in less than half the time (the suite's backend
compile, summed by ``pytest -p ftdo_jax.experiments.compile_profile``), and
they run somewhat slower. The tests whose subject is the compiled code
itself, rather than the numbers it computes, are marked ``shipped_compile``:
each runs in a child ``pytest`` with the flags ``ftdo`` uses and nothing else
(and so do the subprocesses those tests start). Other subprocesses get the
test process's flags (:func:`subprocess_environ`). ``FTDO_TEST_COMPILE=shipped
pytest`` runs the whole suite with ``ftdo``'s flags.

Each test process has one host device whose programs run on one thread
(``configure_xla(threads=1)``, as ``ftdo``'s one-device commands): the xdist
workers already keep every core busy, and a pool thread per core would only
add CPU time (:mod:`ftdo_jax.runtime`). Subprocesses inherit it; it does not
change how a process with several host devices runs.

``pytest -m "not slow"`` is the quick tier: it leaves out the tests in
:data:`SLOW` (each took 5 s or more, mostly compiling, in
``pytest --durations=0`` on a 2-core machine) and those marked
``@pytest.mark.slow`` in their files. Plain ``pytest`` runs everything.
"""

import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                      str(Path(tempfile.gettempdir()) / "ftdo-jax-tests-compile-cache"))
# every program is cached, also those that compile in under a second (JAX's default
# threshold), so short rollouts compiled by several tests or processes compile once
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

from ftdo_jax.runtime import (  # noqa: E402
    configure_xla,
    preset_supported,
    with_flag,
    without_flags,
)

#: Added to ``XLA_FLAGS`` for the test processes (where this jaxlib knows them,
#: and unless ``FTDO_TEST_COMPILE=shipped``): the programs compile about twice
#: as fast. Flags already in ``XLA_FLAGS`` win.
TEST_XLA_FLAGS = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": "false"}
SHIPPED = os.environ.get("FTDO_TEST_COMPILE", "") == "shipped"
#: Whether this process compiles with :data:`TEST_XLA_FLAGS` (then the
#: ``shipped_compile`` tests run in a child pytest).
TEST_FLAGS_ON = not SHIPPED and preset_supported()
if TEST_FLAGS_ON:
    for _name, _value in TEST_XLA_FLAGS.items():
        os.environ["XLA_FLAGS"] = with_flag(os.environ.get("XLA_FLAGS", ""), _name, _value)
configure_xla(threads=1)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))

#: Node ids (relative to tests/; a file, a test function with all its
#: parametrisations, or one parametrisation) of the tests marked slow here.
SLOW = (
    "test_batch.py::test_divergence_freeze_matches_simulate",
    "test_batch.py::test_equals_simulate_exact_powers",
    "test_batch.py::test_equals_simulate_paper_case",
    "test_batch.py::test_gradient_matches_simulate_gradient",
    "test_batch.py::test_other_controllers_equal_simulate[nstsmc]",
    "test_batch.py::test_other_controllers_equal_simulate[nstsmc_rate]",
    "test_batch.py::test_planar_three_links_equal_simulate",
    "test_bench.py::test_implementations_agree_short_horizon",
    "test_bench.py::test_numba_equals_the_library",
    "test_cli.py::test_float32",
    "test_cli.py::test_simulate_json_and_config",
    "test_cli.py::test_simulate_prints_metrics_and_writes_npz_and_plot",
    "test_distributed.py::test_two_processes_equal_one_process",
    "test_docs.py::test_bash_blocks_run[README.md]",
    "test_docs.py::test_bash_blocks_run[docs/montecarlo.md]",
    "test_docs.py::test_python_block_runs[README.md:97]",
    "test_docs.py::test_python_block_runs[docs/library.md:109]",
    "test_docs.py::test_python_block_runs[docs/library.md:80]",
    "test_docs.py::test_python_block_runs[docs/montecarlo.md:258]",
    "test_docs.py::test_python_block_runs[docs/planar.md:27]",
    "test_executables.py::test_a_program_from_the_persistent_cache_still_runs_on_every_device",
    "test_gradients.py::test_gradient_finite_when_starting_on_reference",
    "test_gradients.py::test_gradient_matches_fd_2s",
    "test_gradients.py::test_gradient_matches_fd_40s",
    "test_hostile.py::test_suspicious_but_legal_values_warn_in_one_line_and_run",
    "test_metrics.py::test_gains_stack_and_broadcast_batch_simulate",
    "test_metrics.py::test_metrics_print_as_numbers_and_convert_to_floats",
    "test_metrics.py::test_online_accumulator_equals_trajectory_metrics_with_a_steady_state_window",
    "test_montecarlo_cli.py::test_chunk_store_uses_only_verified_chunks_of_its_own_study",
    "test_montecarlo_cli.py::test_kill_mid_study_then_resume_gives_the_uninterrupted_result",
    "test_montecarlo_cli.py::test_montecarlo_two_controllers_writes_summary_samples_plots",
    "test_montecarlo_cli.py::test_refused_different_study_rewrites_nothing_then_resumes",
    "test_nstsmc.py::test_converges_on_paper_case_through_cli",
    "test_nstsmc.py::test_nstsmc_runs_on_three_joints",
    "test_nstsmc_rate.py::test_runs_on_three_joints_and_in_a_study",
    "test_nstsmc_rate.py::test_sliding_variable_obeys_the_reaching_law_along_a_rollout",
    "test_nstsmc_rate.py::test_torque_state_is_continuous",
    "test_paper.py",
    "test_planar.py::test_bfttc_ftdo_converges_within_T5_on_three_links",
    "test_planar.py::test_cli_simulate_planar_3",
    "test_planar.py::test_energy_of_unforced_arm_conserved",
    "test_runtime.py::test_unrolled_threefry_draws_the_same_bits_without_a_loop",
    "test_scenarios.py::test_draws_lie_in_their_ranges",
    "test_scenarios.py::test_plain_scenario_equals_simulate_with_the_same_plant_and_force",
    "test_scenarios.py::test_sample_i_depends_only_on_its_index",
    "test_scenarios.py::test_switching_a_family_leaves_the_others_draws_alone",
    "test_scenarios.py::test_wrappers_reduce_to_the_controller_and_do_their_job",
    "test_simulate.py::test_alpha_v_dot_is_time_derivative",
    "test_simulate.py::test_converges_before_T5_and_observer_after_T4",
    "test_simulate.py::test_dtype_follows_input",
    "test_simulate.py::test_exact_powers_run_and_match_regularised",
    "test_simulate.py::test_trajectory_shapes_and_save_every",
    "test_simulate.py::test_vmap_equals_loop_and_jit_equals_no_jit",
    "test_simulate.py::test_vmap_over_gains_and_disturbance",
    "test_soa.py::test_closed_loop_equals_vmap",
    "test_soa.py::test_structural_primitives_equal_vmap",
    "test_soa.py::test_study_engine_has_no_fallback",
    "test_study.py::test_bit_identical_across_1_2_4_devices",
    "test_study.py::test_bit_identical_across_chunk_sizes_and_resume_after_interrupt",
    "test_study.py::test_diverged_samples_match_simulate_and_are_kept_out_of_the_statistics",
    "test_study.py::test_memory_of_a_4096_sample_study_is_bounded_and_independent_of_the_horizon",
    "test_study.py::test_model_error_observer_on_converges_within_T5_and_off_tracks_worse",
    "test_study.py::test_study_samples_equal_single_simulate_runs",
    "test_tune.py::test_baselines_respect_budget_and_never_lose_to_their_start",
    "test_tune.py::test_checkpointing_and_forward_mode_same_gradient_less_memory",
    "test_worst_case.py::test_ascent_gradient_forward_equals_reverse_and_central_differences",
    "test_tune.py::test_cli_pareto_front_is_mutually_non_dominated",
    "test_tune.py::test_gradient_matches_central_differences",
    "test_tune.py::test_non_finite_gradient_stops_the_run",
    "test_tune.py::test_online_terms_equal_trajectory_metrics",
    "test_tune.py::test_sampled_objective_gradient_matches_central_differences",
    "test_tune.py::test_quantiser_is_straight_through_forward_unchanged",
    "test_tune.py::test_tuner_beats_the_paper_on_held_out_within_constraints",
    "test_tune.py::test_tuner_compiler_options_change_no_bit",
    "test_worst_case.py::test_worst_case_found_is_at_least_the_monte_carlo_worst",
)


def pytest_collection_modifyitems(config, items):
    """Mark the tests of :data:`SLOW`, then run the files with the most slow tests
    first (each file's tests stay together and in order): with xdist the long
    tests start early and the run ends on short ones, which the workers share,
    instead of one worker finishing a long test while the others wait."""
    n_slow = {}
    for item in items:
        nodeid = item.nodeid.removeprefix("tests/")
        path, _, rest = nodeid.partition("::")
        if path in SLOW or nodeid in SLOW or f"{path}::{rest.split('[')[0]}" in SLOW:
            item.add_marker(pytest.mark.slow)
        if item.get_closest_marker("slow") is not None:  # parametrisations count once
            n_slow.setdefault(path, set()).add(rest.split("[")[0])
    first = {}
    for i, item in enumerate(items):
        first.setdefault(item.nodeid.removeprefix("tests/").partition("::")[0], i)

    def order(item):
        path = item.nodeid.removeprefix("tests/").partition("::")[0]
        return -len(n_slow.get(path, ())), first[path]

    items.sort(key=order)


def shipped_environ(environ=os.environ) -> dict:
    """``environ`` with the XLA flags ``ftdo`` itself uses: :data:`TEST_XLA_FLAGS`
    taken out of ``XLA_FLAGS``, and ``FTDO_TEST_COMPILE=shipped``."""
    env = dict(environ, FTDO_TEST_COMPILE="shipped")
    env["XLA_FLAGS"] = without_flags(env.get("XLA_FLAGS", ""), TEST_XLA_FLAGS)
    return env


def subprocess_environ(host_devices: int | None = None, environ=None, *, shipped: bool = False,
                       **extra) -> dict:
    """The environment for a subprocess of a test: this process's compile flags
    (``XLA_FLAGS`` less any host device count), or with ``shipped`` ftdo's own
    (:func:`shipped_environ`: for a subprocess that runs long rather than
    compiles much), ``host_devices`` CPU devices, and ``extra``."""
    environ = os.environ if environ is None else environ
    env = dict(shipped_environ(environ) if shipped else environ, **extra)
    env["XLA_FLAGS"] = without_flags(env.get("XLA_FLAGS", ""),
                                     {"xla_force_host_platform_device_count"})
    configure_xla(host_devices=host_devices, environ=env)
    return env


@pytest.hookimpl(tryfirst=True)
def pytest_pyfunc_call(pyfuncitem):
    """A ``shipped_compile`` test runs in a child pytest with the shipped flags."""
    if not TEST_FLAGS_ON or pyfuncitem.get_closest_marker("shipped_compile") is None:
        return None
    root = str(pyfuncitem.config.rootpath)
    argv = [sys.executable, "-m", "pytest", "-q", "-o", "addopts=", "-p", "no:cacheprovider",
            pyfuncitem.nodeid]
    env = {k: v for k, v in shipped_environ().items()
           if not k.startswith(("PYTEST_XDIST", "PYTEST_CURRENT_TEST"))}
    r = subprocess.run(argv, cwd=root, env=env, capture_output=True, text=True, timeout=900)
    summary = r.stdout.strip().splitlines()[-1] if r.stdout.strip() else ""
    if r.returncode == 0 and re.search(r"\b1 skipped\b", summary):
        pytest.skip(f"with ftdo's XLA flags: {summary}")
    if r.returncode != 0 or not re.search(r"\b1 passed\b", summary):
        pytest.fail(f"with ftdo's XLA flags (child pytest, rc {r.returncode}):\n"
                    f"{r.stdout[-4000:]}{r.stderr[-2000:]}", pytrace=False)
    return True
