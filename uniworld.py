"""uniworld.py -- UniWorld in one file: label-free 4D occupancy pre-training for
multi-camera bird's-eye-view (BEV) perception, on a toy driving world that runs
on a laptop CPU.

Paper: C. Min, "UniWorld: Autonomous Driving Pre-training via World Models"
(2023). Lift-Splat-Shoot (LSS): Philion & Fidler, ECCV 2020. Focal loss: Lin et
al., ICCV 2017. CenterPoint: Yin et al., CVPR 2021.

Read it top to bottom; it is in the order the data flows:

    1. Config          every knob, with units
    2. Toy world       a procedural street: road, sidewalks, buildings, trees,
                       parked and moving cars, and the ego car driving through
    3. Sensors         six pinhole cameras and a spinning LiDAR, ray cast
    4. Labels          fused LiDAR -> voxels, now and in the future (4D
                       occupancy, paper Sec. 3.1.2); dense semantic labels and
                       boxes for the downstream tasks
    5. Datasets        scenes split by seed: unlabelled / labelled / held out
    6. Model           image encoder -> LSS lift -> splat -> BEV encoder ->
                       occupancy decoder (paper Sec. 3.1, 3.1.1)
    7. Loss            binary focal loss (paper Eq. 1)
    8. Training        label-free pre-training, then fine-tuning
    9. Metrics         IoU per horizon, moving-object IoU, mIoU, detection AP
   10. Plots
   11. Experiments and command line

Conventions, used everywhere below:
  * units are metres, seconds and radians;
  * ego frame: x forward, y left, z up, origin on the ground under the car;
    the world frame has the same handedness; poses are 4x4 homogeneous
    transforms named `a2b` (they map points in frame a to frame b);
  * camera frame: x right, y down, z forward (OpenCV); pixel (u, v) is
    (column, row) and pixel centres sit at integer coordinates;
  * voxel index = floor((p - min) / size); a point outside [0, n) on any axis
    is dropped;
  * shape letters: B batch, N cameras, Dd depth bins, h, w feature map,
    C channels, P points, T = 1 + future frames (index 0 = now),
    D, H, W = the Z, Y, X voxel axes, K classes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

# Semantic classes. Ids are stable: they index every label volume and table.
CLASSES = ("empty", "road", "sidewalk", "terrain", "building", "vegetation", "vehicle")
EMPTY, ROAD, SIDEWALK, TERRAIN, BUILDING, VEGETATION, VEHICLE = range(len(CLASSES))
CLASS_COLORS = np.array(
    [
        [1.0, 1.0, 1.0],
        [0.35, 0.35, 0.38],
        [0.72, 0.70, 0.66],
        [0.45, 0.62, 0.30],
        [0.80, 0.45, 0.30],
        [0.10, 0.50, 0.15],
        [0.15, 0.35, 0.90],
    ]
)


MAX_CARS_PER_LANE = 15  # the free slots for moving cars in the ego's lane (see make_scene)


# ---- 1. Config -------------------------------------------------------------
# One dataclass holds every knob; the defaults are the demo's. It checks itself
# on construction, so an impossible value fails here, not deep inside a run.


@dataclass
class Config:
    # Grid, in the ego frame of the current keyframe. z_min = -0.25 puts the ground (z = 0) in the middle of a
    # voxel layer, not on a boundary where rounding would pick its layer.
    pc_range: tuple = (-16.0, -16.0, -0.25, 16.0, 16.0, 3.75)  # (x_min, y_min, z_min, x_max, y_max, z_max), m
    voxel_size: tuple = (1.0, 1.0, 0.5)  # (x, y, z) edges, m; each range must hold a whole number of voxels
    # Time.
    keyframe_dt: float = 0.5  # seconds between keyframes (nuScenes: 2 Hz)
    sweeps_between: int = 1  # LiDAR sweeps between two keyframes, fused into the labels too (nuScenes: 9)
    fused_keyframes: int = 3  # keyframes fused into one occupancy label, centred on it; odd (paper's best: 3)
    future_frames: int = 3  # F: future keyframes predicted; a sample has T = 1 + F occupancy volumes
    keyframes_per_scene: int = 6  # samples taken from one driving sequence
    # Sensors.
    image_size: tuple = (36, 64)  # (height, width) of every camera image, pixels (16:9 as nuScenes)
    camera_fov: float = 70.0  # horizontal field of view of the five cameras other than the back one, degrees
    back_camera_fov: float = 110.0  # horizontal field of view of the back camera, degrees
    lidar_beams: int = 32  # beams of the spinning LiDAR, spread evenly over lidar_elevation
    lidar_elevation: tuple = (10.0, -30.0)  # (top, bottom) beam elevation, degrees (nuScenes: about +10 .. -30)
    lidar_azimuths: int = 256  # firings per revolution
    lidar_range: float = 40.0  # returns farther than this are dropped, m
    # World.
    moving_cars_per_lane: int = 13  # in each of the four lanes, along the whole street (<= MAX_CARS_PER_LANE)
    # Model.
    feature_stride: int = 4  # image pixels per feature-map cell, along each axis
    depth_bins: tuple = (1.0, 25.0, 1.0)  # (min, max, step) along the camera z axis, m; a bin stands for its centre
    image_channels: int = 32  # channels of the image encoder's trunk
    context_channels: int = 24  # C: channels of the lifted image features that are splatted into BEV
    bev_width: int = 64  # channels inside the BEV encoder
    bev_channels: int = 64  # channels of the BEV encoder's output: decoder_channels * D (Sec. 3.1.1: C = C' * D)
    decoder_channels: int = 8  # C': channels per height level once the decoder reshapes BEV into 3D
    # Training.
    batch_size: int = 2  # samples per step (on a CPU, 2 learns more per second than 4)
    lr: float = 3e-3  # peak AdamW learning rate of the one-cycle schedule, for all training
    weight_decay: float = 1e-4  # AdamW weight decay
    pretrain_steps: int = 450  # optimizer steps of label-free pre-training
    finetune_steps: int = 40  # optimizer steps of every fine-tuning run, scratch and pre-trained alike
    pretrain_scenes: int = 16  # unlabelled scenes (images + LiDAR) for pre-training
    labelled_scenes: int = 8  # scenes with 3D labels (semantic voxels, boxes) for fine-tuning
    eval_scenes: int = 4  # held-out scenes that no training sees
    label_fraction: float = 0.25  # the small share of the labelled scenes, for the demo's low-label rows
    focal_alpha: float = 0.25  # alpha of the focal loss (Eq. 1): the weight of occupied voxels
    focal_gamma: float = 2.0  # gamma of the focal loss (Eq. 1): how much easy voxels are down-weighted
    seed: int = 0  # the one seed: scene seeds, weight initialisation and batch order derive from it

    def __post_init__(self):
        def fail(name, rule):
            raise ValueError(f"Config.{name} = {getattr(self, name)!r}: {rule}")

        one_plus = "keyframes_per_scene lidar_beams lidar_azimuths feature_stride image_channels context_channels"
        checks = [  # (fields, test, rule)
            ("keyframe_dt lidar_range lr", lambda v: v > 0, "must be > 0"),
            ("camera_fov back_camera_fov", lambda v: 0 < v < 180, "must lie in (0, 180) degrees"),
            (
                "sweeps_between future_frames pretrain_steps finetune_steps weight_decay",
                lambda v: v >= 0,
                "must be >= 0",
            ),
            (
                one_plus + " bev_width decoder_channels batch_size pretrain_scenes labelled_scenes eval_scenes",
                lambda v: v >= 1,
                "must be >= 1",
            ),
            ("fused_keyframes", lambda v: v >= 1 and v % 2 == 1, "must be odd and >= 1 (a window centred on t)"),
            ("moving_cars_per_lane", lambda v: 0 <= v <= MAX_CARS_PER_LANE, f"must lie in [0, {MAX_CARS_PER_LANE}]"),
            ("label_fraction", lambda v: 0 < v <= 1, "must lie in (0, 1]"),
            ("focal_alpha", lambda v: 0 <= v <= 1, "must lie in [0, 1]; the paper's alpha = 2 is a typo for 0.25"),
            ("focal_gamma", lambda v: v >= 0, "must be >= 0; the paper's gamma = 0.25 is a typo for 2"),
        ]
        for names, test, rule in checks:
            for name in names.split():
                if not test(getattr(self, name)):
                    fail(name, rule)
        lo, hi = np.array(self.pc_range[:3]), np.array(self.pc_range[3:])
        if len(self.pc_range) != 6 or np.any(lo >= hi):
            fail("pc_range", "must be (x_min, y_min, z_min, x_max, y_max, z_max) with every min < max")
        size = np.array(self.voxel_size, float)
        if size.shape != (3,) or size.min() <= 0 or np.abs((hi - lo) / size - np.round((hi - lo) / size)).max() > 1e-6:
            ranges = " x ".join(f"{v:g}" for v in hi - lo)
            fail("voxel_size", f"must be 3 positive edges that divide the ranges {ranges} m into whole voxels")
        if min(self.image_size) < 1 or np.any(np.mod(self.image_size, self.feature_stride)):
            fail("image_size", f"must be positive and divisible by feature_stride = {self.feature_stride}")
        if not self.pc_range[2] <= 0 < self.pc_range[5]:
            fail("pc_range", "must hold the ground: z_min <= 0 < z_max")
        d0, d1, ds = self.depth_bins
        if not 0 < d0 < d1 or ds <= 0 or abs((d1 - d0) / ds - round((d1 - d0) / ds)) > 1e-6:
            fail("depth_bins", "must be (min, max, step) with 0 < min < max and a whole number of steps")
        if self.bev_channels != self.decoder_channels * self.grid_shape[0]:
            fail("bev_channels", f"must be decoder_channels * D = {self.decoder_channels} * {self.grid_shape[0]}")

    @property
    def grid_shape(self) -> tuple:
        """(D, H, W) = voxels along (z, y, x)."""
        n = [round((self.pc_range[i + 3] - self.pc_range[i]) / self.voxel_size[i]) for i in range(3)]
        return n[2], n[1], n[0]

    @property
    def ground_layer(self) -> int:
        """Index of the voxel layer that holds the ground, z = 0."""
        return math.floor(-self.pc_range[2] / self.voxel_size[2])

    @property
    def num_depth_bins(self) -> int:
        d0, d1, ds = self.depth_bins
        return round((d1 - d0) / ds)

    @property
    def feature_size(self) -> tuple:
        """(h, w) of the image feature map."""
        return self.image_size[0] // self.feature_stride, self.image_size[1] // self.feature_stride


# ---- 2. Toy world -----------------------------------------------------------
# A straight street, laid out in road coordinates (s along the road, l to its
# left), placed in the world at a random heading. From the centre line out:
# four driving lanes (|l| < 7, two each way, right-hand traffic), parking lanes
# (7 < |l| < 9), sidewalks with trees (9 < |l| < 12), then grass (terrain) with
# buildings. Every solid is a box with a yaw (buildings, cars, tree trunks) or a
# sphere (tree crowns); cars move at constant velocity. The ego car drives
# along its lane with a gentle weave, so its heading changes over time.

ROAD_HALF_WIDTH, SIDEWALK_EDGE = 9.0, 12.0  # |l| where road and sidewalk end, m
LANES = (-5.25, -1.75, 1.75, 5.25)  # lane centres; l < 0 drives towards +s
LANE_SPEEDS = ((3.5, 4.5), (7.5, 8.5))  # m/s ranges of the (outer, inner) lanes: the inner lanes are faster
EGO_LANE = -1.75  # the ego keeps to the inner right lane, so in its frame a car's lane (and so its
# direction and rough speed) follows from where the car is: one frame shows how the world will move
PARKING_L = 8.0  # parking lane centre, m
CAR_SIZE = (4.5, 1.9, 1.6)  # length, width, height, m
STREET = (-70.0, 130.0)  # s range of a street, m: enough for every keyframe's grid and sensors
FACADES = np.array([[0.80, 0.55, 0.40], [0.85, 0.80, 0.65], [0.60, 0.60, 0.65], [0.70, 0.35, 0.30], [0.90, 0.90, 0.85]])
PAINTS = np.array(
    [[0.85, 0.1, 0.1], [0.1, 0.3, 0.9], [0.95, 0.8, 0.1], [0.1, 0.7, 0.3], [0.9, 0.45, 0.1], [0.6, 0.2, 0.8]]
)
SKY = np.array([0.62, 0.76, 0.95])
SUN = np.array([0.35, 0.25, 0.90]) / np.linalg.norm([0.35, 0.25, 0.90])


@dataclass
class Scene:
    """One driving sequence. Boxes are given at time 0 and move with
    `box_velocity`; every array is in the world frame."""

    road_origin: np.ndarray  # (2,) world xy of road coordinate s = l = 0
    road_yaw: float  # heading of the +s direction, rad
    box_center: np.ndarray  # (K, 3) box centres at time 0
    box_half: np.ndarray  # (K, 3) half extents along the box's own x, y, z
    box_yaw: np.ndarray  # (K,) heading of the box's x axis
    box_velocity: np.ndarray  # (K, 2) world xy velocity, m/s (0 = static)
    box_color: np.ndarray  # (K, 3) RGB in [0, 1]
    box_class: np.ndarray  # (K,) class ids
    sphere_center: np.ndarray  # (M, 3)
    sphere_radius: np.ndarray  # (M,)
    sphere_color: np.ndarray  # (M, 3)
    ego_speed: float = 6.0  # m/s along +s
    ego_lane: float = -1.75  # l of the ego's lane centre
    weave: tuple = (0.0, 1.0, 0.0)  # (amplitude m, angular frequency rad/s, phase rad)
    seed: int = -1


def road_to_world(scene: Scene, s, l):
    """Road coordinates (arrays) -> world xy, shape (..., 2)."""
    c, sn = math.cos(scene.road_yaw), math.sin(scene.road_yaw)
    s, l = np.asarray(s, float), np.asarray(l, float)
    return scene.road_origin + np.stack([s * c - l * sn, s * sn + l * c], -1)


def world_to_road(scene: Scene, xy):
    """World xy (..., 2) -> road coordinates (s, l)."""
    c, sn = math.cos(scene.road_yaw), math.sin(scene.road_yaw)
    d = np.asarray(xy) - scene.road_origin
    return d[..., 0] * c + d[..., 1] * sn, -d[..., 0] * sn + d[..., 1] * c


def make_scene(cfg: Config, seed: int) -> Scene:
    """A random street for `seed` (same seed -> identical scene)."""
    rng = np.random.default_rng(seed)
    start, end = STREET
    rows, trees = [], []  # rows: s, l, length, width, height, yaw to the road, speed along s, r, g, b, class
    for side in (-1, 1):  # right (l < 0) and left (l > 0) of the road
        s, setback = start, SIDEWALK_EDGE + rng.uniform(0.5, 2.0)
        while s < end:  # a row of buildings behind the sidewalk
            length, depth, height = rng.uniform(6, 15), rng.uniform(6, 12), rng.uniform(4, 12)
            color = FACADES[rng.integers(len(FACADES))] * rng.uniform(0.8, 1.1)
            rows.append((s + length / 2, side * (setback + depth / 2), length, depth, height, 0, 0, *color, BUILDING))
            s += length + rng.uniform(0.5, 5)
        for s in np.arange(start, end, CAR_SIZE[0] + 3.5) + rng.uniform(0, 3):  # parked cars face their traffic
            if rng.random() < 0.6:
                yaw = 0 if side < 0 else math.pi
                rows.append((s, side * PARKING_L, *CAR_SIZE, yaw, 0, *PAINTS[rng.integers(len(PAINTS))], VEHICLE))
        s = start + rng.uniform(0, 10)
        while s < end:  # trees on the sidewalk: a trunk box and a crown sphere
            trees.append((s, side * rng.uniform(10, 11), rng.uniform(1.0, 1.6)))
            rows.append((s, trees[-1][1], 0.35, 0.35, 2.4, 0, 0, 0.40, 0.28, 0.18, VEGETATION))
            s += rng.uniform(7, 16)
    speeds = {lane: (1 if lane < 0 else -1) * rng.uniform(*LANE_SPEEDS[abs(lane) < 3.5]) for lane in LANES}
    slots = np.arange(start + 10, end - 10, 2 * CAR_SIZE[0] + 2)  # a car's length + a gap
    for lane, speed in speeds.items():  # moving cars; in the ego's lane they keep clear of it (same speed)
        for s in rng.choice(slots[(lane != EGO_LANE) | (np.abs(slots) > 12)], cfg.moving_cars_per_lane, replace=False):
            rows.append((s, lane, *CAR_SIZE, 0 if speed > 0 else math.pi, speed, *PAINTS[rng.integers(6)], VEHICLE))
    b, t = np.array(rows, float), np.array(trees)
    yaw, origin = rng.uniform(-math.pi, math.pi), rng.uniform(-100, 100, 2)
    along, left = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
    return Scene(
        road_origin=origin,
        road_yaw=yaw,
        box_center=np.column_stack([origin + b[:, :1] * along + b[:, 1:2] * left, b[:, 4] / 2]),
        box_half=b[:, 2:5] / 2,
        box_yaw=yaw + b[:, 5],
        box_velocity=b[:, 6:7] * along,
        box_color=np.clip(b[:, 7:10], 0, 1),
        box_class=b[:, 10].astype(int),
        sphere_center=np.column_stack([origin + t[:, :1] * along + t[:, 1:2] * left, 2.4 + 0.5 * t[:, 2]]),
        sphere_radius=t[:, 2],
        sphere_color=np.array([0.15, 0.45, 0.15]) * rng.uniform(0.7, 1.2, (len(t), 1)),
        ego_speed=speeds[EGO_LANE],
        ego_lane=EGO_LANE,
        weave=(rng.uniform(0.2, 0.6), 2 * math.pi / rng.uniform(4.0, 8.0), rng.uniform(0, 2 * math.pi)),
        seed=seed,
    )


def ego_pose(scene: Scene, t: float) -> np.ndarray:
    """ego2world (4, 4) at time t seconds: position on the weaving lane,
    heading along the velocity (derivative of the path)."""
    amp, omega, phase = scene.weave
    s = scene.ego_speed * t
    l = scene.ego_lane + amp * math.sin(omega * t + phase)
    dl_dt = amp * omega * math.cos(omega * t + phase)
    yaw = scene.road_yaw + math.atan2(dl_dt, scene.ego_speed)
    pose = np.eye(4)
    pose[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    pose[:2, 3] = road_to_world(scene, s, l)
    return pose


def boxes_at(scene: Scene, t: float) -> np.ndarray:
    """Box centres (K, 3) at time t seconds."""
    c = scene.box_center.copy()
    c[:, :2] += scene.box_velocity * t
    return c


def ground_class(scene: Scene, xy) -> np.ndarray:
    """Class of the ground (road / sidewalk / terrain) at world xy (..., 2)."""
    _, l = world_to_road(scene, xy)
    return np.where(np.abs(l) < ROAD_HALF_WIDTH, ROAD, np.where(np.abs(l) < SIDEWALK_EDGE, SIDEWALK, TERRAIN))


# ---- 3. Sensors -------------------------------------------------------------
# One ray caster serves the cameras and the LiDAR, so a LiDAR return projected
# into a camera lands where that camera sees the same surface. A ray is
# o + t d; camera rays use d = R K^-1 [u, v, 1], whose camera-z component is 1,
# so the hit's t is directly the depth along the camera z axis; LiDAR rays use
# unit d, so t is the range.

CULL_RADIUS = 45.0  # solids farther than this from the ego are skipped, m


def _in_cone(origin, dirs, centers, radii):
    """Which bounding spheres (centers (K, 3), radii (K,)) the bundle of rays
    can reach: near enough, and inside the cone around the rays' mean direction."""
    unit = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    axis = unit.mean(0)
    rel = centers - origin
    dist = np.linalg.norm(rel, axis=1)
    if np.linalg.norm(axis) < 0.5:  # rays all around: cull by distance only
        return dist < CULL_RADIUS + radii
    axis /= np.linalg.norm(axis)
    half_angle = np.arccos(np.clip(unit @ axis, -1, 1)).max()
    angle = np.arccos(np.clip(rel @ axis / np.maximum(dist, 1e-9), -1, 1))
    slack = np.arcsin(np.clip(radii / np.maximum(dist, 1e-9), 0, 1))
    return (dist < CULL_RADIUS + radii) & ((angle - slack < half_angle) | (dist <= radii))


def cast_rays(scene: Scene, t: float, origin: np.ndarray, dirs: np.ndarray):
    """Nearest hit of rays o + s d (world frame) at time t.

    origin (3,), dirs (R, 3). Returns s (R,) (inf on a miss), class id (R,),
    unit surface normal (R, 3) and base colour (R, 3).
    """
    R = len(dirs)
    hit = np.full(R, np.inf)
    cls = np.zeros(R, int)
    normal = np.zeros((R, 3))
    color = np.zeros((R, 3))
    with np.errstate(divide="ignore", invalid="ignore"):
        s_ground = np.where(dirs[:, 2] < 0, -origin[2] / dirs[:, 2], np.inf)  # the plane z = 0
    hit[:] = s_ground
    normal[:, 2] = 1.0

    centers = boxes_at(scene, t)
    near = _in_cone(origin, dirs, centers, np.linalg.norm(scene.box_half, axis=1))
    if near.any():  # slab test, in each box's own frame
        c, half, yaw = centers[near], scene.box_half[near], scene.box_yaw[near]
        cos, sin = np.cos(yaw), np.sin(yaw)
        rel = origin - c  # (K, 3)
        o_loc = np.stack([cos * rel[:, 0] + sin * rel[:, 1], -sin * rel[:, 0] + cos * rel[:, 1], rel[:, 2]], -1)
        d_loc = [
            dirs[:, :1] * cos + dirs[:, 1:2] * sin,
            -dirs[:, :1] * sin + dirs[:, 1:2] * cos,
            np.broadcast_to(dirs[:, 2:3], (R, len(c))),
        ]  # x, y, z in every box's frame, each (R, K)
        enter, s_out = [], np.inf  # per axis, where the ray enters that axis' slab, (R, K); where it leaves the box
        for a in range(3):
            d = np.where(np.abs(d_loc[a]) < 1e-12, 1e-12, d_loc[a])
            t1, t2 = (-half[:, a] - o_loc[:, a]) / d, (half[:, a] - o_loc[:, a]) / d
            enter.append(np.minimum(t1, t2))
            s_out = np.minimum(s_out, np.maximum(t1, t2))
        s_in = np.maximum(np.maximum(enter[0], enter[1]), enter[2])
        s_in = np.where((s_in <= s_out) & (s_in > 0), s_in, np.inf)
        k = s_in.argmin(1)
        s_box = s_in[np.arange(R), k]
        better = s_box < hit
        if better.any():
            r, kb = np.nonzero(better)[0], k[better]
            d_hit = np.stack([d_loc[a][r, kb] for a in range(3)], -1)  # (Rh, 3) local directions
            axis = np.stack([enter[a][r, kb] for a in range(3)], -1).argmax(-1)  # the face the ray entered by
            n_loc = np.zeros((len(r), 3))
            n_loc[np.arange(len(r)), axis] = -np.sign(d_hit[np.arange(len(r)), axis])
            cb, sb = cos[kb], sin[kb]
            normal[r] = np.stack(
                [cb * n_loc[:, 0] - sb * n_loc[:, 1], sb * n_loc[:, 0] + cb * n_loc[:, 1], n_loc[:, 2]], -1
            )
            hit[r] = s_box[r]
            idx = np.nonzero(near)[0][kb]
            cls[r] = scene.box_class[idx]
            color[r] = _box_texture(
                scene.box_color[idx], scene.box_class[idx], n_loc, o_loc[kb] + s_box[r, None] * d_hit, half[kb]
            )

    near = _in_cone(origin, dirs, scene.sphere_center, scene.sphere_radius)
    if near.any():
        c, rad = scene.sphere_center[near], scene.sphere_radius[near]
        oc = origin - c  # (M, 3)
        a = (dirs**2).sum(1)[:, None]  # (R, 1)
        b = dirs @ oc.T  # (R, M)
        disc = b**2 - a * ((oc**2).sum(1) - rad**2)
        s_sph = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
        s_sph = np.where(s_sph > 0, s_sph, np.inf)
        k = s_sph.argmin(1)
        s_sph = s_sph[np.arange(R), k]
        better = s_sph < hit
        if better.any():
            p = origin + s_sph[better, None] * dirs[better]
            normal[better] = (p - c[k[better]]) / rad[k[better], None]
            hit[better] = s_sph[better]
            cls[better] = VEGETATION
            leaf = 0.8 + 0.2 * np.sin(7 * p[:, 0]) * np.sin(7 * p[:, 1] + 5 * p[:, 2])
            color[better] = scene.sphere_color[near][k[better]] * leaf[:, None]

    ground = np.isfinite(hit) & (cls == 0)
    p = origin + hit[ground, None] * dirs[ground]
    cls[ground] = ground_class(scene, p[:, :2])
    color[ground] = _ground_texture(scene, p[:, :2], cls[ground])
    return hit, cls, normal, color


def _box_texture(base, cls, n_loc, p_loc, half):
    """Windows on buildings, windows and lights on cars: texture helps depth."""
    col = base.copy()
    side = np.abs(n_loc[:, 2]) < 0.5
    along = np.where(np.abs(n_loc[:, 0]) > 0.5, p_loc[:, 1], p_loc[:, 0])
    bld = side & (cls == BUILDING)
    win = bld & ((p_loc[:, 2] + half[:, 2]) % 3.0 > 1.2) & ((along % 2.5) > 1.0) & (p_loc[:, 2] + half[:, 2] > 1.0)
    col[win] = [0.25, 0.30, 0.40]
    car = side & (cls == VEHICLE)
    col[car & (p_loc[:, 2] > 0.15 * half[:, 2])] *= 0.45  # glass
    col[car & (n_loc[:, 0] > 0.5) & (p_loc[:, 2] < 0.15 * half[:, 2])] = [1.0, 0.95, 0.7]  # headlights: front
    col[car & (n_loc[:, 0] < -0.5) & (p_loc[:, 2] < 0.15 * half[:, 2])] = [0.9, 0.05, 0.05]  # tail lights: back
    return col


def _ground_texture(scene, xy, cls):
    s, l = world_to_road(scene, xy)
    col = CLASS_COLORS[cls].copy()
    dash = (np.abs(np.abs(l) - 3.5) < 0.12) & ((s % 6.0) < 3.0)
    marks = dash | (np.abs(l) < 0.15) | (np.abs(np.abs(l) - 7.0) < 0.12)
    col[marks & (cls == ROAD)] = [0.92, 0.92, 0.85]
    tiles = (cls == SIDEWALK) & (((s % 1.5) < 0.08) | ((l % 1.5) < 0.08))
    col[tiles] *= 0.8
    return col * (0.9 + 0.1 * np.cos(2.1 * s + 1.3 * l))[:, None]


def camera_rig(cfg: Config):
    """Six cameras placed like nuScenes'.

    Returns intrinsics (N, 3, 3), cam2ego (N, 4, 4) and the names (N,).
    """
    rig = [  # name, x, y, z in the ego frame (m), yaw (deg), horizontal fov (deg)
        ("front", 1.5, 0.0, 1.5, 0.0, cfg.camera_fov),
        ("front_right", 1.3, -0.5, 1.5, -55.0, cfg.camera_fov),
        ("front_left", 1.3, 0.5, 1.5, 55.0, cfg.camera_fov),
        ("back", -1.0, 0.0, 1.5, 180.0, cfg.back_camera_fov),
        ("back_left", -0.6, 0.5, 1.5, 110.0, cfg.camera_fov),
        ("back_right", -0.6, -0.5, 1.5, -110.0, cfg.camera_fov),
    ]
    hgt, wid = cfg.image_size
    K = np.zeros((6, 3, 3))
    cam2ego = np.tile(np.eye(4), (6, 1, 1))
    for i, (_, x, y, z, yaw, fov) in enumerate(rig):
        f = (wid / 2) / math.tan(math.radians(fov) / 2)  # the image spans u in [-0.5, wid - 0.5]
        K[i] = [[f, 0, (wid - 1) / 2], [0, f, (hgt - 1) / 2], [0, 0, 1]]
        c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
        # columns: the camera's x (right), y (down) and z (forward) axes in the ego frame
        cam2ego[i, :3, :3] = [[s, 0, c], [-c, 0, s], [0, -1, 0]]
        cam2ego[i, :3, 3] = [x, y, z]
    return K, cam2ego, [r[0] for r in rig]


LIDAR_HEIGHT = 1.8  # m, the LiDAR spins on the roof at ego (0, 0, 1.8)


def lidar_dirs(cfg: Config) -> np.ndarray:
    """Unit beam directions (beams * azimuths, 3) in the ego frame."""
    el = np.radians(np.linspace(cfg.lidar_elevation[0], cfg.lidar_elevation[1], cfg.lidar_beams))
    az = np.arange(cfg.lidar_azimuths) * (2 * math.pi / cfg.lidar_azimuths)
    el, az = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)


def lidar_sweep(scene: Scene, t: float, cfg: Config):
    """One LiDAR revolution at time t seconds (taken as instantaneous).

    Returns points (P, 3) in the ego frame at t and their class ids (P,).
    """
    pose = ego_pose(scene, t)
    origin = pose[:3, :3] @ [0, 0, LIDAR_HEIGHT] + pose[:3, 3]
    d_ego = lidar_dirs(cfg)
    rng, cls = np.empty(len(d_ego)), np.empty(len(d_ego), int)
    for sector in np.array_split(np.arange(len(d_ego)).reshape(cfg.lidar_beams, -1), 8, axis=1):
        sector = sector.ravel()  # cast 45 degree sectors separately, so that culling works
        rng[sector], cls[sector], _, _ = cast_rays(scene, t, origin, d_ego[sector] @ pose[:3, :3].T)
    ok = rng < cfg.lidar_range
    return d_ego[ok] * rng[ok, None] + [0, 0, LIDAR_HEIGHT], cls[ok]


def render_cameras(scene: Scene, t: int, cfg: Config) -> dict:
    """The six cameras at keyframe t (render_frame without the LiDAR)."""
    tsec = t * cfg.keyframe_dt
    pose = ego_pose(scene, tsec)
    K, cam2ego, _ = camera_rig(cfg)
    hgt, wid = cfg.image_size
    v, u = np.meshgrid(np.arange(hgt), np.arange(wid), indexing="ij")
    pix = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3).astype(float)  # (H*W, 3) pixel centres
    images, depth = [], []
    for i in range(len(K)):
        cam2world = pose @ cam2ego[i]
        d = (pix @ np.linalg.inv(K[i]).T) @ cam2world[:3, :3].T  # (H*W, 3), camera-z component 1
        z, _, normal, color = cast_rays(scene, tsec, cam2world[:3, 3], d)
        length = np.linalg.norm(d, axis=1)  # metres per unit of depth along each ray
        light = 0.45 + 0.55 * np.clip(normal @ SUN, 0, 1)
        fog = np.exp(-np.where(np.isfinite(z), z * length, np.inf) / 60.0)[:, None]
        sky = SKY * (1.0 - 0.25 * np.clip(-d[:, 2:3] / length[:, None], -1, 1))
        rgb = np.where(np.isfinite(z)[:, None], (color * light[:, None]) * fog + sky * (1 - fog), sky)
        images.append(rgb.reshape(hgt, wid, 3).transpose(2, 0, 1))
        depth.append(z.reshape(hgt, wid))
    return dict(
        images=np.clip(np.stack(images), 0, 1).astype(np.float32),
        depth=np.stack(depth).astype(np.float32),
        intrinsics=K.astype(np.float32),
        cam2ego=cam2ego.astype(np.float32),
        ego2world=pose,
    )


def render_frame(scene: Scene, t: int, cfg: Config) -> dict:
    """Sensor data of keyframe t: six shaded images, depth maps, LiDAR, poses.

    Returns images (N, 3, H, W) float32 in [0, 1]; depth (N, H, W) metres along
    each camera's z axis (inf = nothing hit); intrinsics (N, 3, 3); cam2ego
    (N, 4, 4); lidar (P, 3) ego frame; lidar_labels (P,); ego2world (4, 4).
    """
    frame = render_cameras(scene, t, cfg)
    frame["lidar"], frame["lidar_labels"] = lidar_sweep(scene, t * cfg.keyframe_dt, cfg)
    frame["lidar"] = frame["lidar"].astype(np.float32)
    return frame


# ---- 4. Labels --------------------------------------------------------------
# Pre-training labels need no human (paper Sec. 3.1.2): LiDAR sweeps of several
# keyframes around a keyframe, and the sweeps between them, are moved into one
# ego frame with the poses and voxelized into binary occupancy. Static things
# line up; moving cars smear along their path, as in real fused LiDAR. The 4D
# targets are the fused occupancy now and at F future keyframes, all in the
# ego frame of *now*, so "the world stays still" is a well-defined baseline.
# The downstream labels (dense semantics, boxes) come from the scene geometry,
# standing in for human annotation.


def fuse_lidar(scene: Scene, t: int, cfg: Config, num_keyframes=None, frame=None, cache=None, with_labels=False):
    """LiDAR of `num_keyframes` keyframes centred on keyframe t, plus the sweeps
    between them, in the ego frame of keyframe `frame` (default t).

    Returns points (P, 3), and their class ids (P,) if `with_labels`. Pass the
    same `cache` dict for calls on one scene to cast every sweep only once.
    """
    n = cfg.fused_keyframes if num_keyframes is None else num_keyframes
    if n < 1 or n % 2 == 0:
        raise ValueError(f"num_keyframes = {n}: must be odd and >= 1 (a window centred on keyframe t)")
    half, per = (n - 1) // 2, cfg.sweeps_between + 1
    cache = {} if cache is None else cache
    world2frame = np.linalg.inv(ego_pose(scene, (t if frame is None else frame) * cfg.keyframe_dt))
    points, labels = [], []
    for k in range((t - half) * per, (t + half) * per + 1):  # sweep k is at time k * dt / per
        if k not in cache:
            tsec = k * cfg.keyframe_dt / per
            p, c = lidar_sweep(scene, tsec, cfg)
            pose = ego_pose(scene, tsec)
            cache[k] = (p @ pose[:3, :3].T + pose[:3, 3], c)  # ego(t_k) -> world
        points.append(cache[k][0])
        labels.append(cache[k][1])
    points = np.concatenate(points) @ world2frame[:3, :3].T + world2frame[:3, 3]  # world -> ego(frame)
    return (points, np.concatenate(labels)) if with_labels else points


def voxelize(points: np.ndarray, cfg: Config) -> np.ndarray:
    """Binary occupancy (D, H, W) of points (P, 3) in the ego frame; (Z, Y, X) order."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"voxelize expects points of shape (P, 3), got {points.shape}")
    D, H, W = cfg.grid_shape
    idx = np.floor((points - cfg.pc_range[:3]) / cfg.voxel_size).astype(np.int64)  # (P, 3) as (ix, iy, iz)
    inside = np.all((idx >= 0) & (idx < [W, H, D]), axis=1)  # floor, not truncation: -0.3 is -1, dropped
    grid = np.zeros(cfg.grid_shape, bool)
    grid[idx[inside, 2], idx[inside, 1], idx[inside, 0]] = True
    return grid


def occupancy_targets(scene: Scene, t: int, cfg: Config, cache: dict | None = None) -> np.ndarray:
    """4D occupancy targets (T, D, H, W) bool: fused LiDAR at keyframes t, t+1,
    ..., t+F, every one in the ego frame of keyframe t."""
    cache = {} if cache is None else cache
    frames = [fuse_lidar(scene, t + k, cfg, frame=t, cache=cache) for k in range(1 + cfg.future_frames)]
    return np.stack([voxelize(points, cfg) for points in frames])


MOVING_MARGIN = 2  # voxels of free space around moving objects counted by moving-object IoU


def voxel_centers(cfg: Config) -> np.ndarray:
    """Ego-frame centre of every voxel, (D, H, W, 3) as (x, y, z)."""
    D, H, W = cfg.grid_shape
    lo, size = np.array(cfg.pc_range[:3]), np.array(cfg.voxel_size)
    iz, iy, ix = np.meshgrid(np.arange(D), np.arange(H), np.arange(W), indexing="ij")
    return lo + (np.stack([ix, iy, iz], -1) + 0.5) * size


def label_grid(scene: Scene, tsec: float, frame_pose: np.ndarray, cfg: Config, moving_only: bool = False) -> np.ndarray:
    """Class id (D, H, W) of the solid at every voxel centre, with the objects
    where they are at time `tsec` and the grid in the ego frame `frame_pose`
    (ego2world). The ground layer takes the ground's class (road, sidewalk,
    terrain); solids override it. `moving_only` keeps only moving boxes."""
    p = voxel_centers(cfg) @ frame_pose[:3, :3].T + frame_pose[:3, 3]  # (D, H, W, 3) world
    out = np.zeros(cfg.grid_shape, np.int64)
    if not moving_only:
        out[cfg.ground_layer] = ground_class(scene, p[cfg.ground_layer, ..., :2])
    reach = np.linalg.norm(np.array(cfg.pc_range[3:5]) - cfg.pc_range[:2]) / 2  # grid centre to corner
    grid_center = (frame_pose @ [*(np.add(cfg.pc_range[:3], cfg.pc_range[3:]) / 2), 1])[:2]
    centers = boxes_at(scene, tsec)
    keep = np.linalg.norm(centers[:, :2] - grid_center, axis=1) < reach + np.linalg.norm(scene.box_half, axis=1)
    if moving_only:
        keep &= np.linalg.norm(scene.box_velocity, axis=1) > 0
    for k in np.nonzero(keep)[0]:
        c, s = math.cos(scene.box_yaw[k]), math.sin(scene.box_yaw[k])
        rel = p - centers[k]
        loc = np.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1], rel[..., 2]], -1)
        out[np.all((loc >= -scene.box_half[k]) & (loc < scene.box_half[k]), -1)] = scene.box_class[k]
    if not moving_only:
        for c, r in zip(scene.sphere_center, scene.sphere_radius):
            if np.linalg.norm(c[:2] - grid_center) < reach + r:
                out[np.linalg.norm(p - c, axis=-1) < r] = VEGETATION
    return out


def semantic_targets(scene: Scene, t: int, cfg: Config) -> np.ndarray:
    """Dense semantic occupancy (D, H, W) of keyframe t, class ids in the ego
    frame: the "human annotation" a labelled dataset would provide."""
    return label_grid(scene, t * cfg.keyframe_dt, ego_pose(scene, t * cfg.keyframe_dt), cfg)


def moving_masks(scene: Scene, t: int, cfg: Config) -> np.ndarray:
    """(T, D, H, W) bool: where moving-object IoU is counted. Horizon k: the
    voxels a moving object fills at keyframe t or at t + k (ego frame of t),
    widened by MOVING_MARGIN voxels in x and y. Without the margin, nearly all
    counted voxels are occupied in the (smeared) target, and predicting "all
    occupied" would beat any forecast; with it, free space around the cars
    counts too, so a blurry or a stale forecast pays. The ground layer is left
    out: the road under a car is occupied whether or not the car is there."""
    pose = ego_pose(scene, t * cfg.keyframe_dt)
    now = label_grid(scene, t * cfg.keyframe_dt, pose, cfg, moving_only=True) > 0
    later = [label_grid(scene, (t + k) * cfg.keyframe_dt, pose, cfg, True) for k in range(1, 1 + cfg.future_frames)]
    masks = np.stack([now] + [now | (m > 0) for m in later])  # (T, D, H, W)
    r, (_, H, W) = MOVING_MARGIN, cfg.grid_shape
    padded = np.pad(masks, ((0, 0), (0, 0), (r, r), (r, r)))
    shifts = [
        padded[..., r + dy : r + dy + H, r + dx : r + dx + W] for dy in range(-r, r + 1) for dx in range(-r, r + 1)
    ]
    masks = np.any(shifts, axis=0)
    masks[:, cfg.ground_layer] = False
    return masks


def vehicle_boxes(scene: Scene, t: int, cfg: Config) -> np.ndarray:
    """Vehicles whose centre lies in the grid at keyframe t, in its ego frame:
    (M, 9) as (x, y, z, length, width, height, yaw, vx, vy). Velocity is the
    world velocity (parked cars: 0) expressed in ego axes."""
    pose = ego_pose(scene, t * cfg.keyframe_dt)
    world2ego = np.linalg.inv(pose)
    c = boxes_at(scene, t * cfg.keyframe_dt) @ world2ego[:3, :3].T + world2ego[:3, 3]
    x0, y0, _, x1, y1, _ = cfg.pc_range
    keep = (scene.box_class == VEHICLE) & (c[:, 0] >= x0) & (c[:, 0] < x1) & (c[:, 1] >= y0) & (c[:, 1] < y1)
    ego_yaw = math.atan2(pose[1, 0], pose[0, 0])
    yaw = (scene.box_yaw[keep] - ego_yaw + math.pi) % (2 * math.pi) - math.pi
    vel = scene.box_velocity[keep] @ world2ego[:2, :2].T
    return np.concatenate([c[keep], 2 * scene.box_half[keep], yaw[:, None], vel], 1)


# ---- 5. Datasets ------------------------------------------------------------
# A sample is one keyframe: the six images and the rig (what the model sees)
# and its labels. Scenes are split by seed into three disjoint pools, so no
# held-out frame ever shares a street with a training frame. The unlabelled
# pool is the largest, as in practice (image-LiDAR pairs are free, 3D labels
# are not).

LABELS = ("occupancy", "semantic", "moving", "boxes")

MAX_BOXES = 32  # boxes per sample are padded with NaN rows to this many


def scene_seeds(cfg: Config, pool: str) -> list:
    """Disjoint scene seeds for the pools 'pretrain', 'labelled' and 'eval'."""
    offset, count = {
        "pretrain": (0, cfg.pretrain_scenes),
        "labelled": (100_000, cfg.labelled_scenes),
        "eval": (200_000, cfg.eval_scenes),
    }[pool]
    return [cfg.seed * 1_000_000 + offset + i for i in range(count)]


def scene_samples(cfg: Config, seed: int, labels=LABELS) -> dict:
    """Every keyframe of the scene `seed`, stacked: images (S, N, 3, H, W)
    uint8, intrinsics (S, N, 3, 3), cam2ego (S, N, 4, 4), and the labels asked
    for: occupancy (S, T, D, H, W) bool, semantic (S, D, H, W) int8, moving
    (S, T, D, H, W) bool, boxes (S, MAX_BOXES, 9) NaN-padded."""
    scene, cache, out = make_scene(cfg, seed), {}, {}
    for t in range(cfg.keyframes_per_scene):
        frame = render_cameras(scene, t, cfg)
        sample = dict(
            images=np.round(frame["images"] * 255).astype(np.uint8),
            intrinsics=frame["intrinsics"],
            cam2ego=frame["cam2ego"],
            scene=np.int64(seed),
            keyframe=np.int64(t),
        )
        if "occupancy" in labels:
            sample["occupancy"] = occupancy_targets(scene, t, cfg, cache)
        if "semantic" in labels:
            sample["semantic"] = semantic_targets(scene, t, cfg).astype(np.int8)
        if "moving" in labels:
            sample["moving"] = moving_masks(scene, t, cfg)
        if "boxes" in labels:
            boxes = vehicle_boxes(scene, t, cfg)[:MAX_BOXES]
            sample["boxes"] = np.concatenate([boxes, np.full((MAX_BOXES - len(boxes), 9), np.nan)]).astype(np.float32)
        for k, v in sample.items():
            out.setdefault(k, []).append(v)
    return {k: np.stack(v) for k, v in out.items()}


def build_dataset(cfg: Config, seeds, labels=LABELS, workers: int = 0) -> dict:
    """The samples of all scenes in `seeds`, concatenated (see scene_samples).
    workers > 1 renders scenes in parallel processes (same result)."""
    seeds = list(seeds)
    if workers > 1 and len(seeds) > 1:
        import multiprocessing

        with multiprocessing.get_context("spawn" if sys.platform == "darwin" else "fork").Pool(
            min(workers, len(seeds))
        ) as pool:
            parts = pool.starmap(scene_samples, [(cfg, s, labels) for s in seeds])
    else:
        parts = [scene_samples(cfg, s, labels) for s in seeds]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def subset(data: dict, fraction: float) -> dict:
    """The samples of the first ceil(fraction * scenes) scenes: a label
    fraction is taken by scene, never by frame."""
    scenes = list(dict.fromkeys(data["scene"].tolist()))
    keep = np.isin(data["scene"], scenes[: max(1, math.ceil(fraction * len(scenes) - 1e-9))])
    return {k: v[keep] for k, v in data.items()}


def write_atomic(path: str, write):
    """Write a file whole or not at all: write(tmp_path), then rename over `path`."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)), suffix=os.path.splitext(path)[1])
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)  # mkstemp makes files private; results and checkpoints are ordinary files
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


# data_tiny/: a few sequences saved with every array, for the notebooks and
# tests. The test suite regenerates it and compares, so it cannot drift.
TINY_SEEDS = (7, 8)
DATA_FIELDS = (
    "pc_range",
    "voxel_size",
    "keyframe_dt",
    "sweeps_between",
    "fused_keyframes",
    "future_frames",
    "keyframes_per_scene",
    "image_size",
    "camera_fov",
    "back_camera_fov",
    "lidar_beams",
    "lidar_elevation",
    "lidar_azimuths",
    "lidar_range",
    "moving_cars_per_lane",
)  # the Config fields the data depend on
TINY_README = """# data_tiny

Written by `python uniworld.py --make-data data_tiny` (the default Config);
`uniworld.load_data_tiny()` reads it back. One file, `scenes.npz`, holds
{n} samples (keyframes) of the scenes with seeds {seeds}:

| array | shape | meaning |
|---|---|---|
| images | (S, 6, 3, H, W) uint8 | the six camera images |
| depth | (S, 6, H, W) float16 | depth along each camera's z axis, m (inf = sky) |
| intrinsics, cam2ego | (S, 6, 3, 3), (S, 6, 4, 4) | the camera rig |
| ego2world | (S, 4, 4) | the ego pose |
| lidar, lidar_labels | (P, 3), (P,) | one LiDAR sweep per sample, ego frame, class ids; |
| lidar_count | (S,) | sample i owns points sum(count[:i]) .. sum(count[:i+1]) |
| occupancy | (S, T, D, H, W) bool | fused-LiDAR occupancy now and at F future keyframes |
| semantic | (S, D, H, W) int8 | class ids (CLASSES in uniworld.py) |
| moving | (S, T, D, H, W) bool | the voxels where moving-object IoU is counted |
| boxes | (S, 32, 9) float32 | vehicles (x, y, z, l, w, h, yaw, vx, vy), NaN rows pad |
| scene, keyframe | (S,) | the scene seed and keyframe index of each sample |
| config | str | the Config fields the data depend on (DATA_FIELDS), as JSON |
"""


def make_data_tiny(path: str, cfg: Config | None = None):
    """Write data_tiny/ (scenes.npz and its README) for the scenes TINY_SEEDS."""
    cfg = cfg or Config()
    data = build_dataset(cfg, TINY_SEEDS)
    frames = [render_frame(make_scene(cfg, int(s)), int(t), cfg) for s, t in zip(data["scene"], data["keyframe"])]
    data.update(
        depth=np.stack([f["depth"] for f in frames]).astype(np.float16),
        ego2world=np.stack([f["ego2world"] for f in frames]),
        lidar=np.concatenate([f["lidar"] for f in frames]),
        lidar_labels=np.concatenate([f["lidar_labels"] for f in frames]).astype(np.int8),
        lidar_count=np.array([len(f["lidar"]) for f in frames]),
        config=json.dumps({k: getattr(cfg, k) for k in DATA_FIELDS}),
    )
    write_atomic(os.path.join(path, "scenes.npz"), lambda p: np.savez_compressed(p, **data))
    readme = TINY_README.format(n=len(frames), seeds=", ".join(map(str, TINY_SEEDS)))
    write_atomic(os.path.join(path, "README.md"), lambda p: open(p, "w").write(readme))


def load_data_tiny(path: str = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data_tiny")) -> dict:
    """Read data_tiny/scenes.npz; a missing, corrupt or outdated file raises
    an error that says how to regenerate it."""
    fix = f"regenerate it with `python uniworld.py --make-data {path}`"
    file = os.path.join(path, "scenes.npz")
    try:
        with np.load(file) as npz:
            data = {k: npz[k] for k in npz.files}
    except FileNotFoundError:
        raise FileNotFoundError(f"{file} does not exist: {fix}") from None
    except Exception as e:
        raise ValueError(f"{file} is not a readable .npz file ({e}): {fix}") from None
    missing = set(LABELS + ("images", "depth", "lidar", "config")) - set(data)
    if missing:
        raise ValueError(f"{file} lacks the arrays {sorted(missing)}: {fix}")
    if json.loads(str(data["config"])) != json.loads(json.dumps({k: getattr(Config(), k) for k in DATA_FIELDS})):
        raise ValueError(f"{file} was made with other world, sensor or label settings than this Config's: {fix}")
    return data


def to_device(data: dict, idx, device, keys=("images", "intrinsics", "cam2ego")):
    """Samples idx of `data` as tensors; images become float in [0, 1]. The
    arrays are copied into torch's own (64-byte aligned) memory: results of
    vectorised kernels must not depend on where NumPy happened to put a batch."""
    out = {k: torch.tensor(data[k][idx], device=device) for k in keys}
    if "images" in out:
        out["images"] = out["images"].float() / 255
    return out


# ---- 6. Model ---------------------------------------------------------------
# Paper Sec. 3.1 on top of LSS: a shared CNN turns every camera image into
# context features and a depth distribution over Dd bins; the lift puts each
# feature at every depth along its pixel's ray, weighted by the depth
# probability (an outer product); the splat sums the lifted features into BEV
# cells; a 2D CNN encodes the BEV. The occupancy decoder reshapes the BEV
# channels into height (C = C' * D) and runs 3D convolutions to 1 + F logit
# volumes. Only `encoder` is kept after pre-training; heads are per task.


def frustum_points(cfg: Config, intrinsics: torch.Tensor, cam2ego: torch.Tensor) -> torch.Tensor:
    """Ego-frame 3D point of every feature cell and depth bin.

    intrinsics (..., N, 3, 3), cam2ego (..., N, 4, 4) -> (..., N, Dd, h, w, 3).
    Cell (i, j) covers input pixels [s*j, s*j + s - 1] (s = feature_stride),
    so its centre is at u = s*j + (s - 1) / 2 (likewise v); bin k sits at its
    centre depth d_k = min + (k + 1/2) * step along the camera z axis. (The
    encoder's padded 3x3 stride-2 convolutions centre cell j's receptive field
    on pixel s*j, 1.5 pixels up and left of this; the features are learned,
    and LSS implementations differ on where a cell sits too.)
    """
    s, (h, w) = cfg.feature_stride, cfg.feature_size
    d0, _, ds = cfg.depth_bins
    like = dict(device=intrinsics.device, dtype=intrinsics.dtype)
    depth = d0 + (torch.arange(cfg.num_depth_bins, **like) + 0.5) * ds  # (Dd,)
    v = s * torch.arange(h, **like) + (s - 1) / 2
    u = s * torch.arange(w, **like) + (s - 1) / 2
    vv, uu = torch.meshgrid(v, u, indexing="ij")
    pix = torch.stack([uu, vv, torch.ones_like(uu)], -1)  # (h, w, 3) homogeneous pixel centres
    rays = torch.einsum("...ij,hwj->...hwi", torch.linalg.inv(intrinsics), pix)  # (..., N, h, w, 3), z = 1
    pts = rays[..., None, :, :, :] * depth[:, None, None, None]  # (..., N, Dd, h, w, 3) camera frame
    R, t = cam2ego[..., :3, :3], cam2ego[..., :3, 3]
    return torch.einsum("...ij,...dhwj->...dhwi", R, pts) + t[..., None, None, None, :]


def splat(features: torch.Tensor, points: torch.Tensor, cfg: Config) -> torch.Tensor:
    """Sum features (B, P, C) lying at ego points (B, P, 3) into BEV cells.

    Floor indexing on x and y; points outside the grid on any axis (z too) are
    dropped. Returns (B, C, H, W). One index_add_ over flattened cell ids: exact
    and simpler than the cumsum trick of the original LSS code.
    """
    B, P, C = features.shape
    _, H, W = cfg.grid_shape
    cell, inside = bev_cells(points, cfg)
    cell = torch.where(inside, cell, B * H * W)  # points outside go to one extra row, cut off below
    bev = features.new_zeros(B * H * W + 1, C).index_add_(0, cell.flatten(), features.flatten(0, 1))
    return bev[:-1].view(B, H, W, C).permute(0, 3, 1, 2)  # (B, C, H, W)


def bev_cells(points: torch.Tensor, cfg: Config):
    """Ego points (B, P, 3) -> flat index into (B, H, W) of each point's BEV cell
    (B, P), and whether the point lies inside the grid on every axis (B, P)."""
    D, H, W = cfg.grid_shape
    lo = torch.tensor(cfg.pc_range[:3], device=points.device, dtype=points.dtype)
    size = torch.tensor(cfg.voxel_size, device=points.device, dtype=points.dtype)
    idx = torch.floor((points - lo) / size).long()  # (B, P, 3) as (ix, iy, iz)
    inside = (idx >= 0).all(-1) & (idx[..., 0] < W) & (idx[..., 1] < H) & (idx[..., 2] < D)
    batch = torch.arange(len(points), device=points.device)[:, None]
    return (batch * H + idx[..., 1]) * W + idx[..., 0], inside


def conv_bn(c_in, c_out, stride=1, dilation=1, dims=2):
    conv = (nn.Conv2d if dims == 2 else nn.Conv3d)(c_in, c_out, 3, stride, dilation, dilation, bias=False)
    return nn.Sequential(conv, (nn.BatchNorm2d if dims == 2 else nn.BatchNorm3d)(c_out), nn.ReLU(inplace=True))


class ImageEncoder(nn.Module):
    """Shared by all cameras: (B*N, 3, Hi, Wi) -> depth logits (B*N, Dd, h, w)
    and context (B*N, C, h, w). Dilations give a receptive field of ~63 pixels,
    enough to see where an object meets the ground (which tells its depth)."""

    def __init__(self, cfg: Config):
        super().__init__()
        c = cfg.image_channels
        assert cfg.feature_stride == 4, "the encoder's two stride-2 convolutions make feature_stride 4"
        self.trunk = nn.Sequential(
            conv_bn(3, c // 2, 2),
            conv_bn(c // 2, c, 2),
            conv_bn(c, c),
            conv_bn(c, c, dilation=2),
            conv_bn(c, c, dilation=4),
        )
        self.head = nn.Conv2d(c, cfg.num_depth_bins + cfg.context_channels, 1)
        self.num_bins = cfg.num_depth_bins

    def forward(self, x):
        out = self.head(self.trunk(x))
        return out[:, : self.num_bins], out[:, self.num_bins :]


class BEVEncoder(nn.Module):
    """A small 2D U-Net on the BEV grid: (B, C, H, W) -> (B, bev_channels, H, W).
    Two downsamplings give a receptive field of about +-12 cells: enough to
    move a car's features to where it will be a second or two later. The last
    layer is 1x1, as a 3x3 at full resolution would cost half the step."""

    def __init__(self, cfg: Config):
        super().__init__()
        c = cfg.bev_width
        self.inp = conv_bn(cfg.context_channels + 2, c)  # + the two coordinate channels
        self.down1 = nn.Sequential(conv_bn(c, c, 2), conv_bn(c, c))  # (H/2, W/2)
        self.down2 = nn.Sequential(conv_bn(c, c, 2), conv_bn(c, c))  # (H/4, W/4)
        self.up1 = conv_bn(2 * c, c)
        c_out = cfg.bev_channels
        self.up0 = nn.Sequential(nn.Conv2d(2 * c, c_out, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))

    def forward(self, x):
        x0 = self.inp(x)  # (B, c, H, W)
        x1 = self.down1(x0)  # (B, c, H/2, W/2)
        x2 = self.down2(x1)  # (B, c, H/4, W/4)
        x1 = self.up1(torch.cat([x1, F.interpolate(x2, size=x1.shape[-2:], mode="bilinear")], 1))
        return self.up0(torch.cat([x0, F.interpolate(x1, size=x0.shape[-2:], mode="bilinear")], 1))


class Encoder(nn.Module):
    """Image encoder + LSS view transform + BEV encoder: the part pre-training
    trains and fine-tuning inherits. (B, N, 3, Hi, Wi) -> (B, bev_channels, H, W)."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        self.image_encoder = ImageEncoder(cfg)
        self.bev_encoder = BEVEncoder(cfg)
        # The BEV cells' (x, y) centres, scaled to [-1, 1], as two extra input channels: a fixed positional
        # encoding (BEVFormer learns one). Convolutions alone cannot tell one lane from another, and here
        # where a car is says which way and how fast it drives.
        _, H, W = cfg.grid_shape
        y, x = torch.meshgrid(torch.linspace(-1, 1, H), torch.linspace(-1, 1, W), indexing="ij")
        self.register_buffer("bev_coords", torch.stack([x, y])[None], persistent=False)  # (1, 2, H, W)

    def forward(self, images, intrinsics, cam2ego):
        cfg = self.cfg
        N, (Hi, Wi), (h, w) = 6, cfg.image_size, cfg.feature_size
        expect = {"images": (N, 3, Hi, Wi), "intrinsics": (N, 3, 3), "cam2ego": (N, 4, 4)}
        for name, x in zip(expect, (images, intrinsics, cam2ego)):
            if x.dim() != 1 + len(expect[name]) or tuple(x.shape[1:]) != expect[name] or x.shape[0] != images.shape[0]:
                raise ValueError(
                    f"{name}: expected shape (B, {', '.join(map(str, expect[name]))}), got {tuple(x.shape)}"
                )
        B = images.shape[0]
        depth_logits, context = self.image_encoder(images.flatten(0, 1))  # (B*N, Dd, h, w), (B*N, C, h, w)
        depth = depth_logits.softmax(1)
        lifted = depth[:, :, None] * context[:, None]  # (B*N, Dd, C, h, w): the outer product (lift)
        lifted = lifted.view(B, N, cfg.num_depth_bins, -1, h, w).permute(0, 1, 2, 4, 5, 3)  # (B, N, Dd, h, w, C)
        points = frustum_points(cfg, intrinsics, cam2ego)  # (B, N, Dd, h, w, 3)
        bev = splat(lifted.reshape(B, -1, lifted.shape[-1]), points.reshape(B, -1, 3), cfg)  # (B, C, H, W)
        return self.bev_encoder(torch.cat([bev, self.bev_coords.expand(B, -1, -1, -1)], 1))  # (B, C + 2, H, W) in


class OccupancyDecoder(nn.Module):
    """BEV (B, C, H, W) -> (B, T, D, H, W) logits: reshape the channels into
    height (C = C' * D, paper Sec. 3.1.1), two 3x3x3 convolutions, then a
    per-voxel MLP. Used only in pre-training."""

    def __init__(self, cfg: Config, outputs: int):
        super().__init__()
        c, self.D = cfg.decoder_channels, cfg.grid_shape[0]
        assert cfg.bev_channels == c * self.D, "C = C' * D must hold (Config validates it)"
        self.convs = nn.Sequential(conv_bn(c, 2 * c, dims=3), conv_bn(2 * c, 2 * c, dims=3))
        self.mlp = nn.Sequential(nn.Conv3d(2 * c, 2 * c, 1), nn.ReLU(inplace=True), nn.Conv3d(2 * c, outputs, 1))

    def forward(self, bev):
        B, C, H, W = bev.shape
        x = bev.view(B, C // self.D, self.D, H, W)  # (B, C', D, H, W)
        # channels-last only changes the memory layout: CPU 3D convolutions run ~1.7x faster in it
        return self.mlp(self.convs(x.contiguous(memory_format=torch.channels_last_3d))).contiguous()


class UniWorld(nn.Module):
    """The pre-training model: encoder + occupancy decoder.
    forward(images (B, N, 3, Hi, Wi), intrinsics (B, N, 3, 3), cam2ego (B, N, 4, 4))
    -> occupancy logits (B, T, D, H, W), T = 1 + future_frames."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.encoder = Encoder(cfg)
        self.decoder = OccupancyDecoder(cfg, 1 + cfg.future_frames)

    def forward(self, images, intrinsics, cam2ego):
        return self.decoder(self.encoder(images, intrinsics, cam2ego))


class SemanticHead(nn.Module):
    """Semantic occupancy from BEV: (B, C, H, W) -> (B, K, D, H, W) class
    logits, a 2D convolution whose K * D output channels are read as K classes
    at D heights (channel-to-height, cheaper than 3D convolutions)."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.D = cfg.grid_shape[0]
        self.net = nn.Sequential(
            conv_bn(cfg.bev_channels, cfg.bev_channels), nn.Conv2d(cfg.bev_channels, len(CLASSES) * self.D, 1)
        )

    def forward(self, bev):
        B, _, H, W = bev.shape
        return self.net(bev).view(B, len(CLASSES), self.D, H, W)


DET_CHANNELS = dict(heatmap=1, offset=2, z=1, log_size=3, yaw=2, velocity=2)  # yaw as (sin, cos)


class CenterHead(nn.Module):
    """CenterPoint-style vehicle detection on BEV: (B, C, H, W) -> (B, 11, H, W),
    the channels of DET_CHANNELS: a centre heatmap logit, the centre's offset
    inside its cell, z, log size, yaw and velocity."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.net = nn.Sequential(
            conv_bn(cfg.bev_channels, cfg.bev_channels), nn.Conv2d(cfg.bev_channels, sum(DET_CHANNELS.values()), 1)
        )
        nn.init.constant_(self.net[-1].bias[:1], -2.2)  # start the heatmap at p ~ 0.1 (CenterNet's prior)

    def forward(self, bev):
        return self.net(bev)


class TaskModel(nn.Module):
    """An encoder with a task head: (images, intrinsics, cam2ego) -> head output."""

    def __init__(self, encoder: Encoder, head: nn.Module):
        super().__init__()
        self.encoder, self.head = encoder, head

    def forward(self, images, intrinsics, cam2ego):
        return self.head(self.encoder(images, intrinsics, cam2ego))


# ---- 7. Loss ----------------------------------------------------------------


def focal_loss(logits: torch.Tensor, targets: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0) -> torch.Tensor:
    """Binary focal loss, paper Eq. 1, averaged over frames and voxels:

        loss = -1/(m n) sum_i sum_j alpha_t (1 - p_t)^gamma log(p_t),

    p_t = p and alpha_t = alpha where the voxel is occupied, p_t = 1 - p and
    alpha_t = 1 - alpha where it is empty. log(p_t) is computed from the
    logits (as -BCE-with-logits), so it stays finite for any logit.

    The paper prints alpha = 2 and gamma = 0.25. With alpha_t = 1 - alpha that
    gives every empty voxel the weight -1: the loss is then maximised, not
    minimised, on the ~80% of voxels that are empty, and is unbounded below. The
    values are swapped from Lin et al.'s alpha = 0.25, gamma = 2, which the
    authors' code uses, and so does this one.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(
            f"focal alpha = {alpha}: must lie in [0, 1], or empty voxels get a negative weight "
            "(the paper's alpha = 2 is a typo for 0.25, see focal_loss)"
        )
    if gamma < 0:
        raise ValueError(f"focal gamma = {gamma}: must be >= 0 (the paper's gamma = 0.25 is a typo for 2)")
    if logits.shape != targets.shape:
        raise ValueError(f"logits {tuple(logits.shape)} and targets {tuple(targets.shape)} must have the same shape")
    return focal_terms(logits, targets, alpha, gamma)


def focal_terms(logits: torch.Tensor, targets: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """Eq. 1 without the checks of focal_loss (the loss experiment uses it to
    show what the paper's printed alpha = 2, gamma = 0.25 would do)."""
    targets = targets.to(logits.dtype)
    log_pt = -F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    pt = log_pt.exp()
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return -(alpha_t * (1 - pt) ** gamma * log_pt).mean()


def class_weights(semantic: np.ndarray) -> torch.Tensor:
    """Cross-entropy weights 1 / sqrt(class frequency), normalised so that
    the most frequent class (empty) weighs 1: rare classes still get learnt."""
    freq = np.bincount(semantic.ravel().astype(np.int64), minlength=len(CLASSES)) + 1.0
    return torch.tensor((freq.max() / freq) ** 0.5, dtype=torch.float32)


def semantic_loss(model, data, idx, device, weights):
    batch = to_device(data, idx, device, ("images", "intrinsics", "cam2ego", "semantic"))
    logits = model(batch["images"], batch["intrinsics"], batch["cam2ego"])  # (B, K, D, H, W)
    return F.cross_entropy(logits, batch["semantic"].long(), weight=weights.to(device))


# Detection, CenterPoint in miniature: every vehicle is a peak on a BEV heatmap
# (a Gaussian around its centre cell), and its box is regressed at that cell.


def detection_targets(boxes: np.ndarray, cfg: Config):
    """Boxes (B, M, 9) NaN-padded -> heatmap (B, H, W), regression targets
    (B, 10, H, W) in DET_CHANNELS order without the heatmap, and a mask (B, H, W)
    of the centre cells where the regression is trained."""
    B = len(boxes)
    _, H, W = cfg.grid_shape
    heat, reg, mask = np.zeros((B, H, W), np.float32), np.zeros((B, 10, H, W), np.float32), np.zeros((B, H, W), bool)
    yy, xx = np.mgrid[:H, :W]
    for b in range(B):
        for x, y, z, length, width, height, yaw, vx, vy in boxes[b][~np.isnan(boxes[b][:, 0])]:
            fx, fy = (x - cfg.pc_range[0]) / cfg.voxel_size[0], (y - cfg.pc_range[1]) / cfg.voxel_size[1]
            ix, iy = int(math.floor(fx)), int(math.floor(fy))
            gauss = np.exp(-((xx - ix) ** 2 + (yy - iy) ** 2) / 2.0)  # sigma = 1 cell; exactly 1 at the centre
            heat[b] = np.maximum(heat[b], gauss)
            reg[b, :, iy, ix] = [
                fx - ix,
                fy - iy,
                z,
                *np.log([length, width, height]),
                math.sin(yaw),
                math.cos(yaw),
                vx,
                vy,
            ]
            mask[b, iy, ix] = True
    return heat, reg, mask


def heatmap_focal_loss(logits: torch.Tensor, heat: torch.Tensor) -> torch.Tensor:
    """CenterNet's variant of the focal loss (gamma = 2) for Gaussian heatmaps:
    centre cells (heat = 1) are positives, the others negatives whose weight
    (1 - heat)^4 shrinks near a centre. Normalised by the number of centres."""
    log_p, log_not_p = F.logsigmoid(logits), F.logsigmoid(-logits)
    p = log_p.exp()
    pos = (heat >= 1.0).to(logits.dtype)
    loss = -(pos * (1 - p) ** 2 * log_p + (1 - pos) * (1 - heat) ** 4 * p**2 * log_not_p).sum()
    return loss / pos.sum().clamp(min=1.0)


def detection_loss(model, data, idx, device):
    batch = to_device(data, idx, device)
    heat, reg, mask = (torch.tensor(a, device=device) for a in detection_targets(data["boxes"][idx], model.encoder.cfg))
    out = model(batch["images"], batch["intrinsics"], batch["cam2ego"])  # (B, 11, H, W)
    reg_loss = F.l1_loss(out[:, 1:].permute(0, 2, 3, 1)[mask], reg.permute(0, 2, 3, 1)[mask]) if mask.any() else 0.0
    return heatmap_focal_loss(out[:, 0], heat) + reg_loss


# ---- 8. Training ------------------------------------------------------------
# Pre-training is label-free: images, poses and fused-LiDAR occupancy only.
# Fine-tuning keeps the pre-trained encoder (image encoder, view transform, BEV
# encoder: every weight under `encoder.`), drops the occupancy decoder, and
# trains a fresh task head on few labelled scenes. Scratch runs are the same
# loop with a freshly initialised encoder.


def seed_everything(seed: int):
    """The one place randomness is seeded (weight init, batch order)."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)


def train(model, loss_fn, data, steps: int, cfg: Config, device="cpu", name="train", log_every=25):
    """AdamW on `loss_fn(model, batch) -> scalar` for `steps` steps of
    cfg.batch_size samples (shuffled epochs). Returns the loss history."""
    model.to(device).train()
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=max(steps, 1), pct_start=0.15)
    n, order, history, start = len(data["images"]), [], [], time.time()
    gen = np.random.default_rng(cfg.seed)
    for step in range(steps):
        if len(order) < cfg.batch_size:
            order = list(gen.permutation(n)) + order
        idx = sorted(order[: cfg.batch_size])
        order = order[cfg.batch_size :]
        loss = loss_fn(model, data, idx)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        history.append(loss.item())
        if log_every and ((step + 1) % log_every == 0 or step + 1 == steps):
            loss_avg, seconds = np.mean(history[-log_every:]), time.time() - start
            print(f"  {name} step {step + 1:4d}/{steps}  loss {loss_avg:.4f}  {seconds:5.1f}s", flush=True)
    return history


def pretrain(cfg: Config, data: dict, device="cpu", steps=None, frames=None, loss=None, log_every=25):
    """Label-free 4D occupancy pre-training (paper Sec. 3.1.2, Eq. 1). `frames` limits
    the supervised horizons (1 = 3D pre-training of the current frame only,
    as Occ-BEV); `loss(logits, targets)` replaces the focal loss. Returns the
    model and its loss history."""
    seed_everything(cfg.seed)
    model = UniWorld(cfg)
    T = 1 + cfg.future_frames if frames is None else frames
    device = torch.device(device)
    loss = loss or (lambda x, t: focal_loss(x, t, cfg.focal_alpha, cfg.focal_gamma))

    def loss_fn(model, data, idx):
        batch = to_device(data, idx, device, ("images", "intrinsics", "cam2ego", "occupancy"))
        logits = model(batch["images"], batch["intrinsics"], batch["cam2ego"])
        return loss(logits[:, :T], batch["occupancy"][:, :T])

    history = train(
        model, loss_fn, data, cfg.pretrain_steps if steps is None else steps, cfg, device, "pretrain", log_every
    )
    return model, history


def finetune(cfg: Config, data: dict, task="semantic", encoder_state=None, device="cpu", steps=None, log_every=25):
    """Fine-tune on a downstream task from scratch (encoder_state None) or from
    a pre-trained encoder's state dict. Returns the model and its loss history."""
    if task not in ("semantic", "detection"):
        raise ValueError(f"task = {task!r}: choose 'semantic' or 'detection'")
    seed_everything(cfg.seed + 1)
    encoder = Encoder(cfg)
    if encoder_state is not None:
        load_state(encoder, encoder_state, "encoder")
    device = torch.device(device)
    if task == "semantic":
        model, weights = TaskModel(encoder, SemanticHead(cfg)), class_weights(data["semantic"])
        loss_fn = lambda m, d, i: semantic_loss(m, d, i, device, weights)  # noqa: E731
    else:
        model, loss_fn = TaskModel(encoder, CenterHead(cfg)), lambda m, d, i: detection_loss(m, d, i, device)  # noqa: E731
    name = f"finetune {task} ({'scratch' if encoder_state is None else 'pretrained'})"
    history = train(model, loss_fn, data, cfg.finetune_steps if steps is None else steps, cfg, device, name, log_every)
    return model, history


def load_state(module: nn.Module, state: dict, what: str):
    """load_state_dict that names every missing, unexpected or mis-shaped key."""
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [
        f"{k}: {tuple(state[k].shape)} in the file, {tuple(own[k].shape)} here"
        for k in own
        if k in state and state[k].shape != own[k].shape
    ]
    if missing or unexpected or shapes:
        raise ValueError(
            f"the {what} checkpoint does not fit this config: missing {missing[:5]}, "
            f"unexpected {unexpected[:5]}, shape mismatches {shapes[:5]} "
            "(was it saved with another Config?)"
        )
    module.load_state_dict(state)


def save_checkpoint(model: nn.Module, cfg: Config, path: str):
    write_atomic(path, lambda p: torch.save({"config": dataclasses.asdict(cfg), "state": model.state_dict()}, p))


def load_checkpoint(path: str, cfg: Config) -> UniWorld:
    """A pre-trained UniWorld from `path`; raises if it does not fit `cfg`."""
    model = UniWorld(cfg)
    load_state(model, torch.load(path, map_location="cpu", weights_only=True)["state"], f"pre-training ({path})")
    return model


def encoder_state(model: nn.Module) -> dict:
    """The weights that transfer: image encoder, view transform and BEV encoder."""
    return {k[len("encoder.") :]: v for k, v in model.state_dict().items() if k.startswith("encoder.")}


# ---- 9. Metrics -------------------------------------------------------------


@torch.no_grad()
def predict(model, data, device="cpu", batch_size=8):
    """Model outputs for every sample of `data`, concatenated on the CPU."""
    model.to(device).eval()
    outs = []
    for i in range(0, len(data["images"]), batch_size):
        b = to_device(data, slice(i, i + batch_size), device)
        outs.append(model(b["images"], b["intrinsics"], b["cam2ego"]).cpu())
    return torch.cat(outs)


def iou(pred: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None) -> float:
    """TP / (TP + FP + FN) summed over all samples (optionally only inside mask)."""
    if mask is not None:
        pred, target = pred & mask, target & mask
    tp = np.sum(pred & target)
    union = np.sum(pred | target)
    return float(tp / union) if union else float("nan")


def occupancy_metrics(pred: np.ndarray, data: dict) -> dict:
    """IoU and moving-object IoU per horizon, pred/targets (S, T, D, H, W)."""
    occ, mov = data["occupancy"], data["moving"]
    T = occ.shape[1]
    return dict(
        iou=[iou(pred[:, k], occ[:, k]) for k in range(T)],
        iou_moving=[iou(pred[:, k], occ[:, k], mov[:, k]) for k in range(T)],
    )


def semantic_metrics(pred: np.ndarray, target: np.ndarray) -> dict:
    """Per-class IoU from the confusion matrix summed over the held-out set;
    mIoU averages the non-empty classes."""
    K = len(CLASSES)
    conf = np.bincount(target.ravel().astype(np.int64) * K + pred.ravel(), minlength=K * K).reshape(K, K)
    tp = np.diag(conf)
    ious = tp / np.maximum(conf.sum(0) + conf.sum(1) - tp, 1)
    per_class = {CLASSES[k]: float(ious[k]) for k in range(1, K)}
    return dict(miou=float(np.mean(list(per_class.values()))), per_class_iou=per_class)


def decode_boxes(out: torch.Tensor, cfg: Config, top_k: int = 30) -> list:
    """Head output (B, 11, H, W) -> per sample an array (k, 10): the 9 box
    values and a score. Peaks are cells that are the maximum of their 3x3
    neighbourhood (the "NMS" of CenterPoint); the top_k scores are kept."""
    score = torch.sigmoid(out[:, 0])
    peaks = score * (score == F.max_pool2d(score[:, None], 3, 1, 1)[:, 0])  # (B, H, W)
    _, H, W = cfg.grid_shape
    results = []
    for b in range(len(out)):
        s, flat = peaks[b].flatten().topk(min(top_k, H * W))
        iy, ix = flat // W, flat % W
        o = out[b, :, iy, ix]  # (11, k)
        x = cfg.pc_range[0] + (ix + o[1]) * cfg.voxel_size[0]
        y = cfg.pc_range[1] + (iy + o[2]) * cfg.voxel_size[1]
        yaw = torch.atan2(o[7], o[8])
        boxes = torch.stack([x, y, o[3], o[4].exp(), o[5].exp(), o[6].exp(), yaw, o[9], o[10], s], 1)
        results.append(boxes[s > 0].numpy())
    return results


DIST_THRESHOLDS = (0.5, 1.0, 2.0, 4.0)  # nuScenes centre-distance thresholds, m


def match_boxes(preds: list, gts: list, threshold: float):
    """Greedy matching by score, as nuScenes: predictions of all samples in
    descending score; each takes the nearest (BEV centre distance) unmatched
    ground-truth box of its sample if that is closer than `threshold`.
    Returns is-TP flags in score order, scores, and (pred, gt) box pairs."""
    order = sorted(((p[9], i, j) for i, ps in enumerate(preds) for j, p in enumerate(ps)), key=lambda a: -a[0])
    taken = [np.zeros(len(g), bool) for g in gts]
    tp, scores, pairs = [], [], []
    for score, i, j in order:
        p, g = preds[i][j], gts[i]
        dist = np.where(taken[i], np.inf, np.hypot(g[:, 0] - p[0], g[:, 1] - p[1])) if len(g) else np.array([np.inf])
        k = int(np.argmin(dist))
        hit = dist[k] < threshold
        if hit:
            taken[i][k] = True
            pairs.append((p, g[k]))
        tp.append(hit)
        scores.append(score)
    return np.array(tp, bool), np.array(scores), pairs


def average_precision(tp: np.ndarray, num_gt: int, min_recall=0.1, min_precision=0.1) -> float:
    """nuScenes AP: precision interpolated at recalls 0, 0.01, ..., 1 (0 past
    the largest recall), the part above min_recall and min_precision averaged
    and rescaled so that a perfect detector scores 1."""
    if num_gt == 0 or len(tp) == 0:
        return 0.0
    ctp, cfp = np.cumsum(tp), np.cumsum(~tp)
    prec, rec = ctp / (ctp + cfp), ctp / num_gt
    prec = np.interp(np.linspace(0, 1, 101), rec, prec, right=0)
    prec = np.clip(prec[round(100 * min_recall) + 1 :] - min_precision, 0, None)
    return float(prec.mean() / (1 - min_precision))


def detection_metrics(preds: list, gts: list) -> dict:
    """mAP over DIST_THRESHOLDS; translation, scale, orientation and velocity
    errors of the true positives at 2 m (nuScenes' TP threshold); and an
    NDS-like score. Differences from nuScenes: one class, no attribute error
    (so NDS = (5 mAP + sum of the four (1 - min(1, error))) / 9 instead of
    / 10 with five), and the TP errors are plain means over the TPs (nuScenes
    averages them over the recall range above 10%)."""
    gts = [g[~np.isnan(g[:, 0])] for g in gts]
    num_gt = sum(len(g) for g in gts)
    aps = {d: average_precision(match_boxes(preds, gts, d)[0], num_gt) for d in DIST_THRESHOLDS}
    _, _, pairs = match_boxes(preds, gts, 2.0)
    err = dict(mATE=1.0, mASE=1.0, mAOE=1.0, mAVE=1.0)  # nuScenes' value when nothing matched
    if pairs:
        p, g = np.array([a for a, _ in pairs]), np.array([b for _, b in pairs])
        inter = np.prod(np.minimum(p[:, 3:6], g[:, 3:6]), 1)  # boxes aligned on centre and heading
        dyaw = np.abs((p[:, 6] - g[:, 6] + np.pi) % (2 * np.pi) - np.pi)
        err = dict(
            mATE=float(np.mean(np.hypot(p[:, 0] - g[:, 0], p[:, 1] - g[:, 1]))),
            mASE=float(np.mean(1 - inter / (np.prod(p[:, 3:6], 1) + np.prod(g[:, 3:6], 1) - inter))),
            mAOE=float(np.mean(dyaw)),
            mAVE=float(np.mean(np.hypot(p[:, 7] - g[:, 7], p[:, 8] - g[:, 8]))),
        )
    m_ap = float(np.mean(list(aps.values())))
    nds = (5 * m_ap + sum(1 - min(1.0, e) for e in err.values())) / 9
    return dict(map=m_ap, nds=float(nds), ap={str(d): v for d, v in aps.items()}, **err)


def fit_thresholds(model, data, device, samples=32) -> list:
    """Per horizon, the probability threshold with the best IoU on (a slice of)
    the *training* data; held-out scenes never choose it."""
    part = {k: v[:samples] for k, v in data.items()}
    prob = torch.sigmoid(predict(model, part, device)).numpy()
    grid = np.arange(0.05, 0.95, 0.05)
    return [
        float(max(grid, key=lambda th: iou(prob[:, k] > th, part["occupancy"][:, k]))) for k in range(prob.shape[1])
    ]


def evaluate_pretraining(model, train_data, eval_data, device, frames=None) -> dict:
    """Occupancy IoU per horizon on held-out scenes, over all voxels and over the
    moving-object band, for the model and for two baselines: the static world
    (the current target copied forward) and "all occupied". A model trained on
    `frames` = 1 (3D) knows no future: its current prediction is held still."""
    thresholds = fit_thresholds(model, train_data, device)
    prob = torch.sigmoid(predict(model, eval_data, device)).numpy()  # (S, T, D, H, W)
    if frames == 1:
        prob, thresholds = np.repeat(prob[:, :1], prob.shape[1], 1), thresholds[:1] * prob.shape[1]
    pred = prob > np.array(thresholds)[None, :, None, None, None]
    occ = eval_data["occupancy"]
    static = occupancy_metrics(np.repeat(occ[:, :1], occ.shape[1], 1), eval_data)
    full = occupancy_metrics(np.ones_like(occ), eval_data)
    return dict(
        threshold=thresholds,
        **occupancy_metrics(pred, eval_data),
        static_world_iou=static["iou"],
        static_world_iou_moving=static["iou_moving"],
        full_iou=full["iou"],
        full_iou_moving=full["iou_moving"],
        prob=prob,
    )


def evaluate_finetuned(model, task, eval_data, device) -> dict:
    out = predict(model, eval_data, device)
    if task == "semantic":
        return semantic_metrics(out.argmax(1).numpy(), eval_data["semantic"])
    return detection_metrics(decode_boxes(out, model.encoder.cfg), list(eval_data["boxes"]))


# ---- 10. Plots --------------------------------------------------------------
# Bird's-eye views are drawn with x (forward) up and y (left) to the left, in
# metres, so a plot reads like the view from above the car.


def show_bev(ax, image: np.ndarray, cfg: Config, title: str = "", **imshow):
    """Draw a (H, W) or (H, W, 3) grid indexed [y, x] with x up and y to the left."""
    x0, y0, _, x1, y1, _ = cfg.pc_range
    ax.imshow(np.swapaxes(image, 0, 1)[:, ::-1], origin="lower", extent=(y1, y0, x0, x1), **imshow)
    ax.set(title=title, xlabel="y (m, left)", ylabel="x (m, forward)")
    return ax


def semantic_bev(semantic: np.ndarray) -> np.ndarray:
    """(D, H, W) class ids -> (H, W, 3) colours of the highest non-empty voxel."""
    top = np.zeros(semantic.shape[1:], int)
    for layer in semantic:
        top = np.where(layer > 0, layer, top)
    return CLASS_COLORS[top]


def draw_boxes(ax, boxes: np.ndarray, color="k"):
    """Footprints of boxes (M, >=7) (x, y, z, l, w, h, yaw, ...) on a show_bev axis, with a heading tick."""
    limits = ax.get_xlim(), ax.get_ylim()
    for x, y, _, length, width, _, yaw in boxes[~np.isnan(boxes[:, 0]), :7]:
        c, s = math.cos(yaw), math.sin(yaw)
        corners = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1], [1, 1]]) * [length / 2, width / 2]
        pts = corners @ [[c, s], [-s, c]] + [x, y]
        ax.plot(pts[:, 1], pts[:, 0], color=color, lw=1)
        ax.plot([y, y + s * length / 2], [x, x + c * length / 2], color=color, lw=1)
    ax.set(xlim=limits[0], ylim=limits[1])  # boxes half outside the grid do not stretch the view


def plot_cameras(images: np.ndarray, cfg: Config):
    """The six images (N, 3, H, W) in the nuScenes layout: front row, back row."""
    import matplotlib.pyplot as plt

    names = camera_rig(cfg)[2]
    fig, axes = plt.subplots(2, 3, figsize=(12, 4.2))
    for ax, name in zip(axes.flat, ("front_left", "front", "front_right", "back_right", "back", "back_left")):
        img = images[names.index(name)]
        ax.imshow(np.moveaxis(img, 0, -1))
        ax.set_title(name)
        ax.axis("off")
    fig.tight_layout()
    return fig


def plot_occupancy(prob: np.ndarray, target: np.ndarray, cfg: Config, threshold=0.5):
    """Rows: target, prediction, static world (the current target copied);
    columns: horizons. Each panel is the BEV of voxels above the ground layer."""
    import matplotlib.pyplot as plt

    T = target.shape[0]
    rows = [
        ("target", target),
        ("4D prediction", prob > np.reshape(threshold, (-1, 1, 1, 1))),
        ("static world", np.repeat(target[:1], T, 0)),
    ]
    fig, axes = plt.subplots(3, T, figsize=(3 * T, 9), squeeze=False)
    z0 = cfg.ground_layer + 1  # the first layer above the ground
    for r, (name, occ) in enumerate(rows):
        for k in range(T):
            show_bev(
                axes[r, k],
                occ[k, z0:].sum(0),
                cfg,
                f"{name}, +{k * cfg.keyframe_dt:.1f} s",
                cmap="viridis",
                vmin=0,
                vmax=occ.shape[1] - z0,
            )
            axes[r, k].label_outer()
    fig.tight_layout()
    return fig


def plot_losses(histories: dict):
    """Loss curves, one panel per run name."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(histories), figsize=(4 * len(histories), 3), squeeze=False)
    for ax, (name, runs) in zip(axes[0], histories.items()):
        for label, h in runs.items():
            ax.plot(h, label=label, lw=1)
        ax.set(title=name, xlabel="step", ylabel="loss", yscale="log")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def plot_detections(semantic: np.ndarray, boxes: np.ndarray, detections: np.ndarray, cfg: Config, min_score=0.3):
    """The semantic target with the true boxes, and the detections over them."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 4.5))
    show_bev(axes[0], semantic_bev(semantic), cfg, "semantic target, true boxes")
    show_bev(axes[1], semantic_bev(semantic) * 0.4 + 0.6, cfg, f"detections (red, score > {min_score}) and truth")
    for ax in axes:
        draw_boxes(ax, boxes)
    draw_boxes(axes[1], detections[detections[:, 9] > min_score], "red")
    fig.tight_layout()
    return fig


def save_figure(fig, path):
    import matplotlib.pyplot as plt

    write_atomic(path, lambda p: fig.savefig(p, dpi=90))
    plt.close(fig)


# ---- 11. Demo, experiments, command line ------------------------------------


def quick(cfg: Config) -> Config:
    """A tiny budget that runs every step in seconds (the tests, --quick); its numbers mean nothing."""
    return dataclasses.replace(
        cfg,
        pretrain_steps=4,
        finetune_steps=3,
        pretrain_scenes=2,
        labelled_scenes=2,
        eval_scenes=1,
        keyframes_per_scene=2,
    )


def fine_tune_and_score(cfg, lab, ev, fraction, task, state, device, log_every=0) -> dict:
    part = subset(lab, fraction)
    model, history = finetune(cfg, part, task, state, device, log_every=log_every)
    scenes = len(set(part["scene"].tolist()))
    init = "scratch" if state is None else "pretrained"
    return dict(
        init=init,
        label_fraction=fraction,
        scenes=scenes,
        **evaluate_finetuned(model, task, ev, device),
        loss=history,
        model=model,
    )


def pair(rows, key, fraction):
    """(scratch, pre-trained) values of `key` at `fraction`."""
    return tuple(
        next(r[key] for r in rows if r["label_fraction"] == fraction and r["init"] == i)
        for i in ("scratch", "pretrained")
    )


def run_demo(cfg: Config, out: str, device="cpu", workers: int = 2) -> dict:
    """The whole method on the toy, from rendering to results.json and figures in `out`."""
    start = time.time()
    print(
        f"UniWorld demo, seed {cfg.seed}: {cfg.pretrain_scenes} unlabelled, {cfg.labelled_scenes} labelled and "
        f"{cfg.eval_scenes} held-out scenes, {cfg.keyframes_per_scene} keyframes each"
    )
    pre = build_dataset(cfg, scene_seeds(cfg, "pretrain"), ("occupancy",), workers)
    lab = build_dataset(cfg, scene_seeds(cfg, "labelled"), ("semantic", "boxes"), workers)
    ev = build_dataset(cfg, scene_seeds(cfg, "eval"), LABELS, workers)
    print(f"  rendered cameras, LiDAR and labels in {time.time() - start:.1f}s")
    print("1) Label-free pre-training: six images -> occupancy now and at the next keyframes (focal loss)")
    model, pre_loss = pretrain(cfg, pre, device)
    save_checkpoint(model, cfg, os.path.join(out, "uniworld_pretrained.pt"))
    occ = evaluate_pretraining(model, pre, ev, device)
    prob = occ.pop("prob")
    print("2) Fine-tuning a fresh encoder (scratch) and the pre-trained one, on few and on all labelled scenes")
    rows = {"semantic": [], "detection": []}
    for task, fraction in [("semantic", cfg.label_fraction), ("semantic", 1.0), ("detection", cfg.label_fraction)]:
        for state in (None, encoder_state(model)):
            rows[task].append(fine_tune_and_score(cfg, lab, ev, fraction, task, state, device, log_every=25))
    detector = rows["detection"][-1].pop("model")
    losses = {"pre-training": {"4D occupancy": pre_loss}}
    for task, runs in rows.items():
        losses[task] = {f"{r['init']}, {r['label_fraction']:.0%}": r.pop("loss") for r in runs}
        [r.pop("model", None) for r in runs]

    f, last = cfg.label_fraction, cfg.future_frames
    (s0, s1), (d0, d1) = pair(rows["semantic"], "miou", f), pair(rows["detection"], "map", f)
    m1, m0 = occ["iou_moving"][last], occ["static_world_iou_moving"][last]
    claims = [
        (s1 > s0, f"pre-trained beats scratch on semantic occupancy mIoU at {f:.0%} labels ({s1:.3f} vs {s0:.3f})"),
        (d1 > d0, f"pre-trained beats scratch on detection mAP at {f:.0%} labels ({d1:.3f} vs {d0:.3f})"),
        (
            m1 > m0,
            f"the 4D model beats the static world on moving objects at +{last * cfg.keyframe_dt:.1f} s"
            f" ({m1:.3f} vs {m0:.3f})",
        ),
    ]
    res = dict(
        seed=cfg.seed,
        seconds=0.0,
        config=dataclasses.asdict(cfg),
        pretrain=dict(loss=pre_loss, **occ),
        finetune=rows["semantic"],
        detection=rows["detection"],
        claims=[dict(holds=bool(h), claim=text) for h, text in claims],
    )
    print_demo(res, cfg)

    i = 0  # figures of the first held-out sample
    save_figure(plot_cameras(ev["images"][i], cfg), os.path.join(out, "cameras.png"))
    save_figure(plot_occupancy(prob[i], ev["occupancy"][i], cfg, occ["threshold"]), os.path.join(out, "occupancy.png"))
    save_figure(plot_losses(losses), os.path.join(out, "losses.png"))
    detections = decode_boxes(predict(detector, {k: v[i : i + 1] for k, v in ev.items()}, device), cfg)[0]
    save_figure(plot_detections(ev["semantic"][i], ev["boxes"][i], detections, cfg), os.path.join(out, "bev.png"))
    res["seconds"] = round(time.time() - start, 1)
    write_atomic(os.path.join(out, "results.json"), lambda p: open(p, "w").write(json.dumps(res, indent=1)))
    print(f"\nwrote results.json, four figures and the pre-trained checkpoint to {out}/ in {res['seconds']:.0f}s")
    return res


def print_demo(res: dict, cfg: Config):
    p = res["pretrain"]
    heads = "".join(f"{'now' if k == 0 else f'+{k * cfg.keyframe_dt:.1f}s':>8}" for k in range(1 + cfg.future_frames))
    print(f"\nPre-training, on {cfg.eval_scenes} held-out scenes{heads}")
    for name, key in [
        ("occupancy IoU      4D model", "iou"),
        ("                   static world", "static_world_iou"),
        ("                   all occupied", "full_iou"),
        ("moving-object IoU  4D model", "iou_moving"),
        ("                   static world", "static_world_iou_moving"),
        ("                   all occupied", "full_iou_moving"),
    ]:
        print(f"  {name:<32}" + "".join(f"{v:8.3f}" for v in p[key]))
    print(f"\nFine-tuning, on {cfg.eval_scenes} held-out scenes   labels     scratch  pre-trained    gain")
    for task, key, name in [
        ("finetune", "miou", "semantic occupancy mIoU"),
        ("detection", "map", "detection mAP"),
        ("detection", "nds", "detection NDS"),
    ]:
        for fraction in dict.fromkeys(r["label_fraction"] for r in res[task]):
            a, b = pair(res[task], key, fraction)
            scenes = next(r["scenes"] for r in res[task] if r["label_fraction"] == fraction)
            print(f"  {name:<26} {fraction:>5.0%} ({scenes} sc.) {a:9.3f} {b:11.3f} {b - a:+9.3f}")
    print()
    print_claims(res["claims"])


def print_claims(claims: list):
    for c in claims:
        print(("  holds:  " if c["holds"] else "  FAILS:  ") + c["claim"])


# The paper's experiments in miniature. Each arm is pre-trained (or not) and
# fine-tuned on both tasks; every number of every seed goes to
# DIR/NAME/results.json with its mean and std over seeds, a plot to NAME.png.
EXPERIMENTS = ("label-efficiency", "fusion-frames", "3d-vs-4d", "loss")
EXPERIMENT_FINETUNE = 3  # experiments fine-tune 3x the demo's steps: at 40 steps scratch cannot use more labels
FRACTIONS = (0.125, 0.25, 0.5, 1.0)  # of the labelled scenes: 1, 2, 4 and 8 of 8


def experiment_arms(name: str, cfg: Config) -> list:
    """(label, pre-training config or None for none, pretrain() keywords) of each arm."""
    bce = lambda x, t: focal_terms(x, t, 0.5, 0.0)  # = BCE / 2, and Adam's steps do not see the factor
    arms = {
        "label-efficiency": [("3D pre-training", cfg, dict(frames=1)), ("4D pre-training", cfg, {})],
        "fusion-frames": [(f"{n} keyframes", dataclasses.replace(cfg, fused_keyframes=n), {}) for n in (1, 3, 5)],
        "loss": [("focal loss", cfg, {}), ("plain BCE", cfg, dict(loss=bce))],
    }
    arms["3d-vs-4d"] = arms["label-efficiency"]
    return [("no pre-training", None, {})] + arms[name]


def label_stats(cfg: Config, data: dict, samples=24) -> dict:
    """How full fused labels are (the share of occupied voxels now), and how much they
    smear: occupied voxels per sample near moving cars (the moving-IoU band) where the
    scene is free space at the keyframe."""
    smear = []
    for seed, t, occ in list(zip(data["scene"], data["keyframe"], data["occupancy"][:, 0]))[:samples]:
        scene, tsec = make_scene(cfg, int(seed)), t * cfg.keyframe_dt
        free = label_grid(scene, tsec, ego_pose(scene, tsec), cfg) == EMPTY
        smear.append(int((occ & moving_masks(scene, int(t), cfg)[0] & free).sum()))
    return dict(label_density=float(data["occupancy"][:, 0].mean()), label_smear=float(np.mean(smear)))


def run_experiment(name: str, cfg: Config, seeds: int, out: str, device="cpu", workers: int = 2) -> dict:
    start, runs, typo_losses = time.time(), [], []
    fractions = FRACTIONS if name == "label-efficiency" else (cfg.label_fraction,)
    for s in range(seeds):
        c = dataclasses.replace(cfg, seed=cfg.seed + s, finetune_steps=EXPERIMENT_FINETUNE * cfg.finetune_steps)
        print(f"{name}, seed {c.seed} ({s + 1} of {seeds})", flush=True)
        lab = build_dataset(c, scene_seeds(c, "labelled"), ("semantic", "boxes"), workers)
        ev = build_dataset(c, scene_seeds(c, "eval"), LABELS, workers)
        run, pools = {}, {}
        for label, pc, kw in experiment_arms(name, c):
            arm, state = run.setdefault(label, {}), None
            if pc is not None:
                if pc.fused_keyframes not in pools:
                    pools[pc.fused_keyframes] = build_dataset(pc, scene_seeds(pc, "pretrain"), ("occupancy",), workers)
                pre = pools[pc.fused_keyframes]
                model, arm["loss"] = pretrain(pc, pre, device, log_every=0, **kw)
                occ = evaluate_pretraining(model, pre, ev, device, frames=kw.get("frames"))
                arm.update(
                    iou=occ["iou"], iou_moving=occ["iou_moving"], static_world_iou_moving=occ["static_world_iou_moving"]
                )
                arm.update(label_stats(pc, pre) if name == "fusion-frames" else {})
                state = encoder_state(model)
            for fraction in fractions:
                for task, keys in (("semantic", ("miou",)), ("detection", ("map", "nds"))):
                    r = fine_tune_and_score(c, lab, ev, fraction, task, state, device)
                    for key in keys:
                        arm.setdefault(f"{task} {key}", {})[str(fraction)] = r[key]
            print(
                f"  {label}: "
                + ", ".join(f"{k} {v[str(fractions[0])]:.3f}" for k, v in arm.items() if isinstance(v, dict)),
                flush=True,
            )
        if name == "loss":  # the paper's printed alpha = 2, gamma = 0.25, briefly: the loss runs away below zero
            typo = lambda x, t: focal_terms(x, t, 2.0, 0.25)
            steps = max(c.pretrain_steps // 5, 2)
            typo_losses.append(pretrain(c, pools[c.fused_keyframes], device, steps, loss=typo, log_every=0)[1])
        runs.append(run)
    summary = {
        label: {k: summarize([r[label][k] for r in runs]) for k in arm if k != "loss"} for label, arm in run.items()
    }
    res = dict(
        experiment=name,
        seeds=seeds,
        seconds=round(time.time() - start, 1),
        config=dataclasses.asdict(cfg),
        summary=summary,
        claims=experiment_claims(name, summary, cfg, typo_losses),
        runs=runs,
        printed_alpha2_gamma025_loss=typo_losses,
    )
    print(f"\n{name}, mean +- std over {seeds} seed(s), held-out scenes:")
    for label, metrics in summary.items():
        for metric, values in metrics.items():
            if metric.startswith("static"):
                continue
            cells = "  ".join(f"{k}: {m:.3f}+-{sd:.3f}" if k else f"{m:.3f}+-{sd:.3f}" for k, (m, sd) in values.items())
            print(f"  {label:<32} {metric:<24} {cells}")
    print_claims(res["claims"])
    folder = os.path.join(out, name)
    save_figure(plot_experiment(res), os.path.join(folder, f"{name}.png"))
    write_atomic(os.path.join(folder, "results.json"), lambda p: open(p, "w").write(json.dumps(res, indent=1)))
    print(f"wrote {folder}/results.json and {name}.png in {res['seconds']:.0f}s")
    return res


def summarize(values: list) -> dict:
    """Mean and std over seeds: {key: (mean, std)}, key = fraction, horizon index, or '' for a scalar."""
    if isinstance(values[0], dict):
        return {k: (float(np.mean([v[k] for v in values])), float(np.std([v[k] for v in values]))) for k in values[0]}
    if isinstance(values[0], list):
        return {str(k): (float(np.mean(col)), float(np.std(col))) for k, col in enumerate(zip(*values))}
    return {"": (float(np.mean(values)), float(np.std(values)))}


def experiment_claims(name: str, summary: dict, cfg: Config, typo_losses: list) -> list:
    """The paper's claim(s) for the experiment, checked on the means."""
    m = lambda arm, metric, key: summary[arm][metric][str(key)][0]  # noqa: E731
    f, last, claims = str(cfg.label_fraction), str(cfg.future_frames), []
    if name == "label-efficiency":
        for metric in ("detection map", "semantic miou"):
            full = m("no pre-training", metric, 1.0)
            match = next((fr for fr in FRACTIONS if m("4D pre-training", metric, fr) >= full), None)
            used = "none of the fractions" if match is None else f"{match:.1%} of the labels"
            claims.append(
                (
                    match is not None and match <= 0.75,
                    f"4D pre-training matches scratch's {metric} with all "
                    f"labels ({full:.3f}) with {used} (paper, detection: 75%)",
                )
            )
            gains = [m("4D pre-training", metric, fr) - m("no pre-training", metric, fr) for fr in FRACTIONS]
            claims.append(
                (
                    min(gains) > 0,
                    f"4D pre-training beats scratch on {metric} at every label fraction "
                    f"(gains {', '.join(f'{g:+.3f}' for g in gains)})",
                )
            )
    elif name == "fusion-frames":
        for metric in ("detection map", "semantic miou"):
            one, three, five = (m(f"{n} keyframes", metric, f) for n in (1, 3, 5))
            claims.append((three > one, f"3 fused keyframes beat 1 on {metric} ({three:.3f} vs {one:.3f})"))
            claims.append((five < three, f"5 fused keyframes are worse than 3 on {metric} ({five:.3f} vs {three:.3f})"))
    elif name == "3d-vs-4d":
        a, b = m("4D pre-training", "iou_moving", last), m("3D pre-training", "iou_moving", last)
        claims.append(
            (
                a > b,
                f"4D beats 3D pre-training on moving objects at +{int(last) * cfg.keyframe_dt:.1f} s "
                f"({a:.3f} vs {b:.3f})",
            )
        )
        a, b = m("4D pre-training", "detection map", f), m("3D pre-training", "detection map", f)
        claims.append((a < b, f"4D pre-training is (slightly) worse than 3D at detection mAP ({a:.3f} vs {b:.3f})"))
    else:
        a, b = m("focal loss", "semantic miou", f), m("plain BCE", "semantic miou", f)
        claims.append((a > b, f"focal loss pre-training beats plain BCE downstream (mIoU {a:.3f} vs {b:.3f})"))
        first, final = np.mean([h[0] for h in typo_losses]), np.mean([h[-1] for h in typo_losses])
        claims.append(
            (
                final < min(0, first),
                f"with the printed alpha = 2, gamma = 0.25 the loss is unbounded below: "
                f"{first:.3f} at the first step, {final:.3f} after {len(typo_losses[0])}",
            )
        )
    return [dict(holds=bool(h), claim=text) for h, text in claims]


def plot_experiment(res: dict):
    """Downstream mIoU and mAP per arm (against label fraction for label-efficiency), and one panel
    particular to the experiment."""
    import matplotlib.pyplot as plt

    name, summary = res["experiment"], res["summary"]
    fig, axes = plt.subplots(1, 4 if name == "loss" else 3, figsize=(18 if name == "loss" else 14, 3.8))
    for ax, metric in zip(axes, ("semantic miou", "detection map")):
        for i, (label, metrics) in enumerate(summary.items()):
            keys, (mean, std) = list(metrics[metric]), zip(*metrics[metric].values())
            if name == "label-efficiency":
                ax.errorbar([float(k) for k in keys], mean, std, label=label, marker="o", capsize=3, color=f"C{i}")
                ax.set_xscale("log")
                ax.minorticks_off()
                ax.set(xticks=FRACTIONS, xticklabels=[f"{x:.1%}" for x in FRACTIONS], xlabel="labels")
            else:
                ax.bar(i, mean[0], yerr=std[0], capsize=3, label=label, color=f"C{i}")
                ax.set_xticks([])
        ax.set(title=f"{metric} (held-out)")
        ax.legend(fontsize=7)
    ax = axes[2]
    if name == "fusion-frames":  # what fusing more keyframes does to the labels
        arms = [a for a in summary if "label_smear" in summary[a]]
        ax.bar(range(len(arms)), [summary[a]["label_smear"][""][0] for a in arms], tick_label=arms)
        ax.set(title="label voxels in free space near moving cars", ylabel="voxels per sample")
    else:
        key = "iou" if name == "loss" else "iou_moving"
        for i, (label, metrics) in enumerate(summary.items()):
            if key in metrics:
                mean, std = zip(*metrics[key].values())
                ax.errorbar(range(len(mean)), mean, std, label=label, marker="o", capsize=3, color=f"C{i}")
        static = [m["static_world_iou_moving"] for m in summary.values() if "static_world_iou_moving" in m]
        if key == "iou_moving" and static:  # the baseline that ignores motion: the current target copied forward
            static = static[0]
            ax.plot(range(len(static)), [m for m, _ in static.values()], "k--", label="static world (ground truth)")
        ax.set(title=f"{'occupancy' if name == 'loss' else 'moving-object'} IoU per horizon", xlabel="keyframes ahead")
        ax.legend(fontsize=7)
    if name == "loss":  # the printed alpha = 2, gamma = 0.25: the loss falls below zero and keeps falling
        typo = np.mean(res["printed_alpha2_gamma025_loss"], 0)
        axes[3].plot(np.arange(1, len(typo) + 1), typo, "r")
        axes[3].axhline(0, color="k", lw=0.5)
        axes[3].set(title="loss with the printed alpha 2, gamma 0.25", xlabel="step", ylabel="loss")
    fig.suptitle(f"{name}, {res['seeds']} seed(s)")
    fig.tight_layout()
    return fig


def cumsum_splat(features: torch.Tensor, points: torch.Tensor, cfg: Config) -> torch.Tensor:
    """The original LSS "cumsum trick", kept only to time against `splat`: sort
    the points by cell, cumulative-sum their features, keep each cell's last
    sum and subtract the previous cell's."""
    B, P, C = features.shape
    _, H, W = cfg.grid_shape
    cell, keep = bev_cells(points, cfg)
    ranks, order = cell[keep].sort()
    x = features[keep][order].cumsum(0)
    last = torch.ones_like(ranks, dtype=torch.bool)
    last[:-1] = ranks[1:] != ranks[:-1]
    x, ranks = x[last], ranks[last]
    x = torch.cat([x[:1], x[1:] - x[:-1]])
    return features.new_zeros(B * H * W, C).index_copy_(0, ranks, x).view(B, H, W, C).permute(0, 3, 1, 2)


def training_step(model, b, cfg):
    opt = torch.optim.AdamW(model.parameters(), cfg.lr, fused=True)

    def step():
        loss = focal_loss(model(b["images"], b["intrinsics"], b["cam2ego"]), b["occupancy"])
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def run_bench(cfg: Config):
    """The speed of what sets the demo's time, as medians of repeats."""

    def ms(fn, repeats=9):
        fn()
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return 1000 * float(np.median(times))

    scene, frames = make_scene(cfg, 0), iter(range(1000))
    print(
        f"render one keyframe (6 images {cfg.image_size[0]}x{cfg.image_size[1]} and a LiDAR sweep): "
        f"{ms(lambda: render_frame(scene, next(frames) % 8, cfg)):.1f} ms (target: <= 100 ms)"
    )
    data = scene_samples(cfg, 1, ("occupancy",))
    for batch_size in (cfg.batch_size, 4):
        b = to_device(data, list(range(batch_size)), "cpu", ("images", "intrinsics", "cam2ego", "occupancy"))
        step = training_step(UniWorld(cfg), b, cfg)
        print(
            f"one pre-training step, batch {batch_size} (forward, backward, AdamW): {ms(step):.1f} ms"
            + (" (target: <= 100 ms)" if batch_size == 4 else "")
        )
    points = frustum_points(cfg, b["intrinsics"], b["cam2ego"]).reshape(4, -1, 3)
    feats = torch.randn(*points.shape[:2], cfg.context_channels)
    t_splat, t_cumsum = ms(lambda: splat(feats, points, cfg)), ms(lambda: cumsum_splat(feats, points, cfg))
    ref = splat(feats.double(), points.double(), cfg)
    err = lambda out: float((out.double() - ref).abs().max() / ref.abs().max())  # noqa: E731
    big = torch.empty(2**25)
    bandwidth = 2 * big.numel() * 4 / (ms(lambda: big.clone()) / 1000)  # bytes read + written per second
    moved = (feats.numel() + 4 * cfg.grid_shape[1] * cfg.grid_shape[2] * cfg.context_channels) * 4
    print(
        f"splat of 4 x {points.shape[1]} frustum points, C = {cfg.context_channels}: index_add_ {t_splat:.2f} ms, "
        f"cumsum trick {t_cumsum:.2f} ms ({t_cumsum / t_splat:.1f}x slower); largest error vs float64: "
        f"index_add_ {err(splat(feats, points, cfg)):.0e}, cumsum {err(cumsum_splat(feats, points, cfg)):.0e}"
    )
    print(
        f"memory-bound estimate of the splat: {moved / 1e6:.1f} MB at the measured copy bandwidth "
        f"{bandwidth / 1e9:.1f} GB/s = {1000 * moved / bandwidth:.2f} ms; index_add_ takes "
        f"{t_splat / (1000 * moved / bandwidth):.1f}x that"
    )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].replace("\n", " "))
    parser.add_argument(
        "--demo", action="store_true", help="pre-train, fine-tune, evaluate; write figures and results.json"
    )
    parser.add_argument("--experiment", choices=EXPERIMENTS, help="run one of the paper's experiments in miniature")
    parser.add_argument("--make-data", metavar="DIR", help="write the small dataset (data_tiny) into DIR")
    parser.add_argument("--bench", action="store_true", help="time rendering, a training step and the splat")
    parser.add_argument("--seed", type=int, default=0, help="the one seed of scenes, weights and batches (default 0)")
    parser.add_argument("--seeds", type=int, default=3, help="seeds of an experiment: seed, seed + 1, ... (default 3)")
    parser.add_argument("--device", default="cpu", help="torch device: cpu (default) or cuda")
    parser.add_argument("--out", help="output folder (default runs/demo, runs/experiments)")
    parser.add_argument("--workers", type=int, default=2, help="processes that render scenes (default 2)")
    parser.add_argument(
        "--quick", action="store_true", help="a tiny budget and one seed: every step in seconds, numbers meaningless"
    )
    parser.add_argument(
        "--set",
        nargs="+",
        default=[],
        metavar="FIELD=VALUE",
        help="override Config fields, e.g. --set pretrain_steps=200 image_size=[36,64] (values are JSON)",
    )
    args = parser.parse_args(argv)
    cfg = quick(Config(seed=args.seed)) if args.quick else Config(seed=args.seed)
    fields = {f.name for f in dataclasses.fields(Config)}
    for item in args.set:
        name, _, value = item.partition("=")
        if name not in fields:
            parser.error(f"--set {item}: Config has no field {name!r}; its fields are {', '.join(sorted(fields))}")
        try:
            cfg = dataclasses.replace(cfg, **{name: type(getattr(cfg, name))(json.loads(value))})
        except (ValueError, TypeError) as e:
            parser.error(f"--set {item}: {e}")
    if args.seeds < 1 or args.workers < 0:
        parser.error("--seeds must be >= 1 and --workers >= 0")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: no CUDA device here; use --device cpu")
    if args.demo:
        run_demo(cfg, args.out or "runs/demo", args.device, args.workers)
    elif args.experiment:
        run_experiment(
            args.experiment,
            cfg,
            1 if args.quick else args.seeds,
            args.out or "runs/experiments",
            args.device,
            args.workers,
        )
    elif args.make_data:
        make_data_tiny(args.make_data, cfg)
        print(f"wrote {args.make_data}/scenes.npz and {args.make_data}/README.md")
    elif args.bench:
        run_bench(cfg)
    else:
        parser.print_help()


if __name__ == "__main__":
    main()
