"""The paper's Fig. 3: APE and jerk of the proposed model against the DAE code size (the learned
motion representation's dimensionality), with the baseline as a horizontal line and its ± std band
and the ground-truth jerk as a line.

    python experiments/fig3_code_size.py --quick --out runs/fig3
    python experiments/fig3_code_size.py --data DATA --layout takeuchi --out runs/fig3 \
        --sizes 8,16,32,64,128,192,256,325,384

Writes OUT/fig3.png, OUT/fig3.md, OUT/fig3.csv and OUT/fig3_runs.json; one work directory per run.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
from common import FEATURE_LABELS, PAPER_FIG3, pm  # noqa: E402

from gesture_jax.fileio import write_text  # noqa: E402

FULL_SIZES = (8, 16, 32, 64, 128, 192, 256, 325, 384)
QUICK_SIZES = (
    8,
    40,
    128,
)  # 40 is the smoke config's own size, so it shares table1's quick MFCC run
CSV_COLUMNS = (
    "row",
    "model",
    "features",
    "code_size",
    "seeds",
    *common.metric_columns("ape", "mae", "acceleration", "jerk"),
    "workdir",
)


def build_parser():
    p = common.build_parser(__doc__.split("\n\n")[0])
    p.add_argument(
        "--sizes",
        type=lambda t: common.int_list(t, "--sizes"),
        default=None,
        help=f"comma-separated code sizes (default {','.join(map(str, FULL_SIZES))}; "
        f"with --quick {','.join(map(str, QUICK_SIZES))})",
    )
    common.add_comparison_flags(
        p, ["mfcc"], "the speech-feature kind of every run (default mfcc, as the paper)", "line"
    )
    return p


def _row(run: common.EvaluatedRun, label: str) -> dict:
    rep = run.report
    row = {
        "row": label,
        "model": run.model,
        "features": run.features,
        "code_size": run.code_size,
        "seeds": len(rep["seeds"]),
        "workdir": str(run.workdir),
    }
    for k in common.METRICS:
        row[f"{k}_mean"], row[f"{k}_std"] = rep["mean"][k], rep["std"][k]
    return row


def rows(sweep: list[common.EvaluatedRun], baseline: common.EvaluatedRun | None) -> list[dict]:
    table = [_row(r, f"proposed, code {r.code_size}") for r in sweep]
    if baseline is not None:
        table.append(_row(baseline, f"baseline ({FEATURE_LABELS[baseline.features]})"))
    first = sweep[0].report
    s, g = first["static_mean_pose"], first["ground_truth"]
    table.append(
        {
            "row": "static mean pose",
            "model": "static",
            "ape_mean": s["ape"],
            "mae_mean": s["mae"],
            "acceleration_mean": 0.0,
            "jerk_mean": 0.0,
        }
    )
    table.append(
        {
            "row": "ground truth",
            "model": "ground_truth",
            "ape_mean": 0.0,
            "mae_mean": 0.0,
            "acceleration_mean": g["acceleration"],
            "jerk_mean": g["jerk"],
        }
    )
    return table


def markdown(table: list[dict], header: str, motion_dim: int | None) -> str:
    heads = [
        "run",
        "code size",
        "seeds",
        "APE (cm)",
        "MAE (cm)",
        "acceleration (cm/frame²)",
        "jerk (cm/frame³)",
    ]
    body = [
        [r["row"], r.get("code_size") or "–", r.get("seeds") or "–"]
        + [pm(r.get(f"{k}_mean"), r.get(f"{k}_std")) for k in common.METRICS]
        for r in table
    ]
    sweep = [r for r in table if r["model"] == "proposed"]
    best = min(sweep, key=lambda r: r["ape_mean"])
    b_ape, b_jerk = PAPER_FIG3["baseline_ape"], PAPER_FIG3["baseline_jerk"]
    return "\n".join(
        [
            "# Fig. 3: DAE code size (mean ± std over re-trainings)",
            "",
            header,
            "",
            common.markdown(heads, body),
            "",
            f"Lowest APE here: code size {best['code_size']} "
            f"({pm(best['ape_mean'], best['ape_std'])} cm)"
            + (f"; motion dimensionality (pos + vel) {motion_dim}." if motion_dim else "."),
            "",
            "The paper (Takeuchi data, MFCC): code size "
            f"{PAPER_FIG3['best_code_size']} best (of < {PAPER_FIG3['motion_dim']}); baseline APE "
            f"{b_ape} cm, baseline jerk {b_jerk} cm/frame³, ground-truth jerk "
            f"{PAPER_FIG3['ground_truth_jerk']} cm/frame³.",
            "",
        ]
    )


def plot(path: Path, table: list[dict]) -> None:
    plt = common.pyplot()
    sweep = sorted((r for r in table if r["model"] == "proposed"), key=lambda r: r["code_size"])
    base = next((r for r in table if r["model"] == "baseline"), None)
    static = next(r for r in table if r["model"] == "static")
    truth = next(r for r in table if r["model"] == "ground_truth")
    sizes = [r["code_size"] for r in sweep]
    fig, axes = plt.subplots(2, 1, figsize=(6.5, 6.5), sharex=True)
    for ax, key in zip(axes, ("ape", "jerk")):
        ax.errorbar(
            sizes,
            [r[f"{key}_mean"] for r in sweep],
            yerr=[r[f"{key}_std"] for r in sweep],
            marker="o",
            capsize=3,
            color="C3",
            label="proposed (DAE + SpeechE)",
        )
        if base is not None:
            m, s = base[f"{key}_mean"], base[f"{key}_std"]
            ax.axhline(m, color="C0", label=f"baseline {m:.2f} ± {s:.2f}")
            ax.axhspan(m - s, m + s, color="C0", alpha=0.15)
        if key == "ape":
            ax.axhline(static["ape_mean"], color="gray", linestyle=":", label="static mean pose")
        else:
            ax.axhline(truth["jerk_mean"], color="k", linestyle="--", label="ground truth")
        ax.set_ylabel(common.METRIC_LABELS[key])
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    if len(sizes) > 1 and max(sizes) / min(sizes) >= 8:
        axes[1].set_xscale("log", base=2)
    axes[1].set_xticks(sizes)
    axes[1].set_xticklabels([str(s) for s in sizes])
    axes[1].minorticks_off()
    axes[1].set_xlabel("DAE code size (representation dimensionality)")
    axes[0].set_title("(a) average position error")
    axes[1].set_title("(b) average jerk")
    fig.tight_layout()
    common.save_figure(fig, path)


def main(argv: Sequence[str] | None = None) -> list[dict]:
    args, overrides = common.parse_args(build_parser(), argv)
    exp = common.Experiment("fig3", args, overrides)
    sizes = args.sizes or list(QUICK_SIZES if args.quick else FULL_SIZES)
    kind = args.features[0]
    sweep = [exp.train_and_evaluate("proposed", kind, code_size=d) for d in sizes]
    baseline = exp.train_and_evaluate("baseline", kind) if args.baseline else None
    table = rows(sweep, baseline)
    motion_dim = _motion_dim(sweep[0].workdir)
    text = markdown(table, exp.header(), motion_dim)
    write_text(exp.results / "fig3.md", text)
    common.write_csv(exp.results / "fig3.csv", CSV_COLUMNS, table)
    plot(exp.results / "fig3.png", table)
    common.write_runs_index(exp, "fig3", sweep + ([baseline] if baseline else []))
    print(text)
    for name in ("fig3.md", "fig3.csv", "fig3.png"):
        print(f"wrote {exp.results / name}")
    return table


def _motion_dim(workdir: Path) -> int | None:
    import json

    try:
        return int(json.loads((workdir / "dataset.json").read_text())["motion_dim"])
    except (OSError, KeyError, ValueError):
        return None


if __name__ == "__main__":
    sys.exit(common.main_wrapper(main))
