"""Driving a CentralUnit: `run_loop(source, cu, sinks)` takes every tick of a source through the CU
(covert.cu.loop) to every sink (covert.cu.sinks), with the records that come once (`/origin`,
`/nodes`) before the first tick that knows them. For a replay, ticks can be batched (one model call
per batch) and pipelined: the source, decoder, radar, tracker and forecasts in a forked child
process, allocation, publishing and the sinks here.
"""
from __future__ import annotations

import multiprocessing
from collections.abc import Iterable

from covert.cu.loop import CentralUnit, Forecasts, Tick, Tracked
from covert.cu.sinks import Sink, nodes_record, origin_record

__all__ = ["run_loop"]


def _stderr(text: str) -> None:
    import sys
    print(text, file=sys.stderr, flush=True)


def run_loop(source, cu: CentralUnit, sinks: Iterable[Sink] = (), progress=None, batch: int = 1,
             pipeline: bool = False, on_origin=None, on_notice=None) -> int:
    """Drive `cu` from `source` until the source ends; every tick goes to every sink, in order.
    Before the first tick that knows them, the site origin (`/origin`, then `on_origin(origin,
    source)`) and the CU's ground nodes (`/nodes`) go to every sink, once each. A tick's notices go
    to `on_notice(line)` (default: stderr).
    progress: an optional callable(tick) run after the sinks (e.g. a tqdm update). Returns ticks run.
    RunStopped (a failed publish or log write configured to stop) propagates to the caller; the
    tick whose publish stopped the run went to the sinks first.

    For a replay only (each tick's output waits for up to `batch` ticks): batch > 1 hands the
    ticks to `track` / `forecast_batch` `batch` at a time, so the forecast model is called once per
    batch; pipeline=True (with batch > 1, where the OS can fork) also moves the source, decoder,
    radar model, tracker and forecasts to a forked child process (as torch's DataLoader workers
    are) that sends their results over a pipe while this process allocates, publishes and feeds
    the sinks: two cores work on one replay. The results are those of `tick_many` either way."""
    sinks = list(sinks)
    n = 0
    said = {"origin": False, "nodes": False}
    say = on_notice or _stderr

    def emit(tick: Tick) -> None:
        nonlocal n
        for what in ("origin", "nodes"):
            if said[what] or (tick.origin if what == "origin" else cu.nodes) is None:
                continue
            said[what] = True
            if what == "origin":
                assert tick.origin is not None
                rec = origin_record(tick.origin, tick.origin_source, tick.t_ns - 1)
            else:
                assert cu.nodes is not None
                rec = nodes_record(cu.nodes, tick.t_ns - 1)
            for s in sinks:
                s.put(rec)
            if what == "origin" and on_origin is not None:
                on_origin(tick.origin, tick.origin_source)
        for line in tick.notices:
            say(line)
        for s in sinks:
            s.write(tick)
        if progress is not None:
            progress(tick)
        n += 1

    def run_batch(tracked: list[Tracked], forecasts: Forecasts | None = None) -> None:
        if forecasts is None:
            forecasts = cu.forecast_batch(tracked)
        for tick in cu.allocate_and_publish(tracked, forecasts):
            emit(tick)

    if batch <= 1:
        for st in source.ticks():
            run_batch([cu.track(st.t_ns, st.datagrams, st.truth)])
        return n
    if pipeline and "fork" in multiprocessing.get_all_start_methods():
        _run_pipelined(source, cu, run_batch, batch)
        return n
    buf: list[Tracked] = []
    for st in source.ticks():
        buf.append(cu.track(st.t_ns, st.datagrams, st.truth))
        if len(buf) >= batch:
            run_batch(buf)
            buf = []
    if buf:
        run_batch(buf)
    return n


def _front_worker(source, cu: CentralUnit, batch: int, conn) -> None:
    """The child of a pipelined replay: iterate the source, `track` each tick and, `batch` ticks at
    a time, `forecast_batch` them; send ("tracked", tracked, forecasts) per batch, then ("end",
    source stats); ("error", exception) if anything fails."""
    import os
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it finishes the log and stops us
    try:
        buf = []
        for st in source.ticks():
            buf.append(cu.track(st.t_ns, st.datagrams, st.truth))
            if len(buf) >= batch:
                conn.send(("tracked", buf, cu.forecast_batch(buf)))
                buf = []
        if buf:
            conn.send(("tracked", buf, cu.forecast_batch(buf)))
        conn.send(("end", {k: int(v) for k, v in (getattr(source, "stats", None) or {}).items()}))
    except BaseException as e:  # every failure goes to the parent, which raises it
        try:
            conn.send(("error", e))
        except Exception:  # an exception that does not pickle: its text
            conn.send(("error", RuntimeError(f"{type(e).__name__}: {e}")))
    finally:
        conn.close()
        # No interpreter shutdown: the forked copies of the parent's open log and stdout buffers
        # must not be flushed a second time from here.
        os._exit(0)


def _run_pipelined(source, cu: CentralUnit, run_batch, batch: int) -> None:
    ctx = multiprocessing.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_front_worker, args=(source, cu, batch, send), daemon=True, name="covert-replay-front")
    proc.start()
    send.close()
    try:
        while True:
            try:
                kind, payload, *rest = recv.recv()
            except EOFError:
                proc.join(timeout=5)
                raise RuntimeError(f"the replay's tracking process ended without a result (exit code "
                                   f"{proc.exitcode})") from None
            if kind == "tracked":
                run_batch(payload, rest[0])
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
