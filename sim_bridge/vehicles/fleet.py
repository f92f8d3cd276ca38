"""The fleet builder: the software UAVs of a mission, each with its autopilot personality.

:class:`Fleet` sits above both personalities (:mod:`sim_bridge.vehicles.px4`, :mod:`sim_bridge.vehicles.ardupilot`)
and the shared vehicle (:mod:`sim_bridge.vehicles.vehicle`), which import neither it nor each other: it
numbers the vehicles, lays out their ports (PX4 SITL's by default), seeds their loss processes,
stands them on their launch spots and starts and stops them together.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

from sim_bridge.vehicles.airframe import Capture
from sim_bridge.vehicles.ardupilot import ArduCopterUav
from sim_bridge.vehicles.px4 import PX4_SITL_CLIENT_PORT, PX4_SITL_VEHICLE_PORT, Px4Uav
from sim_bridge.vehicles.vehicle import MavlinkVehicle, launch_spots
from sim_bridge.world.mission import Mission

__all__ = ["AUTOPILOTS", "Fleet"]

#: The personalities a fleet's ``autopilots`` names.
AUTOPILOTS: dict[str, type[MavlinkVehicle]] = {"px4": Px4Uav, "ardupilot": ArduCopterUav}


class Fleet:
    """The software UAVs of a mission: sysids 1..N on PX4 SITL's ports (or ``base_port`` / ``base_client_port``).

    Vehicle ``i`` (0-based, sysid ``i + 1``) listens on ``base_port + i`` and sends to
    ``(client_host, base_client_port + i)``; extra keyword arguments go to every
    personality. ``seed`` seeds vehicle ``i`` with ``seed + i`` (independent losses);
    ``ground_alt_m[i]`` is vehicle ``i``'s home elevation above the mission origin (default 0);
    ``base_gcs_port`` / ``base_onboard_port`` add PX4 SITL's GCS and onboard links (18570 + i,
    14280 + i there), sending to ``gcs_client_port`` and ``base_onboard_client_port`` + i (14550
    and 14030 + i by default; ``sim_bridge.vehicles.px4.port_layout``); ``launch_spacing_m`` > 0
    stands the vehicles that far apart on a grid in the launch cell (:func:`launch_spots`)
    instead of all on its centre; ``autopilots[i]`` picks vehicle ``i``'s personality, "px4"
    (default, :mod:`sim_bridge.vehicles.px4`) or "ardupilot" (:mod:`sim_bridge.vehicles.ardupilot`).
    """

    def __init__(
        self,
        mission: Mission,
        *,
        count: int | None = None,
        base_port: int = PX4_SITL_VEHICLE_PORT,
        base_client_port: int = PX4_SITL_CLIENT_PORT,
        client_host: str = "127.0.0.1",
        seed: int | None = None,
        ground_alt_m: Sequence[float] | None = None,
        base_gcs_port: int | None = None,
        base_onboard_port: int | None = None,
        gcs_client_port: int | None = None,
        base_onboard_client_port: int | None = None,
        launch_spacing_m: float = 0.0,
        autopilots: Sequence[str] | None = None,
        **uav_kwargs,
    ) -> None:
        n = mission.uav.count if count is None else count
        if n < 1:
            raise ValueError("a fleet needs at least one vehicle")
        kinds = AUTOPILOTS
        names = list(autopilots) if autopilots is not None else ["px4"] * n
        if len(names) != n or any(a not in kinds for a in names):
            raise ValueError(f"autopilots must name {n} of {sorted(kinds)}, got {names}")
        self.mission = mission
        self.vehicles = [
            kinds[names[i]](
                mission, i + 1, port=base_port + i, client=(client_host, base_client_port + i),
                seed=None if seed is None else seed + i,
                ground_alt_m=0.0 if ground_alt_m is None else ground_alt_m[i],
                gcs_port=None if base_gcs_port is None else base_gcs_port + i,
                onboard_port=None if base_onboard_port is None else base_onboard_port + i,
                gcs_client_port=gcs_client_port,
                onboard_client_port=None if base_onboard_client_port is None else base_onboard_client_port + i,
                home_offset_m=launch_spots(n, launch_spacing_m)[i], **uav_kwargs,
            )
            for i in range(n)
        ]  # fmt: skip

    def start(self) -> Fleet:
        started: list[MavlinkVehicle] = []
        try:
            for v in self.vehicles:
                started.append(v.start())
        except BaseException:
            for v in started:
                v.stop()
            raise
        return self

    def stop(self) -> None:
        errors = []
        for v in self.vehicles:
            try:
                v.stop()
            except Exception as exc:  # pragma: no cover - stop every vehicle even if one misbehaves
                errors.append(exc)
        if errors:
            raise errors[0]

    def __enter__(self) -> Fleet:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def __len__(self) -> int:
        return len(self.vehicles)

    def __iter__(self) -> Iterator[MavlinkVehicle]:
        return iter(self.vehicles)

    def __getitem__(self, index: int) -> MavlinkVehicle:
        return self.vehicles[index]

    @property
    def connection_urls(self) -> list[str]:
        return [v.connection_url for v in self.vehicles]

    @property
    def captures(self) -> list[Capture]:
        """Every vehicle's photos, in order of simulated time."""
        out = [c for v in self.vehicles for c in list(v.captures)]
        return sorted(out, key=lambda c: (c.sim_time_s, c.sysid, c.index))

    @property
    def captured_cells(self) -> set[tuple[int, int]]:
        return set().union(*(set(v.captured_cells) for v in self.vehicles))
