"""The service soaked (issue 14), for tests/test_service_soak.py and bench/service_soak.py.

The service runs as a subprocess (``mfns serve --station FILE``) with its open-file limit set
(``resource.setrlimit(RLIMIT_NOFILE)`` in ``preexec_fn``, as ``ulimit -n`` would), so its file
descriptors and RSS are read from ``/proc/<pid>``. The client sends bursts of concurrent GETs
and opens and drops SSE streams, on 127.0.0.1, each bounded in count and time.
"""

from __future__ import annotations

import asyncio
import json
import os
import resource
import subprocess
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
SOAK_TOKEN = "soak-admin-token-0123456789abcdef"


def open_fds(pid: int) -> int:
    """File descriptors open in process ``pid`` now."""
    return len(os.listdir(f"/proc/{pid}/fd"))


def rss_kb(pid: int) -> int:
    """Resident set size of process ``pid`` now, kB (VmRSS)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for {pid}")


def fd_targets(pid: int) -> list[str]:
    """What each open descriptor of ``pid`` points at (a file's path, ``socket:[...]``, ...)."""
    out = []
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            out.append(os.readlink(f"/proc/{pid}/fd/{fd}"))
        except OSError:  # closed meanwhile
            pass
    return out


def _kind(target: str) -> str:
    return target.split(":[")[0] if ":[" in target else target


def threads(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/task"))


def start_service(station_file: Path, workdir: Path, port: int, *, nofile: int = 256,
                  log: Path | None = None) -> subprocess.Popen:
    """``mfns serve`` on 127.0.0.1:``port`` with at most ``nofile`` open files, its store in ``workdir``."""

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, nofile))

    env = {**{k: v for k, v in os.environ.items() if not k.startswith("MFNS_")},
           "MFNS_TOKENS": json.dumps([{"name": "soak", "role": "admin", "token": SOAK_TOKEN}]),
           "MFNS_DB": str(workdir / "runs.sqlite"), "MFNS_RUNS_ROOT": str(workdir / "runs")}
    out = open(log, "w") if log is not None else subprocess.DEVNULL  # noqa: SIM115 - closed by the caller's exit
    try:
        return subprocess.Popen([str(ROOT / ".venv/bin/mfns"), "serve", "--station", str(station_file), "--port",
                                 str(port), "--log-level", "warning"], env=env, cwd=workdir, stdout=out,
                                stderr=subprocess.STDOUT, preexec_fn=limit)
    finally:
        if log is not None:
            out.close()  # type: ignore[union-attr]


def wait_up(url: str, timeout_s: float = 60) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if httpx.get(url + "/api/health", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise RuntimeError(f"{url} did not come up within {timeout_s} s")


@dataclass
class BurstFigures:
    statuses: list[int] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)

    @property
    def server_errors(self) -> list[int]:
        return [s for s in self.statuses if s >= 500]


async def _burst(url: str, paths: list[str], n: int, concurrency: int, figures: BurstFigures) -> None:
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=0)  # a connection per request
    sem = asyncio.Semaphore(concurrency)
    async with httpx.AsyncClient(base_url=url, headers={"Authorization": f"Bearer {SOAK_TOKEN}"}, limits=limits,
                                 timeout=httpx.Timeout(60, connect=10)) as client:
        async def one(i: int) -> None:
            async with sem:
                try:
                    figures.statuses.append((await client.get(paths[i % len(paths)])).status_code)
                except httpx.HTTPError as exc:
                    figures.errors.append(f"{type(exc).__name__}: {exc}")

        await asyncio.gather(*(one(i) for i in range(n)))


def burst(url: str, paths: list[str], n: int = 300, concurrency: int = 100) -> BurstFigures:
    """``n`` GETs of ``paths`` in turn, ``concurrency`` at a time, each on a new connection."""
    figures = BurstFigures()
    asyncio.run(_burst(url, paths, n, concurrency, figures))
    return figures


async def _post_burst(url: str, requests: list[tuple[str, dict | None]], concurrency: int,
                      figures: BurstFigures) -> None:
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=0)
    sem = asyncio.Semaphore(concurrency)
    async with httpx.AsyncClient(base_url=url, headers={"Authorization": f"Bearer {SOAK_TOKEN}"}, limits=limits,
                                 timeout=httpx.Timeout(60, connect=10)) as client:
        async def one(path: str, body: dict | None) -> None:
            async with sem:
                try:
                    r = await (client.post(path, json=body) if body is not None else client.post(path))
                    figures.statuses.append(r.status_code)
                except httpx.HTTPError as exc:
                    figures.errors.append(f"{type(exc).__name__}: {exc}")

        await asyncio.gather(*(one(path, body) for path, body in requests))


def post_burst(url: str, requests: list[tuple[str, dict | None]], concurrency: int = 50) -> BurstFigures:
    """POST each (path, JSON body or None) of ``requests``, ``concurrency`` at a time, a connection each."""
    figures = BurstFigures()
    asyncio.run(_post_burst(url, requests, concurrency, figures))
    return figures


async def _open_and_drop(url: str, path: str, n: int, figures: BurstFigures) -> None:
    limits = httpx.Limits(max_connections=n + 10, max_keepalive_connections=0)
    async with httpx.AsyncClient(base_url=url, headers={"Authorization": f"Bearer {SOAK_TOKEN}"}, limits=limits,
                                 timeout=httpx.Timeout(30, connect=10)) as client:
        async def one() -> None:
            try:
                async with client.stream("GET", path) as response:
                    figures.statuses.append(response.status_code)
                    async for _ in response.aiter_bytes():
                        break  # the first bytes (the retry line), then the client goes away
            except httpx.HTTPError as exc:
                figures.errors.append(f"{type(exc).__name__}: {exc}")

        await asyncio.gather(*(one() for _ in range(n)))


def open_and_drop_streams(url: str, path: str, n: int = 100) -> BurstFigures:
    """Open ``n`` SSE streams of ``path`` at once, read their first bytes, and drop them all."""
    figures = BurstFigures()
    asyncio.run(_open_and_drop(url, path, n, figures))
    return figures


def settle(measure, target: float, timeout_s: float = 30.0) -> float:  # noqa: ANN001
    """Poll ``measure()`` until it is at most ``target`` or ``timeout_s`` passes; the last value
    (the server closes sockets and ends threads a moment after the client is done)."""
    deadline = time.monotonic() + timeout_s
    value = measure()
    while value > target and time.monotonic() < deadline:
        time.sleep(0.2)
        value = measure()
    return value


def fds_bound(baseline_fds: int) -> float:
    """The most open files the service may hold after a burst, against its ``baseline_fds``: 10 % more, and
    at least the store's idle connections on top (each SQLite connection in WAL mode holds the database,
    its -wal and its -shm: 3 files; the bounded pool keeps up to MAX_IDLE of them), so a pool that kept
    one more idle connection than at the baseline is not taken for a leak (the leak of issue 14 was
    about 75 files a burst)."""
    from procedures.store import SqliteRunStore

    return baseline_fds + max(0.1 * baseline_fds, 3 * SqliteRunStore.MAX_IDLE)


@dataclass
class SoakFigures:
    baseline_fds: int = 0
    baseline_rss_kb: int = 0
    baseline_threads: int = 0
    #: per burst: fds, RSS (kB) and threads after it settled, and the statuses seen
    after: list[dict] = field(default_factory=list)
    statuses: list[int] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)

    @property
    def server_errors(self) -> int:
        return sum(s >= 500 for s in self.statuses)

    def worst(self, key: str) -> float:
        base = {"fds": self.baseline_fds, "rss_kb": self.baseline_rss_kb, "threads": self.baseline_threads}[key]
        return max(b[key] for b in self.after) / base - 1.0


def soak(url: str, pid: int, paths: list[str], stream_path: str, *, bursts: int = 20, requests: int = 300,
         concurrency: int = 100, streams: int = 100, warmup: int = 2, idle_s: float = 0.0,
         report=None) -> SoakFigures:  # noqa: ANN001
    """``warmup`` bursts, then the baseline (fds, RSS, threads of ``pid``), then ``bursts`` bursts of
    ``requests`` GETs; after each, ``streams`` SSE streams of ``stream_path`` opened and dropped,
    then ``idle_s`` of quiet (long enough, over 10 s, for the web server's idle worker threads to
    end and new ones to serve the next burst), then the figures once the service has settled (at
    most 10 s of waiting for the fds)."""
    figures = SoakFigures()
    for _ in range(warmup):
        b = burst(url, paths, requests, concurrency)
        figures.statuses += b.statuses
        figures.errors += b.errors
        s = open_and_drop_streams(url, stream_path, streams)
        figures.statuses += s.statuses
        figures.errors += s.errors
    time.sleep(1.0)
    figures.baseline_fds, figures.baseline_rss_kb, figures.baseline_threads = open_fds(pid), rss_kb(pid), threads(pid)
    base_kinds = Counter(_kind(t) for t in fd_targets(pid))
    for k in range(bursts):
        b = burst(url, paths, requests, concurrency)
        s = open_and_drop_streams(url, stream_path, streams)
        figures.statuses += b.statuses + s.statuses
        figures.errors += b.errors + s.errors
        time.sleep(idle_s)
        fds = settle(lambda: open_fds(pid), fds_bound(figures.baseline_fds), timeout_s=10.0)
        rss = settle(lambda: rss_kb(pid), 1.1 * figures.baseline_rss_kb, timeout_s=2.0)
        row = {"burst": k + 1, "fds": fds, "rss_kb": rss, "threads": threads(pid),
               "5xx": len(b.server_errors) + len(s.server_errors), "errors": len(b.errors) + len(s.errors),
               "extra_fds": dict(Counter(_kind(t) for t in fd_targets(pid)) - base_kinds)}
        figures.after.append(row)
        if report is not None:
            report(row)
    return figures
