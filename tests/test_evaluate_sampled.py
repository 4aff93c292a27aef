"""gesture-jax evaluate of a sampled run: K samples per test file, diversity, and the synthetic
corpus's true re-draws (gesture_jax/evaluate_sampled.py)."""

import json
import shutil

import numpy as np
import pytest

from gesture_jax import bvh, cli, evaluate, evaluate_sampled, motion, synthetic
from gesture_jax.errors import DatasetError
from gesture_jax.run import load_trained

CORPUS = dict(utterances=3, seed=11, min_seconds=2.5, max_seconds=3.0, voices="narrow")


def test_the_recipe_remakes_every_file_of_its_corpus(tmp_path):
    root = synthetic.write_corpus(tmp_path / "c", **CORPUS)
    recipe = synthetic.read_recipe(root)
    assert recipe == {k: v for k, v in {**CORPUS, "sr": 16000}.items() if k != "utterances"}
    seed = recipe.pop("seed")
    for i in range(CORPUS["utterances"]):
        _, clip, _, _ = synthetic.redraws(seed, i, 1, **recipe)
        written = bvh.read(root / f"utt{i:03d}.bvh")
        np.testing.assert_allclose(written.values, clip.values, atol=5e-7)  # %.6f text
    assert synthetic.read_recipe(tmp_path) is None  # no corpus.json: no re-draws
    (root / synthetic.RECIPE).write_text(json.dumps({"seed": 1}))
    with pytest.raises(DatasetError, match="corpus.json.*not a corpus recipe"):
        synthetic.read_recipe(root)


@pytest.fixture(scope="module")
def sampled_eval(sampled_run, tmp_path_factory):
    """evaluate --samples 3 of a copy of the shared tiny sampled run (its own W/eval)."""
    workdir = tmp_path_factory.mktemp("sampled_eval") / "run"
    shutil.copytree(sampled_run[0], workdir)
    options = dict(fgd=False, beats=False, rigid_output=False, follows=False, samples=3)
    return workdir, evaluate.evaluate(workdir, **options), options


@pytest.mark.slow
def test_evaluate_scores_samples_beside_the_true_redraws(sampled_eval):
    workdir, report, options = sampled_eval
    part = report["sampled"]
    assert part["samples"] == 3 and len(part["per_seed"]) == 2
    for row in part["per_seed"]:
        # three samples of one speech differ: a regressor's spread would be exactly 0
        assert row["diversity_upper"] > 0 and row["diversity_hands_1_4hz"] > 0
        assert 0 <= row["hellinger_speed_all"] <= 1
    redraw = part["redraw"]["mean"]
    # a true re-draw shares the plan and everything the speech determines: closer to the truth
    # than the samples of a 12-epoch flow on two training files
    assert redraw["ape"] < part["mean"]["ape"]
    assert redraw["hellinger_speed_all"] < part["mean"]["hellinger_speed_all"]
    # with the speaker's style redrawn too they share less with the truth: further from it
    assert part["redraw_style"]["mean"]["ape"] > redraw["ape"]
    table = (workdir / "eval" / "metrics.md").read_text()
    assert "| true re-draws |" in table and "| true re-draws, style too |" in table
    again = evaluate.evaluate(workdir, **options)["sampled"]  # sample seed 0 both times
    np.testing.assert_equal(again["per_seed"], part["per_seed"])  # NaN equals NaN here


@pytest.mark.slow
def test_redraws_refuse_a_corpus_that_is_not_its_recipes(sampled_eval, rel_corpus):
    workdir, report, _ = sampled_eval
    config = load_trained(workdir).config
    name = report["test_files"][0]
    truth = motion.clip_positions(bvh.read(rel_corpus / f"{name}.bvh"), config.data)
    redrawn = evaluate_sampled.split_redraws(rel_corpus, config, [name], [truth], 2)
    assert redrawn[0].shape == (2, *truth.shape)
    with pytest.raises(DatasetError, match=f"{name}.bvh.*corpus.json"):
        evaluate_sampled.split_redraws(rel_corpus, config, [name], [truth + 0.01], 2)


@pytest.mark.slow
def test_evaluate_refuses_samples_for_a_deterministic_run(rel_trained, capsys):
    workdir, _ = rel_trained
    assert cli.main(["evaluate", "--workdir", str(workdir), "--samples", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "samples" in err[0] and "deterministic" in err[0]


def test_the_demo_adds_the_sampled_model_only_when_asked(tmp_path):
    from gesture_jax import demo, sampling

    config = demo.demo_config(demo.SAMPLED, tmp_path, 2)
    assert sampling.is_sampled(config) and config.seeds == 2 and config.data.root == str(tmp_path)
    assert not sampling.is_sampled(demo.demo_config("proposed", tmp_path, 2))
    parse = cli.build_parser().parse_args
    assert parse(["demo", "--sampled"]).sampled and not parse(["demo"]).sampled
