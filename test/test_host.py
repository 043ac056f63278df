"""The host backend: packed one-pass kernel, HostStore, and the Backend adapter."""
from __future__ import annotations

import copy
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ekf_fpga_slam.accelerator.backend import Backend, invert, make_backend
from ekf_fpga_slam.accelerator.config import AcceleratorConfig
from ekf_fpga_slam.accelerator.host import HostBackend, HostStore
from ekf_fpga_slam.accelerator.host_kernels import (
    MAX_RANK,
    Downdater,
    PanelLayout,
    compile_kernel,
)
from ekf_fpga_slam.accelerator.schedule import (
    augment_schedule,
    delete_schedule,
    predict_schedule,
    read_schedule,
    reset_schedule,
    update_schedule,
)
from ekf_fpga_slam.accelerator.store import BankedStore
from ekf_fpga_slam.bench.scenario import R_NOISE, Scenario
from ekf_fpga_slam.errors import CapacityError, ConfigError, NumericalError, StateError
from ekf_fpga_slam.protocol import Augment, Delete, Operation, Predict, Reset, Update

KERNELS = ['c', 'blas'] if compile_kernel() is not None else ['blas']
F32_REL = 2e-5


def _packed(lay: PanelLayout, A: np.ndarray, dtype: type) -> np.ndarray:
    d = A.shape[0]
    S = np.zeros(lay.size, dtype)
    i, j = np.tril_indices(d)
    S[lay.index(i, j)] = A[i, j]
    return S


# -- the kernel --------------------------------------------------------------------------------
@pytest.mark.parametrize('kernel', KERNELS)
@pytest.mark.parametrize('dtype', [np.float32, np.float64])
@pytest.mark.parametrize(('d', 'cap', 'h'), [(1, 4, 2), (37, 90, 8), (64, 64, 16), (130, 131, 7)])
@pytest.mark.parametrize('r', [1, 2, 5, MAX_RANK])
def test_downdate_matches_dense(kernel: str, dtype: type, d: int, cap: int, h: int,
                                r: int) -> None:
    rng = np.random.default_rng(d * 10 + r)
    lay = PanelLayout(cap, h)
    A = rng.standard_normal((d, d))
    A = A + A.T
    S = _packed(lay, A, dtype)
    L = rng.standard_normal((r, d + 3)).astype(dtype)
    before = S.copy()
    Downdater(lay, np.dtype(dtype), kernel, threads=2)(S, d, L)
    exp = A - L[:, :d].astype(np.float64).T @ L[:, :d].astype(np.float64)
    i, j = np.tril_indices(d)
    tol = 1e-4 if dtype == np.float32 else 1e-12
    np.testing.assert_allclose(S[lay.index(i, j)], exp[i, j], atol=tol * 10, rtol=tol)
    # nothing past the active rows is touched
    tail = slice(lay.used(d), None)
    assert np.array_equal(S[tail], before[tail])


@pytest.mark.parametrize('kernel', KERNELS)
def test_downdate_is_in_place_without_temporaries(kernel: str) -> None:
    d = 600
    lay = PanelLayout(d)
    S = np.zeros(lay.size, np.float32)
    view = S[lay.row_offset[d - 1]:]
    L = np.ones((2, d), np.float32)
    k = Downdater(lay, np.dtype(np.float32), kernel)
    tracemalloc.start()
    k(S, d, L)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert np.shares_memory(view, S)
    assert view[0] == pytest.approx(-2.0)          # the update is visible through the view
    assert peak < S.nbytes / 20, f'peak {peak} B vs triangle {S.nbytes} B'


def test_downdate_rejects_bad_input() -> None:
    lay = PanelLayout(10)
    k = Downdater(lay, np.dtype(np.float32), KERNELS[0])
    S = np.zeros(lay.size, np.float32)
    with pytest.raises(StateError, match=r'L must be \(r, >= 10\)'):
        k(S, 10, np.zeros((MAX_RANK + 1, 10), np.float32))
    with pytest.raises(StateError, match='must be float32'):
        k(S, 10, np.zeros((2, 10)))
    with pytest.raises(StateError, match='S must be flat'):
        k(S[:5], 10, np.zeros((2, 10), np.float32))
    with pytest.raises(ConfigError, match="kernel must be one of"):
        Downdater(lay, np.dtype(np.float32), 'fortran')
    with pytest.raises(ConfigError, match='dtype must be float32 or float64'):
        Downdater(lay, np.dtype(np.int32))


def test_layout_split_balances_area() -> None:
    lay = PanelLayout(1000, 10)
    parts = lay.split(1000, 2)
    assert parts[0][0] == 0 and parts[-1][1] == 100
    areas = [lay.panel_offset(b) - lay.panel_offset(a) for a, b in parts]
    assert abs(areas[0] - areas[1]) / sum(areas) < 0.03


# -- HostStore against the reference ----------------------------------------------------------
def _store_for(sc: Scenario, **kw: object) -> HostStore:
    return HostStore(64, mu_v=sc.ref.mu_v, Sigma_vv=sc.ref.Sigma[:3, :3], panel_rows=8,
                     **kw)  # type: ignore[arg-type]


def _compare(h: HostStore, sc: Scenario) -> None:
    ref = sc.ref
    scale = np.abs(ref.Sigma).max()
    np.testing.assert_allclose(h.to_dense(), ref.Sigma, atol=F32_REL * scale, rtol=0)
    np.testing.assert_allclose(h.mean(), ref.mu, atol=2e-5, rtol=0)
    n = ref.n_features
    assert h.n_features == n
    if n:
        blocks = np.array([ref.Sigma[3 + 2 * i:5 + 2 * i, 3 + 2 * i:5 + 2 * i] for i in range(n)])
        np.testing.assert_allclose(h.marginals(), blocks, atol=F32_REL * scale)
        cross = np.array([ref.Sigma[:3, 3 + 2 * i:5 + 2 * i] for i in range(n)])
        np.testing.assert_allclose(h.cross(), cross, atol=F32_REL * scale)
        np.testing.assert_allclose(h.landmark_means(), ref.mu[3:].reshape(n, 2), atol=2e-5)
        assert h.landmark_ids().tolist() == ref.ids


@pytest.mark.parametrize('kernel', KERNELS)
@pytest.mark.parametrize('fuse', [1, 3])
@pytest.mark.parametrize('dtype', ['float32', 'float64'])
def test_host_store_follows_reference(kernel: str, fuse: int, dtype: str) -> None:
    sc = Scenario(seed=3, landmarks=40, delete_every=7)
    h = _store_for(sc, kernel=kernel, fuse=fuse, dtype=dtype)
    for ops in sc.frames(60):
        for op in ops:
            h.apply(op)
        _compare(h, sc)                 # also mid-stream, with downdates still pending
    if dtype == 'float64':
        np.testing.assert_allclose(h.to_dense(), sc.ref.Sigma, atol=1e-12)
    assert h.passes > 0 and h.kernel_name == kernel


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), per_frame=st.integers(1, 5), fuse=st.integers(1, 4),
       delete_every=st.sampled_from([0, 3, 5]), frames=st.integers(1, 25))
def test_host_store_hypothesis(seed: int, per_frame: int, fuse: int, delete_every: int,
                               frames: int) -> None:
    sc = Scenario(seed=seed, landmarks=25, per_frame=per_frame, delete_every=delete_every)
    h = _store_for(sc, fuse=fuse)
    for ops in sc.frames(frames):
        for op in ops:
            h.apply(op)
    _compare(h, sc)
    h.flush()
    assert h.pending_rank == 0
    _compare(h, sc)


def test_update_makes_one_pass_in_place() -> None:
    sc = Scenario(seed=1, landmarks=30)
    h = _store_for(sc)
    ops = [op for frame in sc.frames(30) for op in frame]
    for op in ops:
        h.apply(op)
    ff, svf = h.ff, h.Svf
    view = ff[:h.layout.used(2 * h.n_features)]
    before = view.copy()
    passes = h.passes
    h.predict(h.mu_v, np.eye(3), np.zeros((3, 3)))
    h.update(0, np.array([0.01, 0.0]), np.array([[-1.0, 0, 0], [0, -1, -1.0]]), np.eye(2),
             R_NOISE)
    assert h.passes == passes + 1
    h.sync()                                           # the pass may still be in flight
    assert h.ff is ff and h.Svf is svf and np.shares_memory(view, h.ff)
    assert not np.array_equal(view, before)


def test_update_allocates_no_covariance_sized_temporary() -> None:
    rng = np.random.default_rng(2)
    h = HostStore(300, mu_v=np.zeros(3), Sigma_vv=np.eye(3) * 1e-4)
    for _ in range(300):
        h.augment(rng.uniform(-20, 20, 2), np.hstack([np.eye(2), rng.normal(0, 1, (2, 1))]),
                  np.eye(2), R_NOISE, -1)
    m = h.dim
    dense_copy = m * m * 4
    op = Update(150, np.array([0.02, -0.01]), np.array([[-0.7, -0.7, 0.0], [0.1, -0.1, -1.0]]),
                np.array([[0.7, 0.7], [-0.1, 0.1]]), R_NOISE)
    h.predict(h.mu_v, np.eye(3), np.eye(3) * 1e-6)
    tracemalloc.start()
    h.apply(op)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert h.passes == 1
    assert peak < dense_copy / 10, f'peak {peak} B vs one covariance {dense_copy} B'


def test_predictions_are_deferred_and_composed() -> None:
    sc = Scenario(seed=4, landmarks=20)
    h = _store_for(sc)
    for ops in sc.frames(10):
        for op in ops:
            h.apply(op)
    ref = copy.deepcopy(sc.ref)
    svf = h.Svf.copy()
    rng = np.random.default_rng(0)
    for _ in range(3):
        F = np.eye(3)
        F[:2, 2] = rng.normal(0, 0.1, 2)
        op = Predict(ref.mu_v + 0.01, F, np.eye(3) * 1e-5)
        h.apply(op)
        ref.apply(op)
    assert np.array_equal(h.Svf, svf)                  # not applied yet …
    n = h.n_features
    np.testing.assert_allclose(h.cross(), np.array(
        [ref.Sigma[:3, 3 + 2 * i:5 + 2 * i] for i in range(n)]), atol=1e-6)
    np.testing.assert_allclose(h.to_dense(), ref.Sigma, atol=1e-6)   # … reads account for it
    h.flush()
    assert not np.array_equal(h.Svf, svf)
    np.testing.assert_allclose(h.to_dense(), ref.Sigma, atol=1e-6)


def test_errors_are_typed_and_leave_the_state_alone() -> None:
    sc = Scenario(seed=5, landmarks=10)
    h = HostStore(2, mu_v=np.zeros(3), Sigma_vv=np.eye(3) * 1e-4)
    aug = Augment(-1, np.array([1.0, 2.0]), np.eye(2, 3), np.eye(2), R_NOISE)
    assert h.apply(aug) == 0
    assert h.apply(aug) == 1
    with pytest.raises(CapacityError, match='landmarks must be <= capacity 2, not 3'):
        h.apply(aug)
    with pytest.raises(StateError, match='feature index must be < 2, not 5'):
        h.apply(Update(5, np.zeros(2), np.zeros((2, 3)), np.eye(2), R_NOISE))
    with pytest.raises(StateError, match='feature index must be < 2, not 7'):
        h.apply(Delete(7))
    with pytest.raises(StateError, match='feature index must be < 2, not 3'):
        h.marginals([0, 3])
    dense = h.to_dense()
    bad_R = -np.eye(2) * 10.0
    with pytest.raises(NumericalError, match='S must be positive definite'):
        h.apply(Update(0, np.ones(2), np.zeros((2, 3)), np.eye(2), bad_R))
    np.testing.assert_array_equal(h.to_dense(), dense)
    with pytest.raises(StateError, match='correct\\(\\) must follow innovation\\(\\)'):
        h.correct(np.zeros(2))
    with pytest.raises(StateError, match='state dimension must be <= 4'):
        h.to_dense(max_dim=4)
    with pytest.raises(StateError, match=r'row indices must be in \[0, 7\)'):
        h.gather([9], [0])
    for bad, msg in ((dict(capacity=-1), 'capacity must be an integer >= 0, not -1'),
                     (dict(capacity=3, dtype='float16'), "dtype must be 'float32'"),
                     (dict(capacity=3, fuse=0), r'fuse must be an integer in \[1, 8\], not 0')):
        with pytest.raises(ConfigError, match=msg):
            HostStore(**bad)  # type: ignore[arg-type]
    del sc


def test_gather_reads_the_valid_triangle() -> None:
    sc = Scenario(seed=6, landmarks=20)
    h = _store_for(sc, fuse=4)
    for ops in sc.frames(15):
        for op in ops:
            h.apply(op)
    assert h.pending_rank > 0 or h.passes > 0
    ref = sc.ref.Sigma
    rows, cols = np.array([0, 2, 5, 8]), np.array([7, 1, 3, 3])
    np.testing.assert_allclose(h.gather(rows, cols), ref[np.ix_(rows, cols)], atol=1e-5)
    np.testing.assert_allclose(h.gather(rows, cols, pairs=True), ref[rows, cols], atol=1e-5)
    np.testing.assert_allclose(h.row(4), ref[4], atol=1e-5)


# -- the Backend adapter: host, emulate and reference on the same schedules --------------------
class Driver:
    """Runs protocol operations through a Backend the way the Accelerator sequences them."""

    def __init__(self, backend: str, capacity: int = 64) -> None:
        precision = 'float64' if backend == 'reference' else 'float32'
        self.config = AcceleratorConfig(backend=backend, capacity=capacity,
                                        precision=precision)
        self.store = BankedStore(self.config)
        self.backend: Backend = make_backend(self.config)

    def apply(self, op: Operation) -> None:
        st_, b, cfg = self.store, self.backend, self.config
        cast = b.cast
        m, j = st_.dim, cfg.buffer
        if isinstance(op, Predict):
            b.predict(st_, predict_schedule(m, j, landmark_noise=op.Qf > 0), cast(op.mu_v),
                      cast(op.F), cast(op.Q), cast(np.array([[op.Qf]])))
        elif isinstance(op, Update):
            sched = update_schedule(m, op.index, j, cfg.schedule)
            H = cast(np.hstack([op.Hv, op.Hf]))
            S = b.innovation(st_, sched, H, cast(op.R))
            b.correct(st_, sched, H, invert(S, b.dtype), cast(op.nu))
        elif isinstance(op, Augment):
            st_.require(m + 2)
            b.augment(st_, augment_schedule(m, j), cast(op.mu_f), cast(op.Gv), cast(op.Gz),
                      cast(op.R))
        elif isinstance(op, Delete):
            b.delete(st_, delete_schedule(m, op.index))
        elif isinstance(op, Reset):
            b.reset(st_, reset_schedule(), op.mu_v, op.Sigma_vv)

    def read(self) -> list[np.ndarray]:
        n = self.store.n_features
        return [np.asarray(v, dtype=np.float64)
                for v in self.backend.read(self.store, read_schedule(self.store.dim,
                                                                     tuple(range(n)), True))]


@pytest.mark.parametrize('landmark_noise', [0.0, 1e-5])
@pytest.mark.parametrize('other', ['emulate', 'reference'])
def test_host_backend_agrees_with_other_backends(other: str, landmark_noise: float) -> None:
    sc = Scenario(seed=8, landmarks=30, delete_every=6, landmark_noise=landmark_noise)
    drivers = [Driver('host'), Driver(other)]
    for d in drivers:
        d.apply(Reset(sc.ref.mu_v, sc.ref.Sigma[:3, :3]))
    assert isinstance(drivers[0].backend, HostBackend)
    for ops in sc.frames(40):
        for op in ops:
            for d in drivers:
                d.apply(op)
        a, b = drivers[0].read(), drivers[1].read()
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert x.shape == y.shape
            np.testing.assert_allclose(x, y, atol=5e-5, rtol=1e-4)
        assert drivers[0].store.dim == drivers[1].store.dim
    np.testing.assert_array_equal(drivers[0].store.reads, drivers[1].store.reads)
    np.testing.assert_array_equal(drivers[0].store.writes, drivers[1].store.writes)
    host = drivers[0].backend
    assert isinstance(host, HostBackend)
    np.testing.assert_allclose(host.to_dense(), sc.ref.Sigma, atol=5e-5)
    np.testing.assert_allclose(host.landmark_means(),
                               sc.ref.mu[3:].reshape(-1, 2), atol=5e-5)


@pytest.mark.parametrize('other', ['emulate', 'reference'])
def test_accelerator_with_host_backend_answers_like_the_others(other: str) -> None:
    from ekf_fpga_slam.accelerator.machine import Accelerator
    from ekf_fpga_slam.protocol import Request

    sc = Scenario(seed=9, landmarks=30, delete_every=5)
    accels = [Accelerator(AcceleratorConfig(backend=b, capacity=40,
                                            precision='float64' if b == 'reference'
                                            else 'float32'),
                          sc.ref.mu_v, sc.ref.Sigma[:3, :3], accel_epoch=1)
              for b in ('host', other)]
    if other == 'reference':          # its schedules run (6) per update: the host's too
        accels[0].backend.host.fuse = 1  # type: ignore[attr-defined]
    assert accels[0].backend.frame_updates == accels[1].backend.frame_updates
    seq = 0
    for ops in sc.frames(30):
        for op in ops:
            seq += 1
            n = accels[0].n_features + {Augment: 1, Delete: -1}.get(type(op), 0)
            read = tuple(range(min(n, 6)))
            replies = [a.handle(Request(seq, 1, op, read=read, marginals=True))
                       for a in accels]
            h, o = replies
            assert h.ok and o.ok, (h.error, o.error)
            assert h.n_features == o.n_features == sc.ref.n_features or op is not ops[-1]
            assert h.read == o.read and h.ids == o.ids
            for field in ('mu_v', 'Sigma_vv', 'mu_f', 'Sigma_vf', 'Sigma_ff'):
                np.testing.assert_allclose(getattr(h, field), getattr(o, field),
                                           atol=5e-5, rtol=1e-4, err_msg=field)
            assert h.cycles == o.cycles
    ids_h, xy_h, cov_h = accels[0].landmarks()
    ids_o, xy_o, cov_o = accels[1].landmarks()
    assert ids_h.tolist() == ids_o.tolist()
    np.testing.assert_allclose(xy_h, xy_o, atol=5e-5)
    np.testing.assert_allclose(cov_h, cov_o, atol=5e-5)
    np.testing.assert_allclose(accels[0].mean(), accels[1].mean(), atol=5e-5)
    rep_h, rep_o = accels[0].iteration_report(), accels[1].iteration_report()
    assert rep_h is not None and rep_o is not None
    assert rep_h.cycles == rep_o.cycles and rep_h.flops == rep_o.flops
    if other == 'emulate':                            # same precision: same bytes per bank
        assert rep_h.bank_bytes == rep_o.bank_bytes


def test_host_backend_allocates_no_dense_store() -> None:
    """The host accelerator's banked store holds the robot block only (the dense one would
    be (2c + 3)² words), a dense view of it is refused instead of silently returning the
    robot block, and a capacity beyond the machine is a clear error."""
    from ekf_fpga_slam.accelerator.machine import Accelerator
    from ekf_fpga_slam.errors import CapacityError, StateError
    from ekf_fpga_slam.protocol import Augment

    acc = Accelerator(AcceleratorConfig(capacity=20_000, backend='host'), np.zeros(3),
                      np.eye(3) * 1e-4)
    assert acc.store.Sigma.shape == (3, 3) and not acc.store.dense
    acc.apply(Augment(7, np.array([1.0, 2.0]), np.c_[np.eye(2), np.zeros(2)], np.eye(2),
                      np.eye(2) * 0.01))
    assert acc.n_features == 1 and acc.covariance().shape == (5, 5)
    with pytest.raises(StateError, match='this store holds only the robot block of Σ'):
        acc.store.sigma_view()
    emu = Accelerator(AcceleratorConfig(capacity=10), np.zeros(3), np.eye(3) * 1e-4)
    assert emu.store.dense and emu.store.Sigma.shape == (23, 23)
    with pytest.raises(CapacityError, match=r'capacity 100000000 needs a .* GiB covariance '
                                            r'triangle \(float32\)'):
        HostStore(100_000_000)


def test_a_refused_update_leaves_the_deferred_prediction_unstored() -> None:
    """An update whose S is not positive definite changes nothing, bit for bit, even with a
    composed prediction pending (it used to be stored, rounded to float32, by innovation()).
    Found by test_fuzz_offload's random requests."""
    from ekf_fpga_slam.errors import NumericalError

    hs = HostStore(4, 'float32', mu_v=np.zeros(3), Sigma_vv=np.eye(3) * 1e-2)
    for k in range(2):
        hs.augment(np.array([1.0 + k, 2.0]), np.array([[1.0, 0.0, -2.0], [0.0, 1.0, 1.0 + k]]),
                   np.eye(2), np.eye(2) * 0.01, 10 + k)
    F = np.array([[1.0, 0.0, -0.3], [0.0, 1.0, 0.7], [0.0, 0.0, 1.0]])
    hs.predict(np.array([0.1, 0.2, 0.05]), F, np.eye(3) * 1e-3)
    before = (hs.Svf.tobytes(), hs.ff.tobytes(), hs.mu.tobytes(), hs.Svv.tobytes())
    Hv, Hf = -np.c_[np.eye(2), np.zeros(2)], np.eye(2)
    with pytest.raises(NumericalError, match='S must be positive definite'):
        hs.update(1, np.array([0.1, 0.0]), Hv, Hf, -np.eye(2))
    assert (hs.Svf.tobytes(), hs.ff.tobytes(), hs.mu.tobytes(), hs.Svv.tobytes()) == before
    hs.update(1, np.array([0.1, 0.0]), Hv, Hf, np.eye(2) * 0.01)   # and a good one goes on
    assert hs.Svf.tobytes() != before[0]
