"""Rewards: metrics by hand, RewardModel, streaming, relabelling, the CLI, the gym wrapper, errors."""

import json

import numpy as np
import pytest
import torch

import open_liv
from open_liv.cli import main
from open_liv.data.video import write_video
from open_liv.metrics import goal_confusion, roc_auc, voc
from open_liv.reward import RewardModel, relabel, transition_rewards

from .conftest import requires_sim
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
    got = transition_rewards(model, frames[:-1], frames[1:], texts, batch_size=3)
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
    code = main(["reward", "--model", "tiny-rn", "--video", str(bad), "--text", "push", "--out", str(tmp_path / "o")])
    assert code == 1


def test_cli_reward_writes_everything(tmp_path, capsys):
    frames = video_frames(20, 64, 96)
    write_video(tmp_path / "clip.mp4", frames, fps=10)
    from PIL import Image

    Image.fromarray(frames[-1]).save(tmp_path / "goal.png")
    code = main(["reward", "--model", "tiny-rn",
                 "--video", str(tmp_path / "clip.mp4"), "--text", "move the block right",
                 "--goal-image", str(tmp_path / "goal.png"), "--out", str(tmp_path / "out"), "--animate"])
    assert code == 0
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert names == [".open_liv_job", "reward_curve.gif", "reward_curve.png", "values.csv", "values.json"]
    assert (tmp_path / "out" / ".open_liv_job").read_text() == "reward\n"  # the folder says who made it
    rows = (tmp_path / "out" / "values.csv").read_text().splitlines()
    assert rows[0] == "frame,time_s,value_text,value_image,next.reward_text,next.reward_image" and len(rows) == 21
    data = json.loads((tmp_path / "out" / "values.json").read_text())
    assert len(data["values"]["text"]) == 20 and len(data["rewards"]["image"]) == 19
    # RL's convention: row t holds the reward of the step t -> t+1; the last frame has none
    cells = [row.split(",") for row in rows[1:]]
    for t in range(19):
        assert float(cells[t][4]) == pytest.approx(data["values"]["text"][t + 1] - data["values"]["text"][t], abs=2e-6)
    assert cells[-1][4:] == ["", ""]
    assert data["reward_convention"].startswith("reward[t] = value[t+1] - value[t]")
    assert data["values"]["image"][-1] > 0.99  # the last frame is its own image goal
    assert "summed reward" in capsys.readouterr().out


def test_cli_reward_on_the_epic_frames(tmp_path, epic_frames):
    code = main(["reward", "--model", "tiny-rn", "--video", str(epic_frames[0].parent), "--text", "open microwave",
                 "--out", str(tmp_path / "epic")])
    assert code == 0
    assert len((tmp_path / "epic" / "values.csv").read_text().splitlines()) == 58


def test_eval_reward_on_a_dataset_with_failures(tmp_path, capsys):
    write_lerobot_v3(tmp_path / "d", [8, 9, 8, 7, 9, 8], ["open the drawer", "open the drawer", "press the button",
                                                          "press the button", "open the drawer", "press the button"],
                     success=[True, True, True, True, False, False])
    code = main(["eval-reward", "--model", "tiny-rn", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "e")])
    assert code == 0
    metrics = json.loads((tmp_path / "e" / "metrics.json").read_text())
    for key in ("voc_text", "voc_image", "voc_per_task", "goal_accuracy", "correct_minus_random", "success_auc",
                "paraphrase_goal_accuracy"):
        assert key in metrics, key
    assert metrics["episodes"] == 6 and metrics["successful_episodes"] == 4
    curves = json.loads((tmp_path / "e" / "curves.json").read_text())
    by_hand = []  # the AUC of final values, successful vs failed episodes of the same instruction
    for text in ("open the drawer", "press the button"):
        good = [c["value_text"][-1] for c in curves if c["text"] == text and c["success"]]
        bad = [c["value_text"][-1] for c in curves if c["text"] == text and not c["success"]]
        by_hand.append(roc_auc(good, bad))
    assert metrics["success_auc"] == pytest.approx(np.mean(by_hand))
    assert metrics["voc_text"] == pytest.approx(np.mean([voc(c["value_text"]) for c in curves if c["success"]]))
    assert (tmp_path / "e" / "confusion.png").is_file() and (tmp_path / "e" / "curve_00.png").is_file()
    assert "goal_accuracy" in capsys.readouterr().out


def test_voc_under_other_instructions_by_hand(tmp_path, model):
    from open_liv.data import open_dataset
    from open_liv.evaluation import evaluate_dataset
    from open_liv.reward import encode_frames

    texts = ["open the drawer", "press the button", "open the drawer"]
    write_lerobot_v3(tmp_path / "d", [7, 9, 8], texts, success=[True, True, False])
    dataset = open_dataset(tmp_path / "d")
    goals = sorted(set(texts))
    with torch.inference_mode():
        text_emb = model.encode_text(goals)
        by_hand = []  # each successful episode's VOC toward every instruction but its own
        for ep in dataset.episodes[:2]:
            z = encode_frames(model, dataset.read_frames(ep.index, range(ep.length)))
            values = model.similarity(z[:, None], text_emb[None]).numpy()
            by_hand += [voc(values[:, j]) for j in range(len(goals)) if goals[j] != ep.text]
    metrics = evaluate_dataset(model, dataset, progress=False)
    assert metrics["voc_other_text"] == pytest.approx(np.mean(by_hand), abs=1e-6)
    write_lerobot_v3(tmp_path / "one", [7, 9], ["open the drawer"] * 2)
    alone = evaluate_dataset(model, open_dataset(tmp_path / "one"), progress=False)
    assert alone["voc_other_text"] is None and any("voc_other_text" in n for n in alone["notes"])


def test_embed_writes_parquet(tmp_path):
    import pyarrow.parquet as pq

    write_lerobot_v3(tmp_path / "d", [5, 6], ["a", "b"])
    assert main(["embed", "--model", "tiny-rn", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "emb")]) == 0
    frames = pq.read_table(tmp_path / "emb" / "frames.parquet")
    episodes = pq.read_table(tmp_path / "emb" / "episodes.parquet")
    assert frames.num_rows == 11 and len(frames.column("embedding")[0]) == 256
    assert episodes.column("text").to_pylist() == ["a", "b"]


@requires_sim
def test_gym_wrapper_on_a_real_metaworld_env(model):
    from open_liv.envs import metaworld as mw

    mw.select_gl_backend()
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


def test_frame_folders_are_read_in_natural_order(tmp_path, model, capsys):
    """`0.png ... 11.png` (the LIV manifest's naming) reads 0, 1, ..., 11, not 0, 1, 10, 11, 2, ..."""
    from PIL import Image

    frames = video_frames(12, 64, 80)
    (tmp_path / "clip").mkdir()
    for i, frame in enumerate(frames):
        Image.fromarray(frame).save(tmp_path / "clip" / f"{i}.png")
    model.save_pretrained(tmp_path / "m")
    assert main(["reward", "--video", str(tmp_path / "clip"), "--model", str(tmp_path / "m"), "--text", "push",
                 "--precision", "fp32", "--out", str(tmp_path / "out")]) == 0
    got = json.loads((tmp_path / "out" / "values.json").read_text())["values"]["text"]
    expected = RewardModel(open_liv.create_model(tmp_path / "m", precision="fp32"), text="push").values(frames)
    np.testing.assert_allclose(got, expected, atol=1e-5)
    from open_liv.data import frame_files

    assert [p.name for p in frame_files(tmp_path / "clip")][:4] == ["0.png", "1.png", "2.png", "3.png"]


def test_a_frame_folder_of_mixed_sizes_names_the_first_odd_file(tmp_path, capsys):
    from PIL import Image

    (tmp_path / "clip").mkdir()
    for i, frame in enumerate(video_frames(4, 32, 48)):
        Image.fromarray(frame).save(tmp_path / "clip" / f"frame_{i}.jpg")
    Image.fromarray(video_frames(1, 40, 48)[0]).save(tmp_path / "clip" / "frame_2.jpg")
    assert main(["reward", "--model", "tiny-rn",
                 "--video", str(tmp_path / "clip"), "--text", "push", "--out", str(tmp_path / "o")]) == 1
    err = capsys.readouterr().err
    assert "frame_2.jpg: frame of size 48x40" in err and "48x32" in err


def test_one_goal_text_has_no_goal_accuracy(tmp_path, capsys):
    """An untrained model scored 1.0 on one task: with fewer than two goals the metric is absent."""
    write_lerobot_v3(tmp_path / "d", [8, 9, 8], ["open the drawer"] * 3, success=[True, True, False])
    assert main(["eval-reward", "--model", "tiny-rn", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "e")]) == 0
    metrics = json.loads((tmp_path / "e" / "metrics.json").read_text())
    assert metrics["goal_accuracy"] is None and metrics["correct_minus_random"] is None
    assert metrics["paraphrase_goal_accuracy"] is None  # the paraphrases of one task have no rivals either
    assert metrics["success_auc"] is not None
    out = capsys.readouterr().out
    assert "goal_accuracy                -" in out and "note: one goal text ('open the drawer')" in out
    assert goal_confusion(np.array([[0.3], [0.1]]), [0, 0])["goal_accuracy"] is None


def test_no_success_labels_leaves_success_metrics_out(tmp_path, capsys):
    write_lerobot_v3(tmp_path / "d", [8, 9, 8, 7], ["open the drawer", "press the button"] * 2)
    assert main(["eval-reward", "--model", "tiny-rn", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "e")]) == 0
    metrics = json.loads((tmp_path / "e" / "metrics.json").read_text())
    assert "success_auc" not in metrics and "successful_episodes" not in metrics
    assert metrics["goal_accuracy"] is not None and metrics["episodes"] == 4
    assert "NaN" not in (tmp_path / "e" / "metrics.json").read_text()
    out = capsys.readouterr().out
    assert "note: no success labels" in out and "success_auc" not in out


def test_an_auc_with_one_class_is_null_with_the_reason(tmp_path, capsys):
    write_lerobot_v3(tmp_path / "d", [8, 9, 8, 7], ["open the drawer", "press the button"] * 2,
                     success=[True, True, True, True])
    assert main(["eval-reward", "--model", "tiny-rn", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "e")]) == 0
    metrics = json.loads((tmp_path / "e" / "metrics.json").read_text())
    assert metrics["success_auc"] is None and "success AUC: no failed episodes" in metrics["notes"]
    assert "note: success AUC: no failed episodes" in capsys.readouterr().out


def test_embed_leaves_no_partial_file_on_error(tmp_path, capsys):
    from .factories import write_manifest

    write_manifest(tmp_path / "m", [5, 6, 5], ["a", "b", "c"])
    (tmp_path / "m" / "video_2" / "3.png").write_bytes(b"broken")
    assert main(["embed", "--model", "tiny-rn", "--data", str(tmp_path / "m"), "--out", str(tmp_path / "emb")]) == 1
    assert "video_2/3.png: corrupt image" in capsys.readouterr().err
    assert [p.name for p in (tmp_path / "emb").iterdir()] == [".open_liv_job"]  # no partial parquet


def test_reward_functions_restore_the_callers_mode(model, tmp_path):
    from open_liv.evaluation import evaluate_dataset
    from open_liv.reward import encode_frames

    write_lerobot_v3(tmp_path / "d", [6, 7], ["a", "b"])
    frames = video_frames(6, 64, 80)
    model.train()
    try:
        eval_values = RewardModel(model, text="push").values(frames)
        assert model.training
        encode_frames(model, frames)
        transition_rewards(model, frames[:-1], frames[1:], ["push"] * 5)
        evaluate_dataset(model, open_liv.data.open_dataset(tmp_path / "d"), progress=False)
        assert model.training
    finally:
        model.eval()
    np.testing.assert_allclose(RewardModel(model, text="push").values(frames), eval_values, atol=1e-6)
    assert not model.training


def test_success_auc_per_failure_kind(tmp_path, capsys):
    """Random actions are an easy failure and another task's expert a hard one: each gets its own AUC."""
    kinds = ["expert", "random", "other-expert", "expert", "random", "other-expert"]
    write_lerobot_v3(tmp_path / "d", [8, 9, 8, 7, 9, 8], ["open the drawer"] * 3 + ["press the button"] * 3,
                     success=[True, False, False, True, False, False], kinds=kinds)
    assert [e.kind for e in open_liv.data.open_dataset(tmp_path / "d").episodes] == kinds
    assert main(["eval-reward", "--model", "tiny-rn", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "e")]) == 0
    metrics = json.loads((tmp_path / "e" / "metrics.json").read_text())
    curves = json.loads((tmp_path / "e" / "curves.json").read_text())
    for kind in ("random", "other-expert"):
        by_hand = [roc_auc([c["value_text"][-1] for c in curves if c["text"] == t and c["success"]],
                           [c["value_text"][-1] for c, k in zip(curves, kinds) if c["text"] == t and k == kind])
                   for t in ("open the drawer", "press the button")]
        assert metrics["success_auc_by_failure_kind"][kind] == pytest.approx(np.mean(by_hand))
    assert "success_auc vs other-expert failures" in capsys.readouterr().out


def test_relabel_is_the_old_name_of_transition_rewards():
    import open_liv

    assert relabel is transition_rewards and open_liv.relabel is open_liv.transition_rewards
