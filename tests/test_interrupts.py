"""Ctrl-C anywhere (CVODES, IPOPT, a symbolic build, a sweep's workers, Dask) is an interrupt:
exit 130, nothing stored as a failure, no result file half written or mixed with another run."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from batch_helpers import strict, summary, sweep_running


def _interrupt_after(seconds):
    import threading

    timer = threading.Timer(seconds, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    return timer


def test_ctrl_c_inside_cvodes_is_an_interrupt_not_an_integrator_failure():
    """Before: CVODES swallowed the KeyboardInterrupt and simulate returned
    integrator_failure (CV_RHSFUNC_FAIL / CV_LSETUP_FAIL)."""
    from flexarm.runtime.interrupts import recording
    from flexarm.studies.ptp import run_ptp

    run_ptp(tf=0.05)  # build and compile first: the interrupt must land in the integration
    with pytest.raises(KeyboardInterrupt):
        with recording():
            timer = _interrupt_after(0.5)
            try:
                _, _, res = run_ptp(tf=300.0)
            finally:
                timer.cancel()
            pytest.fail(f"not interrupted: {res.status} {res.message}")


def test_a_ctrl_c_that_casadi_swallowed_and_recovered_from_is_still_an_interrupt():
    """CVODES retries a step whose right-hand side failed (recoverably) on a KeyboardInterrupt
    and may then succeed: before, that run returned "ok" and the Ctrl-C was lost (CI saw it
    once in 372 tests; 1 of 12 random delays reproduced it here). Here the swallow is made
    deterministic: the SIGINT is received and its KeyboardInterrupt discarded, as CasADi
    does, before an integration that succeeds."""
    from flexarm.runtime.interrupts import recording
    from flexarm.simulation.simulate import simulate
    from flexarm.studies.ptp import build_ptp

    arm, ctrl, task = build_ptp()
    with pytest.raises(KeyboardInterrupt):
        with recording():
            try:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.05)
            except KeyboardInterrupt:
                pass  # what CasADi's callback does with it
            res = simulate(arm, task["start"], 0.02, 0.01, controller=ctrl)
            pytest.fail(f"not interrupted: {res.status} {res.message}")


def test_an_error_that_a_ctrl_c_caused_in_c_code_leaves_recording_as_the_interrupt():
    """CI saw it once in 399 tests: the SIGINT landed in casadi's DM.__array__ (C code)
    just after CVODES returned, and CPython raised SystemError ("returned a result with an
    exception set") instead of KeyboardInterrupt. Here the swallowed SIGINT is made
    deterministic; the same error without a SIGINT must pass through unchanged."""
    from flexarm.runtime.interrupts import recording

    with pytest.raises(KeyboardInterrupt) as info:
        with recording():
            try:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.05)
            except KeyboardInterrupt:
                pass  # what the C extension did with it
            raise SystemError("<function DM.__array__> returned a result with an exception set")
    assert isinstance(info.value.__cause__, SystemError)
    with pytest.raises(SystemError):
        with recording():
            raise SystemError("not an interrupt")


def test_recording_chains_to_the_previous_handler_and_restores_it():
    from flexarm.runtime.interrupts import interrupted, recording

    seen = []
    previous = signal.signal(signal.SIGINT, lambda s, f: seen.append(s))
    try:
        with recording() as rec:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
            assert rec.interrupted and interrupted() and seen == [signal.SIGINT]
        assert not interrupted()
        assert signal.getsignal(signal.SIGINT) is not None and seen == [signal.SIGINT]
    finally:
        signal.signal(signal.SIGINT, previous)


def test_ctrl_c_during_a_long_symbolic_build_ends_the_run_with_130():
    """Before: a long NLP build ignored SIGINT for 30 s (CasADi's symbolic code does not
    return to Python). The command line records with exit_after=5 s; here 0.5 s, so the
    process must end within a few seconds of the signal although the build takes ~45 s."""
    code = ("import casadi as ca, sys\n"
            "from flexarm.runtime.interrupts import recording\n"
            "x = ca.SX.sym('x', 300)\n"
            "e = ca.sumsqr(ca.sin(ca.mtimes(ca.DM.rand(300, 300), x)))\n"
            "print('building', flush=True)\n"
            "with recording(exit_after=0.5):\n"
            "    ca.hessian(e, x)\n"
            "print('built', flush=True)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "building"
    time.sleep(0.5)
    t = time.perf_counter()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130 and "built" not in out and "interrupted" in err, err
    assert time.perf_counter() - t < 5  # 0.5 s grace + the watchdog's 50 ms polling


def test_ctrl_c_of_a_one_worker_sweep_is_never_stored_as_a_failure(tmp_path):
    """Before (--workers 1): the running case was stored as integrator_failure, the sweep
    went on and exited 0. After: exit 130, every stored case ok, summary = what is on disk."""
    out = tmp_path / "run"
    args = [sys.executable, "-m", "flexarm.cli", "sweep", "--grid", "payload.mass=0.1:0.5:12",
            "--tf", "6", "--workers", "1", "--out", str(out)]
    for attempt in range(2):
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.time() + 120
        n0 = len(list((out / "cases").glob("[!.]*.json")))
        while time.time() < deadline and len(list((out / "cases").glob("[!.]*.json"))) <= n0:
            time.sleep(0.02)
        time.sleep(0.3)  # inside the next case's integration
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 130, err
        assert "Traceback" not in err
        stored = [json.loads(p.read_text()) for p in (out / "cases").glob("[!.]*.json")]
        assert stored and all(r["status"] == "ok" for r in stored), [r["message"] for r in stored]
        assert len(summary(out)) == len(stored) < 12


def test_ctrl_c_of_ptp_exits_130_and_writes_no_result(tmp_path):
    """Before: ptp turned Ctrl-C into integrator_failure and wrote its result files."""
    proc = subprocess.Popen([sys.executable, "-m", "flexarm.cli", "ptp", "--tf", "2000",
                             "--no-animation", "--out", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(8)  # the model is built and compiled (cached) by then; CVODES is running
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and not (tmp_path / "ptp.npz").exists()


def test_a_command_that_finishes_after_a_swallowed_ctrl_c_exits_130():
    """A command whose Ctrl-C CasADi swallowed (here: received and discarded, as CasADi's
    callbacks do) and that then finished normally: before, exit 0 as if never interrupted;
    now 130 with the one-line message."""
    code = ("import os, signal, sys, time\n"
            "import flexarm.cli as cli\n"
            "def swallowed(args):\n"
            "    try:\n"
            "        os.kill(os.getpid(), signal.SIGINT)\n"
            "        time.sleep(0.05)\n"
            "    except KeyboardInterrupt:\n"
            "        pass\n"
            "    return 0\n"
            "cli.cmd_fk = swallowed\n"
            "sys.exit(cli.main(['fk']))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 130 and "interrupted" in out.stderr, (out.returncode, out.stderr)
    assert "Traceback" not in out.stderr


@pytest.mark.slow
def test_ctrl_c_of_a_dask_local_sweep_prints_no_worker_tracebacks(tmp_path):
    """Before: Ctrl-C (SIGINT to the terminal's process group) printed KeyboardInterrupt
    tracebacks from every local Dask worker."""
    out = tmp_path / "run"
    proc = sweep_running(out, ["--grid", "payload.mass=0.1:0.5:60", "--tf", "3",
                                "--dask-local", "2"], start_new_session=True)
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: parent and workers
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert len(summary(out)) == len(list((out / "cases").glob("[!.]*.json"))) >= 2


def test_the_dask_logs_are_silenced_before_any_code_sees_the_ctrl_c():
    """CI: distributed's ``sync`` answers a KeyboardInterrupt by scheduling a cancel on its
    loop thread, whose NameError tornado logged as a traceback before the sweep's ``except``
    had silenced the loggers. The silencing must happen in the SIGINT handler: the first
    code to see the interrupt (here the ``except``, there distributed's) finds the loggers
    quiet already. Fails when the silencing is moved back into the except clause, and when
    it sets only the top loggers' levels: importing distributed gives
    ``tornado.application`` a level (ERROR) of its own, as it had in the CLI."""
    import logging

    import distributed  # noqa: F401  (its logging configuration, as in a Dask sweep)

    from flexarm.studies.sweep_executors import _quiet_after_interrupt

    loggers = ("tornado.application", "distributed.scheduler", "distributed.client",
               "asyncio")
    touched = [n for n in list(logging.root.manager.loggerDict)
               if n.split(".")[0] in ("distributed", "tornado", "asyncio")]
    saved = {n: logging.getLogger(n).level for n in touched + list(loggers)}
    try:
        assert logging.getLogger("tornado.application").isEnabledFor(logging.ERROR)
        seen = None
        with _quiet_after_interrupt():
            try:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(5)  # the handler runs at the next bytecode; never 5 s
            except KeyboardInterrupt:
                seen = {n: logging.getLogger(n).isEnabledFor(logging.ERROR) for n in loggers}
        assert seen == dict.fromkeys(loggers, False)
        # a second Ctrl-C is ignored while the cluster closes (the sweep's _run restores the
        # caller's handler at its end)
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        for n, level in saved.items():
            logging.getLogger(n).setLevel(level)


def test_a_dask_run_that_was_not_interrupted_leaves_the_handlers_and_the_loggers_alone():
    """Review: closing the run after a worker died silenced the loggers (asyncio's too, in
    the caller's process for good), and the close put back the handler it had saved over a
    SIG_IGN the sweep had set after a Ctrl-C elsewhere."""
    import logging

    from flexarm.studies.sweep_executors import _quiet_after_interrupt

    levels = {n: logging.getLogger(n).level for n in ("tornado.application", "asyncio")}
    with _quiet_after_interrupt():
        assert signal.getsignal(signal.SIGINT) is not signal.default_int_handler
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert {n: logging.getLogger(n).level for n in levels} == levels
    try:
        with _quiet_after_interrupt():
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # the sweep, after a Ctrl-C
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.mark.slow
def test_ctrl_c_during_ipopt_exits_130_and_writes_no_result(tmp_path):
    """Before: optimize turned Ctrl-C into "IPOPT did not converge", wrote its files and
    exited 1. (N = 30: 90 collocation points, below the 100 from which the per-point
    derivatives are compiled, about 3 min on a fresh cache.)"""
    proc = subprocess.Popen([sys.executable, "-m", "flexarm.cli", "optimize", "--set",
                             "link3.modes.bending=1", "--set", "link3.modes.torsion=1", "--T",
                             "1.0", "--N", "30", "--out", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    seen = b""
    deadline = time.time() + 600
    while b"IPOPT iterations: 2 it" not in seen and time.time() < deadline:
        chunk = os.read(proc.stderr.fileno(), 4096)
        if not chunk:
            break
        seen += chunk
    assert b"IPOPT iterations: 2 it" in seen, seen[-2000:]
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    err = err.decode(errors="replace")
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err
    assert not [p.name for p in tmp_path.iterdir() if not p.name.startswith(".")]


# ---------------------------------------------------------------- 5. optimisation outputs
@pytest.mark.slow
def test_optimisation_saves_the_solve_before_the_replay_and_never_mixes_runs(tmp_path,
                                                                             monkeypatch):
    """Before: a failed replay lost the finished solve (a traceback, nothing saved), and a
    second run into the folder left the first run's trajectory.npz beside its files."""
    import flexarm.studies.optimal_ptp as op
    from flexarm.optimize import Limits, Objective

    (tmp_path / "trajectory.npz").write_bytes(b"an earlier converged run")
    (tmp_path / "tip.png").write_bytes(b"an earlier run's figure")

    def failing(*a, **k):
        assert (tmp_path / "best_iterate.npz").exists()  # the solve is on disk already
        assert json.loads((tmp_path / "summary.json").read_text())["status"] == "replay_pending"
        raise RuntimeError("CVode returned \"CV_TOO_MUCH_WORK\"")

    monkeypatch.setattr(op, "verify", failing)
    result = op.run_optimal_ptp(overrides={"link3.modes.bending": 1, "link3.modes.torsion": 1},
                                T=1.0, N=10, limits=Limits(tau=(60.0, 60.0, 80.0)),
                                objective=Objective(effort=1.0, vibration=0.0), out=tmp_path)
    assert result.summary["status"] == "replay_failed" and "CV_TOO_MUCH_WORK" in \
        result.summary["message"]
    op.write_results(result, tmp_path)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == ["best_iterate.npz", "summary.json"], names
    run_id = strict((tmp_path / "summary.json").read_text())["run_id"]
    with np.load(tmp_path / "best_iterate.npz") as f:
        assert json.loads(str(f["metadata"]))["run_id"] == run_id
