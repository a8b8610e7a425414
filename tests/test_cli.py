"""The `liv` command, run in-process and (once) as the installed console script."""

import json
import subprocess
import sys
from pathlib import Path

import torch

import open_liv
from open_liv.cli import main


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
    assert main(["similarity", *chosen, "--text", "open microwave", "close fridge"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1 + len(chosen)
    values = [float(v) for v in lines[1].split()[-2:]]
    assert all(-1.0 <= v <= 1.0 for v in values)


def test_console_script_is_installed():
    script = Path(sys.executable).parent / "liv"
    result = subprocess.run([str(script), "models"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "tiny-rn" in result.stdout
