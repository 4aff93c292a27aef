"""``gesture-jax evaluate``: run the test split through every seed and report the paper's metrics.

Writes ``W/eval/metrics.json`` (mean ± std over seeds, per seed, the static mean pose, ground
truth, histograms, Hellinger distances, FGD, beat alignment, and the "follows the speech" report:
every test file on its own speech and on another test file's, beside the static pose, the
loudness envelope and, on the synthetic corpus, the plan oracle), ``W/eval/metrics.md`` and the
speed / acceleration histogram plots of the paper's Fig. 4 (``W/eval/histograms.png``).
:func:`write_viewer` writes a browser page of one test file: its ground truth and the output of
this run and of others beside it, with the speech. The tables and the plot are drawn by
:mod:`gesture_jax.evaluate_tables` (its names are importable from here too).
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

from gesture_jax import (
    audio,
    bvh,
    evaluate_sampled,
    kinematics,
    metrics,
    motion,
    rigid,
    synthetic,
    viewer,
)
from gesture_jax import data as data_lib
from gesture_jax import fgd as fgd_lib
from gesture_jax.errors import ConfigError, DatasetError
from gesture_jax.evaluate_tables import FOLLOW_LABELS as FOLLOW_LABELS
from gesture_jax.evaluate_tables import KEYS as KEYS
from gesture_jax.evaluate_tables import (
    follows_table,
    markdown_table,
    plot_histograms,
    sampled_table,
)
from gesture_jax.fileio import read_npy, write_json, write_text
from gesture_jax.framerate import FPS
from gesture_jax.generate import Generator, Predictor
from gesture_jax.metrics_beats import audio_beats, beat_alignment, mean_joint_speed
from gesture_jax.metrics_following import (
    SPEECH_BANDS,
    derangement,
    fit_length,
    joint_speed_series,
    loudness_envelope,
    pearson,
    speech_following,
)
from gesture_jax.metrics_histograms import (
    group_histograms,
    hellinger,
    histogram_edges,
)
from gesture_jax.run import load_trained
from gesture_jax.workdir import Workdir

GROUPS = ("all", "hands", "shoulders")


def _mean_std(rows: list[dict[str, float]]) -> tuple[dict, dict]:
    """Mean and sample std (ddof=1; 0 for one seed) over seeds of every key."""
    keys = rows[0].keys()
    mean = {k: float(np.mean([r[k] for r in rows])) for k in keys}
    std = {k: float(np.std([r[k] for r in rows], ddof=1)) if len(rows) > 1 else 0.0 for k in keys}
    return mean, std


def _test_pairs(config) -> dict[str, data_lib.Pair]:
    """The run's test split, by label."""
    pairs = data_lib.discover(config.data.root, config.data.layout)
    return {p.label: p for p in data_lib.split(pairs, config.data, config.data.root)["test"]}


def _pair_audio(pair: data_lib.Pair) -> tuple[np.ndarray, int]:
    """(mono signal, sample rate) of a pair's recording, cut to its segment where it has one."""
    signal, sr = audio.read_audio(pair.audio)
    if pair.segment is not None:
        start, end = pair.segment
        signal = signal[int(round(start * sr)) : int(round(end * sr))]
    return signal, sr


def evaluate(
    workdir: str | Path,
    *,
    fgd: bool = True,
    beats: bool = True,
    rigid_output: bool = True,
    follows: bool = True,
    samples: int | None = None,
) -> dict:
    """Evaluate every seed of the run in ``workdir`` on its test split; returns (and writes) the
    report. ``report["rigid"]`` (with ``rigid_output``) scores the rigid motion that ``generate``
    writes as BVH, beside the raw network output the paper's metrics are defined on;
    ``report["follows_speech"]`` (with ``follows``) is :func:`follows_speech_report`; a sampled
    run's ``report["sampled"]`` scores ``samples`` samples per file (default
    ``evaluate_sampled.DEFAULT_SAMPLES``; :mod:`gesture_jax.evaluate_sampled`)."""
    work = Workdir(workdir)
    run = load_trained(work.root)
    config = run.config
    dataset = data_lib.load_dataset(config.data, work.cache)
    test, train_set = dataset.splits["test"], dataset.splits["train"]
    if test is None:
        raise DatasetError(config.data.root, "the test split is empty; nothing to evaluate")
    fps = float(FPS)
    predictor = Predictor(
        run, use_best=bool(config.eval.use_best), batch_size=int(config.eval.batch_frames)
    )
    if samples is not None and not predictor.sampled:
        raise ConfigError("samples", "this run is deterministic (not a sampled model)")
    if samples is not None and samples < 1:
        raise ConfigError("samples", f"must be at least 1, got {samples}")
    gts = [motion.positions_from_features(test.motion[s]) for s in test.file_slices()]
    features = test.file_features()
    preds = [predictor.positions(speech, silence) for speech, silence in features]  # (S, T, J, 3)
    seeds = list(range(predictor.num_seeds))
    per_seed = [
        metrics.evaluate_files(gts, [p[s] for p in preds], fps, names=list(test.names))
        for s in seeds
    ]
    mean, std = _mean_std(per_seed)
    mean_pose = read_npy(work.mean_pose)
    report = {
        "model": config.model,
        "features": config.data.features,
        "seeds": seeds,
        "units": dict(metrics.UNITS),
        "test_files": list(test.names),
        "per_seed": per_seed,
        "mean": mean,
        "std": std,
        "static_mean_pose": metrics.evaluate_static(gts, mean_pose),
        "ground_truth": metrics.evaluate_motion(gts, fps),
    }
    if rigid_output:
        report["rigid"] = _rigid_report(run.skeleton, gts, preds, seeds, fps, list(test.names))
    static_ape = report["static_mean_pose"]["ape"]
    if mean["ape"] > static_ape:
        warnings.warn(
            f"{work.root}: test APE {mean['ape']:.2f} cm is worse than the static mean pose's "
            f"{static_ape:.2f} cm: too little training speech or too few optimiser steps for "
            "this config (see experiments/FINDINGS.md, the learning curve)",
            stacklevel=2,
        )
    width = float(config.eval.histogram_width)
    all_groups = metrics.joint_groups(run.skeleton.joint_names)
    groups = {g: all_groups[g] for g in GROUPS}
    hist = {"edges_cm_per_frame": histogram_edges(width).tolist()}
    distances = {}
    for kind in ("speed", "acceleration"):
        truth = group_histograms(gts, groups, kind, width)
        generated = [group_histograms([p[s] for p in preds], groups, kind, width) for s in seeds]
        hist[kind] = {
            "ground_truth": {g: v.tolist() for g, v in truth.items()},
            "generated_mean": {
                g: np.mean([h[g] for h in generated], axis=0).tolist() for g in truth
            },
        }
        for g in truth:
            values = [hellinger(truth[g], h[g]) for h in generated if h[g].sum() > 0]
            if values:
                distances[f"{kind}_{g}"] = {
                    "mean": float(np.mean(values)),
                    "std": float(np.std(values)),
                }
    report["histograms"] = hist
    report["hellinger"] = distances
    extractor = _fgd_extractor(work, config, train_set) if fgd else None
    if fgd:
        report["fgd"] = _fgd_report(extractor, gts, preds, seeds)
    test_pairs = []
    if beats or follows:
        by_label = _test_pairs(config)
        test_pairs = [by_label[name] for name in test.names]
    signals = [_pair_audio(p) for p in test_pairs]
    onsets = [audio_beats(sig, sr, preset="beat") for sig, sr in signals]
    if beats:
        report["beat_alignment"] = _beat_report(onsets, gts, preds, seeds, fps, groups)
    if follows and len(gts) >= 2:
        oracles = _oracles(config, test_pairs, [len(g) for g in gts])
        report["follows_speech"] = follows_speech_report(
            lambda speech, i: predictor.positions(speech, features[i][1]),
            [speech for speech, _ in features],
            gts,
            preds,
            signals,
            onsets,
            mean_pose,
            all_groups,
            fps,
            oracles,
        )
    if predictor.sampled:
        order = (
            report["follows_speech"]["swapped_with"]
            if "follows_speech" in report
            else (derangement(len(gts)).tolist() if len(gts) >= 2 else None)
        )
        report["sampled"] = _sampled_report(
            predictor, config, test, gts, features, order, all_groups, extractor, onsets, samples
        )
    work.eval.mkdir(parents=True, exist_ok=True)
    write_json(work.eval / "metrics.json", report)
    tables = [markdown_table([report])]
    if "follows_speech" in report:
        tables.append(follows_table([report]))
    if "sampled" in report:
        tables.append(sampled_table([report]))
    write_text(work.eval / "metrics.md", "\n\n".join(tables) + "\n")
    plot_histograms(work.eval / "histograms.png", report)
    return report


def _rigid_report(skeleton, gts, preds, seeds, fps, names) -> dict:
    """The paper's metrics of the rigid fit (:func:`gesture_jax.rigid.fit`) of every seed's output
    and the fit's distance (cm) from that output: what keeping bone lengths costs."""
    fitted = [[kinematics.positions(rigid.fit(skeleton, p[s])) for p in preds] for s in seeds]
    per_seed = [metrics.evaluate_files(gts, f, fps, names=names) for f in fitted]
    mean, std = _mean_std(per_seed)
    distance = np.concatenate(
        [np.linalg.norm(f - p[s], axis=-1).ravel() for s in seeds for f, p in zip(fitted[s], preds)]
    )
    return {
        "per_seed": per_seed,
        "mean": mean,
        "std": std,
        "distance_to_raw": {
            "mean": float(distance.mean()),
            "p95": float(np.percentile(distance, 95)),
            "max": float(distance.max()),
        },
    }


def _sampled_report(
    predictor, config, test, gts, features, order, groups, extractor, onsets, samples
) -> dict:
    """``report["sampled"]``: :func:`gesture_jax.evaluate_sampled.sampled_scores` of the run's
    samples, mean ± std over seeds, and when the corpus has a recipe of the true re-draws
    (``redraw``) and of the re-draws with the speaker's style redrawn too (``redraw_style``: the
    ceiling of a model that hears only the speech), each mean ± std over re-draws."""
    samples = evaluate_sampled.DEFAULT_SAMPLES if samples is None else samples
    ref = evaluate_sampled.Reference(
        gts, groups, float(config.eval.histogram_width), extractor, onsets or None
    )
    redrawn = evaluate_sampled.split_redraws(
        config.data.root, config, list(test.names), gts, samples
    )
    per_seed, redraw_rows = evaluate_sampled.sampled_scores(
        predictor, features, order, ref, redrawn, samples
    )
    out = {
        "samples": samples,
        "steps": predictor.steps,
        "sample_seed": predictor.sample_seed,
        "swapped_with": None if order is None else list(order),
        **_seed_rows(per_seed),
    }
    if redraw_rows is not None:
        out["redraw"] = _seed_rows(redraw_rows)
        styled = evaluate_sampled.split_redraws(
            config.data.root, config, list(test.names), gts, samples, style=True
        )
        out["redraw_style"] = _seed_rows(evaluate_sampled.redraw_scores(ref, styled, order))
    return out


def _fgd_extractor(work, config, train_set) -> fgd_lib.FGDExtractor:
    """The FGD feature extractor of the run's training motion, kept in W/eval/fgd (trained afresh
    when absent or unusable)."""
    directory = work.eval / "fgd"
    try:
        return fgd_lib.FGDExtractor.load(directory)
    except Exception:  # absent or unusable: train afresh from the training split
        train_pos = [
            motion.positions_from_features(train_set.motion[s]) for s in train_set.file_slices()
        ]
        extractor = fgd_lib.train_extractor(
            train_pos, jax.random.PRNGKey(config.seed), int(config.eval.fgd_steps)
        )
        extractor.save(directory)
        return extractor


def _fgd_report(extractor, gts, preds, seeds) -> dict:
    """Feature-space FGD (``extractor``: :func:`_fgd_extractor`) and raw FGD."""
    usable = [i for i, g in enumerate(gts) if len(g) >= extractor.n]
    if not usable:
        return {}
    feature = [
        extractor.fgd([gts[i] for i in usable], [preds[i][s] for i in usable]) for s in seeds
    ]
    raw = [
        fgd_lib.raw_fgd([gts[i] for i in usable], [preds[i][s] for i in usable], n=extractor.n)
        for s in seeds
    ]
    return {
        "feature_space": {
            "mean": float(np.mean(feature)),
            "std": float(np.std(feature)),
            "per_seed": feature,
        },
        "raw": {"mean": float(np.mean(raw)), "std": float(np.std(raw)), "per_seed": raw},
        "window": extractor.n,
    }


def _oracles(
    config, test_pairs: Sequence[data_lib.Pair], lengths: list[int]
) -> list[np.ndarray] | None:
    """(T, J, 3) plan-oracle positions of every test file (``synthetic.oracle_path``), processed
    like the ground truth; None unless every test file has one (a synthetic corpus)."""
    paths = [synthetic.oracle_path(p.motion) for p in test_pairs]
    if not all(p.is_file() for p in paths) or any(p.segment for p in test_pairs):
        return None
    out = []
    for path, n in zip(paths, lengths):
        out.append(motion.clip_positions(bvh.read(path), config.data)[:n])
    return out


def _seed_rows(rows: list[dict[str, float]]) -> dict:
    mean, std = _mean_std(rows)
    return {"per_seed": rows, "mean": mean, "std": std}


def follows_speech_report(
    predict,
    speech: Sequence[np.ndarray],
    gts: Sequence[np.ndarray],
    preds: Sequence[np.ndarray],
    signals: Sequence[tuple[np.ndarray, int]],
    onsets: Sequence[np.ndarray],
    mean_pose: np.ndarray,
    groups: dict[str, np.ndarray],
    fps: float,
    oracles: Sequence[np.ndarray] | None = None,
) -> dict:
    """Does the model follow the speech?
    :func:`~gesture_jax.metrics_following.speech_following` of every seed on each test file's own
    speech (``preds``, (S, T, J, 3) per file) and on another test file's (``derangement``; its
    features tiled or cut to the file's length and run through ``predict(features,
    file_index)`` → (S, T, J, 3)), mean ± std over seeds; ``signals`` are
    the files' (audio, rate), ``onsets`` their audio onsets in seconds (beat alignment).

    Reference rows, each on own and swapped speech: the static mean pose (ignores speech: both
    the same), the loudness envelope (RMS per frame; its correlation with the true hand speed,
    the only measure it has) and, when ``oracles`` are given, the plan oracle (the swapped row:
    the other file's oracle, tiled or cut).
    """
    n = len(gts)
    order = derangement(n)
    score = lambda pos_list: speech_following(gts, pos_list, fps, groups, onsets)
    swapped_preds = [predict(fit_length(speech[j], len(gts[i])), i) for i, j in enumerate(order)]
    seeds = range(preds[0].shape[0])
    static = [np.broadcast_to(mean_pose, g.shape) for g in gts]
    hands = groups["hands"]
    true_speed = [joint_speed_series(g, fps, hands) for g in gts]
    loudness = [loudness_envelope(sig, sr, len(g), fps) for (sig, sr), g in zip(signals, gts)]
    speed_corr = lambda envelopes: float(
        np.mean([pearson(e, v) for e, v in zip(envelopes, true_speed)])
    )
    report = {
        "swapped_with": order.tolist(),
        "bands_hz": {k: list(v) for k, v in SPEECH_BANDS.items()},
        "own": _seed_rows([score([p[s] for p in preds]) for s in seeds]),
        "swapped": _seed_rows([score([p[s] for p in swapped_preds]) for s in seeds]),
        "static_mean_pose": {"own": score(static), "swapped": score(static)},
        "loudness": {
            "own": {"hand_speed_corr": speed_corr(loudness)},
            "swapped": {
                "hand_speed_corr": speed_corr(
                    [fit_length(loudness[j], len(gts[i])) for i, j in enumerate(order)]
                )
            },
        },
    }
    if oracles is not None:
        report["plan_oracle"] = {
            "own": score(oracles),
            "swapped": score([fit_length(oracles[j], len(gts[i])) for i, j in enumerate(order)]),
        }
    return report


def _beat_report(onsets, gts, preds, seeds, fps, groups) -> dict:
    """BEAT-convention beat alignment of generated and ground-truth motion with the test audio's
    ``onsets`` (seconds)."""
    mean_speed = mean_joint_speed(gts, fps)
    score = lambda pos_list: float(
        np.mean(
            [
                beat_alignment(p, o, fps, preset="beat", mask=groups["all"], mean_speed=mean_speed)
                for p, o in zip(pos_list, onsets)
            ]
        )
    )
    generated = [score([p[s] for p in preds]) for s in seeds]
    return {
        "preset": "beat",
        "ground_truth": score(gts),
        "mean": float(np.mean(generated)),
        "std": float(np.std(generated)),
        "per_seed": generated,
    }


def write_viewer(
    workdir: str | Path,
    out: str | Path | None = None,
    *,
    test_file: str | None = None,
    compare: Sequence[str | Path] = (),
) -> Path:
    """A :mod:`gesture_jax.viewer` page of one test file: its ground truth, then the output of this
    run and of every ``compare`` run (seed 0 of each, from the same speech); returns its path.

    ``test_file`` is a name of the run's test split (default: the first); the page goes to
    ``W/eval/view_<name>.html`` unless ``out`` is given. The ground truth is the recording's BVH
    at its own frame rate (with the run's ``data.root_translation``); it and the speech are cut to
    the shorter of the two, as for training. A ``compare`` run whose test split lacks the file
    gets a warning: its output may not be held out.
    """
    work = Workdir(workdir)
    run = load_trained(work.root)
    pairs = _test_pairs(run.config)
    if not pairs:
        raise DatasetError(run.config.data.root, "the test split is empty; nothing to view")
    label = next(iter(pairs)) if test_file is None else test_file
    if label not in pairs:
        raise DatasetError(
            label, f"is not a test file of {work.root} (its test files: {', '.join(pairs)})"
        )
    pair = pairs[label]
    signal, sr = _pair_audio(pair)
    clip = bvh.read(pair.motion)
    truth = kinematics.positions(clip, root_translation=bool(run.config.data.root_translation))
    if pair.segment is not None:
        start, end = pair.segment
        truth = truth[int(round(start * clip.fps)) : int(round(end * clip.fps))]
    seconds = min(len(signal) / sr, len(truth) / clip.fps)
    signal, truth = signal[: int(round(seconds * sr))], truth[: int(round(seconds * clip.fps))]
    tracks = [
        viewer.Track(f"ground truth: {label}", truth, clip.parents, clip.fps, clip.joint_names)
    ]
    runs = [(workdir, run)] + [(w, load_trained(w)) for w in compare]
    for path, other in runs:
        if other is not run and label not in _test_pairs(other.config):
            warnings.warn(f"{path}: {label} is not in this run's test split", stacklevel=2)
        skeleton = other.skeleton
        tracks.append(
            viewer.Track(
                f"{other.config.model} ({other.config.data.features}, seed 0): {path}",
                Generator(other)(signal, sr),
                skeleton.parents,
                float(FPS),
                skeleton.joint_names,
            )
        )
    if out is None:
        out = work.eval / f"view_{re.sub(r'[^A-Za-z0-9._-]+', '_', label)}.html"
    return viewer.write_page(out, tracks, (signal, sr), pair.audio)
