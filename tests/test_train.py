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
from open_liv.model import create_model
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
    # checkpoint_every=15: only the last step's checkpoint (the one read back) is written, not one every 2 steps
    config = config_for(tmp_path / "data", tmp_path / "run", steps=15, objective="liv", batch_size=8,
                        temperature="fixed", checkpoint_every=15)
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
                        curve_episodes=2, best_metric="voc_image", checkpoint_every=4)  # no checkpoint is read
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
    # checkpoint_every=4: the step-4 checkpoint (resumed from) and the last; not one every 2 steps
    uninterrupted = train(config_for(dataset, tmp_path / "a", steps=6, objective="liv+vipl", num_negatives=3,
                                     checkpoint_every=4))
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


@pytest.mark.slow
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

    monkeypatch.setattr(train_module, "batch_loss",
                        lambda *a, **k: objectives.LossTerms(total=torch.tensor(float("inf"))))
    with pytest.raises(RuntimeError, match="3 non-finite losses in a row"):
        train(config_for(dataset, tmp_path / "b", steps=10, max_nonfinite=3))


def test_clear_errors(dataset, tmp_path):
    with pytest.raises(DatasetError, match="no such file or folder"):
        train(config_for(tmp_path / "missing", tmp_path / "run"))
    with pytest.raises(ValueError, match="unknown objective 'dino'"):
        config_for(dataset, tmp_path / "run", objective="dino").validate()
    with pytest.raises(ValueError, match="data is required"):
        TrainConfig().validate()
    vit = tmp_path / "vit.pt"
    torch.save(build_model(config_for(dataset, tmp_path, arch="tiny-vit"), torch.device("cpu")).clip.state_dict(), vit)
    with pytest.raises(CheckpointError, match="looks like architecture 'tiny-vit': pass --arch tiny-vit"):
        train(config_for(dataset, tmp_path / "run", init=str(vit)))
    with pytest.raises(FileNotFoundError, match="no checkpoints to resume from"):
        resume_config(tmp_path)
    done = train(config_for(dataset, tmp_path / "done", steps=1))
    with pytest.raises(FileExistsError, match="already holds a run; continue it with resume") as info:
        train(config_for(dataset, done.run, steps=1))
    assert info.value.with_flags() == (f"--out {done.run} already holds a run; continue it with --resume {done.run}, "
                                       f"or pick another --out")  # as the CLI says it


def test_cli_train_help_and_preset(dataset, tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["train", "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--data", "--arch", "--init", "--objective", "--steps", "--batch-size", "--lr", "--out",
                 "--resume", "--eval-data", "--freeze", "--num-negatives", "--temperature", "--mask-duplicate-texts"):
        assert flag in out, flag
    code = main(["train", "--preset", "cpu-small-vipl", "--data", str(dataset), "--steps", "2", "--batch-size", "2",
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
    with pytest.raises(ValueError, match="minutes must be > 0"):
        train(config_for(dataset, tmp_path / "bad", minutes=0))


def test_resume_applies_the_flags_it_may_change_and_refuses_the_rest(dataset, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--data", str(dataset), "--out", str(run), "--steps", "2", "--batch-size", "2",
                 "--precision", "fp32", "--no-progress"]) == 0
    capsys.readouterr()
    code = main(["train", "--resume", str(run), "--lr", "1", "--batch-size", "4", "--out", str(tmp_path / "x"),
                 "--steps", "3"])
    assert code == 1
    err = capsys.readouterr().err
    assert "cannot change on resume: --batch-size, --lr, --out" in err and "--steps" in err.split("allowed")[1]
    assert len(checkpoint_paths(run)) == 1 and not (tmp_path / "x").exists()  # nothing ran
    assert main(["train", "--resume", str(run), "--steps", "3", "--log-every", "3", "--no-progress"]) == 0
    saved = json.loads((run / "config.json").read_text())
    assert saved["steps"] == 3 and saved["log_every"] == 3 and saved["batch_size"] == 2  # the run's own batch
    assert main(["train", "--preset", "cpu-small", "--resume", str(run), "--steps", "4"]) == 1
    assert "--preset" in capsys.readouterr().err


def test_metrics_are_not_repeated_after_a_resume(dataset, tmp_path):
    run = train(config_for(dataset, tmp_path / "run", steps=4)).run  # checkpoints at 2 and 4
    (run / "checkpoints" / "step_00000004.pt").unlink()  # killed after logging steps 3 and 4
    (run / "final").rename(tmp_path / "old-final")
    train(resume_config(run, steps=5))
    steps = [json.loads(line)["step"] for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4, 5]


def test_out_must_be_new_empty_or_a_run(dataset, tmp_path, capsys):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "config.json").write_text('{"my": "settings"}')
    with pytest.raises(FileExistsError, match="is not empty and is not a training run"):
        train(config_for(dataset, mine, steps=1))
    assert (mine / "config.json").read_text() == '{"my": "settings"}'
    (tmp_path / "file").write_text("x")
    assert main(["train", "--data", str(dataset), "--out", str(tmp_path / "file"), "--no-progress"]) == 1
    assert "is a file" in capsys.readouterr().err
    assert main(["train", "--data", str(dataset), "--out", "/proc/open-liv-no-such/run", "--steps", "1",
                 "--no-progress"]) == 1
    assert "cannot write there" in capsys.readouterr().err
    crashed = train(config_for(dataset, tmp_path / "crashed", steps=1)).run  # ours, but no checkpoint survived
    for p in [*checkpoint_paths(crashed), crashed / "final" / "config.json", crashed / "final" / "model.safetensors"]:
        p.unlink()
    (crashed / "final").rmdir()
    assert train(config_for(dataset, crashed, steps=2)).step == 2


def test_a_corrupt_newest_checkpoint_falls_back_to_the_previous(dataset, tmp_path, caplog):
    run = train(config_for(dataset, tmp_path / "run", steps=4)).run
    newest = checkpoint_paths(run)[-1]
    newest.write_bytes(newest.read_bytes()[:1000])
    with caplog.at_level("WARNING"):
        result = train(resume_config(run, steps=5))
    assert result.step == 5
    assert "step_00000004.pt: unreadable checkpoint" in caplog.text and "step_00000002.pt (step 2)" in caplog.text
    for path in checkpoint_paths(run):
        path.write_bytes(b"junk")
    with pytest.raises(CheckpointError, match="no readable checkpoint"):
        train(resume_config(run, steps=6))


def test_ctrl_c_checkpoints_says_how_to_resume_and_exits_130(dataset, tmp_path, monkeypatch, capsys):
    import signal

    import open_liv.training.loop as loop

    real, calls = loop.batch_loss, {"n": 0}

    def interrupted_at_step_2(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            signal.raise_signal(signal.SIGINT)  # a real SIGINT, delivered to the handler train installs
        return real(*args, **kwargs)

    monkeypatch.setattr(loop, "batch_loss", interrupted_at_step_2)
    before = signal.getsignal(signal.SIGINT)  # default_int_handler in a terminal, SIG_IGN under `nohup ... &`
    run = tmp_path / "run"
    code = main(["train", "--data", str(dataset), "--out", str(run), "--steps", "6", "--batch-size", "4",
                 "--lr", "1e-4", "--precision", "fp32", "--sampling", "subclip", "--checkpoint-every", "100",
                 "--no-progress"])
    assert code == 130
    assert f"liv train --resume {run}" in capsys.readouterr().err
    assert [p.name for p in checkpoint_paths(run)] == ["step_00000002.pt"] and not (run / "final").exists()
    assert signal.getsignal(signal.SIGINT) is before  # the handler is restored
    monkeypatch.setattr(loop, "batch_loss", real)
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    whole = train(config_for(dataset, tmp_path / "whole", steps=6, batch_size=4, checkpoint_every=100))
    a, b = params(run), params(whole.run)
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-6, rtol=1e-5)


def test_presets_start_from_released_weights_and_say_where_to_put_them_offline(dataset, tmp_path, monkeypatch,
                                                                             capsys):
    from open_liv import weights
    from open_liv.training import PRESETS

    assert PRESETS["finetune"].init == "liv" and PRESETS["pretrain"].init == "openai"
    assert PRESETS["cpu-small"].init == "none" and PRESETS["cpu-small"].objective == "liv"  # the study's decision
    assert PRESETS["cpu-small-vipl"].objective == "liv+vipl" and PRESETS["cpu-small-vipl"].num_negatives == 3
    monkeypatch.setenv("OPEN_LIV_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(weights, "LIV_URL", "http://127.0.0.1:9/model.pt")  # a closed port: as offline
    code = main(["train", "--preset", "finetune", "--data", str(dataset), "--out", str(tmp_path / "run"),
                 "--no-progress"])
    assert code == 1
    err = capsys.readouterr().err
    assert str(tmp_path / "cache" / "liv" / "resnet50" / "model.pt") in err and "--init none" in err
    assert not checkpoint_paths(tmp_path / "run")


def test_an_own_checkpoint_as_init_loads_its_weights_and_says_which_step(dataset, tmp_path, caplog):
    run = train(config_for(dataset, tmp_path / "run", steps=2)).run
    checkpoint = checkpoint_paths(run)[-1]
    with caplog.at_level("INFO"):
        model = build_model(config_for(dataset, tmp_path / "next", init=str(checkpoint)), torch.device("cpu"))
    assert "liv train checkpoint" in caplog.text and "step 2" in caplog.text
    saved = torch.load(checkpoint, weights_only=True)["model"]
    assert all(torch.equal(v, saved[k]) for k, v in model.clip.state_dict().items())
    with pytest.raises(ValueError, match="is a `liv train` run folder, not a model: pass .*final"):
        build_model(config_for(dataset, tmp_path / "next", init=str(run)), torch.device("cpu"))


def test_a_tcn_term_on_the_liv_objective(dataset, tmp_path):
    config = config_for(dataset, tmp_path / "run", steps=2, objective="liv+vipl", tcn_weight=0.5)
    batch = fixed_batch(config)
    assert batch["frames"].shape[1] == 8  # o0, og, ot, ot1, otext + the TCN triplet
    idx = batch["indices"][:, 5:]
    assert bool((idx[:, 0] < idx[:, 1]).all() and (idx[:, 1] < idx[:, 2]).all())
    result = train(config)
    logged = json.loads((result.run / "metrics.jsonl").read_text().splitlines()[-1])
    assert logged["loss/total"] == pytest.approx(logged["loss/infonce"] + logged["loss/vip_image"]
                                                 + logged["loss/vip_text"] + 0.5 * logged["loss/tcn"], abs=1e-4)
    with pytest.raises(ValueError, match="tcn_weight must be >= 0"):
        config_for(dataset, tmp_path / "x", tcn_weight=-1.0).validate()
    with pytest.raises(ValueError, match="tcn\\+clip mixes it with tcn_alpha"):
        config_for(dataset, tmp_path / "x", objective="tcn+clip", tcn_weight=0.5).validate()


def test_several_transitions_and_the_progress_term_are_logged_as_computed_by_hand(dataset, tmp_path):
    config = config_for(dataset, tmp_path / "run", steps=1, objective="liv", vip_pairs=3, progress_weight=0.5)
    logged = json.loads((train(config).run / "metrics.jsonl").read_text().splitlines()[0])
    model = build_model(config, torch.device("cpu"))
    stream = iter(build_sampler(config.data, config, model.image_size, setup_distributed(), config.seed))
    batch = torch.utils.data.default_collate([next(stream) for _ in range(config.batch_size)])
    assert batch["frames"].shape[1] == 7  # o0, og, ot, ot1, otext, ot2, ot3
    with torch.no_grad():
        z = model.encode_image(batch["frames"].flatten(0, 1)).view(config.batch_size, 7, -1).unbind(1)
        text = model.encode_text(list(batch["text"]))
    o0, og, ot, ot1, otext, ot2, ot3 = z
    vip = objectives.vip_loss(e0=o0.repeat(3, 1), eg=og.repeat(3, 1), et=torch.cat([ot, ot1, ot2]),
                              et1=torch.cat([ot1, ot2, ot3]))
    progress = objectives.progress_loss(e_start=o0, e_end=otext, text_emb=text, texts=list(batch["text"]))
    infonce = objectives.infonce_loss(otext, text)
    assert logged["loss/vip_image"] == pytest.approx(vip.item(), abs=1e-5)
    assert logged["loss/progress"] == pytest.approx(progress.item(), abs=1e-5)
    assert logged["loss/total"] == pytest.approx(infonce.item() + vip.item() + 0.5 * progress.item(), abs=1e-4)


def test_a_smaller_input_size_trains_saves_and_reloads(dataset, tmp_path):
    result = train(config_for(dataset, tmp_path / "run", steps=1, image_size=64))
    model = create_model(result.final)
    assert model.image_size == 64
    assert model.encode_image(torch.zeros(2, 3, 64, 64, dtype=torch.uint8)).shape == (2, 256)
    with pytest.raises(ValueError, match="its own input size"):
        create_model(result.final, image_size=96)
    with pytest.raises(ValueError, match="multiple of 16"):
        create_model("tiny-rn", image_size=70)


@pytest.mark.parametrize("change, message", [
    (dict(image_size=64, init="liv"), "--init liv brings weights of their own size"),
    (dict(vip_pairs=0), "vip_pairs must be >= 1"),
    (dict(vip_pairs=2, objective="clip"), "objective clip has no VIP term"),
    (dict(progress_weight=-1.0), "progress_weight must be >= 0"),
    (dict(progress_weight=1.0, objective="tcn+clip"), "not tcn\\+clip"),
])
def test_settings_that_cannot_apply_are_refused(dataset, tmp_path, change, message):
    with pytest.raises(ValueError, match=message):
        config_for(dataset, tmp_path / "x", **change).validate()
