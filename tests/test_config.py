"""The ``paper_cpu`` variant: the paper's architecture with only the schedule reduced."""

from __future__ import annotations

import pytest

from gesture_jax import config as config_lib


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
