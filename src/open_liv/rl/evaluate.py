"""An RL run's evaluation: deterministic episodes on held-out placements (the table's rl/eval range, the
same for every run), scored in the run's reward and the env's, the last one filmed with the instruction
and the value curve drawn on; and the run's learning curves."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import runs
from ..envs.placements import rl_eval_seeds


def make_eval_env(config, size: int):
    from gymnasium.wrappers import TimeLimit

    from ..envs.suite import get_suite

    options = {"hide_goal_marker": True} if config.hide_goal_marker else {}
    env = get_suite(config.suite).env(config.task, size=size, camera=config.camera_name(), **options)
    return TimeLimit(env, max_episode_steps=config.episode_steps)


def run_episode(policy, env, seed: int, *, render: bool) -> dict:
    """One deterministic episode from placement `seed`: the env's rewards, success flags and (`render`) frames."""
    obs, _ = env.reset(seed=seed)
    frames = [env.render()] if render else []
    env_rewards, success = [], []
    while True:
        action, _ = policy.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, info = env.step(action)
        env_rewards.append(float(reward))
        success.append(float(info["success"]))
        if render:
            frames.append(env.render())
        if terminated or truncated:
            break
    return {"seed": seed, "env_rewards": np.array(env_rewards), "success": np.array(success),
            "frames": np.stack(frames) if render else None}


def score_episode(episode: dict, mix, reward_model) -> dict:
    """An episode's summary: success (at any step), returns in the env's and the run's reward, values. A
    reward of the model's scored without it (`reward_model` None: an evaluation that neither renders nor
    encodes) has no reward return."""
    values = None
    term = None
    if reward_model is not None:
        values = reward_model.values(episode["frames"]).astype(np.float64)
        term = np.diff(values) if mix.term == "potential" else values[1:]
    unscored = mix.uses_model and reward_model is None
    reward = None if unscored else mix.combine(term, episode["success"], episode["env_rewards"])
    success_steps = np.flatnonzero(episode["success"] > 0)
    out = {"seed": episode["seed"], "success": bool(len(success_steps)),
           "first_success": int(success_steps[0]) if len(success_steps) else None,
           "env_return": float(episode["env_rewards"].sum()),
           "reward_return": None if reward is None else float(reward.sum()),
           "steps": int(len(episode["env_rewards"]))}
    if values is not None:
        out |= {"values": [round(float(v), 6) for v in values], "final_value": float(values[-1]),
                "max_value": float(values.max())}
    return out


def evaluate_policy(policy, config, reward_model, size: int, *, final: bool = False, episodes: int | None = None,
                    placement_set: int = 0, videos: Path | None = None, step: int | None = None, env=None) -> dict:
    """Evaluate `policy` on `episodes` (default config.eval_episodes) held-out placements; `final` (or
    `videos`) films the first success and the first failure into RUN/videos (or `videos`). Without
    `reward_model` a model's reward is not scored (success and the env's return only: no frame is
    rendered unless filmed, none encoded). `env`: an eval
    env to reuse (make_eval_env's; every episode resets it to its own placement), else one is made and
    closed. Returns {"metrics": {eval/...}, "episodes": [...], "videos": [...]}."""
    own_env = env is None
    env = make_eval_env(config, size) if own_env else env
    film = final or videos is not None
    render = reward_model is not None or film
    scored, kept = [], {}
    try:
        for seed in rl_eval_seeds(config.eval_episodes if episodes is None else episodes, placement_set):
            episode = run_episode(policy, env, seed, render=render)
            summary = score_episode(episode, config.mix, reward_model)
            scored.append(summary)
            if film and summary["success"] not in kept:
                kept[summary["success"]] = (episode, summary)
    finally:
        if own_env:
            env.close()
    metrics = {"eval/success_rate": float(np.mean([e["success"] for e in scored])),
               "eval/env_return": float(np.mean([e["env_return"] for e in scored])),
               "eval/episodes": len(scored)}
    if all(e["reward_return"] is not None for e in scored):
        metrics["eval/reward_return"] = float(np.mean([e["reward_return"] for e in scored]))
    if reward_model is not None:
        metrics["eval/final_value"] = float(np.mean([e["final_value"] for e in scored]))
    filmed = []
    if film:
        folder = videos if videos is not None else Path(config.out) / "videos"
        step = step if step is not None else int(getattr(policy, "num_timesteps", 0))
        for _, (episode, summary) in sorted(kept.items(), reverse=True):
            filmed.append(str(film_episode(episode, summary, config, folder, step)))
    return {"metrics": metrics, "episodes": scored, "videos": filmed}


def film_episode(episode: dict, summary: dict, config, folder: Path, step: int) -> Path:
    """MP4 and GIF of an episode with the instruction and the value (or, without a model, the env's
    cumulative reward) drawn on, named by step, placement and outcome."""
    from ..data.video import write_video
    from ..plots import captioned, with_curve, write_gif

    if "values" in summary:
        curve, label = np.asarray(summary["values"]), "value"
    else:
        curve, label = np.concatenate([[0.0], np.cumsum(episode["env_rewards"])]), "env return"
    flags = ["success" if t > 0 and episode["success"][t - 1] > 0 else "" for t in range(len(episode["frames"]))]
    from ..envs.suite import suite_task

    caption = config.goal_text() or f"image goal ({suite_task(config.task, config.suite).instruction})"
    shown = with_curve(captioned(episode["frames"], caption, flags=flags), curve, label)
    folder.mkdir(parents=True, exist_ok=True)
    stem = f"step{step:08d}_seed{summary['seed']}_{'success' if summary['success'] else 'failure'}"
    write_video(folder / f"{stem}.mp4", shown, fps=20)
    write_gif(shown[::4], folder / f"{stem}.gif", fps=10)
    return folder / f"{stem}.mp4"


def write_curves(run: str | Path) -> Path | None:
    """RUN/curves.png: evaluation success and training success against env steps, and the returns."""
    from ..plots import rl_curves

    records = runs.read_metrics(Path(run) / runs.METRICS)
    if not records:
        return None
    return rl_curves(records, Path(run) / "curves.png", title=str(Path(run).name))


def load_policy(run: str | Path, checkpoint: str | Path | None = None):
    """The SAC policy of a run (its last good checkpoint unless given), the run's config and the step."""
    from stable_baselines3.sac.policies import SACPolicy

    from .config import FORMAT, WHAT, RLConfig, read_settings

    run, given = Path(run), checkpoint is not None
    settings = read_settings(run, "run")
    config = RLConfig.from_dict(settings["config"])
    if checkpoint is not None:
        runs.check_own_checkpoint(run, checkpoint, {}, None, setting="run", checkpoint_setting="checkpoint")
        state = runs.read_checkpoint(checkpoint, FORMAT, WHAT)
    else:
        found = runs.last_good_checkpoint(run, FORMAT, WHAT) if runs.checkpoint_paths(run) else None
        if found is None:
            raise FileNotFoundError(f"{run}/checkpoints: no checkpoint; train first (liv rl train)")
        checkpoint, state = found
    runs.check_own_checkpoint(run, checkpoint, state, settings.get("run_id"), setting="run",
                              checkpoint_setting="checkpoint" if given else None)
    env = make_eval_env(config, int(settings["render_size"]))
    try:
        policy = SACPolicy(env.observation_space, env.action_space, lambda _: config.lr,
                           net_arch=list(config.hidden))
    finally:
        env.close()
    policy.load_state_dict(state["sac"]["policy"])
    policy.set_training_mode(False)
    return policy, config, settings, int(state["step"])


def evaluate_run(run: str | Path, *, episodes: int = 20, placement_set: int = 0, checkpoint: str | Path | None = None,
                 videos: bool = True) -> dict:
    """`liv rl eval`: a run's policy on `episodes` held-out placements of set `placement_set`, scored in
    the run's reward and the env's; writes RUN/eval.json (and videos/ of the first success and failure)."""
    from ..jobs import atomic_write_json, lock_folder
    from .config import RLConfig, check_eval_placements, load_reward_model, read_settings

    run = Path(run)
    check_eval_placements(episodes, placement_set)
    read_settings(run, "run")  # a folder that holds no run is named by its flag
    policy, config, settings, step = load_policy(run, checkpoint)
    config = RLConfig.from_dict({**config.to_dict(), "out": str(run)})
    if config.mix.uses_model:
        runs.check_run_model(config.reward_model, run, "run")
    reward_model, fingerprint = load_reward_model(config)
    if fingerprint is not None and settings.get("model") and fingerprint["weights"] != settings["model"].get("weights"):
        raise ValueError(f"{run}: the reward model {config.reward_model.name()} has other weights than the run was "
                         "trained with (moved or retrained?); its rewards would not be the run's")
    with lock_folder(run, "rl eval", "--run"):  # a training or another evaluation of the run is refused meanwhile
        result = evaluate_policy(policy, config, reward_model, int(settings["render_size"]), episodes=episodes,
                                 placement_set=placement_set, videos=run / "videos" if videos else None, step=step)
        summary = {"run": str(run), "task": config.task, "reward": config.reward, "step": step,
                   "placement_set": placement_set, **result}
        atomic_write_json(run / "eval.json", summary)
    return summary
