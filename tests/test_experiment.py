from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from bodyschema import cli
from bodyschema.calibration import RunConfig, run_calibration
from bodyschema.experiment import CSV_COLUMNS, make_variants, read_csv, run_experiment, save_results, summarise
from components.planner.core import PlannerConfig


def test_runs_are_reproducible_and_share_the_start_across_methods() -> None:
    cfg = RunConfig(samples=5, n_test=50, seed=4)
    a = run_calibration(cfg, PlannerConfig(method="al", max_evals=200), 1)
    b = run_calibration(cfg, PlannerConfig(method="al", max_evals=200), 1)
    assert [r["pos_err_mm"] for r in a] == [r["pos_err_mm"] for r in b]
    r = run_calibration(cfg, PlannerConfig(method="random"), 1)
    assert r[0]["pos_err_mm"] == a[0]["pos_err_mm"]  # same robot and start in the same repetition
    assert a[-1]["movement_deg"] > 0 and a[-1]["iteration"] == 5


def test_experiment_writes_csv_summary_and_plots(tmp_path: Path) -> None:
    cfg = RunConfig(samples=6, n_test=40)
    variants = make_variants(
        ["random", "al", "ucsal", "ccsal"], PlannerConfig(max_evals=150), gammas=[1e-4], deltas=[0.4]
    )
    rows = run_experiment(cfg, variants, repetitions=2, workers=2, progress=False)
    assert len(rows) == len(variants) * 2 * 7
    summary = save_results(rows, tmp_path, cfg, variants)
    with (tmp_path / "results.csv").open() as fh:
        header = next(csv.reader(fh))
    assert tuple(header) == CSV_COLUMNS
    back = read_csv(tmp_path / "results.csv")
    assert len(back) == len(rows)
    assert back[0]["pos_err_mm"] == pytest.approx(rows[0]["pos_err_mm"])
    assert {"random", "al", "ucsal gamma=3e-07", "ucsal gamma=0.0001", "ccsal delta=0.2", "ccsal delta=0.4"} <= set(
        summary["variants"]
    )
    for name in (
        "methods_vs_iteration.png",
        "methods_vs_movement.png",
        "gamma_vs_iteration.png",
        "delta_vs_movement.png",
    ):
        assert (tmp_path / name).stat().st_size > 10_000
    assert (tmp_path / "summary.md").read_text().startswith("| variant")


def test_summary_comparisons_on_synthetic_curves() -> None:
    rows = []
    for method, rate, move in (("random", 0.9, 10.0), ("al", 0.8, 20.0), ("ccsal", 0.8, 5.0)):
        param = "delta=0.4" if method == "ccsal" else ""
        for rep in range(3):
            for k in range(51):
                rows.append(
                    {
                        "method": method,
                        "param": param,
                        "rep": rep,
                        "iteration": k,
                        "movement_deg": move * k,
                        "pos_err_mm": 100 * rate**k,
                        "ori_err_deg": 50 * rate**k,
                        "discarded": 0,
                    }
                )
    s = summarise(rows)
    al = s["comparisons"]["al_samples_to_reach_random_50"]
    # random reaches 100*0.9^50 at 50; al (0.8/iteration) gets there at ceil(50 ln .9 / ln .8) = 24
    assert al["al_samples_pos"] == 24
    cc = s["comparisons"]["ccsal delta=0.4_movement_to_reach_al_50"]
    assert cc["ratio_to_al"] == pytest.approx(0.25, rel=1e-6)
    assert s["variants"]["al"]["it10"]["pos_median_mm"] == pytest.approx(100 * 0.8**10)


def test_cli_rejects_bad_input_with_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["calibrate", "--delta", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "delta" in err[0]
    assert cli.main(["experiment", "--reps", "0"]) == 2
    with pytest.raises(SystemExit) as exc:
        cli.main(["experiment", "--methods", "al,nope"])
    assert exc.value.code == 2


def test_cli_calibrate_prints_the_result(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert cli.main(["calibrate", "--samples", "4", "--evals", "200", "--n-test", "50", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "after:" in out and "position error" in out
    assert (tmp_path / "run.json").stat().st_size > 100
    assert np.isfinite(float(out.split("after:  position error ")[1].split()[0]))


def test_compare_pairs_each_variant_with_the_baseline_by_repetition(tmp_path: Path) -> None:
    from bodyschema import cli, compare
    from bodyschema.experiment import write_csv

    rng = np.random.default_rng(3)
    rows = []
    for rep in range(12):
        base = rng.uniform(1.0, 2.0)
        for method, factor in (("random", 1.0), ("al", 0.5), ("ccsal", 1.0)):
            for k in (0, 1, 2):
                noise = 0.0 if method != "ccsal" else rng.normal(0.0, 0.01)
                err = base * factor + noise if k else 100.0
                rows.append({"method": method, "param": "", "rep": rep, "iteration": k, "movement_deg": 0.0,
                             "pos_err_mm": err, "ori_err_deg": err / 2})  # fmt: skip
    write_csv(rows, tmp_path / "results.csv")
    found = {(r.label, r.metric): r for r in compare.compare(rows, "random", [2])}
    al = found[("al", "pos_err_mm")]
    assert al.n == 12 and al.ratio == pytest.approx(0.5) and al.p < 0.01 and al.verdict == "better"
    assert found[("ccsal", "ori_err_deg")].verdict == "n.s."  # equal to Random up to noise
    text = compare.run(tmp_path, "random", [2])
    assert "| al | 2 | 12 |" in text and "(n.s.)" in text
    # Across folders: the same variant of the second against the first (itself here: ratio 1, no test).
    same = compare.compare(rows, "random", [2], other=rows)
    assert all(r.ratio == pytest.approx(1.0) and r.verdict == "n.s." for r in same)
    assert cli.main(["compare", str(tmp_path), "--baseline", "nothing"]) == 2


def test_rendering_workers_leave_no_scene_folders_behind(tmp_path: Path) -> None:
    """Each worker of a graphical experiment builds scenes from a URDF written to a temporary folder; the
    pool terminates its workers, which run no cleanup at exit, so each scene removes its folder as soon as
    SAPIEN has read it. A process of its own: forked from this one, after other tests have rendered, a
    worker would inherit their renderer."""
    import os
    import subprocess
    import sys

    from tests.graphical import require_sapien

    require_sapien()
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    argv = [sys.executable, "-m", "bodyschema.cli", "experiment", "--setting", "graphical", "--methods", "random"]
    argv += [
        "--reps",
        "2",
        "--samples",
        "1",
        "--seed",
        "31",
        "--workers",
        "2",
        "--no-plots",
        "--out",
        str(tmp_path / "out"),
    ]
    done = subprocess.run(argv, env={**os.environ, "TMPDIR": str(scratch)}, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert len(read_csv(tmp_path / "out" / "results.csv")) == 2 * 2
    left = sorted(p.name for p in scratch.iterdir() if p.name.startswith("bodyschema-"))
    assert left == [], left
