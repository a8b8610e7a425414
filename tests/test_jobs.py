"""The jobs layer: atomic writes, settings records, the resume rule, SettingError and the process pool."""

import os
import stat

import pytest

from open_liv import jobs


def test_an_atomic_write_that_fails_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "metrics.json"
    jobs.atomic_write_json(target, {"step": 1})
    with pytest.raises(RuntimeError):
        with jobs.atomic_path(target) as tmp:
            tmp.write_text('{"step": 2, "cut')  # a writer killed half-way
            raise RuntimeError("killed")
    assert target.read_text() == '{\n  "step": 1\n}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]
    (tmp_path / ".metrics.json.tmp").write_text("left by a SIGKILL")  # the fixed temporary name is reused
    jobs.atomic_write_text(target, "new")
    assert target.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json"]


def test_files_and_folders_written_atomically_follow_the_umask(tmp_path):
    mask = os.umask(0o022)
    os.umask(mask)
    file = jobs.atomic_write_text(tmp_path / "a.txt", "x")
    with jobs.atomic_folder(tmp_path / "dataset") as tmp:
        (tmp / "info.json").write_text("{}")
    assert stat.S_IMODE(file.stat().st_mode) == 0o666 & ~mask
    assert stat.S_IMODE((tmp_path / "dataset").stat().st_mode) == 0o777 & ~mask  # not mkdtemp's 0700
    assert (tmp_path / "dataset" / "info.json").is_file() and not (tmp_path / ".dataset.tmp").exists()


def test_a_settings_record_refuses_other_settings_and_names_each_difference(tmp_path):
    record = tmp_path / "run" / "settings.json"
    record.parent.mkdir()
    assert jobs.check_settings(record, {"k": 10, "cem": {"population": 200}}, holds="episodes planned",
                               remedy="pick another --out") is False  # written: a new folder
    assert jobs.check_settings(record, {"k": 10, "cem": {"population": 200}}, holds="episodes planned",
                               remedy="pick another --out") is True  # the same settings continue it
    with pytest.raises(jobs.SettingsMismatch) as info:
        jobs.check_settings(record, {"k": 20, "cem": {"population": 100}}, holds="episodes planned",
                            remedy="pick another --out")
    assert str(info.value) == (f"{record.parent} holds episodes planned with other settings (cem, k 10 there vs 20 "
                               f"now); pick another --out")
    assert info.value.differ == ["cem", "k"]
    record.write_text('{"k": 1')
    with pytest.raises(ValueError, match="unreadable \\(cut short\\?\\)"):
        jobs.check_settings(record, {"k": 1}, holds="x", remedy="y")


def test_the_resume_rule_and_setting_errors_name_settings_or_flags():
    import dataclasses

    @dataclasses.dataclass
    class Config:
        steps: int = 1
        lr: float = 0.1
        batch_size: int = 2

    resumed = jobs.resume_with(Config(), {"steps": 5}, ("steps",), run="runs/{odd}")
    assert resumed == Config(steps=5)
    with pytest.raises(jobs.SettingError) as info:
        jobs.resume_with(Config(), {"lr": 1.0, "batch_size": 4, "steps": 3}, ("steps",), run="runs/{odd}")
    assert str(info.value).startswith("resume runs/{odd} continues that run with its own settings; these cannot "
                                      "change on resume: batch_size, lr (allowed: steps)")
    assert info.value.with_flags().startswith("--resume runs/{odd} continues") and "--batch-size, --lr" in (
        info.value.with_flags())
    assert jobs.apply_preset(Config(lr=0.5, batch_size=64), {"batch_size": 2}) == Config(lr=0.5, batch_size=2)


def _square(x: int) -> int:
    jobs.report_progress(1)
    return x * x


@pytest.mark.parametrize("workers", [1, 2])
def test_the_pool_returns_in_order_and_reports_progress(workers):
    done = []
    out = list(jobs.map_in_processes(_square, [3, 1, 2], workers=workers, threads=0, on_progress=done.append))
    assert out == [9, 1, 4] and sum(done) == 3
