"""Inference: 60 s of speech → positions, per-frame sharing against naive windows, streaming.

All on a freshly initialised paper-size run (:func:`fresh_run`): the speed does not depend on the
trained values. ``bench_inference`` times ``generate.Generator`` (features included) as seconds
of audio per second of compute (× real time) for MFCC and Praat prosody; ``bench_sharing`` the
speech network alone, every 61-frame window through the whole network against per-frame sharing
(``models.encode_sequence``), with the largest output difference; ``bench_streaming`` the same
audio pushed through ``streaming.StreamingGenerator`` in chunks: per-push compute, worst-case
latency and the largest difference from offline generation.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import median, seconds
from benchmarks.training import CONTEXT, WINDOW, speech_flops
from gesture_jax import audio, generate, kinematics, models, motion, stages, streaming, synthetic
from gesture_jax import config as config_lib
from gesture_jax import data as data_lib
from gesture_jax.run import TrainedRun


def fresh_run(kind: str, hidden: int, code_size: int, dae_states=None) -> TrainedRun:
    """A freshly initialised one-seed proposed run (DAE + SpeechE) on the synthetic skeleton.

    ``dae_states`` reuses another fresh run's DAE (it does not depend on the feature kind).
    """
    config = config_lib.get_config("proposed", kind)
    config.seeds = 1
    config.data.context = CONTEXT
    config.speech.hidden = hidden
    config.dae.code_size = code_size
    skeleton = synthetic.skeleton()
    motion_dim = 6 * kinematics.positions(skeleton).shape[1]
    feature_dim = audio.FEATURE_DIMS[kind]
    keys = stages.seed_keys(config)

    def fresh(stage):  # init on zeros shaped like what it reads (only their shapes matter)
        example = stage.example(1, feature_dim, motion_dim)
        zeros = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), example)
        return stages.make_runner(stage)[0](keys, zeros)

    if dae_states is None:
        dae_states = fresh(stages.dae_stage(config, 1, 1))
    speech = stages.speech_stage(config, code_size, 1, 1, per_seed_targets=True)
    states = {"dae": dae_states, "speech": fresh(speech)}
    norm = motion.NormStats(mean=np.zeros(motion_dim), max_abs=np.ones(motion_dim))
    return TrainedRun(config, states, norm, skeleton, feature_dim, motion_dim)


def speech_audio(seconds: float, seed: int = 0) -> tuple[np.ndarray, int]:
    """A synthetic utterance of ``seconds`` at 16 kHz: (signal, sample rate)."""
    sr = 16000
    signal, _ = synthetic.utterance(np.random.default_rng(seed), seconds, sr=sr)
    return signal, sr


def bench_inference(size: dict) -> dict:
    """Audio → positions (features included) for MFCC and prosody, × real time; medians."""
    signal, sr = speech_audio(size["speech_s"])
    audio_s = len(signal) / sr
    out = {"inference_audio_s": audio_s}
    dae_states = None
    for kind in ("mfcc", "pros"):
        run = fresh_run(kind, size["hidden"], size["code_size"], dae_states)
        dae_states = run.states["dae"]
        gen = generate.Generator(run)
        positions = gen(signal, sr)  # compile
        total, feats, net = [], [], []
        for _ in range(size["inference_reps"]):
            t0 = time.perf_counter()
            speech, silence = gen.features(signal, sr)
            t1 = time.perf_counter()
            positions = gen.predictor.positions(speech, silence)[0]
            t2 = time.perf_counter()
            feats.append(t1 - t0)
            net.append(t2 - t1)
            total.append(t2 - t0)
        assert positions.shape[0] == len(speech) and np.isfinite(positions).all()
        out[f"inference_speed_x_realtime_{kind}"] = audio_s / median(total)
        out[f"inference_{kind}_features_s"] = median(feats)
        out[f"inference_{kind}_network_s"] = median(net)
    return out


def bench_sharing(size: dict, reps: int = 5) -> dict:
    """Speech network alone on every window of ``speech_s`` seconds: naive vs per-frame sharing."""
    frames = int(round(size["speech_s"] * audio.FPS))
    d, h = size["feature_dim"], size["hidden"]
    model = models.SpeechEncoder(size["code_size"], hidden=h)
    rng = np.random.default_rng(1)
    padded = jnp.asarray(rng.standard_normal((frames + WINDOW - 1, d)).astype(np.float32))
    variables = model.init(jax.random.key(0), padded[None, :WINDOW], train=False)
    # non-trivial BatchNorm statistics, so eval-mode normalisation is exercised
    variables = {
        "params": variables["params"],
        "batch_stats": jax.tree_util.tree_map(
            lambda a: jnp.asarray(rng.uniform(0.5, 1.5, a.shape).astype(np.float32)),
            variables["batch_stats"],
        ),
    }
    starts = jnp.arange(frames, dtype=jnp.int32)
    naive = jax.jit(
        lambda v, p: model.apply(v, data_lib.gather_windows(p, starts, WINDOW), train=False)
    )
    shared = jax.jit(lambda v, p: models.encode_sequence(model, v, p, window=WINDOW))
    a = naive(variables, padded).block_until_ready()
    b = shared(variables, padded).block_until_ready()
    tn, ts = [], []
    for _ in range(reps):  # alternated
        tn.append(seconds(naive, variables, padded))
        ts.append(seconds(shared, variables, padded))
    fwd, _ = speech_flops(h, d, size["code_size"])
    per_frame = 2 * WINDOW * (d * h + 2 * h**2 + 3 * h**2)
    shared_flops = frames * (fwd - per_frame) + (frames + WINDOW - 1) * per_frame / WINDOW
    return {
        "sharing_speedup": median(tn) / median(ts),
        "sharing_max_abs_diff": float(jnp.max(jnp.abs(a - b))),
        "sharing_naive_s": median(tn),
        "sharing_shared_s": median(ts),
        "sharing_flop_ratio": frames * fwd / shared_flops,
        "sharing_frames": frames,
    }


def bench_streaming(size: dict) -> dict:
    """Streaming generation of ``speech_s`` seconds in chunks of several sizes (MFCC model, and
    prosody at 100 ms): per-push compute (ms), compute per second of audio, worst-case latency,
    and the largest difference from offline generation of the same audio."""
    signal, sr = speech_audio(size["speech_s"], seed=3)
    out = {"streaming_audio_s": len(signal) / sr, "streaming": {}}
    dae_states = None
    for kind, chunks_ms in (("mfcc", size["stream_chunks_ms"]), ("pros", (100,))):
        run = fresh_run(kind, size["hidden"], size["code_size"], dae_states)
        dae_states = run.states["dae"]
        gen = generate.Generator(run)
        offline = gen(signal, sr)
        for ms in chunks_ms:
            stream = streaming.StreamingGenerator(gen, sr)
            chunk = int(sr * ms / 1000)
            stream.warmup(max(1, audio.FPS * ms // 1000 + 2))
            stream.push_log.clear()
            poses = [stream.push(signal[i : i + chunk]) for i in range(0, len(signal), chunk)]
            poses = np.concatenate(poses + [stream.flush()])
            stats = stream.stats()
            stats["max_abs_diff_cm"] = (
                float(np.max(np.abs(poses - offline))) if poses.shape == offline.shape else None
            )
            out["streaming"][f"{kind}_{ms}ms"] = stats
    first = out["streaming"][f"mfcc_{size['stream_chunks_ms'][0]}ms"]
    out.update(
        streaming_latency_s=first["latency_s"],
        streaming_median_push_ms=first["median_ms"],
        streaming_p95_push_ms=first["p95_ms"],
        streaming_max_abs_diff_cm=max(
            v["max_abs_diff_cm"] for k, v in out["streaming"].items() if k.startswith("mfcc")
        ),
    )
    return out
