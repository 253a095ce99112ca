"""The central unit's configuration: one typed dataclass, Table III defaults, read once at start-up.

Precedence: the defaults below, then a TOML file (`--config FILE`, keys named as the fields),
then command-line flags. The effective configuration is written into every log's metadata
(`covert.cu.config`), and `covert replay` rebuilds the same pipeline from it.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from pathlib import Path

import tomllib

from link.geodesy import Origin
from link.signing import key_file_warning, key_from_passphrase, load_key_file

ALLOCATORS = ("fixed", "adaptive", "adaptive-online")
ON_ERROR = ("continue", "stop")
MARGIN_FLOORS = ("evidence", "calibrated")  # covert.online.OnlineMargin's floor


@dataclass(frozen=True)
class CUConfig:
    """Everything the CU pipeline needs. Units in the names; defaults from the paper's Table III.

    rate_hz: ticks per second of the source clock. horizon_steps: forecast steps of 1/rate_hz s
    (100 = 10 s). time_scale: how much faster than real time the source runs (an accelerated
    simulation); the CU's clock runs that much faster, so the tracker and predictor see sim time.
    radar_*: the radar stand-in between the receiver and the tracker (sigma 0 and p_detect 1 pass
    reports through unchanged, for SITL or real vehicles). origin: "LAT,LON,ALT" (the south-west
    corner of the area of operation, ENU 0,0,0), or "auto" (default): taken from the vehicles
    (HOME_POSITION, GPS_GLOBAL_ORIGIN, else the first valid fix, placed at the area's centre; see
    link.codec.Decoder). nodes_*: uniform ground nodes over [0, area_m]^2 unless nodes_file is given
    (CSV id,e_m,n_m[,u_m] in ENU metres; CSV [id,]lat,lon[,alt] or GeoJSON points, placed once the
    origin is known: covert.cu.geonodes). checkpoints: extra checkpoint files of
    `predictor` (each for its own L), used before the shipped ones. margin_file: the adaptive allocators' margin
    (covert.cu.margins): a calibrated covert.adaptive.Margin JSON file, "shipped" (default: calibrated
    for the shipped GKAE on the simulated swarm) or "linear"/None (the uncalibrated linear margin).
    allocator (default adaptive-online): "fixed" is the paper's Algorithm 2 (one λ, no margin). fallback_predictor serves any number of UAVs for
    which `predictor` has no checkpoint. adaptive-online: the adaptive allocator whose margin learns
    online (covert.online), warm-started from margin_file; margin_floor: how far its shape may fall below a
    calibrated margin's ("evidence", default: as far as the stream's own scored plans allow; "calibrated":
    never, the fifth session's learner). swarm_kinematics: use a margin file's kinematic bound
    (covert.adaptive: vehicles at exactly V_max turning at most θ_max, the simulated swarm only); off, the
    bound is dropped with a warning (fail safe: a hovering or slower vehicle breaks it). failsafe (default on): covert.failsafe
    wraps the allocator (UAVs no longer heard are balls growing at >= vmax_m_s, dropped after
    forget_s, loudly; the safe minimum 0 W at start-up, until expect_uavs UAVs are known, and blind).
    on_sink_error: a sink (the MCAP log) fails mid-run (disk full, I/O error): "stop" (default:
    finish cleanly, exit status 2) or "continue" (warn loudly, drop that sink, count it in
    /cu/stats and the summary). publish_on_error: sending power limits fails (destination
    unreachable): "continue" (default: warn loudly, count) or "stop" (finish the log, exit 2).
    key: a signing key FILE (32 raw bytes or 64 hex digits; a missing file is an error, never a
    passphrase); passphrase: a signing passphrase (key = sha256, as MAVProxy); neither is written
    into a log. vehicle_key / vehicle_passphrase: the same for signed telemetry: the CU accepts
    only frames MAVLink2-signed with that key (link.codec.Decoder.require_signed); a log records
    "<given>", so replaying it needs the key again (`vehicle_signing_key` says so).
    Every field is checked for its type and range at construction (one-line ValueError).
    """

    rate_hz: float = 10.0
    horizon_steps: int = 100
    time_scale: float = 1.0
    origin: str = "auto"
    dims: int = 3
    area_m: float = 500.0
    radar_sigma_m: float = 5.0
    radar_p_detect: float = 1.0
    radar_seed: int = 0
    predictor: str = "guard"
    checkpoints: tuple = ()
    fallback_predictor: str = "ct"
    torch_threads: int = 1
    allocator: str = "adaptive-online"
    lambda_: float = 0.5
    margin_file: str | None = "shipped"
    swarm_kinematics: bool = False
    margin_floor: str = "evidence"
    failsafe: bool = True
    vmax_m_s: float = 30.0
    forget_s: float = 300.0
    expect_uavs: int | None = None
    p_max_w: float = 20.0
    p_det_w: float = 1e-6
    eta: float = 1.0
    nodes_n: int = 25
    nodes_seed: int = 0
    nodes_file: str | None = None
    publish: str | None = None
    key: str | None = None
    passphrase: str | None = None
    vehicle_key: str | None = None
    vehicle_passphrase: str | None = None
    on_sink_error: str = "stop"
    publish_on_error: str = "continue"

    def __post_init__(self) -> None:
        self._check_types()
        object.__setattr__(self, "checkpoints", tuple(str(c) for c in self.checkpoints))
        finite = [f.name for f in fields(self) if f.type == "float" and not math.isfinite(getattr(self, f.name))]
        if finite:
            raise ValueError(f"{finite[0]} must be a finite number, got {getattr(self, finite[0])}")
        checks = [
            (self.rate_hz > 0, f"rate_hz must be > 0 ticks per second, got {self.rate_hz}"),
            (int(self.horizon_steps) >= 1, f"horizon_steps must be >= 1, got {self.horizon_steps}"),
            (self.time_scale > 0, f"time_scale (speedup) must be > 0, got {self.time_scale}"),
            (self.dims in (2, 3), f"dims must be 2 or 3, got {self.dims}"),
            (self.radar_sigma_m >= 0, f"radar sigma must be >= 0 m, got {self.radar_sigma_m}"),
            (0 < self.radar_p_detect <= 1, f"radar p_detect must be in (0, 1], got {self.radar_p_detect}"),
            (self.allocator in ALLOCATORS, f"allocator {self.allocator!r}: expected one of {ALLOCATORS}"),
            (0 < self.lambda_ <= 1, f"lambda must be in (0, 1], got {self.lambda_}"),
            (self.nodes_n >= 1 or self.nodes_file, f"nodes must be >= 1, got {self.nodes_n}"),
            (self.on_sink_error in ON_ERROR, f"on_sink_error {self.on_sink_error!r}: expected one of {ON_ERROR}"),
            (self.publish_on_error in ON_ERROR,
             f"publish_on_error {self.publish_on_error!r}: expected one of {ON_ERROR}"),
        ]
        checks += [
            (self.area_m > 0, f"area_m must be > 0 m, got {self.area_m}"),
            (self.nodes_seed >= 0, f"nodes seed must be >= 0, got {self.nodes_seed}"),
            (self.radar_seed >= 0, f"radar seed must be >= 0, got {self.radar_seed}"),
            (self.torch_threads >= 1, f"torch_threads must be >= 1, got {self.torch_threads}"),
            (self.p_max_w > 0 and self.p_det_w > 0 and self.eta > 0,
             f"p_max_w, p_det_w and eta must be > 0, got {self.p_max_w}, {self.p_det_w}, {self.eta}"),
            (not (self.key and self.passphrase), "give a signing key file or a passphrase, not both"),
            (not (self.vehicle_key and self.vehicle_passphrase),
             "give a vehicle key file or a vehicle passphrase, not both"),
            (self.vmax_m_s > 0 and self.forget_s > 0, f"vmax and forget_s must be > 0, got {self.vmax_m_s}, "
                                                      f"{self.forget_s}"),
            (self.expect_uavs is None or self.expect_uavs >= 1, f"expect_uavs must be >= 1, got {self.expect_uavs}"),
            (self.margin_floor in MARGIN_FLOORS,
             f"margin_floor {self.margin_floor!r}: expected one of {', '.join(MARGIN_FLOORS)}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)
        parse_origin(self.origin)  # raises a clear ValueError for a bad origin

    def _check_types(self) -> None:
        """Each field has its declared type (a TOML file can say rate_hz = "fast"): one-line ValueError."""
        for f in fields(self):
            v = getattr(self, f.name)
            t = str(f.type)
            if t == "float":
                ok, want = isinstance(v, (int, float)) and not isinstance(v, bool), "a number"
            elif t == "int":
                ok, want = isinstance(v, int) and not isinstance(v, bool), "an integer"
            elif t == "str":
                ok, want = isinstance(v, str), "a string"
            elif t == "str | None":
                ok, want = v is None or isinstance(v, str), "a string"
            elif t == "bool":
                ok, want = isinstance(v, bool), "true or false"
            elif t == "int | None":
                ok, want = v is None or (isinstance(v, int) and not isinstance(v, bool)), "an integer"
            elif t == "tuple":
                ok, want = isinstance(v, (list, tuple)) and all(isinstance(c, str) for c in v), "a list of paths"
            else:  # a field of a type this check does not know yet: say so, not pass it unchecked
                raise TypeError(f"CUConfig._check_types: no check for {f.name}: {t}")
            if not ok:
                raise ValueError(f"{f.name} must be {want}, got {v!r}")

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def origin_obj(self) -> Origin | None:
        """The configured origin, or None for "auto" (found from the vehicles)."""
        return parse_origin(self.origin)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for k in ("key", "passphrase", "vehicle_key", "vehicle_passphrase"):
            if d.get(k):
                d[k] = GIVEN  # never write a signing key or passphrase into a log
        return d

    @classmethod
    def from_dict(cls, d: dict) -> CUConfig:
        """From a log's metadata or a TOML table; unknown keys are refused by name."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown configuration key(s) {unknown}; expected some of {sorted(names)}")
        d = dict(d)
        if "checkpoints" in d:
            d["checkpoints"] = tuple(str(c) for c in (d["checkpoints"] or ()))
        for k in ("key", "passphrase"):  # a replay publishes only with a key of its own
            if d.get(k) == GIVEN:
                d[k] = None
        # vehicle_key / vehicle_passphrase keep GIVEN: a replay without the key must not accept
        # what the live run verified (vehicle_signing_key refuses, in one line)
        return cls(**d)

    def with_(self, **kw) -> CUConfig:
        return dataclasses.replace(self, **kw)

    def signing_key(self, warn=None) -> bytes | None:
        """The 32-byte signing key: from the key file (FileNotFoundError / ValueError, one line, if it
        is missing or malformed; `warn(line)` if others can read it) or the passphrase; None if neither."""
        return _key(self.key, self.passphrase, warn)

    def vehicle_signing_key(self, warn=None) -> bytes | None:
        """The 32-byte key telemetry must be signed with (--vehicle-key FILE or
        --vehicle-passphrase), None when telemetry is not verified. A configuration read from a
        log that was recorded with one ("<given>") is a one-line ValueError: give it again."""
        if GIVEN in (self.vehicle_key, self.vehicle_passphrase):
            raise ValueError("the log was recorded with signed telemetry (--vehicle-key): give the same "
                             "--vehicle-key FILE or --vehicle-passphrase to replay it as it ran")
        return _key(self.vehicle_key, self.vehicle_passphrase, warn)


def _key(key_file: str | None, passphrase: str | None, warn) -> bytes | None:
    """A signing key from a key file (warning through `warn` if others can read it) or else a
    passphrase; None if neither is given."""
    if key_file:
        key = load_key_file(key_file)
        w = key_file_warning(key_file)
        if w and warn is not None:
            warn(f"covert: WARNING: {w}")
        return key
    if passphrase:
        return key_from_passphrase(passphrase)
    return None


GIVEN = "<given>"  # what a log records for a key or passphrase


def parse_origin(text) -> Origin | None:
    """ "auto" -> None; "LAT,LON,ALT" -> Origin; anything else a one-line ValueError."""
    if not isinstance(text, str):
        raise ValueError(f"origin must be 'auto' or \"LAT,LON,ALT\", got {text!r}")
    if text.strip().lower() == "auto":
        return None
    try:
        return Origin.parse(text)
    except ValueError as e:
        if not str(e).startswith("bad origin"):
            raise
        raise ValueError(f"{e}, or auto (from the vehicle); on the command line write --origin=LAT,LON,ALT "
                         f"(with '=') when LAT is negative") from None


def load_toml(path) -> dict:
    """The `[cu]` table of a TOML file (or its top level when it has none)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no configuration file at {str(p)!r}")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ValueError(f"{p}: not valid TOML ({e})") from None
    table = data.get("cu", data)
    if "lambda" in table:
        table["lambda_"] = table.pop("lambda")
    return table
