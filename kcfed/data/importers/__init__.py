"""Real robot recordings into factory folders: ROS 2 bags and MCAP, UR RTDE logs, any CSV.

One small reader per source (:mod:`~kcfed.data.importers.rosbag`,
:mod:`~kcfed.data.importers.ur_rtde`, :mod:`~kcfed.data.importers.columns`) gives a
:class:`Recording`; :func:`cut_runs` turns it and its label spans into runs at the format's
rate; :func:`write_runs` writes them with their provenance. Code that has ``JointState``
samples of its own (a simulator, a live topic) calls :func:`runs_from_joint_states` and
:func:`write_runs`. ``rosbags`` is imported only when a bag is read. See
``docs/DATA_FORMAT.md``.
"""

from kcfed.data.importers.core import (
    DEFAULT_MAX_GAP_S,
    FORMAT_RATE_HZ,
    MIN_SOURCE_RATE_HZ,
    UR_JOINTS,
    ImportedRun,
    JointSample,
    Recording,
    Span,
    cut_runs,
    recording_from_samples,
    resample,
    runs_from_joint_states,
    select_joints,
    to_torque,
    uniform_grid,
)
from kcfed.data.importers.folder import (
    CheckReport,
    ImportResult,
    check_folder,
    source_digest,
    write_runs,
)
from kcfed.data.importers.labels import read_labels
from kcfed.data.importers.sources import (
    FORMATS,
    ImportOptions,
    detect_format,
    import_recordings,
    read_source,
)

__all__ = [
    "DEFAULT_MAX_GAP_S",
    "FORMATS",
    "FORMAT_RATE_HZ",
    "MIN_SOURCE_RATE_HZ",
    "UR_JOINTS",
    "CheckReport",
    "ImportOptions",
    "ImportResult",
    "ImportedRun",
    "JointSample",
    "Recording",
    "Span",
    "check_folder",
    "cut_runs",
    "detect_format",
    "import_recordings",
    "read_labels",
    "read_source",
    "recording_from_samples",
    "resample",
    "runs_from_joint_states",
    "select_joints",
    "source_digest",
    "to_torque",
    "uniform_grid",
    "write_runs",
]
