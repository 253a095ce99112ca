"""Domain types emitted by `tracking`."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TRACKS_SCHEMA = {
    "type": "object",
    "title": "tracks",
    "properties": {
        "t_ns": {"type": "integer"},
        "tracks": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "uav": {"type": "integer"},
                    "p_enu_m": {"type": "array", "items": {"type": "number"}},
                    "v_enu_m_s": {"type": "array", "items": {"type": "number"}},
                    "cov": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
                    "age_s": {"type": "number"},
                    "status": {"type": "string"},
                },
            },
        },
    },
}


@dataclass(frozen=True, eq=False)
class Track:
    """One UAV's tracked state. p_enu_m, v_enu_m_s: (3,) ENU; cov: (6, 6) over [p, v];
    age_s: time since the track started; status: 'tentative' | 'confirmed' | 'coasting'."""

    uav: int
    t_ns: int
    p_enu_m: np.ndarray
    v_enu_m_s: np.ndarray
    cov: np.ndarray
    age_s: float
    status: str = "confirmed"
    last_update_ns: int = 0


@dataclass(frozen=True, eq=False)
class TrackSet:
    """All tracks at one tick (the `/tracks` record). Tracks are sorted by sysid."""

    t_ns: int
    tracks: tuple[Track, ...]

    topic = "/tracks"
    schema_name = "covert.Tracks"
    json_schema = TRACKS_SCHEMA

    def __reduce__(self):
        """Pickled as a few stacked arrays rather than three small arrays per track (a pipelined
        replay sends every tick's tracks between processes: covert.cu.driver); the same values
        come back. Tracks of another shape or type pickle as they are."""
        tr = self.tracks
        if tr and all(type(t) is Track and _is_f64(t.p_enu_m, (3,)) and _is_f64(t.v_enu_m_s, (3,))
                      and _is_f64(t.cov, (6, 6)) for t in tr):
            return (_trackset_from_arrays, (
                self.t_ns, [t.uav for t in tr], [t.t_ns for t in tr], np.stack([t.p_enu_m for t in tr]),
                np.stack([t.v_enu_m_s for t in tr]), np.stack([t.cov for t in tr]), [t.age_s for t in tr],
                [t.status for t in tr], [t.last_update_ns for t in tr]))
        return (TrackSet, (self.t_ns, self.tracks))

    @property
    def uavs(self) -> list[int]:
        return [t.uav for t in self.tracks]

    def positions(self) -> np.ndarray:
        """(L, 3) ENU positions in sysid order."""
        return np.array([t.p_enu_m for t in self.tracks]).reshape(-1, 3)

    def velocities(self) -> np.ndarray:
        """(L, 3) ENU velocities in sysid order."""
        return np.array([t.v_enu_m_s for t in self.tracks]).reshape(-1, 3)

    def to_json(self) -> dict:
        return {
            "t_ns": int(self.t_ns),
            "tracks": [
                {
                    "uav": int(t.uav),
                    "p_enu_m": [float(x) for x in t.p_enu_m],
                    "v_enu_m_s": [float(x) for x in t.v_enu_m_s],
                    "cov": np.asarray(t.cov, float).tolist(),
                    "age_s": float(t.age_s),
                    "status": t.status,
                }
                for t in self.tracks
            ],
        }

    @classmethod
    def from_json(cls, d: dict) -> TrackSet:
        return cls(
            int(d["t_ns"]),
            tuple(
                Track(
                    uav=int(t["uav"]),
                    t_ns=int(d["t_ns"]),
                    p_enu_m=np.asarray(t["p_enu_m"], float),
                    v_enu_m_s=np.asarray(t["v_enu_m_s"], float),
                    cov=np.asarray(t["cov"], float),
                    age_s=float(t["age_s"]),
                    status=t.get("status", "confirmed"),
                )
                for t in d["tracks"]
            ),
        )


def _is_f64(a, shape) -> bool:
    return type(a) is np.ndarray and a.dtype == np.float64 and a.shape == shape


def _trackset_from_arrays(t_ns, uav, t, p, v, cov, age, status, last) -> TrackSet:
    """TrackSet.__reduce__'s inverse: each track gets its own position and velocity arrays and
    its covariance as a view of the stacked covariances (as tracking.tracker makes them)."""
    return TrackSet(t_ns, tuple(Track(u, tn, p[i].copy(), v[i].copy(), cov[i], a, st, lu)
                                for i, (u, tn, a, st, lu) in enumerate(zip(uav, t, age, status, last))))
