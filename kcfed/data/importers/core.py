"""What every importer shares: joints by name, checked timestamps, units, resampling, runs.

A reader (``rosbag.py``, ``ur_rtde.py``, ``columns.py``) turns a file into a :class:`Recording`:
timestamps and the position and effort of the six chosen joints, in the order ``q1..q6``. Then
:func:`cut_runs` turns a recording and its label spans into :class:`ImportedRun` objects: each
span resampled onto a uniform grid at the format's rate (linear interpolation), the efforts
turned into N·m, every value checked. A stream of ``sensor_msgs/JointState``-like samples (a
bag, a simulator, a live topic) goes through :func:`recording_from_samples`, which matches the
joints by name in every message, since a message's ``name`` field, not its position, says
which joint a value belongs to.

Every problem raises :class:`~kcfed.errors.DataError` with one line naming the file, the row,
message or time, and the problem. numpy only.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kcfed.data.format import CHANNELS, MIN_SAMPLES, STATES
from kcfed.errors import DataError

__all__ = [
    "DEFAULT_MAX_GAP_S",
    "EFFORT_UNITS",
    "FORMAT_RATE_HZ",
    "MIN_SOURCE_RATE_HZ",
    "NUM_JOINTS",
    "UR_JOINTS",
    "ImportedRun",
    "JointSample",
    "Recording",
    "Span",
    "cut_runs",
    "is_ur_layout",
    "recording_from_samples",
    "resample",
    "runs_from_joint_states",
    "select_joints",
    "to_torque",
    "uniform_grid",
]

FORMAT_RATE_HZ = 120.0
"""The rate runs are written at (the format's ``sample_rate_hz``)."""
MIN_SOURCE_RATE_HZ = 60.0
"""A recording sampled slower than this is refused: resampling it to 120 Hz would invent more
than every other sample the pipeline draws from a run."""
DEFAULT_MAX_GAP_S = 0.1
"""The longest gap between two samples allowed inside a labelled span (``--max-gap``)."""
NUM_JOINTS = len(CHANNELS) // 2
"""The format's six joints: ``q1..q6`` and ``tau1..tau6``."""
UR_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")
"""Universal Robots' joints in their documented order (base to tool)."""
EFFORT_UNITS = ("N·m", "A")
"""Units of an effort: joint torque, or motor current (needs a torque constant per joint)."""

JointSample = tuple[float, Sequence[str], Sequence[float], Sequence[float]]
"""One ``JointState``-like sample: ``(time in s, names, positions in rad, efforts)``."""

_UNIT_ALIASES = {"n·m": "N·m", "nm": "N·m", "n.m": "N·m", "n*m": "N·m", "a": "A", "amp": "A",
                 "amps": "A", "ampere": "A", "amperes": "A"}


def effort_unit(text: str, where: str) -> str:
    """``"Nm"``/``"N·m"`` → ``"N·m"``, ``"A"``/``"amperes"`` → ``"A"``; else a DataError."""
    unit = _UNIT_ALIASES.get(text.strip().lower())
    if unit is None:
        raise DataError(f"{where}: unknown effort unit {text!r}; use N·m (or Nm) or A")
    return unit


# ----------------------------------------------------------------------------------- joints


def _numbered(name: str) -> tuple[str, int] | None:
    """``"joint3"`` → ``("joint", 3)``, ``"a_1"`` → ``("a_", 1)``, ``"base"`` → None."""
    m = re.fullmatch(r"(.*?)(\d+)", name)
    return (m.group(1), int(m.group(2))) if m else None


def _ur_key(name: str) -> str | None:
    """The UR joint a name stands for (``ur5e_shoulder_pan_joint`` → ``shoulder_pan``), or None."""
    base = name.lower()
    base = base.removesuffix("_joint")
    for key in UR_JOINTS:
        if base == key or re.search(rf"[_/.:\-]{re.escape(key)}$", base):
            return key
    return None


def is_ur_layout(joints: Sequence[str]) -> bool:
    """True when the joints are a Universal Robots arm's six, by name."""
    return {_ur_key(j) for j in joints} == set(UR_JOINTS)


def check_unique(names: Sequence[str], where: str) -> None:
    """Refuse duplicated joint names (a value could not be told from another)."""
    seen: set[str] = set()
    for n in names:
        if n in seen:
            raise DataError(f"{where}: joint name {n!r} appears twice ({', '.join(names)})")
        seen.add(n)


def select_joints(
    found: Sequence[str], joints: Sequence[str] | None, where: str
) -> tuple[tuple[str, ...], str]:
    """The six joints for ``q1..q6``, in order, and the rule that chose them.

    ``joints`` (``--joints``) wins; else the names of a Universal Robots arm (``shoulder_pan``,
    ``shoulder_lift``, ``elbow``, ``wrist_1``, ``wrist_2``, ``wrist_3``, with or without a
    ``_joint`` suffix or a prefix); else six names that end in consecutive numbers, in the
    order of their numbers (``joint1``..``joint6``). Anything else is an error listing the
    names found.
    """
    names = list(dict.fromkeys(found))
    listed = ", ".join(names) if names else "none"
    if joints is not None:
        chosen = [j.strip() for j in joints]
        if len(chosen) != NUM_JOINTS or any(not j for j in chosen):
            raise DataError(
                f"--joints names {len(chosen)} joint(s); the format takes exactly {NUM_JOINTS} "
                f"(q1..q6), joints found in {where}: {listed}"
            )
        check_unique(chosen, "--joints")
        missing = [j for j in chosen if j not in names]
        if missing:
            raise DataError(
                f"{where}: joint(s) {', '.join(missing)} of --joints not found; "
                f"joints found: {listed}"
            )
        return tuple(chosen), "--joints"
    ur: dict[str, list[str]] = {}
    for n in names:
        key = _ur_key(n)
        if key is not None:
            ur.setdefault(key, []).append(n)
    if len(ur) == NUM_JOINTS:
        if any(len(v) > 1 for v in ur.values()):
            raise DataError(
                f"{where}: the Universal Robots joints appear more than once (two arms?); "
                f"choose six with --joints NAME,...; joints found: {listed}"
            )
        return tuple(ur[k][0] for k in UR_JOINTS), "ur"
    groups: dict[str, list[tuple[int, str]]] = {}
    for n in names:
        if (p := _numbered(n)) is not None:
            groups.setdefault(p[0], []).append((p[1], n))
    runs_of_six = []
    for members in groups.values():
        nums = sorted(k for k, _ in members)
        if len(members) == NUM_JOINTS and nums == list(range(nums[0], nums[0] + NUM_JOINTS)):
            runs_of_six.append(tuple(n for _, n in sorted(members)))
    if len(runs_of_six) == 1:
        return runs_of_six[0], "numbered"
    big = max(groups.values(), key=len, default=[])
    if len(big) > NUM_JOINTS:
        raise DataError(
            f"{where}: {len(big)} numbered joints, the format takes {NUM_JOINTS} "
            f"(q1..q6 of a 6-axis arm): choose them with --joints NAME,...; joints found: {listed}"
        )
    raise DataError(
        f"{where}: cannot tell which joints are q1..q6 (neither Universal Robots names nor six "
        f"numbered names); give them with --joints NAME,...; joints found: {listed}"
    )


# ----------------------------------------------------------------------------------- recording


@dataclass(frozen=True, eq=False)
class Recording:
    """One source's samples of the six chosen joints, in time order.

    ``t`` is ``(N,)`` seconds (any origin: spans count from ``t[0]``); ``position`` ``(N, 6)``
    rad and ``effort`` ``(N, 6)`` in ``effort_unit``, columns in the order of ``joints``
    (``q1..q6``). ``row(i)`` names sample ``i`` in the source (``row 12``, ``message 12``).
    ``info`` is what the manifest keeps of how it was read (importer, topic, joint rule).
    """

    source: Path
    t: np.ndarray
    joints: tuple[str, ...]
    position: np.ndarray
    effort: np.ndarray
    effort_unit: str = "N·m"
    row_word: str = "sample"
    first_row: int = 0
    info: dict[str, Any] = field(default_factory=dict)
    row_numbers: np.ndarray | None = None
    """The source's index of each sample when some source rows were skipped."""

    def row(self, i: int) -> str:
        k = int(i) if self.row_numbers is None else int(self.row_numbers[i])
        return f"{self.row_word} {self.first_row + k}"

    def at(self, i: int) -> str:
        """``"row 12 (t=0.092 s)"``: a sample, with its time from the first sample."""
        return f"{self.row(i)} (t={float(self.t[i] - self.t[0]):.3f} s)"

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0]) if len(self.t) else 0.0

    def check(self) -> None:
        """Refuse what no span could be cut from: too few samples, unordered timestamps, a
        rate too low for the pipeline."""
        where = str(self.source)
        n = len(self.t)
        if n < 2:
            raise DataError(f"{where}: {n} sample(s) of the joints; nothing to import")
        if not np.isfinite(self.t).all():
            i = int(np.flatnonzero(~np.isfinite(self.t))[0])
            raise DataError(f"{where}: {self.row(i)}: timestamp is not a number")
        dt = np.diff(self.t)
        bad = np.flatnonzero(dt <= 0)
        if bad.size:
            i = int(bad[0]) + 1
            what = "repeats" if dt[i - 1] == 0 else "goes back from"
            raise DataError(
                f"{where}: {self.at(i)}: timestamp {what} the one before "
                f"({self.row(i - 1)}); timestamps must increase"
            )
        rate = 1.0 / float(np.median(dt))
        if rate < MIN_SOURCE_RATE_HZ:
            raise DataError(
                f"{where}: sampled at {rate:.1f} Hz (median interval {1e3 / rate:.1f} ms); "
                f"kcfed needs at least {MIN_SOURCE_RATE_HZ:g} Hz to resample to "
                f"{FORMAT_RATE_HZ:g} Hz"
            )

    @property
    def rate_hz(self) -> float:
        return 1.0 / float(np.median(np.diff(self.t)))


def recording_from_samples(
    samples: Iterable[JointSample],
    *,
    source: str | Path,
    joints: Sequence[str] | None = None,
    effort_unit: str = "N·m",
    row_word: str = "message",
    first_row: int = 1,
    info: Mapping[str, Any] | None = None,
) -> Recording:
    """A :class:`Recording` from ``JointState``-like samples, the joints matched by name.

    Every sample may order its names differently; the six joints (:func:`select_joints` over
    all names seen) are looked up by name in each. A sample that holds none of them (another
    publisher on the topic, a gripper) is skipped; one that holds some but not all, or lacks
    positions or efforts for them, is an error naming it. Timestamps are checked by
    :meth:`Recording.check`.
    """
    where = str(source)
    rows: list[tuple[int, float, tuple[str, ...], np.ndarray, np.ndarray]] = []
    seen: dict[str, None] = {}
    checked: set[tuple[str, ...]] = set()
    for k, (t_in, names, pos_in, eff_in) in enumerate(samples):
        key = tuple(str(n) for n in names)
        if key not in checked:
            check_unique(key, f"{where}: {row_word} {first_row + k}")
            checked.add(key)
            seen.update(dict.fromkeys(key))
        rows.append((k, float(t_in), key, np.asarray(pos_in, np.float64),
                     np.asarray(eff_in, np.float64)))
    chosen, rule = select_joints(list(seen), joints, where)
    wanted = set(chosen)
    index: dict[tuple[str, ...], list[int] | None] = {}
    ts: list[float] = []
    q: list[np.ndarray] = []
    e: list[np.ndarray] = []
    kept_rows: list[int] = []
    for k, t, key, pos, eff in rows:
        if key not in index:
            have = wanted & set(key)
            if not have:
                index[key] = None
            elif have != wanted:
                lacking = [j for j in chosen if j not in have]
                raise DataError(
                    f"{where}: {row_word} {first_row + k}: lacks joint(s) {', '.join(lacking)} "
                    f"(it has {', '.join(key)})"
                )
            else:
                index[key] = [key.index(j) for j in chosen]
        cols = index[key]
        if cols is None:
            continue
        for arr, what in ((pos, "positions"), (eff, "efforts")):
            if arr.shape != (len(key),):
                raise DataError(
                    f"{where}: {row_word} {first_row + k}: {arr.size} {what} for {len(key)} "
                    f"joint names{'; kcfed needs joint torques' if what == 'efforts' else ''}"
                )
        ts.append(t)
        q.append(pos[cols])
        e.append(eff[cols])
        kept_rows.append(k)
    if not ts:
        raise DataError(f"{where}: no sample holds the joints {', '.join(chosen)}")
    rec_info = {**dict(info or {}), "joints": list(chosen), "joint_rule": rule}
    if len(kept_rows) != len(rows):
        rec_info["skipped_samples"] = len(rows) - len(kept_rows)
    rec = Recording(
        source=Path(source), t=np.asarray(ts, np.float64), joints=chosen,
        position=np.vstack(q), effort=np.vstack(e), effort_unit=effort_unit,
        row_word=row_word, first_row=first_row, info=rec_info,
        row_numbers=None if len(kept_rows) == len(rows) else np.asarray(kept_rows),
    )
    rec.check()
    return rec


# ----------------------------------------------------------------------------------- units


def to_torque(
    effort: np.ndarray, unit: str, torque_constant: Sequence[float] | None, where: str,
    note: str = "",
) -> np.ndarray:
    """Efforts in N·m: as they are, or motor currents (A) times each joint's torque constant.

    Amperes without ``torque_constant`` are refused (one line naming ``--torque-constant``), and
    a torque constant for efforts that are already N·m too.
    """
    if unit == "N·m":
        if torque_constant is not None:
            raise DataError(
                f"{where}: the efforts are joint torques (N·m) already; --torque-constant is "
                "only for efforts in amperes"
            )
        return effort
    if unit != "A":
        raise DataError(f"{where}: unknown effort unit {unit!r}; use N·m or A")
    if torque_constant is None:
        raise DataError(
            f"{where}: the efforts are motor currents (A), not joint torques (N·m); give each "
            f"joint's torque constant in N·m/A with --torque-constant K1,...,K{NUM_JOINTS}{note}"
        )
    k = np.asarray(torque_constant, np.float64)
    if k.shape == (1,):
        k = np.repeat(k, NUM_JOINTS)
    if k.shape != (NUM_JOINTS,) or not (np.isfinite(k).all() and (k > 0).all()):
        raise DataError(
            f"--torque-constant needs {NUM_JOINTS} positive numbers (N·m/A, one per joint q1..q6)"
            f" or one for all, got {list(torque_constant)}"
        )
    return effort * k


# ----------------------------------------------------------------------------------- resampling


def uniform_grid(start: float, end: float, rate: float = FORMAT_RATE_HZ) -> np.ndarray:
    """``start, start + 1/rate, ...`` up to ``end`` (inclusive within 1e-9 s)."""
    n = math.floor((end - start) * rate + 1e-9) + 1
    return start + np.arange(max(n, 0), dtype=np.float64) / rate


def resample(t: np.ndarray, values: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """``values`` (``(N, C)`` at times ``t``, increasing) linearly interpolated at ``grid``.

    ``grid`` must lie within ``[t[0], t[-1]]``; returns ``(len(grid), C)`` float64.
    """
    vals = np.asarray(values, np.float64)
    out = np.empty((len(grid), vals.shape[1]), np.float64)
    for c in range(vals.shape[1]):
        out[:, c] = np.interp(grid, t, vals[:, c])
    return out


# ----------------------------------------------------------------------------------- runs


@dataclass(frozen=True)
class Span:
    """One labelled stretch of a recording: seconds from its first sample, and the state."""

    start: float
    end: float
    label: str
    where: str = ""
    """Where the span was given, for errors (``labels.csv row 4``)."""

    def __post_init__(self) -> None:
        if self.label not in STATES:
            raise DataError(
                f"{self.where or 'span'}: unknown label {self.label!r}; use one of "
                f"{', '.join(STATES)}"
            )


@dataclass(frozen=True, eq=False)
class ImportedRun:
    """A run cut from a recording: ``data`` ``(T, 12)`` float32 at :data:`FORMAT_RATE_HZ`,
    ``t`` seconds from the recording's first sample, and its provenance."""

    data: np.ndarray
    t: np.ndarray
    state: str
    source: Path
    source_hash: str
    start: float
    end: float
    info: dict[str, Any] = field(default_factory=dict)


def cut_runs(
    rec: Recording,
    spans: Sequence[Span],
    *,
    source_hash: str,
    torque_constant: Sequence[float] | None = None,
    max_gap: float = DEFAULT_MAX_GAP_S,
    rate: float = FORMAT_RATE_HZ,
) -> list[ImportedRun]:
    """One :class:`ImportedRun` per span: resampled, in N·m, every value checked.

    A span outside the recording, shorter than a run (:data:`MIN_SAMPLES` at ``rate``), with
    a gap between two samples longer than ``max_gap``, or a NaN/Inf value, is an error naming
    the span and the sample.
    """
    where = str(rec.source)
    rec.check()
    tau = to_torque(rec.effort, rec.effort_unit, torque_constant, where,
                    str(rec.info.get("effort_note", "")))
    values = np.hstack([rec.position, tau])
    rel = rec.t - rec.t[0]
    duration = float(rel[-1])
    runs = []
    for span in spans:
        label = span.where or "span"
        if not (0.0 <= span.start < span.end <= duration + 1e-9):
            raise DataError(
                f"{label}: span {span.start:g}–{span.end:g} s is outside the recording {where} "
                f"(0–{duration:.3f} s from its first sample)"
            )
        grid = uniform_grid(span.start, min(span.end, duration), rate)
        if len(grid) < MIN_SAMPLES:
            raise DataError(
                f"{label}: span {span.start:g}–{span.end:g} s gives {len(grid)} samples at "
                f"{rate:g} Hz; a run needs at least {MIN_SAMPLES} ({MIN_SAMPLES / rate:g} s)"
            )
        lo = max(int(np.searchsorted(rel, grid[0], side="right")) - 1, 0)
        hi = min(int(np.searchsorted(rel, grid[-1], side="left")) + 1, len(rel))
        seg = values[lo:hi]
        bad = ~np.isfinite(seg)
        if bad.any():
            i, c = (int(v) for v in np.argwhere(bad)[0])
            raise DataError(
                f"{where}: {rec.at(lo + i)}: {CHANNELS[c]} ({rec.joints[c % NUM_JOINTS]}) is "
                f"{seg[i, c]} (inside the span of {label})"
            )
        gaps = np.diff(rel[lo:hi])
        if gaps.size and float(gaps.max()) > max_gap:
            i = lo + int(np.argmax(gaps))
            raise DataError(
                f"{where}: gap of {float(gaps.max()):.3f} s after {rec.at(i)}, inside the span "
                f"of {label}; longer than --max-gap {max_gap:g} s"
            )
        data = resample(rel[lo:hi], seg, grid).astype(np.float32)
        runs.append(ImportedRun(
            data=data, t=grid, state=span.label, source=rec.source, source_hash=source_hash,
            start=float(span.start), end=float(span.end),
            info={**{k: v for k, v in rec.info.items() if k != "effort_note"},
                  "source_rate_hz": round(rec.rate_hz, 3),
                  "first_sample_time": float(rec.t[0]),
                  "effort_unit": rec.effort_unit,
                  **({"torque_constant": [float(k) for k in torque_constant]}
                     if torque_constant is not None else {})},
        ))
    return runs


def runs_from_joint_states(
    samples: Iterable[JointSample],
    spans: Sequence[Span],
    *,
    source: str | Path,
    source_hash: str,
    joints: Sequence[str] | None = None,
    effort_unit: str = "N·m",
    torque_constant: Sequence[float] | None = None,
    max_gap: float = DEFAULT_MAX_GAP_S,
    info: Mapping[str, Any] | None = None,
) -> list[ImportedRun]:
    """Runs from a stream of ``JointState``-like samples and their label spans (a bag, a
    simulator writing one, a live topic): :func:`recording_from_samples` then :func:`cut_runs`.
    """
    rec = recording_from_samples(samples, source=source, joints=joints,
                                 effort_unit=effort_unit, info=info)
    return cut_runs(rec, spans, source_hash=source_hash, torque_constant=torque_constant,
                    max_gap=max_gap)
