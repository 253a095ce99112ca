"""Sinks: what consumes each `Tick`. Every sink sees the same records (`tick_records`), so the MCAP
log and the live summary are computed from identical data, and `covert evaluate` of the log
agrees with the summary printed at the end of the run.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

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


def round_significant(a, digits: int = 6) -> np.ndarray:
    """Round each element to `digits` significant digits (vectorised; as float(f"{x:.6g}"))."""
    a = np.asarray(a, dtype=np.float64)
    m = np.abs(a)
    e = np.floor(np.log10(np.where((m > 0) & np.isfinite(m), m, 1.0)))
    s = 10.0 ** (digits - 1 - e)
    return np.round(a * s) / s


def plan_payload(plan) -> dict:
    """`/power` payload: the same keys and values as `PowerPlan.to_json()` (limits to 6
    significant digits), built with numpy instead of a Python loop over N x H elements, so that
    recording a 25 x 100 plan costs ~0.1 ms instead of ~1 ms (tests/covert/test_loop.py checks
    the two agree)."""
    return {"t_ns": int(plan.t_ns), "lambda": None if plan.lambda_ is None else float(plan.lambda_),
            "allocator": plan.allocator, "dt_s": float(plan.dt_s), "node": list(plan.node),
            "power_w": round_significant(plan.power_w)}


def tick_records(tick) -> list[LogRec]:
    """The tick as records in log order: raw datagrams, truth, fixes, tracks, forecast, power,
    frames out, stats."""
    out = [LogRec("/mavlink/in", int(d.t_ns), bytes(d.data), sender=d.sender) for d in tick.datagrams]
    out += [LogRec("/truth", int(d["t_ns"]), truth_payload(d), "covert.Truth", TRUTH_SCHEMA) for d in tick.truth]
    for r in tick.reports:
        fx = location_fix(r)
        out.append(LogRec(fx.topic, fx.t_ns, fx.payload, fx.schema_name, fx.json_schema))
    for rec in (tick.tracks, tick.forecast):
        if rec is not None:
            out.append(LogRec(rec.topic, tick.t_ns, rec.to_json(), rec.schema_name, rec.json_schema))
    if tick.plan is not None:
        p = tick.plan
        out.append(LogRec(p.topic, tick.t_ns, plan_payload(p), p.schema_name, p.json_schema))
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
