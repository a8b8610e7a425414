"""`liv quickstart` end to end with the smallest flags; resume and refusal on the same --out."""

import json

import pytest

from open_liv.cli import main
from open_liv.quickstart import QuickstartConfig, format_table, run_quickstart

from .conftest import requires_sim

pytestmark = pytest.mark.slow

# --image-size 64: the model's input at 64 px, not the recipe's 112 (each step and each encoded frame about half
# the work); the quickstart end to end all the same
SMALL = ["--tasks", "button-press,drawer-close", "--episodes", "1", "--heldout-episodes", "1",
         "--heldout-failures", "1", "--size", "32", "--image-size", "64", "--steps", "40", "--batch-size", "8",
         "--minutes", "5", "--workers", "1", "--no-progress"]


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("qs") / "quickstart"
    import contextlib
    import io

    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        code = main(["quickstart", "--out", str(out), *SMALL])
    return out, code, buffer.getvalue()


@requires_sim
def test_quickstart_writes_every_file_and_prints_the_table(first_run):
    out, code, printed = first_run
    assert code == 0
    for stage in ("[1/4] training demos", "[2/4] held-out demos", "[3/4] training tiny-rn", "[4/4] reward metrics"):
        assert stage in printed
    assert "VOC (text goal)" in printed and "goal accuracy" in printed and "success AUC" in printed
    for path in ("data/train/meta/info.json", "data/heldout/meta/info.json", "train/final/config.json",
                 "train/metrics.jsonl", "metrics.json", "progress_curves.png", "confusion.png",
                 "eval/trained/metrics.json", "eval/untrained/metrics.json", "eval/trained/curve_00.png",
                 "eval/trained/curve_01.png", "quickstart.json", "report.html"):
        assert (out / path).is_file(), path
    assert len(list((out / "train" / "checkpoints").glob("*.pt"))) == 1  # the latest, to resume or extend
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["train_steps"] == 40 and metrics["config"]["tasks"] == ["button-press", "drawer-close"]
    for model in ("trained", "untrained"):
        m = metrics[model]
        assert m["episodes"] == 4 and m["successful_episodes"] == 2  # 2 tasks x (1 expert + 1 failure)
        assert all(m[key] is not None for key in ("voc_text", "voc_image", "goal_accuracy", "success_auc"))
    # 40 steps already order the frames: image-goal VOC rose by 0.16 to 0.58 over seeds 0-4 of this setting at
    # 112 px with the cpu-small recipe (0.58 at seed 0), on 2 held-out expert episodes; at 64 px, seed 0: 0.42
    # (0.52 trained vs 0.10 untrained, AVX2 fp32)
    assert metrics["trained"]["voc_image"] > metrics["untrained"]["voc_image"] + 0.05
    assert format_table(metrics).splitlines()[0].split() == ["metric", "trained", "untrained"]
    page = (out / "report.html").read_text()
    assert "reward report: quickstart (trained vs untrained)" in page and page.count("<tr class='episode'") == 4
    state = json.loads((out / "quickstart.json").read_text())
    assert set(state["done"]) == {"demos-train", "demos-heldout", "train", "evaluate"}


@requires_sim
def test_same_out_resumes_and_other_settings_are_refused(first_run, capsys):
    out, _, _ = first_run
    before = (out / "train" / "final" / "model.safetensors").stat().st_mtime_ns \
        if (out / "train" / "final" / "model.safetensors").exists() else None
    assert main(["quickstart", "--out", str(out), *SMALL]) == 0  # everything done: nothing redone
    printed = capsys.readouterr().out
    assert "continuing the quickstart" in printed and printed.count("done before") == 4
    if before is not None:
        assert (out / "train" / "final" / "model.safetensors").stat().st_mtime_ns == before

    state = json.loads((out / "quickstart.json").read_text())  # as if stopped during training
    del state["done"]["train"], state["done"]["evaluate"]
    (out / "quickstart.json").write_text(json.dumps(state))
    result = run_quickstart(QuickstartConfig(**_config_kwargs(out)), say=lambda s: None)
    assert result.resumed and result.metrics["train_steps"] == 40  # continued the same run, not a new one
    assert len(list((out / "train").glob("config.json"))) == 1

    bigger = [a if a != "1" else "2" for a in SMALL]  # --episodes 2 ...
    assert main(["quickstart", "--out", str(out), *bigger]) == 1
    err = capsys.readouterr().err
    assert "other settings" in err and "episodes 1 there vs 2 now" in err


@requires_sim
def test_refuses_a_folder_that_is_not_a_quickstart(tmp_path, capsys):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "notes.txt").write_text("mine")
    assert main(["quickstart", "--out", str(tmp_path / "x"), *SMALL]) == 1
    assert "not a quickstart folder" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown MetaWorld task"):
        QuickstartConfig(out=tmp_path / "y", tasks=["fly-to-the-moon"]).validate()


def _config_kwargs(out):
    return dict(out=out, tasks=["button-press,drawer-close"], episodes=1, heldout_episodes=1, heldout_failures=1,
                size=32, image_size=64, steps=40, batch_size=8, minutes=5, workers=1, progress=False)


def test_untrained_model_is_the_training_runs_initialisation():
    import dataclasses
    from pathlib import Path

    import torch

    from open_liv.quickstart import untrained_model
    from open_liv.training import PRESETS, build_model

    trained_init = build_model(dataclasses.replace(PRESETS["cpu-small"], data=Path("x"), seed=3), torch.device("cpu"))
    untrained = untrained_model("tiny-rn", 3)  # what the quickstart's evaluation compares with
    a, b = trained_init.clip.state_dict(), untrained.clip.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_another_input_size_is_the_training_runs_too_and_stays_out_of_old_folders(tmp_path):
    import dataclasses
    from pathlib import Path

    import torch

    from open_liv.quickstart import untrained_model
    from open_liv.training import PRESETS, build_model

    init = build_model(dataclasses.replace(PRESETS["cpu-small"], data=Path("x"), seed=3, image_size=64),
                       torch.device("cpu"))
    untrained = untrained_model("tiny-rn", 3, image_size=64)
    assert untrained.image_size == 64
    a, b = init.clip.state_dict(), untrained.clip.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert "image_size" not in QuickstartConfig(out=tmp_path).identity()  # folders made before it still match
    assert QuickstartConfig(out=tmp_path, image_size=64).identity()["image_size"] == 64
    with pytest.raises(ValueError, match="image_size must be a multiple of 16"):
        QuickstartConfig(out=tmp_path, image_size=70).validate()
