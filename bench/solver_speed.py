"""Wall time of detection and of the joint solve for 3 cameras x 21 frames at 1280 x 1024.

Renders the paper capture (or takes a folder), then times board detection over all 63
frames (parallel, one thread per core), the joint solve, and the paper method, and prints
the process's peak memory. Targets: detection plus solve under 10 s, the solve stage under
2 s, peak memory under 1 GiB.

    .venv/bin/python bench/solver_speed.py [--dataset DIR] [--repeat 3]
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from simulators.capture import write_capture  # noqa: E402
from simulators.scene import load_scenario  # noqa: E402
from solver.dataset import load_dataset  # noqa: E402
from solver.pipeline import detect_dataset, solve_joint_dataset, solve_paper_dataset  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", type=Path, help="capture folder (default: render the paper capture)")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        folder = args.dataset
        if folder is None:
            folder = Path(tmp) / "paper"
            t = time.perf_counter()
            write_capture(load_scenario("paper", 1), folder, seed=1)
            print(f"rendered the paper capture (63 frames) in {time.perf_counter() - t:.1f} s")
        ds = load_dataset(folder)
        rows = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            detected = detect_dataset(ds)
            t1 = time.perf_counter()
            solve_joint_dataset(ds, detected)
            t2 = time.perf_counter()
            solve_paper_dataset(ds, detected)
            t3 = time.perf_counter()
            rows.append((t1 - t0, t2 - t1, t3 - t2))
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"{len(ds.manifest.frames)} frames, {len(detected.observations)} detected")
    print(f"{'run':>4} {'detection s':>12} {'joint solve s':>14} {'paper method s':>15} {'detect+joint s':>15}")
    for n, (d, j, p) in enumerate(rows, 1):
        print(f"{n:>4} {d:12.2f} {j:14.2f} {p:15.2f} {d + j:15.2f}")
    best = min(rows, key=lambda r: r[0] + r[1])
    print(f"best: detection {best[0]:.2f} s + joint solve {best[1]:.2f} s = {best[0] + best[1]:.2f} s "
          f"(targets: < 10 s, solve < 2 s); peak memory {peak_mib:.0f} MiB (target < 1024)")


if __name__ == "__main__":
    main()
