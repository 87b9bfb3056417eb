"""``dataset-from-run`` and ``calibrate --dataset``: calibration data on disk, written from a rendered run and
solved offline (the format: :mod:`bodyschema.dataset`)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from bodyschema.commands.common import CliError
from common.runtime import write_text_atomic


def cmd_dataset_from_run(args: argparse.Namespace) -> int:
    """A graphical calibration whose every rendered view is written as a dataset (its own run beside)."""
    import numpy as np

    from bodyschema.calibration import calibrate, repetition_wear
    from bodyschema.commands.calibrate import _configs, write_run
    from bodyschema.dataset import Camera, DatasetWriter
    from common.description import described_layout

    run, planner = _configs(args, args.method)
    if run.setting != "graphical":
        raise CliError("dataset-from-run writes rendered images: add --setting graphical")
    if args.out.exists() and any(args.out.iterdir()):
        raise CliError(f"{args.out} is not empty: a dataset goes into a new folder")
    writer: DatasetWriter | None = None
    t0 = time.perf_counter()

    def sink(k: int, q: Any, frame: Any, predicted: Any) -> None:
        nonlocal writer
        view0 = frame.views[0]
        if writer is None:
            fx, fy, cx, cy = view0.intrinsics
            h, w = view0.pixels.shape[:2]
            camera = Camera(w, h, np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), np.zeros(5))
            writer = DatasetWriter(args.out, run.robot, camera, described_layout(run.robot), len(q))
        for view in frame.views:
            writer.add(k, time.perf_counter() - t0, q, view.eye, view.pixels, view.t_root_cam)

    result = calibrate(run, planner, 0, frame_sink=sink)
    wall = time.perf_counter() - t0
    if writer is None:
        raise CliError("the run rendered no frame")
    wear = repetition_wear(run, 0)
    truth = {
        "note": "the simulator's truth, for the metrics only: calibrate --dataset never reads this file",
        "robot": run.robot,
        "setting": "graphical",
        "wear": None if wear is None else wear.describe(),
        "change": None if run.change is None else run.change.describe(),
        "seed": run.seed,
        "rep": 0,
    }
    writer.close(truth)
    write_run(args.out / "run", run, planner, result, wall)
    last = result.rows[-1]
    print(f"bodyschema dataset-from-run: {run.samples} samples of a {planner.method} run -> {args.out}")
    print(f"  the run itself: position error {last['pos_err_mm']:.2f} mm, orientation {last['ori_err_deg']:.2f} deg")
    print(f"  its run file: {args.out / 'run' / 'run.json'}; the truth (metrics only): {args.out / 'truth.json'}")
    return 0


def cmd_calibrate_dataset(args: argparse.Namespace) -> int:
    """``calibrate --dataset DIR``: the vision, the online estimator and the batch MAP on recorded images."""
    from bodyschema.dataset import DatasetError, read_dataset
    from bodyschema.dataset_run import calibrate_dataset
    from bodyschema.report import analyse
    from common import robots, runfile
    from common.noise import MarkerNoise
    from components.estimator.core import EKFConfig

    try:
        ds = read_dataset(args.dataset)
        model = robots.get_model(ds.robot)
        if ds.views[0].q.size != model.n_joints:
            raise DatasetError(f"{args.dataset}: {ds.views[0].q.size} joints per row, {ds.robot} has {model.n_joints}")
    except (DatasetError, KeyError, ValueError) as exc:
        raise CliError(str(exc).strip("'\"")) from None
    ekf = EKFConfig(estimator=args.estimator)
    res = calibrate_dataset(
        ds, ekf, args.dataset_prior, MarkerNoise.named(args.vision_noise), camera=not args.no_camera_estimate
    )
    rec = res.record
    out = args.out or (args.dataset / "calibration")
    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "run.json", json.dumps(runfile.to_json(rec)) + "\n")
    a = analyse(rec)
    accepted = sum(rec.accepted)
    print(f"bodyschema calibrate --dataset {args.dataset}: robot {ds.robot}, {len(rec.samples)} samples")
    refused = len(rec.samples) - accepted - res.misses
    print(f"  {accepted} accepted, {res.misses} without a usable marker, {refused} refused")
    if a.held_out is not None:
        h = a.held_out
        print(
            f"  held-out check: model error at unseen poses {h.pose_error_mm:.2f} mm / {h.pose_error_deg:.2f} deg "
            f"(95 % interval {h.pose_error_lower_mm:.2f}-{h.pose_error_upper_mm:.2f} / "
            f"{h.pose_error_lower_deg:.2f}-{h.pose_error_upper_deg:.2f})"
        )
    print(f"  run written to {out / 'run.json'} (report and export read it), wall {res.wall_s:.1f} s")
    return 0


def register(sub: Any) -> None:
    from bodyschema.commands.calibrate import _add_run_options
    from bodyschema.commands.common import METHOD_CHOICES

    ds = sub.add_parser("dataset-from-run", help="a rendered calibration written as a dataset folder (images + CSV)")
    ds.add_argument("--method", choices=METHOD_CHOICES, default="random")
    ds.add_argument("--out", type=Path, required=True, help="the dataset folder (new or empty)")
    _add_run_options(ds)
    ds.set_defaults(handler=cmd_dataset_from_run)


def add_dataset_options(cal: argparse.ArgumentParser) -> None:
    """``calibrate``'s options for a recorded dataset."""
    cal.add_argument("--dataset", type=Path, default=None, help="calibrate from a recorded dataset folder")
    cal.add_argument(
        "--dataset-prior",
        choices=("nominal", "wide"),
        default="nominal",
        help="--dataset: the prior around the nominal model (factory tolerances, or the thesis's 46 mm / 54 deg)",
    )
