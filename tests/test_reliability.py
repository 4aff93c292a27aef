"""Reliability (issue 6) through the library: bad input of every kind is a typed error naming the
file and the problem; training survives SIGKILL and damaged checkpoints bitwise; outputs are
written atomically; a non-finite loss stops training; runs are deterministic; nothing is pickled.

The command-line side of the same cases (one ``error:`` line, exit status 2) is in test_cli.py;
both use the damaged inputs of faults.py and the tiny trained run of conftest.py.
"""

from __future__ import annotations

import json
import random
import re
import shutil
import signal
import subprocess
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import soundfile
from faults import (
    BAD_AUDIO,
    BAD_BVH,
    SR,
    break_bvh,
    damage_newest,
    nan_codes,
    renamed_skeleton,
    voiced_tone,
    write_audio,
)
from helpers import (
    GESTURE_JAX,
    REPO,
    TINY,
    assert_states_equal,
    copy_corpus,
    first_train_name,
    subprocess_env,
    temp_files,
    tiny_config,
    tiny_flags,
)

from gesture_jax import (
    audio,
    bvh,
    data_features,
    fileio,
    generate,
    kinematics,
    stages,
    train,
)
from gesture_jax import config as config_lib
from gesture_jax import data as data_lib
from gesture_jax import run as run_lib
from gesture_jax.checkpoint import StageCheckpoints
from gesture_jax.errors import (
    AudioError,
    BvhError,
    ConfigError,
    DatasetError,
    TrainingDivergedError,
    WorkdirError,
)
from gesture_jax.workdir import FEATURE_CACHE_VARIABLE, Workdir

pytestmark = pytest.mark.usefixtures("no_loss_plots")


# ----------------------------------------------------------------------------- bad and odd audio


# Accepted: mixed to mono, any rate >= 4 kHz, MP3, and a truncated data chunk is read as far as it
# goes
# (with a warning).
GOOD_AUDIO = {
    "stereo": SR,
    "six_channel": SR,
    "rate_8k": 8000,
    "rate_96k": 96000,
    "mp3": SR,
    "silence": SR,
    "clip_0_1s": SR,
    "truncated_data_chunk": SR,
}


@pytest.mark.parametrize("kind", sorted(BAD_AUDIO))
def test_bad_audio_is_a_typed_error_naming_the_file(kind, tmp_path):
    path = write_audio(kind, tmp_path)
    with pytest.raises(AudioError) as err:
        audio.read_audio(path)
    assert err.value.path == str(path)
    assert BAD_AUDIO[kind] in err.value.problem
    assert str(err.value).startswith(f"{path}: ")


@pytest.mark.parametrize("kind", sorted(GOOD_AUDIO))
def test_odd_but_valid_audio_loads_as_mono_with_the_right_frame_count(kind, tmp_path):
    path = write_audio(kind, tmp_path)
    if kind == "truncated_data_chunk":
        with pytest.warns(
            UserWarning,
            match=rf"{re.escape(str(path))}: truncated WAV: its header declares 1\.00 s "
            r"of audio but the file holds 0\.50 s",
        ):
            signal_, sr = audio.read_audio(path)
    else:
        signal_, sr = audio.read_audio(path)
    assert sr == GOOD_AUDIO[kind] and signal_.ndim == 1 and signal_.dtype == np.float32
    assert np.isfinite(signal_).all() and np.abs(signal_).max() <= 1.0
    info = soundfile.info(path)
    if kind == "truncated_data_chunk":  # the samples that are there, no more (and no error)
        raw = path.read_bytes()
        assert (
            raw[36:40] == b"data" and int.from_bytes(raw[40:44], "little") == 2 * SR
        )  # header: 1 s
        assert len(signal_) == (path.stat().st_size - 44) // 2 < SR
        np.testing.assert_allclose(signal_, voiced_tone(1.0)[: len(signal_)], atol=1 / 32768 + 1e-6)
    elif kind == "mp3":
        assert abs(len(signal_) - SR) <= 0.02 * SR
    else:
        assert len(signal_) == info.frames
    if kind in ("stereo", "six_channel"):  # channels are averaged
        raw, _ = soundfile.read(path, dtype="float32", always_2d=True)
        np.testing.assert_allclose(signal_, raw.mean(axis=1), atol=1e-6)
    for kind_ in ("mfcc", "spectro", "pros"):
        feats = audio.features(signal_, sr, kind_)
        assert feats.shape == (audio.n_frames(len(signal_), sr), audio.FEATURE_DIMS[kind_])
        assert np.isfinite(feats).all()


def test_silence_has_undefined_pitch_and_gives_zero_prosody(tmp_path):
    signal_, sr = audio.read_audio(write_audio("silence", tmp_path))
    pros = audio.prosody(signal_, sr)
    assert pros.shape == (20, 4)
    np.testing.assert_array_equal(pros, 0.0)  # Praat finds no pitch: defined as 0, not NaN
    np.testing.assert_array_equal(
        audio.features(signal_, sr, "mfcc"), audio.silence("mfcc", sr)[None].repeat(20, 0)
    )


@pytest.mark.parametrize(
    "kind,frames",
    [("clip_0_1s", 2), ("silence", 20), ("six_channel", 20), ("rate_96k", 20), ("rate_8k", 20)],
)
def test_generation_on_odd_audio(rel_trained, tmp_path, kind, frames):
    """0.1 s is shorter than one 61-frame context window: it is padded with silence, one frame per
    50 ms."""
    workdir, run = rel_trained
    paths = generate.generate_files(
        workdir, write_audio(kind, tmp_path / "in"), tmp_path / "out", video=False
    )
    positions = np.load(paths[0], allow_pickle=False)
    assert positions.shape == (frames, len(run.skeleton.joints), 3) and np.isfinite(positions).all()
    assert bvh.read(paths[1]).num_frames == frames
    assert temp_files(tmp_path) == []


def test_audio_shorter_than_one_frame_is_refused_with_no_output(rel_trained, tmp_path):
    workdir, _ = rel_trained
    wav = write_audio("clip_30ms", tmp_path)
    with pytest.raises(AudioError, match=r"30\.0 ms long: shorter than one 50 ms frame") as err:
        generate.generate_files(workdir, wav, tmp_path / "out")
    assert err.value.path == str(wav)
    assert sorted(p.name for p in tmp_path.iterdir()) == [wav.name]


# ----------------------------------------------------------------------------- bad BVH


@pytest.mark.parametrize("kind", sorted(BAD_BVH))
def test_bad_bvh_is_a_typed_error_naming_file_line_and_problem(kind, rel_corpus, tmp_path):
    text = (rel_corpus / "utt000.bvh").read_text()
    path = tmp_path / f"{kind}.bvh"
    path.write_text(break_bvh(kind, text))
    with pytest.raises(BvhError) as err:
        bvh.read(path)
    where, what = BAD_BVH[kind]
    assert err.value.path == str(path)
    match = re.fullmatch(r"line (\d+): (.*)", err.value.problem)
    assert match, err.value.problem
    assert re.search(what, match.group(2)), err.value.problem
    if where is not None:
        lines = path.read_text().splitlines()
        expected = len(lines) if where == "last" else lines.index("MOTION") + 4 + where
        assert int(match.group(1)) == expected, err.value.problem


def test_dataset_mixing_skeletons_is_refused(rel_corpus, tmp_path):
    corpus = copy_corpus(rel_corpus, tmp_path / "corpus")
    other = json.loads((corpus / "split.json").read_text())["dev"][0]
    odd = corpus / f"{other}.bvh"
    odd.write_text(renamed_skeleton(odd.read_text()))
    with pytest.raises(DatasetError) as err:
        data_lib.load_dataset(tiny_config(corpus).data, None)
    assert err.value.path == str(odd)
    assert re.search(
        rf"different skeleton from the first training file {first_train_name(corpus)}\.bvh: "
        r"node \d+ is 'LeftPalm' instead of 'LeftHand'",
        err.value.problem,
    ), err.value.problem


@pytest.mark.parametrize("change", ["renamed_joint", "longer_bone"])
def test_generation_retargets_onto_a_different_skeleton(rel_trained, rel_corpus, tmp_path, change):
    workdir, _ = rel_trained
    text = (rel_corpus / "utt001.bvh").read_text()
    if change == "renamed_joint":
        text = renamed_skeleton(text)
    else:  # the first OFFSET after the root's: a longer spine
        offsets = [m.start() for m in re.finditer("OFFSET", text)]
        line_end = text.index("\n", offsets[1])
        text = text[: offsets[1]] + "OFFSET 0.000000 25.000000 0.000000" + text[line_end:]
    reference = tmp_path / "other_skeleton.bvh"
    reference.write_text(text)
    paths = generate.generate_files(
        workdir,
        write_audio("clip_0_1s", tmp_path / "in"),
        tmp_path / "out",
        video=False,
        skeleton=reference,
    )
    target = bvh.read(reference)
    clip = bvh.read(paths[1])
    assert clip.same_skeleton(target) == [] and clip.num_frames == 2
    pos = kinematics.positions(clip)
    lengths = np.linalg.norm(pos[:, 1:] - pos[:, target.parents[1:]], axis=-1)
    bones = np.linalg.norm(target.offsets[1:], axis=-1)
    np.testing.assert_allclose(lengths, np.broadcast_to(bones, lengths.shape), atol=1e-4)


# ----------------------------------------------------------------------------- datasets


def test_audio_without_motion_and_motion_without_audio(rel_corpus, tmp_path):
    corpus = copy_corpus(rel_corpus, tmp_path / "a")
    (corpus / "utt001.bvh").unlink()
    with pytest.raises(DatasetError, match=r"has no motion file utt001\.bvh") as err:
        data_lib.discover(corpus, "generic")
    assert err.value.path == str(corpus / "utt001.wav")
    corpus = copy_corpus(rel_corpus, tmp_path / "b")
    (corpus / "utt002.wav").unlink()
    with pytest.raises(DatasetError, match=r"has no audio file utt002\.wav") as err:
        data_lib.discover(corpus, "generic")
    assert err.value.path == str(corpus / "utt002.bvh")


def _shorten_audio(wav: Path, seconds: float) -> None:
    x, sr = soundfile.read(wav, dtype="float32")
    soundfile.write(wav, x[: len(x) - int(seconds * sr)], sr, subtype="PCM_16")


def test_audio_and_motion_of_very_different_lengths_are_refused(rel_corpus, tmp_path):
    corpus = copy_corpus(rel_corpus, tmp_path / "corpus")
    name = first_train_name(corpus)
    x, sr = soundfile.read(corpus / f"{name}.wav", dtype="float32")
    soundfile.write(corpus / f"{name}.wav", x[: len(x) // 3], sr, subtype="PCM_16")
    with pytest.raises(DatasetError) as err:
        data_lib.load_dataset(tiny_config(corpus).data, None)
    assert err.value.path == str(corpus / f"{name}.bvh")
    assert re.fullmatch(
        r"audio \(\d\.\d\d s\) and motion \(\d\.\d\d s\) lengths differ too much", err.value.problem
    )


def test_length_mismatch_above_the_threshold_warns_and_cuts(rel_corpus, tmp_path):
    corpus = copy_corpus(rel_corpus, tmp_path / "corpus")
    name = first_train_name(corpus)
    _shorten_audio(corpus / f"{name}.wav", 0.6)
    pair = data_lib.Pair(name, corpus / f"{name}.wav", corpus / f"{name}.bvh")
    config = tiny_config(corpus, **{"data.max_length_mismatch_s": 0.5})
    with pytest.warns(
        RuntimeWarning,
        match=rf"{name}\.bvh: audio and motion lengths differ by 0\.60 s; cut to the "
        "shorter",
    ):
        (item,) = data_lib.extract_all([(pair, None)], config.data, None)
    signal_, sr = audio.read_audio(pair.audio)
    assert len(item["speech"]) == len(item["motion"]) == audio.n_frames(len(signal_), sr)
    config.data.max_length_mismatch_s = 0.7
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        data_lib.extract_all([(pair, None)], config.data, None)


def test_empty_split_missing_folder_and_escaping_split_entries(rel_corpus, tmp_path):
    corpus = copy_corpus(rel_corpus, tmp_path / "corpus")
    split = json.loads((corpus / "split.json").read_text())
    config = tiny_config(corpus)
    (corpus / "split.json").write_text(json.dumps({**split, "train": []}))
    with pytest.raises(DatasetError, match="the train split is empty") as err:
        data_lib.load_dataset(config.data, None)
    assert err.value.path == str(corpus / "split.json")
    for entry in ("../x", "/etc/passwd", "sub/../../outside", f"../{corpus.name}2/utt000"):
        (corpus / "split.json").write_text(json.dumps({**split, "dev": [entry]}))
        with pytest.raises(DatasetError, match="points outside the dataset root") as err:
            data_lib.load_dataset(config.data, None)
        assert err.value.path == str(corpus / "split.json") and repr(entry) in err.value.problem
    missing = tiny_config(tmp_path / "no_such_folder")
    with pytest.raises(DatasetError, match="dataset folder does not exist") as err:
        data_lib.load_dataset(missing.data, None)
    assert err.value.path == str(tmp_path / "no_such_folder")
    with pytest.raises(DatasetError, match="no dataset folder given"):
        data_lib.load_dataset(tiny_config("").data, None)


def test_a_damaged_feature_cache_entry_is_recomputed(rel_corpus, tmp_path):
    config = tiny_config(rel_corpus)
    pair = data_lib.discover(rel_corpus, "generic")[0]
    (fresh,) = data_lib.extract_all([(pair, None)], config.data, tmp_path)
    (entry,) = tmp_path.glob("*.npz")
    for damage in (
        lambda b: b[: len(b) // 2],
        lambda b: b[:200] + bytes([b[200] ^ 0xFF]) + b[201:],
    ):
        entry.write_bytes(damage(entry.read_bytes()))
        (again,) = data_lib.extract_all([(pair, None)], config.data, tmp_path)
        for key in fresh:
            np.testing.assert_array_equal(again[key], fresh[key])
        with np.load(entry, allow_pickle=False) as f:  # rewritten whole
            np.testing.assert_array_equal(f["speech"], fresh["speech"])


def test_work_directories_share_the_folder_the_feature_cache_variable_names(
    rel_corpus, tmp_path, monkeypatch
):
    monkeypatch.delenv(FEATURE_CACHE_VARIABLE, raising=False)
    assert Workdir(tmp_path / "a").cache == tmp_path / "a" / "cache"
    shared = tmp_path / "shared"
    monkeypatch.setenv(FEATURE_CACHE_VARIABLE, str(shared))
    config = tiny_config(rel_corpus)
    first = data_lib.load_dataset(config.data, Workdir(tmp_path / "a").cache)
    entries = {p: p.stat().st_mtime_ns for p in shared.glob("*.npz")}
    assert len(entries) == len(data_lib.discover(rel_corpus, "generic"))
    second = data_lib.load_dataset(config.data, Workdir(tmp_path / "b").cache)
    assert {p: p.stat().st_mtime_ns for p in shared.glob("*.npz")} == entries  # read, not written
    assert not (tmp_path / "a" / "cache").exists() and not (tmp_path / "b" / "cache").exists()
    for name in ("train", "test"):
        np.testing.assert_array_equal(second.splits[name].padded, first.splits[name].padded)


def test_fewer_mfcc_coefficients_are_their_own_cache_entry(rel_corpus, tmp_path):
    config = tiny_config(rel_corpus)
    pair = data_lib.discover(rel_corpus, "generic")[0]
    (full,) = data_lib.extract_all([(pair, None)], config.data, tmp_path)
    config.data.mfcc_coefficients = 8
    (low,) = data_lib.extract_all([(pair, None)], config.data, tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 2
    np.testing.assert_array_equal(low["speech"], full["speech"][:, :8])
    np.testing.assert_array_equal(low["silence"], full["silence"][:8])
    np.testing.assert_array_equal(low["motion"], full["motion"])
    # at the default the settings, and so every cache key, are those of before the field existed
    assert "mfcc_coefficients" not in data_features.feature_settings(tiny_config(rel_corpus).data)


# ----------------------------------------------------------------------------- configs


@pytest.mark.parametrize(
    "key,value,where,what",
    [
        (
            "dae.nope",
            "1",
            "--config.dae.nope",
            r"unknown config key 'dae\.nope' \(valid here: adam_eps, ",
        ),
        ("nope.deeper", "1", "--config.nope.deeper", r"unknown config key 'nope'"),
        ("seeds", "abc", "--config.seeds", r"expected a number, got 'abc'"),
        ("seeds", "1.5", "--config.seeds", r"expected an integer, got '1\.5'"),
        (
            "data.augment_noise",
            "maybe",
            "--config.data.augment_noise",
            r"expected true/false, got 'maybe'",
        ),
        ("dae", "3", "--config.dae", r"is a group, not a value"),
    ],
)
def test_config_overrides_unknown_key_and_wrong_type(key, value, where, what):
    config = config_lib.get_config("proposed", "smoke")
    with pytest.raises(ConfigError) as err:
        config_lib.apply_overrides(config, {key: value})
    assert err.value.path == where and re.search(what, err.value.problem), err.value.problem


@pytest.mark.parametrize(
    "key,value,what",
    [
        ("dae.epochs", "-1", "must be at least 1"),
        ("speech.epochs", "0", "must be at least 1"),
        ("dae.code_size", "0", "must be at least 1"),
        ("seeds", "0", "must be at least 1"),
        ("dae.learning_rate", "1e999", "must be finite"),
        ("speech.batch_size", "0", "must be at least 1"),
        ("data.features", "mfccc", "must be one of mfcc, pros"),
        ("data.context", "-1", "must be non-negative"),
        ("speech.loss_space", "codes", "must be code or motion"),
        ("speech.centre_taps", "17", r"must be between 0 and the window's future frames \+ 1"),
    ],
)
def test_impossible_config_values_are_refused(key, value, what):
    config = config_lib.get_config("proposed", "smoke")
    config_lib.apply_overrides(config, {key: value})
    with pytest.raises(ConfigError, match=what) as err:
        config_lib.validate(config)
    assert err.value.path == f"config.{key}"


def test_config_files_missing_broken_or_bad_variant(tmp_path):
    with pytest.raises(ConfigError, match="config file not found") as err:
        config_lib.load_spec(str(tmp_path / "nope.py:mfcc"))
    assert err.value.path == str(tmp_path / "nope.py")
    with pytest.raises(ConfigError, match=r"unknown config variant 'nope' \(valid: mfcc,") as err:
        config_lib.load_spec("proposed:nope")
    assert err.value.path == "--config=proposed:nope"
    with pytest.raises(ConfigError, match="unknown config variant 'nope'") as err:
        config_lib.load_spec(f"{REPO / 'configs' / 'proposed.py'}:nope")
    assert err.value.path == str(REPO / "configs" / "proposed.py")
    user = tmp_path / "mine.py"
    user.write_text("def get_config(variant):\n    return {'a': {}}[variant]\n")
    with pytest.raises(ConfigError, match=r"get_config\('b'\) failed: KeyError") as err:
        config_lib.load_spec(f"{user}:b")
    assert err.value.path == str(user)
    user.write_text("def get_config(:\n")
    with pytest.raises(ConfigError, match="cannot load config"):
        config_lib.load_spec(str(user))
    user.write_text(
        "from gesture_jax import config\n"
        "def get_config():\n    c = config.get_config('proposed', 'smoke')\n"
        "    c.dae.code_sise = 3\n    return c\n"
    )
    with pytest.raises(ConfigError, match=r"unknown config fields: dae\.code_sise") as err:
        config_lib.load_spec(str(user))
    assert err.value.path == str(user)


# ----------------------------------------------------------------------------- work directories


def test_workdir_with_no_trained_run(tmp_path):
    from gesture_jax import evaluate

    with pytest.raises(WorkdirError, match="does not exist"):
        run_lib.load_trained(tmp_path / "nowhere")
    with pytest.raises(WorkdirError, match=r"has no trained run \(config.json missing\)") as err:
        run_lib.load_trained(tmp_path)
    assert err.value.path == str(tmp_path)
    with pytest.raises(WorkdirError, match="has no trained run"):
        evaluate.evaluate(tmp_path)
    assert list(tmp_path.iterdir()) == []  # looking did not create anything


def test_training_refuses_a_workdir_made_by_another_config(rel_corpus, rel_trained):
    workdir, _ = rel_trained
    before = (workdir / "config.json").read_text()
    other = tiny_config(rel_corpus, **{"dae.code_size": 9})
    with pytest.raises(
        WorkdirError, match=r"holds a run with a different config \(differs in dae\.code_size\)"
    ):
        train.fit(other, workdir, progress=False)
    assert (workdir / "config.json").read_text() == before


def test_a_config_without_checkpoints_is_replaced_not_defended(rel_corpus, tmp_path):
    """A run that failed before its first checkpoint (e.g. on a bad file) must not lock the
    workdir."""
    work = Workdir(tmp_path)
    work.save_config(tiny_config(tmp_path / "wrong_folder"))
    work.save_config(tiny_config(rel_corpus))  # corrected command: accepted
    assert json.loads(work.config.read_text())["data"]["root"] == str(rel_corpus)
    (tmp_path / "checkpoints" / "dae" / "1").mkdir(parents=True)
    assert work.check_config(tiny_config(rel_corpus)) is True
    with pytest.raises(WorkdirError, match=r"differs in data\.root"):
        work.check_config(tiny_config(tmp_path / "wrong_folder"))
    with pytest.raises(WorkdirError, match=r"differs in data\.root"):
        work.save_config(tiny_config(tmp_path / "wrong_folder"))
    assert json.loads(work.config.read_text())["data"]["root"] == str(rel_corpus)


def test_a_failed_train_leaves_no_run_files(rel_corpus, tmp_path):
    corpus = copy_corpus(rel_corpus, tmp_path / "corpus")
    bad = corpus / f"{first_train_name(corpus)}.bvh"
    bad.write_text(break_bvh("non_numeric", bad.read_text()))
    with pytest.raises(BvhError):
        train.fit(tiny_config(corpus), tmp_path / "W", progress=False)
    left = sorted(
        p.relative_to(tmp_path / "W").as_posix() for p in (tmp_path / "W").rglob("*") if p.is_file()
    )
    assert [p for p in left if not p.startswith("cache/")] == []


# ----------------------------------------------------------------------------- crash-safe training


def _assert_files_that_look_complete_are(work: Path) -> None:
    """After a SIGKILL every file under its real name is whole (temporary names may remain)."""
    for p in work.rglob("*"):
        if not p.is_file() or ".tmp" in p.name or "checkpoints" in p.parts:
            continue
        if p.suffix == ".json":
            json.loads(p.read_text())
        elif p.suffix == ".jsonl":
            [json.loads(line) for line in p.read_text().splitlines()]
        elif p.suffix == ".npy":
            fileio.read_npy(p)
        elif p.suffix == ".npz":
            with np.load(p, allow_pickle=False) as f:
                [f[k] for k in f.files]
        elif p.suffix == ".bvh":
            bvh.read(p)


def test_sigkill_at_a_random_point_then_rerun_resumes_bitwise(rel_corpus, rel_trained, tmp_path):
    reference_dir, _ = rel_trained
    work = tmp_path / "W"
    cmd = [
        *GESTURE_JAX,
        "train",
        "--config",
        "proposed:smoke",
        "--workdir",
        str(work),
        f"--config.data.root={rel_corpus}",
        *tiny_flags(),
    ]
    seed = random.randrange(2**32)
    rng = random.Random(seed)
    events = [("dae", e) for e in range(1, TINY["dae.epochs"] + 1)] + [
        ("speech", e) for e in range(1, TINY["speech.epochs"] + 1)
    ]
    stage, epoch = rng.choice(
        events[:-2]
    )  # after that checkpoint and a random delay: at least 2 remain
    delay = rng.uniform(0.0, 0.3)
    where = f"kill after checkpoint {stage}/{epoch} + {delay:.3f} s (random seed {seed})"
    with open(tmp_path / "killed.err", "wb") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env=subprocess_env())
        deadline = time.monotonic() + 300
        while not (work / "checkpoints" / stage / str(epoch)).is_dir():
            assert proc.poll() is None, (
                f"{where}: exited early: {(tmp_path / 'killed.err').read_text()}"
            )
            assert time.monotonic() < deadline, where
            time.sleep(0.02)
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, f"{where}: the run finished before the kill"
    _assert_files_that_look_complete_are(work)
    with pytest.raises(WorkdirError, match="has no finished"):
        run_lib.load_trained(work)  # a half-trained run cannot be used by mistake

    (work / ".metrics.k3j4h5g6.tmp.jsonl").write_text(
        "half a line"
    )  # as a kill mid-write leaves it
    rerun = subprocess.run(cmd, capture_output=True, text=True, env=subprocess_env(), timeout=300)
    assert rerun.returncode == 0, f"{where}: {rerun.stderr}"
    assert "Traceback" not in rerun.stderr and "error" not in rerun.stderr, rerun.stderr
    assert_states_equal(
        run_lib.load_trained(work).states, run_lib.load_trained(reference_dir).states
    )
    assert (work / "metrics.jsonl").read_text() == (reference_dir / "metrics.jsonl").read_text()
    assert temp_files(work) == [], (
        where
    )  # ours swept at the start, orbax's half-written folders cleaned up


def test_stale_temporaries_are_removed_and_nothing_else(tmp_path):
    stale = [
        tmp_path / ".config.abc_1234.tmp.json",
        tmp_path / "eval" / ".histograms.zz99zz99.tmp.png",
        tmp_path / "cache" / ".entry.q1w2e3r4.tmp",
    ]
    kept = [
        tmp_path / ".hidden",
        tmp_path / "notes.tmp.txt",
        tmp_path / ".a.short.tmp.json",
        tmp_path / "checkpoints" / "dae" / ".x.abcdefgh.tmp.json",
        tmp_path / "config.json",
    ]
    for path in stale + kept:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("x")
    with fileio.atomic_path(tmp_path / "out.json") as live:  # a real temporary name matches
        assert fileio.is_temporary_name(live.name), live.name
    removed = fileio.remove_stale_temporaries(tmp_path, skip=("checkpoints",))
    assert sorted(removed) == sorted(stale)
    assert all(p.exists() for p in kept) and not any(p.exists() for p in stale)


@pytest.mark.parametrize(
    "how,reason",
    [
        (
            "truncate",
            r"ValueError: default/\S+ has \d+ bytes instead of \d+",
        ),  # found by the file list
        (
            "flip_bytes",
            r"ValueError: default/\S+ does not match the checksum recorded at save time",
        ),
        (
            "truncate_without_manifest",
            r"Exception: Encountered error while reading",
        ),  # found by orbax
        (
            "array_checksum_mismatch",
            r"ValueError: array contents do not match the checksum",
        ),  # after orbax
    ],
)
def test_damaged_latest_checkpoint_resumes_from_the_previous_good_one(
    rel_corpus, rel_trained, tmp_path, how, reason
):
    reference_dir, reference = rel_trained
    work = shutil.copytree(reference_dir, tmp_path / "W")
    damaged = damage_newest(work, "dae", how)
    assert damaged.name == str(TINY["dae.epochs"])
    with pytest.warns(RuntimeWarning) as record:
        with pytest.raises(WorkdirError, match="has no finished dae stage; run gesture-jax train"):
            run_lib.load_trained(
                work
            )  # generation/evaluation refuse until training has repaired it
    assert any(f"{damaged}: checkpoint unreadable" in str(w.message) for w in record)
    with pytest.warns(
        RuntimeWarning,
        match=rf"{re.escape(str(damaged))}: checkpoint unreadable \({reason}.*\); "
        r"trying an older one \(this one will be replaced",
    ):
        run = train.fit(tiny_config(rel_corpus), work, progress=False)
    assert_states_equal(run.states, reference.states)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # repaired: loads without falling back
        assert_states_equal(run_lib.load_trained(work).states, reference.states)


def test_all_checkpoints_unreadable_is_an_error_not_a_silent_restart(
    rel_corpus, rel_trained, tmp_path
):
    reference_dir, _ = rel_trained
    work = shutil.copytree(reference_dir, tmp_path / "W")
    stage_dir = work / "checkpoints" / "dae"
    for step in stage_dir.iterdir():
        for f in step.rglob("*"):
            if f.is_file() and f.stat().st_size > 1000:
                f.write_bytes(f.read_bytes()[:100])
    before = {p: p.read_bytes() for p in stage_dir.rglob("*") if p.is_file()}
    n = TINY["dae.epochs"]
    with pytest.warns(RuntimeWarning, match="checkpoint unreadable"):
        with pytest.raises(
            WorkdirError,
            match=rf"none of its {n} checkpoints \(epochs "
            rf"{', '.join(map(str, range(1, n + 1)))}\) can be restored",
        ) as err:
            train.fit(tiny_config(rel_corpus), work, progress=False)
    assert err.value.path == str(stage_dir)
    assert {
        p: p.read_bytes() for p in stage_dir.rglob("*") if p.is_file()
    } == before  # nothing overwritten


# ----------------------------------------------------------------------------- atomic outputs


def test_no_temporary_files_after_success(rel_trained, tmp_path):
    workdir, _ = rel_trained
    assert temp_files(workdir) == []
    paths = generate.generate_files(
        workdir, write_audio("clip_0_1s", tmp_path / "in"), tmp_path / "out"
    )
    assert [p.name for p in paths] == ["out.npy", "out.bvh", "out.mp4", "out.raw.npy"] and all(
        p.stat().st_size > 0 for p in paths
    )
    assert temp_files(tmp_path) == []
    mode = fileio.default_file_mode()
    for p in paths + [workdir / "config.json", workdir / "metrics.jsonl"]:
        assert p.stat().st_mode & 0o777 == mode, p  # as open() would make it, not mkstemp's 0600


def test_a_failing_write_leaves_no_target_and_keeps_the_old_file(tmp_path, monkeypatch):
    def broken_save(f, *args, **kwargs):
        f.write(b"\x93NUMPY partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "save", broken_save)
    with pytest.raises(OSError, match="No space left"):
        fileio.write_npy(tmp_path / "positions.npy", np.zeros(3))
    assert list(tmp_path.iterdir()) == []
    fileio.write_json(tmp_path / "metrics.json", {"ape": 1.0})
    monkeypatch.setattr(json, "dumps", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt):
        fileio.write_json(tmp_path / "metrics.json", {"ape": 2.0})
    monkeypatch.undo()
    assert json.loads((tmp_path / "metrics.json").read_text()) == {"ape": 1.0}
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]


def test_generation_failing_half_way_leaves_no_output(rel_trained, tmp_path, monkeypatch):
    workdir, _ = rel_trained

    def broken_write(clip, path):
        Path(path).write_text("HIERARCHY\nROOT Hips\n{\n")
        raise RuntimeError("disk went away")

    monkeypatch.setattr(bvh, "write", broken_write)
    with pytest.raises(RuntimeError, match="disk went away"):
        generate.generate_files(
            workdir, write_audio("clip_0_1s", tmp_path / "in"), tmp_path / "out" / "x"
        )
    assert (
        list((tmp_path / "out").iterdir()) == []
    )  # the .npy written before the failure is gone too


# ----------------------------------------------------------------------------- numerical safety


def test_non_finite_loss_stops_training_naming_epoch_and_seed(
    rel_corpus, rel_trained, tmp_path, monkeypatch
):
    nan_codes(monkeypatch)
    with pytest.raises(TrainingDivergedError) as err:
        train.fit(tiny_config(rel_corpus), tmp_path, progress=False)
    assert err.value.path == str(tmp_path / "checkpoints" / "speech")
    assert re.fullmatch(
        r"non-finite loss in stage speech at epoch 1 for seed index 0; training stopped, the last "
        r"good "
        r"checkpoint is kept",
        err.value.problem,
    ), err.value.problem
    assert not [p for p in (tmp_path / "checkpoints" / "speech").iterdir() if p.name.isdigit()]
    # the finished DAE stage's checkpoints are kept and intact
    _, reference = rel_trained
    dae = StageCheckpoints(tmp_path / "checkpoints" / "dae")
    assert dae.steps() == list(range(1, TINY["dae.epochs"] + 1))
    step, state = dae.restore_latest(reference.states["dae"])
    assert_states_equal({"dae": state}, {"dae": reference.states["dae"]})


def _toy_stage(epochs: int) -> stages.Stage:
    """A one-parameter stage whose seed k's loss turns NaN at epoch ``data["nan_epoch"][k]``
    (1-based)."""

    def init(key, d):
        return stages.new_state(key, {"w": jnp.ones(())}, {}, stages.adam(0.1, 1e-7), epochs)

    def epoch(state, d, shard_batch):
        loss = jnp.where(state.epoch + 1 >= d["nan_epoch"], jnp.nan, jnp.square(state.params["w"]))
        params = {"w": state.params["w"] * 0.5}
        return stages.finish_epoch(state, loss, loss, params, {}, state.opt_state, state.step + 1)

    return stages.Stage("dae", epochs, init, epoch, data_axes={"nan_epoch": 0}, batch_size=1)


def test_one_diverged_seed_stops_all_and_keeps_the_last_good_checkpoint(tmp_path):
    stage = _toy_stage(6)
    data = {"nan_epoch": jnp.array([99, 4])}  # seed index 1 diverges at epoch 4
    keys = jnp.stack([jax.random.PRNGKey(0), jax.random.PRNGKey(1)])
    checkpoints = StageCheckpoints(tmp_path / "dae")
    with pytest.raises(
        TrainingDivergedError, match="non-finite loss in stage dae at epoch 4 for seed index 1"
    ):
        train.train_stage(stage, data, keys, 1, checkpoints, progress=False)
    assert checkpoints.steps() == [1, 2, 3]  # nothing saved from the diverged chunk, for any seed
    init, _ = stages.make_runner(stage)
    step, state = checkpoints.restore_latest(init(keys, data))
    assert step == 3 and np.isfinite(np.asarray(state.train_loss)[:, :3]).all()
    np.testing.assert_array_equal(np.asarray(state.params["w"]), [0.125, 0.125])


def test_same_config_and_seed_twice_is_bitwise_identical(rel_corpus, rel_trained, tmp_path):
    from gesture_jax import evaluate

    reference_dir, reference = rel_trained
    again = train.fit(tiny_config(rel_corpus), tmp_path, progress=False)
    assert_states_equal(again.states, reference.states)
    assert (tmp_path / "metrics.jsonl").read_text() == (reference_dir / "metrics.jsonl").read_text()
    quick = dict(fgd=False, beats=False, rigid_output=False, follows=False)  # per_seed, mean
    a = evaluate.evaluate(tmp_path, **quick)
    b = evaluate.evaluate(reference_dir, **quick)
    assert json.dumps(a["per_seed"]) == json.dumps(b["per_seed"]) and a["mean"] == b["mean"]


# ----------------------------------------------------------------------------- no pickle


def test_no_pickle_anywhere_in_the_package():
    package = REPO / "gesture_jax"
    sources = sorted(package.rglob("*.py"))
    assert len(sources) > 10
    bad = re.compile(
        r"allow_pickle\s*=\s*True|^\s*(import|from)\s+(c?pickle|dill|cloudpickle|joblib|shelve)\b"
        r"|\bpickle\.loads?\(|torch\.load\(",
        re.MULTILINE,
    )
    offenders = [
        f"{p.relative_to(REPO)}: {m.group(0).strip()}"
        for p in sources
        for m in bad.finditer(p.read_text())
    ]
    assert offenders == []
    loads = [
        f"{p.relative_to(REPO)}:{i + 1}"
        for p in sources
        for i, line in enumerate(p.read_text().splitlines())
        if re.search(r"\bnp\.load\(", line) and "allow_pickle=False" not in line
    ]
    assert loads == []  # every np.load says allow_pickle=False explicitly


def test_errors_cross_a_process_boundary_unchanged():
    """The demo trains in worker processes: a user's error there reaches the CLI as itself."""
    import pickle

    from gesture_jax import errors

    for error in (DatasetError("a/b.wav", "has no motion file"), errors.Preempted("W/c", "saved")):
        again = pickle.loads(pickle.dumps(error))
        assert type(again) is type(error) and str(again) == str(error)
        assert (again.path, again.problem) == (error.path, error.problem)
