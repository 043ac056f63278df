"""The pole extractor on synthetic scans (ray-cast by the scan simulator's ``cast``)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from ekf_fpga_slam.bags.scan_sim import cast
from ekf_fpga_slam.errors import ConfigError, ScanError
from ekf_fpga_slam.frontend.extractor import (
    REASONS,
    ExtractorConfig,
    PoleExtractor,
    ScanArrays,
)

BEAMS = 1080
INC = 1.5 * math.pi / BEAMS
A0 = -0.75 * math.pi + 0.5 * INC
RANGE_MAX = 30.0
NO_WALLS = np.zeros((0, 2, 2))


def scan_of(centres: list[tuple[float, float]], diameters: list[float],
            walls: np.ndarray = NO_WALLS, noise: float = 0.0, seed: int = 0,
            range_max: float = RANGE_MAX) -> ScanArrays:
    """A scan from the origin, facing +x, of discs and wall segments."""
    rel = A0 + INC * np.arange(BEAMS)
    c = np.asarray(centres, dtype=float).reshape(-1, 2)
    r, _ = cast((0.0, 0.0), rel, c, 0.5 * np.asarray(diameters, dtype=float), walls)
    if noise:
        r = r + np.random.default_rng(seed).normal(0.0, noise, r.size)
    r[r > range_max] = np.inf
    return ScanArrays(A0, INC, r, 0.05, range_max)


def nearest_error(found: np.ndarray, truth: tuple[float, float]) -> float:
    return float(np.min(np.hypot(found[:, 0] - truth[0], found[:, 1] - truth[1])))


def test_isolated_poles_are_found_with_centre_and_diameter() -> None:
    poles = [(4.0, 0.0), (6.0, 3.0), (-2.0, 5.0), (8.0, -6.0)]
    diam = [0.1, 0.3, 0.5, 0.2]
    e = PoleExtractor().extract(scan_of(poles, diam, noise=0.01))
    assert e.xy.shape == (4, 2)
    for p, d in zip(poles, diam, strict=True):
        r = math.hypot(*p)
        # bearing quantisation (half a beam) plus the range noise and the radius model
        assert nearest_error(e.xy, p) <= 0.5 * r * INC + 0.05
        k = int(np.argmin(np.hypot(e.xy[:, 0] - p[0], e.xy[:, 1] - p[1])))
        assert abs(e.diameter[k] - d) <= r * INC + 0.05
    assert e.segments == 4 and all(e.rejected[r] == 0 for r in REASONS)


def test_a_wall_is_dropped_and_a_pole_in_front_of_it_kept() -> None:
    wall = np.array([[[5.0, -4.0], [5.0, 4.0]]])
    e = PoleExtractor().extract(scan_of([(3.0, 1.0)], [0.2], wall))
    assert e.xy.shape == (1, 2)
    assert nearest_error(e.xy, (3.0, 1.0)) < 0.05
    # the pole cuts the wall in two pieces, each next to the pole's nearer beams
    assert e.rejected['occluded'] == 2 and e.segments == 3


def test_wall_pieces_between_poles_are_occluded_not_poles() -> None:
    # poles in front of a wall cut it into short pieces: each piece touches a nearer beam
    wall = np.array([[[6.0, -0.3], [6.0, 0.3]]])         # a 0.6 m piece, pole-sized
    poles = [(3.0, 0.25), (3.0, -0.25)]
    e = PoleExtractor().extract(scan_of(poles, [0.3, 0.3], wall))
    assert e.rejected['occluded'] >= 1
    assert nearest_error(e.xy, (3.0, 0.25)) < 0.06
    assert all(abs(x - 6.0) > 0.5 for x in e.xy[:, 0])


def test_a_pole_partly_hidden_behind_another_is_dropped() -> None:
    e = PoleExtractor().extract(scan_of([(3.0, 0.0), (6.0, 0.2)], [0.3, 0.4]))
    assert e.xy.shape == (1, 2)
    assert nearest_error(e.xy, (3.0, 0.0)) < 0.05
    assert e.rejected['occluded'] == 1


def test_a_surface_running_out_of_range_is_dropped() -> None:
    # a wall whose far end passes range_max: its last piece ends next to no return
    wall = np.array([[[4.8, 0.0], [6.0, 1.0]]])
    s = scan_of([], [], wall, range_max=5.0)
    e = PoleExtractor().extract(s)
    assert e.xy.shape == (0, 2)
    assert e.rejected['max_range'] == 1


def test_scan_edges_are_dropped() -> None:
    pole = (4.0 * math.cos(A0), 4.0 * math.sin(A0))
    e = PoleExtractor().extract(scan_of([pole], [0.3]))
    assert e.xy.shape == (0, 2) and e.rejected['scan_edge'] == 1


def test_missing_returns_and_holes_are_bridged() -> None:
    s = scan_of([(3.0, 0.0)], [0.4])
    r = s.ranges.copy()
    hit = np.flatnonzero(np.isfinite(r))
    r[hit[len(hit) // 2]] = np.inf                      # a missed return
    r[hit[len(hit) // 2 + 2]] = 9.0                     # a beam slipping past (hole)
    e = PoleExtractor().extract(ScanArrays(A0, INC, r, 0.05, RANGE_MAX))
    assert e.xy.shape == (1, 2) and nearest_error(e.xy, (3.0, 0.0)) < 0.05


def test_reflector_intensity_keeps_only_marked_segments() -> None:
    s = scan_of([(3.0, 1.0), (4.0, -1.0)], [0.2, 0.2])
    inten = np.zeros_like(s.ranges)
    hit = np.flatnonzero(np.isfinite(s.ranges) & (np.arctan2(-1.0, 4.0) - 0.05
                                                  < s.angles) & (s.angles < 0.0))
    inten[hit[1]] = 16384.0
    cfg = ExtractorConfig(reflector_intensity=1.0)
    e = PoleExtractor(cfg).extract(ScanArrays(A0, INC, s.ranges, 0.05, RANGE_MAX, inten))
    assert e.xy.shape == (1, 2) and nearest_error(e.xy, (4.0, -1.0)) < 0.05
    assert e.rejected['no_reflector'] == 1
    none = PoleExtractor(cfg).extract(s)
    assert none.xy.shape == (0, 2) and none.rejected['no_reflector'] == 2


def test_single_beams_are_below_min_beams() -> None:
    r = np.full(BEAMS, np.inf)
    r[500] = 5.0                                        # a lone return (clutter)
    e = PoleExtractor().extract(ScanArrays(A0, INC, r, 0.05, RANGE_MAX))
    assert e.xy.shape == (0, 2) and e.rejected['few_beams'] == 1


def test_empty_and_all_missing_scans() -> None:
    ex = PoleExtractor()
    assert ex.extract(ScanArrays(A0, INC, np.zeros(0), 0.05, RANGE_MAX)).xy.shape == (0, 2)
    nan = np.full(BEAMS, np.nan)
    assert ex.extract(ScanArrays(A0, INC, nan, 0.05, RANGE_MAX)).segments == 0


@settings(max_examples=60, deadline=None)
@given(r=st.floats(1.5, 12.0), bearing=st.floats(-2.0, 2.0), d=st.floats(0.08, 0.55),
       seed=st.integers(0, 2**31 - 1))
@example(r=12.0, bearing=0.5, d=0.09375, seed=0)   # 1.79 increments wide: one beam hits it
def test_random_pole_found_within_bounds(r: float, bearing: float, d: float,
                                         seed: int) -> None:
    p = (r * math.cos(bearing), r * math.sin(bearing))
    e = PoleExtractor().extract(scan_of([p], [d], noise=0.01, seed=seed))
    if 2.0 * math.asin(0.5 * d / r) < 2.0 * INC:
        return  # 2 beams (min_beams) are only sure to hit a pole at least 2 increments wide
    assert e.xy.shape == (1, 2)
    assert nearest_error(e.xy, p) <= 0.5 * r * INC + 0.06
    assert abs(e.diameter[0] - min(max(d, 0.05), 0.6)) <= r * INC + 0.06


@settings(max_examples=30, deadline=None)
@given(x=st.floats(2.0, 10.0), y=st.floats(-6.0, 6.0), length=st.floats(1.0, 10.0),
       tilt=st.floats(-1.0, 1.0))
def test_random_long_walls_never_become_poles(x: float, y: float, length: float,
                                              tilt: float) -> None:
    # up to 57° off facing the sensor (seen end-on, a thin wall is a pole to any scanner)
    angle = math.atan2(y, x) + 0.5 * math.pi + tilt
    h = 0.5 * length * np.array([math.cos(angle), math.sin(angle)])
    c = np.array([x, y])
    wall = np.array([[c - h, c + h]])
    e = PoleExtractor().extract(scan_of([], [], wall, noise=0.01))
    assert e.xy.shape == (0, 2)


# -- configuration and input errors --------------------------------------------------------
@pytest.mark.parametrize(('kw', 'match'), [
    ({'min_diameter': -0.1}, r'min_diameter must be in \[0.0, 10.0\], not -0.1'),
    ({'max_diameter': math.nan}, r'max_diameter must be finite, not nan'),
    ({'min_diameter': 0.5, 'max_diameter': 0.4},
     r'min_diameter must be < max_diameter = 0.4, not 0.5'),
    ({'min_beams': 0}, r'min_beams must be in \[1, 10000\], not 0'),
    ({'max_missing_beams': 1.5}, r'max_missing_beams must be an integer, not 1.5'),
    ({'jump_distance': 'far'}, r"jump_distance must be a number, not 'far'"),
])
def test_config_errors(kw: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        ExtractorConfig(**kw)  # type: ignore[arg-type]


def test_from_values_refuses_unknown_names() -> None:
    with pytest.raises(ConfigError,
                       match=r"names must be among extractor's parameters .*, not \['x'\]"):
        ExtractorConfig.from_values({'x': 1})


@pytest.mark.parametrize(('kw', 'match'), [
    ({'ranges': np.zeros((2, 3))}, r'ranges must be 1-D, not of shape \(2, 3\)'),
    ({'intensities': np.zeros(4)}, r'intensities must have shape \(5,\) like ranges, not \(4,\)'),
    ({'angle_increment': 0.0}, r'angle_increment must be finite and non-zero, not 0.0'),
    ({'range_min': 3.0, 'range_max': 2.0}, r'range limits must satisfy 0 <= range_min < '
                                           r'range_max < inf, not range_min = 3.0'),
])
def test_scan_array_errors(kw: dict[str, object], match: str) -> None:
    base: dict[str, object] = {'angle_min': 0.0, 'angle_increment': 0.01,
                               'ranges': np.ones(5), 'range_min': 0.0, 'range_max': 10.0}
    with pytest.raises(ScanError, match=match):
        ScanArrays(**{**base, **kw})  # type: ignore[arg-type]


FIT = ExtractorConfig(fit_cut_segments=True)


def test_a_partly_hidden_pole_is_kept_from_its_circle_fit_when_asked() -> None:
    # a 0.5 m pole at 3 m, the right sixth of its width hidden by a nearer pole
    poles, diam = [(3.0, 0.0), (2.0 * math.cos(-0.09), 2.0 * math.sin(-0.09))], [0.5, 0.14]
    s = scan_of(poles, diam, noise=0.005, seed=3)
    assert PoleExtractor().extract(s).rejected['occluded'] == 1
    e = PoleExtractor(FIT).extract(s)
    assert e.rejected['occluded'] == 0 and e.xy.shape == (2, 2)
    assert nearest_error(e.xy, (3.0, 0.0)) < 0.03
    k = int(np.argmin(np.hypot(e.xy[:, 0] - 3.0, e.xy[:, 1])))
    assert abs(e.diameter[k] - 0.5) < 0.06


def test_cut_wall_pieces_stay_dropped_with_the_fit() -> None:
    # a wall behind poles is cut into occluded pieces: straight, so no admissible circle
    wall = np.array([[[6.0, -3.0], [6.0, 3.0]]])
    poles = [(3.0, 0.5), (3.0, -0.5), (3.0, 1.2)]
    s = scan_of(poles, [0.2, 0.2, 0.2], wall, noise=0.01, seed=1)
    e = PoleExtractor(FIT).extract(s)
    assert e.xy.shape == (3, 2)
    assert all(abs(x - 3.0) < 0.2 for x in e.xy[:, 0])


def test_segments_give_every_verdict_that_extract_counts() -> None:
    wall = np.array([[[5.0, -4.0], [5.0, 4.0]]])
    s = scan_of([(3.0, 1.0)], [0.2], wall)
    seg = PoleExtractor().segments(s)
    e = PoleExtractor().extract(s)
    assert seg.first.size == e.segments
    kept = seg.reason < 0
    assert np.array_equal(seg.xy[kept], e.xy) and np.array_equal(seg.first[kept], e.first)
    assert [seg.reason_names[k] for k in seg.reason[~kept]] == ['occluded', 'occluded']


@settings(max_examples=40, deadline=None)
@given(r=st.floats(2.0, 8.0), bearing=st.floats(-1.5, 1.5), d=st.floats(0.2, 0.55),
       hide=st.floats(0.0, 0.4), seed=st.integers(0, 2**31 - 1))
def test_fitted_centres_of_cut_poles_stay_near_the_truth(r: float, bearing: float, d: float,
                                                         hide: float, seed: int) -> None:
    # a thin nearer pole hides up to 40 % of the far pole's width, on its right
    c = (r * math.cos(bearing), r * math.sin(bearing))
    w = 2.0 * math.asin(0.5 * d / r)
    b2 = bearing - 0.5 * w + hide * w - 0.5 * 0.02 / 1.0
    occ = (1.0 * math.cos(b2), 1.0 * math.sin(b2))
    e = PoleExtractor(FIT).extract(scan_of([c, occ], [d, 0.02], noise=0.005, seed=seed))
    if e.xy.shape[0]:
        # whatever is kept near the far pole is a good centre (a fit is accepted or not)
        near = np.hypot(e.xy[:, 0] - c[0], e.xy[:, 1] - c[1])
        far = near[np.hypot(e.xy[:, 0], e.xy[:, 1]) > 1.5]
        assert np.all(far < 0.1)
