#!/usr/bin/env python3
"""Reproduce the reference paper's section 5: the LQI PTP manoeuvre of the flexible spherical
arm with the payload at its mass centre and offset, figures and a checked report.

    python3 scripts/reproduce_paper.py [--out results/paper] [--integrator cvodes|idas]

Writes, into the output folder: centred.npz / offset.npz (histories with parameters,
controller and versions), tip_both.png (Figs. 7-12 overlaid on equal axes), tip_centred.png
and tip_offset.png (each on its own scale), joints.png, arm_centred.gif, arm_offset.gif, and
report.md, which checks each statement of the paper's section 5 against the numbers.
Exit status 0 when every statement holds, 1 otherwise, 2 for bad input.
"""

import argparse
import sys

import numpy as np

from flexarm import FlexarmError
from flexarm.runtime.io import ensure_dir, versions, write_text_atomic
from flexarm.studies.paper import check_statements, report_markdown
from flexarm.studies.plots import animate_arm, plot_joints_and_inputs, plot_tip_histories
from flexarm.studies.ptp import run_ptp
from flexarm.modeling.outputs import tip_deformation

OFFSET = [-0.0707, -0.0707, 0.0]  # payload mass centre in frame {4}, m (paper section 5)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/paper")
    parser.add_argument("--integrator", choices=("cvodes", "idas"), default="cvodes")
    parser.add_argument("--no-animation", action="store_true")
    args = parser.parse_args(argv)
    try:
        out = ensure_dir(args.out)
        runs, models = {}, {}
        for label, overrides in (("centred", {}), ("offset", {"payload.offset": OFFSET})):
            model, ctrl, res = run_ptp("spherical_rrp", "lqi_paper", overrides,
                                       integrator=args.integrator)
            res.save(out / f"{label}.npz")
            runs[label], models[label] = res, model
            print(f"{label}: {res.status}, simulated 5 s in {res.wall_s:.3f} s "
                  f"({res.stats['nsteps']} steps)", flush=True)
    except FlexarmError as exc:
        print(f"reproduce_paper: error: {exc}", file=sys.stderr)
        return 2
    names = {"centred": "payload at its mass centre", "offset": "payload offset (-0.0707, -0.0707, 0) m"}
    plot_tip_histories({names[k]: v for k, v in runs.items()}, out / "tip_both.png",
                       title="Tip deformation during the PTP (paper Figs. 7-12)")
    for k, v in runs.items():
        plot_tip_histories({names[k]: v}, out / f"tip_{k}.png", title=f"Tip deformation, {names[k]}")
    plot_joints_and_inputs({names[k]: v for k, v in runs.items()}, out / "joints.png")
    if not args.no_animation:
        for k, v in runs.items():
            animate_arm(models[k], v, out / f"arm_{k}.gif")
    target = np.zeros(models["offset"].nq)
    target[:3] = ctrl.target_q[:3]
    static = {k: float(v) for k, v in
              tip_deformation(models["offset"], models["offset"].static_equilibrium(target)).items()}
    rows = check_statements(runs["centred"], runs["offset"], static)
    table = ["| case | status | wall s | steps | peak u mm | peak v mm | peak phi mrad | "
             "final u mm | final v mm | final phi mrad |", "|---|---|---|---|---|---|---|---|---|---|"]
    for k, r in runs.items():
        s = r.summary()
        table.append(f"| {k} | {r.status} | {r.wall_s:.3f} | {r.stats['nsteps']} | "
                     f"{1e3 * s['peak_tip_u_m']:.3f} | {1e3 * s['peak_tip_v_m']:.3f} | "
                     f"{1e3 * s['peak_tip_phi_rad']:.4f} | {1e3 * s['final_tip_u_m']:.4f} | "
                     f"{1e3 * s['final_tip_v_m']:.4f} | {1e3 * s['final_tip_phi_rad']:.4g} |")
    header = ("# The paper's section 5, reproduced\n\nLQI (eq. 32) designed on the linearised rigid "
              "model at the target, applied to the full nonlinear flexible model; PTP (0, 0, 0.2 m) "
              f"-> (90 deg, 60 deg, 0.6 m) in 5 s, {args.integrator.upper()} at rtol 1e-6, atol 1e-8. "
              "Parameters: `models/spherical_rrp.toml`.\n\nVersions: "
              + ", ".join(f"{k} {v}" for k, v in versions().items()))
    report = report_markdown(rows, "\n".join(table), header)
    write_text_atomic(out / "report.md", report)
    print(report)
    held = sum(r["holds"] for r in rows)
    print(f"{held} of {len(rows)} statements hold; figures and report in {out}")
    return 0 if held == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
