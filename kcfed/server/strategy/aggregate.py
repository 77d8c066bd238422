"""Aggregation as pure functions over named arrays; inputs are never mutated.

:func:`weighted_mean` is the plain definition, tested against ``np.average(..., weights=...)``.
:class:`WeightedMeanAccumulator` is the streaming form (one explicit ``(sum, weight_sum)`` pair, as
FedJAX's ``fed_avg.py``): memory O(model size) whatever the number of clients, and the same result
as :func:`weighted_mean` up to float64 rounding. Sums are kept in float64.

Robust aggregation, against valid but harmful updates (a client that scales or flips its delta):

- :func:`coordinate_median` — the coordinate-wise median (Yin et al., "Byzantine-Robust
  Distributed Learning: Towards Optimal Statistical Rates", ICML 2018; Flower's ``FedMedian``);
- :func:`trimmed_mean` — per coordinate, drop the ``floor(beta * n)`` largest and smallest values
  and average the rest (the same paper; Flower's ``FedTrimmedAvg``);
- :func:`clip_by_norm` — scale a delta down to an L2 bound (norm clipping: each client's
  influence on a mean is bounded by ``bound / n``);
- :func:`within_norm_ratio` — which deltas have an L2 norm at most ``ratio`` times the median norm
  of the round (the others are rejected).

Median, trimmed mean and the median-norm rule need every delta of the round at once, so they are
**not streaming**: the server holds O(clients x model) for them. Clipping to an absolute bound
works one delta at a time and streams. Median and trimmed mean are unweighted, as in Flower:
weighting by ``num_examples`` would let one client claim a huge weight.
"""

from __future__ import annotations

import math
import os
import threading
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from kcfed.buffers import buffer_owner, empty_backed

Arrays = dict[str, np.ndarray]

__all__ = [
    "WeightedMeanAccumulator",
    "apply_delta",
    "clip_by_norm",
    "coordinate_median",
    "l2_norm",
    "select",
    "trimmed_mean",
    "weighted_mean",
    "within_norm_ratio",
]


_BLOCK = 1 << 16
"""Elements per block of the fused loops: 512 KiB of float64 scratch, which stays in a core's L2
cache; larger blocks also mean fewer Python-level calls holding the GIL, which is what limits
the threads (``bench/aggregate.py``)."""

WINDOW = 4
"""Received contributions a :class:`WeightedMeanAccumulator` may keep before it folds them into
its float64 sums in one pass (at most ``WINDOW - 1`` are kept between calls)."""


def _default_threads() -> int:
    env = os.environ.get("KCFED_AGG_THREADS", "").strip()
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            pass
    return max(1, min(4, os.cpu_count() or 1))


THREADS = _default_threads()
"""Threads the fused loops split a large model across (numpy releases the GIL in its loops):
``min(4, cores)``, or ``KCFED_AGG_THREADS``. Each element is computed the same way whatever the
split, so the bits do not depend on it."""

_kept_lock = threading.Lock()
_kept_bytes = 0  # what all accumulators of the process keep unfolded
_kept_sizes: Counter[int] = Counter()  # the sizes of the contributions they keep


def _reserve(nbytes: int) -> bool:
    """Count a contribution of ``nbytes`` as kept if all kept ones stay within ``WINDOW - 1``
    times the largest of them: the bound holds across accumulators (one per cluster)."""
    global _kept_bytes
    with _kept_lock:
        largest = max(nbytes, max(_kept_sizes, default=0))
        if _kept_bytes + nbytes > (WINDOW - 1) * largest:
            return False
        _kept_bytes += nbytes
        _kept_sizes[nbytes] += 1
        return True


def _release(sizes: list[int]) -> None:
    global _kept_bytes
    if sizes:
        with _kept_lock:
            for n in sizes:
                _kept_bytes -= n
                _kept_sizes[n] -= 1
                if _kept_sizes[n] <= 0:
                    del _kept_sizes[n]


_PAR_MIN = 8 * _BLOCK  # below this many elements a loop runs on the calling thread
_pool: ThreadPoolExecutor | None = None
_pool_size = 0
_pool_lock = threading.Lock()


def _executor(n: int) -> ThreadPoolExecutor:
    """The shared pool of helper threads, with at least ``n`` of them."""
    global _pool, _pool_size
    with _pool_lock:
        if _pool is None or _pool_size < n:
            _pool = ThreadPoolExecutor(max_workers=n, thread_name_prefix="kcfed-agg")
            _pool_size = n
        return _pool


def _flat(a: np.ndarray) -> np.ndarray:
    """A 1-d view of ``a`` (a copy only if ``a`` is not contiguous)."""
    return np.ascontiguousarray(a).reshape(-1)


def _blocks(n: int) -> Iterable[tuple[int, int]]:
    for i in range(0, n, _BLOCK):
        yield i, min(n, i + _BLOCK)


_Job = Callable[[int, int, "_Scratch"], None]


class _Scratch:
    """Per-thread scratch blocks: two float64 ones, and one per other dtype on demand."""

    def __init__(self) -> None:
        self.a = np.empty(_BLOCK, dtype=np.float64)
        self.b = np.empty(_BLOCK, dtype=np.float64)
        self._typed: dict[np.dtype, np.ndarray] = {}

    def typed(self, dtype: np.dtype, n: int) -> np.ndarray:
        buf = self._typed.get(dtype)
        if buf is None:
            buf = self._typed[dtype] = np.empty(_BLOCK, dtype=dtype)
        return buf[:n]


def _run(jobs: Sequence[tuple[int, _Job]]) -> None:
    """Run each ``(n, job)`` over its blocks ``job(i, j, scratch)``, split across threads.

    The blocks of all jobs are cut into :data:`THREADS` contiguous runs of about equal size;
    each thread has its own scratch and writes only its own blocks.
    """
    work = [(job, i, j) for n, job in jobs for i, j in _blocks(n)]
    total = sum(n for n, _ in jobs)
    k = min(THREADS, len(work)) if total >= _PAR_MIN else 1
    if k <= 1:
        sc = _Scratch()
        for job, i, j in work:
            job(i, j, sc)
        return
    parts: list[list[tuple[_Job, int, int]]] = [[] for _ in range(k)]
    share, acc, at = total / k, 0, 0
    for item in work:
        if acc >= share * (at + 1) and at < k - 1:
            at += 1
        parts[at].append(item)
        acc += item[2] - item[1]

    def go(part: list[tuple[_Job, int, int]]) -> None:
        sc = _Scratch()
        for job, i, j in part:
            job(i, j, sc)

    futures = [_executor(k - 1).submit(go, part) for part in parts[1:]]
    try:
        go(parts[0])
    finally:
        for f in futures:
            f.result()


def _frozen(a: np.ndarray) -> bool:
    """Whether ``a``'s values can never change: read-only, and its memory is a ``bytes`` object
    (an array decoded from a received frame) down the chain of its bases."""
    root, readonly = buffer_owner(a)
    return readonly and isinstance(root, bytes)


def _update_block(out: np.ndarray, p: np.ndarray, d: np.ndarray, lr: float,
                  tmp: np.ndarray) -> None:
    """``out = p + lr * d`` for one block, in float64 (``d`` float64, overwritten; ``tmp`` a
    float64 scratch of the block's size), cast to ``out``'s dtype."""
    np.multiply(d, lr, out=d)
    tmp[...] = p
    np.add(tmp, d, out=d)
    out[...] = d


def _add_scaled(t: np.ndarray, x: np.ndarray, w: float, u: np.ndarray, first: bool) -> None:
    """``t = w * x`` (``first``) or ``t += w * x``, in float64; ``u`` a scratch of t's size."""
    if first:  # the exact cast to float64, then the multiply (the same bits as cast, then *)
        np.multiply(x, w, out=t, dtype=np.float64)
        return
    np.multiply(x, w, out=u, dtype=np.float64)
    np.add(t, u, out=t)


class WeightedMeanAccumulator:
    """Running ``sum(w_i * x_i)`` and ``sum(w_i)`` over named arrays of one fixed layout.

    The sums are float64, and each element is computed as the plain expression computes it:
    ``((w_1 x_1 + w_2 x_2) + w_3 x_3) + ...``, so the same bits. The loops work block by block
    through cache-sized scratch buffers (no model-sized temporaries), split across
    :data:`THREADS` threads for large models.

    Contributions whose memory can never change (arrays decoded from a received frame: read-only
    views of a ``bytes`` object) are kept, up to :data:`WINDOW`, and folded into the sums
    together: one pass over the sums for several contributions. A round's last ones are folded
    straight into :meth:`mean` or :meth:`apply_mean`, and a round that never reaches the window
    (two clients) allocates no sums at all. All the accumulators of a process together keep at
    most ``WINDOW - 1`` times the largest contribution (one per cluster share that, they do not
    each keep their own); past it a contribution is folded in at once. Any other input is also
    folded in at once, as it may change after :meth:`add` returns.
    """

    def __init__(self, window: int = WINDOW) -> None:
        self.window = max(1, int(window))
        self._sum: dict[str, np.ndarray] = {}
        self._pending: list[tuple[dict[str, np.ndarray], float]] = []
        self._kept: list[int] = []  # sizes of ``_pending`` counted against the process's bound
        self._shapes: dict[str, tuple[int, ...]] = {}
        self._dtypes: dict[str, np.dtype] = {}
        self.weight_sum = 0.0
        self.count = 0

    def add(self, arrays: Mapping[str, np.ndarray], weight: float) -> None:
        """Add one contribution. Its names and shapes must match the first one's."""
        if not weight > 0:
            raise ValueError(f"weight must be > 0, got {weight}")
        if self.count == 0:
            for name, a in arrays.items():
                a = np.asarray(a)
                self._shapes[name] = a.shape
                self._dtypes[name] = a.dtype
        else:
            if set(arrays) != set(self._shapes):
                diff = sorted(set(arrays) ^ set(self._shapes))
                raise ValueError(f"names differ from the first contribution: {diff}")
            for name, a in arrays.items():
                if np.shape(a) != self._shapes[name]:
                    raise ValueError(
                        f"{name}: shape {np.shape(a)} differs from {self._shapes[name]}")
        flat = {name: _flat(np.asarray(a)) for name, a in arrays.items()}
        nbytes = sum(a.nbytes for a in flat.values())
        keep = (len(self._pending) < self.window - 1
                and all(_frozen(np.asarray(a)) for a in arrays.values()) and _reserve(nbytes))
        self._pending.append((flat, float(weight)))
        self.weight_sum += float(weight)
        self.count += 1
        if keep:
            self._kept.append(nbytes)
        else:
            self._fold()

    def _unkeep(self) -> None:
        kept, self._kept = self._kept, []
        _release(kept)

    def __del__(self) -> None:
        try:
            self._unkeep()
        except Exception:  # interpreter shutdown: the module may be gone
            pass

    def _fold(self) -> None:
        """Fold the kept contributions into the float64 sums (allocated on the first fold)."""
        pend, self._pending = self._pending, []
        self._unkeep()
        if not pend:
            return
        first = not self._sum
        if first:
            self._sum = {n: np.empty(self._shapes[n], np.float64) for n in self._shapes}
        jobs: list[tuple[int, _Job]] = []
        for name, s in self._sum.items():
            sf, xs = s.reshape(-1), [(c[name], w) for c, w in pend]

            def job(i: int, j: int, sc: _Scratch, sf: np.ndarray = sf,
                    xs: list[tuple[np.ndarray, float]] = xs) -> None:
                t = sf[i:j]
                for k, (x, w) in enumerate(xs):
                    _add_scaled(t, x[i:j], w, sc.a[: j - i], first and k == 0)

            jobs.append((sf.size, job))
        _run(jobs)

    def _block_sum(self, name: str, i: int, j: int, sc: _Scratch) -> np.ndarray:
        """The float64 sum of elements ``[i, j)`` of ``name``: the sums' block if any were
        folded (then no contributions are kept), else the kept ones', in ``sc.a``."""
        if self._sum:
            return self._sum[name].reshape(-1)[i:j]
        t = sc.a[: j - i]
        for k, (c, w) in enumerate(self._pending):
            _add_scaled(t, c[name][i:j], w, sc.b[: j - i], k == 0)
        return t

    def _settle(self) -> None:
        if self.count == 0:
            raise ValueError("no contributions to average")
        if self._sum:  # one fold already: the rest joins the sums
            self._fold()
        else:  # the kept ones stay for the result, no longer counted: the round is over
            self._unkeep()

    def mean(self) -> Arrays:
        """The weighted mean, in each array's original dtype."""
        self._settle()
        out: Arrays = {}
        jobs: list[tuple[int, _Job]] = []
        for name, shape in self._shapes.items():
            res = out[name] = np.empty(shape, dtype=self._dtypes[name])
            rf = res.reshape(-1)

            def job(i: int, j: int, sc: _Scratch, name: str = name, rf: np.ndarray = rf) -> None:
                t = self._block_sum(name, i, j, sc)
                a = sc.b[: j - i] if t.base is not sc.a else t  # never write into the sums
                np.multiply(t, 1.0 / self.weight_sum, out=a)
                rf[i:j] = a  # cast, as (s * (1 / w)).astype(dtype)

            jobs.append((rf.size, job))
        _run(jobs)
        return out

    def apply_mean(self, params: Mapping[str, np.ndarray], lr: float = 1.0) -> Arrays:
        """``apply_delta(params, self.mean(), lr)`` in one pass, without the mean's arrays.

        Block by block: the mean in float64, cast to its dtype as :meth:`mean` does, then the
        float64 ``params + lr * mean`` cast to each parameter's dtype as :func:`apply_delta`
        does: the same operations in the same order, so the same bits (tested). With ``lr`` 1
        and a float32 (or float64) mean for a parameter of its dtype, that update is the plain
        ``p + mean`` in the parameter's dtype: IEEE addition rounded once to float32 equals the
        float64 sum of two float32 numbers rounded to float32 (53 >= 2 * 24 + 2 bits, so double
        rounding is innocuous), and it costs one operation instead of four.
        """
        self._settle()
        unknown = set(self._shapes) - set(params)
        if unknown:
            raise ValueError(f"delta has names the model lacks: {sorted(unknown)}")
        for name, shape in self._shapes.items():
            if params[name].shape != shape:
                raise ValueError(
                    f"{name}: delta shape {shape} differs from {params[name].shape}")
        out = dict(params)
        jobs: list[tuple[int, _Job]] = []
        for name in self._shapes:
            p, mdt = params[name], self._dtypes[name]
            res = out[name] = empty_backed(p.shape, p.dtype)
            rf, pf = res.reshape(-1), _flat(p)
            plain = lr == 1.0 and p.dtype == mdt and mdt in (np.float32, np.float64)

            def job(i: int, j: int, sc: _Scratch, name: str = name, rf: np.ndarray = rf,
                    pf: np.ndarray = pf, mdt: np.dtype = mdt, plain: bool = plain) -> None:
                n = j - i
                t = self._block_sum(name, i, j, sc)
                a = sc.a[:n] if t.base is sc.a else sc.b[:n]  # never write into the sums
                if plain:  # the mean cast to its dtype as it is computed (same bits)
                    m = a if mdt == np.float64 else sc.typed(mdt, n)
                    np.multiply(t, 1.0 / self.weight_sum, out=m, casting="same_kind")
                    np.add(pf[i:j], m, out=rf[i:j])
                    return
                np.multiply(t, 1.0 / self.weight_sum, out=a)
                m = a if mdt == np.float64 else sc.typed(mdt, n)
                m[...] = a  # the mean in its own dtype (a no-op for float64)
                a[...] = m
                other = sc.b[:n] if a.base is sc.a else sc.a[:n]
                _update_block(rf[i:j], pf[i:j], a, lr, other)

            jobs.append((rf.size, job))
        _run(jobs)
        return out


def weighted_mean(items: Iterable[tuple[Mapping[str, np.ndarray], float]]) -> Arrays:
    """``sum(w_i * x_i) / sum(w_i)`` per name over ``(arrays, weight)`` pairs."""
    acc = WeightedMeanAccumulator()
    for arrays, weight in items:
        acc.add(arrays, weight)
    return acc.mean()


def apply_delta(
    params: Mapping[str, np.ndarray], delta: Mapping[str, np.ndarray], lr: float = 1.0
) -> Arrays:
    """``params + lr * delta`` for the names in ``delta``; other names are passed through.

    Computed in float64 and cast back to each parameter's dtype, block by block (the same bits
    as ``(p.astype(float64) + lr * d.astype(float64)).astype(p.dtype)``, without its three
    model-sized temporaries).
    """
    unknown = set(delta) - set(params)
    if unknown:
        raise ValueError(f"delta has names the model lacks: {sorted(unknown)}")
    out = dict(params)
    tmp = np.empty(_BLOCK, dtype=np.float64)
    tmp2 = np.empty(_BLOCK, dtype=np.float64)
    for name, d in delta.items():
        p = params[name]
        if np.shape(d) != p.shape:
            raise ValueError(f"{name}: delta shape {np.shape(d)} differs from {p.shape}")
        res = empty_backed(p.shape, p.dtype)
        rf, pf, df = res.reshape(-1), _flat(p), _flat(np.asarray(d))
        for i, j in _blocks(rf.size):
            t = tmp[: j - i]
            t[...] = df[i:j]
            _update_block(rf[i:j], pf[i:j], t, lr, tmp2[: j - i])
        out[name] = res
    return out


def select(params: Mapping[str, np.ndarray], names: Iterable[str]) -> Arrays:
    """The sub-dict of ``params`` with ``names``, in ``params``' order."""
    wanted = set(names)
    return {k: v for k, v in params.items() if k in wanted}


def l2_norm(arrays: Mapping[str, np.ndarray]) -> float:
    """The L2 norm of all of ``arrays`` taken as one vector (in float64)."""
    total = 0.0
    for a in arrays.values():
        flat = np.asarray(a, dtype=np.float64).reshape(-1)
        total += float(np.dot(flat, flat))
    return math.sqrt(total)


def clip_by_norm(arrays: Mapping[str, np.ndarray], max_norm: float) -> Arrays:
    """``arrays`` scaled by ``min(1, max_norm / ||arrays||)``: the L2 norm is at most ``max_norm``.

    Returns a new dict; arrays under the bound are passed through uncopied.
    """
    if not max_norm > 0:
        raise ValueError(f"max_norm must be > 0, got {max_norm}")
    norm = l2_norm(arrays)
    if norm <= max_norm:
        return dict(arrays)
    scale = max_norm / norm
    return {
        k: (np.asarray(a, dtype=np.float64) * scale).astype(a.dtype, copy=False)
        for k, a in arrays.items()
    }


def within_norm_ratio(norms: Sequence[float], max_ratio: float) -> list[bool]:
    """For each norm, whether it is at most ``max_ratio`` times the median of ``norms``."""
    if not max_ratio > 0:
        raise ValueError(f"max_ratio must be > 0, got {max_ratio}")
    if not norms:
        return []
    bound = max_ratio * float(np.median(np.asarray(norms, dtype=np.float64)))
    return [float(n) <= bound for n in norms]


def _stacked(items: Sequence[Mapping[str, np.ndarray]]) -> Iterable[tuple[str, np.ndarray]]:
    if not items:
        raise ValueError("no contributions to aggregate")
    names = set(items[0])
    for i, arrays in enumerate(items[1:], start=1):
        if set(arrays) != names:
            raise ValueError(f"contribution {i}: names differ: {sorted(set(arrays) ^ names)}")
    for name in items[0]:
        shapes = {np.shape(arrays[name]) for arrays in items}
        if len(shapes) != 1:
            raise ValueError(f"{name}: shapes differ: {sorted(shapes)}")
        yield name, np.stack([np.asarray(a[name], dtype=np.float64) for a in items])


def coordinate_median(items: Sequence[Mapping[str, np.ndarray]]) -> Arrays:
    """The coordinate-wise median of named arrays (unweighted), in each array's dtype."""
    return {
        name: np.median(stack, axis=0).astype(items[0][name].dtype, copy=False)
        for name, stack in _stacked(items)
    }


def trimmed_mean(items: Sequence[Mapping[str, np.ndarray]], trim_fraction: float) -> Arrays:
    """Coordinate-wise mean after dropping the ``floor(trim_fraction * n)`` largest and smallest.

    ``trim_fraction`` is in ``[0, 0.5)``; 0 is the plain unweighted mean.
    """
    if not 0 <= trim_fraction < 0.5:
        raise ValueError(f"trim_fraction must be in [0, 0.5), got {trim_fraction}")
    n = len(items)
    k = math.floor(trim_fraction * n)
    out: Arrays = {}
    for name, stack in _stacked(items):
        kept = np.sort(stack, axis=0)[k : n - k]
        out[name] = kept.mean(axis=0).astype(items[0][name].dtype, copy=False)
    return out
