"""The quick subset CI also runs on the lowest dependency versions pyproject.toml allows and with
DeprecationWarnings as errors (issue 20): a tiny run trained, interrupted and resumed, then
evaluated, generated from and streamed, through the library (the CLI would hide warnings).

``pytest -k floor_subset`` selects it (with :mod:`test_dependencies`, CI's quick subset). Its
DeprecationWarnings are errors in every run (``pytestmark``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import soundfile
from helpers import assert_states_equal, assert_within, tiny_config

from gesture_jax import evaluate, generate, streaming, train

pytestmark = [
    pytest.mark.usefixtures("no_loss_plots"),
    pytest.mark.filterwarnings("error::DeprecationWarning"),
]


def test_floor_subset_train_resume_evaluate_generate_stream(rel_corpus, rel_trained, tmp_path):
    work, config = tmp_path / "W", tiny_config(rel_corpus)
    partial = train.fit(config, work, progress=False, stop_after_epochs={"speech": 1})
    assert int(np.asarray(partial.states["speech"].epoch)[0]) == 1
    resumed = train.fit(config, work, progress=False)
    assert_states_equal(resumed.states, rel_trained[1].states)  # bitwise the uninterrupted run

    report = evaluate.evaluate(work, fgd=False, beats=False, rigid_output=False, follows=False)
    assert json.loads((work / "eval" / "metrics.json").read_text())["mean"] == report["mean"]
    assert all(np.isfinite(report["mean"][k]) and report["mean"][k] > 0 for k in ("ape", "mae"))

    name = json.loads((rel_corpus / "split.json").read_text())["test"][0]
    speech, sr = soundfile.read(rel_corpus / f"{name}.wav", dtype="float32")
    written = generate.generate_files(
        work, rel_corpus / f"{name}.wav", tmp_path / "out", video=False
    )
    raw = np.load(next(p for p in written if p.name.endswith(".raw.npy")))
    assert raw.shape[0] == int(20 * len(speech) // sr) and raw.shape[2] == 3

    gen = generate.load_generator(work)
    stream = streaming.StreamingGenerator(gen, sr)
    chunk = sr // 10
    parts = [stream.push(speech[i : i + chunk]) for i in range(0, len(speech), chunk)]
    streamed = np.concatenate([*parts, stream.flush()])
    assert_within(streamed, gen(speech, sr), streaming.offline_difference_bound(gen, speech, sr))
