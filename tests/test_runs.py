"""The run scaffold (`open_liv.runs`) on its own: a learner's life cycle (claim, resume, cut-short
checkpoints and metrics, Ctrl-C and SIGTERM) without a learner; the learners' tests check it in use."""

import os
import signal
import subprocess
import sys
import textwrap

import pytest
import torch

from open_liv import runs
from open_liv.jobs import FolderBusy, OutputError, SettingError, release_folders
from open_liv.weights import CheckpointError

FORMAT, WHAT = "open_liv-test", "a test"


def _save(run, step, **extra):
    return runs.save_checkpoint(run, step, {"format": FORMAT, "step": step, "w": torch.full((2,), float(step)),
                                            **extra}, resume=f"resume {run}", keep=3)


def test_checkpoints_one_naming_kept_newest_and_the_last_good_one_on_load(tmp_path, caplog):
    for step in (2, 4, 6, 8):
        _save(tmp_path, step)
    assert [p.name for p in runs.checkpoint_paths(tmp_path)] == ["step_00000004.pt", "step_00000006.pt",
                                                                "step_00000008.pt"]  # keep=3
    assert runs.checkpoint_path(tmp_path, 8) == tmp_path / "checkpoints" / "step_00000008.pt"
    assert not list((tmp_path / "checkpoints").glob(".*"))  # no temporary file left
    newest = runs.checkpoint_path(tmp_path, 8)
    newest.write_bytes(newest.read_bytes()[:300])  # cut short by a kill or a full disk
    with caplog.at_level("WARNING"):
        path, state = runs.last_good_checkpoint(tmp_path, FORMAT, WHAT)
    assert path.name == "step_00000006.pt" and state["step"] == 6 and state["w"].tolist() == [6.0, 6.0]
    assert "step_00000008.pt: unreadable checkpoint, cut short or corrupt" in caplog.text
    assert "falling back to the checkpoint before it, step_00000006.pt (step 6)" in caplog.text
    runs.drop_checkpoints_after(tmp_path, path)
    assert [p.name for p in runs.checkpoint_paths(tmp_path)] == ["step_00000004.pt", "step_00000006.pt"]
    assert runs.last_good_checkpoint(tmp_path / "none", FORMAT, WHAT) is None
    for p in runs.checkpoint_paths(tmp_path):
        p.write_bytes(b"junk")
    with pytest.raises(CheckpointError, match="no readable checkpoint"):
        runs.last_good_checkpoint(tmp_path, FORMAT, WHAT)


def test_a_checkpoint_of_another_kind_or_with_pickled_objects_is_refused_by_name(tmp_path):
    import datetime

    other = tmp_path / "other.pt"
    torch.save({"format": "open_liv-bc", "step": 1}, other)
    with pytest.raises(CheckpointError, match="other.pt: not a test checkpoint$"):
        runs.read_checkpoint(other, FORMAT, WHAT)
    pickled = tmp_path / "pickled.pt"
    torch.save({"format": FORMAT, "when": datetime.date(2026, 1, 1)}, pickled)
    with pytest.raises(CheckpointError, match="pickled.pt: not a test checkpoint: it holds pickled objects"):
        runs.read_checkpoint(pickled, FORMAT, WHAT)


def test_metrics_append_truncate_to_the_resumed_step_and_read_past_a_cut_short_line(tmp_path):
    with runs.MetricsLog(tmp_path) as log:
        for step in (1, 2, 3, 4):
            log.log(step, {"loss": step / 10})
    path = tmp_path / runs.METRICS
    path.write_text(path.read_text() + '{"step": 5, "lo')  # killed mid-line
    assert [r["step"] for r in runs.read_metrics(path)] == [1, 2, 3, 4]
    kept = path.read_text().splitlines(keepends=True)[:2]
    runs.truncate_metrics(path, 2)  # resumed from the checkpoint of step 2
    assert path.read_text() == "".join(kept)  # the records kept, byte for byte
    with runs.MetricsLog(tmp_path) as log:
        log.log(3, {"loss": 0.3})
    assert [r["step"] for r in runs.read_metrics(path)] == [1, 2, 3]
    assert runs.read_metrics(tmp_path / "missing.jsonl") == []
    assert not runs.MetricsLog(tmp_path / "rank1", enabled=False).enabled and not (tmp_path / "rank1").exists()


def test_resume_settings_allows_only_the_resumable_and_never_cuts_a_run_back(tmp_path):
    import dataclasses

    @dataclasses.dataclass
    class Config:
        steps: int = 10
        lr: float = 1e-3
        progress: bool = True

    saved = Config()
    assert runs.resume_settings(saved, {"steps": 20, "progress": False}, ("steps", "progress"), run=tmp_path,
                                done=10) == Config(20, 1e-3, False)
    with pytest.raises(SettingError, match=r"lr \(allowed: steps, progress\)"):
        runs.resume_settings(saved, {"lr": 1.0}, ("steps", "progress"), run=tmp_path)
    with pytest.raises(SettingError, match="has trained 10 steps already") as e:
        runs.resume_settings(saved, {"steps": 5}, ("steps",), run=tmp_path, done=10)
    assert e.value.with_flags().startswith("--steps 5:") and "give --steps >= 10" in e.value.with_flags()


def test_claimed_run_one_writer_the_new_run_check_and_the_folder_left_clean(tmp_path):
    run = tmp_path / "run"

    def check_new(folder):
        if (folder / "settings.json").exists():
            raise FileExistsError(f"{folder} holds a run already")

    with runs.claimed_run(run, "learn", own_files=("settings.json",), check_new=check_new):
        (run / "settings.json").write_text("{}")
        with pytest.raises(FolderBusy, match=f"pid {os.getpid()}"):  # another process: see the child below
            _claim_in_child(run)
    assert not (run / ".open_liv.lock").exists() and (run / ".open_liv_job").read_text() == "learn\n"
    with pytest.raises(FileExistsError, match="holds a run already"):
        with runs.claimed_run(run, "learn", own_files=("settings.json",), check_new=check_new):
            pass
    with runs.claimed_run(run, "learn", own_files=("settings.json",)):  # a resume
        pass
    with pytest.raises(OutputError, match="was made by `liv learn`"):
        with runs.claimed_run(run, "other", own_files=()):
            pass
    data = tmp_path / "data"
    data.mkdir()
    with pytest.raises(OutputError, match="lies inside"):
        with runs.claimed_run(data / "run", "learn", own_files=(), inputs=(data,)):
            pass
    assert not (data / "run").exists()
    release_folders()


def _claim_in_child(run):
    code = textwrap.dedent(f"""
        from open_liv import runs
        with runs.claimed_run({str(run)!r}, "learn", own_files=("settings.json",)):
            pass
    """)
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if result.returncode:
        raise FolderBusy(result.stderr.strip().splitlines()[-1])


LOOP = """
import sys, time
from open_liv import runs
run = sys.argv[1]
with runs.MetricsLog(run) as log, runs.Stop() as stop:
    step = 0
    while step < 1000 and not stop.requested:
        step += 1
        log.log(step, {"loss": 1.0 / step})
        if step == 3:
            print("ready", flush=True)
        time.sleep(0.01)
    if stop.requested:
        runs.save_checkpoint(run, step, {"format": "open_liv-test", "step": step}, resume="again")
        print(runs.resume_line("learn", step, stop.requested, "again"), file=sys.stderr)
sys.exit(stop.exit_code)
"""


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_stops_after_the_step_with_a_checkpoint_and_its_exit_code(tmp_path, sig, code):
    """A real signal to a real process: what a cluster scheduler (SIGTERM) or a terminal (Ctrl-C) sends."""
    child = subprocess.Popen([sys.executable, "-c", LOOP, str(tmp_path)], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "ready"
    child.send_signal(sig)
    _, err = child.communicate(timeout=60)
    assert child.returncode == code, err
    (path,) = runs.checkpoint_paths(tmp_path)
    step = torch.load(path, weights_only=True)["step"]
    what = "SIGTERM" if sig == signal.SIGTERM else "Ctrl-C"
    assert f"liv learn: stopped by {what} at step {step}, checkpointed; continue with: again" in err
    assert [r["step"] for r in runs.read_metrics(tmp_path / runs.METRICS)][-1] == step


def test_stop_restores_the_handlers_it_replaced():
    before = {s: signal.getsignal(s) for s in runs.Stop.SIGNALS}
    with runs.Stop() as stop:
        assert signal.getsignal(signal.SIGTERM) == stop._handle
        signal.raise_signal(signal.SIGTERM)
        assert stop.requested == "SIGTERM" and stop.exit_code == 143
        with pytest.raises(KeyboardInterrupt):  # a second signal stops at once
            signal.raise_signal(signal.SIGINT)
    assert {s: signal.getsignal(s) for s in runs.Stop.SIGNALS} == before
