"""The detached builder of :func:`flexarm.runtime.codegen.compile_function` with
``background=True``: it compiles one generated C file in stages (the quick flags first, then
the plain ones) and publishes each library into the cache atomically.

Run as a script by path (``python -I _build_worker.py JOB``), so that it imports only the
standard library and CasADi, never flexarm. ``JOB`` is a JSON file::

    {"cc": ..., "source": ..., "functions": [serialised Function, ...], "lock": ...,
     "cse": bool, "stages": [[flags, library, niceness], ...]}

(``niceness`` the stage's priority, absolute: 0 normal, 19 lowest.) A niced stage first
takes a build slot of the cache: one of :data:`QUICK_SLOTS` for a quick stage, the one
"later" slot for a stage at :data:`LATER` (a build for the next runs), so that however many
models a run (or a test suite) starts, at most that many compilers run at once; a build
ahead (niceness 0, needed now) takes none.

The Functions are deserialised and their C source generated here (``source``, one file, the
first Function's name exported as the library's), so the caller pays neither; with ``cse``
the first one's common subexpressions are eliminated first (an SX Function).

Each stage compiles ``source`` into a temporary file beside its library (the same folder, so
the final ``os.replace`` is atomic), flushes it to disk and only then gives it the
library's name: a library under its final name is always whole. A stage whose compiler fails
publishes nothing and ends the job. On SIGTERM, SIGINT or SIGHUP the running compiler (with
its own children: the builder leads its process group) is ended and the temporaries removed;
the lock (the parent's) and the build folder (holding the source and the job) are removed
when the job ends, however it ends short of SIGKILL. A builder killed outright leaves at
most a temporary file and a stale lock, which the next run recognises (its process is gone)
and replaces.
"""

import json
import os
import shutil
import signal
import subprocess
import sys

__all__ = ["main", "eliminated", "LATER", "QUICK_SLOTS"]


class _Stop(Exception):
    pass


def _stop(signum, frame):
    raise _Stop


#: A stage this niced builds for the next runs (codegen's plain stage of a background build,
#: the fast stage of a build ahead): such stages take the cache's one "later" slot in turn.
LATER = 15
#: Quick stages (niced, but below LATER) compiling at once, per cache.
QUICK_SLOTS = 2


def _slot(folder, slots=1, kind="later", timeout=None):
    """Hold one of the ``slots`` build slots of ``kind`` of the cache ``folder`` (an
    exclusive ``flock`` on ``.slot-KIND-K``, released when the returned file is closed or
    this process ends, however it ends): wait for one to be free (None after ``timeout``
    seconds). A first run of many models would otherwise run all their compilers at once
    (an -Og build of a large Hessian holds a gigabyte or more)."""
    import fcntl
    import time

    deadline = None if timeout is None else time.monotonic() + timeout
    while True:
        for k in range(slots):
            fh = open(os.path.join(folder, f".slot-{kind}-{k}"), "w")
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return fh
            except OSError:
                fh.close()
        if deadline is not None and time.monotonic() > deadline:
            return None
        time.sleep(0.5)


def _slot_kind(niceness):
    """The build slot a stage of ``niceness`` takes (module notes): "later", "quick", or None
    for a stage that is not niced (a build ahead, needed now)."""
    return None if not niceness else "later" if niceness >= LATER else "quick"


def _stage_slot(folder, kind, held):
    """``(kind, slot file)`` for a stage that needs a slot of ``kind``, given the ``held``
    one, also ``(kind, file)``: kept when of that kind, else released first."""
    if held[0] == kind:
        return held
    if held[1] is not None:
        held[1].close()
    return kind, (None if kind is None else
                  _slot(folder, 1 if kind == "later" else QUICK_SLOTS, kind))


def _nice(niceness):
    """Lower this process's priority to ``niceness`` (never raise it). Linux's autogroups
    weigh each session as a whole, and the builder leads its own: its session's niceness
    is set too, or the process's alone would change nothing against the caller's."""
    try:
        os.nice(max(0, niceness - os.nice(0)))
    except OSError:
        pass
    try:
        with open("/proc/self/autogroup", "w") as fh:
            fh.write(str(niceness))
    except OSError:  # no autogroups here (or not allowed): the process's niceness holds
        pass


def eliminated(fun):
    """The SX Function ``fun`` with its common subexpressions eliminated: the same values to
    the bit (a subexpression computed once or twice gives the same number), shorter code."""
    import casadi as ca  # here, not at the top: a builder nices itself before CasADi loads

    args = fun.sx_in()
    return ca.Function(fun.name(), args, fun.call(args), fun.name_in(), fun.name_out(),
                       {"cse": True})


def main(job_path):
    """Run the build described by the JSON file ``job_path`` (module notes).

    Parameters
    ----------
    job_path : str
        The job file, inside the build folder (removed at the end).

    Returns
    -------
    int
        0 when every stage published its library, 1 otherwise.
    """
    with open(job_path) as fh:
        job = json.load(fh)
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, _stop)
    proc, tmp = None, None
    try:
        # the first stage's priority and slot from the start: generating the C source (and
        # eliminating subexpressions) is work too
        first = job["stages"][0][2] if job["stages"] else 0
        _nice(first)
        slot = _stage_slot(os.path.dirname(job["lock"]), _slot_kind(first), (None, None))
        import casadi as ca

        gen = ca.CodeGenerator(os.path.basename(job["source"]), {"with_header": False})
        for k, text in enumerate(job["functions"]):
            fun = ca.Function.deserialize(text)
            gen.add(eliminated(fun) if k == 0 and job.get("cse") else fun)
        gen.generate(os.path.dirname(job["source"]) + os.sep)
        del gen
        for flags, library, niceness in job["stages"]:
            _nice(niceness)
            slot = _stage_slot(os.path.dirname(library), _slot_kind(niceness), slot)
            tmp = f"{library}.{os.getpid()}.tmp"
            proc = subprocess.Popen([job["cc"], *flags, job["source"], "-o", tmp],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            _, err = proc.communicate()
            if proc.returncode != 0:
                with open(job["lock"] + ".failed", "w") as fh:
                    fh.write((err or b"").decode(errors="replace")[:2000]
                             or f"exit status {proc.returncode}")
                return 1
            proc = None
            with open(tmp, "rb") as fh:
                os.fsync(fh.fileno())
            os.replace(tmp, library)
            tmp = None
        return 0
    except _Stop:
        return 1
    finally:
        if proc is not None and proc.poll() is None:
            # the compiler driver's own children (cc1, as) are in this process group too
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
            os.killpg(os.getpgrp(), signal.SIGTERM)
            proc.wait()
        if tmp is not None and os.path.exists(tmp):
            os.remove(tmp)
        shutil.rmtree(os.path.dirname(job_path), ignore_errors=True)
        try:
            os.remove(job["lock"])
        except OSError:
            pass


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
