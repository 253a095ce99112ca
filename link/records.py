"""The record contract: how any stage's output reaches the MCAP recorder without `link`
importing that stage.

A record is anything with `topic`, `schema_name`, `json_schema` (a JSON-schema dict) and
`to_json()` (a JSON-serialisable dict). Raw-byte records (`/mavlink/in`, `/mavlink/out`) are
`RawRecord`s instead.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class Record(Protocol):
    topic: str
    schema_name: str
    json_schema: dict

    def to_json(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class RawRecord:
    """Raw bytes on a topic, e.g. a received datagram on `/mavlink/in`. `t_ns` is the log time."""

    topic: str
    t_ns: int
    data: bytes


@dataclass(frozen=True)
class JsonRecord:
    """A generic JSON record, for stages that build their dict directly."""

    topic: str
    schema_name: str
    json_schema: dict
    t_ns: int
    payload: dict

    def to_json(self) -> dict[str, Any]:
        return self.payload
