"""Read and decode a capture folder's images ahead of their use, in threads, so decoding overlaps other work.

``mfns solve`` spent about a third of its CPU time decoding PNGs (cv2.imdecode: 9-11 ms a
1280 x 1024 frame; ``decode_grey8`` below halves that) and, before the first frame is detected,
importing pydantic and the solver and validating the manifest (pure Python, holding the GIL). Decoding releases the GIL, so the
frames decoded here meanwhile are decoded on the other core: ``ImagePrefetch.for_folder`` starts
on the raw manifest (json only; nothing validated, nothing trusted) and
``solver.dataset.Dataset.load_image`` takes each frame's bytes and image from it, then checks
those very bytes (path inside the folder, sha256, PNG header against the camera's declared size)
exactly as it checks bytes it reads itself. A frame the prefetch skipped, failed on or has not
reached is read and decoded by the caller as before, so the result never depends on it.

The overlap pays where a core is free: at a load average of 40 on the 2 shared cores (both always
busy with other work) it changed nothing measurable in ``mfns solve`` of the 63-frame station,
6.58 s against 6.42 s median wall without it over 7 interleaved runs, 2.18 s CPU both, and cost
27 MB of peak memory (167 MB against 140 MB). Left running beside the detection threads it cost
CPU too (frames handed from thread to thread, decoded out of the detecting thread's cache), so
``mfns solve`` calls ``stop_starting`` once the manifest is loaded: the detection threads decode
the rest themselves. 63-frame station, 12 interleaved runs at load 4-6: prefetch running
throughout 1.53 s CPU, 2.00 s wall, 155 MB peak; stopped at the manifest 1.52 s, 1.88 s, 135 MB;
no prefetch 1.49 s, 1.88 s, 120 MB (10 more runs: 1.57 / 1.55 / 1.49 s CPU, 1.42 / 1.39 / 1.40 s
wall). Stopped, it keeps the overlap with the imports for a machine with a core free.

Only ``ahead`` frames are held at a time (each about 1.8 MB: the file and its pixels), so memory
does not grow with the frames. This module needs only the standard library, NumPy and OpenCV
(and ISA-L's ``isal`` if installed, for a faster inflate).
"""

from __future__ import annotations

import json
import os
import threading
import zlib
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

try:  # ISA-L's inflate, zlib's format: 2.3x zlib's speed on these frames (optional; zlib otherwise)
    from isal import isal_zlib as _inflate
    _INFLATE_ERRORS: tuple[type[BaseException], ...] = (_inflate.error, zlib.error, ValueError, MemoryError)
except ImportError:  # pragma: no cover - depends on what is installed
    _inflate = zlib
    _INFLATE_ERRORS = (zlib.error, ValueError, MemoryError)
_FAST_CHUNKS = frozenset((b"IHDR", b"IDAT", b"IEND", b"tEXt", b"zTXt", b"iTXt", b"tIME", b"pHYs"))
"""Chunks the fast decoder accepts: the image's own and text or metadata that do not change its pixels
(no gamma, palette, transparency or significant-bits chunk: those go to OpenCV)."""


def png_header(data: bytes) -> tuple[int, int, int, int] | None:
    """(width, height, bit depth, colour type) from a PNG's IHDR, or None if ``data`` does not start
    like a PNG. Nothing is decoded."""
    if len(data) < PNG_HEADER_BYTES or not data.startswith(PNG_SIGNATURE) or data[12:16] != b"IHDR":
        return None
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    return width, height, data[24], data[25]


_scratch = threading.local()


def _unfilter_sub(filtered: np.ndarray) -> np.ndarray:
    """PNG's Sub filter undone on 8-bit grey rows (R, W), a new array: each byte plus the unfiltered
    byte before it, mod 256, is a prefix sum along the row, taken in ceil(log2 W) whole-array steps
    (uint8 wraps mod 256) between the result and a scratch buffer kept per thread. The first step
    reads ``filtered`` itself (e.g. a view of the inflated bytes), so nothing is copied first."""
    shape = filtered.shape
    steps = (shape[1] - 1).bit_length()                 # 2**steps >= the row's length
    result = np.empty(shape, np.uint8)
    if steps == 0:
        result[:] = filtered
        return result
    scratch = getattr(_scratch, "buffer", None)
    if scratch is None or scratch.size < result.size:
        scratch = _scratch.buffer = np.empty(result.size, np.uint8)
    scratch = scratch[:result.size].reshape(shape)
    # step s writes into `result` when steps - s is even, so the last step's output is `result`
    src, k = filtered, 1
    for s in range(1, steps + 1):
        dst = result if (steps - s) % 2 == 0 else scratch
        dst[:, :k] = src[:, :k]
        np.add(src[:, k:], src[:, :-k], out=dst[:, k:])
        src, k = dst, 2 * k
    return result


def decode_grey8(data: bytes) -> np.ndarray | None:
    """The pixels of an 8-bit grey, non-interlaced PNG whose rows are filtered with None or Sub (what
    OpenCV's encoder writes), the same array cv2.imdecode gives; None for any other PNG, a damaged
    one (a chunk's CRC, zlib's stream or checksum, the data's length), or not a PNG: decode those with
    OpenCV, which then says what is wrong.

    Why: decoding was a third of ``mfns solve``'s CPU. On the rendered paper station's 63 frames
    (1280 x 1024; best of 3 passes, one thread, load average 9 on 2 cores): cv2.imdecode 11.0 ms a
    frame, this 5.6 ms with ISA-L's inflate (``isal``, when installed) and 7.8 ms with the standard
    library's zlib; the Sub filter costs 1.6 ms of it. Inflate and NumPy release the GIL, as OpenCV does.
    """
    header = png_header(data)
    if (header is None or header[2:] != (8, 0) or data[8:12] != b"\x00\x00\x00\x0d"   # IHDR's length
            or data[26:29] != b"\x00\x00\x00"):                                     # compression, filter, interlace
        return None
    width, height = header[:2]
    if width == 0 or height == 0 or width * height > 1 << 28:
        return None
    view = memoryview(data)
    pos, end, idat, crc, idat_done = 8, len(data), [], _inflate.crc32, False
    while True:
        if pos + 12 > end:
            return None                                   # no IEND
        length = int.from_bytes(data[pos:pos + 4], "big")
        kind = data[pos + 4:pos + 8]
        stop = pos + 8 + length
        if kind not in _FAST_CHUNKS or stop + 4 > end:
            return None
        if crc(view[pos + 4:stop]) != int.from_bytes(data[stop:stop + 4], "big"):
            return None
        if kind == b"IDAT":
            if idat and idat_done:
                return None                               # IDAT chunks must follow one another
            idat.append(view[pos + 8:stop])
        elif kind == b"IEND":
            break
        elif kind == b"IHDR" and pos != 8:
            return None                                   # a second header
        else:
            idat_done = bool(idat)
        pos = stop + 4
    stride = width + 1                                    # a filter byte, then the row
    stream = b"".join(idat)
    if height * stride > 1032 * len(stream) + 1024:      # more than deflate can expand to: damaged
        return None
    try:
        raw = _inflate.decompress(stream, bufsize=height * stride)
    except _INFLATE_ERRORS:
        return None
    if len(raw) != height * stride:
        return None
    rows = np.frombuffer(raw, np.uint8).reshape(height, stride)
    filters, filtered = rows[:, 0], rows[:, 1:]
    if not filters.any():
        return np.array(filtered)  # a copy, writable and owned (a one-row image would be a view of the bytes)
    sub = filters == 1
    if sub.all():
        return _unfilter_sub(filtered)
    if not (sub | (filters == 0)).all():
        return None                                       # Up, Average or Paeth rows: OpenCV's
    image = np.array(filtered)
    image[sub] = _unfilter_sub(filtered[sub])
    return image


def decode_frame(data: bytes) -> np.ndarray | None:
    """A frame's image as ``cv2.imdecode(data, DECODE_FLAGS)`` gives it (None if undecodable): by
    ``decode_grey8`` when it can, else by OpenCV."""
    image = decode_grey8(data)
    return image if image is not None else cv2.imdecode(np.frombuffer(data, np.uint8), DECODE_FLAGS)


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
        self._starting = True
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
        while (self._starting and not self._closed and len(self._pending) < self._ahead
               and self._next < len(self._queue)):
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
            image = decode_frame(data)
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

    def stop_starting(self) -> None:
        """Start no more files: those started are still handed over by ``take``, the rest are read by
        the caller (e.g. once detection runs in its own threads, which decode a frame where they
        detect it, while it is in their cache, instead of taking it from another thread)."""
        with self._lock:
            self._starting = False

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


__all__ = ["DECODE_FLAGS", "ImagePrefetch", "decode_frame", "decode_grey8", "png_header"]
