"""Beacon layout design and error propagation for navigation (issue 7), printed.

The paper's Table 4 layout and the proposed one side by side over a full turn (1° steps):
beacons seen, cameras seeing them, predicted pose 1σ at 0.4 mm beacon error; the beacon
survey accuracy needed for 0.1 mm and 0.01°; the propagation of calibration (the paper's
0.1° and 0.6 mm per camera, or a result's 1σ) and beacon uncertainty into the pose,
linearised against Monte Carlo; and the calibration accuracy a navigation target needs.
Writes navigation-analysis.json and proposed-beacons.csv into --out.

    .venv/bin/python bench/error_analysis_layout.py [--out /tmp/layout] [--trials 4000] [--result result.json]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cli.analysis_commands import _navigation_analysis  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("/tmp/mfns-layout"))
    ap.add_argument("--trials", type=int, default=4000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--result", type=Path, default=None)
    a = ap.parse_args()
    t0 = time.perf_counter()
    _navigation_analysis(a.out, None, True, True, a.result, 0.4, 0.5, 0.05, a.trials, a.seed)
    print(f"took {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
