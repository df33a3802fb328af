"""dashboards.scene and RunInfo: walls, moving obstacles and a waypoint target in the recording."""

from __future__ import annotations

import json

import pytest

from dashboards import scene
from dashboards.paths import Paths
from dashboards.runinfo import RunInfo
from formation.scenario import load


@pytest.fixture(scope="module")
def info() -> RunInfo:
    return RunInfo.from_scenario(load("crossing"))


def test_run_info_carries_walls_motions_and_the_target_path_through_json() -> None:
    sc = load("waypoints")
    info = RunInfo.from_json(RunInfo.from_scenario(sc).to_json())
    assert info.walls == [[22.0, 38.0, 10.0, 44.0, 0.3]]
    assert info.target_motion is not None
    path = info.target_path(dt=1.0)
    assert path[10] == pytest.approx(sc.agents[0].target.at(10.0)[:2])
    (x0, x1), (y0, y1) = info.bounds()
    assert y1 >= 45.0 and x0 <= -10.0  # the whole course, not start + velocity * duration


def test_moving_obstacles_tracks_follow_their_motion(info) -> None:
    assert info.moving_obstacles() == [0, 1, 2, 3]
    tracks = info.obstacle_tracks([0.0, 10.0])
    assert tracks[0][1] == pytest.approx([25.0, -9.0 + 6.0])
    assert tracks[3][1] == pytest.approx([50.0, -1.0])  # 5 m along its to-and-fro at 0.5 m/s


def test_the_scene_logs_walls_statically_and_moving_obstacles_as_a_time_series(info) -> None:
    logged, sent = {}, {}
    scene.log_world(lambda p, a: logged.__setitem__(p, a), info, "",
                    lambda p, ix, cols: sent.__setitem__(p, (ix, cols)))  # fmt: skip
    assert scene.MOVING_TRACKS in logged and scene.MOVING in logged
    assert Paths.OBSTACLES not in logged  # every obstacle of this scene moves
    ix, cols = sent[scene.MOVING]
    ticks = ix[0].as_arrow_array().to_numpy()
    assert ticks[0] == 0 and len(ticks) == round(info.duration_s / info.formation_period_s) + 1
    positions = cols[0].as_arrow_array()
    assert len(positions) == len(ticks)  # one row of points per protocol tick ...
    assert len(positions[0].values) == 4  # ... with the four moving obstacles
    walls = RunInfo.from_scenario(load("corridor"))
    logged = {}
    scene.log_world(lambda p, a: logged.__setitem__(p, a), walls)
    assert scene.WALLS in logged and scene.WALL_BANDS in logged
    assert json.loads(walls.to_json())["walls"][0][:2] == [20.0, 1.6]
