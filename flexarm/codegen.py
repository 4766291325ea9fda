"""Optional code generation: CasADi Functions compiled to C, cached on disk.

Compiled code is an accelerator, never a requirement (design §3): where no C compiler is
found, or ``FLEXARM_CODEGEN=0`` is set, the Function runs on CasADi's virtual machine and
flexarm says so once. A compiled library is cached under ``FLEXARM_CACHE`` (default
``~/.cache/flexarm``), keyed by the Function's serialised form, the compiler flags and the
CasADi version, so the compilation is paid once per model and machine.
"""

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca

__all__ = ["compile_function", "cache_dir", "compiler", "last_library"]

FLAGS = ["-O1", "-fPIC", "-shared"]
_SCHEME = 2  # bump when the generated code changes for the same Function
_warned = set()
_libraries = {}  # Function name -> the library it was last loaded from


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


def _jacobian(fun):
    """``fun``'s Jacobian under CasADi's naming (found by ``external``), with common
    subexpressions eliminated: about half the operations of ``fun.jacobian()`` here."""
    ins = fun.sx_in()
    outs = fun.call(ins)
    nominal = [ca.SX.sym(f"out_{n}", o.sparsity()) for n, o in zip(fun.name_out(), outs)]
    blocks, names = [], []
    for o, oname in zip(outs, fun.name_out()):
        for i, iname in zip(ins, fun.name_in()):
            blocks.append(ca.jacobian(o, i))
            names.append(f"jac_{oname}_{iname}")
    return ca.Function(f"jac_{fun.name()}", ins + nominal, blocks,
                       fun.name_in() + [f"out_{n}" for n in fun.name_out()], names, {"cse": True})


def compile_function(fun, with_jacobian=False, stats=None):
    """Return ``fun`` compiled to C (and its Jacobian, for integrators), or ``fun`` itself.

    Parameters
    ----------
    fun : casadi.Function
        An SX Function.
    with_jacobian : bool
        Also compile ``fun.jacobian()``, which CasADi's integrators call for Newton steps.
    stats : dict, optional
        Filled with ``compile_s`` (0 when the cache had it) and ``cached`` (bool).
    """
    stats = {} if stats is None else stats
    stats.update(compile_s=0.0, cached=False, compiled=False)
    cc = compiler()
    if cc is None:
        _say("nocc", "no C compiler found (or FLEXARM_CODEGEN=0): running on CasADi's virtual "
                     "machine, slower but the same numbers.")
        return fun
    key = hashlib.sha256()
    key.update(fun.serialize().encode())
    key.update(repr((_SCHEME, FLAGS, with_jacobian, ca.__version__, cc)).encode())
    name = fun.name()
    lib = cache_dir() / f"{name}-{key.hexdigest()[:20]}.so"
    if lib.exists():
        stats.update(cached=True, compiled=True)
        _libraries[name] = str(lib)
        return ca.external(name, str(lib))
    lib.parent.mkdir(parents=True, exist_ok=True)
    _say(f"compile-{lib.name}", f"compiling {name} to C once (cached in {lib.parent}).")
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / f"{name}.c"
        gen = ca.CodeGenerator(src.name, {"with_header": False})
        gen.add(fun)
        if with_jacobian:
            gen.add(_jacobian(fun))
        gen.generate(tmp + os.sep)
        out = Path(tmp) / "lib.so"
        try:
            subprocess.run([cc, *FLAGS, str(src), "-o", str(out)], check=True,
                           capture_output=True, text=True)
        except (subprocess.CalledProcessError, OSError) as exc:
            detail = getattr(exc, "stderr", "") or str(exc)
            _say("ccfail", f"compiling {name} failed ({detail.strip()[:200]}); running on "
                           "CasADi's virtual machine.")
            return fun
        tmp_lib = lib.with_suffix(f".{os.getpid()}.tmp")
        shutil.copyfile(out, tmp_lib)
        os.replace(tmp_lib, lib)
    stats.update(compile_s=time.perf_counter() - start, compiled=True)
    _libraries[name] = str(lib)
    return ca.external(name, str(lib))


def last_library(name):
    """Path of the compiled library a Function of this name was loaded from."""
    return _libraries[name]
