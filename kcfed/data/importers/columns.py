"""Any delimited text export (KUKA, ABB, a PLC's trace) with a TOML column map.

The map names, for each of the 12 channels, the source column, its unit and a scale::

    time = "t_ms"          # the time column ...
    time_unit = "ms"       # ... in s, ms, us or ns (default s)
    # rate_hz = 500        # instead of a time column: rows evenly spaced at this rate
    delimiter = ";"        # optional: ",", ";", "tab" or "space" (else read from the header)

    [channels]
    q1 = { column = "mp1", unit = "deg" }            # positions: rad or deg
    tau1 = { column = "mt1", unit = "N·m", scale = 1 }  # torques: N·m, or A (--torque-constant)

A value is ``column × scale``, then converted from its unit. Every channel must be mapped; a
robot with more joints maps six of them.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kcfed.data.format import CHANNELS
from kcfed.data.importers.core import NUM_JOINTS, Recording, effort_unit
from kcfed.data.importers.table import read_table
from kcfed.errors import DataError

__all__ = ["ColumnMap", "read_column_map", "read_columns"]

_TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "ns": 1e-9}
_ANGLE_UNITS = {"rad": 1.0, "deg": math.pi / 180.0}
_TOP_KEYS = {"time", "time_unit", "rate_hz", "delimiter", "channels"}
_CHANNEL_KEYS = {"column", "unit", "scale"}


@dataclass(frozen=True)
class ChannelMap:
    column: str
    unit: str
    scale: float


@dataclass(frozen=True)
class ColumnMap:
    """A checked column map (see the module's docstring)."""

    path: Path
    channels: dict[str, ChannelMap]
    time: str | None
    time_scale: float
    rate_hz: float | None
    delimiter: str | None

    def to_json(self) -> dict[str, Any]:
        return {"time": self.time, "time_scale": self.time_scale, "rate_hz": self.rate_hz,
                "channels": {c: [m.column, m.unit, m.scale] for c, m in self.channels.items()}}


def _number(value: Any, what: str, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise DataError(f"{where}: {what} must be a number, got {value!r}")
    return float(value)


def read_column_map(path: str | Path) -> ColumnMap:
    """Read and check a TOML column map; errors name the file and the key."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"{p}: cannot read column map: {exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise DataError(f"{p}: not valid TOML: {exc}") from exc
    unknown = sorted(set(raw) - _TOP_KEYS)
    if unknown:
        raise DataError(f"{p}: unknown key(s) {unknown}; allowed: {sorted(_TOP_KEYS)}")
    chans = raw.get("channels")
    if not isinstance(chans, dict):
        raise DataError(f"{p}: no [channels] table mapping {', '.join(CHANNELS)}")
    extra = sorted(set(chans) - set(CHANNELS))
    if extra:
        raise DataError(f"{p}: [channels] has unknown channel(s) {extra}; the channels are "
                        f"{', '.join(CHANNELS)}")
    missing = [c for c in CHANNELS if c not in chans]
    if missing:
        raise DataError(f"{p}: [channels] lacks {', '.join(missing)}; map all 12 channels "
                        "(a robot with more joints maps six of them)")
    out: dict[str, ChannelMap] = {}
    used: dict[str, str] = {}
    for ch in CHANNELS:
        spec = chans[ch]
        where = f"{p} channels.{ch}"
        if isinstance(spec, str):
            spec = {"column": spec}
        if not isinstance(spec, dict) or not isinstance(spec.get("column"), str):
            raise DataError(f"{where}: needs column = \"NAME\" (and unit, scale)")
        bad = sorted(set(spec) - _CHANNEL_KEYS)
        if bad:
            raise DataError(f"{where}: unknown key(s) {bad}; allowed: {sorted(_CHANNEL_KEYS)}")
        column = spec["column"].strip()
        if column in used:
            raise DataError(f"{where}: column {column!r} is mapped to {used[column]} too")
        used[column] = ch
        is_q = ch.startswith("q")
        unit = str(spec.get("unit", "rad" if is_q else "N·m"))
        if is_q:
            if unit not in _ANGLE_UNITS:
                raise DataError(f"{where}: unit {unit!r}: positions are rad or deg")
        else:
            unit = effort_unit(unit, where)
        scale = _number(spec.get("scale", 1.0), "scale", where)
        if scale == 0:
            raise DataError(f"{where}: scale must not be 0")
        out[ch] = ChannelMap(column, unit, scale)
    tau_units = {out[c].unit for c in CHANNELS[NUM_JOINTS:]}
    if len(tau_units) > 1:
        raise DataError(f"{p}: the torque channels mix units {sorted(tau_units)}; use one")
    time = raw.get("time")
    rate = raw.get("rate_hz")
    if (time is None) == (rate is None):
        raise DataError(f"{p}: give either time = \"COLUMN\" or rate_hz = N (evenly spaced rows)")
    if time is not None and not isinstance(time, str):
        raise DataError(f"{p}: time must be a column name")
    time_unit = raw.get("time_unit", "s")
    if time_unit not in _TIME_UNITS:
        raise DataError(f"{p}: time_unit {time_unit!r}: use s, ms, us or ns")
    if rate is not None:
        rate = _number(rate, "rate_hz", str(p))
        if rate <= 0:
            raise DataError(f"{p}: rate_hz must be > 0")
    delimiter = raw.get("delimiter")
    if delimiter is not None and not isinstance(delimiter, str):
        raise DataError(f"{p}: delimiter must be a string")
    return ColumnMap(path=p, channels=out, time=time, time_scale=_TIME_UNITS[time_unit],
                     rate_hz=rate, delimiter=delimiter)


def read_columns(path: str | Path, column_map: ColumnMap) -> Recording:
    """Read a delimited export through ``column_map`` into a :class:`Recording`."""
    p = Path(path)
    table = read_table(p, column_map.delimiter)
    table.require([m.column for m in column_map.channels.values()], f"the map {column_map.path}")
    if column_map.time is not None:
        table.require([column_map.time], f"the time of the map {column_map.path}")
        t = table.column(column_map.time) * column_map.time_scale
    else:
        assert column_map.rate_hz is not None
        t = np.arange(len(table.values), dtype=np.float64) / column_map.rate_hz

    def channel(ch: str) -> np.ndarray:
        m = column_map.channels[ch]
        return table.column(m.column) * m.scale * _ANGLE_UNITS.get(m.unit, 1.0)

    q = np.column_stack([channel(c) for c in CHANNELS[:NUM_JOINTS]])
    tau = np.column_stack([channel(c) for c in CHANNELS[NUM_JOINTS:]])
    joints = tuple(column_map.channels[c].column for c in CHANNELS[:NUM_JOINTS])
    rec = Recording(
        source=p, t=t, joints=joints, position=q, effort=tau,
        effort_unit=column_map.channels["tau1"].unit, row_word="line", first_row=0,
        row_numbers=table.lines,
        info={"importer": "columns", "map": column_map.to_json(), "joints": list(joints),
              "joint_rule": "map"},
    )
    rec.check()
    return rec
