"""Objective gesture metrics on global joint positions: arrays of shape (T, J, 3) in cm.

The authors' IVA'19 figures (APE, MAE, acceleration, jerk, speed histograms) use per-frame units;
GENEA's later scripts scale by the frame rate. Both are offered, with the units named in ``UNITS``.
Beat alignment follows the two community conventions (AIST++ and BEAT/EMAGE). The "follows the
speech" measures (:func:`speech_following`) look at the part of the signal that carries the
gesture — hand motion per frequency band, hand speed over time — where APE is dominated by slow
posture; ``evaluate`` runs them on each file's own speech and on another file's (the control).
FGD lives in ``gesture_jax.fgd``.

This module holds the joint groups and the per-file evaluation, and names every measure; they
live by concern in :mod:`~gesture_jax.metrics_core` (APE, MAE, acceleration, jerk),
:mod:`~gesture_jax.metrics_histograms`, :mod:`~gesture_jax.metrics_beats` and
:mod:`~gesture_jax.metrics_following` (following the speech, sample diversity).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence

import numpy as np

from gesture_jax.errors import DatasetError
from gesture_jax.framerate import FPS
from gesture_jax.metrics_beats import BEAT_PRESETS as BEAT_PRESETS
from gesture_jax.metrics_beats import audio_beats as audio_beats
from gesture_jax.metrics_beats import beat_alignment as beat_alignment
from gesture_jax.metrics_beats import kinematic_beats as kinematic_beats
from gesture_jax.metrics_beats import mean_joint_speed as mean_joint_speed
from gesture_jax.metrics_core import (
    acceleration,
    align,
    ape,
    as_positions,
    file_labels,
    jerk,
    mae,
    mean_rows,
)
from gesture_jax.metrics_core import ape_per_joint as ape_per_joint
from gesture_jax.metrics_core import mae_per_joint as mae_per_joint
from gesture_jax.metrics_following import FOLLOW_KEYS as FOLLOW_KEYS
from gesture_jax.metrics_following import SPEECH_BANDS as SPEECH_BANDS
from gesture_jax.metrics_following import band_correlation as band_correlation
from gesture_jax.metrics_following import band_filter as band_filter
from gesture_jax.metrics_following import derangement as derangement
from gesture_jax.metrics_following import diversity_ratio as diversity_ratio
from gesture_jax.metrics_following import fit_length as fit_length
from gesture_jax.metrics_following import joint_speed_series as joint_speed_series
from gesture_jax.metrics_following import loudness_envelope as loudness_envelope
from gesture_jax.metrics_following import mean_pairwise_distance as mean_pairwise_distance
from gesture_jax.metrics_following import pearson as pearson
from gesture_jax.metrics_following import speech_following as speech_following
from gesture_jax.metrics_following import within_file_r2 as within_file_r2
from gesture_jax.metrics_histograms import acceleration_histogram as acceleration_histogram
from gesture_jax.metrics_histograms import group_histograms as group_histograms
from gesture_jax.metrics_histograms import hellinger as hellinger
from gesture_jax.metrics_histograms import histogram_edges as histogram_edges
from gesture_jax.metrics_histograms import speed_histogram as speed_histogram

UNITS = {
    "ape": "cm",
    "mae": "cm",
    "acceleration": "cm/frame^2",
    "jerk": "cm/frame^3",
    "acceleration_fps": "cm/s^2",
    "jerk_fps": "cm/s^3",
}


# Each group: regexes tried in order; the first that matches any joint name defines the group.
DEFAULT_JOINT_PATTERNS: dict[str, tuple[str, ...]] = {
    "hands": (r"^(Left|Right)Hand$", r"(?i)(hand|wrist)$"),
    "shoulders": (r"^(Left|Right)Shoulder$", r"(?i)(shoulder|clavicle|collar)$"),
    "upper_body": (
        r"^(Spine\d*|Neck|Head|(Left|Right)(Shoulder|Arm|ForeArm|Hand))$",
        r"(?i)^(spine\w*|chest|neck|head|(l|r|left|right)[_.\- ]?(shoulder|clavicle|collar"
        r"|upperarm|arm|forearm|lowerarm|elbow|hand|wrist))$",
    ),
    "arms": (
        r"^(Left|Right)(Shoulder|Arm|ForeArm|Hand)$",
        r"(?i)^(l|r|left|right)[_.\- ]?(shoulder|clavicle|collar|upperarm|arm|forearm|lowerarm"
        r"|elbow|hand|wrist)$",
    ),
}


def joint_groups(
    joint_names: Sequence[str], patterns: Mapping[str, str | Sequence[str]] | None = None
) -> dict[str, np.ndarray]:
    """Joint indices by group name for any skeleton: "all", "hands", "shoulders", "upper_body",
    "arms".

    A group is defined by regexes (``re.search``) tried in order, the first one matching any name
    winning: "hands" are LeftHand/RightHand, else names ending in hand/wrist; "arms" are the
    shoulder, arm, forearm and hand joints of both sides (no fingers, no End Sites);
    "upper_body" is the arms with the spine, neck and head. ``patterns``
    overrides or adds groups (a regex or a sequence of fallbacks). A group that matches nothing
    is an empty array.
    """
    names = list(joint_names)
    table = dict(DEFAULT_JOINT_PATTERNS)
    for group, pats in (patterns or {}).items():
        table[group] = (pats,) if isinstance(pats, str) else tuple(pats)
    groups = {"all": np.arange(len(names))}
    for group, pats in table.items():
        idx = np.zeros(0, dtype=np.int64)
        for pat in pats:
            idx = np.array([i for i, nm in enumerate(names) if re.search(pat, nm)], dtype=np.int64)
            if idx.size:
                break
        groups[group] = idx
    return groups


def _motion_row(pos, fps) -> dict[str, float]:
    return {
        "acceleration": acceleration(pos),
        "jerk": jerk(pos),
        "acceleration_fps": acceleration(pos, fps),
        "jerk_fps": jerk(pos, fps),
    }


def evaluate_motion(
    pos_list: Sequence[np.ndarray], fps: float = FPS, names: Sequence[str] | None = None
) -> dict[str, float]:
    """Acceleration and jerk of sequences (e.g. the ground-truth row), files weighted equally:
    keys acceleration, jerk (per frame) and acceleration_fps, jerk_fps (per second)."""
    labels = file_labels(len(pos_list), names)
    rows = []
    for i, (pos, label) in enumerate(zip(pos_list, labels)):
        try:
            rows.append(_motion_row(pos, fps))
        except ValueError as err:
            raise DatasetError(label, f"file {i}: {err}") from None
    return mean_rows(rows)


def evaluate_files(
    gt_list: Sequence[np.ndarray],
    pred_list: Sequence[np.ndarray],
    fps: float = FPS,
    names: Sequence[str] | None = None,
) -> dict[str, float]:
    """Metrics of predictions against ground truth, each pair cut to its shorter length and files
    weighted equally: ape, mae (cm), acceleration, jerk (per frame, of the predictions) and
    acceleration_fps, jerk_fps (per second). ``names`` label files in errors."""
    if len(gt_list) != len(pred_list):
        raise DatasetError(
            None, f"{len(gt_list)} ground-truth files but {len(pred_list)} predictions"
        )
    labels = file_labels(len(gt_list), names)
    rows = []
    for i, (gt, pred, label) in enumerate(zip(gt_list, pred_list, labels)):
        try:
            gt, pred = align(gt, pred)
            rows.append({"ape": ape(gt, pred), "mae": mae(gt, pred), **_motion_row(pred, fps)})
        except ValueError as err:
            raise DatasetError(label, f"file {i}: {err}") from None
    return mean_rows(rows)


def static_mean_pose(train_positions_list: Sequence[np.ndarray]) -> np.ndarray:
    """(J, 3) mean pose over all frames of all training sequences (the paper's static baseline)."""
    if not train_positions_list:
        raise DatasetError(None, "no training sequences for the mean pose")
    arrays = [as_positions(p, f"training file {i}") for i, p in enumerate(train_positions_list)]
    if len({a.shape[1] for a in arrays}) != 1:
        raise DatasetError(None, "training sequences have different joint counts")
    frames = np.concatenate(arrays, axis=0)
    if not len(frames):
        raise DatasetError(None, "training sequences have no frames")
    return frames.mean(axis=0)


def evaluate_static(gt_list: Sequence[np.ndarray], mean_pose: np.ndarray) -> dict[str, float]:
    """APE and MAE of predicting ``mean_pose`` (J, 3) at every frame, files weighted equally."""
    file_labels(len(gt_list), None)
    pose = np.asarray(mean_pose, dtype=np.float64)[None]
    rows = []
    for i, gt in enumerate(gt_list):
        try:
            gt = as_positions(gt, "ground truth")
            pred = np.broadcast_to(pose, gt.shape)
            rows.append({"ape": ape(gt, pred), "mae": mae(gt, pred)})
        except ValueError as err:
            raise DatasetError(None, f"file {i}: {err}") from None
    return mean_rows(rows)
