"""The data-link-loss failsafe: a ground station's heartbeats watched, and the personality's
action (hold, return, land) when they stop, with its words (STATUSTEXT) and its delay.
"""

from __future__ import annotations

import abc
import logging
import time

from sim_bridge.vehicles.common import (
    FlightMode,
    m2,
)
from sim_bridge.vehicles.link import Sender

log = logging.getLogger("sim_bridge.vehicles.vehicle")  # one logger for the whole vehicle


class DataLinkFailsafe(abc.ABC):
    """GCS-loss failsafe of :class:`~sim_bridge.vehicles.vehicle.MavlinkVehicle` (module docstring)."""

    # ================================================================== data-link-loss failsafe
    @abc.abstractmethod
    def _is_gcs_heartbeat(self, msg, sender: Sender) -> bool:
        """Does this HEARTBEAT keep the data link alive (the personality's rule)?"""

    @abc.abstractmethod
    def _dll_settings(self) -> tuple[bool, FlightMode | None, float, float]:
        """(check the link at all, the action or None, timeout, delay; wall seconds), from the
        personality's parameters."""

    def _dll_engage(self, action: FlightMode) -> None:
        self._set_mode(action)

    def _on_heartbeat(self, msg, sender: Sender) -> None:
        if not self._is_gcs_heartbeat(msg, sender):
            return
        self._gcs_seen = time.monotonic()
        if self.data_link_lost:
            self.data_link_lost = False
            self._status(m2.MAV_SEVERITY_INFO, self._DLL_BACK_TEXT)
            # PX4 clears a Hold failsafe with its cause: the vehicle goes back to the mode it was
            # in, unless someone changed the mode meanwhile. A Return or Land stays, even one still
            # in its delay, until a mode change or disarm (ArduCopter's failsafes all stay).
            if self._dll_engaged == FlightMode.HOLD and self._DLL_RESTORES:
                if self.mode == FlightMode.HOLD and self._dll_prior not in (None, FlightMode.HOLD):
                    self._set_mode(self._dll_prior)
                self._dll_engaged = self._dll_prior = self._dll_due = None

    def _check_data_link(self, now: float) -> None:
        """The failsafe itself, on the wall clock (a link timer, not warped)."""
        if self._dll_due is not None and now >= self._dll_due:
            self._dll_due = None
            if self.mode == FlightMode.HOLD and not self.on_ground:  # not taken over during the delay
                self._dll_fire(self._dll_engaged)
        check, action, timeout, delay = self._dll_settings()
        if not check or self._gcs_seen is None or self.data_link_lost or now - self._gcs_seen <= timeout:
            return
        self.data_link_lost = True
        self._status(m2.MAV_SEVERITY_WARNING, self._DLL_LOST_TEXT)
        # Only an armed vehicle in the air acts; a landing goes on (PX4 ignores the loss in Land).
        if action is None or not self.armed or self.on_ground or self.mode in (FlightMode.LAND, action):
            return
        self._dll_prior, self._dll_engaged = self.mode, action
        self.dll_events += 1
        if delay > 0 and self._DLL_DELAY_TEXT is not None:
            # PX4 first holds COM_FAIL_ACT_T for the pilot to notice (a mode switch then takes
            # over); a vehicle already in Hold (a guided go-to is AUTO.LOITER) just flies on.
            self._status(m2.MAV_SEVERITY_CRITICAL, self._DLL_DELAY_TEXT.format(delay=delay))
            if self.mode != FlightMode.HOLD:
                self._set_mode(FlightMode.HOLD)
            self._dll_due = now + delay
        else:
            self._dll_fire(action)

    def _dll_fire(self, action: FlightMode | None) -> None:
        if action is None:
            return
        if self._DLL_ACTION_TEXT is not None:
            self._status(m2.MAV_SEVERITY_CRITICAL, self._DLL_ACTION_TEXT)
        if self.mode != action:
            self._dll_engage(action)
