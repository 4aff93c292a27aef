"""Experiment configuration: the built-in variants by name, typed overrides, validation.

The variants are files, one per variant (:mod:`gesture_jax.variants`: the paper's config and the
modules that change it); ``configs/proposed.py`` and ``configs/baseline.py`` are the thin
``get_config(variant)`` files (flax examples style) that look them up here, so the installed
package knows the paper's values with no repository around (the demo needs them).
"""

from __future__ import annotations

import ast
import importlib.util
import json
import math
from pathlib import Path

import ml_collections

from gesture_jax import variants
from gesture_jax.errors import ConfigError
from gesture_jax.variants import paper
from gesture_jax.variants.converged_cpu import (  # noqa: F401 (public names)
    CONVERGED_CPU_BATCH,
    CONVERGED_CPU_BATCHING,
    CONVERGED_CPU_CORPUS,
    CONVERGED_CPU_EPOCH_CAP,
    CONVERGED_CPU_PATIENCE,
)
from gesture_jax.variants.paper import MFCC_COEFFICIENTS
from gesture_jax.variants.paper_cpu import (  # noqa: F401 (public names)
    PAPER_CPU_BATCH,
    PAPER_CPU_EPOCHS,
    PAPER_CPU_STEPS,
)

FEATURE_KINDS = (
    "mfcc",
    "pros",
    "spectro",
    "mfcc_pros",
    "spectro_pros",
    "mfcc_spectro",
    "mfcc_spectro_pros",
)
MODELS = ("proposed", "baseline")
LAYOUTS = ("generic", "takeuchi", "trinity")
BATCHINGS = ("windows", "runs")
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
    "sampling.offsets": "std",
    "sampling.temperature": 1.0,
}


def get_config(model: str = "proposed", variant: str = "mfcc") -> ml_collections.ConfigDict:
    """The built-in config ``variant`` (one of :data:`VARIANTS`) of ``model``: a feature kind
    (the paper's config on those features) or the module of that name in gesture_jax/variants."""
    if model not in MODELS:
        raise ConfigError(None, f"unknown model {model!r} (valid: {', '.join(MODELS)})")
    if variant not in VARIANTS:
        raise ConfigError(
            None, f"unknown config variant {variant!r} (valid: {', '.join(VARIANTS)})"
        )
    if variant in FEATURE_KINDS:
        return paper.get_config(model, variant)
    module = variants.module(variant)
    if model not in getattr(module, "MODELS", MODELS):
        raise ConfigError(None, f"variant {variant!r} is a {'/'.join(module.MODELS)}-model variant")
    return module.get_config(model)


VARIANTS = FEATURE_KINDS + variants.NAMES
# The sampled model's variants (gesture_jax.sampling) and the variant each adds its group to.
SAMPLED_VARIANTS = {
    name: variants.parent(name)
    for name in variants.NAMES
    if "sampling" in get_config("proposed", name)
}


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
    """Load ``FILE.py:variant`` (or a built-in name), apply typed overrides, check the values
    (:func:`validate`, again where the config is used: ``train.fit``) and lock it. Light: a bad
    value is refused before anything imports JAX."""
    config = load_spec(spec)
    apply_overrides(config, overrides)
    validate(config)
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
        need(s.offsets in ("std", "pca"), "sampling.offsets", "must be std or pca")
        for key in ("chunk", "cond", "hidden", "blocks", "steps", "epochs", "batch_size"):
            need(s[key] >= 1, f"sampling.{key}", "must be at least 1")
        need(s.previous >= 1, "sampling.previous", "must be at least 1 (the anchor frame)")
        need(s.patience >= 0, "sampling.patience", "must be non-negative (0 = off)")
        need(s.previous_noise >= 0, "sampling.previous_noise", "must be non-negative")
        need(s.temperature > 0, "sampling.temperature", "must be positive")
        need(s.learning_rate > 0, "sampling.learning_rate", "must be positive")
        need(config.model == "proposed", "model", "the sampled model is a proposed-model variant")
