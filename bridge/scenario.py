"""Scenario files: TOML data validated into one typed object.

A scenario says which plant to run (the built-in FMU or a third-party one, a preset, parameter
overrides, how the FMU's variables map onto the drive's signals), how the emulated drives behave,
which transport and timing mode to use, which controller to run and what it tracks. Every table
rejects unknown keys, so a typo is an error, not a silently ignored setting.

Errors name the file, the field and what was expected, on one line::

    scenarios/bad.toml: drive.torque_limit_nm: Input should be greater than 0 (found -5)
"""

from __future__ import annotations

import contextlib
import difflib
import tomllib
import types
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    create_model,
    field_validator,
    model_validator,
)

from bridge.expectations import CHECK_BY_KEY
from bridge.plant_contract import ALWAYS, ROLES, Role
from bridge.protocol.layout import NODE_IDS
from bridge.protocol.profiles import DriveProfile, ProfileError, ProfileOptions, get_profile, profile_names
from controller import ControllerParams

#: The scenarios and plant presets shipped with the package (the repository's scenarios/ links here),
#: so an installed wheel has them too.
SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
PRESET_DIR = SCENARIO_DIR / "presets"

PositiveFloat = Annotated[float, Field(gt=0)]


class ScenarioError(ValueError):
    """A scenario file that cannot be read or does not validate."""


class _Strict(BaseModel):
    # strict: "0.001" or true is not a number, 1.0 is not a node id (ints are still accepted as floats)
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


def _check_pattern(role: Role) -> Callable[[str | None], str | None]:
    def check(value: str | None) -> str | None:
        if value is not None and role.per_joint and "{i}" not in value:
            raise ValueError(f"expected a name pattern containing '{{i}}' (the joint index), found {value!r}")
        return value

    return check


#: The FMU variable behind each role of the plant contract (bridge.plant_contract.ROLES, written
#: once there); ``{i}`` is the 1-based joint index. The defaults are the built-in plant's names.
VariableMap = create_model(
    "VariableMap",
    __base__=_Strict,
    __doc__="FMU variable names per role of the plant contract (docs/plant-contract.md).",
    **{
        role.name: (
            Annotated[str | None, AfterValidator(_check_pattern(role))]
            if role.needed_by != ALWAYS
            else Annotated[str, AfterValidator(_check_pattern(role))],
            role.builtin,
        )
        for role in ROLES
    },
)


class PlantSpec(_Strict):
    fmu: str = Field("builtin", description="'builtin' or a path to an FMI 2.0 co-simulation FMU")
    preset: str | None = Field(None, description="name of a file in scenarios/presets/ (without .toml)")
    parameters: dict[str, float | int | bool] = Field(default_factory=dict)
    variables: VariableMap = Field(default_factory=VariableMap)
    initial_on_reference: bool = Field(
        True, description="start the arm on the reference q_d(0), q̇_d(0), springs at equilibrium"
    )


class _DriveSpec(_Strict):
    node_ids: list[int] = Field(default_factory=lambda: [1, 2])
    torque_limit_nm: PositiveFloat = 50.0
    watchdog_ms: PositiveFloat = 20.0
    status_divider: Annotated[int, Field(ge=1, le=1000)] = 20
    feedback_layout: Literal["compact", "split", "fd"] = Field(
        "compact",
        description="compact: one 8-byte classic frame per joint (54 % of 1 Mbit/s for 2 joints at 1 kHz); "
        "split: link + motor frames at finer resolution, less torque noise, 77 %; "
        "fd: one 16-byte CAN FD frame at split resolution (docs/protocol.md)",
    )
    command_max_age_cycles: Annotated[int, Field(ge=0, le=7)] = Field(
        7,
        description="realtime: a command answering a cycle older than this many cycles is stale and never "
        "applied (alive counter mod 15, so at most 7 is unambiguous)",
    )
    reset_faults: bool = Field(
        False,
        description="the controller acknowledges a drive's latched fault (one command with enable = 0, "
        "then enable = 1 again) when the drive's status reports it",
    )
    gear_ratio: list[PositiveFloat] | None = Field(
        None, description="r per joint for the wire's link-referred motor values; default: the plant's r[i]"
    )
    profile: str = Field(
        "fjr",
        description="the drive protocol both ends speak, one of the installed profiles (`fjr profiles`): "
        "fjr (bridge/protocol/fjr_drive.dbc), odrive (ODrive CANSimple: a motor axis and a link encoder "
        "node per joint), cia402 (CANopen CiA 402 cyclic synchronous torque), mit (MIT mode: CubeMars "
        "AK, T-Motor, Mini Cheetah) or one a plug-in package registers; its options are the table "
        "[drive.<profile>] (docs/profiles.md)",
    )

    @property
    def fd(self) -> bool:
        return self.feedback_layout == "fd"

    @field_validator("profile")
    @classmethod
    def _installed(cls, name: str) -> str:
        get_profile(name)  # raises with the installed profiles' names
        return name

    @model_validator(mode="before")
    @classmethod
    def _older_spellings(cls, data: Any) -> Any:
        """A profile's options given in [drive] itself (their place before [drive.<profile>])."""
        if not isinstance(data, dict):
            return data
        chosen = data.get("profile", "fjr")
        for profile in _OPTION_PROFILES:
            for key, option in profile.drive_keys.items():
                if key not in data:
                    continue
                if chosen != profile.name:
                    what = profile.options.model_fields[option].description if profile.options else None
                    raise ValueError(
                        f"{key}: {what or 'an option'}; for profile {profile.name!r} only, found profile "
                        f"{chosen!r}"
                    )
                data = dict(data)
                table = dict(data.get(profile.name) or {})
                if option in table:
                    raise ValueError(f"{key}: given twice, in [drive] and in [drive.{profile.name}]")
                table[option] = data.pop(key)
                data[profile.name] = table
        return data

    @model_validator(mode="after")
    def _profile_options(self) -> DriveSpec:
        for other in _OPTION_PROFILES:
            if other.name != self.profile and getattr(self, other.name, None) is not None:
                raise ValueError(
                    f"{other.name}: the options of profile {other.name!r}; found drive.profile "
                    f"{self.profile!r}"
                )
        profile = get_profile(self.profile)
        profile.check(self, profile.options_of(self))
        return self

    @field_validator("node_ids")
    @classmethod
    def _unique(cls, ids: list[int]) -> list[int]:
        if not ids:
            raise ValueError("expected at least one node id")
        if len(set(ids)) != len(ids):
            raise ValueError(f"expected distinct node ids, found {ids}")
        outside = [node for node in ids if node not in NODE_IDS]
        if outside:
            raise ValueError(
                f"expected node ids {NODE_IDS[0]}..{NODE_IDS[-1]} (the nodes of the drive protocol's DBC), "
                f"found {outside}"
            )
        return ids


def _loadable_profiles() -> list[DriveProfile]:
    # A plug-in that does not load breaks only the scenarios that choose it (get_profile says why).
    loaded = []
    for name in profile_names():
        with contextlib.suppress(ProfileError):
            loaded.append(get_profile(name))
    return loaded


#: The installed profiles that take options, each a table [drive.<name>] of DriveSpec.
_OPTION_PROFILES: list[DriveProfile] = [p for p in _loadable_profiles() if p.options is not None]

DriveSpec = create_model(
    "DriveSpec",
    __base__=_DriveSpec,
    __module__=__name__,
    __doc__="[drive]: the drives' nodes, limits and protocol; [drive.<profile>] that profile's options.",
    **{
        p.name: (
            p.options | None,
            Field(None, description=f"the options of profile {p.name!r} (used with drive.profile = "
                  f"{p.name!r}; {p.docs})"),
        )
        for p in _OPTION_PROFILES
    },
)  # fmt: skip


#: What a subject of the access control may do (docs/security.md): ``controller`` put commands and
#: configuration, receive feedback and status; ``drive`` the reverse; ``viewer`` receive feedback
#: and status only; ``none`` nothing.
PERMISSIONS = ("controller", "drive", "viewer", "none")


class ZenohTlsSpec(_Strict):
    """``[transport.zenoh.tls]``: mutual TLS on every Zenoh link (docs/security.md)."""

    dir: str | None = Field(
        None,
        description="a folder as `fjr certs init` writes it: each host takes ca.pem and its role's "
        "<role>.pem + <role>.key",
    )
    ca: str | None = Field(
        None, description="the CA certificate (PEM) that signs every peer's; overrides dir"
    )
    cert: str | None = Field(None, description="this host's certificate (PEM); overrides dir's <role>.pem")
    key: str | None = Field(None, description="this host's private key (PEM); overrides dir's <role>.key")

    @field_validator("dir", "ca", "cert", "key")
    @classmethod
    def _absolute(cls, value: str | None) -> str | None:
        # Absolute from the start: every host of a run reads the run's scenario.json.
        return None if value is None else str(Path(value).expanduser().absolute())

    @model_validator(mode="after")
    def _complete(self) -> ZenohTlsSpec:
        if self.dir is None and None in (self.ca, self.cert, self.key):
            missing = [name for name in ("ca", "cert", "key") if getattr(self, name) is None]
            raise ValueError(f"needs dir, or ca, cert and key (missing: {', '.join(missing)})")
        return self


class ZenohAccessSpec(_Strict):
    """``[transport.zenoh.access]``: Zenoh's access control, compiled from this policy (default
    deny; on with TLS unless ``enabled = false``). Subjects are certificate common names."""

    enabled: bool | None = Field(None, description="default: on when [transport.zenoh.tls] is set")
    subjects: dict[str, Literal["controller", "drive", "viewer", "none"]] = Field(
        default_factory=lambda: {
            "controller": "controller",
            "drive": "drive",
            "gateway": "drive",
            "viewer": "viewer",
        },
        description="certificate common name -> what it may do: controller (put commands and "
        "configuration, receive feedback and status), drive (the reverse), viewer (receive feedback "
        "and status), none; a name not listed may do nothing. The gateway speaks for the drives on "
        "Zenoh (`fjr gateway --drives-on zenoh`: for the master, then gateway = 'controller')",
    )

    @field_validator("subjects")
    @classmethod
    def _names(cls, value: dict[str, str]) -> dict[str, str]:
        for name in value:
            if not name or not all(c.isalnum() or c in "-_." for c in name):
                raise ValueError(
                    f"subject {name!r}: a certificate common name of letters, digits, '-', '_', '.'"
                )
        return value


class ZenohSpec(_Strict):
    mode: Literal["peer", "client"] = "peer"
    robot: str = "fjr"
    listen: list[str] | None = Field(
        None, description="endpoints the drive side listens on; default: free port"
    )
    connect: list[str] | None = Field(None, description="endpoints to connect to (client mode: the router)")
    tls: ZenohTlsSpec | None = Field(
        None, description="mutual TLS on every link; endpoints then tls/HOST:PORT (docs/security.md)"
    )
    access: ZenohAccessSpec = Field(default_factory=ZenohAccessSpec)

    @model_validator(mode="after")
    def _endpoints_match_tls(self) -> ZenohSpec:
        wanted = "tls/" if self.tls is not None else None
        for field in ("listen", "connect"):
            for endpoint in getattr(self, field) or []:
                if wanted and not endpoint.startswith(wanted):
                    raise ValueError(
                        f"{field}: {endpoint!r} with [transport.zenoh.tls]: every link is TLS, "
                        f"write it tls/{endpoint.split('/', 1)[-1]}"
                    )
                if not wanted and endpoint.startswith("tls/"):
                    raise ValueError(
                        f"{field}: {endpoint!r} is a TLS endpoint: set [transport.zenoh.tls] "
                        "(ca, cert, key, or dir from `fjr certs init`)"
                    )
        if self.access.enabled and self.tls is None:
            raise ValueError(
                "access.enabled = true needs [transport.zenoh.tls]: the subjects are certificate names"
            )
        return self

    @property
    def access_control(self) -> bool:
        """Whether Zenoh's access control is on (with TLS, unless the policy turns it off)."""
        return self.tls is not None and self.access.enabled is not False

    @property
    def scheme(self) -> str:
        """``tls`` with [transport.zenoh.tls], else ``tcp``: the default endpoints'."""
        return "tls" if self.tls is not None else "tcp"


class TransportSpec(_Strict):
    kind: str = Field(
        "zenoh", description="'zenoh', a python-can interface name, or 'inprocess' (one process, no bus)"
    )
    channel: str | None = None
    bitrate: Annotated[int, Field(gt=0)] = 1_000_000
    data_bitrate: Annotated[int, Field(gt=0)] | None = None
    options: dict[str, Any] = Field(default_factory=dict)
    zenoh: ZenohSpec = Field(default_factory=ZenohSpec)


class TimingSpec(_Strict):
    mode: Literal["lockstep", "realtime"] = "lockstep"
    step_s: PositiveFloat = 0.001
    # No upper bound (endurance runs last days: every series a host keeps is bounded in memory);
    # what bounds a run is the disk, checked before it starts (bridge.results.folder).
    duration_s: Annotated[float, Field(gt=0, allow_inf_nan=False)] = 20.0
    lockstep_timeout_ms: PositiveFloat = Field(
        200.0, description="wall time the drive waits for command k before counting it lost"
    )
    startup_timeout_s: PositiveFloat = Field(30.0, description="wall time to wait for the controller")
    abort_after_lost_ms: PositiveFloat = Field(
        100.0, description="simulated time without any valid command after which the drive ends the run"
    )
    wait: Literal["auto", "block", "spin", "hybrid", "callback"] = Field(
        "auto",
        description="how a host waits for frames and release times: block in the kernel, spin, "
        "hybrid (block until spin_margin_us before the expected event, then spin), or callback "
        "(Zenoh only: the cycle's work done in the thread its frames arrive on; the realtime drive "
        "blocks); auto: callback over Zenoh, hybrid in realtime over python-can, block otherwise "
        "(docs/performance.md)",
    )
    spin_margin_us: Annotated[float, Field(gt=0, le=5000)] | None = Field(
        None,
        description="hybrid: how long before the expected event to start spinning; default: "
        "measured at start (a 1 ms sleep's wake-up lateness, p99, plus 50 us)",
    )
    sched_fifo_priority: Annotated[int, Field(ge=0, le=99)] = Field(
        50,
        description="realtime: SCHED_FIFO priority of each host's loop thread when the OS permits "
        "it (never required; 0: off)",
    )
    sched_fifo_lockstep: bool = Field(
        True,
        description="lockstep too: each host (in a process of its own, waiting with block) gets "
        "SCHED_FIFO and io_threads_fifo as in realtime, when the OS permits it; measured, lockstep over "
        "Zenoh ~25 % faster (docs/performance.md)",
    )
    io_threads_fifo: bool = Field(
        True,
        description="realtime, with SCHED_FIFO: each host's other threads (the transport's: zenoh's "
        "network and callback threads) at SCHED_FIFO one below the loop, so no other process delays a "
        "frame on its way to the loop",
    )
    cpu_affinity: bool = Field(
        True, description="realtime: drive on the first CPU, controller on the last (when there are 2+)"
    )
    lock_memory: bool = Field(
        False,
        description="realtime: mlockall(MCL_CURRENT|MCL_FUTURE) when the OS permits it; off by "
        "default: measured here, it stalls the hosts for milliseconds and trips the watchdogs",
    )

    @property
    def n_steps(self) -> int:
        """Control cycles of the run: duration / step, rounded."""
        return round(self.duration_s / self.step_s)

    @model_validator(mode="after")
    def _step_fits(self) -> TimingSpec:
        if self.step_s > self.duration_s:
            raise ValueError(f"expected step_s <= duration_s, found {self.step_s} > {self.duration_s}")
        return self


class SignalSpec(_Strict):
    """A named disturbance signal (controller.signals) at acceleration level, turned into torques.

    ``link_inertia`` / ``motor_inertia`` (per joint) convert d₁, d₂ into the FMU's disturbance torque
    inputs (τ = inertia · d). Default: the built-in plant's I + m·lc² (its D for decoupled joints; the
    diagonal of D(q0) when coupled) and J.
    """

    signal: str = "zero"
    scale: float = 1.0
    link_inertia: list[PositiveFloat] | None = None
    motor_inertia: list[PositiveFloat] | None = None


#: ``config``: the TorqueLimitConfig / Ack frames of the run's cycles (a rebooted drive's
#: re-configuration); start-up's handshake comes before the faults' timeline begins.
FaultStream = Literal["command", "feedback", "status", "sync", "config"]
Percent = Annotated[float, Field(ge=0, le=100)]


class FaultRule(_Strict):
    """One injected fault (netem's words, percentages): frames of ``stream`` (of ``node`` if given)."""

    stream: FaultStream
    node: int | None = None
    direction: Literal["to_drive", "to_controller"] | None = Field(
        None,
        description="only the frames going this way (default both: each stream but config goes one way)",
    )
    loss: Percent = 0.0
    gemodel: list[Percent] | None = Field(
        None, description="Gilbert-Elliott burst loss [p, r, 1-h, 1-k] in percent, netem's order"
    )
    corrupt: Percent = 0.0
    duplicate: Percent = 0.0
    delay_ms: Annotated[float, Field(ge=0, le=1000)] = Field(
        0.0, description="delay of every matching frame (simulated time in lockstep)"
    )
    jitter_ms: Annotated[float, Field(ge=0, le=1000)] = Field(
        0.0, description="random variation of the delay (uniform in ±jitter, or the normal's sigma)"
    )
    distribution: Literal["uniform", "normal"] = Field(
        "uniform", description="of the jitter, as netem's (uniform without a table); never below 0"
    )
    reorder: Percent = Field(
        0.0, description="percent of the frames sent at once, without the delay (netem's reorder)"
    )

    @model_validator(mode="after")
    def _reorder_needs_a_delay(self) -> FaultRule:
        if self.reorder and not self.delay_ms:
            raise ValueError(
                "reorder: expected delay_ms > 0 with it (as netem's: frames are reordered by sending "
                "some at once while the others are delayed)"
            )
        return self

    @field_validator("gemodel")
    @classmethod
    def _four(cls, value: list[float] | None) -> list[float] | None:
        if value is not None and len(value) != 4:
            raise ValueError(f"expected [p, r, 1-h, 1-k] (4 percentages), found {len(value)} values")
        return value


class FaultEvent(_Strict):
    """A fault on the timeline: ``kind`` from ``at_s`` for ``duration_ms`` (simulated time)."""

    kind: Literal["link_down", "controller_stall", "drive_reboot"]
    at_s: Annotated[float, Field(ge=0)]
    duration_ms: PositiveFloat
    node: int | None = Field(
        None, description="drive_reboot: the drive that loses its power (default: every drive)"
    )

    @model_validator(mode="after")
    def _node_for_reboots_only(self) -> FaultEvent:
        if self.node is not None and self.kind != "drive_reboot":
            raise ValueError(f"node: only a drive_reboot names a drive, found kind {self.kind!r}")
        return self


class FaultsSpec(_Strict):
    """``[faults]``: seeded fault injection (docs/faults.md); each rule draws from streams of its own."""

    seed: int = 0
    rule: list[FaultRule] = Field(default_factory=list)
    event: list[FaultEvent] = Field(default_factory=list)

    @property
    def active(self) -> bool:
        return bool(self.rule or self.event)


def _known_expectations(values: dict[str, float]) -> dict[str, float]:
    unknown = sorted(set(values) - set(CHECK_BY_KEY))
    if unknown:
        raise ValueError(f"unknown expectation {unknown[0]!r}; expected one of {sorted(CHECK_BY_KEY)}")
    return values


#: ``[expect]``: bounds on the run's summary figures (bridge.expectations.CHECKS), checked at its end.
ExpectSpec = Annotated[dict[str, float], AfterValidator(_known_expectations)]


class OutputSpec(_Strict):
    plots: bool = Field(True, description="write tracking.png and torque.png into the run folder")
    bus_log: bool = Field(True, description="write the drive side's bus log as bus.log (candump) and bus.blf")
    mcap: bool = Field(
        True,
        description="write run.mcap (every frame raw and decoded, the per-cycle state, events; Foxglove "
        "opens it; docs/results.md); campaigns turn it off unless they set it",
    )


class Scenario(_Strict):
    name: str
    description: str = ""
    plant: PlantSpec = Field(default_factory=PlantSpec)
    drive: DriveSpec = Field(default_factory=DriveSpec)
    transport: TransportSpec = Field(default_factory=TransportSpec)
    timing: TimingSpec = Field(default_factory=TimingSpec)
    controller: ControllerParams = Field(default_factory=ControllerParams)
    disturbance: SignalSpec = Field(default_factory=SignalSpec)
    outputs: OutputSpec = Field(default_factory=OutputSpec)
    faults: FaultsSpec = Field(default_factory=FaultsSpec)
    expect: ExpectSpec = Field(
        default_factory=dict,
        description="bounds the run must meet (docs/expectations.md); any failing: exit 9",
    )
    source: str | None = Field(None, exclude=True, description="file the scenario was read from")

    @property
    def n_joint(self) -> int:
        """The joint count, from one place: one drive node per joint (``drive.node_ids``)."""
        return len(self.drive.node_ids)

    @model_validator(mode="before")
    @classmethod
    def _joint_count_from_the_drives(cls, data: Any) -> Any:
        # controller.n_joint follows drive.node_ids unless the file states it (then they must agree).
        if isinstance(data, dict):
            drive = data.get("drive") if isinstance(data.get("drive"), dict) else {}
            node_ids = drive.get("node_ids", [1, 2])
            controller = data.get("controller", {})
            if isinstance(controller, dict) and "n_joint" not in controller and isinstance(node_ids, list):
                data = {**data, "controller": {**controller, "n_joint": len(node_ids)}}
        return data

    @model_validator(mode="after")
    def _inprocess_is_lockstep(self) -> Scenario:
        if self.transport.kind == "inprocess" and self.timing.mode != "lockstep":
            raise ValueError(
                "expected timing.mode = 'lockstep' with transport 'inprocess' (one process has no "
                f"second side to pace against the clock), found {self.timing.mode!r}"
            )
        return self

    @model_validator(mode="after")
    def _bus_can_carry_it(self) -> Scenario:
        """On a CAN interface, frames that need more than the whole bus are refused here; on Zenoh
        or in process the run's summary warns (what a gateway's bus would have to carry)."""
        if self.transport.kind in ("zenoh", "inprocess"):
            return self
        load = get_profile(self.drive.profile).bus_load(self)
        problem = load.overload(f"transport.bitrate: the {self.drive.profile} profile's frames")
        if problem:
            raise ValueError(problem)
        return self

    @model_validator(mode="after")
    def _faults_where_injected(self) -> Scenario:
        for index, rule in enumerate(self.faults.rule):
            if rule.node is not None and rule.node not in self.drive.node_ids:
                raise ValueError(f"faults.rule[{index}].node: {rule.node} is not one of drive.node_ids")
        for index, event in enumerate(self.faults.event):
            if event.node is not None and event.node not in self.drive.node_ids:
                raise ValueError(f"faults.event[{index}].node: {event.node} is not one of drive.node_ids")
        return self

    @model_validator(mode="after")
    def _profile_features(self) -> Scenario:
        """The faults a profile without counters, CRCs or a drive-side Sync can have detected: on
        the commands (the drive knows per cycle which one it got), and a controller stall."""
        profile = self.drive.profile
        if get_profile(profile).fault_detection == "counters" or not (self.faults.rule or self.faults.event):
            return self
        where = f"with drive.profile {profile!r} (docs/faults.md#profiles)"
        if self.timing.mode != "lockstep":
            raise ValueError(
                f"faults: injected in lockstep only {where}: in realtime a lost command cannot be told "
                "from a late one without a counter; found timing.mode 'realtime'"
            )
        for index, rule in enumerate(self.faults.rule):
            if rule.stream != "command" or rule.direction == "to_controller":
                raise ValueError(
                    f"faults.rule[{index}].stream: {rule.stream!r} cannot be injected {where}: its "
                    "frames carry no counter, so the controller could not tell which cycle a loss "
                    "took; use stream 'command' (the drive knows per cycle which command did not come)"
                )
            if rule.corrupt:
                raise ValueError(
                    f"faults.rule[{index}].corrupt: the commands carry no CRC {where}, so a corrupted "
                    "one would be applied as a good one; use loss, gemodel or duplicate"
                )
            if rule.delay_ms or rule.jitter_ms or rule.reorder:
                raise ValueError(
                    f"faults.rule[{index}]: delay, jitter and reorder cannot be detected {where} (no "
                    "counter tells a late command from this cycle's); use loss, gemodel or duplicate"
                )
        for index, event in enumerate(self.faults.event):
            if event.kind != "controller_stall":
                raise ValueError(
                    f"faults.event[{index}].kind: {event.kind!r} is not injected {where}: "
                    + (
                        "a drive reboot is not modelled there"
                        if event.kind == "drive_reboot"
                        else "the controller could not tell the cycles it did not see (no counter or "
                        "time on the wire)"
                    )
                    + "; use controller_stall"
                )
        return self

    @model_validator(mode="after")
    def _joint_counts_agree(self) -> Scenario:
        if self.controller.n_joint != self.n_joint:
            raise ValueError(
                f"expected controller.n_joint == len(drive.node_ids), found "
                f"{self.controller.n_joint} != {self.n_joint} (the joint count comes from drive.node_ids: "
                "leave controller.n_joint out)"
            )
        return self

    def with_overrides(self, **overrides: Any) -> Scenario:
        """A copy with dotted-path overrides (``{"transport.kind": "virtual"}``), re-validated."""
        data = self.model_dump(mode="json")
        if "controller.n_joint" not in overrides:
            data["controller"].pop("n_joint", None)  # follows drive.node_ids (which may be overridden)
        for dotted, value in overrides.items():
            node = data
            *parents, leaf = dotted.split(".")
            for key in parents:
                node = _step_into(node, key, dotted)
            if isinstance(node, list):
                node[_element(node, leaf, dotted, extend=True)] = value
            else:
                node[leaf] = value
        return _validate(data, self.source or "<overrides>")


def _element(items: list, part: str, dotted: str, extend: bool) -> int:
    """The index of element ``part`` (counted from 1, as the table's per-joint columns are) of a
    list; one past the end appends an element."""
    if not part.isdigit() or int(part) < 1:
        raise ScenarioError(f"--set {dotted}: {part!r} is not an element number (1, 2, …) of a list")
    index = int(part) - 1
    if index == len(items) and extend:
        items.append({})
    if index >= len(items):
        raise ScenarioError(f"--set {dotted}: element {part} of a list of {len(items)}")
    return index


def _step_into(node: Any, key: str, dotted: str) -> Any:
    if isinstance(node, list):
        return node[_element(node, key, dotted, extend=True)]
    if node.get(key) is None:
        node[key] = {}  # an optional table the scenario leaves out ([drive.<profile>])
    return node[key]


def _found(value: Any) -> str:
    """What was found, briefly: never a whole table (a model-level check sees the whole scenario)."""
    if isinstance(value, dict):
        return ""
    text = repr(value)
    return f" (found {text if len(text) <= 60 else text[:57] + '...'})"


#: pydantic names the members of a union in the error location (``K[1].float``); users read words.
_UNION_MEMBER_WORDS = {
    "float": "a number",
    "int": "an integer",
    "bool": "true or false",
    "str": "a string",
    "none": "nothing",
}


def _union_member(part: object) -> str | None:
    if not isinstance(part, str):
        return None
    if part.startswith("list["):
        return "a list"
    if part.startswith("dict["):
        return "a table"
    return _UNION_MEMBER_WORDS.get(part)


def _format_error(source: str, error: ValidationError) -> str:
    parts: list[str] = []
    unions: dict[str, tuple[list[str], Any]] = {}  # one line per field, whatever union it has
    for item in error.errors():
        path = list(item["loc"])
        member = _union_member(path[-1]) if path else None
        if member is not None and item["type"].endswith("_type"):
            loc = ".".join(str(p) for p in path[:-1])
            words, _found_value = unions.setdefault(loc, ([], item.get("input")))
            if not words:
                parts.append(loc)  # placeholder, filled in below, keeps the order
            words.append(member)
            continue
        loc = ".".join(str(p) for p in path)
        where = f"{loc}: " if loc else ""
        message = item["msg"].removeprefix("Value error, ")
        if item["type"] == "extra_forbidden":
            parts.append(f"{where}unknown field (not part of the scenario format)")
        elif item["type"] == "missing":
            parts.append(f"{where}required field is missing")
        else:
            found = "" if "found" in message else _found(item.get("input"))
            parts.append(f"{where}{message}{found}")
    for loc, (words, found_value) in unions.items():
        if "a number" in words and "an integer" in words:
            words.remove("an integer")  # an integer is a number
        text = f"{loc}: expected {' or '.join(words)}{_found(found_value)}"
        parts[parts.index(loc)] = text
    return f"{source}: " + "; ".join(parts)


def _validate(data: dict[str, Any], source: str) -> Scenario:
    try:
        scenario = Scenario.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(_format_error(source, exc)) from None
    return scenario.model_copy(update={"source": source})


def load_preset(name: str) -> dict[str, float | int | bool]:
    """FMU parameter values of a named plant preset (``scenarios/presets/NAME.toml``)."""
    path = PRESET_DIR / f"{name}.toml"
    if not path.is_file():
        known = sorted(p.stem for p in PRESET_DIR.glob("*.toml"))
        raise ScenarioError(f"plant.preset: unknown preset {name!r}; expected one of {known}")
    with path.open("rb") as handle:
        data = tomllib.load(handle)
    params = data.get("parameters")
    if not isinstance(params, dict):
        raise ScenarioError(f"{path}: expected a [parameters] table")
    return params


def bundled_scenarios() -> list[str]:
    """Names of the scenarios shipped with the package (``fjr run NAME`` finds them)."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def scenario_path(name_or_path: str | Path) -> Path:
    """A scenario file: the path if it exists, else the bundled scenario of that name."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    bundled = SCENARIO_DIR / f"{path.stem}.toml"
    if path.parent == Path(".") and path.suffix in ("", ".toml") and bundled.is_file():
        return bundled
    raise ScenarioError(
        f"{path}: scenario file not found (bundled scenarios: {', '.join(bundled_scenarios())})"
    )


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file (or a bundled scenario by name, e.g. ``paper``)."""
    path = scenario_path(path)
    try:
        with path.open("rb") as handle:
            data = tomllib.load(handle)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    if not data:
        raise ScenarioError(
            f"{path}: empty scenario file (expected at least one table, e.g. [plant] or [timing])"
        )
    if "source" in data:
        raise ScenarioError(f"{path}: source: unknown field (not part of the scenario format)")
    data.setdefault("name", path.stem)
    scenario = _validate(data, str(path))
    if scenario.plant.preset is not None:
        load_preset(scenario.plant.preset)  # fail at load time, not mid-run
    return scenario


def unworkable_defaults(scenario: Scenario) -> str | None:
    """What to tell a user whose scenario leaves the plant and the controller design at defaults
    that do not make a working controller together, and what to set; None when they do not.

    The defaults are each part's own: the built-in FMU's arm (no preset: its stiff coupled planar
    arm, r = 1) and the paper's gains as printed (``input_gain_scaling = "none"``, which assumes a
    link-side input gain D⁻¹·r·K near 1). On that arm the printed design saturates the torque from
    the first cycle and runs away (docs/reproduction.md §3): with every other field default the
    motor of joint 2 passes the compact feedback's 10.24 rad/s at 22 ms and its drive trips. Read
    on the scenario as loaded (before command-line overrides), which knows what the file set.
    """
    plant, controller = scenario.plant, scenario.controller
    if plant.fmu != "builtin" or plant.preset not in (None, "planar-arm"):
        return None
    if controller.input_gain_scaling != "none":
        return None
    if set(plant.parameters) & set(load_preset("planar-arm")):
        return None  # the file chose its own arm: what it does with it is its own
    unset = [
        name
        for name, set_by_file in (
            ("plant.preset", "preset" in plant.model_fields_set),
            ("controller.input_gain_scaling", "input_gain_scaling" in controller.model_fields_set),
        )
        if not set_by_file
    ]
    if not unset:
        return None  # both chosen (scenarios/planar-arm.toml: expected to fail, and says so)
    left = " and ".join(unset) + (" are left at their defaults" if unset[1:] else " is left at its default")
    return (
        f"{left}, which do not make a working controller together: the built-in FMU's own stiff arm "
        "(no preset: K = 200 / 150 N·m/rad, r = 1, link-side input gain D⁻¹·r·K ≈ 240–6700 s⁻²) under "
        'the paper\'s gains as printed (input_gain_scaling "none" assumes D⁻¹·r·K ≈ 1) saturates the '
        "torque from the first cycle and runs away (docs/reproduction.md §3); set plant.preset = "
        '"paper-normalised" for the paper\'s study, or keep this arm with controller.input_gain_scaling '
        '= "nominal_model" and the nominal_* values and gains of scenarios/planar-arm-scaled.toml'
    )


def plant_parameters(scenario: Scenario) -> dict[str, float | int | bool]:
    """The preset's FMU parameters with the scenario's overrides applied on top."""
    params: dict[str, float | int | bool] = {}
    if scenario.plant.preset is not None:
        params.update(load_preset(scenario.plant.preset))
    params.update(scenario.plant.parameters)
    return params


# ---- --set KEY=VALUE: one override path for the command line and campaigns ------------------------


def parse_assignment(text: str) -> tuple[str, Any]:
    """``KEY=VALUE`` of ``--set``: a dotted key and a TOML value (a bare word is a string).

    ``drive.watchdog_ms=50`` → ("drive.watchdog_ms", 50); ``plant.parameters.K=[80,80]`` → a list;
    ``controller.approximator=fuzzy`` → "fuzzy". The key is checked against the scenario's model
    (:func:`check_key`); the value is validated with the whole scenario, as a file's would be.
    """
    key, sep, raw = text.partition("=")
    key, raw = ".".join(_key_parts(key.strip())), raw.strip()
    if not sep or not key:
        raise ScenarioError(f"--set: expected KEY=VALUE (e.g. drive.watchdog_ms=50), found {text!r}")
    check_key(key)
    try:
        value = tomllib.loads(f"value = {raw}")["value"]
    except tomllib.TOMLDecodeError:
        # Not a TOML value: a bare word is a string (controller.approximator=fuzzy); anything else
        # that does not parse (an unclosed list) is an error, not silently a string.
        if raw and all(ch.isalnum() or ch in "-_./:+@" for ch in raw):
            value = raw
        else:
            raise ScenarioError(f"--set {key}: {raw!r} is not a TOML value (quote a string)") from None
    return key, value


def _key_parts(key: str) -> list[str]:
    """A dotted key's parts, read as TOML reads one (``plant.parameters."K[1]"``); a key TOML cannot
    read (``plant.parameters.K[1]``: brackets are not bare-key characters) is split on its dots."""
    try:
        node: Any = tomllib.loads(f"{key} = 0")
    except tomllib.TOMLDecodeError:
        return key.split(".") if key else []
    parts = []
    while isinstance(node, dict) and len(node) == 1:
        ((part, node),) = node.items()
        parts.append(part)
    return parts


def _model_of(annotation: Any) -> Any:
    """The model, dict or leaf type behind a field's annotation (Optional / Annotated unwrapped)."""
    origin = typing.get_origin(annotation)
    if origin is typing.Annotated:
        return _model_of(typing.get_args(annotation)[0])
    if origin in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(annotation) if a is not type(None)]
        models = [m for m in map(_model_of, members) if m is dict or _is_model(m)]
        return models[0] if models else annotation
    if origin is dict or annotation is dict:
        return dict
    if origin is list:
        return _ListOf(_model_of(typing.get_args(annotation)[0]))
    return annotation


@dataclass(frozen=True)
class _ListOf:
    """A list field in a dotted key: the next part is an element number (``faults.rule.1.loss``)."""

    item: Any


def _is_profile_table(annotation: Any) -> bool:
    model = _model_of(annotation)
    return isinstance(model, type) and issubclass(model, ProfileOptions)


def _is_model(kind: Any) -> bool:
    return isinstance(kind, type) and issubclass(kind, BaseModel)


def check_key(key: str) -> None:
    """A dotted scenario key names a field (or an entry of a free table such as plant.parameters);
    otherwise one line naming the nearest valid keys."""
    model: Any = Scenario
    walked: list[str] = []
    for part in key.split("."):
        if isinstance(model, _ListOf):
            if not part.isdigit() or int(part) < 1:
                raise ScenarioError(
                    f"--set: unknown key {key!r}: {'.'.join(walked)} is a list; expected an element "
                    f"number (1, 2, …), found {part!r}"
                )
            model = model.item
        elif model is dict:  # a free table (plant.parameters, transport.options, expect): any name
            model = None
        elif _is_model(model):
            fields = {name: f for name, f in model.model_fields.items() if not f.exclude}
            if part not in fields:
                prefix = ".".join(walked)
                # A profile's table is offered only to a key that resembles its name (the dotted
                # comparison would otherwise rank a short table name above the field meant).
                offered = [
                    name
                    for name, f in fields.items()
                    if not _is_profile_table(f.annotation)
                    or difflib.SequenceMatcher(None, part, name).ratio() >= 0.6
                ]
                names = [f"{prefix}.{name}" if prefix else name for name in offered]
                near = difflib.get_close_matches(".".join([*walked, part]), names, n=3, cutoff=0.5)
                hint = f"; nearest: {', '.join(near)}" if near else f"; valid here: {', '.join(names)}"
                raise ScenarioError(f"--set: unknown key {key!r}{hint}")
            model = _model_of(fields[part].annotation)
        else:
            raise ScenarioError(f"--set: unknown key {key!r}: {'.'.join(walked)} is a value, not a table")
        walked.append(part)


def with_assignments(scenario: Scenario, assignments: Sequence[str]) -> Scenario:
    """``scenario`` with each ``--set KEY=VALUE`` applied in order, validated by the same model as a
    file (a bad value is the scenario's own one-line error)."""
    if not assignments:
        return scenario
    return scenario.with_overrides(**assignment_overrides(assignments))


def assignment_overrides(assignments: Sequence[str]) -> dict[str, Any]:
    """The dotted-path overrides of ``--set KEY=VALUE`` assignments, each key checked (in order)."""
    overrides: dict[str, Any] = {}
    for text in assignments:
        key, value = parse_assignment(text)
        if key.startswith("plant.parameters.") and isinstance(value, list):
            # An FMU's array is its elements by name: K=[80,80] sets "K[1]" and "K[2]" (FMI's
            # structured naming), as a scenario file writes them.
            overrides.update({f"{key}[{i}]": element for i, element in enumerate(value, start=1)})
        else:
            overrides[key] = value
    return overrides
