"""A reference ground node: receives its power limits, keeps only authentic and fresh ones addressed
to itself, and falls back to a safe minimum power when they run out or the CU goes quiet.

`GroundNode` is pure logic (feed it datagrams with their receive time, ask it for the power to
use at a time); `covert node` (covert/cu/commands/node.py) wraps it around a socket and a log.

Checks on each frame, in this order (the first that fails names the rejection counter):
1. a MAVLink frame with a good CRC (`bad_data` otherwise);
2. a TUNNEL with payload type 0xC0DE (`other_message` otherwise, not an error);
3. target_system is this node's sysid (`not_for_me`: counted but no event, as the other
   nodes' limits on a shared segment are normal traffic);
4. MAVLink2 signature with our key, verified *before* the stream timestamp moves
   (`unsigned`, `bad_signature`, `replayed`, `stale_stream`, `malformed` from link.signing);
5. a well-formed payload naming this node (`bad_payload`, `not_for_me`);
6. issued at most `max_age_s` before arrival and not more than that after it (`stale`, `from_future`),
   not already expired (`expired`);
7. newer than the newest accepted plan, or a new part of it (`out_of_order`, `duplicate`).
"""
from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

from link.mav import mavlink
from link.power_msg import PAYLOAD_TYPE_POWER_LIMITS, PowerLimits, PowerMsgError, node_sysid
from link.signing import OK, SigningVerifier

ACTIVE = "active"
FALLBACK = "fallback"
REJECTIONS = ("bad_data", "not_for_me", "unsigned", "bad_signature", "replayed", "stale_stream",
              "malformed", "bad_payload", "stale", "from_future", "expired", "out_of_order",
              "duplicate")
_SIGNING_REASON = {"stale": "stale_stream"}


@dataclass(frozen=True)
class NodeConfig:
    """node_id: this node's id (sysid = sysid_base + id unless `sysid` is given); key: 32-byte
    signing key; safe_min_w: power (W) used whenever no valid limit applies; quiet_s: fall back
    if no limit was accepted for this long (s); max_age_s: largest |arrival − issue| accepted (s),
    i.e. the clock skew plus delay tolerated; new_stream_window_s: how old a first signed frame
    of a stream may be (s)."""

    node_id: int
    key: bytes = field(repr=False)  # never printed or logged
    sysid: int | None = None
    sysid_base: int = 100
    safe_min_w: float = 0.0
    quiet_s: float = 1.0
    max_age_s: float = 2.0
    new_stream_window_s: float = 60.0
    max_plans: int = 4

    def __post_init__(self) -> None:
        if not self.safe_min_w >= 0:
            raise ValueError(f"safe_min_w must be >= 0 W, got {self.safe_min_w}")
        if not self.quiet_s > 0:
            raise ValueError(f"quiet_s must be > 0 s, got {self.quiet_s}")
        if not self.max_age_s > 0:
            raise ValueError(f"max_age_s must be > 0 s, got {self.max_age_s}")
        if self.sysid is None:
            object.__setattr__(self, "sysid", node_sysid(self.node_id, self.sysid_base))
        elif not 1 <= self.sysid <= 254:
            raise ValueError(f"node sysid {self.sysid}: expected 1..254")


@dataclass(frozen=True)
class NodeEvent:
    """Something the node did: `event` is accept, reject, active or fallback; t_ns Unix ns."""

    t_ns: int
    event: str
    detail: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"t_ns": int(self.t_ns), "event": self.event, **self.detail}


@dataclass(frozen=True)
class PowerState:
    """The power to use (W) at a time, and why: mode active (reason = the plan) or fallback
    (reason no_limits, cu_quiet or expired)."""

    power_w: float
    mode: str
    reason: str
    seq: int | None = None


class GroundNode:
    """Keeps the newest authentic plans for one node; see the module doc for the checks."""

    def __init__(self, cfg: NodeConfig, clock: Callable[[], float] = time.time):
        """clock: Unix seconds, for the signing check of a new stream's first timestamp."""
        self.cfg = cfg
        self.verifier = SigningVerifier(cfg.key, cfg.new_stream_window_s, clock)
        self.stats: Counter = Counter({k: 0 for k in ("datagrams", "frames", "accepted",
                                                      "other_message", "fallbacks", *REJECTIONS)})
        self._plans: dict[tuple[int, int], dict[int, PowerLimits]] = {}
        self._newest: tuple[int, int] | None = None
        self.last_accept_ns: int | None = None
        self._mode: tuple[str, str] | None = None

    # --- receiving ----------------------------------------------------------------------------
    def feed(self, data: bytes, t_ns: int) -> list[NodeEvent]:
        """Process one received datagram (bytes) at receive time t_ns (Unix ns)."""
        self.stats["datagrams"] += 1
        parser = mavlink.MAVLink(None)  # fresh per datagram: a torn datagram cannot spoil the next
        parser.robust_parsing = True
        events = []
        try:
            msgs = parser.parse_buffer(bytes(data)) or []
        except mavlink.MAVError as e:  # robust parsing turns nearly all of it into BAD_DATA
            self.stats["bad_data"] += 1
            return [NodeEvent(t_ns, "reject", {"reason": "bad_data", "error": str(e)})]
        for msg in msgs:
            ev = self._frame(msg, t_ns)
            if ev is not None:
                events.append(ev)
        return events

    def _reject(self, t_ns: int, reason: str, **detail) -> NodeEvent:
        self.stats[reason] += 1
        return NodeEvent(t_ns, "reject", {"reason": reason, **detail})

    def _frame(self, msg, t_ns: int) -> NodeEvent | None:
        if msg.get_type() == "BAD_DATA":
            return self._reject(t_ns, "bad_data")
        self.stats["frames"] += 1
        if msg.get_type() != "TUNNEL" or msg.payload_type != PAYLOAD_TYPE_POWER_LIMITS:
            self.stats["other_message"] += 1
            return None
        src = {"sysid": msg.get_srcSystem(), "compid": msg.get_srcComponent()}
        if msg.target_system != self.cfg.sysid:
            # normal on a shared segment: the other nodes' limits. Counted, not logged.
            self.stats["not_for_me"] += 1
            return None
        verdict = self.verifier.verify(bytes(msg.get_msgbuf()))
        if verdict != OK:
            return self._reject(t_ns, _SIGNING_REASON.get(verdict, verdict), **src)
        try:
            lim = PowerLimits.from_tunnel(msg)
        except PowerMsgError as e:
            return self._reject(t_ns, "bad_payload", error=str(e), **src)
        info = {"session": lim.session, "seq": lim.seq, "part": lim.part_index}
        if lim.node_id != self.cfg.node_id:
            return self._reject(t_ns, "not_for_me", node_id=lim.node_id, **info)
        age_s = (t_ns - lim.issue_us * 1000) / 1e9
        if age_s > self.cfg.max_age_s:
            return self._reject(t_ns, "stale", age_s=round(age_s, 3), **info)
        if age_s < -self.cfg.max_age_s:
            return self._reject(t_ns, "from_future", age_s=round(age_s, 3), **info)
        if t_ns >= lim.expiry_ns:
            return self._reject(t_ns, "expired", **info)
        key = lim.plan_key
        if self._newest is not None and key < self._newest:
            return self._reject(t_ns, "out_of_order", newest_seq=self._newest[1], **info)
        parts = self._plans.setdefault(key, {})
        if lim.part_index in parts:
            return self._reject(t_ns, "duplicate", **info)
        parts[lim.part_index] = lim
        self._newest = key
        for old in sorted(self._plans)[:-self.cfg.max_plans]:
            del self._plans[old]
        self.last_accept_ns = t_ns
        self.stats["accepted"] += 1
        return NodeEvent(t_ns, "accept", {**info, "first_step": lim.first_step,
                                          "n_levels": len(lim.codes), "age_s": round(age_s, 4)})

    # --- using ---------------------------------------------------------------------------------
    def state(self, t_ns: int) -> PowerState:
        """The power to transmit at most at time t_ns (Unix ns) and why."""
        safe = self.cfg.safe_min_w
        if self.last_accept_ns is None:
            return PowerState(safe, FALLBACK, "no_limits")
        if t_ns - self.last_accept_ns > self.cfg.quiet_s * 1e9:
            return PowerState(safe, FALLBACK, "cu_quiet")
        for key in sorted(self._plans, reverse=True):
            for lim in self._plans[key].values():
                level = lim.level_at(t_ns)
                if level is not None:
                    return PowerState(level, ACTIVE, "plan", key[1])
        return PowerState(safe, FALLBACK, "expired")

    def power_w(self, t_ns: int) -> float:
        return self.state(t_ns).power_w

    def poll(self, t_ns: int) -> list[NodeEvent]:
        """Check the mode at t_ns; returns an `active`/`fallback` event when it changed."""
        st = self.state(t_ns)
        mode = (st.mode, st.reason)
        if mode == self._mode:
            return []
        self._mode = mode
        if st.mode == FALLBACK:
            self.stats["fallbacks"] += 1
        since = None if self.last_accept_ns is None else round((t_ns - self.last_accept_ns) / 1e9, 4)
        return [NodeEvent(t_ns, st.mode, {"reason": st.reason, "power_w": st.power_w,
                                          "since_last_accept_s": since, "seq": st.seq})]
