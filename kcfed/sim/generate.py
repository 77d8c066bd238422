"""Generate factory data folders from simulated runs: parallel, cached, deterministic.

Each run's recording depends only on ``(SimParams, seed, task, state, run)`` (the world is rebuilt
for every run), so runs can be simulated in any order by any number of worker processes and the
result is the same bit for bit. Simulated runs are cached under
``<out>/.cache/<digest>/<task>/<state>/run_XXX.npz``, where the digest hashes the knobs, the
seed, the task table, the solver settings and the simulator version: a second call is instant.

Every factory folder is one assembly cell, a :class:`~kcfed.sim.params.Station`: with
``stations="distinct"`` copy ``k`` of a task gets its own station (:func:`draw_station` of
``(seed, task, k)``) and its runs are simulated there; with ``"same"`` every folder is the
reference cell and the copies of a task share one set of runs. A station other than the
reference is part of a run's cache key (``<task>@<station digest>/`` in the cache folder).

``channels`` is the channel set the runs record (:data:`~kcfed.sim.params.CHANNEL_SETS`):
``joint`` (the paper's joint positions and torques) or ``task`` (the tool's pose in the fixture
frame and the wrench at it); a folder's manifest names it, and the task set's runs are cached in
their own folder (``<digest>-task``). ``wrench`` says how the task set's wrench is obtained
(:data:`~kcfed.sim.params.WRENCH_SOURCES`): estimated from the joint torques, or measured by a
wrist force/torque sensor at every station (part of the station, so of its cache key).

Factory folders (``docs/DATA_FORMAT.md``) use the explicit split. Per task, the runs of each state
are split once, by seed, into a train pool and a test pool (paper section 6.3); factory copy ``k``
of the task draws its ``train_runs`` runs per state from the train pool and its ``test_runs`` from
the test pool, disjoint between copies where the pool is large enough (then wrapping round).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import multiprocessing as mp
import os
import shutil
import string
import zlib
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

import kcfed
from kcfed.sim.params import (
    CHANNEL_SETS,
    SAMPLE_RATE_HZ,
    STATION_MODES,
    SimParams,
    Station,
    check_wrench,
    params_digest,
    station_for,
)
from kcfed.sim.tasks import STATES, TASKS, get_task

if TYPE_CHECKING:
    from kcfed.sim.physics import Simulator

__all__ = [
    "CACHE_DIR_NAME",
    "FactoryPlan",
    "RunStore",
    "cache_root",
    "factory_name",
    "generate",
    "plan_factories",
    "simulate_keys",
    "simulate_runs",
    "write_factory",
    "write_factory_bag",
]

CACHE_DIR_NAME = ".cache"
SOURCE = f"kcfed-sim {kcfed.__version__}"

Progress = Callable[[int, int], None]
#: ``{(task, state): [run 0 data, run 1 data, ...]}``, each ``(T, 12)`` float32.
RunStore = dict[tuple[str, str], list[np.ndarray]]


def cache_root(out: str | os.PathLike[str], params: SimParams, seed: int,
               channels: str = "joint") -> Path:
    """The cache folder of one (knobs, seed, channel set) under ``out``."""
    _check_channels(channels)
    digest = params_digest(params, seed)
    task_blob = json.dumps([dataclasses.asdict(t) for t in TASKS.values()], sort_keys=True)
    digest = f"{digest}-{zlib.crc32(task_blob.encode()):08x}"
    if channels != "joint":
        digest = f"{digest}-{channels}"
    return Path(out) / CACHE_DIR_NAME / digest


def _check_channels(channels: str) -> None:
    if channels not in CHANNEL_SETS:
        raise ValueError(f"channels must be one of {', '.join(CHANNEL_SETS)}, got {channels!r}")


def _cache_path(root: Path, task: str, state: str, run: int, station: Station) -> Path:
    folder = task if station.is_reference else f"{task}@{station.digest()}"
    return root / folder / state / f"run_{run:03d}.npz"


# --- workers ----------------------------------------------------------------------------------

_worker_sim: Simulator | None = None


def _worker_init() -> None:
    from kcfed.sim.physics import Simulator  # pybullet, in the processes that simulate

    global _worker_sim
    _worker_sim = Simulator()


#: one run: (task, station, state, run index).
RunKey = tuple[str, Station, str, int]


def _simulate_job(job: tuple[RunKey, SimParams, int, str]) -> tuple[RunKey, np.ndarray]:
    from kcfed.sim.physics import Simulator, run_seed

    key, params, seed, channels = job
    task, station, state, run = key
    global _worker_sim
    if _worker_sim is None:
        _worker_sim = Simulator()
    data = _worker_sim.run(get_task(task), state, params, run_seed(seed, task, state, run),
                           station, channels)
    return key, data


def _save(path: Path, data: np.ndarray) -> None:
    from kcfed.atomic import atomic_open

    with atomic_open(path, "wb", durable=False, shared=True) as f:  # a torn file is re-run
        np.savez(f, data=data)


def _load(path: Path) -> np.ndarray | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            return np.array(z["data"])
    except (OSError, KeyError, ValueError):
        return None


def simulate_keys(
    keys: Sequence[RunKey],
    params: SimParams,
    seed: int,
    *,
    workers: int = 1,
    cache: str | os.PathLike[str] | None = None,
    progress: Progress | None = None,
    channels: str = "joint",
) -> dict[RunKey, np.ndarray]:
    """Simulate the runs ``keys`` (reading and filling ``cache``, which must be the channel
    set's, :func:`cache_root`); see :func:`simulate_runs`."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    _check_channels(channels)
    keys = list(dict.fromkeys(keys))
    for key in keys:
        get_task(key[0])
    root = Path(cache) if cache is not None else None
    out: dict[RunKey, np.ndarray] = {}
    todo: list[tuple[RunKey, SimParams, int, str]] = []
    for key in keys:
        t, st, s, r = key
        hit = _load(_cache_path(root, t, s, r, st)) if root is not None else None
        if hit is None:
            todo.append((key, params, seed, channels))
        else:
            out[key] = hit
    total = len(keys)
    done = total - len(todo)
    if progress is not None:
        progress(done, total)

    def collect(results: Iterable[tuple[RunKey, np.ndarray]]) -> None:
        nonlocal done
        for key, data in results:
            out[key] = data
            if root is not None:
                t, st, s, r = key
                _save(_cache_path(root, t, s, r, st), data)
            done += 1
            if progress is not None:
                progress(done, total)

    # Most expensive first (gear-on-gear, ring-on-ring contact), so workers finish together.
    todo.sort(key=lambda j: (j[0][2] != "repeated", j[0][0][0] == "P"))
    if workers == 1 or len(todo) <= 1:
        collect(_simulate_job(j) for j in todo)
    elif todo:
        ctx = mp.get_context("spawn")
        with ctx.Pool(min(workers, len(todo)), initializer=_worker_init) as pool:
            collect(pool.imap_unordered(_simulate_job, todo, chunksize=1))
    return out


def simulate_runs(
    tasks: Sequence[str],
    runs: int,
    params: SimParams,
    seed: int,
    *,
    workers: int = 1,
    cache: str | os.PathLike[str] | None = None,
    states: Sequence[str] = STATES,
    progress: Progress | None = None,
    stations: Mapping[str, Station] | None = None,
    channels: str = "joint",
) -> RunStore:
    """Simulate runs ``0 .. runs-1`` of every task and state (reading and filling ``cache``).

    ``cache`` is a folder (see :func:`cache_root`) or ``None`` for no caching. ``workers`` > 1
    uses a spawn-context process pool; the results are the same for any number of workers.
    ``progress(done, total)`` is called after every run. ``stations`` gives a task's station
    (default: the reference cell); ``channels`` the channel set the runs record.
    """
    if runs < 1:
        raise ValueError(f"runs must be >= 1, got {runs}")
    ref = Station()
    at = {t: (stations or {}).get(t, ref) for t in tasks}
    keys = [(t, at[t], s, r) for t in tasks for s in states for r in range(runs)]
    done = simulate_keys(keys, params, seed, workers=workers, cache=cache, progress=progress,
                         channels=channels)
    return {(t, s): [done[(t, at[t], s, r)] for r in range(runs)] for t in tasks for s in states}


# --- factory folders --------------------------------------------------------------------------


def factory_name(task: str, copy: int) -> str:
    """``P1-a``, ``P1-b``, …: the folder name of copy ``copy`` (0-based) of ``task``."""
    if not 0 <= copy < 26:
        raise ValueError(f"copy must be in 0..25, got {copy}")
    return f"{task}-{string.ascii_lowercase[copy]}"


@dataclass(frozen=True)
class FactoryPlan:
    """Which runs (indices per state) go into one factory's train and test folders."""

    task: str
    copy: int
    train: dict[str, tuple[int, ...]]
    test: dict[str, tuple[int, ...]]

    @property
    def name(self) -> str:
        return factory_name(self.task, self.copy)


log = logging.getLogger(__name__)


def _take(pool: Sequence[int], start: int, n: int) -> tuple[int, ...]:
    return tuple(sorted(pool[(start + i) % len(pool)] for i in range(n)))


def _per_copy(train_runs: int | Sequence[int], copies: int) -> list[int]:
    """``train_runs`` as one count per copy (an int is the same count for every copy)."""
    sizes = [int(train_runs)] * copies if isinstance(train_runs, int) else [
        int(n) for n in train_runs]
    if len(sizes) != copies:
        raise ValueError(f"train_runs gives {len(sizes)} counts for {copies} copies")
    return sizes


def plan_factories(
    task: str, *, runs: int, copies: int, train_runs: int | Sequence[int], test_runs: int,
    test_pool: int, seed: int,
) -> list[FactoryPlan]:
    """Split each state's runs once into a train and a test pool, then give each copy its runs.

    The pools are drawn with a generator seeded by ``(seed, task, state)``; copies take
    consecutive slices of a shuffled pool (disjoint while the pool lasts, then wrapping round).
    ``train_runs`` is one count for every copy or one count per copy (a reference factory that
    holds more runs than the few-shot clients beside it: copy 0 takes the first slice, copy 1
    the next, and so on).
    """
    if not 1 <= test_pool < runs:
        raise ValueError(f"test_pool must be in 1..{runs - 1}, got {test_pool}")
    if not 1 <= copies <= 26:
        raise ValueError(f"copies must be in 1..26, got {copies}")
    sizes = _per_copy(train_runs, copies)
    for n in sizes:
        if not 1 <= n <= runs - test_pool:
            raise ValueError(f"train_runs must be in 1..{runs - test_pool} (runs - test_pool), "
                             f"got {n}")
    if not 1 <= test_runs <= test_pool:
        raise ValueError(f"test_runs must be in 1..{test_pool} (test_pool), got {test_runs}")
    starts = [sum(sizes[:k]) for k in range(copies)]
    _warn_overlap(task, runs - test_pool, test_pool, starts, sizes, test_runs)
    plans = [FactoryPlan(task, k, {}, {}) for k in range(copies)]
    for s in STATES:
        rng = np.random.default_rng([seed, zlib.crc32(task.encode()), STATES.index(s), 7])
        order = [int(i) for i in rng.permutation(runs)]
        test_ids, train_ids = order[:test_pool], order[test_pool:]
        for k, plan in enumerate(plans):
            plan.train[s] = _take(train_ids, starts[k], sizes[k])
            plan.test[s] = _take(test_ids, k * test_runs, test_runs)
    return plans


def _warn_overlap(task: str, train_pool: int, test_pool: int, starts: Sequence[int],
                  sizes: Sequence[int], test_runs: int) -> None:
    """Warn when copies wrap round the train pool: they then share training runs, and two
    copies with the same train and test slices are the same factory twice (an experiment's
    "independent" clients would not be)."""
    need = sum(sizes)
    if need <= train_pool:
        return
    slices: dict[tuple[int, int, int], int] = {}
    same: list[str] = []
    for k, (start, size) in enumerate(zip(starts, sizes, strict=True)):
        key = (start % train_pool, size, k * test_runs % test_pool)
        if key in slices:
            same.append(f"{string.ascii_lowercase[slices[key]]}={string.ascii_lowercase[k]}")
        else:
            slices[key] = k
    log.warning(
        "%s: %d copies of %s training runs per state need %d, but the train pool has %d "
        "(runs - test_pool): copies share training runs%s; raise runs to at least %d",
        task, len(sizes), "/".join(map(str, sorted(set(sizes)))), need, train_pool,
        f", and copies {', '.join(same)} take the same runs (the same factory twice, unless"
        " stations are distinct: then the same draws in other cells)" if same else "",
        need + test_pool,
    )


def write_factory(
    folder: str | os.PathLike[str],
    plan: FactoryPlan,
    store: RunStore,
    *,
    params: SimParams,
    seed: int,
    fmt: Literal["npz", "csv"] = "npz",
    station: Station | None = None,
    stations: str = "same",
    channels: str = "joint",
) -> Path:
    """Write one factory folder (manifest + ``train/<state>/`` + ``test/<state>/``) of runs of
    the channel set ``channels``; the manifest's ``meta`` records the station (``station``), how
    it was chosen (``stations``) and the channel set (``channels``).

    An existing folder is replaced only if kcfed-sim wrote it (its manifest says so).
    """
    from kcfed.data.format import CHANNEL_SETS as NAMES
    from kcfed.data.format import write_manifest, write_run_csv, write_run_npz

    _check_channels(channels)
    names = NAMES[channels]
    root = Path(folder)
    if root.exists() and any(root.iterdir()):
        manifest = root / "kcfed-data.json"
        try:
            source = json.loads(manifest.read_text()).get("source", "")
        except (OSError, ValueError):
            source = ""
        if not str(source).startswith("kcfed-sim"):
            raise FileExistsError(f"{root} exists and was not written by kcfed-sim; "
                                  "not overwriting it")
        for sub in ("train", "test", "runs"):
            shutil.rmtree(root / sub, ignore_errors=True)
    task = get_task(plan.task)
    # The manifest first: a folder left half-written is still recognisably ours.
    write_manifest(
        root, task=plan.task, sample_rate_hz=SAMPLE_RATE_HZ, source=SOURCE, channels=names,
        meta={"family": task.family, "copy": plan.copy, "seed": seed,
              "sim_params": params.to_dict(), "stations": stations, "channels": channels,
              "station": (station or Station()).to_dict(),
              "runs": {"train": {s: list(v) for s, v in plan.train.items()},
                       "test": {s: list(v) for s, v in plan.test.items()}}},
    )
    writer = write_run_npz if fmt == "npz" else write_run_csv
    for split, chosen in (("train", plan.train), ("test", plan.test)):
        for s in STATES:
            for r in chosen[s]:
                data = store[(plan.task, s)][r]
                t = np.arange(data.shape[0], dtype=np.float64) / SAMPLE_RATE_HZ
                writer(root / split / s / f"run_{r:03d}.{fmt}", data, t, names)
    return root


def write_factory_bag(
    folder: str | os.PathLike[str],
    plan: FactoryPlan,
    store: RunStore,
    *,
    seed: int,
    rate_hz: float = 250.0,
    storage: Literal["mcap", "sqlite3"] = "mcap",
    station: Station | None = None,
    stations: str = "same",
) -> Path:
    """Write one factory's runs as a robot would record them: one ROS 2 bag of
    ``/joint_states`` and a ``labels.csv`` of its time spans (:mod:`kcfed.sim.bag`), the runs in
    an order shuffled by ``(seed, task, copy)`` as the states of a shift come."""
    from kcfed.sim.bag import write_recording

    runs = [(split, s, store[(plan.task, s)][r])
            for split, chosen in (("train", plan.train), ("test", plan.test))
            for s in STATES for r in chosen[s]]
    rng = np.random.default_rng([seed, zlib.crc32(plan.task.encode()), plan.copy, 13])
    runs = [runs[i] for i in rng.permutation(len(runs))]
    return write_recording(folder, runs, rate_hz=rate_hz, storage=storage,
                           seed=seed * 1000 + plan.copy,
                           meta={"source": SOURCE, "task": plan.task, "copy": plan.copy,
                                 "seed": seed, "stations": stations,
                                 "station": (station or Station()).to_dict()})


def generate(
    out: str | os.PathLike[str],
    tasks: Sequence[str],
    *,
    runs: int = 30,
    copies: int = 1,
    train_runs: int | Sequence[int] = 5,
    test_runs: int = 5,
    test_pool: int | None = None,
    seed: int = 0,
    params: SimParams | None = None,
    fmt: Literal["npz", "csv", "rosbag"] = "npz",
    workers: int = 1,
    use_cache: bool = True,
    progress: Progress | None = None,
    bag_rate_hz: float = 250.0,
    bag_storage: Literal["mcap", "sqlite3"] = "mcap",
    stations: str = "same",
    channels: str = "joint",
    wrench: str = "estimate",
) -> list[Path]:
    """Simulate (or read from the cache) and write ``copies`` factory folders per task.

    ``test_pool`` (default ``runs // 3``) runs per state are held out for testing;
    ``train_runs`` is one count for all copies or one per copy (:func:`plan_factories`). Returns
    the factory folders, ``<out>/<task>-<letter>``. With ``fmt="rosbag"`` each of those folders
    holds a recording to import instead (:func:`write_factory_bag`). ``stations``: ``same``
    (every folder the reference cell, the default here so that callers keep their recordings)
    or ``distinct`` (every folder its own station; only the runs a folder uses are simulated).
    ``channels``: ``joint`` or ``task`` (see the module docstring; a bag of ``/joint_states``
    carries the joint set only). ``wrench``: ``estimate`` or ``wrist`` (task channels only).
    """
    params = params or SimParams()
    if fmt not in ("npz", "csv", "rosbag"):
        raise ValueError(f"fmt must be 'npz', 'csv' or 'rosbag', got {fmt!r}")
    if stations not in STATION_MODES:
        raise ValueError(f"stations must be one of {', '.join(STATION_MODES)}, got {stations!r}")
    _check_channels(channels)
    check_wrench(wrench, channels)
    if fmt == "rosbag" and channels != "joint":
        raise ValueError("a ROS 2 bag of /joint_states records the joint channels only; "
                         "use --format npz or csv for the task channels")
    pool = runs // 3 if test_pool is None else test_pool
    plans = [p for t in tasks for p in plan_factories(
        t, runs=runs, copies=copies, train_runs=train_runs, test_runs=test_runs,
        test_pool=pool, seed=seed)]
    at = {(p.task, p.copy): station_for(stations, seed, p.task, p.copy, wrench) for p in plans}
    cache = cache_root(out, params, seed, channels) if use_cache else None
    keys = [(p.task, at[(p.task, p.copy)], s, r)
            for p in plans for split in (p.train, p.test) for s in STATES for r in split[s]]
    done = simulate_keys(keys, params, seed, workers=workers, cache=cache, progress=progress,
                         channels=channels)
    empty = np.empty((0, 12), np.float32)
    folders = []
    for p in plans:
        st = at[(p.task, p.copy)]
        store: RunStore = {(p.task, s): [done.get((p.task, st, s, r), empty) for r in range(runs)]
                           for s in STATES}
        if fmt == "rosbag":
            folders.append(write_factory_bag(Path(out) / p.name, p, store, seed=seed,
                                             rate_hz=bag_rate_hz, storage=bag_storage,
                                             station=st, stations=stations))
        else:
            folders.append(write_factory(Path(out) / p.name, p, store, params=params, seed=seed,
                                         fmt=fmt, station=st, stations=stations,
                                         channels=channels))
    return folders
