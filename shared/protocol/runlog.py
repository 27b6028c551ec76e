"""Run logs: the message streams of a run folder, as the recorder writes them and the report reads them.

A run log (``*.msgpack`` in a run folder) is a stream of msgpack arrays ``[t_wall, key, payload]``:
the wall-clock time (s) the message was received (real-time runs) or its data time (offline runs),
the concrete key and the message's msgpack payload. ``run.json`` beside the logs says which kind of
run it was. Reading validates every message; an invalid or damaged record is counted and skipped,
never silently: :class:`RunLog` reports the count and the first reason.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import msgpack

from shared.protocol import keys
from shared.protocol.messages import MapData, Message, MessageError, decode, encode

RUN_INFO = "run.json"
MAP_FILE = "map.data"  # the run's map: one MapData message (msgpack), kept by the recorder and the eval


class RunLogError(ValueError):
    """A run folder that cannot be read (missing, no log, unreadable run.json)."""


class RunWriter:
    """Appends ``[t_wall, key, payload]`` records to one log file."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: IO[bytes] | None = self.path.open("wb")
        self.count = 0

    def write(self, key: str, msg: Message, t_wall: float | None = None) -> None:
        self.write_payload(key, encode(msg), msg.t if t_wall is None else t_wall)

    def write_payload(self, key: str, payload: bytes, t_wall: float) -> None:
        if self._fh is None:
            raise ValueError(f"{self.path} is closed")
        self._fh.write(msgpack.packb([float(t_wall), key, payload], use_bin_type=True))
        self.count += 1

    def flush(self) -> None:
        if self._fh is not None:
            self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class RunLog:
    """The validated records of a run folder's logs, with what had to be skipped."""

    folder: Path
    info: dict[str, Any]
    records: list[tuple[float, str, Message]] = field(default_factory=list)
    origins: list[str] = field(default_factory=list)  # the log (file stem) of each record
    skipped: int = 0
    first_skip: str = ""

    def stream(
        self, name: str, vehicle: str | None = None, origin: str | None = None
    ) -> list[tuple[float, Message]]:
        """(t_wall, message) of one stream (e.g. ``"pose"``) of the run's vehicle, in log order; only
        from the log ``origin`` (a file stem) when given."""
        return [(tw, m) for tw, m, o in self.stream_with_origin(name, vehicle) if origin in (None, o)]

    def stream_with_origin(self, name: str, vehicle: str | None = None) -> list[tuple[float, Message, str]]:
        """(t_wall, message, log) of one stream of the run's vehicle, in log order."""
        key = keys.stream(vehicle or self.info.get("vehicle", "car1"), name)
        return [(tw, m, o) for (tw, k, m), o in zip(self.records, self.origins, strict=True) if k == key]


def write_map(folder: str | Path, map_data: MapData) -> Path:
    """Keep a run's map in its folder (``map.data``: the MapData message, msgpack), for its views."""
    path = Path(folder) / MAP_FILE
    path.write_bytes(encode(map_data))
    return path


def read_map(folder: str | Path) -> MapData | None:
    """The map kept in a run folder (None: none kept, or not a valid map)."""
    path = Path(folder) / MAP_FILE
    try:
        return decode(path.read_bytes(), MapData) if path.exists() else None
    except MessageError:
        return None


def write_info(folder: str | Path, **info: Any) -> Path:
    """Write (or update) a run folder's ``run.json``."""
    path = Path(folder) / RUN_INFO
    old = json.loads(path.read_text()) if path.exists() else {}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({**old, **info}, indent=2) + "\n")
    return path


def _records(path: Path) -> Iterator[tuple[float, str, bytes] | str]:
    """Raw records of one log; a string where a record is not ``[t, key, payload]`` (then stops if the
    stream itself is damaged)."""
    with path.open("rb") as fh:
        unpacker = msgpack.Unpacker(fh, raw=False, max_buffer_size=64 << 20)
        end = 0  # where the last whole record ended
        try:
            for rec in unpacker:
                end = unpacker.tell()
                if (
                    isinstance(rec, list)
                    and len(rec) == 3
                    and isinstance(rec[0], int | float)
                    and isinstance(rec[1], str)
                    and isinstance(rec[2], bytes)
                ):
                    yield float(rec[0]), rec[1], rec[2]
                else:
                    yield f"{path.name}: a record is not [t, key, payload]"
        except Exception as exc:  # a damaged stream: keep what was read
            yield f"{path.name}: damaged after {unpacker.tell()} bytes ({type(exc).__name__})"
            return
        size = path.stat().st_size
        if end < size:  # the last record was cut short (a run that was killed)
            yield f"{path.name}: the last {size - end} bytes are a truncated record"


def read_run(folder: str | Path, streams: set[str] | None = None) -> RunLog:
    """Every valid message of every ``*.msgpack`` log in ``folder``, sorted by wall time; with
    ``streams`` (e.g. ``{"pose", "truth"}``) only those streams' messages are decoded and kept."""
    folder = Path(folder)
    if not folder.is_dir():
        raise RunLogError(f"run folder {folder} does not exist")
    info_path = folder / RUN_INFO
    try:
        info = json.loads(info_path.read_text()) if info_path.exists() else {}
    except ValueError as exc:
        raise RunLogError(f"{info_path}: not JSON ({exc})") from None
    logs = sorted(folder.glob("*.msgpack"))
    if not logs:
        raise RunLogError(
            f"{folder} has no run log (*.msgpack): record a run with 'setloc up --record' "
            f"or make one with 'setloc eval'"
        )
    run = RunLog(folder, info)
    for path in logs:
        for rec in _records(path):
            if isinstance(rec, str):
                run.skipped += 1
                run.first_skip = run.first_skip or rec
                continue
            t_wall, key, payload = rec
            model = keys.model_for_key(key)
            if model is None:
                continue  # not a message stream (e.g. a status key): nothing the report reads
            if streams is not None and keys.parse(key)[1] not in streams:
                continue
            try:
                run.records.append((t_wall, key, decode(payload, model)))
                run.origins.append(path.stem)
            except MessageError as err:
                run.skipped += 1
                run.first_skip = run.first_skip or f"{path.name}: {key}: {err}"
    order = sorted(range(len(run.records)), key=lambda i: run.records[i][0])
    run.records = [run.records[i] for i in order]
    run.origins = [run.origins[i] for i in order]
    return run
