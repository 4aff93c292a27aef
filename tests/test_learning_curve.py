"""experiments/learning_curve.py: nested splits, the fixed-step schedule and the diagnosis columns,
on a quick run (smoke config, tiny corpus, one seed)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from helpers import load_experiment

TINY = [
    "--quick",
    "--no-progress",
    "--no-beats",
    "--no-rigid",
    "--config.seeds=1",
    "--config.dae.epochs=1",
    "--config.speech.hidden=8",
    "--config.dae.code_size=8",
    "--dev-files=1",
    "--test-files=1",
    "--steps=8",
]


@pytest.fixture(scope="module")
def lc():
    return load_experiment("learning_curve")


def test_nested_splits_share_dev_and_test(lc, tiny_corpus, tmp_path):
    files = lc.nested_splits(tiny_corpus, tmp_path, [0.2, 0.5], dev_files=2, test_files=3)
    small, large = (json.loads(files[m].read_text()) for m in (0.2, 0.5))
    assert small["dev"] == large["dev"] and small["test"] == large["test"]
    assert len(small["test"]) == 3 and len(small["dev"]) == 2
    assert large["train"][: len(small["train"])] == small["train"]  # nested
    assert len(large["train"]) > len(small["train"])
    assert not set(large["train"]) & set(large["test"] + large["dev"])
    with pytest.raises(lc.common.ConfigError, match="min to train on"):
        lc.nested_splits(tiny_corpus, tmp_path, [60.0], dev_files=2, test_files=3)


def test_quick_curve_has_fixed_steps_and_diagnosis(lc, tiny_corpus, tmp_path):
    out = tmp_path / "lc"
    argv = ["--data", str(tiny_corpus), "--out", str(out), "--sizes", "0.2,0.5", "--parts", "curve"]
    assert lc.common.main_wrapper(lc.main, argv + TINY) == 0
    with open(out / "learning_curve.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["model"], r["train_minutes"] < "0.3") for r in rows] == [
        ("proposed", True),
        ("baseline", True),
        ("proposed", False),
        ("baseline", False),
    ]
    small, large = rows[0], rows[2]
    assert int(small["epochs"]) > int(large["epochs"])  # fewer frames, more epochs ...
    for r in rows:  # ... for about the same number of optimiser steps (within one epoch's)
        assert abs(int(r["steps"]) - 8) <= int(r["steps"]) / int(r["epochs"])
    for r in rows[::2]:  # proposed: DAE reconstruction and code-prediction error measured
        assert float(r["dae_recon_ape_mean"]) >= 0 and float(r["code_mse_test_mean"]) > 0
    assert rows[1]["dae_recon_ape_mean"] == ""
    assert (out / "learning_curve.png").stat().st_size > 0
    assert "learning_curve.py" in (out / "learning_curve.md").read_text()
    diag = json.loads((Path(small["workdir"]) / "eval" / "diagnosis.json").read_text())
    assert set(diag) >= {"train_ape", "test_ape", "code_mse_train", "dae_recon_jerk"}
