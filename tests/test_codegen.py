"""Compiled code (flexarm.codegen): the flags a Function is built with, the fallback when the
compiler refuses the CPU-specific ones, and the cache keyed by them. Tiny SX Functions: the
flag logic is under test, the compile takes a fraction of a second. Without a C compiler
these tests check the fallback instead (the Function runs on CasADi's VM), never skip."""

import importlib
import os
import shutil
import stat

import casadi as ca
import numpy as np
import pytest

codegen = importlib.import_module("flexarm.codegen")

HAVE_CC = codegen.compiler() is not None


def _fun(name="tiny"):
    x = ca.SX.sym("x", 3)
    return ca.Function(name, [x], [ca.vertcat(ca.sin(x[0]) * x[1], x[2] ** 3 + x[0])])


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("FLEXARM_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def test_a_small_hot_function_is_built_for_this_cpu_and_gives_the_same_numbers(cache):
    """fast=True below FAST_LIMIT: FAST_FLAGS, another library than the portable build, and
    the same values to rounding (FMA contraction changes the last bits only: 1e-14)."""
    fun = _fun()
    fast_stats, plain_stats = {}, {}
    fast = codegen.compile_function(fun, stats=fast_stats, fast=True)
    plain = codegen.compile_function(fun, stats=plain_stats)
    if not HAVE_CC:
        assert fast is fun and plain is fun and not fast_stats["compiled"]
        return
    assert fast_stats["flags"] == " ".join(codegen.FAST_FLAGS)
    assert plain_stats["flags"] == " ".join(codegen.FLAGS)
    assert fast_stats["library"] != plain_stats["library"]
    x = np.array([0.3, -1.2, 2.5])
    ref = np.array(fun(x)).ravel()
    for f in (fast, plain):
        assert np.allclose(np.array(f(x)).ravel(), ref, rtol=1e-14, atol=0)


def test_a_large_function_keeps_the_portable_flags(cache, monkeypatch):
    """Above FAST_LIMIT instructions gcc -O3's time grows steeply (the (8,8) ODE: 828 s
    against 92 s at -O1), so fast=True falls back to FLAGS."""
    fun = _fun("large")
    monkeypatch.setattr(codegen, "FAST_LIMIT", fun.n_instructions() - 1)
    stats = {}
    codegen.compile_function(fun, stats=stats, fast=True)
    assert stats["flags"] == (" ".join(codegen.FLAGS) if HAVE_CC else None)


def test_the_fast_flags_follow_the_largest_piece_not_the_total(cache, monkeypatch):
    """gcc's time grows with one C function's size, not with their number: an MX Function
    composed of SX pieces each at most FAST_LIMIT gets FAST_FLAGS although their total is
    larger, and keeps FLAGS when one piece is larger (the counts are CasADi's own)."""
    small, other = _fun("piece_a"), _fun("piece_b")
    x = ca.MX.sym("x", 3)
    composed = ca.Function("composed", [x], [small(x) + other(2 * x)])
    sizes = [small.n_instructions(), other.n_instructions()]
    assert codegen.largest_piece([composed]) == max(sizes)
    monkeypatch.setattr(codegen, "FAST_LIMIT", max(sizes))  # below the total of both
    assert sum(sizes) > codegen.FAST_LIMIT
    stats = {}
    out = codegen.compile_function(composed, stats=stats, fast=True)
    assert stats["flags"] == (" ".join(codegen.FAST_FLAGS) if HAVE_CC else None)
    v = np.array([0.3, -1.2, 2.5])
    assert np.allclose(np.array(out(v)).ravel(), np.array(composed(v)).ravel(), rtol=1e-14,
                       atol=0)
    monkeypatch.setattr(codegen, "FAST_LIMIT", max(sizes) - 1)
    stats = {}
    codegen.compile_function(composed, stats=stats, fast=True)
    assert stats["flags"] == (" ".join(codegen.FLAGS) if HAVE_CC else None)


def test_a_compiler_that_refuses_the_cpu_flags_gets_the_portable_ones(cache, tmp_path,
                                                                        monkeypatch):
    """A C compiler without -march=native (a wrapper that refuses it here): the Function is
    still compiled, with FLAGS, and nothing is said about a failure."""
    gcc = shutil.which("gcc") or shutil.which("cc")
    wrapper = tmp_path / "cc"
    wrapper.write_text(f'#!/bin/sh\nfor a in "$@"; do [ "$a" = "-march=native" ] && exit 1; '
                       f'done\nexec {gcc or "false"} "$@"\n')
    wrapper.chmod(wrapper.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setenv("CC", str(wrapper))
    stats = {}
    fun = _fun("refused")
    out = codegen.compile_function(fun, stats=stats, fast=True)
    if gcc is None:  # no compiler behind the wrapper: the VM, as without one
        assert out is fun and not stats["compiled"]
        return
    assert stats["compiled"] and stats["flags"] == " ".join(codegen.FLAGS)
    assert out.is_a("External")
    assert os.path.exists(stats["library"])
