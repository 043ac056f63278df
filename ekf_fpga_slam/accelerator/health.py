"""Numerical health of the covariance in the store: check, repair, count.

The accelerator already refuses an update whose innovation covariance S is not positive
definite (:func:`~ekf_fpga_slam.accelerator.backend.invert`). Periodically it also checks:

* the diagonal blocks, vectorised over all landmarks: the robot's 3 × 3 Σ_vv and every
  landmark's 2 × 2 Σ_fifi: finite, symmetric (|Σ_ab − Σ_ba| ≤ ``asym_tol``·√(Σ_aa Σ_bb)),
  variances ≥ ``variance_floor`` and smallest eigenvalue ≥ ``variance_floor``;
* every ``sweep_every`` checks, the symmetry of the whole active Σ (the store keeps both
  triangles), in row blocks (no covariance-sized temporary).

Repairs (when ``repair`` is set): an asymmetric pair is replaced by its mean in both
triangles; a variance below the floor is raised to the floor; a diagonal block whose
smallest eigenvalue is still below the floor gets (floor − λ_min) added to its diagonal
(adding a positive diagonal never makes Σ less positive definite). A non-finite block
cannot be repaired: it is counted. The host backend keeps one triangle of Σ (symmetric by
construction, no sweep): :func:`check_symmetric_blocks` runs the same block tests on its
marginals and returns the repair as additions to variances, which the backend writes into
its stored triangle (valid with downdates still deferred). Everything is counted in
:class:`HealthStats` (published on /diagnostics by the node). This module never imports rclpy.

Breakdown. Some findings mean the state is no longer a filter's state, whatever repair
follows, and are recorded as a *breakdown* (:meth:`HealthMonitor.breakdown`, logged once
at ERROR on the ``ekf_fpga_slam.accelerator`` logger, ERROR on /diagnostics):

* a diagonal block not positive semi-definite beyond rounding: its smallest eigenvalue below
  −``breakdown_eigen`` times its largest variance, or a non-finite block;
* an update whose correction is larger than its innovation allows
  (:func:`correction_excess`): for a positive definite Σ the robot's correction δ_v of an
  update with innovation ν satisfies δ_vᵀ Σ_vv⁻¹ δ_v ≤ νᵀ S⁻¹ ν exactly, so a ratio above
  ``breakdown_ratio`` comes from a covariance that is broken, not from the data;
* an innovation covariance S = HΣHᵀ + R that is not positive definite with R positive
  definite (only an indefinite Σ gives that).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.accelerator.config import R_DIM, S_DIM
from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.parameters import P
from ekf_fpga_slam.protocol import all_finite

FloatArray = npt.NDArray[np.floating[Any]]
_SWEEP_ELEMENTS = 1 << 20
LOG = logging.getLogger('ekf_fpga_slam.accelerator')


@dataclass(frozen=True)
class HealthConfig:
    """When and how strictly to check.

    :ivar every_ops: check after every this many applied operations (by seq; 0 = never)
    :ivar sweep_every: also sweep the whole Σ for symmetry every this many checks (0 never)
    :ivar variance_floor: smallest variance / eigenvalue allowed [m², rad²], > 0
    :ivar asym_tol: relative asymmetry tolerated, > 0
    :ivar repair: repair what can be repaired (else only count)
    :ivar breakdown_eigen: a diagonal block whose smallest eigenvalue is below −this × its
        largest variance is a breakdown (rounding leaves ~1e-7 in float32), > 0
    :ivar breakdown_ratio: an update whose robot correction, in the prior's metric, exceeds
        this × its innovation's NIS is a breakdown (exactly ≤ 1 for a valid Σ), > 0
    """

    every_ops: int = P.health_every_ops.default
    sweep_every: int = P.health_sweep_every.default
    variance_floor: float = P.health_variance_floor.default
    asym_tol: float = 0.02
    repair: bool = True
    breakdown_eigen: float = 1e-3
    breakdown_ratio: float = 10.0

    def __post_init__(self) -> None:
        """Validate.

        :raises ConfigError: naming the field out of range
        """
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == 'repair':
                if not isinstance(v, bool):
                    raise ConfigError(f'repair must be a bool, not {v!r}')
            elif f.name in ('every_ops', 'sweep_every'):
                if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                    raise ConfigError(f'{f.name} must be an integer >= 0, not {v!r}')
            elif isinstance(v, bool) or not isinstance(v, int | float) or not (
                    math.isfinite(v) and v > 0):
                raise ConfigError(f'{f.name} must be a finite number > 0, not {v!r}')


@dataclass
class HealthStats:
    """Counters since start.

    :ivar checks: diagonal-block checks run
    :ivar sweeps: whole-matrix symmetry sweeps run
    :ivar blocks_checked: diagonal blocks inspected in total
    :ivar repairs: checks that repaired something
    :ivar symmetrised: element pairs made symmetric
    :ivar floored: variances raised to the floor
    :ivar loaded: diagonal blocks loaded to lift their smallest eigenvalue
    :ivar non_finite: blocks found non-finite (not repairable)
    :ivar min_eigenvalue: smallest eigenvalue of a diagonal block seen (before repair)
    :ivar max_asymmetry: largest relative asymmetry seen
    :ivar last_problem: what the last repair or failure was
    :ivar indefinite: diagonal blocks found not positive semi-definite beyond rounding
    :ivar breakdowns: breakdown findings (see the module's docstring)
    :ivar breakdown: the first breakdown finding ('' while there is none)
    :ivar max_correction_ratio: largest correction-to-innovation ratio of an update seen
    """

    checks: int = 0
    sweeps: int = 0
    blocks_checked: int = 0
    repairs: int = 0
    symmetrised: int = 0
    floored: int = 0
    loaded: int = 0
    non_finite: int = 0
    min_eigenvalue: float = math.inf
    max_asymmetry: float = 0.0
    last_problem: str = ''
    indefinite: int = 0
    breakdowns: int = 0
    breakdown: str = ''
    max_correction_ratio: float = 0.0

    @property
    def problems(self) -> int:
        """Repairs plus unrepairable findings plus breakdowns."""
        return self.repairs + self.non_finite + self.breakdowns

    def values(self) -> dict[str, object]:
        """Return the counters as diagnostic key/values (prefixed ``health_``).

        :return: key → value
        """
        out: dict[str, object] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f'health_{f.name}'] = (v if not isinstance(v, float) or math.isfinite(v)
                                       else 'none')
        return out


@dataclass(frozen=True)
class HealthReport:
    """The outcome of one check.

    :ivar blocks: diagonal blocks inspected
    :ivar symmetrised: element pairs made symmetric
    :ivar floored: variances raised
    :ivar loaded: blocks loaded
    :ivar non_finite: non-finite blocks
    :ivar min_eigenvalue: smallest block eigenvalue before repair
    :ivar max_asymmetry: largest relative asymmetry before repair
    :ivar indefinite: blocks not positive semi-definite beyond rounding (before repair)
    """

    blocks: int
    symmetrised: int
    floored: int
    loaded: int
    non_finite: int
    min_eigenvalue: float
    max_asymmetry: float
    indefinite: int = 0

    @property
    def repaired(self) -> bool:
        """Whether anything was changed."""
        return bool(self.symmetrised or self.floored or self.loaded)


def _eig2_min(a: FloatArray, b: FloatArray, d: FloatArray) -> FloatArray:
    """Smallest eigenvalue of [[a, b], [b, d]], vectorised, in float64."""
    a64, b64, d64 = (np.asarray(x, dtype=np.float64) for x in (a, b, d))
    half = 0.5 * (a64 + d64)
    r = np.hypot(0.5 * (a64 - d64), b64)
    return np.asarray(half - r, dtype=np.float64)


def _indefinite(lam: FloatArray, a: FloatArray, d: FloatArray, tol: float) -> int:
    """Count blocks whose smallest eigenvalue is below −tol × their largest variance."""
    scale = np.maximum(np.abs(np.asarray(a, dtype=np.float64)),
                       np.abs(np.asarray(d, dtype=np.float64)))
    lam64 = np.asarray(lam, dtype=np.float64)
    return int(np.count_nonzero(np.isfinite(lam64) & (lam64 < -tol * scale)))


def _indefinite_robot(V: FloatArray, lam: float, tol: float) -> int:
    scale = float(np.abs(np.diag(np.asarray(V, dtype=np.float64))).max())
    return int(math.isfinite(lam) and lam < -tol * scale)


def check_blocks(S: FloatArray, dim: int, config: HealthConfig) -> HealthReport:
    """Check (and, if configured, repair in place) the diagonal blocks of the active Σ.

    O(n) work: the robot block plus one 2 × 2 block per landmark, gathered by fancy
    indexing.

    :param S: the store's Σ array (cap_dim, cap_dim); the active block is S[:dim, :dim]
    :param dim: the state dimension
    :param config: tolerances
    :return: what was found and done
    """
    floor, tol, fix = config.variance_floor, config.asym_tol, config.repair
    dt = S.dtype
    n = (dim - R_DIM) // S_DIM
    i = R_DIM + S_DIM * np.arange(n, dtype=np.int64)
    j = i + 1
    a, d, b, c = S[i, i], S[j, j], S[i, j], S[j, i]
    finite = np.isfinite(a) & np.isfinite(b) & np.isfinite(c) & np.isfinite(d)
    scale = np.sqrt(np.abs(a.astype(np.float64) * d.astype(np.float64)))
    asym = np.abs(b.astype(np.float64) - c.astype(np.float64))
    rel = np.where(finite, asym / np.maximum(scale, np.finfo(np.float64).tiny), 0.0)
    bad_sym = finite & (asym > tol * scale)
    lam = np.where(finite, _eig2_min(a, 0.5 * (b + c), d), np.inf)
    # the robot block
    V = S[:R_DIM, :R_DIM].astype(np.float64)
    v_finite = bool(np.all(np.isfinite(V)))
    v_scale = np.sqrt(np.abs(np.outer(np.diag(V), np.diag(V))))
    v_asym = np.abs(V - V.T)
    v_bad = (v_asym > tol * v_scale) & v_finite
    v_rel = float((v_asym / np.maximum(v_scale, np.finfo(np.float64).tiny)).max()) \
        if v_finite else 0.0
    v_lam = float(np.linalg.eigvalsh(0.5 * (V + V.T)).min()) if v_finite else math.inf
    min_eig = min(v_lam, float(lam.min()) if n else math.inf)
    max_asym = max(v_rel, float(rel.max()) if n else 0.0)
    symmetrised = int(bad_sym.sum()) + int(np.triu(v_bad, 1).sum())
    non_finite = int((~finite).sum()) + (0 if v_finite else 1)
    tol_e = config.breakdown_eigen
    indefinite = _indefinite(lam, a, d, tol_e) + (
        _indefinite_robot(V, v_lam, tol_e) if v_finite else 0)
    floored = loaded = 0
    if fix:
        if symmetrised:
            k = np.flatnonzero(bad_sym)
            m = (0.5 * (b[k].astype(np.float64) + c[k].astype(np.float64))).astype(dt)
            S[i[k], j[k]] = m
            S[j[k], i[k]] = m
            if v_bad.any():
                S[:R_DIM, :R_DIM] = (0.5 * (V + V.T)).astype(dt)
        ok = np.flatnonzero(finite)
        for idx in (i[ok], j[ok]):
            low = idx[S[idx, idx] < floor]
            floored += int(low.size)
            S[low, low] = dt.type(floor)
        if v_finite:
            dv = np.arange(R_DIM)
            low_v = dv[S[dv, dv] < floor]
            floored += int(low_v.size)
            S[low_v, low_v] = dt.type(floor)
        # eigenvalue floor after the repairs above
        a2, d2 = S[i[ok], i[ok]], S[j[ok], j[ok]]
        b2 = S[i[ok], j[ok]]
        lam2 = _eig2_min(a2, b2, d2)
        under = np.flatnonzero(lam2 < floor)
        if under.size:
            add = (floor - lam2[under]) * (1.0 + 1e-3) + floor
            for idx in (i[ok][under], j[ok][under]):
                S[idx, idx] = (S[idx, idx].astype(np.float64) + add).astype(dt)
            loaded += int(under.size)
        if v_finite:
            V2 = S[:R_DIM, :R_DIM].astype(np.float64)
            lv = float(np.linalg.eigvalsh(0.5 * (V2 + V2.T)).min())
            if lv < floor:
                add_v = (floor - lv) * (1.0 + 1e-3) + floor
                S[:R_DIM, :R_DIM] = (V2 + add_v * np.eye(R_DIM)).astype(dt)
                loaded += 1
    else:
        floored = int((a[finite] < floor).sum() + (d[finite] < floor).sum()) + (
            int((np.diag(V) < floor).sum()) if v_finite else 0)
        loaded = int((lam < floor).sum()) + (1 if v_lam < floor else 0)
    return HealthReport(n + 1, symmetrised, floored, loaded, non_finite, min_eig, max_asym,
                        indefinite)


@dataclass(frozen=True)
class BlockRepair:
    """The additions that repair the diagonal blocks of a symmetric store (host backend).

    :ivar robot: added to Σ_vv's diagonal (3,), float64
    :ivar landmarks: added to each landmark's two variances (n, 2), float64
    """

    robot: FloatArray
    landmarks: FloatArray


def check_symmetric_blocks(V: FloatArray, blocks: FloatArray,
                           config: HealthConfig) -> tuple[HealthReport, BlockRepair | None]:
    """Check the diagonal blocks of a store that keeps one triangle (symmetric by design).

    Same tests and floors as :func:`check_blocks` except symmetry, which such a store cannot
    lose; the repair is returned as additions to the variances (the caller writes them, so
    deferred downdates stay valid) instead of being written here.

    :param V: Σ_vv (3, 3), float64
    :param blocks: the landmarks' Σ_fifi (n, 2, 2), float64
    :param config: tolerances
    :return: the report, and the additions (None when nothing needs repair or repair is off)
    """
    floor = config.variance_floor
    V = np.asarray(V, dtype=np.float64)
    B = np.asarray(blocks, dtype=np.float64).reshape(-1, S_DIM, S_DIM)
    n = B.shape[0]
    a, b, d = B[:, 0, 0], B[:, 1, 0], B[:, 1, 1]
    finite = np.isfinite(a) & np.isfinite(b) & np.isfinite(d)
    v_finite = bool(np.all(np.isfinite(V)))
    lam = np.where(finite, _eig2_min(a, b, d), np.inf)
    v_lam = float(np.linalg.eigvalsh(0.5 * (V + V.T)).min()) if v_finite else math.inf
    min_eig = min(v_lam, float(lam.min()) if n else math.inf)
    non_finite = int((~finite).sum()) + (0 if v_finite else 1)
    tol_e = config.breakdown_eigen
    indefinite = _indefinite(lam, a, d, tol_e) + (
        _indefinite_robot(V, v_lam, tol_e) if v_finite else 0)
    # raise variances to the floor, then lift blocks whose eigenvalue is still below it
    add_f = np.zeros((n, S_DIM))
    add_f[:, 0] = np.where(finite & (a < floor), floor - np.where(finite, a, 0.0), 0.0)
    add_f[:, 1] = np.where(finite & (d < floor), floor - np.where(finite, d, 0.0), 0.0)
    floored = int((add_f > 0).sum())
    lam2 = np.where(finite, _eig2_min(a + add_f[:, 0], b, d + add_f[:, 1]), np.inf)
    under = lam2 < floor
    lift = np.where(under, (floor - np.where(under, lam2, 0.0)) * (1.0 + 1e-3) + floor, 0.0)
    add_f += lift[:, None]
    loaded = int(under.sum())
    add_v = np.zeros(R_DIM)
    if v_finite:
        dv = np.diag(V)
        add_v = np.where(dv < floor, floor - dv, 0.0)
        floored += int((add_v > 0).sum())
        lv = float(np.linalg.eigvalsh(0.5 * (V + V.T) + np.diag(add_v)).min())
        if lv < floor:
            add_v = add_v + (floor - lv) * (1.0 + 1e-3) + floor
            loaded += 1
    rep = HealthReport(n + 1, 0, floored, loaded, non_finite, min_eig, 0.0, indefinite)
    if not config.repair or not (floored or loaded):
        return rep, None
    return rep, BlockRepair(add_v, add_f)


def sweep_symmetry(S: FloatArray, dim: int, config: HealthConfig) -> HealthReport:
    """Check (and repair) the symmetry of the whole active Σ, in row blocks.

    :param S: the store's Σ array; the active block is S[:dim, :dim]
    :param dim: the state dimension
    :param config: tolerances
    :return: pairs found asymmetric (symmetrised when repairing) and the largest asymmetry
    """
    tol, fix = config.asym_tol, config.repair
    diag = np.sqrt(np.abs(np.diagonal(S)[:dim].astype(np.float64)))
    rows = max(1, _SWEEP_ELEMENTS // max(dim, 1))
    bad_total = 0
    non_finite = 0
    worst = 0.0
    for r0 in range(0, dim, rows):
        r1 = min(dim, r0 + rows)
        L = S[r0:r1, :r1].astype(np.float64)
        U = S[:r1, r0:r1].T.astype(np.float64)
        diff = np.abs(L - U)
        scale = np.outer(diag[r0:r1], diag[:r1])
        lower = np.arange(r1)[None, :] < np.arange(r0, r1)[:, None]
        fin = np.isfinite(diff)
        non_finite += int((~fin & lower).sum())
        bad = fin & lower & (diff > tol * scale)
        with np.errstate(divide='ignore', invalid='ignore'):
            rel = np.where(fin & lower, diff / np.maximum(scale, np.finfo(np.float64).tiny),
                           0.0)
        if rel.size:
            worst = max(worst, float(rel.max()))
        nb = int(bad.sum())
        bad_total += nb
        if nb and fix:
            rr, cc = np.nonzero(bad)
            mean = (0.5 * (L[rr, cc] + U[rr, cc])).astype(S.dtype)
            S[r0 + rr, cc] = mean
            S[cc, r0 + rr] = mean
    return HealthReport(0, bad_total, 0, 0, non_finite, math.inf, worst)


class HealthMonitor:
    """Run the checks on schedule and keep the counters.

    :param config: when and how
    """

    def __init__(self, config: HealthConfig | None = None) -> None:
        """Start with zero counters."""
        self.config = config if config is not None else HealthConfig()
        self.stats = HealthStats()

    def due(self, seq: int) -> bool:
        """Whether the check runs after the operation with sequence number ``seq``.

        :param seq: the applied request's seq
        :return: True every ``every_ops`` operations
        """
        k = self.config.every_ops
        return k > 0 and seq % k == 0

    def run(self, S: FloatArray, dim: int, *, sweep: bool | None = None) -> HealthReport:
        """Check now (and sweep the whole matrix when due or asked), update the counters.

        :param S: the store's Σ array
        :param dim: the state dimension
        :param sweep: force (True) or skip (False) the whole-matrix sweep; None: on schedule
        :return: the diagonal-block report merged with the sweep's
        """
        st, cfg = self.stats, self.config
        rep = check_blocks(S, dim, cfg)
        st.checks += 1
        st.blocks_checked += rep.blocks
        do_sweep = sweep if sweep is not None else (
            cfg.sweep_every > 0 and st.checks % cfg.sweep_every == 0)
        if do_sweep:
            sw = sweep_symmetry(S, dim, cfg)
            st.sweeps += 1
            rep = HealthReport(rep.blocks, rep.symmetrised + sw.symmetrised, rep.floored,
                               rep.loaded, rep.non_finite + sw.non_finite, rep.min_eigenvalue,
                               max(rep.max_asymmetry, sw.max_asymmetry), rep.indefinite)
        return self.record(rep)

    def run_symmetric(self, V: FloatArray,
                      blocks: FloatArray) -> tuple[HealthReport, BlockRepair | None]:
        """Check the blocks of a one-triangle store now and update the counters.

        :param V: Σ_vv (3, 3)
        :param blocks: Σ_fifi (n, 2, 2)
        :return: the report and the additions the caller must write (None: none needed)
        """
        rep, fix = check_symmetric_blocks(V, blocks, self.config)
        self.stats.checks += 1
        self.stats.blocks_checked += rep.blocks
        return self.record(rep), fix

    def record(self, rep: HealthReport) -> HealthReport:
        """Add one check's findings to the counters.

        :param rep: the report of a check (:func:`check_blocks` with the sweep merged in, or
            :func:`check_symmetric_blocks`)
        :return: ``rep``
        """
        st, cfg = self.stats, self.config
        st.min_eigenvalue = min(st.min_eigenvalue, rep.min_eigenvalue)
        st.max_asymmetry = max(st.max_asymmetry, rep.max_asymmetry)
        st.symmetrised += rep.symmetrised
        st.floored += rep.floored
        st.loaded += rep.loaded
        st.non_finite += rep.non_finite
        st.indefinite += rep.indefinite
        if rep.indefinite or rep.non_finite:
            self.breakdown(f'{rep.indefinite} covariance blocks not positive semi-definite '
                           f'(smallest eigenvalue {rep.min_eigenvalue:.3g}), '
                           f'{rep.non_finite} non-finite')
        if rep.repaired or rep.non_finite:
            if rep.repaired and cfg.repair:
                st.repairs += 1
            st.last_problem = (f'{rep.symmetrised} asymmetric pairs, {rep.floored} variances '
                               f'< {cfg.variance_floor}, {rep.loaded} blocks with eigenvalue '
                               f'< {cfg.variance_floor}, {rep.non_finite} non-finite'
                               + (' (repaired)' if cfg.repair else ' (not repaired)'))
        return rep

    def breakdown(self, what: str) -> None:
        """Record a breakdown finding; the first one is kept and logged at ERROR.

        :param what: what was found (and where: operation, seq)
        """
        st = self.stats
        st.breakdowns += 1
        if not st.breakdown:
            st.breakdown = what
            LOG.error('the filter state has broken down: %s; its map and pose are not '
                      'estimates any more', what)

    def check_update(self, nis: float, ratio: float, where: str) -> None:
        """Record an update's correction-to-innovation ratio; a breakdown above the bound.

        :param nis: the innovation's νᵀS⁻¹ν
        :param ratio: :func:`correction_excess` of the update
        :param where: which update (for the message)
        """
        st = self.stats
        if math.isfinite(ratio):
            st.max_correction_ratio = max(st.max_correction_ratio, ratio)
        if not ratio <= self.config.breakdown_ratio:
            self.breakdown(f'{where}: the robot correction is {ratio:.3g} × what its '
                           f'innovation allows (NIS {nis:.3g}; a valid covariance gives '
                           f'<= 1, the bound is {self.config.breakdown_ratio:g})')


def correction_excess(nis: float, delta: FloatArray, Sigma_vv: FloatArray,
                      slack: FloatArray | None = None) -> float:
    """Return δ_vᵀ Σ_vv⁻¹ δ_v / NIS: how much larger an update's correction is than allowed.

    With Σ positive definite, δ = ΣHᵀS⁻¹ν and S = HΣHᵀ + R, the correction's Mahalanobis
    length in the prior is νᵀS⁻¹HΣHᵀS⁻¹ν ≤ νᵀS⁻¹ν, and a marginal's is at most the
    joint's: the ratio is ≤ 1 (up to rounding) for every update of a healthy state.

    :param nis: νᵀS⁻¹ν of the update (≥ 0)
    :param delta: the robot's correction μ_v⁺ − μ_v⁻ (3,), heading wrapped
    :param Sigma_vv: the robot's prior covariance (3, 3)
    :param slack: per component, what rounding the stored means may add to δ_v (3,); each
        |δ_k| is reduced by it first (default: nothing)
    :return: the ratio (inf when Σ_vv is not positive definite or the NIS is 0 with a
        correction)
    """
    P = np.asarray(Sigma_vv, dtype=np.float64)
    dv = np.asarray(delta, dtype=np.float64).reshape(R_DIM)
    if not (all_finite(P) and all_finite(dv) and math.isfinite(nis)):
        return math.inf
    if slack is not None:
        sl = np.abs(np.asarray(slack, dtype=np.float64).reshape(R_DIM))
        dv = np.sign(dv) * np.maximum(np.abs(dv) - sl, 0.0)
    try:
        C = np.linalg.cholesky(0.5 * (P + P.T))
    except np.linalg.LinAlgError:
        return math.inf
    y = np.linalg.solve(C, dv)
    m2 = float(y @ y)
    if m2 == 0.0:
        return 0.0
    return m2 / nis if nis > 0.0 else math.inf
