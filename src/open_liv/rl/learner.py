"""`liv rl train`: Soft Actor-Critic (Stable-Baselines3) on a suite task's state vector, learning from a
reward of rendered frames (a LIV model's, or the env's own as the reference), in a run folder like
every learner's (`runs`: claim, resume, checkpoints, metrics.jsonl, Ctrl-C and SIGTERM).

The policy observes the state; only the reward sees pixels. So what a run tests is the reward, not
perception. A run is cut into rounds of one episode per sub-env (every sub-env's episodes have
`episode_steps` steps and end together); checkpoints, evaluations and a stop fall between rounds.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import random
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from .. import runs
from ..jobs import SettingError, SettingFileExists, atomic_write_json, literal, refuse_inputs
from .config import (
    FORMAT,
    RL_RESUMABLE,
    SETTINGS,
    WHAT,
    RLConfig,
    RLResult,
    UpdateSchedule,
    legacy_schedule,
    load_reward_model,
    read_settings,
)

log = logging.getLogger("open_liv")

__all__ = ["FORMAT", "RL_RESUMABLE", "SETTINGS", "WHAT", "RLConfig", "RLResult", "read_settings", "resume_rl",
           "train_rl"]


def resume_rl(run: str | Path, **changes) -> RLResult:
    """Continue the run in `run` from its last good checkpoint, replay buffer included; only RL_RESUMABLE
    settings may change (`--steps N`: to N env steps in all)."""
    run = Path(run)
    settings = read_settings(run)
    saved = RLConfig.from_dict(settings["config"])
    if saved.mix.uses_model:
        runs.check_run_model(saved.reward_model, run, "resume")
    found = runs.last_good_checkpoint(run, FORMAT, WHAT) if runs.checkpoint_paths(run) else None
    if found is not None:
        runs.check_own_checkpoint(run, found[0], found[1], settings.get("run_id"), setting="resume")
    config = runs.resume_settings(saved, changes, RL_RESUMABLE, run=run,
                                  done=None if found is None else int(found[1]["step"]))
    config = dataclasses.replace(config, out=run)
    try:
        config.validate()
    except SettingError as e:
        named = {s for entry in e.settings for s in ([entry] if isinstance(entry, str) else entry)}
        if named & set(changes):  # a setting given now: the plain refusal names its flag
            raise
        raise SettingError("{} " + literal(run) + ": its " + SETTINGS + " records settings that cannot run ("
                           + e.template + "); start a new run", "resume", *e.settings) from None
    return train_rl(config, resume=True)


def train_rl(config: RLConfig, *, resume: bool = False) -> RLResult:
    """Train a SAC policy on `config.task` from `config.reward` into `config.out` (`resume`: continue the
    run there; see `resume_rl`)."""
    config.validate()
    config = config.filled()
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    flag = "--resume" if resume else "--out"
    inputs = runs.input_paths((config.goal_image, config.reward_model) if config.mix.uses_model else ())
    refuse_inputs(config.out, inputs, "rl train", flag)  # (the claim's refusal, before the model is loaded)
    # the model and the goal image are read before the claim: one that does not load leaves nothing behind
    config = dataclasses.replace(config, reward_model=config.reward_model.resolved())
    reward_model, fingerprint = load_reward_model(config)

    def check_new(run: Path) -> None:
        if (run / SETTINGS).exists():
            raise SettingFileExists("{} " + literal(run) + " holds an RL run already; continue it with {} or pick "
                                    "another {}", "out", "resume", "out")

    with runs.claimed_run(config.out, "rl train", own_files=(SETTINGS,), inputs=inputs,
                          check_new=None if resume else check_new, flag=flag):
        return _train(config, resume, reward_model, fingerprint)


# --- the pieces ---------------------------------------------------------------------------------------

def render_size(config: RLConfig, reward_model) -> int:
    """--size, or the model's input size (frames of another size are resized by the model's preprocessing)."""
    if config.size is not None:
        if reward_model is not None and reward_model.model.image_size != config.size:
            log.warning(
                "frames rendered at %d px are resized to the model's %d px input by its preprocessing; give --size "
                "%d to render at the model's size", config.size, reward_model.model.image_size,
                reward_model.model.image_size)
        return config.size
    return reward_model.model.image_size if reward_model is not None else 112


class SeededResets(gym.Wrapper):
    """Each reset of sub-env `index` of `stride` goes to the next training placement of the run's seed
    (`placements.rl_train_seed`): episode k of sub-env i is the run's episode k * stride + i. A seed the
    caller passes is not used: the table decides, so a resumed run resets where it left off."""

    def __init__(self, env: gym.Env, seed: int, index: int, stride: int, episode: int = 0):
        super().__init__(env)
        self.run_seed, self.index, self.stride, self.episode = seed, index, stride, episode

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        from ..envs.placements import rl_train_seed

        placement = rl_train_seed(self.run_seed, self.episode * self.stride + self.index)
        self.episode += 1
        return self.env.reset(seed=placement, options=options)


def make_env(task: str, *, size: int, camera: str | None, hide_goal_marker: bool, episode_steps: int, frames: bool,
             seed: int = 0, index: int = 0, stride: int = 1, episode: int = 0, suite: str = "metaworld"):
    """One training sub-env: the suite's task at the run's placements, cut at `episode_steps`, rendering into
    `info["frame"]` when `frames`."""
    from gymnasium.wrappers import TimeLimit

    from ..envs.suite import get_suite
    from .vector import FrameInfo

    options = {"hide_goal_marker": True} if hide_goal_marker else {}
    env = TimeLimit(get_suite(suite).env(task, size=size, camera=camera, **options), max_episode_steps=episode_steps)
    env = SeededResets(env, seed, index, stride, episode)
    return FrameInfo(env) if frames else env


def _env_factory(config: RLConfig, size: int, index: int, episode: int):
    def make():
        return make_env(config.task or "", size=size, camera=config.camera_name(),
                        hide_goal_marker=config.hide_goal_marker, episode_steps=config.episode_steps,
                        frames=config.mix.uses_model, seed=config.seed, index=index, stride=config.envs,
                        episode=episode, suite=config.suite)
    return make


def make_vec_env(config: RLConfig, reward_model, size: int, episode: int = 0):
    """The run's SB3 VecEnv: `config.envs` sub-envs, each at its next episode `episode`, rewarded by the mix."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from .sb3 import LIVVecEnvReward

    factories = [_env_factory(config, size, i, episode) for i in range(config.envs)]
    venv = DummyVecEnv(factories) if config.vec_env == "dummy" else SubprocVecEnv(factories)
    return LIVVecEnvReward(venv, config.mix, reward_model)


def make_sac(config: RLConfig, venv, schedule: UpdateSchedule | None = None):
    """SB3's SAC for the run, updating on `schedule` (default: the config's `update_schedule`)."""
    from stable_baselines3 import SAC

    schedule = schedule or config.update_schedule()
    return SAC("MlpPolicy", venv, learning_rate=config.lr, buffer_size=config.buffer_size or config.steps,
               learning_starts=config.learning_starts, batch_size=config.batch_size, gamma=config.gamma,
               train_freq=schedule.train_freq, gradient_steps=schedule.gradient_steps,
               policy_kwargs={"net_arch": list(config.hidden)}, seed=config.seed, device="cpu", verbose=0)


def run_schedule(config: RLConfig, recorded: dict | None, resume: bool) -> UpdateSchedule:
    """The update schedule a run trains on, said where it is not what --updates-per-step asks: a new run's
    (`update_schedule`: the nearest a round's steps allow), or a resumed run's as its rl.json records
    it; a run recorded before schedules were kept continues on the one it ran (`legacy_schedule`), so
    its resume stays equal to an uninterrupted run."""
    asked = config.updates_per_step
    if recorded is not None:
        schedule = UpdateSchedule(int(recorded["train_freq"]), int(recorded["gradient_steps"]), config.envs)
    elif resume:
        schedule = legacy_schedule(asked, config.envs)
        if abs(schedule.per_env_step - asked) > 1e-9:
            log.warning("%s: this run, started before update schedules were recorded, has run %g updates per env "
                        "step, not the --updates-per-step %g its settings say; it continues so (start a new run "
                        "for %g)", config.out, schedule.per_env_step, asked, asked)
        return schedule
    else:
        schedule = config.update_schedule()
    if abs(schedule.per_env_step - asked) > 1e-9:
        log.warning("--updates-per-step %g cannot be met with --envs %d in rounds of %d steps: %d update(s) every %d "
                    "VecEnv step(s) run %g per env step", asked, config.envs, config.episode_steps,
                    schedule.gradient_steps, schedule.train_freq, schedule.per_env_step)
    return schedule


# --- checkpoints: SAC, its replay buffer and every random stream, tensors and JSON only -----------------

_BUFFER = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def _rng_state(sac) -> str:
    numpy_state = np.random.get_state(legacy=False)
    numpy_state["state"]["key"] = numpy_state["state"]["key"].tolist()
    return json.dumps({"python": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
                       "numpy": numpy_state, "action_space": sac.action_space.np_random.bit_generator.state})


def _set_rng_state(sac, text: str) -> None:
    state = json.loads(text)
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    numpy_state = state["numpy"]
    numpy_state["state"]["key"] = np.array(numpy_state["state"]["key"], dtype=np.uint32)
    np.random.set_state(numpy_state)
    sac.action_space.np_random.bit_generator.state = state["action_space"]


def checkpoint_state(sac, venv, round_: int, evaluated: bool, run_id: str) -> dict:
    buffer = sac.replay_buffer
    filled = buffer.buffer_size if buffer.full else buffer.pos
    return {"format": FORMAT, "run_id": run_id, "step": int(sac.num_timesteps), "round": round_, "evaluated": evaluated,
            "sac": sac.get_parameters(), "log_ent_coef": sac.log_ent_coef.detach().clone(),
            "n_updates": int(sac._n_updates), "episode_num": int(sac._episode_num),
            "buffer": {name: torch.from_numpy(np.ascontiguousarray(getattr(buffer, name)[:filled]))
                       for name in _BUFFER},
            "buffer_pos": int(buffer.pos), "buffer_full": bool(buffer.full),
            "torch_rng": torch.get_rng_state(), "rng": _rng_state(sac),
            "reward_last": torch.from_numpy(venv.rewards.last.copy())}


def restore(sac, venv, state: dict) -> None:
    """Put a checkpoint's SAC, replay buffer and random streams back, and reset the sub-envs to the
    episode the run was at (the values of their first frames as they were)."""
    sac.set_parameters(state["sac"], exact_match=True)
    with torch.no_grad():
        sac.log_ent_coef.copy_(state["log_ent_coef"])
    sac._n_updates, sac._episode_num = state["n_updates"], state["episode_num"]
    sac.num_timesteps = state["step"]
    buffer = sac.replay_buffer
    saved = {name: state["buffer"][name].numpy() for name in _BUFFER}
    pos, full, count = state["buffer_pos"], state["buffer_full"], len(saved["observations"])  # the filled part
    if count != buffer.buffer_size:
        # --steps extended a run whose buffer keeps every transition (the default, sized by --steps): the
        # transitions go in oldest first into the larger buffer, where an uninterrupted run has them
        if full:
            saved = {name: np.roll(values, -pos, axis=0) for name, values in saved.items()}
        if count > buffer.buffer_size:
            raise SettingError("{} " + f"{buffer.buffer_size} cannot hold the {count} transitions of the run's "
                               "replay buffer", "buffer_size")
        pos, full = count, count == buffer.buffer_size
    for name, values in saved.items():
        getattr(buffer, name)[:len(values)] = values
    buffer.pos, buffer.full = pos % buffer.buffer_size, full
    sac._last_obs = venv.reset()
    sac._last_episode_starts = np.ones(venv.num_envs, dtype=bool)
    venv.rewards.last[:] = state["reward_last"].numpy()
    torch.set_rng_state(state["torch_rng"])
    _set_rng_state(sac, state["rng"])


# --- the loop -----------------------------------------------------------------------------------------

def _round_stats(venv_infos: list[list[dict]], rewards: list[np.ndarray], uses_model: bool) -> dict:
    """Per-episode means over one round (every sub-env ran one episode)."""
    env_return = np.sum([[info["env_reward"] for info in step] for step in venv_infos], axis=0)
    reward_return = np.sum(rewards, axis=0)
    success = np.any([[info.get("success", 0.0) > 0 for info in step] for step in venv_infos], axis=0)
    stats = {"train/env_return": float(env_return.mean()), "train/reward_return": float(reward_return.mean()),
             "train/success": float(success.mean())}
    if uses_model:
        stats["train/final_value"] = float(np.mean([info["liv_value"] for info in venv_infos[-1]]))
    return stats


def _train(config: RLConfig, resume: bool, reward_model, fingerprint: dict | None) -> RLResult:
    from stable_baselines3.common.callbacks import BaseCallback

    from .evaluate import evaluate_policy, make_eval_env, write_curves

    run = Path(config.out)
    size = render_size(config, reward_model)
    found = runs.last_good_checkpoint(run, FORMAT, WHAT) if resume and runs.checkpoint_paths(run) else None
    run_id, recorded = None, None
    if resume and (run / SETTINGS).is_file():
        settings = read_settings(run)
        before, run_id, recorded = settings.get("model"), settings.get("run_id"), settings.get("updates")
        if before is not None and fingerprint is not None and before.get("weights") != fingerprint.get("weights"):
            raise SettingError("{} " + literal(run) + ": the reward model's weights differ from the ones this run "
                               "was trained with; start a new run", "resume")
        if found is not None:  # (read again under the lock: the folder may have changed since resume_rl)
            runs.check_own_checkpoint(run, found[0], found[1], run_id, setting="resume")
    run_id = run_id or runs.new_run_id()  # a run from before the identity gets one from now on
    round_ = int(found[1]["round"]) if found else 0
    venv = make_vec_env(config, reward_model, size, episode=round_)
    schedule = run_schedule(config, recorded, resume)
    sac = make_sac(config, venv, schedule)
    evaluated = True
    if found is not None:
        restore(sac, venv, found[1])
        evaluated = bool(found[1]["evaluated"])
        runs.drop_checkpoints_after(run, found[0])
    import stable_baselines3

    atomic_write_json(run / SETTINGS, {"config": config.to_dict(), "model": fingerprint, "render_size": size,
                                       "mix": dataclasses.asdict(config.mix), "run_id": run_id,
                                       "updates": schedule.to_dict(),
                                       "stable_baselines3": stable_baselines3.__version__})
    if resume:
        runs.truncate_metrics(run / runs.METRICS, int(sac.num_timesteps))
    elif (run / runs.METRICS).exists():
        (run / runs.METRICS).unlink()
    eval_env = make_eval_env(config, size) if config.eval_episodes else None  # one for the run's evaluations
    def evaluate(sac, config: RLConfig, reward_model, size: int, *, final: bool) -> dict:
        scoring = reward_model if final or config.eval_reward == "every" else None  # (renders and encodes)
        return evaluate_policy(sac, config, scoring, size, final=final, env=eval_env)

    bar = runs.progress_bar(config.rounds * config.round_steps, int(sac.num_timesteps), f"rl train {config.task}",
                            enabled=config.progress, unit="env step")

    class Collect(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.infos: list[list[dict]] = []
            self.rewards: list[np.ndarray] = []

        def _on_step(self) -> bool:
            self.infos.append([dict(info) for info in self.locals["infos"]])
            self.rewards.append(np.asarray(self.locals["rewards"], dtype=np.float64))
            bar.update(config.envs)
            return True

    last_eval = None
    start = time.perf_counter()

    def eval_due(step_before: int, step_after: int) -> bool:
        return step_after // config.eval_every > step_before // config.eval_every or round_ == config.rounds

    with runs.MetricsLog(run) as metrics, runs.Stop() as stop:
        if not evaluated and config.eval_episodes:  # the evaluation a stop put off
            last_eval = evaluate(sac, config, reward_model, size, final=round_ == config.rounds)
            metrics.log(int(sac.num_timesteps), last_eval["metrics"])
        while round_ < config.rounds and not stop.requested:
            before = int(sac.num_timesteps)
            collect = Collect()
            sac.learn(config.round_steps, reset_num_timesteps=False, callback=collect, log_interval=None)
            round_ += 1
            step = int(sac.num_timesteps)
            stats = _round_stats(collect.infos, collect.rewards, config.mix.uses_model)
            metrics.log(step, {**stats, "seconds": round(time.perf_counter() - start, 2)})
            bar.set_postfix(success=f"{stats['train/success']:.0%}")
            evaluated = not (config.eval_episodes and eval_due(before, step))
            if not evaluated and not stop.requested:
                last_eval = evaluate(sac, config, reward_model, size, final=round_ == config.rounds)
                metrics.log(step, last_eval["metrics"])
                evaluated = True
            done = round_ == config.rounds
            if (step // config.checkpoint_every > before // config.checkpoint_every or done or stop.requested):
                runs.save_checkpoint(run, step, checkpoint_state(sac, venv, round_, evaluated, run_id),
                                     resume=f"liv rl train --resume {run}", keep=config.keep_checkpoints)
        if stop.requested:
            bar.write(f"stopped by {stop.requested}: checkpoint of step {sac.num_timesteps} written to "
                      f"{run / runs.CHECKPOINTS}")
    bar.close()
    if not stop.requested and int(sac._n_updates) == 0:
        log.warning("%s: no update ran: the run's %d env steps end before --learning-starts %d has passed, so its "
                    "policy is SAC's initial one (resume with a larger --steps to train it)", run,
                    int(sac.num_timesteps), config.learning_starts)
    venv.close()
    if eval_env is not None:
        eval_env.close()
    write_curves(run)
    return RLResult(run, int(sac.num_timesteps), time.perf_counter() - start, stop.requested, last_eval)
