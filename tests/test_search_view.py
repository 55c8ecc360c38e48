"""The picture of a stage-2 search (``qgmg.search_view``) on hand-made rows."""

import numpy as np
import pytest

from qgmg.errors import QgmgError
from qgmg.search_view import candidate_diffs, removed, search_figure

PRIOR = [1, 1, 0, 1, 0, 0, 0, 0]  # K = 8, as the tiny preset's tree
A = [1, 0, 0, 1, 0, 0, 0, 0]  # the prior without segment 1: +1 mm
B = [0, 1, 0, 1, 0, 0, 0, 0]  # without segment 0: +10 mm


def episode(i, omega, seed_index, cost, reference=False):
    return {
        "query_id": "train-1-10",
        "episode": i,
        "omega": omega,
        "seed": 100 + seed_index,
        "seed_index": seed_index,
        "cost": cost,
        "planning_s": 0.1,
        "reference": reference,
    }


def rows():
    eps = [episode(i, PRIOR, i, 0.05 + 0.001 * i, True) for i in range(3)]
    eps += [episode(3 + i, A, i, 0.051 + 0.001 * i) for i in range(2)]  # +1 mm
    eps += [episode(5 + i, B, i, 0.06 + 0.001 * i) for i in range(3)]  # +10 mm
    label = {
        "query_id": "train-1-10",
        "omega_star": A,
        "history": [
            {"omega": PRIOR, "cost": 0.051, "accepted": True, "episodes": 3, "upper": None},
            {"omega": A, "cost": 0.052, "accepted": True, "episodes": 2, "upper": 0.002},
            {"omega": B, "cost": 0.061, "accepted": False, "episodes": 3, "upper": 0.01},
        ],
        "stop_reason": "decided",
        "n_mpc": len(eps),
    }
    return label, eps


def test_a_candidate_pairs_with_the_reference_on_its_own_seeds():
    _label, eps = rows()
    idx, d = candidate_diffs(eps, A)
    assert idx.tolist() == [0, 1] and np.allclose(d, 0.001)
    idx, d = candidate_diffs(eps, B)
    assert idx.tolist() == [0, 1, 2] and np.allclose(d, 0.01)
    assert candidate_diffs(eps, [0] * 8)[1].size == 0  # never planned
    assert removed(PRIOR, [0, 1, 0, 0, 0, 0, 0, 0]) == [0, 3]


def test_the_picture_is_written_and_bad_input_is_refused(tmp_path):
    label, eps = rows()
    out = search_figure(label, eps, 0.003, tmp_path / "search.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(QgmgError, match=r"\.png"):
        search_figure(label, eps, 0.003, tmp_path / "search.jpg")
    with pytest.raises(QgmgError, match="no stage-2 episodes"):
        search_figure(label, [], 0.003, tmp_path / "none.png")
    with pytest.raises(QgmgError, match="no reference"):
        search_figure(label, [e for e in eps if not e["reference"]], 0.003, tmp_path / "x.png")


def test_view_search_draws_a_stored_label_and_names_a_query_without_one(tmp_path, monkeypatch):
    from store_helpers import new_run, stage2_row, store_cli

    main = store_cli(monkeypatch)
    run = new_run(tmp_path)
    label, eps = rows()
    k = len(PRIOR)
    run.write_rows("stage2_episodes", label["query_id"], eps)
    row = stage2_row(k, **{key: label[key] for key in ("query_id", "omega_star", "history")})
    run.write_rows("stage2", label["query_id"], [row])
    out = tmp_path / "search.png"
    assert main(["view", run.uri, label["query_id"], "--search", str(out)]) == 0
    assert out.stat().st_size > 0
    assert main(["view", run.uri, "train-9-9", "--search", str(tmp_path / "n.png")]) == 2
    assert main(["view", run.uri, label["query_id"], "--search", str(tmp_path / "n.jpg")]) == 2
