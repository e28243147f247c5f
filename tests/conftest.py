"""Test-wide settings: the compilation cache, on in every process, goes to a temporary folder,
not ~/.cache; the tests that run in the slow tier only (:data:`SLOW_TIER`, besides those
marked in their files).

The folder is made once per ``pytest`` command and shared by its ``-n`` workers (they inherit
the environment), so a program one worker compiled is a cache hit for the other. It is removed
when the command ends.

``--compile-report=DIR`` writes, per test, its seconds and what JAX spent compiling in it
(``scripts/test_compiles.py DIR`` sums them by file): where a tier's time goes.
"""

import atexit
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import pytest

if "MCEM_JAX_CACHE_DIR" not in os.environ:      # not in the -n workers: they inherit it
    os.environ["MCEM_JAX_CACHE_DIR"] = tempfile.mkdtemp(prefix="mcem-jax-test-cache-")
    # hundreds of MB of programs a run, gone with the command that made them
    atexit.register(shutil.rmtree, os.environ["MCEM_JAX_CACHE_DIR"], ignore_errors=True)

# ... and on from the start in every process, as every command turns it on: a test that builds
# a program another test (or worker) compiled loads it instead of compiling it again
from mcem_jax.training.cache import enable_compilation_cache  # noqa: E402

enable_compilation_cache()


# Tests that keep their check in the slow tier (python -m pytest -m slow) so that the fast one
# takes minutes: a node id, or its prefix before "[" for every parametrisation. Each family
# keeps a sibling in the fast tier (tests/README.md lists what the fast tier leaves out).
SLOW_TIER = {
    # fresh processes and whole cache round trips (the in-process load stays fast)
    "test_program_cache.py::test_variants_of_traced_values_share_an_executable_across_processes",
    "test_program_cache.py::test_what_decides_the_program_is_in_its_key",
    "test_program_cache.py::test_a_fresh_process_loads_what_another_kept_and_foreign_custom_"
    "calls_are_not_kept",
    "test_program_cache.py::test_an_unreadable_entry_is_a_miss",
    "test_program_cache.py::test_a_program_from_the_compilation_cache_is_not_kept",
    "test_program_cache.py::test_a_folder_that_cannot_be_written_is_no_cache",
    "test_program_cache.py::test_a_sweeps_batch_is_kept_too",
    "test_program_cache.py::test_a_users_own_environment_is_not_kept",
    "test_export.py::test_export_of_a_run_loads_without_jax_and_matches_the_run",
    "test_readme.py::test_readme_example_runs[README.md]",
    # event files and trackers against metrics.csv (W&B's stays fast)
    "test_tracking.py::test_a_run_s_event_files_hold_the_scalars_of_its_metrics_csv",
    "test_tracking.py::test_a_sweep_writes_each_point_s_curves_and_axes_as_hyperparameters",
    # brax's compile, a second environment family
    "test_randomize.py::test_environments_without_traced_parameters_refuse_in_one_line"
    "[brax:inverted_pendulum-keeps its parameters to itself: none is traced]",
    "test_randomize.py::test_the_plan_carries_the_models_and_tell_on_the_updates_rollouts_is_"
    "the_update",
    "test_randomize.py::test_evaluation_is_on_the_nominal_model_unless_asked",
    "test_randomize.py::test_a_sweep_over_a_bound_is_one_compiled_program",
    # one parametrisation of each equality stays fast
    "test_ask_tell.py::test_one_iteration_through_the_driver_is_the_update_with_a_line_search"
    "[batch]",
    "test_ask_tell.py::test_tell_on_the_updates_own_rollouts_is_the_update[mcem elite + reuse "
    "+ adapt]",
    "test_ask_tell.py::test_every_method_tell_on_its_updates_rollouts_is_its_update"
    "[gpomdp episode]",
    "test_normalize.py::test_a_normalised_run_saves_exports_and_tests_its_normaliser",
    "test_normalize.py::test_tell_on_the_observations_is_the_update_and_learns_the_statistics",
    "test_normalize.py::test_a_line_search_flies_under_the_normaliser_and_counts_its_rollouts",
    "test_identity.py::test_mcem_with_fixed_horizon_and_constant_b_is_power_real_rollouts[step]",
    "test_unroll.py::test_two_steps_an_iteration_give_the_rollouts_bit_for_bit[first-16]",
    "test_unroll.py::test_two_steps_an_iteration_give_the_rollouts_bit_for_bit[first-50]",
    "test_unroll.py::test_two_steps_an_iteration_give_the_rollouts_bit_for_bit[last-0]",
    "test_unroll.py::test_two_steps_an_iteration_give_the_rollouts_bit_for_bit[last-16]",
    "test_unroll.py::test_two_steps_an_iteration_give_the_rollouts_bit_for_bit[last-50]",
    "test_stop_early.py::test_a_narrowed_batch_gives_the_whole_batchs_numbers[50-first]",
    "test_stop_early.py::test_a_narrowed_batch_gives_the_whole_batchs_numbers[16-last]",
    "test_stop_early.py::test_algo_narrow_is_off_by_default_and_reaches_the_update",
    "test_stop_early.py::test_episodes_that_end_by_done_narrow_the_batch_too",
    "test_stop_early.py::test_a_short_or_small_batch_is_not_narrowed",
    "test_policies.py::test_every_method_learns_the_synthetic_problem_through_them"
    "[policy0-evosax:CMA_ES]",
    "test_policies.py::test_every_method_learns_the_synthetic_problem_through_them"
    "[policy1-evosax:CMA_ES]",
    "test_chunk.py::test_algo_chunk_reaches_the_update_with_the_same_numbers",
    "test_testset.py::test_the_kept_test_models_are_the_scripts_draws",
    "test_unroll.py::test_the_packed_carry_formulation_flies_the_same_rollouts",
    "test_unroll.py::test_three_steps_an_iteration_give_the_rollouts_to_float_rounding",
    "test_unroll.py::test_the_update_and_the_evaluation_are_unchanged_by_unroll",
    "test_stop_early.py::test_a_narrowed_batch_gives_the_whole_batchs_numbers[0-last]",
    "test_rng_block.py::test_blocked_random_numbers_have_the_per_step_distribution",
    "test_resume.py::test_another_config_s_checkpoint_is_refused_naming_the_first_differing_key",
    "test_identity.py::test_mcem_with_fixed_horizon_and_constant_b_is_power_real_rollouts"
    "[episode]",
    "test_session.py::test_a_session_fed_the_rollouts_of_its_plans_learns_what_run_learns",
    "test_train.py::test_the_final_evaluation_is_the_loops_own_program",
    # the weighting's and the equalities' heavier parametrisations (2026-12-22; one of each
    # family stays fast: tests/README.md)
    "test_weighting.py::test_rewards_scaled_or_shifted_train_the_same[power-lqr]",
    "test_weighting.py::test_the_step_forms_iterates_do_not_see_the_rewards_scale[0.001-0.0]",
    "test_weighting.py::test_the_step_forms_iterates_do_not_see_the_rewards_scale[1.0-1.0]",
    "test_weighting.py::test_a_sweep_over_the_bound_is_one_program_per_form",
    "test_ask_tell.py::test_tell_on_the_updates_own_rollouts_is_the_update[mcem kl step + "
    "elite + reuse + adapt]",
    "test_ask_tell.py::test_tell_on_the_updates_own_rollouts_is_the_update[reps full "
    "covariance]",
    # more parametrisations of one check (2026-12-25; the first of each stays fast)
    "test_chunk.py::test_chunks_give_one_batchs_numbers[5-last-kw1]",
    "test_chunk.py::test_chunks_give_one_batchs_numbers[7-first-kw2]",
    "test_baselines.py::test_one_trace_across_learning_rates[config1]",
    "test_baselines.py::test_one_trace_across_learning_rates[config2]",
    "test_policies.py::test_every_method_learns_the_synthetic_problem_through_them"
    "[policy0-power]",
    "test_policies.py::test_every_method_learns_the_synthetic_problem_through_them"
    "[policy1-mcem]",
    "test_update_properties.py::test_zero_exploration_leaves_theta_unchanged[power]",
    # equalities whose sibling stays fast (2026-12-25, second session: tests/README.md)
    "test_scenarios.py::test_a_gradient_methods_groups_tell_is_the_update_and_judge_within_the_"
    "model",
    "test_scenarios.py::test_rollouts_on_one_scenario_differ_only_by_their_exploration",
    "test_readme.py::test_readme_example_runs[docs/api.md]",
    "test_chunk.py::test_a_plans_exploration_is_chunked_with_its_rollouts",
    "test_ask_tell.py::test_every_method_tell_on_its_updates_rollouts_is_its_update[cem]",
    "test_ask_tell.py::test_every_method_tell_on_its_updates_rollouts_is_its_update[ars]",
    "test_baselines.py::test_likelihood_ratio_gradients_are_unbiased[gpomdp-False]",
    "test_baselines.py::test_likelihood_ratio_gradients_are_unbiased[reinforce-True]",
    # long trainings (their short forms stay fast)
    "test_train.py::test_a_budgeted_run_interrupted_resumes_to_the_same_held_seeds",
    "test_train.py::test_a_budget_of_environment_steps_holds_each_seed_where_it_spends_it",
    "test_helicopter.py::test_crash_heavy_learning_keeps_theta_finite_and_counts_nothing_after_"
    "crashes",
    "test_sweep.py::test_default_sweep_folders_are_new_per_command_and_resumed_by_the_same_"
    "command",
    # the CLI end to end, twice or three times over (the pieces are tested fast)
    "test_hostile.py::test_a_rerun_that_resumes_says_so",
    "test_hostile.py::test_export_and_test_write_a_new_folder_inside_the_run_as_the_readme_says",
}


def pytest_addoption(parser):
    parser.addoption("--compile-report", metavar="DIR", default=None,
                     help="(written --compile-report=DIR) each test's seconds, compile seconds "
                          "and cache misses (JAX's monitoring events) to DIR/<worker>.jsonl; "
                          "scripts/test_compiles.py DIR sums them")


def pytest_configure(config):
    folder = config.getoption("--compile-report")
    if folder:
        try:
            report = _CompileReport(Path(folder))
        except OSError as e:
            raise pytest.UsageError(f"--compile-report={folder}: cannot write there ({e})")
        config.pluginmanager.register(report, "compile-report")


class _CompileReport:
    """Per test: its seconds, and the seconds and counts of every duration event JAX reports
    while it runs (tracing, lowering, XLA's backend compile, compilation-cache hits/misses)."""

    def __init__(self, folder: Path):
        import jax

        folder.mkdir(parents=True, exist_ok=True)
        worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
        self.path, self.test, self.events = folder / f"{worker}.jsonl", None, {}
        jax.monitoring.register_event_duration_secs_listener(self._duration)
        jax.monitoring.register_event_listener(self._event)

    def _duration(self, event, secs, **_):
        if self.test is not None:
            self.events[event] = self.events.get(event, 0.0) + secs
            self._event(event)

    def _event(self, event, **_):
        if self.test is not None:
            self.events[event + "#n"] = self.events.get(event + "#n", 0) + 1

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(self, item, nextitem):
        self.test, self.events, t0 = item.nodeid, {}, time.perf_counter()
        yield
        row = {"test": item.nodeid, "seconds": time.perf_counter() - t0, **self.events}
        self.test = None
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")


def pytest_collection_modifyitems(config, items):
    matched = set()
    for item in items:
        path, _, name = item.nodeid.partition("::")      # a parameter may hold a "/"
        node = path.rsplit("/", 1)[-1] + "::" + name
        for entry in (node, node.split("[")[0]):
            if entry in SLOW_TIER:
                item.add_marker(pytest.mark.slow)
                matched.add(entry)
    # the whole suite collected (the README's commands, CI): an entry that names no test
    # would leave its test in the fast tier unseen
    if config.args_source == pytest.Config.ArgsSource.TESTPATHS and not config.option.keyword:
        stale = sorted(SLOW_TIER - matched)
        if stale:
            raise pytest.UsageError(f"tests/conftest.py: SLOW_TIER names no test: {stale}")


# An environment defined only in the tests, registered like a built-in one: the protocol tests
# (tests/test_env_protocol.py) run over it too.
from helpers import QUAD_ENV  # noqa: E402

from mcem_jax.envs import register_env  # noqa: E402

register_env(QUAD_ENV)
