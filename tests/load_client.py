"""A bounded load on the service, on 127.0.0.1: SSE subscribers to one run and a fixed rate of
API reads, for the load test and bench/service_load.py.

Every subscriber reads the run's stream from the start to the run's terminal state and keeps the
sequence numbers it saw; the readers send GET requests at ``rate_per_s`` for ``duration_s`` (or
until the run ends) and keep each one's status and latency. Nothing loops without a bound: the
streams end with the run (or at ``timeout_s``) and the readers at their duration.
"""

from __future__ import annotations

import asyncio
import json
import time
from dataclasses import dataclass, field

import httpx


@dataclass
class LoadFigures:
    sequences: list[list[int]] = field(default_factory=list)  # per subscriber, the seqs it saw, in order
    latencies_s: list[float] = field(default_factory=list)
    statuses: list[int] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)

    def percentile_ms(self, q: float) -> float:
        if not self.latencies_s:
            return float("nan")
        xs = sorted(self.latencies_s)
        return 1000 * xs[min(len(xs) - 1, int(round(q / 100 * (len(xs) - 1))))]


async def _subscribe(client: httpx.AsyncClient, run_id: str, out: list[int], errors: list[str]) -> None:
    try:
        async with client.stream("GET", f"/api/runs/{run_id}/events/stream") as response:
            response.raise_for_status()
            data = None
            async for line in response.aiter_lines():
                if line.startswith("data:"):
                    data = json.loads(line[5:])
                elif not line and data is not None:
                    out.append(data["seq"])
                    data = None
    except Exception as exc:  # noqa: BLE001 - reported, and the figures say which subscriber
        errors.append(f"subscriber: {type(exc).__name__}: {exc}")


async def _read(client: httpx.AsyncClient, paths: list[str], rate_per_s: float, duration_s: float,
                figures: LoadFigures, stop: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    start = loop.time()
    pending: set[asyncio.Task] = set()

    async def one(path: str) -> None:
        t0 = time.perf_counter()
        try:
            r = await client.get(path)
            figures.statuses.append(r.status_code)
        except Exception as exc:  # noqa: BLE001
            figures.errors.append(f"GET {path}: {type(exc).__name__}: {exc}")
            return
        figures.latencies_s.append(time.perf_counter() - t0)

    n = 0
    while not stop.is_set() and loop.time() - start < duration_s:
        task = asyncio.create_task(one(paths[n % len(paths)]))
        pending.add(task)
        task.add_done_callback(pending.discard)
        n += 1
        await asyncio.sleep(max(0.0, start + n / rate_per_s - loop.time()))
    if pending:
        await asyncio.wait(pending, timeout=30)


async def load(base_url: str, token: str, run_id: str, read_paths: list[str], *, subscribers: int = 50,
               rate_per_s: float = 20.0, duration_s: float = 60.0, timeout_s: float = 900.0,
               started: asyncio.Event | None = None) -> LoadFigures:
    """Subscribe ``subscribers`` times to ``run_id`` and read ``read_paths`` in turn at ``rate_per_s``
    for ``duration_s``; returns when every stream has ended (the run ended) or at ``timeout_s``."""
    figures = LoadFigures(sequences=[[] for _ in range(subscribers)])
    limits = httpx.Limits(max_connections=subscribers + 50, max_keepalive_connections=subscribers + 50)
    headers = {"Authorization": f"Bearer {token}"}
    async with httpx.AsyncClient(base_url=base_url, headers=headers, limits=limits,
                                 timeout=httpx.Timeout(timeout_s, connect=10)) as client:
        streams = [asyncio.create_task(_subscribe(client, run_id, seqs, figures.errors)) for seqs in figures.sequences]
        stop = asyncio.Event()
        if started is not None:
            started.set()
        reader = asyncio.create_task(_read(client, read_paths, rate_per_s, duration_s, figures, stop))
        done, _ = await asyncio.wait(streams, timeout=timeout_s)
        stop.set()
        await reader
        for t in streams:
            t.cancel()
        await asyncio.gather(*streams, return_exceptions=True)
        if len(done) < len(streams):
            figures.errors.append(f"{len(streams) - len(done)} streams had not ended after {timeout_s} s")
    return figures
