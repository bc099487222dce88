"""The package imports, and its exception hierarchy is one tree rooted at CvRepairError."""

import cvrepair_rs
from cvrepair_rs import _native


def test_exception_hierarchy_is_rooted() -> None:
    for name in ("InputError", "ArchiveError", "CalibrationError", "RegistrationError",
                 "PlanningError", "GeometryError", "ConfigError", "SimulationError"):
        cls = getattr(cvrepair_rs, name)
        assert issubclass(cls, cvrepair_rs.CvRepairError)
        assert cls is getattr(_native, name)


def test_thread_count_rejects_zero() -> None:
    import pytest

    with pytest.raises(cvrepair_rs.InputError):
        _native.set_num_threads(0)
    assert _native.num_threads() >= 1
