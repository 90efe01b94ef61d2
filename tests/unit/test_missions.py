"""Mission files, their validation, the built-in scenarios and the sequencer."""

import copy
import math

import numpy as np
import pytest

from companion.config import load_vehicle
from companion.errors import InputRejected, MissionError
from companion.model import ModelParams, UamModel
from companion.types import Chi
from missions import builtin_missions, load_mission
from missions.schema import parse_mission, parse_mission_text
from missions.sequencer import ACTIONS, MissionSequencer, validate_timeline
from sim.gripper import GripperModel, SceneObject, band_contact

FLOOR_Z_M = 0.25  # a plausible base height on the landing gear
RAD = math.radians

BASE = {
    "mission": {"name": "test"},
    "vehicle": {"start_position_m": [0.0, 0.0], "start_alpha_deg": [0.0, 110.0]},
    "objects": [{"kind": "lying", "position_m": [-1.1, 0.0], "stand_height_m": 0.7, "radius_m": 0.04,
                 "length_m": 0.15, "mass_kg": 0.2}],
    "steps": [
        {"kind": "takeoff", "height_m": 1.0, "duration_s": 4.0},
        {"kind": "goto", "position_m": [-0.8, 0.0, 1.0], "duration_s": 4.0},
        {"kind": "arm", "alpha1_deg": 45.0, "alpha2_deg": 35.0, "duration_s": 2.0},
        {"kind": "wait_grasp", "timeout_s": 2.0, "on_timeout": "abort"},
        {"kind": "release", "timeout_s": 5.0},
        {"kind": "land", "speed_m_s": 0.3},
    ],
}


def _mission(mutate=None, vehicle=None):
    data = copy.deepcopy(BASE)
    if mutate:
        mutate(data)
    mission = parse_mission(data, "test")
    validate_timeline(mission, vehicle=vehicle)
    return mission


def _set(path, value):
    def mutate(data):
        node = data
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
    return mutate


def test_the_base_mission_is_valid_and_degrees_become_radians():
    m = _mission()
    assert m.steps[2].alpha_rad == pytest.approx((RAD(45.0), RAD(35.0)))
    assert m.vehicle.alpha_rad == pytest.approx((0.0, RAD(110.0)))
    assert m.objects[0].centre_enu_m == pytest.approx((-1.1, 0.0, 0.74))  # stand + radius
    limited = _mission(_set(["limits"], {"max_joint_speed_deg_s": 90.0, "max_accel_m_s2": 1.5}))
    assert limited.limits.max_joint_speed_rad_s == pytest.approx(RAD(90.0))
    assert limited.limits.max_accel_m_s2 == 1.5


def test_variants_substitute_parameters_and_must_agree():
    def with_variants(variants):
        def mutate(data):
            data["variants"] = variants
            data["steps"][1]["duration_s"] = "$transit_s"
        return mutate

    data = copy.deepcopy(BASE)
    with_variants({"slow": {"transit_s": 8.0}, "fast": {"transit_s": 4.0}})(data)
    assert parse_mission(data, "t").steps[1].duration_s == 8.0  # the first variant is the default
    assert parse_mission(data, "t", variant="fast").steps[1].duration_s == 4.0
    with pytest.raises(MissionError, match=r"variants\.fast = \['dwell_s'\]: must define the same parameters as variants\.slow"):
        _mission(with_variants({"slow": {"transit_s": 8.0}, "fast": {"dwell_s": 4.0}}))
    with pytest.raises(MissionError, match=r"variants\.slow\.spare_s = 1\.0: declared but never referenced"):
        _mission(with_variants({"slow": {"transit_s": 8.0, "spare_s": 1.0}}))
    with pytest.raises(MissionError, match=r"variants\.slow\.transit_s = nan: must be finite"):
        _mission(with_variants({"slow": {"transit_s": float("nan")}}))


@pytest.mark.parametrize("mutate, expected", [
    (_set(["mission", "colour"], "red"), "mission.colour: unknown key"),
    (_set(["steps", 1, "sped_m_s"], 1.0), "steps[1].sped_m_s: unknown key"),
    (_set(["objects", 0, "stand_height_m"], float("nan")), "objects[0].stand_height_m = nan: must be finite"),
    (_set(["objects", 0, "radius_m"], float("inf")), "objects[0].radius_m = inf: must be finite"),
    (_set(["steps", 2, "alpha1_deg"], "45"), "steps[2].alpha1_deg = '45': must be a number"),
    (_set(["steps", 2, "alpha1_deg"], True), "steps[2].alpha1_deg = True: must be a number"),
    (_set(["steps", 2, "alpha2_deg"], 270.0), "steps[2].alpha2_deg = 270.0: must be within [-180, 180]"),
    (_set(["steps", 1, "position_m"], [1.0, 2.0]), "steps[1].position_m = [1.0, 2.0]: must have exactly 3 elements"),
    (_set(["steps", 1, "position_m"], [-0.8, 0.0, 0.0]), "steps[1].position_m[2] = 0.0: must be within (0, 10]"),
    (_set(["steps", 3, "on_timeout"], "retry"), "steps[3].on_timeout = 'retry': must be one of 'continue', 'abort'"),
    (_set(["limits"], {"max_speed_m_s": 50.0}), "limits.max_speed_m_s = 50.0: must be within [0.01, 5]"),
    (_set(["steps", 1, "speed_m_s"], 0.5), "steps[1]: give exactly one of duration_s or speed_m_s"),
    (lambda d: d.pop("vehicle"), "vehicle: missing table"),
    (_set(["steps", 1, "duration_s"], "$slow"), "steps[1].duration_s = '$slow': unknown parameter"),
    # impossible timing: the message names the field, the value and the limit
    (_set(["steps", 1, "duration_s"], 0.5),
     "steps[1].duration_s = 0.5: implies a peak speed of 3 m/s (limit limits.max_speed_m_s = 1)"),
    (_set(["steps", 1, "duration_s"], 1.51),
     "steps[1].duration_s = 1.51: implies a peak acceleration of 2.03 m/s² (limit limits.max_accel_m_s2 = 2)"),
    (_set(["steps", 2, "duration_s"], 0.5),  # α2 moves 75°: 1.875 · 75° / 0.5 s
     "steps[2].duration_s = 0.5: implies a peak joint speed of 281 deg/s (limit limits.max_joint_speed_deg_s = 120)"),
    (_set(["steps", 1], {"kind": "goto", "position_m": [-0.8, 0.0, 1.0], "speed_m_s": 1.5}),
     "steps[1].speed_m_s = 1.5: must not exceed the limit limits.max_speed_m_s = 1"),
    # steps out of order
    (lambda d: d["steps"].pop(3), "steps[3].kind = 'release': a release without a grasp"),
    (lambda d: d["steps"].insert(3, {"kind": "wait_grasp", "timeout_s": 1.0, "on_timeout": "continue"}),
     "steps[4].kind = 'wait_grasp': a grasp is already expected"),
    (lambda d: d["steps"].reverse(), "steps[0].kind = 'land': the first step must be 'takeoff'"),
    (lambda d: d["steps"].append({"kind": "hold", "duration_s": 1.0}), "steps[6].kind = 'hold': the last step must be 'land'"),
    (lambda d: d.update(objects=[]), "steps[3].kind = 'wait_grasp': nothing to grasp"),
    (lambda d: d["steps"][1].update(through=True), "steps[1].through = True: a go-to flown through needs speed_m_s"),
])
def test_bad_missions_are_refused_naming_field_value_and_limit(mutate, expected):
    with pytest.raises(MissionError) as err:
        _mission(mutate)
    assert expected in str(err.value)


def test_a_huge_label_is_refused_in_one_short_line():
    with pytest.raises(MissionError) as err:
        _mission(_set(["steps", 1, "label"], "x" * 200_000))
    message = str(err.value)
    assert "steps[1].label" in message and "at most 200 characters (it has 200000)" in message
    assert len(message) < 300 and "(200002 characters)" in message  # the value is echoed, shortened


def test_nan_literal_in_a_toml_file_is_refused():
    text = """
[mission]
name = "nan"
[vehicle]
start_position_m = [0.0, nan]
start_alpha_deg = [0.0, 110.0]
[[steps]]
kind = "takeoff"
height_m = 1.0
duration_s = 4.0
[[steps]]
kind = "land"
speed_m_s = 0.3
"""
    with pytest.raises(MissionError, match=r"vehicle\.start_position_m\[1\] = nan: must be finite"):
        parse_mission_text(text, "nan.toml")


def test_a_through_goto_must_lead_into_a_constant_speed_goto():
    def mutate(data):
        data["steps"][1] = {"kind": "goto", "position_m": [-0.8, 0.0, 1.0], "speed_m_s": 0.4, "through": True}
    with pytest.raises(MissionError, match=r"steps\[1\]\.through = True: must be followed by a go-to with speed_m_s \(steps\[2\] is 'arm'\)"):
        _mission(mutate)


def test_a_constant_speed_leg_too_short_for_its_blends_names_speed_and_acceleration_limit():
    def mutate(data):
        data["steps"][1] = {"kind": "goto", "position_m": [-0.3, 0.0, 1.0], "speed_m_s": 0.9}
    with pytest.raises(MissionError) as err:
        _mission(mutate)
    message = str(err.value)
    assert "steps[1].speed_m_s = 0.9" in message and "too short" in message and "limits.max_accel_m_s2 = 2" in message


def test_vehicle_geofence_and_joint_limits_are_checked_when_a_vehicle_is_given():
    cfg = load_vehicle()
    with pytest.raises(MissionError, match=r"steps\[1\]: reaches x = -3\.500 m \(limit safety\.geofence_min_m\[0\] = -3\)"):
        _mission(_set(["steps", 1], {"kind": "goto", "position_m": [-3.5, 0.0, 1.0], "duration_s": 12.0}), vehicle=cfg)
    with pytest.raises(MissionError, match=r"steps\[2\]: moves alpha1 to 130\.00 deg \(limit joints\.alpha1_limits_rad"):
        _mission(_set(["steps", 2], {"kind": "arm", "alpha1_deg": 130.0, "alpha2_deg": 35.0, "duration_s": 4.0}), vehicle=cfg)


def test_builtin_missions_and_variants():
    listing = builtin_missions()
    assert tuple(listing) == ("pick-and-place", "swoop-grasp:case1", "swoop-grasp:case2", "swoop-grasp:case3")
    assert listing["swoop-grasp:case2"].endswith("(case2)")
    assert load_mission("swoop-grasp").variant == "case1"
    with pytest.raises(MissionError, match="no such built-in mission"):
        load_mission("barrel-roll")
    with pytest.raises(MissionError, match=r"variant = 'case4': must be one of 'case1', 'case2', 'case3'"):
        load_mission("swoop-grasp:case4")
    cfg = load_vehicle()
    for name in builtin_missions():
        load_mission(name, vehicle=cfg)


def test_pick_and_place_follows_the_papers_timeline():
    m = load_mission("pick-and-place")
    assert m.vehicle.alpha_rad == pytest.approx((0.0, RAD(110.0)))
    steps = {s.name: s for s in m.steps}
    assert steps["takeoff"].height_m == 1.0
    assert steps["to pick-up"].position_enu_m == (-0.8, 0.0, 1.0)
    assert steps["to tray"].position_enu_m == (0.8, 0.0, 1.0)
    assert steps["pre-grasp"].alpha_rad == pytest.approx((RAD(45), RAD(70)))
    assert steps["grasp swing"].alpha_rad == pytest.approx((RAD(45), RAD(35)))
    timeline = {e.name: e for e in validate_timeline(m, np.r_[0.0, 0.0, FLOOR_Z_M, 0, 0, 0, 0, RAD(110)])}
    assert timeline["pre-grasp"].end_s == pytest.approx(10.0)  # SRC "(45°, 70°) at t ≈ 10 s"
    assert timeline["grasp swing"].end_s == pytest.approx(12.0)  # SRC grasp at t ≈ 12 s
    assert timeline["lift"].end_s == pytest.approx(14.0)  # SRC back to (45°, 70°) at ≈ 14 s
    assert timeline["release"].start_s == pytest.approx(31.0)  # SRC drop at t ≈ 31 s


def _model():
    return UamModel(ModelParams.from_vehicle(load_vehicle(), with_payload=False))


def test_pick_and_place_object_lies_where_the_swinging_band_meets_it():
    m = load_mission("pick-and-place")
    obj = m.objects[0]
    top_z = obj.centre_enu_m[2] + obj.radius_m
    model = _model()

    def tip(alpha2_deg):
        chi = np.array([-0.8, 0.0, 1.0, 0.0, 0.0, 0.0, RAD(45.0), RAD(alpha2_deg)])
        return model.tip_pose(chi)

    pre, _ = tip(70.0)
    assert pre[2] - top_z == pytest.approx(0.10, abs=0.01)  # clear above before the swing
    first_contact, band = tip(41.0)
    assert first_contact[2] == pytest.approx(top_z, abs=0.002)
    assert abs(first_contact[0] - obj.centre_enu_m[0]) < 0.005
    assert band[2, 2] < -0.99  # the band face points down onto the object
    end, _ = tip(35.0)
    assert 0.015 < top_z - end[2] < 0.03  # the swing presses 1.5–3 cm past first contact


def test_swoop_is_a_45_degree_half_metre_swoop_of_the_tip_through_the_objects_top():
    model = _model()
    for case, v in (("case1", 0.4), ("case2", 0.3), ("case3", 0.2)):
        m = load_mission(f"swoop-grasp:{case}")
        descent, ascent = m.steps[2], m.steps[3]
        assert descent.speed_m_s == pytest.approx(v * math.sqrt(2.0), rel=1e-6)
        assert descent.through and not ascent.through
        start = np.array([*m.vehicle.position_xy_m, m.steps[0].height_m])
        np.testing.assert_allclose(np.subtract(descent.position_enu_m, start), [-0.5, 0.0, -0.5], atol=1e-12)
        np.testing.assert_allclose(np.subtract(ascent.position_enu_m, descent.position_enu_m), [-0.5, 0.0, 0.5], atol=1e-12)
        obj = m.objects[0]
        assert obj.kind == "standing" and obj.centre_enu_m[:2] == (0.0, 0.0)
        corner_tip, band = model.tip_pose(np.array([*descent.position_enu_m, 0.0, 0.0, 0.0, *m.vehicle.alpha_rad]))
        np.testing.assert_allclose(corner_tip, [0.0, 0.0, 0.25], atol=1e-9)  # the paper's point, read as the tip's, + 0.10 m
        assert band[2, 2] == pytest.approx(-1.0)
        assert obj.centre_enu_m[2] + 0.5 * obj.length_m == pytest.approx(0.24)  # 1 cm below the corner
        takeoff_tip, _ = model.tip_pose(np.array([*start, 0.0, 0.0, 0.0, *m.vehicle.alpha_rad]))
        np.testing.assert_allclose(takeoff_tip, [0.5, 0.0, 0.75], atol=1e-9)


@pytest.mark.parametrize("name, grasp_window_s", [("pick-and-place", (11.0, 12.0)), ("swoop-grasp:case1", (7.4, 7.7)),
                                                  ("swoop-grasp:case2", (7.8, 8.1)), ("swoop-grasp:case3", (8.6, 8.9))])
def test_the_nominal_reference_brings_the_band_onto_the_object_hard_enough_to_hold_it(name, grasp_window_s):
    """Perfect tracking of the reference, the simulator's band contact and gripper: a grasp, on time."""
    cfg, m = load_vehicle(), load_mission(name)
    obj = SceneObject(**m.objects[0].scene_fields())
    seq = MissionSequencer(m, _start(m))
    dt_s = 0.004
    t = np.arange(0.0, grasp_window_s[1] + 0.5, dt_s)
    chi = np.array([seq.update(float(ti), _start(m), None)[0].chi for ti in t])
    tip, rot = _model().tip_pose(chi)
    vel = np.gradient(tip, dt_s, axis=0)
    touching = band_contact(tip, rot, vel, obj, cfg.gripper).in_contact
    assert touching.any() and not touching[t < grasp_window_s[0] - 0.5].any()
    gripper = GripperModel(cfg.gripper)
    for k in range(int(np.argmax(touching)), len(t)):
        gripper.step(dt_s, band_contact(tip[k], rot[k], vel[k], obj, cfg.gripper), 0.0)
        if gripper.holding:
            break
    assert gripper.holding
    assert grasp_window_s[0] < t[k] < grasp_window_s[1]  # held (trigger + activation time) on the paper's timeline


# --- the sequencer ---------------------------------------------------------------------------------

def _start(mission, **changes):
    chi = np.array([*mission.vehicle.position_xy_m, FLOOR_Z_M, 0.0, 0.0, mission.yaw_rad, *mission.vehicle.alpha_rad])
    for index, value in changes.items():
        chi[int(index[1:])] = value
    return chi


def _fly(mission, *, band=lambda t: False, release_takes_s=1.0, t_end_s=60.0, dt_s=0.01, start=None):
    """Perfect tracking: the measured state is the reference. Returns (times, refs, actions by time)."""
    start = _start(mission) if start is None else start
    seq = MissionSequencer(mission, start)
    chi, times, refs, actions, release_at = start, [], [], [], None
    for t in np.arange(0.0, t_end_s, dt_s):
        t = round(float(t), 6)
        if release_at is not None and t >= release_at:
            seq.release_done()
            release_at = None
        ref, acts = seq.update(t, chi, band(t))
        chi = ref.chi
        times.append(t)
        refs.append(ref)
        assert set(acts) <= set(ACTIONS)
        actions.extend((t, a) for a in acts)
        if "release_start" in acts:
            release_at = t + release_takes_s
        if seq.finished:
            break
    return seq, np.array(times), refs, actions


def _first(actions, name):
    return next(t for t, a in actions if a == name)


def test_sequencer_flies_pick_and_place_with_a_smooth_reference():
    m = load_mission("pick-and-place")
    seq, t, refs, actions = _fly(m, band=lambda t: t >= 11.5)
    assert [a for _, a in actions] == ["takeoff_done", "grasped", "release_start", "land_started",
                                      "touchdown_expected", "mission_complete"]
    assert _first(actions, "takeoff_done") == pytest.approx(4.0)
    assert _first(actions, "grasped") == pytest.approx(11.5)
    assert _first(actions, "release_start") == pytest.approx(31.0)
    assert _first(actions, "land_started") == pytest.approx(31.0 + 1.0 + 2.0 + 2.0, abs=0.011)  # the release took 1 s
    assert seq.tracked_window_s == (pytest.approx(4.0), pytest.approx(_first(actions, "land_started")))
    chi = np.array([r.chi for r in refs])
    dchi = np.array([r.dchi for r in refs])
    assert np.all(chi[:, Chi.ROLL_PITCH] == 0.0) and np.all(chi[:, Chi.YAW] == 0.0)
    np.testing.assert_allclose(chi[0], _start(m))  # no jump at the start
    assert chi[-1][Chi.Z] == pytest.approx(FLOOR_Z_M)
    dt = np.diff(t)[:, None]
    lim = m.limits
    assert np.max(np.linalg.norm(np.diff(chi[:, Chi.POS], axis=0), axis=1)) <= lim.max_speed_m_s * 0.01 * 1.001
    assert np.max(np.linalg.norm(np.diff(dchi[:, Chi.POS], axis=0) / dt, axis=1)) <= lim.max_accel_m_s2 * 1.001
    assert np.max(np.abs(np.diff(chi[:, Chi.ALPHA], axis=0))) <= lim.max_joint_speed_rad_s * 0.01 * 1.001
    at_pick = chi[np.searchsorted(t, 11.0)]
    np.testing.assert_allclose(at_pick[Chi.POS], [-0.8, 0.0, 1.0], atol=1e-12)


def test_a_late_grasp_shifts_every_later_step():
    m = load_mission("pick-and-place")
    _, t, refs, actions = _fly(m, band=lambda t: t >= 13.0)
    steps = [r.step for r in refs]
    assert steps[np.searchsorted(t, 12.99)] == "wait_grasp"
    assert steps[np.searchsorted(t, 13.0)] == "lift"
    assert _first(actions, "release_start") == pytest.approx(32.0)


def test_grasp_timeout_aborts_to_a_vertical_landing_from_the_wait():
    m = load_mission("pick-and-place")
    seq, t, refs, actions = _fly(m, band=lambda t: False)
    assert [a for _, a in actions][:3] == ["takeoff_done", "grasp_timeout_abort", "land_started"]
    assert _first(actions, "grasp_timeout_abort") == pytest.approx(14.0)
    assert "release_start" not in [a for _, a in actions]
    landing = np.array([r.chi for r, ti in zip(refs, t) if ti >= 14.0])
    np.testing.assert_allclose(landing[:, Chi.X], -0.8, atol=1e-12)
    np.testing.assert_allclose(landing[:, Chi.ALPHA], np.tile([RAD(45), RAD(35)], (len(landing), 1)), atol=1e-12)
    assert landing[-1, Chi.Z] == pytest.approx(FLOOR_Z_M)
    assert seq.tracked_window_s[1] == pytest.approx(14.0)
    assert seq.finished and not seq.landing
    assert seq.current_reference() is refs[-1]


def test_without_a_band_switch_the_wait_runs_out_and_the_mission_continues():
    m = load_mission("pick-and-place")
    _, t, refs, actions = _fly(m, band=lambda t: None)
    assert _first(actions, "grasp_unconfirmed") == pytest.approx(14.0)
    assert "grasp_timeout_abort" not in [a for _, a in actions]
    assert refs[np.searchsorted(t, 14.0)].step == "lift"


@pytest.mark.parametrize("case, v", [("case1", 0.4), ("case3", 0.2)])
def test_swoop_descends_at_the_papers_axis_rates_through_the_corner(case, v):
    m = load_mission(f"swoop-grasp:{case}")
    _, t, refs, actions = _fly(m, band=lambda t: t >= 7.5 if case == "case1" else t >= 8.6, dt_s=0.002, t_end_s=12.0)
    steps = np.array([r.step for r in refs])
    descent = np.flatnonzero(steps == "descent")
    vel = np.array([refs[i].dchi[Chi.POS] for i in descent])
    cruising = vel[len(vel) // 2: -2]
    np.testing.assert_allclose(cruising, np.tile([-v, 0.0, -v], (len(cruising), 1)), atol=1e-12)
    corner = refs[descent[-1] + 1]  # the first tick of the ascent, right after the corner
    assert corner.step == "ascent"
    np.testing.assert_allclose(corner.chi[Chi.POS], [0.2, 0.0, 0.48], atol=2 * v * 0.002)
    np.testing.assert_allclose(np.array([r.chi[Chi.ALPHA] for r in refs]), np.tile([0.0, RAD(90)], (len(refs), 1)), atol=1e-12)
    assert "grasped" in [a for _, a in actions]


def test_mission_completes_only_when_the_vehicle_is_down():
    m = load_mission("swoop-grasp:case3")
    seq = MissionSequencer(m, _start(m))
    ref, acts = seq.update(0.0, _start(m), False)
    t = 0.0
    while "touchdown_expected" not in acts:
        t = round(t + 0.01, 6)
        hovering = ref.chi + np.r_[0.0, 0.0, 0.2, np.zeros(5)]  # the vehicle stays 20 cm above the reference
        ref, acts = seq.update(t, hovering, t > 8.6)
        if "release_start" in acts:
            seq.release_done()
        assert "mission_complete" not in acts
    assert not seq.finished and seq.landing
    _, acts = seq.update(t + 0.01, ref.chi, True)
    assert acts == ["mission_complete"] and seq.finished


def test_takeoff_turns_to_the_mission_heading_and_arm_to_its_start_pose():
    m = load_mission("pick-and-place")
    start = _start(m, i5=0.3, i7=RAD(105.0))
    seq, t, refs, _ = _fly(m, band=lambda t: t >= 11.5, start=start, t_end_s=5.0)
    np.testing.assert_allclose(refs[0].chi, start, atol=1e-12)
    end_of_takeoff = refs[np.searchsorted(t, 4.0)].chi
    assert end_of_takeoff[Chi.YAW] == 0.0 and end_of_takeoff[Chi.ALPHA2] == pytest.approx(RAD(110.0))


def test_sequencer_refuses_a_start_away_from_the_missions_and_bad_input():
    m = load_mission("pick-and-place")
    with pytest.raises(MissionError, match=r"vehicle\.start_position_m = \[0\.0, 0\.0\]: the vehicle stands at \[0\.5, 0\.0\], 0\.500 m away \(limit limits\.start_position_tolerance_m = 0\.3\)"):
        MissionSequencer(m, _start(m, i0=0.5))
    with pytest.raises(MissionError, match=r"vehicle\.start_alpha_deg\[1\] = 110: the arm stands at 80\.00 deg"):
        MissionSequencer(m, _start(m, i7=RAD(80.0)))
    with pytest.raises(MissionError, match="must be 8 finite numbers"):
        MissionSequencer(m, _start(m, i2=float("nan")))
    seq = MissionSequencer(m, _start(m))
    seq.update(1.0, _start(m), False)
    with pytest.raises(InputRejected, match="chi_now"):
        seq.update(1.01, _start(m, i0=float("nan")), False)
    with pytest.raises(InputRejected, match="earlier than the previous update"):
        seq.update(0.5, _start(m), False)
