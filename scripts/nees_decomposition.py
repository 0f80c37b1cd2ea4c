"""Where the second-order estimator's NEES comes from, on the exact truth (issue 12, section 2).

For each case of the fixed trajectory set (server.studies.nonlinearity.CASES; servo drives,
default sensors, seed 0) and n_e = 1 and 3, the end-effector estimate's error split into its
part along the long link's axis e_1 (where the shortening acts) and across it (e_2), and the
trajectory-mean NEES (dim 2) with the output's model-error floor sigma_ee_model replaced by
other values. The floor only adds to the reported covariance (it does not change the estimate),
so the NEES for another floor follows from one run.

    python scripts/nees_decomposition.py [--floors 0,1e-5,3e-5,1e-4]
"""

from __future__ import annotations

import argparse

import numpy as np

from server.studies.evaluation import estimate_run, nees_series
from server.studies.nonlinearity import CASES, case_run, estimator_parameters


def nees_mean(e: np.ndarray, cov: np.ndarray) -> float:
    return float(np.mean(nees_series(e, cov)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--floors", default="0,1e-5,3e-5,1e-4",
                    help="sigma_ee_model values [m] to evaluate, comma-separated")
    args = ap.parse_args()
    floors = [float(x) for x in args.floors.split(",")]
    print(f"{'case':15s} n_e  axial rms  across rms [mm]  " +
          "  ".join(f"NEES@{f:.0e}" for f in floors))
    for case in CASES:
        run = case_run(case, "exact")
        t = run.t[1:]
        sel = t >= run.trajectory.motion_start - 1e-12
        for n in (1, 3):
            params = estimator_parameters("second-order", n)
            used = params.dae.used_sigma_ee_model
            er = estimate_run(run, params, False)
            e = (er.est.ee - run.ee_true[1:])[sel]
            alpha = er.est.q[sel][:, 0]
            e1 = np.stack([np.cos(alpha), np.sin(alpha)], axis=1)
            axial = np.sum(e * e1, axis=1)
            across = np.sum(e * np.stack([-e1[:, 1], e1[:, 0]], axis=1), axis=1)
            base = er.est.ee_cov[sel][:, :2, :2] - used**2 * np.eye(2)
            nees = [nees_mean(e, base + f**2 * np.eye(2)) for f in floors]
            print(f"{case:15s} {n:3d}  {1e3 * np.sqrt(np.mean(axial**2)):9.3f}  "
                  f"{1e3 * np.sqrt(np.mean(across**2)):15.3f}  " +
                  "  ".join(f"{v:10.3g}" for v in nees))


if __name__ == "__main__":
    main()
