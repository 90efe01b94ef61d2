"""Mocap glitches through the whole app on the sim backend: the pose source is wrapped to turn
chosen frames into jumps, and the flight link's ``send_mocap`` to record what reaches PX4."""

import dataclasses

import numpy as np

from companion.core.estimation import PoseVerdict
from missions import load_mission
from tests.integration.test_fly_missions import CFG, HOVER, _fly_when_airborne

FRAME_S = 1.0 / CFG.sim.mocap.rate_hz


def test_glitch_frames_never_reach_the_autopilot_and_the_hover_carries_on():
    rng = np.random.default_rng(5)
    glitched: dict[int, object] = {}  # frame number -> the glitched sample handed to the app
    forwarded = []
    flown = {}

    def act(world, companion):
        first = round(world.t_s / FRAME_S) + 12
        singles = [first, first + 60, first + 180]  # lone 2 m jumps, half a second apart
        burst = list(range(first + 90, first + 110))  # 20 frames of 0.5–5 m
        offsets = {k: 2.0 for k in singles} | {k: rng.uniform(0.5, 5.0) for k in burst}
        pose_port, link = companion.ports.pose, companion.ports.flight
        latest, send_mocap = pose_port.latest, link.send_mocap

        def glitching_latest():
            pose = latest()
            if pose is None or pose.frame_number not in offsets:
                return pose
            if pose.frame_number not in glitched:
                direction = rng.normal(size=3)
                jump = offsets[pose.frame_number] * direction / np.linalg.norm(direction)
                glitched[pose.frame_number] = dataclasses.replace(pose, pos_enu_m=pose.pos_enu_m + jump)
            return glitched[pose.frame_number]

        async def recording_send_mocap(pose):
            forwarded.append((world.t_s, pose, world.plant.pos_enu_m.copy()))
            await send_mocap(pose)

        pose_port.latest = glitching_latest
        link.send_mocap = recording_send_mocap
        flown["companion"] = companion

    result, world, acted_s = _fly_when_airborne(load_mission(str(HOVER), vehicle=CFG), act)
    assert len(glitched) == 23  # every glitch frame was delivered to the app
    sent_ids = {id(pose) for _, pose, _ in forwarded}
    assert not sent_ids & {id(pose) for pose in glitched.values()}
    sent_error_m = [np.linalg.norm(pose.pos_enu_m - truth) for _, pose, truth in forwarded]
    assert max(sent_error_m) < 0.02  # each forwarded pose is the vehicle, to within its motion since capture
    assert len(forwarded) > 100  # and the stream to the autopilot went on
    stats = flown["companion"].core.estimator.stats
    assert stats.verdicts[PoseVerdict.ACCEPTED] > 500 and stats.rejected == len(glitched) and stats.tracks_lost == 0
    after = result.t_s >= acted_s
    assert np.abs(result.chi[after, :3] - result.chi_true[after, :3]).max() < 0.02
    assert result.outcome == "completed" and not world.commander.armed and world.plant.on_ground
