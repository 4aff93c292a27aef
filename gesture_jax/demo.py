"""``gesture-jax demo``: the main job on a fresh machine, end to end on the embedded corpus.

synthesise a corpus → train the proposed model and the baseline (several seeds each, vmapped) →
evaluate both on the held-out split → generate BVH + MP4 for one held-out utterance → print the
results tables (the paper's metrics; follows the speech) and the paths. Sized to finish in minutes
on two CPU cores: the ``follow`` config, smoke-sized networks changed so that they follow the
speech (docs/following-the-speech.md). ``sampled=True`` (``--sampled``) also trains and evaluates
the sampled model (``proposed:sampled``, docs/sampling.md) beside them, several minutes more.
"""

from __future__ import annotations

import json
import time
from concurrent.futures import as_completed
from pathlib import Path

from gesture_jax import config as config_lib
from gesture_jax import evaluate, evaluate_tables, generate, synthetic, train
from gesture_jax.fileio import write_text
from gesture_jax.step_pool import StepPool

DEMO_UTTERANCES = 100  # 3-5 s each: 5.3 min of training speech (fewer leave too few beats)
DEMO_SEEDS = 3
MODELS = ("proposed", "baseline")
SAMPLED = "sampled"  # the sampled model's run (proposed:sampled), with --sampled
DEMO_CORPUS = dict(seed=0, min_seconds=3.0, max_seconds=5.0, test_fraction=0.2)  # 3-5 s each


def demo_config(model: str, corpus: Path, seeds: int):
    """The ``follow`` config of ``model`` (one of MODELS) on the demo corpus, or for SAMPLED the
    ``sampled`` variant of the proposed model."""
    config = (
        config_lib.get_config("proposed", "sampled")
        if model == SAMPLED
        else config_lib.get_config(model, "follow")
    )
    config.data.root = str(corpus)
    config.seeds = seeds
    return config


def train_model(model: str, corpus: Path, seeds: int, work: Path) -> None:
    """Train ``model``'s demo config in ``work`` (resuming)."""
    train.fit(demo_config(model, corpus, seeds), work, progress=False)


def evaluate_model(work: Path) -> dict:
    """Evaluate the run in ``work``; returns the report. Two parts the demo's tables do not show
    are left out: the rigid (.bvh) scoring, which fits every seed's output for every test file
    (≈ 70 s per model on the demo), and FGD, which trains a feature extractor per run;
    ``gesture-jax evaluate --workdir W`` adds both. A sampled run gets its sampled report
    (``evaluate_sampled.DEFAULT_SAMPLES`` samples per file and seed)."""
    return evaluate.evaluate(work, fgd=False, rigid_output=False)


def end_to_end(
    workdir: str | Path,
    utterances: int | None = None,
    seeds: int | None = None,
    sampled: bool = False,
) -> dict:
    """The whole demo in ``workdir`` (resumable: finished steps are reused), with the sampled
    model too when ``sampled``; returns the reports."""
    root = Path(workdir).absolute()
    utterances = DEMO_UTTERANCES if utterances is None else utterances
    seeds = DEMO_SEEDS if seeds is None else seeds
    corpus = root / "corpus"
    started = time.time()
    if not (corpus / "split.json").is_file():
        print(f"[demo] synthesising {utterances} utterances into {corpus}", flush=True)
        synthetic.write_corpus(corpus, utterances=utterances, **DEMO_CORPUS)
    test_name = json.loads((corpus / "split.json").read_text())["test"][0]
    runs = (SAMPLED, *MODELS) if sampled else MODELS  # the longest first
    print(
        f"[demo] training and evaluating {', '.join(runs[:-1])} and {runs[-1]} ({seeds} seeds "
        "each, one compiled call per stage), then generating gestures for held-out "
        f"{test_name}.wav, in "
        f"{len(MODELS)} worker processes",
        flush=True,
    )
    # two processes: a training step of these small networks keeps about one core busy. Each
    # model's evaluation starts as soon as it is trained, and the generation beside the
    # proposed model's evaluation (it finishes last: it has a DAE stage before its speech stage)
    rerun = f"rerun `gesture-jax demo --workdir {root}` to resume"
    with StepPool(len(MODELS), root / "logs", rerun) as pool:
        training = {
            pool.submit(f"train {m}", train_model, m, corpus, seeds, root / m): m for m in runs
        }
        evaluations = {}
        for trained in as_completed(training):
            model = training[trained]
            trained.result()
            print(f"[demo] {model} trained ({time.time() - started:.0f} s)", flush=True)
            evaluations[model] = pool.submit(f"evaluate {model}", evaluate_model, root / model)
            if model == "proposed":
                generation = pool.submit(
                    "generate",
                    generate.generate_files,
                    root / model,
                    corpus / f"{test_name}.wav",
                    root / "gestures" / test_name,
                )
        reports = [evaluations[m].result() for m in runs]
        outputs = generation.result()
    tables = [
        evaluate_tables.markdown_table(reports),
        evaluate_tables.follows_table(reports, labels=runs),
    ]
    if sampled:
        tables.append(evaluate_tables.sampled_table([reports[0]], labels=[SAMPLED]))
    table = "\n\n".join(tables)
    write_text(root / "results.md", table + "\n")
    print("\n" + table + "\n")
    print(f"[demo] finished in {time.time() - started:.0f} s")
    for path in [
        root / "results.md",
        *(root / m / "eval" / "metrics.json" for m in runs),
        *outputs,
    ]:
        print(f"  {path}")
    return {"reports": reports, "outputs": outputs}
