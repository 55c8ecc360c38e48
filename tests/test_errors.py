"""One error boundary for `qgmg` and `jobs/*.py`: a user-caused error is one line and exit status
2, a bug keeps its traceback, `--debug` shows every traceback."""

import errno
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from qgmg.config import ConfigError
from qgmg.errors import INTERRUPTED, USER_ERROR, QgmgError, run_guarded, user_message
from qgmg.orchestrate import Progress

ROOT = Path(__file__).resolve().parents[1]


def _guarded(fn, debug=False):
    stream = io.StringIO()
    return run_guarded(fn, "stage2", debug, stream=stream), stream.getvalue()


def _raise(exc):
    def fn():
        raise exc

    return fn


def test_a_user_error_is_one_line_and_status_2():
    rc, err = _guarded(_raise(ConfigError("sim.dt=nan is not a number")))
    assert (rc, err) == (USER_ERROR, "stage2: error: sim.dt=nan is not a number\n")


def test_a_bug_keeps_its_traceback_even_as_a_value_error():
    with pytest.raises(ValueError, match="operands could not be broadcast"):
        _guarded(_raise(ValueError("operands could not be broadcast together")))
    with pytest.raises(KeyError):
        _guarded(_raise(KeyError("omega")))
    assert user_message(OSError(errno.ECONNRESET, "Connection reset by peer")) is None


def test_debug_raises_user_errors_with_their_traceback():
    with pytest.raises(ConfigError):
        _guarded(_raise(ConfigError("bad")), debug=True)
    with pytest.raises(KeyboardInterrupt):
        _guarded(_raise(KeyboardInterrupt()), debug=True)


def test_a_full_disk_under_the_progress_file_is_one_line():
    """The driver's progress.json write on a full disk: a real ENOSPC from /dev/full."""
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full here")

    def sink(snap):
        with open("/dev/full", "w") as f:
            f.write(json.dumps(snap))

    def stage():
        Progress(3, "stage2", sink=sink, every_s=0.0, tty=False, stream=io.StringIO()).update(True)

    rc, err = _guarded(stage)
    assert rc == USER_ERROR
    assert err.startswith("stage2: error: disk full") and "No space left on device" in err
    assert len(err.splitlines()) == 1


def test_a_missing_file_and_a_folder_for_a_file_are_one_line(tmp_path):
    missing = tmp_path / "models" / "dynamics.pt"
    rc, err = _guarded(lambda: open(missing, "rb"))
    assert (rc, err) == (USER_ERROR, f"stage2: error: {missing}: No such file or directory\n")
    rc, err = _guarded(lambda: open(tmp_path, "rb"))
    assert rc == USER_ERROR and "Is a directory" in err
    rc, err = _guarded(_raise(FileNotFoundError("runs/x: no run.json; not a qgmg run")))
    assert err == "stage2: error: runs/x: no run.json; not a qgmg run\n"


def test_ctrl_c_is_one_line_and_status_130():
    rc, err = _guarded(_raise(KeyboardInterrupt()))
    assert rc == INTERRUPTED == 130 and "interrupted" in err and len(err.splitlines()) == 1


def test_every_qgmg_error_counts_as_the_users():
    from qgmg.store.errors import StoreError

    for exc in (QgmgError("x"), ConfigError("x"), StoreError("x")):
        assert user_message(exc) == "x"


# --------------------------------------------------------------------------------------------
# The entry points themselves
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "overrides, words",
    [
        (["seed.x=1"], ["unknown config key 'seed.x'", "seed is a single value"]),
        (["sim.dt=nan"], ["sim.dt=nan is not a number"]),
    ],
)
def test_qgmg_prints_one_line_for_a_bad_config(tmp_path, capsys, overrides, words):
    from qgmg.cli import main

    argv = ["run", "--preset", "tiny", "--out", str(tmp_path / "run")]
    for o in overrides:
        argv += ["--set", o]
    assert main(argv) == USER_ERROR
    err = capsys.readouterr().err
    assert err.startswith("qgmg run: error: ") and len(err.splitlines()) == 1
    for w in words:
        assert w in err
    assert not (tmp_path / "run").exists()  # refused before anything started


def test_qgmg_debug_shows_the_traceback(tmp_path):
    from qgmg.cli import main

    with pytest.raises(ConfigError, match="seed.x"):
        main(["--debug", "run", "--preset", "tiny", "--set", "seed.x=1", "--out", str(tmp_path)])


def test_qgmg_config_given_a_folder_is_one_line(tmp_path, capsys):
    from qgmg.cli import main

    assert main(["run", "--config", str(tmp_path), "--out", str(tmp_path / "run")]) == USER_ERROR
    err = capsys.readouterr().err
    assert err == f"qgmg run: error: {tmp_path}: is a folder; expected a config JSON file\n"


def _job(script: str, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "RAY_JOB_ID")}
    return subprocess.run(
        [sys.executable, str(ROOT / "jobs" / script), *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_a_job_prints_one_line_for_a_user_error_and_a_traceback_with_debug(tmp_path):
    args = ["--preset", "tiny", "--set", "plan.horizon=2", "--out", str(tmp_path / "run")]
    proc = _job("stage1.py", *args)
    assert proc.returncode == USER_ERROR, proc.stderr[-3000:]
    assert proc.stderr == "stage1: error: plan.replan_every=4 must be <= plan.horizon=2: " + (
        "MPC executes that many steps of each plan\n"
    )
    proc = _job("stage1.py", *args, "--debug")
    assert proc.returncode == 1 and "Traceback (most recent call last)" in proc.stderr
    assert "qgmg.config.ConfigError: plan.replan_every=4" in proc.stderr


def test_a_broken_pipe_that_is_not_stdout_keeps_its_traceback():
    # A socket's peer that went away is no reader done reading: only a closed stdout is quiet.
    with pytest.raises(BrokenPipeError):
        _guarded(_raise(BrokenPipeError(errno.EPIPE, "Broken pipe")))
