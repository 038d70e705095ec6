"""schemathesis against the service's own OpenAPI, served by uvicorn on 127.0.0.1 with the
simulated station behind it: no 5xx on any operation, and every response matches the schema.

Runs created by the fuzzer execute an empty sequence (they open and close the station's devices
and end done at once), so generated runs do not turn the table for minutes; every other
operation reaches the real worker, drivers and simulator. The live streams are left to the
API tests (a stream never ends by itself). A finding fails this test, and so CI.
"""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis.generation.modes import GenerationMode

from service.settings import Role
from service_helpers import ServiceThread, brisk, headers
from simulators.station import StationThread


@pytest.fixture(scope="module")
def fuzzed_service(tmp_path_factory):
    with StationThread(brisk("paper", 5), 5) as st, \
            ServiceThread(tmp_path_factory.mktemp("fuzz"), [st.station_file()],
                          worker_options={"sequence": lambda _config: []}) as svc:
        yield svc


def test_no_operation_answers_5xx_or_off_schema(fuzzed_service):
    svc = fuzzed_service
    station = next(iter(svc.hub.workers))
    with svc.client(Role.technician) as c:
        run_id = c.post("/api/runs", json={"config": {}}).json()["id"]
    real = {"station": station, "run_id": run_id, "camera": "x", "name": "run.log"}
    schema = schemathesis.openapi.from_url(f"{svc.url}/openapi.json")
    schema.config.checks.positive_data_acceptance.expected_statuses = ["2XX", "401", "403", "404", "409", "422"]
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
