"""Runs from a live ``JointState`` stream: samples come in, an operator or a topic says where a
run starts and ends, and each finished run is written into the factory folder at once.

:class:`LiveRecorder` knows no network: :mod:`kcfed.data.cli`'s ``record`` command feeds it the
samples it decodes from a ROS 2 topic on zenoh, and the label events from the keyboard or a
label topic. A run's time base is the samples' own stamps (the robot driver's clock), so the
label's wall-clock moment only chooses the sample at which the run starts or ends: the first
sample after a start, the last before a stop.

Every run goes through the importer's checks and writer (:func:`runs_from_joint_states`,
:func:`write_runs`): joints by name, resampling to 120 Hz, units, gaps and NaN refused, the
provenance in the manifest. Its source is the capture (``live-<topic>-<start time>``) and its
span is seconds from the capture's first sample. A run that fails a check is not written; the
recorder says why and goes on with the next one. Only the current run's samples are held.
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from kcfed.data.format import STATES
from kcfed.data.importers.core import DEFAULT_MAX_GAP_S, JointSample, Span, runs_from_joint_states
from kcfed.data.importers.folder import write_runs
from kcfed.errors import DataError

__all__ = ["LiveRecorder", "RecordedRun", "parse_label"]

log = logging.getLogger(__name__)

STOP_WORDS = frozenset({"", "stop", "end", "idle", "done"})
"""Label messages that end the current run without starting another."""


def parse_label(text: str) -> str | None:
    """A label event's meaning: one of the four states (or its first letter) starts a run of
    that state; an empty line or one of :data:`STOP_WORDS` ends the current run (``None``).
    Anything else is :class:`ValueError`."""
    word = text.strip().lower()
    if word in STOP_WORDS:
        return None
    for state in STATES:
        if word in (state, state[0]):
            return state
    raise ValueError(f"unknown label {text.strip()!r}: use one of {', '.join(STATES)} (or its "
                     "first letter) to start a run, an empty line or 'stop' to end it")


@dataclass(frozen=True)
class RecordedRun:
    """A run the recorder wrote (``path`` under ``runs/``) or refused (``error``)."""

    label: str
    start: float
    end: float
    samples: int
    path: str = ""
    error: str = ""


class LiveRecorder:
    """Collects one run at a time from a live stream and writes it when it ends.

    Args:
        out: the factory folder (``kcfed-data import``'s rules: never one it did not write).
        topic: the topic the samples come from (for the source name and the manifest).
        joints, effort_unit, torque_constant, max_gap: as for ``kcfed-data import``.
    """

    def __init__(
        self,
        out: str | os.PathLike[str],
        *,
        topic: str,
        joints: Sequence[str] | None = None,
        effort_unit: str = "N·m",
        torque_constant: Sequence[float] | None = None,
        max_gap: float = DEFAULT_MAX_GAP_S,
        started: float | None = None,
    ) -> None:
        self.out = Path(out)
        self.topic = topic
        self.joints = None if joints is None else tuple(joints)
        self.effort_unit = effort_unit
        self.torque_constant = None if torque_constant is None else tuple(torque_constant)
        self.max_gap = float(max_gap)
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(started))
        self.source = Path(f"live-{topic.strip('/').replace('/', '_') or 'topic'}-{stamp}")
        self.first_t: float | None = None  # the capture's first sample (span origin)
        self.last_t: float | None = None
        self.label: str | None = None  # the run being recorded, if any
        self._samples: list[JointSample] = []
        self.samples_seen = 0
        self.runs: list[RecordedRun] = []

    @property
    def recording(self) -> bool:
        return self.label is not None

    def add(self, sample: JointSample) -> None:
        """One ``(t, names, positions, efforts)`` sample, in arrival order."""
        t = float(sample[0])
        if self.first_t is None:
            self.first_t = t
        self.last_t = t
        self.samples_seen += 1
        if self.label is not None:
            self._samples.append(sample)

    def start(self, label: str) -> RecordedRun | None:
        """Start a run of ``label`` at the next sample; a run in progress ends first (and is
        returned)."""
        if label not in STATES:
            raise ValueError(f"unknown label {label!r}")
        done = self.stop() if self.label is not None else None
        self.label = label
        self._samples = []
        return done

    def stop(self) -> RecordedRun | None:
        """End the current run at the last sample and write it; ``None`` if none was running."""
        if self.label is None:
            return None
        label, samples = self.label, self._samples
        self.label, self._samples = None, []
        if len(samples) < 2 or self.first_t is None:
            run = RecordedRun(label, 0.0, 0.0, len(samples),
                              error=f"{len(samples)} sample(s) between its start and end")
            self._refused(run)
            return run
        start = float(samples[0][0]) - self.first_t
        end = float(samples[-1][0]) - self.first_t
        digest = hashlib.sha256()
        for t, names, q, tau in samples:
            digest.update(np.asarray([t, *q, *tau], dtype=np.float64).tobytes())
            digest.update(",".join(names).encode())
        try:
            (imported,) = runs_from_joint_states(
                samples, [Span(0.0, float(samples[-1][0]) - float(samples[0][0]), label,
                               where=f"{label} run at {start:.3f} s")],
                source=self.source, source_hash=digest.hexdigest(), joints=self.joints,
                effort_unit=self.effort_unit, torque_constant=self.torque_constant,
                max_gap=self.max_gap, info={"importer": "live", "topic": self.topic})
            imported = replace(imported, start=round(start, 6), end=round(end, 6))
            result = write_runs(self.out, [imported])
        except DataError as exc:
            run = RecordedRun(label, start, end, len(samples), error=str(exc))
            self._refused(run)
            return run
        path = (result.written + result.replaced + result.unchanged)[0]
        run = RecordedRun(label, start, end, len(samples), path=path)
        self.runs.append(run)
        log.info("run %d: %s, %.2f s (%d samples) -> %s", len(self.runs), label, end - start,
                 len(samples), path)
        return run

    def _refused(self, run: RecordedRun) -> None:
        self.runs.append(run)
        log.warning("%s run not written: %s", run.label, run.error)

    def discard(self) -> RecordedRun | None:
        """Drop the run in progress (capture stopped before its end was marked)."""
        if self.label is None:
            return None
        run = RecordedRun(self.label, 0.0, 0.0, len(self._samples),
                          error="the capture stopped before the run's end was marked")
        self.label, self._samples = None, []
        self._refused(run)
        return run
