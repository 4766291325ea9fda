"""Every Python snippet of the README runs as written, in order, in one namespace (the later
ones use the names the earlier ones define, as a reader would)."""

import os
import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parent.parent / "README.md"


def python_blocks():
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_the_readme_keeps_its_two_commands():
    text = README.read_text()
    assert "python3 run.py main" in text and "python3 run.py test" in text
    assert len(python_blocks()) >= 3


@pytest.mark.slow
def test_every_python_block_of_the_readme_runs(tmp_path):
    """Runs in a scratch folder (the snippets write files): a 3-s LQI run, a one-mode
    optimisation at N = 30 and a four-case sweep."""
    namespace = {"__name__": "readme"}
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        for k, block in enumerate(python_blocks()):
            exec(compile(block, f"README.md python block {k + 1}", "exec"), namespace)
    finally:
        os.chdir(cwd)
    assert namespace["res"].status == "ok" and namespace["traj"].iterations > 0
    assert namespace["check"].status in ("ok", "failed")
    assert [row["status"] for row in namespace["rows"]] == ["ok"] * 4


def test_the_main_job_runs_and_every_statement_of_the_paper_holds(tmp_path):
    """The README's first command runs scripts/reproduce_paper.py (run.py main): it writes
    its figures and report and exits 0 only when every checked statement of the paper's
    section 5 holds (1 when one does not, 2 for bad input). Without the animations, which
    only take time."""
    import subprocess
    import sys

    script = README.parent / "scripts" / "reproduce_paper.py"
    done = subprocess.run([sys.executable, str(script), "--out", str(tmp_path),
                           "--no-animation"], capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, (done.stdout[-1500:], done.stderr[-1500:])
    report = (tmp_path / "report.md").read_text()
    assert "| centred | ok |" in report and "| offset | ok |" in report
    for name in ("tip_both.png", "joints.png", "centred.npz", "offset.npz"):
        assert (tmp_path / name).exists(), name
