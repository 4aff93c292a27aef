"""The paper's Table 1: the proposed model with each speech-feature kind, the baseline (MFCC), the
static mean pose and the ground truth; mean ± std over N re-trainings of APE, MAE, acceleration and
jerk (the authors' per-frame units), plus FGD when computed.

    python experiments/table1_features.py --quick --out runs/table1            # CPU, minutes
    python experiments/table1_features.py --data DATA --layout takeuchi --out runs/table1  # paper
    bash experiments/converged_cpu.sh  # the converged_cpu setting's comparison and Table 1

Writes OUT/table1.md (with the paper's numbers for comparison), OUT/table1.csv, OUT/table1.png
(APE and jerk with error bars) and OUT/table1_runs.json; one work directory per run under OUT.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
from common import FEATURE_LABELS, METRICS, PAPER_TABLE1, pm  # noqa: E402

from gesture_jax import config as config_lib  # noqa: E402
from gesture_jax.fileio import write_text  # noqa: E402

CSV_COLUMNS = (
    "row",
    "model",
    "features",
    "seeds",
    *common.metric_columns("ape", "mae", "acceleration", "jerk", "fgd"),
    *common.TRAINING_COLUMNS,
    "workdir",
)


def build_parser():
    p = common.build_parser(__doc__.split("\n\n")[0])
    common.add_comparison_flags(
        p,
        list(config_lib.FEATURE_KINDS),
        "comma-separated feature kinds of the proposed model (default: all seven)",
        "row",
    )
    return p


def row_label(run: common.EvaluatedRun) -> str:
    """A run's row name: its feature kind (proposed) or "Baseline (kind)"."""
    kind = FEATURE_LABELS[run.features]
    return f"Baseline ({kind})" if run.model == "baseline" else kind


def rows(runs: list[common.EvaluatedRun]) -> list[dict]:
    """Table rows: each run, then the static mean pose and the ground truth (from the first run)."""
    out = []
    for r in runs:
        rep = r.report
        row = {
            "row": row_label(r),
            "model": r.model,
            "features": r.features,
            "seeds": len(rep["seeds"]),
            "workdir": str(r.workdir),
            "key": "baseline" if r.model == "baseline" else r.features,
            **common.training_columns(r),
        }
        for k in METRICS:
            row[f"{k}_mean"], row[f"{k}_std"] = rep["mean"][k], rep["std"][k]
        fgd = rep.get("fgd", {}).get("feature_space")
        if fgd:
            row["fgd_mean"], row["fgd_std"] = fgd["mean"], fgd["std"]
        out.append(row)
    first = runs[0].report
    s, g = first["static_mean_pose"], first["ground_truth"]
    out.append(
        {
            "row": "Static mean pose",
            "model": "static",
            "features": "",
            "key": "static",
            "ape_mean": s["ape"],
            "mae_mean": s["mae"],
            "acceleration_mean": 0.0,
            "jerk_mean": 0.0,
        }
    )
    out.append(
        {
            "row": "Ground truth",
            "model": "ground_truth",
            "features": "",
            "key": "ground_truth",
            "ape_mean": 0.0,
            "mae_mean": 0.0,
            "acceleration_mean": g["acceleration"],
            "jerk_mean": g["jerk"],
        }
    )
    return out


def follows_section(runs: list[common.EvaluatedRun]) -> str:
    """The follows-the-speech table of the runs that have the report (``gesture-jax evaluate``'s:
    own vs another test file's speech), under a heading; "" when none has it."""
    from gesture_jax import evaluate

    followed = [r for r in runs if "follows_speech" in r.report]
    if not followed:
        return ""
    table = evaluate.follows_table([r.report for r in followed], [row_label(r) for r in followed])
    return "\n".join(
        [
            "## Following the speech (own vs another test file's speech)",
            "",
            "Mean ± std over seeds on the test files, as `gesture-jax evaluate` reports it: each "
            "model driven by the file's own speech and by another test file's (a model that "
            "ignored its input would score the same on both); hands r per band (in brackets the "
            "generated amplitude as a multiple of the truth's), the hands' speed r, and beat "
            "alignment. The reference rows are the static mean pose, the speech's loudness "
            "envelope as a predictor of hand speed, and the synthetic corpus's plan oracle (the "
            "motion with only the part the speech determines: the ceiling). R² and r are "
            "within-file, files weighted equally.",
            "",
            table,
            "",
        ]
    )


def markdown(table: list[dict], header: str, follows: str = "") -> str:
    has_fgd = any(r.get("fgd_mean") is not None for r in table)
    heads = [
        "model / feature",
        "seeds",
        "APE (cm)",
        "MAE (cm)",
        "acceleration (cm/frame²)",
        "jerk (cm/frame³)",
    ]
    heads += ["FGD"] if has_fgd else []
    has_training = any(r.get("speech_epochs") is not None for r in table)
    heads += (
        ["speech epochs (best per seed)", "steps", "stopped", "wall (speech + DAE)"]
        if has_training
        else []
    )
    body = []
    for r in table:
        cells = [r["row"], r.get("seeds") or "–"] + [
            pm(r.get(f"{k}_mean"), r.get(f"{k}_std")) for k in METRICS
        ]
        if has_fgd:
            cells.append(pm(r.get("fgd_mean"), r.get("fgd_std")))
        if has_training:
            cells += _training_cells(r)
        body.append(cells)
    ours = common.markdown(heads, body)
    paper_rows = []
    for key, label in (
        ("static", "Static mean pose"),
        ("pros", "Prosodic"),
        ("spectro", "Spectrogram"),
        ("spectro_pros", "Spectr. + Pros."),
        ("mfcc", "MFCC"),
        ("mfcc_pros", "MFCC + Pros."),
        ("baseline", "Baseline (MFCC)"),
        ("ground_truth", "Ground truth"),
    ):
        paper_rows.append([label, *PAPER_TABLE1[key]])
    paper = common.markdown(
        ["model / feature", "APE (cm)", "acceleration (cm/frame²)", "jerk (cm/frame³)"], paper_rows
    )
    return "\n".join(
        [
            "# Table 1: speech features (mean ± std over re-trainings)",
            "",
            header,
            "",
            "Units as the authors': APE/MAE in cm, acceleration and jerk per frame at 20 fps (no "
            "fps scaling), "
            "averaged over all joints, test files weighted equally. FGD (when shown) is the "
            "feature-space "
            "Fréchet gesture distance of gesture-jax's motion autoencoder; it is not in the paper.",
            "",
            ours,
            "",
            *([follows] if follows else []),
            "## The paper's Table 1 (Takeuchi data, 5 re-trainings) for comparison",
            "",
            "Kucherenko et al., IVA 2019. Numbers are only comparable on the same data, split and "
            "sizes. "
            "The paper's findings to check a full run against: every proposed variant below the "
            "static mean "
            "pose in APE, MFCC (alone or with prosody) lowest, the baseline worse in APE and much "
            "jerkier "
            "than the proposed model. A --quick run (smoke config, synthetic corpus) checks the "
            "pipeline; "
            "its ordering need not match.",
            "",
            paper,
            "",
        ]
    )


def _training_cells(r: dict) -> list[str]:
    """A run's speech epochs (best-dev epoch per seed), steps, why it stopped and wall time."""
    if r.get("speech_epochs") is None:
        return ["–"] * 4
    wall = r["speech_wall_s"] + (r.get("dae_wall_s") or 0)
    return [
        f"{r['speech_epochs']} ({r['best_epochs'].replace(';', ', ')})",
        str(r["speech_steps"]),
        str(r["stopped"]),
        f"{wall / 3600:.2f} h",
    ]


def plot(path: Path, table: list[dict]) -> None:
    plt = common.pyplot()
    models = [r for r in table if r["model"] in ("proposed", "baseline")]
    static = next(r for r in table if r["model"] == "static")
    truth = next(r for r in table if r["model"] == "ground_truth")
    fig, axes = plt.subplots(1, 2, figsize=(max(7.0, 1.1 * len(models) + 3), 3.8))
    labels = [r["row"] for r in models]
    colours = ["C1" if r["model"] == "baseline" else "C0" for r in models]
    x = range(len(models))
    for ax, key, ref, ref_label in (
        (axes[0], "ape", static["ape_mean"], "static mean pose"),
        (axes[1], "jerk", truth["jerk_mean"], "ground truth"),
    ):
        ax.bar(
            x,
            [r[f"{key}_mean"] for r in models],
            yerr=[r[f"{key}_std"] for r in models],
            capsize=3,
            color=colours,
        )
        ax.axhline(ref, color="k", linestyle="--", linewidth=1, label=ref_label)
        ax.set_xticks(list(x))
        ax.set_xticklabels(labels, rotation=35, ha="right", fontsize=8)
        ax.set_ylabel(common.METRIC_LABELS[key])
        ax.legend(fontsize=8)
    axes[0].set_title("APE (lower is better)")
    axes[1].set_title("jerk (closer to ground truth is better)")
    fig.tight_layout()
    common.save_figure(fig, path)


def main(argv: Sequence[str] | None = None) -> list[dict]:
    args, overrides = common.parse_args(build_parser(), argv)
    exp = common.Experiment("table1", args, overrides)
    command = "python experiments/table1_features.py " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    plan = [("proposed", kind) for kind in args.features]
    plan += [("baseline", "mfcc")] if args.baseline else []
    runs = []
    for model, kind in plan:  # the tables are rewritten after every run: partial results on disk
        runs.append(exp.train_and_evaluate(model, kind))
        table = rows(runs)
        text = markdown(table, f"`{command}`\n\n{exp.header()}", follows_section(runs))
        write_text(exp.results / "table1.md", text)
        common.write_csv(exp.results / "table1.csv", CSV_COLUMNS, table)
        plot(exp.results / "table1.png", table)
        common.write_runs_index(exp, "table1", runs)
    print(text)
    for name in ("table1.md", "table1.csv", "table1.png"):
        print(f"wrote {exp.results / name}")
    return table


if __name__ == "__main__":
    sys.exit(common.main_wrapper(main))
