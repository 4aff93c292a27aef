"""How the demo's generated hands follow recordings that have no motion capture, at several levels.

    python experiments/real_speech_report.py --demo DEMO --audio DIR --results OUT

For every recording in ``DIR`` (.wav, .flac, .mp3, .ogg) and the ZEGGS take in
../shared/data/real (when present), each of the demo's models (``gesture-jax demo --workdir
DEMO``: DEMO/proposed, DEMO/baseline) generates gestures from the recording at its own level and
rescaled to each peak level in :data:`LEVELS_DB`; per level, the mean over seeds of:

* r: Pearson r of the hands' mean speed with the loudness envelope (RMS per 50 ms), lag 0;
* the best lag within ±0.3 s (a positive lag: the motion after the sound) and its r;
* the mean hand speed (cm/s);
* the fraction of silence frames (loudness under ``SILENCE_RATIO`` × the file's 95th percentile)
  in which the hands move faster than ``MOVING_CM_S``.

"spread" is the largest minus the smallest lag-0 r over the levels. The ZEGGS take's own motion
capture (resampled to 20 fps) gives the reference row. Writes OUT/real_speech_report.{md,json}.

``--heldout-seed S`` also scores synthetic speech held out by seed: fresh demo-size corpora
(:data:`gesture_jax.demo.DEMO_CORPUS` with seed S, narrow and wide voices) and each model's
``gesture-jax evaluate`` follows-the-speech report on their test splits, own and swapped speech,
beside the plan oracle (in the JSON and as tables on the page).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

from gesture_jax import audio, bvh, demo, evaluate, kinematics, metrics, motion, synthetic
from gesture_jax.errors import GestureError
from gesture_jax.fileio import write_json, write_text
from gesture_jax.generate import Generator
from gesture_jax.run import load_trained

REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "067_Speech_2_x_1_0"
FPS = 20.0
LAGS = tuple(range(-6, 7))  # frames at 20 fps: ±0.3 s
LEVELS_DB = (-30.0, -20.0, -10.0, 0.0)  # peak levels (dBFS) besides the recording's own
SILENCE_RATIO = 0.05  # loudness 26 dB under the file's 95th percentile: silence
MOVING_CM_S = 10.0  # hands faster than this (mean over both hands' joints) are moving
AUDIO_SUFFIXES = (".wav", ".flac", ".mp3", ".ogg")
MODELS = ("proposed", "baseline")


def at_peak(signal: np.ndarray, peak_db: float | None) -> np.ndarray:
    """``signal`` rescaled to peak ``peak_db`` dBFS (None: as it is), float32."""
    if peak_db is None:
        return np.asarray(signal, np.float32)
    x = np.asarray(signal, np.float64)
    return (10 ** (peak_db / 20.0) * x / np.max(np.abs(x))).astype(np.float32)


def lagged_r(speed: np.ndarray, loudness: np.ndarray, lag: int) -> float:
    """Pearson r of ``speed[t + lag]`` with ``loudness[t]`` over the frames both exist."""
    if lag >= 0:
        return metrics.pearson(speed[lag:], loudness[: len(loudness) - lag])
    return metrics.pearson(speed[:lag], loudness[-lag:])


def following(speed: np.ndarray, loudness: np.ndarray) -> dict[str, float]:
    """The measures of one hand-speed series (cm/s) against one loudness envelope."""
    n = min(len(speed), len(loudness))
    speed, loudness = speed[:n], loudness[:n]
    profile = [lagged_r(speed, loudness, lag) for lag in LAGS]
    best = int(np.argmax(profile))
    silent = loudness < SILENCE_RATIO * np.percentile(loudness, 95)
    return {
        "r": profile[LAGS.index(0)],
        "best_lag": LAGS[best],
        "r_best": profile[best],
        "mean_speed": float(speed.mean()),
        "silent_moving": float(np.mean(speed[silent] > MOVING_CM_S)) if silent.any() else 0.0,
        "silent_frames": int(silent.sum()),
    }


def measure(positions: np.ndarray, hands, signal: np.ndarray, sr: int) -> dict[str, float]:
    """:func:`following` of 20 fps positions (T, J, 3) against the loudness of ``signal``."""
    speed = metrics.joint_speed_series(positions, FPS, hands)
    return following(speed, metrics.loudness_envelope(signal, sr, len(speed)))


def mean_rows(rows: list[dict]) -> dict[str, float]:
    """Seed rows averaged key by key (the best lag: the lag of the mean profile is not kept, so
    it is the seeds' median)."""
    out = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    out["best_lag"] = int(np.median([r["best_lag"] for r in rows]))
    return out


def recordings(folder: Path) -> list[Path]:
    """The audio files of ``folder``, sorted; ``GestureError`` when there are none."""
    if not folder.is_dir():
        raise GestureError(folder, "not a folder of recordings")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in AUDIO_SUFFIXES)
    if not files:
        raise GestureError(folder, f"no audio files ({', '.join(AUDIO_SUFFIXES)})")
    return files


def report_recording(generators: dict[str, list[Generator]], hands, signal, sr) -> dict:
    """Per model, per level ("own" and each of LEVELS_DB): the seed-mean measures, and the
    spread of lag-0 r over the levels."""
    out = {}
    for model, gens in generators.items():
        levels = {}
        for db in (None, *LEVELS_DB):
            x = at_peak(signal, db)
            levels["own" if db is None else f"{db:g}"] = mean_rows(
                [measure(g(x, sr), hands[model], x, sr) for g in gens]
            )
        rs = [row["r"] for row in levels.values()]
        out[model] = {"levels": levels, "spread": float(max(rs) - min(rs))}
    return out


def markdown(result: dict) -> str:
    """One table per model: a row per recording, and the reference row."""
    ref = result.get("reference")
    parts = []
    for model in result["models"]:
        lines = [
            f"**{model}** (mean of its seeds; r = hand speed vs loudness, lag 0)",
            "",
            "| recording | s | peak | r own | r −30 dB | r −20 dB | r −10 dB | r 0 dB | spread "
            "| best lag (own) | r best | hand speed cm/s | silence frames moving |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for name, rec in result["recordings"].items():
            lv = rec[model]["levels"]
            own = lv["own"]
            lines.append(
                f"| {name} | {rec['seconds']:.1f} | {rec['peak']:.2f} | {own['r']:.2f} | "
                + " | ".join(f"{lv[f'{db:g}']['r']:.2f}" for db in LEVELS_DB)
                + f" | {rec[model]['spread']:.3f} | {own['best_lag'] / FPS:+.2f} s | "
                f"{own['r_best']:.2f} | {own['mean_speed']:.1f} | {own['silent_moving']:.2f} |"
            )
        if ref is not None:
            lines.append(
                f"| ZEGGS take, its own motion capture (reference) | {ref['seconds']:.1f} | "
                f"{ref['peak']:.2f} | {ref['r']:.2f} | | | | | | {ref['best_lag'] / FPS:+.2f} s "
                f"| {ref['r_best']:.2f} | {ref['mean_speed']:.1f} | {ref['silent_moving']:.2f} |"
            )
        parts.append("\n".join(lines))
    return "\n\n".join(parts)


HELDOUT_UTTERANCES = 100  # the demo corpus's size: 20 % of them (20 files) are the test split
HELDOUT_KEYS = ("corr_beat", "hand_speed_corr")


def heldout_follows(demo_dir: Path, out: Path, seed: int, voices: str) -> dict:
    """Each model's follows-the-speech report on a demo-size corpus drawn with ``seed`` and
    ``voices``: the run copied into OUT/heldout/ (its parameters; its config's data root the new
    corpus) and evaluated there without FGD, beats or rigid scoring."""
    corpus = out / "heldout" / f"corpus-seed{seed}-{voices}"
    if not (corpus / "split.json").is_file():
        kind = {**demo.DEMO_CORPUS, "seed": seed, "voices": voices}
        synthetic.write_corpus(corpus, utterances=HELDOUT_UTTERANCES, **kind)
    result = {"seed": seed, "voices": voices, "utterances": HELDOUT_UTTERANCES}
    for model in (m for m in MODELS if (demo_dir / m / "config.json").is_file()):
        work = out / "heldout" / f"{model}-seed{seed}-{voices}"
        if work.exists():
            shutil.rmtree(work)
        shutil.copytree(demo_dir / model, work, ignore=shutil.ignore_patterns("cache", "eval"))
        config = json.loads((work / "config.json").read_text())
        config["data"]["root"] = str(corpus.absolute())
        (work / "config.json").write_text(json.dumps(config, indent=2))
        follows = evaluate.evaluate(work, fgd=False, beats=False, rigid_output=False)
        report = follows["follows_speech"]
        result[model] = {"own": report["own"]["mean"], "swapped": report["swapped"]["mean"]}
        for kind in ("own", "swapped"):
            result[model][f"plan oracle, {kind}"] = report["plan_oracle"][kind]
    return result


def heldout_markdown(result: dict) -> str:
    lines = [
        f"Synthetic speech held out by seed ({result['seed']}, {result['voices']} voices, "
        f"{result['utterances']} utterances of the demo's length, the test split), mean over "
        "seeds",
        "",
        "| model | speech | beat-band r | hand-speed r |",
        "|---|---|---|---|",
    ]
    for model in (m for m in MODELS if m in result):
        for kind, row in result[model].items():
            lines.append(
                f"| {model} | {kind} | {row['corr_beat']:.2f} | {row['hand_speed_corr']:.2f} |"
            )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--demo", required=True, help="a finished demo's work directory")
    p.add_argument("--audio", required=True, help="a folder of recordings without motion capture")
    p.add_argument("--results", required=True, help="where real_speech_report.md/json go")
    p.add_argument("--heldout-seed", type=int, help="also score a demo corpus of this seed")
    args = p.parse_args(argv)
    try:
        files = recordings(Path(args.audio))
        models = [m for m in MODELS if (Path(args.demo) / m / "config.json").is_file()]
        if not models:
            raise GestureError(args.demo, f"holds no trained {' or '.join(MODELS)} run")
        runs = {m: load_trained(Path(args.demo) / m) for m in models}
        sources = [(f.stem, *audio.read_audio(f)) for f in files]
    except GestureError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    generators = {m: [Generator(r, s) for s in range(r.config.seeds)] for m, r in runs.items()}
    hands = {m: metrics.joint_groups(r.skeleton.joint_names)["hands"] for m, r in runs.items()}
    result = {"models": models, "levels_db": list(LEVELS_DB), "recordings": {}}
    if REAL.with_suffix(".wav").is_file():
        signal, sr = audio.read_audio(REAL.with_suffix(".wav"))
        sources.append(
            ("ZEGGS take 067_Speech_2_x_1_0 (the follow variant was tuned on it)", signal, sr)
        )
        clip = bvh.read(REAL.with_suffix(".bvh"))
        mocap = motion.resample(kinematics.positions(clip), clip.fps, FPS)
        real_hands = metrics.joint_groups(clip.joint_names)["hands"]
        ref = measure(mocap, real_hands, signal, sr)
        result["reference"] = {
            **ref,
            "seconds": len(signal) / sr,
            "peak": float(np.abs(signal).max()),
        }
    for name, signal, sr in sources:
        print(f"[real speech] {name}", flush=True)
        result["recordings"][name] = {
            "seconds": len(signal) / sr,
            "peak": float(np.abs(signal).max()),
            **report_recording(generators, hands, signal, sr),
        }
    results = Path(args.results)
    page = markdown(result)
    write_json(results / "real_speech_report.json", result)  # before the slow held-out part
    write_text(results / "real_speech_report.md", page + "\n")
    print(page, flush=True)
    if args.heldout_seed is not None:
        result["heldout"] = [
            heldout_follows(Path(args.demo), results, args.heldout_seed, voices)
            for voices in synthetic.VOICES
        ]
        page += "".join("\n\n" + heldout_markdown(h) for h in result["heldout"])
        write_json(results / "real_speech_report.json", result)
        write_text(results / "real_speech_report.md", page + "\n")
        print(page)
    return 0


if __name__ == "__main__":
    sys.exit(main())
