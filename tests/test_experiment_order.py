"""The order an experiment hands its runs to the workers: the searched ones first, each group as given."""

from __future__ import annotations

from bodyschema import executors
from bodyschema.calibration import RunConfig
from bodyschema.experiment import make_variants
from components.planner.core import PlannerConfig


def test_longest_first_puts_the_searched_runs_first_and_keeps_every_task() -> None:
    config = RunConfig()
    variants = make_variants(["random", "al", "ucsal"], PlannerConfig("al"), noise_ablation=True)
    tasks = [(config, v, rep, False) for rep in range(3) for v in variants]
    ordered = executors.longest_first(tasks)
    assert sorted(map(id, ordered)) == sorted(map(id, tasks))  # the same tasks, each once
    searched = [t[1].method != "random" and t[1].noise_use == "full" for t in ordered]
    assert searched == sorted(searched, reverse=True) and 0 < sum(searched) < len(ordered)
    labels = {t[1].label for t, s in zip(ordered, searched, strict=True) if not s}
    assert labels == {"random", "al naive-ekf", "al naive-al"}
    # within a group, the given order (repetition, then variant)
    first = [(t[2], variants.index(t[1])) for t, s in zip(ordered, searched, strict=True) if s]
    assert first == sorted(first)
