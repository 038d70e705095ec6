"""Round-trip latency of one register read (input register 4, the status) through the turntable
driver's request path (drivers/turntable.py: per-request timeout, lock, reply checks), against the
simulator over Modbus TCP on 127.0.0.1 and over Modbus RTU on a socat pty pair; a bare pymodbus
client beside it shows what the driver adds. Prints the median and the 95th percentile.

Run: ``.venv/bin/python bench/modbus_latency.py [--reads 500]`` (needs socat for the pty).
"""

from __future__ import annotations

import argparse
import asyncio
import math
import statistics
import time

from pymodbus.client import AsyncModbusSerialClient, AsyncModbusTcpClient

from drivers.turntable import Turntable, TurntableLimits
from drivers.turntable_protocol import Input
from simulators.turntable_model import TurntableModel
from simulators.turntable_server import TurntableServer

LIMITS = TurntableLimits((-360.0, 360.0), (-95.0, 95.0), 20.0, 10.0, 0.3)
WARM_UP = 20


def p95(samples: list[float]) -> float:
    ordered = sorted(samples)
    return ordered[max(0, math.ceil(0.95 * len(ordered)) - 1)]


async def _time(read, reads: int) -> list[float]:
    for _ in range(WARM_UP):
        await read()
    samples = []
    for _ in range(reads):
        t0 = time.perf_counter()
        await read()
        samples.append(time.perf_counter() - t0)
    return samples


async def driver_samples(url: str, reads: int) -> list[float]:
    async with Turntable.from_url(url, LIMITS) as table:
        return await _time(lambda: table.read_input_registers(Input.STATUS, 1), reads)


async def raw_samples(client, reads: int) -> list[float]:
    await client.connect()
    try:
        return await _time(lambda: client.read_input_registers(Input.STATUS, count=1, device_id=1), reads)
    finally:
        client.close()


async def main(reads: int) -> None:
    async with TurntableServer(TurntableModel(homed=True), rtu=True) as server:
        rows = [
            ("TCP 127.0.0.1", "driver", await driver_samples(server.tcp_url, reads)),
            ("TCP 127.0.0.1", "bare pymodbus", await raw_samples(
                AsyncModbusTcpClient("127.0.0.1", port=server.tcp_port, timeout=1, retries=0, reconnect_delay=0),
                reads)),
            ("RTU socat pty", "driver", await driver_samples(server.rtu_url, reads)),
            ("RTU socat pty", "bare pymodbus", await raw_samples(
                AsyncModbusSerialClient(server.rtu_device, baudrate=115200, timeout=1, retries=0, reconnect_delay=0),
                reads)),
        ]
    print(f"one input-register read, {reads} reads after {WARM_UP} warm-up, simulator in the same process")
    print(f"{'transport':<15} {'client':<14} {'median ms':>10} {'p95 ms':>8}")
    for transport, client, samples in rows:
        print(f"{transport:<15} {client:<14} {statistics.median(samples) * 1e3:>10.3f} {p95(samples) * 1e3:>8.3f}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reads", type=int, default=500)
    asyncio.run(main(parser.parse_args().reads))
