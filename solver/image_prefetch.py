"""Read and decode a capture folder's images ahead of their use, in threads, so decoding overlaps other work.

``mfns solve`` spends about a third of its CPU time decoding PNGs (zlib's inflate: 8-11 ms a
1280 x 1024 frame) and, before the first frame is detected, importing pydantic and the solver and
validating the manifest (pure Python, holding the GIL). cv2.imdecode releases the GIL, so the
frames decoded here meanwhile are decoded on the other core: ``ImagePrefetch.for_folder`` starts
on the raw manifest (json only; nothing validated, nothing trusted) and
``solver.dataset.Dataset.load_image`` takes each frame's bytes and image from it, then checks
those very bytes (path inside the folder, sha256, PNG header against the camera's declared size)
exactly as it checks bytes it reads itself. A frame the prefetch skipped, failed on or has not
reached is read and decoded by the caller as before, so the result never depends on it.

The overlap pays where a core is free: at a load average of 40 on the 2 shared cores (both always
busy with other work) it changed nothing measurable in ``mfns solve`` of the 63-frame station,
6.58 s against 6.42 s median wall without it over 7 interleaved runs, 2.18 s CPU both, and cost
27 MB of peak memory (167 MB against 140 MB).

Only ``ahead`` frames are held at a time (each about 1.8 MB: the file and its pixels), so memory
does not grow with the frames. This module needs only the standard library, NumPy and OpenCV.
"""

from __future__ import annotations

import json
import os
import threading
from concurrent.futures import CancelledError, Future, ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_HEADER_BYTES = 33  # signature (8), IHDR length and type (8), IHDR data (13), CRC (4)
DECODE_FLAGS = cv2.IMREAD_GRAYSCALE | cv2.IMREAD_ANYDEPTH
"""How a frame is decoded (DATASET.md: grey, 8 or 16 bit), here and in solver.dataset."""
DEFAULT_AHEAD = 24
"""Frames read and decoded ahead of their use at most (about 43 MB for 1280 x 1024 frames)."""


def png_header(data: bytes) -> tuple[int, int, int, int] | None:
    """(width, height, bit depth, colour type) from a PNG's IHDR, or None if ``data`` does not start
    like a PNG. Nothing is decoded."""
    if len(data) < PNG_HEADER_BYTES or not data.startswith(PNG_SIGNATURE) or data[12:16] != b"IHDR":
        return None
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    return width, height, data[24], data[25]


class ImagePrefetch:
    """Reads and decodes ``files`` (paths relative to ``root``) in order, at most ``ahead`` at a time.

    ``sizes``: {file: (width, height)} the file's camera declares; a file whose PNG header says
    otherwise, or is not grey, or lies outside ``root``, is not decoded here (the caller's own load
    reports it). ``take(path)`` hands over (bytes, image) once and lets the next file start.
    """

    def __init__(self, root: str | os.PathLike[str], files: list[str], sizes: dict[str, tuple[int, int]],
                 *, ahead: int = DEFAULT_AHEAD, workers: int | None = None) -> None:
        self.root = Path(root).resolve()
        self._base = Path(root).absolute()
        self._sizes = sizes
        self._queue = [self._key(f) for f in files]
        self._files = dict(zip(self._queue, files))
        self._next = 0
        self._skip: set[Path] = set()
        self._pending: dict[Path, Future] = {}
        self._lock = threading.Lock()
        self._ahead = max(1, ahead)
        self._pool = ThreadPoolExecutor(max_workers=max(1, min(workers or os.cpu_count() or 1, 4)),
                                        thread_name_prefix="prefetch")
        self._closed = False
        with self._lock:
            self._fill()

    @classmethod
    def for_folder(cls, folder: str | os.PathLike[str], **kwargs) -> "ImagePrefetch | None":  # noqa: ANN003
        """A prefetch of a capture folder's frames, from manifest.json read as plain JSON; None when
        the manifest cannot be read that way (its validation then says why)."""
        try:
            data = json.loads((Path(folder) / "manifest.json").read_text(encoding="utf-8"))
            cameras = {c["id"]: (int(c["width"]), int(c["height"])) for c in data["cameras"]}
            frames = [(f["file"], f["camera"]) for f in data["frames"]]
            if not all(isinstance(file, str) for file, _ in frames):
                return None
            sizes = {file: cameras[cam] for file, cam in frames if cam in cameras}
        except (OSError, ValueError, KeyError, TypeError, RecursionError):
            return None
        return cls(folder, [file for file, _ in frames], sizes, **kwargs)

    def _key(self, path: str | os.PathLike[str]) -> Path:
        """Files by their absolute, normalised path (links not followed: the caller names them so)."""
        return Path(os.path.normpath(self._base / path))

    def _fill(self) -> None:
        """Start files until ``ahead`` are held or running (caller holds the lock)."""
        while not self._closed and len(self._pending) < self._ahead and self._next < len(self._queue):
            key = self._queue[self._next]
            self._next += 1
            if key not in self._pending and key not in self._skip:
                self._pending[key] = self._pool.submit(self._load, key, self._files[key])

    def _load(self, key: Path, file: str) -> tuple[bytes, np.ndarray] | None:
        try:
            if not key.resolve().is_relative_to(self.root):
                return None
            data = key.read_bytes()
            header = png_header(data)
            if header is None or header[3] != 0 or header[:2] != self._sizes.get(file):
                return None
            image = cv2.imdecode(np.frombuffer(data, np.uint8), DECODE_FLAGS)
            if image is None or image.shape != (header[1], header[0]):
                return None
            return data, image
        except (OSError, ValueError, cv2.error):
            return None

    def take(self, path: str | os.PathLike[str]) -> tuple[bytes, np.ndarray] | None:
        """The file's bytes and decoded image, once (waits if it is being decoded); None if this
        prefetch did not read it or gave up on it (then read it yourself)."""
        key = Path(os.path.normpath(Path(path).absolute()))
        with self._lock:
            future = self._pending.pop(key, None)
            if future is None:
                self._skip.add(key)   # not started: never start it, the caller reads it now
            self._fill()
        if future is None:
            return None
        try:
            return future.result()
        except (Exception, CancelledError):  # noqa: BLE001 - whatever went wrong here, the caller's own read says
            return None

    def close(self) -> None:
        """Drop what was not taken and stop the threads (idempotent)."""
        with self._lock:
            self._closed = True
            for future in self._pending.values():
                future.cancel()
            self._pending.clear()
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> "ImagePrefetch":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["DECODE_FLAGS", "ImagePrefetch", "png_header"]
