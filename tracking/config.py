"""Tracker tuning: one frozen dataclass shared by the live tracker and the batch tracker.

The defaults are for any vehicle (tuned on link/families.py at radar noise sigma = 5 m, 10 Hz);
the turn limit omega_max (18 deg/s, pi/100 rad per 0.1 s step) and the swarm-aware mode are the
paper's fixed-wing swarm (Table III).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

from link.swarm import SwarmConfig

_SWARM = SwarmConfig()   # the paper's Couzin zones (Table III), the defaults of the swarm-aware mode


@dataclass(frozen=True)
class TrackerConfig:
    """Motion model, IMM and track-management settings. Units are in the names.

    Motion model (tracking/motion.py): state [x, y, speed, heading, turn_rate, z, vz] (ENU m,
    m/s, rad, rad/s, m, m/s). Horizontal IMM modes (tracking.filters.mode_params): a free
    coordinated turn (turn rate a Gauss-Markov process towards 0, time constant
    `tau_omega_free_s`: straight legs and steady turns of either sign), two turns held at
    +/- omega_max_rad_s (saturated turns), and with `maneuver_mode` an agile mode (speed
    changes at `q_speed_maneuver_m2_s3`, a turn rate that wanders: `tau_omega_maneuver_s`,
    `sigma_omega_maneuver_rad_s`). Vertical: an IMM of a held altitude (`q_vz_m2_s3`) and a
    climbing mode (`q_vz_maneuver_m2_s3`; None: one vertical filter). The defaults are tuned on
    the generated families of link/families.py (swarm, circles, figure-eights, waypoint legs,
    loiter, near-hover; tuning seeds 1000+), not on the swarm alone: no speed prior, no assumed
    constant speed (bench/tracking.py reports them per family on held-out seeds).

    Swarm-aware mode (`swarm_aware`, tracking/steering.py): the central unit tracks the whole
    swarm, and under the paper's Couzin rule (link/swarm.py) each UAV turns towards
    v_des = v_i + sum_rep (u_i - u_j) - sum_att (u_i - u_j) at up to omega_max. With it on,
    the IMM has one more mode, a 'steered' turn whose turn rate is that rule applied to the
    other tracks' current estimates (zones `r_rep_m`, `r_ori_m`, `r_att_m`, distances in
    `swarm_dims`), with the uncertainty of the estimates carried into the turn rate; mean time
    in it `tau_steer_s`, and any other mode left goes to it with share `p_to_steer`. It
    applies to confirmed identified tracks (sysid >= 1); for anonymous tracks it is a second
    free mode. The other modes stay, so vehicles that do not fly the rule are tracked about as
    well as without it (tests/tracking/test_accuracy.py checks it per family);
    swarm_aware=False drops it. The zone defaults are link.swarm.SwarmConfig's.

    Track management (tracking/tracker.py): a track starts on a UAV's first report with a
    constant-velocity filter, switches to the IMM after `init_reports` reports, is 'coasting'
    once silent for `coast_after_s` and is deleted once silent for `delete_after_s`. Identified
    reports are gated (`gate_ident_chi2`, `uav_max_speed_m_s`, `uav_max_accel_m_s2`), may
    re-acquire (`reacquire_reports`, `reacquire_min_s`), and a new sysid is output after
    `confirm_reports` within `confirm_within_s`. Reports carrying a velocity update it too
    (`use_reported_velocity`, noise `sigma_v_m_s`).
    """

    sigma_m: float = 5.0                  # measurement noise std per axis, m
    omega_max_rad_s: float = math.pi / 10  # turn limit, rad/s (18 deg/s)
    q_speed_m2_s3: float = 0.025          # speed random walk intensity, (m/s)^2/s
    q_heading_rad2_s: float = 1e-6        # heading white noise intensity, rad^2/s
    q_pos_m2_s: float = 1e-3              # horizontal position white noise, m^2/s
    tau_omega_free_s: float = 4.0         # free-mode turn rate: Gauss-Markov time constant, s
    sigma_omega_free_rad_s: float = 0.16  # ... and its stationary std, rad/s
    sigma_omega_sat_rad_s: float = 0.003  # turn-rate spread in the saturated modes, rad/s
    q_vz_m2_s3: float = 1e-5              # vertical white-noise acceleration, (m/s)^2/s (altitude held)
    tau_sat_s: float = 7.0                # mean time in a saturated turn, s
    tau_free_s: float = 100.0             # mean time in the free mode, s
    p_flip: float = 0.7                   # share of leaving a saturated turn straight into the opposite one
    init_reports: int = 10                # reports in the constant-velocity start-up phase
    q_cv_m2_s3: float = 40.0              # start-up CV white-noise acceleration, (m/s)^2/s
    init_speed_std_m_s: float = 30.0      # start-up velocity std per axis, m/s
    speed_prior_m_s: float | None = None  # nominal airspeed fused at the CV -> IMM switch (None: off)
    speed_prior_std_m_s: float = 3.0      # its std, m/s
    coast_after_s: float = 0.25           # silent this long: status 'coasting'
    delete_after_s: float = 3.0           # silent this long: the track is deleted
    gate_chi2: float = 16.27              # chi^2(3) 99.9% gate for anonymous reports
    confirm_hits: int = 4                 # anonymous tracks: hits needed to confirm ...
    confirm_window: int = 5               # ... within this many of their first steps; a confirmed
    keep_hits: int = 2                    # anonymous track is dropped with fewer hits in its last window
    max_speed_m_s: float = 40.0           # anonymous tracks: a report farther than this speed allows is not theirs
    swarm_aware: bool = True              # an IMM mode steered by the Couzin rule on the joint track state
    r_rep_m: float = _SWARM.r_rep_m       # Couzin repulsion radius, m
    r_ori_m: float = _SWARM.r_ori_m       # orientation radius, m
    r_att_m: float = _SWARM.r_att_m       # attraction radius, m
    swarm_dims: int = _SWARM.dims         # 3: zone distances in 3D, 2: horizontal only
    sigma_steer_rad_s: float = 0.003      # steered mode: turn-rate spread added to the rule's own, rad/s
    tau_steer_s: float = 1000.0           # steered mode: mean time in it, s
    p_to_steer: float = 0.95              # share of leaving another mode into the steered mode
    q_speed_steer_m2_s3: float = 1e-3     # steered mode: speed random walk intensity (the swarm holds its speed)
    steer_min_speed_m_s: float = 5.0      # steered mode: only tracks at least this fast are steered (no hovering swarm)
    maneuver_mode: bool = True            # the agile mode: speed changes, a wandering turn rate (the last mode)
    q_speed_maneuver_m2_s3: float = 4.6   # ... its speed random walk intensity, (m/s)^2/s
    tau_omega_maneuver_s: float = 25.0    # ... its turn rate's Gauss-Markov time constant, s
    sigma_omega_maneuver_rad_s: float = 0.6  # ... and stationary std, rad/s
    tau_maneuver_s: float = 50.0          # ... mean time in it, s
    p_to_maneuver: float = 0.5            # share of leaving another mode into the maneuver mode
    q_vz_maneuver_m2_s3: float | None = 1.0  # vertical IMM's climbing mode, (m/s)^2/s (None: one vertical filter)
    tau_vz_hold_s: float = 300.0          # mean time in the held-altitude vertical mode, s
    tau_vz_maneuver_s: float = 10.0       # mean time in the climbing vertical mode, s
    use_reported_velocity: bool = True    # reports with a finite velocity update position and velocity
    gate_ident_chi2: float | None = 40.0  # identified reports: chi^2 (3 dof) innovation gate (None: off)
    uav_max_speed_m_s: float = 100.0      # kinematic plausibility: the fastest a UAV flies, m/s ...
    uav_max_accel_m_s2: float = 30.0      # ... and accelerates, m/s^2 (a report beyond either is rejected)
    reacquire_reports: int = 5            # this many consecutive rejected reports that agree with each other ...
    reacquire_min_s: float = 1.0          # ... spanning at least this long, with none accepted: restart the track there
    confirm_reports: int = 3              # a new sysid is output only after this many accepted reports ...
    confirm_within_s: float = 3.0         # ... within this long of its first (else it is dropped)
    sigma_v_m_s: float = 0.5              # reported velocity noise std per axis, m/s

    def __post_init__(self) -> None:
        positive = ["sigma_m", "omega_max_rad_s", "tau_sat_s", "tau_free_s", "q_cv_m2_s3",
                    "init_speed_std_m_s", "speed_prior_std_m_s", "coast_after_s",
                    "delete_after_s", "gate_chi2", "max_speed_m_s", "sigma_omega_sat_rad_s",
                    "tau_omega_free_s", "sigma_omega_free_rad_s", "sigma_steer_rad_s", "tau_steer_s",
                    "tau_omega_maneuver_s", "sigma_omega_maneuver_rad_s", "tau_maneuver_s", "tau_vz_hold_s",
                    "tau_vz_maneuver_s", "sigma_v_m_s", "uav_max_speed_m_s", "uav_max_accel_m_s2",
                    "reacquire_min_s", "confirm_within_s"]
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"TrackerConfig.{name} must be > 0, got {getattr(self, name)!r}")
        nonneg = ["q_speed_m2_s3", "q_speed_steer_m2_s3", "steer_min_speed_m_s", "q_heading_rad2_s", "q_pos_m2_s", "q_vz_m2_s3", "q_speed_maneuver_m2_s3"]
        for name in nonneg:
            if not getattr(self, name) >= 0:
                raise ValueError(f"TrackerConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("r_rep_m", "r_ori_m", "r_att_m"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"TrackerConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.swarm_dims not in (2, 3):
            raise ValueError(f"TrackerConfig.swarm_dims must be 2 or 3, got {self.swarm_dims!r}")
        if not 0.0 <= self.p_to_steer <= 1.0:
            raise ValueError(f"TrackerConfig.p_to_steer must be in [0, 1], got {self.p_to_steer!r}")
        if self.gate_ident_chi2 is not None and not self.gate_ident_chi2 > 0:
            raise ValueError(f"TrackerConfig.gate_ident_chi2 must be > 0 or None, got {self.gate_ident_chi2!r}")
        if self.reacquire_reports < 2 or self.confirm_reports < 1:
            raise ValueError("TrackerConfig needs reacquire_reports >= 2 and confirm_reports >= 1, got "
                             f"{self.reacquire_reports} and {self.confirm_reports}")
        if not 0.0 <= self.p_to_maneuver <= 1.0:
            raise ValueError(f"TrackerConfig.p_to_maneuver must be in [0, 1], got {self.p_to_maneuver!r}")
        if self.q_vz_maneuver_m2_s3 is not None and not self.q_vz_maneuver_m2_s3 >= 0:
            raise ValueError(f"TrackerConfig.q_vz_maneuver_m2_s3 must be >= 0 or None, got {self.q_vz_maneuver_m2_s3!r}")
        if not 0.0 <= self.p_flip <= 1.0:
            raise ValueError(f"TrackerConfig.p_flip must be in [0, 1], got {self.p_flip!r}")
        if self.init_reports < 2:
            raise ValueError(f"TrackerConfig.init_reports must be >= 2, got {self.init_reports!r}")
        if self.speed_prior_m_s is not None and not self.speed_prior_m_s > 0:
            raise ValueError(f"TrackerConfig.speed_prior_m_s must be > 0 or None, got {self.speed_prior_m_s!r}")
        if not 1 <= self.confirm_hits <= self.confirm_window:
            raise ValueError("TrackerConfig needs 1 <= confirm_hits <= confirm_window, got "
                             f"{self.confirm_hits} and {self.confirm_window}")
        if not 0 <= self.keep_hits <= self.confirm_window:
            raise ValueError(f"TrackerConfig.keep_hits must be in [0, confirm_window], got {self.keep_hits}")
        if self.delete_after_s < self.coast_after_s:
            raise ValueError(f"TrackerConfig.delete_after_s ({self.delete_after_s}) must be >= "
                             f"coast_after_s ({self.coast_after_s})")

    def with_(self, **kw) -> TrackerConfig:
        return replace(self, **kw)
