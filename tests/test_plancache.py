"""The disk cache of the kinematic limit: a second start restores what the first computed, a bad file is ignored."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from conftest import MISSIONS

from companion.flight import plancache
from companion.model.mission import Mission
from companion.planning import kinematic
from companion.planning.scene import PlanRequest


@pytest.fixture
def request_without_obstacles(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> PlanRequest:
    monkeypatch.setenv(plancache.CACHE_ENV, str(tmp_path))
    mission = dataclasses.replace(Mission.from_file(MISSIONS / "reference.toml"), obstacles=())
    return PlanRequest.initial(mission, oracle=True)


def _forget(req: PlanRequest) -> str:
    key = kinematic.cache_key(req.mission, req.start.position_m)
    kinematic._LIMITS.pop(key, None)
    return key


def test_a_second_start_restores_the_limit_the_first_computed(request_without_obstacles: PlanRequest) -> None:
    req = request_without_obstacles
    key = _forget(req)
    assert not plancache.restore_kinematic(req)  # nothing on disk yet
    computed = kinematic.kinematic_limit(req.mission, req.start.position_m)
    plancache.keep_kinematic(req)
    assert list(plancache.cache_dir().glob("kinematic-*.json"))
    _forget(req)
    assert plancache.restore_kinematic(req)
    restored = kinematic.known(key)
    assert restored is not None and restored.time_s == computed.time_s
    assert np.array_equal(restored.path_m, computed.path_m)


def test_the_key_follows_what_the_limit_depends_on(request_without_obstacles: PlanRequest) -> None:
    m = request_without_obstacles.mission
    assert kinematic.cache_key(m) == kinematic.cache_key(dataclasses.replace(m, name="renamed"))
    slower = dataclasses.replace(m, uav=dataclasses.replace(m.uav, max_speed_m_s=m.uav.max_speed_m_s - 1.0))
    assert kinematic.cache_key(slower) != kinematic.cache_key(m)
    assert kinematic.cache_key(m, np.add(m.uav.start_m, 1.0)) != kinematic.cache_key(m)


def test_a_corrupt_cache_file_is_ignored_and_recomputed(
    request_without_obstacles: PlanRequest, caplog: pytest.LogCaptureFixture
) -> None:
    req = request_without_obstacles
    key = _forget(req)
    path = plancache.cache_dir() / f"kinematic-{key}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text('{"time_s": "NaN", "path_m": []}')
    assert not plancache.restore_kinematic(req)
    assert "ignoring" in caplog.text
    assert kinematic.known(key) is None
    assert kinematic.kinematic_limit(req.mission, req.start.position_m).time_s > 0


def test_the_cache_can_be_switched_off(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(plancache.CACHE_ENV, "off")
    assert plancache.cache_dir() is None


def test_scoring_reads_the_limit_the_companion_kept(
    request_without_obstacles: PlanRequest, monkeypatch: pytest.MonkeyPatch
) -> None:
    """summary.json's kinematic_limit_s comes through the disk cache: a scoring process (``corridor sitl``, an
    evaluator worker) does not re-solve what the companion kept."""
    from companion.flight.metrics import summarize

    req = request_without_obstacles
    _forget(req)
    computed = kinematic.kinematic_limit(req.mission, req.start.position_m)
    plancache.keep_kinematic(req)
    _forget(req)  # as in a fresh process

    def no_solve(*_args, **_kwargs):
        raise AssertionError("solved again")

    monkeypatch.setattr(kinematic, "_compute", no_solve)
    summary = summarize(req.mission, [], {"exit": "completed"})
    assert summary["kinematic_limit_s"] == computed.time_s
