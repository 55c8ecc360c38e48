"""The test-only fault hooks: inert without their switches, and each fault does what it says."""

from __future__ import annotations

import subprocess
import sys
import threading

import pytest

from qgmg import faults


def test_no_switch_no_fault(monkeypatch, tmp_path):
    monkeypatch.delenv(faults.FAULT_ENV, raising=False)
    for kind in ("die", "raise", "hold"):
        (tmp_path / f"{kind}-a").write_text("1")
    before = sorted(p.name for p in tmp_path.iterdir())
    # Markers without the switch do nothing: no exit, no raise, no hold, no marker touched.
    assert faults.item_fault("a") is None
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    monkeypatch.setenv(faults.FAULT_ENV, str(tmp_path))
    # The switch without a marker for this item does nothing either.
    assert faults.item_fault("b") is None
    assert sorted(p.name for p in tmp_path.iterdir()) == before
    # ... while the same markers are live under the switch (so the no-ops above were the
    # missing switch's doing): the raise marker fails item "a" (its die marker, checked first,
    # removed so that this process survives to see it).
    (tmp_path / "die-a").unlink()
    with pytest.raises(RuntimeError, match="injected failure for a"):
        faults.item_fault("a")
    monkeypatch.delenv(faults.CRASH_ENV, raising=False)
    assert faults.crash_point("before_rename") is None  # no crash switch: the process goes on


def test_raise_marker_fails_every_attempt(monkeypatch, tmp_path):
    monkeypatch.setenv(faults.FAULT_ENV, str(tmp_path))
    (tmp_path / "raise-q1").write_text("1")
    for _ in range(2):
        with pytest.raises(RuntimeError, match="injected failure for q1"):
            faults.item_fault("q1")


def _run(code: str, env: dict) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)


def test_die_marker_kills_the_first_attempt_only(tmp_path):
    import os

    (tmp_path / "die-q2").write_text("1")
    env = {**os.environ, faults.FAULT_ENV: str(tmp_path)}
    code = "from qgmg import faults; faults.item_fault('q2'); print('alive')"
    first, second = _run(code, env), _run(code, env)
    assert first.returncode == faults.DIE_EXIT and "alive" not in first.stdout
    assert second.returncode == 0 and "alive" in second.stdout
    assert not (tmp_path / "die-q2").exists()


def test_hold_marker_holds_until_released(monkeypatch, tmp_path):
    monkeypatch.setenv(faults.FAULT_ENV, str(tmp_path))
    hold = tmp_path / "hold-q3"
    hold.write_text("1")
    worker = threading.Thread(target=faults.item_fault, args=("q3",))
    worker.start()
    worker.join(timeout=1.0)
    assert worker.is_alive()  # still held
    assert (tmp_path / "holding-q3").exists()  # and it says so, for a test to act on
    hold.unlink()
    worker.join(timeout=10.0)
    assert not worker.is_alive()


def test_crash_point_exits_only_at_its_point(tmp_path):
    import os

    env = {**os.environ, faults.CRASH_ENV: "before_manifest"}
    code = "from qgmg import faults; faults.crash_point('{}'); print('past')"
    passed = _run(code.format("before_rename"), env)
    crashed = _run(code.format("before_manifest"), env)
    assert passed.returncode == 0 and "past" in passed.stdout
    assert crashed.returncode == faults.CRASH_EXIT and "past" not in crashed.stdout
