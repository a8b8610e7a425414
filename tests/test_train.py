"""Training: end to end, resume equivalence, DDP equivalence (gloo), logged losses, errors."""

import json
import os
import socket
import sys
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from open_liv import objectives
from open_liv.cli import main
from open_liv.data import DatasetError
from open_liv.training import (
    TrainConfig,
    batch_loss,
    build_model,
    build_sampler,
    checkpoint_paths,
    resume_config,
    setup_distributed,
    train,
)
from open_liv.weights import CheckpointError

from .factories import write_lerobot_v3

TASKS = ["open drawer", "close drawer", "push button", "open drawer", "close drawer", "push button"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("train") / "data"
    write_lerobot_v3(root, [12, 14, 10, 13, 11, 12], TASKS, max_episodes_per_file=3)
    return root


def config_for(dataset, out, **kw):
    base = dict(data=dataset, out=out, arch="tiny-rn", batch_size=4, steps=4, lr=1e-4, precision="fp32",
                sampling="subclip", log_every=1, checkpoint_every=2, keep_checkpoints=2, progress=False)
    base.update(kw)
    return TrainConfig(**base)


def fixed_batch(config, n=None):
    sampler = build_sampler(config.data, config, 112, setup_distributed(), config.seed + 99)
    stream = iter(sampler)
    return torch.utils.data.default_collate([next(stream) for _ in range(n or config.batch_size)])


def test_tiny_run_lowers_the_loss_on_a_fixed_batch(tmp_path):
    # two short episodes: a fixed batch of 8 samples is representative of everything the run sees
    write_lerobot_v3(tmp_path / "data", [4, 4], ["open drawer", "push button"], max_episodes_per_file=None)
    config = config_for(tmp_path / "data", tmp_path / "run", steps=15, objective="liv", batch_size=8,
                        temperature="fixed")
    batch = fixed_batch(config, 8)
    with torch.no_grad():
        before = batch_loss(build_model(config, torch.device("cpu")), batch, config, 0).metrics()
    result = train(config)
    trained = build_model(config, torch.device("cpu"))
    trained.clip.load_state_dict(torch.load(checkpoint_paths(result.run)[-1], weights_only=True)["model"])
    with torch.no_grad():
        after = batch_loss(trained, batch, config, 0).metrics()
    assert after["loss/total"] < before["loss/total"] - 1.0
    assert after["loss/infonce"] < before["loss/infonce"] - 0.3
    assert (result.run / "final" / "model.safetensors").is_file()
    lines = [json.loads(x) for x in (result.run / "metrics.jsonl").read_text().splitlines()]
    assert {"loss/total", "loss/infonce", "loss/vip_image", "perf/samples_per_s", "lr"} <= set(lines[-1])
    assert list((result.run / "tensorboard").iterdir())


def params(run: Path) -> dict:
    return torch.load(checkpoint_paths(run)[-1], weights_only=True)["model"]


def test_eval_data_logs_reward_metrics_and_keeps_the_best(dataset, tmp_path):
    config = config_for(dataset, tmp_path / "run", steps=4, eval_data=dataset, eval_every=2, eval_batches=1,
                        curve_episodes=2, best_metric="voc_image")
    result = train(config)
    lines = [json.loads(x) for x in (result.run / "metrics.jsonl").read_text().splitlines()]
    scored = [x for x in lines if "eval/voc_image" in x]
    assert [x["step"] for x in scored] == [2, 4]
    assert {"eval/voc_text", "eval/goal_accuracy", "eval/correct_minus_random"} <= set(scored[0])
    best = json.loads((result.run / "best" / "eval.json").read_text())
    assert best["voc_image"] == max(x["eval/voc_image"] for x in scored)
    assert (result.run / "best" / "model.safetensors").is_file()
    curves = json.loads((result.run / "curves" / "step_00000004.json").read_text())
    assert len(curves) == 2 and len(curves[0]["value_text"]) == 12


def test_resume_equals_uninterrupted(dataset, tmp_path):
    uninterrupted = train(config_for(dataset, tmp_path / "a", steps=6, objective="liv+vipl", num_negatives=3))
    # a run "killed" after its step-4 checkpoint: only that checkpoint survives
    killed = tmp_path / "b"
    (killed / "checkpoints").mkdir(parents=True)
    step4 = uninterrupted.run / "checkpoints" / "step_00000004.pt"
    (killed / "checkpoints" / step4.name).write_bytes(step4.read_bytes())
    resumed = train(resume_config(killed))
    assert resumed.step == 6
    a, b = params(uninterrupted.run), params(resumed.run)
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-6, rtol=1e-5)
    # --resume RUN --steps N extends a finished run
    extended = train(resume_config(resumed.run, steps=8))
    assert extended.step == 8 and checkpoint_paths(extended.run)[-1].name == "step_00000008.pt"


def test_logged_losses_equal_the_objectives_by_hand(dataset, tmp_path):
    config = config_for(dataset, tmp_path / "run", steps=1, objective="liv+vipl", num_negatives=2,
                        temperature="fixed", mask_duplicate_texts=True)
    logged = json.loads((train(config).run / "metrics.jsonl").read_text().splitlines()[0])
    model = build_model(config, torch.device("cpu"))
    sampler = build_sampler(config.data, config, model.image_size, setup_distributed(), config.seed)
    stream = iter(sampler)
    batch = torch.utils.data.default_collate([next(stream) for _ in range(config.batch_size)])
    with torch.no_grad():
        z = model.encode_image(batch["frames"].flatten(0, 1)).view(config.batch_size, 5, -1)
        text = model.encode_text(list(batch["text"]))
        g = torch.Generator().manual_seed(config.seed * 1_000_003 + 0)
        terms = objectives.liv_loss(**dict(zip(("e0", "eg", "et", "et1", "etext"), z.unbind(1))), text_emb=text,
                                    lang_weight=1.0, num_negatives=2, temperature=0.1,
                                    texts=list(batch["text"]), mask_duplicate_texts=True, generator=g)
    for name, value in terms.metrics().items():
        assert logged[name] == pytest.approx(value, abs=1e-5), name


def _ddp_worker(rank, world, port, batch_path, out_path):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    config = TrainConfig(**torch.load(batch_path, weights_only=False)["config"])
    setup_distributed()
    batch = torch.load(batch_path, weights_only=False)["batch"]
    per = config.batch_size
    local = {"frames": batch["frames"][rank * per:(rank + 1) * per], "text": batch["text"][rank * per:(rank + 1) * per]}
    model = build_model(config, torch.device("cpu"))
    ddp = torch.nn.parallel.DistributedDataParallel(model)
    terms = batch_loss(ddp, local, config, step=3)
    terms.total.backward()
    if rank == 0:
        grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
        torch.save({"loss": terms.metrics(), "grads": grads}, out_path)
    torch.distributed.destroy_process_group()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ddp_two_processes_equal_one_process_with_the_global_batch(dataset, tmp_path):
    """gloo on CPU, tiny-vit (no BatchNorm): 2 x batch B == 1 x batch 2B, loss and gradients."""
    config = config_for(dataset, tmp_path / "run", arch="tiny-vit", batch_size=3, objective="liv+vipl",
                        num_negatives=3, temperature="fixed", mask_duplicate_texts=True)
    batch = fixed_batch(config, 6)
    config_dict = {k: v for k, v in config.to_dict().items()}
    torch.save({"config": config_dict, "batch": {"frames": batch["frames"], "text": list(batch["text"])}},
               tmp_path / "batch.pt")
    mp.spawn(_ddp_worker, args=(2, free_port(), tmp_path / "batch.pt", tmp_path / "ddp.pt"), nprocs=2, join=True)
    ddp = torch.load(tmp_path / "ddp.pt", weights_only=False)

    model = build_model(config, torch.device("cpu"))
    terms = batch_loss(model, {"frames": batch["frames"], "text": list(batch["text"])}, config, step=3)
    terms.total.backward()
    for name, value in terms.metrics().items():
        assert ddp["loss"][name] == pytest.approx(value, abs=1e-5), name
    single = {n: p.grad for n, p in model.named_parameters() if p.grad is not None}
    assert single.keys() == ddp["grads"].keys()
    for n, g in single.items():
        torch.testing.assert_close(ddp["grads"][n], g, atol=1e-5, rtol=1e-4, msg=n)


def test_nonfinite_losses_are_skipped_then_stop_the_run(dataset, tmp_path, monkeypatch):
    import open_liv.training.loop as train_module

    real = train_module.batch_loss
    calls = {"n": 0}

    def sometimes_nan(*args, **kwargs):
        terms = real(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 2:
            terms.total = terms.total * float("nan")
        return terms

    monkeypatch.setattr(train_module, "batch_loss", sometimes_nan)
    result = train(config_for(dataset, tmp_path / "a", steps=3))
    assert result.skipped_nonfinite == 1 and result.step == 3

    monkeypatch.setattr(train_module, "batch_loss", lambda *a, **k: objectives.LossTerms(total=torch.tensor(float("inf"))))
    with pytest.raises(RuntimeError, match="3 non-finite losses in a row"):
        train(config_for(dataset, tmp_path / "b", steps=10, max_nonfinite=3))


def test_clear_errors(dataset, tmp_path):
    with pytest.raises(DatasetError, match="no such file or folder"):
        train(config_for(tmp_path / "missing", tmp_path / "run"))
    with pytest.raises(ValueError, match="unknown objective 'dino'"):
        config_for(dataset, tmp_path / "run", objective="dino").validate()
    with pytest.raises(ValueError, match="--data is required"):
        TrainConfig().validate()
    vit = tmp_path / "vit.pt"
    torch.save(build_model(config_for(dataset, tmp_path, arch="tiny-vit"), torch.device("cpu")).clip.state_dict(), vit)
    with pytest.raises(CheckpointError, match="looks like architecture 'tiny-vit'"):
        train(config_for(dataset, tmp_path / "run", init=str(vit)))
    with pytest.raises(FileNotFoundError, match="no checkpoints to resume from"):
        resume_config(tmp_path)
    done = train(config_for(dataset, tmp_path / "done", steps=1))
    with pytest.raises(FileExistsError, match="already holds a run; continue it with --resume"):
        train(config_for(dataset, done.run, steps=1))


def test_cli_train_help_and_preset(dataset, tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["train", "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--data", "--arch", "--init", "--objective", "--steps", "--batch-size", "--lr", "--out",
                 "--resume", "--eval-data", "--freeze", "--num-negatives", "--temperature", "--mask-duplicate-texts"):
        assert flag in out, flag
    code = main(["train", "--preset", "cpu-small", "--data", str(dataset), "--steps", "2", "--batch-size", "2",
                 "--out", str(tmp_path / "run"), "--no-progress", "--precision", "fp32"])
    assert code == 0 and "trained 2 steps" in capsys.readouterr().out
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["objective"] == "liv+vipl" and saved["temperature"] == "fixed" and saved["sampling"] == "subclip"
    code = main(["train", "--resume", str(tmp_path / "run"), "--steps", "3", "--no-progress"])
    assert code == 0 and "trained 3 steps" in capsys.readouterr().out
    assert main(["train", "--data", str(tmp_path / "nothing"), "--no-progress"]) == 1
    assert "no such file or folder" in capsys.readouterr().err


if __name__ == "__main__":
    sys.exit(pytest.main([__file__]))


def test_time_budget_stops_checkpointed_and_counts_across_resumes(dataset, tmp_path):
    out = tmp_path / "budget"
    result = train(config_for(dataset, out, steps=50, minutes=1e-4))  # 6 ms: one step
    assert result.out_of_time and result.step == 1 and result.final.exists() and result.seconds > 0
    assert [p.name for p in checkpoint_paths(out)] == ["step_00000001.pt"]
    again = train(resume_config(out))  # the budget is spent, resumes included: no further step
    assert again.step == 1 and again.out_of_time
    more = train(resume_config(out, steps=3, minutes=10.0))
    assert more.step == 3 and not more.out_of_time and more.seconds > result.seconds
    with pytest.raises(ValueError, match="--minutes must be > 0"):
        train(config_for(dataset, tmp_path / "bad", minutes=0))
