"""Capture folders uploaded as a zip, for a solve of a capture made elsewhere (DATASET.md).

The zip is unpacked with every entry checked first: no absolute path, no ``..``, no symlink,
at most ``max_entries`` entries, ``max_unpacked_bytes`` in all, and no entry over 1 MB that
unpacks to more than ``max_ratio`` times its compressed size (PNG frames hardly shrink in a zip:
a zip bomb is refused before anything is written). A corrupt entry (CRC mismatch, truncated) is
refused with its name. Then the folder goes through solver.dataset.load_dataset, which refuses
anything in the manifest that would read outside it; corrupt images are rejected one by one
by the solver, with the reason, and the solve goes on with the rest or refuses with why.
"""

from __future__ import annotations

import shutil
import stat
import zipfile
import zlib
from pathlib import Path, PurePosixPath


class UploadError(ValueError):
    """An upload that cannot be used; the message says why."""


#: an entry larger than this may not unpack to more than ``max_ratio`` times its compressed size
RATIO_CHECKED_BYTES = 1_000_000


def unpack_capture(zip_path: Path, dest: Path, *, max_entries: int = 10_000,
                   max_unpacked_bytes: int = 4_000_000_000, max_ratio: float = 50.0) -> Path:
    """Unpack ``zip_path`` into ``dest`` (created); returns the folder holding manifest.json
    (``dest`` itself, or the zip's one top-level folder)."""
    try:
        archive = zipfile.ZipFile(zip_path)
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        raise UploadError(f"the upload is not a zip file: {exc}") from None
    with archive:
        infos = archive.infolist()
        if len(infos) > max_entries:
            raise UploadError(f"the zip has {len(infos)} entries; at most {max_entries} are accepted")
        total = sum(i.file_size for i in infos)
        if total > max_unpacked_bytes:
            raise UploadError(f"the zip unpacks to {total} bytes; at most {max_unpacked_bytes} are accepted")
        for info in infos:
            name = info.filename
            parts = PurePosixPath(name).parts
            if not name or name.startswith("/") or "\\" in name or ".." in parts or ":" in (parts[0] if parts else ""):
                raise UploadError(f"zip entry {name!r}: only relative paths inside the folder are accepted")
            if stat.S_ISLNK(info.external_attr >> 16):
                raise UploadError(f"zip entry {name!r} is a symbolic link; links are not accepted")
            if info.file_size > RATIO_CHECKED_BYTES and info.file_size > max_ratio * max(info.compress_size, 1):
                raise UploadError(f"zip entry {name!r} unpacks to {info.file_size} bytes from {info.compress_size}: "
                                  f"more than {max_ratio:g} times; capture frames do not compress so (a zip bomb?)")
        dest.mkdir(parents=True, exist_ok=False)
        for info in infos:
            target = dest / info.filename
            if info.is_dir():
                target.mkdir(parents=True, exist_ok=True)
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            try:
                with archive.open(info) as src, open(target, "wb") as out:
                    shutil.copyfileobj(src, out, 1 << 20)  # zipfile stops at the declared (checked) size
            except (zipfile.BadZipFile, zlib.error, EOFError, NotImplementedError, RuntimeError) as exc:
                # a CRC mismatch, a truncated or encrypted entry, an unknown compression method
                raise UploadError(f"zip entry {info.filename!r} is corrupt: {exc}") from None
    if (dest / "manifest.json").is_file():
        return dest
    tops = [p for p in dest.iterdir() if p.is_dir()]
    if len(tops) == 1 and (tops[0] / "manifest.json").is_file():
        return tops[0]
    raise UploadError("the zip holds no manifest.json at its top, nor in one top-level folder (DATASET.md)")
