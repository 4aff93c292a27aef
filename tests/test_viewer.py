"""The browser viewer: the page holds every clip and the speech, bad input is refused, and in a
real headless Chromium (skipped where none is installed) it draws and follows the audio clock."""

from __future__ import annotations

import base64
import io
import json
import math
import re
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import soundfile
from browser import PIXELS, needs_chromium
from helpers import TINY, run_cli, smoke_config

from gesture_jax import audio, bvh, evaluate, generate, kinematics, synthetic, viewer
from gesture_jax.errors import AudioError, BvhError, DatasetError, UsageError

SR = 16000


@pytest.fixture(scope="module")
def utterance():
    """A 3 s synthetic utterance: (signal at 16 kHz, 24 fps BVH clip)."""
    return synthetic.utterance(np.random.default_rng(0), 3.0, sr=SR, fps=24)


@pytest.fixture
def files(tmp_path, utterance):
    """speech.wav, motion.bvh (24 fps) and gen.npy + gen.bvh (20 fps positions, same skeleton)."""
    signal, clip = utterance
    soundfile.write(tmp_path / "speech.wav", signal, SR)
    bvh.write(clip, tmp_path / "motion.bvh")
    at_20_fps = np.floor(np.arange(60) * 24 / 20).astype(int)  # nearest earlier 24 fps frame
    gen = kinematics.positions(clip)[at_20_fps].astype(np.float32)
    np.save(tmp_path / "gen.npy", gen)
    bvh.write(synthetic.skeleton(), tmp_path / "gen.bvh")
    return tmp_path


def page_data(page: Path | str) -> dict:
    """The JSON a page (a file or its text) embeds."""
    text = page.read_text(encoding="utf-8") if isinstance(page, Path) else page
    found = re.search(
        r'<script id="viewer-data" type="application/json">(.*?)</script>', text, re.S
    )
    return json.loads(found.group(1))


def decoded_positions(track: dict) -> np.ndarray:
    """What the page decodes: origin + uint16 code × step, shape (T, J, 3)."""
    codes = np.frombuffer(base64.b64decode(track["data"]), dtype="<u2").astype(np.float64)
    pos = np.asarray(track["origin"]) + codes.reshape(-1, 3) * track["step"]
    return pos.reshape(track["frames"], len(track["parents"]), 3)


def test_page_holds_every_clip_at_its_own_frame_rate_and_the_speech(files, utterance):
    signal, clip = utterance
    out = viewer.write(
        files / "view.html",
        [files / "motion.bvh", files / "gen.npy"],
        audio_path=files / "speech.wav",
    )
    data = page_data(out)
    motion, gen = data["tracks"]
    assert (motion["frames"], motion["fps"]) == (72, pytest.approx(24.0))
    assert (gen["frames"], gen["fps"]) == (60, 20.0)
    assert motion["parents"] == gen["parents"] == clip.parents.tolist()
    fk = kinematics.positions(bvh.read(files / "motion.bvh"))
    for track, truth in [(motion, fk), (gen, np.load(files / "gen.npy"))]:
        half_step = np.ptp(truth.reshape(-1, 3), axis=0).max() / 65535 / 2  # 16-bit codes
        assert np.abs(decoded_positions(track) - truth).max() <= 1.01 * half_step
    assert motion["left"][clip.joint_names.index("LeftHand")]
    assert not motion["left"][clip.joint_names.index("RightHand")]
    speech, sr = soundfile.read(io.BytesIO(base64.b64decode(data["audio"])), dtype="float32")
    assert sr == SR and len(speech) == len(signal)
    assert np.abs(speech - signal).max() < 1e-4  # 16-bit PCM of the same samples
    assert data["audio_duration"] == pytest.approx(3.0)
    assert "<title>gesture-jax viewer: motion.bvh, gen.npy</title>" in out.read_text()


def test_speech_is_mixed_to_mono_and_resampled_to_16_khz(files):
    t = np.arange(3 * 44100) / 44100
    tone = np.sin(2 * np.pi * 440 * t)
    soundfile.write(files / "wide.wav", np.stack([0.4 * tone, 0.2 * tone], axis=1), 44100)
    out = viewer.write(files / "v.html", [files / "gen.npy"], audio_path=files / "wide.wav")
    speech, sr = soundfile.read(io.BytesIO(base64.b64decode(page_data(out)["audio"])))
    assert sr == viewer.AUDIO_RATE and speech.ndim == 1 and len(speech) == 3 * viewer.AUDIO_RATE
    expected = 0.3 * np.sin(2 * np.pi * 440 * np.arange(len(speech)) / sr)
    assert np.abs(speech - expected)[100:-100].max() < 0.005


def test_npy_skeleton_from_flag_work_directory_or_sibling(files):
    skeleton = synthetic.skeleton()
    (files / "run").mkdir()
    bvh.write(skeleton, files / "run" / "skeleton.bvh")
    shutil.copy(files / "gen.npy", files / "take.raw.npy")
    shutil.copy(files / "gen.bvh", files / "take.bvh")
    for clip, flag in [
        (files / "gen.npy", None),  # gen.bvh beside it
        (files / "take.raw.npy", None),  # take.bvh: suffixes stripped
        (files / "gen.npy", files / "run"),  # a work directory's skeleton.bvh
        (files / "gen.npy", files / "motion.bvh"),  # any BVH with one node per joint
    ]:
        track = viewer.load_clip(clip, skeleton=flag)
        assert track.parents.tolist() == skeleton.parents.tolist()
        assert track.fps == 20.0 and track.num_frames == 60
    (files / "gen.bvh").unlink()
    with pytest.raises(DatasetError, match="--skeleton"):
        viewer.load_clip(files / "gen.npy")
    with pytest.raises(BvhError, match="not a work directory"):
        viewer.load_clip(files / "gen.npy", skeleton=files)


def test_names_cannot_break_out_of_the_page():
    parents = np.array([-1, 0])
    names = ["a</script><b>x & y", "<i>z"]
    text = viewer.page([viewer.Track(n, np.zeros((2, 2, 3)), parents, 20.0) for n in names])
    assert text.count("</script>") == 2  # the page's own two scripts
    assert [t["name"] for t in page_data(text)["tracks"]] == names
    assert "<title>gesture-jax viewer: script&gt;&lt;b&gt;x &amp; y, &lt;i&gt;z</title>" in text


def test_both_pages_inline_the_one_skeleton_drawing():
    drawing = (Path(viewer.__file__).parent / "skeleton.js").read_text(encoding="utf-8")
    track = viewer.Track("a", np.zeros((2, 2, 3)), np.array([-1, 0]), 20.0)
    live = viewer.with_drawing((Path(viewer.__file__).parent / "live.html").read_text())
    for text in (viewer.page([track]), live):
        assert text.count(drawing) == 1 and "__SKELETON_JS__" not in text
        assert text.count("function drawSkeleton(") == 1 and text.count("function projector(") == 1
    with pytest.raises(ValueError, match="SKELETON_JS"):
        viewer.with_drawing("<script></script>")
    assert viewer.left_side(["LeftArm", "L_UpperArm", "upperarm_l", "RightArm", "Hips"]) == [
        True,
        True,
        True,
        False,
        False,
    ]


def _write_bad(files: Path, case: str) -> tuple[list[Path], Path | None, Path | None]:
    """(clips, audio, skeleton) for one kind of bad input."""
    wav, bvh_clip, npy = files / "speech.wav", files / "motion.bvh", files / "gen.npy"
    if case == "clip longer than the speech":
        soundfile.write(files / "short.wav", np.zeros(int(2.4 * SR), np.float32), SR)
        return [bvh_clip], files / "short.wav", None
    if case == "npy shorter than the speech":
        np.save(files / "cut.npy", np.load(npy)[:49])
        return [files / "cut.npy"], wav, files / "gen.bvh"
    if case == "unreadable bvh":
        (files / "bad.bvh").write_text("HIERARCHY\nROOT Hips\n{\n")
        return [bvh_clip, files / "bad.bvh"], None, None
    if case == "unreadable audio":
        (files / "bad.wav").write_bytes(b"RIFF....WAVEjunk")
        return [bvh_clip], files / "bad.wav", None
    if case == "missing clip":
        return [files / "nothing.npy"], None, None
    if case == "npy of the wrong shape":
        np.save(files / "flat.npy", np.zeros((60, 64 * 3), np.float32))
        return [files / "flat.npy"], None, files / "gen.bvh"
    if case == "npy with NaN":
        pos = np.load(npy)
        pos[3, 2, 1] = np.nan
        np.save(files / "nan.npy", pos)
        return [files / "nan.npy"], None, files / "gen.bvh"
    if case == "skeleton with other joints":
        np.save(files / "few.npy", np.load(npy)[:, :10])
        return [files / "few.npy"], None, files / "gen.bvh"
    if case == "not a clip":
        return [wav], None, None
    if case == "page not .html":
        return [npy], None, None
    raise AssertionError(case)


BAD = {
    "clip longer than the speech": (
        DatasetError,
        "motion.bvh: lasts 3.00 s .*short.wav lasts 2.40",
    ),
    "npy shorter than the speech": (DatasetError, "cut.npy: lasts 2.45 s"),
    "unreadable bvh": (BvhError, "bad.bvh"),
    "unreadable audio": (AudioError, "bad.wav"),
    "missing clip": (DatasetError, "nothing.npy: no such file"),
    "npy of the wrong shape": (DatasetError, r"flat.npy: has shape \(60, 192\)"),
    "npy with NaN": (DatasetError, "nan.npy: contains non-finite"),
    "skeleton with other joints": (BvhError, "gen.bvh: has 64 nodes but .*few.npy has 10"),
    "not a clip": (DatasetError, "speech.wav: is neither a .bvh nor a .npy"),
    "page not .html": (UsageError, "motion.bvh: must end in .html"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_refused_and_nothing_is_written(files, case, capfd):
    error, message = BAD[case]
    clips, audio_path, skeleton = _write_bad(files, case)
    out = files / ("motion.bvh" if case == "page not .html" else "out/view.html")
    before = {p: p.read_bytes() for p in files.iterdir() if p.is_file()}
    with pytest.raises(error, match=message):
        viewer.write(out, clips, audio_path=audio_path, skeleton=skeleton)
    flags = [
        *(["--audio", audio_path] if audio_path else []),
        *(["--skeleton", skeleton] if skeleton else []),
    ]
    rc, stdout, stderr = run_cli(capfd, "view", out, *clips, *flags)
    assert rc == 2 and stdout == ""
    assert len(stderr.splitlines()) == 1 and re.match(f"error: .*{message}", stderr), stderr
    after = {p: p.read_bytes() for p in files.iterdir() if p.is_file()}
    assert after == before and not (files / "out").exists()  # no page, temporary or folder


def test_cli_writes_the_page(files, capfd):
    out = files / "page" / "view.html"
    rc, stdout, stderr = run_cli(
        capfd, "view", out, files / "gen.npy", files / "motion.bvh", "--audio", files / "speech.wav"
    )
    assert (rc, stdout, stderr) == (0, f"wrote {out}\n", "")
    assert [t["frames"] for t in page_data(out)["tracks"]] == [60, 72]


def test_a_clip_within_the_tolerance_of_the_speech_is_accepted(files):
    gen = np.load(files / "gen.npy")
    np.save(files / "long.npy", np.concatenate([gen, gen[:9]]))  # 0.45 s longer than the speech
    out = viewer.write(
        files / "v.html",
        [files / "long.npy"],
        audio_path=files / "speech.wav",
        skeleton=files / "gen.bvh",
    )
    assert page_data(out)["tracks"][0]["frames"] == 69


def test_real_recording_with_its_speech(tmp_path, real_data):
    take = real_data / "067_Speech_2_x_1_0"
    out = viewer.write(
        tmp_path / "zeggs.html", [take.with_suffix(".bvh")], audio_path=take.with_suffix(".wav")
    )
    (track,) = page_data(out)["tracks"]
    assert (track["frames"], track["fps"], len(track["parents"])) == (2065, 30.0, 96)
    signal, sr = soundfile.read(take.with_suffix(".wav"))
    soundfile.write(tmp_path / "cut.wav", signal[: 60 * sr], sr)
    with pytest.raises(DatasetError, match="lasts 68.83 s .* lasts 60.00 s"):
        viewer.write(
            tmp_path / "x.html", [take.with_suffix(".bvh")], audio_path=tmp_path / "cut.wav"
        )


# --- evaluate's page: ground truth, this run and the runs it is compared with ------------------


@pytest.fixture(scope="module")
def rel_baseline(rel_corpus, tmp_path_factory) -> Path:
    """The tiny baseline trained on the same corpus as ``rel_trained``."""
    from gesture_jax import train

    workdir = tmp_path_factory.mktemp("rel_baseline")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(train, "plot_losses", lambda *args, **kwargs: None)
        train.fit(smoke_config(rel_corpus, "baseline", **TINY), workdir, progress=False)
    return workdir


def test_evaluate_page_shows_truth_proposed_and_baseline(
    rel_trained, rel_baseline, rel_corpus, tmp_path
):
    workdir = shutil.copytree(rel_trained[0], tmp_path / "run")  # the page goes into W/eval
    run = rel_trained[1]
    (name,) = json.loads((rel_corpus / "split.json").read_text())["test"]
    out = evaluate.write_viewer(workdir, compare=[rel_baseline])
    assert out == workdir / "eval" / f"view_{name}.html"
    data = page_data(out)
    truth, proposed, baseline = data["tracks"]
    clip = bvh.read(rel_corpus / f"{name}.bvh")
    signal, sr = audio.read_audio(rel_corpus / f"{name}.wav")
    assert truth["name"] == f"ground truth: {name}"
    assert (truth["fps"], truth["frames"]) == (pytest.approx(clip.fps), clip.num_frames)
    fk = kinematics.positions(clip, root_translation=bool(run.config.data.root_translation))
    assert np.abs(decoded_positions(truth) - fk).max() < 0.01
    assert proposed["name"].startswith("proposed (mfcc, seed 0)")
    assert baseline["name"].startswith("baseline (mfcc, seed 0)")
    for track, w in [(proposed, workdir), (baseline, rel_baseline)]:
        expected = generate.load_generator(w)(signal, sr)
        assert track["fps"] == 20.0 and track["frames"] == audio.n_frames(len(signal), sr)
        assert np.abs(decoded_positions(track) - expected).max() < 0.01
    assert data["audio_duration"] == pytest.approx(len(signal) / sr)


def test_evaluate_page_warns_when_a_compared_run_did_not_hold_the_file_out(
    rel_trained, rel_baseline, rel_corpus, tmp_path
):
    corpus = shutil.copytree(rel_corpus, tmp_path / "corpus")
    split = json.loads((corpus / "split.json").read_text())
    split["train"], split["test"] = split["test"], split["train"]
    (corpus / "split.json").write_text(json.dumps(split))
    other = shutil.copytree(rel_baseline, tmp_path / "baseline")
    config = json.loads((other / "config.json").read_text())
    config["data"]["root"] = str(corpus)
    (other / "config.json").write_text(json.dumps(config))
    with pytest.warns(UserWarning, match=f"{split['train'][0]} is not in this run's test split"):
        evaluate.write_viewer(rel_trained[0], tmp_path / "v.html", compare=[other])


def test_evaluate_cli_view_flags(rel_trained, rel_baseline, tmp_path, capfd, monkeypatch):
    workdir, _ = rel_trained
    monkeypatch.setattr(
        evaluate, "evaluate", lambda *a, **k: pytest.fail("evaluated after an error")
    )
    rc, _, err = run_cli(capfd, "evaluate", "--workdir", workdir, "--view", "nope")
    assert rc == 2 and re.fullmatch(r"error: nope: is not a test file of .*\n", err), err
    rc, _, err = run_cli(capfd, "evaluate", "--workdir", workdir, "--compare", rel_baseline)
    assert (
        rc == 2
        and err == "error: evaluate: --compare adds runs to the viewer page: it needs --view\n"
    )
    assert not list((workdir / "eval").glob("view_*"))


# --- in a real browser -------------------------------------------------------------------------


def expected_frame(t: float, fps: float, frames: int) -> int:
    return min(frames - 1, max(0, math.floor(t * fps + 1e-6)))


@needs_chromium
def test_browser_draws_every_clip_and_follows_the_audio_clock(files, browser):
    out = viewer.write(
        files / "view.html",
        [files / "motion.bvh", files / "gen.npy"],
        audio_path=files / "speech.wav",
    )
    fps, frames = (24.0, 20.0), (72, 60)
    browser.open(out.as_uri())
    before = browser.evaluate(PIXELS)
    assert len(before) == 2 and all(dark > 300 for dark, _ in before), before
    assert browser.evaluate("viewer.state()")["frames"] == [0, 0]

    browser.evaluate("viewer.seek(1.3)")
    time.sleep(0.2)
    assert browser.evaluate("viewer.state()")["frames"] == [31, 26]

    browser.evaluate("viewer.seek(0)")
    started = time.monotonic()
    browser.evaluate("viewer.play()", await_promise=True)
    time.sleep(1.0)
    now = browser.evaluate(
        "({audio: document.getElementById('speech').currentTime, state: viewer.state()})"
    )
    elapsed = time.monotonic() - started
    state = now["state"]
    assert state["playing"]
    assert 0.5 * elapsed < now["audio"] <= elapsed + 0.1  # the speech is playing in real time
    assert state["time"] > 0.4 and abs(state["time"] - now["audio"]) < 0.1  # picture follows it
    assert state["frames"] == [expected_frame(state["time"], f, n) for f, n in zip(fps, frames)]
    # the audio element's clock drives the picture: moved behind the viewer's back, it follows
    browser.evaluate("document.getElementById('speech').currentTime = 2.0")
    time.sleep(0.3)
    now = browser.evaluate(
        "({audio: document.getElementById('speech').currentTime, state: viewer.state()})"
    )
    state = now["state"]
    assert 2.0 < state["time"] < 2.5 and abs(state["time"] - now["audio"]) < 0.1
    assert state["frames"] == [expected_frame(state["time"], f, n) for f, n in zip(fps, frames)]
    after = browser.evaluate(PIXELS)
    assert all(dark > 300 for dark, _ in after)
    assert all(a[1] != b[1] for a, b in zip(before, after)), "the picture did not change"
    assert state["errors"] == [] and browser.console_errors() == []


@needs_chromium
def test_browser_reports_page_errors(files, browser):
    """The error checks above can fail: an uncaught error shows in the page and on the console."""
    out = viewer.write(files / "view.html", [files / "motion.bvh"])
    text = out.read_text()
    out.write_text(text.replace("\nloop();", "\nsetTimeout(() => undefinedName());\nloop();"))
    browser.open(out.as_uri())
    time.sleep(0.2)
    assert "undefinedName" in browser.evaluate("viewer.errors.join()")
    assert browser.console_errors()
    assert browser.evaluate("document.getElementById('errors').textContent").startswith(
        "viewer error:"
    )
