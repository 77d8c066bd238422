"""The fast fused kernel of aggregation: :mod:`~kcfed.server.strategy.aggregate`'s weighted mean
and update, computed block by block, on several threads, into buffers ready for the wire.

Each element is computed as the plain numpy expression computes it, so the results are the same
bits as :class:`~kcfed.server.strategy.aggregate.WeightedMeanAccumulator` and
:func:`~kcfed.server.strategy.aggregate.apply_delta` (``tests/test_aggregate_fast.py``); what
differs is memory and time: no model-sized temporaries, and results in ``bytearray``-backed
arrays (:func:`kcfed.buffers.empty_backed`) that the codec hands to zenoh without a copy.

Two objects hold resources, and whoever owns them creates them and passes them in (a strategy
instance: one pool for all of its accumulators, one budget for those of a round):

- :class:`BlockPool`: the helper threads the loops split a large model across;
  :meth:`BlockPool.close` stops them.
- :class:`KeptBudget`: how many bytes of received contributions the accumulators that share it
  keep before folding them in (at most ``WINDOW - 1`` times the largest).

:func:`apply_delta` holds nothing and runs on the calling thread.
"""

from __future__ import annotations

import os
import threading
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from kcfed.buffers import Arrays, buffer_owner, empty_backed

__all__ = ["WINDOW", "BlockPool", "FusedMeanAccumulator", "KeptBudget", "apply_delta",
           "default_threads"]

_BLOCK = 1 << 16
"""Elements per block of the fused loops: 512 KiB of float64 scratch, which stays in a core's L2
cache; larger blocks also mean fewer Python-level calls holding the GIL, which is what limits
the threads (``bench/aggregate.py``)."""

WINDOW = 4
"""Received contributions a :class:`FusedMeanAccumulator` may keep before it folds them into
its float64 sums in one pass (at most ``WINDOW - 1`` are kept between calls)."""

_PAR_MIN = 8 * _BLOCK  # below this many elements a loop runs on the calling thread


def default_threads() -> int:
    """``KCFED_AGG_THREADS`` if set to a number, else ``min(4, cores)`` (read when called)."""
    env = os.environ.get("KCFED_AGG_THREADS", "").strip()
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            pass
    return max(1, min(4, os.cpu_count() or 1))


class BlockPool:
    """Threads that the fused loops split a large model across (numpy releases the GIL in its
    loops): the calling thread and ``threads - 1`` helpers, started on first use.

    Each element is computed the same way whatever the split, so the bits do not depend on
    ``threads`` (default :func:`default_threads`). :meth:`close` stops the helpers; a later loop
    starts them again.
    """

    def __init__(self, threads: int | None = None) -> None:
        self.threads = default_threads() if threads is None else max(1, int(threads))
        self._executor: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()

    def run(self, jobs: Sequence[tuple[int, _Job]]) -> None:
        """Run each ``(n, job)`` over its blocks ``job(i, j, scratch)``, split across threads.

        The blocks of all jobs are cut into :attr:`threads` contiguous runs of about equal size;
        each thread has its own scratch and writes only its own blocks.
        """
        work = [(job, i, j) for n, job in jobs for i, j in _blocks(n)]
        total = sum(n for n, _ in jobs)
        k = min(self.threads, len(work)) if total >= _PAR_MIN else 1
        if k <= 1:
            _go(work)
            return
        parts: list[list[tuple[_Job, int, int]]] = [[] for _ in range(k)]
        share, acc, at = total / k, 0, 0
        for item in work:
            if acc >= share * (at + 1) and at < k - 1:
                at += 1
            parts[at].append(item)
            acc += item[2] - item[1]
        with self._lock:
            if self._executor is None:
                self._executor = ThreadPoolExecutor(max_workers=self.threads - 1,
                                                    thread_name_prefix="kcfed-agg")
            futures = [self._executor.submit(_go, part) for part in parts[1:]]
        try:
            _go(parts[0])
        finally:
            for f in futures:
                f.result()

    def close(self) -> None:
        """Stop the helper threads (after the loops they run)."""
        with self._lock:
            executor, self._executor = self._executor, None
        if executor is not None:
            executor.shutdown(wait=True)


class KeptBudget:
    """The contributions kept unfolded by the accumulators that share this budget: together at
    most ``limit`` (``WINDOW - 1``) times the largest of them. Thread-safe."""

    def __init__(self, limit: int = WINDOW - 1) -> None:
        self.limit = int(limit)
        self.kept_bytes = 0
        self._sizes: Counter[int] = Counter()  # the sizes of the kept contributions
        self._lock = threading.Lock()

    def reserve(self, nbytes: int) -> bool:
        """Count a contribution of ``nbytes`` as kept if the bound still holds with it."""
        with self._lock:
            largest = max(nbytes, max(self._sizes, default=0))
            if self.kept_bytes + nbytes > self.limit * largest:
                return False
            self.kept_bytes += nbytes
            self._sizes[nbytes] += 1
            return True

    def release(self, sizes: Iterable[int]) -> None:
        """No longer count contributions of these sizes."""
        with self._lock:
            for n in sizes:
                self.kept_bytes -= n
                self._sizes[n] -= 1
                if self._sizes[n] <= 0:
                    del self._sizes[n]


def _flat(a: np.ndarray) -> np.ndarray:
    """A 1-d view of ``a`` (a copy only if ``a`` is not contiguous)."""
    return np.ascontiguousarray(a).reshape(-1)


def _blocks(n: int) -> Iterable[tuple[int, int]]:
    for i in range(0, n, _BLOCK):
        yield i, min(n, i + _BLOCK)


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


_Job = Callable[[int, int, _Scratch], None]


def _go(part: Sequence[tuple[_Job, int, int]]) -> None:
    sc = _Scratch()
    for job, i, j in part:
        job(i, j, sc)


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


class FusedMeanAccumulator:
    """Running ``sum(w_i * x_i)`` and ``sum(w_i)`` over named arrays of one fixed layout: the
    same bits as :class:`~kcfed.server.strategy.aggregate.WeightedMeanAccumulator`, faster.

    The sums are float64, and each element is computed as the plain expression computes it:
    ``((w_1 x_1 + w_2 x_2) + w_3 x_3) + ...``. The loops work block by block through cache-sized
    scratch buffers (no model-sized temporaries), split across ``pool``'s threads for large
    models (no ``pool``: on the calling thread).

    Contributions whose memory can never change (arrays decoded from a received frame: read-only
    views of a ``bytes`` object) are kept, up to ``window``, and folded into the sums together:
    one pass over the sums for several contributions. A round's last ones are folded straight
    into :meth:`mean` or :meth:`apply_mean`, and a round that never reaches the window (two
    clients) allocates no sums at all. What is kept counts against ``budget``, which the
    accumulators of a round share (one per cluster: together they keep at most ``WINDOW - 1``
    times the largest contribution, not each its own; no ``budget``: one of its own); past it a
    contribution is folded in at once. Any other input is also folded in at once, as it may
    change after :meth:`add` returns. :meth:`mean` and :meth:`apply_mean` release the budget.
    """

    def __init__(self, pool: BlockPool | None = None, budget: KeptBudget | None = None,
                 window: int = WINDOW) -> None:
        self.window = max(1, int(window))
        self._pool = pool if pool is not None else BlockPool(1)
        self._budget = budget if budget is not None else KeptBudget()
        self._sum: dict[str, np.ndarray] = {}
        self._pending: list[tuple[dict[str, np.ndarray], float]] = []
        self._kept: list[int] = []  # sizes of ``_pending`` counted against the budget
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
                and all(_frozen(np.asarray(a)) for a in arrays.values())
                and self._budget.reserve(nbytes))
        self._pending.append((flat, float(weight)))
        self.weight_sum += float(weight)
        self.count += 1
        if keep:
            self._kept.append(nbytes)
        else:
            self._fold()

    def _unkeep(self) -> None:
        kept, self._kept = self._kept, []
        self._budget.release(kept)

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
        self._pool.run(jobs)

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
        self._pool.run(jobs)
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
        self._pool.run(jobs)
        return out


def apply_delta(
    params: Mapping[str, np.ndarray], delta: Mapping[str, np.ndarray], lr: float = 1.0
) -> Arrays:
    """:func:`kcfed.server.strategy.aggregate.apply_delta` block by block, on the calling thread:
    ``params + lr * delta`` for the names in ``delta``, other names passed through.

    The same bits as ``(p.astype(float64) + lr * d.astype(float64)).astype(p.dtype)``, without
    its three model-sized temporaries, into ``bytearray``-backed arrays.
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
