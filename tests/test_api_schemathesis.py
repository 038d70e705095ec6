"""schemathesis against the service's own OpenAPI, served by uvicorn on 127.0.0.1 with the
simulated station behind it: no 5xx on any operation, and every response matches the schema.

Runs created by the fuzzer execute an empty sequence (they open and close the station's devices
and end done at once), so generated runs do not turn the table for minutes; every other
operation reaches the real worker, drivers and simulator. The live streams are left to the
API tests (a stream never ends by itself). A finding fails this test, and so CI.
"""

from __future__ import annotations

import io
import json
import zipfile
import zlib

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.errors import Unsatisfiable
from schemathesis.generation.modes import GenerationMode

from service.settings import Role
from service_helpers import ServiceThread, brisk, headers
from simulators.station import StationThread


def _png(width: int, height: int) -> bytes:
    """A PNG signature and IHDR claiming ``width`` x ``height`` grey pixels, and no pixels at all."""
    ihdr = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([8, 0, 0, 0, 0])
    return (b"\x89PNG\r\n\x1a\n" + len(ihdr).to_bytes(4, "big") + b"IHDR" + ihdr
            + zlib.crc32(b"IHDR" + ihdr).to_bytes(4, "big"))


_MANIFESTS = st.one_of(
    st.just("{}"), st.just("[" * 100_000 + "]" * 100_000), st.just("\xff\xfe not utf-8"),
    st.recursive(st.none() | st.booleans() | st.integers() | st.text(max_size=8),
                 lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
                 max_leaves=10).map(json.dumps),
    st.builds(lambda side, n: json.dumps({
        "format": "mfns-dataset/1", "cameras": [{"id": "x", "width": side, "height": side}],
        "board": {"type": "checkerboard", "inner_corners": [9, 6], "square_mm": 25.0},
        "frames": [{"id": f"x-{i}", "camera": "x", "file": f"images/x/x-{i}.png", "kind": "free"} for i in range(n)]}),
        st.sampled_from([640, 1280, 32768, 65535]), st.integers(0, 3)),
)


@st.composite
def capture_zips(draw) -> bytes:  # noqa: ANN001
    """Zips such as a client could send: a manifest (empty, deeply nested, not UTF-8, random JSON, or a
    plausible one), PNGs whose header claims up to 65535², hostile names, stored or deflated, and
    sometimes a byte flipped (a CRC mismatch) or the archive cut short."""
    buf = io.BytesIO()
    method = draw(st.sampled_from([zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED]))
    top = draw(st.sampled_from(["", "capture/"]))
    with zipfile.ZipFile(buf, "w", method) as z:
        z.writestr(top + "manifest.json", draw(_MANIFESTS))
        for i in range(draw(st.integers(0, 3))):
            side = draw(st.sampled_from([640, 1280, 32768, 65535]))
            z.writestr(f"{top}images/x/x-{i}.png", _png(side, side))
        for name in draw(st.lists(st.sampled_from(["../escape", "/abs", "a\\b", "C:x", "images/", "ok.txt"]),
                                  max_size=2, unique=True)):
            z.writestr(name, b"x")
    data = bytearray(buf.getvalue())
    damage = draw(st.sampled_from(["none", "flip", "cut"]))
    if damage == "flip" and len(data) > 40:
        data[draw(st.integers(30, len(data) - 1))] ^= 0xFF
    elif damage == "cut":
        data = data[: draw(st.integers(0, len(data)))]
    return bytes(data)


# capture folders are uploaded as application/zip: zips built by capture_zips (a custom media type)
schemathesis.openapi.media_type("application/zip", capture_zips())


@pytest.fixture(scope="module")
def fuzzed_service(tmp_path_factory):
    with StationThread(brisk("paper", 5), 5) as st, \
            ServiceThread(tmp_path_factory.mktemp("fuzz"), [st.station_file()],
                          worker_options={"sequence": lambda _config: [], "commission_checks": no_checks}) as svc:
        yield svc


async def no_checks(_station, **_options) -> list:
    """The fuzzer reaches POST .../commission as an admin: the route is under test, not the doctor's
    checks (tests/test_commission_api.py runs those), so a commissioning here checks nothing."""
    return []


def test_no_operation_answers_5xx_or_off_schema(fuzzed_service):
    svc = fuzzed_service
    station = next(iter(svc.hub.workers))
    with svc.client(Role.technician) as c:
        run_id = c.post("/api/runs", json={"config": {}}).json()["id"]
    real = {"station": station, "run_id": run_id, "camera": "x", "name": "run.log"}
    schema = schemathesis.openapi.from_url(f"{svc.url}/openapi.json")
    schema.config.checks.positive_data_acceptance.expected_statuses = ["2XX", "401", "403", "404", "409",
                                                                               "413", "415", "422"]
    findings, tested, calls = [], 0, []
    for result in schema.get_all_operations():
        operation = result.ok()
        if operation.path.endswith("stream"):
            continue
        names = {p.name for p in operation.path_parameters}
        strategies = [operation.as_strategy(GenerationMode.POSITIVE), operation.as_strategy(GenerationMode.NEGATIVE)]
        if names:
            strategies.append(operation.as_strategy(GenerationMode.POSITIVE,
                                                    path_parameters={n: real[n] for n in names}))
        for strategy in strategies:

            @given(case=strategy)
            @settings(max_examples=10, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True,
                      database=None)
            def fuzz(case):
                calls.append(case.call_and_validate(headers=headers(Role.admin), timeout=60).status_code)

            try:
                fuzz()
            except Unsatisfiable:  # no schema-invalid input exists (an operation without parameters)
                continue
            except Exception as exc:  # noqa: BLE001 - every operation's finding is collected, then reported
                findings.append(f"{operation.method.upper()} {operation.path}: {exc}")
        tested += 1
    assert tested >= 25 and len(calls) >= 10 * tested
    print(f"schemathesis: {len(calls)} calls over {tested} operations; statuses {sorted(set(calls))}")
    assert not findings, "\n\n".join(findings)
