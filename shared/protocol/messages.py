"""Messages of the setloc bus (DESIGN §3) and their msgpack codec.

Every payload is a msgpack map made from one of these pydantic models and carries the schema version
``v``. Box lists travel as flat little-endian float64 arrays (msgpack ``bin``) and are decoded straight
into numpy arrays of shape ``(k, 2·d)``: one row per box, columns ``(lo₀, hi₀, lo₁, hi₁, …)``, so that
``boxes.reshape(k, d, 2)`` is the interval view used by the interval engine.

Validation on receipt is strict: wrong types, unknown fields, non-finite numbers, a lower bound above
its upper bound, more than :data:`MAX_SATELLITES` satellites, more than :data:`MAX_BOXES` boxes and an
unknown schema version are all rejected with one exception, :class:`MessageError`, carrying the reason.
"""

from __future__ import annotations

import base64
import json
from functools import partial
from typing import Annotated, Any, Literal, TypeVar

import msgpack
import numba
import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidationError,
    WithJsonSchema,
    model_validator,
)

SCHEMA_VERSION = 1
MAX_SATELLITES = 64
MAX_BOXES = 20_000
MAX_ROWS = 200_000
MAX_PAYLOAD_BYTES = 16 * 1024 * 1024
MAX_ROADS = 20_000  # road segments of a map
MAX_OUTLINE = 20_000  # points of one road segment's centre line or outline


class MessageError(ValueError):
    """A payload that is not a valid message of the expected kind.

    ``kind`` names the expected message type, ``reason`` says what was wrong in a few words.
    """

    def __init__(self, kind: str, reason: str) -> None:
        super().__init__(f"invalid {kind}: {reason}")
        self.kind = kind
        self.reason = reason


# --------------------------------------------------------------------------------------------------------
# numpy array fields


@numba.njit(cache=True, nogil=True)
def _defect(a: np.ndarray, boxes: bool) -> int:  # pragma: no cover (compiled)
    """0 if every entry is finite (and, for boxes, every lo ≤ hi); 1 non-finite; 2 inverted bounds.

    One compiled pass: on receipt this is the whole numeric check, kept to one call because every
    extra numpy call costs tens of µs when a message arrives after an idle gap (cold caches).
    """
    n, c = a.shape
    for i in range(n):
        for j in range(c):
            if not np.isfinite(a[i, j]):
                return 1
        if boxes:
            for j in range(0, c, 2):
                if a[i, j] > a[i, j + 1]:
                    return 2
    return 0


def _as_float_matrix(value: Any, cols: int, what: str, boxes: bool = False) -> np.ndarray:
    """Turn wire bytes, a list or an array into a finite float64 matrix of ``cols`` columns.

    Arrays decoded from wire bytes are read-only views of the payload (no copy).
    """
    if isinstance(value, bytes | bytearray | memoryview):
        if len(value) % (8 * cols):
            raise ValueError(
                f"{what}: {len(value)} bytes is not a whole number of {cols}-column float64 rows"
            )
        arr = np.frombuffer(value, dtype="<f8").reshape(-1, cols)
    elif isinstance(value, np.ndarray | list):
        try:
            arr = np.array(value, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{what}: not numeric ({exc})") from None
        if arr.ndim == 1 and arr.size == 0:
            arr = arr.reshape(0, cols)
        if arr.ndim != 2 or arr.shape[1] != cols:
            raise ValueError(f"{what}: shape {arr.shape}, expected (k, {cols})")
    else:
        raise ValueError(f"{what}: expected float64 bytes or an array, got {type(value).__name__}")
    limit = MAX_BOXES if boxes else MAX_ROWS
    if arr.shape[0] > limit:
        raise ValueError(f"{what}: {arr.shape[0]} rows, at most {limit}")
    defect = _defect(arr, boxes)
    if defect == 1:
        raise ValueError(f"{what}: non-finite number")
    if defect == 2:
        raise ValueError(f"{what}: a lower bound is above its upper bound")
    return arr


def _to_boxes(value: Any, d: int) -> np.ndarray:
    return _as_float_matrix(value, 2 * d, f"{d}-D boxes", boxes=True)


def _to_box(value: Any, d: int) -> np.ndarray:
    if isinstance(value, np.ndarray | list) and np.ndim(value) == 1:
        value = np.asarray(value, dtype=np.float64).reshape(1, -1)
    arr = _to_boxes(value, d)
    if arr.shape[0] != 1:
        raise ValueError(f"expected exactly one {d}-D box, got {arr.shape[0]}")
    return arr[0]


def _to_columns(value: Any, cols: int) -> np.ndarray:
    return _as_float_matrix(value, cols, f"{cols}-column array")


def _to_vector(value: Any) -> np.ndarray:
    if isinstance(value, np.ndarray | list) and np.ndim(value) == 1:
        value = np.asarray(value, dtype=np.float64).reshape(-1, 1)
    return _as_float_matrix(value, 1, "vector")[:, 0]


def _matrix_schema(cols: int, what: str) -> WithJsonSchema:
    """JSON Schema of an array field in its JSON form (nested lists), for recordings and tools."""
    row = {"type": "array", "items": {"type": "number"}, "minItems": cols, "maxItems": cols}
    return WithJsonSchema({"type": "array", "items": row, "description": what})


def Boxes(d: int) -> Any:
    """A list of ``d``-dimensional boxes: float64 array of shape ``(k, 2·d)``, ``0 ≤ k ≤ MAX_BOXES``."""
    return Annotated[
        np.ndarray,
        BeforeValidator(partial(_to_boxes, d=d)),
        _matrix_schema(2 * d, f"{d}-D boxes, rows (lo0, hi0, lo1, hi1, ...)"),
    ]


def Box(d: int) -> Any:
    """One ``d``-dimensional box: float64 array of shape ``(2·d,)``."""
    schema = {"type": "array", "items": {"type": "number"}, "minItems": 2 * d, "maxItems": 2 * d}
    return Annotated[np.ndarray, BeforeValidator(partial(_to_box, d=d)), WithJsonSchema(schema)]


def Columns(cols: int) -> Any:
    """A finite float64 matrix of shape ``(k, cols)`` (e.g. odometry samples)."""
    return Annotated[
        np.ndarray, BeforeValidator(partial(_to_columns, cols=cols)), _matrix_schema(cols, "rows of numbers")
    ]


Vector = Annotated[
    np.ndarray, BeforeValidator(_to_vector), WithJsonSchema({"type": "array", "items": {"type": "number"}})
]


def _to_blob(value: Any) -> bytes:
    if isinstance(value, bytes | bytearray | memoryview):
        return bytes(value)
    if isinstance(value, str):  # the JSON form
        try:
            return base64.b64decode(value, validate=True)
        except ValueError:
            raise ValueError("not base64 text") from None
    raise ValueError(f"expected bytes, got {type(value).__name__}")


Blob = Annotated[
    bytes, BeforeValidator(_to_blob), WithJsonSchema({"type": "string", "contentEncoding": "base64"})
]
Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Point2 = Annotated[list[float], Field(min_length=2, max_length=2)]
Risk = Annotated[float, Field(ge=0.0, le=1.0)]
NonNeg = Annotated[float, Field(ge=0.0)]
Name = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")]


class _Model(BaseModel):
    model_config = ConfigDict(
        strict=True, extra="forbid", allow_inf_nan=False, arbitrary_types_allowed=True, frozen=False
    )

    def __eq__(self, other: object) -> bool:
        """Field-by-field equality that compares numpy arrays by value (bit for bit)."""
        if type(other) is not type(self):
            return NotImplemented
        for name in type(self).model_fields:
            a, b = getattr(self, name), getattr(other, name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)):
                    return False
                if a.shape != b.shape or a.tobytes() != b.tobytes():
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


class Message(_Model):
    """Base of every bus message: schema version ``v`` and the data time ``t`` (s) it is valid for."""

    v: Literal[1] = SCHEMA_VERSION
    t: float


# --------------------------------------------------------------------------------------------------------
# sensor side


class Satellite(_Model):
    """One tracked satellite of an epoch: position (ENU, m, at emission time) and its pseudorange;
    where the receiver measured its Doppler, the range rate (m/s, −λ·D with the satellite's clock
    drift removed) and the satellite's velocity (ENU, m/s)."""

    prn: Annotated[str, Field(pattern=r"^[A-Z][0-9]{2}$")]
    pos: Vec3
    rho: float
    sigma: Annotated[float, Field(gt=0.0)]
    cn0: Annotated[float, Field(ge=0.0, le=100.0)]
    rate: float | None = None
    vel: Vec3 | None = None

    @model_validator(mode="after")
    def _rate_with_velocity(self) -> Satellite:
        if (self.rate is None) != (self.vel is None):
            raise ValueError("a range rate needs the satellite's velocity, and the reverse")
        return self


class GnssEpoch(Message):
    """Corrected pseudoranges of one GNSS epoch (DESIGN §3)."""

    sats: Annotated[list[Satellite], Field(max_length=MAX_SATELLITES)]

    @model_validator(mode="after")
    def _unique_prns(self) -> GnssEpoch:
        prns = [s.prn for s in self.sats]
        if len(set(prns)) != len(prns):
            raise ValueError("a satellite appears twice in one epoch")
        return self


class Odometry(Message):
    """Raw odometry sample: speed of the rear-axle midpoint (m/s) and yaw rate (rad/s)."""

    speed: float
    yaw_rate: float


class Truth(Message):
    """True pose, published by the simulator only (ENU, m; heading ψ in rad, east = 0, counter-clockwise)."""

    e: float
    n: float
    u: float
    heading: float
    speed: float = 0.0


# --------------------------------------------------------------------------------------------------------
# estimator side

FixStatus = Literal["ok", "inconsistent", "insufficient", "timeout"]
PoseMode = Literal["initializing", "robust", "predicting", "degraded"]


class Fix(Message):
    """Tightly coupled GPS–map position domain of one epoch (§IV): hull (e, n, u) and (e, n) subpaving."""

    status: FixStatus
    n_sats: Annotated[int, Field(ge=0, le=MAX_SATELLITES)]
    prns: Annotated[list[str], Field(max_length=MAX_SATELLITES)] = []
    risk: Risk
    hull: Box(3) | None = None
    boxes: Boxes(2)
    compute_ms: NonNeg = 0.0
    # solved inside the pose prior (too few satellites to fix the position without it), and the
    # lineage of that pose (``PoseDomain.chain``): evidence only for the domains of that lineage
    prior: bool = False
    chain: float | None = None
    # the epoch's weighted least-squares position (e, n) from the same satellites (debiased by the
    # error model where there is one): no part of the domain, the point estimate's evidence
    point: Point2 | None = None
    # the epoch's range rates (Doppler) with their bounds at the positioner's ``velocity_risk``, a
    # row per satellite: its position and velocity (ECEF → local ENU), the rate, its lower and upper
    # error bound (shared.gnss.range_rate), ``rates_q`` of them tolerated wrong; None where there
    # are none (no Doppler, or no bounds on it)
    rates: Columns(9) | None = None
    rates_q: Annotated[int, Field(ge=0, le=MAX_SATELLITES)] = 0

    @model_validator(mode="after")
    def _rates_are_bounded(self) -> Fix:
        """A satellite a row, each rate's lower bound at most its upper one (an inverted bound would
        silently count as a wrong rate and spend the q tolerated)."""
        if self.rates is not None:
            if self.rates.shape[0] > MAX_SATELLITES:
                raise ValueError(f"rates: {self.rates.shape[0]} rows, at most {MAX_SATELLITES} satellites")
            if (self.rates[:, 7] > self.rates[:, 8]).any():
                raise ValueError("rates: a lower bound is above its upper bound")
        return self


class ProtectionLevels(_Model):
    """Protection levels of a pose domain (m, and rad for the heading half-width)."""

    horizontal: NonNeg
    along: NonNeg
    cross: NonNeg
    heading: NonNeg


class PoseDomain(Message):
    """Pose confidence domain: boxes in (e, n, ψ) holding the true pose with risk ``R`` (§V–VI)."""

    source: Name
    mode: PoseMode
    boxes: Boxes(3)
    hull: Box(3) | None = None
    point: Vec3 | None = None
    pl: ProtectionLevels | None = None
    R: Risk
    age_s: NonNeg = 0.0  # how old the newest fix with a position is, at t (s)
    # the map and the motion disagreed (the domain emptied): this domain is dead reckoning without the
    # map from an earlier robust estimate, until it lies on the map again (predictor, Alg. "off map")
    off_map: bool = False
    compute_ms: NonNeg = 0.0
    timed_out: bool = False
    o: Annotated[int, Field(ge=0)] | None = None
    q: Annotated[int, Field(ge=0)] | None = None
    workers_used: Annotated[int, Field(ge=0)] = 0
    workers_lost: Annotated[int, Field(ge=0)] = 0
    # robust rounds (pose/robust): data times of the buffered fixes found inconsistent with the domain
    # (the outliers the q-relaxation rejected) and of fixes dropped because more than q were wrong
    outlier_t: Annotated[list[float], Field(max_length=256)] = []
    dropped_t: Annotated[list[float], Field(max_length=256)] = []
    # and the data times of the fixes the round's horizon held (its inputs, for replays to compare)
    fix_t: Annotated[list[float], Field(max_length=256)] = []
    # the lineage: the data time of the robust round this domain descends from without a restart
    # (a round started from the fixes alone); fixes solved inside its poses count only in its rounds
    chain: float | None = None
    # Gaussian estimators (cpf/pose, §II-C): the covariance of (e, n, ψ), row-major 3×3; the boxes are
    # then the point ± k·σ per axis, with the k the risk R stands for
    cov: Vector | None = None
    # ``point`` is an estimate of its own (robust rounds: the fixes' least-squares positions fitted to
    # the odometry's path), which the predictor carries with the odometry and keeps in the domain;
    # False: ``point`` is the domain's volume-weighted centre
    anchored: bool = False

    @model_validator(mode="after")
    def _cov_is_3x3(self) -> PoseDomain:
        if self.cov is not None and self.cov.size != 9:
            raise ValueError(f"cov holds {self.cov.size} numbers, not the 9 of a 3×3 covariance")
        return self


class Integrity(Message):
    """Integrity monitor output at the pose rate (§VI, §VII-C); ``true_error`` etc. only in simulation."""

    R: Risk
    pl: ProtectionLevels | None = None
    alert_limit: NonNeg
    available: bool
    stale: bool
    alarms: Annotated[list[str], Field(max_length=256)] = []
    counters: dict[str, int] = {}
    true_error: NonNeg | None = None
    truth_inside: bool | None = None


class SiviaJob(Message):
    """A chunk of a horizon round's initial domain for a pool worker (§VII-B, parallel SIVIA).

    ``fixes`` are the buffered (e, n) position boxes at times ``fix_t``; ``odom`` holds the odometry
    samples (t, speed, yaw_rate) from the oldest fix to ``t``; ``bounds`` the odometry error bounds.
    """

    job_id: Name
    vehicle: Name
    budget_s: Annotated[float, Field(gt=0.0, le=60.0)]
    eps: Vec3
    max_boxes: Annotated[int, Field(ge=1, le=10_000_000)]
    q: Annotated[int, Field(ge=0)]
    boxes: Boxes(3)
    fix_t: Vector
    fixes: Boxes(2)
    odom: Columns(3)
    bounds: dict[str, float] = {}
    map_id: Name | None = None
    macro: Annotated[int, Field(ge=1, le=1000)] = 10
    heading_first_below: Annotated[float, Field(gt=0.0)] = 0.0873
    raster_cell: Annotated[float, Field(gt=0.0)] | None = None
    method: Literal["slices", "sivia"] = "slices"  # heading slices or the 3D SIVIA (Alg. 2)
    # the sender's wall-clock deadline (Unix seconds): a job still queued past it is answered at
    # once, unprocessed (on one host or NTP-synchronised hosts)
    deadline: Annotated[float, Field(gt=0.0)] | None = None

    @model_validator(mode="after")
    def _fixes_have_times(self) -> SiviaJob:
        if self.fix_t.shape[0] != self.fixes.shape[0]:
            raise ValueError(f"{self.fixes.shape[0]} fixes but {self.fix_t.shape[0]} fix times")
        return self


class SiviaResult(Message):
    """A worker's partial subpaving for one job; ``boxes`` include every box still pending at the deadline."""

    job_id: Name
    worker: Name
    boxes: Boxes(3)
    n_processed: Annotated[int, Field(ge=0)] = 0
    n_pending: Annotated[int, Field(ge=0)] = 0
    timed_out: bool = False
    compute_ms: NonNeg = 0.0
    # "solved" (within the budget, maybe cut by it: timed_out), or returned whole: "stale" (the job
    # waited past its deadline), "map_loading" (the worker is still fetching the job's map)
    status: Literal["solved", "stale", "map_loading"] = "solved"


class ServiceStatus(Message):
    """Counters of one process, published on its status key and answered by its status queryable."""

    service: Name
    instance: Name
    vehicle: Name
    pid: Annotated[int, Field(ge=0)] = 0
    uptime_s: NonNeg
    counters: dict[str, int]
    drops: dict[str, int] = {}
    proc_ms: dict[str, float] = {}


class RoadSegment(_Model):
    """One road segment of a map: a street between two junctions, its surface as an (e, n) outline.

    ``oneway``: traffic runs only along the direction of the centre line's points. The outlines of the
    segments meeting at a junction overlap there (the junction belongs to each of them).
    """

    id: Name
    name: Annotated[str, Field(max_length=200)] = ""
    lanes: Annotated[int, Field(ge=1, le=32)] = 1
    oneway: bool = False
    width_m: Annotated[float, Field(gt=0.0)]
    centre: Annotated[list[Point2], Field(min_length=2, max_length=MAX_OUTLINE)]
    outline: Annotated[list[Point2], Field(min_length=4, max_length=MAX_OUTLINE)]


class MapData(Message):
    """A map as served on ``setloc/map/<map_id>``: the drivable-space mesh and the buildings (PLY), and
    the road segments the drivable space is made of (none for a bare mesh).

    ``origin`` is the local ENU frame's origin (latitude °, longitude °, ellipsoidal height m).
    """

    map_id: Name
    origin: Vec3
    drivable_ply: Blob
    buildings_ply: Blob = b""
    vertex_sigma_h: NonNeg = 0.05
    vertex_sigma_v: NonNeg = 0.05
    roads: Annotated[list[RoadSegment], Field(max_length=MAX_ROADS)] = []


class RoadMatch(Message):
    """Road identification at the pose rate (``setloc/<vehicle>/road``): the road segments the pose
    domain touches. The true segment is among them with the pose's risk ``R``; ``unique`` when one
    segment is left. ``off_map``: the domain is empty or touches no segment of the map (the map may be
    wrong; the predictor's own finding is :attr:`PoseDomain.off_map`, the monitor's alarm ``off_map``)."""

    source: Name = "road"
    mode: PoseMode
    R: Risk
    segments: Annotated[list[Name], Field(max_length=MAX_ROADS)] = []
    names: Annotated[list[Annotated[str, Field(max_length=200)]], Field(max_length=MAX_ROADS)] = []
    lanes: Annotated[list[Annotated[int, Field(ge=1)]], Field(max_length=MAX_ROADS)] = []
    unique: bool = False
    off_map: bool = False


M = TypeVar("M", bound=_Model)

MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.__name__: cls
    for cls in (
        GnssEpoch,
        Odometry,
        Truth,
        Fix,
        PoseDomain,
        Integrity,
        SiviaJob,
        SiviaResult,
        ServiceStatus,
        MapData,
        RoadMatch,
    )
}


# --------------------------------------------------------------------------------------------------------
# codec


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return np.ascontiguousarray(obj, dtype="<f8").tobytes()
    if isinstance(obj, _Model):
        return obj.__dict__
    raise TypeError(f"cannot encode {type(obj).__name__}")


def encode(msg: Message) -> bytes:
    """Encode a message as a msgpack map; numpy arrays become flat float64 ``bin`` fields.

    The packer walks the models' field dicts directly (validated on construction, extra fields
    forbidden), which is what ``model_dump`` would give, at a fraction of its cost.
    """
    return msgpack.packb(msg.__dict__, default=_pack_default, use_bin_type=True)


def _reason(err: ValidationError) -> str:
    first = err.errors(include_url=False)[0]
    where = ".".join(str(p) for p in first["loc"]) or "payload"
    more = f" (+{err.error_count() - 1} more)" if err.error_count() > 1 else ""
    return f"{where}: {first['msg']}{more}"


def validate(obj: Any, model: type[M]) -> M:
    """Validate an already unpacked map (msgpack or JSON) as ``model``; raise :class:`MessageError`."""
    kind = model.__name__
    if not isinstance(obj, dict):
        raise MessageError(kind, f"payload is a {type(obj).__name__}, not a map")
    if issubclass(model, Message) and obj.get("v") != SCHEMA_VERSION:
        raise MessageError(
            kind, f"unknown schema version {obj.get('v')!r} (this build reads {SCHEMA_VERSION})"
        )
    try:
        return model.model_validate(obj)
    except ValidationError as err:
        raise MessageError(kind, _reason(err)) from None


def decode(raw: bytes | bytearray | memoryview, model: type[M]) -> M:
    """Decode and validate a msgpack payload as ``model``; raise :class:`MessageError` on any defect."""
    kind = model.__name__
    if len(raw) > MAX_PAYLOAD_BYTES:
        raise MessageError(kind, f"payload of {len(raw)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        obj = msgpack.unpackb(raw, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types on garbage
        raise MessageError(kind, f"not msgpack ({type(exc).__name__})") from None
    return validate(obj, model)


def to_jsonable(msg: _Model) -> dict[str, Any]:
    """Plain JSON-ready dict of a message: arrays become nested lists, bytes base64 text."""

    def conv(x: Any) -> Any:
        if isinstance(x, np.ndarray):
            return x.tolist()
        if isinstance(x, bytes):
            return base64.b64encode(x).decode()
        if isinstance(x, dict):
            return {k: conv(v) for k, v in x.items()}
        if isinstance(x, list):
            return [conv(v) for v in x]
        return x

    return conv(msg.model_dump())


def encode_json(msg: _Model) -> bytes:
    """Encode a message as JSON text (for generic tools and ``--json`` output)."""
    return json.dumps(to_jsonable(msg), separators=(",", ":")).encode()


def decode_json(raw: bytes | str, model: type[M]) -> M:
    """Decode and validate a JSON payload as ``model``; raise :class:`MessageError` on any defect."""
    try:
        obj = json.loads(raw)
    except (ValueError, UnicodeDecodeError) as exc:
        raise MessageError(model.__name__, f"not JSON ({exc.__class__.__name__})") from None
    return validate(obj, model)
