"""What the soft-core reports: per-frame statistics, association pairs, totals, estimates."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class FrameStats:
    """What one landmark frame did (for /diagnostics).

    :ivar stamp_ns: the frame's stamp
    :ivar observations: detections in the frame
    :ivar known: detections with a known id (≥ 0)
    :ivar candidates: mapped landmarks considered for the frame (read back)
    :ivar associated: unknown-id detections associated with a mapped landmark
    :ivar updates: Update requests applied
    :ivar rejected: detections discarded: ambiguous (inside the new-landmark threshold but not
        assigned), every detection of a known id repeated within the frame, or invalid
        (range ≈ 0)
    :ivar new_landmarks: landmarks augmented into the accelerator's state
    :ivar tentative_created: tentative landmarks started
    :ivar tentative_expired: tentative landmarks dropped unconfirmed
    :ivar tentative: tentative landmarks held after the frame
    :ivar deleted: landmarks deleted
    :ivar failed_ops: requests the accelerator did not apply
    :ivar jcbb: whether JCBB decided the association
    :ivar jcbb_nodes: JCBB search nodes expanded
    :ivar n_features: landmarks in the state after the frame
    :ivar deferred: earlier sightings of the landmarks confirmed in this frame applied as
        updates (counted in ``updates`` too; see ``tentative_mode``)
    """

    stamp_ns: int
    observations: int
    known: int
    candidates: int
    associated: int
    updates: int
    rejected: int
    new_landmarks: int
    tentative_created: int
    tentative_expired: int
    tentative: int
    deleted: int
    failed_ops: int
    jcbb: bool
    jcbb_nodes: int
    n_features: int
    deferred: int = 0


@dataclass(frozen=True)
class AssociationPair:
    """One observation matched to a landmark in the last frame (for markers).

    :ivar obs: the detection's position in the frame
    :ivar index: the landmark's feature index at association time
    :ivar landmark_id: its external id (−1 when unknown)
    :ivar d2: the pair's squared Mahalanobis distance (0 for known ids)
    :ivar observed: where the detection puts the landmark in ``map`` (2,)
    :ivar landmark: the landmark's mean at association time (2,)
    """

    obs: int
    index: int
    landmark_id: int
    d2: float
    observed: tuple[float, float]
    landmark: tuple[float, float]


@dataclass
class Totals:
    """Counters since start (for /diagnostics)."""

    odometry: int = 0
    frames: int = 0
    requests: int = 0
    replies: int = 0
    ignored_replies: int = 0
    updates: int = 0
    associated: int = 0
    rejected: int = 0
    new_landmarks: int = 0
    deleted: int = 0
    failed_ops: int = 0
    capacity_refused: int = 0
    accel_restarts: int = 0
    replayed_ops: int = 0
    replay_mismatches: int = 0
    map_resets: int = 0
    resyncs: int = 0
    log_forgotten: int = 0
    dropped_inputs: int = 0
    deferred_updates: int = 0
    deferred_refused: int = 0
    known_gated: int = 0


@dataclass(frozen=True)
class Estimate:
    """The robot pose estimate after one input, at the input's stamp.

    :ivar stamp_ns: the input's stamp [ns]
    :ivar mu_v: pose (3,)
    :ivar Sigma_vv: its covariance (3, 3)
    :ivar frame: True after a frame (its updates applied), False after an odometry sample
    """

    stamp_ns: int
    mu_v: Array
    Sigma_vv: Array
    frame: bool

