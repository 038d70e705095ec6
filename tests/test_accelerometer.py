"""The accelerometer driver against its simulator over a real pseudo-terminal (no mocks).

Levelling (paper, Appendix A.3 Step 1): tilt from the specific force, the surface-minus-board
figure, and every fault the line can throw at the driver: the driver retries, raises, or
answers with the true value, and never with a wrong number.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time

import pytest

from drivers.accelerometer import (
    G0,
    Accelerometer,
    Identity,
    SpecificForce,
    Tilt,
    parse_idn_reply,
    parse_meas_reply,
    tilt,
    tilt_difference,
)
from drivers.errors import DeviceFault, DeviceTimeout, IdentityError, LimitError, ProtocolError
from simulators.accelerometer_sim import DEFAULT_IDENTITY, SimulatedAccelerometer, tilted_force

TIMEOUT_S = 0.25  # the driver's answer timeout in these tests: the simulator answers in ~1 ms


def _ttys() -> set[str]:
    """This process's open pty fds (master and slave sides)."""
    found = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("/dev/pts/") or target == "/dev/ptmx":
            found.add(f"{fd}->{target}")
    return found


@pytest.fixture(autouse=True)
def no_leaks():
    threads, ttys = set(threading.enumerate()), _ttys()
    yield
    assert set(threading.enumerate()) - threads == set(), "a thread was left running"
    assert _ttys() - ttys == set(), "a pty fd was left open"


DIALECTS = ["mfns", "inclino-g"]


@pytest.fixture(params=DIALECTS)
def sim(request):
    """The simulated device speaking each shipped dialect (the project's and a foreign one)."""
    with SimulatedAccelerometer(seed=7, dialect=request.param) as s:
        yield s


def _driver(sim: SimulatedAccelerometer, retries: int = 2) -> Accelerometer:
    return Accelerometer.from_url(sim.url, timeout_s=TIMEOUT_S, retries=retries, dialect=sim.dialect.name)


def IDN(sim: SimulatedAccelerometer) -> str:  # noqa: N802 - the command as the device receives it
    return sim.dialect.commands.identify


def MEAS(sim: SimulatedAccelerometer) -> str:  # noqa: N802
    return sim.dialect.commands.measure


@pytest.fixture
def acc(sim):
    with _driver(sim) as a:
        a.set_averaging(10)
        yield a


def tilt_sigma_deg(sim: SimulatedAccelerometer, n: int) -> float:
    """Expected σ of a tilt angle with n-sample averaging: σ_axis / g (small angles), in degrees."""
    return math.degrees(sim.sigma(n) / G0)


def assert_tilt(t: Tilt, about_x: float, about_y: float, tol_deg: float) -> None:
    assert abs(t.about_x_deg - about_x) < tol_deg and abs(t.about_y_deg - about_y) < tol_deg, (t, about_x, about_y)


# --- pure: tilt convention ----------------------------------------------------------------------
def test_flat_sensor_reads_plus_g_up_and_zero_tilt():
    assert tilted_force(0.0, 0.0) == (0.0, 0.0, G0)
    assert tilt(SpecificForce(0.0, 0.0, G0)) == Tilt(0.0, 0.0)


@pytest.mark.parametrize("about_x, about_y", [(0.5, -0.2), (-3.0, 7.5), (0.001, 0.0), (45.0, -30.0), (-80.0, 60.0)])
def test_tilt_inverts_tilted_force(about_x, about_y):
    t = tilt(SpecificForce(*tilted_force(about_x, about_y)))
    assert t.about_x_deg == pytest.approx(about_x, abs=1e-12)
    assert t.about_y_deg == pytest.approx(about_y, abs=1e-12)


def test_tilt_signs():
    ax, ay, az = tilted_force(1.0, 0.0)  # +about_x: the +Y edge up, so +Y sees part of "up"
    assert ay > 0 and ax == 0.0
    ax, ay, az = tilted_force(0.0, 1.0)  # +about_y: the +X edge down, so +X sees part of "down"
    assert ax < 0 and ay == 0.0


def test_tilt_difference_is_surface_minus_board():
    d = tilt_difference(Tilt(0.01, -0.02), Tilt(0.5, -0.2))
    assert d.about_x_deg == pytest.approx(-0.49) and d.about_y_deg == pytest.approx(0.18)
    assert d.about_x_arcsec == pytest.approx(-0.49 * 3600) and d.about_y_arcsec == pytest.approx(0.18 * 3600)
    # Forces are accepted as well as tilts.
    d2 = tilt_difference(SpecificForce(*tilted_force(0.01, -0.02)), SpecificForce(*tilted_force(0.5, -0.2)))
    assert d2.about_x_deg == pytest.approx(-0.49) and d2.about_y_deg == pytest.approx(0.18)


# --- pure: strict parsing -----------------------------------------------------------------------
@pytest.mark.parametrize("line", [
    "0.000000,0.000000",  # two fields
    "0.000000,0.000000,9.806650,1.000000",  # four fields
    "0.0,0.0,9.8",  # not six decimals
    "0.000000,0.000000,9.8066500",  # seven decimals
    "0.000000, 0.000000,9.806650",  # a space
    "0.000000,0.000000,nan",
    "0.000000,0.000000,inf",
    "0.000000,0.000000,1e1",
    "0.000000,0.000000,0.000000",  # implausible norm (0 g)
    "0.000000,0.000000,19.613300",  # implausible norm (2 g)
    "0.000000,0.000000,9.8O6650",  # a letter
    "0.000000,0.000000,",
])
def test_meas_parser_refuses(line):
    with pytest.raises(ValueError):
        parse_meas_reply(line)


def test_meas_parser_accepts():
    assert parse_meas_reply("-0.000001,+0.085581,9.806277") == SpecificForce(-0.000001, 0.085581, 9.806277)


@pytest.mark.parametrize("line", ["SimSensors,ACC-1,SIM0001", "a,b,c,d,e", "a,,c,d", "1.000000,2.000000,9.806650"])
def test_idn_parser_refuses(line):
    with pytest.raises(ValueError):
        parse_idn_reply(line)


# --- over the pty ---------------------------------------------------------------------------------
def test_from_url_checks_the_url():
    with pytest.raises(ValueError, match="serial"):
        Accelerometer.from_url("modbus-tcp://127.0.0.1:5020?unit=1")
    with pytest.raises(ValueError, match="parity"):
        Accelerometer.from_url("serial:///dev/ttyACM0?baud=115200&parity=E")
    a = Accelerometer.from_url("serial:///dev/ttyACM0?baud=9600", timeout_s=0.5, retries=1)
    assert (a.port, a.baud, a.timeout_s, a.retries) == ("/dev/ttyACM0", 9600, 0.5, 1)


def test_identify(sim, acc):
    assert acc.identify() == Identity("SimSensors", "ACC-1", "SIM0001", "1.2") == parse_idn_reply(DEFAULT_IDENTITY)
    assert acc.identify(expect_model="ACC-1", expect_serial="SIM0001").serial == "SIM0001"
    with pytest.raises(IdentityError, match="SIM0002"):
        acc.identify(expect_serial="SIM0002")


def test_set_averaging_and_refusals_before_sending(sim, acc):
    acc.set_averaging(100)
    assert sim.averaging == 100 and acc.averaging == 100
    sent = sim.received
    for bad in (0, 1001, -5, 2.5, True):
        with pytest.raises(LimitError):
            acc.set_averaging(bad)
    assert sim.received == sent, "a refused averaging must not reach the device"
    assert sim.averaging == 100 and acc.averaging == 100


def test_measure_at_a_known_tilt(sim, acc):
    sim.set_tilt(0.5, -0.2)
    acc.set_averaging(100)
    sigma = tilt_sigma_deg(sim, 100)  # 20 µg/√Hz at 1 kHz, AVG 100: ≈ 0.0026° (9 arcsec)
    assert sigma == pytest.approx(math.degrees(sim.noise_density_ug * 1e-6 * math.sqrt(500) / 10), rel=1e-9)
    f = acc.measure()
    assert f.norm == pytest.approx(G0, abs=6 * sim.sigma(100))
    assert_tilt(acc.tilt(f), 0.5, -0.2, 5 * sigma)


def test_noise_matches_the_noise_density(sim, acc):
    """The spread of repeated readings is the per-sample σ over √n."""
    for n, count in ((1, 150), (16, 60)):
        acc.set_averaging(n)
        readings = [acc.measure() for _ in range(count)]
        for axis in ("ax", "ay", "az"):
            values = [getattr(r, axis) for r in readings]
            mean = sum(values) / count
            sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (count - 1))
            # The sample SD of `count` normal values is within ±5 of its relative σ 1/√(2(count-1)).
            assert sd == pytest.approx(sim.sigma(n), rel=5 / math.sqrt(2 * (count - 1))), (n, axis, sd)


def test_tilt_difference_between_two_placements(sim, acc):
    acc.set_averaging(100)
    sim.set_tilt(0.01, -0.02)  # on the turntable's mounting surface
    surface = acc.tilt(acc.measure())
    sim.set_tilt(0.5, -0.2)  # on the board's back
    board = acc.tilt(acc.measure())
    d = acc.tilt_difference(surface, board)
    tol = 5 * math.sqrt(2) * tilt_sigma_deg(sim, 100)
    assert abs(d.about_x_deg - (-0.49)) < tol and abs(d.about_y_deg - 0.18) < tol
    assert d.about_x_arcsec == pytest.approx(d.about_x_deg * 3600)


# --- faults -------------------------------------------------------------------------------------
TRUTH = (0.3, -0.4)


def _assert_true_value(sim, force: SpecificForce) -> None:
    assert_tilt(tilt(force), *TRUTH, 6 * tilt_sigma_deg(sim, 10))


@pytest.mark.parametrize("k", [1, 2])
def test_garbled_answers_are_retried_and_the_true_value_returned(sim, acc, caplog, k):
    sim.set_tilt(*TRUTH)
    sim.garble_next(k)
    with caplog.at_level(logging.WARNING, logger="drivers.accelerometer"):
        f = acc.measure()
    _assert_true_value(sim, f)
    assert sum("retry" in r.getMessage() for r in caplog.records) == k


def test_garbled_identity_and_ok_are_retried(sim, acc):
    sim.garble_next(1)
    assert acc.identify().serial == "SIM0001"
    sim.garble_next(1)
    acc.set_averaging(20)
    assert acc.averaging == sim.averaging == 20


def test_truncated_answer_is_retried(sim, acc, caplog):
    sim.set_tilt(*TRUTH)
    sim.truncate_next(1)
    with caplog.at_level(logging.WARNING, logger="drivers.accelerometer"):
        f = acc.measure()
    _assert_true_value(sim, f)
    assert any("partial" in r.getMessage() for r in caplog.records)


def test_partial_line_is_a_protocol_error_not_a_value(sim):
    with _driver(sim, retries=0) as a:
        a.set_averaging(1)
        sim.truncate_next(1)
        with pytest.raises(ProtocolError, match="partial"):
            a.measure()


def test_silent_device_times_out_after_the_retries_in_bounded_time(sim, acc):
    acc.set_averaging(1)
    sim.silence_next(10)
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match="3 attempt"):
        acc.measure()
    elapsed = time.monotonic() - t0
    assert 3 * TIMEOUT_S <= elapsed < 3 * TIMEOUT_S + 0.5


def test_device_error_is_a_fault_with_its_reason_and_not_retried(sim, acc):
    sim.set_tilt(*TRUTH)
    sim.error_next(1, "overrange on z")
    sent = len(sim.received)
    with pytest.raises(DeviceFault) as info:
        acc.measure()
    assert info.value.text == "overrange on z"
    assert sim.received[sent:] == [MEAS(sim)], "ERR is the device's answer: no retry"
    _assert_true_value(sim, acc.measure())  # the link is still in step
    assert sim.received[sent + 1:] == [MEAS(sim)], "no resynchronisation needed after ERR"


def test_device_refusal_of_an_unknown_command_reaches_the_caller(sim, acc):
    with pytest.raises(DeviceFault, match="unknown command"):
        acc._transact("ok", "SELFTEST")


def test_late_identity_answer_is_not_taken_for_the_next_measurement(sim):
    """A delayed *IDN? answer arrives while the driver waits for MEAS?: it is discarded."""
    sim.set_tilt(*TRUTH)
    with _driver(sim, retries=0) as a:
        a.set_averaging(10)
        sim.delay_next(TIMEOUT_S + 0.15)
        with pytest.raises(DeviceTimeout):
            a.identify()
        _assert_true_value(sim, a.measure())
        # The driver fenced with a MEAS? (an *IDN? was outstanding) and discarded the late identity.
        assert sim.received[-3:] == [IDN(sim), MEAS(sim), MEAS(sim)]


def test_late_measurement_is_not_taken_for_the_next_measurement(sim):
    """The same shape: a late MEAS? answer (old tilt) must not pass for the next MEAS? (new tilt)."""
    with _driver(sim, retries=0) as a:
        a.set_averaging(10)
        sim.set_tilt(0.5, 0.5)
        sim.delay_next(TIMEOUT_S + 0.15)
        with pytest.raises(DeviceTimeout):
            a.measure()
        sim.set_tilt(*TRUTH)
        _assert_true_value(sim, a.measure())
        assert sim.received[-3:] == [MEAS(sim), IDN(sim), MEAS(sim)]


def test_late_answer_within_the_retry_budget_is_recovered(sim, acc):
    sim.delay_next(TIMEOUT_S + 0.1)
    assert acc.identify().model == "ACC-1"


def test_late_answers_of_both_shapes_are_drained(sim):
    """*IDN? late, then the MEAS? fence late too: the driver waits for a quiet line before fencing."""
    sim.set_tilt(*TRUTH)
    with _driver(sim, retries=2) as a:
        a.set_averaging(1)
        sim.delay_next(2 * TIMEOUT_S + 0.1)  # outlasts the first attempt and the MEAS? fence
        assert a.identify().vendor == "SimSensors"
        assert sim.received[-4:] == [IDN(sim), MEAS(sim), IDN(sim), IDN(sim)]
        _assert_true_value(sim, a.measure())


@pytest.mark.parametrize("fault, error", [("garble_next", ProtocolError), ("truncate_next", ProtocolError),
                                          ("silence_next", DeviceTimeout)])
def test_exhausted_retry_budget_raises_and_never_returns_a_number(sim, acc, fault, error):
    sim.set_tilt(*TRUTH)
    acc.set_averaging(1)
    getattr(sim, fault)(3)  # one per attempt: the command, then the fence of each retry
    with pytest.raises(error, match="3 attempt"):
        acc.measure()
    acc.set_averaging(10)  # and the link recovers afterwards
    _assert_true_value(sim, acc.measure())


def test_use_before_open_is_refused(sim):
    a = _driver(sim)
    with pytest.raises(Exception, match="not open"):
        a.measure()
    a.close()  # idempotent


def test_a_failing_gravity_source_is_a_device_fault_and_the_simulator_keeps_serving(sim, acc):
    def broken():
        raise RuntimeError("model failed")

    sim.set_gravity_source(broken)
    with pytest.raises(DeviceFault, match="sensor fault"):
        acc.measure()
    sim.set_tilt(*TRUTH)
    _assert_true_value(sim, acc.measure())


# --- dialects -----------------------------------------------------------------------------------
def test_the_foreign_dialect_is_really_on_the_wire():
    """inclino-g: terse commands, CRLF, g with signs, its axes turned 90 deg about z (x_sensor = y_device,
    y_sensor = -x_device): a raw pty read shows its own format, and the driver still returns m/s^2 in
    the sensor axes."""
    with SimulatedAccelerometer(seed=3, dialect="inclino-g", integration_delay=False) as sim:
        sim.set_gravity_source(lambda: (1.0, -2.0, 9.0))  # sensor axes, m/s^2
        fd = os.open(sim.device_path, os.O_RDWR | os.O_NOCTTY)
        try:
            os.write(fd, b"FILT 1\r\n")
            os.write(fd, b"RD\r\n")
            os.write(fd, b"MEAS?\r\n")
            deadline, got = time.monotonic() + 5.0, b""
            while got.count(b"\r\n") < 3 and time.monotonic() < deadline:
                time.sleep(0.01)
                try:
                    got += os.read(fd, 4096)
                except BlockingIOError:
                    pass
        finally:
            os.close(fd)
        ack, reading, refused = got.decode().split("\r\n")[:3]
        assert ack == "ACK" and refused.startswith("NAK unknown command")
        import re
        m = re.fullmatch(r"X=([+-]\d\.\d{5})g Y=([+-]\d\.\d{5})g Z=([+-]\d\.\d{5})g", reading)
        assert m, reading
        x, y, z = (float(v) for v in m.groups())
        tol = 6 * sim.sigma(1) / G0 + 1e-5
        assert abs(x - 2.0 / G0) < tol and abs(y - 1.0 / G0) < tol and abs(z - 9.0 / G0) < tol
        with Accelerometer.from_url(sim.url, dialect="inclino-g") as acc:
            assert acc.identify() == Identity("SimSensors", "ACC-1", "SIM0001", "1.2")
            f = acc.measure()
            assert abs(f.ax - 1.0) < 6 * sim.sigma(1) + 1e-4 and abs(f.ay + 2.0) < 6 * sim.sigma(1) + 1e-4
        with Accelerometer.from_url(sim.url, timeout_s=0.2, retries=0) as wrong:  # the mfns dialect on it
            with pytest.raises(ProtocolError, match="NAK unknown command"):  # refused, never misread
                wrong.identify()


def test_dialects_are_refused_naming_the_key():
    import copy
    import tomllib

    from drivers.accelerometer_dialect import DIALECT_DIR, DialectError, load_dialect, parse_dialect
    base = tomllib.loads((DIALECT_DIR / "mfns.toml").read_text())
    cases = [
        (lambda d: d.update(baud=9600), "baud"),
        (lambda d: d["commands"].update(averaging="AVG"), "commands.averaging"),
        (lambda d: d["replies"]["measure"].update(pattern="(?P<x>.*),(?P<y>.*)"), "replies.measure.pattern"),
        (lambda d: d["replies"]["measure"].update(pattern="(?P<x>[0-9"), "replies.measure.pattern"),
        (lambda d: d["replies"]["measure"].update(format="{x:.2f},{y:.2f},{z:.2f}"), "replies.measure.format"),
        (lambda d: d["replies"]["ok"].update(pattern=".*", format="OK"), "replies.ok.pattern"),
        (lambda d: d["axes"].update(y="+x"), "axes"),
        (lambda d: d.update(unit="furlong/s2"), "unit"),
    ]
    for edit, key in cases:
        data = copy.deepcopy(base)
        edit(data)
        with pytest.raises(DialectError) as info:
            parse_dialect(data, "test.toml")
        assert key in str(info.value), (key, str(info.value))
    with pytest.raises(DialectError, match="no dialect 'acme'.*inclino-g"):
        load_dialect("acme")
