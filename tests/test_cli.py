"""The `liv` command, run in-process and (once) as the installed console script."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import open_liv
from open_liv.cli import main

from .conftest import requires_sim


def test_models_json(capsys):
    assert main(["models", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["arch"] for r in rows][:4] == ["RN50", "ViT-B-32", "tiny-rn", "tiny-vit"]
    assert {r["arch"]: r["image_size"] for r in rows}["RN50"] == 224
    assert all(r["embed_dim"] >= 256 for r in rows)


def test_convert_released_layout_to_model_directory(tmp_path, capsys):
    source = open_liv.create_model("tiny-rn", precision="fp32")
    path = tmp_path / "model.pt"
    torch.save({"liv": {f"module.model.{k}": v.half() for k, v in source.clip.state_dict().items()}}, path)
    assert main(["convert", "-p", str(path), "--arch", "tiny-rn", "-o", str(tmp_path / "out")]) == 0
    assert "wrote" in capsys.readouterr().out
    model = open_liv.create_model(tmp_path / "out", precision="fp32")
    assert torch.equal(model.clip.visual.conv1.weight, source.clip.visual.conv1.weight.half().float())


def test_convert_reports_errors_without_traceback(tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_text("not weights")
    assert main(["convert", "-p", str(bad), "--arch", "tiny-rn", "-o", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("liv: error:") and "bad.pt: not a checkpoint" in err


def test_similarity_on_real_epic_frames(epic_frames, capsys):
    chosen = [str(p) for p in epic_frames[::28]]
    assert main(["similarity", "--model", "tiny-rn",
                 *chosen, "--text", "open microwave", "close fridge", "--precision", "fp32"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 + len(chosen)
    printed = [[float(v) for v in line.split()[-2:]] for line in lines[1:]]
    from PIL import Image

    torch.manual_seed(0)  # the CLI's random initialisation (the autouse seed)
    model = open_liv.create_model("tiny-rn", precision="fp32")
    frames = [np.asarray(Image.open(p).convert("RGB")) for p in chosen]
    with torch.inference_mode():
        expected = model.similarity(model.encode_image(frames)[:, None], model.encode_text(["open microwave",
                                                                                         "close fridge"])[None])
    np.testing.assert_allclose(printed, expected.numpy(), atol=1e-4)


def test_console_script_is_installed():
    script = Path(sys.executable).parent / "liv"
    result = subprocess.run([str(script), "models"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "tiny-rn" in result.stdout


WITHOUT_SIM = "import sys\nfor name in ('gymnasium', 'metaworld', 'mujoco'):\n    sys.modules[name] = None\n"

# The commands of the three tests below, run in ONE fresh `python` that hides the [sim] extra (each fresh
# process costs a torch import): each command's exit code, stdout and stderr (or its traceback) are recorded
# by name, and each test asserts on its own commands. A step that fails does not stop the next ones.
NO_SIM_STEPS = r"""
import contextlib, io, json, traceback

def step(name, run):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:  # the exit status `sys.exit(run())` would give, as a process of its own
            code = run()
        except SystemExit as e:  # tyro's --help; `SystemExit("message")`, which Python prints to stderr
            code = e.code
            if code is not None and not isinstance(code, int):
                print(code, file=sys.stderr)
        except BaseException:
            code = 1
            traceback.print_exc()
    code = 0 if code is None else code if isinstance(code, int) else 1
    results[name] = {"returncode": int(code), "stdout": out.getvalue(), "stderr": err.getvalue()}
    with open(sys.argv[2], "w") as f:  # after every step: a crash later keeps what ran
        json.dump(results, f)

def cli(*args):
    from open_liv.cli import main
    return lambda: main(list(args))

def relabel():  # the policy package and the placement table import without MetaWorld too
    import open_liv.envs.placements  # noqa: F401
    import open_liv.policy  # noqa: F401
    return cli("relabel", "--model", "tiny-rn", "--data", data, "--text-from-task", "--out", tmp + "/r.parquet")()

def collect():
    import pytest
    return pytest.main(["--collect-only", "-q", "-p", "no:cacheprovider", "tests"])

results, tmp = {}, sys.argv[1]
data = tmp + "/d"
step("eval-reward", cli("eval-reward", "--model", "tiny-rn", "--data", data, "--out", tmp + "/e"))
step("demos", cli("demos", "metaworld", "--out", tmp + "/x"))
step("relabel", relabel)
step("bc-train-help", cli("bc", "train", "--help"))
step("collect", collect)
"""


def run_python(code: str, *args, timeout=300):
    return subprocess.run([sys.executable, "-c", WITHOUT_SIM + code, *args], capture_output=True, text=True,
                          timeout=timeout, cwd=Path(__file__).resolve().parents[1])


@pytest.fixture(scope="module")
def without_sim(tmp_path_factory):
    """{step: {returncode, stdout, stderr}} of NO_SIM_STEPS, run once in a process without the [sim] extra."""
    from .factories import write_lerobot_v3

    tmp = tmp_path_factory.mktemp("no-sim")
    write_lerobot_v3(tmp / "d", [6, 7], ["open the drawer", "press the button"], success=[True, False])
    result = run_python(NO_SIM_STEPS, str(tmp), str(tmp / "steps.json"), timeout=600)
    steps = json.loads((tmp / "steps.json").read_text()) if (tmp / "steps.json").is_file() else {}
    return tmp, steps, result.stdout[-3000:] + result.stderr[-3000:]


def _step(without_sim, name):
    _, steps, output = without_sim
    assert name in steps, f"the no-sim process did not get to {name!r}: {output}"
    return steps[name]


def test_eval_reward_works_without_the_sim_extra(without_sim):
    tmp = without_sim[0]
    result = _step(without_sim, "eval-reward")
    assert result["returncode"] == 0, result["stderr"]
    assert (tmp / "e" / "metrics.json").is_file()
    demos = _step(without_sim, "demos")
    assert demos["returncode"] == 1 and "pip install 'open-liv[sim]'" in demos["stderr"]


def test_relabel_and_the_policy_package_work_without_the_sim_extra(without_sim):
    """Only `liv bc eval` and the simulator commands need MetaWorld; the placement table imports without it."""
    tmp = without_sim[0]
    result = _step(without_sim, "relabel")
    assert result["returncode"] == 0, result["stderr"]
    assert (tmp / "r.parquet").is_file()
    help_text = _step(without_sim, "bc-train-help")
    assert help_text["returncode"] == 0 and "--task-encoding" in help_text["stdout"], help_text["stderr"]


def test_collection_without_the_sim_extra_skips_cleanly(without_sim):
    result = _step(without_sim, "collect")
    assert result["returncode"] == 0, result["stdout"][-3000:] + result["stderr"][-3000:]
    assert "error" not in result["stdout"].lower().split("\n")[-2]


def test_unknown_commands_exit_2(capsys):
    import pytest

    with pytest.raises(SystemExit) as info:
        main(["nosuch", "--help"])
    assert info.value.code == 2 and "unknown command 'nosuch'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        main(["data", "nosuch"])
    assert info.value.code == 2 and "liv data: unknown command 'nosuch'" in capsys.readouterr().err


def test_output_folders_are_checked_before_any_work(tmp_path, capsys):
    from .factories import write_lerobot_v3

    write_lerobot_v3(tmp_path / "d", [6, 7], ["a", "b"])
    (tmp_path / "file").write_text("x")
    for command in (["eval-reward", "--data", str(tmp_path / "d")], ["embed", "--data", str(tmp_path / "d")],
                    ["reward", "--video", str(tmp_path / "missing.mp4"), "--text", "push"]):
        command = [*command, "--model", "tiny-rn"]
        assert main([*command, "--out", str(tmp_path / "file")]) == 1
        assert "--out " + str(tmp_path / "file") + ": is a file" in capsys.readouterr().err
        assert main([*command, "--out", "/proc/open-liv-no-such/out"]) == 1
        assert "cannot write there" in capsys.readouterr().err


@requires_sim
def test_demos_refuse_settings_that_make_no_dataset(tmp_path, capsys):
    assert main(["demos", "metaworld", "--out", str(tmp_path / "d"), "--size", "0"]) == 1
    assert "--size must be >= 1; got 0" in capsys.readouterr().err
    assert main(["demos", "metaworld", "--out", str(tmp_path / "d"), "--episodes", "0"]) == 1
    assert "nothing to write" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_frame_offset_applies_to_epic_only(tmp_path, capsys):
    from .factories import write_manifest

    write_manifest(tmp_path / "m", [5, 6], ["a", "b"])
    assert main(["eval-reward", "--model", "tiny-rn", "--data", str(tmp_path / "m"), "--frame-offset", "1",
                 "--out", str(tmp_path / "e")]) == 1
    assert "frame_offset= applies to EPIC-KITCHENS datasets only" in capsys.readouterr().err


def test_model_arguments_are_one_group_in_every_command_that_encodes(capsys):
    import pytest

    for command in ("reward", "eval-reward", "embed", "similarity", "report", "relabel"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        out = capsys.readouterr().out
        for flag in ("--model", "--pretrained", "--allow-torchscript", "--precision", "--backend", "--strict-text"):
            assert flag in out, (command, flag)


def _all_commands():
    from open_liv.cli import _COMMANDS

    names = []
    for name, entry in _COMMANDS.items():
        names += [[name, sub] for sub in entry] if isinstance(entry, dict) else [[name]]
    return names + [["train"]]


def test_every_help_shows_required_flags_as_required_and_no_none(capsys):
    """tyro writes an `Optional[X] = None` flag as `--flag {None}|X ... (default: None)`, which reads as if
    None were a value to type; a required flag (bc train --data) then looks optional."""
    import re

    import pytest

    commands = _all_commands()
    assert ["bc", "train"] in commands and ["plan"] in commands and len(commands) >= 15
    for command in commands:
        with pytest.raises(SystemExit):
            main([*command, "--help"])
        out = capsys.readouterr().out
        text = re.sub(r"[│╭╮╰╯─]", " ", out)
        assert "{None}|" not in out and "(default: None)" not in " ".join(text.split()), (command, out)
        assert "usage:" in out
    with pytest.raises(SystemExit):
        main(["bc", "train", "--help"])
    out = " ".join(re.sub(r"[│╭╮╰╯─]", " ", capsys.readouterr().out).split())
    assert "--data PATH Demo dataset" in out and "Required unless --resume" in out
