"""The accelerator's external memories: one preallocated store, a logical bank mapping.

Placement (paper, Fig. 1): Σ is distributed over all banks so that the PEs stream in
parallel, μ lives in bank 0 and the gain W' (m × s) in banks 2 and 3 (column a of W' in
bank 2 + a mod 2). Σ's bank mapping is block-cyclic and skewed,

    bank(Σ[r, c]) = (r + c // j) mod B,

so that a row of Σ (what (4), (11) and (6) stream) and a column of Σ (what (12) streams in
its transposed form) are both spread over all B banks.

Σ is ONE contiguous (cap_dim × cap_dim) array created with ``np.zeros`` (pages never
touched cost no resident memory); the active block is the top-left (3 + 2n)². Banks are a
mapping, not separate arrays, so a fast backend can run BLAS in place on ``store.Sigma``.
Every access goes through :meth:`BankedStore.read`, :meth:`BankedStore.write` or
:meth:`BankedStore.count`, which count words per bank with histograms (O(rows + cols) work
per rectangular access, no per-element Python).

Per-operation overhead: a :class:`Ref` whose index arrays are read-only (what the schedule
builders make, see :func:`frozen_range`) is immutable, so what is derived from it is
memoised by identity — its words per bank (per :class:`BankMap`), its bounds check against a
store, and the numpy index that selects it (plain slices for contiguous ranges). Refs over
writable arrays are recomputed on every access, exactly as before.
"""
from __future__ import annotations

import functools
import weakref
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.accelerator.config import R_DIM, S_DIM, AcceleratorConfig
from ekf_fpga_slam.errors import CapacityError, StateError

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.floating[Any]]

#: the external spaces; anything else is an on-chip register file
SPACES = ('sigma', 'mu', 'w')


def idx(a: int, b: int) -> IntArray:
    """Return the index range a..b−1 as an int64 array.

    :param a: first index
    :param b: one past the last index
    :return: the indices
    """
    return np.arange(a, b, dtype=np.int64)


def freeze(a: IntArray) -> IntArray:
    """Return an index array that owns its data, made read-only (Refs over it are memoised).

    :param a: the array (its flag is changed in place when it owns its data; a view is
        copied first, so that nothing else can change the words behind it)
    :return: ``a`` itself, or its copy
    """
    if a.base is not None:
        a = a.copy()
    a.flags.writeable = False
    return a


@functools.lru_cache(maxsize=512)
def frozen_range(a: int, b: int) -> IntArray:
    """Return the index range a..b−1 as a shared, read-only int64 array.

    Its bounds and bank histograms are known without reading it (:func:`index_facts`).

    :param a: first index
    :param b: one past the last index
    :return: the indices (never write to them)
    """
    out = freeze(idx(a, b))
    _remember(out, _IndexFacts(out, a, b - 1, (a, b)))
    return out


class _IndexFacts:
    """What the timing model and the bounds checks derive from one read-only index array.

    :ivar lo: its smallest index (0 when empty)
    :ivar hi: its largest index (−1 when empty)
    :ivar span: (a, b) when it is the range a..b−1 (:func:`frozen_range`), else None
    :ivar hists: histograms by (kind, modulus, divisor): the count of indices x with
        (x // divisor) mod modulus == k, for each k
    """

    __slots__ = ('hi', 'hists', 'lo', 'ref', 'span')

    def __init__(self, a: IntArray, lo: int, hi: int, span: tuple[int, int] | None) -> None:
        """Hold the facts (and a weak reference to the array they describe)."""
        self.ref = weakref.ref(a, _forget(id(a)))
        self.lo, self.hi, self.span = lo, hi, span
        self.hists: dict[tuple[int, int], IntArray] = {}

    def hist(self, a: IntArray, modulus: int, divisor: int) -> IntArray:
        """Return the histogram of (x // divisor) mod modulus over the array (memoised).

        :param a: the array these facts describe
        :param modulus: number of bins
        :param divisor: the block width (1: the index itself)
        :return: counts (modulus,), read-only
        """
        key = (modulus, divisor)
        got = self.hists.get(key)
        if got is None:
            if self.span is not None:
                got = range_hist(self.span[0], self.span[1], modulus, divisor)
            else:
                got = np.bincount((a // divisor) % modulus if divisor != 1 else a % modulus,
                                  minlength=modulus).astype(np.int64)
            got = freeze(got)
            self.hists[key] = got
        return got


def range_hist(a: int, b: int, modulus: int, divisor: int) -> IntArray:
    """Count the x in a..b−1 with (x // divisor) mod modulus == k, for each k (closed form).

    :param a: first index (≥ 0)
    :param b: one past the last index
    :param modulus: number of bins
    :param divisor: block width (≥ 1)
    :return: counts (modulus,)
    """
    period = modulus * divisor

    def below(n: int) -> list[int]:        # the counts over 0..n−1
        q, rem = divmod(max(n, 0), period)
        return [q * divisor + min(max(rem - k * divisor, 0), divisor) for k in range(modulus)]

    hi, lo = below(b), below(a)
    return np.array([h - low for h, low in zip(hi, lo, strict=True)], dtype=np.int64)


#: facts of live read-only index arrays, by id (an entry leaves when its array dies)
_FACTS: dict[int, _IndexFacts] = {}


def _forget(key: int) -> Any:
    def drop(dead: weakref.ref[IntArray]) -> None:
        got = _FACTS.get(key)
        if got is not None and got.ref is dead:
            del _FACTS[key]
    return drop


def _remember(a: IntArray, facts: _IndexFacts) -> None:
    _FACTS[id(a)] = facts


def index_facts(a: IntArray) -> _IndexFacts | None:
    """Return the memoised facts of a read-only index array (None for a writable one).

    :param a: the index array
    :return: its facts, computed on the first call
    """
    if a.flags.writeable or a.base is not None:
        return None
    got = _FACTS.get(id(a))
    if got is not None and got.ref() is a:
        return got
    lo, hi = (int(a.min()), int(a.max())) if a.size else (0, -1)
    got = _IndexFacts(a, lo, hi, None)
    _remember(a, got)
    return got


def is_frozen(ref: Ref) -> bool:
    """Whether a reference's index arrays are read-only (then it is memoised).

    :param ref: the reference
    :return: True if rows and cols are read-only arrays that own their data
    """
    r, c = ref.rows, ref.cols
    return not (r.flags.writeable or c.flags.writeable) and r.base is None and c.base is None


def _as_slice(a: IntArray) -> slice | None:
    n = int(a.size)
    if n == 0:
        return slice(0, 0)
    first = int(a[0])
    if first < 0 or int(a[-1]) - first != n - 1:
        return None
    if n > 2 and not bool(np.all(a[1:] - a[:-1] == 1)):
        return None
    return slice(first, first + n)


def _make_index(ref: Ref) -> tuple[Any, ...]:
    if ref.pairs:
        return (ref.rows, ref.cols)
    rs, cs = _as_slice(ref.rows), _as_slice(ref.cols)
    if rs is not None and cs is not None:
        return (rs, cs)
    return tuple(np.ix_(ref.rows, ref.cols))


#: memoised numpy index of frozen Refs (see :func:`_make_index`)
_INDEX: weakref.WeakKeyDictionary[Ref, tuple[Any, ...]] = weakref.WeakKeyDictionary()


def _col_limit(space: str) -> int | None:
    """Columns of a space's register-backed region (rows 0 … 2): Σ_vv's 3, all of W's."""
    return R_DIM if space == 'sigma' else (1 << 62) if space == 'w' else None


def _touches_robot(ref: Ref) -> bool:
    """Whether a reference addresses a register-backed word: Σ_vv, or a robot row of W."""
    lim = _col_limit(ref.space)
    r, c = ref.rows, ref.cols
    if lim is None or not (r.size and c.size):
        return False
    if ref.pairs:
        return bool(np.any((r < R_DIM) & (c < lim)))
    return int(r.min()) < R_DIM and int(c.min()) < lim


def ref_index(ref: Ref) -> tuple[Any, ...]:
    """Return the numpy index that selects ``ref``'s physical words (memoised if frozen).

    ``arr[ref_index(ref)]`` is ``arr[np.ix_(rows, cols)]`` (a plain slice view for
    contiguous ranges) or, for ``pairs``, ``arr[rows, cols]``; the caller transposes.

    :param ref: the reference
    :return: the index tuple
    """
    got = _INDEX.get(ref)
    if got is not None:
        return got
    out = _make_index(ref)
    if is_frozen(ref):
        _INDEX[ref] = out
    return out


@dataclass(frozen=True, eq=False)
class Ref:
    """A reference to a logical matrix operand: ``space[rows][:, cols]`` (transposed if t).

    Element (i, k) of the logical matrix is ``arr[rows[i], cols[k]]`` when ``t`` is false and
    ``arr[rows[k], cols[i]]`` when it is true. ``space`` is 'sigma', 'mu' (a column vector),
    'w' (the gain, m × s) or the name of an on-chip register (no external traffic).

    :ivar space: where the data lives
    :ivar rows: physical row indices
    :ivar cols: physical column indices
    :ivar t: whether the logical matrix is the transpose of the physical selection
    :ivar pairs: the words are the pairs (rows[e], cols[e]) (logical shape (len, 1))
    """

    space: str
    rows: IntArray
    cols: IntArray
    t: bool = False
    pairs: bool = False

    @property
    def external(self) -> bool:
        """Whether the operand lives in the external memories."""
        return self.space in SPACES

    @property
    def shape(self) -> tuple[int, int]:
        """Shape of the logical matrix."""
        if self.pairs:
            return (int(self.rows.size), 1)
        p, q = int(self.rows.size), int(self.cols.size)
        return (q, p) if self.t else (p, q)

    @property
    def T(self) -> Ref:
        """The same data seen as the transposed logical matrix."""
        return Ref(self.space, self.rows, self.cols, not self.t)

    def sub(self, i: IntArray | None = None, k: IntArray | None = None) -> Ref:
        """Return the logical sub-matrix of rows i and columns k.

        :param i: logical row positions (None = all)
        :param k: logical column positions (None = all)
        :return: the reference
        """
        li, lk = (self.cols, self.rows) if self.t else (self.rows, self.cols)
        li = li if i is None else li[i]
        lk = lk if k is None else lk[k]
        return Ref(self.space, lk, li, True) if self.t else Ref(self.space, li, lk, False)

    @staticmethod
    def chip(name: str, p: int, q: int) -> Ref:
        """Return a reference to an on-chip register matrix of shape (p, q).

        :param name: register name
        :param p: rows
        :param q: columns
        :return: the reference
        """
        return Ref(name, idx(0, p), idx(0, q))


class BankMap:
    """Which bank holds which word: the placement of Fig. 1 as a pure function.

    :param banks: number of banks B
    :param block: column block width j of Σ's mapping
    :param mu_width: bank words one element of μ takes (2: float64 μ in float32 banks)
    """

    def __init__(self, banks: int, block: int, mu_width: int = 1) -> None:
        """Store the geometry."""
        self.banks = int(banks)
        self.block = int(block)
        self.mu_width = int(mu_width)
        self.w_banks = tuple(b % self.banks for b in (2, 3))
        b = np.arange(self.banks, dtype=np.int64)
        #: (k − b) mod B: words in bank k of a Σ block = Σ_b hr[(k − b) mod B] · hc[b]
        self._circ = (b[:, None] - b[None, :]) % self.banks
        self._none = freeze(np.zeros(self.banks, dtype=np.int64))
        self._memo: weakref.WeakKeyDictionary[Ref, IntArray] = weakref.WeakKeyDictionary()

    def words(self, space: str, rows: IntArray, cols: IntArray) -> IntArray:
        """Count the words of the physical selection rows × cols in each bank.

        :param space: 'sigma', 'mu' or 'w'
        :param rows: physical rows
        :param cols: physical columns
        :return: words per bank (B,)
        :raises StateError: on an unknown space
        """
        B = self.banks
        out = np.zeros(B, dtype=np.int64)
        if rows.size == 0 or cols.size == 0:
            return out
        if space == 'sigma':
            fr, fc = index_facts(rows), index_facts(cols)
            hr = fr.hist(rows, B, 1) if fr is not None else \
                np.bincount(rows % B, minlength=B).astype(np.int64)
            hc = fc.hist(cols, B, self.block) if fc is not None else \
                np.bincount((cols // self.block) % B, minlength=B).astype(np.int64)
            out = (hr[self._circ] * hc[None, :]).sum(axis=1)        # cyclic convolution
        elif space == 'mu':
            out[0] = rows.size * cols.size * self.mu_width
        elif space == 'w':
            hw = np.bincount(cols % len(self.w_banks), minlength=len(self.w_banks))
            for a, n_a in enumerate(hw):
                out[self.w_banks[a]] += int(n_a) * rows.size
        else:
            raise StateError(f'space must be one of sigma, mu, w, not {space!r}')
        return out

    def ref_words(self, ref: Ref) -> IntArray:
        """Count the words of a reference per bank (0 for on-chip registers).

        Memoised for frozen references (:func:`is_frozen`); the result is then read-only
        and shared, so callers must not modify it in place.

        :param ref: the operand
        :return: words per bank (B,)
        """
        if not ref.external:
            return self._none
        got = self._memo.get(ref)
        if got is not None:
            return got
        if ref.pairs:
            out = self.pair_words(ref.space, ref.rows, ref.cols)
        else:
            out = self.words(ref.space, ref.rows, ref.cols)
        if is_frozen(ref):
            out = freeze(out)
            self._memo[ref] = out
        return out

    def pair_words(self, space: str, rows: IntArray, cols: IntArray) -> IntArray:
        """Count the words (rows[e], cols[e]) per bank.

        :param space: 'sigma', 'mu' or 'w'
        :param rows: physical rows
        :param cols: physical columns, same length
        :return: words per bank (B,)
        """
        B = self.banks
        if space == 'sigma':
            bank = (rows + cols // self.block) % B
        elif space == 'mu':
            return np.bincount(np.zeros(rows.size * self.mu_width, dtype=np.int64),
                               minlength=B).astype(np.int64)
        else:
            bank = np.asarray(self.w_banks, dtype=np.int64)[cols % len(self.w_banks)]
        return np.bincount(bank, minlength=B).astype(np.int64)

    def bank_of(self, space: str, r: int, c: int) -> int:
        """Return the bank of one word (used by the element-by-element executor).

        :param space: 'sigma', 'mu' or 'w'
        :param r: row
        :param c: column
        :return: the bank index
        """
        if space == 'sigma':
            return (r + c // self.block) % self.banks
        if space == 'mu':
            return 0
        return self.w_banks[c % len(self.w_banks)]

    def required(self, dim: int, s: int = S_DIM) -> IntArray:
        """Words each bank must hold for a state of dimension ``dim``.

        :param dim: state dimension m
        :param s: feature state size (columns of W')
        :return: words per bank (B,)
        """
        a = idx(0, dim)
        return (self.words('sigma', a, a) + self.words('mu', a, idx(0, 1))
                + self.words('w', a, idx(0, s)))


@functools.lru_cache(maxsize=64)
def bank_map(banks: int, block: int, mu_width: int = 1) -> BankMap:
    """Return the shared :class:`BankMap` of a geometry (its memo persists across calls).

    :param banks: number of banks B
    :param block: column block width j
    :param mu_width: bank words per element of μ
    :return: the map
    """
    return BankMap(banks, block, mu_width)


class BankedStore:
    """μ, Σ and the gain W' in one preallocated set of arrays, with per-bank counters.

    :param config: the accelerator configuration (banks, j, precision, capacity)
    :raises CapacityError: if ``config.bank_words`` cannot hold an empty map
    """

    def __init__(self, config: AcceleratorConfig, dense: bool = True,
                 gain_columns: int = S_DIM) -> None:
        """Allocate the store (untouched pages cost no RSS).

        :param config: the configuration
        :param dense: hold Σ (cap_dim², the emulate and reference backends); False for a
            backend that keeps Σ itself (host): only the robot block is allocated, so a
            capacity of 100,000 landmarks does not ask for 149 GiB of address space
        :param gain_columns: columns of the gain banks' W (s: one gain W'; a backend that
            keeps a frame's gains and Bᵀ there asks for more, see the emulate backend)
        """
        self.config = config
        self.dense = dense
        self.map = bank_map(int(config.banks), int(config.buffer), config.mu_width)
        self._checked: weakref.WeakSet[object] = weakref.WeakSet()
        self.cap_dim = config.cap_dim
        self.dtype = config.dtype
        self.gain_columns = int(gain_columns)
        need = self.map.required(self.cap_dim, self.gain_columns)
        self.bank_words = int(config.bank_words) if config.bank_words else int(need.max())
        side = self.cap_dim if dense else R_DIM
        try:
            self.Sigma: FloatArray = np.zeros((side, side), dtype=self.dtype)
        except MemoryError:
            gib = side * side * np.dtype(self.dtype).itemsize / 2**30
            raise CapacityError(f'capacity {config.capacity} needs a {gib:.1f} GiB dense '
                                f'covariance store ({config.precision}), more than this '
                                f'machine can allocate: lower capacity, or use the host '
                                f'backend (half of it, packed)') from None
        #: precision of μ and of the Σ_vv register (``config.registers``)
        self.reg_dtype = config.register_dtype
        self.mu: FloatArray = np.zeros((self.cap_dim, 1), dtype=self.reg_dtype)
        #: Σ_vv in the register file when it is wider than the word (None otherwise): the
        #: banks hold its rounded words as well, see :meth:`robot_register`
        self.vv: FloatArray | None = None if self.reg_dtype == self.dtype else \
            np.zeros((R_DIM, R_DIM), dtype=self.reg_dtype)
        #: the robot rows of the gain banks (W'_v, B_vᵀ) in the register file, likewise
        self.wv: FloatArray | None = None if self.vv is None else \
            np.zeros((R_DIM, self.gain_columns), dtype=self.reg_dtype)
        self.W: FloatArray = np.zeros((self.cap_dim, self.gain_columns), dtype=self.dtype)
        self.dim = R_DIM
        self.reads = np.zeros(config.banks, dtype=np.int64)
        self.writes = np.zeros(config.banks, dtype=np.int64)
        self.require(R_DIM)

    # -- geometry ---------------------------------------------------------------------------
    @property
    def n_features(self) -> int:
        """Landmarks in the active state."""
        return (self.dim - R_DIM) // S_DIM

    def require(self, dim: int) -> None:
        """Check that a state of dimension ``dim`` fits, before anything is written.

        :param dim: the state dimension m an operation would produce
        :raises CapacityError: if it exceeds the landmark capacity or a bank's words
        """
        if dim > self.cap_dim:
            n = (dim - R_DIM) // S_DIM
            raise CapacityError(f'landmarks must be <= capacity {self.config.capacity}, '
                                f'not {n}')
        need = self.map.required(dim, self.gain_columns)
        worst = int(np.argmax(need))
        if int(need[worst]) > self.bank_words:
            raise CapacityError(f'bank {worst} must hold <= {self.bank_words} words, '
                                f'a state of dimension {dim} needs {int(need[worst])}')

    def _array(self, space: str) -> FloatArray:
        if space == 'sigma':
            return self.Sigma
        if space == 'mu':
            return self.mu
        if space == 'w':
            return self.W
        raise StateError(f'space must be one of sigma, mu, w, not {space!r}')

    def _check(self, ref: Ref) -> None:
        if ref in self._checked:             # frozen and already inside this store
            return
        # Σ's addresses are the full store's even when only its robot block is allocated
        shape = (self.cap_dim, self.cap_dim) if ref.space == 'sigma' \
            else self._array(ref.space).shape
        for name, ix, lim in (('row', ref.rows, shape[0]), ('column', ref.cols, shape[1])):
            if not ix.size:
                continue
            facts = index_facts(ix)
            lo, hi = (facts.lo, facts.hi) if facts is not None else \
                (int(ix.min()), int(ix.max()))
            if hi >= lim or lo < 0:
                raise CapacityError(f'{ref.space} {name} addresses must be in [0, {lim}), '
                                    f'not {lo}..{hi}')
        if is_frozen(ref):
            self._checked.add(ref)

    # -- counted access ---------------------------------------------------------------------
    def count(self, ref: Ref, *, write: bool = False, times: int = 1) -> None:
        """Count an access of every word of ``ref`` (``times`` times) without moving data.

        Used by kernels that work in place on views and by the element-by-element executor.

        :param ref: the words accessed
        :param write: count writes instead of reads
        :param times: how many times each word is accessed
        """
        if not ref.external or times == 0:
            return
        self._check(ref)
        words = self.map.ref_words(ref)
        if times != 1:
            words = words * int(times)
        if write:
            self.writes += words
        else:
            self.reads += words

    def count_words(self, reads: IntArray, writes: IntArray, refs: tuple[Ref, ...],
                    token: object | None = None) -> None:
        """Add precomputed words per bank of a group of accesses (one schedule step).

        Every operand in ``refs`` is bounds-checked first, so nothing is counted when one
        is outside the store; with a ``token`` (an immutable group, e.g. a memoised step)
        the check runs once per token and store.

        :param reads: words read per bank (B,)
        :param writes: words written per bank (B,)
        :param refs: the external operands the words belong to
        :param token: identifies an immutable group whose check may be remembered
        :raises CapacityError: if an operand addresses words outside the store
        """
        self.check_refs(refs, token)
        self.reads += reads
        self.writes += writes

    def check_refs(self, refs: tuple[Ref, ...], token: object | None = None) -> None:
        """Check that every operand addresses words inside the store.

        :param refs: the operands
        :param token: identifies an immutable group whose check may be remembered
        :raises CapacityError: if an operand addresses words outside the store
        """
        if token is not None and token in self._checked:
            return
        for ref in refs:
            if ref.external:
                self._check(ref)
        if token is not None:
            self._checked.add(token)

    def count_word(self, space: str, r: int, c: int, *, write: bool = False) -> None:
        """Count one word access (the element-by-element executor's path).

        :param space: 'sigma', 'mu' or 'w'
        :param r: row
        :param c: column
        :param write: count a write instead of a read
        """
        arr = self._array(space)
        if not (0 <= r < arr.shape[0] and 0 <= c < arr.shape[1]):
            raise CapacityError(f'{space} address must be inside {arr.shape}, not ({r}, {c})')
        b = self.map.bank_of(space, r, c)
        n = self.map.mu_width if space == 'mu' else 1
        if write:
            self.writes[b] += n
        else:
            self.reads[b] += n

    def read(self, ref: Ref, *, times: int = 1) -> FloatArray:
        """Read the logical matrix of ``ref`` (a copy) and count it.

        :param ref: the operand
        :param times: how many times each word is streamed from the bank
        :return: the values, shape ``ref.shape``
        """
        self.count(ref, times=times)
        arr = self._array(ref.space)
        index = ref_index(ref)
        out: FloatArray = arr[index]
        if self.vv is not None and _touches_robot(ref):
            out = self._with_register(ref, out)
        elif ref.pairs:
            return out[:, None]
        elif isinstance(index[0], slice):
            out = out.copy()                 # a view of the store: the caller gets a copy
        if ref.pairs:
            return out[:, None]
        return out.T if ref.t else out

    def _with_register(self, ref: Ref, out: FloatArray) -> FloatArray:
        """Return the words ``out`` of a reference with the register-backed ones replaced."""
        lim = _col_limit(ref.space)
        assert lim is not None
        vv = self.register(ref.space)
        got = out.astype(self.reg_dtype)
        if ref.pairs:
            keep = (ref.rows < R_DIM) & (ref.cols < lim)
            got[keep] = vv[ref.rows[keep], ref.cols[keep]]
            return got
        ri, ci = np.nonzero(ref.rows < R_DIM)[0], np.nonzero(ref.cols < lim)[0]
        got[np.ix_(ri, ci)] = vv[np.ix_(ref.rows[ri], ref.cols[ci])]
        return got

    def write(self, ref: Ref, values: FloatArray) -> None:
        """Write the logical matrix of ``ref`` (rounded to the store's precision), count it.

        :param ref: the destination
        :param values: values of shape ``ref.shape``
        :raises StateError: on a shape mismatch
        """
        v = np.asarray(values)
        if v.shape != ref.shape:
            raise StateError(f'values must have shape {ref.shape}, not {v.shape}')
        self.count(ref, write=True)
        arr = self._array(ref.space)
        robot = self.vv is not None and _touches_robot(ref)
        vv = self.register(ref.space).copy() if robot else None
        if ref.pairs:
            arr[ref.rows, ref.cols] = v[:, 0]
        else:
            arr[ref_index(ref)] = v.T if ref.t else v
        if vv is not None:                  # the register takes the unrounded values
            lim = _col_limit(ref.space)
            assert lim is not None
            if ref.pairs:
                keep = (ref.rows < R_DIM) & (ref.cols < lim)
                vv[ref.rows[keep], ref.cols[keep]] = v[:, 0][keep]
            else:
                phys = v.T if ref.t else v
                ri, ci = np.nonzero(ref.rows < R_DIM)[0], np.nonzero(ref.cols < lim)[0]
                vv[np.ix_(ref.rows[ri], ref.cols[ci])] = phys[np.ix_(ri, ci)]
            self.set_register(ref.space, vv)

    def traffic(self) -> tuple[IntArray, IntArray]:
        """Return copies of the words read and written per bank so far.

        :return: (reads, writes), each (B,)
        """
        return self.reads.copy(), self.writes.copy()

    # -- uncounted views for the functional kernels (they count with count()) ---------------
    def robot_block(self) -> FloatArray:
        """Return Σ_vv (no counting), kept by every backend: :meth:`robot_register`.

        :return: Σ[:3, :3]
        """
        return self.robot_register()

    def robot_register(self) -> FloatArray:
        """Return Σ_vv as the arithmetic reads it (no counting).

        With a register file wider than the word, the register's value while the banks
        hold its rounding; when something else wrote the banks' Σ_vv words since (a
        checkpoint restore, a health repair), those words, widened.

        :return: (3, 3): a view of the banks' words, or the register's value
        """
        bank = self.Sigma[:R_DIM, :R_DIM]
        if self.vv is None:
            return bank
        if np.array_equal(self.vv.astype(self.dtype), bank):
            return self.vv
        return bank.astype(self.reg_dtype)

    def gain_register(self) -> FloatArray:
        """Return the gain banks' robot rows W[:3] as the arithmetic reads them (no counting).

        Like :meth:`robot_register`: the register file's values while the banks hold their
        rounding, else the banks' words.

        :return: (3, gain columns)
        """
        bank = self.W[:R_DIM]
        if self.wv is None:
            return bank
        if np.array_equal(self.wv.astype(self.dtype), bank):
            return self.wv
        return bank.astype(self.reg_dtype)

    def register(self, space: str) -> FloatArray:
        """Return the register-backed words of 'sigma' (Σ_vv) or 'w' (W's robot rows).

        :param space: 'sigma' or 'w'
        :return: :meth:`robot_register` or :meth:`gain_register`
        """
        return self.robot_register() if space == 'sigma' else self.gain_register()

    def set_register(self, space: str, value: FloatArray) -> None:
        """Write the register-backed words of 'sigma' or 'w' (and their rounding in the banks).

        :param space: 'sigma' or 'w'
        :param value: (3, 3) or (3, gain columns)
        """
        if space == 'sigma':
            self.set_robot(value)
            return
        self.W[:R_DIM] = value
        if self.wv is not None:
            self.wv[...] = value

    def set_robot(self, value: FloatArray) -> None:
        """Write Σ_vv: the register (when there is one) and its rounded words in the banks.

        :param value: (3, 3)
        """
        self.Sigma[:R_DIM, :R_DIM] = value
        if self.vv is not None:
            self.vv[...] = value

    def sigma_view(self) -> FloatArray:
        """Return the active block of Σ as a view (no counting: the caller counts).

        :return: Σ[:m, :m]
        :raises StateError: if the store holds only the robot block (``dense`` False) and
            landmarks are mapped
        """
        if not self.dense and self.dim > R_DIM:
            raise StateError(f'this store holds only the robot block of Σ (its backend keeps '
                             f'Σ): a view of {self.dim} × {self.dim} must be read from the '
                             f'backend')
        return self.Sigma[:self.dim, :self.dim]
