"""Putting the swarm's world frame on a map: an origin and GLOBAL_POSITION_INT.

The twin (and a lab's pose system) knows positions in metres in its world frame (x forward =
north, y left = west, yaw counter-clockwise from x).  A ground station draws vehicles on a map
from ``GLOBAL_POSITION_INT`` (latitude and longitude in 1e-7 degrees, heading in centidegrees
clockwise from north).  :class:`GeoOrigin` is the point (``--origin LAT,LON``) where the world
frame's (0, 0) sits, and converts with a **flat-earth (equirectangular) approximation** around
it, the local tangent plane ArduPilot and PX4 use for their own local frames::

    north_m = x,  east_m = -y
    lat = lat0 + degrees(north_m / R)
    lon = lon0 + degrees(east_m / (R cos(lat0)))        R = 6378137 m (WGS-84 equatorial)

Over a swarm's few metres the error is far below a GPS fix's (it grows with the square of the
distance: ~1 mm at 1 km); near the poles longitudes stop meaning much (cos(lat0) -> 0): keep
the origin away from them.  ``hdg`` is the heading ``-yaw`` in centidegrees (0..35999), the
velocities the NED components in cm/s; altitude 0 (the swarm drives on the ground).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from runtime.errors import ConfigError
from runtime.links.dialect import swarm as dialect
from runtime.protocol import EARTH_RADIUS_M

__all__ = ["GeoOrigin", "parse_origin"]

_INT16_LIMIT = 32767
#: cos(latitude) below this is taken as this (within ~0.01 mm of a pole): no division by zero
_MIN_COS_LAT = 1e-9


@dataclass(frozen=True)
class GeoOrigin:
    """Where the world frame's origin lies on the earth (degrees; latitude -90..90, longitude -180..180)."""

    lat_deg: float
    lon_deg: float

    def __post_init__(self) -> None:
        for name, value, limit in (("latitude", self.lat_deg, 90.0), ("longitude", self.lon_deg, 180.0)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or abs(value) > limit:
                raise ConfigError(f"--origin {name} must be a number in -{limit:g}..{limit:g} degrees; got {value!r}")

    def lat_lon_deg(self, x_m: float, y_m: float) -> tuple[float, float]:
        """The latitude and longitude of world point (x, y), flat-earth around the origin (module docstring)."""
        north_m, east_m = x_m, -y_m
        lat = self.lat_deg + math.degrees(north_m / EARTH_RADIUS_M)
        cos_lat = max(math.cos(math.radians(self.lat_deg)), _MIN_COS_LAT)
        lon = self.lon_deg + math.degrees(east_m / (EARTH_RADIUS_M * cos_lat))
        if not -180.0 <= lon <= 180.0:
            lon = (lon + 180.0) % 360.0 - 180.0  # across the antimeridian
        return max(-90.0, min(90.0, lat)), lon

    def global_position_int(self, time_s: float, pose: tuple[float, float, float],
                            velocity_mps: tuple[float, float] = (0.0, 0.0)) -> dialect.MAVLink_global_position_int_message:
        """GLOBAL_POSITION_INT of a robot at ``pose`` (world x_m, y_m, yaw_rad) moving at world ``velocity_mps`` (vx, vy)."""
        x, y, yaw = pose
        lat, lon = self.lat_lon_deg(x, y)
        heading_cdeg = int(round(math.degrees(-yaw) * 100.0)) % 36000

        def cm_s(v: float) -> int:
            return max(-_INT16_LIMIT, min(_INT16_LIMIT, int(round(v * 100.0))))

        return dialect.MAVLink_global_position_int_message(
            time_boot_ms=int(round(time_s * 1000.0)) % (1 << 32),
            lat=int(round(lat * 1e7)),
            lon=int(round(lon * 1e7)),
            alt=0,
            relative_alt=0,
            vx=cm_s(velocity_mps[0]),  # north
            vy=cm_s(-velocity_mps[1]),  # east = -(world y)
            vz=0,
            hdg=heading_cdeg,
        )


def parse_origin(text: str) -> GeoOrigin:
    """``LAT,LON`` in degrees (e.g. ``47.397742,8.545594``) as a :class:`GeoOrigin`; one-line ConfigError otherwise."""
    parts = [p.strip() for p in str(text).split(",")]
    if len(parts) != 2:
        raise ConfigError(f"--origin must be LAT,LON in degrees (e.g. 47.397742,8.545594); got {text!r}")
    try:
        lat, lon = float(parts[0]), float(parts[1])
    except ValueError:
        raise ConfigError(f"--origin must be two numbers LAT,LON in degrees (e.g. 47.397742,8.545594); got {text!r}") from None
    return GeoOrigin(lat, lon)
