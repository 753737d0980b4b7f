"""The quadrotor really flies: tracking, hover, crashes, and what a flight records."""

import numpy as np
import pytest
from shapely.geometry import box

from uram_sim.city import Building, City
from uram_sim.sim.controller import GeometricController
from uram_sim.sim.flight import DroneSim, Outcome, SpeedProfile, TrackerConfig
from uram_sim.sim.quadrotor import QuadrotorParams
from uram_sim.sim.scene import compile_scene


@pytest.fixture(scope="module")
def open_scene():
    return compile_scene(City("open", (0, 0, 400, 400), ()))


def test_tracks_20_random_segments_at_10_mps_and_hovers_still():
    from uram_sim.bench.flight_checks import tracking

    figures = tracking(seed=7, segments=20)
    assert figures["rms_max_m"] <= 0.5
    assert figures["arrival_max_m"] <= 0.5
    assert 9.5 < figures["peak_speed_mps"] < 10.5  # it really flew at 10 m/s
    assert figures["hover_drift_10s_m"] < 0.1


def test_hover_lasts_its_duration(open_scene):
    sim = DroneSim(open_scene, camera=False)
    sim.reset((100, 100, 30))
    assert sim.fly_to((160, 140, 45)).outcome is Outcome.ARRIVED
    r = sim.hover(10.0)
    assert r.sim_time_s == pytest.approx(10.0, abs=0.02)


def test_flying_through_a_building_is_a_crash_not_an_exception():
    city = City("wall", (0, 0, 100, 100), (Building("tower", box(45, 20, 55, 80), height_m=60),))
    sim = DroneSim(compile_scene(city), camera=False)
    sim.reset((20, 50, 20))
    r = sim.fly_to((80, 50, 20))
    assert r.outcome is Outcome.CRASHED and r.crash_with == "tower"
    assert r.trajectory.pos_m[-1, 0] == pytest.approx(45, abs=1.0)  # stopped at the wall
    sim.reset((20, 50, 5))
    assert sim.fly_to((20, 50, -5)).crash_with == "ground"


def test_trajectory_is_recorded_at_a_fixed_rate_and_written_as_csv(open_scene, tmp_path):
    sim = DroneSim(open_scene, TrackerConfig(record_hz=50), camera=False)
    sim.reset((50, 50, 20))
    r = sim.fly_waypoints([(80, 50, 20), (80, 90, 30)])
    assert r.outcome is Outcome.ARRIVED
    dt = np.diff(r.trajectory.t_s)
    assert np.median(dt) == pytest.approx(0.02) and dt.min() > 0
    assert r.distance_m == pytest.approx(30 + np.hypot(40, 10), rel=0.02)
    path = tmp_path / "traj.csv"
    r.trajectory.to_csv(path)
    rows = path.read_text().splitlines()
    assert rows[0] == "t,x,y,z,vx,vy,vz,qw,qx,qy,qz" and len(rows) == len(r.trajectory) + 1
    assert np.allclose(np.linalg.norm(r.trajectory.quat_wxyz, axis=1), 1)


def test_timeout_when_the_target_cannot_be_reached(open_scene):
    sim = DroneSim(open_scene, TrackerConfig(timeout_margin_s=1.0, max_accel_mps2=50.0), camera=False)
    sim.reset((50, 50, 20))
    assert sim.fly_to((250, 50, 20)).outcome is Outcome.TIMED_OUT


def test_speed_profile_is_trapezoidal_and_triangular():
    p = SpeedProfile.between(np.zeros(3), np.array([100.0, 0, 0]), v_max=10, a_max=4)
    assert p.duration_s == pytest.approx(2 * 2.5 + (100 - 25) / 10)
    assert p.at(p.duration_s / 2)[1] == pytest.approx(10)
    assert p.at(p.duration_s)[0] == pytest.approx(100)
    short = SpeedProfile.between(np.zeros(3), np.array([0, 4.0, 0]), v_max=10, a_max=4)
    assert short.v_peak_mps == pytest.approx(4) and short.t_cruise_s == 0


def test_mixer_keeps_thrust_and_attitude_before_yaw():
    params = QuadrotorParams()
    ctrl = GeometricController(params)
    hover = 4 * params.hover_thrust_n
    # a huge yaw demand alone is cut so that no rotor saturates and thrust is kept
    t = ctrl.mix(hover, 0.0, 0.0, 50.0)
    assert sum(t) == pytest.approx(hover, rel=1e-6)
    assert max(t) <= params.max_rotor_thrust_n + 1e-9 and min(t) >= 0
    # a roll demand together with the yaw demand: roll is served, yaw is what gives way
    t_roll = ctrl.mix(hover, 1.0, 0.0, 50.0)
    alloc = params.allocation_matrix()
    f, mx, _, _ = alloc @ np.array(t_roll)
    assert f == pytest.approx(hover, rel=1e-6) and mx == pytest.approx(1.0, rel=1e-6)


def test_parameters_reach_the_model(open_scene):
    params = QuadrotorParams(mass_kg=2.0, thrust_to_weight=2.5)
    scene = compile_scene(City("open", (0, 0, 50, 50), ()), params)
    body = scene.drone_body_id
    assert scene.model.body_mass[body] == pytest.approx(2.0)
    assert scene.model.actuator_ctrlrange[0, 1] == pytest.approx(params.max_rotor_thrust_n)
    assert scene.model.actuator_dynprm[0, 0] == pytest.approx(params.motor_time_constant_s)
    with pytest.raises(ValueError, match="thrust_to_weight"):
        QuadrotorParams(thrust_to_weight=1.0)


def test_depth_frames_wait_for_the_view_to_change():
    from uram_sim.sim.scene import DepthCameraConfig, SceneConfig

    scene = compile_scene(
        City("open", (0, 0, 200, 200), ()), config=SceneConfig(camera=DepthCameraConfig(rate_hz=10.0, min_move_m=10.0))
    )
    sim = DroneSim(scene)
    sim.reset((50, 50, 20))
    r = sim.fly_to((110, 50, 20))  # 60 m
    assert 6 <= len(r.frames) <= 8
    gaps = np.linalg.norm(np.diff([f.position_m for f in r.frames], axis=0), axis=1)
    assert (gaps >= 10 - 1e-6).all()
    assert len(sim.hover(5.0).frames) == 0  # hovering: the view does not change
    sim.close()
