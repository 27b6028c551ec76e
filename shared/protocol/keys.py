"""The setloc key space (DESIGN §2): ``setloc/<vehicle>/<stream>``, no wildcards in published keys.

``map`` and ``pool`` are reserved scopes and are not valid vehicle ids. Pool workers and the status of
pool processes live under ``setloc/pool/...``.
"""

from __future__ import annotations

import re

from shared.protocol.messages import (
    Fix,
    GnssEpoch,
    Integrity,
    Message,
    Odometry,
    PoseDomain,
    RoadMatch,
    ServiceStatus,
    Truth,
)

ROOT = "setloc"
POOL = "pool"
RESERVED = frozenset({"map", POOL})
_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")

#: Streams published under ``setloc/<vehicle>/`` and the message each one carries.
STREAMS: dict[str, type[Message]] = {
    "gnss/epoch": GnssEpoch,
    "odom": Odometry,
    "truth": Truth,
    "fix": Fix,
    "pose/robust": PoseDomain,
    "pose": PoseDomain,
    "integrity": Integrity,
    "road": RoadMatch,
    "cpf/pose": PoseDomain,
    # baselines of an evaluation: weighted least squares per epoch, fixes without the pose prior
    "wls/pose": PoseDomain,
    "fix/noprior": Fix,
}


class InvalidKey(ValueError):
    """A vehicle, service or instance id that cannot appear in a key."""


def check_id(value: str, what: str = "id") -> str:
    """Return ``value`` if it is a valid key chunk (letters, digits, ``_ . -``), else raise."""
    if not isinstance(value, str) or not _ID.match(value):
        raise InvalidKey(f"invalid {what} {value!r}: use 1–64 letters, digits, '_', '.' or '-'")
    return value


def check_vehicle(vehicle: str) -> str:
    """Return ``vehicle`` if it is a valid vehicle id (not a reserved scope), else raise."""
    check_id(vehicle, "vehicle id")
    if vehicle in RESERVED:
        raise InvalidKey(f"vehicle id {vehicle!r} is reserved ({', '.join(sorted(RESERVED))})")
    return vehicle


def stream(vehicle: str, name: str) -> str:
    """Key of a vehicle's stream, e.g. ``stream("car1", "pose") == "setloc/car1/pose"``."""
    if name not in STREAMS:
        raise InvalidKey(f"unknown stream {name!r}; known: {', '.join(STREAMS)}")
    return f"{ROOT}/{check_vehicle(vehicle)}/{name}"


def vehicle_streams(vehicle: str) -> str:
    """Key expression matching every stream of a vehicle."""
    return f"{ROOT}/{check_vehicle(vehicle)}/**"


def _scope(scope: str) -> str:
    return scope if scope == POOL else check_vehicle(scope)


def alive(scope: str, service: str, instance: str) -> str:
    """Liveliness token key of a process: ``setloc/<veh|pool>/alive/<service>/<instance>``."""
    return f"{ROOT}/{_scope(scope)}/alive/{check_id(service, 'service')}/{check_id(instance, 'instance')}"


def alive_all(scope: str = "*") -> str:
    """Key expression matching the liveliness tokens of one scope (or every scope with ``*``)."""
    return f"{ROOT}/{scope if scope == '*' else _scope(scope)}/alive/**"


def status(scope: str, service: str, instance: str) -> str:
    """Status key of a process (published periodically and queryable)."""
    return f"{ROOT}/{_scope(scope)}/status/{check_id(service, 'service')}/{check_id(instance, 'instance')}"


def sivia_job(vehicle: str, worker: str) -> str:
    """Key a horizon queries to hand one SIVIA job to one worker."""
    return f"{ROOT}/{check_vehicle(vehicle)}/sivia/job/{check_id(worker, 'worker id')}"


def sivia_job_queryable(worker: str) -> str:
    """Key expression a pool worker declares, so that one pool serves every vehicle."""
    return f"{ROOT}/*/sivia/job/{check_id(worker, 'worker id')}"


def map_key(map_id: str) -> str:
    """Queryable key of a map's mesh bytes and metadata."""
    return f"{ROOT}/map/{check_id(map_id, 'map id')}"


def vehicle_map(vehicle: str) -> str:
    """Queryable key of the map a vehicle's sensors are on (the same :class:`MapData` as its
    ``setloc/map/<map_id>``): what a recorder of that vehicle keeps, whatever else a fleet serves."""
    return f"{ROOT}/{check_vehicle(vehicle)}/map"


def parse(key: str) -> tuple[str, str]:
    """Split a concrete key into ``(scope, rest)``, e.g. ``("car1", "pose/robust")``."""
    parts = key.split("/", 2)
    if len(parts) < 3 or parts[0] != ROOT or not parts[2]:
        raise InvalidKey(f"not a setloc key: {key!r}")
    return parts[1], parts[2]


def model_for_key(key: str) -> type[Message] | None:
    """Message type carried by a concrete key, or None for keys that carry no known message."""
    try:
        scope, rest = parse(key)
    except InvalidKey:
        return None
    if rest in STREAMS and scope not in RESERVED:
        return STREAMS[rest]
    if rest.startswith("status/"):
        return ServiceStatus
    return None
