"""How much results vary over re-trainings (the paper: runs "converge to different local optima"):
a per-seed table of every metric of one configuration, its spread over seeds (mean, std, min, max,
range, coefficient of variation) and the per-seed validation-loss curves of each training stage.

    python experiments/seed_variance.py --quick --out runs/table1       # reuses table1's MFCC run
    python experiments/seed_variance.py --data DATA --layout takeuchi --out runs/table1 --seeds 10

Writes OUT/seed_variance.md, OUT/seed_variance.csv (one row per seed, then the spread rows),
OUT/seed_variance.png (validation loss per seed and stage from W/metrics.jsonl, per-seed APE and
jerk) and OUT/seed_variance_runs.json.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
from common import FEATURE_LABELS, fmt  # noqa: E402

from gesture_jax import config as config_lib  # noqa: E402
from gesture_jax.fileio import write_text  # noqa: E402

SPREAD = ("mean", "std", "min", "max", "range", "cv")


def build_parser():
    p = common.build_parser(__doc__.split("\n\n")[0])
    p.add_argument("--model", choices=config_lib.MODELS, default="proposed")
    p.add_argument("--features", choices=config_lib.FEATURE_KINDS, default="mfcc")
    p.add_argument(
        "--code-size", type=int, default=None, help="DAE code size (default: the config's)"
    )
    return p


def read_losses(workdir: Path) -> dict[str, dict[str, np.ndarray]]:
    """Per stage: ``epoch`` (E,), ``train`` and ``dev`` (seeds, E) from ``W/metrics.jsonl``."""
    stages: dict[str, list[dict]] = {}
    for line in (workdir / "metrics.jsonl").read_text().splitlines():
        if line.strip():
            entry = json.loads(line)
            stages.setdefault(entry["stage"], []).append(entry)
    out = {}
    for name, entries in stages.items():
        entries.sort(key=lambda e: e["epoch"])
        out[name] = {
            "epoch": np.asarray([e["epoch"] for e in entries]),
            "train": np.asarray([e["train_loss"] for e in entries], dtype=np.float64).T,
            "dev": np.asarray([e["dev_loss"] for e in entries], dtype=np.float64).T,
        }
    return out


def per_seed_table(run: common.EvaluatedRun, losses: dict) -> tuple[list[str], list[dict]]:
    """Columns and one row per seed: evaluation metrics, FGD / beat alignment, best validation
    loss."""
    rep = run.report
    metric_keys = list(rep["per_seed"][0].keys())
    rows = [
        {"seed": s, **{k: float(v) for k, v in row.items()}}
        for s, row in zip(rep["seeds"], rep["per_seed"])
    ]
    extra = []
    if rep.get("fgd", {}).get("feature_space", {}).get("per_seed"):
        extra += [
            ("fgd", rep["fgd"]["feature_space"]["per_seed"]),
            ("fgd_raw", rep["fgd"]["raw"]["per_seed"]),
        ]
    if rep.get("beat_alignment", {}).get("per_seed"):
        extra.append(("beat_alignment", rep["beat_alignment"]["per_seed"]))
    for stage, c in losses.items():
        extra.append((f"{stage}_best_dev_loss", np.nanmin(c["dev"], axis=1).tolist()))
        extra.append((f"{stage}_best_epoch", (c["epoch"][np.nanargmin(c["dev"], axis=1)]).tolist()))
    for key, values in extra:
        for row, v in zip(rows, values):
            row[key] = float(v)
    return ["seed"] + metric_keys + [k for k, _ in extra], rows


def spread(columns: list[str], rows: list[dict]) -> list[dict]:
    out = []
    for stat in SPREAD:
        row = {"seed": stat}
        for k in columns[1:]:
            v = np.asarray([r[k] for r in rows], dtype=np.float64)
            mean = float(v.mean())
            std = float(v.std(ddof=1)) if len(v) > 1 else 0.0
            row[k] = {
                "mean": mean,
                "std": std,
                "min": float(v.min()),
                "max": float(v.max()),
                "range": float(v.max() - v.min()),
                "cv": std / abs(mean) if mean != 0 else float("nan"),
            }[stat]
        out.append(row)
    return out


def markdown(
    run: common.EvaluatedRun, columns: list[str], rows: list[dict], stats: list[dict], header: str
) -> str:
    what = f"{run.model} ({FEATURE_LABELS[run.features]}" + (
        f", code {run.code_size})" if run.code_size else ")"
    )
    digits = lambda k: (
        0 if k.endswith("best_epoch") else (4 if "loss" in k or k == "beat_alignment" else 3)
    )
    per_seed = common.markdown(
        columns, [[r["seed"]] + [fmt(r[k], digits(k)) for k in columns[1:]] for r in rows]
    )
    # the spread, transposed: one line per metric
    spread_rows = [
        [k] + [fmt(s[k], 3 if s["seed"] == "cv" else digits(k)) for s in stats] for k in columns[1:]
    ]
    spread_table = common.markdown(
        ["metric", "mean", "std", "min", "max", "range", "CV (std/mean)"], spread_rows
    )
    ape = next(s for s in stats if s["seed"] == "range")["ape"]
    static = run.report["static_mean_pose"]["ape"]
    return "\n".join(
        [
            f"# Seed variance: {what}, {len(rows)} re-trainings",
            "",
            header,
            "",
            "Seeds differ only in their PRNG key (initial weights, shuffling, dropout, DAE noise); "
            "the data, "
            "split and config are the same. std uses ddof = 1. Units: APE/MAE cm; "
            "acceleration/jerk per "
            "frame (`*_fps`: per second); losses are each stage's validation MSE.",
            "",
            "## Per seed",
            "",
            per_seed,
            "",
            "## Spread over seeds",
            "",
            spread_table,
            "",
            f"The APE range over seeds is {fmt(ape)} cm (static mean pose APE {fmt(static)} cm). "
            "The paper reports "
            "standard deviations of 0.1-0.4 cm APE over five re-trainings and notes that runs "
            "converge to different "
            "local optima depending on the random initial weights.",
            "",
        ]
    )


def plot(path: Path, run: common.EvaluatedRun, losses: dict, rows: list[dict]) -> None:
    plt = common.pyplot()
    n = len(losses) + 1
    fig, axes = plt.subplots(1, n, figsize=(4.8 * n, 3.8))
    for ax, (stage, c) in zip(axes, losses.items()):
        for s in range(c["dev"].shape[0]):
            ax.plot(
                c["epoch"], c["dev"][s], color=f"C{s % 10}", label=f"seed {rows[s]['seed']} dev"
            )
            ax.plot(c["epoch"], c["train"][s], color=f"C{s % 10}", alpha=0.35, linestyle=":")
        ax.set(
            title=f"{stage}: validation loss per seed (dotted: train)", xlabel="epoch", ylabel="MSE"
        )
        if np.all(c["dev"][np.isfinite(c["dev"])] > 0):
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    ax = axes[-1]
    seeds = [r["seed"] for r in rows]
    ax.plot(seeds, [r["ape"] for r in rows], "o", color="C3", label="APE (cm)")
    ax.axhline(
        run.report["static_mean_pose"]["ape"],
        color="gray",
        linestyle=":",
        label="static mean pose APE",
    )
    ax.set(title="per-seed test metrics", xlabel="seed index", ylabel="APE (cm)")
    ax.set_xticks(seeds)
    twin = ax.twinx()
    twin.plot(seeds, [r["jerk"] for r in rows], "s", color="C0", label="jerk (cm/frame³)")
    twin.set_ylabel("jerk (cm/frame³)")
    lines = ax.get_legend_handles_labels(), twin.get_legend_handles_labels()
    ax.legend(lines[0][0] + lines[1][0], lines[0][1] + lines[1][1], fontsize=7)
    fig.tight_layout()
    common.save_figure(fig, path)


def main(argv: Sequence[str] | None = None) -> dict:
    args, overrides = common.parse_args(build_parser(), argv)
    exp = common.Experiment("seed_variance", args, overrides)
    run = exp.train_and_evaluate(
        args.model, args.features, code_size=args.code_size if args.model == "proposed" else None
    )
    losses = read_losses(run.workdir)
    columns, rows = per_seed_table(run, losses)
    stats = spread(columns, rows)
    text = markdown(run, columns, rows, stats, exp.header())
    write_text(exp.results / "seed_variance.md", text)
    common.write_csv(exp.results / "seed_variance.csv", columns, rows + stats)
    plot(exp.results / "seed_variance.png", run, losses, rows)
    common.write_runs_index(exp, "seed_variance", [run])
    print(text)
    for name in ("seed_variance.md", "seed_variance.csv", "seed_variance.png"):
        print(f"wrote {exp.results / name}")
    return {"columns": columns, "rows": rows, "spread": stats}


if __name__ == "__main__":
    sys.exit(common.main_wrapper(main))
