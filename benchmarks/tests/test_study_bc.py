"""benchmarks/study_bc.py at its --smoke size with the multi-seed design (real MuJoCo, real training)."""

import json

import pytest
import study_bc as study  # benchmarks/ is on sys.path (conftest.py)

from tests.conftest import requires_sim

pytestmark = requires_sim

# The smoke run's model input size (the study's --image-size; its default is tiny-rn's 112 px): a frame costs
# about a sixth to encode, and nothing this test checks depends on the size.
IMAGE_SIZE = ["--image-size", "32"]


@pytest.mark.slow
def test_encoder_seeds_and_own_placements_per_policy(tmp_path, reward_out, capsys):
    """Two encoder seeds, each policy of a configuration on its own placement set, the no-image baseline
    with as many policies; the claims table by the verdict rule; a rerun trains and rolls out nothing. (The
    reward study's smoke demos: the session's copy, conftest.py.)"""
    results = tmp_path / "results"
    flags = ["--smoke", "--out", str(tmp_path / "out"), "--reward-out", str(reward_out),
             "--results", str(results), "--encoder-seeds", "1", "2", "--placements", "per-policy",
             "--checkpoints", "last", *IMAGE_SIZE]
    assert study.main(flags) == 0
    saved = {p.stem: json.loads(p.read_text()) for p in results.glob("*__seed*.json")}
    assert sorted(saved) == sorted(["liv__onehot__enc1__seed0", "liv__onehot__enc2__seed0", "liv__text__enc1__seed0",
                                    "liv__text__enc2__seed0", "untrained__onehot__enc1__seed0",
                                    "untrained__onehot__enc2__seed0", "none__onehot__seed0", "none__onehot__seed1"])
    assert {saved[f"liv__onehot__enc{e}__seed0"]["placement_set"] for e in (1, 2)} == {0, 1}
    assert [saved[f"none__onehot__seed{k}"]["placement_set"] for k in (0, 1)] == [0, 1]
    assert saved["liv__onehot__enc2__seed0"]["encoder_seed"] == 2
    assert (tmp_path / "out" / "encoders" / "liv__seed2-32px" / "model.safetensors").is_file()
    text = (results / "study.md").read_text()
    assert "encoder seeds 1, 2 (2 models per objective), each policy on its own placements" in text
    assert "Claims by the verdict rule" in text and "best of 2" not in text
    capsys.readouterr()
    assert study.main(flags) == 0
    assert "== " not in capsys.readouterr().out  # everything was saved: nothing trained or rolled out again
    with pytest.raises(ValueError, match="other settings"):  # the first study's design is not mixed in
        study.main([*flags[:7], "--checkpoints", "last", *IMAGE_SIZE])


def test_a_placement_set_past_the_tasks_placements_is_refused(tmp_path):
    from open_liv.jobs import SettingError
    from open_liv.policy import evaluate_run

    with pytest.raises(SettingError, match="must stay within a task's 100 evaluation placements"):
        evaluate_run(tmp_path / "no-run", episodes_per_task=10, placement_set=10)
