#!/usr/bin/env python3
"""Bootstrap and run flexarm's two jobs on a machine with nothing but Python 3.11+.

    python3 run.py main    # the main job: the paper's manoeuvre and figures, in results/
    python3 run.py test    # the test suite

It creates a local virtual environment in .venv (once), installs flexarm into it with its test
extra, and runs the job there. Any further arguments go to the job (pytest or the script).
"""

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = ROOT / ".venv"
BIN = VENV / ("Scripts" if os.name == "nt" else "bin")
PY = BIN / ("python.exe" if os.name == "nt" else "python")


def ensure_environment():
    if sys.version_info < (3, 11):
        sys.exit("flexarm needs Python 3.11 or newer.")
    if not PY.exists():
        print("run.py: creating .venv", flush=True)
        venv.EnvBuilder(with_pip=True).create(VENV)
    stamp = VENV / ".flexarm-installed"
    digest = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()
    if not stamp.exists() or stamp.read_text() != digest:
        print("run.py: installing flexarm and its dependencies into .venv", flush=True)
        subprocess.check_call([str(PY), "-m", "pip", "install", "--quiet", "--upgrade", "pip"])
        subprocess.check_call([str(PY), "-m", "pip", "install", "--quiet", "-e", f"{ROOT}[test]"])
        stamp.write_text(digest)


def main():
    job = sys.argv[1] if len(sys.argv) > 1 else ""
    rest = sys.argv[2:]
    if job not in ("main", "test"):
        sys.exit("usage: python3 run.py main|test [arguments]")
    ensure_environment()
    if job == "test":
        cmd = [str(PY), "-m", "pytest", *rest]
    else:
        main_job = ROOT / "scripts" / "reproduce_paper.py"
        if main_job.exists():
            cmd = [str(PY), str(main_job), *rest]
        else:
            cmd = [str(BIN / "flexarm"), "demo", *rest]
    sys.exit(subprocess.call(cmd, cwd=ROOT))


if __name__ == "__main__":
    main()
