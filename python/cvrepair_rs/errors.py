"""The exception hierarchy, rooted at :class:`CvRepairError`.

The classes are defined once, in the native module, so an error raised in Rust and one raised in
Python are the same class. Catch :class:`CvRepairError` for anything cvrepair reports.
"""

from cvrepair_rs._native import (
    ArchiveError,
    CalibrationError,
    ConfigError,
    CvRepairError,
    GeometryError,
    InputError,
    PlanningError,
    RegistrationError,
    SimulationError,
)

__all__ = [
    "CvRepairError",
    "InputError",
    "ArchiveError",
    "CalibrationError",
    "RegistrationError",
    "PlanningError",
    "GeometryError",
    "ConfigError",
    "SimulationError",
]
