"""The one driver of the float64 reference, and the one duplicate-id rule.

The soft-core is the only soft-core: the reference run (``run_reference``), the pipeline,
the accelerator scenarios and the tests all drive it, the reference through
``ReferenceAccelerator``. A known id repeated within one frame is refused whole
(``repeated_ids``); the tests below fail if any of them keeps one of the detections (as the
soft-core once kept the first) or if the drivers disagree again.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ekf_fpga_slam.bags.streams import DetectionFrame, InputBag, OdomSeries
from ekf_fpga_slam.bench.scenario import Scenario
from ekf_fpga_slam.evaluation.offline import run_reference
from ekf_fpga_slam.evaluation.pipeline import run_pipeline
from ekf_fpga_slam.protocol import Augment, Predict, Request, Status
from ekf_fpga_slam.reference import BlockReferenceEkf, ReferenceAccelerator, ReferenceEkf
from ekf_fpga_slam.softcore.association import repeated_ids
from ekf_fpga_slam.softcore.config import SoftCoreConfig
from ekf_fpga_slam.softcore.core import SoftCore

_S = 1_000_000_000
PARAMS = {'range_std': 0.05, 'bearing_std': 0.01, 'v_std': 0.05, 'omega_std': 0.02}


@given(st.lists(st.integers(-1, 6), max_size=12))
def test_repeated_ids_marks_every_detection_of_a_repeated_known_id(ids: list[int]) -> None:
    mask = repeated_ids(np.array(ids, dtype=np.int64))
    assert mask.tolist() == [i >= 0 and ids.count(i) > 1 for i in ids]


def test_repeated_ids_of_an_empty_frame() -> None:
    assert repeated_ids(np.zeros(0, dtype=np.int64)).shape == (0,)


def _bag(frame_ids: list[list[int]]) -> InputBag:
    """A still robot seeing landmark i at (1 + 0.5 i, 0.3 i − 1) in the sensor frame, one
    frame a second; a repeated id's second detection lies 0.4 m beside the first."""
    n = len(frame_ids)
    odom = OdomSeries(np.arange(n + 1, dtype=np.int64) * _S, np.zeros(n + 1), np.zeros(n + 1))
    frames = []
    for k, ids in enumerate(frame_ids):
        xy = np.array([[1.0 + 0.5 * i, 0.3 * i - 1.0 + 0.4 * ids[:j].count(i)]
                       for j, i in enumerate(ids)]).reshape(-1, 2)
        frames.append(DetectionFrame(k * _S + _S // 2, xy, np.array(ids, dtype=np.int64)))
    return InputBag(odom, frames)


@pytest.mark.parametrize('run', ['reference', 'pipeline'])
def test_a_repeated_id_is_refused_whole_by_every_driver(run: str) -> None:
    bag = _bag([[3, 3, 5], [3, 5, 7]])
    if run == 'reference':
        out = run_reference(bag, PARAMS)
        ids, totals = sorted(out.estimates.final_map.ids.tolist()), out.totals
    else:
        res = run_pipeline(bag, PARAMS, precision='float64')
        ids, totals = sorted(res.estimates.final_map.ids.tolist()), res.totals
    # frame 1: both detections of 3 refused, 5 added; frame 2: 3 and 7 added, 5 updated
    assert ids == [3, 5, 7]
    assert totals['rejected'] == 2 and totals['new_landmarks'] == 3
    assert totals['known_gated'] == 0 and totals['updates'] == 1


def test_the_reference_and_the_pipeline_agree_on_one_world() -> None:
    bag = _bag([[3, 3, 5], [3, 5, 7], [7, 7, 3, 5], [5]])
    ref = run_reference(bag, PARAMS)
    run = run_pipeline(bag, PARAMS, precision='float64')
    np.testing.assert_allclose(run.estimates.poses.poses, ref.estimates.poses.poses, atol=1e-9)
    np.testing.assert_array_equal(run.estimates.final_map.ids, ref.estimates.final_map.ids)
    np.testing.assert_allclose(run.estimates.final_map.xy, ref.estimates.final_map.xy,
                               atol=1e-9)
    assert ref.totals == run.totals


def test_reference_accelerator_sequencing_and_refusals() -> None:
    acc = ReferenceAccelerator(np.zeros(3), np.eye(3) * 1e-4)
    F, Q = np.eye(3), np.eye(3) * 1e-6
    assert acc.handle(Request(1, 1, Predict(np.zeros(3), F, Q))).status == Status.OK
    assert acc.handle(Request(1, 1, Predict(np.zeros(3), F, Q))).status == Status.DUPLICATE
    gap = acc.handle(Request(3, 1, Predict(np.zeros(3), F, Q)))
    assert gap.status == Status.OUT_OF_ORDER and gap.error == 'seq must be 2'
    before = acc.ekf.Sigma.copy()
    bad = acc.handle(Request(2, 1, Augment(4, np.ones(2), np.eye(2, 3), np.eye(2),
                                           np.eye(2)), read=(5,)))
    assert bad.status == Status.REJECTED and bad.error == 'read indices must be < 1, not [5]'
    np.testing.assert_array_equal(acc.ekf.Sigma, before)
    acc.fail_next = Status.CAPACITY
    assert acc.handle(Request(3, 1, Predict(np.zeros(3), F, Q))).status == Status.CAPACITY
    assert acc.ekf.n_features == 0


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 1000), delete_every=st.sampled_from([0, 3]))
def test_block_reference_equals_the_dense_one_under_the_soft_core(seed: int,
                                                                  delete_every: int) -> None:
    sc = Scenario(seed=seed, landmarks=20, delete_every=delete_every)
    block = ReferenceAccelerator(sc.ref.mu_v, sc.ref.Sigma[:3, :3], dense=False)
    assert isinstance(block.ekf, BlockReferenceEkf) and type(sc.ref) is ReferenceEkf
    seq = 0
    for ops in sc.frames(25):
        for op in ops:
            seq += 1
            assert block.handle(Request(seq, 1, op)).status == Status.OK
    np.testing.assert_allclose(block.ekf.Sigma, sc.ref.Sigma, atol=1e-12)
    np.testing.assert_allclose(block.ekf.mu, sc.ref.mu, atol=1e-12)


def test_scenario_ops_are_the_soft_cores() -> None:
    sc = Scenario(seed=2, landmarks=20, delete_every=3)
    kinds = {type(op).__name__ for ops in sc.frames(40) for op in ops}
    assert {'Reset', 'Predict', 'Augment', 'Update', 'Delete'} <= kinds
    assert sc.core.n_features == sc.ref.n_features
    assert sorted(sc.core.landmark_ids.tolist()) == sorted(sc.ref.ids)
    assert isinstance(sc.core, SoftCore) and isinstance(sc.core.config, SoftCoreConfig)
