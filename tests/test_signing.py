"""MAVLink 2 message signing: with a key, a vehicle obeys only signed commands, and the service
signs everything it sends (issue: real autopilots, point 8)."""

from __future__ import annotations

import os
import time

os.environ["MAVLINK20"] = "1"

import pytest
from conftest import MISSIONS
from pymavlink import mavutil

from planner.demo import start_simulator, stop_process
from planner.mavlink_out import VehicleLink
from sim_bridge.bus.mavlink import setup_signing, signing_key
from sim_bridge.vehicles.px4 import Px4Uav

m2 = mavutil.mavlink
KEY = signing_key("correct horse battery staple")
OK = m2.MAV_RESULT_ACCEPTED


def _arm_with(port: int, key: bytes | None) -> list:
    """Arm the vehicle on ``port`` from a pymavlink client signing with ``key`` (None: unsigned);
    return the COMMAND_ACKs that came back within 1.5 s."""
    c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255)
    try:
        if key is not None:
            setup_signing(c.mav, key, sign_outgoing=True)
        acks = []
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            c.mav.heartbeat_send(m2.MAV_TYPE_GCS, m2.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            c.mav.command_long_send(1, 1, m2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
            m = c.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.3)
            if m is not None:
                acks.append(m)
        return acks
    finally:
        c.close()


@pytest.mark.parametrize("client_key", [None, signing_key("a wrong passphrase")])
def test_a_signing_vehicle_refuses_unsigned_and_wrongly_signed_commands(small, client_key) -> None:
    """A ground station without the key (or with another one) cannot arm the vehicle: no answer,
    the vehicle stays disarmed, and every refused frame is counted."""
    uav = Px4Uav(small, 1, port=33510, client=("127.0.0.1", 33511), signing_key=KEY).start()
    try:
        assert _arm_with(33510, client_key) == []
        assert not uav.armed
        assert uav.refused_unsigned >= 3
    finally:
        uav.stop()


def test_the_service_link_signs_and_is_obeyed(small) -> None:
    """The planner's link with the key arms the vehicle; the vehicle's own frames are signed, so
    the link hears them (its heartbeat tells it the autopilot)."""
    uav = Px4Uav(small, 1, port=33520, client=("127.0.0.1", 33521), signing_key=KEY).start()
    link = VehicleLink("udpout:127.0.0.1:33520", 1, signing_key=KEY).start()
    try:
        assert link.arm() == OK
        assert uav.armed and uav.refused_unsigned == 0
        assert link.identified.wait(5.0)
    finally:
        link.stop()
        uav.stop()


def test_signed_mission_end_to_end(tmp_path) -> None:
    """`planner sim` and `planner serve` given the same passphrase (the simulator by its
    environment variable, the service by --signing-key) fly the small mission to both thresholds."""
    from test_service import SMALL, finish, serve

    passphrase = "correct horse battery staple"
    proc = start_simulator(str(MISSIONS / "small.toml"), 50, 0, 33530, 33690, signing=passphrase)
    try:
        s = finish(serve(SMALL, 33530, 33690, tmp_path / "m.sqlite", "--signing-key", passphrase))
    finally:
        out = stop_process(proc)
    assert s["success"] and s["lost_vehicles"] == [], out[-2000:]


@pytest.mark.parametrize(
    ("sim_key", "serve_key", "words", "base", "zport"),
    [
        ("correct horse battery staple", "a wrong passphrase", "signing keys probably differ", 33540, 33693),
        ("correct horse battery staple", None, "does the fleet sign? give --signing-key", 33550, 33694),
    ],
    ids=["keys-differ", "service-without-key"],
)  # fmt: skip
def test_a_signing_mismatch_is_named_before_anything_flies(
    tmp_path, sim_key: str, serve_key: str | None, words: str, base: int, zport: int
) -> None:
    """The simulator's vehicles sign with one passphrase and the service with another (or with
    none): within seconds, before any take-off is commanded, one line names the vehicle and the
    likely cause and the service exits 2 (not the minutes of unacknowledged commands and a false
    'did not take off' that it used to give)."""
    from test_service import SMALL, serve

    proc = start_simulator(str(MISSIONS / "small.toml"), 20, 0, base, zport, signing=sim_key)
    try:
        extra = ("--signing-key", serve_key) if serve_key else ()
        t0 = time.monotonic()
        svc = serve(SMALL, base, zport, tmp_path / "m.sqlite", *extra)
        _, err = svc.communicate(timeout=60)
        took = time.monotonic() - t0
    finally:
        stop_process(proc)
    lines = [x for x in err.strip().splitlines() if x.startswith("planner: error:")]
    print(f"{took:.1f} s: {lines}")
    assert svc.returncode == 2, err[-2000:]
    assert len(lines) == 1 and "vehicle " in lines[0] and words in lines[0], err[-2000:]
    assert took < 30
