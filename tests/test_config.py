"""The built-in config variants and the stages built from them: the paper's CPU schedules keep its
architecture, every variant is the config the old one-function get_config built, recorded runs
keep their hashes, and each system's restore targets are the states training initialises."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import jax
import numpy as np
import pytest

from gesture_jax import config as config_lib
from gesture_jax import data as data_lib
from gesture_jax import flow_training, motion, stages, system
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


# ----------------------------------------------------------------------------- variants as files

# Every built-in (model, variant) config as the old one-function get_config built it, with its run
# hash: generated once from that code (see the file's "about"), never from the code under test.
FROZEN = json.loads((Path(__file__).parent / "data" / "config_hashes.json").read_text())["configs"]


def _hash(resolved: dict) -> str:
    """experiments/common.config_hash of a resolved config (the ``-{hash}`` of a run's folder)."""
    comparable = config_lib.comparable(resolved)
    return hashlib.sha1(json.dumps(comparable, sort_keys=True).encode()).hexdigest()[:8]


# Deliberate changes to the sampled variants since the frozen record, each measured on the demo
# corpus (experiments/results/sampled_demo): whitened chunk offsets, 2 Euler steps, 150 epochs,
# the starting noise at 0.8 of the flow's.
SAMPLED_CHANGES = {"offsets": "pca", "steps": 2, "epochs": 150, "temperature": 0.8}
CHANGED = {"proposed:sampled": SAMPLED_CHANGES, "proposed:sampled_paper": SAMPLED_CHANGES}


@pytest.mark.parametrize("name", sorted(FROZEN))
def test_every_variant_is_the_config_the_old_code_built(name):
    """Every variant is the config the old code built, bit for bit (the paper's among them), but
    for the listed deliberate changes of the sampled variants."""
    model, variant = name.split(":")
    text = config_lib.get_config(model, variant).to_json(sort_keys=True)
    expected = json.loads(json.dumps(FROZEN[name]["config"]))
    expected.get("sampling", {}).update(CHANGED.get(name, {}))
    assert json.loads(text) == expected
    if name not in CHANGED:
        assert _hash(json.loads(text)) == FROZEN[name]["hash"]  # also catches 1 turned into 1.0


def test_the_variants_are_the_files_and_every_old_one_is_there():
    files = Path(config_lib.__file__).parent / "variants"
    modules = sorted(p.stem for p in files.glob("*.py") if p.stem not in ("__init__", "paper"))
    assert config_lib.VARIANTS == config_lib.FEATURE_KINDS + tuple(modules)
    assert {name.split(":")[1] for name in FROZEN} <= set(config_lib.VARIANTS)
    with pytest.raises(ConfigError, match="'sampled' is a proposed-model variant"):
        config_lib.get_config("baseline", "sampled")
    with pytest.raises(ConfigError, match="unknown config variant 'paper'"):
        config_lib.get_config("proposed", "paper")  # the root is reached through its feature kinds


CONVERGED = "experiments/results/converged_cpu"
FOLLOW = {"data.context": "5", "speech.centre_taps": "4", "speech.loss_space": "motion"}
# Runs recorded in the results (their table1_runs.json) and the commands on their pages: the
# converged_cpu config, the corpus the command wrote, the seeds and --config overrides it gave.
RECORDED = [
    (f"{CONVERGED}/table1_runs.json", "proposed-mfcc-d325-12e09890", 3, {}),
    (f"{CONVERGED}/table1_runs.json", "proposed-pros-d325-41327907", 2, {}),
    (f"{CONVERGED}/table1_runs.json", "proposed-spectro-d325-7997bfe3", 2, {}),
    (f"{CONVERGED}/table1_runs.json", "proposed-mfcc_pros-d325-ec4b6def", 2, {}),
    (f"{CONVERGED}/table1_runs.json", "proposed-spectro_pros-d325-51cc6fe4", 2, {}),
    (f"{CONVERGED}/table1_runs.json", "baseline-mfcc-29f9aa21", 3, {}),
    (
        f"{CONVERGED}/follow_loss/table1_runs.json",
        "proposed-mfcc-d325-3d60bd4c",
        2,
        {"speech.loss_space": "motion"},
    ),
    (
        f"{CONVERGED}/follow_network/table1_runs.json",
        "proposed-mfcc-d325-19eeecfb",
        2,
        {"speech.centre_taps": "4", "speech.loss_space": "motion"},
    ),
    (
        f"{CONVERGED}/follow/table1_runs.json",
        "proposed-mfcc-d325-90b5cb0c",
        2,
        {**FOLLOW, "data.mfcc_coefficients": "4"},
    ),
    (
        f"{CONVERGED}/follow/table1_runs.json",
        "baseline-mfcc-db2f30c4",
        2,
        {**FOLLOW, "data.mfcc_coefficients": "4"},
    ),
]


@pytest.mark.parametrize(("index", "name", "seeds", "overrides"), RECORDED)
def test_recorded_runs_keep_their_folder_names(index, name, seeds, overrides):
    """The runs' folders are named by their config's hash: rebuilt as their command built them
    (experiments/common.Experiment.config), the configs hash to the recorded names."""
    root = Path(__file__).parents[1]
    recorded = {r["name"]: r for r in json.loads((root / index).read_text())}
    assert name in recorded
    model, features = recorded[name]["model"], recorded[name]["features"]
    config = config_lib.get_config(model, "converged_cpu")
    config.data.root = str(Path(recorded[name]["workdir"]).parent / "corpus")
    config.data.layout = "generic"
    config.seeds = seeds
    config_lib.apply_overrides(config, overrides)
    config.data.features = features
    assert recorded[name]["seeds"] == seeds
    assert name.endswith("-" + _hash(json.loads(config.to_json(sort_keys=True))))


# ----------------------------------------------------------------------------- the stages


@pytest.mark.parametrize(
    "name", ["proposed:smoke", "proposed:follow", "baseline:smoke", "proposed:sampled"]
)
def test_restore_targets_are_the_states_training_initialises(name):
    """For each shape of system (per-seed codes, decoded motion, the baseline, the flow), what
    load_trained restores into has the tree, shapes and dtypes of the states fit initialises
    from the real data, at any number of training examples."""
    model, variant = name.split(":")
    config = config_lib.get_config(model, variant)
    config.seeds = 2
    feature_dim, motion_dim = 5, 12
    frames = 1000 if "sampling" in config else 40  # whitening chunk offsets needs 10 per dim
    rng = np.random.default_rng(0)
    items = [
        {
            "speech": rng.standard_normal((frames, feature_dim)).astype(np.float32),
            "silence": np.zeros(feature_dim, np.float32),
            "motion": rng.standard_normal((frames, motion_dim)).astype(np.float32),
        }
        for _ in range(2)
    ]
    split = data_lib.build_windowed_set(
        ["a", "b"], items, config.data.context, data_lib.future_frames(config.data)
    )
    keys = stages.seed_keys(config)
    codes = rng.standard_normal((2, split.num_frames, config.dae.code_size)).astype(np.float32)
    norm = motion.NormStats.fit(split.motion)
    dae_data = stages.dae_data(split.motion, split.motion, norm, config.dae)
    shapes = lambda tree: jax.tree_util.tree_map(lambda a: (a.shape, a.dtype), tree)
    for stage_name in system.stage_names(config):
        if stage_name == "dae":
            data = dae_data
        elif stage_name == "flow":
            data = flow_training.flow_data(
                split, codes, split, codes, config.sampling.chunk, config.sampling.offsets
            )
        elif system.per_seed_targets(config):
            data = stages.speech_data(split, codes, split, codes)
        else:
            dae_init, _ = stages.make_runner(system.build_stage(config, "dae", motion_dim))
            decoder = dae_init(keys, dae_data).params if stages.decodes_outputs(config) else None
            data = stages.speech_data(split, split.motion, split, split.motion, decoder)
        stage = system.build_stage(config, stage_name, motion_dim, split.num_frames, 7)
        init, _ = stages.make_runner(stage)
        trained = jax.eval_shape(init, keys, data)
        target = stages.restore_target(
            system.build_stage(config, stage_name, motion_dim), keys, feature_dim, motion_dim
        )
        assert jax.tree_util.tree_structure(target) == jax.tree_util.tree_structure(trained)
        assert shapes(target) == shapes(trained), stage_name
