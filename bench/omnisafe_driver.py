"""Times one OmniSafe 0.5.0 on-policy training run; run it with an OmniSafe venv's python.

This file imports only OmniSafe and the standard library (never this project), so that
``bench/vs_omnisafe.py`` can start it in a separate virtual environment. It trains with
OmniSafe's own defaults for the algorithm (``configs/on-policy/<ALGO>.yaml``: 1 env, 20 000
steps per epoch, the algorithm's passes and minibatch) through the public ``omnisafe.Agent``
API, with logging to TensorBoard/W&B and model saving switched off, and writes one JSON
object: the wall time of ``learn()`` (construction excluded), env steps, per-epoch rollout
and update times and policy passes (``Train/StopIter``) from OmniSafe's ``progress.csv``, and
the process's peak RSS.

    VENV/bin/python bench/omnisafe_driver.py PPOLag SafetyHalfCheetahVelocity-v1 \
        --epochs 1 --out omnisafe.json
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import resource
import sys
import tempfile
import time
import warnings


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("algo", help="OmniSafe algorithm name (PPOLag, CPO, FOCOPS, ...)")
    parser.add_argument("env_id")
    parser.add_argument("--epochs", type=int, default=1)
    parser.add_argument("--steps-per-epoch", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-kl-stop", action="store_true", help="run every pass")
    parser.add_argument("--out", required=True, help="JSON result file")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    import omnisafe
    import torch

    log_dir = tempfile.mkdtemp(prefix="omnisafe-bench-")
    algo_cfgs: dict = {"steps_per_epoch": args.steps_per_epoch}
    if args.no_kl_stop:
        algo_cfgs["kl_early_stop"] = False
    cfgs = {
        "seed": args.seed,
        "train_cfgs": {
            "device": "cpu",
            "torch_threads": 1,
            "vector_env_nums": 1,
            "parallel": 1,
            "total_steps": args.epochs * args.steps_per_epoch,
        },
        "algo_cfgs": algo_cfgs,
        "logger_cfgs": {
            "use_wandb": False,
            "use_tensorboard": False,
            "save_model_freq": 10**9,
            "log_dir": log_dir,
        },
    }
    agent = omnisafe.Agent(args.algo, args.env_id, custom_cfgs=cfgs)
    start = time.perf_counter()
    agent.learn()
    learn_s = time.perf_counter() - start
    rows: list[dict[str, str]] = []
    for root, _, files in os.walk(log_dir):
        if "progress.csv" in files:
            with open(os.path.join(root, "progress.csv")) as f:
                rows = list(csv.DictReader(f))

    def column(key: str) -> list[float]:
        return [float(r[key]) for r in rows if r.get(key) not in (None, "", "nan")]

    steps = args.epochs * args.steps_per_epoch
    result = {
        "library": "omnisafe",
        "version": omnisafe.__version__,
        "torch": torch.__version__,
        "python": sys.version.split()[0],
        "algo": args.algo,
        "task": args.env_id,
        "epochs": args.epochs,
        "env_steps": steps,
        "train_s": learn_s,
        "steps_per_s": steps / learn_s,
        "epoch_s": column("Time/Epoch"),
        "rollout_s": column("Time/Rollout"),
        "update_s": column("Time/Update"),
        "passes": column("Train/StopIter"),
        "ep_ret": column("Metrics/EpRet"),
        "ep_cost": column("Metrics/EpCost"),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "torch_threads": torch.get_num_threads(),
    }
    with open(args.out, "w") as f:
        json.dump(result, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
