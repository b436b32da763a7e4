"""How far apart two rounds of one closed loop put a calibration (docs/experiments.md, "In the
deployed loop"): the in-loop calibration stops when q_hat settles, and two independent draws
of the same loop bound how still a fixed point can look.

    python experiments/round_noise.py DIR [--n-train 180 --n-cal 560]

``DIR`` holds trajectories of one closed loop (e.g. ``pss-drake calibrate --loop
pss_no_conformal --coverage``'s 1480, scored again with ``--rescore`` after a change to the
scoring). The first ``n_train + n_cal`` and the next as many each make a calibration, as one
round of ``pss-drake calibrate`` would; printed per scenario: both q_hat, both median margins
(q_hat times the median row's sigma) and their relative changes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pss_drake.calibration.trajectories import calibration_from_runs
from pss_drake.diagrams.calibration import margins, q_hat_change


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("directory", type=Path)
    parser.add_argument("--n-train", type=int, default=180)
    parser.add_argument("--n-cal", type=int, default=560)
    args = parser.parse_args()
    n_fit = args.n_train + args.n_cal
    draws = [
        calibration_from_runs(args.directory, n_train=args.n_train, n_cal=args.n_cal, first=f)
        for f in (0, n_fit)
    ]
    a, b = draws
    ma, mb = margins(a), margins(b)
    print(f"two draws of {n_fit} trajectories ({args.n_train} sigma, {args.n_cal} scores) each")
    print("scenario    q_hat 1  q_hat 2  change   margin 1  margin 2  change")
    for k in a.parts:
        qa, qb = a.part_q_hat(k), b.part_q_hat(k)
        print(
            f"{k:10s} {qa:8.3f} {qb:8.3f} {abs(qb - qa) / qa:7.0%}"
            f"  {ma[k]:8.3f}  {mb[k]:8.3f} {abs(mb[k] - ma[k]) / ma[k]:7.0%}"
        )
    print(f"largest q_hat change {q_hat_change(a, b):.0%}")


if __name__ == "__main__":
    main()
