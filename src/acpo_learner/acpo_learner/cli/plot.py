"""``acpo-plot RUN_DIR...``: reward and cost learning curves as PNG.

Runs are grouped by (algorithm, task, algorithm config) read from each run's ``run.json``, so
seeds of one configuration form one group; each group is drawn as the mean over its runs with
a shaded ± one standard deviation band, against env steps. When one algorithm appears with
several configurations, each label names the settings in which they differ (e.g.
``acpo rho=0.1 lambda_lr=0.01``). The cost panel draws the cost limit. Writes ``--out``
(default ``curves.png``). Bad input ends in one line on stderr, exit status 2 (not a run
directory) or 1 (an unreadable ``run.json`` or ``metrics.jsonl``).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from acpo_learner.cli import errors
from acpo_learner.runner import RunDirError, read_metrics

GroupKey = tuple[str, str, tuple[tuple[str, str], ...]]  # (algorithm, task, config items)
#: Settings that change how a run is computed, not what it learns (float rounding at most):
#: runs differing only in these are one configuration.
EXECUTION_FIELDS = frozenset({"grad_backend", "torch_threads"})


def load_groups(run_dirs: list[str], metric_return: str, metric_cost: str):
    groups: dict[GroupKey, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = defaultdict(list)
    limits: dict[str, float] = {}
    for run_dir in run_dirs:
        meta_path = Path(run_dir) / "run.json"
        if not meta_path.exists():
            raise FileNotFoundError(f"{run_dir}: no run.json (not a run directory)")
        try:
            meta = json.loads(meta_path.read_text())
            task = meta["run"]["task"]
            config = meta["algorithm_config"]
            items = tuple(
                sorted((k, json.dumps(v)) for k, v in config.items() if k not in EXECUTION_FIELDS)
            )
            key = (meta["algorithm"], task, items)
            limit = float(config["cost_limit"][0])
        except (KeyError, TypeError, ValueError, IndexError) as err:
            raise RunDirError(f"{meta_path} is not a run description ({err!r})") from None
        records = read_metrics(run_dir)
        if not records:
            continue
        try:
            steps = np.array([r["train/env_steps"] for r in records])
            ret = np.array([r[metric_return] for r in records])
            cost = [r.get(metric_cost, r.get(metric_cost + "/0", np.nan)) for r in records]
        except KeyError as err:
            raise RunDirError(f"{run_dir}/metrics.jsonl: a record lacks {err}") from None
        groups[key].append((steps, ret, np.array(cost)))
        limits[task] = limit
    return groups, limits


def group_labels(keys: list[GroupKey]) -> dict[GroupKey, str]:
    """The algorithm's name, plus ``field=value`` for every config field in which groups of
    the same algorithm (on any task) differ."""
    labels = {}
    for key in keys:
        algo, _, items = key
        siblings = [dict(k[2]) for k in keys if k[0] == algo]
        own = dict(items)
        differing = [f for f in own if len({s.get(f) for s in siblings}) > 1]
        labels[key] = " ".join([algo, *(f"{f}={json.loads(own[f])}" for f in differing)])
    return labels


def main(argv: list[str] | None = None) -> int:
    prog = "acpo-plot"
    errors.show_warnings(prog)
    parser = errors.OneLineParser(prog=prog, description=__doc__.split("\n")[0])
    parser.add_argument("run_dirs", nargs="+", help="run directories (several seeds/algorithms)")
    parser.add_argument("--out", default="curves.png", help="output PNG file")
    parser.add_argument(
        "--window",
        action="store_true",
        help="plot the 50-episode window means instead of the current-epoch means",
    )
    args = parser.parse_args(argv)
    for run_dir in args.run_dirs:
        if not (Path(run_dir) / "run.json").is_file():
            parser.error(f"{run_dir}: not a run directory (no run.json)")
    try:
        return _plot(args)
    except Exception as error:
        status = errors.exit_status(error)
        if status is None:
            raise
        return errors.report(prog, error, status)


def _plot(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    suffix = "" if args.window else "_epoch"
    groups, limits = load_groups(args.run_dirs, f"episode/return{suffix}", f"episode/cost{suffix}")
    if not groups:
        print("acpo-plot: no metrics found in the given run directories", file=sys.stderr)
        return 1
    tasks = sorted({task for _, task, _ in groups})
    labels = group_labels(list(groups))
    fig, axes = plt.subplots(len(tasks), 2, figsize=(11, 3.6 * len(tasks)), squeeze=False)
    for row, task in enumerate(tasks):
        ax_ret, ax_cost = axes[row]
        for key, runs in sorted(groups.items()):
            if key[1] != task:
                continue
            n = min(len(steps) for steps, _, _ in runs)
            steps = runs[0][0][:n]
            for ax, idx in ((ax_ret, 1), (ax_cost, 2)):
                values = np.stack([run[idx][:n] for run in runs])
                mean, std = values.mean(0), values.std(0)
                (line,) = ax.plot(steps, mean, label=f"{labels[key]} ({len(runs)} seeds)")
                ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        ax_cost.axhline(limits[task], color="k", linestyle="--", linewidth=1, label="cost limit")
        ax_ret.set_title(f"{task}: episode return")
        ax_cost.set_title(f"{task}: episode cost")
        for ax in (ax_ret, ax_cost):
            ax.set_xlabel("env steps")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
