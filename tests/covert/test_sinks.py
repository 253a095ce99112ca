"""Sinks: the records of a real tick, the MCAP sink read back by the mcap library, the summary sink
fed the same records, a log on a device that refuses writes (/dev/full) per policy, and /nodes
written by the loop once, before the first tick."""
from __future__ import annotations

import numpy as np
import pytest

from covert.cu.commands import RunStopped
from covert.cu.config import CUConfig
from covert.cu.driver import run_loop
from covert.cu.loop import CentralUnit
from covert.cu.sinks import LogRec, McapSink, SummarySink, round_significant, tick_records
from covert.cu.sources import SourceTick
from covert.cu.summary import SummaryAccumulator
from covert.types import Nodes
from link.codec import encode_global_position_int
from link.connection import Datagram
from link.geodesy import Origin
from link.mcap_io import McapRecorder, read_log
from link.swarm import Swarm, SwarmConfig

T0 = 1_700_000_000_000_000_000


def _ticks(n, uavs=(1, 2, 3)):
    sw = Swarm(SwarmConfig(n_uavs=len(uavs), dims=3), seed=2)
    out = []
    for k in range(n):
        t = T0 + k * 100_000_000
        dgs = tuple(Datagram(t - 1_000_000, encode_global_position_int(s, k * 100, sw.p_m[i], sw.v_m_s[i], Origin()),
                             ("127.0.0.1", 7000 + s)) for i, s in enumerate(uavs))
        truth = {"t_ns": t - 1_000_000, "uav": list(uavs), "p_enu_m": sw.p_m.tolist(), "extra": "dropped"}
        out.append(SourceTick(t, dgs, (truth,)))
        sw.step()
    return out


class _Source:
    def __init__(self, ticks):
        self._t = ticks

    def ticks(self):
        yield from self._t

    def close(self):
        pass


class _Collect:
    """A sink that keeps what it is given (to see what run_loop hands out, and in what order)."""

    def __init__(self):
        self.got: list[tuple[str, object]] = []

    def write(self, tick):
        self.got.append(("tick", tick))

    def put(self, rec):
        self.got.append(("rec", rec))


def _cu():
    cfg = CUConfig(predictor="cv", horizon_steps=10, nodes_n=5, allocator="fixed")  # no /margin topic
    return CentralUnit.from_config(cfg, Nodes.uniform(5, 500.0, seed=1)), cfg


def test_tick_records_are_the_tick_in_log_order():
    cu, _ = _cu()
    st = _ticks(1)[0]
    tick = cu.tick(st.t_ns, st.datagrams, st.truth)
    recs = tick_records(tick)
    topics = [r.topic for r in recs]
    assert topics == ["/mavlink/in"] * 3 + ["/truth"] + [f"/uav/{s}/fix" for s in (1, 2, 3)] + [
        "/tracks", "/forecast", "/power", "/cu/stats"]
    assert [r.payload for r in recs[:3]] == [d.data for d in st.datagrams]
    assert recs[0].sender == ("127.0.0.1", 7001) and recs[0].schema_name is None
    assert "extra" not in recs[3].payload and recs[3].payload["uav"] == [1, 2, 3]
    assert recs[-1].payload is tick.stats and tick.records is tick.records  # built once, shared by every sink


def test_mcap_and_summary_sinks_get_the_same_records_and_nodes_come_first(tmp_path):
    cu, cfg = _cu()
    acc, seen = SummaryAccumulator(cfg.to_dict()), _Collect()
    with McapRecorder(tmp_path / "s.mcap") as rec:
        assert run_loop(_Source(_ticks(12)), cu, [McapSink(rec), SummarySink(acc), seen]) == 12
    kinds = [k for k, _ in seen.got]
    assert kinds == ["rec", "rec"] + ["tick"] * 12  # /origin and /nodes once, just before the first tick
    origin_rec, nodes_rec = seen.got[0][1], seen.got[1][1]
    assert nodes_rec.topic == "/nodes" and nodes_rec.t_ns == seen.got[2][1].t_ns - 1
    # origin "auto": the first valid fix, placed at the centre of the area
    assert origin_rec.topic == "/origin" and origin_rec.payload["source"] == "first_fix"
    assert origin_rec.payload["origin"] == str(cu.origin) == str(seen.got[2][1].origin)
    msgs = list(read_log(tmp_path / "s.mcap", order="file"))
    want = [origin_rec, nodes_rec] + [r for _, t in seen.got[2:] for r in t.records]
    assert [(m.topic, m.t_ns) for m in msgs] == [(r.topic, r.t_ns) for r in want]
    (nodes,) = [m.data for m in msgs if m.topic == "/nodes"]
    assert len(nodes["node"]) == 5
    offline = SummaryAccumulator(cfg.to_dict())  # the summary of the log read back = the live one
    for m in msgs:
        offline.add(m.topic, m.t_ns, m.data)
    assert offline.result() == acc.result() and acc.result()["ticks"] == 12


@pytest.mark.parametrize("policy", ["stop", "continue"])
def test_a_log_on_a_full_device_stops_or_is_dropped_loudly(policy):
    failures, warnings = [], []
    rec = McapRecorder("/dev/full", chunk_size=1024)  # a real device: every write fails with ENOSPC
    sink = McapSink(rec, policy, on_failure=failures.append, warn=warnings.append)
    cu, _ = _cu()
    big = LogRec("/mavlink/in", T0, bytes(4096))
    if policy == "stop":
        with pytest.raises(RunStopped, match=r"^stopped: .*No space left.*--on-log-error stop.*covert recover"):
            for _ in range(4):
                sink.put(big)
    else:
        for _ in range(4):
            sink.put(big)
        st = _ticks(1)[0]
        sink.write(cu.tick(st.t_ns, st.datagrams))  # dropped: nothing more is tried
        assert len(warnings) == 1 and "THE LOG IS NO LONGER BEING WRITTEN" in warnings[0]
    assert len(failures) == 1 and "No space left" in failures[0] and sink.dropped and sink.error
    rec.close()  # never raises for a recorder that already failed


def test_bad_policy_and_rounding():
    with pytest.raises(ValueError, match="expected 'continue' or 'stop'"):
        McapSink(None, "ignore")
    x = np.array([0.0, 1.23456789, -9.87654321e-7, 123456789.0, 20.0, np.inf])
    want = [float(f"{v:.6g}") for v in x]
    assert round_significant(x).tolist() == want
