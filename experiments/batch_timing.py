"""Speech-stage epoch time per batching and batch size at the ``converged_cpu`` setting: the
measurement behind ``config.CONVERGED_CPU_BATCH`` / ``CONVERGED_CPU_BATCHING``.

    nice -n 19 python experiments/batch_timing.py --data runs/converged_cpu/corpus \
        --work runs/converged_cpu/timing --out experiments/results/converged_cpu

Each candidate (i.i.d. windows, or runs of ``batch / RUNS_PER_BATCH`` windows) trains the
``converged_cpu`` baseline (the speech stage alone: the proposed model's differs only in its 325
outputs instead of 384), one seed, ``--epochs`` epochs on the first ``--train-files`` training
files and the whole dev split, in a work directory of its own (a rerun reuses finished ones). The
first epoch includes compilation; the later ones are timed (from ``W/training.json``) and the
fastest, the one least slowed by other jobs, gives training windows per second (the median too).
Writes ``OUT/batch_timing.{json,md}`` with the load average around each candidate (the machine is
shared: compare rows timed close together).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

from gesture_jax import config as config_lib  # noqa: E402
from gesture_jax.fileio import write_json, write_text  # noqa: E402

RUNS_PER_BATCH = 32  # runs batching's R: fewer runs per batch cost quality (docs/performance.md)
CANDIDATES = (
    ("windows", 32),
    ("windows", 128),
    ("windows", 512),
    ("windows", 2048),
    ("runs", 128),
    ("runs", 512),
    ("runs", 2048),
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="the converged_cpu corpus (with split.json)")
    p.add_argument("--work", required=True, help="folder for the candidates' work directories")
    p.add_argument("--out", required=True, help="folder for batch_timing.{json,md}")
    p.add_argument("--train-files", type=int, default=30, help="training files to time on")
    p.add_argument("--epochs", type=int, default=3, help="epochs per candidate (first untimed)")
    return p


def timing_split(data: Path, work: Path, files: int) -> tuple[Path, int]:
    """A split file with the corpus's first ``files`` training files and its dev and test."""
    split = json.loads((data / "split.json").read_text())
    split["train"] = sorted(split["train"])[:files]
    path = work / f"split_train{files}.json"
    write_json(path, split)
    return path, len(split["train"])


def candidate(data: Path, split: Path, batching: str, batch: int, epochs: int):
    config = config_lib.get_config("baseline", "converged_cpu")
    config.data.root, config.data.split_file = str(data), str(split)
    config.seeds, config.speech.epochs, config.speech.patience = 1, epochs, 0
    config.speech.batching, config.speech.batch_size = batching, batch
    if batching == "runs":
        config.speech.run_length = batch // RUNS_PER_BATCH
    config_lib.validate(config)
    return config


def measure(args) -> dict:
    from gesture_jax import train

    data, work = Path(args.data).absolute(), Path(args.work).absolute()
    work.mkdir(parents=True, exist_ok=True)
    split, files = timing_split(data, work, args.train_files)
    earlier = Path(args.out) / "batch_timing.json"  # a rerun keeps the loads of reused epochs
    earlier = json.loads(earlier.read_text())["candidates"] if earlier.is_file() else []
    rows = []
    for batching, batch in CANDIDATES:
        config = candidate(data, split, batching, batch, args.epochs)
        name = f"{batching}-b{batch}"
        load_before = [round(x, 2) for x in os.getloadavg()]
        started = time.time()
        train.fit(config, work / name, progress=False)
        record = json.loads((work / name / "training.json").read_text())["speech"]
        frames = json.loads((work / name / "dataset.json").read_text())["frames"]["train"]
        timed = [w for w in record["epoch_wall_s"][1:] if w is not None]
        same = [r for r in earlier if r["epoch_wall_s"] == record["epoch_wall_s"]]
        when = same[0] if same else {}
        epoch_s = min(timed)
        rows.append(
            {
                "batching": batching,
                "batch_size": batch,
                "run_length": batch // RUNS_PER_BATCH if batching == "runs" else None,
                "steps_per_epoch": record["steps"][0] // record["epochs"],
                "train_windows": frames,
                "epoch_wall_s": record["epoch_wall_s"],
                "timed_epoch_s": epoch_s,
                "median_epoch_s": statistics.median(timed),
                "windows_per_s": frames / epoch_s,
                "dev_loss": record["best_dev"][0],
                "load_before": when.get("load_before", load_before),
                "load_after": when.get("load_after", [round(x, 2) for x in os.getloadavg()]),
                "session_s": when.get("session_s", round(time.time() - started, 1)),
            }
        )
        common.log("timing", f"{name}: {epoch_s:.1f} s per epoch, {frames / epoch_s:.0f} win/s")
    return {"train_files": files, "epochs": args.epochs, "candidates": rows}


def markdown(result: dict, command: str) -> str:
    head = [
        "batching",
        "batch",
        "K (runs)",
        "steps / epoch",
        "fastest timed epoch (s)",
        "median (s)",
        "windows / s",
        "steps / s",
        "dev loss after the epochs (cm²)",
        "load avg before → after",
    ]
    body = [
        [
            r["batching"],
            r["batch_size"],
            r["run_length"] or "–",
            r["steps_per_epoch"],
            f"{r['timed_epoch_s']:.1f}",
            f"{r['median_epoch_s']:.1f}",
            f"{r['windows_per_s']:.0f}",
            f"{r['steps_per_epoch'] / r['timed_epoch_s']:.2f}",
            f"{r['dev_loss']:.1f}",
            f"{r['load_before'][0]} → {r['load_after'][0]}",
        ]
        for r in result["candidates"]
    ]
    return "\n".join(
        [
            "# Speech-stage epoch time per batching and batch size (converged_cpu baseline, "
            "1 seed)",
            "",
            f"`{command}`",
            "",
            f"{result['train_files']} training files, {result['epochs']} epochs per candidate; "
            "windows / s are from the fastest of all but the first epoch (compilation), dev "
            "evaluation included. Runs batching: R = 32 runs of K = batch / 32 windows. The dev "
            "loss is after the same few epochs (a different number of steps per candidate), not "
            "a quality comparison.",
            "",
            common.markdown(head, body),
            "",
        ]
    )


def main(argv: Sequence[str] | None = None) -> dict:
    args = build_parser().parse_args(argv)
    result = measure(args)
    out = Path(args.out)
    command = "python experiments/batch_timing.py " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    write_json(out / "batch_timing.json", {"command": command, **result})
    write_text(out / "batch_timing.md", markdown(result, command))
    print(markdown(result, command))
    return result


if __name__ == "__main__":
    sys.exit(common.main_wrapper(main))
