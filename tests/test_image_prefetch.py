"""ImagePrefetch.stop_starting: what was started is still handed over, nothing more is started.

``mfns solve`` stops the prefetch once the manifest is loaded: the frames decoded while it imported
are taken from the prefetch, the rest are decoded by the detection threads where they are detected
(measured in bench/solver_speed.py terms: less CPU and peak memory than a prefetch running beside the
detection threads)."""

from __future__ import annotations

import cv2
import numpy as np

from solver.image_prefetch import ImagePrefetch


def test_stop_starting_hands_over_what_was_started_and_starts_nothing_more(tmp_path):
    rng = np.random.default_rng(5)
    images = {f"f{i}.png": rng.integers(0, 256, (24, 32), dtype=np.uint8) for i in range(6)}
    for name, image in images.items():
        (tmp_path / name).write_bytes(cv2.imencode(".png", image)[1].tobytes())
    files = list(images)
    with ImagePrefetch(tmp_path, files, {f: (32, 24) for f in files}, ahead=2, workers=1) as prefetch:
        prefetch.stop_starting()
        for name in files[:2]:                          # started before the stop: handed over
            data, image = prefetch.take(tmp_path / name)
            assert data == (tmp_path / name).read_bytes() and np.array_equal(image, images[name])
            assert set(prefetch._pending) <= {prefetch._key(f) for f in files[:2]}   # and started no other
        for name in files[2:]:
            assert prefetch.take(tmp_path / name) is None   # never started: the caller reads it
