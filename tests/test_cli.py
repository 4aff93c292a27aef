"""The command-line contract for everything that can go wrong (issue 6).

Errors a user can cause print exactly one line ``error: <file>: <what is wrong>`` on stderr and
exit with status 2: no traceback, no partial output files. Every case runs through
``gesture_jax.cli.main`` with the real stdout/stderr file descriptors captured; the cases that fail
before any heavy import (flags, configs) and one case of each other kind also run as real
``gesture-jax`` subprocesses, which additionally catches anything printed at import time.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import numpy as np
import pytest
from faults import (
    BAD_AUDIO,
    BAD_BVH,
    break_bvh,
    damage_newest,
    nan_codes,
    renamed_skeleton,
    write_audio,
)
from helpers import (
    GESTURE_JAX,
    REPO,
    assert_error_line,
    copy_corpus,
    first_train_name,
    run_cli,
    subprocess_env,
    temp_files,
    tiny_flags,
)

from gesture_jax.workdir import Workdir

pytestmark = pytest.mark.usefixtures("no_loss_plots")


def run_subprocess(*argv, timeout: int = 300) -> tuple[int, str, str]:
    proc = subprocess.run(
        [*GESTURE_JAX, *map(str, argv)],
        capture_output=True,
        text=True,
        env=subprocess_env(),
        timeout=timeout,
        cwd=REPO,
    )
    return proc.returncode, proc.stdout, proc.stderr


def train_argv(workdir, root, **extra) -> list[str]:
    return [
        "train",
        "--config",
        "proposed:smoke",
        "--workdir",
        workdir,
        f"--config.data.root={root}",
        *tiny_flags(**extra),
    ]


def assert_no_run_files(workdir) -> None:
    """A refused ``train`` wrote no checkpoints and no run artifacts (a feature cache may
    remain)."""
    if not workdir.exists():
        return
    made = sorted(p.relative_to(workdir).as_posix() for p in workdir.rglob("*") if p.is_file())
    assert [p for p in made if not p.startswith("cache/")] == [], made
    assert temp_files(workdir) == []


# ----------------------------------------------------------------------------- audio


@pytest.mark.parametrize("kind", sorted(BAD_AUDIO) + ["clip_30ms"])
def test_generate_with_bad_audio(kind, rel_trained, tmp_path, capfd):
    workdir, _ = rel_trained
    path = write_audio(kind, tmp_path / "in")
    rc, out, err = run_cli(
        capfd, "generate", "--workdir", workdir, "--audio", path, "--out", tmp_path / "out" / "g"
    )
    assert_error_line(
        rc, err, f"error: {path}: ", BAD_AUDIO.get(kind, "shorter than one 50 ms frame")
    )
    assert out == "" and not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "kind,frames,video",
    [
        ("clip_0_1s", 2, True),
        ("mp3", 20, False),
        ("stereo", 20, False),
        ("truncated_data_chunk", 9, False),
    ],
)
def test_generate_with_odd_but_valid_audio(kind, frames, video, rel_trained, tmp_path, capfd):
    workdir, run = rel_trained
    path = write_audio(kind, tmp_path / "in")
    prefix = tmp_path / "out" / "g"
    rc, out, err = run_cli(
        capfd,
        "generate",
        "--workdir",
        workdir,
        "--audio",
        path,
        "--out",
        prefix,
        *([] if video else ["--no-video"]),
    )
    warning = (
        (
            f"warning: {path}: truncated WAV: its header declares 1.00 s of audio but the file "
            "holds 0.50 s; "
            "using the 0.50 s that are there\n"
        )
        if kind == "truncated_data_chunk"
        else ""
    )
    assert (rc, err) == (0, warning)
    names = ["g.npy", "g.bvh"] + (["g.mp4"] if video else []) + ["g.raw.npy"]
    assert sorted(p.name for p in prefix.parent.iterdir()) == sorted(names)
    assert out.splitlines() == [f"wrote {prefix.parent / n}" for n in names]
    positions = np.load(prefix.with_suffix(".npy"), allow_pickle=False)
    assert positions.shape == (frames, len(run.skeleton.joints), 3)


ALIEN_BVH = (
    "HIERARCHY\nROOT Bone_001\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n"
    " End Site\n {\n  OFFSET 0 5 0\n }\n}\nMOTION\nFrames: 1\nFrame Time: 0.05\n0 0 0\n"
)
BAD_RETARGET = {  # --skeleton BVH text, --name-map text (or None), what the error line names
    "nothing_mappable": (ALIEN_BVH, None, ("other.bvh", "a body needs two hands and two feet")),
    "map_names_unknown_target_joint": (
        None,
        '{"LeftWing": "LeftHand"}',
        ("map.json", "target skeleton does not have: LeftWing"),
    ),
    "map_names_unknown_source_joint": (
        None,
        '{"LeftHand": "LeftPaw"}',
        ("map.json", "source skeleton does not have: LeftPaw"),
    ),
    "malformed_map": (None, '{"LeftHand": ', ("map.json", "not valid JSON")),
}


@pytest.mark.parametrize("case", sorted(BAD_RETARGET))
def test_generate_with_a_bad_skeleton_or_name_map(case, rel_trained, rel_corpus, tmp_path, capfd):
    workdir, _ = rel_trained
    text, name_map, fragments = BAD_RETARGET[case]
    reference = tmp_path / "other.bvh"
    reference.write_text(text or (rel_corpus / "utt001.bvh").read_text())
    extra = []
    if name_map is not None:
        (tmp_path / "map.json").write_text(name_map)
        extra = ["--name-map", tmp_path / "map.json"]
    rc, _, err = run_cli(
        capfd,
        "generate",
        "--workdir",
        workdir,
        "--audio",
        write_audio("clip_0_1s", tmp_path),
        "--out",
        tmp_path / "out" / "g",
        "--skeleton",
        reference,
        *extra,
    )
    assert_error_line(rc, err, *fragments)
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- BVH and datasets
# (train)


@pytest.mark.parametrize("kind", sorted(BAD_BVH))
def test_train_with_a_bad_bvh(kind, rel_corpus, tmp_path, capfd):
    corpus = copy_corpus(rel_corpus, tmp_path / "corpus")
    bad = corpus / f"{first_train_name(corpus)}.bvh"
    bad.write_text(break_bvh(kind, bad.read_text()))
    rc, _, err = run_cli(capfd, *train_argv(tmp_path / "W", corpus))
    assert_error_line(rc, err, f"error: {bad}: line ")
    assert_no_run_files(tmp_path / "W")


def _dataset_case(kind: str, corpus):
    """Damage a corpus copy one way; return (file the error must name, a regex of what it must
    say)."""
    name = first_train_name(corpus)
    split = json.loads((corpus / "split.json").read_text())
    if kind == "audio_without_motion":
        (corpus / f"{name}.bvh").unlink()
        return corpus / f"{name}.wav", rf"has no motion file {name}\.bvh"
    if kind == "motion_without_audio":
        (corpus / f"{name}.wav").unlink()
        return corpus / f"{name}.bvh", rf"has no audio file {name}\.wav"
    if kind == "lengths_differ":
        import soundfile

        x, sr = soundfile.read(corpus / f"{name}.wav", dtype="float32")
        soundfile.write(corpus / f"{name}.wav", x[: len(x) // 3], sr, subtype="PCM_16")
        return (
            corpus / f"{name}.bvh",
            r"audio \(\d\.\d\d s\) and motion \(\d\.\d\d s\) lengths differ too much$",
        )
    if kind == "empty_train_split":
        (corpus / "split.json").write_text(json.dumps({**split, "train": []}))
        return corpus / "split.json", "the train split is empty"
    if kind == "split_entry_escapes_root":
        (corpus / "split.json").write_text(json.dumps({**split, "test": ["../../etc/passwd"]}))
        return (
            corpus / "split.json",
            r"entry '\.\./\.\./etc/passwd' points outside the dataset root",
        )
    if kind == "mixed_skeletons":
        odd = corpus / f"{split['train'][1]}.bvh"
        odd.write_text(renamed_skeleton(odd.read_text()))
        return (
            odd,
            rf"has a different skeleton from the first training file {name}\.bvh: node \d+ is "
            r"'LeftPalm'",
        )
    if kind == "missing_folder":
        shutil.rmtree(corpus)
        return corpus, "dataset folder does not exist"
    raise ValueError(kind)


@pytest.mark.parametrize(
    "kind",
    [
        "audio_without_motion",
        "motion_without_audio",
        "lengths_differ",
        "empty_train_split",
        "split_entry_escapes_root",
        "mixed_skeletons",
        "missing_folder",
    ],
)
def test_train_with_a_bad_dataset(kind, rel_corpus, tmp_path, capfd):
    corpus = copy_corpus(rel_corpus, tmp_path / "corpus")
    path, what = _dataset_case(kind, corpus)
    rc, _, err = run_cli(capfd, *train_argv(tmp_path / "W", corpus))
    line = assert_error_line(rc, err, f"error: {path}: ")
    assert re.match(what, line[len(f"error: {path}: ") :]), line
    assert_no_run_files(tmp_path / "W")


def test_train_diverging_is_an_error_line(rel_corpus, tmp_path, capfd, monkeypatch):
    nan_codes(monkeypatch)
    rc, _, err = run_cli(capfd, *train_argv(tmp_path / "W", rel_corpus))
    assert_error_line(
        rc,
        err,
        f"error: {tmp_path / 'W' / 'checkpoints' / 'speech'}: non-finite loss in stage speech "
        "at epoch 1 for seed index 0",
    )


def test_subprocess_train_resuming_past_a_damaged_checkpoint_warns_in_one_line(
    rel_trained, rel_corpus, tmp_path
):
    """A real process: orbax's abandoned reads must not print "Exception ignored" noise at exit."""
    reference_dir, _ = rel_trained
    work = shutil.copytree(reference_dir, tmp_path / "W")
    damaged = damage_newest(work, "dae", "truncate")
    rc, out, err = run_subprocess(*train_argv(work, rel_corpus))
    assert rc == 0 and "Traceback" not in err, err
    assert len(err.splitlines()) == 1, err
    assert (
        err.startswith(f"warning: {damaged}: checkpoint unreadable (")
        and "trying an older one" in err
    )
    assert out.startswith("trained proposed (mfcc, 1 seeds)")


# ----------------------------------------------------------------------------- configs and flags

CONFIG_CASES = {  # flags after `train --workdir W` -> what the error line must say
    "unknown_key": (
        ["--config", "proposed:smoke", "--config.dae.nope=1"],
        "error: --config.dae.nope: unknown config key 'dae.nope'",
    ),
    "wrong_type": (
        ["--config", "proposed:smoke", "--config.seeds=abc"],
        "error: --config.seeds: expected a number, got 'abc'",
    ),
    "negative_epochs": (
        ["--config", "proposed:smoke", "--config.dae.epochs=-3"],
        "error: config.dae.epochs: must be at least 1",
    ),
    "code_size_0": (
        ["--config", "proposed:smoke", "--config.dae.code_size", "0"],
        "error: config.dae.code_size: must be at least 1",
    ),
    "seeds_0": (
        ["--config", "proposed:smoke", "--config.seeds=0"],
        "error: config.seeds: must be at least 1",
    ),
    "infinite_rate": (
        ["--config", "proposed:smoke", "--config.speech.learning_rate=1e999"],
        "error: config.speech.learning_rate: must be finite",
    ),
    "missing_config_file": (
        ["--config", "no/such/config.py:mfcc"],
        "error: no/such/config.py: config file not found",
    ),
    "bad_variant": (
        ["--config", "proposed:mfccc"],
        "error: --config=proposed:mfccc: unknown config variant 'mfccc'",
    ),
    "bad_variant_in_file": (
        ["--config=configs/baseline.py:nope"],
        "error: configs/baseline.py: unknown config variant 'nope'",
    ),
    "override_without_value": (
        ["--config", "proposed:smoke", "--config.seeds"],
        "error: --config.seeds: needs a value",
    ),
    "missing_flag": (
        [],
        "error: gesture-jax train: the following arguments are required: --config",
    ),
    "unknown_flag": (
        ["--config", "proposed:smoke", "--epochs", "3"],
        "error: gesture-jax: unrecognized arguments: --epochs 3",
    ),
}


@pytest.mark.parametrize("case", sorted(CONFIG_CASES))
def test_train_with_a_bad_config_or_flag(case, tmp_path):
    """Real subprocesses: these fail before the heavy imports, so each costs a fraction of a
    second."""
    flags, expected = CONFIG_CASES[case]
    rc, out, err = run_subprocess("train", "--workdir", tmp_path / "W", *flags)
    assert_error_line(rc, err, expected)
    assert out == "" and not (tmp_path / "W").exists()


def test_flags_for_the_wrong_command_and_no_command(tmp_path):
    rc, _, err = run_subprocess("evaluate", "--workdir", tmp_path, "--config.seeds=2")
    assert_error_line(rc, err, "error: --config.seeds: config overrides only apply to train")
    rc, _, err = run_subprocess()
    assert_error_line(rc, err, "error: gesture-jax: the following arguments are required: command")
    rc, out, err = run_subprocess("train", "--help")
    assert rc == 0 and "--config" in out and err == ""


# ----------------------------------------------------------------------------- work directories


def test_generate_and_evaluate_without_a_trained_run(tmp_path, capfd):
    wav = write_audio("clip_0_1s", tmp_path / "in")
    empty = tmp_path / "empty"
    empty.mkdir()
    rc, _, err = run_cli(
        capfd, "generate", "--workdir", empty, "--audio", wav, "--out", tmp_path / "out" / "g"
    )
    assert_error_line(
        rc, err, f"error: {empty}: has no trained run (config.json missing); run gesture-jax train"
    )
    rc, _, err = run_cli(capfd, "evaluate", "--workdir", tmp_path / "nowhere")
    assert_error_line(rc, err, f"error: {tmp_path / 'nowhere'}: does not exist")
    assert (
        sorted(p.name for p in tmp_path.iterdir()) == ["empty", "in"]
        and list(empty.iterdir()) == []
    )


def test_generate_from_a_half_trained_run(rel_trained, tmp_path, capfd):
    reference_dir, _ = rel_trained
    work = shutil.copytree(reference_dir, tmp_path / "W")
    shutil.rmtree(work / "checkpoints" / "speech")
    rc, _, err = run_cli(
        capfd,
        "generate",
        "--workdir",
        work,
        "--audio",
        write_audio("clip_0_1s", tmp_path),
        "--out",
        tmp_path / "out" / "g",
    )
    assert_error_line(
        rc, err, f"error: {work}: has no finished speech stage; run gesture-jax train to finish it"
    )
    assert not (tmp_path / "out").exists()


def test_train_on_a_workdir_made_by_another_config(rel_trained, rel_corpus, capfd):
    reference_dir, _ = rel_trained
    before = (reference_dir / "config.json").read_text()
    rc, _, err = run_cli(capfd, *train_argv(reference_dir, rel_corpus, seeds=2))
    assert_error_line(
        rc, err, f"error: {reference_dir}: holds a run with a different config (differs in seeds)"
    )
    assert (reference_dir / "config.json").read_text() == before


def test_train_beside_another_trainer_of_the_same_workdir(rel_corpus, tmp_path, capfd):
    """A work directory held by a trainer (``Workdir.held_for_training``, as a running ``train``
    holds it) refuses a second one with one line, before it writes anything; released, it is
    free again."""
    work = tmp_path / "W"
    work.mkdir()
    with Workdir(work).held_for_training():
        rc, _, err = run_cli(capfd, *train_argv(work, rel_corpus))
    assert_error_line(
        rc,
        err,
        f"error: {work}: another process is training in this work directory; wait for it to "
        "finish, or use another --workdir",
    )
    assert_no_run_files(work)
    with Workdir(work).held_for_training():
        pass


def test_output_to_an_unwritable_place(rel_trained, tmp_path, capfd):
    workdir, _ = rel_trained
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    rc, _, err = run_cli(
        capfd,
        "generate",
        "--workdir",
        workdir,
        "--audio",
        write_audio("clip_0_1s", tmp_path),
        "--out",
        blocker / "g",
        "--no-video",
    )
    assert_error_line(rc, err, f"error: {blocker}")
    assert blocker.read_text() == "not a folder"


# ----------------------------------------------------------------------------- real subprocesses,
# heavy path


def test_subprocess_generate_with_a_text_file_named_wav(rel_trained, tmp_path):
    workdir, _ = rel_trained
    path = write_audio("text_named_wav", tmp_path / "in")
    rc, out, err = run_subprocess(
        "generate", "--workdir", workdir, "--audio", path, "--out", tmp_path / "out" / "g"
    )
    assert_error_line(rc, err, f"error: {path}: not a readable audio file")
    assert out == "" and not (tmp_path / "out").exists()


def test_subprocess_train_with_a_non_numeric_bvh_value(rel_corpus, tmp_path):
    corpus = copy_corpus(rel_corpus, tmp_path / "corpus")
    bad = corpus / f"{first_train_name(corpus)}.bvh"
    bad.write_text(break_bvh("non_numeric", bad.read_text()))
    rc, out, err = run_subprocess(*train_argv(tmp_path / "W", corpus))
    assert_error_line(rc, err, f"error: {bad}: line ", "frame value is not a number: 'abc'")
    assert out == ""
    assert_no_run_files(tmp_path / "W")


def test_evaluate_can_skip_the_slow_metrics(rel_trained, tmp_path, capfd):
    """--no-fgd --no-beats --no-rigid --no-follows leave those parts out of metrics.json; the rest
    is there."""
    workdir = tmp_path / "run"
    shutil.copytree(rel_trained[0], workdir)
    rc, out, err = run_cli(
        capfd,
        "evaluate",
        "--workdir",
        workdir,
        "--no-fgd",
        "--no-beats",
        "--no-rigid",
        "--no-follows",
    )
    assert rc == 0, err
    report = json.loads((workdir / "eval" / "metrics.json").read_text())
    assert not {"fgd", "beat_alignment", "rigid", "follows_speech"} & set(report)
    assert len(report["per_seed"]) == len(report["seeds"]) and report["mean"]["ape"] > 0
    assert "| proposed |" in out and "rigid" not in out


def test_subprocess_evaluate_without_a_trained_run(tmp_path):
    rc, out, err = run_subprocess("evaluate", "--workdir", tmp_path)
    assert_error_line(rc, err, f"error: {tmp_path}: has no trained run")
    assert out == "" and list(tmp_path.iterdir()) == []
