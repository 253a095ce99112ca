"""Sinks: what consumes each `Tick`. Every sink sees the same records (`tick_records`), so the MCAP
log and the live summary are computed from identical data, and `covert evaluate` of the log
agrees with the summary printed at the end of the run.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from covert.cu.commands import RunStopped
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


def forecast_payload(fc) -> dict:
    """`/forecast` payload: `Forecast.to_json()` with the arrays left as numpy arrays (same values,
    rounded to 0.1 mm), so neither the recorder nor the live summary converts 3·L·H floats."""
    d = {"t_ns": int(fc.t_ns), "predictor": fc.predictor, "dt_s": float(fc.dt_s), "uav": [int(u) for u in fc.uav],
         "p_enu_m": np.round(np.ascontiguousarray(fc.p_enu_m, float), 4),  # (orjson serialises C order only)
         "spread_m": None if fc.spread_m is None else np.round(np.ascontiguousarray(fc.spread_m, float), 4)}
    if getattr(fc, "served", None) is not None:  # a guarded forecast: which candidate served each UAV
        d["served"] = list(fc.served)
    return d


def tick_records(tick) -> list[LogRec]:
    """The tick as records in log order: raw datagrams, truth, fixes, tracks, forecast, power,
    frames out, stats."""
    out = [LogRec("/mavlink/in", int(d.t_ns), bytes(d.data), sender=d.sender) for d in tick.datagrams]
    out += [LogRec("/truth", int(d["t_ns"]), truth_payload(d), "covert.Truth", TRUTH_SCHEMA) for d in tick.truth]
    for r in tick.reports:
        fx = location_fix(r)
        out.append(LogRec(fx.topic, fx.t_ns, fx.payload, fx.schema_name, fx.json_schema))
    if tick.tracks is not None:
        tr = tick.tracks
        out.append(LogRec(tr.topic, tick.t_ns, tr.to_json(), tr.schema_name, tr.json_schema))
    if tick.forecast is not None:
        fc = tick.forecast
        out.append(LogRec(fc.topic, tick.t_ns, forecast_payload(fc), fc.schema_name, fc.json_schema))
    if tick.plan is not None:
        p = tick.plan
        out.append(LogRec(p.topic, tick.t_ns, plan_payload(p), p.schema_name, p.json_schema))
    out += [LogRec("/mavlink/out", tick.t_ns, bytes(f)) for f in tick.out_frames]
    stats = tick.stats
    if stats.get("margin") is not None:  # covert.online's margin in force: its own topic, not in /cu/stats
        from covert.online import MARGIN_SCHEMA
        out.append(LogRec("/margin", tick.t_ns, stats["margin"], "covert.Margin", MARGIN_SCHEMA))
    if "margin" in stats:
        stats = {k: v for k, v in stats.items() if k != "margin"}
    out.append(LogRec("/cu/stats", tick.t_ns, stats, "covert.CuStats", STATS_SCHEMA))
    return out


def nodes_record(nodes, t_ns: int) -> LogRec:
    return LogRec(nodes.topic, int(t_ns), nodes.to_json(int(t_ns)), nodes.schema_name, nodes.json_schema)


ORIGIN_SCHEMA = {
    "type": "object", "title": "site origin",
    "properties": {"t_ns": {"type": "integer"}, "origin": {"type": "string"}, "lat_deg": {"type": "number"},
                   "lon_deg": {"type": "number"}, "alt_m": {"type": "number"},
                   "source": {"type": ["string", "null"]}},
    "required": ["t_ns", "origin", "lat_deg", "lon_deg", "alt_m"],
}


def origin_record(origin, source: str | None, t_ns: int) -> LogRec:
    """`/origin`: the effective site origin (ENU 0,0,0; "lat,lon,alt" and its parts) and how it was
    found ("configured", "home_position", "gps_global_origin", "first_fix")."""
    payload = {"t_ns": int(t_ns), "origin": str(origin), "lat_deg": float(origin.lat_deg),
               "lon_deg": float(origin.lon_deg), "alt_m": float(origin.alt_m), "source": source}
    return LogRec("/origin", int(t_ns), payload, "covert.Origin", ORIGIN_SCHEMA)


def summary_record(summary: dict, t_ns: int) -> LogRec:
    return LogRec("/cu/summary", int(t_ns), summary, "covert.CuSummary", SUMMARY_SCHEMA)


class Sink(Protocol):
    """What consumes the run: `write(tick)` takes every record of a tick (`tick.records`), `put(rec)`
    one record outside a tick (`/nodes` before the first, `/cu/summary` after the last)."""

    def write(self, tick) -> None: ...

    def put(self, rec: LogRec) -> None: ...


def _stderr_warning(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


class McapSink:
    """Writes every record of every tick to a `link.mcap_io.McapRecorder` (which it does not own).

    A write that fails (OSError: disk full, file too large, I/O error) is handled per `on_error`:
    "stop" raises covert.cu.commands.RunStopped (the session then finishes cleanly and exits 2); "continue" warns
    once, loudly, through `warn` (default: stderr), drops this sink (later records are not
    written) and carries on. Either way `on_failure(message)` is called once (the CU counts it in
    /cu/stats `sink_errors`) and `error` holds the message.
    """

    def __init__(self, recorder, on_error: str = "stop", on_failure=None, warn=None):
        if on_error not in ("continue", "stop"):
            raise ValueError(f"on_error {on_error!r}: expected 'continue' or 'stop'")
        self.recorder = recorder
        self.on_error = on_error
        self.on_failure = on_failure
        self.warn = warn or _stderr_warning
        self.error: str | None = None
        self.dropped = False

    def put(self, rec: LogRec) -> None:
        if self.dropped:
            return
        try:
            if rec.schema_name is None:
                self.recorder.write_raw(rec.topic, rec.payload, rec.t_ns, rec.sender)
            else:
                self.recorder.write_json(rec.topic, rec.schema_name, rec.json_schema, rec.payload, rec.t_ns)
        except OSError as e:
            self.failed(e)

    def failed(self, e: BaseException) -> None:
        """Handle a failure of this sink (also one raised by closing the recorder)."""
        if self.error is not None:  # reported already (a second error of a dropped/stopping sink)
            return
        path = getattr(self.recorder, "path", "?")
        self.error = (e.strerror if isinstance(e, OSError) and e.strerror else None) or str(e)
        self.dropped = True
        if self.on_failure is not None:
            self.on_failure(self.error)
        if self.on_error == "stop":
            raise RunStopped(f"stopped: {self.error} (--on-log-error stop); what was flushed before can be "
                             f"salvaged with `covert recover {path} OUT.mcap`")
        self.warn(f"WARNING: THE LOG IS NO LONGER BEING WRITTEN: {self.error}. The CU CARRIES ON WITHOUT IT "
                  f"(--on-log-error continue); salvage what was flushed with `covert recover {path} OUT.mcap`")

    def write(self, tick) -> None:
        if self.dropped:
            return
        for rec in tick.records:
            self.put(rec)
            if self.dropped:
                return


class SummarySink:
    """Feeds a `covert.cu.summary.SummaryAccumulator` the same records the log gets."""

    def __init__(self, acc):
        self.acc = acc

    def put(self, rec: LogRec) -> None:
        self.acc.add(rec.topic, rec.t_ns, rec.payload)

    def write(self, tick) -> None:
        for rec in tick.records:
            self.acc.add(rec.topic, rec.t_ns, rec.payload)


class FoxgloveSink:
    """Serves the log's JSON topics live over the Foxglove WebSocket protocol (foxglove-sdk,
    `pip install -e '.[live]'`): open Foxglove, connect to ws://HOST:PORT, and the Map panel shows
    `/uav/<sysid>/fix`. Raw-byte topics (/mavlink/in, /mavlink/out) are not served (the SDK wants a
    schema for non-JSON encodings, and Foxglove could not decode them anyway)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765):
        try:
            import foxglove
        except ImportError:
            raise ValueError("--foxglove needs foxglove-sdk: pip install -e '.[live]'") from None
        from link.mcap_io import dumps_json
        self._fx, self._dumps = foxglove, dumps_json
        try:
            self.server = foxglove.start_server(name="covert-cu", host=host, port=int(port))
        except Exception as e:
            raise ValueError(f"cannot serve Foxglove WebSocket on {host}:{port}: {e}") from None
        self.port = self.server.port
        self._channels: dict[str, Any] = {}

    def put(self, rec: LogRec) -> None:
        if rec.schema_name is None:
            return
        ch = self._channels.get(rec.topic)
        if ch is None:
            import json
            schema = self._fx.Schema(name=rec.schema_name, encoding="jsonschema",
                                     data=json.dumps(rec.json_schema).encode())
            ch = self._fx.Channel(rec.topic, schema=schema, message_encoding="json")
            self._channels[rec.topic] = ch
        ch.log(self._dumps(rec.payload), log_time=int(rec.t_ns))

    def write(self, tick) -> None:
        for rec in tick.records:
            self.put(rec)

    def close(self) -> None:
        for ch in self._channels.values():
            ch.close()
        self.server.stop()
