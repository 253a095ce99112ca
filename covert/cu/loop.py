"""The central unit: one tick of DESIGN.md's data flow, the same code path live and in replay.

Each tick, for the datagrams a source received since the last one (times on the source's clock):
decode (link.codec.Decoder) -> radar model (tracking.radar) -> tracker step (tracking.tracker)
-> forecast (predict.selector) -> allocate (covert.power / covert.adaptive) -> publish
(covert.cu.publish.PowerPublisher) -> a `Tick` record that `covert.cu.driver.run_loop` hands to every sink.

The tick has three halves, named by what they make: `track()` -> `Tracked` (decode, radar,
tracker), `forecast_batch()` -> `Forecasts` (one model call for many ticks in a replay), and
`allocate_and_publish()` -> `Tick`s. `tick()` is the three for one tick; `tick_many()` the three
for a batch.

A changing swarm: the predictor is chosen per tick for the number L of tracked UAVs by
`predict.selector.PredictorSelector`. A learned predictor serves L only where there is a
checkpoint for that L and the dims, and only for tracks it accepts; otherwise the documented
fallback (`CUConfig.fallback_predictor`, default the constant-turn baseline `ct`) serves that
tick. That is the one fallback path: `Tick.predictor` (and `/forecast`'s "predictor") names the
fallback, `/cu/stats` counts `fallbacks` (every tick it served) and `predict_errors` (those where
the model refused the tracks).

Allocator verbs. The allocator has `allocate(forecast, nodes) -> PowerPlan` (covert.power.Allocator),
called on the ticks with a forecast. Two optional verbs, looked up on the allocator object every tick:
- `observe(t_ns, tracks)`: called every tick, before allocating, with the tick's TrackSet (an
  allocator that learns from the tracks, e.g. the error it sees, gets every tick);
- `allocate_tick(t_ns, tracks, forecast, nodes) -> PowerPlan | None`: when present it is called
  every tick INSTEAD of `allocate`, also when `forecast` is None (no UAV tracked, no predictor):
  a fail-safe allocator decides the plan of every tick itself.

Stops: a publish failure with `publish_on_error` "stop" raises covert.cu.commands.RunStopped
right after that tick has been handed out (so it is still recorded); nothing later is allocated
or published.

`covert.cu.driver.run_loop` drives a CentralUnit from a source into sinks (live, batched, or
pipelined over two processes for a replay). (~450 lines, over the ~400 guide: the stage
Protocols, the records the halves pass on, and the halves themselves read best side by side.)
"""
from __future__ import annotations

import time
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import Protocol

from covert.adaptive import AdaptiveAllocator
from covert.cu.commands import RunStopped
from covert.cu.config import CUConfig
from covert.cu.geonodes import GeoNodes
from covert.cu.margins import load_margin
from covert.cu.publish import PowerPublisher, PublishError
from covert.cu.sinks import LogRec, tick_records
from covert.failsafe import FailSafeAllocator, tick_allocator
from covert.online import OnlineAdaptiveAllocator
from covert.power import FixedLambdaAllocator
from covert.types import Nodes, PowerPlan
from link.codec import Decoder
from link.connection import Datagram
from link.geodesy import Origin
from link.types import PositionReport
from predict.base import Window, empty_forecast
from predict.selector import PredictorSelector
from predict.types import Forecast
from tracking.radar import RadarConfig, RadarModel
from tracking.tracker import KalmanTracker, TrackerConfig
from tracking.types import TrackSet

__all__ = ["Allocator", "CentralUnit", "Forecasts", "Publisher", "Radar", "RunStopped", "Tick", "Tracked", "Tracker"]


class Radar(Protocol):
    """The radar stand-in between the receiver and the tracker (tracking.radar.RadarModel)."""

    def observe(self, t_ns: int, reports) -> list[PositionReport]: ...


class Tracker(Protocol):
    """The tracker (tracking.tracker.KalmanTracker): one step per tick; `stats` its counters."""

    stats: Counter

    def step(self, t_ns: int, reports) -> TrackSet: ...


class Allocator(Protocol):
    """The power allocator (covert.power.FixedLambdaAllocator, covert.adaptive.AdaptiveAllocator).
    Optional verbs `observe` and `allocate_tick`: see the module docstring."""

    def allocate(self, forecast: Forecast, nodes: Nodes) -> PowerPlan: ...


class Publisher(Protocol):
    """Sends a plan to the ground nodes (covert.cu.publish.PowerPublisher); returns the frames sent.
    Raises PublishError only when configured to stop on a failed send."""

    stats: Counter

    def publish(self, plan: PowerPlan) -> Iterable[bytes]: ...

    def close(self) -> None: ...


@dataclass(frozen=True, eq=False)
class Tick:
    """Everything one tick saw and made. t_ns: tick time (source clock, int ns).

    datagrams: link.connection.Datagram received this tick; reports: decoded PositionReports;
    observed: what the radar model passed to the tracker; truth: simulation truth dicts (may be
    empty); tracks: the tracker's TrackSet; forecast: Forecast | None; plan: PowerPlan | None;
    out_frames: bytes sent to the ground nodes; stats: the `/cu/stats` dict; predictor: the name
    that served the forecast (None: no forecast this tick). origin: the effective site origin
    (None until the vehicles have given it, with origin "auto"), origin_source how it was found
    ("configured", "home_position", "gps_global_origin", "first_fix"); notices: what this tick
    has to say to the operator (one line each; run_loop hands them to `on_notice`).
    """

    t_ns: int
    index: int
    datagrams: tuple[Datagram, ...]
    reports: tuple[PositionReport, ...]
    observed: tuple[PositionReport, ...]
    truth: tuple[dict, ...]
    tracks: TrackSet
    forecast: Forecast | None
    plan: PowerPlan | None
    out_frames: tuple[bytes, ...]
    stats: dict
    predictor: str | None
    origin: Origin | None = None
    origin_source: str | None = None
    notices: tuple[str, ...] = ()

    @cached_property
    def records(self) -> list[LogRec]:
        """The tick as log records, built once and shared by every sink (see covert.cu.sinks)."""
        return tick_records(self)


@dataclass(eq=False)
class Tracked:
    """What `track()` made of one tick (decode, radar, tracker): `stage_counters` are the decoder's,
    radar's and tracker's counters right after it, `track_s` its duration (s), `lat` the
    latencies so far (ms)."""

    t_ns: int
    datagrams: tuple[Datagram, ...]
    truth: tuple[dict, ...]
    reports: tuple[PositionReport, ...]
    observed: tuple[PositionReport, ...]
    tracks: TrackSet
    lat: dict[str, float]
    stage_counters: dict[str, int]
    track_s: float
    origin: Origin | None = None
    origin_source: str | None = None
    first_fix: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class Forecasts:
    """What `forecast_batch()` made of some `Tracked` ticks: per tick (forecast, label) (None, None
    where there is no predictor), the indices where the model refused and the fallback served,
    and each tick's share of the time (ms). Pickled across the pipelined replay's pipe."""

    results: list[tuple[Forecast | None, str | None]]
    refused: frozenset[int] = frozenset()
    share_ms: float = 0.0
    fallback: frozenset[int] = field(default_factory=frozenset)  # every index the fallback served


class CentralUnit:
    """Composes the stages. Build with `CentralUnit.from_config(cfg, nodes)`; push with `tick()`.

    radar: None passes reports through; predictors: None makes no forecasts; allocator or nodes
    None: no plans; publisher None: nothing is sent. `decoder` defaults to
    `link.codec.Decoder(cfg.origin_obj)` (origin None for "auto": found from the stream).
    nodes: Nodes in ENU, or GeoNodes (lat/lon), placed as `self.nodes` once the origin is known.
    An explicit origin farther than FAR_ORIGIN_M from the first valid fix is warned about loudly.
    """

    FAR_ORIGIN_M = 50_000.0

    def __init__(self, cfg: CUConfig, nodes: Nodes | GeoNodes | None = None, *, tracker: Tracker,
                 decoder: Decoder | None = None, radar: Radar | None = None,
                 predictors: PredictorSelector | None = None, allocator: Allocator | None = None,
                 publisher: Publisher | None = None):
        self.cfg = cfg
        self.geo_nodes = nodes if isinstance(nodes, GeoNodes) else None
        self.nodes: Nodes | None = None if isinstance(nodes, GeoNodes) else nodes
        self.decoder = decoder or Decoder(cfg.origin_obj, center_m=cfg.area_m / 2)
        self.origin: Origin | None = None
        self.origin_source: str | None = None
        self._fix_checked = False
        self.radar, self.tracker, self.predictors = radar, tracker, predictors
        self.allocator, self.publisher = allocator, publisher
        self.counters: Counter = Counter(ticks=0, datagrams=0, positions=0, observed=0, forecasts=0, plans=0,
                                         out_frames=0, predict_errors=0, fallbacks=0, publish_errors=0, publish_dropped=0,
                                         sink_errors=0)
        self.predictor_ticks: Counter = Counter()
        self._k = 0
        self._last_start: float | None = None
        self._counter_names: dict[tuple[str, str], str] = {}
        self._slow_said = False  # the allocator's cost was said (once, in a notice)

    @classmethod
    def from_config(cls, cfg: CUConfig, nodes: Nodes | GeoNodes | None = None,
                    publisher: Publisher | None = None) -> CentralUnit:
        """Every stage, configured from `cfg`. `nodes`: covert.types.Nodes (None: no allocation)."""
        radar = RadarModel(RadarConfig(sigma_m=cfg.radar_sigma_m, p_detect=cfg.radar_p_detect, seed=cfg.radar_seed))
        tracker = KalmanTracker(TrackerConfig(sigma_m=max(cfg.radar_sigma_m, 0.5)))
        if cfg.predictor not in ("cv", "ct", "oracle"):  # a learned model: torch is in use (imported only then)
            import torch
            # a tiny model per tick: more threads only add hand-off latency (and the CPU is shared)
            torch.set_num_threads(int(cfg.torch_threads))
        predictors = PredictorSelector(cfg.predictor, cfg.dims, cfg.fallback_predictor, checkpoints=cfg.checkpoints)
        allocator: Allocator | None = None
        if nodes is not None:
            if cfg.allocator == "fixed":
                allocator = FixedLambdaAllocator(cfg.lambda_, cfg.p_max_w, cfg.p_det_w, cfg.eta)
            else:
                margin = load_margin(cfg.margin_file, dt_s=cfg.dt_s, horizon_steps=cfg.horizon_steps,
                                     vmax_m_s=cfg.vmax_m_s, swarm_kinematics=cfg.swarm_kinematics)
                if cfg.allocator == "adaptive-online":
                    allocator = OnlineAdaptiveAllocator(margin=margin, p_max_w=cfg.p_max_w, p_det_w=cfg.p_det_w,
                                                        eta=cfg.eta, floor=cfg.margin_floor)
                else:
                    allocator = AdaptiveAllocator(margin=margin, p_max_w=cfg.p_max_w, p_det_w=cfg.p_det_w, eta=cfg.eta)
            if cfg.failsafe:
                allocator = FailSafeAllocator(allocator, vmax_m_s=cfg.vmax_m_s, forget_s=cfg.forget_s,
                                              expect_uavs=cfg.expect_uavs, horizon_steps=cfg.horizon_steps,
                                              dt_s=cfg.dt_s, reach_floor=not cfg.swarm_kinematics)
        if publisher is None and cfg.publish:
            key = cfg.signing_key()
            on_error = "raise" if cfg.publish_on_error == "stop" else "continue"
            publisher = PowerPublisher(cfg.publish, key, on_error=on_error)
        return cls(cfg, nodes, radar=radar, tracker=tracker, predictors=predictors, allocator=allocator,
                   publisher=publisher)

    # -- the whole tick ---------------------------------------------------------------------------

    def tick(self, t_ns: int, datagrams, truth=()) -> Tick:
        """Run one tick at source time t_ns (int ns) over the datagrams received since the last."""
        tracked = [self.track(t_ns, datagrams, truth)]  # a batch of one: the same code path as tick_many
        ticks = self.allocate_and_publish(tracked, self.forecast_batch(tracked))
        tick = next(ticks)
        next(ticks, None)  # raises RunStopped (with this tick) if its publish stopped the run
        return tick

    def tick_many(self, items) -> list[Tick]:
        """Replay's batched form of `tick`: items [(t_ns, datagrams, truth)] in time order.

        Every stage runs tick by tick as in `tick` (the tracker, each predictor's history, the
        allocator, the publisher, in the same order) except the forecast model, which is called
        once for all the ticks that share a predictor. The results are the live ones within float
        rounding (a float32 model rounds a batch differently from one window: ~1e-7 relative,
        ~0.2 mm at 10 s); `/cu/stats` predict_ms is then each tick's share of the batched call and
        `batched` says how many shared it. A RunStopped carries the tick that stopped the run (the
        ticks before it are lost to the caller: run_loop consumes `allocate_and_publish` instead)."""
        tracked = [self.track(t, d, tr) for t, d, tr in items]
        return list(self.allocate_and_publish(tracked, self.forecast_batch(tracked)))

    # -- the three halves -------------------------------------------------------------------------

    def track(self, t_ns: int, datagrams, truth=()) -> Tracked:
        """Decode, radar model, tracker step; with the stages' counters as they are after it."""
        lat: dict[str, float] = {}
        t_start = c = time.perf_counter()
        if self._last_start is not None:  # wall time since the last tick began: receive, record, everything
            lat["gap_ms"] = round((t_start - self._last_start) * 1e3, 4)
        self._last_start = t_start

        def lap(name: str) -> None:
            nonlocal c
            now = time.perf_counter()
            lat[name] = round((now - c) * 1e3, 4)
            c = now

        reports: list[PositionReport] = []
        for d in datagrams:
            reports.extend(self.decoder.feed(d.data, d.t_ns, d.sender))
        lap("decode_ms")
        observed = self.radar.observe(t_ns, reports) if self.radar is not None else reports
        lap("radar_ms")
        tracks = self.tracker.step(t_ns, observed)
        lap("track_ms")
        names = self._counter_names  # "<stage>_<counter>", made once per counter (also one string
        counters = {}                # object per name: a pipelined replay pickles them once per batch)
        for prefix, stage in (("decoder", self.decoder), ("radar", self.radar), ("tracker", self.tracker)):
            st = getattr(stage, "stats", None)
            if isinstance(st, dict):
                for k_, v in st.items():
                    name = names.get((prefix, k_))
                    if name is None:
                        name = names[(prefix, k_)] = f"{prefix}_{k_}"
                    counters[name] = int(v)
        dec = self.decoder
        return Tracked(int(t_ns), tuple(datagrams), tuple(truth), tuple(reports), tuple(observed), tracks, lat,
                       counters, time.perf_counter() - t_start, dec.origin, dec.origin_source,
                       getattr(dec, "first_fix", None))

    def forecast_batch(self, tracked: list[Tracked]) -> Forecasts:
        """The forecasts of these ticks, in order. Each predictor's history is taken tick by tick
        (`window`), then one model call per (predictor, L) group (`forecast_windows`). A model that
        refuses a group is asked again window by window, and the fallback serves exactly the
        ticks it refuses, as `tick` would have. In a pipelined replay this runs in the tracking
        process (see covert.cu.driver.run_loop) and the result travels with the Tracked ticks."""
        c = time.perf_counter()
        n = len(tracked)
        if self.predictors is None:
            return Forecasts([(None, None)] * n)
        H, dt = self.cfg.horizon_steps, self.cfg.dt_s
        sel = self.predictors
        results: list[tuple[Forecast | None, str | None]] = [(None, None)] * n
        refused: set[int] = set()
        groups: dict[int, tuple] = {}  # id(predictor) -> (predictor, label, [(index, window)])
        for i, tr in enumerate(tracked):
            L = len(tr.tracks.tracks)
            pred, label = sel.get(L)
            try:
                w = pred.window(tr.tracks, horizon_steps=H, dt_s=dt)
            except ValueError:
                if label == sel.fallback:
                    raise
                refused.add(i)
                continue
            if w is None:  # no UAV tracked: an empty forecast, no model call
                results[i] = (empty_forecast(tr.tracks.t_ns, label, dt, H), label)
                continue
            groups.setdefault(id(pred), (pred, label, []))[2].append((i, w))
        for pred, label, members in groups.values():
            for i, fc in self._forecast_group(pred, label, members):
                if fc is None:
                    refused.add(i)
                else:
                    results[i] = (fc, label)
        for i in sorted(refused):  # in tick order: the fallback's own history advances as in `tick`
            results[i] = self._fallback(tracked[i].tracks)
        served = frozenset(i for i, (_, label) in enumerate(results) if label == sel.fallback)
        return Forecasts(results, frozenset(refused), round((time.perf_counter() - c) * 1e3 / max(1, n), 4), served)

    def allocate_and_publish(self, tracked: list[Tracked], forecasts: Forecasts) -> Iterator[Tick]:
        """Allocate, publish, count and make the Tick of each tracked tick with its forecast from
        `forecast_batch`, one at a time. A generator: when a publish fails with publish_on_error
        "stop", it yields that tick (so the caller records it) and then raises RunStopped on the
        next step; nothing later is allocated or published."""
        for i, (tr, (forecast, label)) in enumerate(zip(tracked, forecasts.results)):
            tr.lat["predict_ms"] = forecasts.share_ms
            self.counters["predict_errors"] += i in forecasts.refused  # counted tick by tick, as `tick` does
            self.counters["fallbacks"] += i in forecasts.fallback
            tick, stop = self._allocate_publish_one(tr, forecast, label, batched=len(tracked))
            yield tick
            if stop is not None:
                raise RunStopped(stop, tick)

    # -- helpers ----------------------------------------------------------------------------------

    def _forecast_group(self, pred, label: str, members: list[tuple[int, Window]]):
        """(index, Forecast | None if refused) for windows of one predictor."""
        H, dt = self.cfg.horizon_steps, self.cfg.dt_s
        try:
            return list(zip([i for i, _ in members], pred.forecast_windows([w for _, w in members], H, dt)))
        except ValueError:
            if self.predictors is None or label == self.predictors.fallback:
                raise
        if len(members) == 1:
            return [(members[0][0], None)]
        out = []
        for i, w in members:  # the batch was refused: which ticks does the model refuse on their own?
            try:
                out.append((i, pred.forecast_windows([w], H, dt)[0]))
            except ValueError:
                out.append((i, None))
        return out

    def _fallback(self, tracks: TrackSet) -> tuple[Forecast, str]:
        """The fallback's forecast for a tick the model refused."""
        assert self.predictors is not None
        pred, label = self.predictors.fallback_for(len(tracks.tracks))
        fc = pred.forecast(tracks, horizon_steps=self.cfg.horizon_steps, dt_s=self.cfg.dt_s)
        if fc.predictor != label:
            fc = replace(fc, predictor=label)
        return fc, label

    def _site(self, tr: Tracked) -> tuple[str, ...]:
        """Take the origin (and place lat/lon nodes) once the decoder knows it; check an explicit
        origin against the first valid fix. Returns the notices this makes."""
        notes = []
        if self.origin is None and tr.origin is not None:
            self.origin, self.origin_source = tr.origin, tr.origin_source
            if self.geo_nodes is not None:
                self.nodes = self.geo_nodes.to_enu(self.origin)
                notes.append(f"covert: {len(self.nodes)} ground nodes given in lat/lon placed about the origin "
                             f"{self.origin}")
        if not self._fix_checked and tr.first_fix is not None and self.origin is not None:
            self._fix_checked = True
            d = ground_distance_m(self.origin, tr.first_fix[0], tr.first_fix[1])
            if self.origin_source == "configured" and d > self.FAR_ORIGIN_M:
                lat, lon = tr.first_fix[0], tr.first_fix[1]
                notes.append(f"covert: WARNING: THE ORIGIN {self.origin} (--origin) LIES {d / 1e3:,.0f} KM FROM THE "
                             f"FIRST VALID FIX ({lat:.6f},{lon:.6f}): tracks and ground nodes are in different "
                             f"places and every plan is meaningless; run without --origin to take it from the "
                             f"vehicle")
        return tuple(notes)

    def _allocate(self, tr: Tracked, forecast: Forecast | None) -> PowerPlan | None:
        if self.allocator is None or self.nodes is None:
            return None
        return tick_allocator(self.allocator, tr.t_ns, tr.tracks, forecast, self.nodes, tr.observed)

    def _allocate_publish_one(self, tr: Tracked, forecast: Forecast | None, label: str | None,
                              batched: int = 1) -> tuple[Tick, str | None]:
        lat = tr.lat
        t_start = c = time.perf_counter()
        notices = self._site(tr)
        plan = self._allocate(tr, forecast)
        now = time.perf_counter()
        lat["allocate_ms"] = round((now - c) * 1e3, 4)
        c = now
        budget_ms = 500.0 / self.cfg.rate_hz  # half a tick (of source time: a structural cost, not a speedup's)
        if plan is not None and not self._slow_said and lat["allocate_ms"] > budget_ms and self.cfg.allocator != "fixed":
            self._slow_said = True
            notices = (*notices, f"warning: --allocator {self.cfg.allocator} took {lat['allocate_ms']:.0f} ms for "
                       f"{len(tr.tracks.tracks)} UAVs x {len(plan.node)} nodes (more than half a tick): the adaptive "
                       "allocators cost about 0.15-0.5 us per UAV x node per tick on one core for a spread-out swarm, up to "
                       "about 3 us when the UAVs bunch; live, ticks will run late: "
                       "use fewer nodes or --allocator fixed (said once)")
        out: tuple[bytes, ...] = ()
        stop = None
        if plan is not None and self.publisher is not None:
            try:
                out = tuple(self.publisher.publish(plan))
            except PublishError as e:  # publish_on_error "stop": this tick is still recorded, then the run stops
                stop = f"stopped: {e} (--on-publish-error stop)"
            ps = self.publisher.stats
            self.counters["publish_errors"] = int(ps.get("send_errors", 0))
            # a slow subscriber costs itself, not the CU: what its bounded queue dropped (covert.cu.publish)
            self.counters["publish_dropped"] = int(ps.get("queue_dropped", 0) + ps.get("would_block", 0))
        lat["publish_ms"] = round((time.perf_counter() - c) * 1e3, 4)
        lat["total_ms"] = round((tr.track_s + time.perf_counter() - t_start) * 1e3 + lat["predict_ms"], 4)

        k = self._k
        self._k += 1
        cn = self.counters
        cn["ticks"] += 1
        cn["datagrams"] += len(tr.datagrams)
        cn["positions"] += len(tr.reports)
        cn["observed"] += len(tr.observed)
        cn["forecasts"] += forecast is not None
        cn["plans"] += plan is not None
        cn["out_frames"] += len(out)
        if label is not None:
            self.predictor_ticks[label] += 1
        stats = {
            "t_ns": tr.t_ns, "tick": k, "datagrams_tick": len(tr.datagrams), "positions_tick": len(tr.reports),
            "tracks": len(tr.tracks.tracks), "predictor": label,
            "latency_ms": lat, "counters": {**{k_: int(v) for k_, v in cn.items()}, **tr.stage_counters},
        }
        if batched > 1:
            stats["batched"] = int(batched)
        if getattr(self.allocator, "tick_stats", None):  # covert.failsafe: the mode and why
            stats["failsafe"] = self.allocator.tick_stats  # type: ignore[union-attr]
            stats["counters"].update({f"failsafe_{k_}": int(v) for k_, v in self.allocator.stats.items()})  # type: ignore[union-attr]
        margin_record = getattr(self.allocator, "margin_record", None)  # covert.online: `/margin` (covert.cu.sinks)
        if margin_record is not None and (m := margin_record(tr.t_ns)) is not None:
            stats["margin"] = m
        tick = Tick(tr.t_ns, k, tr.datagrams, tr.reports, tr.observed, tr.truth, tr.tracks, forecast, plan, out,
                    stats, label, self.origin, self.origin_source, notices)
        return tick, stop

    def close(self) -> None:
        if self.publisher is not None:
            self.publisher.close()


def ground_distance_m(origin: Origin, lat_deg: float, lon_deg: float) -> float:
    """Great-circle distance (m, haversine on a 6 371 km sphere) from the origin to lat/lon."""
    import math
    p1, p2 = math.radians(origin.lat_deg), math.radians(lat_deg)
    dp, dl = p2 - p1, math.radians(lon_deg - origin.lon_deg)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * 6_371_000.0 * math.asin(min(1.0, math.sqrt(a)))
