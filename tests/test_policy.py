"""LCBC on frozen embeddings (open_liv.policy, liv bc): training, the embedding cache, the policy input,
rollouts in real MetaWorld."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from .conftest import requires_sim

pytestmark = requires_sim


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """2 expert episodes + 1 short random failure of button-press at 32 px."""
    from open_liv.envs.demos import DemoConfig, generate

    out = tmp_path_factory.mktemp("bc") / "demos"
    generate(DemoConfig(out=out, tasks=["button-press"], episodes=2, failures=1, failure_kind="random", size=32,
                        failure_steps=20, workers=1), progress=False)
    return out


def config(tmp_path, demos, **kw):
    from open_liv.policy import BCConfig

    return BCConfig(**{"data": demos, "out": tmp_path / "run", "encoder": {"model": "tiny-rn", "precision": "fp32"},
                       "steps": 40, "checkpoint_every": 20, "log_every": 10, "progress": False,
                       "hidden": [32, 32], **kw})


def test_bc_loss_falls_and_failures_are_skipped(tmp_path, demos):
    from open_liv.policy import train_bc

    result = train_bc(config(tmp_path, demos, steps=200, batch_size=64, checkpoint_every=200, hidden=[64, 64]))
    assert result["skipped"] == {"not expert": 1}
    losses = [json.loads(line)["loss"] for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert len(losses) == 20 and losses[-1] < 0.3 * losses[0]


def test_resumed_training_equals_uninterrupted(tmp_path, demos):
    from open_liv.policy import load_policy, resume_bc, train_bc

    straight = train_bc(config(tmp_path / "a", demos, steps=20, checkpoint_every=10))["run"]
    train_bc(config(tmp_path / "b", demos, steps=10, checkpoint_every=10))
    resume_bc(tmp_path / "b" / "run", steps=20, progress=False)
    a, _, step_a = load_policy(straight)
    b, _, step_b = load_policy(tmp_path / "b" / "run")
    assert step_a == step_b == 20
    for (name, x), y in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(x, y), name
    with pytest.raises(FileExistsError, match="holds a policy run already; continue it with resume") as info:
        train_bc(config(tmp_path / "a", demos))
    assert "continue it with --resume or pick another --out" in info.value.with_flags()  # as the CLI says it


def test_resume_refuses_a_changed_encoder_for_text_codes_too(tmp_path, demos):
    import open_liv
    from open_liv.policy import resume_bc, train_bc

    encoder = tmp_path / "encoder"
    open_liv.create_model("tiny-rn", precision="fp32").save_pretrained(encoder)
    train_bc(config(tmp_path, demos, steps=10, checkpoint_every=10, no_image=True, task_encoding="text",
                    encoder={"model": str(encoder), "precision": "fp32"}))
    torch.manual_seed(1)  # other weights in the same place: the instruction codes the policy saw change
    open_liv.create_model("tiny-rn", precision="fp32").save_pretrained(encoder)
    with pytest.raises(ValueError, match="the frozen embeddings differ"):
        resume_bc(tmp_path / "run", steps=20, progress=False)


def test_cached_embeddings_equal_fresh_ones_and_a_changed_model_is_a_new_entry(tmp_path, demos, tiny_rn):
    from open_liv.data import open_dataset
    from open_liv.policy import dataset_embeddings
    from open_liv.reward import encode_frames

    dataset = open_dataset(demos)
    cache = tmp_path / "cache"
    first, key = dataset_embeddings(tiny_rn, dataset, cache=cache, progress=False)
    (entry,) = cache.glob("*.npy")
    mtime = entry.stat().st_mtime_ns
    again, _ = dataset_embeddings(tiny_rn, dataset, cache=cache, progress=False)
    assert entry.stat().st_mtime_ns == mtime  # read, not rewritten
    fresh = torch.cat([encode_frames(tiny_rn, dataset.read_frames(ep.index, range(ep.length)))
                       for ep in dataset.episodes]).numpy()
    np.testing.assert_array_equal(again, first)
    np.testing.assert_allclose(first, fresh, atol=1e-5)
    changed = open_liv_copy(tiny_rn)
    with torch.no_grad():
        next(changed.clip.visual.parameters()).add_(0.01)
    other, other_key = dataset_embeddings(changed, dataset, cache=cache, progress=False)
    assert other_key["weights"] != key["weights"] and len(list(cache.glob("*.npy"))) == 2
    assert not np.allclose(other, first)


def open_liv_copy(model):
    import copy

    return copy.deepcopy(model)


def test_the_policy_input_holds_no_object_state():
    """Moving the objects (state[4:]) leaves the input unchanged; moving the hand changes it."""
    from open_liv.policy import policy_inputs
    from open_liv.policy.cloning import InputLayout

    rng = np.random.default_rng(0)
    state = rng.normal(size=(3, 18))
    objects_moved = state.copy()
    objects_moved[:, 4:] = rng.normal(size=(3, 14))
    image, task = rng.normal(size=(3, 8)), np.eye(2)[[0, 1, 0]]
    for proprio, dim in (("hand", 14), ("none", 10)):
        layout = InputLayout(8, "onehot", ["a", "b"], 2, proprio)
        x = policy_inputs(layout, image, task, state)
        assert x.shape == (3, dim) == (3, layout.dim)
        np.testing.assert_array_equal(policy_inputs(layout, image, task, objects_moved), x)
    hand_moved = state.copy()
    hand_moved[:, 0] += 0.1
    assert not np.array_equal(policy_inputs(layout := InputLayout(8, "onehot", ["a", "b"], 2, "hand"), image, task,
                                            hand_moved), policy_inputs(layout, image, task, state))
    blind = InputLayout(0, "onehot", ["a", "b"], 2, "hand")
    assert policy_inputs(blind, None, task, state).shape == (3, 6)


def test_the_rollout_actor_ignores_object_and_goal_state():
    """What the policy acts on in MetaWorld: its 39-dim observation past the hand (objects, the previous
    frame's half, the goal) must not change the action."""
    from open_liv.policy import BCPolicy
    from open_liv.policy.cloning import InputLayout
    from open_liv.policy.rollouts import PolicyActor

    rng = np.random.default_rng(0)
    layout = InputLayout(0, "onehot", ["a", "b"], 2, "hand")
    actor = PolicyActor(BCPolicy(layout.dim, 4, [16], False).eval(), layout, None)
    obs = rng.normal(size=(3, 39)).astype(np.float32)
    moved = obs.copy()
    moved[:, 4:] = rng.normal(size=(3, 35))
    np.testing.assert_array_equal(actor(None, obs, "a"), actor(None, moved, "a"))
    moved[:, 0] += 0.5
    assert not np.array_equal(actor(None, obs, "a"), actor(None, moved, "a"))


def test_replaying_the_experts_actions_from_its_placement_scores_as_the_expert():
    """A check of the rollout harness: same placement + the expert's actions = the expert's success, at
    the same step; doing nothing from there fails."""
    import warnings

    from open_liv.envs.metaworld import MetaWorldEnv, expert_policy
    from open_liv.policy.rollouts import placement_seeds, rollout_task

    warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
    env = MetaWorldEnv("button-press", size=32)
    try:
        seed = placement_seeds("button-press", 1)[0]
        obs, _ = env.reset(seed=seed)
        expert, actions, first = expert_policy("button-press"), [], None
        for t in range(150):
            actions.append(expert.get_action(obs))
            obs, _, _, _, info = env.step(actions[-1])
            if info["success"]:
                first = t
                break
        assert first is not None
        replay = iter(actions)
        result = rollout_task([env], [seed], lambda frames, obs: [next(replay)], max_steps=150, record=1)
        assert result.success == [True] and result.first_success == [first]
        assert len(result.frames[0]) == first + 2  # every frame seen, and the one after the last step
        idle = rollout_task([env], [seed], lambda frames, obs: np.zeros((len(obs), 4)), max_steps=20)
        assert idle.success == [False] and len(idle.actions[0]) == 20
    finally:
        env.close()


def test_choose_videos_films_a_success_and_a_failure():
    from open_liv.policy.rollouts import choose_videos

    assert choose_videos([False, False, True, True, False], None) == [0, 2]
    assert choose_videos([True, True], None) == [0] and choose_videos([False], None) == [0]
    assert choose_videos([False, False, True, True, False], 3) == [0, 2, 3]  # success, failure, success
    assert choose_videos([True, False, False, False], 3) == [0, 1, 2]
    assert choose_videos([True, False], 5) == [0, 1] and choose_videos([True, False], 0) == []


def test_liv_bc_train_and_eval_end_to_end(tmp_path, demos, capsys):
    from open_liv.cli import main
    from open_liv.policy.rollouts import choose_videos

    run = tmp_path / "run"
    assert main(["bc", "train", "--out", str(run), "--data", str(demos), "--model", "tiny-rn", "--steps", "20",
                 "--checkpoint-every", "10", "--hidden", "32", "32", "--task-encoding", "onehot"]) == 0
    assert "skipped 1 failure episodes" in capsys.readouterr().out
    assert (run / "encoder" / "model.safetensors").is_file()  # the random-init encoder, kept for the rollouts
    assert main(["bc", "eval", "--run", str(run), "--episodes-per-task", "2", "--max-steps", "8"]) == 0
    printed = capsys.readouterr().out
    summary = json.loads((run / "eval.json").read_text())
    assert set(summary["checkpoints"]) == {"10", "20"} and summary["last"] == 20
    assert summary["checkpoints"]["20"]["per_task"]["button-press"]["episodes"] == 2
    assert 0.9 < summary["h264_cosine"] <= 1.0 + 1e-6
    assert "best step" in printed and (run / "success.png").stat().st_size > 1000
    firsts = summary["checkpoints"]["20"]["per_task"]["button-press"]["first_success"]
    expected = choose_videos([f is not None for f in firsts], None)  # the first success and the first failure
    assert summary["videos"] == [f"button-press_ep{i:02d}_{'failure' if firsts[i] is None else 'success'}.mp4"
                                 for i in expected]
    assert all((run / "videos" / name).with_suffix(".gif").stat().st_size > 1000 for name in summary["videos"])
    assert f"videos/ ({len(expected)} episodes" in printed
    logged = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [e["step"] for e in logged if "success/mean" in e] == [10, 20]
    assert main(["bc", "train", "--out", str(run), "--resume", "--lr", "0.1"]) == 1
    assert "cannot change on resume: --lr (allowed: --steps, --progress)" in capsys.readouterr().err


def test_bc_refuses_a_dataset_without_actions(tmp_path):
    from open_liv.policy import BCConfig, train_bc

    from .factories import write_manifest

    root = tmp_path / "frames"
    write_manifest(root, [5, 5], ["open the drawer", "press the button"])
    with pytest.raises(ValueError, match=r"has no action .*behaviour cloning needs actions"):
        train_bc(BCConfig(data=root, out=tmp_path / "run", encoder={"model": "tiny-rn"}, steps=2, progress=False))


def test_the_papers_metaworld_preset_trains(tmp_path, demos):
    from open_liv.policy import PRESETS, load_policy, train_bc

    train_bc(config(tmp_path, demos, steps=3, checkpoint_every=3, hidden=PRESETS["metaworld-paper"].hidden,
                     batch_size=PRESETS["metaworld-paper"].batch_size))
    policy, meta, step = load_policy(tmp_path / "run")
    widths = [m.out_features for m in policy.net if isinstance(m, torch.nn.Linear)]
    assert widths == [1024, 1024, 1024, 4] and meta["config"]["batch_size"] == 4096 and step == 3


def test_evaluating_a_missing_checkpoint_names_the_ones_there(tmp_path, demos):
    from open_liv.policy import evaluate_run, train_bc

    train_bc(config(tmp_path, demos, steps=10, checkpoint_every=10))
    with pytest.raises(ValueError, match=r"no checkpoint at steps \[7\]; it has \[10\]"):
        evaluate_run(tmp_path / "run", checkpoints="7")
    assert Path(tmp_path / "run" / "policy.json").is_file()
