"""Parallel runs: workers capped at the tasks and the cores; --scheduler refused up front
unless it is a remote scheduler's address; a scheduler that goes away mid-run exits 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest
from hypothesis import given
from hypothesis import strategies as st

from estimators import cli
from estimators.experiments import parallel
from estimators.experiments.parallel import available_cores, effective_workers, run_tasks


def test_available_cores_are_this_processes():
    expected = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    assert available_cores() == expected >= 1


@pytest.mark.parametrize(("n_jobs", "tasks", "cores", "workers"), [
    (1000, 5, 2, 2), (None, 3, 16, 3), (None, 100, 2, 2), (1, 10, 2, 1), (4, 0, 8, 1), (3, 10, 8, 3),
])
def test_effective_workers(n_jobs, tasks, cores, workers):
    assert effective_workers(n_jobs, tasks, cores) == workers


@given(n_jobs=st.one_of(st.none(), st.integers(1, 10**6)), tasks=st.integers(0, 10**6), cores=st.integers(1, 512))
def test_workers_never_exceed_the_tasks_the_cores_or_the_ask(n_jobs, tasks, cores):
    w = effective_workers(n_jobs, tasks, cores)
    assert 1 <= w <= max(1, min(tasks, cores)) and (n_jobs is None or w <= n_jobs)
    assert w == max(1, min(cores if n_jobs is None else n_jobs, tasks, cores))


def test_n_jobs_below_one_is_refused():
    with pytest.raises(ValueError, match=r"n_jobs must be >= 1 or None \(every core\), got 0"):
        effective_workers(0, 3)


def test_a_thousand_jobs_start_no_more_workers_than_cores(monkeypatch):
    import joblib

    asked = []
    real = joblib.Parallel

    def spy(*args, **kwargs):
        asked.append(kwargs["n_jobs"])
        return real(*args, **kwargs)

    monkeypatch.setattr(joblib, "Parallel", spy)
    tasks = [(float(i),) for i in range(3)]
    results = run_tasks(abs, tasks, n_jobs=1000)
    assert results == [0.0, 1.0, 2.0]
    assert asked == ([min(3, available_cores())] if min(3, available_cores()) > 1 else [])


def _rows(stdout: str) -> list[dict]:
    rows = json.loads(stdout)["rows"]
    return [{k: v for k, v in r.items() if k != "seconds_per_update"} for r in rows]


def test_a_sweep_with_a_thousand_jobs_runs_as_with_two(capsys):
    argv = ["sweep", "noise", "--quick", "--seeds", "1", "--frames", "4", "--json", "--no-progress", "--out", ""]
    assert cli.main(argv + ["--jobs", "2"]) == 0
    two = _rows(capsys.readouterr().out)
    assert cli.main(argv + ["--jobs", "1000"]) == 0
    assert _rows(capsys.readouterr().out) == two


@pytest.mark.parametrize(("address", "message"), [
    ("inproc://x", "inproc:// names a scheduler inside one Python process"),
    ("foo://", "unknown scheme 'foo://'"),
    ("http://host:8787", "http:// is the dashboard's address"),
    ("https://host", "unknown scheme 'https://'"),
    ("tcp://host", "missing port"),
    ("tcp://host:99999", "a port in 1 .. 65535"),
    ("tcp://:8786", "needs a host"),
    ("not an address", "--scheduler 'not an address'"),
])
@pytest.mark.parametrize("command", [["sweep", "noise", "--quick"], ["control"]])
def test_a_scheduler_that_is_no_remote_address_is_refused_before_the_run(address, message, command, tmp_path,
                                                                         capsys, monkeypatch):
    pytest.importorskip("distributed")
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        cli.main([*command, "--scheduler", address, "--out", str(tmp_path / "never")])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and message in err, err
    assert "schemes: " in err and "tcp" in err and "tls" in err and "inproc" not in err.split("schemes: ")[1]
    assert list(tmp_path.iterdir()) == []  # nothing made before the run


@pytest.mark.parametrize("address", ["tcp://127.0.0.1:8786", "tls://scheduler.example:8786", "127.0.0.1:8786",
                                     "tcp://[::1]:8786"])
def test_remote_addresses_pass_the_check(address):
    pytest.importorskip("distributed")
    cli._check_scheduler(cli.subparsers(cli.build_parser())["sweep"], address)  # no SystemExit


SCHEDULER_GOES_AWAY = textwrap.dedent("""
    import sys, threading, time
    import distributed
    from estimators import cli

    cluster = distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, protocol="tcp",
                                       dashboard_address=None)

    def close_when_the_first_result_is_in():
        while not any(t.state == "memory" for t in list(cluster.scheduler.tasks.values())):
            time.sleep(0.01)
        cluster.close()

    threading.Thread(target=close_when_the_first_result_is_in, daemon=True).start()
    sys.exit(cli.main(["sweep", "noise", "--quick", "--seeds", "200", "--frames", "4", "--no-progress",
                       "--out", sys.argv[1], "--scheduler", cluster.scheduler_address]))
""")


@pytest.mark.slow
def test_a_scheduler_that_goes_away_mid_run_exits_2_with_a_message(tmp_path):
    """A real Dask scheduler (LocalCluster) closed while the sweep's 400 tasks run."""
    pytest.importorskip("distributed")
    out = tmp_path / "never"
    proc = subprocess.run([sys.executable, "-c", SCHEDULER_GOES_AWAY, str(out)], capture_output=True, text=True,
                          timeout=180, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert "blur-env sweep: the scheduler at tcp://" in proc.stderr
    assert "went away mid-run" in proc.stderr and "nothing was written" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists()


def test_scheduler_lost_says_where():
    exc = parallel.SchedulerLost("tcp://h:8786", "CommClosedError")
    assert str(exc) == "the scheduler at tcp://h:8786 went away mid-run (CommClosedError)"
    assert exc.address == "tcp://h:8786"


def test_the_client_log_filter_drops_only_the_schedulers_going_away():
    """A heartbeat that finds the scheduler gone logs a traceback (distributed.client) before
    the sweep says so itself: that record is dropped; other records, and other errors, pass."""
    import asyncio
    import logging
    import sys

    from distributed.comm.core import CommClosedError

    from estimators.experiments.parallel import _NoCancelledReconnect

    def record(msg, exc):
        try:
            raise exc
        except BaseException:
            info = sys.exc_info()
        return logging.LogRecord("distributed.client", logging.ERROR, __file__, 1, msg, (), info)

    quiet = _NoCancelledReconnect()
    assert not quiet.filter(record("Failed to communicate with scheduler during heartbeat.", CommClosedError("x")))
    assert not quiet.filter(record("reconnect", asyncio.CancelledError()))
    assert quiet.filter(record("Failed to communicate with scheduler during heartbeat.", ValueError("a bug")))
    assert quiet.filter(record("something else", CommClosedError("x")))
    assert quiet.filter(logging.LogRecord("distributed.client", logging.INFO, __file__, 1, "hello", (), None))
