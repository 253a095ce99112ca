"""Margins that learn online: the adaptive allocator's cylinders follow the stream's own errors.

The CU sees, Δt later, where each UAV really went (its later position reports, or its later fresh
tracks). `OnlineMargin` keeps every plan it was asked to remember (the forecast, the nodes, the
margin shape it was made with; only plans made from confirmed, fresh tracks) and, tick by tick
(`observe(t_ns, tracks, reports=None)`), scores the steps that have come due:

- the shape, per horizon step k and shared by the swarm (shape="window", the default): s_h,k and
  s_z,k are the q-quantile of the last `window` horizontal / vertical errors seen at step k (the
  offline calibration's shape, covert.calibration.error_scales, on the stream's own errors), once
  there are `min_samples`; a step not yet seen enough keeps its prior, widened to the learned step
  below it times the prior's growth from there (the earliest evidence: a step-j error bounds the
  later steps, whose errors are known only later), and the shape never falls with k. The old
  learner, shape="track", moves s_k by online quantile tracking (the P part of a conformal PID
  controller, Angelopoulos et al. 2023): log s_k += η_s · (1{e_k > s_k} − (1 − q)); at q = 0.99 it
  moves too slowly for a 10 s horizon, so α took up the shape's errors and overshot;
- from a calibrated warm start (floor="evidence", the default) the horizontal shape at step k
  stays above c_k × the calibrated one (that shape was calibrated with its α and reach bound: a
  narrower one is covered only by evidence). c_k starts at 1 and stays there until floor_plans
  (100) plans of the evidence have been scored at step k against position reports (the tracks
  alone hide a tracker's lag); then it is the smallest factor at which no plan of the evidence
  (the last floor_window plans come due, and the steps scored so far of the pending ones, a
  just-known detection included) would have scored above α / (1 + floor_margin) at step k: each
  step is also scored at FLOOR_FACTORS times its plan's horizontal shape and at FLOOR_FACTORS_Z
  times its vertical one, so a narrower shape's score is bounded from above (fail safe). c_k falls
  at most floor_rate per refresh and rises at once; step 1 (the reach ball's anchor) and the
  vertical shape keep the calibrated floor. α too, where it stands above (1 + floor_margin) × the
  evidence's largest score (a start-up burst's jumps), falls towards it at floor_rate per refresh
  rather than ACI's lr × target per plan. The evidence here is the ring less two kinds of plan
  (`_kept`): those made while one of their UAVs' tracks was younger than STARTUP_S, once
  floor_plans later plans have come due (a tracker's start-up errors do not recur on its track;
  their detections lifted α at once and held it that long), and the floor(floor_share · n) that
  score highest under the shape in force, detections never among them (one outlier plan no
  longer holds α and the shape up for floor_window plans; floor_share defaults to target / 4). floor="calibrated" is the old rule (the shape never below the calibrated
  one: the recorded copters, 12-20 m RMS at 10 s against its 217 m, never got that power back);
- the truth's own noise is not forecast error (noise_sigmas > 0; off by default): with the
  reports, the truth is the track corrected by the running mean of (report − track), whose noise
  the learner estimates from the mean square of that difference's successive differences over
  ≈ 5 s (sd² = mean (Δd)² / 2: a lag drifting in a turn hardly moves it; σ_m = sd · sqrt(g /
  (2 − g)), g = bias_ewma); errors are shrunk in quadrature by noise_sigmas · σ_m before they enter
  the shape (without reports, 0). The score is left alone: granting the true distance the noise
  hid every detection near a calibrated margin's boundary (11 % of the plans against the truth on
  tuning circles runs);
- asynchronous telemetry (each UAV at its own rate and phase, e.g. 2.7 Hz: its track coasts
  between reports): the running mean of (report − track) lives as long as the track, so the
  truth at a report is not that report's noise (`_truth`), and where (report − track) carries no
  noise the report is the truth (`_gain`: σ = 0, e.g. an autopilot's own positions); a step where
  only some of a plan's UAVs are reported is scored at least at each reported UAV's own score
  (`_score_alone`: the largest own score over the UAVs bounds the plan's), so it counts as
  evidence for them. Before, on four UAVs at 2.7 Hz a step was evidence only where every UAV
  reported at once (the floor never moved), and the truth at each report was the report. The
  plans made from coasting tracks (between a slow stream's reports) are still not learned from:
  LEARN_COASTING = True learns from those the fail-safe judges fresh (its stale_s), three plans
  in four on that stream, so the windows (in plans) span a third of the time and the learner
  narrows faster (with a gain rule since replaced, APM:Copter b at σ 0: P_det 0.9 % -> 1.7 %);
- the scale α, one per swarm, tracks the target quantile of the plans' detection scores, as
  adaptive conformal inference does (Gibbs & Candès 2021): a plan's score α* is the smallest α at
  which none of its nodes is detected (covert.calibration's exact bound, here against the
  positions of the steps seen so far). When a plan's score is known to exceed the α it was made
  with (a detection, known as soon as its step comes due) or the plan has come due in full
  without one (H steps later), log α += η · (err − target), err = 1{α* > α_issued}.

With bounded scores this keeps the long-run share of scored plans detected at the target on any
stream (the quantile-tracking argument: |mean err − target| ≤ (log-range of α + η) / (η · T),
plus a term for the feedback delay of up to H plans; a detection at step k is known k ticks
late, so the plans made meanwhile are already out: a burst; `jump` lifts α at the first known
detection to what that plan needed (at most ×2 per detection), which shortens the bursts but
cannot undo them);
(count="current" compares with the α in force instead: a burst of overlapping plans then counts
once, which holds a weaker rate.) Radii are r_k = α · s_k; warm-started
from an offline calibration (`Margin.load`: α, s = radius / α, its quantile q and reach bound;
its kinematic bound, turn_rad_s, is dropped: it holds for the swarm's vehicles only, covert.adaptive);
from an uncalibrated margin (n_runs 0, e.g. Margin.linear, the CU's default) α starts at
cold_alpha × its α: with no evidence yet about the late steps, the first bursts are the costly ones.

`OnlineAdaptiveAllocator` is the AdaptiveAllocator with such a margin: `observe` feeds it,
`allocate` uses the current margin and remembers the plan, `margin_record(t_ns)` is the `/margin`
record of the tick. The learner's truth is what the CU sees (reports with their noise, tracks
with their lag, both corrected as `_truth` says), not the vehicles' true positions; the bench
(bench/covert_offswarm.py) scores against the true paths. The guarantee is on the learner's own
count; against the truth it holds as far as what the CU sees is right. (About 570 lines: the
scoring, the shape, the evidence floor and α share the pending plans' state, so they stay in one
class.)
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from covert.adaptive import AdaptiveAllocator, Margin
from covert.calibration import _alpha_bound
from covert.power import power_from_distance_w
from covert.types import Nodes, PowerPlan

MARGIN_SCHEMA = {
    "type": "object", "title": "online margin",
    "properties": {"t_ns": {"type": "integer"}, "alpha": {"type": "number"}, "target": {"type": "number"},
                   "radius_h_m": {"type": "array"}, "radius_z_m": {"type": "array"},
                   "scored": {"type": "integer"}, "missed": {"type": "integer"},
                   "miss_rate": {"type": ["number", "null"]}, "pending": {"type": "integer"},
                   "skipped": {"type": "integer"},
                   "floor": {"type": ["number", "null"]}},  # floor="evidence": c at the last step (else null)
    "required": ["t_ns", "alpha", "radius_h_m"],
}


JUMP_MAX_LOG = float(np.log(2.0))  # one detection at most doubles α (one outlier score must not silence a run)
FLOOR_FACTORS = np.geomspace(1.0, 0.05, 6)  # floor="evidence": a plan's steps scored at these factors on its s_h
VERTICAL_FACTORS = FLOOR_FACTORS[1:]  # the vertical factors (FLOOR_FACTORS_Z; empty: off)
FLOOR_FACTORS_Z = VERTICAL_FACTORS  # floor="evidence": and at these on its s_z (its own s_h): a vertical shape
# that narrowed since (a radar-only start-up's wide one) rescales by these, not by the ratio alone (_rescaled).
# On tuning circles seen by radar only: used power 0.437 off, 0.489 on (P_det 0.18 % both); +55 % per tick
LEAD_FROM_S = 1.0  # floor="evidence": the pending plans' steps from this lead on bound their later steps (_lead)
FLOOR_SHARE = 0.25  # floor="evidence": the share of the ring (times target) the floor may leave above (_kept)
STARTUP_S = 5.0  # floor="evidence": a track this young is in its start-up; its plans leave the evidence early (_kept)
EVIDENCE_BLOCK = 5  # floor="evidence": consecutive plans of the evidence taken together (cost; never a lower bound)
LEARN_COASTING = False  # True: also learn from plans made from coasting tracks the fail-safe judged fresh (stale_s)
GAIN_MIN_N = 10  # successive differences of (report − track) before the running mean's gain adapts (_gain)
EXACT_NOISE_FRAC = 0.25  # _gain: below this share of noise in (report − track) the reports are exact
NOISE_EWMA = 0.02  # weight of the newest squared difference in the truth's noise estimate (about 5 s at 10 Hz)


@dataclass(eq=False)
class _Pending:
    t_ns: int
    uav: tuple[int, ...]
    pred: np.ndarray  # (L, H, 3)
    nodes_p: np.ndarray  # (N, 3)
    s_h: np.ndarray  # (H,) the shape the plan was made with
    s_z: np.ndarray
    score: float = 0.0
    alpha: float = 0.0  # the α the plan was made with
    counted: bool = False  # its detection has been counted (it stays to the end for the shape)
    done: set = field(default_factory=set)
    # (H, G) its score at each step scored so far (0: not yet), per h factor, and (H,) which steps were
    # scored against position reports (not the tracks alone); `remember` sizes both
    steps: np.ndarray = field(default_factory=lambda: np.zeros((0, 1)))
    steps_z: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # (H, Gz): per FLOOR_FACTORS_Z on s_z
    young: bool = False  # made while one of its UAVs' tracks was younger than STARTUP_S (_kept)
    seen: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))


def _fresh_positions(tracks, t_ns: int, stale_after_s: float,
                     stale_s: dict[int, float] | None = None, coasting: bool = False) -> dict[int, np.ndarray]:
    """The confirmed tracks updated within their staleness limit: stale_s[uav] where given (a
    rate-aware limit, e.g. covert.failsafe's), else stale_after_s. coasting: also a coasting track
    within a stale_s limit given for it (the fail-safe judged it fresh at that age)."""
    out = {}
    for tr in () if tracks is None else tracks.tracks:
        status = getattr(tr, "status", "confirmed")
        if status == "tentative" or (status == "coasting"
                                     and not (coasting and stale_s is not None and int(tr.uav) in stale_s)):
            continue
        last = int(getattr(tr, "last_update_ns", 0) or 0)
        limit = stale_after_s if stale_s is None else float(stale_s.get(int(tr.uav), stale_after_s))
        if last > 0 and (t_ns - last) * 1e-9 > limit:
            continue
        p = np.asarray(tr.p_enu_m, float).reshape(3)
        if np.all(np.isfinite(p)):
            out[int(tr.uav)] = p
    return out


def _report_positions(reports, t_ns: int, max_age_s: float) -> dict[int, np.ndarray]:
    """The latest position report of each identified UAV received within max_age_s before t_ns,
    carried to t_ns along its own reported velocity (when finite)."""
    out: dict[int, tuple[int, np.ndarray]] = {}
    for r in reports or ():
        sysid, t_r = int(getattr(r, "sysid", 0)), int(getattr(r, "t_ns", 0))
        if sysid < 1 or not 0 <= (t_ns - t_r) * 1e-9 <= max_age_s:
            continue
        p = np.asarray(r.p_enu_m, float).reshape(3)
        v = np.asarray(getattr(r, "v_enu_m_s", np.zeros(3)), float).reshape(3)
        if not np.all(np.isfinite(p)):
            continue
        if np.all(np.isfinite(v)):
            p = p + v * (t_ns - t_r) * 1e-9
        if sysid not in out or t_r >= out[sysid][0]:
            out[sysid] = (t_r, p)
    return {u: p for u, (_, p) in out.items()}


def _between(a: np.ndarray, g: np.ndarray, f: np.ndarray) -> np.ndarray:
    """An upper bound on a score at factor f (<= 1) on one radius from its scores a (..., len(g)) at
    the descending factors g (g[0] = 1): the smaller of the next wider factor's score times g / f
    (homogeneity: the α bound scales as 1 / factor, and falls as the other radius grows) and the next
    narrower one's (the bound falls as a radius grows); below g[-1], g[-1]'s times g[-1] / f."""
    j = np.clip((g > f[..., None]).sum(-1), 1, len(g) - 1)  # g[j - 1] >= f > g[j], or the ends
    a = np.broadcast_to(a, f.shape + a.shape[-1:])
    wide = np.take_along_axis(a, (j - 1)[..., None], axis=-1)[..., 0] * g[j - 1] / f
    narrow = np.take_along_axis(a, j[..., None], axis=-1)[..., 0] * np.maximum(g[j] / f, 1.0)
    return np.minimum(wide, narrow)


class OnlineMargin:
    """The online learner (module docstring). base: the warm start (Margin); target: the plans'
    detection rate to hold; lr: η of log α; lr_shape: η_s of the per-step shape (0: shape fixed);
    quantile: q of the shape (default the base's, at most 0.995, else 0.99); alpha_range: (lo, hi)
    factors on the base α that α stays within; bias_ewma: weight of the newest (report − track)
    offset in its running mean (1: the report itself is the truth); count: a plan is a detection
    when its score exceeds the α it was made with ("issued": the plans' own detection rate is
    held) or the α in force when the score is seen ("current": a burst of overlapping plans that
    all see one surprise counts once; more power, more detections); jump: on a detection, α goes at
    once to at least (1 + jump) × the α the missed plan needed (0: the ACI step alone); shape, window,
    min_samples: the per-step shape (module docstring; "track": the old quantile tracking at lr_shape);
    cold_alpha: α's start factor from an uncalibrated base (n_runs 0, no target); noise_sigmas: how
    many of the truth's estimated noise σ an error is shrunk by before it enters the shape (0, the
    default: none; 2 keeps radar noise out of a narrow margin, but from a calibrated warm start the
    shape then stays at the calibrated one and the noise-driven scores push α up instead: α 36 and
    half the power on tuning circles runs); floor ("evidence" or "calibrated"), floor_plans,
    floor_window, floor_margin, floor_rate, floor_min, alpha_floor, floor_share (None: FLOOR_SHARE ×
    target): the evidence floor from a calibrated warm start (module docstring; no effect from an
    uncalibrated one). lr = 0.05 and
    jump = 0.25 (fourth session), window = 800 and cold_alpha = 1.5 (fifth), floor_plans = 100
    and floor_margin = 0.25 (sixth) were chosen on tuning runs (bench/covert_offswarm.py
    --seed-offset 700), not on the table's runs; so were FLOOR_FACTORS_Z, STARTUP_S = 5 and
    FLOOR_SHARE = 0.25 (seventh). The evidence floor scores each step at the 6 FLOOR_FACTORS and the
    5 FLOOR_FACTORS_Z and re-checks the evidence every 5 scoring ticks: the learner and allocator
    took 16-18 ms per tick on a tuning circles run (L = 4, N = 25; 7-9 ms with the 6 horizontal
    factors alone, sixth session)."""

    def __init__(self, base: Margin, target: float | None = None, lr: float = 0.05, lr_shape: float = 0.02,
                 quantile: float | None = None, alpha_range=(0.05, 50.0),
                 stale_after_s: float = 0.5, bias_ewma: float = 0.2, count: str = "issued",
                 jump: float = 0.25, p_max_w: float = 20.0, p_det_w: float = 1e-6, eta: float = 1.0,
                 shape: str = "window", window: int = 800, min_samples: int = 50, cold_alpha: float = 1.5,
                 noise_sigmas: float = 0.0, exact_limit: int = 1000, floor: str = "evidence",
                 floor_plans: int = 100, floor_window: int = 600, floor_margin: float = 0.25,
                 floor_rate: float = 0.95, floor_min: float = 0.02, alpha_floor: bool = True,
                 floor_share: float | None = None):
        target = base.target if target is None else target
        target = 0.01 if target is None else float(target)
        q = quantile
        if q is None:  # the base's shape quantile; 1.0 (the largest error) cannot be tracked online
            q = 0.99 if base.quantile is None else min(float(base.quantile), 0.995)
        checks = [(0 < target < 1, f"target must be in (0, 1), got {target}"),
                  (lr > 0 and lr_shape >= 0, f"lr must be > 0 and lr_shape >= 0, got {lr}, {lr_shape}"),
                  (0 < q < 1, f"quantile must be in (0, 1), got {q}"),
                  (0 < alpha_range[0] <= 1 <= alpha_range[1], f"alpha_range must hold 1, got {alpha_range}"),
                  (0 < bias_ewma <= 1, f"bias_ewma must be in (0, 1], got {bias_ewma}"),
                  (count in ("issued", "current"), f"count must be 'issued' or 'current', got {count!r}"),
                  (np.isfinite(jump) and jump >= 0, f"jump must be >= 0 (0: off), got {jump}"),
                  (shape in ("window", "track"), f"shape must be 'window' or 'track', got {shape!r}"),
                  (window >= 1 and min_samples >= 1, f"window and min_samples must be >= 1, got {window}, {min_samples}"),
                  (cold_alpha >= 1, f"cold_alpha must be >= 1, got {cold_alpha}"),
                  (np.isfinite(noise_sigmas) and noise_sigmas >= 0, f"noise_sigmas must be >= 0, got {noise_sigmas}"),
                  (floor in ("calibrated", "evidence"), f"floor must be 'calibrated' or 'evidence', got {floor!r}"),
                  (1 <= floor_plans <= floor_window, f"floor_plans must be in [1, floor_window], got {floor_plans}, "
                                                     f"{floor_window}"),
                  (np.isfinite(floor_margin) and floor_margin >= 0, f"floor_margin must be >= 0, got {floor_margin}"),
                  (0 < floor_rate <= 1 and 0 < floor_min <= 1,
                   f"floor_rate and floor_min must be in (0, 1], got {floor_rate}, {floor_min}")]
        floor_share = FLOOR_SHARE * target if floor_share is None else float(floor_share)
        checks.append((np.isfinite(floor_share) and 0 <= floor_share < target,
                       f"floor_share must be in [0, target), got {floor_share}"))
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)
        self.base, self.target, self.lr, self.lr_shape, self.q = base, target, float(lr), float(lr_shape), q
        self.stale_after_s = float(stale_after_s)
        self.power = (p_max_w, p_det_w, eta)
        a0 = float(base.alpha) if base.alpha > 0 else 1.0
        self.calibrated = not (base.n_runs == 0 and base.target is None)
        cold = 1.0 if self.calibrated else float(cold_alpha)  # uncalibrated: start wider
        self.log_alpha = np.log(a0 * cold)
        self.log_range = (np.log(a0 * alpha_range[0]), np.log(a0 * alpha_range[1]))
        self.s_h = np.maximum(base.radius_h_m / a0, 0.01)
        self.s_z = np.maximum(base.radius_z_m / a0, 0.01)
        self._prior = (self.s_h.copy(), self.s_z.copy())
        self.shape, self.window, self.min_samples = shape, int(window), int(min_samples)
        self.noise_sigmas = float(noise_sigmas)
        self.exact_limit = int(exact_limit)  # nodes x UAVs above which a plan's score is the O(L) bound
        H = self.s_h.shape[0]
        self.floor = floor
        self.floor_plans, self.floor_margin = int(floor_plans), float(floor_margin)
        self.floor_rate, self.floor_min = float(floor_rate), float(floor_min)
        self.alpha_floor = bool(alpha_floor)
        self.floor_share = floor_share
        self.c = np.ones(H)  # floor="evidence": per step, the factor on the calibrated shape the shape stays above
        # the horizontal factors on a plan's own shape its steps are also scored at (evidence floor only)
        self._g = FLOOR_FACTORS if self.calibrated and floor == "evidence" else FLOOR_FACTORS[:1]
        self._gz = FLOOR_FACTORS_Z if self.calibrated and floor == "evidence" else FLOOR_FACTORS_Z[:0]
        self._fw = int(floor_window)  # ring of the last floor_window fully scored plans: step scores, shapes
        self._ra = np.zeros((self._fw, H, len(self._g)))
        self._raz = np.zeros((self._fw, H, len(self._gz)))
        self._rsh, self._rsz = np.zeros((self._fw, H)), np.zeros((self._fw, H))
        self._rseen = np.zeros((self._fw, H), bool)  # which of their steps were scored against reports
        self._rdet = np.zeros(self._fw, bool)  # which of them were counted as detections
        self._ryoung = np.zeros(self._fw, bool)  # which were made from tracks in their start-up
        self._rseq = np.zeros(self._fw, np.int64)  # each one's place in the order they came due
        self._young: set[int] = set()
        self._rn = 0
        self._eh = np.full((H, self.window), -np.inf)  # per step, the last `window` errors seen (ring buffers)
        self._ez = np.full((H, self.window), -np.inf)
        self._since = 0  # scoring ticks since the shape was last refreshed
        self._n = np.zeros(H, np.int64)
        self._noise: dict[int, tuple[float, float]] = {}
        self.pending: list[_Pending] = []
        self.scored = 0
        self.missed = 0
        self.skipped = 0  # plans not learned from: made from tracks not yet confirmed, or coasting
        self._trusted: set[int] = set()  # the UAVs whose plans are learned from (see `remember`)
        self.learn_coasting = LEARN_COASTING
        self._bias: dict[int, tuple] = {}  # per UAV: running mean, noise variance, last (report − track)
        self._bias_age: dict[int, float] = {}  # per UAV: its track's age at the last tick the mean was kept
        self.bias_ewma = float(bias_ewma)
        self.count = count
        self.jump = float(jump)

    @property
    def alpha(self) -> float:
        return float(np.exp(self.log_alpha))

    @property
    def miss_rate(self) -> float | None:
        return None if self.scored == 0 else self.missed / self.scored

    def margin(self) -> Margin:
        """The margin to use now."""
        b, a = self.base, self.alpha
        return Margin(b.dt_s, a * self.s_h, a * self.s_z, a, self.target, b.confidence,
                      self.q, b.n_runs, b.predictor, b.v_max_m_s, b.vz_max_m_s)

    def remember(self, forecast, nodes: Nodes) -> None:
        """Keep a plan's forecast for scoring (call when the plan is made with `margin()`). A plan
        made from a track that was not fresh and confirmed at the last `observe` (a start-up or
        coasting track: covert.failsafe covers those with reachable sets) is not learned from."""
        pred = np.asarray(forecast.p_enu_m, float)
        if pred.shape[0] == 0:
            return
        if not set(int(u) for u in forecast.uav) <= self._trusted:
            self.skipped += 1
            return
        w = np.asarray(nodes.p_enu_m, float)
        if self.pending and np.array_equal(self.pending[-1].nodes_p, w):
            w = self.pending[-1].nodes_p  # the same nodes, one array: `observe` groups plans by its identity
        self.pending.append(_Pending(int(forecast.t_ns), tuple(int(u) for u in forecast.uav), pred,
                                     w, self.s_h.copy(), self.s_z.copy(),
                                     alpha=self.alpha, steps=np.zeros((pred.shape[1], len(self._g))),
                                     steps_z=np.zeros((pred.shape[1], len(self._gz))),
                                     young=bool(self._young & set(int(u) for u in forecast.uav)),
                                     seen=np.zeros(pred.shape[1], bool)))

    def _score_group(self, ps: list[_Pending], ks: np.ndarray, truth: dict[int, np.ndarray],
                     reported=()) -> np.ndarray | None:
        """Per plan (all with the same UAVs and nodes), the smallest α of its shape at which none of
        its nodes is detected at its step ks (0-based) against the fresh tracks, (B, G): column j
        with the plan's horizontal shape times self._g[j] (column 0: its own shape); None if none of
        their UAVs is seen. Where some but not all of the plan's UAVs are `reported` (asynchronous
        telemetry: each vehicle at its own rate and phase), the score is at least each reported
        UAV's own one (`_score_alone`), so the step is evidence for those UAVs. Also moves the
        per-step shape by the errors seen."""
        uav = ps[0].uav
        seen = [i for i, u in enumerate(uav) if u in truth]
        if not seen:
            return None
        y = np.stack([truth[uav[i]] for i in seen])  # (l, 3)
        nh, nz = (np.array([self._noise.get(uav[i], (0.0, 0.0))[j] for i in seen]) * self.noise_sigmas for j in (0, 1))
        w = ps[0].nodes_p  # (N, 3)
        b = np.arange(len(ps))
        pred = np.stack([p.pred for p in ps])  # (B, L, H, 3)
        pk = pred[b, :, ks]  # (B, L, 3)
        sh = np.maximum(np.stack([p.s_h for p in ps])[b, ks], 1e-9)[:, None, None]  # (B, 1, 1)
        sz = np.maximum(np.stack([p.s_z for p in ps])[b, ks], 1e-9)[:, None, None]
        if len(w) * len(uav) > self.exact_limit:
            scores = self._score_bound(ps, ks, pred, pk, seen, y, sh, sz)
        else:
            d_true = np.linalg.norm(w[:, None] - y[None], axis=-1).min(axis=1)  # (N,)
            capped = power_from_distance_w(d_true, *self.power) >= self.power[0]
            scores = self._score_exact(ps, ks, pred, pk, w, d_true, capped, sh, sz)
            rep = [i for i in seen if uav[i] in reported]
            if rep and len(rep) < len(uav):
                scores = np.maximum(scores, self._score_alone(ps, ks, pred, pk, w, rep, truth, sh, sz))
        e = pk[:, seen] - y[None]  # (B, l, 3) the seen UAVs' errors, less what the truth's own noise explains
        return self._learn_shape(ks, e, nh, nz, scores)

    def _score_bound(self, ps, ks, pred, pk, seen, y, sh, sz) -> np.ndarray:
        """Many nodes: a conservative bound on each plan's score, O(L) instead of O(N·L). Node n's
        score is min over UAVs of the α its cylinder needs, at most the α that puts its truly nearest
        UAV l* inside its cylinder (then that UAV's worst-case distance is at most the true one):
        max(e_h / s_h, e_z / s_z) of l*'s error (and the same for the reach bound's grown step-1
        cylinder), so the largest of these over the seen UAVs bounds every node's score: fail safe
        (never fewer misses), but looser where no node lines up with the error (ground nodes under
        UAVs at altitude: a median 0.23-0.37 of the bound in tests/covert/test_online.py), so at
        this scale the learner widens more than it must. (B, G + Gz): per factor pair (`_factors`)."""
        fh, fz = self._factors()
        gs, gz = fh[None, None, :], fz[None, None, :]  # (1, 1, G + Gz)
        e = pk[:, seen] - y[None]  # (B, l, 3)
        bound = np.maximum(np.hypot(e[..., 0], e[..., 1])[..., None] / (gs * sh), np.abs(e[..., 2])[..., None] / (gz * sz))
        m = self.base
        if m.v_max_m_s is not None:
            e1 = pred[:, seen, 0] - y[None]  # from the step-1 forecast
            lead = (ks * m.dt_s)[:, None]
            sh1 = np.maximum(np.stack([p.s_h[0] for p in ps]), 1e-9)[:, None, None] * gs
            sz1 = np.maximum(np.stack([p.s_z[0] for p in ps]), 1e-9)[:, None, None] * gz
            reach = np.maximum(np.maximum(np.hypot(e1[..., 0], e1[..., 1]) - m.v_max_m_s * lead, 0.0)[..., None] / sh1,
                               np.maximum(np.abs(e1[..., 2]) - m.vz_max_m_s * lead, 0.0)[..., None] / sz1)
            bound = np.maximum(bound, reach)
        return bound.max(axis=1)

    def _alphas(self, ps, ks, pred, pk, w, d, sh, sz) -> np.ndarray:
        """Per factor pair (`_factors`), plan, node and UAV of pk (B, l, 3; pred (B, l, H, 3) its
        forecasts), the α at which that UAV's cylinder (and, with a reach bound, its grown step-1
        one) comes within the true distance d (N, 1) or (N, l) of the node
        (covert.calibration._alpha_bound): (G + Gz, B, N, l)."""
        diff = pk[:, None] - w[None, :, None]  # (B, N, l, 3)
        rho, zz = np.hypot(diff[..., 0], diff[..., 1]), np.abs(diff[..., 2])
        g, gz = (x[:, None, None, None] for x in self._factors())  # (G + Gz, 1, 1, 1): every factor in one call
        al = _alpha_bound(rho[None], zz[None], g * sh[None], gz * sz[None], d[None, None])
        m = self.base
        if m.v_max_m_s is not None:
            d1 = pred[:, None, :, 0] - w[None, :, None]  # (B, N, l, 3)
            lead = (ks * m.dt_s)[:, None, None]
            rho1 = np.maximum(np.hypot(d1[..., 0], d1[..., 1]) - m.v_max_m_s * lead, 0.0)
            z1 = np.maximum(np.abs(d1[..., 2]) - m.vz_max_m_s * lead, 0.0)
            sh1 = np.maximum(np.stack([p.s_h[0] for p in ps]), 1e-9)[:, None, None]
            sz1 = np.maximum(np.stack([p.s_z[0] for p in ps]), 1e-9)[:, None, None]
            al = np.maximum(al, _alpha_bound(rho1[None], z1[None], g * sh1[None], gz * sz1[None], d[None, None]))
        return al

    def _score_exact(self, ps, ks, pred, pk, w, d_true, capped, sh, sz) -> np.ndarray:
        """Each plan's exact score: the largest over its nodes of the α at which it stops being
        detected (every UAV's cylinder beyond the true nearest distance d_true). (B, G + Gz): its
        shape times each factor pair (`_factors`)."""
        al = self._alphas(ps, ks, pred, pk, w, d_true[:, None], sh, sz)  # (G + Gz, B, N, L)
        return np.where(capped[None, None], 0.0, al.min(axis=3)).max(axis=2).T  # (B, G + Gz)

    def _factors(self) -> tuple[np.ndarray, np.ndarray]:
        """The (horizontal, vertical) factor pairs on a plan's own shape that its steps are scored at:
        FLOOR_FACTORS on s_h (own s_z), then FLOOR_FACTORS_Z on s_z (own s_h). (G + Gz,) each."""
        ones_h, ones_z = np.ones(len(self._gz)), np.ones(len(self._g))
        return np.concatenate([self._g, ones_h]), np.concatenate([ones_z, self._gz])

    def _score_alone(self, ps, ks, pred, pk, w, rep, truth, sh, sz) -> np.ndarray:
        """The largest over the UAVs `rep` (indices into the plan's UAVs) of each one's own score: the
        smallest α at which its cylinder comes within its own true distance of every node (its own
        cap: its own true safe power). At a node whose truly nearest UAV is l*, the plan's score is at
        most l*'s own (l*'s cylinder alone already keeps it safe), so the largest over all UAVs bounds
        the plan's: each UAV's own score, scored when it is reported, is a sample of that bound, while
        a plan's score over some UAVs alone (the others' truth unknown) is not. (B, G + Gz), as
        `_score_exact`."""
        uav = ps[0].uav
        y = np.stack([truth[uav[i]] for i in rep])  # (r, 3)
        d_own = np.linalg.norm(w[:, None] - y[None], axis=-1)  # (N, r)
        capped = power_from_distance_w(d_own, *self.power) >= self.power[0]
        al = self._alphas(ps, ks, pred[:, rep], pk[:, rep], w, d_own, sh, sz)  # (G + Gz, B, N, r)
        return np.where(capped[None, None], 0.0, al).max(axis=(2, 3)).T  # (B, G + Gz)

    def _learn_shape(self, ks, e, nh, nz, scores):
        """Move the per-step shape by the seen UAVs' errors e (B, l, 3); returns `scores`."""
        eh = np.sqrt(np.maximum(e[..., 0] ** 2 + e[..., 1] ** 2 - nh[None] ** 2, 0.0))
        ez = np.sqrt(np.maximum(e[..., 2] ** 2 - nz[None] ** 2, 0.0))
        if self.lr_shape > 0 and self.shape == "window":
            for j, k in enumerate(ks):
                slot = (self._n[k] + np.arange(eh.shape[1])) % self.window
                self._eh[k, slot], self._ez[k, slot] = eh[j], ez[j]
                self._n[k] += eh.shape[1]
        elif self.lr_shape > 0:  # per-step quantile tracking of the seen UAVs' errors (ks are distinct)
            over_h = np.mean(eh > self.s_h[ks][:, None], axis=1)
            over_z = np.mean(ez > self.s_z[ks][:, None], axis=1)
            self.s_h[ks] = np.maximum(0.01, self.s_h[ks] * np.exp(self.lr_shape * (over_h - (1 - self.q))))
            self.s_z[ks] = np.maximum(0.01, self.s_z[ks] * np.exp(self.lr_shape * (over_z - (1 - self.q))))
        return scores

    def _refresh_shape(self) -> None:
        """shape="window": s_k is the q-quantile of the last `window` errors at step k once it has
        `min_samples`; a step without enough yet keeps its prior, widened to the learned step below it
        times the prior's growth from there (evidence only widens the steps not yet seen); then
        non-decreasing in k (an error seen at step j bounds the later steps from below). From a
        calibrated base the learned shape then stays above the calibrated one (floor="calibrated")
        or above the evidence floor (floor="evidence", `_floor_evidence`)."""
        H = self._n.shape[0]
        n = np.minimum(self._n, self.window)
        ok = n >= self.min_samples
        if not ok.any():
            return
        pos = self.window - n + np.maximum(np.ceil(self.q * n).astype(int) - 1, 0)  # empty slots are -inf: first
        for s, buf, prior in ((self.s_h, self._eh, self._prior[0]), (self.s_z, self._ez, self._prior[1])):
            if (n >= self.window).all():  # the steady state: one order statistic for every step
                learned = np.partition(buf, pos[0], axis=1)[:, pos[0]]
            else:
                learned = np.take_along_axis(np.sort(buf, axis=1), np.minimum(pos, self.window - 1)[:, None], 1)[:, 0]
            last = np.maximum.accumulate(np.where(ok, np.arange(H), -1))  # the learned step at or below k
            below = np.maximum(last, 0)
            extra = np.where(last >= 0, learned[below] * prior / prior[below], prior)
            if self.calibrated and self.floor == "calibrated":  # a calibrated shape goes with its α: only widened
                learned = np.maximum(learned, prior)
            s[:] = np.maximum.accumulate(np.maximum(0.01, np.where(ok, learned, np.maximum(prior, extra))))
        if self.calibrated and self.floor == "evidence":
            self._floor_evidence()

    def _floor_evidence(self) -> None:
        """floor="evidence": the horizontal shape (learned above, without the calibrated floor) is
        held at step k at or above c_k × the calibrated one (`self.c`; step 1, which the reach ball
        grows from, and the vertical shape keep the calibrated floor). Every c_k stays 1 until
        `floor_plans` plans of the ring have been scored at step k against position reports (not
        the tracks alone, where a tracker's lag is invisible: on tuning waypoints runs that learner
        went to 2.1 % against the truth); then c_k is the smallest factor (at most floor_rate below
        the last; any higher at once) at which no plan of the evidence (the last floor_window plans
        come due, less the start-up plans already covered and the few highest-scoring ones that
        `_kept` leaves out, and the pending plans' steps scored so far, detected ones included; a
        step not scored, e.g. on a tick without a fresh track, counts 0) would have scored more than
        α / (1 + floor_margin) at step k where the narrowing changes it: narrowing adds no detection to the evidence, with room to spare, so it is coupled
        to α and to the plans' own scores. The shape is then made non-decreasing in k (which only
        widens it), and α (once every step has its evidence), where it is above (1 + floor_margin) × the largest score of the evidence
        under that shape (a start-up burst's jump the stream no longer needs), falls towards it, at
        most floor_rate per refresh (faster than ACI's lr × target per plan; a detection is in the
        evidence as soon as it is known, so it lifts both at once)."""
        free_h = self.s_h.copy()
        ph, pz = self._prior
        self.s_z[:] = np.maximum.accumulate(np.maximum(self.s_z, pz))
        free_h[0] = max(free_h[0], ph[0])
        c = np.ones(ph.shape[0])
        ev: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        az = None
        n = min(self._rn, self._fw)
        known = self._rseen[:n].sum(axis=0) >= self.floor_plans  # (H,) steps with enough evidence
        if known[1:].any():
            pend = [p for p in self.pending if p.done]
            r = self._kept(n, np.maximum.accumulate(np.maximum(free_h, self.c * ph)))  # the ring less its outliers
            ev4 = (np.concatenate([self._ra[r]] + [p.steps[None] for p in pend]),  # (M, H, G)
                  np.concatenate([self._rsh[r]] + [p.s_h[None] for p in pend]),  # (M, H)
                  np.concatenate([self._rsz[r]] + [p.s_z[None] for p in pend]),
                  np.concatenate([self._raz[r]] + [self._steps_z(p)[None] for p in pend]))  # (M, H, Gz)
            if EVIDENCE_BLOCK > 1:  # runs of plans as one: the largest scores and the widest issued shapes
                pad = -len(ev4[0]) % EVIDENCE_BLOCK  # (an upper bound on each plan's rescaled score: fail safe)
                nb = (len(ev4[0]) + pad) // EVIDENCE_BLOCK  # (not -1: FLOOR_FACTORS_Z may be empty)
                ev4 = tuple(np.concatenate([x, np.repeat(x[-1:], pad, axis=0)]).reshape(nb, EVIDENCE_BLOCK, *x.shape[1:])
                           .max(axis=1) for x in ev4)
            ev, az = (ev4[0], ev4[1], ev4[2]), ev4[3]
            grid = np.geomspace(self.floor_min, 1.0, 16)  # (C,) ascending
            ch = np.maximum(np.maximum.accumulate(free_h)[None], grid[:, None] * ph[None])  # (C, H): at step k
            # with c = c_k at most the final shape, max over j <= k of max(free_j, c_j prior_j)
            sc, fh = self._rescaled(*ev, ch, az=az)  # (C, M, H)
            narrower = fh < fh[-1:] * (1 - 1e-9)  # the steps each c narrows
            worst = np.where(narrower, sc, 0.0).max(axis=1)  # (C, H)
            fits = worst <= self.alpha / (1.0 + self.floor_margin)
            c = np.where(fits.any(axis=0), grid[np.argmax(fits, axis=0)], 1.0)
            c = np.where(known, np.maximum(c, self.c * self.floor_rate), 1.0)
            c[0] = 1.0
            c = np.maximum(c, self._lead(pend, free_h, c))
        self.c = c
        self.s_h[:] = np.maximum.accumulate(np.maximum(free_h, c * ph))
        if ev is not None and self.alpha_floor and known.all():
            need = float(self._rescaled(*ev, self.s_h[None], az=az)[0].max()) * (1.0 + self.floor_margin)
            if need < self.alpha:
                la = max(self.log_alpha + np.log(self.floor_rate), np.log(max(need, 1e-12)))
                self.log_alpha = float(np.clip(la, *self.log_range))

    def _kept(self, n: int, s_h: np.ndarray) -> np.ndarray:
        """The ring's plans (of the first n) the evidence floor holds to: all but the start-up plans
        (made while a track of theirs was younger than STARTUP_S, detections too) after which more
        than floor_plans plans have come due, and of the rest the floor(floor_share · m) that score
        highest under the shape s_h (H,) in force, never one counted as a detection (which stays in
        until it leaves the ring). Indices, ascending."""
        idx = np.arange(n)
        idx = idx[~(self._ryoung[:n] & (self._rn - self._rseq[:n] > self.floor_plans))]  # start-ups, once covered
        k = int(self.floor_share * len(idx))
        if k == 0:
            return idx
        n = len(idx)
        per = self._rescaled(self._ra[idx], self._rsh[idx], self._rsz[idx], s_h[None], az=self._raz[idx])[0][0].max(axis=1)
        per = np.where(self._rdet[idx], -np.inf, per)  # detections are never dropped
        drop = np.argpartition(per, n - k)[n - k:]
        drop = drop[np.isfinite(per[drop])]
        return np.setdiff1d(idx, idx[drop])

    def _steps_z(self, p) -> np.ndarray:
        """A pending plan's scores at FLOOR_FACTORS_Z (H, Gz); where it has none, inf (the bound by the
        vertical ratio alone then stands: fail safe)."""
        z = getattr(p, "steps_z", None)  # (a plan-like object of the steps alone has none)
        return np.full((p.steps.shape[0], len(self._gz)), np.inf) if z is None or z.shape[-1] != len(self._gz) else z

    def _lead(self, pend, free_h, c) -> np.ndarray:
        """The floor the pending plans' latest scored steps put on their later, not yet scored ones
        (a regime change, e.g. a copter leaving its hover, shows first in the early steps of the newest
        plans, and at step k only k ticks later): a plan whose step j (from LEAD_FROM_S on) scores x
        under the shape s_j in force is taken to err at k > j as the calibrated shape grows from j,
        so at k it needs c_k ≥ (s_j / prior_j) · x · (1 + floor_margin) / α. (H,)"""
        ph = self._prior[0]
        j0 = max(1, int(round(LEAD_FROM_S / self.base.dt_s)) - 1)
        out = np.zeros(ph.shape[0])
        s = np.maximum.accumulate(np.maximum(free_h, c * ph))
        pend = [p for p in pend if j0 <= max(p.done) - 1 < ph.shape[0] - 1]
        if not pend:
            return out
        js = np.array([max(p.done) - 1 for p in pend])  # 0-based, each plan's latest step scored
        sc, _ = self._rescaled(np.stack([p.steps for p in pend]), np.stack([p.s_h for p in pend]),
                               np.stack([p.s_z for p in pend]), s[None])  # (1, P, H)
        need = (s[js] / ph[js]) * sc[0, np.arange(len(pend)), js] * (1.0 + self.floor_margin) / self.alpha
        np.maximum.at(out, js + 1, need)
        return np.minimum(np.maximum.accumulate(out), 1.0)

    def _rescaled(self, a, sh, sz, ch, az=None):
        """Upper bounds on the evidence's step scores a (M, H, G; issued shapes sh, sz (M, H)) under
        the horizontal shapes ch (C, H) and the vertical shape in force: (C, M, H), and the
        horizontal ratios new / issued (C, M, H). A ratio f between two FLOOR_FACTORS takes the
        smaller of the narrower one's score and the wider one's (g) times g / f; a narrower vertical
        shape scales it up by its ratio (the α bound is homogeneous and falls as either radius grows:
        each is an upper bound, fail safe); with a reach bound, step 1's ratios bound every step's.
        az (M, H, Gz), the scores at FLOOR_FACTORS_Z on s_z (own s_h), given: the same bound the
        other way round (the vertical ratio between two of those, then divided by the horizontal
        ratio where it is below 1) and the smaller of the two, also an upper bound: without it a
        vertical shape that fell 8-fold since a plan was made (radar-only start-ups) multiplied its
        score by 8 and held α and the shape up."""
        fh = ch[:, None] / np.maximum(sh[None], 1e-9)  # (C, M, H)
        fz = np.minimum(self.s_z[None] / np.maximum(sz, 1e-9), 1.0)  # (M, H)
        if self.base.v_max_m_s is not None:  # the reach ball scales with step 1's shape
            fh, fz = np.minimum(fh, fh[..., :1]), np.minimum(fz, fz[:, :1])
        f = np.minimum(fh, 1.0)
        out = _between(a[None], self._g, f) / fz
        if az is not None and az.shape[-1]:
            gz = np.concatenate([[1.0], self._gz])
            a_z = np.maximum.accumulate(np.concatenate([a[..., :1], az], axis=-1), axis=-1)  # narrower never scores less
            out = np.minimum(out, _between(a_z, gz, fz)[None] / f)
        return out, fh

    def _update(self, err: bool, score: float = 0.0) -> None:
        self.scored += 1
        self.missed += int(err)
        la = self.log_alpha + self.lr * (float(err) - self.target)
        if err and self.jump > 0 and score > 0:  # jump at once to what the missed plan needed, and a bit more,
            la = max(la, min(float(np.log(score * (1.0 + self.jump))), self.log_alpha + JUMP_MAX_LOG))  # ≤ ×2
        self.log_alpha = float(np.clip(la, *self.log_range))

    def _truth(self, fresh: dict, reported: dict, ages: dict | None = None) -> dict:
        """Where each UAV is now: its fresh track corrected by the running mean of (report −
        track), which is the tracker's lag plus report noise averaged down (EWMA, `bias_ewma`;
        between a slow stream's reports, the mean as it stood at the last one); the report alone
        for a UAV without a fresh track; the track alone without reports. The running mean lives as
        long as the UAV's track (ages: each track's age_s this tick; a track gone or younger than
        at the last report is a new one, with its own lag), not only while the track is fresh: at
        2.7 Hz a track coasts between reports, and a mean restarted at each report is the noisy
        report itself (5 m σ: the plans scored against it read report noise as forecast error)."""
        out = dict(fresh)
        if ages is not None:
            for u in [u for u in self._bias if u not in ages or ages[u] < self._bias_age.get(u, -1.0)]:
                del self._bias[u]  # a restarted track has its own lag
                self._bias_age.pop(u, None)
            self._bias_age.update({u: a for u, a in ages.items() if u in self._bias or u in reported})
        for u in fresh:
            if u not in reported and u in self._bias and self._bias[u][0] is not None:
                out[u] = fresh[u] + self._bias[u][0]
        self._noise = {}
        for u, y in reported.items():
            if u in fresh:
                b, var, d0, n, dd0, cov = self._bias.get(u, (None, np.zeros(3), None, 0, None, np.zeros(3)))
                d = y - fresh[u]
                g = self.bias_ewma
                if b is None:
                    b = d  # no noise known until a second report
                else:  # the noise from successive differences: a lag that drifts (a turn) is not noise
                    dd = d - d0
                    var, n = var + NOISE_EWMA * (dd ** 2 / 2 - var), n + 1
                    if dd0 is not None:
                        cov = cov + NOISE_EWMA * (dd * dd0 - cov)
                    g = self._gain(var, cov, n)
                    b = b + g * (d - b)
                    dd0 = dd
                self._bias[u] = (b, var, d, n, dd0, cov)
                out[u] = fresh[u] + b
                var_n = var / (1 - (1 - NOISE_EWMA) ** n) if n else var  # the EWMA's start-up bias undone
                sd = np.sqrt(var_n * g / (2 - g))  # the running mean's own noise: the truth's noise here
                self._noise[u] = (float(np.hypot(sd[0], sd[1])), float(sd[2]))
            else:
                out[u] = y
        if ages is None:
            for u in [u for u in self._bias if u not in fresh]:
                del self._bias[u]  # no track ages: a restarted track cannot be told apart
        return out

    def _gain(self, var, cov, n: int) -> float:
        """The running mean's weight: bias_ewma where (report − track) d carries report noise, 1 where
        it does not (σ = 0: the report is the truth, and a mean would only lag it). d as a drifting
        lag plus white noise of variance r: its successive differences have lag-1 covariance −r and
        mean square q + 2r (var: half of it), so r / var is about 1 with noise (5 m σ: a median of
        0.96-1.03 per axis on simulated streams, 10 Hz and 2.7 Hz) and about 0 without (a median
        of 0.00); below EXACT_NOISE_FRAC the reports are taken as exact. bias_ewma until
        GAIN_MIN_N differences are in. (A Kalman gain from the same estimates moved the mean
        faster at 5 m σ too, 0.3 on average, and its noisier truth cost power on tuning runs.)"""
        if n < GAIN_MIN_N:
            return self.bias_ewma
        r = np.maximum(-np.asarray(cov, float), 0.0).sum()
        return 1.0 if r < EXACT_NOISE_FRAC * max(float(np.sum(var)), 1e-12) else self.bias_ewma

    def observe(self, t_ns: int, tracks, reports=None, stale_s: dict[int, float] | None = None) -> None:
        """Score every pending plan's step that falls on t_ns against where the UAVs are seen now:
        with this tick's position reports (what the tracker was fed, e.g. Tick.observed), the fresh
        tracks corrected by their running offset from the reports (`_truth`); else the fresh
        confirmed tracks. The reports matter: a tracker that lags a manoeuvre it does not model
        is off by about the same amount at the forecast's start and in its later estimates, so
        scoring against tracks alone cannot see that error. stale_s: per UAV, the staleness limit (s)
        that replaces stale_after_s for it (None, or a UAV not in it: stale_after_s)."""
        t_ns = int(t_ns)
        if stale_s is not None:
            for u, v in stale_s.items():
                if not (np.isfinite(v) and v > 0):
                    raise ValueError(f"stale_s[{u}] must be a finite limit > 0 s, got {v}")
        fresh = _fresh_positions(tracks, t_ns, self.stale_after_s, stale_s)
        self._trusted = set(fresh) if not self.learn_coasting else set(
            _fresh_positions(tracks, t_ns, self.stale_after_s, stale_s, coasting=True))
        ages = {int(tr.uav): float(getattr(tr, "age_s", np.inf)) for tr in (() if tracks is None else tracks.tracks)}
        self._young = {u for u, a in ages.items() if a < STARTUP_S}  # tracks in their start-up (_kept)
        reported = _report_positions(reports, t_ns, self.base.dt_s)
        truth = self._truth(fresh, reported, ages if tracks is not None else None)
        dt_ns = self.base.dt_s * 1e9
        groups: dict[tuple, list] = {}
        for p in self.pending:
            k = int(round((t_ns - p.t_ns) / dt_ns))  # 1-based step now due
            if (truth and 1 <= k <= p.pred.shape[1] and k not in p.done
                    and abs(t_ns - p.t_ns - k * dt_ns) <= dt_ns / 2):
                p.done.add(k)
                groups.setdefault((p.uav, id(p.nodes_p), p.pred.shape[1]), []).append((p, k - 1))
        for members in groups.values():
            ps = [m[0] for m in members]
            scores = self._score_group(ps, np.array([m[1] for m in members]), truth, reported)
            G = len(self._g)
            for (p, k), s in zip(members, () if scores is None else scores):
                p.score = max(p.score, float(s[0]))
                p.steps[k], p.steps_z[k] = s[:G], s[G:]
                p.seen[k] = any(u in reported for u in p.uav)
        self._since += bool(groups)
        if self._since >= 5 and self.lr_shape > 0 and self.shape == "window":  # every 5 scoring ticks
            self._since = 0
            self._refresh_shape()
        keep = []
        for p in sorted(self.pending, key=lambda x: x.t_ns):
            if not p.counted and p.score > (p.alpha if self.count == "issued" else self.alpha):
                self._update(True, p.score)  # known detected now
                p.counted = True
                if self.lr_shape == 0:
                    continue
            if int(round((t_ns - p.t_ns) / dt_ns)) >= p.pred.shape[1]:
                if p.done and not p.counted:  # came due in full without a detection
                    self._update(False)
                if p.done and p.steps.shape[0] == self._ra.shape[1]:  # came due: evidence
                    j = self._rn % self._fw
                    self._ra[j], self._rsh[j], self._rsz[j], self._rseen[j] = p.steps, p.s_h, p.s_z, p.seen
                    self._raz[j], self._rdet[j], self._ryoung[j], self._rseq[j] = p.steps_z, p.counted, p.young, self._rn
                    self._rn += 1
                continue
            keep.append(p)  # a detected plan too: its later errors are the shape's largest
        self.pending = keep

    def record(self, t_ns: int) -> dict:
        """The `/margin` record: the margin in force and the running detection rate."""
        m = self.margin()
        return {"t_ns": int(t_ns), "alpha": self.alpha, "target": self.target,
                "radius_h_m": np.round(m.radius_h_m, 3).tolist(), "radius_z_m": np.round(m.radius_z_m, 3).tolist(),
                "scored": self.scored, "missed": self.missed, "miss_rate": self.miss_rate,
                "pending": len(self.pending), "skipped": self.skipped,
                "floor": float(self.c[-1]) if self.calibrated and self.floor == "evidence" else None}


@dataclass(frozen=True, eq=False)
class OnlineAdaptiveAllocator(AdaptiveAllocator):
    """AdaptiveAllocator whose margin is an `OnlineMargin` warm-started from `margin` (default the
    linear one; target, lr, lr_shape as OnlineMargin's). observe(t_ns, tracks) feeds it; allocate
    uses the margin in force and remembers the plan."""

    online: OnlineMargin | None = None
    name: str = "adaptive-online"
    target: float | None = None
    lr: float = 0.05
    lr_shape: float = 0.02
    jump: float = 0.25
    floor: str = "evidence"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.online is None:
            object.__setattr__(self, "online", OnlineMargin(self._margin(), self.target, self.lr, self.lr_shape,
                                                            jump=self.jump, p_max_w=self.p_max_w,
                                                            p_det_w=self.p_det_w, eta=self.eta, floor=self.floor))

    @classmethod
    def from_file(cls, path, **kw) -> OnlineAdaptiveAllocator:
        return cls(Margin.load(path), **kw)

    def _learner(self) -> OnlineMargin:
        assert self.online is not None  # set in __post_init__
        return self.online

    observes_reports = True  # the loop may pass the tick's position reports to observe
    observes_staleness = True  # observe takes stale_s, per-UAV staleness limits (covert.failsafe's rate-aware ones)

    def observe(self, t_ns: int, tracks, reports=None, stale_s: dict[int, float] | None = None) -> None:
        self._learner().observe(t_ns, tracks, reports, stale_s=stale_s)

    def allocate(self, forecast, nodes: Nodes) -> PowerPlan:
        ol = self._learner()
        object.__setattr__(self, "margin", ol.margin())  # the margin in force this tick
        plan = super().allocate(forecast, nodes)
        ol.remember(forecast, nodes)
        return plan

    def margin_record(self, t_ns: int) -> dict:
        return self._learner().record(t_ns)
