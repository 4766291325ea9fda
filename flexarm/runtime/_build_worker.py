"""The detached builder of :func:`flexarm.runtime.codegen.compile_function` with
``background=True``: it compiles one generated C file in stages (the quick flags first, then
the plain ones) and publishes each library into the cache atomically.

Run as a script by path (``python -I _build_worker.py JOB``), so that it imports only the
standard library and CasADi, never flexarm. ``JOB`` is a JSON file::

    {"cc": ..., "source": ..., "functions": [serialised Function, ...], "lock": ...,
     "cse": bool, "stages": [[flags, library, niceness], ...]}

(``niceness`` the stage's priority, absolute: 0 normal, 19 lowest.)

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

__all__ = ["main"]


class _Stop(Exception):
    pass


def _stop(signum, frame):
    raise _Stop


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
        # the first stage's priority from the start: generating the C source is work too
        _nice(job["stages"][0][2] if job["stages"] else 0)
        import casadi as ca

        gen = ca.CodeGenerator(os.path.basename(job["source"]), {"with_header": False})
        for k, text in enumerate(job["functions"]):
            fun = ca.Function.deserialize(text)
            if k == 0 and job.get("cse"):  # the same values to the bit, shorter code
                args = fun.sx_in()
                fun = ca.Function(fun.name(), args, fun.call(args), fun.name_in(),
                                  fun.name_out(), {"cse": True})
            gen.add(fun)
        gen.generate(os.path.dirname(job["source"]) + os.sep)
        del gen
        for flags, library, niceness in job["stages"]:
            _nice(niceness)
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
