"""Ground nodes from a file, in ENU metres or in latitude/longitude.

`load_nodes_file(path)` reads:
- a CSV with header `id,e_m,n_m[,u_m]`: ENU metres about the origin -> `covert.types.Nodes`;
- a CSV with header `[id,]lat,lon[,alt]` (degrees, metres above MSL; `latitude`/`longitude`/
  `altitude` also accepted) -> `GeoNodes`;
- GeoJSON (`.geojson` / `.json`): a FeatureCollection of Point features (or one Feature or
  one Point), coordinates [lon, lat(, alt)] as GeoJSON orders them; the id from the feature's
  `id` or `properties.id` -> `GeoNodes`.
Ids default to 1..N in file order. A missing altitude puts the node at the origin's altitude.
`GeoNodes.to_enu(origin)` places them once the origin is known (with `--origin auto`, when the
vehicles have given it).
"""
from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from covert.types import Nodes
from link.geodesy import Origin, geodetic_to_enu

_LAT = ("lat", "latitude", "lat_deg")
_LON = ("lon", "lng", "longitude", "lon_deg")
_ALT = ("alt", "altitude", "alt_m")


@dataclass(frozen=True, eq=False)
class GeoNodes:
    """Ground nodes in WGS84: ids, lat/lon in degrees, alt in metres MSL (NaN: the origin's)."""

    ids: tuple[int, ...]
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    alt_m: np.ndarray
    path: str = ""

    def __post_init__(self) -> None:
        where = f"{self.path}: " if self.path else ""
        if not self.ids:
            raise ValueError(f"{where}the node list is empty: at least one ground node is needed")
        if len(set(self.ids)) != len(self.ids):
            raise ValueError(f"{where}node ids must be unique, got {list(self.ids)}")
        lat, lon = np.asarray(self.lat_deg, float), np.asarray(self.lon_deg, float)
        if not (np.all(np.abs(lat) <= 90) and np.all(np.abs(lon) <= 180)):
            raise ValueError(f"{where}node lat/lon outside WGS84: expected lat in [-90, 90] and lon in [-180, 180]")

    def __len__(self) -> int:
        return len(self.ids)

    def to_enu(self, origin: Origin) -> Nodes:
        """The nodes in ENU metres about `origin`, rounded as `/nodes` records them (0.1 mm)."""
        alt = np.where(np.isnan(self.alt_m), origin.alt_m, self.alt_m)
        p = geodetic_to_enu(np.asarray(self.lat_deg, float), np.asarray(self.lon_deg, float), alt, origin)
        return Nodes.from_json(Nodes(self.ids, p.reshape(-1, 3)).to_json())


def _col(header, names) -> str | None:
    low = {h.strip().lower(): h for h in header}
    return next((low[n] for n in names if n in low), None)


def _ids(raw, path: str) -> tuple[int, ...]:
    if all(r is None or r == "" for r in raw):
        return tuple(range(1, len(raw) + 1))
    try:
        return tuple(int(r) for r in raw)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: node ids must be integers, got {raw}") from None


def _num(x, path: str, what: str) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: bad {what} {x!r}: expected a number") from None
    if not np.isfinite(v):
        raise ValueError(f"{path}: bad {what} {x!r}: expected a finite number")
    return v


def _geojson(path: Path) -> GeoNodes:
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: not valid GeoJSON ({e})") from None
    feats = doc.get("features") if isinstance(doc, dict) and doc.get("type") == "FeatureCollection" else [doc]
    ids, lat, lon, alt = [], [], [], []
    for k, f in enumerate(feats or []):
        geom = f.get("geometry", f) if isinstance(f, dict) else None
        if not isinstance(geom, dict) or geom.get("type") != "Point":
            raise ValueError(f"{path}: feature {k} is not a Point: expected GeoJSON Point features "
                             f"with coordinates [lon, lat(, alt)]")
        c = geom.get("coordinates") or []
        if not 2 <= len(c) <= 3:
            raise ValueError(f"{path}: feature {k} has coordinates {c}: expected [lon, lat(, alt)]")
        lon.append(_num(c[0], str(path), "longitude"))
        lat.append(_num(c[1], str(path), "latitude"))
        alt.append(_num(c[2], str(path), "altitude") if len(c) == 3 else np.nan)
        props = f.get("properties") or {}
        ids.append(f.get("id", props.get("id")))
    return GeoNodes(_ids(ids, str(path)), np.array(lat), np.array(lon), np.array(alt), str(path))


def load_nodes_file(path) -> Nodes | GeoNodes:
    """Nodes (ENU) or GeoNodes (lat/lon) from a CSV or GeoJSON file; one-line ValueError otherwise."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no nodes file at {str(p)!r}: expected a CSV (id,e_m,n_m[,u_m] or "
                                f"[id,]lat,lon[,alt]) or GeoJSON points")
    if p.suffix.lower() in (".geojson", ".json"):
        return _geojson(p)
    with p.open(newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{p}: the node list is empty (expected a header id,e_m,n_m[,u_m] or [id,]lat,lon[,alt] "
                         f"and rows)")
    header = list(rows[0])
    la, lo = _col(header, _LAT), _col(header, _LON)
    if la is None or lo is None:
        return Nodes.from_csv(p)
    al, ic = _col(header, _ALT), _col(header, ("id",))
    ids = _ids([r.get(ic) if ic else None for r in rows], str(p))
    lat = np.array([_num(r[la], str(p), "latitude") for r in rows])
    lon = np.array([_num(r[lo], str(p), "longitude") for r in rows])
    alt = np.array([_num(r[al], str(p), "altitude") if al and r.get(al) not in (None, "") else np.nan for r in rows])
    return GeoNodes(ids, lat, lon, alt, str(p))
