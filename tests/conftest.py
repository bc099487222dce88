"""Shared fixtures: the ``simulated`` factory (docs/interfaces.md, "Tests")."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest


@pytest.fixture(scope="session")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    """``simulated(scene, preset="paper", seed=0, **overrides) -> Path``: run the simulator
    once per distinct argument set into a temporary folder (cached for the session) and return
    the folder. ``overrides`` are :class:`~cvrepair_rs.sim.config.SimConfig` fields, nested
    with ``__`` (``ideal=True``, ``quick=True``, ``scanner__z_noise_mm=0.0``)."""
    from cvrepair_rs.sim import SimConfig, simulate

    cache: dict[tuple, Path] = {}

    def make(scene: str, preset: str = "paper", seed: int = 0, **overrides: Any) -> Path:
        key = (scene, preset, seed, tuple(sorted((k, repr(v)) for k, v in overrides.items())))
        if key not in cache:
            out = tmp_path_factory.mktemp(f"sim_{scene}_{preset}_{seed}")
            simulate(scene, out, seed=seed, config=SimConfig.preset_config(preset, **overrides))
            cache[key] = out
        return cache[key]

    return make
