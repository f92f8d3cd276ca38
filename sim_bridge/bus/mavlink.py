"""MAVLink connections to any peer (a vehicle, SITL, a router): opening one, and MAVLink 2 signing.

What the planner's command links, the telemetry bridge and the software vehicles share: the
signing rules must be one (a key derived as MAVProxy derives it, RADIO_STATUS the one message
accepted unsigned), and every connection that cannot be opened is said in one line. Importing
this module sets ``MAVLINK20`` before pymavlink is loaded, so every importer gets MAVLink 2.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"  # must precede any pymavlink import (mavutil reads it once)

import hashlib
import time

from pymavlink.dialects.v20 import common as mavlink2

SIGNING_EPOCH_S = 1420070400  # MAVLink 2 signing counts time from 2015-01-01, in 10 us units
#: Where `planner` commands read the signing passphrase when --signing-key is not given.
SIGNING_ENV = "PLANNER_SIGNING_KEY"
#: Messages a signing system still accepts unsigned: RADIO_STATUS, which radios inject themselves.
UNSIGNED_ALLOWED = frozenset({109})


def signing_key(passphrase: str) -> bytes:
    """The 32-byte MAVLink 2 signing key of a passphrase: its SHA-256, as MAVProxy's
    ``signing setup`` derives it, so a vehicle set up from MAVProxy and this project agree."""
    return hashlib.sha256(passphrase.encode()).digest()


class ConnectionFailed(OSError):
    """A MAVLink connection string that could not be opened; its message is the one line to show."""


def open_connection(url: str, **kwargs):
    """``mavutil.mavlink_connection(url, **kwargs)``, with a failure said in one line naming what
    was tried (a TCP port nobody listens on, a serial device that is not there, an address that
    cannot be bound) instead of pymavlink's or pyserial's traceback."""
    import contextlib
    import io

    from pymavlink import mavutil

    try:
        with contextlib.redirect_stdout(io.StringIO()):  # pymavlink prints each TCP retry ("... sleeping")
            return mavutil.mavlink_connection(url, **kwargs)
    except OSError as exc:  # ConnectionRefusedError, pyserial's SerialException, EADDRINUSE, ...
        why = exc.strerror or str(exc) or type(exc).__name__
        hint = " (is the vehicle, SITL or MAVLink router running?)" if url.startswith("tcp") else ""
        raise ConnectionFailed(f"cannot open MAVLink connection {url!r}: {why}{hint}") from None


def signing_timestamp() -> int:
    """Now, in MAVLink 2 signing's units (10 us since 2015-01-01)."""
    return int((time.time() - SIGNING_EPOCH_S) * 100_000)


def setup_signing(mav: mavlink2.MAVLink, key: bytes, sign_outgoing: bool) -> None:
    """Sign what ``mav`` packs (if ``sign_outgoing``) and refuse what it decodes unsigned or
    wrongly signed (pymavlink raises "Invalid signature"), RADIO_STATUS excepted."""
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = sign_outgoing
    mav.signing.timestamp = signing_timestamp()
    mav.signing.link_id = 0
    mav.signing.allow_unsigned_callback = lambda _mav, msg_id: msg_id in UNSIGNED_ALLOWED
