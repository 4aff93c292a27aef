"""The paper's Fig. 4: motion-statistics histograms per speech-feature kind against the
ground truth, for all joints, the hands (LeftHand + RightHand) and the shoulders; relative
frequency in %, in cm/s (per-frame values × 20 fps), the hands cropped at 15 cm/s as in the
paper, generated histograms averaged over seeds; plus Hellinger distances to the ground truth
per kind and group.

    python experiments/fig4_histograms.py --quick --out runs/table1     # reuses table1's runs
    python experiments/fig4_histograms.py --data DATA --layout takeuchi --out runs/table1

The authors' plotting code histograms the speed ‖Δx‖ (the default, ``--quantity speed``); the
paper's caption speaks of acceleration (``--quantity acceleration`` plots ‖Δ²x‖ in cm/s²).
Writes OUT/fig4.png, OUT/fig4.md, OUT/fig4.csv (Hellinger distances for both quantities) and
OUT/fig4_runs.json; one work directory per run (shared with table1_features.py under the same OUT).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
from common import FEATURE_LABELS, pm  # noqa: E402

from gesture_jax import audio  # noqa: E402
from gesture_jax import config as config_lib
from gesture_jax.fileio import write_text  # noqa: E402

GROUPS = ("all", "hands", "shoulders")
QUANTITIES = ("speed", "acceleration")
HAND_CROP_CM_S = 15.0  # the paper's hand plot stops at 15 cm/s
PALETTE = (
    "C0",
    "C2",
    "C3",
    "C4",
    "C5",
    "C6",
    "C8",
    "C9",
    "C7",
)  # C1 (orange, dashed) is the baseline
CSV_COLUMNS = (
    "model",
    "features",
    "label",
    "quantity",
    "group",
    "hellinger_mean",
    "hellinger_std",
    "seeds",
    "workdir",
)


def build_parser():
    p = common.build_parser(__doc__.split("\n\n")[0])
    common.add_comparison_flags(
        p,
        list(config_lib.FEATURE_KINDS),
        "comma-separated feature kinds of the proposed model (default: all seven)",
        "histograms",
    )
    p.add_argument(
        "--quantity", choices=QUANTITIES, default="speed", help="what the figure histograms"
    )
    return p


def label(run: common.EvaluatedRun) -> str:
    return (
        f"Baseline ({FEATURE_LABELS[run.features]})"
        if run.model == "baseline"
        else FEATURE_LABELS[run.features]
    )


def relative(counts) -> np.ndarray:
    counts = np.asarray(counts, dtype=np.float64)
    total = counts.sum()
    return 100.0 * counts / total if total > 0 else counts


def curves(run: common.EvaluatedRun, quantity: str, fps: float) -> tuple[np.ndarray, dict, dict]:
    """(bin centres in cm/s or cm/s², ground-truth %, generated % averaged over seeds) per group."""
    hist = run.report["histograms"]
    order = 1 if quantity == "speed" else 2
    edges = np.asarray(hist["edges_cm_per_frame"], dtype=np.float64) * fps**order
    centres = (edges[:-1] + edges[1:]) / 2
    truth = {g: relative(v) for g, v in hist[quantity]["ground_truth"].items()}
    generated = {g: relative(v) for g, v in hist[quantity]["generated_mean"].items()}
    return centres, truth, generated


def hellinger_rows(runs: list[common.EvaluatedRun]) -> list[dict]:
    out = []
    for r in runs:
        for q in QUANTITIES:
            for g in GROUPS:
                h = r.report.get("hellinger", {}).get(f"{q}_{g}")
                if h is None:
                    continue
                out.append(
                    {
                        "model": r.model,
                        "features": r.features,
                        "label": label(r),
                        "quantity": q,
                        "group": g,
                        "hellinger_mean": h["mean"],
                        "hellinger_std": h["std"],
                        "seeds": len(r.report["seeds"]),
                        "workdir": str(r.workdir),
                    }
                )
    return out


def markdown(runs: list[common.EvaluatedRun], table: list[dict], header: str) -> str:
    parts = [
        "# Fig. 4: motion statistics per speech feature vs ground truth",
        "",
        header,
        "",
        "Hellinger distance sqrt(1 − Σ sqrt(p q)) between each seed's histogram and the ground "
        "truth's (per-frame bins of 0.05 cm/frame up to 1 cm/frame, i.e. 1 cm/s up to 20 cm/s for "
        "speed), mean ± std over seeds; 0 = identical distributions, 1 = disjoint. Lower is "
        "better.",
        "",
    ]
    for q in QUANTITIES:
        body = []
        for r in runs:
            cells = [label(r)]
            for g in GROUPS:
                row = next(
                    (
                        t
                        for t in table
                        if t["quantity"] == q and t["group"] == g and t["workdir"] == str(r.workdir)
                    ),
                    None,
                )
                cells.append(pm(row["hellinger_mean"], row["hellinger_std"], 3) if row else "–")
            body.append(cells)
        parts += [
            f"## {q}",
            "",
            common.markdown(["model / feature"] + [f"{g}" for g in GROUPS], body),
            "",
        ]
    return "\n".join(parts)


def plot(path: Path, runs: list[common.EvaluatedRun], quantity: str, fps: float) -> None:
    plt = common.pyplot()
    fig, axes = plt.subplots(1, len(GROUPS), figsize=(5.0 * len(GROUPS), 3.9))
    unit = "cm/s" if quantity == "speed" else "cm/s²"
    for ax, group in zip(axes, GROUPS):
        truth_drawn = False
        for i, r in enumerate(runs):
            centres, truth, generated = curves(r, quantity, fps)
            if group not in generated:
                continue
            if not truth_drawn:
                ax.plot(centres, truth[group], color="k", linewidth=2.2, label="ground truth")
                truth_drawn = True
            style = (
                dict(color="C1", linestyle="--")
                if r.model == "baseline"
                else dict(color=PALETTE[i % len(PALETTE)])
            )
            ax.plot(centres, generated[group], linewidth=1.3, label=label(r), **style)
        if quantity == "speed" and group == "hands":
            ax.set_xlim(0, HAND_CROP_CM_S)
        else:
            ax.set_xlim(left=0)
        ax.set(
            title=f"{quantity}: {group}" + (" (LeftHand + RightHand)" if group == "hands" else ""),
            xlabel=f"{quantity} ({unit})",
            ylabel="relative frequency (%)",
        )
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    common.save_figure(fig, path)


def main(argv: Sequence[str] | None = None) -> list[dict]:
    args, overrides = common.parse_args(build_parser(), argv)
    exp = common.Experiment("fig4", args, overrides)
    runs = [exp.train_and_evaluate("proposed", kind) for kind in args.features]
    if args.baseline:
        runs.append(exp.train_and_evaluate("baseline", "mfcc"))
    fps = float(audio.FPS)
    table = hellinger_rows(runs)
    text = markdown(runs, table, exp.header())
    write_text(exp.results / "fig4.md", text)
    common.write_csv(exp.results / "fig4.csv", CSV_COLUMNS, table)
    plot(exp.results / "fig4.png", runs, args.quantity, fps)
    common.write_runs_index(exp, "fig4", runs)
    print(text)
    for name in ("fig4.md", "fig4.csv", "fig4.png"):
        print(f"wrote {exp.results / name}")
    return table


if __name__ == "__main__":
    sys.exit(common.main_wrapper(main))
