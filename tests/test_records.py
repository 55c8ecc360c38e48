"""Domain objects -> store rows: the queries table's derived columns."""

import numpy as np
import pytest

from qgmg import records
from qgmg.queries import Query
from qgmg.sim.state import State


def _state(pos: np.ndarray, h: int = 5) -> State:
    p = len(pos)
    return State(
        pos=pos[None],
        vel=np.zeros((1, p, 3)),
        ee_pos=np.zeros((1, 3)),
        ee_hist=np.zeros((1, h, 3)),
        vel_hist=np.zeros((1, p, h, 3)),
    )


def test_moved_fraction_counts_the_particles_displaced_more_than_plan_delta():
    """data_schema/README.md: the fraction of particles displaced more than plan.delta."""
    disp = np.array([0.0, 0.002, 0.009, 0.0099, 0.0101, 0.011, 0.05, 0.3, 0.0, 0.0])
    s1 = np.random.default_rng(0).uniform(0.0, 1.0, (len(disp), 3))
    direction = np.array([0.6, 0.0, 0.8])  # a unit vector: |sG - s1| = disp exactly
    sg = s1 + disp[:, None] * direction
    query = Query(
        query_id="0-4",
        trajectory_id=0,
        t_window=4,
        s1=_state(s1),
        sg=_state(sg),
        actions=np.zeros((4, 3), np.float32),
        query_class=(1,),
        label="1",
        target=3,
        seed=0,
    )
    rows, _ = records.query_shard([query], "q00000", 0, 0.01, query.s1)
    assert rows[0]["split"] == "train"
    assert rows[0]["moved_fraction"] == pytest.approx(4 / 10)  # 0.0101, 0.011, 0.05, 0.3
    assert rows[0]["max_displacement"] == pytest.approx(0.3, rel=1e-5)
    rows, _ = records.query_shard([query], "q00000", 0, 0.0, query.s1)
    assert rows[0]["moved_fraction"] == pytest.approx(7 / 10)  # every particle that moved
