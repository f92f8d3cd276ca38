"""Mission files: the scenario and every parameter of the paper, read from TOML.

Nothing numeric about a scenario lives in code: the world model, the learner and
the planner all take a :class:`Mission`. Loading validates strictly (unknown keys,
wrong types, impossible values) and raises :class:`MissionError` whose message is
one line naming the file and the offending key, because an operator editing a
mission by hand needs to know exactly what to fix.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

Pos = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]
Ratio = Annotated[float, Field(ge=0, le=1)]
Count = Annotated[int, Field(gt=0)]


#: A vehicle on the ground this near its home has landed at home (a landing pad's size): the
#: simulator's and the service's end-of-mission line both judge by it.
AT_HOME_M = 2.0
#: How far apart the vehicles stand in the launch cell (m): real aircraft cannot share a spot,
#: and 20 m or more apart (the separation floor) they take off and land together.
LAUNCH_SPACING_M = 30.0
MAX_CELLS = 10_000  # 100 x 100: arrays stay small enough for a laptop
MAX_UAVS = 250  # MAVLink system ids
#: Each user is a zenoh publisher and a liveliness token of the simulator; declaring them grows
#: faster than linearly (8,000 take 2.5 s on two cores, 100,000 took over 20 minutes), so the
#: validator stops here, where `planner sim` still starts within a couple of seconds.
MAX_USERS = 5_000
MIN_CENTRE_SHARE = 0.01  # hotspots drawn at a minimum distance need this much of the area


class MissionError(ValueError):
    """A mission file that cannot be used; the message is a single line."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=False, allow_inf_nan=False)


class Origin(_Strict):
    """WGS84 point of the grid's south-west corner (cell (0, 0) lies north-east of it)."""

    latitude_deg: Annotated[float, Field(ge=-90, le=90)]
    longitude_deg: Annotated[float, Field(ge=-180, le=180)]
    altitude_m: float = 0.0


class MissionInfo(_Strict):
    #: One chunk of every zenoh key of the mission (hdw/<name>/...): no '*', '$', '/', '#', '?',
    #: space or empty name, which zenoh refuses as a key expression.
    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}$")]
    description: str = ""
    origin: Origin


class Area(_Strict):
    width_m: Pos
    height_m: Pos
    cell_m: Pos

    @property
    def cols(self) -> int:
        return round(self.width_m / self.cell_m)

    @property
    def rows(self) -> int:
        return round(self.height_m / self.cell_m)

    @model_validator(mode="after")
    def _whole_cells(self) -> Area:
        for key, size in (("width_m", self.width_m), ("height_m", self.height_m)):
            n = size / self.cell_m
            if abs(n - round(n)) > 1e-9:
                raise ValueError(f"{key}={size} is not a whole number of cells of {self.cell_m} m")
        return self


class Uav(_Strict):
    count: Count
    speed_mps: Pos
    altitude_m: Pos
    initial_cell: tuple[int, int] = Field(description="(row, col) of the launch cell")
    propulsion_power_w: Pos
    energy_budget_j: Pos
    camera_fov_deg: tuple[Annotated[float, Field(gt=0, lt=180)], Annotated[float, Field(gt=0, lt=180)]]
    #: The camera rule (sim_bridge.world.camera): a photo covers a cell when its footprint covers at
    #: least this share of the cell ...
    min_cell_overlap: Annotated[float, Field(gt=0, le=1)] = 0.9
    #: ... and it was taken no higher than this above the ground (None: 1.1 x altitude_m, the
    #: ground resolution at most 10 % coarser than the mission's).
    max_photo_agl_m: Pos | None = None


class Slot(_Strict):
    """The paper's slot decomposition: flight, decision, capture, communication."""

    flight_s: Pos
    decision_s: NonNeg
    coverage_s: NonNeg
    comm_s: Pos

    @property
    def total_s(self) -> float:
        return self.flight_s + self.decision_s + self.coverage_s + self.comm_s


class Users(_Strict):
    """The ground users: how many, how they move, how much they upload, where they start.

    ``layout = "uniform"`` (the default) draws start positions uniformly over the area.
    ``layout = "clusters"`` starts them around ``clusters`` hotspots (user n at hotspot
    n mod K), Gaussian with ``cluster_spread_m`` per axis, reflected into the area. The
    hotspots are either ``cluster_centres_m`` (fixed, (x east, y north) in metres), or drawn
    uniformly per episode at least ``cluster_min_distance_m`` from the launch cell's centre,
    so that they need not lie on the coverage sweep's natural path.
    """

    count: Count
    mean_speed_mps: NonNeg
    mean_heading_rad: float
    memory: Ratio
    speed_std_mps: NonNeg
    heading_std_rad: NonNeg
    initial_data_mbit: Pos
    layout: Literal["uniform", "clusters"] = "uniform"
    clusters: Count | None = None
    cluster_spread_m: Pos | None = None
    cluster_centres_m: list[tuple[float, float]] | None = None
    cluster_min_distance_m: NonNeg | None = None

    @model_validator(mode="after")
    def _layout(self) -> Users:
        keys = ("clusters", "cluster_spread_m", "cluster_centres_m", "cluster_min_distance_m")
        if self.layout == "uniform":
            for key in keys:
                if getattr(self, key) is not None:
                    raise ValueError(f"{key} is only used with layout = 'clusters'")
            return self
        if self.clusters is None:
            raise ValueError("layout = 'clusters' needs clusters (the number of hotspots)")
        if self.cluster_spread_m is None:
            raise ValueError("layout = 'clusters' needs cluster_spread_m (metres, > 0)")
        if self.clusters > self.count:
            raise ValueError(f"clusters={self.clusters} is more than the {self.count} users")
        if (self.cluster_centres_m is None) == (self.cluster_min_distance_m is None):
            raise ValueError("layout = 'clusters' needs exactly one of cluster_centres_m, cluster_min_distance_m")
        if self.cluster_centres_m is not None and len(self.cluster_centres_m) != self.clusters:
            raise ValueError(f"cluster_centres_m lists {len(self.cluster_centres_m)} centres, clusters={self.clusters}")
        return self


class Channel(_Strict):
    """Eq. 4-5. ``subchannel_scope``: "uav" gives every UAV ``subchannels`` sub-channels of
    B / subchannels (one GU each); "fleet" reads the paper's "B equally partitioned into N
    sub-channels" as N sub-channels for the whole fleet: at most ``subchannels`` GUs served
    per slot fleet-wide, each at B / subchannels."""

    bandwidth_hz: Pos
    subchannels: Count
    subchannel_scope: Literal["uav", "fleet"] = "uav"
    qos_threshold: Pos
    tx_power_w: Pos
    path_loss_exponent: Pos
    rician_k: NonNeg
    ref_gain: Pos
    noise_w: Pos


class Task(_Strict):
    rho_c: Ratio
    rho_r: Ratio
    termination: Literal["full", "thresholds"] = "full"
    reward: Literal["increment", "ratio"] = "increment"


class Training(_Strict):
    """Section IV and Table II of the paper; the learner reads these and nothing else."""

    episodes: Count
    gamma: Annotated[float, Field(gt=0, le=1)]
    softmax_tau: Pos
    ema_alpha: Ratio
    lr_actor_critic: Pos
    lr_step_weight: Pos
    lr_dqn: Pos
    replay_size: Count
    target_update_steps: Count
    batch_size: Count
    hidden: Count
    epsilon_start: Ratio
    epsilon_end: Ratio
    epsilon_decay_slots: Count
    delta_0: Ratio
    delta_beta: float
    delta_min: Ratio
    delta_max: Ratio
    lambda_reward: NonNeg
    lambda_deficit: NonNeg
    lambda_episode: NonNeg
    static_weight_cov: Ratio

    @model_validator(mode="after")
    def _ordered(self) -> Training:
        if self.delta_min > self.delta_max:
            raise ValueError(f"delta_min={self.delta_min} exceeds delta_max={self.delta_max}")
        if self.epsilon_end > self.epsilon_start:
            raise ValueError("epsilon_end exceeds epsilon_start")
        if self.lambda_reward + self.lambda_deficit + self.lambda_episode <= 0:
            raise ValueError("lambda_reward + lambda_deficit + lambda_episode must be positive")
        return self


class Mission(_Strict):
    mission: MissionInfo
    area: Area
    uav: Uav
    slot: Slot
    users: Users
    channel: Channel
    task: Task
    training: Training

    @model_validator(mode="after")
    def _consistent(self) -> Mission:
        rows, cols = self.area.rows, self.area.cols
        if rows * cols > MAX_CELLS:
            raise ValueError(f"area: {rows}x{cols} cells is more than the {MAX_CELLS} this planner handles")
        if self.users.count > MAX_USERS or self.uav.count > MAX_UAVS:
            raise ValueError(f"at most {MAX_UAVS} UAVs and {MAX_USERS} users")
        r, c = self.uav.initial_cell
        if not (0 <= r < rows and 0 <= c < cols):
            raise ValueError(f"uav.initial_cell {self.uav.initial_cell} is outside the {rows}x{cols} grid")
        if self.uav.count > rows * cols:
            raise ValueError(f"uav.count={self.uav.count} exceeds the {rows * cols} cells of the grid")
        reach = self.uav.speed_mps * self.slot.flight_s
        if reach + 1e-9 < self.area.cell_m:
            raise ValueError(
                f"uav.speed_mps * slot.flight_s = {reach:g} m cannot reach the next cell ({self.area.cell_m:g} m)"
            )
        for axis, fov in zip(("horizontal", "vertical"), self.uav.camera_fov_deg, strict=True):
            footprint = 2 * self.uav.altitude_m * math.tan(math.radians(fov) / 2)
            if footprint + 1e-6 < self.area.cell_m:
                raise ValueError(
                    f"uav.camera_fov_deg: {axis} footprint {footprint:.1f} m at {self.uav.altitude_m:g} m "
                    f"is smaller than a {self.area.cell_m:g} m cell"
                )
        self._check_camera()
        if self.uav.energy_budget_j < self.energy_per_slot_j:
            raise ValueError("uav.energy_budget_j does not cover a single slot")
        size = (self.area.width_m, self.area.height_m)
        for k, xy in enumerate(self.users.cluster_centres_m or ()):
            if not all(0.0 <= v <= lim for v, lim in zip(xy, size, strict=True)):
                raise ValueError(
                    f"users.cluster_centres_m[{k}] = {list(xy)} is outside the {size[0]:g} x {size[1]:g} m area"
                )
        if self.users.cluster_min_distance_m is not None:
            far = max(math.dist(self.launch_xy_m, corner) for corner in ((0, 0), (size[0], 0), (0, size[1]), size))
            if self.users.cluster_min_distance_m >= far:
                raise ValueError(
                    f"users.cluster_min_distance_m={self.users.cluster_min_distance_m:g} leaves no point of the "
                    f"area (the farthest is {far:.0f} m from the launch cell)"
                )
            # Centres are drawn by rejection; a sliver of the area would make that loop long.
            g = (np.arange(100) + 0.5) / 100
            gx, gy = np.meshgrid(g * size[0], g * size[1])
            lx, ly = self.launch_xy_m
            share = float((np.hypot(gx - lx, gy - ly) >= self.users.cluster_min_distance_m).mean())
            if share < MIN_CENTRE_SHARE:
                raise ValueError(
                    f"users.cluster_min_distance_m={self.users.cluster_min_distance_m:g} leaves {share:.1%} of the "
                    f"area for hotspots (at least {MIN_CENTRE_SHARE:.0%} needed)"
                )
        return self

    def _check_camera(self) -> None:
        """The camera rule must give the paper's coverage model: over a cell centre at the mission
        height, a photo covers exactly that cell (not its neighbours: one cell per slot)."""
        from sim_bridge.world.camera import CameraRule

        u = self.uav
        if u.max_photo_agl_m is not None and u.max_photo_agl_m < u.altitude_m:
            raise ValueError(f"uav.max_photo_agl_m={u.max_photo_agl_m:g} is below uav.altitude_m={u.altitude_m:g}: "
                             "no photo of the mission would count")  # fmt: skip
        offsets = CameraRule.from_mission(self).centred_offsets(u.altitude_m)
        if offsets != ((0, 0),):
            raise ValueError(
                f"uav.camera_fov_deg: a photo over a cell centre at {u.altitude_m:g} m covers {len(offsets)} cells "
                f"at uav.min_cell_overlap={u.min_cell_overlap:g}; the model photographs one cell per slot "
                "(narrow the field of view or raise the overlap)"
            )

    @property
    def camera(self):
        """The mission's :class:`sim_bridge.world.camera.CameraRule` (the one rule for every photo)."""
        from sim_bridge.world.camera import CameraRule

        return CameraRule.from_mission(self)

    # Derived quantities used everywhere; computed here once so no module re-derives them.
    @property
    def energy_per_slot_j(self) -> float:
        """Propulsion energy of one slot: the paper's power over the whole slot."""
        return self.uav.propulsion_power_w * self.slot.total_s

    @property
    def launch_xy_m(self) -> tuple[float, float]:
        """(x east, y north) of the launch cell's centre in metres."""
        r, c = self.uav.initial_cell
        return ((c + 0.5) * self.area.cell_m, (r + 0.5) * self.area.cell_m)

    @property
    def slots_per_budget(self) -> int:
        return int(self.uav.energy_budget_j // self.energy_per_slot_j + 1e-9)

    @property
    def source(self) -> str:
        return self.mission.name


def _format_error(path: str, err: ValidationError) -> str:
    first = err.errors()[0]
    loc = ".".join(str(p) for p in first["loc"])
    msg = first["msg"]
    if first["type"] == "extra_forbidden":
        msg = "unknown key"
    elif first["type"] == "missing":
        msg = "missing key"
    elif first["type"] == "value_error":
        msg = msg.removeprefix("Value error, ")
    where = f"{loc}: " if loc else ""
    more = f" (+{err.error_count() - 1} more)" if err.error_count() > 1 else ""
    return f"{path}: {where}{msg}{more}"


def shipped_missions_dir() -> Path:
    """Where the shipped mission files are: package data of an installed wheel
    (``sim_bridge.missions``), else the source tree's ``missions/``."""
    try:
        from importlib.resources import files

        d = Path(str(files("sim_bridge.missions")))
        if d.is_dir():
            return d
    except (ModuleNotFoundError, TypeError):
        pass
    return Path(__file__).resolve().parents[2] / "missions"


def shipped_missions() -> list[str]:
    return sorted(p.stem for p in shipped_missions_dir().glob("*.toml"))


def resolve_mission_path(text: str | Path) -> str:
    """A mission argument as a path: an existing file as given; else a shipped mission by name
    (``paper-default``) or by its source-tree path (``missions/paper-default.toml``, which then
    works outside the repository too); anything else unchanged (loading it reports the error)."""
    p = Path(text)
    if p.exists():
        return str(text)
    name = p.stem if p.suffix == ".toml" and p.parent.name in ("", "missions") else p.name
    shipped = shipped_missions_dir() / f"{name}.toml"
    return str(shipped) if shipped.is_file() and name == p.stem else str(text)


def load_mission(path: str | Path) -> Mission:
    """Read and validate a mission file; every failure is a one-line MissionError."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        hint = f"; shipped missions: {', '.join(shipped_missions())}" if isinstance(exc, FileNotFoundError) else ""
        raise MissionError(f"{p}: cannot read mission file ({exc.strerror or exc}){hint}") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise MissionError(f"{p}: not valid TOML ({str(exc).splitlines()[0]})") from None
    return mission_from_dict(data, source=str(p))


def mission_from_dict(data: dict, source: str = "<mission>") -> Mission:
    try:
        return Mission.model_validate(data)
    except ValidationError as exc:
        raise MissionError(_format_error(source, exc)) from None


def mission_to_dict(m: Mission) -> dict:
    """Plain, TOML/JSON-friendly dict: stored beside checkpoints and in the database."""
    return m.model_dump(mode="json")
