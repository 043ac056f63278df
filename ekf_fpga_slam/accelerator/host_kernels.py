"""The ``host`` backend's O(n²) kernel: one in-place pass of Σ_ff ← Σ_ff − Lᵀ L.

Storage: the feature–feature block Σ_ff (d × d, d = 2n) keeps only its lower triangle, in
*row panels*: panel p holds rows [p·h, (p+1)·h) and columns [0, (p+1)·h) as one dense
row-major rectangle, and panels follow each other in one flat preallocated array. So

* the whole triangle is ONE contiguous stream (one pass = one read and one write of the
  triangle, plus ≤ h/2 padding words per row),
* a new landmark appends rows at the end: nothing ever moves,
* element (i, j), j ≤ i, sits at ``row_offset[i] + j``; column reads are O(d) gathers.

The rank-r downdate Σ_ff −= Lᵀ L (L is r × d, r = 2 per observation) runs in a small C
kernel compiled on first use with the system C compiler (cached under
``$EKF_FPGA_SLAM_CACHE`` or ``~/.cache/ekf_fpga_slam``) and called through ctypes from a
pool of threads (ctypes releases the GIL), each thread owning a contiguous range of panels
of equal area. Where no compiler works the fallback is one BLAS ``sgemm``/``dgemm`` call per
panel (scipy's BLAS through ``scipy.linalg.cython_blas``, beta = 1, in place), slower but
still one pass and allocation-free.
"""
from __future__ import annotations

import ctypes
import hashlib
import itertools
import os
import platform
import shutil
import subprocess
import tempfile
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.errors import ConfigError, StateError

IntArray = npt.NDArray[np.int64]
AnyArray = npt.NDArray[Any]

#: rows per panel of the packed triangle
PANEL_ROWS = 64
#: the largest rank one pass of the compiled kernel applies (8 fused observations)
MAX_RANK = 16
KERNELS = ('auto', 'c', 'blas')
#: chunks per thread of one pass, for passes over at least DYNAMIC_MIN_DIM rows
CHUNKS_PER_THREAD = 4
DYNAMIC_MIN_DIM = 4096

def _c_source(max_rank: int) -> str:
    """Return the C kernel's source, with the rank a constant in each r = 1..max_rank.

    Register blocking: 4 rows × 2 vectors of columns accumulate Σ_k a_k · L[k, j] in
    registers (k in order 0..r−1, one rounding into the stored word per pass), L is packed
    into strips of 2 vectors' columns (k-major within a strip, so the r rows of L that
    one strip needs are one contiguous run, not r cache lines 4·ld bytes apart that alias
    in the L1 sets), and for r > 4 a panel is swept in column blocks of ``JB`` so the
    packed block stays in L1 across the panel's rows.
    """
    head = r'''
#include <stddef.h>
#include <stdlib.h>
#define JB 1024
#if defined(__x86_64__) || defined(__i386__)
/* keep a loaded vector in a register (x86: otherwise GCC re-reads it as an FMA operand) */
#define HOLD(x) __asm__("" : "+x"(x))
#else
#define HOLD(x) ((void)0)
#endif
#define TYPES(T, VL)                                                                          \
typedef T v_##T __attribute__((vector_size(VL * sizeof(T)), aligned(sizeof(T))));             \
enum { NS_##T = 2 * VL };
/* rows r0..r3 (or one row), columns [j0, j1): row[j] -= Σ_k a[k] · L[k, j] */
#define RANK(T, VL, R)                                                                        \
static void quad_##T##_##R(T *restrict r0, T *restrict r1, T *restrict r2, T *restrict r3,    \
                           long j0, long j1, const T *restrict Lp, const T *restrict a) {     \
    for (long j = j0; j < j1; j += NS_##T) {                                                  \
        const T *l = Lp + (j / NS_##T) * R * NS_##T;                                          \
        v_##T c00 = {0}, c01 = {0}, c10 = {0}, c11 = {0};                                     \
        v_##T c20 = {0}, c21 = {0}, c30 = {0}, c31 = {0};                                     \
        for (int k = 0; k < R; ++k, l += NS_##T) {                                            \
            v_##T l0 = *(const v_##T *)l, l1 = *(const v_##T *)(l + VL);                      \
            HOLD(l0); HOLD(l1);                                                               \
            T b0 = a[4 * k], b1 = a[4 * k + 1], b2 = a[4 * k + 2], b3 = a[4 * k + 3];         \
            c00 += b0 * l0; c01 += b0 * l1; c10 += b1 * l0; c11 += b1 * l1;                   \
            c20 += b2 * l0; c21 += b2 * l1; c30 += b3 * l0; c31 += b3 * l1;                   \
        }                                                                                     \
        if (j + NS_##T <= j1) {                                                               \
            *(v_##T *)(r0 + j) -= c00; *(v_##T *)(r0 + j + VL) -= c01;                        \
            *(v_##T *)(r1 + j) -= c10; *(v_##T *)(r1 + j + VL) -= c11;                        \
            *(v_##T *)(r2 + j) -= c20; *(v_##T *)(r2 + j + VL) -= c21;                        \
            *(v_##T *)(r3 + j) -= c30; *(v_##T *)(r3 + j + VL) -= c31;                        \
        } else {                                                                              \
            for (long t = 0; t < j1 - j; ++t) {                                               \
                int lo = t < VL; long u = lo ? t : t - VL;                                    \
                r0[j + t] -= lo ? c00[u] : c01[u]; r1[j + t] -= lo ? c10[u] : c11[u];         \
                r2[j + t] -= lo ? c20[u] : c21[u]; r3[j + t] -= lo ? c30[u] : c31[u];         \
            }                                                                                 \
        }                                                                                     \
    }                                                                                         \
}                                                                                             \
static void one_##T##_##R(T *restrict row, long j0, long j1, const T *restrict Lp,            \
                          const T *restrict a) {                                              \
    for (long j = j0; j < j1; ++j) {                                                          \
        const T *l = Lp + (j / NS_##T) * R * NS_##T + j % NS_##T;                             \
        T acc = 0;                                                                            \
        for (int k = 0; k < R; ++k) acc += a[k] * l[k * NS_##T];                              \
        row[j] -= acc;                                                                        \
    }                                                                                         \
}
'''
    out = [head]
    for T, vl in (('float', 8), ('double', 4)):
        out.append(f'TYPES({T}, {vl})\n')
        out.append(''.join(f'RANK({T}, {vl}, {r})\n' for r in range(1, max_rank + 1)))
        quads = ''.join(f'            case {r}: quad_{T}_{r}(row, row + w, row + 2 * w, '
                        f'row + 3 * w, j0, j1, Lp, a); break;\n'
                        for r in range(1, max_rank + 1))
        ones = ''.join(f'            case {r}: one_{T}_{r}(row, j0, j1, Lp, a); break;\n'
                       for r in range(1, max_rank + 1))
        out.append(f'''
/* Σ_ff −= Lᵀ L on the panel-packed lower triangle, panels [p0, p1), rows and columns < n.
   L is r × ldl row-major. Returns 0, -1 for a rank outside 1..{max_rank}, -2 without memory. */
int downdate_{T}({T} *restrict S, long h, long n, const {T} *restrict L, long ldl, long r,
                 long p0, long p1) {{
    if (r < 1 || r > {max_rank}) return -1;
    if (p1 <= p0) return 0;
    long cols = p1 * h < n ? p1 * h : n, strips = (cols + NS_{T} - 1) / NS_{T};
    {T} *Lp = malloc((size_t)strips * (size_t)r * NS_{T} * sizeof({T}));
    if (!Lp) return -2;
    for (long s = 0; s < strips; ++s)
        for (long k = 0; k < r; ++k)
            for (long t = 0; t < NS_{T}; ++t) {{
                long j = s * NS_{T} + t;
                Lp[(s * r + k) * NS_{T} + t] = j < cols ? L[k * ldl + j] : 0;
            }}
    {T} a[4 * {max_rank}];
    long jb = r > 4 ? JB : n;
    for (long p = p0; p < p1; ++p) {{
        long w = (p + 1) * h, wn = w < n ? w : n;
        {T} *restrict P = S + (size_t)h * h * (size_t)p * (size_t)(p + 1) / 2;
        for (long j0 = 0; j0 < wn; j0 += jb) {{
            long j1 = j0 + jb < wn ? j0 + jb : wn;
            long ii = 0;
            for (; ii + 3 < h && p * h + ii + 3 < n; ii += 4) {{
                long i = p * h + ii;
                for (long k = 0; k < r; ++k)
                    for (int q = 0; q < 4; ++q) a[4 * k + q] = L[k * ldl + i + q];
                {T} *row = P + (size_t)ii * w;
                switch (r) {{
{quads}                }}
            }}
            for (; ii < h && p * h + ii < n; ++ii) {{
                long i = p * h + ii;
                for (long k = 0; k < r; ++k) a[k] = L[k * ldl + i];
                {T} *row = P + (size_t)ii * w;
                switch (r) {{
{ones}                }}
            }}
        }}
    }}
    free(Lp);
    return 0;
}}
''')
    return ''.join(out)


_C_SOURCE = _c_source(MAX_RANK)


class PanelLayout:
    """Geometry of the panel-packed lower triangle of a d_cap × d_cap symmetric matrix.

    :param dim_cap: the largest dimension d the array must hold
    :param h: rows per panel
    :raises ConfigError: if a size is negative or h < 1
    """

    def __init__(self, dim_cap: int, h: int = PANEL_ROWS) -> None:
        """Compute the panel count, the array size and every row's offset."""
        if dim_cap < 0:
            raise ConfigError(f'dim_cap must be >= 0, not {dim_cap!r}')
        if h < 1:
            raise ConfigError(f'panel rows must be >= 1, not {h!r}')
        self.h = int(h)
        self.dim_cap = int(dim_cap)
        self.panels = -(-self.dim_cap // self.h)
        self.size = self.panel_offset(self.panels)
        rows = np.arange(self.dim_cap, dtype=np.int64)
        p = rows // self.h
        #: offset of element (i, 0)
        self.row_offset: IntArray = (self.h * self.h * p * (p + 1) // 2
                                     + (rows - p * self.h) * (p + 1) * self.h)

    def panel_offset(self, p: int) -> int:
        """Return the offset of panel p's first word.

        :param p: panel index (p = panels gives the array size)
        :return: the offset
        """
        return self.h * self.h * p * (p + 1) // 2

    def used(self, d: int) -> int:
        """Return the words spanned by the first d rows (what a pass over them touches).

        :param d: active dimension
        :return: the number of words from the start to the end of row d − 1
        """
        if d <= 0:
            return 0
        return int(self.row_offset[d - 1]) + -(-d // self.h) * self.h

    def index(self, rows: IntArray, cols: IntArray) -> IntArray:
        """Return the flat positions of the symmetric elements (rows[k], cols[k]).

        Either triangle may be asked for; the stored (lower) twin is returned.

        :param rows: row indices
        :param cols: column indices (same shape)
        :return: flat positions
        """
        hi = np.maximum(rows, cols)
        lo = np.minimum(rows, cols)
        return np.asarray(self.row_offset[hi] + lo, dtype=np.int64)

    def column_index(self, c: int, d: int) -> IntArray:
        """Return the flat positions of column c of the active d × d matrix (rows 0..d−1).

        :param c: column
        :param d: active dimension
        :return: positions (d,)
        """
        j = np.arange(d, dtype=np.int64)
        return np.where(j >= c, self.row_offset[:d] + c, self.row_offset[c] + j)

    def split(self, d: int, parts: int) -> list[tuple[int, int]]:
        """Split the panels covering d rows into ``parts`` contiguous ranges of equal area.

        :param d: active dimension
        :param parts: number of ranges wanted
        :return: (p0, p1) ranges, empty ones dropped
        """
        P = -(-d // self.h)
        if P == 0:
            return []
        area = np.cumsum(np.arange(1, P + 1, dtype=np.int64))
        cuts = [0]
        for t in range(1, parts):
            cuts.append(int(np.searchsorted(area, area[-1] * t / parts)) + 1)
        cuts.append(P)
        return [(a, b) for a, b in itertools.pairwise(cuts) if b > a]


def _cache_dir() -> Path:
    env = os.environ.get('EKF_FPGA_SLAM_CACHE')
    if env:
        return Path(env)
    return Path(os.environ.get('XDG_CACHE_HOME', str(Path.home() / '.cache'))) / 'ekf_fpga_slam'


def _cpu_key() -> str:
    try:
        text = Path('/proc/cpuinfo').read_text(errors='replace')
        flags = next((ln for ln in text.splitlines() if ln.startswith('flags')), '')
    except OSError:
        flags = ''
    return platform.machine() + flags


_lib_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_lib_error = ''


def compile_kernel() -> ctypes.CDLL | None:
    """Compile (once, cached on disk) and load the C kernel.

    :return: the loaded library, or None when no C compiler is usable
    """
    global _lib, _lib_error
    with _lib_lock:
        if _lib is not None or _lib_error:
            return _lib
        cc = os.environ.get('CC') or shutil.which('cc') or shutil.which('gcc')
        if cc is None:
            _lib_error = 'no C compiler (cc, gcc or $CC) found'
            return None
        flags = ['-O3', '-fPIC', '-shared', '-std=gnu99', '-fno-math-errno',
                 '-ffp-contract=fast']
        if platform.machine() in ('x86_64', 'AMD64'):
            flags += ['-march=native']
        key = hashlib.sha256('\0'.join([_C_SOURCE, cc, *flags, _cpu_key()]).encode())
        path = _cache_dir() / f'host_kernel_{key.hexdigest()[:16]}.so'
        try:
            if not path.is_file():
                path.parent.mkdir(parents=True, exist_ok=True)
                with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
                    src = Path(tmp) / 'host_kernel.c'
                    src.write_text(_C_SOURCE)
                    out = Path(tmp) / 'host_kernel.so'
                    res = subprocess.run([cc, *flags, str(src), '-o', str(out)],
                                         capture_output=True, text=True, timeout=120,
                                         check=False)
                    if res.returncode != 0:
                        _lib_error = f'{cc} failed: {res.stderr.strip()[:500]}'
                        return None
                    os.replace(out, path)            # atomic: parallel builds are safe
            lib = ctypes.CDLL(str(path))
        except (OSError, subprocess.SubprocessError) as exc:
            _lib_error = f'cannot build or load the C kernel: {exc}'
            return None
        for name, ctype in (('downdate_float', ctypes.c_float),
                            ('downdate_double', ctypes.c_double)):
            fn = getattr(lib, name)
            fn.restype = ctypes.c_int
            fn.argtypes = [ctypes.POINTER(ctype), ctypes.c_long, ctypes.c_long,
                           ctypes.POINTER(ctype), ctypes.c_long, ctypes.c_long,
                           ctypes.c_long, ctypes.c_long]
        _lib = lib
        return _lib


def kernel_unavailable_reason() -> str:
    """Why the compiled kernel is not in use ('' when it is or was never tried).

    :return: the reason
    """
    return _lib_error


def _capsule_fn(name: str, nargs: int) -> Any:
    import scipy.linalg.cython_blas as cblas

    get_name = ctypes.pythonapi.PyCapsule_GetName
    get_name.restype = ctypes.c_char_p
    get_name.argtypes = [ctypes.py_object]
    get_ptr = ctypes.pythonapi.PyCapsule_GetPointer
    get_ptr.restype = ctypes.c_void_p
    get_ptr.argtypes = [ctypes.py_object, ctypes.c_char_p]
    cap = cblas.__pyx_capi__[name]
    proto = ctypes.CFUNCTYPE(None, *([ctypes.c_void_p] * nargs))
    return proto(get_ptr(cap, get_name(cap)))


class Pass:
    """A covariance pass: call it to wait for it (re-raising a worker's exception).

    :param futures: the workers' calls (none: the pass already finished)
    :param r: its rank (for the error message)
    """

    def __init__(self, futures: list[Future[int]] | None = None, r: int = 0) -> None:
        """Hold the calls."""
        self._futures = futures or []
        self._r = r

    def done(self) -> bool:
        """Return whether every worker has finished (without waiting)."""
        return all(f.done() for f in self._futures)

    def __call__(self) -> None:
        """Wait for the pass.

        :raises StateError: if the kernel refused the rank or had no packing buffer
        """
        for f in self._futures:
            _kernel_status(f.result(), self._r)


def _kernel_status(status: int, r: int) -> None:
    """Raise on a failed kernel call (the pass's rows it reached are already updated).

    :param status: the C kernel's return value
    :param r: the rank it was given
    :raises StateError: if the rank was refused or the packing buffer not allocated
    """
    if status == -1:
        raise StateError(f'the kernel rank must be in [1, {MAX_RANK}], not {r}')
    if status != 0:
        raise StateError(f'the kernel must get its {r}-row packing buffer (status {status})')


class Downdater:
    """Applies Σ_ff −= Lᵀ L in place on a panel-packed array, in one pass.

    :param layout: the packing geometry
    :param dtype: float32 or float64
    :param kernel: 'auto' (C when it compiles, else BLAS), 'c' or 'blas'
    :param threads: worker threads (default: the CPUs this process may use)
    :raises ConfigError: on an unknown kernel or dtype, or 'c' without a compiler
    """

    def __init__(self, layout: PanelLayout, dtype: np.dtype[Any], kernel: str = 'auto',
                 threads: int | None = None) -> None:
        """Pick the kernel and start the thread pool."""
        if kernel not in KERNELS:
            raise ConfigError(f'kernel must be one of {KERNELS}, not {kernel!r}')
        self.dtype = np.dtype(dtype)
        if self.dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
            raise ConfigError(f'dtype must be float32 or float64, not {self.dtype}')
        self.layout = layout
        self._fn: Any = None
        if kernel in ('auto', 'c'):
            lib = compile_kernel()
            if lib is not None:
                self._fn = (lib.downdate_float if self.dtype == np.float32
                            else lib.downdate_double)
            elif kernel == 'c':
                raise ConfigError(f"kernel 'c' needs a C compiler: {kernel_unavailable_reason()}")
        self.name = 'c' if self._fn is not None else 'blas'
        if self.name == 'blas':
            self._gemm = _capsule_fn('sgemm' if self.dtype == np.float32 else 'dgemm', 13)
        if threads is None:
            try:
                threads = len(os.sched_getaffinity(0))
            except AttributeError:
                threads = os.cpu_count() or 1
        self.threads = max(1, int(threads))
        self._pool = (ThreadPoolExecutor(self.threads, thread_name_prefix='host-kernel')
                      if self.name == 'c' and self.threads > 1 else None)

    def close(self) -> None:
        """Stop the worker threads."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __call__(self, S: AnyArray, d: int, L: AnyArray) -> None:
        """Apply S ← S − Lᵀ L to the active d × d triangle, in place.

        :param S: the flat packed array (layout.size,), C-contiguous, of ``dtype``
        :param d: active dimension
        :param L: (r, ld) C-contiguous of ``dtype``, ld ≥ d, 1 ≤ r ≤ MAX_RANK
        :raises StateError: on a wrong shape, dtype or layout
        """
        self.submit(S, d, L)()

    def apply_panels(self, S: AnyArray, d: int, L: AnyArray, p0: int, p1: int) -> None:
        """Apply S ← S − Lᵀ L to panels [p0, p1) only, on the calling thread.

        Each panel's words come out exactly as a whole pass (:meth:`submit`) makes them:
        a pass is the same computation panel by panel.

        :param S: the flat packed array
        :param d: active dimension (rows and columns ≥ d untouched)
        :param L: (r, ld) factors
        :param p0: first panel
        :param p1: one past the last panel (clipped to the panels of d rows)
        :raises StateError: on a wrong shape, dtype or layout
        """
        self._check(S, d, L)
        p1 = min(p1, -(-d // self.layout.h))
        if d == 0 or p1 <= p0:
            return
        if self.name == 'c':
            ct = ctypes.c_float if self.dtype == np.float32 else ctypes.c_double
            r = int(L.shape[0])
            _kernel_status(self._fn(S.ctypes.data_as(ctypes.POINTER(ct)), self.layout.h, d,
                                    L.ctypes.data_as(ctypes.POINTER(ct)), int(L.shape[1]), r,
                                    p0, p1), r)
        else:
            self._blas(S, d, L, p0, p1)

    def submit(self, S: AnyArray, d: int, L: AnyArray) -> Pass:
        """Start S ← S − Lᵀ L (see :meth:`__call__`) and return a function that waits for it.

        With the compiled kernel and a thread pool the pass runs on the workers while the
        caller goes on; S and L must not be touched until the returned waiter was called.
        Otherwise the pass is done before this returns.

        :param S: the flat packed array
        :param d: active dimension
        :param L: (r, ld) factors
        :return: the waiter (re-raises a worker's exception)
        :raises StateError: on a wrong shape, dtype or layout
        """
        self._check(S, d, L)
        if d == 0:
            return Pass()
        if self.name == 'c':
            return self._c(S, d, L)
        self._blas(S, d, L)
        return Pass()

    def _check(self, S: AnyArray, d: int, L: AnyArray) -> None:
        r = int(L.shape[0])
        if S.dtype != self.dtype or L.dtype != self.dtype:
            raise StateError(f'S and L must be {self.dtype}, not {S.dtype} and {L.dtype}')
        if not (S.flags.c_contiguous and L.flags.c_contiguous):
            raise StateError('S and L must be C-contiguous')
        if S.ndim != 1 or S.size < self.layout.used(d):
            raise StateError(f'S must be flat with >= {self.layout.used(d)} words, '
                             f'not shape {S.shape}')
        if L.ndim != 2 or not 1 <= r <= MAX_RANK or L.shape[1] < d:
            raise StateError(f'L must be (r, >= {d}) with 1 <= r <= {MAX_RANK}, '
                             f'not {L.shape}')

    def _c(self, S: AnyArray, d: int, L: AnyArray) -> Pass:
        ct = ctypes.c_float if self.dtype == np.float32 else ctypes.c_double
        sp = S.ctypes.data_as(ctypes.POINTER(ct))
        lp = L.ctypes.data_as(ctypes.POINTER(ct))
        h, ld, r = self.layout.h, int(L.shape[1]), int(L.shape[0])
        # Large passes are cut into several equal-area chunks per thread, pulled by the
        # workers as they finish: a thread the OS delays does not hold up the whole pass.
        chunks = self.threads * (CHUNKS_PER_THREAD if d >= DYNAMIC_MIN_DIM else 1)
        ranges = self.layout.split(d, chunks)
        if self._pool is None or len(ranges) == 1:
            for p0, p1 in ranges:
                _kernel_status(self._fn(sp, h, d, lp, ld, r, p0, p1), r)
            return Pass()
        futures = [self._pool.submit(self._fn, sp, h, d, lp, ld, r, p0, p1)
                   for p0, p1 in ranges]
        return Pass(futures, r)

    def _blas(self, S: AnyArray, d: int, L: AnyArray, p0: int = 0,
              p1: int | None = None) -> None:
        # Panel p, seen column-major, is a w × h matrix with leading dimension w:
        #   P_F −= L_F[0:w] · L_F[rows]ᵀ, L_F = Lᵀ (d × r, leading dimension ld).
        h, ld, r = self.layout.h, int(L.shape[1]), int(L.shape[0])
        c = ctypes.c_float if self.dtype == np.float32 else ctypes.c_double
        alpha, beta = c(-1.0), c(1.0)
        isz = self.dtype.itemsize
        base, lbase = S.ctypes.data, L.ctypes.data
        ir, ild = ctypes.c_int(r), ctypes.c_int(ld)
        for p in range(p0, -(-d // h) if p1 is None else p1):
            w = (p + 1) * h
            rows = min(h, d - p * h)
            wn = min(w, d)
            self._gemm(b'N', b'T', ctypes.byref(ctypes.c_int(wn)),
                       ctypes.byref(ctypes.c_int(rows)), ctypes.byref(ir),
                       ctypes.byref(alpha), ctypes.c_void_p(lbase), ctypes.byref(ild),
                       ctypes.c_void_p(lbase + isz * p * h), ctypes.byref(ild),
                       ctypes.byref(beta),
                       ctypes.c_void_p(base + isz * self.layout.panel_offset(p)),
                       ctypes.byref(ctypes.c_int(w)))
