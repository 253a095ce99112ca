"""A reference ground node: receives its power limits, keeps only authentic and fresh ones addressed
to itself, and falls back to a safe minimum power when they run out or the CU goes quiet.

`GroundNode` is pure logic (feed it datagrams with their receive time, ask it for the power to
use at a time); `covert node` (covert/cu/commands/node.py) wraps it around a socket and a log.

Checks on each frame, in this order (the first that fails names the rejection counter):
1. a MAVLink frame with a good CRC (`bad_data` otherwise);
2. a TUNNEL with payload type 0xC0DE (`other_message` otherwise, not an error);
3. target_system is this node's sysid (`not_for_me`: counted but no event, as the other
   nodes' limits on a shared segment are normal traffic);
4. MAVLink2 signature with our key (`unsigned`, `bad_signature`, `malformed`), then a payload
   that decodes (`bad_payload`), then a signing timestamp newer than the last accepted frame of
   that signing stream *and CU session* (`replayed`; `stale_stream` for the first frame of a
   stream more than 60 s older than the node's clock);
5. the payload names this node (`not_for_me`);
6. issued at most `max_age_s` before arrival and not more than that after it (`stale`,
   `from_future`), not already expired (`expired`);
7. within its session, not an older plan than the newest (`out_of_order`) nor a part already
   held (`duplicate`).
Only a frame that passes all of them moves any state: the signing stream's timestamp, the
session's newest plan. An authentic frame rejected later (signed an hour ahead by a CU whose
clock jumped, and so `from_future`) leaves the genuine CU's next frames acceptable.

**Sessions, restarts and replays.** The signing timestamp is kept per (signing stream, session),
the session being the CU's start time in the authenticated payload. A restarted CU has a new
session, so its first frame is accepted (within one plan) even when its clock, and so its
signing timestamps and session number, stepped back. A replay is still rejected: a recorded
frame of a session this node holds is `replayed` (its signing timestamp is not newer), and one
of a session it no longer holds (it keeps the `max_sessions` most recent) or never saw is
older than `max_age_s` unless it was recorded within the last `max_age_s` (`stale`). What the
rule admits: an authentic frame the CU made in the last `max_age_s` and the node never got
(withheld, then delivered) is accepted as a late frame, as it would be without a restart;
its plan is used only until the next plan arrives. A CU restarted within the same second (the
same session number) is accepted as soon as its plans are issued later than the newest held. Not
admitted: a restart whose session number is one the node holds *and* whose plans are issued no
later than that session's newest (the clock stepped back by about the earlier run's length, to
the second): its frames cannot be told from replays of that run and are rejected.

**Plans held.** Every plan accepted in the last `max_age_s` is kept (at most `max_plans`), and
the newest one before that: a node whose clock is behind the CU's by up to `max_age_s` receives
plans whose first step lies in its future, and needs the older plans meanwhile. The power at a
time comes from the most recently received plan with a step for it, clamped to `max_w`.
Fallback reasons: `no_limits` (none accepted yet), `cu_quiet` (none for `quiet_s`), `expired`
(the plans held have run out), `not_started` (the plans held begin after now: this node's clock
is behind the CU's by more than they cover), `missing_part` (the step for now was in a frame
that never arrived).
"""
from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

from covert.power import P_MAX_W
from link.mav import mavlink
from link.power_msg import PAYLOAD_TYPE_POWER_LIMITS, PowerLimits, PowerMsgError, node_sysid
from link.signing import BAD_SIGNATURE, MALFORMED, OK, UNSIGNED, SigningVerifier

ACTIVE = "active"
FALLBACK = "fallback"
REJECTIONS = ("bad_data", "not_for_me", "unsigned", "bad_signature", "replayed", "stale_stream",
              "malformed", "bad_payload", "stale", "from_future", "expired", "out_of_order",
              "duplicate")
FALLBACK_REASONS = ("no_limits", "cu_quiet", "expired", "not_started", "missing_part")
_SIGNING_REASON = {"stale": "stale_stream"}
_NOT_AUTHENTIC = (UNSIGNED, BAD_SIGNATURE, MALFORMED)


def _finite(name: str, v: float, lo: float, lo_ok: bool, unit: str) -> None:
    ok = isinstance(v, (int, float)) and math.isfinite(v) and (v >= lo if lo_ok else v > lo)
    if not ok:
        raise ValueError(f"{name} must be {'>=' if lo_ok else '>'} {lo:g} {unit} and finite, got {v}")


@dataclass(frozen=True)
class NodeConfig:
    """node_id: this node's id, 0..65535 (sysid = sysid_base + id unless `sysid` is given); key:
    32-byte signing key; safe_min_w: power (W) used whenever no valid limit applies; max_w: the
    most this node ever transmits (W; a limit above it is clamped, default the paper's P_max);
    quiet_s: fall back if no limit was accepted for this long (s); max_age_s: largest
    |arrival − issue| accepted (s), i.e. the clock skew plus delay tolerated; new_stream_window_s:
    how old a first signed frame of a stream may be (s); max_plans, max_sessions: hard caps on
    what is held (see the module doc)."""

    node_id: int
    key: bytes = field(repr=False)  # never printed or logged
    sysid: int | None = None
    sysid_base: int = 100
    safe_min_w: float = 0.0
    max_w: float = P_MAX_W
    quiet_s: float = 1.0
    max_age_s: float = 2.0
    new_stream_window_s: float = 60.0
    max_plans: int = 1024
    max_sessions: int = 32

    def __post_init__(self) -> None:
        if isinstance(self.node_id, bool) or not isinstance(self.node_id, int) or not 0 <= self.node_id <= 0xFFFF:
            raise ValueError(f"node id must be an integer in 0..65535, got {self.node_id}")
        _finite("max_w", self.max_w, 0, False, "W")
        _finite("safe_min_w", self.safe_min_w, 0, True, "W")
        if self.safe_min_w > self.max_w:
            raise ValueError(f"safe_min_w {self.safe_min_w} W is above max_w {self.max_w} W")
        _finite("quiet_s", self.quiet_s, 0, False, "s")
        _finite("max_age_s", self.max_age_s, 0, False, "s")
        _finite("new_stream_window_s", self.new_stream_window_s, 0, True, "s")
        for name in ("max_plans", "max_sessions"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {getattr(self, name)!r}")
        if self.sysid is None:
            object.__setattr__(self, "sysid", node_sysid(self.node_id, self.sysid_base))
        elif isinstance(self.sysid, bool) or not isinstance(self.sysid, int) or not 1 <= self.sysid <= 254:
            raise ValueError(f"node sysid must be an integer in 1..254, got {self.sysid}")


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
    (reason one of FALLBACK_REASONS)."""

    power_w: float
    mode: str
    reason: str
    seq: int | None = None
    session: int | None = None


@dataclass
class _Plan:
    parts: dict[int, PowerLimits]
    first_ns: int  # node time its first frame was accepted


@dataclass
class _Session:
    newest_seq: int
    newest_issue_us: int


class GroundNode:
    """Keeps the newest authentic plans for one node; see the module doc for the checks."""

    def __init__(self, cfg: NodeConfig, clock: Callable[[], float] = time.time):
        """clock: Unix seconds, for the signing check of a new stream's first timestamp."""
        self.cfg = cfg
        self.verifier = SigningVerifier(cfg.key, cfg.new_stream_window_s, clock)
        self.stats: Counter = Counter({k: 0 for k in ("datagrams", "frames", "accepted", "other_message",
                                                      "fallbacks", "sessions", "clamped", *REJECTIONS)})
        # insertion order = the order plans were first received: the newest arrival is preferred
        self._plans: dict[tuple[int, int], _Plan] = {}
        self._sessions: dict[int, _Session] = {}  # insertion order = least recently accepted first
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
        lim: PowerLimits | None = None
        error = ""
        try:  # parsing only: nothing is used or stored before the signature is checked below
            lim = PowerLimits.from_tunnel(msg)
        except PowerMsgError as e:
            error = str(e)
        verdict, token = self.verifier.check(bytes(msg.get_msgbuf()), None if lim is None else lim.session)
        if verdict in _NOT_AUTHENTIC:
            return self._reject(t_ns, verdict, **src)
        if lim is None:
            return self._reject(t_ns, "bad_payload", error=error, **src)
        info = {"session": lim.session, "seq": lim.seq, "part": lim.part_index}
        if verdict != OK or token is None:
            return self._reject(t_ns, _SIGNING_REASON.get(verdict, verdict), **src, **info)
        if lim.node_id != self.cfg.node_id:
            return self._reject(t_ns, "not_for_me", node_id=lim.node_id, **info)
        age_s = (t_ns - lim.issue_us * 1000) / 1e9
        if age_s > self.cfg.max_age_s:
            return self._reject(t_ns, "stale", age_s=round(age_s, 3), **info)
        if age_s < -self.cfg.max_age_s:
            return self._reject(t_ns, "from_future", age_s=round(age_s, 3), **info)
        if t_ns >= lim.expiry_ns:
            return self._reject(t_ns, "expired", **info)
        sess = self._sessions.get(lim.session)
        if sess is not None and lim.seq < sess.newest_seq and lim.issue_us <= sess.newest_issue_us:
            return self._reject(t_ns, "out_of_order", newest_seq=sess.newest_seq, **info)
        key = lim.plan_key
        plan = self._plans.get(key)
        if plan is not None:
            held_issue_us = next(iter(plan.parts.values())).issue_us
            if lim.issue_us < held_issue_us:
                return self._reject(t_ns, "out_of_order", newest_seq=sess.newest_seq if sess else None, **info)
            if lim.issue_us > held_issue_us:  # a CU restarted with the same session number, seq again
                del self._plans[key]
                plan = None
            elif lim.part_index in plan.parts:
                return self._reject(t_ns, "duplicate", **info)
        # accepted: only now does any state move
        self.verifier.commit(token)
        new_session = sess is None
        if sess is None:
            self.stats["sessions"] += 1
            sess = _Session(lim.seq, lim.issue_us)
        else:
            del self._sessions[lim.session]  # re-inserted last: the most recently accepted
            if lim.seq >= sess.newest_seq or lim.issue_us > sess.newest_issue_us:
                sess.newest_seq, sess.newest_issue_us = lim.seq, lim.issue_us
        self._sessions[lim.session] = sess
        while len(self._sessions) > self.cfg.max_sessions:
            old = next(iter(self._sessions))
            del self._sessions[old]
            self.verifier.forget(old)
        if plan is None:
            plan = self._plans[key] = _Plan({}, t_ns)
        plan.parts[lim.part_index] = lim
        self._retain(t_ns)
        self.last_accept_ns = t_ns
        self.stats["accepted"] += 1
        detail = {**info, "first_step": lim.first_step, "n_levels": len(lim.codes), "age_s": round(age_s, 4)}
        over = int((lim.power_w > self.cfg.max_w).sum())
        if over:
            self.stats["clamped"] += 1
            detail["clamped_levels"] = over
        if new_session:
            detail["new_session"] = True
        return NodeEvent(t_ns, "accept", detail)

    def _retain(self, t_ns: int) -> None:
        """Keep the plans received in the last max_age_s and the newest one before (module doc)."""
        cut = t_ns - int(self.cfg.max_age_s * 1e9)
        keep, older = [], 0
        for key in reversed(self._plans):
            plan = self._plans[key]
            if t_ns >= next(iter(plan.parts.values())).expiry_ns:
                continue
            if plan.first_ns < cut:
                older += 1
                if older > 1:
                    continue
            keep.append(key)
        keep = keep[: self.cfg.max_plans]
        if len(keep) != len(self._plans):
            self._plans = {k: self._plans[k] for k in reversed(keep)}

    @property
    def plans_held(self) -> int:
        return len(self._plans)

    # --- using ---------------------------------------------------------------------------------
    def state(self, t_ns: int) -> PowerState:
        """The power to transmit at most at time t_ns (Unix ns) and why."""
        safe = self.cfg.safe_min_w
        if self.last_accept_ns is None:
            return PowerState(safe, FALLBACK, "no_limits")
        if t_ns - self.last_accept_ns > self.cfg.quiet_s * 1e9:
            return PowerState(safe, FALLBACK, "cu_quiet")
        early = gap = False
        for key in reversed(self._plans):
            parts = self._plans[key].parts
            for lim in parts.values():
                level = lim.level_at(t_ns)
                if level is not None:
                    return PowerState(min(level, self.cfg.max_w), ACTIVE, "plan", key[1], key[0])
            any_part = next(iter(parts.values()))
            last = parts.get(any_part.part_count - 1)
            if t_ns < any_part.step_start_ns(0):
                early = True
            elif t_ns < any_part.expiry_ns and (last is None or t_ns < last.step_start_ns(last.first_step + len(last.codes))):
                gap = True
        reason = "missing_part" if gap else "not_started" if early else "expired"
        return PowerState(safe, FALLBACK, reason)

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
