"""A first run from an empty compile cache (flexarm.runtime.codegen, background builds): it
solves while the per-point derivatives compile in a detached builder, reaches the optimum a
warm run reaches, and leaves a complete cache that the next run loads; a killed builder
leaves no library a later run could load. No timings: speed is measured in scripts/bench.py.
"""

import json
import os
import signal
import subprocess
import sys
import time

import casadi as ca
import numpy as np
import pytest

from flexarm.runtime import codegen

HAVE_CC = codegen.compiler() is not None

# the rigid planar R-P arm at N = 34: 102 collocation points, so the NLP takes the compiled
# per-point derivatives (derivatives.COMPILE_FROM_POINTS), which compile in seconds
OPTIMIZE = ["optimize", "--model", "planar_rp", "--set", "link2.modes.bending=0", "--N", "34",
            "--json"]


def _optimize(cache, out, codegen_on=True):
    env = dict(os.environ, FLEXARM_CACHE=str(cache), FLEXARM_CODEGEN="1" if codegen_on else "0")
    done = subprocess.run([sys.executable, "-m", "flexarm.cli", *OPTIMIZE, "--out", str(out)],
                          capture_output=True, text=True, env=env, timeout=900)
    assert done.returncode == 0, done.stderr[-2000:]
    summary = json.loads(done.stdout)
    with np.load(out / "trajectory.npz") as traj:
        return summary, traj["tau"].copy(), done.stderr


def _wait_for_locks(cache, timeout=900):
    """The builders are detached from the CLI that started them: wait for their locks."""
    deadline = time.monotonic() + timeout
    while list(cache.glob("*.lock")):
        assert time.monotonic() < deadline, "a background build did not end"
        time.sleep(0.5)


@pytest.mark.slow
def test_a_cold_first_run_reaches_the_warm_runs_optimum_and_leaves_the_cache_complete(
        tmp_path):
    """From an empty cache the CLI solves on CasADi's VM while the derivatives build in the
    background, switching to each library when it appears; from the cache it left, a warm
    run loads them without compiling; with FLEXARM_CODEGEN=0 everything runs on the VM.
    Oracle: the three optimal inputs agree. VM, -O0 and the plain flags give the same
    values to the bit (no contraction, no reassociation), so IPOPT takes the same path in
    each: the inputs must agree to 1e-12 of their peak, the last bits; a run that saw other
    numbers would take another path and agree only to IPOPT's tolerance (1e-8 relative),
    which this tolerance tells apart."""
    cold_cache, vm_cache = tmp_path / "cold", tmp_path / "vm"
    cold, tau_cold, err_cold = _optimize(cold_cache, tmp_path / "out_cold")
    assert cold["status"] == "ok", cold["message"]
    if HAVE_CC:
        assert "in the background" in err_cold
        _wait_for_locks(cold_cache)
        libraries = sorted(p.name for p in cold_cache.glob("*.so"))
        for name in ("planar_rp_point_jac", "planar_rp_point_hess", "planar_rp_implicit"):
            # the quick (-O0) library and the plain one, both whole
            built = [lib for lib in libraries if lib.startswith(name + "-")]
            assert len(built) == 2, libraries
            for lib in built:
                ca.external(name, str(cold_cache / lib))  # loadable
        assert not list(cold_cache.glob(".build-*")) and not list(cold_cache.glob("*.tmp"))
    warm, tau_warm, err_warm = _optimize(cold_cache, tmp_path / "out_warm")
    assert "compiling" not in err_warm  # everything came from the cache
    vm, tau_vm, _ = _optimize(vm_cache, tmp_path / "out_vm", codegen_on=False)
    assert not vm_cache.exists() or not list(vm_cache.glob("*.so"))
    peak = np.abs(tau_warm).max()
    assert peak > 0
    assert warm["nlp_iterations"] == cold["nlp_iterations"] == vm["nlp_iterations"]
    np.testing.assert_allclose(tau_cold, tau_warm, rtol=0, atol=1e-12 * peak)
    np.testing.assert_allclose(tau_vm, tau_warm, rtol=0, atol=1e-12 * peak)


def _fun(name):
    x = ca.SX.sym("x", 3)
    return ca.Function(name, [x], [ca.vertcat(ca.sin(x[0]) * x[1], x[2] ** 3 + x[0])])


def test_a_background_build_switches_to_the_library_with_the_same_values(cache):
    """compile_function(background=True) from an empty cache returns a Switching Function
    (mapped as a whole) that evaluates on the VM until the builder has published the
    library, then on it; a second call finds the plain library and loads it. Oracle: the VM
    Function's values, to the bit (no contraction: the VM's operations in its order)."""
    fun = _fun("bg_switch")
    X = np.random.default_rng(3).normal(size=(3, 7))
    ref = np.array(fun.map(7)(X))
    out = codegen.compile_function(fun, background=True)
    if not HAVE_CC:
        assert out is fun
        return
    assert isinstance(out, codegen.Switching)
    mapped = out.map(7)
    assert isinstance(mapped, codegen.Switching)
    assert np.array_equal(np.array(mapped(X)), ref)
    assert codegen.wait_for_builds(300, cache)
    assert np.array_equal(np.array(mapped(X)), ref)
    assert mapped.compiled() is not None and mapped.compiled().name().startswith("map")
    stats = {}
    again = codegen.compile_function(fun, stats=stats, background=True)
    assert again.is_a("External") and stats["cached"] and "-Og" in stats["flags"]
    assert np.array_equal(np.array(again.map(7)(X)), ref)


def _hanging_compiler(tmp_path):
    """A compiler that builds with gcc, except when FLEXARM_TEST_HANG names a file: then it
    writes half a library to its output, touches that file and hangs."""
    script = tmp_path / "cc-hang"
    real = codegen.compiler()
    script.write_text(f"""#!/bin/sh
out=""
prev=""
for a in "$@"; do
  if [ "$prev" = "-o" ]; then out="$a"; fi
  prev="$a"
done
case "$out" in
  *probe.so) exec {real} "$@" ;;
esac
if [ -n "$FLEXARM_TEST_HANG" ]; then
  head -c 4096 /dev/urandom > "$out"
  echo $$ > "$FLEXARM_TEST_HANG.tmp"
  mv "$FLEXARM_TEST_HANG.tmp" "$FLEXARM_TEST_HANG"
  exec sleep 300
fi
exec {real} "$@"
""")
    script.chmod(0o755)
    return script


@pytest.mark.skipif(not HAVE_CC, reason="needs a C compiler (the builder under test runs one)")
def test_a_killed_builder_leaves_no_library_and_the_next_run_builds_again(
        cache, tmp_path, monkeypatch):
    """A builder killed outright (SIGKILL, mid-compile, with half a library written) leaves
    only a temporary file and a stale lock: no file under a library's name, so nothing a
    later run could load; the Switching Function stays on the VM; the next call finds the
    lock's process gone, builds again and loads the library. Oracle: the VM's values to the
    bit, and the cache's file names."""
    monkeypatch.setenv("CC", str(_hanging_compiler(tmp_path)))
    codegen._ACCEPTED.clear()
    started = tmp_path / "started"
    monkeypatch.setenv("FLEXARM_TEST_HANG", str(started))
    fun = _fun("bg_killed")
    X = np.random.default_rng(4).normal(size=(3, 5))
    ref = np.array(fun.map(5)(X))
    out = codegen.compile_function(fun, background=True)
    assert isinstance(out, codegen.Switching)
    deadline = time.monotonic() + 120
    while not started.exists():
        assert time.monotonic() < deadline
        time.sleep(0.05)
    (lock,) = cache.glob("*.lock")
    pid = int(lock.read_text())
    os.killpg(pid, signal.SIGKILL)  # the builder leads its own session: it and its compiler
    assert codegen.wait_for_builds(60, cache)
    assert not list(cache.glob("*.so"))  # half a library exists only under a temporary name
    assert list(cache.glob("*.tmp"))
    assert out.compiled() is None and np.array_equal(np.array(out.map(5)(X)), ref)
    monkeypatch.delenv("FLEXARM_TEST_HANG")
    again = codegen.compile_function(fun, background=True)  # the stale lock is replaced
    assert isinstance(again, codegen.Switching)
    assert codegen.wait_for_builds(300, cache)
    assert not lock.exists()
    libraries = list(cache.glob("*.so"))
    assert len(libraries) == 2  # -O0 and the plain flags
    assert np.array_equal(np.array(again.map(5)(X)), ref) and again.compiled() is not None
    assert np.array_equal(np.array(out.map(5)(X)), ref) and out.compiled() is not None


@pytest.mark.skipif(not HAVE_CC, reason="needs a C compiler (the builder under test runs one)")
def test_a_terminated_builder_ends_its_compiler_and_removes_its_files(
        cache, tmp_path, monkeypatch):
    """SIGTERM (what a shutdown sends) ends the builder mid-compile: it ends its compiler
    too, removes the half-written temporary, its build folder and its lock, and publishes
    nothing. Oracle: the compiler's process is gone and the cache holds no file but the
    build slots' (empty files, flocked only while a builder lives)."""
    monkeypatch.setenv("CC", str(_hanging_compiler(tmp_path)))
    codegen._ACCEPTED.clear()
    started = tmp_path / "started"
    monkeypatch.setenv("FLEXARM_TEST_HANG", str(started))
    out = codegen.compile_function(_fun("bg_terminated"), background=True)
    assert isinstance(out, codegen.Switching)
    deadline = time.monotonic() + 120
    while not started.exists():
        assert time.monotonic() < deadline
        time.sleep(0.05)
    compiler_pid = int(started.read_text())
    (lock,) = cache.glob("*.lock")
    os.kill(int(lock.read_text()), signal.SIGTERM)
    assert codegen.wait_for_builds(60, cache)
    with pytest.raises(ProcessLookupError):
        os.kill(compiler_pid, 0)
    assert sorted(p.name for p in cache.iterdir() if not p.name.startswith(".slot-")) == []
    assert out.compiled() is None


def test_a_build_ahead_returns_at_once_and_a_later_call_loads_its_library(cache):
    """compile_function(ahead=True) from an empty cache starts a detached builder and returns
    None; a later call for the same Function waits for that builder instead of compiling
    again and loads its library (cached, no compile time of its own). Oracle: the VM
    Function's values, to the bit."""
    fun = _fun("ahead_fun")
    X = np.random.default_rng(5).normal(size=(3, 4))
    assert codegen.compile_function(fun, ahead=True) is None
    if not HAVE_CC:
        return
    assert list(codegen.cache_dir().glob("ahead_fun-*.lock"))  # the builder holds its lock
    stats = {}
    lib = codegen.compile_function(fun, stats=stats)
    assert lib.is_a("External") and stats["cached"] and stats["compile_s"] == 0.0
    assert np.array_equal(np.array(lib.map(4)(X)), np.array(fun.map(4)(X)))
    assert codegen.wait_for_builds(60, cache)  # it publishes its library, then ends
    assert not list(codegen.cache_dir().glob("*.lock"))
    assert codegen.compile_function(fun, ahead=True).is_a("External")  # cached: loaded


def test_a_library_built_with_common_subexpressions_eliminated_equals_the_vm_to_the_bit(cache):
    """cse=True builds the library from the Function with its common subexpressions
    eliminated (in the background builder here) while the caller evaluates the Function as
    given: a subexpression computed once or twice is the same number, so the values agree to
    the bit. Oracle: the Function without elimination on the VM, on a Function whose
    repeated subexpression the elimination merges (fewer instructions)."""
    x = ca.SX.sym("x", 3)
    rep = lambda: ca.sin(x[0] * x[1]) + ca.exp(x[2])  # noqa: E731, built twice
    fun = ca.Function("cse_fun", [x], [ca.vertcat(rep() * x[0], rep() / (1 + x[1] ** 2))])
    merged = ca.Function("cse_fun", [x], fun.call([x]), {"cse": True})
    assert merged.n_instructions() < fun.n_instructions()
    X = np.random.default_rng(7).normal(size=(3, 6))
    out = codegen.compile_function(fun, background=True, cse=True)
    if not HAVE_CC:
        return
    assert codegen.wait_for_builds(300, cache)
    lib = codegen.compile_function(fun, background=True, cse=True)
    assert lib.is_a("External")
    assert np.array_equal(np.array(lib.map(6)(X)), np.array(fun.map(6)(X)))
    assert np.array_equal(np.array(out.map(6)(X)), np.array(fun.map(6)(X)))


def test_the_vms_map_over_every_core_equals_the_serial_map_to_the_bit():
    """vm_map spreads the points over the cores (CasADi's thread map); each point is
    evaluated on its own, so the values are the serial map's to the bit. Oracle: the serial
    map on 50 random points."""
    fun = _fun("vm_map_fun")
    X = np.random.default_rng(11).normal(size=(3, 50))
    assert np.array_equal(np.array(codegen.vm_map(fun, 50)(X)), np.array(fun.map(50)(X)))


def test_a_builder_lowers_its_own_and_its_sessions_priority():
    """The builder leads its own session, which Linux's autogroups weigh as a whole against
    the caller's: it lowers its process's niceness and, where autogroups exist, its
    session's. Oracle: os.nice(0) and /proc/self/autogroup of a process that called it (a
    new session of its own, as a builder's)."""
    from flexarm.runtime import _build_worker

    code = ("import os, sys; sys.path.insert(0, sys.argv[1]); import _build_worker as w; "
            "w._nice(7); g = '/proc/self/autogroup'; "
            "print(os.nice(0), open(g).read().split()[-1] if os.path.exists(g) else 7)")
    done = subprocess.run([sys.executable, "-I", "-c", code,
                           os.path.dirname(_build_worker.__file__)], capture_output=True,
                          text=True, start_new_session=True, check=True)
    assert done.stdout.split() == ["7", "7"]


def test_a_hot_function_built_ahead_is_there_with_the_plain_flags_first(cache):
    """A hot Function (fast=True) built ahead gets the plain flags first (a fraction of
    -O3's compile time, for the run that asked) and its preferred ones after, niced: the
    later call loads whichever is there first, and once the builder has ended the fast
    library is what the next call loads. Oracle: the VM Function's values (the plain
    library's to the bit; the fast one's to rounding, it may contract)."""
    fun = _fun("ahead_hot")
    X = np.random.default_rng(13).normal(size=(3, 5))
    assert codegen.compile_function(fun, fast=True, ahead=True) is None
    if not HAVE_CC:
        return
    stats = {}
    first = codegen.compile_function(fun, stats=stats, fast=True)
    assert stats["cached"] and first.is_a("External")
    assert np.allclose(np.array(first.map(5)(X)), np.array(fun.map(5)(X)), rtol=1e-14)
    assert codegen.wait_for_builds(300, cache)
    again = {}
    codegen.compile_function(fun, stats=again, fast=True)
    assert "-O3" in again["flags"]
    assert len(list(codegen.cache_dir().glob("ahead_hot-*.so"))) == 2


def test_builds_for_the_next_runs_take_the_caches_one_slot_in_turn(tmp_path):
    """A stage that builds for the next runs (niced to LATER) first takes the cache's one
    build slot, so that a first run of many models does not run all their compilers at
    once. Oracle: while another process holds the slot a second taker waits (and gives up
    after its timeout here); once that process has ended (the flock goes with it, however
    it ends) the slot is free."""
    from flexarm.runtime import _build_worker

    holder = subprocess.Popen(
        [sys.executable, "-I", "-c", "import sys, time; sys.path.insert(0, sys.argv[1]); "
         "import _build_worker as w; fh = w._slot(sys.argv[2]); print('held', flush=True); "
         "time.sleep(60)", os.path.dirname(_build_worker.__file__), str(tmp_path)],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert _build_worker._slot(str(tmp_path), timeout=1.0) is None
    finally:
        holder.kill()
        holder.wait()
    fh = _build_worker._slot(str(tmp_path), timeout=5.0)
    assert fh is not None
    fh.close()


def test_a_quick_compile_loads_its_o0_library_at_once_and_the_plain_one_later(cache):
    """compile_function(quick=True) from an empty cache compiles at -O0 before it returns
    (a loaded library, not the VM) and leaves the plain build to a detached builder; the
    next call loads the plain library. Oracle: the VM Function's values, to the bit in both
    (no contraction at either level), and the flags each call reports."""
    fun = _fun("quick_now")
    X = np.random.default_rng(5).normal(size=(3, 6))
    ref = np.array(fun.map(6)(X))
    stats = {}
    now = codegen.compile_function(fun, stats=stats, quick=True)
    if not HAVE_CC:
        assert now is fun
        return
    assert now.is_a("External") and stats["flags"] == " ".join(codegen.QUICK_FLAGS)
    assert np.array_equal(np.array(now.map(6)(X)), ref)
    assert codegen.wait_for_builds(300, cache)
    later = {}
    plain = codegen.compile_function(fun, stats=later, quick=True)
    assert plain.is_a("External") and later["cached"] and "-Og" in later["flags"]
    assert np.array_equal(np.array(plain.map(6)(X)), ref)
