"""The real ZEGGS pair (``../shared/data/real``): one recording split 80/20 in time by a split
file."""

from __future__ import annotations

import json
import shutil

import numpy as np
from helpers import smoke_config

from gesture_jax import cli, evaluate
from gesture_jax import data as data_lib


def test_train_and_evaluate_on_one_real_pair_split_in_time(real_data, tmp_path):
    root = tmp_path / "zeggs"
    root.mkdir()
    for suffix in (".wav", ".bvh"):
        shutil.copy(real_data / f"067_Speech_2_x_1_0{suffix}", root / f"067_Speech_2_x_1_0{suffix}")
    duration = 68.8
    cut = round(0.8 * duration, 2)
    (root / "split.json").write_text(
        json.dumps(
            {
                "train": [{"name": "067_Speech_2_x_1_0", "start_s": 0.0, "end_s": cut}],
                "test": [{"name": "067_Speech_2_x_1_0", "start_s": cut, "end_s": duration}],
            }
        )
    )
    config = smoke_config(
        root, seeds=1, **{"dae.epochs": 2, "speech.epochs": 2, "speech.hidden": 16}
    )
    dataset = data_lib.load_dataset(config.data, None)
    train_set, test_set = dataset.splits["train"], dataset.splits["test"]
    assert train_set.num_frames == int(round(cut * 20))
    assert test_set.num_frames == int(round(duration * 20)) - int(round(cut * 20))
    assert dataset.motion_dim == 96 * 6  # 75 joints + 21 End Sites, pos+vel
    workdir = tmp_path / "run"
    argv = [
        "train",
        "--config",
        "proposed:smoke",
        "--workdir",
        str(workdir),
        f"--config.data.root={root}",
        "--config.seeds=1",
        "--config.dae.epochs=2",
        "--config.speech.epochs=2",
        "--config.speech.hidden=16",
    ]
    assert cli.main(argv) == 0
    report = evaluate.evaluate(workdir, fgd=False, beats=True)
    assert report["test_files"] == [test_set.names[0]]
    assert np.isfinite(report["mean"]["ape"]) and report["static_mean_pose"]["ape"] > 0
