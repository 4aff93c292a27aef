"""The sampled model's part of ``gesture-jax evaluate`` (``report["sampled"]``): K samples of every
test file per seed, each scored like a regressor's output, and what only samples have.

Per sample, then the mean over the K samples, then mean ± std over seeds:

- APE, acceleration and jerk; Hellinger distances of the speed and acceleration histograms (all
  joints, hands) and FGD, each against the truth;
- following the speech: beat-band (1-4 Hz) r of the hands and hand-speed r with the truth, on
  the file's own speech and on another test file's (``swapped``, as ``evaluate``'s report);
- diversity: the K samples' mean pairwise distance (upper body; hands in the 1-4 Hz band). On a
  synthetic corpus with its recipe (``synthetic.read_recipe``) it is divided by the same figure of
  K **true re-draws** of the file (``synthetic.redraws``: what a perfect sampler produces; 0 = a
  deterministic model, 1 = the truth's variety), and the re-draws get a row of their own: every
  measure's ceiling (APE: its floor). Without a recipe the distances are reported in cm.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from gesture_jax import metrics, motion, synthetic
from gesture_jax.errors import DatasetError
from gesture_jax.framerate import FPS
from gesture_jax.metrics_following import (
    diversity_ratio,
    fit_length,
    mean_pairwise_distance,
    speech_following,
)
from gesture_jax.metrics_histograms import group_histograms, hellinger

DEFAULT_SAMPLES = 4
HISTOGRAM_GROUPS = ("all", "hands")
FOLLOW = {"beat_r": "corr_beat", "hand_speed_r": "hand_speed_corr"}  # key: speech_following's
DIVERSITY = {
    "diversity_upper": ("upper_body", None),
    "diversity_hands_1_4hz": ("hands", (1.0, 4.0)),
}
# a re-made file is the corpus file within this: BVH text keeps 6 decimals, 5e-7 degrees per
# channel, which moves a joint by under 1e-4 cm (at most 30 channels above it, 100 cm of lever)
REDRAW_ATOL_CM = 1e-3


class Reference:
    """What every motion is scored against: the held-out truths, their histograms, the joint
    groups, the FGD extractor (None: no FGD) and the audio onsets of speech_following."""

    def __init__(self, truths, groups, width: float, extractor=None, onsets=None):
        self.truths, self.groups, self.width = truths, groups, width
        self.extractor, self.onsets = extractor, onsets
        self.hist_groups = {g: groups[g] for g in HISTOGRAM_GROUPS}
        self.hist = {
            kind: group_histograms(truths, self.hist_groups, kind, width)
            for kind in ("speed", "acceleration")
        }

    def score(self, motions: Sequence[np.ndarray], swapped: Sequence[np.ndarray] | None) -> dict:
        """The measures of one motion per test file, and of the same model's motion on another
        file's speech (``swapped``, scored against this file's truth; None: no such control)."""
        row = {
            "ape": float(np.mean([metrics.ape(t, m) for t, m in zip(self.truths, motions)])),
            "acceleration": float(np.mean([metrics.acceleration(p) for p in motions])),
            "jerk": float(np.mean([metrics.jerk(p) for p in motions])),
        }
        for kind, truth in self.hist.items():
            own = group_histograms(motions, self.hist_groups, kind, self.width)
            for g in truth:  # NaN where no value falls in the bins (as evaluate leaves it out)
                row[f"hellinger_{kind}_{g}"] = (
                    hellinger(truth[g], own[g]) if own[g].sum() > 0 else math.nan
                )
        if self.extractor is not None:
            usable = [i for i, t in enumerate(self.truths) if len(t) >= self.extractor.n]
            if usable:
                row["fgd"] = self.extractor.fgd(
                    [self.truths[i] for i in usable], [motions[i] for i in usable]
                )
        for suffix, pos in (("", motions), ("_swapped", swapped)):
            if pos is None:
                continue
            f = speech_following(self.truths, pos, float(FPS), self.groups, self.onsets)
            for key, name in FOLLOW.items():
                row[key + suffix] = f[name]
        return row


def split_redraws(
    root: str | Path,
    config,
    names: Sequence[str],
    truths: Sequence[np.ndarray],
    count: int,
    style: bool = False,
) -> list[np.ndarray] | None:
    """(count, T, J, 3) true re-draws of every test file of the synthetic corpus in ``root``
    (``style``: with the speaker's style constants redrawn too, ``synthetic.redraws``),
    processed like its ground truth; None when the corpus has no recipe. ``DatasetError`` when a
    re-made utterance is not the corpus file (a corpus changed after it was written)."""
    recipe = synthetic.read_recipe(root)
    if recipe is None:
        return None
    seed = recipe.pop("seed")
    out = []
    for name, truth in zip(names, truths):
        if not (name.startswith("utt") and name[3:].isdigit()):
            raise DatasetError(Path(root) / name, "not a file of the synthetic corpus's recipe")
        _, clip, _, clips = synthetic.redraws(seed, int(name[3:]), count, style=style, **recipe)
        pos = [motion.clip_positions(c, config.data)[: len(truth)] for c in [clip, *clips]]
        error = float(np.abs(pos[0] - truth).max())
        if not error <= REDRAW_ATOL_CM:
            raise DatasetError(
                Path(root) / f"{name}.bvh",
                f"differs from the utterance its corpus.json re-makes by {error:.3g} cm",
            )
        out.append(np.stack(pos[1:]))
    return out


def _diversity(drawn: Sequence[np.ndarray], redrawn, groups) -> dict[str, float]:
    """Mean over files of the K motions' diversity: the ratio to the re-draws', or in cm."""
    out = {}
    for key, (group, band) in DIVERSITY.items():
        fps = float(FPS) if band else None
        if redrawn is None:
            values = [mean_pairwise_distance(d, groups[group], fps, band) for d in drawn]
            key += "_cm"
        else:
            values = [
                diversity_ratio(d, r, groups[group], fps, band) for d, r in zip(drawn, redrawn)
            ]
        out[key] = float(np.mean(values))
    return out


def sampled_scores(
    predictor,
    files: Sequence[tuple[np.ndarray, np.ndarray]],
    order: Sequence[int] | None,
    ref: Reference,
    redrawn: list[np.ndarray] | None,
    samples: int,
) -> tuple[list[dict], list[dict] | None]:
    """Per seed, the measures of ``samples`` samples of every test file (``files``: (speech
    features, silence); ``order[i]``: the file whose speech file i gets swapped, None for no
    swapped control), averaged over the samples; and per re-draw k (None without re-draws), the
    measures of the re-draws."""
    truths = ref.truths
    swap = lambda i: (fit_length(files[order[i]][0], len(truths[i])), files[i][1])
    drawn = [predictor.positions(*f, samples=samples) for f in files]  # (S, K, T, J, 3) each
    drawn_swapped = (
        None
        if order is None
        else [predictor.positions(*swap(i), samples=samples) for i in range(len(files))]
    )
    pick = lambda motions, s, k: None if motions is None else [d[s, k] for d in motions]
    per_seed = []
    for s in range(predictor.num_seeds):
        scores = [ref.score(pick(drawn, s, k), pick(drawn_swapped, s, k)) for k in range(samples)]
        row = {key: float(np.mean([r[key] for r in scores])) for key in scores[0]}
        if samples >= 2:
            row |= _diversity([d[s] for d in drawn], redrawn, ref.groups)
        per_seed.append(row)
    return per_seed, None if redrawn is None else redraw_scores(ref, redrawn, order)


def redraw_scores(
    ref: Reference, redrawn: list[np.ndarray], order: Sequence[int] | None
) -> list[dict]:
    """Per re-draw k, the measures of the re-draws ``redrawn`` ((K, T, J, 3) per test file), the
    swapped control being another file's re-draw k (``order``; None: none)."""
    truths = ref.truths
    return [
        ref.score(
            [r[k] for r in redrawn],
            None
            if order is None
            else [fit_length(redrawn[j][k], len(truths[i])) for i, j in enumerate(order)],
        )
        for k in range(len(redrawn[0]))
    ]
