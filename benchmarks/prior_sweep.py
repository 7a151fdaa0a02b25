"""Body-flow configurations on the held-out trials (how the shipped configuration was chosen).

    .venv/bin/python benchmarks/prior_sweep.py --noise 0.05 --hidden 64 64 --epochs 20 [--weight-decay 1e-2]

Trains only the body flow (K = 6 coupling layers) on the training trials of
``../shared/data/cmu_bvh_samples`` (split by trial, 20 %, seed 0) and prints the held-out and
training log-likelihoods and the held-out curve (mean NLL per epoch).
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import torch

os.environ.setdefault("HOLOCAP_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".cache"))

from holocap.model import HumanModel  # noqa: E402
from holocap.prior.flow import FlowConfig, FlowDensity, train_flow  # noqa: E402
from holocap.prior.representation import body_features, body_skeleton  # noqa: E402
from holocap.prior.train import build_data  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path("../shared/data/cmu_bvh_samples"))
    parser.add_argument("--noise", type=float, default=0.05)
    parser.add_argument("--hidden", type=int, nargs="+", default=[64, 64])
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--transforms", type=int, default=6)
    parser.add_argument("--weight-decay", type=float, default=1e-2)
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = HumanModel()
    data = build_data(model, args.data, hand_count=10)
    skeleton = body_skeleton(model)
    with torch.no_grad():
        q_train = body_features(skeleton, **data.body_train)
        q_held = body_features(skeleton, **data.body_held_out)
    density = FlowDensity(skeleton, FlowConfig(args.transforms, tuple(args.hidden), args.noise))
    started = time.time()
    history = train_flow(density, q_train, args.epochs, q_val=q_held, weight_decay=args.weight_decay)
    with torch.no_grad():
        held, train = density.log_prob_q(q_held), density.log_prob_q(q_train)
    print(f"noise {args.noise}, hidden {args.hidden}, {args.epochs} epochs, {time.time() - started:.0f} s: "
          f"held-out mean {held.mean():.1f} median {held.median():.1f}; train median {train.median():.1f}")
    print("held-out NLL per epoch:", [round(v) for v in history["val_nll"]])


if __name__ == "__main__":
    main()
