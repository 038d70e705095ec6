"""Frame rate of each camera backend: frames/s of back-to-back ``capture()`` calls over N frames.

- harvesters + viky.cti (the genicam wheel's software producer), free-running, Mono8 400 x 400,
  at viky's default AcquisitionFrameRate and at its maximum;
- Aravis + the fake GigE Vision camera on 127.0.0.1 (started here), Mono8 512 x 512, with the
  software trigger and free-running at a few frame rates;
- sim against the tests' stub station on 127.0.0.1 (1280 x 1024 Mono8 PNGs): the backend's own
  cost (HTTP + PNG decoding); the real station's rate is measured against the station.

Run: ``.venv/bin/python bench/camera_fps.py [--frames 50] [--skip aravis]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import genicam

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]  # the tests' stub station and fake camera are reused here

from drivers.cameras import Camera, open_camera  # noqa: E402

VIKY = Path(genicam.__file__).parent / "viky.cti"


def measure(camera: Camera, frames: int, timeout_s: float = 5.0) -> dict[str, float]:
    camera.capture(timeout_s)  # warm-up: starts the stream
    durations = []
    started = time.perf_counter()
    for _ in range(frames):
        t0 = time.perf_counter()
        frame = camera.capture(timeout_s)
        durations.append(time.perf_counter() - t0)
    total = time.perf_counter() - started
    return {"fps": frames / total, "median_ms": statistics.median(durations) * 1e3,
            "max_ms": max(durations) * 1e3, "shape": frame.image.shape, "format": frame.pixel_format}


def report(backend: str, setting: str, result: dict[str, float]) -> None:
    h, w = result["shape"]
    print(f"{backend:<22} {setting:<26} {w:>4} x {h:<4} {result['format']:<7} "
          f"{result['fps']:8.1f} {result['median_ms']:9.1f} {result['max_ms']:8.1f}", flush=True)


def bench_harvesters(frames: int) -> None:
    with open_camera(f"gentl://0?cti={VIKY}", name="viky", pixel_format="Mono8") as cam:
        node = cam.node_map.AcquisitionFrameRate
        default, top = node.value, node.max
        report("harvesters/viky", f"free-run, {default:g} fps set", measure(cam, frames))
        node.value = top
        report("harvesters/viky", f"free-run, {top:g} fps set", measure(cam, frames))


def bench_aravis(frames: int) -> None:
    from test_cameras_aravis import fake_camera

    from drivers.cameras import aravis_backend

    try:
        with fake_camera():
            with open_camera("aravis://127.0.0.1", name="fake") as cam:
                rate = cam.arv_device.get_float_feature_value("AcquisitionFrameRate")
                # In trigger mode the fake camera looks for a trigger at its own fixed rate (25 Hz).
                report("aravis/fake camera", f"sw trigger, {rate:g} fps set", measure(cam, frames))
            for rate in (25.0, 100.0, 400.0):
                with open_camera("aravis://127.0.0.1", name="fake", free_run=True) as cam:
                    cam.arv_device.set_float_feature_value("AcquisitionFrameRate", rate)
                    result = measure(cam, frames)
                    result["format"] += f" ({cam.incomplete_discarded} incomplete)" if cam.incomplete_discarded else ""
                    report("aravis/fake camera", f"free-run, {rate:g} fps set", result)
    finally:
        aravis_backend.shutdown()


def bench_sim(frames: int) -> None:
    from test_cameras_sim import StubStation, describe

    with StubStation([describe("x", 1280, 1024)]) as stub, open_camera(stub.url("x"), name="x") as cam:
        report("sim/stub station", "HTTP + PNG on 127.0.0.1", measure(cam, frames))


BENCHES = {"harvesters": bench_harvesters, "aravis": bench_aravis, "sim": bench_sim}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=50)
    parser.add_argument("--skip", action="append", default=[], choices=sorted(BENCHES))
    args = parser.parse_args()
    print(f"{'backend':<22} {'setting':<26} {'size':<11} {'format':<7} {'frames/s':>8} "
          f"{'median ms':>9} {'max ms':>8}   ({args.frames} frames each)")
    for name, bench in BENCHES.items():
        if name not in args.skip:
            bench(args.frames)


if __name__ == "__main__":
    main()
