"""Leak checks shared by the async driver tests: nothing may outlive a test."""

from __future__ import annotations

import asyncio
import contextlib
import os
import threading
import time
from pathlib import Path


def live_children() -> list[int]:
    """Live child processes of this process (zombies excluded)."""
    me, found = os.getpid(), []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError):
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) == me and fields[0] != "Z":
                found.append(int(stat.parent.name))
    return found


def run(scenario, timeout_s: float = 20.0):
    """Run an async scenario in a fresh loop; fail if it leaves a task, a thread or a child process."""
    threads_before = threading.active_count()

    async def main():
        try:
            return await asyncio.wait_for(scenario(), timeout_s)
        finally:
            me = asyncio.current_task()
            deadline = time.monotonic() + 2.0
            while (left := [t for t in asyncio.all_tasks() if t is not me and not t.done()]) and \
                    time.monotonic() < deadline:
                await asyncio.sleep(0.01)
            assert not left, f"tasks left running: {left}"

    result = asyncio.run(main())
    deadline = time.monotonic() + 2.0
    while (threading.active_count() > threads_before or live_children()) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert threading.active_count() <= threads_before, threading.enumerate()
    assert not live_children(), f"child processes left: {live_children()}"
    return result

