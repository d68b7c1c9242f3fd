"""The final transition against an oracle independent of dtdata's stepping: demos cut by their last step
(tests/oracles.py), on generated Lift; Can's run in tests/test_can.py."""

from __future__ import annotations

import pytest

from tests.oracles import check_final_steps_against_cut_oracle, half

LIFTED = 1.0  # Lift's shaped reward reaches 1 only once the cube is grasped: below it, it is the reach term


@pytest.mark.parametrize("source", ["ph", "mg"])
def test_final_step_equals_recorded_next_state(generated, tmp_path, source):
    errors = check_final_steps_against_cut_oracle(generated[source], tmp_path)
    assert len(errors) == {"ph": 4, "mg": 6}[source]


@pytest.mark.parametrize("source", ["ph", "mh"])
def test_final_step_mid_reach_equals_recorded_next_state(generated, tmp_path, source):
    """Demos cut half-way end while the gripper is still reaching: the final dense reward is unsaturated and
    moves with the arm's pose, so a final step stepped from a stale or wrong arm state cannot pass."""
    oracle: dict = {}
    errors = check_final_steps_against_cut_oracle(generated[source], tmp_path, keep=half, oracle_out=oracle)
    assert len(errors) == {"ph": 4, "mh": 6}[source]
    dense = [d for d, _ in oracle.values()]
    assert all(0.0 < d < LIFTED for d in dense), dense  # mid-reach: none saturated
    assert len(set(dense)) == len(dense)
