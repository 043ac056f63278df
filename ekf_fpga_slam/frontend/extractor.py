"""Pole and trunk landmarks from a planar laser scan (pure numpy, no ROS).

One scan → point detections (centres in the sensor frame), in five vectorised steps:

1. **Usable beams**: finite ranges within ``[range_min, range_max]``. A beam farther than
   both its neighbours by more than ``jump_distance`` while they agree with each other
   within ``jump_distance`` is a *hole* (the beam slipped past the object's edge or through
   a gap) and is left out like a missing return.
2. **Segments**: consecutive usable beams, split where the range jumps by more than
   ``jump_distance`` or more than ``max_missing_beams`` beams in a row are missing.
3. **Rejections**, each counted by reason (:data:`REASONS`): a segment
   - ``few_beams``: fewer than ``min_beams`` usable beams;
   - ``scan_edge``: it touches the first or last beam (its extent may be cut);
   - ``occluded``: the nearest usable beam next to an end (within ``max_missing_beams``)
     is nearer than that end, so the object may continue behind the occluder;
   - ``max_range``: the beam next to an end has no return and the end lies within
     ``jump_distance`` of ``range_max``, so the surface may continue out of range;
   - ``no_reflector``: ``reflector_intensity`` > 0 and no beam of the segment reaches it;
   - ``size``: the estimated diameter, ± one beam footprint, misses
     ``[min_diameter, max_diameter]``, or the straight-line distance between the segment's
     end points exceeds ``max_diameter`` by more than a beam footprint (a disc's points are
     never farther apart than its diameter; long straight segments, walls, also tilted
     ones whose angular width is small, end here).
4. **Diameter**: a circle of radius R at centre distance d covers the angular width
   W = 2 asin(R / d); the segment spans ``last − first + 1`` beams, an unbiased estimate of
   W / |increment|. Beams sampled evenly across the visible disc see the mean range
   d − πR/4, so with s = sin(W / 2) and the segment's mean range m:
   R = m s / (1 − πs/4).
5. **Centre**: bearing the middle of the segment's angular span, distance m + πR/4 with R
   clipped to ``[min_diameter, max_diameter] / 2``.
6. **Cut segments** (only with ``fit_cut_segments``): a segment rejected as ``scan_edge``,
   ``occluded`` or ``max_range`` only shows part of its object, so its extent says nothing
   of the diameter. With at least :data:`FIT_MIN_BEAMS` beams, a reflector beam when one is
   asked for and end points no farther apart than ``max_diameter``, it is kept when a
   circle fit of its points is accepted (:func:`fit_circles`); the fitted centre and
   diameter are the landmark's.

:meth:`PoleExtractor.segments` returns every segment with its verdict (what
:meth:`PoleExtractor.extract` keeps and counts).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.errors import ConfigError, ScanError
from ekf_fpga_slam.parameters import EXTRACTOR, SPEC_BY_NAME, P, Values, extractor_config

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: A cut segment (scan edge, occluded, out of range) needs this many beams for a circle fit.
FIT_MIN_BEAMS = 6
#: Gauss-Newton steps of the circle fit.
FIT_ITERATIONS = 5
#: Smallest arc of its circle a fitted segment spans [rad].
FIT_MIN_ARC = 1.0
#: Largest centre error of a fit per unit range noise (root trace of (JᵀJ)⁻¹ over x, y).
FIT_MAX_CONDITION = 2.0
#: Rejection reasons, in the order they are tested.
REASONS = ('few_beams', 'scan_edge', 'occluded', 'max_range', 'no_reflector', 'size')

@dataclass(frozen=True)
class ExtractorConfig:
    """What the extractor keeps.

    :ivar min_diameter: smallest pole or trunk diameter kept [m]
    :ivar max_diameter: largest diameter kept [m], > min_diameter
    :ivar jump_distance: range discontinuity that splits segments [m]
    :ivar max_missing_beams: missing returns bridged inside one segment
    :ivar min_beams: usable beams a segment needs
    :ivar reflector_intensity: a segment needs a beam of at least this intensity (0: off;
        scans without intensities then yield nothing)
    :ivar fit_cut_segments: keep cut segments whose circle fit is accepted
        (:func:`fit_circles`)
    """

    min_diameter: float = P.min_diameter.default
    max_diameter: float = P.max_diameter.default
    jump_distance: float = P.jump_distance.default
    max_missing_beams: int = P.max_missing_beams.default
    min_beams: int = P.min_beams.default
    reflector_intensity: float = P.reflector_intensity.default
    fit_cut_segments: bool = P.fit_cut_segments.default

    def __post_init__(self) -> None:
        """Check every value against its parameter row and min_diameter < max_diameter.

        :raises ConfigError: naming the first value out of range
        """
        for f in fields(self):
            object.__setattr__(self, f.name, SPEC_BY_NAME[f.name].check(getattr(self, f.name)))
        if not self.min_diameter < self.max_diameter:
            raise ConfigError(f'min_diameter must be < max_diameter = {self.max_diameter!r}, '
                              f'not {self.min_diameter!r}')

    @classmethod
    def from_values(cls, values: dict[str, Any]) -> ExtractorConfig:
        """Build from a name → value map (missing names take their defaults).

        :param values: configuration values
        :return: the config
        :raises ConfigError: on an unknown name or a bad value
        """
        return extractor_config(Values(values, EXTRACTOR))


@dataclass(frozen=True)
class ScanArrays:
    """One planar scan as arrays.

    :ivar angle_min: bearing of beam 0 [rad]
    :ivar angle_increment: bearing step between beams [rad], non-zero
    :ivar ranges: (n,) ranges [m]; NaN, ±inf or values outside [range_min, range_max] are
        no return
    :ivar range_min: shortest valid range [m]
    :ivar range_max: longest valid range [m]
    :ivar intensities: (n,) or None
    """

    angle_min: float
    angle_increment: float
    ranges: FloatArray
    range_min: float
    range_max: float
    intensities: FloatArray | None = None

    def __post_init__(self) -> None:
        """Check the arrays and the limits.

        :raises ScanError: on a non-1-D range array, mismatched intensities, a zero or
            non-finite increment or range limits that are not 0 ≤ range_min < range_max
        """
        r = np.asarray(self.ranges, dtype=np.float64)
        if r.ndim != 1:
            raise ScanError(f'ranges must be 1-D, not of shape {r.shape}')
        object.__setattr__(self, 'ranges', r)
        if self.intensities is not None:
            i = np.asarray(self.intensities, dtype=np.float64)
            if i.shape != r.shape:
                raise ScanError(f'intensities must have shape {r.shape} like ranges, '
                                f'not {i.shape}')
            object.__setattr__(self, 'intensities', i)
        if not (math.isfinite(self.angle_increment) and self.angle_increment != 0.0):
            raise ScanError(f'angle_increment must be finite and non-zero, '
                            f'not {self.angle_increment!r}')
        if not math.isfinite(self.angle_min):
            raise ScanError(f'angle_min must be finite, not {self.angle_min!r}')
        if not (math.isfinite(self.range_max) and 0.0 <= self.range_min < self.range_max):
            raise ScanError(f'range limits must satisfy 0 <= range_min < range_max < inf, '
                            f'not range_min = {self.range_min!r}, '
                            f'range_max = {self.range_max!r}')

    @property
    def angles(self) -> FloatArray:
        """Bearing of every beam [rad] (n,)."""
        return np.asarray(self.angle_min + self.angle_increment * np.arange(self.ranges.size),
                          dtype=np.float64)


@dataclass(frozen=True)
class Extraction:
    """What one scan yielded.

    :ivar xy: (k, 2) landmark centres in the scan's frame [m]
    :ivar diameter: (k,) estimated diameters (clipped to the configured range) [m]
    :ivar first: (k,) index of each landmark's first beam
    :ivar last: (k,) index of its last beam
    :ivar segments: segments found
    :ivar rejected: reason → segments rejected for it (:data:`REASONS`)
    """

    xy: FloatArray
    diameter: FloatArray
    first: IntArray
    last: IntArray
    segments: int = 0
    rejected: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class Segments:
    """Every segment of one scan with its verdict.

    :ivar first: (s,) index of each segment's first beam
    :ivar last: (s,) index of its last beam
    :ivar reason: (s,) index into :data:`REASONS` of the rejection, −1 for a kept segment
    :ivar xy: (s, 2) the centre estimated for each segment, kept or not [m]
    :ivar diameter: (s,) its diameter, clipped to the configured range [m]
    """

    first: IntArray
    last: IntArray
    reason: IntArray
    xy: FloatArray
    diameter: FloatArray

    @property
    def reason_names(self) -> tuple[str, ...]:
        """:data:`REASONS` (index with :attr:`reason`)."""
        return REASONS


def _no_segments() -> Segments:
    z = np.zeros(0, dtype=np.int64)
    return Segments(z, z, z, np.zeros((0, 2)), np.zeros(0))


class PoleExtractor:
    """Extract pole and trunk centres from scans (see the module docstring).

    :param config: what to keep (default: :class:`ExtractorConfig`'s defaults)
    """

    def __init__(self, config: ExtractorConfig | None = None) -> None:
        """Keep the configuration."""
        self.config = config if config is not None else ExtractorConfig()

    def extract(self, scan: ScanArrays) -> Extraction:
        """Find the poles in one scan.

        :param scan: the scan
        :return: the landmark centres and the rejection counts
        """
        seg = self.segments(scan)
        keep = seg.reason < 0
        counts = np.bincount(seg.reason[~keep], minlength=len(REASONS))
        rejected = {name: int(counts[k]) for k, name in enumerate(REASONS)}
        return Extraction(seg.xy[keep].reshape(-1, 2), seg.diameter[keep],
                          seg.first[keep], seg.last[keep], int(seg.first.size), rejected)

    def segments(self, scan: ScanArrays) -> Segments:
        """Segment one scan and judge every segment (what :meth:`extract` keeps and drops).

        :param scan: the scan
        :return: every segment with its verdict
        """
        c = self.config
        r = scan.ranges
        n = r.size
        if n == 0:
            return _no_segments()
        inc = abs(scan.angle_increment)
        jump = c.jump_distance
        with np.errstate(invalid='ignore'):
            valid = np.isfinite(r) & (r >= scan.range_min) & (r <= scan.range_max)
        rv = np.where(valid, r, np.inf)
        # holes: one beam farther than both neighbours, which agree with each other
        hole = np.zeros(n, dtype=bool)
        if n >= 3:
            lft, mid, rgt = rv[:-2], rv[1:-1], rv[2:]
            with np.errstate(invalid='ignore'):
                hole[1:-1] = (valid[:-2] & valid[2:] & (np.abs(rgt - lft) <= jump)
                              & (mid - np.maximum(lft, rgt) > jump))
        usable = valid & ~hole
        idx = np.flatnonzero(usable)
        if idx.size == 0:
            return _no_segments()
        rr = r[idx]
        brk = (np.diff(idx) > 1 + c.max_missing_beams) | (np.abs(np.diff(rr)) > jump)
        ks = np.concatenate([[0], np.flatnonzero(brk) + 1])          # segment starts in idx
        ke = np.concatenate([ks[1:] - 1, [idx.size - 1]])             # segment ends in idx
        first, last = idx[ks], idx[ke]
        n_seg = int(ks.size)
        used = ke - ks + 1
        mean_r = np.add.reduceat(rr, ks) / used
        reason = np.full(n_seg, -1, dtype=np.int64)

        def reject(code: int, mask: npt.NDArray[np.bool_]) -> None:
            reason[(reason < 0) & mask] = code

        reject(0, used < c.min_beams)
        reject(1, (first == 0) | (last == n - 1))
        # occlusion: the nearest usable beam beyond each end (within the bridging distance)
        prev_k = np.maximum(ks - 1, 0)
        next_k = np.minimum(ke + 1, idx.size - 1)
        reach = 1 + c.max_missing_beams
        occ_l = (ks > 0) & (first - idx[prev_k] <= reach) & (rr[prev_k] < rr[ks])
        occ_r = (ke < idx.size - 1) & (idx[next_k] - last <= reach) & (rr[next_k] < rr[ke])
        reject(2, occ_l | occ_r)
        # out of range: no return next to an end that lies near range_max
        nb_l = np.maximum(first - 1, 0)
        nb_r = np.minimum(last + 1, n - 1)
        near_max = scan.range_max - jump
        far_l = ~valid[nb_l] & (r[first] > near_max)
        far_r = ~valid[nb_r] & (r[last] > near_max)
        reject(3, far_l | far_r)
        refl_ok = np.ones(n_seg, dtype=bool)
        if c.reflector_intensity > 0.0:
            if scan.intensities is None:
                refl_ok[:] = False
            else:
                peak = np.maximum.reduceat(scan.intensities[idx], ks)
                refl_ok = peak >= c.reflector_intensity
        reject(4, ~refl_ok)
        span = (last - first + 1).astype(np.float64)
        s = np.sin(np.minimum(0.5 * span * inc, 0.5 * math.pi))
        radius = mean_r * s / np.maximum(1.0 - 0.25 * math.pi * s, 1e-9)
        diam = 2.0 * radius
        foot = mean_r * inc
        a_f = scan.angle_min + first * scan.angle_increment
        a_l = scan.angle_min + last * scan.angle_increment
        r_f, r_l = r[first], r[last]
        chord = np.sqrt(np.maximum(r_f * r_f + r_l * r_l - 2.0 * r_f * r_l * np.cos(a_l - a_f),
                                   0.0))
        reject(5, (diam - foot > c.max_diameter) | (diam + foot < c.min_diameter)
               | (chord - foot > c.max_diameter))
        rk = np.clip(radius, 0.5 * c.min_diameter, 0.5 * c.max_diameter)
        dist = mean_r + 0.25 * math.pi * rk
        bearing = scan.angle_min + 0.5 * (first + last) * scan.angle_increment
        xy = np.stack([dist * np.cos(bearing), dist * np.sin(bearing)], axis=1)
        # cut segments (scan edge, occluded, out of range): a circle fit of the visible arc
        cut = (reason >= 1) & (reason <= 3) & refl_ok & (used >= FIT_MIN_BEAMS) \
            & (chord - foot <= c.max_diameter) & c.fit_cut_segments
        if np.any(cut):
            a = scan.angle_min + idx * scan.angle_increment
            fx, fy, fr, ok = fit_circles(rr * np.cos(a), rr * np.sin(a), ks[cut], ke[cut],
                                         0.5 * c.min_diameter, 0.5 * c.max_diameter)
            k = np.flatnonzero(cut)[ok]
            reason[k] = -1
            xy[k, 0], xy[k, 1] = fx[ok], fy[ok]
            rk[k] = fr[ok]
        return Segments(first.astype(np.int64), last.astype(np.int64), reason,
                        xy.reshape(-1, 2), 2.0 * rk)


def fit_circles(x: FloatArray, y: FloatArray, starts: IntArray, ends: IntArray,
                min_radius: float, max_radius: float
                ) -> tuple[FloatArray, FloatArray, FloatArray, npt.NDArray[np.bool_]]:
    """Fit one circle to each run of points seen from the origin (geometric least squares).

    An algebraic fit starts :data:`FIT_ITERATIONS` Gauss-Newton steps on the points'
    distances to the circle. A fit is accepted when its radius lies in
    ``[min_radius, max_radius]``, its centre lies beyond the points' mean distance from the
    origin (the arc faces the sensor), the points span at least :data:`FIT_MIN_ARC` of the
    circle around the centre, and the centre is well conditioned: the root trace of its
    covariance per unit point noise, ``sqrt(tr (JᵀJ)⁻¹)`` over x and y, is at most
    :data:`FIT_MAX_CONDITION`.

    :param x: (m,) point x [m]
    :param y: (m,) point y [m]
    :param starts: (c,) first point of each run
    :param ends: (c,) last point of each run (≥ start + 2)
    :param min_radius: smallest radius accepted [m]
    :param max_radius: largest radius accepted [m]
    :return: centre x, centre y, radius (each (c,)) and which fits are accepted
    """
    nc = starts.size
    length = ends - starts + 1
    cols = np.arange(int(length.max()))
    j = starts[:, None] + cols
    w = (cols < length[:, None]).astype(np.float64)
    j = np.minimum(j, ends[:, None])
    px, py = x[j], y[j]
    ox = (px * w).sum(axis=1) / length
    oy = (py * w).sum(axis=1) / length
    u, v = px - ox[:, None], py - oy[:, None]                   # local coordinates
    # algebraic start: u² + v² = 2 a u + 2 b v + c
    basis = np.stack([u, v, np.ones_like(u)], axis=2) * w[:, :, None]
    m = np.einsum('cli,clj->cij', basis, basis)
    rhs = np.einsum('cli,cl->ci', basis, u * u + v * v)
    ok = np.abs(np.linalg.det(m)) > 1e-18
    m[~ok] = np.eye(3)
    sol = np.linalg.solve(m, rhs[:, :, None])[:, :, 0]
    cx, cy = 0.5 * sol[:, 0], 0.5 * sol[:, 1]
    rad = np.sqrt(np.maximum(sol[:, 2] + cx * cx + cy * cy, 1e-12))
    eye = np.eye(3)
    jtj = np.broadcast_to(eye, (nc, 3, 3)).copy()
    for _ in range(FIT_ITERATIONS):
        du, dv = u - cx[:, None], v - cy[:, None]
        d = np.maximum(np.hypot(du, dv), 1e-12)
        e = (d - rad[:, None]) * w
        jac = np.stack([-du / d, -dv / d, -np.ones_like(d)], axis=2) * w[:, :, None]
        jtj = np.einsum('cli,clj->cij', jac, jac)
        good = np.abs(np.linalg.det(jtj)) > 1e-18
        ok &= good
        jtj[~good] = eye
        step = np.linalg.solve(jtj, -np.einsum('cli,cl->ci', jac, e)[:, :, None])[:, :, 0]
        cx, cy, rad = cx + step[:, 0], cy + step[:, 1], rad + step[:, 2]
    cov = np.linalg.inv(jtj)
    cond = np.sqrt(np.maximum(cov[:, 0, 0] + cov[:, 1, 1], 0.0))
    gx, gy = cx + ox, cy + oy
    # the arc around the centre, measured from the direction back to the origin
    phi = np.arctan2(py - gy[:, None], px - gx[:, None]) - np.arctan2(-gy, -gx)[:, None]
    phi = np.angle(np.exp(1j * phi))
    arc = np.where(w > 0, phi, -np.inf).max(axis=1) - np.where(w > 0, phi, np.inf).min(axis=1)
    mean_d = (np.hypot(px, py) * w).sum(axis=1) / length
    ok &= (np.isfinite(gx) & np.isfinite(gy) & (rad >= min_radius) & (rad <= max_radius)
           & (np.hypot(gx, gy) > mean_d) & (arc >= FIT_MIN_ARC) & (cond <= FIT_MAX_CONDITION))
    return gx, gy, rad, ok
