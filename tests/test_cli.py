"""The command line: JSON contracts, and bad input as one sentence without a traceback."""

import json

import numpy as np
import pytest
from cli_runner import run_cli


run = run_cli  # in this process: the tests' models and compiled functions are shared


def test_help_lists_subcommands():
    out = run("--help")
    assert out.returncode == 0
    for cmd in ("fk", "modes", "demo"):
        assert cmd in out.stdout


@pytest.mark.parametrize("model,q", [
    ("spherical_rrp", [0.3, 0.5, 0.4, 0.01, 0, 0, 0, 0.001, 0]),
    ("two_link_flexible", [0.1, 0.2] + [0.0] * 8),
    ("revolute_prismatic", [0.1, 0.2] + [0.0] * 12),
])
def test_fk_json(model, q):
    out = run("fk", "--model", model, "--q", *map(str, q), "--json")
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    tip = np.array(data["tip"])
    assert tip.shape == (4, 4)
    assert np.allclose(tip[3], [0, 0, 0, 1])
    assert "0" in data["frames"] and all(np.array(v).shape == (4, 4) for v in data["frames"].values())


def test_fk_spherical_tip_is_frame_4():
    out = run("fk", "--q", "0", "0", "0.4", "0", "0", "0", "0", "0", "0", "--json")
    data = json.loads(out.stdout)
    assert data["tip"] == data["frames"]["4"]
    assert data["tip"][0][3] == pytest.approx(0.533 + 0.4)


@pytest.mark.parametrize("args,needle", [
    (("fk", "--q", "1", "2"), "must have 9 entries"),
    (("fk", "--model", "nowhere.toml"), "does not exist"),
    (("fk", "--q", "0", "0", "0.9", "0", "0", "0", "0", "0", "0"), "outside the stroke"),
    (("modes", "--set", "payload.colour=1"), "unknown override key"),
    (("modes", "--set", "link3.E=-1"), "'link3.E' must be a positive number"),
    (("modes", "--set", "novalue"), "KEY=VALUE"),
])
def test_bad_input_is_one_sentence(args, needle):
    out = run(*args)
    assert out.returncode != 0
    assert "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], out.stderr


def test_modes_json_with_override():
    out = run("modes", "--q", "0", "0", "0.4", "0", "0", "0", "0", "0", "0", "--json",
              "--set", "payload.offset=[-0.0707,-0.0707,0]")
    assert out.returncode == 0, out.stderr
    f = json.loads(out.stdout)["frequencies_hz"]
    assert len(f) == 6 and all(a <= b for a, b in zip(f, f[1:]))


def test_demo_writes_a_png(tmp_path):
    out = run("demo", "--out", str(tmp_path))
    assert out.returncode == 0, out.stderr
    png = tmp_path / "spherical_rrp_shapes.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


SMALL = ("--set", "link3.modes.bending=1", "--set", "link3.modes.torsion=1")


@pytest.mark.slow
def test_cli_optimize_json_files_and_exit_status(tmp_path):
    """The paper's PTP on a one-mode arm, coarse grid (N = 10, 1 s): the JSON contract, the
    files, and an exit status that follows the verdict. The coarse replay disagrees with the
    NLP (the tip's error is a fifth of its peak, verify's tolerance a tenth), so the result
    must not stand: best_iterate.npz, marked so, and no trajectory.npz."""
    out = run("optimize", *SMALL, "--T", "1.0", "--N", "10", "--out", str(tmp_path), "--json")
    assert "Traceback" not in out.stderr
    data = json.loads(out.stdout)
    for key in ("status", "T", "solve_s", "nlp_iterations", "residual_tip", "lqi_residual_tip"):
        assert key in data, key
    assert set(data["residual_tip"]) == set(data["lqi_residual_tip"]) == {"u", "v", "phi"}
    assert data["T"] == 1.0 and data["nlp_iterations"] > 0
    assert (out.returncode == 0) == (data["status"] == "ok")
    assert data["status"] == "failed" and "differs from the NLP" in data["message"]
    with np.load(tmp_path / "best_iterate.npz") as f:
        meta = json.loads(str(f["metadata"]))
    assert "not a solution" in meta["warning"] and "casadi" in meta["versions"]
    assert not (tmp_path / "trajectory.npz").exists()
    for name in ("tip.png", "residual.png", "joints.png"):
        assert (tmp_path / name).read_bytes()[:4] == b"\x89PNG"
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["parameters"][0]["name"] == "spherical_rrp" and summary["N"] == 10
    assert "| LQI step |" in (tmp_path / "comparison.md").read_text()


@pytest.mark.slow
def test_cli_optimize_offset_from_the_centred_solution(tmp_path):
    """--warm-start payload.offset=[0,0,0] solves the centred problem first and starts the
    offset one from it; the summary says so and the run completes with the JSON contract."""
    out = run("optimize", *SMALL, "--T", "1.0", "--N", "10", "--offset", "0", "-0.05", "0",
              "--warm-start", "payload.offset=[0,0,0]", "--out", str(tmp_path), "--json")
    assert "Traceback" not in out.stderr
    data = json.loads(out.stdout)
    assert data["nlp_iterations"] > 0 and data["status"] in ("ok", "failed")
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["warm_start"] == {"payload.offset": [0, 0, 0]}
    assert summary["overrides"]["payload.offset"] == [0.0, -0.05, 0.0]


@pytest.mark.slow
def test_cli_optimize_closed_loop_robust_json_has_one_case_per_payload(tmp_path):
    """Two payloads, the LQI inside the NLP (T / N = 16.7 ms, a stable sampling; the short
    0.6-s move and 0.2-s hold keep it to a minute): today's keys plus one ``cases`` entry per
    payload with its own replay's residual; the summary records the closed loop."""
    out = run("optimize", *SMALL, "--T", "0.6", "--N", "36", "--hold", "0.2", "--offset", "0",
              "0", "0", "--offset", "0", "-0.05", "0", "--closed-loop", "--loop", "sampled",
              "--out", str(tmp_path), "--json")
    assert "Traceback" not in out.stderr
    data = json.loads(out.stdout)
    for key in ("status", "T", "solve_s", "nlp_iterations", "residual_tip", "lqi_residual_tip"):
        assert key in data, key
    assert data["closed_loop"] and data["loop"] == "sampled" and len(data["cases"]) == 2
    assert data["end_rest"] == "nominal"
    assert [c["overrides"]["payload.offset"] for c in data["cases"]] == [[0, 0, 0], [0, -0.05, 0]]
    assert all(set(c["residual_tip"]) == {"u", "v", "phi"} for c in data["cases"])
    assert json.loads((tmp_path / "summary.json").read_text())["closed_loop"] is True


@pytest.mark.parametrize("args,needle", [
    (("--T", "-1"), "--T must be a positive"),
    (("--T", "soon"), "--T takes seconds or 'free'"),
    (("--T", "free"), "needs a time weight"),
    (("--objective", "comfort=1"), "--objective takes NAME=WEIGHT"),
    (("--objective", "effort=-1"), "finite number >= 0"),
    (("--tau-max", "1", "2"), "--tau-max needs 3 positive numbers"),
    (("--N", "1"), "--N must be at least 2"),
    (("--robust", "best"), "--robust takes 'mean' or 'worst'"),
    (("--offset", "0", "0", "0", "--offset", "0", "-0.05", "0", "--closed-loop", "--N", "10"),
     "unstable on the linearisation"),
    (("--set", "link3.length=-1"), "'link3.length' must be a positive number"),
    (("--loop", "continuous"), "it needs --closed-loop"),
    (("--loop", "digital"), "--loop takes one of 'sampled', 'continuous'"),
    (("--end-rest", "held"), "it needs --closed-loop"),
    (("--end-rest", "some"), "--end-rest takes one of 'nominal', 'held', 'all'"),
])
def test_cli_optimize_bad_input(args, needle, tmp_path):
    out = run("optimize", *args, "--out", str(tmp_path))
    assert out.returncode == 2 and "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], out.stderr
