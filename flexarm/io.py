"""Atomic file writing, and the provenance every result file records."""

import contextlib
import os
import platform
import tempfile
from pathlib import Path

from .errors import OutputError

__all__ = ["atomic_path", "write_text_atomic", "versions", "ensure_dir"]


def ensure_dir(path):
    """Create a folder (and parents); a clear error if it cannot be written."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"cannot create the output folder {path} ({exc.strerror}).") from None
    if not os.access(path, os.W_OK):
        raise OutputError(f"the output folder {path} is not writable.")
    return path


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path``; on success it replaces ``path`` atomically.

    A failure leaves any earlier file at ``path`` untouched and removes the temporary.
    """
    path = Path(path)
    ensure_dir(path.parent)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.tmp.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield tmp
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; results are ordinary files
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_text_atomic(path, text):
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text)
    return path


def versions():
    """Versions of flexarm, Python and the numerical packages that produced a result."""
    import casadi
    import numpy
    import scipy

    from . import __version__

    out = {"flexarm": __version__, "python": platform.python_version(),
           "casadi": casadi.__version__, "numpy": numpy.__version__, "scipy": scipy.__version__}
    try:
        import control

        out["control"] = control.__version__
    except ImportError:  # pragma: no cover - a declared dependency
        pass
    return out
