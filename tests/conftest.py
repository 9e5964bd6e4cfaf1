"""Shared fixtures: an isolated data/artifact root per test and a clean Luigi instance cache."""

from __future__ import annotations

from pathlib import Path

import luigi
import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture
def roots(tmp_path, monkeypatch):
    data, art = tmp_path / "data", tmp_path / "artifacts"
    data.mkdir()
    monkeypatch.setenv("NACR_DATA_ROOT", str(data))
    monkeypatch.setenv("NACR_ARTIFACT_ROOT", str(art))
    monkeypatch.setenv("NACR_PRESET", "tiny")
    luigi.task_register.Register.clear_instance_cache()
    yield data, art
    luigi.task_register.Register.clear_instance_cache()


@pytest.fixture(scope="session")
def sphere_nerf():
    """A NeRF fitted (once per session) to the analytic spheres scene, with its views."""
    from spheres import fit_spheres

    return fit_spheres()


def shared_scene(name: str) -> Path:
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"{path} is absent: the real scenes live in ../shared/data beside the repo")
    return path
