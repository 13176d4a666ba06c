"""The experiment plan's validation and its expansion into runs."""

from __future__ import annotations

import pytest

import protocol.plan as plan_module
from protocol.plan import DensitySweep, ExperimentPlan
from protocol.trajectory import TrajectorySpec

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


def _large_plan(**change: object) -> ExperimentPlan:
    return ExperimentPlan.model_validate(
        {
            "velocities_mm_s": [10.0, 10.01, 10.05, 10.1, 20.0, 50.0, 79.99, 80.0],
            "repetitions": 20,
            "stage_axes": "robot",
            "seed": 3,
            "density_sweep": {"repetitions": 20, "grid_sizes": [1, 3, 10]},
            **change,
        }
    )


def test_every_cell_of_a_plan_has_its_own_seed_and_the_seeds_are_reproducible() -> None:
    """The old seeds collided: repetition 10 at 10 mm/s had repetition 0 at 10.1 mm/s's, and
    velocities 0.05 mm/s apart shared theirs."""
    runs = _large_plan().runs(CENTRE)
    cells: dict[int, set[tuple[str, float, int, str]]] = {}
    for r in runs:
        t = r.trajectory
        cells.setdefault(t.seed, set()).add((t.stage, t.speed_mm_s, r.repetition, r.group))
    assert all(len(cell) == 1 for cell in cells.values())
    assert len(cells) == 3 * 8 * 20 + 20  # the phantoms and a sweep's grid sizes share theirs
    assert all(0 <= seed < 2**53 for seed in cells)  # exact in JSON's numbers

    again = _large_plan(velocities_mm_s=[80.0, 10.0, 50.0]).runs(CENTRE)
    seeds = {r.run_id: r.trajectory.seed for r in runs}
    assert all(seeds[r.run_id] == r.trajectory.seed for r in again)  # nor on the other cells
    other = _large_plan(seed=4).runs(CENTRE)
    assert not {r.trajectory.seed for r in other} & set(cells)


def test_a_negative_seed_is_refused_naming_the_field() -> None:
    with pytest.raises(ValueError, match=r"seed\n.*greater than or equal to 0"):
        ExperimentPlan(seed=-1)
    with pytest.raises(ValueError, match=r"seed\n.*greater than or equal to 0"):
        TrajectorySpec(seed=-1)


def test_runs_refuses_seeds_shared_by_two_cells(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(plan_module, "run_seed", lambda *cell: 5)
    with pytest.raises(ValueError, match=r"seeds \[5\] fall to more than one cell"):
        ExperimentPlan(stage_axes="robot").runs(CENTRE)
