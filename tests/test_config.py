"""The ``paper_cpu`` variant: the paper's architecture with only the schedule reduced."""

from __future__ import annotations

import pytest

from gesture_jax import config as config_lib
from gesture_jax.errors import ConfigError


@pytest.mark.parametrize("model", config_lib.MODELS)
def test_paper_cpu_keeps_the_papers_architecture(model):
    cpu = config_lib.get_config(model, "paper_cpu")
    paper = config_lib.get_config(model, "mfcc")
    config_lib.validate(cpu)
    assert 2 * cpu.data.context + 1 == 61
    assert cpu.dae.code_size == 325 and cpu.speech.hidden == 256 and cpu.speech.dropout == 0.1
    assert cpu.speech.normalize_targets is False  # the baseline regresses raw cm, as the paper
    assert cpu.data.features == "mfcc" and cpu.seeds == 3
    changed = {
        f"{group}.{key}"
        for group in ("data", "dae", "speech", "eval")
        for key in paper[group]
        if cpu[group][key] != paper[group][key]
    }
    assert changed == {"speech.epochs", "speech.batch_size"}


def test_paper_cpu_epochs_give_the_stated_steps_on_five_minutes():
    cpu = config_lib.get_config("proposed", "paper_cpu")
    per_epoch = 6000 // cpu.speech.batch_size
    # the nearest whole number of epochs: within half an epoch's steps of the stated steps
    assert abs(cpu.speech.epochs * per_epoch - config_lib.PAPER_CPU_STEPS) <= per_epoch / 2


@pytest.mark.parametrize("model", config_lib.MODELS)
def test_converged_cpu_keeps_the_papers_architecture_and_stops_on_patience(model):
    conv = config_lib.get_config(model, "converged_cpu")
    paper = config_lib.get_config(model, "mfcc")
    config_lib.validate(conv)
    assert 2 * conv.data.context + 1 == 61 and conv.data.features == "mfcc"
    assert conv.dae.code_size == 325 and conv.speech.hidden == 256 and conv.speech.dropout == 0.1
    assert conv.speech.normalize_targets is False and conv.seeds == 3
    assert conv.speech.patience > 0 and conv.speech.epochs > conv.speech.patience
    assert conv.checkpoint_every == 1  # the stopping check runs after every epoch
    changed = {
        f"{group}.{key}"
        for group in ("data", "dae", "speech", "eval")
        for key in paper[group]
        if conv[group][key] != paper[group][key]
    }
    schedule = {"speech.epochs", "speech.batch_size", "speech.patience"}
    assert changed - {"speech.batching", "speech.run_length"} == schedule


@pytest.mark.parametrize("model", config_lib.MODELS)
def test_follow_differs_from_smoke_only_in_its_documented_changes(model):
    flat = lambda c: {
        f"{g}.{k}" if isinstance(group, dict) else g: v
        for g, group in c.to_dict().items()
        for k, v in (group.items() if isinstance(group, dict) else [(None, group)])
    }
    smoke, follow = (flat(config_lib.get_config(model, v)) for v in ("smoke", "follow"))
    changed = {k: follow[k] for k in follow if follow[k] != smoke[k]}
    assert changed == {
        "data.context": 5,
        "data.mfcc_coefficients": 4,
        "speech.centre_taps": 4,
        "speech.epochs": 80,
        "speech.loss_space": "motion",
    }
    for variant in config_lib.FEATURE_KINDS + ("iva19_code", "paper_cpu", "smoke"):
        config = config_lib.get_config(model, variant)  # the paper's variants as they were
        speech = config.speech
        assert (speech.centre_taps, speech.loss_space, speech.input_norm) == (0, "code", False)
        assert config.data.mfcc_coefficients == 26 and config.data.level_relative is False


@pytest.mark.parametrize("count", [0, 27])
def test_mfcc_coefficients_outside_1_to_26_are_a_config_error(count):
    config = config_lib.get_config("proposed", "smoke")
    config.data.mfcc_coefficients = count
    with pytest.raises(ConfigError, match="data.mfcc_coefficients: must be between 1 and 26"):
        config_lib.validate(config)


def test_level_relative_features_are_mfccs_only():
    config = config_lib.get_config("proposed", "follow")
    config.data.level_relative = True
    config_lib.validate(config)
    config.data.features = "mfcc_spectro"
    with pytest.raises(ConfigError, match="data.level_relative: needs data.features 'mfcc'"):
        config_lib.validate(config)
