"""An evaluation report as text and a plot: the paper's Table 1 rows, the follows-the-speech
table (docs/following-the-speech.md) and the speed histograms of the paper's Fig. 4, from the
``metrics.json`` dicts :func:`gesture_jax.evaluate.evaluate` returns (one or several runs).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from gesture_jax.fileio import atomic_path
from gesture_jax.framerate import FPS

KEYS = ("ape", "mae", "acceleration", "jerk")
FOLLOW_LABELS = {
    "ape": "APE (cm)",
    "r2_upper_body": "R² upper body",
    "corr_slow": "hands r < 0.7 Hz (amp.)",
    "corr_beat": "hands r 1–4 Hz (amp.)",
    "hand_speed_corr": "hand-speed r",
    "beat_alignment": "beat align.",
}


def markdown_table(reports: list[dict]) -> str:
    """The paper's Table 1 layout: one row per report, then static mean pose and ground truth."""
    head = (
        "| model | features | seeds | APE (cm) | MAE (cm) "
        "| acceleration (cm/frame²) | jerk (cm/frame³) |"
    )
    lines = [head, "|---|---|---|---|---|---|---|"]
    for r in reports:
        cells = [f"{r['mean'][k]:.2f} ± {r['std'][k]:.2f}" for k in KEYS]
        name = f"{r['model']}, sampled (sample 0)" if "sampled" in r else r["model"]
        lines.append(
            f"| {name} | {r['features']} | {len(r['seeds'])} | " + " | ".join(cells) + " |"
        )
        if "rigid" in r:
            cells = [f"{r['rigid']['mean'][k]:.2f} ± {r['rigid']['std'][k]:.2f}" for k in KEYS]
            lines.append(
                f"| {r['model']}, rigid (.bvh) | {r['features']} | {len(r['seeds'])} | "
                + " | ".join(cells)
                + " |"
            )
    first = reports[0]
    s, g = first["static_mean_pose"], first["ground_truth"]
    lines.append(f"| static mean pose | – | – | {s['ape']:.2f} | {s['mae']:.2f} | 0 | 0 |")
    lines.append(f"| ground truth | – | – | 0 | 0 | {g['acceleration']:.2f} | {g['jerk']:.2f} |")
    return "\n".join(lines)


def _follow_cells(row: dict, spread: dict | None = None) -> list[str]:
    """Table cells of one follows-the-speech row (± seed std where ``spread`` is given; the
    band amplitude ratio beside each band correlation; – where the row lacks a measure)."""
    cells = []
    for key in FOLLOW_LABELS:
        if key not in row:
            cells.append("–")
            continue
        text = f"{row[key]:.2f}" + (f" ± {spread[key]:.2f}" if spread else "")
        band = key.removeprefix("corr_")
        if band != key:
            text += f" ({row[f'amplitude_{band}']:.2f}×)"
        cells.append(text)
    return cells


def follows_table(reports: list[dict], labels: Sequence[str] | None = None) -> str:
    """The follows-the-speech table: each report (named by ``labels``, default its model) on its
    own and on another file's speech, then the reference rows (static mean pose, loudness
    envelope, plan oracle) of the first report."""
    head = "| model | speech | " + " | ".join(FOLLOW_LABELS.values()) + " |"
    lines = [head, "|---|---|" + "---|" * len(FOLLOW_LABELS)]
    for r, label in zip(reports, labels or [r["model"] for r in reports], strict=True):
        f = r["follows_speech"]
        for which in ("own", "swapped"):
            cells = _follow_cells(f[which]["mean"], f[which]["std"])
            lines.append(
                f"| {label} ({len(r['seeds'])} seeds) | {which} | " + " | ".join(cells) + " |"
            )
    first = reports[0]["follows_speech"]
    for key, label in (
        ("static_mean_pose", "static mean pose"),
        ("loudness", "loudness envelope"),
        ("plan_oracle", "plan oracle"),
    ):
        for which in ("own", "swapped"):
            if key in first:
                lines.append(
                    f"| {label} | {which} | " + " | ".join(_follow_cells(first[key][which])) + " |"
                )
    return "\n".join(lines)


SAMPLED_LABELS = {
    "ape": "APE (cm)",
    "acceleration": "acceleration",
    "jerk": "jerk",
    "hellinger_speed_all": "H speed all",
    "hellinger_speed_hands": "H speed hands",
    "hellinger_acceleration_all": "H accel. all",
    "hellinger_acceleration_hands": "H accel. hands",
    "fgd": "FGD",
    "diversity_upper": "diversity upper body",
    "diversity_hands_1_4hz": "diversity hands 1–4 Hz",
    "beat_r": "hands r 1–4 Hz (swapped)",
    "hand_speed_r": "hand-speed r (swapped)",
}


def _sampled_cells(part: dict) -> list[str]:
    """Cells of one sampled row (mean ± std; a following measure with its swapped-speech value;
    diversity in cm where the corpus has no re-draws; – where the row lacks a measure)."""
    mean, std = part["mean"], part["std"]
    cells = []
    for key in SAMPLED_LABELS:
        key = key if key in mean or f"{key}_cm" not in mean else f"{key}_cm"
        if key not in mean:
            cells.append("–")
            continue
        text = f"{mean[key]:.2f} ± {std[key]:.2f}" + (" cm" if key.endswith("_cm") else "")
        if f"{key}_swapped" in mean:
            text += f" ({mean[key + '_swapped']:.2f})"
        cells.append(text)
    return cells


def sampled_table(reports: list[dict], labels: Sequence[str] | None = None) -> str:
    """The sampled runs' table (:mod:`gesture_jax.evaluate_sampled`): per sample, mean over the
    samples, mean ± std over seeds; then the true re-draws of the first report that has them
    (mean ± std over re-draws; diversity 1 by definition), those with the speaker's style
    redrawn too (the ceiling of a model that hears only the speech) and the ground truth's
    motion."""
    head = "| model | samples | " + " | ".join(SAMPLED_LABELS.values()) + " |"
    lines = [head, "|---|---|" + "---|" * len(SAMPLED_LABELS)]
    for r, label in zip(reports, labels or [r["model"] for r in reports], strict=True):
        part = r["sampled"]
        lines.append(
            f"| {label} ({len(r['seeds'])} seeds, {part['steps']} steps) | {part['samples']} | "
            + " | ".join(_sampled_cells(part))
            + " |"
        )
    with_redraws = [r["sampled"] for r in reports if "redraw" in r["sampled"]]
    if with_redraws:
        part = with_redraws[0]
        cells = _sampled_cells(part["redraw"])
        for i, key in enumerate(SAMPLED_LABELS):
            cells[i] = "1" if key.startswith("diversity") else cells[i]
        lines.append(f"| true re-draws | {part['samples']} | " + " | ".join(cells) + " |")
        if "redraw_style" in part:  # recorded before it existed: absent
            cells = _sampled_cells(part["redraw_style"])
            lines.append(
                f"| true re-draws, style too | {part['samples']} | " + " | ".join(cells) + " |"
            )
    g = reports[0]["ground_truth"]
    truth = ["0", f"{g['acceleration']:.2f}", f"{g['jerk']:.2f}"] + ["0"] * 5
    lines.append(
        "| ground truth | – | " + " | ".join(truth + ["–"] * (len(SAMPLED_LABELS) - 8)) + " |"
    )
    return "\n".join(lines)


def plot_histograms(path: Path, report: dict) -> None:
    """Speed histograms (relative frequency, cm/s) per joint group: generated vs ground truth."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    edges = np.asarray(report["histograms"]["edges_cm_per_frame"]) * float(FPS)
    centres = (edges[:-1] + edges[1:]) / 2
    truth = report["histograms"]["speed"]["ground_truth"]
    generated = report["histograms"]["speed"]["generated_mean"]
    fig, axes = plt.subplots(1, len(truth), figsize=(4.5 * len(truth), 3.2), squeeze=False)
    for ax, group in zip(axes[0], truth):
        for label, counts, style in (
            ("ground truth", truth[group], "k-"),
            (f"{report['model']} ({report['features']})", generated[group], "C0--"),
        ):
            counts = np.asarray(counts, dtype=float)
            ax.plot(centres, 100 * counts / max(counts.sum(), 1), style, label=label)
        ax.set(title=f"speed: {group}", xlabel="speed (cm/s)", ylabel="relative frequency (%)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)
