"""Optional code generation: CasADi Functions compiled to C, cached on disk.

Compiled code is an accelerator, never a requirement: where no C compiler is found, or
``FLEXARM_CODEGEN=0`` is set, the Function runs on CasADi's virtual machine and flexarm says
so once. A compiled library is cached under ``FLEXARM_CACHE`` (default ``~/.cache/flexarm``),
keyed by the Function's serialised form, the compiler flags and the CasADi version, so the
compilation is paid once per model and machine.

Every Function but the hot ones (below) compiles at ``-Og -march=native -ffp-contract=off``
(:data:`FLAGS`). On straight-line code of hundreds of thousands of instructions gcc spends
most of its time in register allocation, which ``-Og`` for this CPU (more registers; the
library keyed by the CPU) keeps short while running as fast as ``-O1``. Without
floating-point contraction (FMA) and, as always without ``-ffast-math``, without
reassociation, the values are CasADi's virtual machine's to the bit, so the optimisation
problems, whose IPOPT paths move with rounding, see the same numbers compiled or not. A
compiler that refuses ``-march=native`` gets :data:`PORTABLE_FLAGS`.

Which flags a compiler accepts is asked once per process with a trivial library, and only
when nothing is cached, so no build runs with flags bound to fail. A build that fails with
accepted flags falls back to the next accepted ones and, when all fail, is said once; a
compiler ended by a signal is not run again (one ended by a Ctrl-C raises
KeyboardInterrupt).

A hot Function (the integrators' right-hand side, asked with ``fast=True``) compiles at
``-O3 -march=native`` with contraction (FMA) and vector instructions (:data:`FAST_FLAGS`):
the integration runs faster, its results equal to the integrator's tolerance. gcc's time at
``-O3`` grows steeply with the size of one C function, not with their number, so it is given
only to libraries whose largest SX Function has at most :data:`FAST_LIMIT` instructions
(:func:`largest_piece`), and the ODE is composed of small pieces
(:mod:`flexarm.modeling.equations`). ``-flto=auto`` compiles those pieces in parallel when
``make`` is on the PATH, serially otherwise; a compiler that refuses it gets the same flags
without it. ``scripts/bench.py`` measures the compile and run times.

A Function too large to wait for (the optimisation's per-point derivatives, asked with
``background=True``) is compiled by a detached builder process
(:mod:`flexarm.runtime._build_worker`) while the caller goes on with it on CasADi's virtual
machine: :func:`compile_function` returns a :class:`Switching` Function that evaluates on the
VM until a library of it is in the cache, then on that library. The builder compiles twice:
first with :data:`QUICK_FLAGS` (``-O0``: a fraction of the plain flags' compile time on long
straight-line code, whose cost is in gcc's register allocation), then, at a lower priority,
with :data:`FLAGS` for the runs after. Without contraction, every one of them gives the VM's
values to the bit, so a problem solved while the build runs follows the same path, and
reaches the same optimum, as one solved from a warm cache. Meanwhile the VM maps the points
over every core (:func:`vm_map`). A builder may also eliminate the Function's common
subexpressions first (``cse=True``: seconds on a per-point Hessian that the caller, on the
VM, would not win back; the values are the same to the bit). The builders are niced, and so
is their session: Linux's autogroups weigh each session as a whole, so a niced process in a
session of its own would still take a core from the caller's solve.

A Function needed compiled at once (an identification's per-point Jacobian, whose plain
build spends a minute in gcc's register allocation) can be asked ``quick=True``: it is
compiled here with :data:`QUICK_FLAGS` and its plain build left to a detached builder, as
above, for the next runs.

A Function needed later in the run (an optimisation's replay ODE) can be built ahead
(``ahead=True``): a detached builder starts, the call returns at once, and the later call
for it waits for that builder instead of compiling again. A library is published under its
name only when whole (an atomic rename after the compiler succeeded), so a builder that is
killed leaves no library a later run could load; its lock names its process, and a later run
that finds that process gone builds again. The builder outlives the caller (it is in its own
session, so a Ctrl-C of the caller does not interrupt it) to leave the cache complete for
the next run; :func:`wait_for_builds` waits for this process's builders.
"""

import hashlib
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import casadi as ca

from ._build_worker import LATER, eliminated

__all__ = ["compile_function", "largest_piece", "cache_dir", "compiler", "wait_for_builds",
           "vm_map",
           "Switching", "FLAGS", "PORTABLE_FLAGS", "FAST_FLAGS", "FAST_LIMIT", "QUICK_FLAGS"]

#: gcc flags of every compiled Function: for this CPU, without contraction (CasADi's VM's values)
FLAGS = ["-Og", "-march=native", "-ffp-contract=off", "-fPIC", "-shared"]
#: :data:`FLAGS` for a compiler that refuses ``-march=native``
PORTABLE_FLAGS = ["-Og", "-fPIC", "-shared"]
#: gcc flags of a hot Function (``fast=True``): optimised for this machine's CPU
FAST_FLAGS = ["-O3", "-march=native", "-flto=auto", "-fPIC", "-shared"]
#: gcc flags of the first, quick, build of a Function compiled in the background: no
#: optimisation, no contraction (the VM's values); replaced by a FLAGS build for later runs
QUICK_FLAGS = ["-O0", "-ffp-contract=off", "-fPIC", "-shared"]
#: the largest SX Function (instructions on CasADi's VM) of a library given FAST_FLAGS
FAST_LIMIT = 60_000
_SCHEME = 3  # bump when the generated code changes for the same Function
_CASADI = threading.Lock()  # CasADi's objects are not thread-safe; gcc runs outside it
_warned = set()


def _say(key, message):
    if key not in _warned:
        _warned.add(key)
        print(f"flexarm: {message}", file=sys.stderr, flush=True)


def cache_dir():
    """Folder of the compiled libraries."""
    return Path(os.environ.get("FLEXARM_CACHE", Path.home() / ".cache" / "flexarm"))


def compiler():
    """The C compiler to use, or None (also when FLEXARM_CODEGEN=0)."""
    if os.environ.get("FLEXARM_CODEGEN", "1") == "0":
        return None
    return os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")


def _cpu():
    """What ``-march=native`` compiles for: the CPU's model and instruction-set flags."""
    try:
        with open("/proc/cpuinfo") as fh:
            lines = [ln for ln in fh if ln.startswith(("model name", "flags"))]
        return "".join(sorted(set(lines)))
    except OSError:
        return platform.machine() + platform.processor()


def largest_piece(funs):
    """The most instructions of one SX Function among ``funs`` and the Functions they call.

    gcc compiles each generated C function on its own, and its time grows steeply with one
    function's size (its register allocator on one basic block), not with their number.

    Parameters
    ----------
    funs : sequence of casadi.Function

    Returns
    -------
    int
    """
    sizes = [g.n_instructions() for f in funs for g in (f, *f.find_functions())
             if g.is_a("SXFunction")]
    return max(sizes, default=0)


def compile_function(fun, companions=(), options=None, stats=None, fast=False,
                     background=False, cse=False, ahead=False, quick=False):
    """Return ``fun`` compiled to C, loaded once as a CasADi external, or ``fun`` itself.

    Parameters
    ----------
    fun : casadi.Function
        An SX Function, or an MX Function of SX Functions (each its own C function).
    companions : sequence of casadi.Function, optional
        Functions compiled into the same library, e.g. ``jac_<name>`` (CasADi's naming),
        which the external then uses for its Jacobian instead of differences.
    options : dict, optional
        Options of the loaded external (``enable_fd``, ``is_diff_in``, ...).
    stats : dict, optional
        Filled with ``compile_s`` (0 when the cache had it), ``cached`` and ``compiled``
        (bool), ``library`` (its path, or None) and ``flags``.
    fast : bool
        A hot Function: :data:`FAST_FLAGS` when none of the SX Functions in the library has
        more than :data:`FAST_LIMIT` instructions (:func:`largest_piece`), without
        ``-flto=auto`` if the compiler refuses it or the build with it fails; :data:`FLAGS`
        otherwise. Any Function gets :data:`PORTABLE_FLAGS` if the compiler refuses
        ``-march=native``. A library cached with the preferred flags is loaded without
        running the compiler.
    background : bool
        When no library of ``fun`` is cached, do not wait for the compiler: start a detached
        builder (module notes) and return a :class:`Switching` Function, on the VM until the
        build is in the cache. A library cached with :data:`QUICK_FLAGS` only is loaded, and
        the build with the plain flags started for the next runs. Not with ``fast``.
    cse : bool
        Build the library from ``fun`` with its common subexpressions eliminated (the values
        are the same to the bit: a subexpression computed once or twice gives the same
        number), in the builder when it is a background one: on a per-point Hessian the
        elimination takes seconds the caller need not wait for, and on the VM it saves less
        than it costs. ``fun`` itself (on the VM until the build is in) is used as given.
    ahead : bool
        When no library of ``fun`` is cached, start a detached builder with the flags a
        build here would use first and return None at once (a Function needed later, e.g.
        a replay's ODE while an optimisation runs). A later call for the same Function, in
        any process, waits for that builder rather than compiling it again.
    quick : bool
        When no library of ``fun`` with the plain flags is cached, compile it here with
        :data:`QUICK_FLAGS` (``-O0``: seconds where the plain flags' register allocation
        can take a minute on long straight-line code, for code a few times slower) and
        leave the plain build to a detached builder for the next runs, as ``background``
        does. For a Function needed compiled at once. Not with ``fast``.

    Returns
    -------
    casadi.Function or None
        The external (``fun`` on CasADi's virtual machine without a compiler; a
        :class:`Switching` Function while a background build runs; None when ``ahead``
        started a build).
    """
    stats = {} if stats is None else stats
    stats.update(compile_s=0.0, cached=False, compiled=False, library=None, flags=None)
    options = dict(options or {})
    cc = compiler()
    if cc is None:
        _say("nocc", "no C compiler found (or FLEXARM_CODEGEN=0): running on CasADi's virtual "
                     "machine, slower but the same numbers.")
        return None if ahead else fun
    with _CASADI:
        tries = [FLAGS, PORTABLE_FLAGS]
        if fast and largest_piece((fun, *companions)) <= FAST_LIMIT:
            # a compiler that refuses link-time optimisation still gets -O3 for this CPU
            tries = [FAST_FLAGS, [f for f in FAST_FLAGS if not f.startswith("-flto")]] + tries
        name = fun.name()
        functions = hashlib.sha256()  # serialised once: a per-point Hessian takes seconds
        serialized = []
        for f in (fun, *companions):
            serialized.append(f.serialize())
            functions.update(serialized[-1].encode())
        if cse:  # other C code from the same Functions
            functions.update(b"cse")
        libraries = [(flags, _library(name, functions, flags, cc)) for flags in tries]
        if libraries[0][1].exists():  # built before with the preferred flags: no compiler
            return _load(name, *libraries[0], options, stats)
    # the flags this compiler accepts, in order (the last, portable, ones only if it refuses
    # -march=native): a library built with them before, else a build with the first, and
    # when that fails, with the next
    accepted = [(flags, lib) for flags, lib in libraries[:-1] if _accepts(cc, flags)]
    accepted = accepted or libraries[-1:]
    for flags, lib in accepted:
        if lib.exists():
            with _CASADI:
                return _load(name, flags, lib, options, stats)
    if ahead:
        flags, lib = accepted[0]
        lib.parent.mkdir(parents=True, exist_ok=True)
        lock = lib.with_suffix(".lock")
        stages = [(flags, lib, 0)]
        if flags is not FLAGS and any(f is FLAGS for f, _ in accepted):
            # a hot Function: the plain flags first (a fraction of -O3's compile time, for
            # this run), its preferred flags niced for the runs after
            stages = [next(x for x in accepted if x[0] is FLAGS) + (0,), (flags, lib, LATER)]
        if _take_lock(lock):
            try:
                _spawn(name, serialized, cc, stages, lock, cse, kind="ahead")
            except BaseException:
                lock.unlink(missing_ok=True)
                raise
            _say(f"ahead-{lib.name}", f"compiling {name} to C in the background for later "
                                      f"(cached in {lib.parent}).")
        return None
    if quick and not fast:
        now = _library(name, functions, QUICK_FLAGS, cc)
        if not now.exists() and _accepts(cc, QUICK_FLAGS):
            with _CASADI:
                source = eliminated(fun) if cse else fun
            try:
                _compile(name, source, companions, options, stats, cc, QUICK_FLAGS, now)
            except _CompilerFailed:  # the builder tries the plain flags; the VM meanwhile
                pass
    if (background or quick) and not fast:
        return _in_background(name, fun, serialized, options, stats, cc, functions, accepted,
                              cse)
    built = _await_builder(accepted)  # another process (or a build ahead) is building it
    if built is not None:
        with _CASADI:
            return _load(name, *built, options, stats)
    if cse:
        with _CASADI:
            fun = eliminated(fun)
    failure = None
    for flags, lib in accepted:
        try:
            return _compile(name, fun, companions, options, stats, cc, flags, lib)
        except _CompilerFailed as exc:
            failure = exc
            if exc.killed:
                break
    _say(f"ccfail-{name}", f"compiling {name} failed ({failure}); running on CasADi's "
                           "virtual machine.")
    return fun


def _await_builder(accepted):
    """Wait while a live build ahead holds the build lock of the first of the ``accepted``
    (flags, library) pairs and none of their libraries exists: the first pair whose library
    exists then, or None (no such builder, or it ended without one). A background build's
    (niced, perhaps waiting for a build slot) is not waited for: compiling here is quicker."""
    lock = accepted[0][1].with_suffix(".lock")
    while True:
        for flags, lib in accepted:
            if lib.exists():
                return flags, lib
        if not (lock.exists() and _holder(lock, "ahead")):
            return None
        time.sleep(0.1)


class _CompilerFailed(Exception):
    """The compiler's error output; ``killed`` when a signal ended it (no retry)."""

    def __init__(self, detail, killed=False):
        super().__init__(detail)
        self.killed = killed


def _load(name, flags, lib, options, stats):
    """The cached library ``lib`` loaded (call under :data:`_CASADI`)."""
    stats.update(cached=True, compiled=True, library=str(lib), flags=" ".join(flags))
    return ca.external(name, str(lib), options)


def _library(name, functions, flags, cc):
    """The cache path of a library of the serialised ``functions`` (a sha256 object) built
    with ``flags`` by ``cc``."""
    key = functions.copy()
    key.update(repr((_SCHEME, flags, ca.__version__, cc)).encode())
    if "-march=native" in flags:
        key.update(_cpu().encode())
    return cache_dir() / f"{name}-{key.hexdigest()[:20]}.so"


_ACCEPTED = {}  # (compiler, flags) -> whether it builds a trivial library with them


def _accepts(cc, flags):
    """Whether ``cc`` accepts ``flags`` (a trivial shared library, asked once per process)."""
    key = (cc, tuple(flags))
    if key not in _ACCEPTED:
        with tempfile.TemporaryDirectory() as tmp:
            src = Path(tmp) / "probe.c"
            src.write_text("double flexarm_probe(double x) { return 2 * x + 1; }\n")
            try:
                done = subprocess.run([cc, *flags, str(src), "-o", str(Path(tmp) / "probe.so")],
                                      capture_output=True)
            except OSError:
                _ACCEPTED[key] = False
            else:
                if done.returncode == -signal.SIGINT:  # a Ctrl-C, not a refusal
                    raise KeyboardInterrupt
                _ACCEPTED[key] = done.returncode == 0
    return _ACCEPTED[key]


def _compile(name, fun, companions, options, stats, cc, flags, lib):
    """The library ``lib`` of ``fun`` (named ``name``) built with ``flags`` and loaded; raises
    :class:`_CompilerFailed` when the compiler fails, KeyboardInterrupt when a Ctrl-C ended
    it. Safe to call from several threads: CasADi is called under :data:`_CASADI`, the
    compiler outside it."""
    lib.parent.mkdir(parents=True, exist_ok=True)
    _say(f"compile-{lib.name}", f"compiling {name} to C once (cached in {lib.parent}).")
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / f"{name}.c"
        with _CASADI:
            gen = ca.CodeGenerator(src.name, {"with_header": False})
            gen.add(fun)
            for f in companions:
                gen.add(f)
            gen.generate(tmp + os.sep)
            del gen
        out = Path(tmp) / "lib.so"
        try:
            subprocess.run([cc, *flags, str(src), "-o", str(out)], check=True,
                           capture_output=True, text=True)
        except subprocess.CalledProcessError as exc:
            if exc.returncode == -signal.SIGINT:  # a Ctrl-C reached the compiler too
                raise KeyboardInterrupt from None
            detail = (exc.stderr or "").strip()[:200] or f"exit status {exc.returncode}"
            raise _CompilerFailed(detail, killed=exc.returncode < 0) from None
        except OSError as exc:
            raise _CompilerFailed(str(exc)) from None
        tmp_lib = lib.with_suffix(f".{os.getpid()}.{threading.get_ident()}.tmp")
        shutil.copyfile(out, tmp_lib)
        os.replace(tmp_lib, lib)
    stats.update(compile_s=time.perf_counter() - start, compiled=True, library=str(lib),
                 flags=" ".join(flags))
    with _CASADI:
        return ca.external(name, str(lib), options)


# ---------------------------------------------------------------- background builds
_WORKER = Path(__file__).with_name("_build_worker.py")
_BUILDERS = []  # this process's builders: (subprocess.Popen, the cache folder they build into)


def wait_for_builds(timeout=None, folder=None):
    """Wait for the background builders this process started (``background=True`` or
    ``ahead=True``).

    Parameters
    ----------
    timeout : float, optional
        Seconds to wait at most, in all.
    folder : path-like, optional
        Only the builders into this cache folder (default: every one).

    Returns
    -------
    bool
        True when none of them is running any more.
    """
    deadline = None if timeout is None else time.monotonic() + timeout
    for entry in list(_BUILDERS):
        proc, into = entry
        if folder is not None and Path(into) != Path(folder):
            continue
        left = None if deadline is None else max(0.0, deadline - time.monotonic())
        try:
            proc.wait(left)
        except subprocess.TimeoutExpired:
            return False
        _BUILDERS.remove(entry)
    return True


def _alive(pid):
    """Whether process ``pid`` runs (one of this process's builders: not yet ended)."""
    for proc, _ in _BUILDERS:
        if proc.pid == pid:
            return proc.poll() is None
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def _holder(lock, kind=None):
    """Whether a live process holds ``lock`` (a file naming it, then what it builds for:
    "ahead" for a build ahead), and with ``kind``, one of that kind."""
    try:
        text = lock.read_text().split()
        pid = int(text[0]) if text else 0
    except (OSError, ValueError):
        return False
    if kind is not None and text[1:2] != [kind]:
        return False
    return pid > 0 and _alive(pid)


def _take_lock(lock):
    """Whether this process may start the build guarded by ``lock`` (a file naming the
    builder's process): True when it created the lock; False when a live process holds it.
    A lock whose process is gone is stale (a killed builder) and replaced."""
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            if _holder(lock):
                return False
            try:
                lock.unlink()
            except FileNotFoundError:
                pass
            continue
        with os.fdopen(fd, "w") as fh:
            fh.write(str(os.getpid()))
        return True
    return False


def _in_background(name, fun, serialized, options, stats, cc, functions, accepted, cse):
    """``fun`` as a :class:`Switching` Function while a detached builder compiles it, or its
    quick library when only that is cached (module notes)."""
    flags, lib = accepted[0]
    quick = _library(name, functions, QUICK_FLAGS, cc)
    lock = lib.with_suffix(".lock")
    # niced (10, then LATER; build slots bound how many run at once): the caller's solve on
    # the VM (over every core) and a build ahead (the replay's ODE, needed for sure) keep
    # their cores; the quick build takes what they leave, and helps a long solve
    stages = [(flags, lib, LATER)]
    if not quick.exists() and _accepts(cc, QUICK_FLAGS):
        stages.insert(0, (QUICK_FLAGS, quick, 10))
    lib.parent.mkdir(parents=True, exist_ok=True)
    if _take_lock(lock):
        try:
            _spawn(name, serialized, cc, stages, lock, cse)
        except BaseException:
            lock.unlink(missing_ok=True)
            raise
        if len(stages) > 1:
            _say(f"background-{lib.name}", f"compiling {name} to C in the background (cached "
                                           f"in {lib.parent}); this run starts on CasADi's "
                                           "virtual machine.")
    stats.update(background=True)
    build = _Build(name, options, [(flags, lib), (QUICK_FLAGS, quick)], lock)
    if quick.exists():  # the quick library now, the plain one for the next runs
        with _CASADI:
            return _load(name, QUICK_FLAGS, quick, options, stats)
    return Switching(fun, build, options=options)


def _spawn(name, serialized, cc, stages, lock, cse=False, kind=None):
    """Start the detached builder of the ``serialized`` Functions (it generates their C source
    itself, off this process's time, after eliminating the first one's common subexpressions
    when ``cse``), its process's id written into ``lock``."""
    folder = Path(tempfile.mkdtemp(prefix=f".build-{name}-", dir=lock.parent))
    job = folder / "job.json"
    job.write_text(json.dumps({"cc": cc, "source": str(folder / f"{name}.c"),
                               "functions": serialized, "lock": str(lock), "cse": cse,
                               "stages": [[list(f), str(lib), n] for f, lib, n in stages]}))
    proc = subprocess.Popen([sys.executable, "-I", str(_WORKER), str(job)],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True, close_fds=True)
    _BUILDERS.append((proc, lock.parent))
    tmp = lock.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(f"{proc.pid} {kind}" if kind else str(proc.pid))
    os.replace(tmp, lock)


class _Build:
    """A background build: its libraries, most preferred first, loaded when they appear."""

    def __init__(self, name, options, libraries, lock):
        self.name, self.options, self.libraries, self.lock = name, options, libraries, lock
        self.loaded, self.rank, self.failed = None, len(libraries), False

    def function(self):
        """The best library built so far, loaded (None while none is; a build that ended
        without one is said once, and a later build's library is still taken)."""
        if self.rank == 0:
            return self.loaded
        for rank, (flags, lib) in enumerate(self.libraries[:self.rank]):
            if lib.exists() and _CASADI.acquire(blocking=False):
                try:
                    self.loaded = ca.external(self.name, str(lib), self.options)
                finally:
                    _CASADI.release()
                self.rank = rank
                return self.loaded
        if self.loaded is None and not self.failed and not _holder(self.lock) and not any(
                lib.exists() for _, lib in self.libraries):
            self.failed = True
            failed = self.lock.with_name(self.lock.name + ".failed")
            detail = failed.read_text().strip()[:200] if failed.exists() else "it ended"
            failed.unlink(missing_ok=True)
            _say(f"ccfail-{self.name}", f"compiling {self.name} failed ({detail}); running on "
                                        "CasADi's virtual machine.")
        return self.loaded


def vm_map(fun, n):
    """``n`` evaluations of ``fun``: on CasADi's virtual machine (an SX Function) spread over
    this process's cores (CasADi's ``"thread"`` map: each point on its own, so the values are
    the serial map's to the bit); serial on one core, and for any other Function (a compiled
    library, or a :class:`Switching` one, whose ``map`` spreads its own VM Function).

    Parameters
    ----------
    fun : casadi.Function
    n : int
        The number of evaluations (points).

    Returns
    -------
    casadi.Function
        ``fun.map(n)``, threaded over the cores on the VM.
    """
    if not fun.is_a("SXFunction"):
        return fun.map(n)
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # no affinity on this platform
        cores = os.cpu_count() or 1
    return fun.map(n, "thread", min(cores, n)) if cores > 1 and n > 1 else fun.map(n)


class Switching(ca.Callback):
    """A Function evaluated on CasADi's virtual machine until its background build is
    loadable, then on the compiled library (the same values to the bit: module notes).

    Parameters
    ----------
    vm : casadi.Function
        The Function on the VM.
    build : object
        The background build (internal); its ``function()`` gives the loaded library, or None.
    wrap : callable, optional
        Applied to the loaded library (e.g. ``lambda f: f.map(K)`` for a mapped Function).
    options : dict, optional
        Function options (e.g. ``enable_fd``: derivatives by differences, of whichever
        Function is in use).

    Notes
    -----
    ``map(n)`` gives a Switching Function of ``vm.map(n)`` and of the library mapped alike
    (one call into Python per evaluation, not one per point) when no derivatives are asked.
    """

    def __init__(self, vm, build, wrap=None, options=None):
        ca.Callback.__init__(self)
        self.vm, self.build, self.wrap = vm, build, wrap or (lambda f: f)
        self._compiled, self._source, self._children = None, None, []
        self._options = dict(options or {})
        self.construct(vm.name(), self._options)

    def get_n_in(self):
        return self.vm.n_in()

    def get_n_out(self):
        return self.vm.n_out()

    def get_name_in(self, i):
        return self.vm.name_in(i)

    def get_name_out(self, i):
        return self.vm.name_out(i)

    def get_sparsity_in(self, i):
        return self.vm.sparsity_in(i)

    def get_sparsity_out(self, i):
        return self.vm.sparsity_out(i)

    def compiled(self):
        """The compiled Function in use (None while on the VM)."""
        lib = self.build.function()
        if lib is not None and lib is not self._source:
            self._source, self._compiled = lib, self.wrap(lib)
        return self._compiled

    def eval(self, args):
        f = self.compiled()
        return (self.vm if f is None else f).call(args)

    def map(self, n, *args):
        """``n`` evaluations (serial), as casadi.Function.map: one Switching Function of the
        mapped VM Function and library (one call into Python per evaluation), or, when
        derivatives are asked for (``enable_fd``), CasADi's map of this one (its derivatives
        by differences point by point, as a mapped library's)."""
        if args or self._options:
            return ca.Function.map(self, n, *args)
        child = Switching(vm_map(self.vm, n), self.build, lambda f: self.wrap(f).map(n),
                          self._options)
        self._children.append(child)  # CasADi does not keep Python callbacks alive
        return child
