"""Tests of uniworld.py against independent references: projections by hand,
brute-force loops, formulas written out, and real runs of the command line."""

import dataclasses
import functools
import glob
import json
import math
import os
import shutil
import subprocess
import sys
import time

if "PYTEST_XDIST_WORKER" in os.environ:  # pyproject.toml runs the tests on 2 processes (pytest-xdist): one thread
    os.environ["OMP_NUM_THREADS"] = "1"  # each, for torch here and in the notebooks' kernels and the subprocesses

import numpy as np
import pytest
import torch

import uniworld as uw

HERE = os.path.dirname(os.path.abspath(__file__))
CFG = uw.Config()


def empty_scene(**kw):
    """A hand-built scene: no solids unless given, ego parked at the origin
    facing world +x (road along x), so ego and world frames coincide at t = 0."""
    z3, z1 = np.zeros((0, 3)), np.zeros(0)
    args = dict(
        road_origin=np.zeros(2),
        road_yaw=0.0,
        box_center=z3,
        box_half=z3,
        box_yaw=z1,
        box_velocity=np.zeros((0, 2)),
        box_color=z3,
        box_class=np.zeros(0, int),
        sphere_center=z3,
        sphere_radius=z1,
        sphere_color=z3,
        ego_speed=0.0,
        ego_lane=0.0,
        weave=(0.0, 1.0, 0.0),
    )
    args.update(kw)
    return uw.Scene(**args)


def one_box_scene(center, half, yaw=0.0, velocity=(0.0, 0.0), cls=uw.BUILDING, **kw):
    return empty_scene(
        box_center=np.array([center], float),
        box_half=np.array([half], float),
        box_yaw=np.array([yaw]),
        box_velocity=np.array([velocity], float),
        box_color=np.ones((1, 3)) * 0.5,
        box_class=np.array([cls]),
        **kw,
    )


# ---- geometry of the sensors ----------------------------------------------------


def project(point_ego, K, cam2ego):
    """Pinhole projection written out: ego -> camera frame -> pixel."""
    ego2cam = np.linalg.inv(cam2ego)
    x, y, z = ego2cam[:3, :3] @ point_ego + ego2cam[:3, 3]
    return K[0, 0] * x / z + K[0, 2], K[1, 1] * y / z + K[1, 2], z


def in_box_frame(points, center, yaw):
    """World points (P, 3) in the frame of a box at center (3,) turned by yaw, the rotation written out."""
    c, s = math.cos(yaw), math.sin(yaw)
    rel = points - center
    return np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], -1)


def test_camera_rig_matches_nuscenes_layout():
    K, cam2ego, names = uw.camera_rig(CFG)
    assert names == ["front", "front_right", "front_left", "back", "back_left", "back_right"]
    for i, n in enumerate(names):
        R = cam2ego[i, :3, :3]
        assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
        forward = R[:, 2]  # camera z axis in the ego frame
        yaw = math.degrees(math.atan2(forward[1], forward[0]))
        assert np.isclose(
            yaw,
            {"front": 0, "front_right": -55, "front_left": 55, "back": 180, "back_left": 110, "back_right": -110}[n],
        ) or (n == "back" and np.isclose(abs(yaw), 180))
        assert np.allclose(R[:, 1], [0, 0, -1])  # image rows go down
        fov = 2 * math.degrees(math.atan(CFG.image_size[1] / 2 / K[i, 0, 0]))
        assert np.isclose(fov, CFG.back_camera_fov if n == "back" else CFG.camera_fov)


def test_known_point_projects_to_pixel_with_matching_depth():
    # a wall facing the front camera: its face is the plane x = 11.5 (ego), camera at x = 1.5
    scene = one_box_scene(center=(12.5, 0.0, 2.0), half=(1.0, 3.0, 2.0))
    frame = uw.render_frame(scene, 0, CFG)
    K, cam2ego = frame["intrinsics"][0].astype(float), frame["cam2ego"][0].astype(float)
    u, v, z = project(np.array([11.5, 1.0, 2.0]), K, cam2ego)
    assert np.isclose(z, 10.0)
    # the rendered depth at the nearest pixel centre is the wall's depth along the camera z axis: exactly 10
    assert abs(frame["depth"][0, round(v), round(u)] - 10.0) < 1e-4
    # and that pixel's centre, unprojected at the rendered depth, lies on the wall
    p_cam = np.linalg.inv(K) @ [round(u), round(v), 1.0] * frame["depth"][0, round(v), round(u)]
    p_ego = cam2ego[:3, :3] @ p_cam + cam2ego[:3, 3]
    assert abs(p_ego[0] - 11.5) < 1e-4


def test_ground_depth_follows_the_row():
    # on flat empty ground the depth of pixel row v is camera height * f / (v - cy), for every column
    frame = uw.render_frame(empty_scene(), 0, CFG)
    v = np.arange(CFG.image_size[0])
    for cam in range(6):
        K, height = frame["intrinsics"][cam], frame["cam2ego"][cam, 2, 3]
        expected = np.where(v > K[1, 2], height * K[1, 1] / np.maximum(v - K[1, 2], 1e-9), np.inf)
        np.testing.assert_allclose(frame["depth"][cam], np.repeat(expected[:, None], CFG.image_size[1], 1), rtol=1e-5)


def test_lidar_points_reproject_onto_rendered_depth():
    scene = uw.make_scene(CFG, 3)
    frame = uw.render_frame(scene, 2, CFG)
    pose = frame["ego2world"]
    exact, near = [], []
    for cam in range(6):
        K, c2e = frame["intrinsics"][cam].astype(float), frame["cam2ego"][cam].astype(float)
        e2c = np.linalg.inv(c2e)
        pc = frame["lidar"].astype(float) @ e2c[:3, :3].T + e2c[:3, 3]
        pc = pc[pc[:, 2] > 0.5]
        u, v = K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2], K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]
        inside = (u > -0.5) & (u < CFG.image_size[1] - 0.5) & (v > -0.5) & (v < CFG.image_size[0] - 0.5)
        pc, u, v = pc[inside], u[inside], v[inside]
        # the camera ray through the point's exact (sub-pixel) projection hits the same surface point,
        # unless the point is hidden from the camera, which sits 0.3 m lower and elsewhere on the car
        c2w = pose @ c2e
        rays = (np.stack([u, v, np.ones_like(u)], 1) @ np.linalg.inv(K).T) @ c2w[:3, :3].T
        depth, *_ = uw.cast_rays(scene, 2 * CFG.keyframe_dt, c2w[:3, 3], rays)
        exact.append(np.abs(depth - pc[:, 2]) < 1e-4 * pc[:, 2])
        # the rendered depth map at the nearest pixel centre agrees up to the half-pixel offset
        rendered = frame["depth"][cam, np.round(v).astype(int), np.round(u).astype(int)]
        near.append(np.abs(rendered - pc[:, 2]) / pc[:, 2])
    exact, near = np.concatenate(exact), np.concatenate(near)
    assert len(exact) > 2000
    assert exact.mean() > 0.9
    assert np.median(near[exact]) < 0.01 and np.mean(near[exact] < 0.05) > 0.8


def test_rendered_depth_agrees_with_marching_along_each_ray():
    # an independent ray caster: step along each pixel's ray in 1 cm of depth and stop at the first point inside a
    # solid (below the ground, inside a yawed box at its place at that time, inside a sphere); no slab test, no
    # culling cone. It must find the depth that render_frame drew, on a real street, in every camera.
    scene, keyframe, step, far = uw.make_scene(CFG, 7), 3, 0.01, 40.0
    frame, t = uw.render_frame(scene, keyframe, CFG), keyframe * CFG.keyframe_dt
    centers, rng = uw.boxes_at(scene, t), np.random.default_rng(0)
    bounds = np.concatenate([np.linalg.norm(scene.box_half, axis=1), scene.sphere_radius])
    solids = np.concatenate([centers, scene.sphere_center])
    s = np.arange(step, far, step)[:, None]  # (M, 1) depths along the camera z axis
    ego = frame["ego2world"][:2, 3]
    moving = np.nonzero(
        (np.linalg.norm(scene.box_velocity, axis=1) > 0.5) & (np.linalg.norm(centers[:, :2] - ego, axis=1) < 25)
    )[0]
    found, drawn, on_cars = [], [], 0
    for cam in range(6):
        c2w = frame["ego2world"] @ frame["cam2ego"][cam].astype(float)
        K, w2c = frame["intrinsics"][cam].astype(float), np.linalg.inv(c2w)
        # random pixels, and the pixels where the moving cars' centres project, so that time matters too
        pixels = list(zip(rng.integers(0, CFG.image_size[0], 60), rng.integers(0, CFG.image_size[1], 60)))
        for x, y, z in centers[moving] @ w2c[:3, :3].T + w2c[:3, 3]:
            u, v = (round(K[0, 0] * x / z + K[0, 2]), round(K[1, 1] * y / z + K[1, 2])) if z > 1 else (-1, -1)
            if 0 <= v < CFG.image_size[0] and 0 <= u < CFG.image_size[1]:
                pixels.append((v, u))
                on_cars += 1
        for v, u in pixels:
            d, o = c2w[:3, :3] @ np.linalg.inv(K) @ [u, v, 1.0], c2w[:3, 3]  # through the pixel's centre
            rel = solids - o  # the solids whose bounding sphere the ray passes near
            along = np.clip(rel @ d / (d @ d), 0, far)
            gap = np.linalg.norm(rel - along[:, None] * d, axis=1)
            near = np.nonzero(gap < bounds + 0.05)[0]
            p = o + s * d  # (M, 3) points along the ray
            inside = p[:, 2] < 0
            for j in near[near < len(centers)]:
                inside |= (np.abs(in_box_frame(p, centers[j], scene.box_yaw[j])) < scene.box_half[j]).all(1)
            for j in near[near >= len(centers)] - len(centers):
                inside |= np.linalg.norm(p - scene.sphere_center[j], axis=1) < scene.sphere_radius[j]
            found.append(s[inside.argmax(), 0] if inside.any() else np.inf)
            drawn.append(frame["depth"][cam, v, u])
    found, drawn = np.array(found), np.array(drawn)
    seen = drawn < far - step
    assert seen.sum() > 200 and (~seen).sum() > 10 and on_cars >= 8  # solids, sky and moving cars sampled
    # the first sample inside lies at most one step beyond the surface
    agree = np.where(seen, (found >= drawn - 1e-4) & (found <= drawn + step + 1e-4), found > far - 2 * step)
    assert agree.all(), f"{(~agree).sum()} rays disagree: marched {found[~agree]}, rendered {drawn[~agree]}"


def test_lidar_beams_span_the_requested_elevations():
    d = uw.lidar_dirs(CFG)
    assert d.shape == (CFG.lidar_beams * CFG.lidar_azimuths, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    el = np.degrees(np.arcsin(d[:, 2]))
    assert np.isclose(el.max(), CFG.lidar_elevation[0]) and np.isclose(el.min(), CFG.lidar_elevation[1])


def test_ego_pose_is_a_rigid_transform_that_turns():
    scene = uw.make_scene(CFG, 1)
    yaws = []
    for t in np.arange(0, 3, 0.5):
        pose = uw.ego_pose(scene, t)
        R = pose[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1)
        assert np.allclose(pose[3], [0, 0, 0, 1])
        yaws.append(math.atan2(R[1, 0], R[0, 0]))
    assert np.ptp(np.unwrap(yaws)) > math.radians(1.0), "the ego should turn a little, so rotation is exercised"


def test_make_scene_and_render_are_deterministic():
    a, b = uw.make_scene(CFG, 5), uw.make_scene(CFG, 5)
    for f in ("box_center", "box_half", "box_yaw", "box_velocity", "sphere_center"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    fa, fb = uw.render_frame(a, 1, CFG), uw.render_frame(b, 1, CFG)
    for k in fa:
        np.testing.assert_array_equal(fa[k], fb[k])
    assert not np.array_equal(uw.make_scene(CFG, 6).box_center, a.box_center)


def test_scene_has_every_kind_of_thing():
    scene = uw.make_scene(CFG, 0)
    classes = set(scene.box_class.tolist())
    assert {uw.BUILDING, uw.VEHICLE, uw.VEGETATION} <= classes and len(scene.sphere_radius) > 0
    moving = np.linalg.norm(scene.box_velocity, axis=1) > 0
    assert moving.sum() > 10 and (scene.box_class[moving] == uw.VEHICLE).all()
    parked = (scene.box_class == uw.VEHICLE) & ~moving
    assert parked.sum() > 5
    # both directions, at different speeds
    along = scene.box_velocity[moving] @ [math.cos(scene.road_yaw), math.sin(scene.road_yaw)]
    assert (along > 0).any() and (along < 0).any() and len(np.unique(np.round(np.abs(along), 3))) >= 3
    frame = uw.render_frame(scene, 0, CFG)
    assert frame["images"].shape == (6, 3, *CFG.image_size) and frame["images"].dtype == np.float32
    assert 0 <= frame["images"].min() and frame["images"].max() <= 1
    assert set(np.unique(frame["lidar_labels"])) >= {uw.ROAD, uw.SIDEWALK, uw.BUILDING, uw.VEHICLE}


# ---- labels ---------------------------------------------------------------------


def test_fused_static_points_stay_put_while_a_moving_car_smears():
    # a parked car at x = 8 and a car driving at 6 m/s along +x at y = -4, ego standing still
    scene = empty_scene(
        box_center=np.array([[8.0, 4.0, 0.8], [0.0, -4.0, 0.8]]),
        box_half=np.array([[2.25, 0.95, 0.8]] * 2),
        box_yaw=np.zeros(2),
        box_velocity=np.array([[0.0, 0.0], [6.0, 0.0]]),
        box_color=np.ones((2, 3)),
        box_class=np.array([uw.VEHICLE, uw.VEHICLE]),
    )
    pts = uw.fuse_lidar(scene, 0, CFG, num_keyframes=3)
    pts = pts[pts[:, 2] > 1e-3]  # off the ground
    parked = pts[pts[:, 1] > 2]
    driving = pts[pts[:, 1] < -2]
    # every parked-car point lies on its box surface, in every sweep: it stays put
    assert len(parked) > 100
    assert np.all(np.abs(parked[:, 0] - 8.0) <= 2.25 + 1e-6) and np.all(np.abs(parked[:, 1] - 4.0) <= 0.95 + 1e-6)
    # the driving car's points spread over its path during the fused second (6 m/s * 1 s) plus its length
    extent = np.ptp(driving[:, 0])
    assert 6.0 + 2.0 < extent <= 6.0 + 4.5 + 1e-6
    single = uw.fuse_lidar(scene, 0, CFG, num_keyframes=1)
    single = single[(single[:, 2] > 1e-3) & (single[:, 1] < -2)]
    assert np.ptp(single[:, 0]) <= 4.5 + 1e-6


def test_fusion_uses_keyframes_and_sweeps_between():
    scene = uw.make_scene(CFG, 2)
    one = uw.fuse_lidar(scene, 1, CFG, num_keyframes=1)
    three = uw.fuse_lidar(scene, 1, CFG, num_keyframes=3)
    sweeps = 2 * (CFG.sweeps_between + 1) + 1  # t-1 .. t+1 with sweeps between
    assert len(three) > (sweeps - 1) * len(one) * 0.8
    with pytest.raises(ValueError, match="odd"):
        uw.fuse_lidar(scene, 1, CFG, num_keyframes=2)


def test_ego_motion_compensation_aligns_static_points():
    # the same building seen from keyframes 0 and 2 lands on the same surface in the frame of keyframe 1
    scene = uw.make_scene(CFG, 4)
    cache = {}
    pts, labels = uw.fuse_lidar(scene, 1, CFG, num_keyframes=3, cache=cache, with_labels=True)
    pose = uw.ego_pose(scene, 1 * CFG.keyframe_dt)
    world = pts @ pose[:3, :3].T + pose[:3, 3]
    b = world[labels == uw.BUILDING]
    dist = np.full(len(b), np.inf)
    for k in np.nonzero(scene.box_class == uw.BUILDING)[0]:
        loc = in_box_frame(b, scene.box_center[k], scene.box_yaw[k])
        outside = np.linalg.norm(np.maximum(np.abs(loc) - scene.box_half[k], 0), axis=1)
        inside = np.max(np.abs(loc) - scene.box_half[k], axis=1)
        dist = np.minimum(dist, np.where(outside > 0, outside, np.abs(inside)))
    assert np.max(dist) < 1e-6  # every fused building point lies on a building's surface


def test_voxelize_bounds_and_floor_indexing():
    x0, y0, z0, x1, y1, z1 = CFG.pc_range
    D, H, W = CFG.grid_shape
    eps = 1e-6
    cases = [  # point, expected (iz, iy, ix) or None when dropped
        ((x0, y0, z0), (0, 0, 0)),
        ((x0 - eps, 0, 0), None),
        ((0, y0 - eps, 0), None),
        ((0, 0, z0 - eps), None),
        ((x1 - eps, y1 - eps, z1 - eps), (D - 1, H - 1, W - 1)),
        ((x1, 0, 0), None),
        ((0, y1, 0), None),
        ((0, 0, z1), None),
        ((x0 + 0.3 * CFG.voxel_size[0] - 1.0, 0, 0), None),  # -0.7 voxels: floor -1, not 0
        ((0.0, 0.0, 0.0), (math.floor(-z0 / CFG.voxel_size[2]), H // 2, W // 2)),
    ]
    for point, expected in cases:
        grid = uw.voxelize(np.array([point]), CFG)
        assert grid.shape == (D, H, W) and grid.dtype == bool
        if expected is None:
            assert not grid.any(), point
        else:
            assert grid[expected] and grid.sum() == 1, point


def test_voxelize_matches_a_brute_force_loop():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-20, 20, (500, 3)) * [1, 1, 0.15]
    grid = uw.voxelize(pts, CFG)
    ref = np.zeros(CFG.grid_shape, bool)
    lo, size = CFG.pc_range[:3], CFG.voxel_size
    for p in pts:
        i = [math.floor((p[a] - lo[a]) / size[a]) for a in range(3)]
        if all(0 <= i[a] < n for a, n in enumerate((CFG.grid_shape[2], CFG.grid_shape[1], CFG.grid_shape[0]))):
            ref[i[2], i[1], i[0]] = True
    np.testing.assert_array_equal(grid, ref)
    with pytest.raises(ValueError, match=r"\(P, 3\)"):
        uw.voxelize(np.zeros((4, 2)), CFG)


def test_occupancy_targets_are_in_the_current_ego_frame():
    # the ego drives at 5 m/s along world +x (2.5 m per keyframe); a static wall across x = 10 .. 11 m and a car
    # driving at 6 m/s along +x at y = -5 (world = ego frame at t = 0). In the ego frame of keyframe 0 the wall
    # stays in its voxels at every horizon, although the ego has moved on by up to 7.5 m.
    scene = empty_scene(
        box_center=np.array([[10.5, 6.0, 1.5], [-6.0, -5.0, 0.8]]),
        box_half=np.array([[0.5, 3.0, 1.5], [2.25, 0.95, 0.8]]),
        box_yaw=np.zeros(2),
        box_velocity=np.array([[0.0, 0.0], [6.0, 0.0]]),
        box_color=np.ones((2, 3)),
        box_class=np.array([uw.BUILDING, uw.VEHICLE]),
        ego_speed=5.0,
    )
    occ = uw.occupancy_targets(scene, 0, CFG)
    assert occ.shape == (1 + CFG.future_frames, *CFG.grid_shape) and occ.dtype == bool
    ix = math.floor((10.0 - CFG.pc_range[0]) / CFG.voxel_size[0])  # the wall's front face, x = 10 m
    iy = slice(math.floor((3.0 - CFG.pc_range[1]) / CFG.voxel_size[1]), math.floor((9.0 - CFG.pc_range[1]) / 1.0))
    z1 = CFG.ground_layer + 1
    for k in range(1 + CFG.future_frames):
        wall = occ[k, z1:, iy, ix]  # seen from the front, at every height layer the LiDAR reaches
        assert wall[:3].mean() > 0.5, k  # the face is occupied at the same place for every horizon
        assert not occ[k, z1:, iy, ix + 2 :].any(), k  # and nothing behind the face (ix + 2 and on)
        # the car: at horizon k its centre has driven 6 * 0.5 * k m; the voxel column of that centre is occupied
        cx = -6.0 + 6.0 * CFG.keyframe_dt * k
        assert occ[k, z1, math.floor(-5.0 - CFG.pc_range[1]), math.floor(cx - CFG.pc_range[0])], k
    # with the ego moving on, a target in the ego frame of keyframe 3 would put the wall 7.5 m nearer
    later = uw.voxelize(uw.fuse_lidar(scene, 3, CFG), CFG)
    assert later[z1:, iy, ix - 8 : ix - 6].any() and not later[z1:, iy, ix].any()


def test_semantic_targets_from_geometry():
    # a box on a road whose two sides differ: road to l = -6.5 and 9, sidewalks to -9.5 and 13
    scene = one_box_scene(
        center=(5.5, 0.5, 1.0), half=(1.0, 1.0, 1.0), cls=uw.VEHICLE, road_edge=(6.5, 9.0), sidewalk_edge=(9.5, 13.0)
    )
    sem = uw.semantic_targets(scene, 0, CFG)
    centers = uw.voxel_centers(CFG)
    inside = np.all(np.abs(centers - [5.5, 0.5, 1.0]) < 1.0 - 1e-9, -1) | np.all(
        (centers >= [4.5, -0.5, 0.0]) & (centers < [6.5, 1.5, 2.0]), -1
    )
    np.testing.assert_array_equal(sem == uw.VEHICLE, inside)
    ground = math.floor(-CFG.pc_range[2] / CFG.voxel_size[2])
    y = centers[ground, ..., 1]  # the road runs along x here, so l = y
    expected = np.full(y.shape, uw.TERRAIN)
    expected[(y > -9.5) & (y < 13.0)] = uw.SIDEWALK
    expected[(y > -6.5) & (y < 9.0)] = uw.ROAD
    np.testing.assert_array_equal(sem[ground][~inside[ground]], expected[~inside[ground]])
    assert (np.delete(sem, ground, 0)[~np.delete(inside, ground, 0)] == uw.EMPTY).all()


# ---- model ----------------------------------------------------------------------


def batch_of_frames(n=2, cfg=CFG):
    """The model's inputs for the first n keyframes of scene 0, as tensors."""
    return uw.to_device(
        uw.scene_samples(dataclasses.replace(cfg, keyframes_per_scene=n), 0, labels=()), slice(n), "cpu"
    )


def test_frustum_points_reproject_to_cell_centres_at_bin_depths():
    b = batch_of_frames(1)
    pts = uw.frustum_points(CFG, b["intrinsics"].double(), b["cam2ego"].double())[0]  # (N, Dd, h, w, 3)
    N, Dd, h, w, _ = pts.shape
    assert (N, Dd, (h, w)) == (6, CFG.num_depth_bins, CFG.feature_size)
    s = uw.FEATURE_STRIDE
    for cam in range(N):
        K, c2e = b["intrinsics"][0, cam].double().numpy(), b["cam2ego"][0, cam].double().numpy()
        for d, i, j in [(0, 0, 0), (Dd - 1, h - 1, w - 1), (5, 3, 7)]:
            u, v, z = project(pts[cam, d, i, j].numpy(), K, c2e)
            # cell (i, j) covers pixels s*j .. s*j + s - 1: its centre is s*j + (s - 1) / 2
            assert np.allclose([u, v], [s * j + (s - 1) / 2, s * i + (s - 1) / 2], atol=1e-9)
            assert np.isclose(z, CFG.depth_bins[0] + (d + 0.5) * CFG.depth_bins[2])


def brute_force_splat(features, points, cfg):
    B, P, C = features.shape
    D, H, W = cfg.grid_shape
    out = torch.zeros(B, C, H, W, dtype=features.dtype)
    lo, size = cfg.pc_range[:3], cfg.voxel_size
    for b in range(B):
        for p in range(P):
            ix, iy, iz = (math.floor((points[b, p, a].item() - lo[a]) / size[a]) for a in range(3))
            if 0 <= ix < W and 0 <= iy < H and 0 <= iz < D:
                out[b, :, iy, ix] += features[b, p]
    return out


def test_splat_matches_a_brute_force_loop_and_drops_points_outside():
    gen = torch.Generator().manual_seed(0)
    B, P, C = 2, 400, 5
    points = (torch.rand(B, P, 3, generator=gen) * 44 - 22) * torch.tensor([1, 1, 0.2])  # many outside the grid
    points[0, 0] = torch.tensor([CFG.pc_range[0] - 1e-4, 0.0, 0.0])  # just below x_min: dropped, not cell 0
    features = torch.randn(B, P, C, generator=gen)
    out = uw.splat(features, points, CFG)
    ref = brute_force_splat(features, points, CFG)
    assert out.shape == (B, C, CFG.grid_shape[1], CFG.grid_shape[2])
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    assert ref.abs().sum() > 0 and (out.abs().sum() < features.abs().sum())  # some points were dropped


def test_a_feature_at_a_known_point_lands_in_its_bev_cell():
    features = torch.zeros(1, 2, 3)
    features[0, 0] = torch.tensor([1.0, 2.0, 3.0])
    points = torch.tensor([[[5.3, -2.7, 1.0], [100.0, 0.0, 0.0]]])
    out = uw.splat(features, points, CFG)
    ix = math.floor((5.3 - CFG.pc_range[0]) / CFG.voxel_size[0])
    iy = math.floor((-2.7 - CFG.pc_range[1]) / CFG.voxel_size[1])
    assert torch.equal(out[0, :, iy, ix], torch.tensor([1.0, 2.0, 3.0]))
    assert out.sum() == 6.0


def test_splat_and_focal_loss_pass_gradcheck():
    gen = torch.Generator().manual_seed(1)
    feats = torch.randn(1, 30, 2, dtype=torch.float64, generator=gen, requires_grad=True)
    points = torch.rand(1, 30, 3, dtype=torch.float64, generator=gen) * 8 - 4
    assert torch.autograd.gradcheck(lambda f: uw.splat(f, points, CFG), (feats,))
    logits = torch.randn(2, 3, 4, dtype=torch.float64, generator=gen, requires_grad=True)
    targets = torch.rand(2, 3, 4, generator=gen) > 0.7
    assert torch.autograd.gradcheck(lambda x: uw.focal_loss(x, targets), (logits,))


def focal_by_hand(logits, targets, alpha, gamma):
    p = torch.sigmoid(logits.double())
    t = targets.double()
    pt = torch.where(t > 0, p, 1 - p)
    at = torch.where(t > 0, torch.full_like(p, alpha), torch.full_like(p, 1 - alpha))
    return (-at * (1 - pt) ** gamma * torch.log(pt)).mean()


def test_focal_loss_matches_the_formula_and_reduces_to_weighted_bce():
    gen = torch.Generator().manual_seed(2)
    logits = torch.randn(2, 4, 8, 6, 6, generator=gen) * 3
    targets = torch.rand(2, 4, 8, 6, 6, generator=gen) > 0.8
    for alpha, gamma in [(0.25, 2.0), (0.5, 1.0), (0.9, 0.5)]:
        torch.testing.assert_close(
            uw.focal_loss(logits, targets, alpha, gamma).double(),
            focal_by_hand(logits, targets, alpha, gamma),
            rtol=1e-5,
            atol=1e-7,
        )
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, targets.float(), reduction="none")
    weights = torch.where(targets, 0.25, 0.75)
    torch.testing.assert_close(uw.focal_loss(logits, targets, 0.25, 0.0), (weights * bce).mean())


def test_focal_loss_is_finite_for_huge_logits_and_rejects_the_papers_typo():
    logits = torch.tensor([100.0, -100.0, 100.0, -100.0], requires_grad=True)
    targets = torch.tensor([1, 0, 0, 1])
    loss = uw.focal_loss(logits, targets)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(logits.grad).all()
    assert loss.item() == pytest.approx((0.75 * 100 + 0.25 * 100) / 4, rel=1e-4)  # the two wrong ones, (1 - p_t)^2 = 1
    with pytest.raises(ValueError, match="typo"):
        uw.Config(focal_alpha=2.0, focal_gamma=0.25)
    with pytest.raises(ValueError, match="focal_gamma"):
        uw.Config(focal_gamma=-1.0)
    # with the printed alpha = 2 an empty voxel weighs 1 - alpha = -1: the loss of a confident "empty" is negative
    empty, label = torch.tensor([-5.0]), torch.tensor([0])
    typo = uw.focal_loss(empty, label, 2.0, 0.25).item()
    assert typo < 0 and typo == pytest.approx(focal_by_hand(empty, label, 2.0, 0.25).item(), rel=1e-5)


def test_model_runs_forward_and_backward_on_rendered_frames():
    b = batch_of_frames(2)
    model = uw.UniWorld(CFG)
    logits = model(b)
    assert logits.shape == (2, 1 + CFG.future_frames, *CFG.grid_shape)
    target = torch.zeros_like(logits, dtype=torch.bool)
    uw.focal_loss(logits, target).backward()
    grads = [p.grad for p in model.encoder.image_encoder.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads) and any(g.abs().sum() > 0 for g in grads)


def test_model_rejects_wrong_shapes_with_a_clear_message():
    b = batch_of_frames(1)
    model = uw.UniWorld(CFG)
    with pytest.raises(ValueError, match=r"images: expected shape \(B, 2, 6, 3, 36, 64\), got \(1, 2, 6, 3, 32, 64\)"):
        model(dict(b, images=b["images"][..., :32, :]))
    with pytest.raises(ValueError, match="cam2ego"):
        model(dict(b, cam2ego=b["cam2ego"][:, :5]))
    with pytest.raises(ValueError, match=r"past2now: expected shape \(B, 1, 4, 4\)"):
        model(dict(b, past2now=b["past2now"][:, :, :3]))
    with pytest.raises(ValueError, match="history_frames = 2 needs 3"):
        uw.UniWorld(uw.Config(history_frames=2))(b)
    with pytest.raises(ValueError, match="rigid"):
        model(dict(b, past2now=b["past2now"] * 2))


def test_bad_config_values_raise_with_the_field_name():
    for kw, match in [
        (dict(voxel_size=(0.0, 1.0, 0.5)), "voxel_size"),
        (dict(voxel_size=(0.7, 1.0, 0.5)), "whole voxels"),
        (dict(future_frames=-1), "future_frames"),
        (dict(fused_keyframes=2), "odd"),
        (dict(image_size=(35, 64)), "divisible"),
        (dict(depth_bins=(1.0, 25.0, 0.7)), "whole number of steps"),
        (dict(camera_fov=180.0), "camera_fov"),
        (dict(pc_range=(1, 0, 0, 0, 1, 1)), "pc_range"),
        (dict(label_fraction=0.0), "label_fraction"),
        (dict(batch_size=0), "batch_size"),
        (dict(focal_alpha=2.0), "typo"),
    ]:
        with pytest.raises(ValueError, match=match):
            uw.Config(**kw)


def cumsum_splat(features, points, cfg):
    """The original LSS "cumsum trick", written out as a second, independent splat: sort the points by cell,
    take the running sum of their features, keep each cell's last sum and subtract the previous cell's."""
    B, P, C = features.shape
    _, H, W = cfg.grid_shape
    ix, iy, iz = (torch.floor((points[..., a] - cfg.pc_range[a]) / cfg.voxel_size[a]).long() for a in range(3))
    keep = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H) & (iz >= 0) & (iz < cfg.grid_shape[0])
    cell = ((torch.arange(B)[:, None] * H + iy) * W + ix)[keep]
    ranks, order = cell.sort()
    x = features[keep][order].double().cumsum(0)
    last = torch.ones_like(ranks, dtype=torch.bool)
    last[:-1] = ranks[1:] != ranks[:-1]
    x, ranks = x[last], ranks[last]
    x = torch.cat([x[:1], x[1:] - x[:-1]])
    out = torch.zeros(B * H * W, C, dtype=torch.float64).index_copy_(0, ranks, x)
    return out.view(B, H, W, C).permute(0, 3, 1, 2)


def test_splat_agrees_with_the_cumsum_trick_on_frustum_points():
    b = batch_of_frames(2)
    points = uw.frustum_points(CFG, b["intrinsics"].double(), b["cam2ego"].double()).reshape(2, -1, 3)
    features = torch.randn(*points.shape[:2], 4, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    out = uw.splat(features, points, CFG)
    assert out.abs().sum() > 0
    torch.testing.assert_close(out, cumsum_splat(features, points, CFG))


def test_splat_and_frustum_points_name_the_bad_shape():
    with pytest.raises(ValueError, match=r"points \(B, P, 3\).*got features \(2, 10, 4\) and points \(2, 10, 2\)"):
        uw.splat(torch.zeros(2, 10, 4), torch.zeros(2, 10, 2), CFG)
    with pytest.raises(ValueError, match=r"same B and P; got features \(2, 10, 4\) and points \(1, 10, 3\)"):
        uw.splat(torch.zeros(2, 10, 4), torch.zeros(1, 10, 3), CFG)
    with pytest.raises(ValueError, match=r"intrinsics \(\.\.\., N, 3, 3\).*got \(6, 3, 3\) and \(5, 4, 4\)"):
        uw.frustum_points(CFG, torch.eye(3).expand(6, 3, 3), torch.eye(4).expand(5, 4, 4))


def test_lift_splat_matches_a_loop_over_cameras_bins_and_cells():
    # Dd = 5 bins, C = 3 channels, so swapped axes cannot fit by accident
    cfg = uw.Config(depth_bins=(2.0, 12.0, 2.0), context_channels=3)
    b = batch_of_frames(1, cfg)
    gen = torch.Generator().manual_seed(4)
    h, w = cfg.feature_size
    depth_logits = torch.randn(1, 6, 5, h, w, generator=gen, dtype=torch.float64)
    context = torch.randn(1, 6, 3, h, w, generator=gen, dtype=torch.float64)
    intrinsics, cam2ego = b["intrinsics"].double(), b["cam2ego"].double()
    bev = uw.lift_splat(depth_logits, context, intrinsics, cam2ego, cfg)
    ref = torch.zeros_like(bev)
    K, c2e = intrinsics[0].numpy(), cam2ego[0].numpy()
    for n in range(6):
        prob = torch.softmax(depth_logits[0, n], 0)
        for d in range(5):
            depth = 2.0 + (d + 0.5) * 2.0
            for i in range(h):
                for j in range(w):
                    u, v = uw.FEATURE_STRIDE * j + 1.5, uw.FEATURE_STRIDE * i + 1.5  # the cell's pixel centre
                    p = c2e[n, :3, :3] @ (np.linalg.inv(K[n]) @ [u, v, 1.0] * depth) + c2e[n, :3, 3]
                    ix, iy, iz = (math.floor((p[a] - cfg.pc_range[a]) / cfg.voxel_size[a]) for a in range(3))
                    if 0 <= ix < 32 and 0 <= iy < 32 and 0 <= iz < 8:
                        ref[0, :, iy, ix] += prob[d, i, j] * context[0, n, :, i, j]
    assert bev.shape == (1, 3, 32, 32) and ref.abs().sum() > 0
    torch.testing.assert_close(bev, ref)


def test_channels_become_heights_as_c_prime_times_d():
    # C' = 3 channels per height and D = 8 heights: BEV channel c * D + z must be feature c at height z
    cfg = uw.Config(decoder_channels=3)
    D = cfg.grid_shape[0]
    decoder = uw.OccupancyDecoder(cfg)
    seen = {}
    decoder.convs[0][0].register_forward_hook(lambda module, inputs, output: seen.update(x=inputs[0]))
    bev = torch.arange(cfg.bev_channels, dtype=torch.float32)[None, :, None, None].expand(1, -1, 4, 4)
    assert decoder(bev).shape == (1, 1 + cfg.future_frames, D, 4, 4)
    c, z = torch.meshgrid(torch.arange(3), torch.arange(D), indexing="ij")
    torch.testing.assert_close(seen["x"][0, :, :, 0, 0], (c * D + z).float())
    # and the semantic head's K * D channels: class k at height z is channel k * D + z
    out = torch.arange(len(uw.CLASSES) * D, dtype=torch.float32)[None, :, None, None].expand(2, -1, 3, 3)
    k, z = torch.meshgrid(torch.arange(len(uw.CLASSES)), torch.arange(D), indexing="ij")
    torch.testing.assert_close(uw.semantic_logits(out)[1, :, :, 2, 2], (k * D + z).float())


def test_pretraining_overfits_one_fixed_batch():
    cfg = dataclasses.replace(CFG, depth_weight=0.0)  # the focal loss of Eq. 1 alone
    data = uw.scene_samples(cfg, 5, uw.pretraining_labels(cfg, "4d"))
    one = {k: v[:2] for k, v in data.items()}  # two samples, the batch size: every step sees the same batch
    _, history = uw.pretrain(cfg, one, steps=100, log_every=0)
    # the best any constant probability can do on these targets, a grid search over p written out
    occ = torch.tensor(one["occupancy"])
    constant = min(
        uw.focal_loss(torch.full(occ.shape, math.log(p / (1 - p))), occ).item() for p in np.arange(1, 100) / 100
    )
    assert np.mean(history[-5:]) < 0.5 * constant and np.mean(history[-5:]) < 0.2 * history[0], (constant, history[-5:])


def test_frames_1_supervises_only_the_current_frame(monkeypatch):
    seen = []

    def spy(logits, targets, alpha, gamma):
        seen.append((logits.shape, targets.shape))
        return logits.mean()

    monkeypatch.setattr(uw, "focal_loss", spy)
    data = uw.scene_samples(uw.Config(keyframes_per_scene=2), 5, uw.pretraining_labels(CFG, "3d"))
    uw.pretrain(CFG, data, steps=1, objective="3d", log_every=0)
    assert seen == [(torch.Size([2, 1, *CFG.grid_shape]), torch.Size([2, 1, *CFG.grid_shape]))]


class Fixed(torch.nn.Module):
    """A stand-in model whose output is given: for tests of what is computed from a model's output."""

    def __init__(self, logits):
        super().__init__()
        self.logits, self.task, self.cfg, self.dummy = logits, None, CFG, torch.nn.Parameter(torch.zeros(1))

    def forward(self, batch):
        return self.logits[: len(batch["images"])]  # predict() asks in batches of 8 at most, here one batch


def inputs_of(n):
    """Placeholder model inputs for n samples, for tests with a stand-in model that ignores them."""
    return dict(
        images=np.zeros((n, 2, 6, 3, 36, 64), np.uint8),
        intrinsics=np.zeros((n, 6, 3, 3), np.float32),
        cam2ego=np.zeros((n, 6, 4, 4), np.float32),
        past2now=np.zeros((n, 1, 4, 4), np.float32),
        boxes=np.full((n, uw.MAX_BOXES, 9), np.nan, np.float32),  # no vehicle: the oracle is the present held still
    )


def test_fit_thresholds_picks_the_best_iou_threshold_and_3d_is_held_still():
    rng = np.random.default_rng(0)
    occupancy = rng.random((4, 4, 8, 6, 6)) > 0.7
    logits = torch.tensor(np.where(occupancy, 1.0, -1.0) + rng.normal(0, 1.2, occupancy.shape), dtype=torch.float32)
    data = dict(inputs_of(4), occupancy=occupancy, moving=occupancy)
    thresholds = uw.fit_thresholds(Fixed(logits), data, "cpu")
    prob = torch.sigmoid(logits).numpy()
    for k in range(4):  # a loop over the same grid of thresholds, written out
        scores = {}
        for th in np.arange(0.05, 0.95, 0.05):
            pred = prob[:, k] > th
            scores[th] = (pred & occupancy[:, k]).sum() / (pred | occupancy[:, k]).sum()
        assert thresholds[k] == pytest.approx(max(scores, key=scores.get))
    # a 3D model (frames = 1) has no future: every horizon is scored with its current prediction, held still
    metrics, _, _ = uw.evaluate_pretraining(Fixed(logits), data, data, "cpu", "3d")
    assert "forecast" not in metrics
    pred = prob[:, 0] > thresholds[0]
    for k in range(4):
        expected = (pred & occupancy[:, k]).sum() / (pred | occupancy[:, k]).sum()
        assert metrics["held still"]["iou"][k] == pytest.approx(expected)


def test_a_forecast_and_its_own_present_held_still_on_a_hand_made_case():
    # a row of four voxels: a car fills the first two now and moves one voxel on by +0.5 s
    occupancy = np.array([[1, 1, 0, 0], [0, 1, 1, 0]], bool)[None, :, None, None]  # (S, T, D, H, W) = (1, 2, 1, 1, 4)
    prob = np.array([[0.93, 0.83, 0.12, 0.07], [0.07, 0.88, 0.91, 0.12]])[None, :, None, None]  # it sees and moves
    logits = torch.logit(torch.tensor(prob, dtype=torch.float32))
    data = dict(inputs_of(1), occupancy=occupancy, moving=np.ones_like(occupancy))
    metrics, _, thresholds = uw.evaluate_pretraining(Fixed(logits), data, data, "cpu", "4d")
    assert 0.12 < thresholds[0] < 0.83 and 0.12 < thresholds[1] < 0.88  # both separate the voxels perfectly
    assert metrics["forecast"]["iou"] == pytest.approx([1.0, 1.0])
    assert metrics["held still"]["iou"] == pytest.approx([1.0, 1 / 3])  # [1, 1, 0, 0] against [0, 1, 1, 0]
    assert metrics[uw.STATIC]["iou"] == pytest.approx([1.0, 1 / 3])  # the true present copied: the same here
    assert metrics[uw.FULL]["iou"] == pytest.approx([0.5, 0.5])


def test_class_weights_are_inverse_square_roots_of_the_counts():
    semantic = np.repeat(np.arange(7), [899, 99, 24, 0, 8, 3, 15])  # class counts; terrain absent
    expected = [math.sqrt(900 / (count + 1)) for count in (899, 99, 24, 0, 8, 3, 15)]  # +1: absent classes stay finite
    np.testing.assert_allclose(uw.class_weights(semantic).numpy(), expected, rtol=1e-6)


def test_tied_scores_are_matched_in_the_order_of_nuscenes_devkit():
    # one true box in sample 0; two predictions of score 0.6, at x = 0.1 in sample 0 and at x = 0 in sample 1 (no
    # box there). The devkit sorts (score, index) pairs descending, so the later one (sample 1, an FP) goes first:
    # precision 0 at recall 0, then 1/2 at recall 1, i.e. 0.5 r; AP = mean over r = 0.11 .. 1 of max(0, 0.5 r - 0.1)
    # / 0.9 = (0.5 * (0.21 + ... + 1.00) - 80 * 0.1) / 90 / 0.9 = 0.2 (uniworld once gave 0.994, the devkit 0.200)
    gts = [np.array([[0.0, 0, 0, 4.5, 1.9, 1.6, 0, 0, 0]]), np.zeros((0, 9))]
    preds = [np.array([[0.1, 0, 0, 4.5, 1.9, 1.6, 0, 0, 0, 0.6]]), np.array([[0.0, 0, 0, 4.5, 1.9, 1.6, 0, 0, 0, 0.6]])]
    tp, _, _ = uw.match_boxes(preds, gts, 2.0)
    assert list(tp) == [False, True]
    m = uw.detection_metrics(preds, gts)
    assert m["map"] == pytest.approx(0.2) and m["mATE"] == pytest.approx(0.1)  # the TP's 0.1 m at every recall


def test_tp_errors_as_nuscenes_computes_them():
    # two true boxes, two TPs: scores 0.9 (errors: 0.5 m, scale 0.5, yaw 0.5, velocity 5 m/s) and 0.8 (1.0 m, 0,
    # 2 pi - 6 rad, 1 m/s). Recall 0.5 at score 0.9, 1 at 0.8. nuScenes reads each error's running mean (e1, then
    # m = (e1 + e2) / 2) at the 101 recall points through the score reached there: e1 up to recall 0.5, then
    # linearly towards m; averaged over r = 0.11 .. 1.00 that is e1 + (m - e1) * 25.5 / 90.
    gts = [np.array([[0.0, 0, 0, 4, 2, 1.5, 0, 0, 0], [10.0, 0, 0, 4, 2, 1.5, -3.0, 0, 0]])]
    preds = [np.array([[0.3, 0.4, 0, 4, 2, 3.0, 0.5, 3, 4, 0.9], [11.0, 0, 0, 4, 2, 1.5, 3.0, 1, 0, 0.8]])]
    m = uw.detection_metrics(preds, gts)
    w = 25.5 / 90
    for name, e1, e2 in [("mATE", 0.5, 1.0), ("mASE", 0.5, 0.0), ("mAOE", 0.5, 2 * math.pi - 6), ("mAVE", 5.0, 1.0)]:
        assert m[name] == pytest.approx(e1 + ((e1 + e2) / 2 - e1) * w), name
    # AP: 0 at 0.5 m (0.5 is not < 0.5); at 1 m a TP then an FP at recall 0.5: (39 * 0.9 + 0.4) / 90 / 0.9; 1 above
    assert m["ap"] == pytest.approx({"0.5": 0.0, "1.0": 35.5 / 81, "2.0": 1.0, "4.0": 1.0})
    tp_scores = [1 - m["mATE"], 1 - m["mASE"], 1 - m["mAOE"], 0.0]  # mAVE > 1 counts as 1
    assert m["nds"] == pytest.approx((5 * m["map"] + sum(tp_scores)) / 9)
    # a recall that never passes 10%: 1 TP of 11 boxes gives AP 0 and every TP error 1, as nuScenes' calc_tp
    gts = [np.array([[3.0 * i, 0, 0, 4, 2, 1.5, 0, 0, 0] for i in range(11)])]
    low = uw.detection_metrics([np.array([[0.2, 0, 0, 4, 2, 1.5, 0, 0, 0, 0.7]])], gts)
    assert low["map"] == 0 and all(low[k] == 1.0 for k in ("mATE", "mASE", "mAOE", "mAVE")) and low["nds"] == 0


def yaw_pose(yaw, x, y):
    pose = np.eye(4)
    pose[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    pose[:2, 3] = x, y
    return pose


def cell_of(p, cfg=CFG):
    return math.floor((p[1] - cfg.pc_range[1]) / cfg.voxel_size[1]), math.floor(
        (p[0] - cfg.pc_range[0]) / cfg.voxel_size[0]
    )


def test_warp_bev_puts_a_static_point_seen_before_into_its_cell_now():
    # exact case: the ego turns by 90 degrees and moves by whole cells, so cell centres land on cell centres
    past, now = yaw_pose(0.0, 0.0, 0.0), yaw_pose(math.pi / 2, 3.0, -2.0)
    p_world = np.array([5.5, 2.5, 0.5, 1.0])  # a cell centre in the past ego frame (= world)
    feature = torch.zeros(1, 1, 2)
    feature[0, 0] = torch.tensor([1.0, 2.0])
    bev = uw.splat(feature, torch.tensor(p_world[None, None, :3], dtype=torch.float32), CFG)
    past2now = torch.tensor(np.linalg.inv(now) @ past, dtype=torch.float32)[None]
    warped = uw.warp_bev(bev, past2now, CFG)
    p_now = np.linalg.inv(now) @ p_world  # (2.5 - (-2), -(5.5 - 3)) = (4.5, -2.5): a cell centre again
    iy, ix = cell_of(p_now)
    torch.testing.assert_close(warped[0, :, iy, ix], torch.tensor([1.0, 2.0]))
    assert warped.abs().sum() == pytest.approx(3.0)
    # real poses of a scene where the ego drives on and turns: the feature lands in the cell of the point now
    scene = uw.make_scene(CFG, 3)
    for t in (0.5, 1.0, 1.5):
        past, now = uw.ego_pose(scene, t - 0.5), uw.ego_pose(scene, t)
        p_world = now @ [4.3, -6.8, 0.5, 1.0]
        p_past, p_now = np.linalg.inv(past) @ p_world, np.linalg.inv(now) @ p_world
        bev = uw.splat(feature[..., :1], torch.tensor(p_past[None, None, :3], dtype=torch.float32), CFG)
        warped = uw.warp_bev(bev, torch.tensor(np.linalg.inv(now) @ past, dtype=torch.float32)[None], CFG)[0, 0]
        assert np.unravel_index(int(warped.argmax()), warped.shape) == cell_of(p_now)
        assert math.atan2(past2now_of(scene, t)[1, 0], past2now_of(scene, t)[0, 0]) != 0  # the ego did turn


def past2now_of(scene, t):
    return np.linalg.inv(uw.ego_pose(scene, t)) @ uw.ego_pose(scene, t - 0.5)


def test_warp_bev_of_a_linear_field_is_exact_for_any_turn_and_zero_off_the_grid():
    # bilinear sampling reproduces a linear field exactly: the warped value at every current cell centre p is the
    # field at R^T (p - t) in the past frame, wherever that lies at least half a cell inside the past grid
    _, H, W = CFG.grid_shape
    xs = CFG.pc_range[0] + (np.arange(W) + 0.5) * CFG.voxel_size[0]
    ys = CFG.pc_range[1] + (np.arange(H) + 0.5) * CFG.voxel_size[1]
    field = lambda x, y: 0.3 * x - 0.7 * y + 2.0
    bev = torch.tensor(field(xs[None, :], ys[:, None]), dtype=torch.float64)[None, None]  # (1, 1, H, W)
    past2now = yaw_pose(0.4, 2.3, -1.1)
    warped = uw.warp_bev(bev, torch.tensor(past2now)[None], CFG)[0, 0].numpy()
    inv = np.linalg.inv(past2now)
    for iy in range(H):
        for ix in range(W):
            qx, qy, _, _ = inv @ [xs[ix], ys[iy], 0.0, 1.0]
            if xs[0] <= qx <= xs[-1] and ys[0] <= qy <= ys[-1]:
                assert warped[iy, ix] == pytest.approx(field(qx, qy), abs=1e-9)
            elif not (CFG.pc_range[0] - 0.5 < qx < CFG.pc_range[3] + 0.5 and -16.5 < qy < 16.5):
                assert warped[iy, ix] == 0.0  # the past grid does not reach: zeros
    # identity: nothing moves
    torch.testing.assert_close(uw.warp_bev(bev, torch.eye(4, dtype=torch.float64)[None], CFG), bev)
    # a point that the ego has driven past by more than the grid is dropped
    far = torch.zeros(1, 1, H, W)
    far[0, 0, 16, 1] = 1.0  # 14.5 m behind the ego
    assert uw.warp_bev(far, torch.tensor(yaw_pose(0.0, -3.0, 0.0), dtype=torch.float32)[None], CFG).sum() == 0


def test_warp_bev_rejects_bad_shapes_and_transforms():
    bev = torch.zeros(2, 3, 32, 32)
    with pytest.raises(ValueError, match=r"past2now \(B, 4, 4\); got \(2, 3, 32, 32\) and \(1, 4, 4\)"):
        uw.warp_bev(bev, torch.eye(4)[None], CFG)
    sheared = torch.eye(4).repeat(2, 1, 1)
    sheared[:, 0, 1] = 0.5
    with pytest.raises(ValueError, match="rigid"):
        uw.warp_bev(bev, sheared, CFG)


def test_samples_carry_the_past_keyframes_and_past2now_from_the_poses():
    cfg = uw.Config(keyframes_per_scene=2, history_frames=2)
    data = uw.scene_samples(cfg, 4, labels=())
    scene = uw.make_scene(cfg, 4)
    assert data["images"].shape == (2, 3, 6, 3, *cfg.image_size) and data["past2now"].shape == (2, 2, 4, 4)
    for kf in range(2):
        for j, past in enumerate((kf - 2, kf - 1)):  # oldest first, then the current keyframe last
            frame = uw.render_frame(scene, past, cfg, lidar=False)
            np.testing.assert_array_equal(data["images"][kf, j], np.round(frame["images"] * 255).astype(np.uint8))
            # a point of the past ego frame, through the world, into the ego frame of kf
            p = np.array([3.0, -2.0, 1.0, 1.0])
            expected = np.linalg.inv(uw.ego_pose(scene, kf * 0.5)) @ (uw.ego_pose(scene, past * 0.5) @ p)
            np.testing.assert_allclose(data["past2now"][kf, j] @ p, expected, atol=1e-5)
        current = uw.render_frame(scene, kf, cfg, lidar=False)["images"]
        np.testing.assert_array_equal(data["images"][kf, -1], np.round(current * 255).astype(np.uint8))


def test_the_blind_model_sees_nothing_and_history_weights_transfer():
    b = batch_of_frames(2)
    blind = uw.UniWorld(uw.Config(blind=True)).eval()
    with torch.no_grad():
        torch.testing.assert_close(blind(b), blind(dict(b, images=torch.rand_like(b["images"]))))
    # every weight under encoder. of a pre-trained temporal model loads into a fresh downstream model
    state = uw.encoder_state(uw.UniWorld(CFG))
    downstream = uw.UniWorld(CFG, "detection")
    uw.load_state(downstream.encoder, state, "encoder")
    assert set(state) == set(downstream.encoder.state_dict())


def test_streets_and_traffic_vary_and_a_lane_does_not_give_the_speed():
    lanes, widths, parking, ego_lanes, within_lane_spread, stopped = set(), [], set(), set(), [], []
    for seed in range(12):
        scene = uw.make_scene(CFG, seed)
        lanes.add(scene.lanes)
        widths.append(scene.lane_width)
        parking.update(np.round(np.array(scene.road_edge) - scene.lanes * scene.lane_width, 3))
        ego_lanes.add(round(-scene.ego_lane / scene.lane_width - 0.5))
        s, l = uw.world_to_road(scene, scene.box_center[:, :2])
        speed = np.linalg.norm(scene.box_velocity, axis=1)
        for lane in range(scene.lanes):
            for side in (-1, 1):
                cars = (scene.box_class == uw.VEHICLE) & np.isclose(l, side * (lane + 0.5) * scene.lane_width)
                within_lane_spread.append(np.ptp(speed[cars]))
                stopped.append(np.mean(speed[cars] == 0))
                along = scene.box_velocity[cars] @ [math.cos(scene.road_yaw), math.sin(scene.road_yaw)]
                assert np.all(along * side <= 1e-9)  # right-hand traffic: l < 0 drives towards +s
    assert lanes == {1, 2, 3} and min(widths) >= 3.0 and max(widths) <= 3.75 and max(widths) - min(widths) > 0.3
    assert parking == {0.0, uw.PARKING_WIDTH} and len(ego_lanes) >= 2
    assert np.median(within_lane_spread) > 5.0  # the cars of one lane drive at very different speeds
    assert 0.1 < np.mean(stopped) < 0.35  # and about a fifth of them stand still in traffic


def test_cars_of_a_lane_never_overlap_nor_the_ego():
    for seed in range(8):
        scene = uw.make_scene(CFG, seed)
        s, l = uw.world_to_road(scene, scene.box_center[:, :2])
        v = scene.box_velocity @ [math.cos(scene.road_yaw), math.sin(scene.road_yaw)]
        vehicle = scene.box_class == uw.VEHICLE
        for t in np.arange(-2.0, 5.5, 0.05):  # from before the first past frame to after the last future keyframe
            for lane in np.unique(np.round(l[vehicle], 6)):
                at = np.sort(s[vehicle & np.isclose(l, lane)] + v[vehicle & np.isclose(l, lane)] * t)
                if np.isclose(lane, scene.ego_lane):
                    at = np.sort(np.append(at, scene.ego_speed * t))  # the ego is a car of its lane too
                assert np.all(np.diff(at) >= uw.CAR_SIZE[0]), (seed, t, lane)


def test_motion_labels_follow_a_hand_placed_car():
    # a car driving at 6 m/s along +x from (5, -4): at horizon k its footprint is its box moved by 6 * 0.5 * k m
    scene = one_box_scene(center=(5.0, -4.0, 0.8), half=(2.25, 0.95, 0.8), velocity=(6.0, 0.0), cls=uw.VEHICLE)
    ids = uw.vehicle_footprints(scene, 0, CFG)
    assert ids.shape == (1 + CFG.future_frames, 32, 32) and ids.dtype == np.int16
    cells = uw.voxel_centers(CFG)[0, ..., :2]  # (H, W, 2) as (x, y)
    for k in range(1 + CFG.future_frames):
        x = 5.0 + 6.0 * CFG.keyframe_dt * k
        inside = (cells[..., 0] >= x - 2.25) & (cells[..., 0] < x + 2.25) & (np.abs(cells[..., 1] + 4.0) < 0.95)
        np.testing.assert_array_equal(ids[k], np.where(inside, 1, 0))  # id 1: box 0, the same at every horizon
    assert ids[0].sum() == 4 * 2 and ids[3].sum() == 4 * 2  # 4.5 m x 1.9 m covers 4 x 2 cell centres


def test_motion_metrics_match_cases_worked_out_by_hand():
    true = np.zeros((1, 2, 4, 4), np.int16)
    true[0, :, 0, :2] = 5  # one vehicle, two cells, in both frames
    true[0, :, 3, :] = 7  # another, four cells
    perfect = uw.motion_metrics(true, true)
    assert perfect["iou"] == [1.0, 1.0] and perfect["vpq"] == pytest.approx(1.0)
    empty = uw.motion_metrics(np.zeros_like(true), true)
    assert empty["iou"] == [0.0, 0.0] and empty["vpq"] == 0.0
    # the ids are arbitrary, but they must stay the same: vehicle 7 is predicted as 2, then as 3 in frame 1
    pred = np.where(true == 5, 1, np.where(true == 7, 2, 0)).astype(np.int16)
    pred[0, 1][true[0, 1] == 7] = 3
    switched = uw.motion_metrics(pred, true)
    # frame 0: two TPs (IoU 1); frame 1: vehicle 5 a TP, vehicle 7 an identity switch (1 FP + 1 FN)
    assert switched["iou"] == [1.0, 1.0] and switched["vpq"] == pytest.approx(3 / (3 + 0.5 + 0.5))
    # vehicle 7 predicted on 3 of its 4 cells (IoU 0.75 > 0.5: matched), vehicle 5 missed, one false vehicle
    pred = np.where(true == 7, 9, 0).astype(np.int16)
    pred[0, :, 3, 0] = 0
    pred[0, :, 1, 1] = 4
    partial = uw.motion_metrics(pred, true)
    assert partial["iou"] == pytest.approx([3 / 7, 3 / 7])  # 3 + 1 predicted cells, 6 true ones, 3 in common
    assert partial["vpq"] == pytest.approx(2 * 0.75 / (2 + 2 / 2 + 2 / 2))  # per frame 1 TP, 1 FP, 1 FN
    with pytest.raises(ValueError, match="two"):
        uw.motion_metrics(true[0], true[0])


def test_motion_decoding_recovers_planted_instances():
    scene = uw.make_scene(CFG, 2)
    true = uw.vehicle_footprints(scene, 1, CFG)[None].astype(np.int64)  # (1, T, H, W)
    present = np.isin(true, true[0, 0][true[0, 0] > 0])  # vehicles there now can be linked; later arrivals cannot
    assert present.sum() > 20 and (true[~present] > 0).sum() < present.sum()
    true = np.where(present, true, 0)
    occupied, heat, offset, _ = uw.motion_targets(true)
    T = true.shape[1]
    out = torch.zeros(1, 3 * T + 1, 32, 32)
    out[:, :T] = torch.where(torch.tensor(occupied), 10.0, -10.0)
    out[:, T] = torch.logit(torch.tensor(heat * 0.98).clamp(1e-4, 0.98))
    out[:, T + 1 :] = torch.tensor(offset).flatten(1, 2)
    decoded = uw.decode_motion(out)
    assert uw.motion_metrics(decoded, true) == {"iou": [1.0] * T, "vpq": pytest.approx(1.0)}


def test_depth_targets_are_the_nearest_lidar_return_of_each_cell():
    cfg = uw.Config(keyframes_per_scene=1)
    scene = uw.make_scene(cfg, 3)
    frame = uw.render_frame(scene, 0, cfg)
    points = frame["lidar"].astype(float)
    targets = uw.depth_targets(points, frame["intrinsics"], frame["cam2ego"], cfg)
    assert targets.shape == (6, *cfg.feature_size) and targets.dtype == np.int8
    agree, checked = 0, 0
    for cam in range(6):
        K, c2e = frame["intrinsics"][cam].astype(float), frame["cam2ego"][cam].astype(float)
        nearest = {}  # a loop over the points: (row, column) of the feature cell -> the nearest return's depth
        for p in points:
            u, v, z = project(p, K, c2e)
            i, j = math.floor((v + 0.5) / uw.FEATURE_STRIDE), math.floor((u + 0.5) / uw.FEATURE_STRIDE)
            if z > 1e-3 and 0 <= i < targets.shape[1] and 0 <= j < targets.shape[2]:
                nearest[i, j] = min(nearest.get((i, j), np.inf), z)
                if nearest[i, j] == z and round(v) in range(36) and round(u) in range(64):  # and its pixel's depth
                    checked += 1
                    agree += abs(frame["depth"][cam, round(v), round(u)] - z) < 0.05 * z
        expected = np.full(targets.shape[1:], -1)
        for (i, j), z in nearest.items():
            expected[i, j] = math.floor(z - 1.0) if 1.0 <= z < 25.0 else -1
        np.testing.assert_array_equal(targets[cam], expected)
    assert (targets >= 0).mean() > 0.3 and (targets < 0).any() and agree > 0.8 * checked
    # a cell without a return contributes nothing to the loss
    logits = torch.randn(2, cfg.num_depth_bins, 3, 3, generator=torch.Generator().manual_seed(0))
    target = torch.full((2, 3, 3), -1)
    target[0, 1, 2], target[1, 0, 0] = 4, 17
    by_hand = -(torch.log_softmax(logits[0, :, 1, 2], 0)[4] + torch.log_softmax(logits[1, :, 0, 0], 0)[17]) / 2
    torch.testing.assert_close(uw.depth_loss(logits, target), by_hand)
    changed = logits.clone()
    changed[:, :, 2, 2] += 5.0  # a cell without a return
    torch.testing.assert_close(uw.depth_loss(changed, target), by_hand)


def test_labels_with_moving_cars_moved_do_not_smear():
    scene = empty_scene(
        box_center=np.array([[0.0, -4.0, 0.8]]),
        box_half=np.array([[2.25, 0.95, 0.8]]),
        box_yaw=np.zeros(1),
        box_velocity=np.array([[6.0, 0.0]]),
        box_color=np.ones((1, 3)),
        box_class=np.array([uw.VEHICLE]),
    )
    for move_cars, spread in ((False, (8.0, 10.6)), (True, (3.0, 4.5 + 1e-6))):
        pts = uw.fuse_lidar(scene, 1, uw.Config(move_cars=move_cars), num_keyframes=3)
        car = pts[(pts[:, 2] > 1e-3) & (pts[:, 1] < -2)]
        assert spread[0] < np.ptp(car[:, 0]) <= spread[1], move_cars  # 6 m/s over 1 s, or the car's 4.5 m alone
        if move_cars:  # every point lies on the car's box where it is at keyframe 1
            assert np.all(np.abs(car[:, 0] - 6.0 * CFG.keyframe_dt) <= 2.25 + 1e-6)


def test_pretraining_in_turn_starts_from_the_last_encoder_and_depth_trains_the_image_encoder():
    data = uw.scene_samples(uw.Config(keyframes_per_scene=2), 5, ("occupancy", "lidar_depth"))
    model, history = uw.pretrain(CFG, data, steps=3, objective="depth", log_every=0)
    torch.manual_seed(CFG.seed)
    fresh = uw.UniWorld(CFG)  # the weights pretrain started from
    moved = [k for k, v in model.encoder.state_dict().items() if not torch.equal(v, fresh.encoder.state_dict()[k])]
    assert moved and all(k.startswith("image_encoder.") for k in moved)  # the BEV encoder is not trained
    assert len(history) == 3 and all(np.isfinite(history))
    state = uw.encoder_state(model)
    then = uw.pretrain(CFG, data, steps=0, objective="4d", init=state, log_every=0)[0]
    assert all(torch.equal(v, state[k]) for k, v in uw.encoder_state(then).items())
    with pytest.raises(ValueError, match="objective"):
        uw.pretrain(CFG, data, steps=1, objective="5d")


# ---- labels for evaluation, splits ----------------------------------------------


def test_moving_masks_cover_the_cars_now_and_later_with_a_margin():
    # one car driving at 8 m/s along +x from the ego frame origin, ego standing still
    scene = one_box_scene(center=(0.5, 4.5, 0.8), half=(2.25, 0.95, 0.8), velocity=(8.0, 0.0), cls=uw.VEHICLE)
    masks = uw.moving_masks(scene, 0, CFG)
    centers = uw.voxel_centers(CFG)
    for k in range(1 + CFG.future_frames):
        inside = np.zeros(CFG.grid_shape, bool)
        for tk in {0, k}:
            c = np.array([0.5 + 8.0 * tk * CFG.keyframe_dt, 4.5, 0.8])
            inside |= np.all((centers >= c - [2.25, 0.95, 0.8]) & (centers < c + [2.25, 0.95, 0.8]), -1)
        # widen by MOVING_MARGIN cells in x and y (a brute-force dilation), drop the ground layer
        r = uw.MOVING_MARGIN
        expected = np.zeros_like(inside)
        for z, y, x in zip(*np.nonzero(inside)):
            expected[z, max(0, y - r) : y + r + 1, max(0, x - r) : x + r + 1] = True
        expected[CFG.ground_layer] = False
        np.testing.assert_array_equal(masks[k], expected)


def test_vehicle_boxes_are_in_the_ego_frame():
    scene = uw.make_scene(CFG, 3)
    t = 2
    boxes = uw.vehicle_boxes(scene, t, CFG)
    pose = uw.ego_pose(scene, t * CFG.keyframe_dt)
    world = boxes[:, :3] @ pose[:3, :3].T + pose[:3, 3]
    centers = uw.boxes_at(scene, t * CFG.keyframe_dt)
    for box, w in zip(boxes, world):
        k = np.argmin(np.linalg.norm(centers - w, axis=1))
        assert np.allclose(centers[k], w, atol=1e-9) and scene.box_class[k] == uw.VEHICLE
        ego_yaw = math.atan2(pose[1, 0], pose[0, 0])
        assert abs(math.remainder(box[6] + ego_yaw - scene.box_yaw[k], 2 * math.pi)) < 1e-9  # the angle, not its cos
        assert np.allclose(pose[:2, :2] @ box[7:9], scene.box_velocity[k])  # back to world axes
    assert len(boxes) > 3 and np.all(np.abs(boxes[:, :2]) <= 16)


def test_pools_are_disjoint_and_label_fractions_split_by_scene():
    pools = [set(uw.scene_seeds(CFG, p)) for p in ("pretrain", "labelled", "eval")]
    assert not (pools[0] & pools[1] or pools[0] & pools[2] or pools[1] & pools[2])
    assert len(pools[0]) > len(pools[1]), "more unlabelled scenes than labelled ones"
    data = {"scene": np.repeat(np.arange(8), 3), "x": np.arange(24)}
    part = uw.subset(data, 0.25)
    assert set(part["scene"]) == {0, 1} and len(part["x"]) == 6  # whole scenes, every frame of each


def test_rendering_in_worker_processes_gives_the_same_dataset():
    cfg = dataclasses.replace(CFG, **uw.QUICK)
    seeds = uw.scene_seeds(cfg, "pretrain")
    serial, parallel = (uw.build_dataset(cfg, seeds, ("occupancy", "boxes"), workers) for workers in (0, 2))
    assert sorted(serial) == sorted(parallel)
    for k in serial:
        np.testing.assert_array_equal(serial[k], parallel[k], err_msg=k)


# ---- metrics ----------------------------------------------------------------------


def test_iou_and_semantic_metrics_match_counting_by_hand():
    rng = np.random.default_rng(0)
    pred, target = rng.random((3, 4, 5)) > 0.5, rng.random((3, 4, 5)) > 0.6
    tp, fp, fn = (pred & target).sum(), (pred & ~target).sum(), (~pred & target).sum()
    assert uw.iou(pred, target) == pytest.approx(tp / (tp + fp + fn))
    mask = rng.random((3, 4, 5)) > 0.5
    tp, fp, fn = (pred & target & mask).sum(), (pred & ~target & mask).sum(), (~pred & target & mask).sum()
    assert uw.iou(pred, target, mask) == pytest.approx(tp / (tp + fp + fn))
    sp, st = rng.integers(0, 7, (2, 8, 6, 6)), rng.integers(0, 7, (2, 8, 6, 6))
    m = uw.semantic_metrics(sp, st)
    for k, name in enumerate(uw.CLASSES[1:], start=1):
        inter, union = ((sp == k) & (st == k)).sum(), ((sp == k) | (st == k)).sum()
        assert m["per_class_iou"][name] == pytest.approx(inter / union)
    assert m["miou"] == pytest.approx(np.mean(list(m["per_class_iou"].values())))


def test_miou_leaves_the_empty_class_out():
    # one voxel of each class right, and one empty voxel called road: empty and road both score IoU 1/2
    target = np.array([0, 0, 1, 2, 3, 4, 5, 6])
    pred = np.array([0, 1, 1, 2, 3, 4, 5, 6])
    m = uw.semantic_metrics(pred, target)
    assert list(m["per_class_iou"]) == list(uw.CLASSES[1:])
    assert m["per_class_iou"]["road"] == pytest.approx(0.5) and m["per_class_iou"]["vehicle"] == pytest.approx(1.0)
    assert m["miou"] == pytest.approx((0.5 + 5 * 1.0) / 6)  # with empty averaged in it would be 6 / 7


def test_heatmap_focal_loss_on_a_heatmap_worked_out_by_hand():
    # every logit 0 (p = 1/2) on three cells: a centre (heat 1), a neighbour (heat 1/2) and a far cell (heat 0).
    # centre: (1 - p)^2 log(1/p) = ln 2 / 4; neighbour: (1 - 1/2)^4 p^2 ln 2 = ln 2 / 64; far: p^2 ln 2 = ln 2 / 4
    loss = uw.heatmap_focal_loss(torch.zeros(1, 1, 3), torch.tensor([[[1.0, 0.5, 0.0]]]))
    assert loss.item() == pytest.approx(math.log(2) * (1 / 4 + 1 / 64 + 1 / 4))  # one centre: divided by 1
    two = uw.heatmap_focal_loss(torch.zeros(1, 2, 2), torch.tensor([[[1.0, 0.0], [0.0, 1.0]]]))
    assert two.item() == pytest.approx(math.log(2) * (2 / 4 + 2 / 4) / 2)  # normalised by the two centres


def judge_paired(diffs, metric="miou"):
    """uw.judge on the claim "A beats B", where A scores 0.5 + d and B 0.5 at each seed."""
    a, b = ("semantic", 0.25, "A", metric, None), ("semantic", 0.25, "B", metric, None)
    runs = [{a[:3]: {metric: 0.5 + d}, b[:3]: {metric: 0.5}} for d in diffs]
    return uw.judge([(a, b, "")], runs, uw.Config())[0]


def test_judge_decides_at_two_standard_errors_of_the_paired_differences():
    # d = 0.3, 0.1, 0.2: mean 0.2, std 0.1, s.e. 0.1 / sqrt(3) = 0.058: beyond 2 s.e. (0.115)
    held = judge_paired([0.3, 0.1, 0.2])
    assert held["verdict"] == "holds" and held["se"] == pytest.approx(0.1 / math.sqrt(3))
    assert held["diff"] == pytest.approx(0.2)
    # d = 0.2, 0.0, 0.1: mean 0.1, between 1 and 2 s.e. (0.058 and 0.115): a tie
    assert judge_paired([0.2, 0.0, 0.1])["verdict"] == "tie"
    assert judge_paired([-0.3, -0.1, -0.2])["verdict"] == "fails"
    assert judge_paired([-0.2, 0.0, -0.1])["verdict"] == "tie"
    # mAVE is an error in m/s: A with 0.2 m/s more than B is behind; the difference is stored better-is-positive
    worse = judge_paired([0.3, 0.1, 0.2], metric="mAVE")
    assert worse["verdict"] == "fails" and worse["diff"] == pytest.approx(-0.2)
    one = judge_paired([0.1])  # one seed: no standard error, so no verdict, only which one is ahead
    assert one["se"] is None and one["verdict"] == "ahead"
    assert judge_paired([-0.1])["verdict"] == "behind" and judge_paired([0.0])["verdict"] == "level"


def gt_boxes():
    boxes = np.full((2, uw.MAX_BOXES, 9), np.nan, np.float32)
    boxes[0, :3] = [
        [5, 2, 0.8, 4.5, 1.9, 1.6, 0.1, 3, 0],
        [-6, -4, 0.8, 4.5, 1.9, 1.6, 3.1, -8, 0],
        [10, 7, 0.8, 4.5, 1.9, 1.6, 0.0, 0, 0],
    ]
    boxes[1, :2] = [[0, 5, 0.8, 4.5, 1.9, 1.6, 1.5, 0, 4], [12, -12, 0.8, 4.5, 1.9, 1.6, -0.2, 0, 0]]
    return boxes


def as_predictions(boxes, shift=(0.0, 0.0)):
    out = []
    for i, b in enumerate(boxes):
        b = b[~np.isnan(b[:, 0])].copy()
        b[:, :2] += shift
        out.append(np.concatenate([b, np.linspace(0.9, 0.5, len(b))[:, None] - 0.01 * i], 1))
    return out


def test_ap_of_perfect_none_and_shifted_predictions():
    gts = list(gt_boxes())
    perfect = uw.detection_metrics(as_predictions(gts), gts)
    assert perfect["map"] == pytest.approx(1.0) and perfect["nds"] == pytest.approx(1.0)
    assert perfect["mATE"] == pytest.approx(0) and perfect["mASE"] == pytest.approx(0, abs=1e-6)
    none = uw.detection_metrics([np.zeros((0, 10))] * 2, gts)
    assert none["map"] == 0 and none["mATE"] == 1
    shifted = uw.detection_metrics(as_predictions(gts, (1.5 / math.sqrt(2), 1.5 / math.sqrt(2))), gts)
    assert shifted["ap"] == pytest.approx({"0.5": 0.0, "1.0": 0.0, "2.0": 1.0, "4.0": 1.0})
    assert shifted["map"] == pytest.approx(0.5) and shifted["mATE"] == pytest.approx(1.5)


def test_matching_is_greedy_by_score_as_in_nuscenes():
    gts = [np.array([[0.0, 0, 0, 4, 2, 1.5, 0, 0, 0]])]
    # the higher-scored prediction is farther (1.5 m) but within 2 m, so it takes the box; the nearer one is an FP
    preds = [np.array([[0.0, 0.2, 0, 4, 2, 1.5, 0, 0, 0, 0.8], [1.5, 0, 0, 4, 2, 1.5, 0, 0, 0, 0.9]])]
    tp, scores, pairs = uw.match_boxes(preds, gts, 2.0)
    assert list(scores) == [0.9, 0.8] and list(tp) == [True, False] and pairs[0][0][0] == 1.5
    # nuScenes' AP of (TP, FP) for one box: precision 1 at recalls 0.11 .. 0.99 and 1/2 at recall 1 (np.interp
    # takes the last point of the repeated recall 1), less the minimum precision 0.1, over 90 recall points
    assert uw.average_precision(tp, 1) == pytest.approx((89 * 0.9 + 0.4) / 90 / 0.9)


def test_heatmap_decoding_recovers_planted_peaks():
    cfg = CFG
    boxes = gt_boxes()
    heat, reg, mask = uw.detection_targets(boxes, cfg)
    assert heat.max() == 1.0 and mask.sum() == 5 and (heat[mask] == 1).all()
    out = torch.full((2, 11, cfg.grid_shape[1], cfg.grid_shape[2]), -10.0)
    out[:, 0] = torch.logit(torch.as_tensor(heat * 0.98).clamp(1e-4, 0.98))  # peaks where the boxes are
    out[:, 1:] = torch.as_tensor(reg)
    decoded = uw.decode_boxes(out, cfg, top_k=5)
    for b in range(2):
        truth = boxes[b][~np.isnan(boxes[b][:, 0])]
        found = decoded[b][decoded[b][:, 9] > 0.9]
        assert len(found) == len(truth)
        for box in truth:
            match = found[np.argmin(np.linalg.norm(found[:, :2] - box[:2], axis=1))]
            np.testing.assert_allclose(match[:6], box[:6], atol=1e-4)
            assert np.isclose(math.cos(match[6] - box[6]), 1, atol=1e-5)
            np.testing.assert_allclose(match[7:9], box[7:9], atol=1e-5)


# ---- files, checkpoints and the command line ------------------------------------


def test_data_tiny_is_what_the_code_makes(tmp_path):
    """data_tiny/ was made on one CPU and is checked on any other. Its integer and boolean arrays (the images and
    every label) must be equal: each is decided by a comparison whose margin is far wider than the last bits of
    floating point that differ between CPUs (the next test checks it for the occupancy). Its float arrays are
    compared to well within their stored precision."""
    uw.make_data_tiny(str(tmp_path))
    fresh, committed = uw.load_data_tiny(str(tmp_path)), uw.load_data_tiny()
    assert sorted(fresh) == sorted(committed)
    for k in fresh:
        if fresh[k].dtype.kind == "f":  # depth is float16 (3 decimal digits); the rest float32 or float64
            rtol, atol = (1e-3, 0) if fresh[k].dtype == np.float16 else (1e-6, 1e-5)
            np.testing.assert_allclose(fresh[k], committed[k], rtol=rtol, atol=atol, equal_nan=True, err_msg=k)
        else:
            np.testing.assert_array_equal(fresh[k], committed[k], err_msg=k)
    assert os.path.getsize(os.path.join(HERE, "data_tiny", "scenes.npz")) < 10e6


def test_no_fused_lidar_point_lies_on_a_voxel_boundary():
    """Why the occupancy labels are the same on every CPU: a point within rounding error (~1e-14 m) of a voxel
    boundary could land in either voxel. Every fused point of data_tiny's scenes keeps more than 1e-9 voxels away
    from every boundary (beams along the ego axes, at exactly x = 0 or y = 0, did not)."""
    for seed in uw.TINY_SEEDS:
        scene, cache = uw.make_scene(CFG, seed), {}
        for kf in range(CFG.keyframes_per_scene):
            for k in range(1 + CFG.future_frames):
                points = uw.fuse_lidar(scene, kf + k, CFG, ego_kf=kf, cache=cache)
                f = (points - CFG.pc_range[:3]) / CFG.voxel_size  # in voxels; boundaries at the integers
                near = np.all((f > -1) & (f < np.array(CFG.grid_shape[::-1]) + 1), 1)  # the grid and a voxel around
                assert np.abs(f - np.round(f))[near].min() > 1e-9, (seed, kf, k)


def test_a_missing_or_corrupt_data_tiny_says_how_to_regenerate(tmp_path):
    with pytest.raises(FileNotFoundError, match="--make-data"):
        uw.load_data_tiny(str(tmp_path))
    (tmp_path / "scenes.npz").write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="--make-data"):
        uw.load_data_tiny(str(tmp_path))


def test_files_are_written_whole_or_not_at_all(tmp_path):
    path = str(tmp_path / "results.json")
    uw.write_atomic(path, lambda p: open(p, "w").write("old"))

    def broken(p):
        open(p, "w").write("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        uw.write_atomic(path, broken)
    assert open(path).read() == "old" and os.listdir(tmp_path) == ["results.json"]


def test_a_checkpoint_that_does_not_fit_names_the_mismatch(tmp_path):
    small = uw.Config(image_channels=16)
    path = str(tmp_path / "model.pt")
    uw.save_checkpoint(uw.UniWorld(small), small, path)
    assert set(uw.load_checkpoint(path, small).state_dict()) == set(uw.UniWorld(small).state_dict())
    with pytest.raises(ValueError, match=r"mismatch for encoder\.image_encoder\.trunk\.0\.0\.weight: .*\[8, 3, 3, 3\]"):
        uw.load_checkpoint(path, CFG)
    with pytest.raises(
        ValueError, match=r"encoder checkpoint does not fit(.|\n)*Unexpected key\(s\) in state_dict: \"nonsense\""
    ):
        uw.finetune(CFG, {}, init={"nonsense": torch.zeros(1)})


def test_a_file_that_is_not_a_checkpoint_says_so(tmp_path):
    plain = tmp_path / "plain.pt"
    torch.save(uw.UniWorld(CFG).state_dict(), plain)  # a bare state dict, not save_checkpoint's file
    with pytest.raises(ValueError, match=r"not a checkpoint written by save_checkpoint.*encoder\.bev_encoder"):
        uw.load_checkpoint(str(plain), CFG)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="not a file torch.load can read"):
        uw.load_checkpoint(str(junk), CFG)
    torch.save([1, 2, 3], tmp_path / "list.pt")
    with pytest.raises(ValueError, match="it holds list"):
        uw.load_checkpoint(str(tmp_path / "list.pt"), CFG)


def run_cli(*args, cwd):
    return subprocess.run(
        [sys.executable, os.path.join(HERE, "uniworld.py"), *args], cwd=cwd, capture_output=True, text=True, timeout=600
    )


def check_claims(res, stdout):
    """Every claim's verdict follows from its own numbers, and is printed as it is stored."""
    assert res["claims"]
    for c in res["claims"]:
        if c["se"] is None:  # one seed: only which one is ahead
            assert c["verdict"] == ("ahead" if c["diff"] > 0 else "behind" if c["diff"] < 0 else "level"), c
        else:
            expected = "holds" if c["diff"] > 2 * c["se"] else "fails" if c["diff"] < -2 * c["se"] else "tie"
            assert c["verdict"] == expected, c
        assert uw.claim_line(c) in stdout


def config_of(res):
    """The Config a results.json was made with (JSON turns its tuples into lists)."""
    return uw.Config(**{k: tuple(v) if isinstance(v, list) else v for k, v in res["config"].items()})


def test_demo_end_to_end_with_a_tiny_budget_is_deterministic(tmp_path):
    results = []
    for run in ("a", "b"):
        out = run_cli("--demo", "--quick", "--out", str(tmp_path / run), cwd=tmp_path)
        assert out.returncode == 0, out.stderr
        res = json.load(open(tmp_path / run / "results.json"))
        check_claims(res, out.stdout)
        rows = {(r["task"], r["fraction"], r["arm"]): r for r in res["runs"][0]}
        assert {(t, 0.25, a) for t in uw.TASKS for a in ("scratch", "4D pre-training")} <= set(rows)
        pre = rows["occupancy", None, "4D pre-training"]
        assert len(pre["iou"]) == len(pre["iou_moving"]) == 1 + CFG.future_frames
        for f in ("cameras.png", "occupancy.png", "losses.png", "bev.png", "uniworld_pretrained.pt"):
            assert os.path.getsize(tmp_path / run / f) > 1000
        res.pop("seconds")
        results.append(res)
    assert results[0] == results[1], f"the same seed must give the same numbers; differ: {differences(*results)[:5]}"
    # the IoUs in results.json are those of the checkpoint it wrote, recomputed here on the held-out scene
    cfg = config_of(results[0])
    model = uw.load_checkpoint(str(tmp_path / "a" / "uniworld_pretrained.pt"), cfg)
    ev = uw.build_dataset(cfg, uw.scene_seeds(cfg, "eval"))
    prob = torch.sigmoid(uw.predict(model, ev)).numpy()
    for k, threshold in enumerate(pre["threshold"]):
        pred, target = prob[:, k] > threshold, ev["occupancy"][:, k]
        assert pre["iou"][k] == pytest.approx((pred & target).sum() / (pred | target).sum(), abs=1e-9)


def differences(a, b, path=""):
    """The (path, a, b) of every leaf where two nested dicts/lists differ."""
    if isinstance(a, dict) and isinstance(b, dict) and a.keys() == b.keys():
        return [d for k in a for d in differences(a[k], b[k], f"{path}/{k}")]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in differences(x, y, f"{path}[{i}]")]
    return [] if a == b else [(path, a, b)]


@pytest.mark.parametrize("name", [e for e in uw.EXPERIMENTS if e != "demo"])
def test_every_experiment_runs_quick(tmp_path, name, capsys):
    uw.main(["--experiment", name, "--quick", "--workers", "0", "--out", str(tmp_path)])  # in this process: faster
    stdout = capsys.readouterr().out
    folder = tmp_path / f"{name}-0-0"  # NAME-SEED-LASTSEED
    res = json.load(open(folder / "results.json"))
    assert res["experiment"] == name and res["seeds"] == 1 and len(res["runs"]) == 1
    check_claims(res, stdout)
    arms, _, tasks, _ = uw.EXPERIMENTS[name]
    fine_tuned = {r["arm"] for r in res["runs"][0] if r["task"] in uw.TASKS and r["fraction"]}
    assert fine_tuned == (set(arms) if tasks else set())
    assert all({"map", "nds", "mATE", "mAVE"} <= set(r) for r in res["runs"][0] if r["task"] == "detection")
    assert os.path.getsize(folder / f"{name}.png") > 1000
    uw.main(["--table", str(tmp_path)])
    table = capsys.readouterr().out.splitlines()  # the results document
    full = table[table.index(f"## `{name}`") + 6 :]  # the experiment's table: every claim, at its seeds and pooled
    assert len(full) == len(res["claims"])
    for c, line in zip(res["claims"], full):
        assert line.startswith(f"| {c['claim']} |") and line.count(uw.verdict_text(c)) == 2, line  # one set = pooled


def test_command_line_options_do_what_they_say_and_bad_input_is_refused(tmp_path, capsys):
    assert uw.QUICK["finetune_steps"] != 1  # so that --set below changes what --quick would do
    args = ("--demo", "--quick", "--seed", "3", "--workers", "0", "--set", "finetune_steps=1", "--out", "o")
    out = run_cli(*args, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    res = json.load(open(tmp_path / "o" / "results.json"))
    assert res["config"]["seed"] == 3 and res["config"]["finetune_steps"] == 1
    fine_tuned = [line for line in out.stdout.splitlines() if line.lstrip().startswith("finetune")]
    assert len(fine_tuned) == 9 and all(" step    1/1 " in line for line in fine_tuned)  # one step each
    assert run_cli("--make-data", "d", cwd=tmp_path).returncode == 0 and (tmp_path / "d" / "scenes.npz").exists()
    # two seeds in a row: the second renders its scenes in worker processes forked after training (it once hung)
    one_step = ("--set", "pretrain_steps=1", "finetune_steps=1")
    two = run_cli("--experiment", "loss", "--quick", "--seeds", "2", *one_step, "--out", "e", cwd=tmp_path)
    assert two.returncode == 0 and json.load(open(tmp_path / "e" / "loss-0-1" / "results.json"))["seeds"] == 2
    bad_input = [
        (("--demo", "--set", "no_such_field=3"), "no field 'no_such_field'"),
        (("--demo", "--set", "voxel_size=[0.7,1,0.5]"), "whole voxels"),
        (("--experiment", "label-efficiency", "--seeds", "0"), "--seeds must be >= 1"),
        (("--experiment", "no-such-experiment"), "invalid choice"),
        (("--demo", "--device", "tpu9"), "use cpu or cuda"),
    ]
    if not torch.cuda.is_available():
        bad_input.append((("--demo", "--device", "cuda"), "no CUDA device here"))
    for args, message in bad_input:  # argparse's errors, checked in this process: each exits with status 2
        with pytest.raises(SystemExit) as exit_status:
            uw.main(list(args))
        assert exit_status.value.code == 2 and message in capsys.readouterr().err, args


# ---- notebooks --------------------------------------------------------------------

NOTEBOOKS = (
    sorted(p for p in os.listdir(os.path.join(HERE, "notebooks")) if p.endswith(".ipynb"))
    if os.path.isdir(os.path.join(HERE, "notebooks"))
    else []
)


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs_top_to_bottom(name):
    import nbformat
    from nbclient import NotebookClient

    path = os.path.join(HERE, "notebooks", name)
    nb = nbformat.read(path, as_version=4)
    counts = [c.get("execution_count") for c in nb.cells if c.cell_type == "code"]
    assert counts == list(range(1, len(counts) + 1)), "commit the outputs of one clean top-to-bottom run"
    assert os.path.getsize(path) < 1.5e6
    NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": os.path.dirname(path)}}
    ).execute()  # raises CellExecutionError on the first failing cell


# ---- what a forecast knows of motion: the oracle and the motion slope ------------------


def car_occupancy(boxes, T, cfg=CFG):
    """(T, D, H, W) bool, by hand: the voxels above the ground, up to 1.75 m, whose centre lies in a box (x, y, z,
    length, width, height, yaw 0, vx, vy) moved on at its velocity to each keyframe."""
    c = uw.voxel_centers(cfg)  # (D, H, W, 3)
    out = np.zeros((T, *cfg.grid_shape), bool)
    for k in range(T):
        for x, y, _, length, width, _, _, vx, vy in boxes:
            dx = np.abs(c[..., 0] - (x + vx * k * cfg.keyframe_dt))
            dy = np.abs(c[..., 1] - (y + vy * k * cfg.keyframe_dt))
            out[k] |= (dx < length / 2) & (dy < width / 2) & (c[..., 2] > 0.25) & (c[..., 2] < 1.75)
    return out


def one_car_samples(speeds, y=0.0):
    """One sample per speed: a single car along +x from x = -6 m whose shifts per keyframe are whole cells."""
    T = 1 + CFG.future_frames
    boxes = [[(-6.0, y + 0.5, 0.8, 4.0, 2.0, 1.6, 0.0, v, 0.0)] for v in speeds]
    occupancy = np.stack([car_occupancy(b, T) for b in boxes])  # (S, T, D, H, W)
    return dict(occupancy=occupancy, boxes=np.stack([uw.pad_boxes(np.array(b)) for b in boxes]))


def test_the_motion_slope_is_1_for_cars_moved_at_their_speed_and_0_held_still_or_spread():
    data = one_car_samples([2.0, 4.0, 6.0])  # 1, 2 and 3 m per keyframe
    occ = data["occupancy"]
    T = occ.shape[1]
    moved = uw.motion_slope(occ, data, CFG)
    assert math.isnan(moved[0]) and moved[1:] == pytest.approx([1.0] * (T - 1))
    held = np.repeat(occ[:, :1], T, 1)
    assert uw.motion_slope(held, data, CFG)[1:] == [0.0] * (T - 1)
    spread = held.astype(float)  # half of each car stays, a quarter goes 3 m ahead and a quarter 3 m back
    for k in range(1, T):
        ahead = uw.shift_cells(occ[:, 0], 3, 0)
        behind = uw.shift_cells(occ[:, 0], -3, 0)
        spread[:, k] = 0.5 * occ[:, 0] + 0.25 * ahead + 0.25 * behind
    assert uw.motion_slope(spread, data, CFG)[1:] == pytest.approx([0.0] * (T - 1), abs=1e-9)
    prior = np.stack([occ[:, 0]] + [uw.shift_cells(occ[:, 0], 2, 0)] * (T - 1), 1)  # every car 2 m on, whatever
    assert uw.motion_slope(prior, data, CFG)[1:] == pytest.approx([0.0] * (T - 1), abs=1e-9)  # its speed: no idea
    assert math.isnan(uw.motion_slope(occ[:1], {k: v[:1] for k, v in data.items()}, CFG)[1])  # one car: no slope


def test_a_car_that_drives_out_of_the_grid_is_not_counted():
    T = 1 + CFG.future_frames
    box = (8.0, 0.5, 0.8, 4.0, 2.0, 1.6, 0.0, 4.0, 0.0)  # 2 m per keyframe; the fusion's smear, 0.5 s, stretches it 2 m
    data = dict(occupancy=car_occupancy([box], T)[None], boxes=uw.pad_boxes(np.array([box]))[None])
    pairs = uw.motion_pairs(data["occupancy"], data, CFG)
    # at +1.5 s its stretched front is at 14 + 2 + 2 = 18 m, past the grid's 16 m: its mass there is cut off
    assert [len(p) for p in pairs] == [0, 1, 1, 0]
    assert np.allclose(pairs[1], [[2.0, 2.0]]) and np.allclose(pairs[2], [[4.0, 4.0]])
    assert uw.stays_in_grid(np.array(box), 1.0, 2.0, CFG) and not uw.stays_in_grid(np.array(box), 1.5, 2.0, CFG)
    across = np.array([0.0, 12.5, 0.8, 4.0, 2.0, 1.6, math.pi / 2, 0.0, 0.0])  # along y: its length reaches 12.5 + 2
    assert uw.stays_in_grid(across, 0.0, 1.5, CFG) and not uw.stays_in_grid(across, 0.0, 1.6, CFG)


def test_the_oracle_moves_each_moving_car_of_the_present_and_leaves_the_rest():
    data = one_car_samples([2.0, 4.0, 0.0])  # the third car stands still
    wall = np.zeros(CFG.grid_shape, bool)
    wall[1:6, 20:22, 28] = True  # something that does not move, away from the cars
    present = data["occupancy"][:, 0] | wall
    T = 1 + CFG.future_frames
    scene = dict(data, occupancy=np.repeat(present[:, None], T, 1))  # the oracle reads only the present
    oracle = uw.moved_present(scene, CFG)
    expected = data["occupancy"] | wall  # each car moved on by whole cells, the wall kept
    assert np.array_equal(oracle, expected)
    assert uw.motion_slope(oracle, data, CFG)[1:] == pytest.approx([1.0] * (T - 1))
    ids = np.zeros((2, T, 4, 6), np.int16)
    ids[0, :, 1, 1] = 3  # there now and later
    ids[0, 2:, 2, 4] = 5  # arrives later: the present cannot know it
    ids[1, 1:, 0, 0] = 2
    expected = ids.copy()
    expected[0, 2:, 2, 4] = 0
    expected[1] = 0
    assert np.array_equal(uw.moved_vehicles(ids), expected)


def test_motion_thresholds_are_fitted_on_the_fine_tuning_scenes():
    T = 1 + CFG.future_frames
    ids = np.zeros((2, T, 8, 8), np.int16)
    ids[:, :, 2:4, 2:5] = 1  # one vehicle that stands still
    out = torch.full((2, 3 * T + 1, 8, 8), math.log(0.08 / 0.92))  # vehicle probability 0.08 everywhere ...
    out[:, :T, 2:4, 2:5] = math.log(0.3 / 0.7)  # ... and 0.3 on the vehicle: thresholds 0.1 .. 0.25 separate them
    out[:, T, 3, 3] = math.log(0.2 / 0.8)  # its centre's heatmap peak, 0.2: a centre threshold below that finds it
    out[:, T + 1 :] = 0.0  # every offset points at the cell itself, near the centre
    data = dict(inputs_of(2), motion=ids)
    centre, vehicle = uw.fit_motion_thresholds(Fixed(out), data, "cpu")
    # the first of the best: at 0.05 every cell of the flat 0.08 heatmap is a peak of its 3 x 3 neighbourhood
    assert vehicle == pytest.approx(0.10) and centre == pytest.approx(0.10)
    decoded = uw.decode_motion(out, centre, vehicle)
    assert uw.motion_metrics(decoded, ids)["vpq"] == pytest.approx(1.0)
    assert uw.motion_metrics(uw.decode_motion(out), ids)["vpq"] == 0.0  # FIERY's fixed 0.3 and 0.5 find nothing here


# ---- the README's tables ----------------------------------------------------------


def test_the_table_pools_the_seeds_of_every_folder(tmp_path):
    # two folders of the loss experiment, 3 seeds each: a difference of +0.01 +- noise, a tie in each, holds pooled
    gen = np.random.default_rng(0)
    claims = uw.experiment_claims("loss", CFG)
    for folder, base in (("a", 0), ("b", 100)):
        runs = []
        for _ in range(3):
            rows = {}
            for a, b, _ in claims:
                d = 0.01 + 0.012 * gen.standard_normal()
                horizons = 1 if a[4] is None else 1 + CFG.future_frames  # a list-valued metric, or one number
                value_a = [0.5 + d] * horizons
                value_b = [0.5] * horizons
                rows.setdefault(a[:3], {})[a[3]] = value_a[0] if a[4] is None else value_a
                rows.setdefault(b[:3], {})[b[3]] = value_b[0] if a[4] is None else value_b
            runs.append([dict(task=t, fraction=f, arm=arm, **m) for (t, f, arm), m in rows.items()])
        config = dataclasses.asdict(dataclasses.replace(CFG, seed=base))
        res = dict(experiment="loss", seeds=3, config=config, runs=runs)
        os.makedirs(tmp_path / folder / f"loss-{base}-{base + 2}")
        json.dump(res, open(tmp_path / folder / f"loss-{base}-{base + 2}" / "results.json", "w"))
    found = uw.load_runs([str(tmp_path / "a"), str(tmp_path / "b")])
    all_runs = [r for _, _, runs in found["loss"] for r in runs]
    pooled = uw.judge(claims, all_runs, CFG)
    alone = uw.judge(claims, found["loss"][0][2], CFG)
    out = subprocess.run(
        [sys.executable, os.path.join(HERE, "uniworld.py"), "--table", "a", "b"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    ).stdout
    assert [c["seeds"] for c in pooled] == [6] * len(claims) and [c["seeds"] for c in alone] == [3] * len(claims)
    lines = out.splitlines()
    assert "- set 1: `python uniworld.py --experiment loss --seed 0 --seeds 3 --out a`" in lines
    assert "- set 2: `python uniworld.py --experiment loss --seed 100 --seeds 3 --out b`" in lines
    for p, c in zip(pooled, alone):
        row = next(line for line in lines[lines.index("## `loss`") :] if line.startswith(f"| {c['claim']} |"))
        assert uw.verdict_text(c) in row and uw.verdict_text(p) in row
    uw.main(["--table", str(tmp_path / "a"), str(tmp_path / "b"), "--write", str(tmp_path / "r.md")])
    assert open(tmp_path / "r.md").read() == uw.results_table([str(tmp_path / "a"), str(tmp_path / "b")])


def test_every_headline_names_a_claim_of_its_experiment():
    for name, text in uw.HEADLINES:  # a headline whose text matches no claim would silently leave the table
        texts = [uw.claim_text(a, b, CFG) for a, b, _ in uw.experiment_claims(name, CFG)]
        assert text in texts, (name, text)


def test_the_results_document_and_the_readme_headline_are_the_command_s_output(monkeypatch):
    monkeypatch.chdir(HERE)  # the committed results, named as the command names them
    command = "python uniworld.py --table results --write notebooks/results.md"
    document = uw.results_table(["results"])
    assert open("notebooks/results.md").read() == document, f"out of date: regenerate it with `{command}`"
    body = document.split("## Headline\n\n", 1)[1].split("\n\n", 1)[0].splitlines()  # the headline table
    assert 3 <= len(body) <= 2 + 12
    readme = open("README.md").read()
    missing = [row for row in body if row not in readme]
    assert not missing, f"the README's headline is not the results document's: {missing[:1]}"


# ---- nuScenes: the export read back, and checks that trust neither the writer nor the reader --------------------

NS_CFG = dataclasses.replace(CFG, pretrain_scenes=1, labelled_scenes=1, eval_scenes=1, keyframes_per_scene=2)
NS_LABELS = uw.LABELS + ("lidar_depth",)  # every label the reader makes


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    """A tiny export (one scene per pool), the Config that reads it, and the reader's cache in a folder of its own."""
    root = str(tmp_path_factory.mktemp("nuscenes"))
    uw.export_nuscenes(NS_CFG, root)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(uw, "NUSCENES_CACHE", str(tmp_path_factory.mktemp("cache")))
        yield root, dataclasses.replace(NS_CFG, nuscenes=root, version=uw.TOY_VERSION)


@pytest.fixture(scope="module")
def toy_and_read(export):
    """The eval pool with every label, made by the toy and read back from the export."""
    labels = NS_LABELS
    return uw.build_dataset(NS_CFG, uw.scene_seeds(NS_CFG, "eval"), labels), uw.dataset(export[1], "eval", labels)


def copy_of(export, tmp_path):
    """A copy of the export to break, and the Config that reads it."""
    shutil.copytree(export[0], tmp_path / "copy")
    return tmp_path / "copy", dataclasses.replace(export[1], nuscenes=str(tmp_path / "copy"))


def test_nuscenes_export_reads_back_as_the_toys_samples(toy_and_read):
    toy, read = toy_and_read
    assert sorted(read) == sorted(toy)
    for k in toy:
        assert read[k].shape == toy[k].shape and read[k].dtype == toy[k].dtype, k
    assert (read["scene"] == toy["scene"]).all()
    assert (read["keyframe"] == toy["keyframe"] + 1).all()  # the export starts a keyframe before the toy's first
    assert np.isfinite(toy["boxes"][..., 0]).sum() > 5 and toy["moving"].any()  # something to compare
    loss = np.abs(read["images"].astype(int) - toy["images"])
    assert loss.mean() < 2.5 and loss.max() <= 32  # JPEG at quality 95, 4:4:4: 2.2 levels of 255 on average, max 27
    for k in ("intrinsics", "cam2ego", "past2now"):
        np.testing.assert_allclose(read[k], toy[k], atol=1e-5, err_msg=k)
    for k in ("occupancy", "moving", "lidar_depth"):
        assert (read[k] == toy[k]).mean() >= 0.999, k
    np.testing.assert_allclose(read["boxes"], toy["boxes"], atol=1e-4)  # m and m/s; the NaN padding too
    for scene in np.unique(toy["scene"]):  # ids are kept within a scene: the same ids up to a renaming there
        ours = toy["scene"] == scene
        pairs = set(zip(toy["motion"][ours].ravel().tolist(), read["motion"][ours].ravel().tolist()))
        assert (0, 0) in pairs and len(pairs) == len(dict(pairs)) == len({b: a for a, b in pairs}) > 3


def test_nuscenes_semantic_is_the_fused_lidar_by_its_classes(toy_and_read):
    """The reader's semantic labels come from lidarseg: a voxel takes the largest class id among the fused
    keyframes' returns. Made here from the toy's own fusion and ray-cast classes instead."""
    toy, read = toy_and_read
    for s, seed in enumerate(uw.scene_seeds(NS_CFG, "eval")):
        scene = uw.make_scene(NS_CFG, seed)
        for kf in range(NS_CFG.keyframes_per_scene):
            keyframes_only = dataclasses.replace(NS_CFG, sweeps_between=0)  # lidarseg labels keyframes, not sweeps
            points, classes = uw.fuse_lidar(scene, kf, keyframes_only, with_labels=True)
            grid = np.zeros(NS_CFG.grid_shape, np.int8)
            idx, inside = uw.voxel_index(points, NS_CFG)
            np.maximum.at(grid, idx, classes[inside].astype(np.int8))
            got = read["semantic"][s * NS_CFG.keyframes_per_scene + kf]
            assert (got == grid).mean() >= 0.999 and (grid == uw.VEHICLE).any()


def read_recording(cfg, name, function):
    """The samples of scene `name` read afresh, and the first argument of every call the reader makes to uw's
    `function` (e.g. the points it hands to depth_targets: the keyframe's own sweep in its ego frame)."""
    calls = []
    original = getattr(uw, function)

    def spy(*args, **kwargs):
        calls.append(args[0])
        return original(*args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(uw, function, spy)
        return uw.nuscenes_samples(cfg, name, NS_LABELS), calls


def vehicles_in_ego(scene, kf, cfg=NS_CFG):
    """The toy's own vehicle centres (J, 3) and velocities (J, 2) at keyframe kf, in its ego frame (NaN for others)."""
    pose = uw.ego_pose(scene, kf * cfg.keyframe_dt)
    world2ego = np.linalg.inv(pose)
    centres = uw.transform(world2ego, uw.boxes_at(scene, kf * cfg.keyframe_dt))
    centres[scene.box_class != uw.VEHICLE] = np.nan
    return centres, scene.box_velocity @ world2ego[:2, :2].T


def reader_box_of(boxes, centre):
    """The reader's box (9,) whose centre is that of a toy box, or None."""
    found = boxes[np.linalg.norm(boxes[:, :3] - centre, axis=1) < 1e-3]
    return found[0] if len(found) else None


def test_lidar_returns_on_a_car_lie_on_its_annotated_box_after_the_readers_transforms(export):
    """The toy's ray caster says which box each LiDAR return hit. The reader's points of the keyframe's own sweep
    (sensor frame, calibration, ego pose) must then lie on the surface of the reader's box (from the annotation,
    global frame, ego pose) of that car, within 2 cm: off every face by less than 2 cm inside, none outside."""
    _, cfg = export
    checked = 0
    for seed in uw.scene_seeds(NS_CFG, "eval"):
        data, calls = read_recording(cfg, f"scene-{seed}", "depth_targets")
        scene = uw.make_scene(NS_CFG, seed)
        for points, boxes, kf in zip(calls, data["boxes"], data["keyframe"] - 1):
            _, _, hit = uw.lidar_sweep(scene, kf * NS_CFG.keyframe_dt, NS_CFG)  # the box of every return, in order
            centres, _ = vehicles_in_ego(scene, kf)
            for j in np.unique(hit[hit >= 0]):
                box = reader_box_of(boxes, centres[j])
                if box is None:
                    continue
                loc = uw.rotate_yaw(points[hit == j] - box[:3], -box[6])  # in the box's frame
                off = (np.abs(loc) - box[3:6] / 2).max(1)  # 0 on a face, < 0 inside, > 0 outside
                assert np.abs(off).max() < 0.02, (seed, kf, j)
                checked += (hit == j).sum()
    assert checked > 100


def test_a_cars_box_centre_projects_onto_that_cars_pixels(toy_and_read):
    """Through the reader's intrinsics and cam2ego, each box centre lands on a pixel whose ray, cast in the toy
    world with the toy's own camera, hits that car first, or something nearer (a car in front)."""
    _, read = toy_and_read
    K, cam2ego, _ = uw.camera_rig(NS_CFG)
    hits = 0
    for sample in range(len(read["images"])):
        seed, kf = read["scene"][sample], read["keyframe"][sample] - 1
        scene = uw.make_scene(NS_CFG, seed)
        t = kf * NS_CFG.keyframe_dt
        centres, _ = vehicles_in_ego(scene, kf)
        for box in read["boxes"][sample][np.isfinite(read["boxes"][sample][:, 0])]:
            j = np.nanargmin(np.linalg.norm(centres - box[:3], axis=1))
            for n in range(6):
                c2e = read["cam2ego"][sample, n].astype(float)
                p = (box[:3] - c2e[:3, 3]) @ c2e[:3, :3]  # the centre in the camera frame
                u, v, _ = read["intrinsics"][sample, n] @ p / p[2]
                if p[2] < 1 or not (0 <= round(u) < NS_CFG.image_size[1] and 0 <= round(v) < NS_CFG.image_size[0]):
                    continue
                cam2world = uw.ego_pose(scene, t) @ cam2ego[n]
                ray = cam2world[:3, :3] @ np.linalg.inv(K[n]) @ [round(u), round(v), 1]  # its camera-z length is 1
                depth, _, _, _, box_hit = uw.cast_rays(scene, t, cam2world[:3, 3], ray[None])
                assert box_hit[0] == j or depth[0] < p[2] - 0.5, (seed, kf, j, n)
                hits += box_hit[0] == j
    assert hits >= 5


def test_box_velocities_are_the_toys_and_point_along_the_heading(toy_and_read):
    _, read = toy_and_read
    moving = 0
    for sample in range(len(read["images"])):
        scene = uw.make_scene(NS_CFG, read["scene"][sample])
        centres, velocity = vehicles_in_ego(scene, read["keyframe"][sample] - 1)
        for box in read["boxes"][sample][np.isfinite(read["boxes"][sample][:, 0])]:
            j = np.nanargmin(np.linalg.norm(centres - box[:3], axis=1))
            np.testing.assert_allclose(box[7:9], velocity[j], atol=1e-4)
            assert abs(box[7] * math.sin(box[6]) - box[8] * math.cos(box[6])) < 1e-4  # along the box's x axis
            moving += np.hypot(box[7], box[8]) > 0.5
    assert moving > 2


def test_nan_velocities_follow_the_devkits_box_velocity():
    """nuscenes-devkit's rules, on hand-made annotations at 0, 0.5 and 2.5 s: a centred difference may span 3 s,
    a one-sided one 1.5 s; a lone annotation has none."""
    samples = {s: dict(timestamp=t) for s, t in (("a", 0), ("b", 500_000), ("c", 2_500_000))}
    anns = {
        "A": dict(sample_token="a", translation=[0, 0, 0], prev="", next="B"),
        "B": dict(sample_token="b", translation=[1, 0, 0], prev="A", next="C"),
        "C": dict(sample_token="c", translation=[5, 2, 0], prev="B", next=""),
        "L": dict(sample_token="b", translation=[1, 0, 0], prev="", next=""),
    }
    tables = dict(sample=samples, sample_annotation=anns)
    velocity = {k: uw.box_velocity(tables.get, anns[k]) for k in anns}
    np.testing.assert_allclose(velocity["A"], [2, 0, 0])  # 1 m in 0.5 s
    np.testing.assert_allclose(velocity["B"], [2, 0.8, 0])  # centred: (5, 2) m in 2.5 s
    assert np.isnan(velocity["C"]).all() and np.isnan(velocity["L"]).all()  # 2 s one-sided; no neighbour


def test_quaternions_and_the_pose_chain_worked_by_hand():
    np.testing.assert_allclose(
        uw.quaternion_matrix([math.sqrt(0.5), 0, 0, math.sqrt(0.5)]), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12
    )
    np.testing.assert_allclose(
        uw.quaternion_matrix([0.5, 0.5, 0.5, 0.5]), [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-12
    )  # 120 deg about (1, 1, 1): x -> y -> z
    np.testing.assert_allclose(uw.quaternion_matrix([2, 0, 0, 0]), np.eye(3))  # normalised first
    quarter = [math.sqrt(0.5), 0, 0, math.sqrt(0.5)]
    sensor2ego = uw.pose_matrix(dict(translation=[1, 0, 2], rotation=quarter))
    ego2world = uw.pose_matrix(dict(translation=[10, 5, 0], rotation=quarter))
    # (1, 0, 0) in the sensor: turned a quarter to (0, 1, 0), moved to (1, 1, 2) in the ego frame; turned to
    # (-1, 1, 2) and moved to (9, 6, 2) in the world
    np.testing.assert_allclose(uw.transform(ego2world @ sensor2ego, np.array([1.0, 0, 0])), [9, 6, 2], atol=1e-12)
    _, cam2ego, _ = uw.camera_rig(CFG)
    for R in cam2ego[:, :3, :3]:  # the export's camera quaternions are the rig's rotations
        yaw = math.atan2(R[1, 2], R[0, 2])
        np.testing.assert_allclose(uw.quaternion_matrix(uw.yaw_quaternion(yaw, camera=True)), R, atol=1e-12)


def test_pretraining_reads_no_label(export, tmp_path):
    """With the annotations, instances, categories and lidarseg gone, the pretrain pool reads as before; the
    labelled pool cannot, and the pretrain pool refuses to be asked for a label."""
    root, cfg = copy_of(export, tmp_path)
    for table in ("sample_annotation", "instance", "category", "lidarseg"):
        os.remove(root / uw.TOY_VERSION / f"{table}.json")
    shutil.rmtree(root / "lidarseg")
    blind = uw.dataset(cfg, "pretrain", uw.LABEL_FREE[::2])
    seen = uw.dataset(export[1], "pretrain", uw.LABEL_FREE[::2])
    assert sorted(blind) == sorted(seen) and all(np.array_equal(blind[k], seen[k]) for k in seen)
    with pytest.raises(FileNotFoundError, match="sample_annotation.json: no such table"):
        uw.dataset(cfg, "labelled", ("boxes",))
    with pytest.raises(ValueError, match="pre-training reads no label"):
        uw.dataset(export[1], "pretrain", ("occupancy", "boxes"))


def test_the_reader_never_writes_the_dataroot_and_caches_whole_files(export, tmp_path):
    root, cfg = copy_of(export, tmp_path)

    def listing():
        return {p: os.stat(p).st_mtime_ns for p in glob.glob(f"{root}/**", recursive=True)}

    before = listing()
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(uw, "NUSCENES_CACHE", str(tmp_path / "cache"))
        first = uw.dataset(cfg, "labelled", NS_LABELS)
        cached = sorted(os.listdir(tmp_path / "cache"))
        again = uw.dataset(cfg, "labelled", NS_LABELS)
        assert sorted(os.listdir(tmp_path / "cache")) == cached  # read, not written again
        uw.dataset(dataclasses.replace(cfg, depth_bins=(1.0, 21.0, 2.0)), "labelled", NS_LABELS)  # other lidar_depth
    assert listing() == before
    assert len(cached) == 1 and cached[0].endswith(".npz") and len(os.listdir(tmp_path / "cache")) == 2
    assert all(np.array_equal(first[k], again[k], equal_nan=first[k].dtype.kind == "f") for k in first)


@pytest.mark.parametrize(
    "damage, error, message",
    [
        ("rm -r ../copy", FileNotFoundError, r"copy/v1.0-toy: no such folder; --nuscenes names the dataroot"),
        ("rm -r v1.0-toy", FileNotFoundError, r"copy/v1.0-toy: no such folder"),
        ("rm v1.0-toy/sample.json", FileNotFoundError, r"v1.0-toy/sample.json: no such table"),
        ("echo '[{\"token\": ' > v1.0-toy/scene.json", ValueError, r"scene.json is not a nuScenes table"),
        ("rm samples/CAM_BACK/*", FileNotFoundError, r"samples/CAM_BACK/scene-.*jpg: missing \(row "),
        ("rm sweeps/LIDAR_TOP/*", FileNotFoundError, r"sweeps/LIDAR_TOP/scene-.*pcd.bin: missing \(row "),
        ("mv v1.0-toy v2.0; rm v2.0/splits.json", ValueError, r"splits.json: missing, and v2.0 has no official split"),
    ],
)
def test_bad_nuscenes_input_names_the_file_and_the_fix(export, tmp_path, damage, error, message):
    root, cfg = copy_of(export, tmp_path)
    subprocess.run(damage, shell=True, cwd=root, check=True)
    with pytest.raises(error, match=message):
        uw.dataset(dataclasses.replace(cfg, version="v2.0" if "v2.0" in damage else cfg.version), "eval", NS_LABELS)


def test_keyframes_without_history_or_future_are_dropped_and_counted(export, capsys):
    _, cfg = export
    longer = uw.dataset(dataclasses.replace(cfg, future_frames=4), "eval", ("occupancy",))
    assert (
        len(longer["keyframe"]) == 1 and "eval: 1 scenes; dropped 6 keyframes at their edges" in capsys.readouterr().out
    )
    with pytest.raises(ValueError, match="no keyframe of the eval scenes"):
        uw.dataset(dataclasses.replace(cfg, future_frames=5), "eval", ("occupancy",))


def test_the_demo_runs_on_an_export_and_skips_semantics_without_lidarseg(tmp_path):
    env = dict(os.environ, HOME=str(tmp_path))  # the reader's cache goes under HOME
    run = functools.partial(subprocess.run, cwd=tmp_path, capture_output=True, text=True, timeout=600, env=env)
    script = os.path.join(HERE, "uniworld.py")
    out = run([sys.executable, script, "--export-nuscenes", "ns", "--quick"])
    assert out.returncode == 0, out.stderr
    os.remove(tmp_path / "ns" / uw.TOY_VERSION / "lidarseg.json")
    out = run(
        [sys.executable, script, "--demo", "--quick", "--nuscenes", "ns", "--version", uw.TOY_VERSION, "--out", "o"]
    )
    assert out.returncode == 0, out.stderr
    assert "no semantic fine-tuning: this nuScenes dataroot has no lidarseg" in out.stdout
    res = json.load(open(tmp_path / "o" / "results.json"))
    assert {r["task"] for r in res["runs"][0]} == {"occupancy", "detection", "motion"}
    assert res["config"]["nuscenes"] == "ns" and os.listdir(tmp_path / ".cache" / "uniworld")


# ---- past one machine: torchrun's data parallelism, on two CPU processes -----------------------------------------

DDP_CFG = dataclasses.replace(CFG, depth_weight=0.0)  # the focal loss alone: the reference below writes it out
DDP_STEPS = 3


def ddp_data():
    """Eight samples of data_tiny with the inputs and the occupancy: what pre-training on DDP_CFG reads."""
    tiny = uw.load_data_tiny()
    return {k: tiny[k][:8] for k in uw.INPUTS + ("occupancy",)}


def free_port():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ddp_rank(rank, world, port, folder, fault):
    """One rank of a process group, set up as torchrun sets up its workers, that pre-trains DDP_STEPS steps and
    saves its weights. fault "raise": rank 1 raises at once; "hang": rank 1 sleeps past the group's timeout."""
    env = dict(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world))
    os.environ.update(env, LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    uw.join_process_group("cpu", timeout=5 if fault == "hang" else 10)  # s: the hang test waits out the timeout
    if rank == 1 and fault == "raise":
        raise ValueError("rank 1 fails on purpose")
    if rank == 1 and fault == "hang":
        time.sleep(60)
    model, _ = uw.pretrain(DDP_CFG, ddp_data(), steps=DDP_STEPS, log_every=0)
    torch.save(dict(model.named_parameters()), os.path.join(folder, f"rank{rank}.pt"))


def test_two_processes_train_the_weights_of_one_that_averages_their_shards_gradients(tmp_path):
    torch.multiprocessing.spawn(ddp_rank, args=(2, free_port(), str(tmp_path), None), nprocs=2)
    ranks = [torch.load(tmp_path / f"rank{r}.pt") for r in range(2)]
    assert all(torch.equal(ranks[0][k], ranks[1][k]) for k in ranks[0])  # the two ranks hold the same weights
    # the reference, DDP's contract: one process computes each rank's shard loss on its own (its own BatchNorm
    # statistics) and averages their gradients; with one thread, as each rank ran
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        cfg = DDP_CFG
        data = ddp_data()
        torch.manual_seed(cfg.seed)
        model = uw.UniWorld(cfg).train()
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=DDP_STEPS, pct_start=0.15)
        gen = np.random.default_rng(cfg.seed)
        B = cfg.batch_size
        order = np.concatenate([gen.permutation(8) for _ in range(DDP_STEPS * B * 2 // 8 + 1)])
        for step in range(DDP_STEPS):
            grads = []
            for rank in range(2):  # rank r takes samples (2 step + r) B .. (2 step + r + 1) B of the order
                idx = np.sort(order[(2 * step + rank) * B : (2 * step + rank + 1) * B])
                batch = uw.to_device(data, idx, "cpu", uw.INPUTS + ("occupancy",))
                model.zero_grad()
                uw.focal_loss(model(batch), batch["occupancy"]).backward()  # Eq. 1 with alpha 0.25, gamma 2
                grads.append([p.grad.clone() for p in model.parameters()])
            for p, g0, g1 in zip(model.parameters(), *grads):
                p.grad = (g0 + g1) / 2
            opt.step()
            sched.step()
    finally:
        torch.set_num_threads(threads)
    for name, p in model.named_parameters():
        torch.testing.assert_close(ranks[0][name], p.detach(), rtol=0, atol=1e-6)  # seen here: equal to the bit


@pytest.mark.parametrize("fault", ["raise", "hang"])
def test_a_rank_that_fails_or_hangs_ends_the_run_with_an_error(tmp_path, fault):
    start = time.time()
    message = "rank 1 fails on purpose" if fault == "raise" else "imed out"  # gloo: "Timed out waiting ... for recv"
    with pytest.raises(torch.multiprocessing.ProcessRaisedException, match=message):
        torch.multiprocessing.spawn(ddp_rank, args=(2, free_port(), str(tmp_path), fault), nprocs=2)
    assert time.time() - start < 50  # the group's 5 s timeout, not the sleeping rank's 60 s
