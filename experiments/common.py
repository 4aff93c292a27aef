"""Shared machinery of the experiment scripts (``table1_features``, ``fig3_code_size``,
``fig4_histograms``, ``seed_variance``).

* one command-line shape for all four scripts (:func:`parse_args`): ``--data DIR --out OUT
  [--results DIR] [--layout L] [--seeds N] [--row-seeds KIND=N,...]
  [--quick | --setting converged_cpu] [--config.a.b=value ...]``;
* corpus selection: ``--data`` if given, else (``--quick`` or ``--setting converged_cpu``) a
  synthetic corpus written once into ``OUT/corpus`` (small, or ``config.CONVERGED_CPU_CORPUS``);
* :class:`Experiment`: builds each run's config (paper config, the ``smoke`` config in quick
  mode or the ``converged_cpu`` config; then the data, the seed count, the user's ``--config``
  overrides, the ``--row-seeds`` count of the run's feature kind, and finally the experiment's
  own settings such as the feature kind or the code size), trains it with
  :func:`gesture_jax.train.fit` and evaluates it with :func:`gesture_jax.evaluate.evaluate`;
* every run lives in ``OUT/<name>/``, a normal gesture-jax work directory. ``<name>`` is
  ``{model}-{features}[-d{code}]-{hash}``, the hash being of the whole resolved config, so the same
  (model, kind, overrides) always maps to the same folder whichever script asks for it: the four
  scripts share runs when pointed at the same ``--out``, a rerun reuses finished runs (their
  ``eval/metrics.json``) and resumes unfinished ones from their last checkpoint, and a changed
  override gets a fresh folder instead of clashing with the old one;
* tables (markdown + csv) and figures written atomically through :mod:`gesture_jax.fileio`, into
  ``--results`` (default ``OUT``).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import hashlib
import io
import json
import math
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

from gesture_jax import cli, evaluate_tables
from gesture_jax import config as config_lib
from gesture_jax.errors import ConfigError
from gesture_jax.fileio import atomic_path, write_json, write_text

METRICS = evaluate_tables.KEYS  # the paper's Table 1 measures
METRIC_LABELS = {
    "ape": "APE (cm)",
    "mae": "MAE (cm)",
    "acceleration": "acceleration (cm/frame²)",
    "jerk": "jerk (cm/frame³)",
}
FEATURE_LABELS = {
    "mfcc": "MFCC",
    "pros": "Prosodic",
    "spectro": "Spectrogram",
    "mfcc_pros": "MFCC + Pros.",
    "spectro_pros": "Spectr. + Pros.",
    "mfcc_spectro": "MFCC + Spectr.",
    "mfcc_spectro_pros": "MFCC + Spectr. + Pros.",
}

SETTINGS = ("paper", "converged_cpu")
# Quick mode: the synthetic corpus written into OUT/corpus when --data is not given.
QUICK_UTTERANCES = 24
QUICK_CORPUS = dict(seed=0, min_seconds=6.0, max_seconds=10.0, dev_fraction=0.1, test_fraction=0.2)

# The paper's Table 1 (Takeuchi data, mean ± std over five re-trainings; cm, cm/frame², cm/frame³),
# from shared/reference/original-implementation.md.
PAPER_TABLE1 = {  # as printed in the paper: APE, acceleration, jerk
    "static": ("8.95", "0", "0"),
    "pros": ("8.56 ± 0.2", "0.90 ± 0.03", "1.52 ± 0.07"),
    "spectro": ("8.27 ± 0.4", "0.51 ± 0.07", "0.85 ± 0.12"),
    "spectro_pros": ("8.11 ± 0.3", "0.57 ± 0.08", "0.95 ± 0.12"),
    "mfcc": ("7.66 ± 0.2", "0.53 ± 0.03", "0.91 ± 0.05"),
    "mfcc_pros": ("7.65 ± 0.2", "0.58 ± 0.06", "0.97 ± 0.11"),
    "baseline": ("8.07 ± 0.1", "1.50 ± 0.03", "2.62 ± 0.05"),
    "ground_truth": ("0", "0.38", "0.54"),
}
# The paper's Fig. 3 (code-size sweep, MFCC input): the baseline's numbers and the best size.
PAPER_FIG3 = {
    "baseline_ape": "8.3 ± 0.4",
    "baseline_jerk": "2.8 ± 0.3",
    "ground_truth_jerk": "0.54",
    "best_code_size": 325,
    "motion_dim": 384,
}


# What the scripts read from a run's eval/metrics.json; a report missing any is re-evaluated.
REPORT_KEYS = (
    "seeds",
    "per_seed",
    "mean",
    "std",
    "static_mean_pose",
    "ground_truth",
    "histograms",
    "hellinger",
)


def log(tag: str, message: str) -> None:
    print(f"[{tag}] {message}", flush=True)


# ----------------------------------------------------------------------------- command line


def csv_list(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def feature_list(text: str) -> list[str]:
    kinds = csv_list(text)
    bad = [k for k in kinds if k not in config_lib.FEATURE_KINDS]
    if bad or not kinds:
        raise ConfigError(
            "--features",
            f"unknown feature kind {', '.join(bad) or '(none)'} "
            f"(valid: {', '.join(config_lib.FEATURE_KINDS)})",
        )
    return list(dict.fromkeys(kinds))


def row_seeds(text: str) -> dict[str, int]:
    """``--row-seeds``: ``KIND=N,...`` → {feature kind: seed count}."""
    out = {}
    for item in csv_list(text):
        kind, _, count = item.partition("=")
        if kind not in config_lib.FEATURE_KINDS:
            raise ConfigError(
                "--row-seeds",
                f"unknown feature kind {kind!r} in {item!r} "
                f"(valid: {', '.join(config_lib.FEATURE_KINDS)})",
            )
        if not count.isdigit() or int(count) < 1:
            raise ConfigError("--row-seeds", f"{item!r}: the seed count must be an integer >= 1")
        out[kind] = int(count)
    return out


def int_list(text: str, flag: str) -> list[int]:
    try:
        values = [int(t) for t in csv_list(text)]
    except ValueError:
        raise ConfigError(flag, f"expected comma-separated integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise ConfigError(flag, f"expected positive integers, got {text!r}")
    return sorted(set(values))


class _Parser(argparse.ArgumentParser):
    """argparse that reports a bad flag as a ConfigError (one line, exit 2) instead of usage
    text."""

    def error(self, message):  # noqa: D401 - argparse API
        raise ConfigError("arguments", message)


def build_parser(description: str) -> argparse.ArgumentParser:
    p = _Parser(
        description=description,
        epilog="Any config field can be overridden for every run with --config.a.b=value "
        "(e.g. --config.speech.epochs=60).",
    )
    p.add_argument(
        "--data",
        default=None,
        help="dataset root (default with --quick: a synthetic corpus in OUT/corpus)",
    )
    p.add_argument(
        "--out", required=True, help="output folder: tables, figures and one work directory per run"
    )
    p.add_argument(
        "--results",
        default=None,
        help="folder for the tables and figures instead of OUT (e.g. a committed one, with the "
        "work directories left in a git-ignored OUT)",
    )
    p.add_argument(
        "--setting",
        choices=SETTINGS,
        default="paper",
        help="paper: the paper's configs (GPU work); converged_cpu: the paper's architecture "
        "trained until the dev loss stops improving (gesture_jax.config), on its synthetic "
        "corpus without --data",
    )
    p.add_argument("--layout", default="generic", choices=config_lib.LAYOUTS, help="dataset layout")
    p.add_argument(
        "--seeds",
        type=int,
        default=None,
        help="re-trainings per configuration, trained together (default 5; 3 with --quick)",
    )
    p.add_argument(
        "--row-seeds",
        type=row_seeds,
        default={},
        metavar="KIND=N,...",
        help="re-trainings of the runs (proposed and baseline) with these speech features, over "
        "--seeds and --config.seeds: e.g. mfcc=3 reuses a finished 3-seed MFCC pair in a table "
        "whose other rows train 2",
    )
    p.add_argument(
        "--quick",
        action="store_true",
        help="CPU-sized: the smoke config (and, without --data, a small synthetic corpus)",
    )
    p.add_argument(
        "--utterances",
        type=int,
        default=QUICK_UTTERANCES,
        help=f"size of the synthetic corpus written without --data (default {QUICK_UTTERANCES})",
    )
    p.add_argument(
        "--fgd",
        action="store_true",
        help="also compute FGD (off by default: it trains a feature extractor per run, "
        "eval.fgd_steps steps)",
    )
    p.add_argument(
        "--no-beats", dest="beats", action="store_false", help="skip the beat-alignment metric"
    )
    p.add_argument(
        "--no-rigid",
        dest="rigid",
        action="store_false",
        help="skip scoring the rigid (.bvh) motion (it fits bone rotations to every output)",
    )
    p.add_argument(
        "--reevaluate",
        action="store_true",
        help="re-run evaluation of finished runs (training is still reused)",
    )
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bars")
    return p


def add_comparison_flags(
    p: argparse.ArgumentParser, features: list[str], features_help: str, baseline_part: str
) -> None:
    """``--features`` (default ``features``) and ``--no-baseline`` (leaves out the baseline's
    ``baseline_part``: its row, its line), the flags of every paper-comparison script."""
    p.add_argument("--features", type=feature_list, default=features, help=features_help)
    p.add_argument(
        "--no-baseline",
        dest="baseline",
        action="store_false",
        help=f"leave out the baseline {baseline_part}",
    )


def parse_args(
    parser: argparse.ArgumentParser, argv: Sequence[str] | None
) -> tuple[argparse.Namespace, dict]:
    argv = list(sys.argv[1:] if argv is None else argv)
    rest, overrides = config_lib.split_overrides(argv)
    args = parser.parse_args(rest)
    if args.seeds is not None and args.seeds < 1:
        raise ConfigError("--seeds", "must be at least 1")
    if args.utterances < 3:
        raise ConfigError("--utterances", "must be at least 3 (train, dev and test)")
    if args.quick and args.setting != "paper":
        raise ConfigError("--setting", "--quick is its own setting (the smoke config)")
    return args, overrides


def main_wrapper(
    main: Callable[[Sequence[str] | None], object], argv: Sequence[str] | None = None
) -> int:
    """Run ``main`` under the CLI's error contract (one ``error:`` line and status 2)."""
    return cli.run_reporting_errors(
        lambda: main(argv),
        interrupted="rerun the same command to resume (finished runs are reused)",
    )


# ----------------------------------------------------------------------------- runs


@dataclasses.dataclass
class EvaluatedRun:
    """One trained and evaluated configuration."""

    name: str
    workdir: Path
    model: str
    features: str
    code_size: int | None
    report: dict
    reused: bool

    @property
    def training(self) -> dict:
        """The run's ``W/training.json`` (per stage: epochs, steps, best epochs, why it stopped,
        wall time); {} for a run trained before it was recorded."""
        path = self.workdir / "training.json"
        try:
            return json.loads(path.read_text()) if path.is_file() else {}
        except ValueError:
            return {}


TRAINING_COLUMNS = (
    "speech_epochs",
    "speech_steps",
    "best_epochs",
    "stopped",
    "speech_wall_s",
    "dae_wall_s",
)


def training_columns(run: EvaluatedRun) -> dict:
    """:data:`TRAINING_COLUMNS` of a run from its ``W/training.json`` (the speech stage's epochs
    and steps per seed, each seed's best-dev epoch joined by ``;``, why it stopped, wall times);
    empty for a run trained before that record existed."""
    speech, dae = run.training.get("speech"), run.training.get("dae")
    if speech is None:
        return {}
    return {
        "speech_epochs": speech["epochs"],
        "speech_steps": speech["steps"][0],
        "best_epochs": ";".join(str(e) for e in speech["best_epoch"]),
        "stopped": "cap" if speech["cap_hit"] else speech["stopped"],
        "speech_wall_s": round(speech["wall_s"]),
        "dae_wall_s": round(dae["wall_s"]) if dae else None,
    }


def config_hash(config) -> str:
    resolved = config_lib.comparable(json.loads(config.to_json(sort_keys=True)))
    return hashlib.sha1(json.dumps(resolved, sort_keys=True).encode()).hexdigest()[:8]


def run_name(config) -> str:
    """``{model}-{features}[-d{code}]-{hash of the resolved config}``: stable across scripts."""
    parts = [config.model, config.data.features]
    if config.model == "proposed":
        parts.append(f"d{config.dae.code_size}")
    return "-".join(parts + [config_hash(config)])


class Experiment:
    """Configs, runs (train + evaluate, reused when finished) and outputs under one ``--out``."""

    def __init__(
        self,
        tag: str,
        args: argparse.Namespace,
        overrides: dict[str, str],
        variant: str | None = None,
    ):
        self.tag = tag
        self.setting = args.setting
        # the base config variant of full mode (default: the feature kind)
        self.variant = variant or (None if self.setting == "paper" else self.setting)
        self.out = Path(args.out).absolute()
        self.results = Path(args.results).absolute() if args.results else self.out
        self.quick = bool(args.quick)
        self.layout = args.layout
        self.seeds = args.seeds
        self.row_seeds = dict(args.row_seeds)
        self.overrides = dict(overrides)
        self.fgd = bool(args.fgd)
        self.beats = bool(args.beats)
        self.rigid = bool(args.rigid)
        self.reevaluate = bool(args.reevaluate)
        self.progress = bool(args.progress)
        self.out.mkdir(parents=True, exist_ok=True)
        self.results.mkdir(parents=True, exist_ok=True)
        self.data = self._dataset(args)
        # Check the overrides once, up front (unknown keys / bad types are one-line errors).
        self.config("proposed", "mfcc")
        self.config("baseline", "mfcc")

    def _dataset(self, args) -> Path:
        if args.data is not None:
            root = Path(args.data).absolute()
            if not root.is_dir():
                raise ConfigError("--data", f"{root} is not a folder")
            return root
        if not self.quick and self.setting != "converged_cpu":
            raise ConfigError(
                "--data",
                "full mode needs a dataset folder (or use --quick for the synthetic corpus)",
            )
        corpus = self.out / "corpus"
        if not (corpus / "split.json").is_file():
            from gesture_jax import synthetic

            kw = (
                dict(utterances=args.utterances, **QUICK_CORPUS)
                if self.quick
                else config_lib.CONVERGED_CPU_CORPUS
            )
            log(self.tag, f"synthesising {kw['utterances']} utterances into {corpus}")
            synthetic.write_corpus(corpus, **kw)
        return corpus

    def config(
        self, model: str, features: str, code_size: int | None = None, *, row_seeds: bool = True
    ):
        """The resolved config of one run: base → data → seeds → --config overrides → the feature
        kind's --row-seeds (unless ``row_seeds`` is False) → this run's settings."""
        config = config_lib.get_config(model, "smoke" if self.quick else self.variant or features)
        config.data.root = str(self.data)
        config.data.layout = self.layout
        if self.seeds is not None:
            config.seeds = int(self.seeds)
        config_lib.apply_overrides(config, self.overrides)
        if row_seeds and features in self.row_seeds:
            config.seeds = self.row_seeds[features]
        config.data.features = features
        if code_size is not None:
            config.dae.code_size = int(code_size)
        config_lib.validate(config)
        return config

    def train_and_evaluate(
        self, model: str, features: str, code_size: int | None = None
    ) -> EvaluatedRun:
        """Train (or resume) and evaluate one configuration; a finished, evaluated run is reused."""
        from gesture_jax import evaluate, train

        config = self.config(model, features, code_size)
        name = run_name(config)
        work = self.out / name
        metrics_file = work / "eval" / "metrics.json"
        run_code_size = config.dae.code_size if model == "proposed" else None
        if metrics_file.is_file() and not self.reevaluate:
            try:
                report = json.loads(metrics_file.read_text())
            except ValueError:
                report = {}
            needed = (
                set(REPORT_KEYS)
                | ({"fgd"} if self.fgd else set())
                | ({"beat_alignment"} if self.beats else set())
                | ({"rigid"} if self.rigid else set())
            )
            if needed <= set(report):
                log(self.tag, f"{name}: finished earlier, reusing {metrics_file}")
                return EvaluatedRun(name, work, model, features, run_code_size, report, True)
        started = time.time()
        log(self.tag, f"{name}: training {model} ({features}, {config.seeds} seeds) in {work}")
        train.fit(config, work, progress=self.progress)
        log(self.tag, f"{name}: evaluating")
        report = evaluate.evaluate(work, fgd=self.fgd, beats=self.beats, rigid_output=self.rigid)
        log(
            self.tag,
            f"{name}: done in {time.time() - started:.0f} s "
            f"(APE {report['mean']['ape']:.2f} ± {report['std']['ape']:.2f})",
        )
        return EvaluatedRun(name, work, model, features, run_code_size, report, False)

    def header(self) -> str:
        """A line saying what the numbers come from (mode, data, seeds, overrides)."""
        c = self.config("proposed", "mfcc", row_seeds=False)
        rows = ", ".join(f"{k}: {n}" for k, n in self.row_seeds.items())
        mode = (
            "quick (smoke config)"
            if self.quick
            else "full (paper config)"
            if self.setting == "paper"
            else f"{self.setting} (gesture_jax.config: the paper's architecture, speech stage "
            f"until {c.speech.patience} epochs without a better dev loss, at most "
            f"{c.speech.epochs}; batch {c.speech.batch_size}, {c.speech.batching} batching)"
        )
        extra = " ".join(f"--config.{k}={v}" for k, v in self.overrides.items())
        return (
            f"Mode: {mode}; data: `{self.data}` ({self.layout} layout); seeds per configuration: "
            f"{c.seeds}"
            + (f" ({rows})" if rows else "")
            + (f"; overrides: `{extra}`" if extra else "")
            + "."
        )


# ----------------------------------------------------------------------------- tables and figures


def fmt(value: float | None, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return f"{value:.{digits}f}"


def pm(mean: float | None, std: float | None, digits: int = 2) -> str:
    if mean is None:
        return "–"
    return fmt(mean, digits) if std is None else f"{fmt(mean, digits)} ± {fmt(std, digits)}"


def markdown(headers: Sequence[str], rows: Iterable[Sequence[object]]) -> str:
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def metric_columns(*metrics: str) -> tuple[str, ...]:
    """CSV columns ``<metric>_mean, <metric>_std`` for each metric, in order."""
    return tuple(f"{m}_{stat}" for m in metrics for stat in ("mean", "std"))


def write_csv(path: Path, headers: Sequence[str], rows: Iterable[dict]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(headers), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in headers})
    write_text(path, buf.getvalue())


def save_figure(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_runs_index(exp: Experiment, name: str, runs: Sequence[EvaluatedRun]) -> None:
    """``OUT/<name>_runs.json``: which work directory produced which row."""
    write_json(
        exp.results / f"{name}_runs.json",
        [
            {
                "name": r.name,
                "workdir": str(r.workdir),
                "model": r.model,
                "features": r.features,
                "code_size": r.code_size,
                "seeds": len(r.report["seeds"]),
                "reused": r.reused,
            }
            for r in runs
        ],
    )
