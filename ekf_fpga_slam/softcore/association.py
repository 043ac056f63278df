"""Data association for observations of unknown identity (issue 7).

Everything here works on the marginal blocks the accelerator returns for the candidate
landmarks of one frame: μ_v, Σ_vv and, per candidate a, μ_fa, Σ_vfa, Σ_fafa. Vectorised over
candidates × observations, pure numpy/scipy, float64.

* individual compatibility: the Mahalanobis distance d² = νᵀ S⁻¹ ν with
  S = H_v Σ_vv H_vᵀ + H_v Σ_vf H_fᵀ + H_f Σ_fv H_vᵀ + H_f Σ_ff H_fᵀ + R and a χ² gate (2 dof);
  the bearing innovation is wrapped, so a landmark behind the robot (bearing ≈ ±π) is matched;
* :func:`nearest_neighbour`: the gated pairs in increasing d², each observation and each
  landmark used at most once (mutual exclusion within the frame);
* :func:`jcbb`: joint compatibility branch and bound (Neira & Tardós 2001) for cluttered
  frames. The joint innovation covariance needs Σ_fafb for a ≠ b, which the protocol does not
  carry; it is taken as Σ_fav Σ_vv⁻¹ Σ_vfb, i.e. the landmarks are assumed independent given the
  robot pose: exact for the correlations through the robot pose (the ones that move every
  prediction of a frame together), the same marginals as the individual test. With
  f_a = K_a x_v + e_a, K_a = Σ_fav Σ_vv⁻¹, E_a = cov(e_a), the joint S is
  blockdiag(D_a) + C Σ_vv Cᵀ with C_a = H_v + H_f K_a and D_a = H_f E_a H_fᵀ + R, so by
  Woodbury d²_joint = Σ sᵢ − bᵀ Σ_vv (I + M Σ_vv)⁻¹ b with per-pair sums s, b, M: O(1) per
  node of the search.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np
import numpy.typing as npt
from scipy.stats import chi2

from ekf_fpga_slam.errors import ConfigError, StateError
from ekf_fpga_slam.models import SensorPose

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]


def repeated_ids(ids: npt.ArrayLike) -> BoolArray:
    """Return which detections of one frame carry a known id that another one carries too.

    The one rule for a repeated id within a frame, used wherever a frame is processed
    (:class:`~ekf_fpga_slam.softcore.core.SoftCore`, and through it the float64 reference
    run, the tests and the studies): **every** detection of that id is refused (counted as
    rejected). A landmark gives at most one detection per frame, so two detections with one
    id mean at least one of them is wrong (a reflection, a misread marker, one object split
    in two) and nothing in the frame says which. Keeping the first would trust the
    detector's output order, and a wrong update cannot be taken back out of an EKF; refusing
    them all costs at most that landmark's one observation in that frame.

    :param ids: the frame's ids (k,), −1 unknown
    :return: (k,) True where a known id occurs more than once
    """
    v = np.asarray(ids, dtype=np.int64).reshape(-1)
    _, inverse, counts = np.unique(v, return_inverse=True, return_counts=True)
    return np.asarray((v >= 0) & (counts[inverse] > 1), dtype=np.bool_)


@lru_cache(maxsize=256)
def chi2_gate(confidence: float, dof: int = 2) -> float:
    """Return the χ² threshold d² for ``confidence`` at ``dof`` degrees of freedom.

    :param confidence: probability mass inside the gate, in (0, 1)
    :param dof: degrees of freedom, ≥ 1
    :return: the threshold
    :raises ConfigError: if confidence is not in (0, 1) or dof < 1
    """
    if not 0.0 < confidence < 1.0:
        raise ConfigError(f'gate confidence must be in (0, 1), not {confidence!r}')
    if dof < 1:
        raise ConfigError(f'dof must be >= 1, not {dof!r}')
    return float(chi2.ppf(confidence, dof))


def _wrap(a: Array) -> Array:
    return np.asarray((a + np.pi) % (2.0 * np.pi) - np.pi, dtype=np.float64)


@dataclass(frozen=True)
class Predicted:
    """Predicted measurements of m landmarks and their Jacobians.

    :ivar z: predicted (range, bearing) (m, 2)
    :ivar Hv: ∂γ/∂x_v (m, 2, 3)
    :ivar Hf: ∂γ/∂f (m, 2, 2)
    :ivar valid: False where a landmark coincides with the sensor (m,)
    """

    z: Array
    Hv: Array
    Hf: Array
    valid: BoolArray


def predict_measurements(mu_v: Array, mu_f: Array, sensor: SensorPose) -> Predicted:
    """Vectorised γ(μ_v, μ_f) and its Jacobians for m landmarks (models.measurement_model).

    :param mu_v: robot pose (3,)
    :param mu_f: landmark positions (m, 2)
    :param sensor: the sensor's mounting pose
    :return: z, H_v, H_f and the validity mask
    """
    f = np.asarray(mu_f, dtype=np.float64).reshape(-1, 2)
    x, y, th = (float(c) for c in np.asarray(mu_v, dtype=np.float64).reshape(3))
    ct, st = math.cos(th), math.sin(th)
    xs = x + ct * sensor.x - st * sensor.y
    ys = y + st * sensor.x + ct * sensor.y
    dxs = -st * sensor.x - ct * sensor.y
    dys = ct * sensor.x - st * sensor.y
    dx = f[:, 0] - xs
    dy = f[:, 1] - ys
    q = dx * dx + dy * dy
    valid = q > 1e-18
    q = np.where(valid, q, 1.0)
    r = np.sqrt(q)
    m = f.shape[0]
    z = np.empty((m, 2))
    z[:, 0] = r
    z[:, 1] = _wrap(np.arctan2(dy, dx) - (th + sensor.yaw))
    Hf = np.empty((m, 2, 2))
    Hf[:, 0, 0] = dx / r
    Hf[:, 0, 1] = dy / r
    Hf[:, 1, 0] = -dy / q
    Hf[:, 1, 1] = dx / q
    Hv = np.empty((m, 2, 3))
    Hv[:, 0, 0] = -dx / r
    Hv[:, 0, 1] = -dy / r
    Hv[:, 0, 2] = -(dx * dxs + dy * dys) / r
    Hv[:, 1, 0] = dy / q
    Hv[:, 1, 1] = -dx / q
    Hv[:, 1, 2] = (dy * dxs - dx * dys) / q - 1.0
    return Predicted(z, Hv, Hf, np.asarray(valid, dtype=np.bool_))


def innovation_covariances(pred: Predicted, Sigma_vv: Array, Sigma_vf: Array,
                           Sigma_ff: Array, R: Array) -> Array:
    """Return S_a = H Σ Hᵀ + R for every candidate from its marginal blocks (11).

    :param pred: predicted measurements of the m candidates
    :param Sigma_vv: robot covariance (3, 3)
    :param Sigma_vf: cross covariances Σ_vfa (m, 3, 2)
    :param Sigma_ff: marginals Σ_fafa (m, 2, 2)
    :param R: measurement noise, (2, 2) or one per candidate (m, 2, 2)
    :return: S (m, 2, 2), symmetric
    :raises StateError: if the block shapes do not match the candidates
    """
    m = pred.z.shape[0]
    if Sigma_vf.shape != (m, 3, 2) or Sigma_ff.shape != (m, 2, 2):
        raise StateError(f'marginal blocks must have shapes ({m}, 3, 2) and ({m}, 2, 2), '
                         f'not {Sigma_vf.shape} and {Sigma_ff.shape}')
    Hv, Hf = pred.Hv, pred.Hf
    S = np.einsum('mij,jk,mlk->mil', Hv, Sigma_vv, Hv)
    B = np.einsum('mij,mjk,mlk->mil', Hv, Sigma_vf, Hf)
    S += B + np.swapaxes(B, 1, 2)
    S += np.einsum('mij,mjk,mlk->mil', Hf, Sigma_ff, Hf)
    S += R
    return np.asarray(0.5 * (S + np.swapaxes(S, 1, 2)), dtype=np.float64)


def mahalanobis(z: Array, z_pred: Array, S: Array, valid: BoolArray | None = None
                ) -> tuple[Array, Array]:
    """Return the wrap-safe innovations and squared Mahalanobis distances of k × m pairs.

    :param z: observations (range, bearing) (k, 2)
    :param z_pred: predicted measurements (m, 2)
    :param S: innovation covariances (m, 2, 2)
    :param valid: candidates that may be matched (m,); others get d² = inf
    :return: ν (k, m, 2) and d² (k, m); inf where S is not positive definite
    """
    zz = np.asarray(z, dtype=np.float64).reshape(-1, 2)
    nu = zz[:, None, :] - z_pred[None, :, :]
    nu[:, :, 1] = _wrap(nu[:, :, 1])
    a, b, c = S[:, 0, 0], S[:, 0, 1], S[:, 1, 1]
    det = a * c - b * b
    ok = (a > 0.0) & (det > 0.0)
    if valid is not None:
        ok &= valid
    safe = np.where(ok, det, 1.0)
    n0, n1 = nu[:, :, 0], nu[:, :, 1]
    d2 = (c * n0 * n0 - 2.0 * b * n0 * n1 + a * n1 * n1) / safe
    d2 = np.where(ok[None, :], d2, np.inf)
    return nu, np.asarray(d2, dtype=np.float64)


@dataclass(frozen=True)
class Association:
    """The outcome of associating k observations with m candidates.

    :ivar assignment: candidate position per observation, −1 when unassigned (k,)
    :ivar d2: the assigned pair's d², inf when unassigned (k,)
    :ivar min_d2: each observation's smallest d² over every candidate (k,)
    :ivar joint_d2: the joint d² of the chosen hypothesis (JCBB), or the sum of the pairs
    :ivar nodes: search nodes expanded (JCBB), 0 for nearest neighbour
    :ivar complete: False when JCBB stopped at its node budget (best found so far kept)
    """

    assignment: IntArray
    d2: Array
    min_d2: Array
    joint_d2: float
    nodes: int = 0
    complete: bool = True


def nearest_neighbour(d2: Array, gate: float, usable: BoolArray | None = None,
                      ambiguity_margin: float = 0.0) -> Association:
    """Greedy nearest neighbour with mutual exclusion: gated pairs in increasing d².

    With ``ambiguity_margin`` > 0 a pair is also refused when its observation has a second
    gated candidate, or its candidate a second gated observation, less than the margin
    farther (in d²): landmarks closer than the sensor resolves are then not updated from
    detections that could be either (``inf`` refuses every pair that is not unique in its
    row and column of the gate).

    :param d2: squared distances (k, m)
    :param gate: χ² threshold
    :param usable: candidates that may be assigned (m,) (others only count in ``min_d2``
        and in the ambiguity test)
    :param ambiguity_margin: d² margin by which a pair must beat its rivals, ≥ 0
    :return: the association
    :raises ConfigError: if the margin is negative or NaN
    """
    if not ambiguity_margin >= 0.0:
        raise ConfigError(f'ambiguity_margin must be >= 0, not {ambiguity_margin!r}')
    k, m = d2.shape
    min_d2 = d2.min(axis=1) if m else np.full(k, np.inf)
    dd = d2 if usable is None else np.where(usable[None, :], d2, np.inf)
    assignment = np.full(k, -1, dtype=np.int64)
    chosen = np.full(k, np.inf)
    eligible = dd <= gate
    if ambiguity_margin > 0.0 and k and m and eligible.any():
        g = np.where(d2 <= gate, d2, np.inf)
        row2 = np.partition(g, 1, axis=1)[:, 1] if m > 1 else np.full(k, np.inf)
        col2 = np.partition(g, 1, axis=0)[1, :] if k > 1 else np.full(m, np.inf)
        # d2[j, a] is the row's and the column's best; its rival is the second best.
        best_row = g.min(axis=1)
        best_col = g.min(axis=0)
        is_best = (g == best_row[:, None]) & (g == best_col[None, :])
        with np.errstate(invalid='ignore'):
            clear = ((row2[:, None] - g) >= ambiguity_margin) & (
                (col2[None, :] - g) >= ambiguity_margin)
        eligible &= is_best & clear
    js, as_ = np.nonzero(eligible)
    if js.size:
        order = np.argsort(dd[js, as_], kind='stable')
        used_obs: set[int] = set()
        used_cand: set[int] = set()
        for o in order.tolist():  # only the gated pairs, a few per observation
            j, a = int(js[o]), int(as_[o])
            if j in used_obs or a in used_cand:
                continue
            used_obs.add(j)
            used_cand.add(a)
            assignment[j] = a
            chosen[j] = dd[j, a]
    total = float(chosen[assignment >= 0].sum())
    return Association(assignment, chosen, np.asarray(min_d2, dtype=np.float64), total)


def jcbb(nu: Array, d2: Array, pred: Predicted, Sigma_vv: Array, Sigma_vf: Array,
         Sigma_ff: Array, R: Array, confidence: float, usable: BoolArray | None = None,
         max_nodes: int = 10000) -> Association:
    """Joint compatibility branch and bound: the largest jointly compatible hypothesis.

    Among hypotheses with the most pairings, the one with the smallest joint d² found is kept.
    Only individually compatible pairs (d² within the gate) are considered.

    :param nu: innovations (k, m, 2) from :func:`mahalanobis`
    :param d2: squared distances (k, m)
    :param pred: the candidates' predicted measurements
    :param Sigma_vv: robot covariance (3, 3)
    :param Sigma_vf: Σ_vfa (m, 3, 2)
    :param Sigma_ff: Σ_fafa (m, 2, 2)
    :param R: measurement noise, (2, 2) or one per candidate (m, 2, 2)
    :param confidence: χ² confidence of the individual and joint tests
    :param usable: candidates that may be assigned (m,)
    :param max_nodes: search budget; past it the best hypothesis found so far is returned
    :return: the association
    :raises ConfigError: if max_nodes < 1
    """
    if max_nodes < 1:
        raise ConfigError(f'jcbb max_nodes must be >= 1, not {max_nodes!r}')
    k, m = d2.shape
    min_d2 = d2.min(axis=1) if m else np.full(k, np.inf)
    dd = d2 if usable is None else np.where(usable[None, :], d2, np.inf)
    gate = chi2_gate(confidence, 2)
    compat = [np.flatnonzero(dd[j] <= gate) for j in range(k)]
    compat = [c[np.argsort(dd[j, c], kind='stable')] for j, c in enumerate(compat)]
    obs = [j for j in range(k) if compat[j].size]
    obs.sort(key=lambda j: compat[j].size)  # the most constrained first
    none = Association(np.full(k, -1, dtype=np.int64), np.full(k, np.inf),
                       np.asarray(min_d2, dtype=np.float64), 0.0)
    if not obs:
        return none
    # Per candidate: C_a = H_v + H_f K_a, D_a = H_f E_a H_fᵀ + R (module docstring).
    jitter = 1e-12 * max(float(np.trace(Sigma_vv)), 1e-30) * np.eye(3)
    K = np.linalg.solve(Sigma_vv + jitter, Sigma_vf).transpose(0, 2, 1)       # (m, 2, 3)
    E = Sigma_ff - np.einsum('mij,mjk->mik', K, Sigma_vf)
    C = pred.Hv + np.einsum('mij,mjk->mik', pred.Hf, K)
    D = np.einsum('mij,mjk,mlk->mil', pred.Hf, E, pred.Hf) + R
    Dinv = np.linalg.inv(0.5 * (D + np.swapaxes(D, 1, 2)))
    CtDi = np.einsum('mji,mjk->mik', C, Dinv)                                   # (m, 3, 2)
    Mc = np.einsum('mij,mjk->mik', CtDi, C)                                     # (m, 3, 3)
    thresholds = [0.0] + [chi2_gate(confidence, 2 * p) for p in range(1, len(obs) + 1)]
    eye3 = np.eye(3)

    def pair_terms(j: int, a: int) -> tuple[float, Array]:
        v = nu[j, a]
        return float(v @ Dinv[a] @ v), CtDi[a] @ v

    def joint(s: float, b: Array, M: Array) -> float:
        x = np.linalg.solve(eye3 + M @ Sigma_vv, b)
        return s - float(b @ Sigma_vv @ x)

    best: list[int] = [-1] * k
    best_pairs = 0
    best_d2 = math.inf
    nodes = 0
    complete = True
    hyp: list[int] = [-1] * k
    used: set[int] = set()

    def search(pos: int, pairs: int, s: float, b: Array, M: Array, jd2: float) -> None:
        nonlocal best, best_pairs, best_d2, nodes, complete
        nodes += 1
        if nodes > max_nodes:
            complete = False
            return
        if pos == len(obs):
            if pairs > best_pairs or (pairs == best_pairs and jd2 < best_d2):
                best, best_pairs, best_d2 = list(hyp), pairs, jd2
            return
        j = obs[pos]
        for a in compat[j].tolist():
            if a in used:
                continue
            ps, pb = pair_terms(j, a)
            s2, b2, M2 = s + ps, b + pb, M + Mc[a]
            d2j = joint(s2, b2, M2)
            if d2j <= thresholds[pairs + 1]:
                hyp[j] = a
                used.add(a)
                search(pos + 1, pairs + 1, s2, b2, M2, d2j)
                used.discard(a)
                hyp[j] = -1
                if not complete:
                    return
        if pairs + len(obs) - pos - 1 > best_pairs:
            search(pos + 1, pairs, s, b, M, jd2)

    search(0, 0, 0.0, np.zeros(3), np.zeros((3, 3)), 0.0)
    assignment = np.asarray(best, dtype=np.int64)
    chosen = np.full(k, np.inf)
    sel = assignment >= 0
    chosen[sel] = dd[np.flatnonzero(sel), assignment[sel]]
    return Association(assignment, chosen, np.asarray(min_d2, dtype=np.float64),
                       best_d2 if best_pairs else 0.0, nodes, complete)


def associate(z: Array, mu_v: Array, Sigma_vv: Array, mu_f: Array, Sigma_vf: Array,
              Sigma_ff: Array, R: Array, sensor: SensorPose, usable: BoolArray | None = None,
              *, gate_confidence: float = 0.99, use_jcbb: bool = False,
              jcbb_max_nodes: int = 10000, ambiguity_margin: float = 0.0
              ) -> tuple[Association, Array, bool]:
    """Associate k observations with m candidates from their marginal blocks.

    The soft-core's per-frame association: individual gate, then nearest neighbour or JCBB.
    JCBB is used when asked for and k > 1; when it stops at its budget with nothing paired,
    nearest neighbour decides (the returned ``nodes`` still count JCBB's search).

    :param z: observations (range, bearing) (k, 2)
    :param mu_v: robot pose (3,)
    :param Sigma_vv: robot covariance (3, 3)
    :param mu_f: candidate means (m, 2)
    :param Sigma_vf: Σ_vfa (m, 3, 2)
    :param Sigma_ff: Σ_fafa (m, 2, 2)
    :param R: measurement noise, (2, 2) or one per candidate (m, 2, 2)
    :param sensor: the sensor's mounting pose
    :param usable: candidates that may be assigned (m,)
    :param gate_confidence: χ² confidence of the gate
    :param use_jcbb: joint compatibility instead of nearest neighbour
    :param jcbb_max_nodes: JCBB search budget
    :param ambiguity_margin: nearest neighbour's ambiguity margin (:func:`nearest_neighbour`)
    :return: the association, d² (k, m) of every pair, and whether JCBB decided
    :raises StateError: if the block shapes do not match the candidates
    :raises ConfigError: on a bad gate, budget or margin
    """
    pred = predict_measurements(mu_v, mu_f, sensor)
    S = innovation_covariances(pred, Sigma_vv, Sigma_vf, Sigma_ff, R)
    return associate_predicted(z, pred, S, Sigma_vv, Sigma_vf, Sigma_ff, R, usable,
                               gate_confidence=gate_confidence, use_jcbb=use_jcbb,
                               jcbb_max_nodes=jcbb_max_nodes,
                               ambiguity_margin=ambiguity_margin)


def associate_predicted(z: Array, pred: Predicted, S: Array, Sigma_vv: Array,
                        Sigma_vf: Array, Sigma_ff: Array, R: Array,
                        usable: BoolArray | None = None, *, gate_confidence: float = 0.99,
                        use_jcbb: bool = False, jcbb_max_nodes: int = 10000,
                        ambiguity_margin: float = 0.0) -> tuple[Association, Array, bool]:
    """:func:`associate` from the candidates' predicted measurements and covariances.

    :param z: observations (range, bearing) (k, 2)
    :param pred: the candidates' predicted measurements (:func:`predict_measurements`)
    :param S: their innovation covariances (m, 2, 2) (:func:`innovation_covariances`)
    :param Sigma_vv: robot covariance (3, 3)
    :param Sigma_vf: Σ_vfa (m, 3, 2)
    :param Sigma_ff: Σ_fafa (m, 2, 2)
    :param R: measurement noise, (2, 2) or one per candidate (m, 2, 2)
    :param usable: candidates that may be assigned (m,)
    :param gate_confidence: χ² confidence of the gate
    :param use_jcbb: joint compatibility instead of nearest neighbour
    :param jcbb_max_nodes: JCBB search budget
    :param ambiguity_margin: nearest neighbour's ambiguity margin (:func:`nearest_neighbour`)
    :return: as :func:`associate`
    :raises ConfigError: on a bad gate, budget or margin
    """
    nu, d2 = mahalanobis(z, pred.z, S, pred.valid)
    gate = chi2_gate(gate_confidence, 2)
    if use_jcbb and d2.shape[0] > 1:
        jc = jcbb(nu, d2, pred, Sigma_vv, Sigma_vf, Sigma_ff, R, gate_confidence, usable,
                  jcbb_max_nodes)
        if jc.complete or np.any(jc.assignment >= 0):
            return jc, d2, True
        nn = nearest_neighbour(d2, gate, usable, ambiguity_margin)
        return replace(nn, nodes=jc.nodes, complete=False), d2, False
    return nearest_neighbour(d2, gate, usable, ambiguity_margin), d2, False
