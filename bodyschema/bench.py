"""``bodyschema bench``: the speed and memory figures of the performance targets, with their baselines.

Every figure is measured in the same run as its baseline, on this machine, after a warm-up. It is a
benchmark, not a test: nothing here asserts a timing. ``--full`` adds the protocol-sized figures.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bodyschema.calibration import RunConfig, calibrate
from common import run_start
from common.noise import GeometricNoise
from common.priors import initial_covariance
from common.robots import get_model
from common.runtime import write_text_atomic
from common.truth import draw_truth
from components.estimator.core import EKF, EKFConfig
from components.planner.core import ACost, Method, PlannerConfig, criterion_weights, plan
from components.planner.occlusion import OcclusionModel

ACTIVE: tuple[Method, ...] = ("al", "ucsal", "ccsal")


@dataclass
class Figure:
    name: str
    value: float
    unit: str
    target: str
    baseline: float | None = None
    note: str = ""

    @property
    def ratio(self) -> float | None:
        if self.baseline is None or not self.value:
            return None
        return self.baseline / self.value


def _median_ms(fn: Callable[[], Any], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def _states(n: int) -> list[tuple[Any, np.ndarray]]:
    """Filter states along a real calibration (after 1..40 samples), each with a previous pose."""
    run = calibrate(RunConfig(samples=40, seed=11), PlannerConfig(method="random"), rep=0)
    model = run.start.robot
    states = []
    replay = EKF(model, run.start.x0, run.p0, run.ekf.config)
    checkpoints = set(np.linspace(1, 40, n).astype(int))
    for k, sample in enumerate(run.samples, start=1):
        replay.step(sample.q, sample.obs)
        if k in checkpoints:
            states.append((replay.x.copy(), replay.P.copy() + replay.Q))
    rng = np.random.default_rng(3)
    return [(s, model.random_joints(rng)) for s in states for _ in range(max(1, n // len(states)))][:n]


def decision_figures(quick: bool) -> list[Figure]:
    model = run_start.draw_start("thesis", 0, 0).robot
    p0 = calibrate(RunConfig(samples=1), PlannerConfig(method="random"), 0).p0
    weights = criterion_weights(model, p0, "scaled")
    noise = GeometricNoise()
    states = _states(60)
    rng = np.random.default_rng(0)
    figures = []

    def cost_at(i: int, compiled: bool = True, success: Any = None) -> ACost:
        (x, p), _ = states[i]
        return ACost(model, x, p, weights, noise.pose_covariance, success=success, compiled=compiled)

    plan(model, cost_at(0), states[0][1], PlannerConfig(method="al"), rng)  # warm-up (loads compiled code)
    n_fast = 20 if quick else 60
    for method in ACTIVE:
        cfg = PlannerConfig(method=method, max_evals=2000)
        times = []
        for i in range(n_fast):
            c = cost_at(i % len(states))
            t0 = time.perf_counter()
            plan(model, c, states[i % len(states)][1], cfg, rng)
            times.append(time.perf_counter() - t0)
        fast = float(np.median(times) * 1e3)
        base_cfg = PlannerConfig(method=method, max_evals=2000, optimizer="nlopt")
        n_base = 3 if quick else 10
        base_times = []
        for i in range(n_base):
            c = cost_at(i, compiled=False)
            t0 = time.perf_counter()
            plan(model, c, states[i][1], base_cfg, rng)
            base_times.append(time.perf_counter() - t0)
        figures.append(
            Figure(
                f"planner decision, {method.upper()}, 28 params, 2000 evals",
                fast,
                "ms",
                "<= 40 (stretch <= 10)",
                float(np.median(base_times) * 1e3),
                "baseline: numpy cost point by point inside nlopt GN_DIRECT_L",
            )
        )
    # Quality: the batched DIRECT-L against nlopt's DIRECT-L on the same (compiled) cost and budget.
    rel = []
    for i in range(len(states)):
        c = cost_at(i)
        for method in ACTIVE:
            fast_d = plan(model, c, states[i][1], PlannerConfig(method=method), rng)
            ref_d = plan(model, c, states[i][1], PlannerConfig(method=method, optimizer="nlopt"), rng)
            rel.append((fast_d.objective - ref_d.objective) / max(abs(ref_d.objective), 1e-12))
    rel_arr = np.array(rel)
    figures.append(
        Figure(
            "decision quality: (cost - nlopt cost) / |nlopt cost|, median",
            float(np.median(rel_arr)),
            "",
            "<= 0",
            None,
            f"{len(rel)} decisions; no worse in {np.mean(rel_arr <= 1e-12) * 100:.0f} %, max {rel_arr.max():.2g}",
        )
    )
    # The occlusion model inside the cost, with 1000 past attempts.
    occ = OcclusionModel(length_scale=0.15)
    occ_rng = np.random.default_rng(5)
    for _ in range(1000):
        u = occ_rng.random(7)
        occ.add(u, bool(u[1] < 0.7))

    def success(q: np.ndarray) -> np.ndarray:
        return occ.success_probability(model.normalise(q))

    times = []
    for i in range(n_fast):
        c = cost_at(i % len(states), success=success)
        t0 = time.perf_counter()
        plan(model, c, states[i % len(states)][1], PlannerConfig(method="al"), rng)
        times.append(time.perf_counter() - t0)
    figures.append(
        Figure("planner decision, AL + occlusion model (1000 attempts)", float(np.median(times) * 1e3), "ms", "<= 40")
    )
    return figures


def ekf_figure() -> Figure:
    run = calibrate(RunConfig(samples=60, seed=4), PlannerConfig(method="random"), rep=0)
    ekf = EKF(run.start.robot, run.start.x0, run.p0, run.ekf.config)
    ekf.step(run.samples[0].q, run.samples[0].obs)  # warm-up
    times = []
    for s in run.samples[1:]:
        t0 = time.perf_counter()
        ekf.step(s.q, s.obs)
        times.append(time.perf_counter() - t0)
    return Figure(
        f"iterated EKF update (28 params, {run.ekf.config.iterations} re-linearisations)",
        float(np.median(times) * 1e3),
        "ms",
        "<= 0.5",
    )


def online_figures(n: int) -> list[Figure]:
    """The smoother's cost per sample along a long stationary run (random poses, Table 4.3 noise).

    The window and its marginalised anchor bound the work per sample; the median at sample 1000 (and at
    the end) against the median around sample 150 shows whether it grows.
    """
    from components.estimator.online import OnlineEstimator
    from components.simulator.core import GeometricSimulator

    start = run_start.draw_start("thesis", 17, 0)
    est = OnlineEstimator(start.robot, start.x0, initial_covariance(start.widths), EKFConfig())
    sim = GeometricSimulator(draw_truth("thesis", 17, 0).arm, GeometricNoise())
    rng = np.random.default_rng(5)
    times = []
    for k in range(1, n + 1):
        q = start.robot.random_joints(rng)
        obs = sim.observe(q, run_start.noise_rng(17, 0, k))
        t0 = time.perf_counter()
        est.step(q, obs)
        times.append(time.perf_counter() - t0)
    t = np.array(times) * 1e3
    early = float(np.median(t[100:200]))
    at_1000 = t[950:1050]
    figures = [
        Figure("smoother per sample around sample 150 (median)", early, "ms", "printed"),
        Figure(
            "smoother per sample around sample 1000 (median)",
            float(np.median(at_1000)),
            "ms",
            "<= 2",
            note=f"mean {at_1000.mean():.2f}, p99 {np.percentile(at_1000, 99):.2f} ms (a re-solve every 5 samples)",
        ),
    ]
    if n >= 2000:
        figures.append(
            Figure(
                f"smoother per sample around sample {n} (median)",
                float(np.median(t[-100:])),
                "ms",
                "no growth",
                note=f"mean {t[-100:].mean():.2f} ms",
            )
        )
    return figures


def loop_figures(samples: int, work: Path) -> list[Figure]:
    """The loop over Zenoh (four processes) against the same cores in one process, and process memory."""
    from bodyschema.compose import GEOMETRIC, load_compose, services_from_compose
    from bodyschema.up import Stack
    from bodyschema.watcher import RunWatcher

    compose = Path(__file__).resolve().parent.parent / "compose.yaml"
    # In-process: plan (Random, to time the distribution rather than the planner) + observe + update.
    cfg = RunConfig(samples=samples, seed=9)
    run = calibrate(cfg, PlannerConfig(method="random"), rep=0)
    inproc = float(np.median([r["iteration_ms"] for r in run.rows[1:]]))  # plan + observe + update
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    env = {
        "BODYSCHEMA_RUN_ID": f"bench-{int(time.time())}",
        "BODYSCHEMA_SAMPLES": str(samples),
        "BODYSCHEMA_SEED": "9",
        "BODYSCHEMA_LOG_LEVEL": "WARNING",
        **GEOMETRIC,
    }
    from common import access

    creds = work / "secrets"
    access.make_credentials(creds)  # as `bodyschema up` runs: authenticated, with the ACL
    services = services_from_compose(load_compose(compose), endpoint, work, env, method="random", credentials=creds)
    stack = Stack(services, work / "logs")
    stack.start_router(endpoint, creds)
    watcher = RunWatcher(endpoint, "bodyschema/icub", creds)
    peaks: dict[str, float] = {}
    try:
        stack.start_all()
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and stack.supervise().get("planner") is None:
            for s in services:
                if s.process is not None and s.process.poll() is None:
                    peaks[s.name] = max(peaks.get(s.name, 0.0), _peak_rss_mb(s.process.pid))
            time.sleep(0.2)
        for s in services:
            if s.process is not None and s.process.poll() is None:
                peaks[s.name] = max(peaks.get(s.name, 0.0), _peak_rss_mb(s.process.pid))
        over_zenoh = watcher.iteration_ms()
    finally:
        watcher.close()
        stack.stop_all()
    figures = [
        Figure(
            "loop overhead over Zenoh (four processes) per iteration",
            over_zenoh - inproc,
            "ms",
            "<= 3",
            None,
            f"Zenoh loop {over_zenoh:.2f} ms/iteration vs the same cores in one process {inproc:.2f} ms (Random)",
        )
    ]
    for name, mb in sorted(peaks.items()):
        figures.append(Figure(f"peak memory, {name} process", mb, "MiB", "printed"))
    return figures


def _peak_rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def protocol_figure() -> Figure:
    from bodyschema.experiment import make_variants, run_experiment

    variants = make_variants(["random", "al", "ucsal", "ccsal"], PlannerConfig())
    t0 = time.perf_counter()
    run_experiment(RunConfig(samples=50), variants, 50, progress=False)
    wall = time.perf_counter() - t0
    return Figure("full geometric protocol: R, AL, UCSAL, CCSAL x 50 reps x 50 samples", wall / 60, "min", "<= 10")


def _render_timing(renderer: str, frames: int) -> tuple[float, float, float, float]:
    """Median render + detect and render alone per frame (ms), the warm-up (s) and the detection rate, on
    the same ``frames`` random configurations whatever the renderer."""
    from components.simulator.graphical import GraphicalConfig, GraphicalSimulator
    from components.vision.core import MarkerDetector

    t0 = time.perf_counter()
    sim = GraphicalSimulator(GraphicalConfig(shader=renderer))
    truth = get_model("urdf")
    rng = np.random.default_rng(7)
    q = truth.random_joints(rng)
    sim.capture(q, truth.fk(q[None], truth.x)[0, :3, 3])
    warm = time.perf_counter() - t0
    detector = MarkerDetector(sim.layout.length)
    render, total, found = [], [], 0
    for _ in range(frames):
        q = truth.random_joints(rng)
        t1 = time.perf_counter()
        frame = sim.capture(q, truth.fk(q[None], truth.x)[0, :3, 3])
        t2 = time.perf_counter()
        found += bool(detector.detect(frame.pixels, frame.intrinsics))
        t3 = time.perf_counter()
        render.append((t2 - t1) * 1e3)
        total.append((t3 - t1) * 1e3)
    return float(np.median(total)), float(np.median(render)), warm, found / frames


def render_figures(frames: int) -> list[Figure]:
    """Render + detect per sample in the graphical setting, after the renderer's one-time warm-up: SAPIEN's
    deferred pipeline (``--renderer sapien``) and the lit one (the default; components.simulator.scene), on the
    same frames in this run."""
    import importlib.util

    if importlib.util.find_spec("sapien") is None:
        note = "SAPIEN not installed (scripts/setup-graphical.sh)"
        return [Figure("graphical: render + detect per sample", float("nan"), "ms", "<= 100", None, note)]
    out = []
    base_total, base_render, warm, base_found = _render_timing("sapien", frames)
    note = f"640x480, CPU (lavapipe), {frames} frames; render alone {base_render:.1f} ms; found {base_found:.0%}"
    out.append(
        Figure("graphical, --renderer sapien: render + detect per sample", base_total, "ms", "<= 100", None, note)
    )
    out.append(
        Figure("graphical: renderer warm-up, once per process", warm, "s", "paid once", None, "first frame included")
    )
    total, render, _, found = _render_timing("lit", frames)
    note = f"the same frames; render alone {render:.1f} ms; found {found:.0%}"
    out.append(
        Figure(
            "graphical, --renderer lit (default): render + detect per sample",
            total,
            "ms",
            ">= 2x (issue 16)",
            base_total,
            note,
        )
    )
    return out


def run_bench(full: bool, out: Path) -> list[Figure]:
    figures = decision_figures(quick=not full)
    figures.append(ekf_figure())
    figures += online_figures(2000 if full else 1100)
    figures += loop_figures(50, out.parent / "bench-up")  # 50 samples: a steadier median than 20
    if full:
        figures.append(protocol_figure())
    from bodyschema.bench_planning import graphical_decision_figures

    figures += graphical_decision_figures(10 if not full else 40)
    figures += render_figures(40 if not full else 200)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(
        out,
        json.dumps(
            [
                {
                    "figure": f.name,
                    "value": f.value,
                    "unit": f.unit,
                    "target": f.target,
                    "baseline": f.baseline,
                    "ratio": f.ratio,
                    "note": f.note,
                }
                for f in figures
            ],
            indent=2,
        )
        + "\n",
    )
    return figures


def format_table(figures: list[Figure]) -> str:
    lines = ["| figure | value | target | baseline | ratio | note |", "|---|---|---|---|---|---|"]
    for f in figures:
        value = "n/a" if np.isnan(f.value) else f"{f.value:.3g} {f.unit}".strip()
        base = "" if f.baseline is None else f"{f.baseline:.3g} {f.unit}"
        ratio = "" if f.ratio is None else f"{f.ratio:.1f}x"
        lines.append(f"| {f.name} | {value} | {f.target} | {base} | {ratio} | {f.note} |")
    return "\n".join(lines)
