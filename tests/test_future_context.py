"""``data.future_context``: windows of past + 1 + future frames, in training, generation and
streaming; runs recorded before the field keep the symmetric window."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import assert_within, tiny_config

from gesture_jax import config as config_lib
from gesture_jax import data as data_lib
from gesture_jax import generate, streaming, synthetic, train
from gesture_jax.errors import ConfigError

SR = 16000
FUTURE = 3


def test_windows_hold_past_current_and_future_frames():
    speech = np.arange(10 * 2, dtype=np.float32).reshape(10, 2)
    silence = np.full(2, -1.0, np.float32)
    ws = data_lib.build_windowed_set(
        ["a"], [{"speech": speech, "silence": silence, "motion": np.zeros((10, 6))}], 4, FUTURE
    )
    assert ws.width == 4 + 1 + FUTURE and len(ws.padded) == 10 + 4 + FUTURE
    for i, s in enumerate(ws.starts):
        window = ws.padded[s : s + ws.width]
        for k, row in enumerate(window):
            j = i - 4 + k  # feature frame in the window's slot k
            np.testing.assert_array_equal(row, speech[j] if 0 <= j < 10 else silence)
    ((got, sil),) = ws.file_features()
    np.testing.assert_array_equal(got, speech)
    np.testing.assert_array_equal(sil, silence)
    assert data_lib.window_width(30) == 61  # the paper's window when no future is given


def test_the_field_defaults_to_the_paper_and_old_configs_load():
    config = config_lib.get_config("proposed", "mfcc")
    assert config.data.future_context == -1 and data_lib.future_frames(config.data) == 30
    old = config_lib.get_config("proposed", "smoke")
    with old.data.unlocked():
        del old.data["future_context"]
    restored = config_lib.with_added_fields(old)
    assert data_lib.future_frames(restored.data) == restored.data.context == 15
    assert "future_context" not in config_lib.comparable(restored.to_dict())["data"]
    config.data.future_context = -2
    with pytest.raises(ConfigError, match="data.future_context"):
        config_lib.validate(config)


@pytest.fixture(scope="module")
def short_future(rel_corpus, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("future")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(train, "plot_losses", lambda *args, **kwargs: None)
        return train.fit(
            tiny_config(rel_corpus, **{"data.future_context": FUTURE}), workdir, progress=False
        )


def test_streaming_waits_only_for_the_future_frames(short_future):
    signal, _ = synthetic.utterance(np.random.default_rng(3), 3.0, sr=SR)
    gen = generate.Generator(short_future, 0)
    assert gen.predictor.future == FUTURE and gen.predictor.context == 15
    stream = streaming.StreamingGenerator(gen, SR)
    assert stream.window == 15 + 1 + FUTURE
    assert stream.latency_s == pytest.approx(FUTURE / 20 + 0.01)
    assert len(stream.push(signal[: FUTURE * 800])) == 0  # the first pose needs FUTURE + 1
    early = stream.push(signal[FUTURE * 800 : 2 * SR])
    assert len(early) == 39 - FUTURE  # 39 final feature frames after 2 s
    got = np.concatenate([early, stream.push(signal[2 * SR :]), stream.flush()])
    assert_within(got, gen(signal, SR), streaming.offline_difference_bound(gen, signal, SR))
