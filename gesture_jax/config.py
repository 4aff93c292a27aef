"""Experiment configuration: the paper's defaults, their variants, typed overrides, validation.

``configs/proposed.py`` and ``configs/baseline.py`` are thin ``get_config(variant)`` files (flax
examples style) that call :func:`get_config` here, so the package itself always knows the paper's
values (the demo needs them on an installed package with no repository around).

Sources: "paper" = Kucherenko et al. IVA 2019, Sec. 4; "code" = the authors' published code at its
IVA'19 commit (see ``shared/reference/original-implementation.md``).
"""

from __future__ import annotations

import ast
import importlib.util
import json
import math
from pathlib import Path

import ml_collections

from gesture_jax.errors import ConfigError

FEATURE_KINDS = (
    "mfcc",
    "pros",
    "spectro",
    "mfcc_pros",
    "spectro_pros",
    "mfcc_spectro",
    "mfcc_spectro_pros",
)
VARIANTS = FEATURE_KINDS + ("iva19_code", "paper_cpu", "converged_cpu", "smoke", "follow")
# The sampled model (gesture_jax.sampling): each variant is its parent's config plus a "sampling"
# group (the parent's fields stay as they are; only the proposed model has one).
SAMPLED_VARIANTS = {"sampled": "follow", "sampled_paper": "converged_cpu"}
VARIANTS += tuple(SAMPLED_VARIANTS)
MODELS = ("proposed", "baseline")
LAYOUTS = ("generic", "takeuchi", "trinity")
BATCHINGS = ("windows", "runs")
MFCC_COEFFICIENTS = 26  # python_speech_features' numcep as the authors called it

# paper_cpu's speech schedule: optimiser steps per run, batch size, and the epochs that give those
# steps on 5 minutes of training speech (6,000 frames at 20 fps).
PAPER_CPU_BATCH = 32
PAPER_CPU_STEPS = 500
PAPER_CPU_EPOCHS = round(PAPER_CPU_STEPS * PAPER_CPU_BATCH / 6000)
# converged_cpu's speech schedule, measured (experiments/results/converged_cpu/batch_timing.md: the
# baseline's speech stage, 1 seed, 30 training files, load average 6–8 on the 2 cores): i.i.d.
# windows at batch 32 run 3.8 optimiser steps/s, every other candidate ≤ 1.6 (windows 128 / 512 /
# 2048: 1.1 / 0.3 / 0.04; runs batching, R = 32 runs, from batch 128: 1.6) at 123 windows/s (i.i.d.
# windows' best: 151 at batch 512; runs: 210–388), and after 3 epochs its dev loss is 47 cm² against
# ≥ 1,300 for every larger batch: the raw-cm target needs steps, so batch 32 (paper_cpu's) with
# windows (runs batching needs R = 32 runs per batch for its quality, docs/performance.md "Runs
# batching", so it cannot go below batch 128). Patience 5 epochs = 2,850 steps on the 15.2 min of
# training speech, 5.7 × paper_cpu's whole budget without a better dev loss for any seed; the cap,
# 100 epochs = 57,000 steps, is 4.75 × the paper's ≈ 12,000. The corpus: 136 synthetic utterances of
# 6–14 s, 70 / 10 / 20 % (95 / 14 / 27 files: 15.2 / 2.7 / 4.4 min), written into OUT/corpus by
# experiments/table1_features.py --setting converged_cpu.
CONVERGED_CPU_BATCH = 32
CONVERGED_CPU_BATCHING = "windows"
CONVERGED_CPU_PATIENCE = 5
CONVERGED_CPU_EPOCH_CAP = 100
CONVERGED_CPU_CORPUS = dict(utterances=136, seed=0, dev_fraction=0.1, test_fraction=0.2)
# Fields added after work directories were first recorded, with the value a config recorded
# without them means: such configs load with these values, and at these values the fields are
# left out of comparisons and hashes (:func:`comparable`), so earlier work directories resume and
# experiment folders keep their names.
ADDED_FIELDS = {
    "speech.batching": "windows",
    "speech.run_length": 64,
    "speech.patience": 0,
    "speech.input_norm": False,
    "speech.centre_taps": 0,
    "speech.loss_space": "code",
    "data.future_context": -1,
    "data.mfcc_coefficients": MFCC_COEFFICIENTS,
    "data.level_relative": False,
}


def get_config(model: str = "proposed", variant: str = "mfcc") -> ml_collections.ConfigDict:
    """The paper's configuration for ``model`` ("proposed" or "baseline"), adjusted by ``variant``.

    Variants: a feature kind (mfcc, pros, spectro, ...), ``iva19_code`` (the authors' code values),
    ``paper_cpu`` (the paper's model and losses with a CPU-sized schedule) or ``smoke`` (tiny
    sizes for tests and the CPU demo).
    """
    if model not in MODELS:
        raise ConfigError(None, f"unknown model {model!r} (valid: {', '.join(MODELS)})")
    if variant not in VARIANTS:
        raise ConfigError(
            None, f"unknown config variant {variant!r} (valid: {', '.join(VARIANTS)})"
        )
    if variant in SAMPLED_VARIANTS:
        if model != "proposed":
            raise ConfigError(
                None,
                f"variant {variant!r} is a proposed-model variant (the DAE is its latent space)",
            )
        return _sampled(get_config(model, SAMPLED_VARIANTS[variant]), variant)
    c = ml_collections.ConfigDict()
    c.model = model  # "proposed" (DAE + SpeechE) or "baseline" (speech → pos+vel)
    c.seeds = 5  # paper: mean ± std over five re-trainings, vmapped together
    c.seed = 0  # base PRNG seed; seed k uses fold_in(PRNGKey(seed), k)
    c.checkpoint_every = 10  # epochs per compiled chunk and per checkpoint

    c.data = ml_collections.ConfigDict()
    c.data.root = ""  # dataset folder (required)
    c.data.layout = "generic"  # generic (NAME.wav + NAME.bvh), takeuchi, trinity
    c.data.split_file = ""  # JSON {"train","dev","test"} lists; "" → root/split.json or ratio split
    c.data.dev_fraction = 0.1  # ratio split (generic/trinity without a split file)
    c.data.test_fraction = 0.1  # ratio split
    c.data.split_seed = 0  # ratio split shuffle seed
    c.data.features = "mfcc"  # speech features (paper Table 1 rows)
    c.data.faithful_mfcc = True  # reproduce the authors' python_speech_features quirks
    c.data.mfcc_coefficients = MFCC_COEFFICIENTS  # MFCCs kept, c0 … c(K-1); paper: 26
    # MFCC c0 relative to a causal running level (audio.relative_c0): the same features at any
    # gain, offline and streamed; MFCC features only. Paper: absolute c0 (False)
    c.data.level_relative = False
    c.data.augment_noise = False  # code: train audio duplicated with white noise (vol 0.01)
    c.data.context = 30  # paper: 30 past + current + 30 future frames = 61
    # future frames per window (latency: future_context / 20 s); -1 = data.context (the paper)
    c.data.future_context = -1
    # (the frame rate is not a field: features and motion are always at audio.FPS = 20, the paper's)
    c.data.resample = "uniform"  # motion → 20 fps: uniform interpolation, or "delete" (code)
    c.data.root_translation = False  # code: root translation ignored (root fixed at its offset)
    c.data.workers = 0  # feature-extraction worker processes (0 = in-process)
    c.data.max_length_mismatch_s = 1.0  # warn when audio and motion lengths differ by more

    c.dae = ml_collections.ConfigDict()
    c.dae.code_size = 325  # paper Sec. 4.2: 325 best on validation
    c.dae.epochs = 20  # paper
    c.dae.batch_size = 128  # paper
    c.dae.learning_rate = 1e-3  # paper
    c.dae.noise_std = 0.05  # paper: × each feature's std
    c.dae.noise_scope = "per_feature"  # paper: per feature; code: "global" (one scalar std)
    c.dae.input_dropout = 0.0  # code: keep 0.9 on the input of both layers → 0.1
    c.dae.init = "glorot"  # code: "iva19_code" = U(±2·sqrt(6/(fan_in+fan_out)))
    c.dae.loss_units = "normalized"  # code: "denormalized" (MSE in cm after de-normalizing)
    c.dae.weight_decay = 0.0  # code: 0.5 · Σ‖W‖²/2 added to the loss
    c.dae.adam_eps = 1e-7  # Keras Adam epsilon

    c.speech = ml_collections.ConfigDict()
    c.speech.hidden = 256  # paper: FC and GRU width 256
    c.speech.dropout = 0.1  # paper
    c.speech.gate = "sigmoid"  # Keras 2.3 GRU recurrent activation (2.2: "hard_sigmoid")
    c.speech.epochs = 120  # paper; with a patience, the cap
    # Early stopping: end the stage once no seed's dev loss has improved for this many epochs
    # (checked after every chunk of checkpoint_every epochs; best-by-dev parameters are kept
    # either way). 0 = off: always speech.epochs epochs (the paper).
    c.speech.patience = 0
    c.speech.batch_size = 2048  # paper
    c.speech.learning_rate = 1e-3  # paper
    c.speech.adam_eps = 1e-7  # Keras Adam epsilon
    c.speech.use_best_dae = True  # encode targets with the best-validation DAE parameters
    c.speech.input_norm = False  # standardise input features (BatchNorm statistics); paper: no
    c.speech.centre_taps = 0  # head also reads the centre frame + k-1 next projections; paper: 0
    c.speech.loss_space = "code"  # proposed: loss on the DAE codes (paper) or "motion" (decoded)
    c.speech.normalize_targets = False  # baseline: regress normalized pos+vel (paper/code: raw cm)
    # Training batches: "windows" = i.i.d. 61-frame windows (paper); "runs" = batch_size /
    # run_length runs of run_length consecutive windows, per-frame layers once per distinct frame
    # (faster). Runs differ: windows of a run share dropout masks on shared frames and are
    # correlated; per-frame BatchNorm statistics are over the distinct frames (not batch × 61);
    # frames within run_length of a file end are drawn 0.5–1.5 × as often (a file shorter than
    # run_length: length / run_length); same steps and windows per epoch; dev loss on i.i.d.
    # windows either way. docs/training.md (what differs), docs/performance.md (speed, quality).
    c.speech.batching = "windows"
    c.speech.run_length = 64  # "runs": consecutive windows per run; must divide batch_size

    c.eval = ml_collections.ConfigDict()
    c.eval.use_best = True  # evaluate best-validation parameters (else the final ones)
    c.eval.histogram_width = 0.05  # code: bins arange(0, 1 + w, w) cm/frame
    c.eval.fgd_steps = 2000  # FGD feature extractor training steps
    c.eval.batch_frames = 4096  # frames per inference batch

    if variant in FEATURE_KINDS:
        c.data.features = variant
    elif variant == "iva19_code":
        c.data.augment_noise = True
        c.data.resample = "delete"
        c.speech.batch_size = 2056  # code
        c.speech.epochs = 100  # code
        c.dae.input_dropout = 0.1  # code: keep_prob 0.9
        c.dae.noise_scope = "global"  # code
        c.dae.init = "iva19_code"  # code
        c.dae.loss_units = "denormalized"  # code
        c.dae.weight_decay = 0.5  # code
        c.dae.learning_rate = 1e-4  # code
    elif variant == "paper_cpu":
        # The paper's architecture, losses, windows (61 frames), code size 325, hidden 256,
        # dropout 0.1, DAE schedule (20 epochs, batch 128, noise 0.05·std) and the raw-cm baseline
        # target; MFCC input. Only these differ from the paper, because one paper-size SpeechE
        # run (≈ 12,000 steps at batch 2048) is GPU work and the CPU budget is 2 cores:
        c.seeds = 3  # paper: 5 re-trainings
        c.checkpoint_every = 1  # epochs are few and long: checkpoint (resume point) every epoch
        c.speech.batch_size = PAPER_CPU_BATCH  # paper: 2048 (small batches: more steps per sample)
        c.speech.epochs = PAPER_CPU_EPOCHS  # paper: 120; this is PAPER_CPU_STEPS steps on 5 min
        # of speech (the learning curve rescales epochs so every corpus size gets that many steps)
    elif variant == "converged_cpu":
        # paper_cpu's architecture, losses, 61-frame MFCC windows, code 325, width 256, dropout
        # 0.1, DAE schedule and raw-cm baseline target, with the speech stage trained until its
        # dev loss stops improving instead of for a fixed budget. What differs from the paper:
        c.seeds = 3  # paper: 5 re-trainings (CPU time: 3 seeds run one after another)
        c.checkpoint_every = 1  # long epochs: a resume point, and the early-stopping check, each
        c.speech.batch_size = CONVERGED_CPU_BATCH  # paper: 2048 (8 steps per epoch on 15 min);
        # measured, with the batching, the patience and the cap: see CONVERGED_CPU_BATCH
        c.speech.batching = CONVERGED_CPU_BATCHING  # the paper's i.i.d. windows
        c.speech.epochs = CONVERGED_CPU_EPOCH_CAP  # paper: 120 fixed; here only the cap
        c.speech.patience = CONVERGED_CPU_PATIENCE  # paper: none (best-by-dev after 120 epochs)
        # The data: CONVERGED_CPU_CORPUS, 15.2 min of synthetic training speech (paper: 2.9 h of
        # Takeuchi recordings) — CPU time, not memory, is what keeps it at the 15 min
    elif variant in (
        "smoke",
        "follow",
    ):  # CPU-minutes sizes for tests and the demo (not the paper's)
        c.seeds = 3
        c.checkpoint_every = 5
        c.data.context = 15  # 31-frame windows: the synthetic motion leads speech by < 0.5 s
        c.dae.code_size = 40
        c.dae.epochs = 10
        c.dae.batch_size = 128
        c.speech.hidden = 32
        c.speech.epochs = 30
        c.speech.batch_size = 128
        c.speech.normalize_targets = (
            True  # raw-cm regression needs the paper's 120 epochs to converge
        )
        c.eval.fgd_steps = 200
        if variant == "follow":  # the demo's model: smoke sizes changed to follow the speech
            # (docs/following-the-speech.md: the diagnosis and each change's effect)
            c.data.context = 5  # 11-frame windows: the GRU's last state 5 frames past the centre
            c.speech.centre_taps = 4  # the head reads the centre frame and the 3 after directly
            c.speech.epochs = 80  # 3,200 steps on the demo corpus (smoke: 360 on 30 files);
            # at 60 the dev loss was still falling for every seed (best epochs 48-60)
            c.speech.loss_space = "motion"  # proposed: SpeechE trained through frozen MotionD
            # c0-c3 only: the higher MFCCs describe the synthetic voice's timbre, which real
            # voices do not share (on the ZEGGS speech several flip their relation to loudness);
            # of 2 / 4 / 8 / 13 / 26 kept, 4 follows the held-out synthetic speech best
            c.data.mfcc_coefficients = 4
    return c


def _sampled(c: ml_collections.ConfigDict, variant: str) -> ml_collections.ConfigDict:
    """``c`` with the sampled model's ``sampling`` group (see gesture_jax.sampling): the flow
    replaces the speech stage; its speech encoder takes ``c.speech``'s sizes and windows."""
    s = c.sampling = ml_collections.ConfigDict()
    s.method = "flow"  # rectified flow (conditional flow matching) in MotionE's code space
    s.chunk = 4  # frames sampled jointly per flow sample (0.2 s at 20 fps)
    s.previous = 4  # generated frames before a chunk that condition it
    s.cond = 32  # per-frame speech encoding width (the SpeechE-like encoder's output)
    s.hidden = 256  # velocity MLP width
    s.blocks = 3  # residual blocks of the velocity MLP
    s.previous_noise = 0.1  # std of the noise on the conditioning codes in training (std units)
    s.steps = 4  # Euler steps per chunk when sampling (1 = the conditional mean)
    s.epochs = c.speech.epochs  # like the speech stage it replaces; with a patience, the cap
    s.patience = c.speech.patience  # 0 = off
    s.batch_size = c.speech.batch_size  # chunks per optimiser step
    s.learning_rate = 1e-3
    if variant == "sampled_paper":  # the paper's sizes: code 325, width 256, 61-frame windows
        s.cond = 256  # SpeechE's width
        s.hidden = 1024
        s.blocks = 4
    return c


def load_spec(spec: str) -> ml_collections.ConfigDict:
    """Load ``FILE.py[:variant]`` (flax-examples style) by calling the file's ``get_config``.

    A bare ``proposed`` / ``baseline[:variant]`` name resolves to the built-in configs.
    """
    path, _, variant = spec.partition(":")
    if path in MODELS:
        try:
            return get_config(path, variant or "mfcc")
        except ConfigError as exc:
            raise ConfigError(f"--config={spec}", exc.problem) from None
    file = Path(path)
    if not file.is_file():
        raise ConfigError(path, "config file not found")
    module_spec = importlib.util.spec_from_file_location(f"_gesture_config_{file.stem}", file)
    module = importlib.util.module_from_spec(module_spec)
    try:
        module_spec.loader.exec_module(module)
    except Exception as exc:  # a user's config file: report, don't crash
        raise ConfigError(path, f"cannot load config: {exc}") from exc
    if not hasattr(module, "get_config"):
        raise ConfigError(path, "defines no get_config()")
    try:
        config = module.get_config(variant) if variant else module.get_config()
    except ConfigError as exc:
        raise ConfigError(path, exc.problem) from None
    except Exception as exc:  # e.g. a KeyError for an unknown variant in the user's own file
        raise ConfigError(
            path, f"get_config({variant!r}) failed: {type(exc).__name__}: {exc}"
        ) from exc
    if not isinstance(config, ml_collections.ConfigDict):
        raise ConfigError(
            path, f"get_config() returned {type(config).__name__}, not an ml_collections.ConfigDict"
        )
    with_added_fields(config)
    _check_keys(config, path)
    return config


def with_added_fields(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """Fill the :data:`ADDED_FIELDS` a config lacks (one recorded before they existed), in place."""
    for key, value in ADDED_FIELDS.items():
        *groups, leaf = key.split(".")
        node = config
        for g in groups:
            node = node.get(g) if isinstance(node, ml_collections.ConfigDict) else None
        if isinstance(node, ml_collections.ConfigDict) and leaf not in node:
            with node.unlocked():
                node[leaf] = value
    return config


def comparable(resolved: dict) -> dict:
    """A resolved config's JSON dict without the :data:`ADDED_FIELDS` at their recorded-before
    values: equal for the same run whether it was recorded before or after they were added."""
    out = json.loads(json.dumps(resolved))
    for key, value in ADDED_FIELDS.items():
        *groups, leaf = key.split(".")
        node = out
        for g in groups:
            node = node.get(g) if isinstance(node, dict) else None
        if isinstance(node, dict) and node.get(leaf, value) == value:
            node.pop(leaf, None)
    return out


def _check_keys(config: ml_collections.ConfigDict, path: str) -> None:
    """A config file must have exactly the fields of the built-in configs (a typo is an error)."""
    model = config.get("model")
    if model not in MODELS:
        raise ConfigError(path, f"config.model must be one of {', '.join(MODELS)}, got {model!r}")

    def leaves(c, prefix=""):
        for k, v in c.items():
            yield from (
                leaves(v, f"{prefix}{k}.")
                if isinstance(v, ml_collections.ConfigDict)
                else [prefix + k]
            )

    reference = get_config(model, "sampled") if "sampling" in config else get_config(model)
    have, want = set(leaves(config)), set(leaves(reference))
    if want - have:
        raise ConfigError(path, f"missing config fields: {', '.join(sorted(want - have)[:8])}")
    if have - want:
        raise ConfigError(path, f"unknown config fields: {', '.join(sorted(have - want)[:8])}")


def _parse_value(key: str, text: str, current):
    """Convert override text to the type of the current value (bool, int, float, str, tuple)."""
    if isinstance(current, bool):
        lowered = text.lower()
        if lowered in ("true", "1", "yes"):
            return True
        if lowered in ("false", "0", "no"):
            return False
        raise ConfigError(f"--config.{key}", f"expected true/false, got {text!r}")
    if isinstance(current, (int, float)):
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            raise ConfigError(f"--config.{key}", f"expected a number, got {text!r}") from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"--config.{key}", f"expected a number, got {text!r}")
        if isinstance(current, int) and not float(value).is_integer():
            raise ConfigError(f"--config.{key}", f"expected an integer, got {text!r}")
        return type(current)(value)
    if isinstance(current, (tuple, list)):
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = tuple(v.strip() for v in text.split(",") if v.strip())
        return tuple(value) if isinstance(value, (tuple, list)) else (value,)
    return text


def split_overrides(argv: list[str]) -> tuple[list[str], dict[str, str]]:
    """Pull ``--config.a.b=value`` / ``--config.a.b value`` out of argv (flax-examples style);
    the command line of ``gesture-jax train`` and of every experiment script."""
    rest, overrides, i = [], {}, 0
    argv = list(argv)
    while i < len(argv):
        arg = argv[i]
        if arg.startswith("--config."):
            key, eq, value = arg[len("--config.") :].partition("=")
            if not eq:
                if i + 1 >= len(argv):
                    raise ConfigError(arg, "needs a value")
                value = argv[i + 1]
                i += 1
            if not key:
                raise ConfigError(arg, "names no config key")
            overrides[key] = value
        else:
            rest.append(arg)
        i += 1
    return rest, overrides


def resolve(spec: str, overrides: dict[str, str]) -> ml_collections.ConfigDict:
    """Load ``FILE.py:variant`` (or a built-in name), apply typed overrides and lock it.

    Values are checked by :func:`validate` where the config is used (``train.fit``).
    """
    config = load_spec(spec)
    apply_overrides(config, overrides)
    config.lock()
    return config


def apply_overrides(config: ml_collections.ConfigDict, overrides: dict[str, str]) -> None:
    """Apply ``{"a.b": "text"}`` overrides in place; unknown keys and bad types are ConfigErrors."""
    for key, text in overrides.items():
        node = config
        parts = key.split(".")
        for i, part in enumerate(parts):
            if not isinstance(node, ml_collections.ConfigDict) or part not in node:
                valid = (
                    ", ".join(sorted(node.keys()))
                    if isinstance(node, ml_collections.ConfigDict)
                    else ""
                )
                where = ".".join(parts[: i + 1])
                raise ConfigError(
                    f"--config.{key}", f"unknown config key {where!r} (valid here: {valid})"
                )
            if i < len(parts) - 1:
                node = node[part]
        leaf = parts[-1]
        if isinstance(node[leaf], ml_collections.ConfigDict):
            raise ConfigError(f"--config.{key}", "is a group, not a value")
        with node.unlocked():
            node[leaf] = _parse_value(key, text, node[leaf])


def validate(config: ml_collections.ConfigDict) -> None:
    """Refuse impossible values with a ConfigError naming the key."""

    def need(ok: bool, key: str, what: str) -> None:
        if not ok:
            raise ConfigError(f"config.{key}", what)

    def floats(c, prefix=""):
        for k, v in c.items():
            if isinstance(v, ml_collections.ConfigDict):
                yield from floats(v, f"{prefix}{k}.")
            elif isinstance(v, float):
                yield prefix + k, v

    for key, value in floats(config):
        need(math.isfinite(value), key, f"must be finite, got {value}")
    need(config.model in MODELS, "model", f"must be one of {', '.join(MODELS)}")
    need(
        config.data.max_length_mismatch_s >= 0, "data.max_length_mismatch_s", "must be non-negative"
    )
    need(config.seeds >= 1, "seeds", "must be at least 1")
    need(config.checkpoint_every >= 1, "checkpoint_every", "must be at least 1")
    need(config.data.layout in LAYOUTS, "data.layout", f"must be one of {', '.join(LAYOUTS)}")
    need(
        config.data.features in FEATURE_KINDS,
        "data.features",
        f"must be one of {', '.join(FEATURE_KINDS)}",
    )
    need(
        config.data.resample in ("uniform", "delete"), "data.resample", "must be uniform or delete"
    )
    need(config.data.context >= 0, "data.context", "must be non-negative")
    need(
        config.data.future_context >= -1,
        "data.future_context",
        "must be non-negative, or -1 (as many as data.context)",
    )
    need(config.data.workers >= 0, "data.workers", "must be non-negative")
    need(
        0 <= config.data.dev_fraction < 1
        and 0 <= config.data.test_fraction < 1
        and config.data.dev_fraction + config.data.test_fraction < 1,
        "data.dev_fraction",
        "dev and test fractions must be in [0, 1) and sum below 1",
    )
    for stage in ("dae", "speech"):
        group = config[stage]
        need(group.epochs >= 1, f"{stage}.epochs", "must be at least 1")
        need(group.batch_size >= 1, f"{stage}.batch_size", "must be at least 1")
        need(group.learning_rate > 0, f"{stage}.learning_rate", "must be positive")
    need(config.dae.code_size >= 1, "dae.code_size", "must be at least 1")
    need(config.dae.noise_std >= 0, "dae.noise_std", "must be non-negative")
    need(
        config.dae.noise_scope in ("per_feature", "global"),
        "dae.noise_scope",
        "must be per_feature or global",
    )
    need(config.dae.init in ("glorot", "iva19_code"), "dae.init", "must be glorot or iva19_code")
    need(
        config.dae.loss_units in ("normalized", "denormalized"),
        "dae.loss_units",
        "must be normalized or denormalized",
    )
    need(0 <= config.dae.input_dropout < 1, "dae.input_dropout", "must be in [0, 1)")
    need(
        1 <= config.data.mfcc_coefficients <= MFCC_COEFFICIENTS,
        "data.mfcc_coefficients",
        f"must be between 1 and {MFCC_COEFFICIENTS}",
    )
    need(
        not config.data.level_relative or config.data.features == "mfcc",
        "data.level_relative",
        f"needs data.features 'mfcc' (got {config.data.features!r})",
    )
    need(config.speech.hidden >= 1, "speech.hidden", "must be at least 1")
    need(0 <= config.speech.dropout < 1, "speech.dropout", "must be in [0, 1)")
    need(
        config.speech.gate in ("sigmoid", "hard_sigmoid"),
        "speech.gate",
        "must be sigmoid or hard_sigmoid",
    )
    need(
        config.speech.batching in BATCHINGS,
        "speech.batching",
        f"must be one of {', '.join(BATCHINGS)}",
    )
    need(config.speech.run_length >= 1, "speech.run_length", "must be at least 1")
    need(
        config.speech.loss_space in ("code", "motion"),
        "speech.loss_space",
        "must be code or motion",
    )
    future = config.data.context if config.data.future_context < 0 else config.data.future_context
    need(
        0 <= config.speech.centre_taps <= future + 1,
        "speech.centre_taps",
        f"must be between 0 and the window's future frames + 1 ({future + 1})",
    )
    need(config.speech.patience >= 0, "speech.patience", "must be non-negative (0 = off)")
    if config.speech.batching == "runs":
        batch, k = config.speech.batch_size, config.speech.run_length
        need(k <= batch, "speech.run_length", f"must be at most speech.batch_size ({batch})")
        need(
            batch % k == 0,
            "speech.run_length",
            f"must divide speech.batch_size ({batch}) into whole runs",
        )
    need(config.eval.histogram_width > 0, "eval.histogram_width", "must be positive")
    need(config.eval.fgd_steps >= 1, "eval.fgd_steps", "must be at least 1")
    need(config.eval.batch_frames >= 1, "eval.batch_frames", "must be at least 1")
    if "sampling" in config:
        s = config.sampling
        need(s.method == "flow", "sampling.method", "must be flow")
        for key in ("chunk", "cond", "hidden", "blocks", "steps", "epochs", "batch_size"):
            need(s[key] >= 1, f"sampling.{key}", "must be at least 1")
        need(s.previous >= 1, "sampling.previous", "must be at least 1 (the anchor frame)")
        need(s.patience >= 0, "sampling.patience", "must be non-negative (0 = off)")
        need(s.previous_noise >= 0, "sampling.previous_noise", "must be non-negative")
        need(s.learning_rate > 0, "sampling.learning_rate", "must be positive")
        need(config.model == "proposed", "model", "the sampled model is a proposed-model variant")
