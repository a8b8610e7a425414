"""ONNX Runtime probe: the RN50 image tower (BatchNorm folded) on onnxruntime's CPU provider, fp32.

Not a backend of open-liv: the issue adds ONNX Runtime only if it beats torch.compile and OpenVINO
(benchmarks/RESULTS.md, "Inference backends"). Needs `pip install onnxruntime onnx` (not a dependency).

    python benchmarks/probe_onnxruntime.py
"""

import copy
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

import open_liv
from open_liv.backends import fold_batchnorm


def main() -> None:
    torch.manual_seed(0)
    model = open_liv.create_model("RN50", precision="fp32", backend="torch")
    tower = fold_batchnorm(copy.deepcopy(model.clip.visual).eval())
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "rn50.onnx"
        torch.onnx.export(tower, torch.zeros(1, 3, 224, 224), str(path), input_names=["x"], output_names=["z"],
                          dynamic_axes={"x": {0: "batch"}}, opset_version=17, dynamo=False)
        options = ort.SessionOptions()
        options.intra_op_num_threads = torch.get_num_threads()
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        for batch in (1, 64):
            x = np.random.default_rng(0).standard_normal((batch, 3, 224, 224)).astype(np.float32)
            session.run(None, {"x": x})  # warm-up
            best = float("inf")
            for _ in range(3):
                start = time.perf_counter()
                session.run(None, {"x": x})
                best = min(best, time.perf_counter() - start)
            print(f"onnxruntime {ort.__version__} fp32, RN50 224 px, batch {batch}: {batch / best:.1f} frames/s "
                  f"(best of 3)")


if __name__ == "__main__":
    main()
