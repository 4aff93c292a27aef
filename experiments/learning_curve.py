"""Proposed vs baseline at the paper's architecture (variant ``paper_cpu``, MFCC) against the
amount of training speech, plus the runs that explain the ordering: more optimiser steps, other
code sizes, the normalized baseline target, the authors' code values (``iva19_code``) and a real
recording.

    python experiments/learning_curve.py --out runs/lc --real REAL.wav
    python experiments/learning_curve.py --quick --out runs/lc_quick

Every run trains the same number of optimiser steps (``--steps``, at ``paper_cpu``'s batch size),
so the epochs scale inversely with the corpus size and each point of the curve costs the same:
the curve isolates the amount of data at a fixed compute budget, and ``--steps-factor`` runs the
smallest size again with more steps to show what that budget costs. Dev and test files are the
same at every size; the training sets are nested. Runs are resumable work directories (see
``common.Experiment``); tables are rewritten after every run, so partial results are on disk.

Writes OUT/learning_curve.md, .csv and .png, OUT/learning_curve_headline.md (the curve and the
real recording in one compact table) and OUT/learning_curve_runs.json. Per run, the diagnosis
(training-set APE; for the proposed model the DAE's reconstruction of test motion and SpeechE's
code-prediction error on train and test) is cached in W/eval/diagnosis.json, the dev loss per
epoch beside the mean target's in W/eval/dev_reference.json.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
from common import pm  # noqa: E402

from gesture_jax import config as config_lib  # noqa: E402
from gesture_jax.fileio import write_json, write_text  # noqa: E402

PARTS = ("curve", "normalized", "steps", "real", "iva19", "codes")
DIAGNOSIS_TRAIN_FRAMES = 6000  # frames of training speech the train-set diagnosis runs on
SYNTH_UTTERANCES = 310  # ≈ 51 min of 6–14 s utterances: 45 min of nested training sets
QUICK_SYNTH = dict(utterances=16, min_seconds=3.0, max_seconds=5.0)
CSV_COLUMNS = (
    "group",
    "row",
    "model",
    "variant",
    "train_minutes",
    "train_frames",
    "epochs",
    "steps",
    "code_size",
    "normalize_targets",
    "seeds",
    "ape_mean",
    "ape_std",
    "jerk_mean",
    "jerk_std",
    "ape_seed0",
    "jerk_seed0",
    "acceleration_mean",
    "acceleration_std",
    "train_ape_mean",
    "static_ape",
    "ground_truth_jerk",
    "dae_recon_ape_mean",
    "dae_recon_jerk_mean",
    "code_mse_train_mean",
    "code_mse_test_mean",
    "code_r2_test_mean",
    "dev_loss_final_mean",
    "dev_loss_static_mean",
    "workdir",
)


def build_parser() -> argparse.ArgumentParser:
    p = common.build_parser(__doc__.split("\n\n")[0])
    p.add_argument(
        "--sizes",
        default=None,
        help="minutes of training speech, comma-separated (default 2,5,15; quick 0.25,0.5)",
    )
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help=f"optimiser steps per speech run (default {config_lib.PAPER_CPU_STEPS})",
    )
    p.add_argument(
        "--steps-factor",
        type=int,
        default=2,
        help="the 'steps' part trains the smallest size with this many times --steps",
    )
    p.add_argument(
        "--codes",
        default="40,128",
        help="extra code sizes for the 'codes' part, at the smallest size (325 is the curve's)",
    )
    p.add_argument(
        "--real", default=None, help="a real WAV with its BVH beside it: split 72/8/20 in time"
    )
    p.add_argument(
        "--parts",
        default=",".join(PARTS),
        help="what to run (default all); the order of priority: the smallest size, normalized, "
        "steps, real, the second size, the other sizes, iva19, codes",
    )
    p.add_argument(
        "--diagnosis-seeds",
        type=int,
        default=1,
        help="seeds of the real recording's and the single-factor runs (normalized, steps, "
        "iva19, codes); the curve uses the config's",
    )
    p.add_argument("--dev-files", type=int, default=8, help="dev files (same at every size)")
    p.add_argument("--test-files", type=int, default=24, help="test files (same at every size)")
    return p


# ----------------------------------------------------------------------------- corpora and splits


def _seconds(wav: Path) -> float:
    import soundfile

    info = soundfile.info(str(wav))
    return info.frames / info.samplerate


def nested_splits(
    root: Path, out: Path, minutes: Sequence[float], dev_files: int, test_files: int
) -> dict[float, Path]:
    """Split files with the root's first dev/test files and nested, shuffled training prefixes."""
    base = json.loads((root / "split.json").read_text())
    test, dev = sorted(base["test"])[:test_files], sorted(base["dev"])[:dev_files]
    durations = {w.stem: _seconds(w) for w in sorted(root.glob("*.wav"))}
    pool = [n for n in sorted(durations) if n not in set(test) | set(dev)]
    random.Random(0).shuffle(pool)
    out.mkdir(parents=True, exist_ok=True)
    files = {}
    for m in minutes:
        train, total = [], 0.0
        for name in pool:
            if total >= m * 60:
                break
            train.append(name)
            total += durations[name]
        if total < m * 60 * 0.95:
            raise common.ConfigError(
                "--sizes", f"{m} min asked, the corpus has {total / 60:.1f} min to train on"
            )
        files[m] = out / f"split_{m:g}min.json"
        write_json(files[m], {"train": train, "dev": dev, "test": test})
    return files


def real_root(wav: Path, out: Path) -> Path:
    """A dataset folder holding only ``wav`` and its BVH, split 72/8/20 % in time."""
    bvh_file = wav.with_suffix(".bvh")
    if not wav.is_file() or not bvh_file.is_file():
        raise common.ConfigError("--real", f"needs {wav} and {bvh_file}")
    root = out / "real_data"
    root.mkdir(parents=True, exist_ok=True)
    for f in (wav, bvh_file):
        link = root / f.name
        if not link.exists():
            link.symlink_to(f.absolute())
    frames = int(_seconds(wav) * 20) - 1  # whole 20 fps frames, one spare for the motion's length
    at = lambda f: math.floor(f * frames) / 20
    seg = lambda a, b: [{"name": wav.stem, "start_s": at(a), "end_s": at(b)}]
    write_json(
        root / "split.json", {"train": seg(0, 0.72), "dev": seg(0.72, 0.8), "test": seg(0.8, 1)}
    )
    return root


def train_frames_estimate(root: Path, split_file: Path) -> int:
    """Training frames at 20 fps from the WAV durations (segments counted by their length)."""
    frames = 0
    for entry in json.loads(split_file.read_text())["train"]:
        if isinstance(entry, dict):
            frames += int((entry["end_s"] - entry["start_s"]) * 20)
        else:
            frames += int(_seconds(root / f"{entry}.wav") * 20)
    return frames


# ----------------------------------------------------------------------------- diagnosis


def diagnose(work: Path) -> dict:
    """Training-set APE of every seed; for the proposed model also the DAE's reconstruction of
    test motion (APE, jerk) and SpeechE's code-prediction error on train and test."""
    import jax

    from gesture_jax import audio, metrics, models, motion
    from gesture_jax import data as data_lib
    from gesture_jax.generate import Predictor
    from gesture_jax.run import load_trained
    from gesture_jax.workdir import Workdir

    cached = work / "eval" / "diagnosis.json"
    if cached.is_file():
        return json.loads(cached.read_text())
    run = load_trained(work)
    cfg = run.config
    use_best = bool(cfg.eval.use_best)
    dataset = data_lib.load_dataset(cfg.data, Workdir(work).cache)
    predictor = Predictor(run, use_best=use_best, batch_size=int(cfg.eval.batch_frames))
    fps = float(audio.FPS)
    proposed = cfg.model == "proposed"
    if proposed:
        dae = models.dae_model(cfg)
        dae_vars = run.variables("dae", use_best)
        encode = jax.jit(
            jax.vmap(
                lambda v, x: dae.apply(v, x, train=False, method=models.MotionAutoencoder.encode),
                in_axes=(0, None),
            )
        )
        decode = jax.jit(
            jax.vmap(
                lambda v, z: dae.apply(v, z, train=False, method=models.MotionAutoencoder.decode)
            )
        )
    result = {}
    for split in ("train", "test"):
        ws = dataset.splits[split]
        files = list(zip(ws.file_features(), ws.file_slices(), strict=True))
        if split == "train":  # a bounded, fixed prefix: the diagnosis costs the same at every size
            keep, total = [], 0
            for f in files:
                if total >= DIAGNOSIS_TRAIN_FRAMES:
                    break
                keep.append(f)
                total += f[1].stop - f[1].start
            files = keep
        gts = [motion.positions_from_features(ws.motion[sl]) for _, sl in files]
        preds = [predictor.positions(sp, si) for (sp, si), _ in files]
        seeds = range(predictor.num_seeds)
        scores = [metrics.evaluate_files(gts, [p[s] for p in preds], fps) for s in seeds]
        result[f"{split}_ape"] = [r["ape"] for r in scores]
        if not proposed:
            continue
        sse, sst, count, recon_scores = 0.0, 0.0, 0, []
        recon = []
        for ((sp, si), sl), _ in zip(files, gts, strict=True):
            x = run.norm.normalize(ws.motion[sl]).astype(np.float32)
            target = np.asarray(encode(dae_vars, x))  # (S, T, code)
            guess = predictor.network_outputs(sp, si, decode=False)
            sse = sse + ((guess - target) ** 2).sum(axis=(1, 2))
            sst = sst + ((target - target.mean(axis=1, keepdims=True)) ** 2).sum(axis=(1, 2))
            count += target.shape[1] * target.shape[2]
            recon.append(run.norm.denormalize(np.asarray(decode(dae_vars, target))))
        result[f"code_mse_{split}"] = (sse / count).tolist()
        result[f"code_r2_{split}"] = (1 - sse / sst).tolist()
        if split == "test":
            for s in seeds:
                rec = [motion.positions_from_features(r[s]) for r in recon]
                recon_scores.append(metrics.evaluate_files(gts, rec, fps))
            result["dae_recon_ape"] = [r["ape"] for r in recon_scores]
            result["dae_recon_jerk"] = [r["jerk"] for r in recon_scores]
    write_json(cached, result)
    return result


def dev_reference(work: Path) -> dict:
    """The speech stage's dev loss after every epoch beside the dev loss of always predicting the
    mean training target, in the stage's own target space (DAE codes, normalized or raw cm)."""
    from gesture_jax import data as data_lib
    from gesture_jax import stages
    from gesture_jax.run import load_trained
    from gesture_jax.workdir import Workdir

    cached = work / "eval" / "dev_reference.json"
    if cached.is_file():
        return json.loads(cached.read_text())
    run = load_trained(work)
    cfg = run.config
    dataset = data_lib.load_dataset(cfg.data, Workdir(work).cache)
    train, dev = dataset.splits["train"].motion, dataset.splits["dev"].motion
    if cfg.model == "proposed":
        variables = run.variables("dae", bool(cfg.speech.use_best_dae))
        codes = lambda y: np.asarray(stages.dae_codes(cfg, variables, run.norm.normalize(y)))
        t, d = codes(train), codes(dev)  # (S, N, code)
        static = ((d - t.mean(axis=1, keepdims=True)) ** 2).mean(axis=(1, 2)).tolist()
    else:
        if cfg.speech.normalize_targets:
            train, dev = run.norm.normalize(train), run.norm.normalize(dev)
        static = [float(((dev - train.mean(axis=0)) ** 2).mean())] * int(cfg.seeds)
    epochs, losses = [], []
    for line in (work / "metrics.jsonl").read_text().splitlines():
        entry = json.loads(line)
        if entry["stage"] == "speech":
            epochs.append(entry["epoch"])
            losses.append(entry["dev_loss"])
    result = {
        "static_dev_loss": static,
        "steps_per_epoch": len(train) // int(cfg.speech.batch_size),
        "epochs": epochs,
        "dev_loss": losses,
    }
    write_json(cached, result)
    return result


# ----------------------------------------------------------------------------- runs and tables


class Curve:
    """The experiment's runs: one ``common.Experiment`` per dataset / split / variant."""

    def __init__(self, args: argparse.Namespace, overrides: dict[str, str]):
        self.args, self.overrides = args, overrides
        self.quick = bool(args.quick)
        self.variant = None if self.quick else "paper_cpu"
        self.out = Path(args.out).absolute()
        self.out.mkdir(parents=True, exist_ok=True)
        self.results = self.out  # the tables go beside the runs (common.write_runs_index)
        base = config_lib.get_config("baseline", "smoke" if self.quick else "paper_cpu")
        config_lib.apply_overrides(base, overrides)
        self.batch = int(base.speech.batch_size)
        self.steps = int(args.steps or (8 if self.quick else config_lib.PAPER_CPU_STEPS))
        self.rows: list[dict] = []
        self.runs: list[common.EvaluatedRun] = []

    def corpus(self) -> Path:
        if self.args.data is not None:
            return Path(self.args.data).absolute()
        corpus = self.out / "corpus"
        if not (corpus / "split.json").is_file():
            from gesture_jax import synthetic

            kw = QUICK_SYNTH if self.quick else dict(utterances=SYNTH_UTTERANCES)
            common.log("curve", f"synthesising {kw['utterances']} utterances into {corpus}")
            synthetic.write_corpus(corpus, seed=0, **kw)
        return corpus

    def add_point(
        self,
        group: str,
        label: str,
        model: str,
        root: Path,
        split_file: Path,
        *,
        steps: int | None = None,
        code_size: int | None = None,
        variant: str | None = None,
        extra: dict[str, str] | None = None,
    ) -> None:
        """Train/evaluate/diagnose one configuration and rewrite the tables."""
        variant = variant or self.variant
        frames = train_frames_estimate(root, split_file)
        if variant == "iva19_code" and not self.quick:  # the code doubles the training set
            frames *= 2
        steps = steps or self.steps
        epochs = max(1, round(steps * self.batch / max(frames, 1)))
        overrides = {
            **self.overrides,
            "data.split_file": str(split_file),
            "speech.epochs": str(epochs),
            "speech.batch_size": str(self.batch),
            **(extra or {}),
        }
        ns = argparse.Namespace(**{**vars(self.args), "data": str(root)})
        exp = common.Experiment("curve", ns, overrides, variant=variant)
        r = exp.train_and_evaluate(model, "mfcc", code_size)
        diag = diagnose(r.workdir)
        ref = dev_reference(r.workdir)
        meta = json.loads((r.workdir / "dataset.json").read_text())
        cfg = json.loads((r.workdir / "config.json").read_text())
        n = meta["frames"]["train"]
        rep = r.report
        mean_of = lambda k: float(np.mean(diag[k])) if k in diag else None
        row = {
            "group": group,
            "row": label,
            "model": model,
            "variant": variant or "smoke",
            "train_minutes": round(n / 20 / 60, 2),
            "train_frames": n,
            "epochs": cfg["speech"]["epochs"],
            "steps": cfg["speech"]["epochs"] * (n // cfg["speech"]["batch_size"]),
            "code_size": r.code_size,
            "normalize_targets": cfg["speech"]["normalize_targets"] if model == "baseline" else "",
            "seeds": len(rep["seeds"]),
            "train_ape_mean": mean_of("train_ape"),
            "static_ape": rep["static_mean_pose"]["ape"],
            "ground_truth_jerk": rep["ground_truth"]["jerk"],
            "dae_recon_ape_mean": mean_of("dae_recon_ape"),
            "dae_recon_jerk_mean": mean_of("dae_recon_jerk"),
            "code_mse_train_mean": mean_of("code_mse_train"),
            "code_mse_test_mean": mean_of("code_mse_test"),
            "code_r2_test_mean": mean_of("code_r2_test"),
            "dev_loss_final_mean": float(np.mean(ref["dev_loss"][-1])),
            "dev_loss_static_mean": float(np.mean(ref["static_dev_loss"])),
            "dev_curve": ref,
            "workdir": str(r.workdir),
        }
        for k in ("ape", "jerk", "acceleration"):
            row[f"{k}_mean"], row[f"{k}_std"] = rep["mean"][k], rep["std"][k]
        row["ape_seed0"], row["jerk_seed0"] = (rep["per_seed"][0][k] for k in ("ape", "jerk"))
        self.rows.append(row)
        self.runs.append(r)
        self.write()

    def write(self) -> None:
        common.write_csv(self.out / "learning_curve.csv", CSV_COLUMNS, self.rows)
        write_text(self.out / "learning_curve.md", markdown(self.rows, self.header()))
        write_text(self.out / "learning_curve_headline.md", headline(self.rows))
        common.write_runs_index(self, "learning_curve", self.runs)
        plot(self.rows, self.out / "learning_curve.png")

    def header(self) -> str:
        cmd = " ".join(
            shlex.quote(a) for a in ["python", "experiments/learning_curve.py"] + self.argv
        )
        return (
            f"Made by `{cmd}`. Variant `{self.variant or 'smoke'}`, MFCC input, speech batch "
            f"{self.batch}, {self.steps} optimiser steps per speech run unless the row says "
            "otherwise (epochs = steps × batch / training frames); mean ± sample std over seeds."
        )


def _f(v, digits=2):
    return "–" if v in (None, "") else f"{v:.{digits}f}"


def markdown(rows: list[dict], header: str) -> str:
    heads = [
        "row",
        "train min",
        "epochs",
        "steps",
        "seeds",
        "APE (cm)",
        "jerk (cm/frame³)",
        "seed 0 APE / jerk",
        "train APE",
        "static APE",
        "GT jerk",
        "DAE recon APE",
        "DAE recon jerk",
        "code MSE train / test",
        "code R² test",
        "dev loss / mean-target dev loss",
    ]
    parts = [header, ""]
    for group in dict.fromkeys(r["group"] for r in rows):
        parts += [f"### {group}", ""]
        table = [
            [
                r["row"],
                _f(r["train_minutes"], 1),
                r["epochs"],
                r["steps"],
                r["seeds"],
                pm(r["ape_mean"], r["ape_std"]),
                pm(r["jerk_mean"], r["jerk_std"]),
                f"{r['ape_seed0']:.2f} / {r['jerk_seed0']:.2f}",
                _f(r["train_ape_mean"]),
                _f(r["static_ape"]),
                _f(r["ground_truth_jerk"]),
                _f(r["dae_recon_ape_mean"]),
                _f(r["dae_recon_jerk_mean"]),
                "–"
                if r["code_mse_train_mean"] is None
                else f"{r['code_mse_train_mean']:.4f} / {r['code_mse_test_mean']:.4f}",
                _f(r["code_r2_test_mean"]),
                f"{r['dev_loss_final_mean'] / r['dev_loss_static_mean']:.2f}",
            ]
            for r in rows
            if r["group"] == group
        ]
        parts += [common.markdown(heads, table), ""]
    parts += [
        "APE and jerk on the test files (cm, cm/frame³ at 20 fps, all 64 nodes). train APE: the "
        "same on the first ≤ 5 min of training files. DAE recon: MotionD(MotionE(x)) against the "
        "test motion x. Code MSE: SpeechE's output against MotionE(x) (normalized units); R² = 1 − "
        "MSE / variance of the codes around each file's mean code. The last column: the speech "
        "stage's final dev loss over that of always predicting the mean training target in its "
        "own target space (codes, normalized or raw pos+vel; < 1: it has learned more than the "
        "mean).",
        "",
    ]
    return "\n".join(parts)


def headline(rows: list[dict]) -> str:
    """The learning curve and the real recording as one compact table (for the README)."""
    heads = [
        "data",
        "train min",
        "steps",
        "seeds",
        "model",
        "APE (cm)",
        "jerk (cm/frame³)",
        "static mean pose APE",
        "ground-truth jerk",
    ]
    table = [
        [
            "synthetic" if r["group"] == "learning curve" else "real (ZEGGS)",
            _f(r["train_minutes"], 1),
            r["steps"],
            r["seeds"],
            r["model"],
            pm(r["ape_mean"], r["ape_std"] if r["seeds"] > 1 else None),
            pm(r["jerk_mean"], r["jerk_std"] if r["seeds"] > 1 else None),
            _f(r["static_ape"]),
            _f(r["ground_truth_jerk"]),
        ]
        for r in rows
        if r["group"] in ("learning curve", "real recording")
    ]
    return common.markdown(heads, table) + "\n"


def plot(rows: list[dict], path: Path) -> None:
    plt = common.pyplot()
    fig, axes = plt.subplots(1, 4, figsize=(17, 3.8))
    curve = [r for r in rows if r["group"] == "learning curve"]
    for ax, key, ref, ref_label in (
        (axes[0], "ape", "static_ape", "static mean pose"),
        (axes[1], "jerk", "ground_truth_jerk", "ground truth"),
    ):
        for model, color in (("proposed", "C0"), ("baseline", "C3")):
            pts = sorted(
                (r["train_minutes"], r[f"{key}_mean"], r[f"{key}_std"])
                for r in curve
                if r["model"] == model
            )
            if pts:
                x, y, e = map(np.asarray, zip(*pts, strict=True))
                ax.errorbar(x, y, yerr=e, marker="o", capsize=3, color=color, label=model)
        refs = sorted((r["train_minutes"], r[ref]) for r in curve)
        if refs:
            x, y = zip(*refs, strict=True)
            ax.plot(x, y, "k--", lw=1, label=ref_label)
        ax.set_xscale("log")
        ax.set_xlabel("training speech (min)")
        ax.set_ylabel(common.METRIC_LABELS[key])
        ax.legend(fontsize=7)
    codes = sorted(
        (r["code_size"], r["ape_seed0"], 0.0, r["jerk_seed0"])
        for r in rows
        if r["group"] in ("code size", "learning curve")
        and r["model"] == "proposed"
        and r["variant"] != "iva19_code"
        and r["train_minutes"] == min(c["train_minutes"] for c in curve or rows)
    )
    if codes:
        x, y, e, j = map(np.asarray, zip(*codes, strict=True))
        axes[2].errorbar(x, y, yerr=e, marker="o", capsize=3, label="APE (cm)")
        axes[2].plot(x, j, "s-", label="jerk (cm/frame³)")
        axes[2].set_xlabel("code size (smallest corpus, seed 0)")
        axes[2].legend(fontsize=7)
    for r in rows:
        if r["group"] not in ("learning curve", "optimiser steps", "baseline target"):
            continue
        ref = r["dev_curve"]
        steps = np.asarray(ref["epochs"]) * ref["steps_per_epoch"]
        ratio = np.mean(ref["dev_loss"], axis=1) / np.mean(ref["static_dev_loss"])
        style = "-" if r["model"] == "proposed" else "--"
        axes[3].plot(steps, ratio, style, marker=".", label=r["row"])
    axes[3].axhline(1.0, color="k", lw=0.8)
    axes[3].set_yscale("log")
    axes[3].set_xlabel("optimiser steps")
    axes[3].set_ylabel("dev loss / mean-target dev loss")
    axes[3].legend(fontsize=6)
    fig.tight_layout()
    common.save_figure(fig, path)


def main(argv: Sequence[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    args, overrides = common.parse_args(build_parser(), argv)
    parts = common.csv_list(args.parts)
    if set(parts) - set(PARTS):
        raise common.ConfigError("--parts", f"unknown part(s); valid: {', '.join(PARTS)}")
    sizes = [
        float(t) for t in common.csv_list(args.sizes or ("0.25,0.5" if args.quick else "2,5,15"))
    ]
    curve = Curve(args, overrides)
    curve.argv = argv
    root = curve.corpus()
    splits = nested_splits(root, curve.out / "splits", sizes, args.dev_files, args.test_files)
    small = min(sizes)
    one = {"seeds": str(args.diagnosis_seeds)}
    pair = lambda m, group="learning curve": [
        curve.add_point(group, f"{model}, {m:g} min", model, root, splits[m])
        for model in ("proposed", "baseline")
    ]
    if "curve" in parts:
        for m in sorted(sizes)[:1]:
            pair(m)
    if "normalized" in parts:
        curve.add_point(
            "baseline target",
            f"baseline, normalized target, {small:g} min",
            "baseline",
            root,
            splits[small],
            extra={"speech.normalize_targets": "true", **one},
        )
    if "steps" in parts:
        for model in ("proposed", "baseline"):
            curve.add_point(
                "optimiser steps",
                f"{model}, {small:g} min, {args.steps_factor} × steps",
                model,
                root,
                splits[small],
                steps=curve.steps * args.steps_factor,
                extra=one,
            )
    if "real" in parts and args.real:
        real = real_root(Path(args.real).absolute(), curve.out)
        for model in ("proposed", "baseline"):
            curve.add_point(
                "real recording",
                f"{model}, {Path(args.real).stem}",
                model,
                real,
                real / "split.json",
                extra=one,
            )
    if "curve" in parts:
        for m in sorted(sizes)[1:2]:
            pair(m)
    if "curve" in parts:
        for m in sorted(sizes)[2:]:
            pair(m)
    if "iva19" in parts and not args.quick:
        curve.add_point(
            "iva19_code",
            f"proposed, iva19_code, {small:g} min",
            "proposed",
            root,
            splits[small],
            variant="iva19_code",
            # the authors' frame deletion converts only 24 / 100 fps sources (the corpus has 60)
            extra={"data.resample": "uniform", **one},
        )
    if "codes" in parts:
        for code in common.int_list(args.codes, "--codes"):
            curve.add_point(
                "code size",
                f"proposed, code {code}, {small:g} min",
                "proposed",
                root,
                splits[small],
                code_size=code,
                extra=one,
            )


if __name__ == "__main__":
    sys.exit(common.main_wrapper(main))
