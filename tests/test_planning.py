"""Planning: CEM and MPPI over the true simulator (real MuJoCo), scored by the final frame."""

import json

import numpy as np
import pytest

from .conftest import requires_sim

pytestmark = requires_sim


class RecordingScorer:
    """Scores sequences by a fixed function of the final frame, recording what it was given."""

    name = "recording"
    needs_frames = True

    def __init__(self):
        self.calls = []

    def __call__(self, finals):
        self.calls.append(finals)
        return finals.frames.reshape(len(finals.frames), -1).mean(axis=1).astype(float)


@pytest.fixture(scope="module")
def env():
    from open_liv.envs.metaworld import MetaWorldEnv

    env = MetaWorldEnv("button-press", size=32)
    yield env
    env.close()


def test_cem_finds_a_better_sequence_with_more_iterations_and_starts_uniform():
    """On a toy quadratic (no simulator) CEM-3 beats CEM-1; the first iteration spans [-1, 1]."""
    from open_liv.planning import CEMConfig, Finals, plan_cem

    target = np.linspace(-0.8, 0.8, 5 * 4).reshape(5, 4)

    class Quadratic:
        seconds, action_dim = {}, 4

        def __init__(self):
            self.batches = []

        def rollout(self, actions, render):
            self.batches.append(actions)
            return Finals(None, -((actions - target) ** 2).sum(axis=(1, 2)), *np.zeros((2, len(actions)), bool))

    class Oracle:
        name, needs_frames = "oracle", False

        def __call__(self, finals):
            return finals.rewards

    scores = {}
    for iterations in (1, 3):
        dynamics = Quadratic()
        plan = plan_cem(dynamics, Oracle(), CEMConfig(horizon=5, population=200, iterations=iterations),
                        np.random.default_rng(0))
        scores[iterations] = plan.score
        first = dynamics.batches[0]
        assert first.shape == (200, 5, 4) and first.min() < -0.95 and first.max() > 0.95
        assert np.isclose(plan.score, -((plan.actions - target) ** 2).sum())  # the best sequence is returned
    assert scores[3] > scores[1] + 1.0


def test_mppi_noise_is_trajopts_filter():
    from open_liv.planning import MPPI, MPPIConfig

    config = MPPIConfig(horizon=6, paths=3)
    mppi = MPPI(config, action_dim=4)
    mppi.mean[:] = 0.0
    actions = mppi.perturbed(np.random.default_rng(5))
    eps = np.random.default_rng(5).standard_normal((3, 6, 4))
    for t in range(2, 6):  # in place: eps[t - 1] is already filtered
        eps[:, t] = 0.25 * eps[:, t] + 0.8 * eps[:, t - 1] + 0.0 * eps[:, t - 2]
    np.testing.assert_allclose(actions, np.clip(eps, -1, 1))
    mppi.mean = np.arange(24.0).reshape(6, 4)
    mppi.advance()
    np.testing.assert_array_equal(mppi.mean[-2:], [[20, 21, 22, 23]] * 2)


class _Toy:
    """Dynamics on a toy quadratic (no simulator): 'success' at any step when a sequence's first action is
    within 0.1 of `goal` in every dimension."""

    action_dim = 2

    def __init__(self, goal=0.5):
        self.goal, self.batches = goal, []

    def rollout(self, actions, render):
        self.batches.append(actions.copy())
        reached = np.abs(actions[:, 0] - self.goal).max(axis=1) < 0.1
        return Finals(None, -((actions - self.goal) ** 2).sum(axis=(1, 2)), np.zeros(len(actions), bool), reached,
                      np.where(reached, 0, -1))


class _ByReward:
    name, needs_frames = "oracle", False

    def __call__(self, finals):
        return finals.rewards


class _Against(_ByReward):
    def __call__(self, finals):
        return -finals.rewards


from open_liv.planning.planners import Finals  # noqa: E402


def test_cem1_candidates_and_their_ceiling_do_not_depend_on_the_reward():
    """The first iteration samples before any score: with one iteration every reward chooses among the
    same sequences, so `candidate_reached` (some candidate succeeds) is the ceiling of every CEM-1 cell."""
    from open_liv.planning import CEMConfig, plan_cem

    config = CEMConfig(horizon=3, population=400, iterations=1)
    good, bad = _Toy(), _Toy()
    a = plan_cem(good, _ByReward(), config, np.random.default_rng(3))
    b = plan_cem(bad, _Against(), config, np.random.default_rng(3))
    np.testing.assert_array_equal(good.batches[0], bad.batches[0])
    reached = np.abs(good.batches[0][:, 0] - 0.5).max(axis=1) < 0.1
    assert reached.any() and not reached.all()
    assert a.earliest_success == b.earliest_success == 0
    assert not np.array_equal(a.actions, b.actions)  # the rewards pick different sequences among them
    none = plan_cem(_Toy(goal=5.0), _ByReward(), config, np.random.default_rng(3))  # out of reach
    assert none.earliest_success is None


def test_cem_select_last_and_unclipped_refits_follow_lorel():
    """select=last executes the last iteration's argmax even where an earlier one scored higher;
    clip_samples=False refits the elites on unclipped samples while the dynamics see clipped actions."""
    from open_liv.planning import CEMConfig, plan_cem

    class Worsening(_Toy):  # every later iteration scores lower: the best is the first iteration's
        def rollout(self, actions, render):
            finals = super().rollout(actions, render)
            finals.rewards = finals.rewards - 100.0 * (len(self.batches) - 1)
            return finals

    for select in ("best", "last"):
        dynamics = Worsening()
        plan = plan_cem(dynamics, _ByReward(), CEMConfig(horizon=3, population=50, iterations=3, select=select),
                        np.random.default_rng(0))
        which = 0 if select == "best" else 2
        scores = -((dynamics.batches[which] - 0.5) ** 2).sum(axis=(1, 2)) - 100.0 * which
        np.testing.assert_allclose(plan.actions, dynamics.batches[which][np.argmax(scores)])
        assert plan.score == pytest.approx(scores.max())

    class FarGoal(_Toy):  # the optimum lies outside [-1, 1]: unclipped samples spread past the edge
        def rollout(self, actions, render):
            assert np.abs(actions).max() <= 1.0  # what is rolled out is always clipped
            return super().rollout(actions, render)

    at_edge = {}
    for clip in (True, False):
        dynamics = FarGoal(goal=3.0)
        plan = plan_cem(dynamics, _ByReward(), CEMConfig(horizon=2, population=200, iterations=3, clip_samples=clip),
                        np.random.default_rng(1))
        assert np.abs(plan.actions).max() <= 1.0
        at_edge[clip] = float(np.mean(dynamics.batches[2] == 1.0))
    # unclipped elites past the edge move the Gaussian past it: more of the third iteration lands on +1
    assert at_edge[False] > at_edge[True] + 0.1


def test_mppi_shift_fill_mean_starts_the_new_step_from_zero():
    from open_liv.planning import MPPI, MPPIConfig

    mppi = MPPI(MPPIConfig(horizon=3, paths=2, shift_fill="mean"), action_dim=2)
    mppi.mean = np.arange(6.0).reshape(3, 2)
    mppi.advance()
    np.testing.assert_array_equal(mppi.mean, [[2, 3], [4, 5], [0, 0]])
    with pytest.raises(ValueError, match="shift fill must be repeat or mean"):
        MPPI(MPPIConfig(shift_fill="zero"), action_dim=2)


def test_planner_options_at_their_defaults_leave_old_plan_folders_matching(tmp_path):
    """A folder planned before the LOREL/VIP options existed records no such keys: it must still match."""
    from open_liv.planning import CEMConfig, MPPIConfig, PlanSettings, settings_record

    base = PlanSettings(task="button-press", planner="cem", reward="oracle", steps_before_success=9, size=32)
    record = settings_record(base, None)
    assert set(record["cem"]) == {"horizon", "population", "elite_fraction", "iterations"}
    lorel = settings_record(PlanSettings(task="button-press", planner="cem", reward="oracle", steps_before_success=9,
                                         size=32, cem=CEMConfig(select="last", clip_samples=False)), None)
    assert lorel["cem"]["select"] == "last" and lorel["cem"]["clip_samples"] is False
    vip = settings_record(PlanSettings(task="button-press", planner="mppi", reward="oracle", steps_before_success=9,
                                       size=32, mppi=MPPIConfig(shift_fill="mean")), None)
    assert vip["mppi"]["shift_fill"] == "mean"


def test_mppi_weighs_model_scores_on_the_value_scale():
    """Cosines 0.05 apart are a strong preference once scaled to S / (1 - gamma), as kappa expects."""
    from open_liv.planning import MPPI, Finals, MPPIConfig

    class TwoPaths:
        action_dim = 4

        def rollout(self, actions, render):
            return Finals(None, np.array([0.0, 0.05]), *np.zeros((2, 2), bool))

    class Cosines:
        name, needs_frames, value_scale = "model", False, 50.0

        def __call__(self, finals):
            return finals.rewards

    mppi = MPPI(MPPIConfig(horizon=3, paths=2), action_dim=4)
    perturbed = mppi.perturbed(np.random.default_rng(0))
    mppi.plan(TwoPaths(), Cosines(), np.random.default_rng(0))
    np.testing.assert_allclose(mppi.mean, perturbed[1], atol=1e-4)  # exp(-12.5): all weight on the better path


def test_planning_leaves_the_real_env_bit_exact(env):
    """Imagined rollouts restore the env: stepping it afterwards equals a twin that never planned."""
    from open_liv.envs.metaworld import MetaWorldEnv
    from open_liv.planning import CEMConfig, SimulatorDynamics, plan_cem, warm_start

    assert warm_start(env, 7, 15) is not None
    twin = MetaWorldEnv("button-press", size=32)
    try:
        assert warm_start(twin, 7, 15) is not None
        before = env.get_state()
        plan_cem(SimulatorDynamics(env), RecordingScorer(), CEMConfig(horizon=8, population=12, iterations=2),
                 np.random.default_rng(0))
        after = env.get_state()
        np.testing.assert_array_equal(after.physics, before.physics)
        assert after.path_length == before.path_length
        np.testing.assert_array_equal(after.prev_obs, before.prev_obs)
        for action in np.random.default_rng(1).uniform(-1, 1, (10, 4)):
            a, ra, *_ = env.step(action)
            b, rb, *_ = twin.step(action)
            np.testing.assert_array_equal(a, b)
            assert ra == rb
    finally:
        twin.close()


def test_the_score_reads_the_final_frame_only(env):
    """One frame per sequence reaches the scorer, and it is the frame after the sequence's last action."""
    from open_liv.planning import CEMConfig, SimulatorDynamics, plan_cem, warm_start

    warm_start(env, 3, 10)
    start = env.get_state()
    scorer = RecordingScorer()
    plan = plan_cem(SimulatorDynamics(env), scorer, CEMConfig(horizon=6, population=5), np.random.default_rng(2))
    (finals,) = scorer.calls
    assert finals.frames.shape == (5, 32, 32, 3)
    for action in plan.actions:  # replay the chosen sequence in the real env
        env.step(action)
    chosen = int(np.argmax(scorer(finals)))
    np.testing.assert_array_equal(env.render(), finals.frames[chosen])
    env.set_state(start)


def test_oracle_cem_solves_an_easy_warm_start_where_random_actions_fail(env):
    from open_liv.planning import CEMConfig, OracleScorer, run_episode, warm_start

    solved, random_solved = [], []
    for seed in (0, 1, 2):
        assert warm_start(env, seed, 5) is not None
        start = env.get_state()
        result = run_episode(env, OracleScorer(), "cem", np.random.default_rng(seed),
                             cem=CEMConfig(horizon=8, population=40))
        solved.append(result.success)
        assert result.success == (result.first_success is not None)
        env.set_state(start)
        random_solved.append(run_episode(env, None, "random", np.random.default_rng(seed), steps=8).success)
    assert all(solved) and not any(random_solved)


def test_the_ceiling_counts_only_the_steps_an_episode_has_left(env):
    """A receding planner imagines past the episode's end: a candidate that succeeds there is no success
    the episode could have had. From 5 expert steps before success, the oracle's candidates succeed within
    their 12 imagined steps, but one executed step cannot reach it."""
    from open_liv.planning import MPPIConfig, OracleScorer, run_episode, warm_start
    from open_liv.planning.planners import MPPI
    from open_liv.planning.simulator import SimulatorDynamics

    assert warm_start(env, 0, 5) is not None
    start = env.get_state()
    imagined = MPPI(MPPIConfig(horizon=12, paths=32), 4).plan(SimulatorDynamics(env), OracleScorer(),
                                                              np.random.default_rng(0))
    assert imagined.earliest_success is not None and imagined.earliest_success >= 1
    env.set_state(start)
    one = run_episode(env, OracleScorer(), "mppi", np.random.default_rng(0), mppi=MPPIConfig(horizon=12, paths=32),
                      steps=1)
    assert not one.success and one.candidate_reached is False
    env.set_state(start)
    full = run_episode(env, OracleScorer(), "mppi", np.random.default_rng(0), mppi=MPPIConfig(horizon=12, paths=32),
                       steps=12)
    assert full.candidate_reached is True and (full.candidate_reached or not full.success)


def test_mppi_runs_receding_horizon_with_a_model_reward(env, tiny_rn):
    """A model scorer with MPPI: one plan per executed step, and a value per frame for the curve."""
    from open_liv.planning import ModelScorer, MPPIConfig, run_episode, warm_start
    from open_liv.reward import RewardModel

    warm_start(env, 0, 10)
    scorer = ModelScorer(RewardModel(tiny_rn, text="press the button"))
    result = run_episode(env, scorer, "mppi", np.random.default_rng(0), mppi=MPPIConfig(horizon=4, paths=6),
                         steps=3, stop_at_success=False, record_frames=True)
    assert len(result.plan_scores) == 3 and len(result.actions) == 3
    assert len(result.values) == 4 and result.frames.shape == (4, 32, 32, 3)
    np.testing.assert_allclose(result.values, scorer.values(result.frames), atol=1e-6)


def test_liv_plan_end_to_end_writes_and_resumes(tmp_path, capsys):
    from open_liv.cli import main

    out = tmp_path / "plan"
    flags = ["plan", "--task", "button-press", "--out", str(out), "--reward", "oracle", "--episodes", "2",
             "--population", "40", "--horizon", "8",
             "--steps-before-success", "5", "--videos", "1", "--size", "32"]
    assert main(flags) == 0
    printed = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 2 and f"{summary['successes']}/2 episodes solved" in printed
    episode = json.loads((out / "episodes" / "episode_000.json").read_text())
    second = json.loads((out / "episodes" / "episode_001.json").read_text())
    # the search's ceiling: a solved episode executed a candidate that reached success
    assert summary["candidate_success_rate"] == np.mean([e["candidate_reached"] for e in (episode, second)])
    assert all(e["candidate_reached"] for e in (episode, second) if e["success"])
    assert f"search ceiling: in {summary['candidate_success_rate']:.0%} of the episodes" in printed
    assert episode["placement_seed"] != second["placement_seed"]
    assert (out / "videos" / "episode_000.gif").stat().st_size > 1000
    assert (out / "videos" / "episode_000.mp4").stat().st_size > 1000
    assert (out / "values.png").stat().st_size > 1000
    before = {p: p.stat().st_mtime_ns for p in (out / "episodes").glob("*.json")}
    assert main(flags) == 0  # everything finished: nothing planned again
    assert {p: p.stat().st_mtime_ns for p in (out / "episodes").glob("*.json")} == before
    assert main([*flags[:-2], "--size", "32", "--iterations", "3"]) == 1
    assert "other settings (cem differ)" in capsys.readouterr().err


@pytest.mark.parametrize("extra, message", [
    (["--task", "drawer-jiggle"], "unknown MetaWorld task 'drawer-jiggle'"),
    (["--task", "button-press", "--text", "  "], "--text is empty"),
    (["--task", "button-press", "--reward", "oracle", "--text", "press it"], "--text and --goal-image go with"),
    (["--task", "button-press", "--planner", "random", "--iterations", "3"], "do not apply to --planner random"),
    (["--task", "button-press", "--planner", "mppi", "--cem-select", "last"], "--cem-select does not apply to "
     "--planner mppi"),
    (["--task", "button-press", "--mppi-shift-fill", "mean"], "--mppi-shift-fill does not apply to --planner cem"),
    (["--task", "button-press", "--cem-select", "last"], "--cem-select acts from the second CEM iteration on; give "
     "--iterations 2 or more"),
])
def test_liv_plan_refuses_bad_input(tmp_path, capsys, extra, message):
    from open_liv.cli import main

    assert main(["plan", "--out", str(tmp_path / "p"), *extra]) != 0
    assert message in capsys.readouterr().err


def test_a_goal_image_of_another_size_names_both_sizes(tmp_path, capsys):
    from PIL import Image

    from open_liv.cli import main

    goal = tmp_path / "goal.png"
    Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(goal)
    assert main(["plan", "--model", "tiny-rn", "--task", "button-press", "--out", str(tmp_path / "p"),
                 "--goal-image", str(goal), "--size", "32"]) != 0
    err = capsys.readouterr().err
    assert str(goal) in err and "64x48 px" in err and "32x32 px" in err
    assert main(["plan", "--model", "tiny-rn", "--task", "button-press", "--out", str(tmp_path / "p"),
                 "--goal-image", str(goal), "--text", "press the button"]) != 0
    assert "give one goal" in capsys.readouterr().err


def test_the_default_warm_start_is_the_planning_studys_k_per_task():
    from pathlib import Path

    from open_liv.planning import ORACLE_SUCCESS, WARM_STARTS, PlanSettings, oracle_reference

    results = Path(__file__).resolve().parents[1] / "benchmarks" / "study_planning" / "k"
    for path in sorted(results.glob("*.json")):  # the library's table is the study's committed result
        found = json.loads(path.read_text())
        assert WARM_STARTS[found["task"]] == found["k"]
        assert ORACLE_SUCCESS[found["task"]] == {t["k"]: t["oracle"] for t in found["tried"]}
    assert PlanSettings(task="drawer-close").steps_before_success == 20
    assert PlanSettings(task="drawer-open").steps_before_success == 10
    assert PlanSettings(task="window-open").steps_before_success == 10  # not measured: the old default
    assert PlanSettings(task="drawer-open", steps_before_success=5).steps_before_success == 5
    assert oracle_reference("drawer-open", 15) == (15, 0.0)
    assert oracle_reference("drawer-open", 20) == (15, 0.0)  # at least as hard as 15, where it solved nothing
    assert oracle_reference("drawer-open", 12) is None and oracle_reference("window-open", 30) is None


@requires_sim
def test_liv_plan_says_when_the_warm_start_is_out_of_the_oracles_reach(tmp_path, capsys):
    from open_liv.cli import main

    flags = ["plan", "--task", "drawer-open", "--planner", "random", "--episodes", "1", "--steps", "2",
             "--size", "32", "--videos", "0"]
    assert main([*flags, "--out", str(tmp_path / "a"), "--steps-before-success", "20"]) == 0
    out = capsys.readouterr().out
    assert "with random actions (no reward)" in out and "none reward" not in out and "search ceiling" not in out
    assert "the oracle (MetaWorld's shaped reward of the final state" in out
    assert "solved 0% of 20 drawer-open episodes already from 15" in out
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert summary["oracle_reference"] == {"steps_before_success": 15, "success_rate": 0.0, "episodes": 20}
    assert main([*flags, "--out", str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    assert "warm start: 10 expert steps before success (the planning study's k" in out and "note:" not in out
