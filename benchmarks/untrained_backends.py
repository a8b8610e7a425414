"""The same untrained model scored with each inference backend: its value curves are nearly flat, so
rank metrics (VOC, success AUC) follow the backends' rounding noise. A check, not a benchmark of speed.

    python benchmarks/untrained_backends.py --data runs/quickstart/data/heldout
"""

import argparse

import torch

from open_liv.data import open_dataset
from open_liv.evaluation import evaluate_dataset
from open_liv.model import create_model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="a held-out split")
    parser.add_argument("--arch", default="tiny-rn")
    parser.add_argument("--seed", type=int, default=0, help="the initialisation (the quickstart's: its seed)")
    parser.add_argument("--backends", nargs="+", default=["torch", "openvino"])
    args = parser.parse_args()
    data = open_dataset(args.data)
    for backend in args.backends:
        torch.manual_seed(args.seed)
        metrics = evaluate_dataset(create_model(args.arch, backend=backend), data, progress=False)
        print(backend, " ".join(f"{k} {metrics[k]:.3f}" for k in ("voc_text", "voc_image", "goal_accuracy",
                                                                  "success_auc")), flush=True)


if __name__ == "__main__":
    main()
