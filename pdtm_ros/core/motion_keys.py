"""The ground-motion keys of a test and their defaults, in one table: what
:func:`pdtm_ros.core.ground_motion.load_from_config` takes, and the params file's ``pdtc.motion.*`` (the schema of
:mod:`pdtm_ros.params.config` is built from :data:`MOTION_KEYS`, and :mod:`pdtm_ros.params.assembly` passes each
key to the sources it names).  Plain data, no imports: the params schema loads it without numpy.
"""
from __future__ import annotations

from typing import Any, NamedTuple


class MotionKey(NamedTuple):
    kind: str  # 'str', 'float' or 'int' (the params schema's kinds)
    rule: Any  # 'pos', 'nonneg', 'any' or the allowed values (of the params file)
    default: Any  # the params file's default (0: not set, the source's own)
    unit: str
    sources: tuple  # the sources a test's params file passes it to ('el_centro', 'kanai_tajimi', 'file')
    doc: str


SOURCES = _ALL = ("el_centro", "kanai_tajimi", "file")
MOTION_KEYS: dict[str, MotionKey] = {
    "source": MotionKey("str", "any", "el_centro", "–", _ALL,
                        "el_centro, kanai_tajimi, or a .AT2 / CSV / text ground-motion file"),
    "component": MotionKey("str", ("180", "270"), "180", "–", ("el_centro",), "El Centro 1940 component (PEER RSN6)"),
    "units": MotionKey("str", ("g", "m/s2"), "g", "–", ("file",), "units of a ground-motion file's accelerations"),
    "dt": MotionKey("float", "nonneg", 0.0, "s", ("file",),
                    "sample interval of a file that does not state one (0: from the file)"),
    "scale": MotionKey("float", "pos", 1.0, "–", _ALL, "scale factor on the record's accelerations"),
    "duration": MotionKey("float", "nonneg", 0.0, "s", _ALL, "length of the record tested (0: all of it)"),
    "seed": MotionKey("int", "nonneg", 0, "–", ("kanai_tajimi",), "seed of the Kanai-Tajimi synthetic record"),
    "pga": MotionKey("float", "pos", 3.0, "m/s²", ("kanai_tajimi",),
                     "peak ground acceleration of the Kanai-Tajimi record"),
}
KT_DURATION = 20.0  # s: a Kanai-Tajimi record's length when no duration is given
