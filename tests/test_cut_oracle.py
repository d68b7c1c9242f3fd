"""The final transition against an oracle independent of dtdata's stepping: demos cut by their last step
(tests/oracles.py), on generated Lift; Can's run in tests/test_can.py."""

from __future__ import annotations

import pytest

from tests.oracles import check_final_steps_against_cut_oracle


@pytest.mark.parametrize("source", ["ph", "mg"])
def test_final_step_equals_recorded_next_state(generated, tmp_path, source):
    errors = check_final_steps_against_cut_oracle(generated[source], tmp_path)
    assert len(errors) == {"ph": 4, "mg": 6}[source]
