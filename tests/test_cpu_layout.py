"""Where training's work goes on a CPU host (``jaxclip.train.cpu_layout``): the thresholds by
hand, and each choice on stand-in devices that carry only what the choice reads."""

from types import SimpleNamespace

import jax
import pytest

from jaxclip.train.cpu_layout import (
    CPU_ROW_GROUPS,
    IN_TURN_FLOPS,
    MAX_SIDE_BY_SIDE,
    in_turn_for,
    row_groups_for,
    row_slices,
    side_by_side_for,
)

CPU, GPU = SimpleNamespace(platform="cpu"), SimpleNamespace(platform="gpu")


def test_the_thresholds_by_hand():
    assert (CPU_ROW_GROUPS, MAX_SIDE_BY_SIDE, IN_TURN_FLOPS) == (2, 8, 20 * 10**9)


def test_a_prior_step_splits_its_rows_only_on_a_single_cpu_device():
    on_cpu = jax.default_backend() == "cpu"
    assert row_groups_for(None) == (2 if on_cpu else 1)
    assert row_groups_for(SimpleNamespace(mesh=SimpleNamespace(size=1))) == row_groups_for(None)
    assert row_groups_for(SimpleNamespace(mesh=SimpleNamespace(size=2))) == 1
    assert row_groups_for(SimpleNamespace()) == row_groups_for(None)  # A sharding without mesh.


@pytest.mark.parametrize(
    "rows, groups, slices",
    [
        (8, 2, [(0, 4), (4, 8)]),
        (9, 4, [(0, 2), (2, 4), (4, 6), (6, 9)]),
        (9, 1, [(0, 9)]),
        (2, 3, [(0, 1), (1, 2)]),  # More groups than rows: no empty slice.
        (1, 2, [(0, 1)]),
    ],
)
def test_row_slices_cover_the_batch_evenly(rows, groups, slices):
    assert row_slices(rows, groups) == slices


def test_a_group_side_by_side_only_on_cpus_and_up_to_its_limit_a_device():
    assert side_by_side_for([CPU], 8) and not side_by_side_for([CPU], 9)
    assert side_by_side_for([CPU, CPU], 16) and not side_by_side_for([CPU, CPU], 17)
    assert side_by_side_for([CPU, CPU], 1)
    assert not side_by_side_for([GPU], 1) and not side_by_side_for([CPU, GPU], 2)


def test_a_group_trains_in_turn_only_on_a_cpu_and_only_past_the_work_that_fills_it():
    assert in_turn_for([CPU], 20 * 10**9) and in_turn_for([CPU, CPU], 10**12)
    assert not in_turn_for([CPU], 20 * 10**9 - 1)
    assert not in_turn_for([CPU], None)  # A caller that gives no work keeps the group at once.
    assert not in_turn_for([GPU], 10**12) and not in_turn_for([CPU, GPU], 10**12)
