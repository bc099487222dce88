"""File I/O shared by every stage: atomic writes, JSON results, transforms in text files.

Point-cloud and mesh formats (PLY, XYZ/CSV, STL/OBJ) and profile CSV import live here too.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

from cvrepair_rs.errors import ArchiveError


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike[str], mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path``; on success fsync and rename it over ``path``.

    A crash or exception leaves ``path`` untouched (old content or absent), never half written.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, mode, **({} if "b" in mode else {"encoding": "utf-8"})) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` for writers that need a file name (h5py,
    matplotlib); rename it over ``path`` when the block succeeds, delete it otherwise."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp" + target.suffix, dir=target.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot write {type(obj).__name__} to JSON")


def write_json(path: str | os.PathLike[str], data: dict[str, Any]) -> None:
    """Write a result file as UTF-8 JSON (numpy arrays become lists), atomically.

    Refuses NaN/inf values: a result file never carries a non-finite number.
    """
    text = json.dumps(data, default=_jsonable, indent=2, allow_nan=False, ensure_ascii=False)
    with atomic_write(path, "w") as fh:
        fh.write(text + "\n")


def read_json(path: str | os.PathLike[str], what: str = "result file") -> dict[str, Any]:
    """Read a JSON result file; errors name the file and what was wrong."""
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ArchiveError(f"{p}: {what} not found") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ArchiveError(f"{p}: {what} is not valid UTF-8 JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ArchiveError(f"{p}: {what} must hold a JSON object at the top level")
    return data


def read_transform(path: str | os.PathLike[str], key: str = "T_stage_part0") -> np.ndarray:
    """Read a 4x4 rigid transform from a whitespace text file or from ``key`` in a JSON file."""
    from cvrepair_rs.frames import check_transform

    p = Path(path)
    if p.suffix.lower() == ".json":
        data = read_json(p, "transform file")
        if key not in data:
            raise ArchiveError(f"{p}: JSON has no key {key!r}; expected a 4x4 matrix under it")
        value = data[key]
    else:
        try:
            value = np.loadtxt(p, dtype=np.float64)
        except (OSError, ValueError) as exc:
            raise ArchiveError(f"{p}: cannot read a 4x4 matrix of numbers ({exc})") from None
    arr = np.asarray(value, dtype=np.float64)
    return check_transform(arr, f"{p}:{key}" if p.suffix.lower() == ".json" else str(p))
