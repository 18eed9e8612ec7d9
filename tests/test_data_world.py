"""Synthetic world: determinism, camera geometry, near-plane clipping, commands, futures."""

import math

import numpy as np
import pytest

from prismad.camera import default_rig
from prismad.data.groundtruth import command_from_future, frame_ground_truth, to_ego
from prismad.preprocess import adjust_intrinsics, ego2img_from_calib, preprocess_frame
from prismad.data.render import Renderer, SceneCamera, StaticWorld, scene_boxes
from prismad.data.roads import Network
from prismad.data.world import (RECORD_STEPS, SAMPLE_EVERY, load_split_scene, scene_seed,
                                simulate_scene)

H, W = 48, 128


@pytest.fixture(scope="module")
def scene():
    return simulate_scene(scene_seed("val", 3))


def test_same_seed_same_bytes(scene):
    again = simulate_scene(scene.seed)
    a, b = SceneCamera(scene, H, W), SceneCamera(again, H, W)
    for f in (0, 17):
        assert a.render(f).tobytes() == b.render(f).tobytes()
        ga, gb = frame_ground_truth(scene, f), frame_ground_truth(again, f)
        for k in ga:
            assert np.array_equal(np.asarray(ga[k]), np.asarray(gb[k])), k
    other = simulate_scene(scene.seed + 1)
    assert not np.array_equal(other.ego, scene.ego)


def test_splits_disjoint():
    assert scene_seed("train", 9_999_999) < scene_seed("val", 0) < scene_seed("test", 0)
    with pytest.raises(ValueError):
        scene_seed("nope", 0)


def test_point_projects_to_hand_computed_pixel():
    # CAM_FRONT: at (1.70, 0.016, 1.51) in the ego frame, yaw 0, 70 deg HFOV at 1600x900:
    # f = 800 / tan(35 deg) = 1142.518, cx = 800, cy = 450.
    # A box corner at ego (11.70, -1.984, 0.51) is, in the camera frame,
    #   x_cam = -(y - 0.016) = 2.0, y_cam = -(z - 1.51) = 1.0, z_cam = x - 1.70 = 10.0
    # so u = 800 + 1142.518 * 0.2 = 1028.50, v = 450 + 1142.518 * 0.1 = 564.25.
    # After preprocessing to 704x256: s = 0.44, scaled height 396, crop 140 from the top:
    #   u' = 0.44 * 1028.50 = 452.54, v' = 0.44 * 564.25 - 140 = 108.27.
    k, t = default_rig()
    p = np.array([11.70, -1.984, 0.51, 1.0])
    e2i = ego2img_from_calib(k, t, (900, 1600), (256, 704)).astype(np.float64)
    q = e2i[0] @ p
    assert q[0] / q[2] == pytest.approx(452.54, abs=0.02)
    assert q[1] / q[2] == pytest.approx(108.27, abs=0.02)
    # and the point is behind every other camera or outside its image
    for c in range(1, 6):
        q = e2i[c] @ p
        inside = q[2] > 0 and 0 <= q[0] / q[2] < 704 and 0 <= q[1] / q[2] < 256
        assert not inside or c in (1,), c


def test_box_pixel_rendered_in_expected_camera():
    """A red box whose front face contains the point above is drawn there in CAM_FRONT."""
    static, k, t, r = _empty_renderer(256, 704)
    # box front face at x = 11.70 (centre 12.70, length 2), spanning y -3..-1, z 0..2
    boxes = {"xy": np.array([[12.70, -2.0]]), "lwh": np.array([[2.0, 2.0, 2.0]]),
             "yaw": np.array([0.0]), "color": [(255, 0, 0)]}
    img = r.render(np.eye(4), boxes)
    px = img[0, 108, 452]
    assert px[0] > 150 and px[1] < 60 and px[2] < 60
    empty = r.render(np.eye(4), {**boxes, "xy": np.zeros((0, 2)), "lwh": np.zeros((0, 3)),
                                 "yaw": np.zeros(0), "color": []})
    assert empty[0, 108, 452, 0] < 150


def _empty_renderer(h, w):
    net = Network(roads=[], junction=None)
    net.map_lines = {}
    app = {"sky_top": (90, 140, 205), "sky_horizon": (190, 205, 220), "ground": (95, 120, 70),
           "road": (80, 80, 80), "sidewalk": (150, 150, 140), "marking": (230, 230, 230),
           "centre": (230, 190, 40), "sun": (0.3, 0.3, 0.9), "ambient": 1.0, "brightness": 1.0,
           "tint": (1.0, 1.0, 1.0), "noise": 0.0, "noise_seed": 0}
    static = StaticWorld(net, app, np.random.default_rng(0))
    k, t = default_rig()
    kk = np.stack([adjust_intrinsics(x, (900, 1600), (h, w)) for x in k])
    return static, kk, t, Renderer(static, kk, t, h, w)


def test_box_pixels_count_what_render_draws():
    """Visible pixels per box against the rendered colours: unlit flat colours on an empty world,
    so each pixel of a box's colour is that box's. A far box half hidden by a near one, a box
    wholly behind a larger one (0), and a small box under the rig, in no camera's view (0)."""
    static, k, t, r = _empty_renderer(H, W)
    boxes = {"xy": np.array([[20.0, 0.0], [10.0, 1.2], [30.0, 0.0], [-0.2, 0.0]]),
             "lwh": np.array([[2.0, 2.0, 1.5], [2.0, 2.0, 1.5], [1.0, 1.0, 1.0], [0.2, 0.2, 0.2]]),
             "yaw": np.zeros(4), "color": [(255, 0, 0), (0, 255, 0), (0, 0, 255), (255, 255, 0)]}
    # the blue box at 30 m is inside the red one's shadow; the yellow one sits under the rig
    img = r.render(np.eye(4), boxes)
    px = r.box_pixels(np.eye(4), boxes)
    drawn = [int((img == np.array(c, np.uint8)).all(-1).sum()) for c in boxes["color"]]
    assert px.tolist() == drawn
    assert px[0] > 0 and px[1] > 0 and px[2] == 0 and px[3] == 0
    # without the near box, the far one shows more of itself; with no boxes, nothing
    alone = {k_: (v[[0]] if isinstance(v, np.ndarray) else v[:1]) for k_, v in boxes.items()}
    assert r.box_pixels(np.eye(4), alone)[0] > px[0]
    none = {"xy": np.zeros((0, 2)), "lwh": np.zeros((0, 3)), "yaw": np.zeros(0), "color": []}
    assert r.box_pixels(np.eye(4), none).shape == (0,)


def test_scene_box_pixels_follow_the_ground_truth_ids(scene):
    """SceneCamera.box_pixels is keyed by the actor's index, the ground truth's instance id."""
    cam = SceneCamera(scene, H, W)
    f = 10
    px = cam.box_pixels(f)
    gt = frame_ground_truth(scene, f)
    assert set(int(i) for i in gt["instance_ids"]) <= set(px)
    counts = cam.renderer.box_pixels(scene.ego2world(f), scene_boxes(scene, f))
    assert sorted(px.values()) == sorted(counts.tolist())
    assert any(v > 0 for v in px.values()) and any(v == 0 for v in px.values())


def test_box_behind_camera_not_drawn():
    static, k, t, r = _empty_renderer(H, W)
    none = {"xy": np.zeros((0, 2)), "lwh": np.zeros((0, 3)), "yaw": np.zeros(0), "color": []}
    base = r.render(np.eye(4), none)
    # a big box 8 m behind the rear axle: seen by CAM_BACK (index 3), never by CAM_FRONT
    box = {"xy": np.array([[-8.0, 0.0]]), "lwh": np.array([[3.0, 3.0, 3.0]]),
           "yaw": np.array([0.0]), "color": [(255, 0, 255)]}
    img = r.render(np.eye(4), box)
    assert np.array_equal(img[0], base[0])
    assert (img[3] != base[3]).any()
    # a box straddling the near plane of CAM_FRONT (from 1 m behind it to 5 m ahead) is
    # clipped, not dropped: it fills the lower middle of the front view
    near = {"xy": np.array([[3.7, 0.0]]), "lwh": np.array([[6.0, 2.0, 1.0]]),
            "yaw": np.array([0.0]), "color": [(255, 0, 255)]}
    img = r.render(np.eye(4), near)
    assert (img[0, -3, W // 2] == (255, 0, 255)).all()


def test_command_rule_and_sign():
    # y is to the left: a future ending 5 m to the left is LEFT (1), to the right RIGHT (0)
    fut = np.stack([np.linspace(2, 12, 6), np.linspace(0, 5, 6)], -1)
    assert command_from_future(fut) == 1
    assert command_from_future(fut * [1, -1]) == 0
    assert command_from_future(fut * [1, 0.3]) == 2


@pytest.mark.parametrize("turn,expected", [("left", 1), ("right", 0)])
def test_turning_scene_commands(turn, expected):
    for seed in range(30_000_000, 30_000_020):  # the first seed whose ego completes the turn
        scene = simulate_scene(seed, force_turn=turn)
        if scene.ego_turns:
            break
    assert scene.spec.ego_turn == turn and scene.ego_turns
    cmds = [int(frame_ground_truth(scene, f)["command"]) for f in range(40)]
    assert expected in cmds
    assert (1 - expected) not in cmds  # a right turn never asks for LEFT and vice versa
    # world-frame sign check: turning left increases the heading (counter-clockwise)
    dyaw = np.unwrap(scene.ego[:, 2])[-1] - scene.ego[0, 2]
    assert (dyaw > 0) == (turn == "left")


def test_ego_future_consistent_with_poses(scene):
    for f in (0, 11, 39):
        gt = frame_ground_truth(scene, f)
        inv = np.linalg.inv(gt["ego2world"].astype(np.float64))
        for k in range(6):
            j = (f + k + 1) * SAMPLE_EVERY
            assert j <= RECORD_STEPS
            world = np.array([scene.ego[j, 0], scene.ego[j, 1], 0.0, 1.0])
            local = inv @ world
            assert np.allclose(local[:2], gt["ego_future"][k], atol=2e-3)
        assert gt["ego_future_mask"].all()
        # agent futures use the same frame
        if len(gt["boxes"]):
            i = gt["instance_ids"][0]
            tr = scene.tracks[f + 1, i, :2]
            assert np.allclose(to_ego(tr, scene.ego_pose(f)), gt["agent_future"][0, 0], atol=1e-3)


def test_map_in_range(scene):
    gt = frame_ground_truth(scene, 5)
    p = gt["map_polylines"]
    assert p.shape[1:] == (20, 2) and len(p) > 0
    assert (np.abs(p[..., 0]) <= 30.0 + 1e-4).all() and (np.abs(p[..., 1]) <= 15.0 + 1e-4).all()


def test_preprocess_frame_intrinsics_and_pixels():
    k, t = default_rig()
    imgs = np.zeros((6, 900, 1600, 3), np.uint8)
    imgs[:, 880:, :, 0] = 255  # a red band at the bottom must survive (bottom is kept)
    out, e2i = preprocess_frame(imgs, k, t, 256, 704)
    assert out.shape == (6, 256, 704, 3) and out.dtype == np.uint8 and e2i.dtype == np.float32
    assert out[0, -2, 300, 0] > 200 and out[0, 0, 300, 0] == 0
    k2 = adjust_intrinsics(k[0], (900, 1600), (256, 704))
    assert k2[0, 0] == pytest.approx(k[0, 0, 0] * 0.44)
    assert k2[1, 2] == pytest.approx(450 * 0.44 - 140)
    assert np.allclose(e2i[:, :3, :3] @ t[:, :3, :3], k.astype(np.float32) * [[.44], [.44], [1]]
                       - np.array([[0, 0, 0], [0, 0, 140], [0, 0, 0]]), atol=1e-3)
    # images of other sizes: a 800x450 camera gives the same geometry
    small = [np.zeros((450, 800, 3), np.uint8)] * 6
    ks = k.copy()
    ks[:, :2] *= 0.5
    _, e2 = preprocess_frame(small, ks, t, 256, 704)
    assert np.allclose(e2, e2i, atol=1e-3)
    # too short: padded at the top
    wide = [np.full((100, 1600, 3), 9, np.uint8)] * 6
    o, _ = preprocess_frame(wide, k, t, 256, 704)
    assert (o[:, :200] == 0).all() and (o[:, -5:] == 9).all()


def _truncated(scene, step: int):
    """The scene as recorded up to (and including) 10 Hz step ``step``: every later row gone."""
    import dataclasses

    k = step // SAMPLE_EVERY
    return dataclasses.replace(scene, ego=scene.ego[:step + 1].copy(), ego_steer=scene.ego_steer[:step + 1].copy(),
                               ego_kappa=scene.ego_kappa[:step + 1].copy(),
                               ego_interaction=scene.ego_interaction[:step + 1].copy(),
                               ego_lead=scene.ego_lead[:step + 1].copy(), tracks=scene.tracks[:k + 1].copy(),
                               signal=scene.signal[:k + 1].copy())


def test_ego_status_is_causal():
    from prismad.data.groundtruth import ego_status
    from prismad.data.world import SIM_DT, WHEELBASE

    scene = load_split_scene("turning", 0)  # turns: yaw rate and steering move
    moved = 0
    for f in range(0, 40, 3):
        full = ego_status(scene, f)
        cut = ego_status(_truncated(scene, f * SAMPLE_EVERY), f)
        assert full.tobytes() == cut.tobytes(), f
        # reference: backward differences of the recorded 10 Hz track
        i = f * SAMPLE_EVERY
        prev = scene.ego[i - 1] if i else scene.ego_prev
        yaw_rate = math.remainder(scene.ego[i, 2] - prev[2], 2 * math.pi) / SIM_DT
        assert full[5] == pytest.approx(yaw_rate, abs=1e-5)
        assert full[1] == pytest.approx(scene.ego[i, 3] * yaw_rate, abs=1e-4)
        assert full[0] == pytest.approx((scene.ego[i, 3] - prev[3]) / SIM_DT, abs=1e-4)
        ds = math.hypot(*(scene.ego[i, :2] - prev[:2]))
        if ds > 0.05:
            assert full[9] == pytest.approx(math.atan(WHEELBASE * yaw_rate * SIM_DT / ds), abs=1e-5)
        moved += abs(full[9]) > 0.02
    assert moved >= 1  # the turn shows in the steering
    # sample 0 uses the burn-in history (the ego was already moving)
    assert scene.ego_prev is not None and math.hypot(*(scene.ego[0, :2] - scene.ego_prev[:2])) > 0.1


@pytest.fixture(scope="module")
def hazard_scenes():
    return [load_split_scene("val", i) for i in range(8)]


def test_hazard_flag_definition(hazard_scenes):
    """hazard = within 3 s the ego brakes (< -0.5 m/s^2) for an agent binding its IDM that is in a
    hazard manoeuvre; recomputed here by hand from the recorded arrays, and a subset of must-slow."""
    from prismad.data.groundtruth import hazard_for_agent, must_slow_for_agent

    flagged = 0
    for sc in hazard_scenes:
        for f in range(40):
            h = hazard_for_agent(sc, f)
            ref = False
            for j in range(f * SAMPLE_EVERY, f * SAMPLE_EVERY + 31):
                lead = int(sc.ego_lead[j])
                if (lead >= 0 and sc.ego_interaction[j] > 0.5 and sc.ego[j, 4] < -0.5
                        and sc.hazard[j, lead] > 0):
                    ref = True
            assert h == ref, (sc.seed, f)
            assert not h or must_slow_for_agent(sc, f)
            flagged += h
    assert flagged > 0


def test_hazards_off_and_deterministic():
    a = simulate_scene(scene_seed("val", 2))
    b = simulate_scene(scene_seed("val", 2))
    assert np.array_equal(a.hazard, b.hazard) and np.array_equal(a.tracks, b.tracks)
    off = simulate_scene(scene_seed("val", 2), hazards=False)
    assert not off.hazard.any() and not any(a_.man for a_ in off.agents)
    # the hazards come on top of the same layout: the first actors are the same ones
    n = len(off.agents)
    assert [(x.cls, x.length) for x in a.agents[:n]] == [(x.cls, x.length) for x in off.agents]


def test_lane_change_is_smooth_and_yaw_follows_motion():
    from prismad.data.world import HAZARD_KINDS, World, build_world

    for i in range(40):
        world, _ = build_world(scene_seed("val", i))
        movers = [a for a in world.agents if a.man and a.man["kind"] in ("cut_in", "lane_change", "drift")]
        if not movers:
            continue
        hist = {a.id: [] for a in movers}
        for _ in range(250):
            world.step(0.1)
            for a in movers:
                if a.alive:
                    hist[a.id].append((a.x, a.y, a.yaw, a.ground_speed, a.man["state"]))
        for a in movers:
            h = hist[a.id]
            active = [k for k, r in enumerate(h) if r[4] == "active"]
            if len(active) < 10:
                continue
            xy = np.array([r[:2] for r in h])
            step = np.diff(xy, axis=0)
            moving = np.linalg.norm(step, axis=1) > 0.2
            heading = np.arctan2(step[:, 1], step[:, 0])
            yaw = np.array([r[2] for r in h])
            mid = (yaw[1:] + yaw[:-1]) / 2
            err = np.abs(np.remainder(heading - mid + np.pi, 2 * np.pi) - np.pi)[moving]
            assert err.max() < 0.03, (i, a.id, a.man["kind"])  # the box points where it moves
            speed = np.array([r[3] for r in h])
            v_pos = np.linalg.norm(step, axis=1) / 0.1
            assert np.abs(v_pos - (speed[1:] + speed[:-1]) / 2)[moving].max() < 0.25
            assert np.abs(np.diff(yaw[active[0]:active[-1] + 2])).max() < 0.05  # smooth
            return
    pytest.fail("no lane change in 40 scenes")


def test_hazard_flag_in_targets(hazard_scenes):
    from prismad.data.dataset import frame_targets
    from prismad.data.groundtruth import hazard_for_agent

    sc = next(s for s in hazard_scenes if any(hazard_for_agent(s, f) for f in range(40)))
    f = next(f for f in range(40) if hazard_for_agent(sc, f))
    t = frame_targets(frame_ground_truth(sc, f))
    assert t["hazard"].dtype == np.bool_ and bool(t["hazard"]) and bool(t["must_slow"])


def test_ego_view_is_the_obstacles_of_its_reaction_time_ago_moved_on():
    from prismad.data.world import World, build_world

    world, _ = build_world(scene_seed("val", 2), ego_reaction=0.5)
    assert isinstance(world, World) and world.ego_reaction_steps == 5
    rng = np.random.default_rng(0)
    seen = [rng.normal(size=(4, 9)) for _ in range(8)]
    views = [world._ego_view(o) for o in seen]
    assert all(v is None for v in views[:5])  # no such history yet: the ego sees the present
    for k in (5, 6, 7):
        want = seen[k - 5].copy()
        want[:, 1:3] += 0.5 * want[:, 6:8]  # centre moved on at the velocity of then for 0.5 s
        np.testing.assert_allclose(views[k], want)
    assert len(world._seen) == 6  # only what it still needs is kept
    with pytest.raises(ValueError, match="ego_reaction"):
        build_world(scene_seed("val", 2), ego_reaction=-0.1)


def test_ego_reaction_delays_its_braking_for_an_agent_by_exactly_that_time():
    # val scene 2: the ego brakes for an agent 2.4 s into the recording (the interaction part
    # of its IDM deceleration over 1 m/s^2); a driver with 1 s of reaction time does so 1 s later
    now = simulate_scene(scene_seed("val", 2), ego_reaction=0.0)
    late = simulate_scene(scene_seed("val", 2), ego_reaction=1.0)
    onset_now = int(np.flatnonzero(now.ego_interaction > 1.0)[0])
    onset_late = int(np.flatnonzero(late.ego_interaction > 1.0)[0])
    assert onset_late - onset_now == 10
