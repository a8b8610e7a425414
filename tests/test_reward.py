"""Rewards: metrics by hand, RewardModel, streaming, relabelling, the CLI, the gym wrapper, errors."""

import json

import numpy as np
import pytest
import torch

import open_liv
from open_liv.cli import main
from open_liv.data.video import write_video
from open_liv.metrics import goal_confusion, roc_auc, voc
from open_liv.reward import RewardModel, relabel

from .factories import video_frames, write_lerobot_v3


def test_voc_by_hand():
    assert voc([0.1, 0.2, 0.5, 0.9]) == pytest.approx(1.0)
    assert voc([3, 2, 1, 0]) == pytest.approx(-1.0)
    assert voc([0.4] * 5) == 0.0
    assert voc([1, 3, 2]) == pytest.approx(0.5)  # ranks 0,2,1 against 0,1,2
    assert voc([0, 1, 1, 2]) == pytest.approx(np.corrcoef([0, 1.5, 1.5, 3], [0, 1, 2, 3])[0, 1])  # ties share ranks
    with pytest.raises(ValueError, match="one curve"):
        voc(np.zeros((3, 2)))


def test_roc_auc_by_hand():
    assert roc_auc([0.9, 0.8], [0.1, 0.2]) == 1.0
    assert roc_auc([0.1], [0.5, 0.6]) == 0.0
    assert roc_auc([0.5], [0.5]) == 0.5
    assert roc_auc([0.3, 0.7], [0.5]) == 0.5
    assert np.isnan(roc_auc([], [0.1]))


def test_goal_confusion_by_hand():
    scores = np.array([[0.9, 0.1, 0.2], [0.3, 0.8, 0.1], [0.5, 0.6, 0.4]])  # the third video picks goal 1, not 2
    out = goal_confusion(scores, [0, 1, 2])
    assert out["goal_accuracy"] == pytest.approx(2 / 3)
    gaps = [0.9 - 0.15, 0.8 - 0.2, 0.4 - 0.55]
    assert out["correct_minus_random"] == pytest.approx(np.mean(gaps))
    assert np.allclose(out["confusion"], scores)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return open_liv.create_model("tiny-rn", precision="fp32")


def test_values_equal_direct_similarity(model):
    frames = video_frames(10, 64, 80)
    goal = frames[-1]
    rm = RewardModel(model, text="open the drawer", image=goal)
    values = rm.values_all(frames)
    with torch.inference_mode():
        z = model.encode_image(frames)
        text = model.similarity(z, model.encode_text(["open the drawer"])).numpy()
        image = model.similarity(z, model.encode_image(goal[None])).numpy()
    np.testing.assert_allclose(values["text"], text, atol=1e-6)
    np.testing.assert_allclose(values["image"], image, atol=1e-6)
    np.testing.assert_allclose(rm.rewards(frames), np.diff(text), atol=1e-6)
    value_units = RewardModel(model, text="open the drawer", units="value").values(frames)
    np.testing.assert_allclose(value_units, text / (1 - 0.98), rtol=1e-5)


def test_streaming_equals_one_batch(model):
    frames = video_frames(23, 64, 80)
    rm = RewardModel(model, text="push", batch_size=5)
    whole = RewardModel(model, text="push", batch_size=64).values(frames)
    one_by_one = rm.values(iter(list(frames)))
    chunks = rm.values(frames[i:i + 7] for i in range(0, 23, 7))
    np.testing.assert_allclose(one_by_one, whole, atol=1e-5)
    np.testing.assert_allclose(chunks, whole, atol=1e-5)


def test_relabel_equals_value_differences(model):
    frames = video_frames(9, 64, 80)
    texts = ["push", "open", "push", "open", "push", "push", "open", "open"]
    got = relabel(model, frames[:-1], frames[1:], texts, batch_size=3)
    expected = [RewardModel(model, text=t).values(frames[i:i + 2]) for i, t in enumerate(texts)]
    np.testing.assert_allclose(got, [e[1] - e[0] for e in expected], atol=1e-5)


def test_clear_errors(model, tmp_path):
    with pytest.raises(ValueError, match="empty"):
        RewardModel(model, text="  ")
    with pytest.raises(ValueError, match="needs a goal"):
        RewardModel(model)
    with pytest.raises(ValueError, match="one frame"):
        RewardModel(model, image=video_frames(2))
    with pytest.raises(ValueError, match="3 channels|3 colour channels|shape"):
        RewardModel(model, image=np.zeros((32, 32), dtype=np.uint8))
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"\x00" * 64)
    code = main(["reward", "--video", str(bad), "--text", "push", "--out", str(tmp_path / "o")])
    assert code == 1


def test_cli_reward_writes_everything(tmp_path, capsys):
    frames = video_frames(20, 64, 96)
    write_video(tmp_path / "clip.mp4", frames, fps=10)
    from PIL import Image

    Image.fromarray(frames[-1]).save(tmp_path / "goal.png")
    code = main(["reward", "--video", str(tmp_path / "clip.mp4"), "--text", "move the block right",
                 "--goal-image", str(tmp_path / "goal.png"), "--out", str(tmp_path / "out"), "--animate"])
    assert code == 0
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert names == ["reward_curve.gif", "reward_curve.png", "values.csv", "values.json"]
    rows = (tmp_path / "out" / "values.csv").read_text().splitlines()
    assert rows[0] == "frame,time_s,value_text,value_image,reward_text,reward_image" and len(rows) == 21
    data = json.loads((tmp_path / "out" / "values.json").read_text())
    assert len(data["values"]["text"]) == 20 and len(data["rewards"]["image"]) == 19
    assert data["values"]["image"][-1] > 0.99  # the last frame is its own image goal
    assert "summed reward" in capsys.readouterr().out


def test_cli_reward_on_the_epic_frames(tmp_path, epic_frames):
    code = main(["reward", "--video", str(epic_frames[0].parent), "--text", "open microwave",
                 "--out", str(tmp_path / "epic")])
    assert code == 0
    assert len((tmp_path / "epic" / "values.csv").read_text().splitlines()) == 58


def test_eval_reward_on_a_dataset_with_failures(tmp_path, capsys):
    write_lerobot_v3(tmp_path / "d", [8, 9, 8, 7, 9, 8], ["open the drawer", "open the drawer", "press the button",
                                                          "press the button", "open the drawer", "press the button"],
                     success=[True, True, True, True, False, False])
    code = main(["eval-reward", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "e")])
    assert code == 0
    metrics = json.loads((tmp_path / "e" / "metrics.json").read_text())
    for key in ("voc_text", "voc_image", "voc_per_task", "goal_accuracy", "correct_minus_random", "success_auc",
                "paraphrase_goal_accuracy"):
        assert key in metrics, key
    assert metrics["episodes"] == 6 and metrics["successful_episodes"] == 4
    assert 0.0 <= metrics["success_auc"] <= 1.0 and -1.0 <= metrics["voc_text"] <= 1.0
    assert (tmp_path / "e" / "confusion.png").is_file() and (tmp_path / "e" / "curve_00.png").is_file()
    assert "goal_accuracy" in capsys.readouterr().out


def test_embed_writes_parquet(tmp_path):
    import pyarrow.parquet as pq

    write_lerobot_v3(tmp_path / "d", [5, 6], ["a", "b"])
    assert main(["embed", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "emb")]) == 0
    frames = pq.read_table(tmp_path / "emb" / "frames.parquet")
    episodes = pq.read_table(tmp_path / "emb" / "episodes.parquet")
    assert frames.num_rows == 11 and len(frames.column("embedding")[0]) == 256
    assert episodes.column("text").to_pylist() == ["a", "b"]


def test_gym_wrapper_on_a_real_metaworld_env(model):
    from open_liv.envs import metaworld as mw

    mw.select_gl_backend()
    pytest.importorskip("metaworld")
    from open_liv.envs import LIVRewardWrapper

    env = LIVRewardWrapper(mw.make_env("drawer-open", size=48, seed=0), model, text="open the drawer")
    _, info = env.reset()
    values, rewards = [info["liv_value"]], []
    for _ in range(4):
        _, reward, _, _, info = env.step(env.action_space.sample())
        rewards.append(reward)
        values.append(info["liv_value"])
        assert "env_reward" in info
    np.testing.assert_allclose(rewards, np.diff(values), atol=1e-6)
    direct = RewardModel(model, text="open the drawer").values(env.env.render()[None])[0]
    assert values[-1] == pytest.approx(direct, abs=1e-6)
    raw = LIVRewardWrapper(mw.make_env("drawer-open", size=48, seed=0), model, text="open the drawer", kind="value")
    raw.reset()
    _, reward, *_, info = raw.step(raw.action_space.sample())
    assert reward == info["liv_value"]
    assert raw._saved_kwargs["kind"] == "value"
    env.env.close()
    raw.env.close()
