"""The four experiment scripts, run through their ``main`` with --quick and tiny overrides on the
session's tiny corpus. Trained runs are shared: table1 trains proposed (mfcc, pros) and the
baseline once; fig4 and seed_variance reuse them, fig3 reuses the mfcc run (code 8) and the
baseline and trains only code 16.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path

import pytest
from helpers import load_experiment

TINY = [
    "--quick",
    "--no-progress",
    "--no-beats",
    "--no-rigid",
    "--config.seeds=2",
    "--config.dae.epochs=2",
    "--config.speech.epochs=2",
    "--config.speech.hidden=16",
    "--config.dae.code_size=8",
    "--config.eval.fgd_steps=5",
]


@pytest.fixture(scope="module")
def scripts():
    loaded = {
        name: load_experiment(name)
        for name in ("table1_features", "fig3_code_size", "fig4_histograms", "seed_variance")
    }
    loaded["common"] = sys.modules["common"]  # the helper module the scripts themselves import
    return loaded


def _read_csv(path: Path) -> tuple[list[str], list[dict]]:
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        return list(reader.fieldnames), list(reader)


def _checkpoint_mtimes(out: Path) -> dict[str, float]:
    """mtime of every file under every run's checkpoints/ (a retrain would rewrite them)."""
    return {
        str(p.relative_to(out)): p.stat().st_mtime_ns
        for p in out.glob("*/checkpoints/**/*")
        if p.is_file()
    }


@pytest.fixture(scope="module")
def table1_out(tmp_path_factory, tiny_corpus, scripts):
    from gesture_jax import train

    out = tmp_path_factory.mktemp("experiments")
    args = ["--data", str(tiny_corpus), "--out", str(out), "--features", "mfcc,pros", *TINY]
    with pytest.MonkeyPatch.context() as mp:  # no loss.png (conftest's no_loss_plots)
        mp.setattr(train, "plot_losses", lambda *args, **kwargs: None)
        table = scripts["table1_features"].main(args)
    return out, args, table


def test_table1_outputs(table1_out):
    out, _, table = table1_out
    md = (out / "table1.md").read_text()
    for row in (
        "| MFCC | 2 |",
        "| Prosodic | 2 |",
        "| Baseline (MFCC) | 2 |",
        "| Static mean pose |",
        "| Ground truth |",
    ):
        assert row in md, row
    assert "The paper's Table 1" in md and "7.66 ± 0.2" in md  # the reference numbers
    follows = md[md.index("## Following the speech") : md.index("## The paper's Table 1")]
    for label in ("MFCC", "Prosodic", "Baseline (MFCC)"):
        for speech in ("own", "swapped"):
            assert f"| {label} (2 seeds) | {speech} | " in follows, (label, speech)
    assert "| plan oracle | own | " in follows  # the tiny corpus is synthetic
    columns, rows = _read_csv(out / "table1.csv")
    for col in (
        "row",
        "model",
        "features",
        "seeds",
        "ape_mean",
        "ape_std",
        "mae_mean",
        "jerk_mean",
        "jerk_std",
        "acceleration_mean",
        "workdir",
    ):
        assert col in columns
    assert [r["model"] for r in rows] == [
        "proposed",
        "proposed",
        "baseline",
        "static",
        "ground_truth",
    ]
    assert [r["features"] for r in rows[:3]] == ["mfcc", "pros", "mfcc"]
    for r in rows[:3]:
        assert float(r["ape_mean"]) > 0 and float(r["jerk_mean"]) > 0 and float(r["ape_std"]) >= 0
        assert int(r["seeds"]) == 2
        report = json.loads(Path(r["workdir"], "eval", "metrics.json").read_text())
        assert "rigid" not in report and "follows_speech" in report  # --no-rigid
    assert float(rows[3]["ape_mean"]) > 0 and float(rows[3]["jerk_mean"]) == 0
    assert float(rows[4]["ape_mean"]) == 0 and float(rows[4]["jerk_mean"]) > 0
    assert (out / "table1.png").stat().st_size > 5000
    runs = json.loads((out / "table1_runs.json").read_text())
    assert len(runs) == 3 and all(not r["reused"] for r in runs)


def test_rerun_reuses_finished_runs_without_training(table1_out, scripts, capsys):
    out, args, _ = table1_out
    before = _checkpoint_mtimes(out)
    metrics = {p: p.stat().st_mtime_ns for p in out.glob("*/eval/metrics.json")}
    assert before and len(metrics) == 3
    scripts["table1_features"].main(args)
    assert _checkpoint_mtimes(out) == before
    assert {p: p.stat().st_mtime_ns for p in out.glob("*/eval/metrics.json")} == metrics
    assert capsys.readouterr().out.count("reusing") == 3
    assert all(r["reused"] for r in json.loads((out / "table1_runs.json").read_text()))


def test_reevaluate_keeps_training(table1_out, scripts):
    """--reevaluate re-runs evaluation; fit on the finished work directory trains nothing."""
    out, args, _ = table1_out
    before = _checkpoint_mtimes(out)
    mfcc = next(out.glob("proposed-mfcc-d8-*"))
    old = (mfcc / "eval" / "metrics.json").stat().st_mtime_ns
    scripts["table1_features"].main(
        [*args[:4], "--features", "mfcc", "--no-baseline", "--reevaluate", *TINY]
    )
    assert _checkpoint_mtimes(out) == before
    assert (mfcc / "eval" / "metrics.json").stat().st_mtime_ns > old


def test_fig4_reuses_table1_runs(table1_out, scripts):
    out, args, _ = table1_out
    before = _checkpoint_mtimes(out)
    table = scripts["fig4_histograms"].main(
        ["--data", args[1], "--out", str(out), "--features", "mfcc,pros", *TINY]
    )
    assert _checkpoint_mtimes(out) == before
    assert all(r["reused"] for r in json.loads((out / "fig4_runs.json").read_text()))
    columns, rows = _read_csv(out / "fig4.csv")
    assert columns[:7] == [
        "model",
        "features",
        "label",
        "quantity",
        "group",
        "hellinger_mean",
        "hellinger_std",
    ]
    keys = {(r["features"], r["model"], r["quantity"], r["group"]) for r in rows}
    for kind, model in (("mfcc", "proposed"), ("pros", "proposed"), ("mfcc", "baseline")):
        for quantity in ("speed", "acceleration"):
            for group in ("all", "hands", "shoulders"):
                assert (kind, model, quantity, group) in keys
    assert all(0 <= float(r["hellinger_mean"]) <= 1 for r in rows)
    assert len(table) == len(rows)
    md = (out / "fig4.md").read_text()
    assert "## speed" in md and "| Prosodic |" in md and "| Baseline (MFCC) |" in md
    assert (out / "fig4.png").stat().st_size > 5000


def test_fig4_curves_are_percentages_in_cm_per_s(table1_out, scripts):
    out, _, _ = table1_out
    fig4, common = scripts["fig4_histograms"], scripts["common"]
    work = next(out.glob("proposed-mfcc-d8-*"))
    run = common.EvaluatedRun(
        "x",
        work,
        "proposed",
        "mfcc",
        8,
        json.loads((work / "eval" / "metrics.json").read_text()),
        True,
    )
    centres, truth, generated = fig4.curves(run, "speed", 20.0)
    assert centres[0] == pytest.approx(0.5) and centres[-1] == pytest.approx(
        19.5
    )  # 1 cm/s bins up to 20 cm/s
    for group in ("all", "hands", "shoulders"):
        assert truth[group].sum() == pytest.approx(100) and generated[group].sum() == pytest.approx(
            100
        )


def test_seed_variance_reuses_and_reports_spread(table1_out, scripts):
    out, args, _ = table1_out
    before = _checkpoint_mtimes(out)
    result = scripts["seed_variance"].main(["--data", args[1], "--out", str(out), *TINY])
    assert _checkpoint_mtimes(out) == before
    columns, rows = _read_csv(out / "seed_variance.csv")
    assert columns[:5] == ["seed", "ape", "mae", "acceleration", "jerk"]
    assert "speech_best_dev_loss" in columns and "dae_best_dev_loss" in columns
    assert [r["seed"] for r in rows] == ["0", "1", "mean", "std", "min", "max", "range", "cv"]
    apes = [float(r["ape"]) for r in rows[:2]]
    spread = {r["seed"]: float(r["ape"]) for r in rows[2:]}
    assert spread["min"] == pytest.approx(min(apes)) and spread["max"] == pytest.approx(max(apes))
    assert spread["cv"] == pytest.approx(spread["std"] / spread["mean"])
    assert len(result["rows"]) == 2
    md = (out / "seed_variance.md").read_text()
    assert "## Per seed" in md and "## Spread over seeds" in md and "| ape |" in md
    assert (out / "seed_variance.png").stat().st_size > 5000


def test_fig3_code_sizes_share_runs(table1_out, scripts, no_loss_plots):
    out, args, _ = table1_out
    before = _checkpoint_mtimes(out)
    scripts["fig3_code_size"].main(["--data", args[1], "--out", str(out), "--sizes", "8,16", *TINY])
    after = _checkpoint_mtimes(out)
    assert {
        k: v for k, v in after.items() if k in before
    } == before  # code 8 and the baseline reused
    runs = json.loads((out / "fig3_runs.json").read_text())
    assert [(r["code_size"], r["reused"]) for r in runs] == [(8, True), (16, False), (None, True)]
    columns, rows = _read_csv(out / "fig3.csv")
    assert {"code_size", "ape_mean", "ape_std", "jerk_mean", "jerk_std"} <= set(columns)
    assert [r["model"] for r in rows] == [
        "proposed",
        "proposed",
        "baseline",
        "static",
        "ground_truth",
    ]
    assert [r["code_size"] for r in rows[:2]] == ["8", "16"]
    assert all(float(r["ape_mean"]) > 0 for r in rows[:3]) and float(rows[4]["jerk_mean"]) > 0
    md = (out / "fig3.md").read_text()
    assert "| proposed, code 16 | 16 | 2 |" in md and "325" in md
    assert (out / "fig3.png").stat().st_size > 5000


def test_run_names_are_stable_and_config_specific(tmp_path, tiny_corpus, scripts):
    common = scripts["common"]
    parser = common.build_parser("x")

    def experiment(*extra):
        args, overrides = common.parse_args(
            parser, ["--data", str(tiny_corpus), "--out", str(tmp_path), *TINY, *extra]
        )
        return common.Experiment("t", args, overrides)

    a, b = experiment(), experiment()
    name = common.run_name(a.config("proposed", "mfcc"))
    assert name == common.run_name(b.config("proposed", "mfcc"))
    assert name.startswith("proposed-mfcc-d8-")
    assert (
        common.run_name(a.config("proposed", "mfcc", code_size=8)) == name
    )  # the sweep's own value
    assert common.run_name(a.config("proposed", "pros")) != name
    assert (
        common.run_name(experiment("--config.speech.epochs=3").config("proposed", "mfcc")) != name
    )
    assert common.run_name(a.config("baseline", "mfcc")).startswith("baseline-mfcc-")


def test_converged_setting_trains_the_paper_size_model_and_tables_its_schedule(
    tmp_path, tiny_corpus, scripts, no_loss_plots
):
    """``--setting converged_cpu`` at 2 epochs: the cap ends both runs; the table reports it.

    The networks are shrunk by overrides (test_config checks the variant's paper sizes): the
    schedule, not the width, is under test here."""
    out, results = tmp_path / "runs", tmp_path / "results"
    scripts["table1_features"].main(
        [
            "--setting=converged_cpu",
            "--data",
            str(tiny_corpus),
            "--out",
            str(out),
            "--results",
            str(results),
            "--features",
            "mfcc",
            "--no-progress",
            "--no-beats",
            "--no-rigid",
            "--config.seeds=1",
            "--config.dae.epochs=1",
            "--config.speech.epochs=2",
            "--config.speech.hidden=16",
            "--config.dae.code_size=8",
            "--config.data.context=5",
        ]
    )
    assert not list(results.glob("*/checkpoints")) and len(list(out.glob("*/checkpoints"))) == 2
    md = (results / "table1.md").read_text()
    assert "python experiments/table1_features.py --setting=converged_cpu --data" in md
    assert "converged_cpu (gesture_jax.config" in md
    _, rows = _read_csv(results / "table1.csv")
    trained = [r for r in rows if r["model"] in ("proposed", "baseline")]
    assert [r["model"] for r in trained] == ["proposed", "baseline"]
    for r in trained:
        config = json.loads((Path(r["workdir"]) / "config.json").read_text())
        assert config["speech"]["hidden"] == 16 and config["speech"]["patience"] > 0
        frames = json.loads((Path(r["workdir"]) / "dataset.json").read_text())["frames"]["train"]
        per_epoch = frames // min(config["speech"]["batch_size"], frames)
        assert r["speech_epochs"] == "2" and r["stopped"] == "cap"
        assert int(r["speech_steps"]) == 2 * per_epoch and r["best_epochs"] in ("1", "2")
        assert float(r["speech_wall_s"]) >= 0


def test_quick_without_data_synthesises_a_corpus(tmp_path, scripts):
    common = scripts["common"]
    args, overrides = common.parse_args(
        common.build_parser("x"), ["--out", str(tmp_path), "--quick", "--utterances", "3"]
    )
    exp = common.Experiment("t", args, overrides)
    assert exp.data == tmp_path / "corpus"
    split = json.loads((tmp_path / "corpus" / "split.json").read_text())
    assert sum(len(v) for v in split.values()) == 3
    assert exp.config("proposed", "mfcc").seeds == 3  # the smoke config's default


def test_row_seeds_set_one_kinds_seed_count_over_seeds_and_overrides(
    tmp_path, tiny_corpus, scripts
):
    common = scripts["common"]
    argv = ["--data", str(tiny_corpus), "--out", str(tmp_path), "--quick", "--seeds", "4"]
    argv += ["--config.seeds=2", "--row-seeds", "mfcc=3,pros=1"]
    exp = common.Experiment("t", *common.parse_args(common.build_parser("x"), argv))
    seeds = {
        (m, k): exp.config(m, k).seeds
        for m in ("proposed", "baseline")
        for k in ("mfcc", "pros", "spectro")
    }
    assert seeds == {
        ("proposed", "mfcc"): 3,
        ("baseline", "mfcc"): 3,
        ("proposed", "pros"): 1,
        ("baseline", "pros"): 1,
        ("proposed", "spectro"): 2,
        ("baseline", "spectro"): 2,
    }
    # the mfcc runs are the ones a plain 3-seed experiment trains (so its finished runs are reused)
    plain = ["--data", str(tiny_corpus), "--out", str(tmp_path), "--quick", "--seeds", "3"]
    exp3 = common.Experiment("t", *common.parse_args(common.build_parser("x"), plain))
    for model in ("proposed", "baseline"):
        assert common.run_name(exp.config(model, "mfcc")) == common.run_name(
            exp3.config(model, "mfcc")
        )
    assert "seeds per configuration: 2 (mfcc: 3, pros: 1)" in exp.header()


def test_user_errors_are_one_line(tmp_path, tiny_corpus, scripts, capsys):
    table1 = scripts["table1_features"]
    common = scripts["common"]
    cases = [
        ["--data", str(tiny_corpus), "--out", str(tmp_path), "--quick", "--config.dae.nope=1"],
        ["--data", str(tiny_corpus), "--out", str(tmp_path), "--quick", "--features", "mfcc,bogus"],
        ["--data", str(tiny_corpus), "--out", str(tmp_path), "--quick", "--config.seeds=two"],
        ["--data", str(tiny_corpus), "--out", str(tmp_path), "--quick", "--row-seeds", "mfcc=0"],
        ["--data", str(tiny_corpus), "--out", str(tmp_path), "--quick", "--row-seeds", "mel=2"],
        ["--out", str(tmp_path)],  # full mode needs --data
        ["--data", str(tmp_path / "missing"), "--out", str(tmp_path), "--quick"],
    ]
    for argv in cases:
        assert common.main_wrapper(table1.main, argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err, err
    assert not list(tmp_path.glob("*/checkpoints"))


def test_table1_markdown_with_fgd_and_paper_reference(scripts):
    table1, common = scripts["table1_features"], scripts["common"]

    def report(ape, fgd=None):
        rep = {
            "seeds": [0, 1],
            "mean": dict(ape=ape, mae=1.0, acceleration=0.5, jerk=0.8),
            "std": dict(ape=0.1, mae=0.1, acceleration=0.05, jerk=0.08),
            "static_mean_pose": {"ape": 9.0, "mae": 4.0},
            "ground_truth": {"acceleration": 0.4, "jerk": 0.5},
        }
        if fgd is not None:
            rep["fgd"] = {"feature_space": {"mean": fgd, "std": 0.5}}
        return rep

    runs = [
        common.EvaluatedRun("a", Path("a"), "proposed", "spectro", 8, report(7.5, fgd=3.25), True),
        common.EvaluatedRun("b", Path("b"), "baseline", "mfcc", None, report(8.5), True),
    ]
    rows = table1.rows(runs)
    md = table1.markdown(rows, "header")
    assert (
        "| Spectrogram | 2 | 7.50 ± 0.10 | 1.00 ± 0.10 | 0.50 ± 0.05 | 0.80 ± 0.08 | 3.25 ± 0.50 |"
        in md
    )
    assert "| Static mean pose | – | 9.00 | 4.00 | 0.00 | 0.00 | – |" in md
    assert "| Baseline (MFCC) | 8.07 ± 0.1 | 1.50 ± 0.03 | 2.62 ± 0.05 |" in md  # the paper's row


def test_run_names_ignore_added_fields_at_their_old_values(scripts):
    """A folder made before config.ADDED_FIELDS existed keeps its name; other values rename it."""
    from gesture_jax import config as config_lib

    common = scripts["common"]
    config = config_lib.get_config("proposed", "smoke")
    name = common.run_name(config)
    older = config_lib.get_config("proposed", "smoke")
    with older.speech.unlocked():
        del older.speech["batching"], older.speech["run_length"]
    assert common.run_name(older) == name
    config.speech.batching = "runs"
    assert common.run_name(config) != name
