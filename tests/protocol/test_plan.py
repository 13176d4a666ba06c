"""The experiment plan's validation and its expansion into runs."""

from __future__ import annotations

import pytest

from protocol.plan import DensitySweep, ExperimentPlan

CENTRE = (400.0, 0.0, 300.0)


@pytest.mark.parametrize("velocities", [[10.0, 20.0, 10.0], [10.0, 10.0000001], [80.0, 80.00004]])
def test_velocities_that_give_the_same_run_id_are_refused(velocities: list[float]) -> None:
    """Run ids write velocities with 6 significant digits: two that read the same would record
    into one folder, the second crashing after the robot moved."""
    with pytest.raises(ValueError, match="velocities must not repeat"):
        ExperimentPlan(velocities_mm_s=velocities)
    ExperimentPlan(velocities_mm_s=[10.0, 10.001, 80.0, 80.0001])  # distinct in the run ids


def test_repeated_sweep_grid_sizes_are_refused() -> None:
    with pytest.raises(ValueError, match=r"grid sizes must not repeat.*\[3\]"):
        DensitySweep(grid_sizes=[1, 3, 3, 6])
    with pytest.raises(ValueError, match="grid sizes must not repeat"):
        ExperimentPlan.model_validate({"density_sweep": {"grid_sizes": [2, 2]}})


def test_runs_refuses_a_plan_that_gives_a_run_id_twice() -> None:
    """Where validation was bypassed, the expansion still does not hand out a run id twice."""
    plan = ExperimentPlan.model_construct(
        velocities_mm_s=[10.0, 10.0000001], stage_axes="robot", density_sweep=DensitySweep()
    )
    with pytest.raises(ValueError, match="run ids more than once: print3d-xy-v10-r0"):
        plan.runs(CENTRE)
    sweep = DensitySweep.model_construct(
        grid_sizes=[4, 4],
        enabled=True,
        velocity_mm_s=50.0,
        stage="xyz",
        phantom="tissue",
        repetitions=1,
    )
    plan = ExperimentPlan.model_construct(stage_axes="robot", density_sweep=sweep)
    with pytest.raises(ValueError, match="tissue-xyz-v50-n4-r0"):
        plan.runs(CENTRE)
