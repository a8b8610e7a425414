"""RL from the LIV reward: the reward mix by hand, the vector wrappers against the one-env wrapper frame
by frame (gymnasium sync and async, SB3's Dummy and Subproc VecEnv), `liv rl train` / `liv rl eval`,
resume equal to an uninterrupted run, SIGTERM, and bad input."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from open_liv.cli import main

from .conftest import requires_sim

pytest.importorskip("gymnasium", reason="liv rl needs the [sim] extra")
from open_liv.rl.vector import RewardMix  # noqa: E402

pytestmark = requires_sim
TASK, SIZE = "drawer-close", 32


def test_the_reward_mix_by_hand():
    term, success, env = np.array([0.5, -0.25]), np.array([0.0, 1.0]), np.array([3.0, 4.0])
    assert RewardMix("model").combine(term, None, env).tolist() == [0.5, -0.25]
    assert RewardMix("model", model_weight=2.0).combine(term, None, env).tolist() == [1.0, -0.5]
    assert RewardMix("sparse").combine(None, success, env).tolist() == [-1.0, 0.0]
    assert RewardMix("model+sparse", model_weight=0.05).combine(term, success, env).tolist() == [-1 + 0.025, -0.0125]
    assert RewardMix("oracle-dense").combine(None, None, env).tolist() == [3.0, 4.0]
    from open_liv.jobs import SettingError

    with pytest.raises(SettingError, match="success_weight must be a finite number; got nan"):
        RewardMix("model+sparse", success_weight=float("nan")).validate()
    with pytest.raises(SettingError, match="reward must be one of model, oracle-dense"):
        RewardMix("dense").validate()


@pytest.fixture(scope="module")
def small_model(tmp_path_factory):
    """A random tiny-rn at 32 px input, saved as a model directory (values are meaningless: the wrappers'
    bookkeeping is what is tested)."""
    from open_liv import create_model

    torch.manual_seed(7)
    model = create_model("tiny-rn", image_size=SIZE, precision="fp32", backend="torch")
    folder = tmp_path_factory.mktemp("rl-model") / "m"
    model.save_pretrained(folder)
    return model, folder


def _actions(steps: int, n: int) -> np.ndarray:
    return np.random.default_rng(3).uniform(-1, 1, size=(steps, n, 4))


def _one_env_values(model, seeds_per_env: list[list[int]], actions: np.ndarray, episode: int) -> list[list[float]]:
    """Per sub-env, the value of every frame along `actions` with resets every `episode` steps, from the
    one-env LIVRewardWrapper (one frame per call): the reference."""
    from open_liv.envs import LIVRewardWrapper
    from open_liv.envs.metaworld import MetaWorldEnv

    out = []
    for i, seeds in enumerate(seeds_per_env):
        env = LIVRewardWrapper(MetaWorldEnv(TASK, size=SIZE), model, text="close the drawer")
        values = []
        for k, seed in enumerate(seeds):
            _, info = env.reset(seed=seed)
            values.append(info["liv_value"])
            for t in range(episode):
                if k * episode + t < len(actions):
                    values.append(env.step(actions[k * episode + t, i])[4]["liv_value"])
        env.close()
        out.append(values)
    return out


def _sub_env(index: int, seeds: list[int], episode: int):
    def make():
        import gymnasium as gym

        from open_liv.envs.metaworld import MetaWorldEnv
        from open_liv.rl.vector import FrameInfo

        class Resets(gym.Wrapper):  # the seed of each episode, as the reference resets to it
            k = 0

            def reset(self, *, seed=None, options=None):
                Resets.k += 1
                return self.env.reset(seed=seeds[Resets.k - 1])

        return FrameInfo(Resets(gym.wrappers.TimeLimit(MetaWorldEnv(TASK, size=SIZE), max_episode_steps=episode)))
    return make


def test_the_vector_wrappers_give_the_one_env_wrappers_values_frame_by_frame(small_model):
    """Two sub-envs, episodes of 4 steps, 10 vector steps (two autoresets each): SB3's DummyVecEnv and
    SubprocVecEnv and gymnasium's sync (NEXT_STEP and SAME_STEP) and async vector envs, each scored in
    one batched call per step, against the one-env wrapper; the potential reward is value(t+1) - value(t)
    within an episode, and the episode's last transition is scored from its last frame."""
    import gymnasium as gym
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from open_liv.reward import RewardModel
    from open_liv.rl.sb3 import LIVVecEnvReward
    from open_liv.rl.vector import LIVVectorReward

    model, _ = small_model
    scorer = RewardModel(model, text="close the drawer")
    episode, steps, n = 4, 10, 2
    seeds = [[100 + 10 * i + k for k in range(4)] for i in range(n)]
    actions = _actions(steps, n)
    reference = _one_env_values(model, seeds, actions, episode)
    # reference[i]: frames of episode k are entries k*(episode+1) .. k*(episode+1)+episode
    def expected(i, t):  # the value after vector step t (0-based) of sub-env i, and the reward of that step
        k, s = divmod(t, episode)
        base = k * (episode + 1)
        return reference[i][base + s + 1], reference[i][base + s + 1] - reference[i][base + s]

    for make_vec in (DummyVecEnv, SubprocVecEnv):  # (forkserver: a forked MuJoCo GL context hangs)
        venv = LIVVecEnvReward(make_vec([_sub_env(i, seeds[i], episode) for i in range(n)]), RewardMix("model"),
                               scorer)
        venv.reset()
        for t in range(steps):
            _, reward, dones, infos = venv.step(actions[t])
            for i in range(n):
                value, potential = expected(i, t)
                assert infos[i]["liv_value"] == pytest.approx(value, abs=1e-5), (make_vec, t, i)
                assert reward[i] == pytest.approx(potential, abs=1e-5), (make_vec, t, i)
                assert "frame" not in infos[i] and "env_reward" in infos[i]
            assert dones.tolist() == [(t + 1) % episode == 0] * n
        venv.close()

    for make_vec, mode in ((gym.vector.SyncVectorEnv, "NextStep"), (gym.vector.SyncVectorEnv, "SameStep"),
                           (gym.vector.AsyncVectorEnv, "NextStep")):
        context = {"context": "forkserver"} if make_vec is gym.vector.AsyncVectorEnv else {}
        vec = make_vec([_sub_env(i, seeds[i], episode) for i in range(n)], autoreset_mode=mode, **context)
        env = LIVVectorReward(vec, RewardMix("model"), scorer)
        env.reset()
        t = 0
        for step in range(steps + (steps // episode if mode == "NextStep" else 0)):
            restarting = mode == "NextStep" and (step + 1) % (episode + 1) == 0
            _, reward, *_, info = env.step(actions[min(t, steps - 1)])
            if restarting:  # NEXT_STEP: this step only resets; no transition, no reward
                assert reward.tolist() == [0.0] * n
                continue
            for i in range(n):
                value, potential = expected(i, t)
                assert reward[i] == pytest.approx(potential, abs=1e-5), (make_vec, mode, t, i)
                if mode == "NextStep":
                    assert info["liv_value"][i] == pytest.approx(value, abs=1e-5)
            t += 1
        env.close()


def test_the_value_curve_panel_keeps_a_long_label_inside_the_frame():
    """The films' label (an env return in the thousands) is drawn whole: its drawn width is the text's."""
    from PIL import Image, ImageDraw, ImageFont

    from open_liv.plots import with_curve

    shown = with_curve(np.zeros((2, 112, 112, 3), np.uint8), [0.0, 1264.4913], "env return")
    label = shown[1, 112 // 5 + 6:]  # below the curve's panel: the label only
    cols = np.flatnonzero(((label[..., 0] > 200) & (label[..., 2] < 80)).any(axis=0))
    font = ImageFont.load_default(size=10)
    width = ImageDraw.Draw(Image.new("RGB", (400, 40))).textlength("env return 1264", font=font)
    assert cols.max() < 111 and cols.max() - cols.min() >= 0.85 * width, (cols.min(), cols.max(), width)


def test_a_frame_reward_refuses_an_env_that_does_not_render_rgb_frames():
    import gymnasium as gym

    from open_liv.rl.vector import FrameInfo

    with pytest.raises(ValueError, match="render_mode='rgb_array'; this one has render_mode=None"):
        FrameInfo(gym.make("CartPole-v1"))


def _train_flags(out: Path, *extra: str) -> list[str]:
    return ["rl", "train", "--task", TASK, "--out", str(out), "--episode-steps", "10", "--envs", "2",
            "--learning-starts", "20", "--batch-size", "16", "--hidden", "16", "16", "--eval-every", "40",
            "--eval-episodes", "2", "--checkpoint-every", "20", "--no-progress", *extra]


def _model_flags(folder: Path) -> list[str]:
    return ["--reward", "model", "--model", str(folder), "--size", str(SIZE)]


def _actor(run: Path) -> dict:
    from open_liv import runs

    state = runs.read_checkpoint(runs.checkpoint_paths(run)[-1], "open_liv-rl", "an rl")
    return state


def test_rl_train_resumed_equals_uninterrupted_and_rl_eval_scores_it(small_model, tmp_path, capsys):
    """A run of 80 env steps, and the same run stopped at 40 and continued (--steps 80): the same policy,
    critic, entropy coefficient, replay buffer and training metrics, exactly (every random stream and the
    sub-envs' first values are in the checkpoint). Then `liv rl eval` of it."""
    _, folder = small_model
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    assert main(_train_flags(whole, *_model_flags(folder), "--steps", "80")) == 0
    assert main(_train_flags(parts, *_model_flags(folder), "--steps", "40")) == 0
    assert main(["rl", "train", "--resume", str(parts), "--steps", "80", "--no-progress"]) == 0
    a, b = _actor(whole), _actor(parts)
    assert a["step"] == b["step"] == 80
    for key, value in a["sac"]["policy"].items():
        assert torch.equal(value, b["sac"]["policy"][key]), key
    assert torch.equal(a["log_ent_coef"], b["log_ent_coef"])
    for key, value in a["buffer"].items():
        assert torch.equal(value, b["buffer"][key]), key

    def records(run):
        return [{k: v for k, v in json.loads(line).items() if k != "seconds"}
                for line in (run / "metrics.jsonl").read_text().splitlines()]

    def unscored(run):  # the stopped run's last evaluation, at 40, scored the model's reward: its end then
        return [{k: v for k, v in r.items() if k not in ("eval/reward_return", "eval/final_value")}
                for r in records(run)]

    assert unscored(whole) == unscored(parts) and records(whole)[-1] == records(parts)[-1]
    assert [r["step"] for r in records(whole) if "eval/success_rate" in r] == [40, 80]
    evals = [r for r in records(whole) if "eval/success_rate" in r]  # the model's reward: at the last one only
    assert "eval/reward_return" not in evals[0] and {"eval/reward_return", "eval/final_value"} <= set(evals[1])
    assert (whole / "curves.png").stat().st_size > 1000
    filmed = sorted(p.suffix for p in (whole / "videos").iterdir())
    assert filmed in (['.gif', '.mp4'], ['.gif', '.gif', '.mp4', '.mp4'])
    settings = json.loads((whole / "rl.json").read_text())
    assert settings["mix"] == {"kind": "model", "term": "potential", "model_weight": 1.0, "success_weight": 1.0}
    assert settings["config"]["text"] is None and settings["render_size"] == SIZE
    capsys.readouterr()
    assert main(["rl", "eval", "--run", str(whole), "--episodes", "2", "--no-videos"]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"{TASK} (model reward), step 80: success ") and "final value" in out
    summary = json.loads((whole / "eval.json").read_text())
    assert len(summary["episodes"]) == 2 and len(summary["episodes"][0]["values"]) == 11
    # the training run's own last evaluation was on the same placements with the same policy
    last = [r for r in records(whole) if "eval/success_rate" in r][-1]
    assert summary["metrics"]["eval/env_return"] == pytest.approx(last["eval/env_return"])


@pytest.mark.parametrize("envs, per_step, schedule", [("1", "0.5", (2, 1)), ("2", "0.5", (1, 1)), ("2", "1", (1, 2)),
                                                      ("1", "0.3", (10, 3))])
def test_rl_train_runs_the_updates_per_env_step_it_is_given(tmp_path, envs, per_step, schedule):
    """SB3 counts its updates (`_n_updates`): after --learning-starts, --updates-per-step per env step,
    summed over the sub-envs, whatever --envs is. Before the schedule, 0.5 with one sub-env ran 1."""
    run = tmp_path / "run"
    flags = _train_flags(run, "--reward", "oracle-dense", "--steps", "60", "--eval-episodes", "0",
                         "--updates-per-step", per_step)
    flags[flags.index("--envs") + 1] = envs
    assert main(flags) == 0
    assert _actor(run)["n_updates"] == round((60 - 20) * float(per_step))
    recorded = json.loads((run / "rl.json").read_text())["updates"]
    assert (recorded["train_freq"], recorded["gradient_steps"]) == schedule
    assert recorded["per_env_step"] == pytest.approx(float(per_step))


def test_a_ratio_a_round_cannot_hold_is_said_and_an_old_run_keeps_the_schedule_it_ran(tmp_path, caplog):
    from open_liv.rl.config import legacy_schedule, update_schedule

    assert update_schedule(0.1, 1, 7).per_env_step == pytest.approx(1 / 7)  # 7 steps a round: 1 of 7 is nearest
    run = tmp_path / "run"
    flags = _train_flags(run, "--reward", "oracle-dense", "--steps", "30", "--eval-episodes", "0",
                         "--updates-per-step", "0.5", "--episode-steps", "5")
    flags[flags.index("--envs") + 1] = "1"
    with caplog.at_level("WARNING", logger="open_liv"):
        assert main(flags) == 0
    assert "--updates-per-step 0.5 cannot be met with --envs 1 in rounds of 5 steps: 2 update(s) every 5 VecEnv " \
           "step(s) run 0.4 per env step" in caplog.text  # (a period of 2 steps would cross the round's end)
    assert _actor(run)["n_updates"] == 4  # after the steps 25 and 30
    record = json.loads((run / "rl.json").read_text())
    (run / "rl.json").write_text(json.dumps({k: v for k, v in record.items() if k != "updates"}))  # as written before
    caplog.clear()
    assert legacy_schedule(0.5, 1).per_env_step == 1
    with caplog.at_level("WARNING", logger="open_liv"):
        assert main(["rl", "train", "--resume", str(run), "--steps", "40", "--no-progress"]) == 0
    assert "has run 1 updates per env step, not the --updates-per-step 0.5 its settings say" in caplog.text
    assert _actor(run)["n_updates"] == 4 + 10  # then one after each of the steps 31 to 40
    assert json.loads((run / "rl.json").read_text())["updates"]["train_freq"] == 1


def test_a_run_that_ends_before_learning_starts_says_no_update_ran(tmp_path, caplog):
    with caplog.at_level("WARNING", logger="open_liv"):
        assert main(_train_flags(tmp_path / "r", "--reward", "sparse", "--steps", "20", "--eval-episodes", "0")) == 0
    assert f"{tmp_path / 'r'}: no update ran: the run's 20 env steps end before --learning-starts 20" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="open_liv"):
        assert main(["rl", "train", "--resume", str(tmp_path / "r"), "--steps", "40", "--no-progress"]) == 0
    assert "no update ran" not in caplog.text and _actor(tmp_path / "r")["n_updates"] == 20


def test_intermediate_evaluations_render_nothing_unless_every_one_is_scored(small_model, tmp_path, monkeypatch):
    from open_liv.rl import evaluate

    _, folder = small_model
    rendered = []
    real = evaluate.run_episode

    def watched(policy, env, seed, *, render):
        rendered.append(render)
        return real(policy, env, seed, render=render)

    monkeypatch.setattr(evaluate, "run_episode", watched)
    for scoring, renders in (("final", [False, False, True, True]), ("every", [True] * 4)):
        rendered.clear()
        run = tmp_path / scoring
        assert main(_train_flags(run, *_model_flags(folder), "--steps", "40", "--eval-every", "20",
                                 "--eval-reward", scoring)) == 0
        assert rendered == renders  # 2 episodes at step 20, 2 at the last (filmed, scored)
        evals = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if "eval/" in line]
        assert [("eval/reward_return" in r) for r in evals] == [scoring == "every", True]


def test_rl_train_oracle_and_sparse_need_no_model_and_refuse_one(tmp_path, capsys):
    assert main(_train_flags(tmp_path / "o", "--reward", "oracle-dense", "--steps", "40")) == 0
    record = [json.loads(line) for line in (tmp_path / "o" / "metrics.jsonl").read_text().splitlines()][-1]
    assert record["eval/reward_return"] == record["eval/env_return"]  # the oracle learns the env's reward
    assert main(_train_flags(tmp_path / "s", "--reward", "sparse", "--steps", "20", "--eval-episodes", "0")) == 0
    first = json.loads((tmp_path / "s" / "metrics.jsonl").read_text().splitlines()[0])
    assert -10 <= first["train/reward_return"] <= 0  # success - 1 per step, 10 steps
    capsys.readouterr()
    assert main(_train_flags(tmp_path / "x", "--reward", "oracle-dense", "--model", "tiny-rn")) == 1
    assert "the oracle-dense reward reads no model; leave out --model" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("flags, message", [
    (["--reward", "oracle-dense", "--steps", "0"], "--steps must be >= 1; got 0"),
    (["--reward", "oracle-dense", "--task", "fly"], "--task: unknown MetaWorld task 'fly'; known: drawer-open"),
    (["--model", "tiny-rn", "--text", "close it", "--goal-image", "g.png"], "give one goal: --text or --goal-image"),
    (["--model", "tiny-rn", "--text", " "], "--text is empty"),
    (["--reward", "model+sparse", "--model", "tiny-rn", "--success-weight", "nan"],
     "--success-weight must be a finite number; got nan"),
    ([], "give the model: --model DIR"),
    (["--reward", "oracle-dense", "--gamma", "1"], "--gamma must be a finite number in (0, 1); got 1.0"),
    (["--reward", "sparse", "--text", "close it"], "the sparse reward reads no model; leave out --text"),
    (["--reward", "oracle-dense", "--camera", "ceiling"], "--camera: unknown camera 'ceiling'; MetaWorld cameras: "),
    (["--reward", "sparse", "--success-weight", "0"], "--success-weight 0 leaves the sparse reward without its term"),
    (["--reward", "model+sparse", "--model", "tiny-rn", "--model-weight", "0"],
     "--model-weight 0 leaves the model+sparse reward without its term; give a nonzero weight or another --reward"),
])
def test_rl_train_bad_settings_are_one_line_errors_before_any_work(tmp_path, capsys, monkeypatch, flags, message):
    (tmp_path / "g.png").write_bytes(b"")
    monkeypatch.chdir(tmp_path)
    assert main(["rl", "train", "--task", TASK, "--out", str(tmp_path / "run")] + flags) == 1
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "run").exists()


def test_rl_eval_names_its_own_flags(tmp_path, capsys):
    (tmp_path / "notarun").mkdir()
    assert main(["rl", "eval", "--run", str(tmp_path / "notarun")]) == 1
    assert f"--run {tmp_path / 'notarun'} holds no `liv rl train` run (no rl.json)" in capsys.readouterr().err
    assert main(["rl", "eval", "--run", str(tmp_path / "notarun"), "--episodes", "0"]) == 1
    assert "--episodes must be >= 1; got 0" in capsys.readouterr().err
    assert list((tmp_path / "notarun").iterdir()) == []


def test_rl_train_refuses_another_commands_folder_and_a_run_twice(tmp_path, capsys, holder):
    from open_liv.jobs import claimed_folder

    with claimed_folder(tmp_path / "bc", "bc train", own_files=()):
        (tmp_path / "bc" / "policy.json").write_text("{}")
    assert main(_train_flags(tmp_path / "bc", "--reward", "oracle-dense", "--steps", "20")) == 1
    assert "was made by `liv bc train`; `liv rl train` writes only into a new folder" in capsys.readouterr().err
    assert main(_train_flags(tmp_path / "r", "--reward", "sparse", "--steps", "20", "--eval-episodes", "0")) == 0
    assert main(_train_flags(tmp_path / "r", "--reward", "sparse", "--steps", "20", "--eval-episodes", "0")) == 1
    assert "holds an RL run already; continue it with --resume" in capsys.readouterr().err
    assert main(["rl", "train", "--resume", str(tmp_path / "r"), "--reward", "oracle-dense"]) == 1
    assert "reward" in capsys.readouterr().err
    proc = holder(tmp_path / "r", "rl train")  # a run of it going on
    assert main(["rl", "train", "--resume", str(tmp_path / "r"), "--steps", "40"]) == 1
    assert f"--resume {tmp_path / 'r'} is being written by pid {proc.pid} (`liv rl train`" in capsys.readouterr().err


@pytest.mark.slow
def test_sigterm_checkpoints_prints_the_resume_command_and_the_run_continues(tmp_path):
    run = tmp_path / "run"
    argv = [sys.executable, "-m", "open_liv"] + _train_flags(run, "--reward", "oracle-dense", "--steps", "4000",
                                                             "--eval-episodes", "0", "--checkpoint-every", "100000")
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not ((run / "metrics.jsonl").exists()
                                          and (run / "metrics.jsonl").read_text().count("\n") >= 2):
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert "liv rl train: stopped by SIGTERM at step " in err and f"continue with: liv rl train --resume {run}" in err
    from open_liv import runs

    step = runs.checkpoint_step(runs.checkpoint_paths(run)[-1])
    assert step % 20 == 0 and 40 <= step < 4000
    assert main(["rl", "train", "--resume", str(run), "--steps", str(step + 20), "--no-progress"]) == 0
    assert runs.checkpoint_step(runs.checkpoint_paths(run)[-1]) == step + 20


@pytest.mark.slow
def test_a_sigkilled_run_resumes_from_its_last_checkpoint_with_its_metrics_cut_back(tmp_path):
    """SIGKILL mid-run (no handler runs): the resume starts from the last checkpoint, replay buffer
    included, and metrics.jsonl keeps no record past it, so every step is logged once."""
    from open_liv import runs

    run = tmp_path / "run"
    argv = [sys.executable, "-m", "open_liv"] + _train_flags(run, "--reward", "oracle-dense", "--steps", "4000",
                                                             "--eval-episodes", "0")
    proc = subprocess.Popen(argv, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not (len(runs.checkpoint_paths(run)) and (run / "metrics.jsonl").exists()
                                          and (run / "metrics.jsonl").read_text().count("\n") >= 5):
        time.sleep(0.1)
    proc.kill()
    proc.wait(timeout=60)
    step = runs.checkpoint_step(runs.checkpoint_paths(run)[-1])
    logged = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
    assert step < 4000 and max(logged) >= step
    buffer = runs.read_checkpoint(runs.checkpoint_paths(run)[-1], "open_liv-rl", "an rl")["buffer"]
    assert main(["rl", "train", "--resume", str(run), "--steps", str(max(logged) + 40), "--no-progress"]) == 0
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(20, max(logged) + 41, 20))  # one record per round, none twice, none missing
    after = runs.read_checkpoint(runs.checkpoint_paths(run)[-1], "open_liv-rl", "an rl")["buffer"]
    assert len(buffer["observations"]) == step // 2  # the filled part: 2 sub-envs per row
    for key, value in buffer.items():  # the transitions before the kill are still in the buffer, unchanged
        assert torch.equal(after[key][:len(value)], value), key
