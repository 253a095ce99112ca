"""The guard and the CU's plans on recorded real flights: the PX4 ULogs we have, run as `covert run
--source LOG.ulg` runs them, scored against the positions the vehicles logged.

    python bench/real_flights.py [--logs A.ulg,B.ulg] [--margin JSON] [--radar-sigma 5,0] [--keep DIR]

Each log goes through the CU by `covert run --source LOG --log X.mcap` itself (in-process,
default flags: predictor guard, origin from the first fix at the centre of the 500 m area, 25
uniform nodes around it, the radar stand-in σ as given), once with the default allocator (fixed
λ = 0.5) and once with `--allocator adaptive` (its default linear margin, or `--margin`: no
calibrated margin is shipped), and once more adaptive with `--expect-uavs L` (L: the vehicles
in the file; the fail-safe's safe minimum until all are heard). The MCAP log is then read back:

- truth: the logged positions, i.e. every GLOBAL_POSITION_INT the CU received (`/mavlink/in`)
  decoded again on the run's origin (`/origin`), without the radar stand-in's noise, linearly
  interpolated in time;
- ε per lead Δt = 1..k s of the forecast the CU served (`/forecast`, the guard) and of hold (the
  tracked position) and cv (tracked position + tracked velocity · Δt) from the same `/tracks`,
  at every tick whose whole k s lie inside the vehicle's log; ε_mean over Δt = 1..k (3D, m²);
- P_det of every plan (`/power`) over its first k s on the 0.1 s grid (covert.detection) against
  the logged positions of every vehicle (ticks where some vehicle's log ends within k s are not
  scored: where it went next is not known), and the used power fraction;
- the fail-safe's modes per tick (`/cu/stats`: startup, reach, blind, normal).

Also "two logs, two vehicles" (--pair, on by default with two logs): both logs' GPS tracks, each
relative to its own first fix, placed 80 m apart at one site on one clock (vehicle 1 from the
first log, 2 from the second), written as a tlog of GLOBAL_POSITION_INT frames (velocity as
logged, or unknown) and run the same way: L = 2 while both logs last, then 1. It is no longer
than the longer log: nothing honest makes these recordings longer.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import math
import struct
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "ulog"
LOGS = ("sample_log_small.ulg", "sample_logging_tagged_and_default_params.ulg")
DT = 0.1


def run_cu(source: Path, log: Path, extra=()) -> None:
    """`covert run --source SOURCE --log LOG` with the default flags plus `extra`."""
    from covert.cu.cli import main as cli
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        rc = cli(["run", "--source", str(source), "--log", str(log), "--no-plot", "--quiet", *extra])
    if rc not in (0, None):
        raise RuntimeError(f"covert run on {source} exited {rc}: {err.getvalue()[-500:]}")


def read_run(log: Path) -> dict:
    """What the scoring needs from a CU log (read back with the mcap library)."""
    from link.codec import Decoder
    from link.geodesy import Origin
    from link.mcap_io import read_log
    out: dict = {"ticks": [], "truth": {}, "failsafe": {}}
    raw = []
    by_t: dict[int, dict] = {}
    for m in read_log(log):
        d = m.data
        if m.topic == "/origin":
            out["origin"] = Origin(float(d["lat_deg"]), float(d["lon_deg"]), float(d["alt_m"]))
        elif m.topic == "/nodes":
            out["nodes"] = np.asarray(d["p_enu_m"], float)
        elif m.topic == "/mavlink/in":
            raw.append((m.t_ns, m.data, m.sender))
        elif m.topic in ("/tracks", "/forecast", "/power", "/cu/stats"):
            by_t.setdefault(int(d["t_ns"]), {})[m.topic] = d
    dec = Decoder(out["origin"], warn=lambda _t: None)
    for t_ns, data, sender in raw:
        for r in dec.feed(data, t_ns, sender):
            out["truth"].setdefault(int(r.sysid), []).append((r.t_ns * 1e-9, np.asarray(r.p_enu_m, float)))
    out["truth"] = {u: (np.array([t for t, _ in v]), np.stack([p for _, p in v])) for u, v in out["truth"].items()}
    for t_ns in sorted(by_t):
        d = by_t[t_ns]
        mode = (d.get("/cu/stats", {}).get("failsafe") or {}).get("mode", "none")
        out["failsafe"][mode] = out["failsafe"].get(mode, 0) + 1
        out["ticks"].append((t_ns * 1e-9, d))
    return out


def truth_at(truth, uav: int, t):
    """Logged position of `uav` at times t (s), NaN outside its log."""
    ts, p = truth[uav]
    t = np.asarray(t, float)
    res = np.stack([np.interp(t, ts, p[:, a]) for a in range(3)], -1)
    res[(t < ts[0]) | (t > ts[-1])] = np.nan
    return res


def score_forecasts(run: dict, k: int) -> dict:
    """ε per lead (1..k s) of served / hold / cv, and which candidate led the served ticks."""
    lead = np.arange(1, k + 1, dtype=float)
    err: dict[str, list] = {"served": [], "hold": [], "cv": []}
    led: dict[str, int] = {}
    for t, d in run["ticks"]:
        fc, tr = d.get("/forecast"), d.get("/tracks")
        if not fc or not tr or not fc.get("uav"):
            continue
        tracks = {int(x["uav"]): x for x in tr["tracks"]}
        P = np.asarray(fc["p_enu_m"], float)  # (L, H, 3)
        step = np.round(lead / float(fc["dt_s"])).astype(int) - 1
        for i, u in enumerate(fc["uav"]):
            u = int(u)
            if u not in run["truth"] or u not in tracks or step[-1] >= P.shape[1]:
                continue
            truth = truth_at(run["truth"], u, t + lead)
            if np.isnan(truth).any() or t < run["truth"][u][0][0]:
                continue
            p0, v0 = np.asarray(tracks[u]["p_enu_m"], float), np.asarray(tracks[u]["v_enu_m_s"], float)
            for name, f in (("served", P[i, step]), ("hold", np.repeat(p0[None], k, 0)),
                            ("cv", p0[None] + lead[:, None] * v0[None])):
                err[name].append(np.sum((f - truth) ** 2, -1))
            if fc.get("served"):
                led[fc["served"][i]] = led.get(fc["served"][i], 0) + 1
    return {"eps": {n: np.array(v).reshape(-1, k) for n, v in err.items()}, "led": led}


def score_plans(run: dict, k: int) -> dict:
    """P_det over each plan's first k s (0.1 s grid) against every vehicle's logged positions."""
    from covert.detection import detected_run, pdet, power_fraction
    from covert.power import safe_power_w
    H = int(round(k / DT))
    steps = np.arange(1, H + 1) * DT
    det, frac = [], []
    for t, d in run["ticks"]:
        pw = d.get("/power")
        if not pw or pw.get("power_w") is None:
            continue
        tx = np.asarray(pw["power_w"], float)[:, :H]
        uav_p = np.stack([truth_at(run["truth"], u, t + steps) for u in run["truth"]])  # (L, H, 3)
        if np.isnan(uav_p).any() or tx.shape[1] < H:
            continue
        true_w = safe_power_w(run["nodes"], uav_p)
        det.append(bool(detected_run(true_w, tx, DT, 0.1)))
        frac.append(float(power_fraction(tx, true_w).mean()))
    r = pdet(det) if det else None
    return {"n": len(det), "pdet": r, "frac": float(np.mean(frac)) if frac else float("nan")}


def pair_tlog(logs, out: Path, gap_m: float = 80.0) -> Path:
    """The two logs' GPS tracks as vehicles 1 and 2 at one site (see the module docstring)."""
    from link.codec import VEL_UNKNOWN_CM_S, Decoder, encode_global_position_int_fields
    from link.geodesy import EnuFrame, Origin
    from link.ulog import read_ulog
    recs = []
    site = None
    t_first = None
    for n, path in enumerate(logs):
        fr = read_ulog(path)
        dec = Decoder(origin=None, warn=lambda _t: None)
        reps = [r for t_ns, f in fr.frames for r in dec.feed(f, t_ns)]
        if not reps:
            raise ValueError(f"{path}: no usable position")
        own = EnuFrame(Origin(reps[0].lat_deg, reps[0].lon_deg, reps[0].alt_m))
        site = site or EnuFrame(Origin(reps[0].lat_deg, reps[0].lon_deg, reps[0].alt_m))
        t0 = reps[0].t_ns
        t_first = t_first if t_first is not None else t0
        for j, r in enumerate(reps):
            e, nn, u = own.to_enu(r.lat_deg, r.lon_deg, r.alt_m)
            lat, lon, alt = site.to_geodetic(e + (n - 0.5) * gap_m, nn, u)
            v = np.asarray(r.v_enu_m_s, float)
            vx, vy, vz = ((VEL_UNKNOWN_CM_S,) * 3 if not np.isfinite(v).all()
                          else (round(v[1] * 100), round(v[0] * 100), round(-v[2] * 100)))
            t_us = (t_first + (r.t_ns - t0)) // 1000
            recs.append((t_us, encode_global_position_int_fields(
                n + 1, int((r.t_ns - t0) // 1_000_000), round(lat * 1e7), round(lon * 1e7), round(alt * 1e3),
                0, vx, vy, vz, seq=j & 0xFF)))
    recs.sort(key=lambda x: x[0])
    with open(out, "wb") as f:
        for t_us, frame in recs:
            f.write(struct.pack(">Q", int(t_us)) + frame)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", default=",".join(str(DATA / n) for n in LOGS))
    ap.add_argument("--margin", default=None, help="calibrated margin (JSON) for the adaptive run (default: its linear one)")
    ap.add_argument("--radar-sigma", default="5,0", help="radar stand-in σ (m) per setting (default 5 = the CU's default, and 0)")
    ap.add_argument("--no-pair", action="store_true", help="skip the two-logs-as-two-vehicles stream")
    ap.add_argument("--keep", default=None, help="keep the CU logs in this folder")
    args = ap.parse_args()
    import torch
    torch.set_num_threads(1)
    logs = [Path(p) for p in args.logs.split(",") if p]
    folder = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="real_flights_"))
    folder.mkdir(parents=True, exist_ok=True)
    cases = [(p.stem, p) for p in logs]
    if len(logs) == 2 and not args.no_pair:
        cases.append(("both logs as 2 vehicles", pair_tlog(logs, folder / "pair.tlog")))
    adaptive = ["--allocator", "adaptive"] + (["--margin", args.margin] if args.margin else [])
    print("Real recorded flights through `covert run --source` (guard, default flags), scored against the logged "
          "positions.\nε: 3D m², mean over Δt = 1..k s at every tick whose k s lie inside the log; P_det over each "
          "plan's first k s (0.1 s grid).\n")
    print("| log | radar σ | length | UAVs | k | ticks scored | ε served | ε hold | ε cv | served / better trivial "
          "| led by | P_det fixed λ=0.5 (plans) | used power | P_det adaptive | used power "
          "| P_det adaptive, --expect-uavs L | used power | fail-safe ticks (fixed run) |")
    print("|" + "---|" * 18)
    leads = []
    for name, src in cases:
        for sig in [float(x) for x in args.radar_sigma.split(",")]:
            tag = f"{Path(src).stem}_s{sig:g}"
            run_cu(src, folder / f"{tag}_fixed.mcap", ["--radar-sigma", str(sig)])
            run_cu(src, folder / f"{tag}_adaptive.mcap", ["--radar-sigma", str(sig), *adaptive])
            fixed, adapt = read_run(folder / f"{tag}_fixed.mcap"), read_run(folder / f"{tag}_adaptive.mcap")
            n_uav = len(fixed["truth"])
            run_cu(src, folder / f"{tag}_expect.mcap", ["--radar-sigma", str(sig), *adaptive, "--expect-uavs", str(n_uav)])
            expect = read_run(folder / f"{tag}_expect.mcap")
            span = max(ts[-1] for ts, _ in fixed["truth"].values()) - min(ts[0] for ts, _ in fixed["truth"].values())
            k = max(1, int(math.floor(min(ts[-1] - ts[0] for ts, _ in fixed["truth"].values()) / 2)))
            f = score_forecasts(fixed, k)
            e = {n: float(v.mean()) if v.size else float("nan") for n, v in f["eps"].items()}
            pf, pa, pe = score_plans(fixed, k), score_plans(adapt, k), score_plans(expect, k)
            k_max = max(1, int(math.floor(min(ts[-1] - ts[0] for ts, _ in fixed["truth"].values()))) - 1)
            leads.append((name, sig, score_forecasts(fixed, k_max)["eps"], k_max))
            led = ", ".join(f"{n} {c}" for n, c in sorted(f["led"].items(), key=lambda x: -x[1]))
            fs = ", ".join(f"{m} {c}" for m, c in sorted(fixed["failsafe"].items()))

            def _p(r):
                return "n/a" if r["pdet"] is None else f"{r['pdet'].p:.3f} [{r['pdet'].lo:.3f}, {r['pdet'].hi:.3f}] ({r['n']})"
            triv = min(e["hold"], e["cv"])
            ratio = f"{e['served'] / triv:.2f}" if triv >= 0.05 else "n/a (< 0.05 m²)"
            print(f"| {name} | {sig:g} m | {span:.1f} s | {n_uav} | {k} s | {len(f['eps']['served'])} | "
                  f"{e['served']:.2f} | {e['hold']:.2f} | {e['cv']:.2f} | {ratio} | {led} | {_p(pf)} | {pf['frac']:.2f} | "
                  f"{_p(pa)} | {pa['frac']:.2f} | {_p(pe)} | {pe['frac']:.2f} | {fs} |", flush=True)
    print("\nε per lead (3D m²; n: forecasts scored at that lead, every tick whose Δt = 1..k_max s lie inside the log)")
    for name, sig, eps, k_max in leads:
        cells = "  ".join(f"Δt={j + 1}s served {eps['served'][:, j].mean():.2f} hold {eps['hold'][:, j].mean():.2f} "
                          f"cv {eps['cv'][:, j].mean():.2f}" for j in range(k_max)) if len(eps["served"]) else "none"
        print(f"{name}, σ {sig:g} m (n = {len(eps['served'])}): {cells}")
    print(f"\nCU logs in {folder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
