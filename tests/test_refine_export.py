"""Issue 7: batch refinement, identifiability, exports (DH table, iKin, URDF checked with Pinocchio), report."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from bodyschema import cli, export
from bodyschema.calibration import RunConfig, accepted_samples, calibrate
from common import metrics, robots, runfile
from common.observation import Observation, Sample
from components.estimator import detector
from components.estimator.core import EKFConfig
from components.estimator.refine import held_out, identifiability, map_cost, refine
from components.planner.core import PlannerConfig


@pytest.fixture(scope="module")
def run():  # type: ignore[no-untyped-def]
    # The thesis filter: its online estimate is what the batch refinement improves on (the smoother's is the
    # batch solution already, tests/test_online.py).
    config = RunConfig(samples=30, seed=2, ekf=EKFConfig(estimator="ekf"))
    return calibrate(config, PlannerConfig(method="random"), rep=0)


def test_refinement_lowers_the_map_cost_and_the_error(run) -> None:  # type: ignore[no-untyped-def]
    samples = accepted_samples(run)
    res = refine(run.ekf, run.start.x0, run.p0, samples)
    assert res.improved and res.cost_refined < res.cost_online
    assert res.cost_refined == pytest.approx(map_cost(run.ekf, res.x_refined, run.start.x0, run.p0, samples))
    truth = run.truth.arm
    online = metrics.pose_errors(truth, truth.x, res.x_online, run.truth.q_test)
    refined = metrics.pose_errors(truth, truth.x, res.x_refined, run.truth.q_test)
    assert refined[0] < online[0] and refined[1] < online[1]
    assert np.linalg.eigvalsh(res.covariance).min() > 0


def test_refinement_gates_an_outlier_and_keeps_the_rest(run) -> None:  # type: ignore[no-untyped-def]
    samples = list(accepted_samples(run))
    bad = samples[10]
    samples[10] = Sample(
        bad.q, Observation(bad.obs.position + np.array([0.08, 0.0, 0.0]), bad.obs.rotation, bad.obs.covariance)
    )
    gate = EKFConfig(gate_probability=0.999).gate_threshold
    res = refine(run.ekf, run.start.x0, run.p0, samples, gate)
    assert res.gated == [10] and res.used == len(samples) - 1


def test_identifiability_of_random_poses(run) -> None:  # type: ignore[no-untyped-def]
    samples = accepted_samples(run)
    ident = identifiability(run.ekf, run.ekf.x, samples, np.sqrt(np.diag(run.p0)))
    assert ident.rank == 28
    assert ident.o3 == pytest.approx(ident.singular_values[-1])
    assert ident.condition == pytest.approx(ident.singular_values[0] / ident.singular_values[-1])
    few = identifiability(run.ekf, run.ekf.x, samples[:2], np.sqrt(np.diag(run.p0)))
    assert few.rank <= 12  # two 6-D samples cannot pin 28 parameters


@pytest.mark.parametrize("name", ["urdf", "thesis"])
def test_exported_urdf_matches_the_calibrated_model(tmp_path: Path, name: str) -> None:
    model = robots.get_model(name)
    x = model.x + (np.random.default_rng(5).random(28) - 0.5) * robots.initial_error_widths(7) * 0.1
    done = export.export_all(model, x, np.eye(28) * 1e-6, tmp_path)
    check = done["urdf_check"]
    assert check["max_pos_m"] <= 1e-6 and check["max_rot_rad"] <= 1e-6
    table = yaml.safe_load((tmp_path / "dh.yaml").read_text())
    assert table["units"]["a"] == "mm" and len(table["links"]) == 7
    assert table["links"][0]["d"] == pytest.approx(x[1] * 1000)
    assert table["links"][0]["d_std"] == pytest.approx(1e-3 * 1000)
    assert json.loads((tmp_path / "dh.json").read_text()) == table
    ikin = (tmp_path / "ikin.ini").read_text().splitlines()
    assert ikin[0] == "numLinks 7" and ikin[2].startswith("link_0 (A ")
    alpha0 = float(ikin[2].split("(alpha ")[1].split(")")[0])
    assert alpha0 == pytest.approx(np.degrees(x[2]), abs=1e-6)


def test_report_and_export_commands(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert cli.main(["calibrate", "--method", "al", "--samples", "12", "--evals", "300", "--out", str(out)]) == 0
    rec = runfile.load(out)
    assert len(rec.samples) == 12 and rec.settings["method"] == "al"
    assert cli.main(["report", str(out)]) == 0
    text = capsys.readouterr().out
    assert "| refined |" in text and "Identifiability" in text and "Held-out check" in text
    assert (out / "report.png").stat().st_size > 10_000
    assert cli.main(["export", str(out)]) == 0
    assert "max position" in capsys.readouterr().out
    assert (out / "export" / "icub_calibrated.urdf").exists()
    assert cli.main(["report", str(tmp_path / "missing")]) == 2


def test_gate_with_reanchoring_keeps_outliers_out() -> None:
    """10 % gross outliers: without the gate the estimate is ruined; gate + re-anchoring stays near clean."""
    from bodyschema.calibration import run_calibration

    gate = EKFConfig(gate_probability=0.999)
    reps = range(4)
    planner = PlannerConfig(method="random")

    def final(cfg: RunConfig) -> np.ndarray:
        return np.array(
            [[r["pos_err_mm"], r["ori_err_deg"]] for r in (run_calibration(cfg, planner, k)[-1] for k in reps)]
        )

    off = EKFConfig(gate_probability=None)
    clean = final(RunConfig(samples=50, seed=7, ekf=off))
    ruined = final(RunConfig(samples=50, seed=7, outlier_fraction=0.1, ekf=off))
    robust = final(RunConfig(samples=50, seed=7, outlier_fraction=0.1, ekf=gate))
    assert np.median(ruined[:, 0]) > 3 * np.median(clean[:, 0])
    assert np.median(robust[:, 0]) <= 1.25 * np.median(clean[:, 0])
    assert np.median(robust[:, 1]) <= 1.25 * np.median(clean[:, 1])


def test_the_held_out_check_bounds_the_truth_error_and_sees_data_no_arm_explains() -> None:
    run = calibrate(RunConfig(samples=60, seed=4), PlannerConfig(method="random"), rep=0)
    samples = accepted_samples(run)
    assert run.estimator is not None
    h = held_out(run.estimator.ekf, run.start.x0, run.p0, samples, folds=5)
    truth = run.truth.arm
    pos, ori = metrics.pose_errors(truth, truth.x, run.estimator.refine().x_refined, run.truth.q_test)
    assert h.folds == 5 and len(h.pos_mm) == len(samples)
    assert h.pose_error_mm <= h.pose_error_upper_mm and pos <= h.pose_error_upper_mm and ori <= h.pose_error_upper_deg
    assert h.pose_error_lower_mm <= h.pose_error_mm and h.pose_error_lower_deg <= h.pose_error_deg
    assert 3.0 < float(np.mean(h.nis)) < 9.0  # the model and Table 4.3 are right: about 6
    # Half the samples of an arm whose hand moved 15 mm: no one arm explains them, the held-out figure says so.
    shifted = [
        Sample(s.q, Observation(s.obs.position + s.obs.rotation @ np.array([0.015, 0.0, 0.0]), s.obs.rotation,
                                s.obs.covariance, noise_sigmas=s.obs.noise_sigmas)) if i % 2 else s
        for i, s in enumerate(samples)
    ]  # fmt: skip
    bad = held_out(run.estimator.ekf, run.start.x0, run.p0, shifted, folds=5)
    assert bad.pose_error_mm > 3.0 and bad.pose_error_mm > 3 * h.pose_error_mm and float(np.mean(bad.nis)) > 12.0
    assert bad.resolved[0] and bad.pose_error_lower_mm > 1.0  # resolved: the interval excludes no error


@pytest.mark.parametrize("name", ["panda", "ur5", "so-arm", "icub-left"])
def test_any_presets_calibrated_urdf_is_its_calibrated_model(tmp_path: Path, name: str) -> None:
    model = robots.get_model(name)
    x = model.x + (np.random.default_rng(6).random(model.n_params) - 0.5) * robots.initial_error_widths(
        model.n_joints, kinds=model.kinds
    ) * 0.1  # fmt: skip
    done = export.export_all(model, x, np.eye(model.n_params) * 1e-6, tmp_path, name)
    assert done["urdf_check"]["max_pos_m"] <= 1e-9 and done["urdf_check"]["max_rot_rad"] <= 1e-9
    overlay = yaml.safe_load((tmp_path / "joint_origins.yaml").read_text())["joints"]
    assert set(model.joint_names) <= set(overlay) and all(len(j["xyz"]) == 3 for j in overlay.values())
    assert (tmp_path / f"{name}_calibrated.urdf").exists()
    # iKin's links are standard DH: a model with Hayati links (a beta where iKin reads a D) writes no ikin.ini.
    assert (tmp_path / "ikin.ini").exists() == (name in ("panda", "icub-left"))
    if name == "icub-left":  # iKin's HN ends at l_hand_dh_frame (a shift), not the description's turned frame
        hn = (tmp_path / "ikin.ini").read_text().split("HN (")[1].split(")")[0].split()
        np.testing.assert_allclose(np.array(hn, dtype=float).reshape(4, 4)[:3, :3], np.eye(3), atol=1e-9)
    if name == "ur5":
        labels = [n for n, _ in detector.parameter_groups(model.n_joints, model.kinds)]
        assert "beta 2" in labels and "d 2" not in labels and "d 1" in labels


def test_a_chain_that_starts_below_the_urdfs_root_exports_right(tmp_path: Path) -> None:
    from common.description import load_description

    desc = tmp_path / "upper.yaml"  # the panda from its first link on: the base is not the URDF's root
    desc.write_text(f"urdf: {load_description('panda')['urdf']}\nbase_link: panda_link1\ntip_link: panda_hand_tcp\n")
    model = robots.get_model(str(desc))
    assert model.n_joints == 6
    x = model.x + (np.random.default_rng(7).random(model.n_params) - 0.5) * 0.01
    done = export.export_all(model, x, None, tmp_path / "out", str(desc))
    assert done["urdf_check"]["max_pos_m"] <= 1e-9 and done["urdf_check"]["max_rot_rad"] <= 1e-9


def test_a_run_file_of_other_link_forms_is_refused_not_misread() -> None:
    from common import runfile

    run = calibrate(RunConfig(robot="ur5", samples=3, seed=2), PlannerConfig(method="random"), rep=0)
    rec = runfile.RunRecord({"robot": "ur5"}, run.start.x0, run.p0, run.start.q0, run.samples, run.accepted,
                            run.reasons, run.ekf.x, run.ekf.P)  # fmt: skip
    data = json.loads(json.dumps(runfile.to_json(rec)))
    assert data["link_kinds"] == [0, 1, 1, 0, 0, 0] and runfile.from_json(data).model.name == "ur5"
    del data["link_kinds"]  # a UR5 run written before its parallel axes took Hayati's form
    with pytest.raises(ValueError, match="link forms") as err:
        runfile.from_json(data)
    assert "\n" not in str(err.value)
