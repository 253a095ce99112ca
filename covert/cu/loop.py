"""The central unit: one tick of DESIGN.md's data flow, the same code path live and in replay.

Each tick, for the datagrams a source received since the last one (times on the source's clock):
decode (link.codec.Decoder) -> radar model (tracking.radar) -> tracker step (tracking.tracker)
-> forecast (predict.registry) -> allocate (covert.power / covert.adaptive) -> publish
(covert.cu.publish.PowerPublisher) -> a `Tick` record that the loop hands to every sink.

A changing swarm: the predictor is chosen per tick for the number L of tracked UAVs. A learned
predictor (gkae, ...) serves L only where `predict.registry` has a checkpoint for that L and the
dims; otherwise the documented fallback (`CUConfig.fallback_predictor`, default the constant-turn
baseline `ct`) serves that tick. `Tick.predictor` (and `/forecast`'s "predictor") names which one
served it. Stages that are not built in this checkout are listed in `CentralUnit.missing` and
skipped (their topics are then absent from the log), never faked.
"""
from __future__ import annotations

import dataclasses
import importlib
import multiprocessing
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import numpy as np

from covert.cu.config import CUConfig
from link.codec import Decoder

try:
    from covert.cu.publish import PublishError
except ImportError:  # publishing not built in this checkout: nothing can raise it
    class PublishError(ValueError):
        pass


@dataclass(frozen=True, eq=False)
class Tick:
    """Everything one tick saw and made. t_ns: tick time (source clock, int ns).

    datagrams: link.connection.Datagram received this tick; reports: decoded PositionReports;
    observed: what the radar model passed to the tracker; truth: simulation truth dicts (may be
    empty); tracks: TrackSet | None; forecast: Forecast | None; plan: PowerPlan | None;
    out_frames: bytes sent to the ground nodes; stats: the `/cu/stats` dict; predictor: the name
    that served the forecast (None: no forecast this tick); stop: why the run must stop after
    this tick (a publish failure with publish_on_error "stop"), else None.
    """

    t_ns: int
    index: int
    datagrams: tuple
    reports: tuple
    observed: tuple
    truth: tuple
    tracks: object | None
    forecast: object | None
    plan: object | None
    out_frames: tuple
    stats: dict
    predictor: str | None
    stop: str | None = None

    @cached_property
    def records(self) -> list:
        """The tick as log records, built once and shared by every sink (see covert.cu.sinks)."""
        from covert.cu.sinks import tick_records
        return tick_records(self)


@dataclass(eq=False)
class _Front:
    """What a tick's first half (decode, radar, tracker) made; `stage_counters` are the decoder's,
    radar's and tracker's counters right after it, `front_s` its duration (s)."""

    t_ns: int
    datagrams: tuple
    truth: tuple
    reports: tuple
    observed: tuple
    tracks: object | None
    lat: dict
    stage_counters: dict
    front_s: float


class Sink(Protocol):
    """One verb: consume a tick."""

    def write(self, tick: Tick) -> None: ...


def _optional(module: str, missing: list[str]):
    try:
        return importlib.import_module(module)
    except ImportError as e:
        missing.append(f"{module} ({e})")
        return None


class PredictorSelector:
    """The predictor for L tracked UAVs: `name` where it exists for that L and dims, else `fallback`.

    Instances are cached per (name, L); the name returned with each is what goes in `/forecast`
    and the summary.
    """

    def __init__(self, name: str, dims: int, fallback: str = "ct", registry=None, checkpoints=()):
        self.registry = registry or importlib.import_module("predict.registry")
        if name not in self.registry.NAMES:
            raise ValueError(f"unknown predictor {name!r}; expected one of {', '.join(self.registry.NAMES)}")
        if fallback not in self.registry.PHYSICAL:
            raise ValueError(f"fallback predictor {fallback!r} must work for any L: expected one of "
                             f"{', '.join(self.registry.PHYSICAL)}")
        self.name, self.dims, self.fallback = name, int(dims), fallback
        self._cache: dict[tuple[str, int], object] = {}
        self._choice: dict[int, str] = {}
        self.errors: dict[int, str] = {}  # L -> why the requested predictor could not serve it
        for path in checkpoints:  # extra checkpoints of `name`, each serving its own L
            from predict.checkpoint import load_predictor
            pred = load_predictor(path, dims=self.dims)
            if pred.method != name:
                raise ValueError(f"checkpoint {path} holds {pred.method!r}, not the predictor {name!r}")
            self._cache[(name, pred.n_uavs)] = self._warm(pred, pred.n_uavs)
            self._choice[pred.n_uavs] = name

    def choose(self, n_uavs: int) -> str:
        L = max(1, int(n_uavs))
        if L not in self._choice:  # checkpoints do not appear mid-run: look once per L
            self._choice[L] = self.name if self.name in self.registry.available(L, self.dims) else self.fallback
        return self._choice[L]

    def get(self, n_uavs: int):
        """(predictor, label) for L = n_uavs. A checkpoint that cannot be loaded (corrupt, made for
        other dims) is reported once in `errors` and the fallback serves that L from then on."""
        L = max(1, int(n_uavs))
        name = self.choose(L)
        key = (name, L)
        if key not in self._cache:
            try:
                self._cache[key] = self._warm(self.registry.get_predictor(name, n_uavs=L, dims=self.dims), L)
            except (ValueError, FileNotFoundError) as e:
                if name == self.fallback:
                    raise
                self.errors[L] = f"{name} for L={L}: {e}"
                self._choice[L] = self.fallback
                return self.get(L)
        return self._cache[key], name

    def fallback_for(self, n_uavs: int):
        """(the fallback predictor for L, its name), cached like the others."""
        L = max(1, int(n_uavs))
        key = (self.fallback, L)
        if key not in self._cache:
            self._cache[key] = self.registry.get_predictor(self.fallback, n_uavs=L, dims=self.dims)
        return self._cache[key], self.fallback

    @staticmethod
    def _warm(pred, L: int):
        """One throw-away batch, so the first real tick does not pay torch's first-call set-up."""
        if hasattr(pred, "model"):
            z = np.zeros((1, 8, L, 3))
            z[..., 0] = np.arange(L) * 50.0
            pred.predict_batch(z, z + 1.0, 10)
        return pred


class CentralUnit:
    """Composes the stages. Build with `CentralUnit.from_config(cfg, nodes)`; push with `tick()`.

    Collaborators are passed in (any may be None: that stage is skipped): radar (`observe`),
    tracker (`step`), predictors (a PredictorSelector), allocator (`allocate`), publisher
    (`publish`). `decoder` defaults to `link.codec.Decoder(origin)`.
    """

    def __init__(self, cfg: CUConfig, nodes=None, *, decoder=None, radar=None, tracker=None, predictors=None,
                 allocator=None, publisher=None, missing: Iterable[str] = ()):
        self.cfg = cfg
        self.nodes = nodes
        self.decoder = decoder or Decoder(cfg.origin_obj)
        self.radar, self.tracker, self.predictors = radar, tracker, predictors
        self.allocator, self.publisher = allocator, publisher
        self.missing = list(missing)
        self.counters: Counter = Counter(ticks=0, datagrams=0, positions=0, observed=0, forecasts=0, plans=0,
                                         out_frames=0, predict_errors=0, publish_errors=0, sink_errors=0)
        self.predictor_ticks: Counter = Counter()
        self._k = 0

    @classmethod
    def from_config(cls, cfg: CUConfig, nodes=None, publisher=None) -> CentralUnit:
        """Every stage this checkout has, configured from `cfg`. `nodes`: covert.types.Nodes."""
        missing: list[str] = []
        radar = tracker = predictors = allocator = None
        rmod = _optional("tracking.radar", missing)
        if rmod is not None:
            radar = rmod.RadarModel(rmod.RadarConfig(sigma_m=cfg.radar_sigma_m, p_detect=cfg.radar_p_detect,
                                                     seed=cfg.radar_seed))
        tmod = _optional("tracking.tracker", missing)
        if tmod is not None:
            tcfg = tmod.TrackerConfig(sigma_m=max(cfg.radar_sigma_m, 0.5))
            tracker = tmod.KalmanTracker(tcfg)
        if _optional("predict.registry", missing) is not None:
            if cfg.predictor not in ("cv", "ct", "oracle"):  # a learned model: torch is in use
                import torch
                # a tiny model per tick: more threads only add hand-off latency (and the CPU is shared)
                torch.set_num_threads(int(cfg.torch_threads))
            predictors = PredictorSelector(cfg.predictor, cfg.dims, cfg.fallback_predictor,
                                           checkpoints=cfg.checkpoints)
        if nodes is not None:
            if cfg.allocator == "fixed":
                pmod = _optional("covert.power", missing)
                if pmod is not None:
                    allocator = pmod.FixedLambdaAllocator(cfg.lambda_, cfg.p_max_w, cfg.p_det_w, cfg.eta)
            else:
                amod = _optional("covert.adaptive", missing)
                if amod is not None:
                    margin = amod.Margin.load(cfg.margin_file) if cfg.margin_file else None
                    allocator = amod.AdaptiveAllocator(margin=margin, p_max_w=cfg.p_max_w, p_det_w=cfg.p_det_w,
                                                       eta=cfg.eta)
        if publisher is None and cfg.publish:
            pub = _optional("covert.cu.publish", missing)
            if pub is not None:
                key = None
                if cfg.key:
                    key = importlib.import_module("link.signing").load_key(cfg.key)
                on_error = "raise" if cfg.publish_on_error == "stop" else "continue"
                publisher = pub.PowerPublisher(cfg.publish, key, on_error=on_error)
        return cls(cfg, nodes, radar=radar, tracker=tracker, predictors=predictors, allocator=allocator,
                   publisher=publisher, missing=missing)

    def tick(self, t_ns: int, datagrams, truth=()) -> Tick:
        """Run one tick at source time t_ns (int ns) over the datagrams received since the last."""
        return self.tick_fronts([self._front(t_ns, datagrams, truth)])[0]  # a batch of one: the same code path

    def tick_many(self, items) -> list[Tick]:
        """Replay's batched form of `tick`: items [(t_ns, datagrams, truth)] in time order.

        Every stage runs tick by tick as in `tick` (the tracker, each predictor's history, the
        allocator, the publisher, in the same order) except the forecast model, which is called
        once for all the ticks that share a predictor. The results are the live ones within float
        rounding (a float32 model rounds a batch differently from one window: ~1e-7 relative,
        ~0.2 mm at 10 s); `/cu/stats` predict_ms is then each tick's share of the batched call and
        `batched` says how many shared it."""
        return self.tick_fronts([self._front(t, d, tr) for t, d, tr in items])

    def tick_fronts(self, fronts) -> list[Tick]:
        """The rest of `tick_many` for fronts made by `_front`: forecast, then `back_fronts`."""
        return self.back_fronts(fronts, self.forecast_fronts(fronts))

    def forecast_fronts(self, fronts) -> tuple:
        """The batched forecasts of `tick_many`: (results [(forecast, label)], refused indices,
        each tick's share of the time in ms). In a pipelined replay this runs in the tracking
        process (see run_loop) and the result travels with the fronts."""
        c = time.perf_counter()
        results, refused = [(None, None)] * len(fronts), set()
        if self.predictors is not None:
            results, refused = self._forecast_many([f.tracks for f in fronts])
        return results, refused, round((time.perf_counter() - c) * 1e3 / max(1, len(fronts)), 4)

    def back_fronts(self, fronts, forecasts) -> list[Tick]:
        """Allocate, publish and record each front with its forecast from `forecast_fronts`."""
        results, refused, share = forecasts
        out = []
        for i, (f, (forecast, label)) in enumerate(zip(fronts, results)):
            f.lat["predict_ms"] = share
            self.counters["predict_errors"] += i in refused  # counted tick by tick, as `tick` does
            out.append(self._back(f, forecast, label, batched=len(fronts)))
            if out[-1].stop is not None:  # the run stops after this tick: nothing later is allocated or published
                break
        return out

    def _front(self, t_ns: int, datagrams, truth) -> _Front:
        """Decode, radar model, tracker step; with the stages' counters as they are after it."""
        lat: dict[str, float] = {}
        t_start = c = time.perf_counter()

        def lap(name):
            nonlocal c
            now = time.perf_counter()
            lat[name] = round((now - c) * 1e3, 4)
            c = now

        reports = []
        for d in datagrams:
            reports.extend(self.decoder.feed(d.data, d.t_ns, d.sender))
        lap("decode_ms")
        observed = reports
        if self.radar is not None:
            observed = self.radar.observe(t_ns, reports)
        lap("radar_ms")
        tracks = self.tracker.step(t_ns, observed) if self.tracker is not None else None
        lap("track_ms")
        dec = {f"decoder_{k_}": int(v) for k_, v in self.decoder.stats.items()}
        for prefix, stage in (("radar", self.radar), ("tracker", self.tracker)):
            st = getattr(stage, "stats", None)
            if isinstance(st, dict):
                dec.update({f"{prefix}_{k_}": int(v) for k_, v in st.items()})
        return _Front(int(t_ns), tuple(datagrams), tuple(truth), tuple(reports), tuple(observed), tracks, lat,
                      dec, time.perf_counter() - t_start)

    def _back(self, f: _Front, forecast, label, batched: int = 1) -> Tick:
        """Allocate, publish, count, and make the tick record."""
        lat = f.lat
        t_start = c = time.perf_counter()
        plan = None
        if forecast is not None and self.allocator is not None and self.nodes is not None:
            plan = self.allocator.allocate(forecast, self.nodes)
        now = time.perf_counter()
        lat["allocate_ms"] = round((now - c) * 1e3, 4)
        c = now
        out = ()
        stop = None
        if plan is not None and self.publisher is not None:
            try:
                out = tuple(self.publisher.publish(plan))
            except PublishError as e:  # publish_on_error "stop": this tick is still recorded, then the run stops
                stop = str(e)
            self.counters["publish_errors"] = int(self.publisher.stats.get("send_errors", 0))
        lat["publish_ms"] = round((time.perf_counter() - c) * 1e3, 4)
        lat["total_ms"] = round((f.front_s + time.perf_counter() - t_start) * 1e3 + lat["predict_ms"], 4)

        k = self._k
        self._k += 1
        cn = self.counters
        cn["ticks"] += 1
        cn["datagrams"] += len(f.datagrams)
        cn["positions"] += len(f.reports)
        cn["observed"] += len(f.observed)
        cn["forecasts"] += forecast is not None
        cn["plans"] += plan is not None
        cn["out_frames"] += len(out)
        if label is not None:
            self.predictor_ticks[label] += 1
        tracks = f.tracks
        stats = {
            "t_ns": f.t_ns, "tick": k, "datagrams_tick": len(f.datagrams), "positions_tick": len(f.reports),
            "tracks": 0 if tracks is None else len(tracks.tracks), "predictor": label,
            "latency_ms": lat, "counters": {**{k_: int(v) for k_, v in cn.items()}, **f.stage_counters},
        }
        if batched > 1:
            stats["batched"] = int(batched)
        return Tick(f.t_ns, k, f.datagrams, f.reports, f.observed, f.truth, tracks, forecast,
                    plan, out, stats, label, stop)

    def _fallback(self, tracks):
        """The fallback's forecast for a tick the model refused (counted by back_fronts)."""
        pred, label = self.predictors.fallback_for(len(tracks.tracks))
        fc = pred.forecast(tracks, horizon_steps=self.cfg.horizon_steps, dt_s=self.cfg.dt_s)
        return self._labelled(fc, label)

    @staticmethod
    def _labelled(fc, label):
        if fc.predictor != label and not fc.predictor.startswith(label + ":"):
            fc = dataclasses.replace(fc, predictor=label)
        return fc, fc.predictor  # e.g. "gkae", "ct", or the model's own "gkae:cv_fallback"

    def _forecast_many(self, tracks_list) -> tuple[list, set]:
        """(forecast, label) per TrackSet (None, None where there are no tracks), and the indices
        where the model refused and the fallback served (not yet counted in predict_errors): each
        predictor's history is taken tick by tick, then one model call per (predictor, L) group."""
        H, dt = self.cfg.horizon_steps, self.cfg.dt_s
        results: list = [(None, None)] * len(tracks_list)
        refused: set = set()
        groups: dict[int, tuple] = {}  # id(predictor) -> (predictor, label, [(index, window)])
        for i, tracks in enumerate(tracks_list):
            if tracks is None:
                continue
            pred, label = self.predictors.get(len(tracks.tracks))
            try:
                if not hasattr(pred, "forecast_windows"):  # a predictor with only the one-tick verb
                    results[i] = self._labelled(pred.forecast(tracks, horizon_steps=H, dt_s=dt), label)
                    continue
                w = pred.window(tracks, horizon_steps=H, dt_s=dt)
            except ValueError:
                if label == self.predictors.fallback:
                    raise
                results[i] = self._fallback(tracks)
                refused.add(i)
                continue
            if not isinstance(w, tuple):  # no UAV tracked: an empty forecast, no model call
                results[i] = self._labelled(w, label)
                continue
            groups.setdefault(id(pred), (pred, label, []))[2].append((i, w))
        for pred, label, members in groups.values():
            try:
                fcs = pred.forecast_windows([w for _, w in members], horizon_steps=H, dt_s=dt)
            except ValueError:
                if label == self.predictors.fallback:
                    raise
                for i, _ in members:  # as `tick` would have: the fallback serves each of them, in order
                    results[i] = self._fallback(tracks_list[i])
                    refused.add(i)
                continue
            for (i, _), fc in zip(members, fcs):
                results[i] = self._labelled(fc, label)
        return results, refused

    def close(self) -> None:
        if self.publisher is not None:
            self.publisher.close()


class RunStopped(Exception):
    """A tick asked the run to stop (`Tick.stop`); raised by run_loop after the sinks took that tick."""


def run_loop(source, cu: CentralUnit, sinks=(), progress=None, batch: int = 1, pipeline: bool = False) -> int:
    """Drive `cu` from `source` until the source ends; every tick goes to every sink, in order.
    progress: an optional callable(tick) run after the sinks (e.g. a tqdm update). Returns ticks run.
    Raises RunStopped after a tick whose `stop` is set (that tick is in every sink).

    For a replay only (each tick's output waits for up to `batch` ticks): batch > 1 hands the
    ticks to `CentralUnit.tick_many` `batch` at a time, so the forecast model is called once per
    batch; pipeline=True (with batch > 1, where the OS can fork) also moves the source, decoder,
    radar model, tracker and forecasts to a forked child process (as torch's DataLoader workers
    are) that sends their results over a pipe while this process allocates, publishes and feeds
    the sinks: two cores work on one replay. The results are those of `tick_many` either way."""
    n = 0

    def emit(tick) -> None:
        nonlocal n
        for s in sinks:
            s.write(tick)
        if progress is not None:
            progress(tick)
        n += 1
        if tick.stop is not None:
            raise RunStopped(tick.stop)

    if batch <= 1:
        for st in source.ticks():
            emit(cu.tick(st.t_ns, st.datagrams, st.truth))
        return n
    if pipeline and "fork" in multiprocessing.get_all_start_methods():
        _run_pipelined(source, cu, emit, batch)
        return n
    buf: list = []
    for st in source.ticks():
        buf.append((st.t_ns, st.datagrams, st.truth))
        if len(buf) >= batch:
            for tick in cu.tick_many(buf):
                emit(tick)
            buf = []
    for tick in cu.tick_many(buf) if buf else ():
        emit(tick)
    return n


def _front_worker(source, cu: CentralUnit, batch: int, conn) -> None:
    """The child of a pipelined replay: iterate the source, run each tick's first half (decode,
    radar, tracker) and, `batch` ticks at a time, their forecasts; send ("fronts", fronts,
    forecasts) per batch, then ("end", source stats); ("error", exception) if anything fails."""
    import os
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it finishes the log and stops us
    try:
        buf = []
        for st in source.ticks():
            buf.append(cu._front(st.t_ns, st.datagrams, st.truth))
            if len(buf) >= batch:
                conn.send(("fronts", buf, cu.forecast_fronts(buf)))
                buf = []
        if buf:
            conn.send(("fronts", buf, cu.forecast_fronts(buf)))
        conn.send(("end", {k: int(v) for k, v in (getattr(source, "stats", None) or {}).items()}))
    except BaseException as e:  # noqa: BLE001 -- every failure goes to the parent, which raises it
        try:
            conn.send(("error", e))
        except Exception:  # noqa: BLE001 -- an exception that does not pickle: its text
            conn.send(("error", RuntimeError(f"{type(e).__name__}: {e}")))
    finally:
        conn.close()
        # No interpreter shutdown: the forked copies of the parent's open log and stdout buffers
        # must not be flushed a second time from here.
        os._exit(0)


def _run_pipelined(source, cu: CentralUnit, emit, batch: int) -> None:
    ctx = multiprocessing.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_front_worker, args=(source, cu, batch, send), daemon=True, name="covert-replay-front")
    proc.start()
    send.close()
    try:
        while True:
            try:
                kind, payload, *forecasts = recv.recv()
            except EOFError:
                proc.join(timeout=5)
                raise RuntimeError(f"the replay's tracking process ended without a result (exit code "
                                   f"{proc.exitcode})") from None
            if kind == "fronts":
                for tick in cu.back_fronts(payload, forecasts[0]):
                    emit(tick)
            elif kind == "end":
                st = getattr(source, "stats", None)
                if st is not None:
                    for k, v in payload.items():  # the child iterated the source: its counts, here
                        st[k] = v
                return
            else:
                raise payload
    finally:
        recv.close()
        if proc.is_alive():
            proc.terminate()
        proc.join(timeout=5)
