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


def test_atomic_writes_honour_the_umask(tmp_path) -> None:
    import os
    import stat

    from cvrepair_rs.io import atomic_path, write_json

    old = os.umask(0o022)
    try:
        write_json(tmp_path / "a.json", {"x": 1.0})
        with atomic_path(tmp_path / "b.bin") as tmp:
            tmp.write_bytes(b"\0")
    finally:
        os.umask(old)
    for name in ("a.json", "b.bin"):
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o644, name
