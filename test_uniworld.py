"""Tests of uniworld.py against independent references: projections by hand,
brute-force loops, formulas written out, and real runs of the command line."""

import json
import math
import os
import subprocess
import sys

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
        c, s = math.cos(scene.box_yaw[k]), math.sin(scene.box_yaw[k])
        rel = b - scene.box_center[k]
        loc = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], -1)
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
    scene = uw.make_scene(CFG, 1)
    occ = uw.occupancy_targets(scene, 1, CFG)
    assert occ.shape == (1 + CFG.future_frames, *CFG.grid_shape) and occ.dtype == bool
    for k in range(1 + CFG.future_frames):
        np.testing.assert_array_equal(occ[k], uw.voxelize(uw.fuse_lidar(scene, 1 + k, CFG, frame=1), CFG))
    # the buildings are static, so they stay in place across horizons in the frame of t
    sem = uw.semantic_targets(scene, 1, CFG)
    building = sem == uw.BUILDING
    for k in range(1 + CFG.future_frames):
        hit = occ[k] & building
        assert hit.sum() > 0.5 * (occ[0] & building).sum()


def test_semantic_targets_from_geometry():
    scene = one_box_scene(center=(5.5, 0.5, 1.0), half=(1.0, 1.0, 1.0), cls=uw.VEHICLE)
    sem = uw.semantic_targets(scene, 0, CFG)
    centers = uw.voxel_centers(CFG)
    inside = np.all(np.abs(centers - [5.5, 0.5, 1.0]) < 1.0 - 1e-9, -1) | np.all(
        (centers >= [4.5, -0.5, 0.0]) & (centers < [6.5, 1.5, 2.0]), -1
    )
    np.testing.assert_array_equal(sem == uw.VEHICLE, inside)
    ground = math.floor(-CFG.pc_range[2] / CFG.voxel_size[2])
    y = np.abs(centers[ground, ..., 1])  # the road runs along x here, so l = y
    expected = np.where(y < uw.ROAD_HALF_WIDTH, uw.ROAD, np.where(y < uw.SIDEWALK_EDGE, uw.SIDEWALK, uw.TERRAIN))
    np.testing.assert_array_equal(sem[ground][~inside[ground]], expected[~inside[ground]])
    assert (np.delete(sem, ground, 0)[~np.delete(inside, ground, 0)] == uw.EMPTY).all()


# ---- model ----------------------------------------------------------------------


def batch_of_frames(n=2, cfg=CFG):
    scene = uw.make_scene(cfg, 0)
    frames = [uw.render_frame(scene, t, cfg) for t in range(n)]
    return {k: torch.as_tensor(np.stack([f[k] for f in frames])) for k in ("images", "intrinsics", "cam2ego")}


def test_frustum_points_reproject_to_cell_centres_at_bin_depths():
    b = batch_of_frames(1)
    pts = uw.frustum_points(CFG, b["intrinsics"].double(), b["cam2ego"].double())[0]  # (N, Dd, h, w, 3)
    N, Dd, h, w, _ = pts.shape
    assert (N, Dd, (h, w)) == (6, CFG.num_depth_bins, CFG.feature_size)
    s = CFG.feature_stride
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
        uw.focal_loss(logits, targets, alpha=2.0, gamma=0.25)
    with pytest.raises(ValueError, match="gamma"):
        uw.focal_loss(logits, targets, alpha=0.25, gamma=-1.0)


def test_model_runs_forward_and_backward_on_rendered_frames():
    b = batch_of_frames(2)
    model = uw.UniWorld(CFG)
    logits = model(b["images"], b["intrinsics"], b["cam2ego"])
    assert logits.shape == (2, 1 + CFG.future_frames, *CFG.grid_shape)
    target = torch.zeros_like(logits, dtype=torch.bool)
    uw.focal_loss(logits, target).backward()
    grads = [p.grad for p in model.encoder.image_encoder.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads) and any(g.abs().sum() > 0 for g in grads)


def test_model_rejects_wrong_shapes_with_a_clear_message():
    b = batch_of_frames(1)
    model = uw.UniWorld(CFG)
    with pytest.raises(ValueError, match=r"images: expected shape \(B, 6, 3, 36, 64\), got \(1, 6, 3, 32, 64\)"):
        model(b["images"][..., :32, :], b["intrinsics"], b["cam2ego"])
    with pytest.raises(ValueError, match="cam2ego"):
        model(b["images"], b["intrinsics"], b["cam2ego"][:, :5])


def test_bad_config_values_raise_with_the_field_name():
    for kw, match in [
        (dict(voxel_size=(0.0, 1.0, 0.5)), "voxel_size"),
        (dict(voxel_size=(0.7, 1.0, 0.5)), "whole voxels"),
        (dict(future_frames=-1), "future_frames"),
        (dict(fused_keyframes=2), "odd"),
        (dict(image_size=(35, 64)), "divisible"),
        (dict(decoder_channels=4), "decoder_channels \\* D"),
        (dict(pc_range=(1, 0, 0, 0, 1, 1)), "pc_range"),
        (dict(label_fraction=0.0), "label_fraction"),
        (dict(batch_size=0), "batch_size"),
        (dict(focal_alpha=2.0), "typo"),
    ]:
        with pytest.raises(ValueError, match=match):
            uw.Config(**kw)
