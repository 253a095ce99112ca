"""Sinks: what consumes each `Tick`. Every sink sees the same records (`tick_records`), so the MCAP
log and the live summary are computed from identical data, and `covert evaluate` of the log
agrees with the summary printed at the end of the run.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from link.foxglove import location_fix

TRUTH_SCHEMA = {
    "type": "object", "title": "truth",
    "properties": {"t_ns": {"type": "integer"}, "uav": {"type": "array", "items": {"type": "integer"}},
                   "p_enu_m": {"type": "array"}, "v_enu_m_s": {"type": "array"}, "t_s": {"type": "number"},
                   "time_boot_ms": {"type": "integer"}, "sent": {"type": "integer"}},
    "required": ["t_ns", "uav", "p_enu_m"],
}
STATS_SCHEMA = {
    "type": "object", "title": "cu stats",
    "properties": {"t_ns": {"type": "integer"}, "tick": {"type": "integer"}, "datagrams_tick": {"type": "integer"},
                   "positions_tick": {"type": "integer"}, "tracks": {"type": "integer"},
                   "predictor": {"type": ["string", "null"]}, "latency_ms": {"type": "object"},
                   "counters": {"type": "object"}},
    "required": ["t_ns", "tick", "datagrams_tick", "latency_ms", "counters"],
}
SUMMARY_SCHEMA = {"type": "object", "title": "cu summary"}


@dataclass(frozen=True)
class LogRec:
    """One record: `payload` is a dict (JSON topics) or bytes (raw topics, schema None)."""

    topic: str
    t_ns: int
    payload: Any
    schema_name: str | None = None
    json_schema: dict | None = None
    sender: Any = None


def truth_payload(d: dict) -> dict:
    keep = ("t_ns", "uav", "p_enu_m", "v_enu_m_s", "t_s", "time_boot_ms", "sent")
    return {k: d[k] for k in keep if k in d}


def tick_records(tick) -> list[LogRec]:
    """The tick as records in log order: raw datagrams, truth, fixes, tracks, forecast, power,
    frames out, stats."""
    out = [LogRec("/mavlink/in", int(d.t_ns), bytes(d.data), sender=d.sender) for d in tick.datagrams]
    out += [LogRec("/truth", int(d["t_ns"]), truth_payload(d), "covert.Truth", TRUTH_SCHEMA) for d in tick.truth]
    for r in tick.reports:
        fx = location_fix(r)
        out.append(LogRec(fx.topic, fx.t_ns, fx.payload, fx.schema_name, fx.json_schema))
    for rec in (tick.tracks, tick.forecast, tick.plan):
        if rec is not None:
            out.append(LogRec(rec.topic, tick.t_ns, rec.to_json(), rec.schema_name, rec.json_schema))
    out += [LogRec("/mavlink/out", tick.t_ns, bytes(f)) for f in tick.out_frames]
    out.append(LogRec("/cu/stats", tick.t_ns, tick.stats, "covert.CuStats", STATS_SCHEMA))
    return out


def nodes_record(nodes, t_ns: int) -> LogRec:
    return LogRec(nodes.topic, int(t_ns), nodes.to_json(int(t_ns)), nodes.schema_name, nodes.json_schema)


def summary_record(summary: dict, t_ns: int) -> LogRec:
    return LogRec("/cu/summary", int(t_ns), summary, "covert.CuSummary", SUMMARY_SCHEMA)


class McapSink:
    """Writes every record of every tick to a `link.mcap_io.McapRecorder` (which it does not own)."""

    def __init__(self, recorder):
        self.recorder = recorder

    def put(self, rec: LogRec) -> None:
        if rec.schema_name is None:
            self.recorder.write_raw(rec.topic, rec.payload, rec.t_ns, rec.sender)
        else:
            self.recorder.write_json(rec.topic, rec.schema_name, rec.json_schema, rec.payload, rec.t_ns)

    def write(self, tick) -> None:
        for rec in tick.records:
            self.put(rec)


class SummarySink:
    """Feeds a `covert.summary.SummaryAccumulator` the same records the log gets."""

    def __init__(self, acc):
        self.acc = acc

    def put(self, rec: LogRec) -> None:
        self.acc.add(rec.topic, rec.t_ns, rec.payload)

    def write(self, tick) -> None:
        for rec in tick.records:
            self.acc.add(rec.topic, rec.t_ns, rec.payload)
