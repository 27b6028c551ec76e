"""Recordings: MCAP files with one channel per key, JSON messages with the pydantic model's JSON Schema.

They open in the standard robotics tools (Foxglove, the ``mcap`` CLI). ``log_time`` is the moment
the message was (or, offline, would have been) published, in ns; replaying keeps the order and the
relative timing of ``log_time``.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from mcap.reader import make_reader
from mcap.writer import Writer

from shared.protocol.messages import MESSAGE_TYPES, Message, MessageError, decode_json, encode_json


class RecordingError(ValueError):
    """A recording that cannot be read (missing, not MCAP, unknown schema, invalid message)."""


class McapRecorder:
    """Writes messages to an MCAP file, registering one schema per message type and one channel per key."""

    def __init__(self, path: str | Path, profile: str = "setloc") -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: BinaryIO = self.path.open("wb")
        self._w = Writer(self._fh)
        self._w.start(profile=profile, library="setloc")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq = 0
        self.count = 0

    def _channel(self, key: str, msg: Message) -> int:
        if key not in self._channels:
            kind = type(msg).__name__
            if kind not in self._schemas:
                schema = json.dumps(type(msg).model_json_schema(mode="serialization")).encode()
                self._schemas[kind] = self._w.register_schema(f"setloc.{kind}", "jsonschema", schema)
            self._channels[key] = self._w.register_channel(key, "json", self._schemas[kind])
        return self._channels[key]

    def write(self, key: str, msg: Message, log_time_ns: int) -> None:
        self._w.add_message(
            self._channel(key, msg),
            log_time=log_time_ns,
            data=encode_json(msg),
            publish_time=log_time_ns,
            sequence=self._seq,
        )
        self._seq += 1
        self.count += 1

    def close(self) -> None:
        if self._fh.closed:
            return
        self._w.finish()
        self._fh.close()

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_recording(path: str | Path) -> Iterator[tuple[int, str, Message]]:
    """(log_time ns, key, message) of every message of a recording, in log-time order, validated."""
    path = Path(path)
    if not path.exists():
        raise RecordingError(f"recording {path} does not exist")
    with path.open("rb") as fh:
        try:
            reader = make_reader(fh)
            for schema, channel, message in reader.iter_messages(log_time_order=True):
                kind = schema.name.removeprefix("setloc.") if schema is not None else ""
                model = MESSAGE_TYPES.get(kind)
                if model is None:
                    raise RecordingError(f"{path}: channel {channel.topic} has an unknown schema {kind!r}")
                try:
                    msg = decode_json(message.data, model)
                except MessageError as err:
                    raise RecordingError(
                        f"{path}: message {message.sequence} on {channel.topic}: {err}"
                    ) from None
                yield message.log_time, channel.topic, msg
        except RecordingError:
            raise
        except Exception as exc:  # the mcap reader raises several types on a damaged file
            raise RecordingError(
                f"{path}: not a readable MCAP recording ({type(exc).__name__}: {exc})"
            ) from None
