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

__all__ = ["compile_function", "cache_dir", "compiler"]

FLAGS = ["-O1", "-fPIC", "-shared"]
_SCHEME = 3  # bump when the generated code changes for the same Function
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


def compile_function(fun, companions=(), options=None, stats=None):
    """Return ``fun`` compiled to C, loaded once as a CasADi external, or ``fun`` itself.

    Parameters
    ----------
    fun : casadi.Function
        An SX Function.
    companions : sequence of casadi.Function, optional
        SX Functions compiled into the same library, e.g. ``jac_<name>`` (CasADi's naming),
        which the external then uses for its Jacobian instead of differences.
    options : dict, optional
        Options of the loaded external (``enable_fd``, ``is_diff_in``, ...).
    stats : dict, optional
        Filled with ``compile_s`` (0 when the cache had it), ``cached`` and ``compiled``
        (bool) and ``library`` (its path, or None).

    Returns
    -------
    casadi.Function
        The external (``fun`` on CasADi's virtual machine without a compiler).
    """
    stats = {} if stats is None else stats
    stats.update(compile_s=0.0, cached=False, compiled=False, library=None)
    options = dict(options or {})
    cc = compiler()
    if cc is None:
        _say("nocc", "no C compiler found (or FLEXARM_CODEGEN=0): running on CasADi's virtual "
                     "machine, slower but the same numbers.")
        return fun
    key = hashlib.sha256()
    for f in (fun, *companions):
        key.update(f.serialize().encode())
    key.update(repr((_SCHEME, FLAGS, ca.__version__, cc)).encode())
    name = fun.name()
    lib = cache_dir() / f"{name}-{key.hexdigest()[:20]}.so"
    if lib.exists():
        stats.update(cached=True, compiled=True, library=str(lib))
        return ca.external(name, str(lib), options)
    lib.parent.mkdir(parents=True, exist_ok=True)
    _say(f"compile-{lib.name}", f"compiling {name} to C once (cached in {lib.parent}).")
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / f"{name}.c"
        gen = ca.CodeGenerator(src.name, {"with_header": False})
        gen.add(fun)
        for f in companions:
            gen.add(f)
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
    stats.update(compile_s=time.perf_counter() - start, compiled=True, library=str(lib))
    return ca.external(name, str(lib), options)
