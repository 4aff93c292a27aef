"""experiments/real_speech_report.py: the measures of generated hands against recordings."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import load_experiment

from gesture_jax import metrics
from gesture_jax.errors import GestureError

report = load_experiment("real_speech_report")


def test_best_lag_finds_motion_after_the_sound():
    rng = np.random.default_rng(0)
    loud = np.convolve(rng.random(400), np.ones(5) / 5, mode="same")
    speed = 50.0 + 100.0 * np.roll(loud, 3)  # the hands move 3 frames (0.15 s) after the sound
    row = report.following(speed, loud)
    assert row["best_lag"] == 3 and row["r_best"] == pytest.approx(1.0, abs=1e-3)
    assert row["r"] == pytest.approx(metrics.pearson(speed, loud)) and row["r"] < 0.9
    assert row["mean_speed"] == pytest.approx(speed.mean())


def test_silence_frames_with_moving_hands():
    loud = np.ones(100)
    loud[:20] = 0.01  # under 5 % of the 95th percentile: silence
    speed = np.full(100, 30.0)
    speed[:5] = 2.0  # still in 5 of the 20 silent frames
    row = report.following(speed, loud)
    assert row["silent_frames"] == 20 and row["silent_moving"] == pytest.approx(15 / 20)


def test_levels_and_the_folder_of_recordings(tmp_path, capsys):
    x = np.sin(np.arange(1000) / 5.0).astype(np.float32) * 0.3
    for db in (-30.0, -20.0, 0.0):
        assert 20 * np.log10(np.abs(report.at_peak(x, db)).max()) == pytest.approx(db, abs=1e-5)
    assert np.array_equal(report.at_peak(x, None), x)  # its own level
    (tmp_path / "notes.txt").write_text("no audio here")
    with pytest.raises(GestureError, match="no audio files"):
        report.recordings(tmp_path)
    rc = report.main(["--demo", str(tmp_path), "--audio", str(tmp_path), "--results", "x"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith(f"error: {tmp_path}: no audio files") and "\n" not in err
