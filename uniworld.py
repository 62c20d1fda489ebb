"""uniworld.py -- UniWorld in one file: label-free 4D occupancy pre-training for
multi-camera bird's-eye-view (BEV) perception, on a toy driving world that runs
on a laptop CPU.

Paper: C. Min, "UniWorld: Autonomous Driving Pre-training via World Models"
(2023). Lift-Splat-Shoot (LSS): Philion & Fidler, ECCV 2020. Focal loss: Lin et
al., ICCV 2017. CenterPoint: Yin et al., CVPR 2021. nuScenes detection metrics:
Caesar et al., CVPR 2020 (nuscenes-devkit).

Read it top to bottom; it is in the order the data flows:

    1. Config          every knob, with units
    2. Toy world       a procedural street: road, sidewalks, buildings, trees,
                       parked and moving cars, and the ego car driving through
    3. Sensors         six pinhole cameras and a spinning LiDAR, ray cast
    4. Labels          fused LiDAR -> voxels, now and in the future (4D
                       occupancy, paper Sec. 3.1.2); dense semantic labels and
                       boxes for the downstream tasks
    5. Datasets        scenes split by seed: unlabelled / labelled / held out
    6. nuScenes        the same samples read from a nuScenes dataroot; the
                       toy world written out as one
    7. Model           image encoder -> LSS lift -> splat -> BEV encoder ->
                       occupancy decoder (paper Sec. 3.1, 3.1.1) or a task head
    8. Loss            binary focal loss (paper Eq. 1); the downstream losses
    9. Training        label-free pre-training, then fine-tuning
   10. Metrics         IoU per horizon, moving-object IoU, mIoU, nuScenes AP/NDS
   11. Plots
   12. Demo, experiments, command line

Conventions, used everywhere below:
  * units are metres, seconds and radians; `t` is a time in seconds, `kf` a
    keyframe index (keyframe kf is at t = kf * keyframe_dt);
  * ego frame: x forward, y left, z up, origin on the ground under the car;
    the world frame has the same handedness; poses are 4x4 homogeneous
    transforms named `a2b` (they map points in frame a to frame b);
  * camera frame: x right, y down, z forward (OpenCV); pixel (u, v) is
    (column, row) and pixel centres sit at integer coordinates;
  * voxel index = floor((p - min) / size); a point outside [0, n) on any axis
    is dropped;
  * shape letters: B batch, S samples of a dataset, N cameras, Hi, Wi image
    pixels, h, w feature map, Dd depth bins, C channels, P points, R rays,
    T = 1 + future frames (index 0 = now), D, H, W = the Z, Y, X voxel axes,
    K classes, J boxes and Q spheres of a scene, M boxes of one sample.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import functools
import glob
import hashlib
import itertools
import json
import math
import os
import sys
import time
import timeit
from dataclasses import dataclass

import matplotlib.pyplot as plt
import numpy as np

# Intel MKL (torch's CPU BLAS) picks code paths by memory alignment unless told not to, so the same seed could give
# different last digits from run to run; this mode makes them repeatable, for ~5% of the training step's time.
os.environ.setdefault("MKL_CBWR", "COMPATIBLE")
import torch  # noqa: E402
import torch.nn as nn
import torch.nn.functional as F
from PIL import Image
from torch.utils.flop_counter import FlopCounterMode

# Semantic classes. Ids are stable: they index every label volume and table.
CLASSES = ("empty", "road", "sidewalk", "terrain", "building", "vegetation", "vehicle")
EMPTY, ROAD, SIDEWALK, TERRAIN, BUILDING, VEGETATION, VEHICLE = range(len(CLASSES))
CLASS_COLORS = np.array(  # one RGB row per class
    [
        [1, 1, 1],
        [0.35, 0.35, 0.38],
        [0.72, 0.7, 0.66],
        [0.45, 0.62, 0.3],
        [0.8, 0.45, 0.3],
        [0.1, 0.5, 0.15],
        [0.15, 0.35, 0.9],
    ]
)
FEATURE_STRIDE = 4  # image pixels per feature-map cell along each axis: the image encoder's two stride-2 convolutions


# ---- 1. Config -------------------------------------------------------------
# One dataclass holds every knob; the defaults are the demo's. It checks itself
# on construction, so an impossible value fails here, not deep inside a run.


POSITIVE = """keyframe_dt lidar_range lr keyframes_per_scene lidar_beams lidar_azimuths image_channels context_channels
bev_width decoder_channels batch_size pretrain_scenes labelled_scenes eval_scenes"""  # Config fields that must be > 0
NON_NEGATIVE = "sweeps_between future_frames pretrain_steps finetune_steps weight_decay focal_gamma depth_weight"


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
    move_cars: bool = False  # fusion moves each moving car's points with its box to the labelled keyframe (Table 7)
    future_frames: int = 3  # F: future keyframes predicted; a sample has T = 1 + F occupancy volumes
    keyframes_per_scene: int = 6  # samples taken from one driving sequence of the toy (nuScenes: all of them)
    history_frames: int = 1  # past keyframes the encoder sees besides the current one (BEVDet4D: 1); 0 = one frame
    # Sensors.
    image_size: tuple = (36, 64)  # (height, width) of every camera image, pixels (16:9 as nuScenes)
    camera_fov: float = 70.0  # horizontal field of view of the five cameras other than the back one, degrees
    back_camera_fov: float = 110.0  # horizontal field of view of the back camera, degrees
    lidar_beams: int = 32  # beams of the spinning LiDAR, spread evenly over lidar_elevation
    lidar_elevation: tuple = (10.0, -30.0)  # (top, bottom) beam elevation, degrees (nuScenes: about +10 .. -30)
    lidar_azimuths: int = 256  # firings per revolution
    lidar_range: float = 40.0  # returns farther than this are dropped, m
    # Model.
    depth_bins: tuple = (1.0, 25.0, 1.0)  # (min, max, step) along the camera z axis, m; a bin stands for its centre
    image_channels: int = 32  # channels of the image encoder's trunk
    context_channels: int = 24  # C: channels of the lifted image features that are splatted into BEV
    bev_width: int = 64  # channels inside the BEV encoder
    decoder_channels: int = 8  # C': channels per height level once the decoder reshapes BEV into 3D
    # The one addition to the paper's pre-training (README: where the toy differs from the paper)
    depth_weight: float = 1.0  # weight of the LiDAR depth loss on the LSS depth in occupancy pre-training (BEVDepth)
    blind: bool = False  # replace every image by zeros: the blind baseline, left with what a layout prior can learn
    # Training.
    batch_size: int = 2  # samples per step (on a CPU, 2 learns more per second than 4)
    lr: float = 3e-3  # peak AdamW learning rate of the one-cycle schedule, for all training
    weight_decay: float = 1e-4  # AdamW weight decay
    pretrain_steps: int = 450  # optimizer steps of label-free pre-training
    finetune_steps: int = 40  # optimizer steps of every fine-tuning run, scratch and pre-trained alike
    pretrain_scenes: int = 16  # unlabelled scenes (images + LiDAR) for pre-training (nuScenes: its split decides)
    labelled_scenes: int = 8  # scenes with 3D labels (semantic voxels, boxes) for fine-tuning (nuScenes: as above)
    eval_scenes: int = 4  # held-out scenes that no training sees (nuScenes: as above)
    label_fraction: float = 0.25  # the small share of the labelled scenes, for the demo's low-label rows
    focal_alpha: float = 0.25  # alpha of the focal loss (Eq. 1): the weight of occupied voxels
    focal_gamma: float = 2.0  # gamma of the focal loss (Eq. 1): how much easy voxels are down-weighted
    nuscenes: str = ""  # a nuScenes dataroot to read instead of the toy world (section 6); "" = the toy world
    version: str = "v1.0-mini"  # the nuScenes version: the folder of JSON tables in the dataroot
    seed: int = 0  # the one seed: scene seeds, weight initialisation and batch order derive from it

    def __post_init__(self):
        lo = np.array(self.pc_range[:3], float)
        hi = np.array(self.pc_range[3:], float)

        def whole(x):
            return np.allclose(x, np.round(x), rtol=0, atol=1e-6)

        def grid_ok(v):
            return len(v) == 6 and all(lo < hi) and lo[2] <= 0 < hi[2]

        def voxels_ok(v):
            return len(v) == 3 and min(v) > 0 and whole((hi - lo) / v)

        def stride_ok(v):
            return min(v) > 0 and not np.any(np.mod(v, FEATURE_STRIDE))

        def bins_ok(v):
            return 0 < v[0] < v[1] and v[2] > 0 and whole((v[1] - v[0]) / v[2])

        rules = [  # (fields, test of each one's value, what a legal value is); the later ones rely on pc_range
            ("pc_range", grid_ok, "(x_min, y_min, z_min, x_max, y_max, z_max) with min < max and z_min <= 0 < z_max"),
            ("voxel_size", voxels_ok, "3 edges > 0 that split every range of pc_range into whole voxels"),
            ("image_size", stride_ok, f"positive and divisible by the feature stride {FEATURE_STRIDE}"),
            ("depth_bins", bins_ok, "(min, max, step) with 0 < min < max and a whole number of steps"),
            ("fused_keyframes", lambda v: v >= 1 and v % 2 == 1, "odd and >= 1 (a window centred on the keyframe)"),
            ("focal_alpha", lambda v: 0 <= v <= 1, "in [0, 1]; the paper's alpha = 2 is a typo for 0.25 (focal_loss)"),
            ("camera_fov back_camera_fov", lambda v: 0 < v < 180, "in (0, 180) degrees"),
            ("label_fraction", lambda v: 0 < v <= 1, "in (0, 1]"),
            ("history_frames", lambda v: 0 <= v <= 2, "0, 1 or 2 (make_scene keeps the cars apart 2 s back)"),
            (POSITIVE, lambda v: v > 0, "> 0"),
            (NON_NEGATIVE, lambda v: v >= 0, ">= 0"),
        ]
        for names, legal, rule in rules:
            for name in names.split():
                if not legal(getattr(self, name)):
                    raise ValueError(f"Config.{name} = {getattr(self, name)!r}: must be {rule}")

    @property
    def grid_shape(self):
        """(D, H, W) = voxels along (z, y, x)."""
        return tuple(round((self.pc_range[i + 3] - self.pc_range[i]) / self.voxel_size[i]) for i in (2, 1, 0))

    @property
    def ground_layer(self):
        """Index of the voxel layer that holds the ground, z = 0."""
        return math.floor(-self.pc_range[2] / self.voxel_size[2])

    @property
    def num_depth_bins(self):
        """Dd."""
        return round((self.depth_bins[1] - self.depth_bins[0]) / self.depth_bins[2])

    @property
    def feature_size(self):
        """(h, w) of the image feature map."""
        return tuple(n // FEATURE_STRIDE for n in self.image_size)

    @property
    def bev_channels(self):
        """Channels of the BEV encoder's output, C' * D: the decoder reads them as C' channels at D heights."""
        return self.decoder_channels * self.grid_shape[0]

    @property
    def tables(self):
        """The folder of the nuScenes JSON tables, <dataroot>/<version>."""
        return os.path.join(self.nuscenes, self.version)


# ---- 2. Toy world -----------------------------------------------------------
# A straight street, laid out in road coordinates (s along the road, l to its
# left), placed in the world at a random heading. Each scene draws its own
# cross-section: 1 to 3 driving lanes per direction (right-hand traffic: l < 0
# drives towards +s), a parking lane on either side or not, sidewalks with
# trees, grass, then rows of buildings. Every moving car draws its own speed,
# whatever its lane, and some stand still in traffic, so how a car will move
# can only be seen, over time, not read off where it is. Every solid is a box
# with a yaw (buildings, cars, tree trunks) or a sphere (tree crowns); cars
# move at constant velocity. The ego car drives in one of its direction's
# lanes with a gentle weave, so its heading changes over time.

PARKING_WIDTH = 2.5  # a parking lane, m
CAR_SIZE = (4.5, 1.9, 1.6)  # length, width, height, m
CAR_GAP = 2.0  # the least gap between two cars of one lane at any time the scene is looked at, m
MAX_SPEED, STOPPED = 10.0, 0.2  # m/s of the fastest car; the share of cars in a driving lane that stand still
STREET = (-70.0, 130.0)  # s range of a street, m: enough for every keyframe's grid and sensors
FACADES = np.array([[0.80, 0.55, 0.40], [0.85, 0.80, 0.65], [0.60, 0.60, 0.65], [0.70, 0.35, 0.30], [0.90, 0.90, 0.85]])
PAINTS = np.array([[0.85, 0.1, 0.1], [0.1, 0.3, 0.9], [0.95, 0.8, 0.1], [0.1, 0.7, 0.3], [0.9, 0.45, 0.1]])
SKY = np.array([0.62, 0.76, 0.95])
SUN = np.array([0.35, 0.25, 0.90]) / np.linalg.norm([0.35, 0.25, 0.90])


@dataclass
class Scene:
    """One driving sequence. Boxes are given at time 0 and move with
    `box_velocity`; every array is in the world frame. The cross-section
    (lanes, road and sidewalk edges) is in road coordinates."""

    road_origin: np.ndarray  # (2,) world xy of road coordinate s = l = 0
    road_yaw: float  # heading of the +s direction, rad
    box_center: np.ndarray  # (J, 3) box centres at time 0
    box_half: np.ndarray  # (J, 3) half extents along the box's own x, y, z
    box_yaw: np.ndarray  # (J,) heading of the box's x axis
    box_velocity: np.ndarray  # (J, 2) world xy velocity, m/s (0 = static)
    box_color: np.ndarray  # (J, 3) RGB in [0, 1]
    box_class: np.ndarray  # (J,) class ids
    sphere_center: np.ndarray  # (Q, 3)
    sphere_radius: np.ndarray  # (Q,)
    sphere_color: np.ndarray  # (Q, 3)
    ego_speed: float = 6.0  # m/s along +s
    ego_lane: float = -1.75  # l of the ego's lane centre
    weave: tuple = (0.0, 1.0, 0.0)  # (amplitude m, angular frequency rad/s, phase rad)
    lanes: int = 2  # driving lanes per direction
    lane_width: float = 3.5  # m
    road_edge: tuple = (9.0, 9.0)  # |l| where the road (driving and parking lanes) ends, on the right and left side
    sidewalk_edge: tuple = (12.0, 12.0)  # |l| where the sidewalk ends, right and left; grass and buildings beyond


def rotate_yaw(v, yaw):
    """Rotate vectors v (..., 2) or (..., 3) by `yaw` radians about the z axis (yaw broadcasts against v[..., 0])."""
    c, s = np.cos(yaw), np.sin(yaw)
    x, y = v[..., 0], v[..., 1]
    xy = [c * x - s * y, s * x + c * y]
    return np.stack(xy + ([np.broadcast_to(v[..., 2], xy[0].shape)] if v.shape[-1] == 3 else []), -1)


def transform(a2b, points):
    """Points (..., 3) in frame a -> frame b, by the 4 x 4 transform a2b."""
    return points @ a2b[:3, :3].T + a2b[:3, 3]


def road_to_world(scene: Scene, s, l):
    """Road coordinates (arrays) -> world xy, shape (..., 2)."""
    return scene.road_origin + rotate_yaw(np.stack(np.broadcast_arrays(s, l), -1).astype(float), scene.road_yaw)


def world_to_road(scene: Scene, xy):
    """World xy (..., 2) -> road coordinates (s, l)."""
    sl = rotate_yaw(np.asarray(xy) - scene.road_origin, -scene.road_yaw)
    return sl[..., 0], sl[..., 1]


def make_scene(cfg: Config, seed):
    """A random street for `seed` (same seed -> identical scene)."""
    rng = np.random.default_rng(seed)
    start, end = STREET
    lanes = rng.integers(1, 4)
    width = rng.uniform(3.0, 3.75)
    ego_index = rng.integers(lanes)
    ego_speed = rng.uniform(3.0, 9.0)
    boxes = []  # s, l, length, width, height, yaw to the road, speed along s, r, g, b, class
    trees = []  # s, l, crown radius
    edges = []  # (road, sidewalk) edge of each side

    def add(s, l, size, color, cls, yaw=0.0, speed=0.0):
        boxes.append((s, l, *size, yaw, speed, *color, cls))

    def add_car(s, l, speed=0.0):
        """A car in a random paint, facing its traffic: towards +s right of the road (l < 0), -s left of it."""
        add(s, l, CAR_SIZE, PAINTS[rng.integers(len(PAINTS))], VEHICLE, (l > 0) * math.pi, speed)

    def draw_speed(direction):
        """A moving car's velocity along s: standing in traffic with probability STOPPED."""
        return direction * (0.0 if rng.random() < STOPPED else rng.uniform(0.5, MAX_SPEED))

    # cars of one lane keep clear of each other from before the first past frame (history and the widest fusion
    # window) to after the last future keyframe
    t0 = -4 * cfg.keyframe_dt
    t1 = (cfg.keyframes_per_scene + cfg.future_frames + 2) * cfg.keyframe_dt
    for side in (-1, 1):  # right (l < 0) and left (l > 0) of the road
        parking = rng.random() < 0.6
        road = lanes * width + parking * PARKING_WIDTH  # |l| where this side's road ends
        sidewalk = road + rng.uniform(2.0, 4.0)  # and its sidewalk
        edges.append((road, sidewalk))
        s = start
        while s < end:  # a row of buildings behind the sidewalk and some grass
            length = rng.uniform(6, 15)
            depth = rng.uniform(6, 12)
            height = rng.uniform(4, 12)
            setback = sidewalk + rng.uniform(0.5, 4.0)
            color = FACADES[rng.integers(5)] * rng.uniform(0.8, 1.1)
            add(s + length / 2, side * (setback + depth / 2), (length, depth, height), color, BUILDING)
            s += length + rng.uniform(0.5, 5)
        for s in np.arange(start, end, CAR_SIZE[0] + 3.5) + rng.uniform(0, 3):  # parked cars face their traffic
            if parking and rng.random() < 0.6:
                add_car(s, side * (lanes * width + PARKING_WIDTH / 2))
        s = start + rng.uniform(0, 10)
        while s < end:  # trees on the sidewalk: a trunk box and a crown sphere
            l = side * (road + (sidewalk - road) * rng.uniform(0.5, 0.85))
            trees.append((s, l, rng.uniform(1.0, 1.6)))
            add(s, l, (0.35, 0.35, 2.4), (0.40, 0.28, 0.18), VEGETATION)
            s += rng.uniform(7, 16)
        for i in range(lanes):  # moving cars: a chain ahead of an anchor car (the ego in its lane) and one behind it
            l = side * (i + 0.5) * width
            ego = side < 0 and i == ego_index
            anchor = (0.0, ego_speed) if ego else (rng.uniform(-20, 20), draw_speed(-side))
            if not ego:
                add_car(anchor[0], l, anchor[1])
            for step in (1, -1):
                s, v = anchor
                while start < s < end:
                    v_next = draw_speed(-side)  # right-hand traffic
                    shrink = step * (v - v_next)  # how fast the gap s_front - s_rear shrinks: v_rear - v_front
                    closing = max(shrink * t1, shrink * t0)  # the most it shrinks by within [t0, t1]
                    s = s + step * (CAR_SIZE[0] + CAR_GAP + closing + rng.exponential(8.0))
                    v = v_next
                    if start < s < end:
                        add_car(s, l, v)
    road_edge, sidewalk_edge = zip(*edges)
    b = np.array(boxes, float)  # (J, 11), the columns of `boxes`
    t = np.array(trees)  # (Q, 3)
    yaw = rng.uniform(-math.pi, math.pi)  # where the street lies in the world
    origin = rng.uniform(-100, 100, 2)
    return Scene(  # the keywords in the order of the fields, which is also the order of the random draws
        road_origin=origin,
        road_yaw=yaw,
        box_center=np.column_stack([origin + rotate_yaw(b[:, :2], yaw), b[:, 4] / 2]),  # on the ground
        box_half=b[:, 2:5] / 2,
        box_yaw=yaw + b[:, 5],  # + the yaw to the road
        box_velocity=rotate_yaw(np.column_stack([b[:, 6], np.zeros(len(b))]), yaw),  # from the speed along s
        box_color=np.clip(b[:, 7:10], 0, 1),
        box_class=b[:, 10].astype(int),
        sphere_center=np.column_stack([origin + rotate_yaw(t[:, :2], yaw), 2.4 + 0.5 * t[:, 2]]),
        sphere_radius=t[:, 2],
        sphere_color=np.array([0.15, 0.45, 0.15]) * rng.uniform(0.7, 1.2, (len(t), 1)),
        ego_speed=ego_speed,
        ego_lane=-(ego_index + 0.5) * width,
        weave=(rng.uniform(0.2, 0.6), 2 * math.pi / rng.uniform(4.0, 8.0), rng.uniform(0, 2 * math.pi)),
        lanes=int(lanes),
        lane_width=width,
        road_edge=road_edge,
        sidewalk_edge=sidewalk_edge,
    )


def ego_pose(scene: Scene, t):
    """ego2world (4, 4) at time t: position on the weaving lane, heading along
    the velocity (the derivative of the path)."""
    amp, omega, phase = scene.weave
    s = scene.ego_speed * t
    l = scene.ego_lane + amp * math.sin(omega * t + phase)
    dl_dt = amp * omega * math.cos(omega * t + phase)
    yaw = scene.road_yaw + math.atan2(dl_dt, scene.ego_speed)
    cos, sin = math.cos(yaw), math.sin(yaw)
    pose = np.eye(4)
    pose[:2, :2] = [[cos, -sin], [sin, cos]]
    pose[:2, 3] = road_to_world(scene, s, l)
    return pose


def boxes_at(scene: Scene, t):
    """Box centres (J, 3) at time t."""
    c = scene.box_center.copy()
    c[:, :2] += scene.box_velocity * t
    return c


def ground_class(scene: Scene, xy):
    """Class of the ground (road / sidewalk / terrain) at world xy (..., 2)."""
    _, l = world_to_road(scene, xy)
    left = (l > 0).astype(int)  # which side's edges apply
    road, sidewalk = np.take(scene.road_edge, left), np.take(scene.sidewalk_edge, left)
    return np.where(np.abs(l) < road, ROAD, np.where(np.abs(l) < sidewalk, SIDEWALK, TERRAIN))


# ---- 3. Sensors -------------------------------------------------------------
# One ray caster serves the cameras and the LiDAR, so a LiDAR return projected
# into a camera lands where that camera sees the same surface. A ray is
# o + s d; camera rays use d = R K^-1 [u, v, 1], whose camera-z component is 1,
# so the hit's s is directly the depth along the camera z axis; LiDAR rays use
# unit d, so s is the range.

CULL_RADIUS = 45.0  # solids farther than this from the ego are skipped, m


def _in_cone(origin, dirs, centers, radii):
    """Which bounding spheres (centers (J, 3), radii (J,)) the bundle of rays
    can reach: near enough, and inside the cone around the rays' mean direction."""
    unit = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    rel = centers - origin
    axis = unit.mean(0)
    dist = np.linalg.norm(rel, axis=1)
    near = dist < CULL_RADIUS + radii
    length = np.linalg.norm(axis)
    if length < 0.5:  # rays all around: cull by distance only
        return near
    axis /= length
    half_angle = np.arccos(np.clip(unit @ axis, -1, 1)).max()
    safe = np.maximum(dist, 1e-9)  # no division by zero
    angle = np.arccos(np.clip(rel @ axis / safe, -1, 1))
    slack = np.arcsin(np.clip(radii / safe, 0, 1))
    return near & ((angle - slack < half_angle) | (dist <= radii))


def cast_rays(scene: Scene, t, origin, dirs):
    """Nearest hit of rays o + s d (world frame) at time t: the ground plane,
    then boxes, then spheres, each overwriting the hits it is nearer than.

    origin (3,), dirs (R, 3). Returns s (R,) (inf on a miss), class id (R,),
    unit surface normal (R, 3), base colour (R, 3) and the index of the box hit
    (R,) (-1: the ground or a sphere).
    """
    R = len(dirs)
    with np.errstate(divide="ignore", invalid="ignore"):
        ground = np.where(dirs[:, 2] < 0, -origin[2] / dirs[:, 2], np.inf)  # the plane z = 0
    hit = dict(
        s=ground,
        cls=np.zeros(R, int),
        normal=np.tile([0.0, 0.0, 1.0], (R, 1)),
        color=np.zeros((R, 3)),
        box=np.full(R, -1),
    )
    _hit_boxes(scene, t, origin, dirs, hit)
    _hit_spheres(scene, origin, dirs, hit)
    on_ground = np.isfinite(hit["s"]) & (hit["cls"] == 0)
    xy = (origin + hit["s"][on_ground, None] * dirs[on_ground])[:, :2]
    hit["cls"][on_ground] = ground_class(scene, xy)
    hit["color"][on_ground] = _ground_texture(scene, xy, hit["cls"][on_ground])
    return tuple(hit.values())  # s, cls, normal, color, box


def _nearer(s, hit):
    """Ray lengths s (R, J) to J solids -> the rays r (R,) bool whose nearest solid is nearer than their hit so far,
    its s (R',) and index (R',); hit["s"] takes those s."""
    k = s.argmin(1)
    s = s.min(1)
    r = s < hit["s"]
    hit["s"][r] = s[r]
    return r, s[r], k[r]


def _hit_boxes(scene: Scene, t, origin, dirs, hit):
    """Slab test of the rays against the yawed boxes near them, in each box's own frame."""
    centers = boxes_at(scene, t)
    near = np.nonzero(_in_cone(origin, dirs, centers, np.linalg.norm(scene.box_half, axis=1)))[0]
    if not len(near):
        return
    half = scene.box_half[near]
    yaw = scene.box_yaw[near]
    o_loc = rotate_yaw(origin - centers[near], -yaw)  # (J', 3): the rays' origin in every box's frame
    # (3, R, J'): every ray's direction in every box's frame, the axis first: NumPy reduces over a first axis of
    # three many times faster than over a last one
    d_loc = np.moveaxis(rotate_yaw(dirs[:, None], -yaw), -1, 0).copy()
    d = np.where(np.abs(d_loc) < 1e-12, 1e-12, d_loc)
    s1 = (-half - o_loc).T[:, None] / d  # (3, R, J'): where the ray crosses each slab's two planes
    s2 = (half - o_loc).T[:, None] / d
    enter = np.minimum(s1, s2)
    s_in, s_out = enter.max(0), np.maximum(s1, s2).min(0)  # (R, J'): where the ray enters and leaves the box
    r, s, k = _nearer(np.where((s_in <= s_out) & (s_in > 0), s_in, np.inf), hit)  # the rays this box is nearest on
    d_hit = d_loc[:, r, k].T  # (R', 3) local directions
    axis = enter[:, r, k].argmax(0)  # the face the ray entered by
    n_loc = np.where(np.arange(3) == axis[:, None], -np.sign(d_hit), 0.0)  # (R', 3): that face's normal, local
    j = near[k]  # the boxes hit, as indices into the scene's
    hit["normal"][r] = rotate_yaw(n_loc, yaw[k])
    hit["cls"][r] = scene.box_class[j]
    hit["box"][r] = j
    p_loc = o_loc[k] + s[:, None] * d_hit
    hit["color"][r] = _box_texture(scene.box_color[j], scene.box_class[j], n_loc, p_loc, half[k])


def _hit_spheres(scene: Scene, origin, dirs, hit):
    """Nearest intersection of the rays with the (static) spheres near them: |o + s d - c| = r."""
    near = _in_cone(origin, dirs, scene.sphere_center, scene.sphere_radius)
    if not near.any():
        return
    c = scene.sphere_center[near]
    rad = scene.sphere_radius[near]
    oc = origin - c  # (Q', 3)
    a = (dirs**2).sum(1)[:, None]  # (R, 1)
    b = dirs @ oc.T  # (R, Q')
    disc = b**2 - a * ((oc**2).sum(1) - rad**2)
    s = np.where(disc > 0, (-b - np.sqrt(np.maximum(disc, 0))) / a, np.inf)
    r, s, k = _nearer(np.where(s > 0, s, np.inf), hit)  # the rays this sphere is nearest on
    p = origin + s[:, None] * dirs[r]
    hit["normal"][r] = (p - c[k]) / rad[k, None]
    hit["cls"][r] = VEGETATION
    hit["box"][r] = -1
    leaf = 0.8 + 0.2 * np.sin(7 * p[:, 0]) * np.sin(7 * p[:, 1] + 5 * p[:, 2])
    hit["color"][r] = scene.sphere_color[near][k] * leaf[:, None]


def _box_texture(base, cls, n_loc, p_loc, half):
    """Windows on buildings, windows and lights on cars: texture helps depth."""
    col = base.copy()
    side = np.abs(n_loc[:, 2]) < 0.5
    along = np.where(np.abs(n_loc[:, 0]) > 0.5, p_loc[:, 1], p_loc[:, 0])
    up = p_loc[:, 2] + half[:, 2]  # height above the box's bottom
    win = side & (cls == BUILDING) & (up % 3.0 > 1.2) & (along % 2.5 > 1.0) & (up > 1.0)
    col[win] = [0.25, 0.30, 0.40]
    car = side & (cls == VEHICLE)
    low = p_loc[:, 2] < 0.15 * half[:, 2]
    col[car & ~low] *= 0.45  # glass
    col[car & (n_loc[:, 0] > 0.5) & low] = [1.0, 0.95, 0.7]  # headlights: front
    col[car & (n_loc[:, 0] < -0.5) & low] = [0.9, 0.05, 0.05]  # tail lights: back
    return col


def _ground_texture(scene, xy, cls):
    s, l = world_to_road(scene, xy)
    col = CLASS_COLORS[cls]  # (R', 3), a copy (fancy indexing)
    off = np.abs(l)  # distance from the centre line
    k = np.round(off / scene.lane_width)  # the nearest lane boundary: 0 the centre line, `lanes` the edge line
    dashed = (k < scene.lanes) & (s % 6.0 < 3.0) | (k == scene.lanes)
    on_line = (np.abs(off - k * scene.lane_width) < 0.12) & dashed
    marks = on_line | (off < 0.15)  # dashed between lanes, solid along the centre and the lanes' outer edge
    col[marks & (cls == ROAD)] = [0.92, 0.92, 0.85]
    tiles = (cls == SIDEWALK) & (((s % 1.5) < 0.08) | ((l % 1.5) < 0.08))
    col[tiles] *= 0.8
    return col * (0.9 + 0.1 * np.cos(2.1 * s + 1.3 * l))[:, None]


def camera_rig(cfg: Config):
    """Six cameras placed like nuScenes'.

    Returns intrinsics (N, 3, 3), cam2ego (N, 4, 4) and the names (N,).
    """
    rig = [  # name, x, y, z in the ego frame (m), yaw (deg)
        ("front", 1.5, 0.0, 1.5, 0.0),
        ("front_right", 1.3, -0.5, 1.5, -55.0),
        ("front_left", 1.3, 0.5, 1.5, 55.0),
        ("back", -1.0, 0.0, 1.5, 180.0),
        ("back_left", -0.6, 0.5, 1.5, 110.0),
        ("back_right", -0.6, -0.5, 1.5, -110.0),
    ]
    hgt, wid = cfg.image_size
    intrinsics = np.zeros((6, 3, 3))
    cam2ego = np.tile(np.eye(4), (6, 1, 1))
    for i, (name, x, y, z, yaw) in enumerate(rig):
        fov = cfg.back_camera_fov if name == "back" else cfg.camera_fov  # horizontal, degrees
        f = (wid / 2) / math.tan(math.radians(fov) / 2)  # the image spans u in [-0.5, wid - 0.5]
        intrinsics[i] = [[f, 0, (wid - 1) / 2], [0, f, (hgt - 1) / 2], [0, 0, 1]]
        c, s = math.cos(math.radians(yaw)), math.sin(math.radians(yaw))
        # columns: the camera's x (right), y (down) and z (forward) axes in the ego frame
        cam2ego[i, :3, :3] = [[s, 0, c], [-c, 0, s], [0, -1, 0]]
        cam2ego[i, :3, 3] = [x, y, z]
    return intrinsics, cam2ego, [r[0] for r in rig]


LIDAR_HEIGHT = 1.8  # m, the LiDAR spins on the roof at ego (0, 0, 1.8)


def lidar_dirs(cfg: Config):
    """Unit beam directions (beams * azimuths, 3) in the ego frame."""
    el = np.radians(np.linspace(*cfg.lidar_elevation, cfg.lidar_beams))
    # half a step off the ego axes: a return at exactly x = 0 or y = 0 would lie on a voxel boundary, where the
    # last bit of floating point (which differs between CPUs) picks its voxel
    az = (np.arange(cfg.lidar_azimuths) + 0.5) * (2 * math.pi / cfg.lidar_azimuths)
    el, az = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)


def lidar_cast(scene: Scene, t, cfg: Config):
    """Every beam of one LiDAR revolution at time t (taken as instantaneous),
    each (beams, azimuths): its range (inf where nothing is hit within
    lidar_range), the class id and the index of the box it hits (-1 for the
    ground and tree crowns)."""
    pose = ego_pose(scene, t)
    d_ego = lidar_dirs(cfg)
    origin = transform(pose, [0, 0, LIDAR_HEIGHT])
    dist = np.empty(len(d_ego))
    cls = np.empty(len(d_ego), int)
    box = np.empty(len(d_ego), int)
    for sector in np.array_split(np.arange(len(d_ego)).reshape(cfg.lidar_beams, -1), 8, axis=1):
        sector = sector.ravel()  # cast 45 degree sectors separately, so that culling works
        dist[sector], cls[sector], _, _, box[sector] = cast_rays(scene, t, origin, d_ego[sector] @ pose[:3, :3].T)
    dist[dist >= cfg.lidar_range] = np.inf
    shape = (cfg.lidar_beams, cfg.lidar_azimuths)
    return dist.reshape(shape), cls.reshape(shape), box.reshape(shape)


def lidar_returns(ranges, cls, box, cfg: Config):
    """The returns of a lidar_cast: points (P, 3) in the ego frame, their class ids (P,) and box indices (P,)."""
    hit = np.isfinite(ranges)  # (beams, azimuths)
    points = lidar_dirs(cfg)[hit.ravel()] * ranges[hit, None] + [0, 0, LIDAR_HEIGHT]
    return points, cls[hit], box[hit]


def lidar_sweep(scene: Scene, t, cfg: Config):
    """One LiDAR revolution at time t (taken as instantaneous).

    Returns points (P, 3) in the ego frame at t, their class ids (P,) and the
    index of the box each hit (P,), -1 for the ground and tree crowns.
    """
    return lidar_returns(*lidar_cast(scene, t, cfg), cfg)


def render_frame(scene: Scene, kf, cfg: Config, lidar=True):
    """Sensor data of keyframe kf: six shaded images, their depth maps, the
    poses and, if `lidar`, a LiDAR sweep. Returns images (N, 3, Hi, Wi) float32
    in [0, 1]; depth (N, Hi, Wi) metres along each camera's z axis (inf =
    nothing hit); intrinsics (N, 3, 3); cam2ego (N, 4, 4); ego2world (4, 4);
    lidar (P, 3) in the ego frame; lidar_labels (P,)."""
    t = kf * cfg.keyframe_dt
    intrinsics, cam2ego, _ = camera_rig(cfg)
    pose = ego_pose(scene, t)
    v, u = np.indices(cfg.image_size)
    pix = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3)  # (Hi*Wi, 3) pixel centres
    images = []
    depth = []
    for intr, c2e in zip(intrinsics, cam2ego):
        cam2world = pose @ c2e
        d = (pix @ np.linalg.inv(intr).T) @ cam2world[:3, :3].T  # (Hi*Wi, 3), camera-z component 1
        z, _, normal, color, _ = cast_rays(scene, t, cam2world[:3, 3], d)
        length = np.linalg.norm(d, axis=1)  # metres per unit of depth along each ray
        light = 0.45 + 0.55 * np.clip(normal @ SUN, 0, 1)
        fog = np.exp(-z * length / 60.0)[:, None]  # 0 where nothing is hit (z = inf): all sky there
        sky = SKY * (1.0 - 0.25 * np.clip(-d[:, 2:3] / length[:, None], -1, 1))
        rgb = (color * light[:, None]) * fog + sky * (1 - fog)
        images.append(rgb.reshape(*cfg.image_size, 3).transpose(2, 0, 1))
        depth.append(z.reshape(cfg.image_size))
    frame = dict(
        intrinsics=intrinsics.astype(np.float32),
        cam2ego=cam2ego.astype(np.float32),
        ego2world=pose,
        images=np.clip(np.stack(images), 0, 1).astype(np.float32),
        depth=np.stack(depth).astype(np.float32),
    )
    if lidar:
        points, frame["lidar_labels"], _ = lidar_sweep(scene, t, cfg)
        frame["lidar"] = points.astype(np.float32)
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


def fuse_lidar(scene: Scene, kf, cfg: Config, num_keyframes=None, ego_kf=None, cache=None, with_labels=False):
    """LiDAR of `num_keyframes` keyframes centred on keyframe kf, plus the sweeps
    between them, in the ego frame of keyframe `ego_kf` (default kf). With
    cfg.move_cars every moving car's points go with its box to the time of kf
    (explicit supervision, paper Table 7), so they do not smear.

    Returns points (P, 3), and their class ids (P,) if `with_labels`. Pass the
    same `cache` dict for calls on one scene to cast every sweep only once.
    """
    n = cfg.fused_keyframes if num_keyframes is None else num_keyframes
    if n < 1 or n % 2 == 0:
        raise ValueError(f"num_keyframes = {n}: must be odd and >= 1 (a window centred on keyframe kf)")
    half = n // 2  # keyframes on either side of kf
    per = cfg.sweeps_between + 1  # sweeps per keyframe interval
    cache = {} if cache is None else cache
    points = []
    labels = []
    for sweep in range((kf - half) * per, (kf + half) * per + 1):  # sweep i is at time i * dt / per
        t = sweep * cfg.keyframe_dt / per
        if sweep not in cache:  # cast once per cache: the returns in the world frame, their class ids and boxes
            returns, c, box = lidar_sweep(scene, t, cfg)
            cache[sweep] = (transform(ego_pose(scene, t), returns), c, box)  # ego(t) -> world
        world, c, box = cache[sweep]
        if cfg.move_cars:  # the velocity of the box each point is on (0 for static ones and for the ground)
            v = np.where(box[:, None] >= 0, scene.box_velocity[box], 0.0)
            world = world + np.column_stack([v * (kf * cfg.keyframe_dt - t), np.zeros(len(v))])
        points.append(world)
        labels.append(c)
    world2ego = np.linalg.inv(ego_pose(scene, (kf if ego_kf is None else ego_kf) * cfg.keyframe_dt))
    points = transform(world2ego, np.concatenate(points))  # world -> ego(ego_kf)
    return (points, np.concatenate(labels)) if with_labels else points


def voxelize(points, cfg: Config):
    """Binary occupancy (D, H, W) of points (P, 3) in the ego frame; (Z, Y, X) order."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"voxelize expects points of shape (P, 3), got {points.shape}")
    grid = np.zeros(cfg.grid_shape, bool)
    grid[voxel_index(points, cfg)[0]] = True
    return grid


def voxel_index(points, cfg: Config):
    """The voxel of every point (P, 3) that lies in the grid, as a (z, y, x) index tuple, and which points those
    are (P,) bool."""
    D, H, W = cfg.grid_shape
    idx = np.floor((points - cfg.pc_range[:3]) / cfg.voxel_size).astype(np.int64)  # (P, 3) as (ix, iy, iz)
    inside = np.all((idx >= 0) & (idx < [W, H, D]), axis=1)  # floor, not truncation: -0.3 is -1, dropped
    return tuple(idx[inside][:, ::-1].T), inside


def occupancy_targets(scene: Scene, kf, cfg: Config, cache=None):
    """4D occupancy targets (T, D, H, W) bool: fused LiDAR at keyframes kf, kf+1,
    ..., kf+F, every one in the ego frame of keyframe kf."""
    cache = {} if cache is None else cache
    return np.stack(  # k = 0 (now), 1, ..., F
        [voxelize(fuse_lidar(scene, kf + k, cfg, ego_kf=kf, cache=cache), cfg) for k in range(1 + cfg.future_frames)]
    )


MOVING_MARGIN = 2  # voxels of free space around moving objects counted by moving-object IoU


def voxel_centers(cfg: Config):
    """Ego-frame centre of every voxel, (D, H, W, 3) as (x, y, z)."""
    index = np.stack(np.indices(cfg.grid_shape)[::-1], -1)  # (D, H, W, 3): every voxel's (ix, iy, iz)
    return np.add(cfg.pc_range[:3], (index + 0.5) * cfg.voxel_size)


def box_ids(scene: Scene, t, points, keep):
    """1 + the index of the box (of those where `keep` (J,) is true) that holds each world point of points
    (..., 3) at time t; 0 where none does."""
    return boxes_holding(boxes_at(scene, t), scene.box_half, scene.box_yaw, points, keep)


def boxes_holding(centers, half, yaw, points, keep):
    """1 + the index of the box (centres (J, 3), half extents (J, 3) and yaws (J,); of those where `keep` (J,) is
    true) that holds each point of points (..., 3); 0 where none does. A box holds its lower faces, not its upper
    ones."""
    ids = np.zeros(points.shape[:-1], np.int64)
    flat = points.reshape(-1, 3)
    middle = flat.mean(0)
    reach = np.linalg.norm(flat - middle, axis=1).max()
    near = keep & (np.linalg.norm(centers - middle, axis=1) < reach + np.linalg.norm(half, axis=1))
    for j in np.nonzero(near)[0]:  # the boxes that can reach the points
        loc = rotate_yaw(points - centers[j], -yaw[j])  # the points in the box's frame
        inside = (loc >= -half[j]) & (loc < half[j])  # (..., 3): per axis
        ids[inside[..., 0] & inside[..., 1] & inside[..., 2]] = j + 1  # not .all(-1): 10x slower over 3 values
    return ids


def label_grid(scene: Scene, t, ego2world, cfg: Config, moving_only=False):
    """Class id (D, H, W) of the solid at every voxel centre, with the objects
    where they are at time t and the grid in the ego frame `ego2world`. The
    ground layer takes the ground's class (road, sidewalk, terrain) where no
    box is; spheres override boxes. `moving_only` keeps only moving boxes."""
    p = transform(ego2world, voxel_centers(cfg))  # (D, H, W, 3) world
    moving = np.linalg.norm(scene.box_velocity, axis=1) > 0
    g = cfg.ground_layer
    ids = box_ids(scene, t, p, moving | (not moving_only))  # all boxes, or only the moving ones
    out = np.where(ids > 0, scene.box_class[ids - 1], EMPTY)
    if not moving_only:
        out[g] = np.where(ids[g] > 0, out[g], ground_class(scene, p[g, ..., :2]))
        for c, r in zip(scene.sphere_center, scene.sphere_radius):
            out[np.linalg.norm(p - c, axis=-1) < r] = VEGETATION
    return out


def semantic_targets(scene: Scene, kf, cfg: Config):
    """Dense semantic occupancy (D, H, W) of keyframe kf, class ids in the ego
    frame: the "human annotation" a labelled dataset would provide."""
    t = kf * cfg.keyframe_dt
    return label_grid(scene, t, ego_pose(scene, t), cfg)


def moving_masks(scene: Scene, kf, cfg: Config):
    """(T, D, H, W) bool: where moving-object IoU is counted. Horizon k: the
    voxels a moving object fills at keyframe kf or at kf + k (ego frame of kf),
    widened by MOVING_MARGIN voxels in x and y. Without the margin, nearly all
    counted voxels are occupied in the (smeared) target, and predicting "all
    occupied" would beat any forecast; with it, free space around the cars
    counts too, so a blurry or a stale forecast pays. The ground layer is left
    out: the road under a car is occupied whether or not the car is there."""
    pose = ego_pose(scene, kf * cfg.keyframe_dt)
    times = (kf + np.arange(1 + cfg.future_frames)) * cfg.keyframe_dt
    return widen_moving([label_grid(scene, t, pose, cfg, moving_only=True) > 0 for t in times], cfg)


def widen_moving(filled, cfg: Config):
    """T x (D, H, W) bool, where moving objects are at each horizon (index 0: now) -> the masks of moving_masks."""
    masks = np.stack([filled[0] | later for later in filled])  # (T, D, H, W): filled now, or at the horizon
    r = MOVING_MARGIN  # a (2r + 1) x (2r + 1) max-pool over y and x widens every mask by r cells (in NumPy: labels
    padded = np.pad(masks, ((0, 0), (0, 0), (r, r), (r, r)))  # are made in forked workers, where torch may hang)
    masks = np.lib.stride_tricks.sliding_window_view(padded, (2 * r + 1, 2 * r + 1), axis=(2, 3)).max((-2, -1))
    masks[:, cfg.ground_layer] = False
    return masks


def vehicle_boxes(scene: Scene, kf, cfg: Config):
    """Vehicles whose centre lies in the grid at keyframe kf, in its ego frame:
    (M, 9) as (x, y, z, length, width, height, yaw, vx, vy). Velocity is the
    world velocity (parked cars: 0) expressed in ego axes."""
    t = kf * cfg.keyframe_dt
    return ego_boxes(
        ego_pose(scene, t),
        boxes_at(scene, t),
        2 * scene.box_half,
        scene.box_yaw,
        scene.box_velocity,
        scene.box_class == VEHICLE,
        cfg,
    )


def ego_boxes(ego2world, center, size, yaw, velocity, keep, cfg: Config):
    """World boxes (J, 3) centres, (J, 3) sizes, (J,) yaws, (J, 2) xy velocities -> those where `keep` (J,) whose
    centre lies in the grid, in the ego frame: (M, 9) as (x, y, z, length, width, height, yaw, vx, vy)."""
    world2ego = np.linalg.inv(ego2world)
    c = transform(world2ego, center)
    keep = keep & np.all((c[:, :2] >= cfg.pc_range[:2]) & (c[:, :2] < cfg.pc_range[3:5]), axis=1)
    ego_yaw = math.atan2(ego2world[1, 0], ego2world[0, 0])
    yaw = (yaw[keep] - ego_yaw + math.pi) % (2 * math.pi) - math.pi
    vel = velocity[keep] @ world2ego[:2, :2].T
    return np.concatenate([c[keep], size[keep], yaw[:, None], vel], 1)


def vehicle_footprints(scene: Scene, kf, cfg: Config):
    """Motion labels, FIERY's future instance segmentation: (T, H, W) int16,
    1 + the index of the vehicle whose box covers each BEV cell centre at
    keyframes kf, ..., kf + F, all in the ego frame of kf; 0 = no vehicle. The
    ids follow each vehicle over time."""
    pose = ego_pose(scene, kf * cfg.keyframe_dt)
    times = (kf + np.arange(1 + cfg.future_frames)) * cfg.keyframe_dt
    cells = transform(pose, voxel_centers(cfg)[cfg.ground_layer + 1])  # (H, W, 3) world, 0.5 m up
    return np.stack([box_ids(scene, t, cells, scene.box_class == VEHICLE) for t in times]).astype(np.int16)


def depth_targets(points, intrinsics, cam2ego, cfg: Config):
    """Targets of monocular depth pre-training, as BEVDepth supervises depth: LiDAR points (P, 3) in the ego
    frame, projected into every camera -> (N, h, w) int8, per feature cell the depth bin of its nearest return,
    -1 where no return falls or the nearest is outside the bins. Cell j holds the pixels u in [s j - 1/2,
    s j + s - 1/2) (s = FEATURE_STRIDE, pixel centres at integers)."""
    h, w = cfg.feature_size
    d0, _, step = cfg.depth_bins
    out = np.full((len(intrinsics), h, w), np.inf)
    for n, (intr, c2e) in enumerate(zip(intrinsics, cam2ego)):
        p = (points - c2e[:3, 3]) @ c2e[:3, :3]  # (P, 3) in the camera frame: R^T (p - t)
        p = p[p[:, 2] > 1e-3]
        pixels = (p @ intr.T)[:, :2].T / p[:, 2]  # (2, P): (u, v) of each point
        j, i = np.floor((pixels + 0.5) / FEATURE_STRIDE).astype(int)  # the feature cell (column, row) of each pixel
        inside = (j >= 0) & (j < w) & (i >= 0) & (i < h)
        np.minimum.at(out[n], (i[inside], j[inside]), p[inside, 2])  # the nearest return of every cell
    bins = np.floor((out - d0) / step)
    return np.where((bins >= 0) & (bins < cfg.num_depth_bins), bins, -1).astype(np.int8)


# ---- 5. Datasets ------------------------------------------------------------
# A sample is one keyframe: the six images and the rig (what the model sees)
# and its labels. Scenes are split by seed into three disjoint pools, so no
# held-out frame ever shares a street with a training frame. The unlabelled
# pool is the largest, as in practice (image-LiDAR pairs are free, 3D labels
# are not).

LABELS = ("occupancy", "semantic", "moving", "boxes", "motion")
MAX_BOXES = 32  # boxes per sample are padded with NaN rows to this many


def scene_seeds(cfg: Config, pool):
    """Disjoint scene seeds for the pools 'pretrain', 'labelled' and 'eval'."""
    offset = dict(pretrain=0, labelled=100_000, eval=200_000)[pool]
    return [cfg.seed * 1_000_000 + offset + i for i in range(getattr(cfg, f"{pool}_scenes"))]


def scene_samples(cfg: Config, seed, labels=LABELS):
    """Every keyframe of the scene `seed`, stacked: images (S, 1 + h, N, 3,
    Hi, Wi) uint8 of keyframes kf-h .. kf (h = history_frames), past2now (S, h,
    4, 4) from the ego frame of each past keyframe to that of kf, intrinsics
    (S, N, 3, 3), cam2ego (S, N, 4, 4), and the labels asked for: occupancy
    (S, T, D, H, W) bool, semantic (S, D, H, W) int8, moving (S, T, D, H, W)
    bool, boxes (S, MAX_BOXES, 9) NaN-padded, motion (S, T, H, W) int16,
    lidar_depth (S, N, h, w) int8 (see depth_targets)."""
    scene = make_scene(cfg, seed)
    cache = {}  # LiDAR sweeps, cast once for all the labels of the scene
    h = cfg.history_frames
    frames = {kf: render_frame(scene, kf, cfg, lidar=False) for kf in range(-h, cfg.keyframes_per_scene)}  # past too

    def label(name, kf):
        """The label `name` of keyframe kf."""
        if name == "occupancy":
            return occupancy_targets(scene, kf, cfg, cache)
        if name == "semantic":
            return semantic_targets(scene, kf, cfg).astype(np.int8)
        if name == "moving":
            return moving_masks(scene, kf, cfg)
        if name == "motion":
            return vehicle_footprints(scene, kf, cfg)
        if name == "boxes":
            return pad_boxes(vehicle_boxes(scene, kf, cfg))
        if name == "lidar_depth":
            own_sweep = fuse_lidar(scene, kf, cfg, 1, cache=cache)  # the keyframe's own sweep (nothing to move)
            return depth_targets(own_sweep, frames[kf]["intrinsics"], frames[kf]["cam2ego"], cfg)
        raise ValueError(f"no label {name!r}: choose from {LABELS + ('lidar_depth',)}")

    samples = []
    for kf in range(cfg.keyframes_per_scene):
        now = frames[kf]
        images = np.stack([frames[kf - j]["images"] for j in range(h, -1, -1)])  # (1 + h, N, 3, Hi, Wi), oldest first
        world2now = np.linalg.inv(now["ego2world"])
        past2now = np.array([world2now @ frames[kf - j]["ego2world"] for j in range(h, 0, -1)]).reshape(h, 4, 4)
        samples.append(
            dict(
                images=np.round(images * 255).astype(np.uint8),
                past2now=past2now.astype(np.float32),
                intrinsics=now["intrinsics"],
                cam2ego=now["cam2ego"],
                scene=seed,
                keyframe=kf,
                **{name: label(name, kf) for name in labels},
            )
        )
    return {k: np.stack([sample[k] for sample in samples]) for k in samples[0]}


def pad_boxes(boxes):
    """(M, 9) -> (MAX_BOXES, 9) float32, NaN rows after the boxes (the first MAX_BOXES)."""
    boxes = boxes[:MAX_BOXES].astype(np.float32)
    return np.pad(boxes, ((0, MAX_BOXES - len(boxes)), (0, 0)), constant_values=np.nan)


def build_dataset(cfg: Config, seeds, labels=LABELS, workers=0, make=scene_samples):
    """The samples of all scenes in `seeds`, concatenated (see scene_samples; `make` reads one scene, by seed or,
    for nuScenes, by name; a scene without samples is {}). workers > 1 makes scenes in parallel processes (same
    result)."""
    rank, world = distributed()
    every = list(seeds)
    seeds = every[rank::world]  # under torchrun each rank makes its share; all gather them below
    if workers > 1 and len(seeds) > 1:
        import multiprocessing

        context = multiprocessing.get_context("spawn" if sys.platform == "darwin" else "fork")
        with context.Pool(min(workers, len(seeds))) as pool:
            parts = pool.starmap(make, [(cfg, s, labels) for s in seeds])
    else:
        parts = [make(cfg, s, labels) for s in seeds]
    if world > 1:
        shares = [None] * world
        torch.distributed.all_gather_object(shares, parts)
        parts = [shares[i % world][i // world] for i in range(len(every))]  # back in the order of the seeds
    parts = [p for p in parts if p]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else {}


def subset(data, fraction):
    """The samples of the first ceil(fraction * scenes) scenes: a label
    fraction is taken by scene, never by frame."""
    scenes = list(dict.fromkeys(data["scene"]))
    keep = np.isin(data["scene"], scenes[: max(1, math.ceil(fraction * len(scenes) - 1e-9))])
    return {k: v[keep] for k, v in data.items()}


def write_atomic(path, write):
    """Write a file whole or not at all: write(a temporary path beside it), then rename it to `path`."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    root, ext = os.path.splitext(path)
    tmp = f"{root}.partial-{os.getpid()}{ext}"  # same folder: the rename is atomic; same extension: np.savez keeps it
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_text(path, text):
    """Write text to the file at path, whole or not at all."""
    write_atomic(path, lambda p: open(p, "w").write(text))


# data_tiny/: a few sequences saved with every array (its README.md lists them),
# for the notebooks and tests. The suite regenerates it and compares.
TINY_SEEDS = (7, 8)
FIELDS = tuple(Config.__annotations__)
DATA_FIELDS = FIELDS[: FIELDS.index("depth_bins")]  # the fields the data depend on: grid, time, sensors (and world)


def make_data_tiny(path, cfg=None):
    """Write data_tiny/scenes.npz for the scenes TINY_SEEDS."""
    cfg = cfg or Config()
    data = build_dataset(cfg, TINY_SEEDS)
    frames = [render_frame(make_scene(cfg, int(s)), int(kf), cfg) for s, kf in zip(data["scene"], data["keyframe"])]
    data["depth"] = np.stack([f["depth"] for f in frames]).astype(np.float16)
    data["ego2world"] = np.stack([f["ego2world"] for f in frames])
    data["lidar"] = np.concatenate([f["lidar"] for f in frames])
    data["lidar_labels"] = np.concatenate([f["lidar_labels"] for f in frames]).astype(np.int8)
    data["lidar_count"] = np.array([len(f["lidar"]) for f in frames])
    data["config"] = json.dumps({k: getattr(cfg, k) for k in DATA_FIELDS})
    write_atomic(os.path.join(path, "scenes.npz"), lambda p: np.savez_compressed(p, **data))


DATA_TINY = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data_tiny")


def load_data_tiny(path=DATA_TINY):
    """Read data_tiny/scenes.npz; a missing, corrupt or outdated file raises
    an error that says how to regenerate it."""
    fix = f"regenerate it with `python uniworld.py --make-data {path}`"
    file = os.path.join(path, "scenes.npz")
    try:
        with np.load(file) as npz:
            data = dict(npz)
    except FileNotFoundError:
        raise FileNotFoundError(f"{file} does not exist: {fix}") from None
    except Exception as e:
        raise ValueError(f"{file} is not a readable .npz file ({e}): {fix}") from None
    missing = sorted(set(LABELS + INPUTS + ("depth", "lidar", "config")) - set(data))
    if missing:
        raise ValueError(f"{file} lacks the arrays {missing}: {fix}")
    if json.loads(str(data["config"])) != json.loads(json.dumps({k: getattr(Config(), k) for k in DATA_FIELDS})):
        raise ValueError(f"{file} was made with other world, sensor or label settings than this Config's: {fix}")
    return data


INPUTS = ("images", "intrinsics", "cam2ego", "past2now")  # what the model sees of a sample


def to_device(data, idx, device, keys=INPUTS):
    """Samples idx of `data` as tensors; images become float in [0, 1]. The
    arrays are copied into torch's own (64-byte aligned) memory: results of
    vectorised kernels must not depend on where NumPy happened to put a batch."""
    out = {k: torch.tensor(data[k][idx], device=device) for k in keys}
    if "images" in out:
        out["images"] = out["images"].float() / 255
    return out


# ---- 6. nuScenes ------------------------------------------------------------
# The paper's data, read into the same sample dict that scene_samples makes,
# so that nothing downstream asks where a sample came from; and the toy world
# written out in the same format: the reader's test fixture, and a way to open
# the toy in any nuScenes tool. The format is JSON tables and flat binary files
# (shared/NUSCENES.md is the facts sheet); nuscenes-devkit pins numpy < 2, so
# this is plain JSON and NumPy. Every sample_data row j has its own sensor2ego
# C_j (calibrated_sensor) and ego2world P_j (ego_pose): a point of row j goes
# to the ego frame of keyframe r, that of its LIDAR_TOP row, by
# inv(P_r) P_j C_j. On nuScenes the split names the scenes and every keyframe
# with its history and future is a sample: the toy's scene counts and
# keyframes_per_scene do not apply.

NUSCENES_CAMERAS = "CAM_FRONT CAM_FRONT_RIGHT CAM_FRONT_LEFT CAM_BACK CAM_BACK_LEFT CAM_BACK_RIGHT".split()  # the rig's
# the detection challenge's 5 vehicle classes (bus: two categories); not the emergency vehicles
NUSCENES_VEHICLES = """vehicle.car vehicle.truck vehicle.bus.bendy vehicle.bus.rigid vehicle.trailer
vehicle.construction""".split()
LIDARSEG_CLASSES = {  # lidarseg name -> class; others: dropped
    "flat.driveable_surface": ROAD,
    "flat.sidewalk": SIDEWALK,
    "flat.terrain": TERRAIN,
    "static.manmade": BUILDING,
    "static.vegetation": VEGETATION,
    **dict.fromkeys(NUSCENES_VEHICLES, VEHICLE),
}
LABEL_FREE = ("occupancy", "lidar_depth")  # made from the LiDAR alone: all that pre-training may read
EGO_BODY = (1.0, 2.7)  # half extents (x right, y forward) of the ego car around LIDAR_TOP, m: its returns are dropped
MOVING_SPEED = 0.3  # m/s: a vehicle faster moves (a guess at parked ones' jitter on nuScenes; toy cars: >= 0.5 or 0)
VAL_SCENES = {  # a version's val scenes, scene-NNNN (nuscenes-devkit utils/splits.py); train: the others
    "v1.0-mini": "0103 0916",  # train: the other 8
    "v1.0-trainval": """0003 0012 0013 0014 0015 0016 0017 0018 0035 0036 0038 0039 0092 0093 0094 0095 0096 0097 0098
0099 0100 0101 0102 0103 0104 0105 0106 0107 0108 0109 0110 0221 0268 0269 0270 0271 0272 0273 0274 0275
0276 0277 0278 0329 0330 0331 0332 0344 0345 0346 0519 0520 0521 0522 0523 0524 0552 0553 0554 0555 0556
0557 0558 0559 0560 0561 0562 0563 0564 0565 0625 0626 0627 0629 0630 0632 0633 0634 0635 0636 0637 0638
0770 0771 0775 0777 0778 0780 0781 0782 0783 0784 0794 0795 0796 0797 0798 0799 0800 0802 0904 0905 0906
0907 0908 0909 0910 0911 0912 0913 0914 0915 0916 0917 0919 0920 0921 0922 0923 0924 0925 0926 0927 0928
0929 0930 0931 0962 0963 0966 0967 0968 0969 0971 0972 1059 1060 1061 1062 1063 1064 1065 1066 1067 1068
1069 1070 1071 1072 1073""",  # 150; train: the other 700
}
NUSCENES_CACHE = os.path.expanduser("~/.cache/uniworld")  # prepared nuScenes samples (cached_samples)


def quaternion_matrix(q):
    """The rotation (3, 3) of a quaternion q = (w, x, y, z), nuScenes' order, normalised first as pyquaternion
    does: R = (w^2 - v.v) I + 2 v v^T + 2 w [v]_x, with v = (x, y, z) and [v]_x the cross-product matrix."""
    w, *v = np.asarray(q, float) / np.linalg.norm(q)
    return (w * w - np.dot(v, v)) * np.eye(3) + 2 * np.outer(v, v) + 2 * w * np.cross(np.eye(3), v)


def pose_matrix(row):
    """The 4 x 4 transform [R(q) | t] of a calibrated_sensor row (sensor2ego) or an ego_pose row (ego2world)."""
    pose = np.eye(4)
    pose[:3, :3] = quaternion_matrix(row["rotation"])
    pose[:3, 3] = row["translation"]
    return pose


@functools.cache
def nuscenes_table(folder, name):
    """The rows of the table <folder>/<name>.json (folder: <dataroot>/<version>), by token; read once per process."""
    path = os.path.join(folder, f"{name}.json")
    try:
        with open(path) as f:
            return {row["token"]: row for row in json.load(f)}
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such table; a complete nuScenes download (or export) has it") from None
    except (ValueError, KeyError, TypeError) as e:  # a JSONDecodeError is a ValueError
        raise ValueError(
            f"{path} is not a nuScenes table, a JSON list of rows with tokens ({e}): fetch it again"
        ) from None


def nuscenes_split(cfg: Config, pool):
    """The scene names of a pool ('pretrain', 'labelled', 'eval'): from <version>/splits.json where it exists (the
    export writes the toy's pools there), else the official split: 'eval' is the val scenes, 'pretrain' and
    'labelled' are both the train scenes (of v1.0-mini or v1.0-trainval)."""
    folder = cfg.tables
    if not os.path.isdir(folder):
        raise FileNotFoundError(
            f"{folder}: no such folder; --nuscenes names the dataroot (it holds samples/, sweeps/ and {cfg.version}/), "
            "--version its tables"
        )
    path = os.path.join(folder, "splits.json")
    if os.path.exists(path):
        return json.load(open(path))[pool]
    val = VAL_SCENES.get(cfg.version)
    if val is None:
        raise ValueError(
            f"{path}: missing, and {cfg.version} has no official split here; write one: "
            '{"pretrain": [scene names], "labelled": [...], "eval": [...]}'
        )
    return sorted(
        s["name"]
        for s in nuscenes_table(folder, "scene").values()
        if (s["name"][-4:] in val.split()) == (pool == "eval")
    )


@functools.cache
def nuscenes_keyframes(folder):
    """The keyframe sample_data rows by (sample token, channel): the devkit's sample['data']. The channel is read
    off the file name, samples/CHANNEL/..., as nuScenes lays its files out."""
    rows = nuscenes_table(folder, "sample_data").values()
    return {(r["sample_token"], r["filename"].split("/")[1]): r for r in rows if r["is_key_frame"]}


def box_velocity(table, ann):
    """nuscenes-devkit's box_velocity: an annotation's global velocity (3,), m/s, from the previous to the next
    annotation of its instance (itself where one is missing). NaN with neither, or when the two are more than
    1.5 s (its max_time_diff) apart, twice that for a centred difference. The time is the µs difference, exactly.
    `table`: a table's rows by its name."""
    first, last = (table("sample_annotation")[ann[k]] if ann[k] else ann for k in ("prev", "next"))
    dt = 1e-6 * (
        table("sample")[last["sample_token"]]["timestamp"] - table("sample")[first["sample_token"]]["timestamp"]
    )
    if first is last or dt > 1.5 * (1 + bool(ann["prev"] and ann["next"])):
        return np.full(3, np.nan)
    return np.subtract(last["translation"], first["translation"]) / dt


@functools.cache
def nuscenes_vehicles(folder):
    """The NUSCENES_VEHICLES of every sample in the global frame, in the table's order, as ego_boxes takes world
    boxes: {sample token: (instance tokens (M,), centres (M, 3), sizes (M, 3) as (length, width, height), yaws
    (M,), velocities (M, 2))}. nuScenes gives sizes as (w, l, h); the velocity is box_velocity's, and 0 where
    that is NaN (as mmdetection3d sets it)."""
    table = functools.partial(nuscenes_table, folder)
    out = {s: ([], []) for s in table("sample")}
    for ann in table("sample_annotation").values():
        category = table("category")[table("instance")[ann["instance_token"]]["category_token"]]["name"]
        if category in NUSCENES_VEHICLES:
            width, length, height = ann["size"]
            yaw = math.atan2(*quaternion_matrix(ann["rotation"])[[1, 0], 0])  # atan2(R[1, 0], R[0, 0])
            velocity = np.nan_to_num(box_velocity(table, ann)[:2])
            tokens, boxes = out[ann["sample_token"]]
            tokens.append(ann["instance_token"])
            boxes.append([*ann["translation"], length, width, height, yaw, *velocity])
    for s, (tokens, boxes) in out.items():
        boxes = np.reshape(boxes, (-1, 9))  # (M, 9) as (x, y, z, length, width, height, yaw, vx, vy)
        out[s] = (tokens, boxes[:, :3], boxes[:, 3:6], boxes[:, 6], boxes[:, 7:])
    return out


def nuscenes_samples(cfg: Config, name, labels=LABELS):
    """Every keyframe of the nuScenes scene `name` that has history_frames keyframes before it, future_frames
    after it and (fused_keyframes - 1) / 2 more on either side for the fusion, stacked as scene_samples stacks
    them (the same names, shapes and dtypes; keyframe = the index in the scene, scene = the number in its name):
      * images: the cameras (in camera_rig's order) of the keyframe and its history, resized to image_size;
        intrinsics scaled to match; cam2ego = inv(P_r) P_c C_c, each camera through its own ego pose. The model
        lifts the history frames with the current keyframe's cam2ego too (the toy's rig is fixed);
      * past2now = inv(P_r) P_past, of the LIDAR_TOP rows' ego poses;
      * occupancy: at now and each horizon, the LiDAR of fused_keyframes keyframes and every sweep between
        them, each row through its own C and P into the ego frame of now, less the ego car's own body (EGO_BODY,
        in the sensor frame, as the devkit's remove_close does); lidar_depth: the keyframe's own sweep;
      * boxes: the NUSCENES_VEHICLES whose centre lies in the grid, every annotation kept (no filter on LiDAR
        points or visibility: the toy keeps occluded cars too); moving: the voxel centres inside a vehicle
        faster than MOVING_SPEED, now or at the horizon (widened as moving_masks does); motion: the vehicles'
        footprints, ids kept by instance;
      * semantic: the nuScenes-lidarseg labels of the fused keyframes (sweeps have none), mapped by
        LIDARSEG_CLASSES: a voxel takes the largest class id among its points (vehicle over the static classes
        over the ground), so it labels surfaces only, where the toy's geometry labels solids whole."""
    folder = cfg.tables
    table = functools.partial(nuscenes_table, folder)
    keyframe = nuscenes_keyframes(folder)
    token = next(s["first_sample_token"] for s in table("scene").values() if s["name"] == name)
    samples = []  # the scene's sample tokens in time order
    while token:
        samples.append(token)
        token = table("sample")[token]["next"]
    lidar = [keyframe[s, "LIDAR_TOP"] for s in samples]
    hgt, wid = cfg.image_size
    half = cfg.fused_keyframes // 2
    T = 1 + cfg.future_frames
    ids = {}  # instance token -> its id in motion, over the scene

    def pose(row, kind):
        """A sample_data row's sensor2ego (kind 'calibrated_sensor') or ego2world (kind 'ego_pose')."""
        return pose_matrix(table(kind)[row[f"{kind}_token"]])

    def sensor2world(row):
        return pose(row, "ego_pose") @ pose(row, "calibrated_sensor")

    def file(row):
        """The path of a row's file (a sample_data or lidarseg row), which must exist."""
        path = os.path.join(cfg.nuscenes, row["filename"])
        if not os.path.exists(path):
            raise FileNotFoundError(f"{path}: missing (row {row['token']}); the dataroot's files must be complete")
        return path

    @functools.cache
    def image(sample, channel):
        """A sample's camera frame, its JPEG (3, Hi, Wi) uint8 resized to image_size."""
        with Image.open(file(keyframe[sample, channel])) as im:
            im.draft("RGB", (wid, hgt))  # a JPEG decodes at 1/2, 1/4 or 1/8 scale where that still covers the size
            return np.asarray(im.convert("RGB").resize((wid, hgt), Image.BILINEAR)).transpose(2, 0, 1)

    def intrinsics(row):
        """A camera's K scaled to image_size; pixel centres sit at integers, so u' = s (u + 1/2) - 1/2."""
        scale = np.diag([wid / row["width"], hgt / row["height"], 1.0])
        scale[:2, 2] = (scale.diagonal()[:2] - 1) / 2
        return scale @ table("calibrated_sensor")[row["calibrated_sensor_token"]]["camera_intrinsic"]

    @functools.cache
    def cloud(token):
        """A LIDAR_TOP frame's returns (P, 3) in its sensor frame, less the ego's body, and which of the file's
        points they are (P0,) bool, for lidarseg."""
        points = np.fromfile(file(table("sample_data")[token]), np.float32).reshape(-1, 5)[:, :3]  # x, y, z
        keep = (np.abs(points[:, :2]) >= EGO_BODY).any(1)  # outside the body's rectangle in x or y
        return points[keep], keep

    def in_ego(row, i):
        """A LIDAR_TOP row's returns (P, 3) in the ego frame of keyframe i."""
        return transform(np.linalg.inv(ego2world[i]) @ sensor2world(row), cloud(row["token"])[0])

    def fused(i, ref):
        """The LiDAR of keyframes i - half .. i + half and every sweep between them, in the ego frame of ref."""
        row = lidar[i - half]
        points = [in_ego(row, ref)]
        while row["token"] != lidar[i + half]["token"]:
            row = table("sample_data")[row["next"]]
            points.append(in_ego(row, ref))
        return np.concatenate(points)

    def holding(points, k, moving=False):
        """The motion id (...) int16 of the vehicle of keyframe k (a moving one if `moving`) that holds each world
        point of points (..., 3); 0 where none does."""
        tokens, centres, sizes, yaws, velocities = nuscenes_vehicles(folder)[samples[k]]
        keep = (np.hypot(*velocities.T) > MOVING_SPEED) | (not moving)
        j = boxes_holding(centres, sizes / 2, yaws, points, keep)
        return np.array([0] + [ids.setdefault(t, len(ids) + 1) for t in tokens], np.int16)[j]

    def semantic(i):
        """The class ids (D, H, W) int8 of keyframe i, from lidarseg (see above)."""
        lut = np.zeros(256, np.int8)  # lidarseg index -> class id
        for c in table("category").values():
            lut[c["index"]] = LIDARSEG_CLASSES.get(c["name"], EMPTY)
        files = {r["sample_data_token"]: r for r in table("lidarseg").values()}
        grid = np.zeros(cfg.grid_shape, np.int8)
        for row in lidar[i - half : i + half + 1]:
            idx, inside = voxel_index(in_ego(row, i), cfg)
            keep = cloud(row["token"])[1]
            np.maximum.at(grid, idx, lut[np.fromfile(file(files[row["token"]]), np.uint8)[keep][inside]])
        return grid

    def label(name, i, sample):
        """The label `name` of keyframe i, whose inputs are `sample`."""
        centres = transform(ego2world[i], voxel_centers(cfg))  # (D, H, W, 3) world
        frames = range(i, i + T)  # now and each horizon
        if name == "occupancy":
            return np.stack([voxelize(fused(k, i), cfg) for k in frames])
        if name == "lidar_depth":
            return depth_targets(in_ego(lidar[i], i), sample["intrinsics"], sample["cam2ego"], cfg)
        if name == "semantic":
            return semantic(i)
        if name == "moving":
            return widen_moving([holding(centres, k, moving=True) > 0 for k in frames], cfg)
        if name == "motion":
            return np.stack([holding(centres[cfg.ground_layer + 1], k) for k in frames])
        if name == "boxes":
            _, *world = nuscenes_vehicles(folder)[samples[i]]
            return pad_boxes(ego_boxes(ego2world[i], *world, True, cfg))
        raise ValueError(f"no label {name!r}: choose from {LABELS + ('lidar_depth',)}")

    ego2world = [pose(r, "ego_pose") for r in lidar]
    out = []
    for i in range(max(cfg.history_frames, half), len(samples) - T + 1 - half):
        cameras = [keyframe[samples[i], c] for c in NUSCENES_CAMERAS]
        world2now = np.linalg.inv(ego2world[i])
        history = range(i - cfg.history_frames, i + 1)
        sample = dict(  # images (1 + h, N, 3, Hi, Wi), oldest first
            images=np.array([[image(samples[j], c) for c in NUSCENES_CAMERAS] for j in history]),
            past2now=np.array([world2now @ ego2world[j] for j in history[:-1]], np.float32).reshape(-1, 4, 4),
            intrinsics=np.array([intrinsics(r) for r in cameras], np.float32),
            cam2ego=np.array([world2now @ sensor2world(r) for r in cameras], np.float32),
            scene=int(name.split("-")[-1]),
            keyframe=i,
        )
        for k in labels:
            sample[k] = label(k, i, sample)
        out.append(sample)
    return {k: np.stack([s[k] for s in out]) for k in out[0]} if out else {}


def cached_samples(cfg: Config, name, labels, cache=None):
    """nuscenes_samples, kept in `cache` (default NUSCENES_CACHE, outside the dataroot, which is never written) as
    an npz per scene, named by a hash of what changes it: the dataroot and version, the time their sample_data
    table was written, the scene, the labels and the Config fields of the data. After changing the reader,
    delete the folder."""
    tables = os.path.abspath(os.path.join(cfg.tables, "sample_data.json"))
    fields = [getattr(cfg, k) for k in DATA_FIELDS + ("depth_bins",)]  # depth_bins: lidar_depth's
    key = [tables, os.path.getmtime(tables), name, sorted(labels), fields]
    path = os.path.join(cache or NUSCENES_CACHE, hashlib.sha1(json.dumps(key).encode()).hexdigest() + ".npz")
    if not os.path.exists(path):
        data = nuscenes_samples(cfg, name, labels)
        write_atomic(path, lambda p: np.savez(p, **data))
    with np.load(path) as npz:
        return dict(npz)


def dataset(cfg: Config, pool, labels=LABELS, workers=0):
    """The samples of a pool, 'pretrain', 'labelled' or 'eval': the toy's scenes (scene_seeds), or with
    cfg.nuscenes those of the dataroot's split, read through the cache. The pre-training pool gives only
    LABEL_FREE arrays, and reads no annotation, instance, category or lidarseg file. Without nuScenes-lidarseg
    the data have no "semantic". Prints how many keyframes it dropped at the scenes' edges."""
    if not cfg.nuscenes:
        return build_dataset(cfg, scene_seeds(cfg, pool), labels, workers)
    if pool == "pretrain" and not set(labels) <= set(LABEL_FREE):
        raise ValueError(f"pre-training reads no label: ask the pretrain pool for some of {LABEL_FREE}, not {labels}")
    if cfg.move_cars:
        raise ValueError("move_cars moves the toy's cars by their known velocities; the nuScenes reader cannot")
    names = nuscenes_split(cfg, pool)
    folder = cfg.tables
    if not os.path.exists(os.path.join(folder, "lidarseg.json")):
        labels = tuple(k for k in labels if k != "semantic")
    nuscenes_keyframes(folder)  # the largest table, read once, before worker processes fork
    data = build_dataset(cfg, names, labels, workers, cached_samples)
    scenes = nuscenes_table(folder, "scene").values()
    dropped = sum(s["nbr_samples"] for s in scenes if s["name"] in names) - len(data.get("keyframe", ()))
    edges = (
        f"{cfg.history_frames} past and {cfg.future_frames} future keyframes, and {cfg.fused_keyframes // 2} to fuse"
    )
    print(f"  nuScenes {pool}: {len(names)} scenes; dropped {dropped} keyframes at their edges, without {edges}")
    if not data:
        raise ValueError(f"no keyframe of the {pool} scenes {names} has {edges}: ask for fewer (--set)")
    return data


# The toy's demo pools, written as nuScenes version TOY_VERSION.
TOY_VERSION = "v1.0-toy"
NUSCENES_TABLES = """category attribute visibility instance sensor calibrated_sensor ego_pose log scene sample
sample_data sample_annotation map lidarseg""".split()  # those NuScenes loads, and lidarseg
START_US = 1_500_000_000_000_000  # the export's time 0, µs (nuScenes' are Unix times)


def yaw_quaternion(yaw, camera=False):
    """The quaternion (w, x, y, z) of a turn by `yaw` about z; with `camera`, of a camera_rig camera facing yaw,
    q_yaw q_A, where q_A = (1, -1, 1, -1) / 2 turns the ego axes into the camera's (x right, y down, z forward)."""
    c = math.cos(yaw / 2)
    s = math.sin(yaw / 2)
    return [(c + s) / 2, -(c + s) / 2, (c - s) / 2, (s - c) / 2] if camera else [c, 0.0, 0.0, s]


def link(rows):
    """Chain rows in order by their prev and next tokens, '' at the ends, as nuScenes does; the first and the last
    token (a scene's or an instance's first_ and last_ tokens)."""
    tokens = ["", *(row["token"] for row in rows), ""]
    for i, row in enumerate(rows):
        row.update(prev=tokens[i], next=tokens[i + 2])
    return tokens[1], tokens[-2]


def export_nuscenes(cfg: Config, root):
    """Write the toy's demo pools (scene_seeds) into root as nuScenes TOY_VERSION: every table NuScenes loads,
    JPEG images, .pcd.bin LiDAR (float32 x, y, z, intensity 0, ring = beam index) in the LIDAR_TOP frame (turned
    as nuScenes': x right, y forward) for the keyframes and the sweeps between, lidarseg labels of the keyframes
    (the toy's class ids; category.json's indices say so), every vehicle annotated at every keyframe, and
    splits.json with the pools. A scene runs from history_frames (or the fusion's half window) keyframes before
    keyframe 0 to the fusion's half window after the last future one, so that the reader yields exactly the
    toy's keyframes 0 .. keyframes_per_scene - 1."""
    tables = {name: [] for name in NUSCENES_TABLES}

    def add(table, token, **fields):
        """A new row of the table."""
        row = dict(token=token, **fields)
        tables[table].append(row)
        return row

    def path(filename):
        """The export's file `filename`, its folder made."""
        full = os.path.join(root, filename)
        os.makedirs(os.path.dirname(full), exist_ok=True)
        return full

    intrinsics, cam2ego, _ = camera_rig(cfg)
    for channel, intr, c2e in zip(NUSCENES_CAMERAS, intrinsics, cam2ego):  # a sensor and its sensor2ego, by channel
        yaw = math.atan2(*c2e[[1, 0], 2])  # where its z axis points
        add("sensor", channel, channel=channel, modality="camera")
        add(
            "calibrated_sensor",
            channel,
            sensor_token=channel,
            camera_intrinsic=intr,
            translation=c2e[:3, 3],
            rotation=yaw_quaternion(yaw, camera=True),
        )
    add("sensor", "LIDAR_TOP", channel="LIDAR_TOP", modality="lidar")
    lidar = add(
        "calibrated_sensor",
        "LIDAR_TOP",
        sensor_token="LIDAR_TOP",
        translation=[0, 0, LIDAR_HEIGHT],
        rotation=yaw_quaternion(-math.pi / 2),  # x right, y forward
        camera_intrinsic=[],
    )
    first = {cls: name for name, cls in reversed(LIDARSEG_CLASSES.items())}  # one category per class: its first name
    for cls, name in first.items():
        add("category", name, name=name, index=cls, description=name)
    add("visibility", "4", level="v80-100", description="visible: 80-100 %")
    splits = {pool: [f"scene-{seed}" for seed in scene_seeds(cfg, pool)] for pool in "pretrain labelled eval".split()}
    add("map", "toy", log_tokens=sum(splits.values(), []), category="semantic_prior", filename="maps/toy.png")
    Image.new("L", (1, 1)).save(path("maps/toy.png"))  # NuScenes opens a map mask per map; a log per scene
    for pool in splits:
        for seed in scene_seeds(cfg, pool):
            export_scene(cfg, seed, add, path, pose_matrix(lidar))
    for name, rows in {**tables, "splits": splits}.items():  # the rows' arrays as lists
        write_text(path(f"{TOY_VERSION}/{name}.json"), json.dumps(rows, default=np.ndarray.tolist))


def export_scene(cfg: Config, seed, add, path, lidar2ego):
    """The rows and files of the toy scene `seed` (see export_nuscenes): add(table, token, **fields) appends a row
    to a table and returns it; path(filename) is the export's file, its folder made."""
    scene = make_scene(cfg, seed)
    name = f"scene-{seed}"
    per = cfg.sweeps_between + 1
    half = cfg.fused_keyframes // 2
    keyframes = range(-max(cfg.history_frames, half), cfg.keyframes_per_scene + cfg.future_frames + half)
    chains = {}  # channel -> its sample_data rows in time order
    counts = {}  # keyframe -> the LiDAR returns on every box
    samples = []

    def record(channel, kf, t, key, ext, height=0, width=0):
        """The sample_data row of a sensor's frame at time t (of keyframe kf's sample), with its own ego pose; its
        file's path."""
        stamp = START_US + round(t * 1e6)
        token = f"{name}__{channel}__{stamp}"  # as nuScenes names the files
        pose = ego_pose(scene, t)
        add(
            "ego_pose",
            token,
            translation=pose[:3, 3],
            rotation=yaw_quaternion(math.atan2(*pose[[1, 0], 0])),
            timestamp=stamp,
        )
        filename = f"{'samples' if key else 'sweeps'}/{channel}/{token}.{ext}"
        row = add(
            "sample_data",
            token,
            sample_token=f"{name}-{kf}",
            ego_pose_token=token,
            timestamp=stamp,
            calibrated_sensor_token=channel,
            fileformat=ext[:3],
            is_key_frame=key,
            filename=filename,
            height=height,
            width=width,
        )
        chains.setdefault(channel, []).append(row)
        return path(filename)

    for kf in keyframes:
        t = kf * cfg.keyframe_dt
        samples.append(add("sample", f"{name}-{kf}", timestamp=START_US + round(t * 1e6), scene_token=name))
        images = np.round(render_frame(scene, kf, cfg, lidar=False)["images"] * 255).astype(np.uint8)  # the toy's
        for channel, im in zip(NUSCENES_CAMERAS, images):
            file = record(channel, kf, t, True, "jpg", *cfg.image_size)
            Image.fromarray(im.transpose(1, 2, 0)).save(file, quality=95, subsampling=0)  # 4:4:4: no chroma blur
        # the sweeps after the previous keyframe up to kf's own (a sweep belongs to the next keyframe); the first
        # keyframe has only its own
        for sweep in range(max((kf - 1) * per + 1, keyframes[0] * per), kf * per + 1):
            t = sweep * cfg.keyframe_dt / per  # as fuse_lidar times them
            file = record("LIDAR_TOP", kf, t, sweep == kf * per, "pcd.bin")
            cast = lidar_cast(scene, t, cfg)  # ranges, class ids, box indices (beams, azimuths)
            ring = np.nonzero(np.isfinite(cast[0]))[0]  # (P,) the beam of every return
            points, cls, box = lidar_returns(*cast, cfg)
            sensor = transform(np.linalg.inv(lidar2ego), points)
            np.column_stack([sensor, np.zeros(len(sensor)), ring]).astype(np.float32).tofile(file)
        counts[kf] = np.bincount(box[box >= 0], minlength=len(scene.box_class))  # of the keyframe's own sweep
        token = chains["LIDAR_TOP"][-1]["token"]
        seg = add("lidarseg", token, sample_data_token=token, filename=f"lidarseg/{TOY_VERSION}/{token}.bin")
        cls.astype(np.uint8).tofile(path(seg["filename"]))
    for rows in chains.values():
        link(rows)
    add("log", name, logfile=name, vehicle="toy", date_captured="", location="toy world")
    first, last = link(samples)
    add(
        "scene",
        name,
        name=name,
        log_token=name,
        nbr_samples=len(samples),
        description=f"seed {seed}",
        first_sample_token=first,
        last_sample_token=last,
    )
    for j in np.flatnonzero(scene.box_class == VEHICLE):
        instance = f"{name}-vehicle-{j}"
        anns = [
            add(
                "sample_annotation",
                f"{instance}-{kf}",
                sample_token=f"{name}-{kf}",
                size=(2 * scene.box_half[j])[[1, 0, 2]],  # (width, length, height), nuScenes' order
                rotation=yaw_quaternion(scene.box_yaw[j]),
                attribute_tokens=[],
                instance_token=instance,
                visibility_token="4",
                num_radar_pts=0,
                translation=boxes_at(scene, kf * cfg.keyframe_dt)[j],
                num_lidar_pts=int(counts[kf][j]),
            )
            for kf in keyframes
        ]
        first, last = link(anns)
        add(
            "instance",
            instance,
            category_token="vehicle.car",
            nbr_annotations=len(anns),
            first_annotation_token=first,
            last_annotation_token=last,
        )


def bench_nuscenes(cfg: Config):
    """The labels of one keyframe at nuScenes' LiDAR density (32 beams x 1084 firings a sweep, 10 sweeps a
    keyframe interval), read from an export of one toy scene per pool into a temporary folder: the median of 5
    reads, an estimate for v1.0-mini's 404 keyframes, and the same scene re-read from the cache (run_bench)."""
    import tempfile

    dense = dataclasses.replace(
        cfg,
        lidar_azimuths=1084,
        sweeps_between=9,
        keyframes_per_scene=1,
        pretrain_scenes=1,
        labelled_scenes=1,
        eval_scenes=1,
    )
    with tempfile.TemporaryDirectory() as root:
        export_nuscenes(dense, root)
        dense = dataclasses.replace(dense, nuscenes=root, version=TOY_VERSION)
        name = nuscenes_split(dense, "eval")[0]
        cpu = time.process_time()
        ms = 1000 * np.median(timeit.repeat(functools.partial(nuscenes_samples, dense, name), number=1, repeat=5))
        cpu = 200 * (time.process_time() - cpu)  # ms per read, on all threads: what a busy machine does not inflate
        points = np.mean([os.path.getsize(f) / 20 for f in glob.glob(f"{root}/*/LIDAR_TOP/*.bin")])
        cached = functools.partial(cached_samples, dense, name, LABELS, f"{root}/cache")
        cached_ms = 1000 * np.median(timeit.repeat(cached, number=1, repeat=5)[1:])  # the first one writes it
    print(
        f"nuScenes: a keyframe's inputs and every label ({points:.0f} returns a sweep, {dense.fused_keyframes} "
        f"keyframes x {dense.sweeps_between + 1} sweeps fused): {ms:.0f} ms ({cpu:.0f} ms of CPU)\n"
        f"  so at most {404 * ms / 60e3:.1f} min for v1.0-mini's 404 keyframes (this one-keyframe scene reads every\n"
        f"  sweep it fuses; a scene's keyframes share them); re-read from the cache: {cached_ms:.1f} ms a keyframe"
    )


# ---- 7. Model ---------------------------------------------------------------
# Paper Sec. 3.1 on top of LSS: a shared CNN turns every camera image into
# context features and a depth distribution over Dd bins; the lift puts each
# feature at every depth along its pixel's ray, weighted by the depth
# probability (an outer product); the splat sums the lifted features into BEV
# cells; a 2D CNN encodes the BEV. The occupancy decoder reshapes the BEV
# channels into height (C = C' * D) and runs 3D convolutions to 1 + F logit
# volumes. After pre-training only the `encoder` is kept; each downstream task
# puts its own small head on it.


def frustum_points(cfg: Config, intrinsics, cam2ego):
    """Ego-frame 3D point of every feature cell and depth bin.

    intrinsics (..., N, 3, 3), cam2ego (..., N, 4, 4) -> (..., N, Dd, h, w, 3).
    Cell (i, j) covers input pixels [s*j, s*j + s - 1] (s = FEATURE_STRIDE),
    so its centre is at u = s*j + (s - 1) / 2 (likewise v); bin k sits at its
    centre depth d_k = min + (k + 1/2) * step along the camera z axis. (The
    encoder's padded 3x3 stride-2 convolutions centre cell j's receptive field
    on pixel s*j, 1.5 pixels up and left of this; the features are learned,
    and LSS implementations differ on where a cell sits too.)
    """
    if intrinsics.shape[-2:] != (3, 3) or cam2ego.shape != (*intrinsics.shape[:-2], 4, 4):
        raise ValueError(
            "frustum_points expects intrinsics (..., N, 3, 3), cam2ego (..., N, 4, 4), same N...; "
            f"got {tuple(intrinsics.shape)} and {tuple(cam2ego.shape)}"
        )
    s = FEATURE_STRIDE
    depth = cfg.depth_bins[0] + (torch.arange(cfg.num_depth_bins).to(intrinsics) + 0.5) * cfg.depth_bins[2]  # (Dd,)
    centre = lambda n: s * torch.arange(n).to(intrinsics) + (s - 1) / 2  # of the cells' pixels, along one axis
    vv, uu = torch.meshgrid(*map(centre, cfg.feature_size), indexing="ij")  # (h, w) each
    pix = torch.stack([uu, vv, torch.ones_like(uu)], -1)  # (h, w, 3) homogeneous pixel centres
    rays = torch.einsum("...ij,hwj->...hwi", torch.linalg.inv(intrinsics), pix)  # (..., N, h, w, 3), z = 1
    pts = rays.unsqueeze(-4) * depth[:, None, None, None]  # (..., N, Dd, h, w, 3) camera frame
    # rotated (..., N, Dd, h, w, 3), then moved: ego frame
    return torch.einsum("...ij,...dhwj->...dhwi", cam2ego[..., :3, :3], pts) + cam2ego[..., None, None, None, :3, 3]


def splat(features, points, cfg: Config):
    """Sum features (B, P, C) lying at ego points (B, P, 3) into BEV cells.

    Floor indexing on x and y; points outside the grid on any axis (z too) are
    dropped. Returns (B, C, H, W). One index_add_ over flattened cell ids: exact
    and simpler than the cumsum trick of the original LSS code. That code casts
    with .long(), which rounds toward zero, so it also keeps the points up to one
    cell below each lower bound, in the first cell; floor drops them.
    """
    if features.dim() != 3 or points.shape != (*features.shape[:2], 3):
        raise ValueError(
            "splat expects features (B, P, C) and points (B, P, 3) with the same B and P; "
            f"got features {tuple(features.shape)} and points {tuple(points.shape)}"
        )
    B, _, C = features.shape
    D, H, W = cfg.grid_shape
    idx = torch.floor((points - points.new_tensor(cfg.pc_range[:3])) / points.new_tensor(cfg.voxel_size)).long()
    inside = ((idx >= 0) & (idx < idx.new_tensor([W, H, D]))).all(-1)  # (B, P); idx is (B, P, 3) as (ix, iy, iz)
    cell = (torch.arange(B, device=points.device)[:, None] * H + idx[..., 1]) * W + idx[..., 0]  # (B, P) flat ids
    cell = torch.where(inside, cell, B * H * W)  # points outside go to one extra row, cut off below
    bev = features.new_zeros(B * H * W + 1, C).index_add_(0, cell.flatten(), features.flatten(0, 1))  # (B*H*W+1, C)
    return bev[:-1].view(B, H, W, C).movedim(-1, 1)  # (B, C, H, W)


def warp_bev(bev, past2now, cfg: Config):
    """Align BEV features (B, C, H, W) of a past keyframe, in that keyframe's ego
    frame, to the current ego frame. past2now (B, 4, 4) maps a point of the past
    ego frame to the current one, so the value at every current cell centre p
    is read, bilinearly, at inv(past2now) p = R^T (p - t) on the past grid;
    zeros where the past grid does not reach. BEV is flat: only the yaw and the
    x, y translation of past2now are used."""
    if bev.dim() != 4 or past2now.shape != (len(bev), 4, 4):
        raise ValueError(
            "warp_bev expects bev (B, C, H, W) and past2now (B, 4, 4); "
            f"got {tuple(bev.shape)} and {tuple(past2now.shape)}"
        )
    eye = torch.eye(4).to(past2now)
    R, t = past2now[:, :3, :3], past2now[:, :3, 3]
    if (R @ R.mT - eye[:3, :3]).abs().max() > 1e-4 or (past2now[:, 3] - eye[3]).abs().max() > 1e-6:
        raise ValueError("past2now must be rigid transforms: an orthonormal rotation, a translation, last row 0 0 0 1")
    x0, y0, _, x1, y1, _ = cfg.pc_range
    p = bev.new_tensor(voxel_centers(cfg)[0, ..., :2])  # (H, W, 2): cell centres
    q = (p - t[:, None, None, :2].to(bev.dtype)) @ R[:, None, :2, :2].to(bev.dtype)  # (B, H, W, 2): R^T (p - t)
    grid = torch.stack([(q[..., 0] - x0) / (x1 - x0), (q[..., 1] - y0) / (y1 - y0)], -1) * 2 - 1  # W indexes x, H y
    return F.grid_sample(bev, grid, align_corners=False)  # (B, C, H, W); bilinear, zeros off the grid


def lift_splat(depth_logits, context, intrinsics, cam2ego, cfg: Config):
    """The LSS view transform: depth logits (B, N, Dd, h, w) and context features (B, N, C, h, w) of every
    camera -> BEV features (B, C, H, W). Each feature goes to every depth bin along its cell's ray, weighted by
    the bin's probability (the lift, an outer product), and is summed into the BEV cell under it (the splat)."""
    lifted = depth_logits.softmax(2)[:, :, :, None] * context[:, :, None]  # (B, N, Dd, C, h, w)
    points = frustum_points(cfg, intrinsics, cam2ego)  # (B, N, Dd, h, w, 3)
    # (B, N, Dd, h, w, C) and (B, N, Dd, h, w, 3), flattened to (B, N*Dd*h*w, ...) -> (B, C, H, W)
    return splat(lifted.movedim(3, -1).flatten(1, -2), points.flatten(1, -2), cfg)


def upsample_cat(x, skip):
    """skip (B, c, h, w) and x upsampled bilinearly to its (h, w), concatenated on the channels: (B, c + c_x, h, w)."""
    return torch.cat([skip, F.interpolate(x, size=skip.shape[-2:], mode="bilinear")], 1)


def conv_bn(c_in, c_out, stride=1, dilation=1, dims=2, kernel=3):
    """A convolution padded to keep the size (at stride 1), batch norm, ReLU."""
    return nn.Sequential(
        (nn.Conv2d if dims == 2 else nn.Conv3d)(
            c_in, c_out, kernel, stride, dilation * (kernel // 2), dilation, bias=False
        ),
        (nn.BatchNorm2d if dims == 2 else nn.BatchNorm3d)(c_out),
        nn.ReLU(inplace=True),
    )


class ImageEncoder(nn.Module):
    """Shared by all cameras: (B*N, 3, Hi, Wi) -> depth logits (B*N, Dd, h, w)
    and context (B*N, C, h, w). Two stride-2 convolutions make the feature
    stride 4; dilations give a receptive field of ~63 pixels, enough to see
    where an object meets the ground (which tells its depth)."""

    def __init__(self, cfg: Config):
        super().__init__()
        c = cfg.image_channels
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
        # (B*N, Dd + C, h, w) -> (B*N, Dd, h, w), (B*N, C, h, w)
        return self.head(self.trunk(x)).tensor_split([self.num_bins], 1)


class BEVEncoder(nn.Module):
    """A small 2D U-Net on the BEV grid: (B, (1 + h) C + 2, H, W) -> (B, C' * D, H, W).
    Two downsamplings give a receptive field of about +-12 cells: enough to
    move a car's features to where it will be a second or two later. The last
    layer is 1x1, as a 3x3 at full resolution would cost half the step."""

    def __init__(self, cfg: Config):
        super().__init__()
        c = cfg.bev_width
        self.inp = conv_bn((1 + cfg.history_frames) * cfg.context_channels + 2, c)  # every keyframe + (x, y)
        self.down1 = nn.Sequential(conv_bn(c, c, 2), conv_bn(c, c))
        self.down2 = nn.Sequential(conv_bn(c, c, 2), conv_bn(c, c))
        self.up1 = conv_bn(2 * c, c)
        self.up0 = conv_bn(2 * c, cfg.bev_channels, kernel=1)

    def forward(self, x):
        x0 = self.inp(x)  # (B, c, H, W)
        x1 = self.down1(x0)  # (B, c, H/2, W/2)
        x2 = self.down2(x1)  # (B, c, H/4, W/4)
        x1 = self.up1(upsample_cat(x2, x1))  # (B, 2c, H/2, W/2) -> (B, c, H/2, W/2)
        return self.up0(upsample_cat(x1, x0))  # (B, 2c, H, W) -> (B, C' * D, H, W)


class Encoder(nn.Module):
    """Image encoder + LSS view transform + BEV encoder: the part pre-training
    trains and fine-tuning inherits. images (B, 1 + h, N, 3, Hi, Wi) of
    keyframes t-h .. t, intrinsics (B, N, 3, 3), cam2ego (B, N, 4, 4), past2now
    (B, h, 4, 4) -> BEV features (B, C' * D, H, W), and the current keyframe's
    depth logits (B*N, Dd, h, w) (for depth supervision). Every keyframe is lifted
    and splatted on its own; the past BEVs are warped into the current ego
    frame and concatenated with the current one (BEVDet4D's align-and-concat),
    so the BEV encoder sees where things were and where they are now."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        self.image_encoder = ImageEncoder(cfg)
        self.bev_encoder = BEVEncoder(cfg)
        # The BEV cells' (x, y) centres, scaled to [-1, 1], as two extra input channels: a fixed positional
        # encoding (BEVFormer learns one), so that the encoder can tell near from far and ahead from behind.
        _, H, W = cfg.grid_shape
        xy = torch.meshgrid(torch.linspace(-1, 1, W), torch.linspace(-1, 1, H), indexing="xy")  # 2 x (H, W)
        self.register_buffer("bev_coords", torch.stack(xy)[None], persistent=False)  # (1, 2, H, W)

    def frame_bev(self, images, intrinsics, cam2ego):
        """One keyframe's six images (B, N, 3, Hi, Wi) -> its BEV features (B, C, H, W), in its own ego frame,
        and the cameras' depth logits (B*N, Dd, h, w)."""
        cameras = lambda x: x.unflatten(0, images.shape[:2])  # (B*N, ...) -> (B, N, ...)
        depth_logits, context = self.image_encoder(images.flatten(0, 1))  # (B*N, Dd, h, w), (B*N, C, h, w)
        # (B, C, H, W), (B*N, Dd, h, w)
        return lift_splat(cameras(depth_logits), cameras(context), intrinsics, cam2ego, self.cfg), depth_logits

    def forward(self, images, intrinsics, cam2ego, past2now):
        cfg = self.cfg
        h = cfg.history_frames
        B, frames = images.shape[:2]
        shapes = ((frames, 6, 3, *cfg.image_size), (6, 3, 3), (6, 4, 4), (frames - 1, 4, 4))  # of INPUTS, after B
        for name, x, shape in zip(INPUTS, (images, intrinsics, cam2ego, past2now), shapes):
            if x.shape != (B, *shape):
                raise ValueError(f"{name}: expected shape (B, {', '.join(map(str, shape))}), got {tuple(x.shape)}")
        if frames < 1 + h:
            raise ValueError(f"images hold {frames} keyframe(s) per sample; history_frames = {h} needs {1 + h}")
        images = images[:, -1 - h :]  # the latest 1 + h keyframes
        if cfg.blind:
            images = torch.zeros_like(images)
        bev, depth_logits = self.frame_bev(images[:, -1], intrinsics, cam2ego)  # (B, C, H, W), now
        if h:
            with torch.no_grad():  # past keyframes run without gradient, as in BEVDet4D: a quarter of the step's time
                rig = [x.repeat_interleave(h, 0) for x in (intrinsics, cam2ego)]  # each sample's rig once per frame
                past = self.frame_bev(images[:, :-1].flatten(0, 1), *rig)[0]  # (B*h, C, H, W), each in its ego frame
                # warped into the current ego frame: (B*h, C, H, W) -> (B, h*C, H, W)
                past = warp_bev(past, past2now[:, -h:].flatten(0, 1), cfg).unflatten(0, (B, h)).flatten(1, 2)
            bev = torch.cat([past, bev], 1)  # (B, (h + 1) C, H, W), oldest first
        bev = torch.cat([bev, self.bev_coords.expand(B, -1, -1, -1)], 1)  # (B, (h + 1) C + 2, H, W)
        return self.bev_encoder(bev), depth_logits  # (B, C' * D, H, W), (B*N, Dd, h, w) of the current keyframe


class OccupancyDecoder(nn.Module):
    """BEV (B, C' * D, H, W) -> (B, T, D, H, W) logits: reshape the channels
    into height (C = C' * D, paper Sec. 3.1.1), two 3x3x3 convolutions, then a
    per-voxel MLP to T logit volumes, one per frame, now and the F future ones
    (the MLP is the authors' Occ-BEV code's). Used only in pre-training."""

    def __init__(self, cfg: Config):
        super().__init__()
        c = cfg.decoder_channels
        self.D = cfg.grid_shape[0]
        T = 1 + cfg.future_frames
        self.convs = nn.Sequential(conv_bn(c, 2 * c, dims=3), conv_bn(2 * c, 2 * c, dims=3))
        self.mlp = nn.Sequential(nn.Conv3d(2 * c, 2 * c, 1), nn.ReLU(inplace=True), nn.Conv3d(2 * c, T, 1))

    def forward(self, bev):
        # (B, C', D, H, W) -> (B, 2C', D, H, W); channels-last only changes the memory layout: CPU 3D convolutions
        # run ~1.7x faster in it
        x = self.convs(bev.unflatten(1, (-1, self.D)).contiguous(memory_format=torch.channels_last_3d))
        return self.mlp(x).contiguous()  # (B, T, D, H, W): the channels become the T frames


# The downstream heads: one 3x3 convolution and a 1x1 to the task's channels, on the BEV features.
# semantic: K * D channels, read as K class logits at each of the D heights (channel-to-height, cheaper
# than 3D convolutions). detection (CenterPoint in miniature), 11 channels: 0 the centre heatmap logit,
# 1-2 the centre's offset inside its cell, 3 z, 4-6 log size, 7-8 yaw as (sin, cos), 9-10 velocity. motion
# (FIERY in miniature), 3T + 1 channels: T vehicle-occupancy logits, one per horizon; the heatmap of the
# vehicles' centres now; and per horizon the offset (x, y) from every vehicle cell to its vehicle's centre now,
# which links the instances over time (FIERY uses future flow for that).
TASKS = ("semantic", "detection", "motion")


def head_channels(task, cfg: Config):
    return {"semantic": len(CLASSES) * cfg.grid_shape[0], "detection": 11, "motion": 3 * cfg.future_frames + 4}[task]


class UniWorld(nn.Module):
    """An encoder with a head: a batch dict of INPUTS (images (B, 1 + h, N, 3,
    Hi, Wi), intrinsics (B, N, 3, 3), cam2ego (B, N, 4, 4), past2now (B, h, 4,
    4), see Encoder) -> head(BEV). task None: the pre-training model, whose head
    is the occupancy decoder, out (B, T, D, H, W) logits; otherwise a downstream
    model with that task's head, out (B, head_channels, H, W)."""

    def __init__(self, cfg: Config, task=None):
        super().__init__()
        if task not in (None, *TASKS):
            raise ValueError(f"task = {task!r}: choose one of {TASKS} (or None for the pre-training model)")
        self.cfg = cfg
        self.task = task
        self.encoder = Encoder(cfg)
        c = cfg.bev_channels
        if task is None:
            self.head = OccupancyDecoder(cfg)
        else:  # a task's head
            self.head = nn.Sequential(conv_bn(c, c), nn.Conv2d(c, head_channels(task, cfg), 1))
        if task in ("detection", "motion"):  # start the heatmaps (and vehicle cells) at p ~ 0.1, CenterNet's prior
            nn.init.constant_(self.head[-1].bias[: 1 if task == "detection" else 2 + cfg.future_frames], -2.2)

    def forward(self, batch, objective=None):
        """batch: the INPUTS of a sample (see Encoder) -> the head's output; for the pre-training `objective` "3d"
        or "4d" with the current keyframe's depth logits (B*N, Dd, h, w), for "depth" those logits alone (depth
        pre-training trains the image encoder on its own)."""
        if objective == "depth":
            return self.encoder.image_encoder(batch["images"][:, -1].flatten(0, 1))[0]  # (B*N, Dd, h, w)
        bev, depth_logits = self.encoder(*(batch[k] for k in INPUTS))
        return self.head(bev) if objective is None else (self.head(bev), depth_logits)


# ---- 8. Loss ----------------------------------------------------------------


def focal_loss(logits, targets, alpha=0.25, gamma=2.0):
    """Binary focal loss, paper Eq. 1, averaged over frames and voxels:

        loss = -1/(m n) sum_i sum_j alpha_t (1 - p_t)^gamma log(p_t),

    p_t = p and alpha_t = alpha where the voxel is occupied, p_t = 1 - p and
    alpha_t = 1 - alpha where it is empty. log(p_t) is computed from the
    logits (as -BCE-with-logits), so it stays finite for any logit.

    The paper prints alpha = 2 and gamma = 0.25. With alpha_t = 1 - alpha that
    gives every empty voxel the weight -1: the loss is then maximised, not
    minimised, on the ~80% of voxels that are empty, and is unbounded below. The
    values are swapped from Lin et al.'s alpha = 0.25, gamma = 2, which the
    authors' code uses, and so does this one. Config refuses an alpha outside
    [0, 1]; this function computes the formula for any alpha, which is how
    notebook 04 shows the printed values running away.
    """
    if logits.shape != targets.shape:
        raise ValueError(f"logits {tuple(logits.shape)} and targets {tuple(targets.shape)} must have the same shape")
    targets = targets.to(logits.dtype)
    log_pt = -F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    alpha_t = alpha * targets + (1 - alpha) * (1 - targets)
    return -(alpha_t * (1 - log_pt.exp()) ** gamma * log_pt).mean()


def class_weights(semantic):
    """Cross-entropy weights 1 / sqrt(class frequency), normalised so that
    the most frequent class (empty) weighs 1: rare classes still get learnt."""
    freq = np.bincount(semantic.ravel().astype(np.int64), minlength=len(CLASSES)) + 1.0
    return torch.tensor((freq.max() / freq) ** 0.5, dtype=torch.float32)


def semantic_logits(out):
    """The semantic head's (B, K * D, H, W) output read as (B, K, D, H, W) class logits."""
    return out.unflatten(1, (len(CLASSES), -1))


# Detection, CenterPoint in miniature: every vehicle is a peak on a BEV heatmap
# (a Gaussian around its centre cell), and its box is regressed at that cell.


def gaussian(ix, iy, H, W):
    """(H, W): a Gaussian bump of sigma 1 cell, exactly 1 at cell (iy, ix): one object centre on a heatmap."""
    yy, xx = np.mgrid[:H, :W]
    return np.exp(-((xx - ix) ** 2 + (yy - iy) ** 2) / 2.0)


def detection_targets(boxes, cfg: Config):
    """Boxes (B, M, 9) NaN-padded -> heatmap (B, H, W), regression targets
    (B, 10, H, W) in the head's channel order without the heatmap, and a mask
    (B, H, W) of the centre cells where the regression is trained."""
    B = len(boxes)
    _, H, W = cfg.grid_shape
    heat = np.zeros((B, H, W), np.float32)
    reg = np.zeros((B, 10, H, W), np.float32)
    mask = np.zeros((B, H, W), bool)
    for b, sample in enumerate(boxes):
        for x, y, z, length, width, height, yaw, vx, vy in sample[~np.isnan(sample[:, 0])]:
            fx, fy = (x - cfg.pc_range[0]) / cfg.voxel_size[0], (y - cfg.pc_range[1]) / cfg.voxel_size[1]
            ix, iy = math.floor(fx), math.floor(fy)
            heat[b] = np.maximum(heat[b], gaussian(ix, iy, H, W))
            size = np.log([length, width, height])
            reg[b, :, iy, ix] = [fx - ix, fy - iy, z, *size, math.sin(yaw), math.cos(yaw), vx, vy]
            mask[b, iy, ix] = True
    return heat, reg, mask


def heatmap_focal_loss(logits, heat):
    """CenterNet's variant of the focal loss (gamma = 2) for Gaussian heatmaps:
    centre cells (heat = 1) are positives, the others negatives whose weight
    (1 - heat)^4 shrinks near a centre. Normalised by the number of centres."""
    log_p, log_not_p = F.logsigmoid(logits), F.logsigmoid(-logits)
    p = log_p.exp()
    pos = (heat >= 1.0).to(logits.dtype)
    loss = -(pos * (1 - p) ** 2 * log_p + (1 - pos) * (1 - heat) ** 4 * p**2 * log_not_p).sum()
    return loss / pos.sum().clamp(min=1.0)


def detection_loss(out, boxes, cfg: Config):
    """Heatmap focal loss plus L1 on the regression at the centre cells; out (B, 11, H, W)."""
    heat, reg, mask = (torch.tensor(a, device=out.device) for a in detection_targets(boxes, cfg))
    reg_loss = F.l1_loss(out[:, 1:].movedim(1, -1)[mask], reg.movedim(1, -1)[mask]) if mask.any() else 0.0
    return heatmap_focal_loss(out[:, 0], heat) + reg_loss


# Motion, FIERY in miniature: per horizon which cells a vehicle covers, its centre now as a heatmap peak, and
# from every covered cell the offset to that centre, so that a cell at +1.5 s can be given to a vehicle seen now.


def motion_targets(ids):
    """Instance ids (B, T, H, W) -> vehicle occupancy (B, T, H, W), the heatmap of the vehicles' centres now
    (B, H, W), the offsets (B, T, 2, H, W) in cells from every cell of a vehicle to its centre now (the mean of its
    cells now), and where those apply (B, T, H, W): the cells of the vehicles that are there now."""
    B, T, H, W = ids.shape
    yy, xx = np.mgrid[:H, :W]
    heat = np.zeros((B, H, W), np.float32)
    valid = np.zeros(ids.shape, bool)
    offset = np.zeros((B, T, 2, H, W), np.float32)
    for b in range(B):
        for i in np.setdiff1d(ids[b, 0], 0):  # the vehicles there now
            at = ids[b] == i  # (T, H, W): its cells at every horizon
            cx, cy = xx[at[0]].mean(), yy[at[0]].mean()
            heat[b] = np.maximum(heat[b], gaussian(round(cx), round(cy), H, W))
            offset[b] += np.where(at[:, None], np.stack([cx - xx, cy - yy]), 0)  # disjoint: each cell gets one
            valid[b] |= at
    return ids > 0, heat, offset, valid


def motion_loss(out, ids):
    """BCE on vehicle occupancy per horizon (vehicle cells weigh 2, as FIERY's), the heatmap focal loss on the
    centres now, and L1 on the offsets, weighted 0.1; out (B, 3T + 1, H, W)."""
    T = ids.shape[1]
    occupied, heat, offset, valid = (torch.tensor(a, device=out.device) for a in motion_targets(ids))
    seg = F.binary_cross_entropy_with_logits(out[:, :T], occupied.to(out.dtype), pos_weight=out.new_tensor(2.0))
    pred = out[:, T + 1 :].unflatten(1, (T, 2)).movedim(2, -1)  # (B, T, H, W, 2)
    reg = F.l1_loss(pred[valid], offset.movedim(2, -1)[valid]) if valid.any() else 0.0
    return seg + heatmap_focal_loss(out[:, T], heat) + 0.1 * reg  # offsets of up to ~10 cells: 0.1 keeps them in scale


def depth_loss(logits, target):
    """Cross-entropy of depth logits (B*N, Dd, h, w) against the bins of the LiDAR returns (B*N, h, w), averaged
    over the cells that have a return; a cell without one (-1) contributes nothing."""
    return F.cross_entropy(logits, target.long(), ignore_index=-1)


# ---- 9. Training ------------------------------------------------------------
# Pre-training is label-free: images, poses and fused-LiDAR occupancy only.
# Fine-tuning keeps the pre-trained encoder (image encoder, view transform, BEV
# encoder: every weight under `encoder.`), drops the occupancy decoder, and
# trains a fresh task head on few labelled scenes. Scratch runs are the same
# loop with a freshly initialised encoder.


DDP_TIMEOUT = 600  # s that a rank waits in a collective for the others before the run fails, instead of hanging


def distributed():
    """(this process's rank, the number of processes): torchrun's once main has joined its group, else (0, 1)."""
    if not torch.distributed.is_initialized():
        return 0, 1
    return torch.distributed.get_rank(), torch.distributed.get_world_size()


def join_process_group(device, timeout=DDP_TIMEOUT):
    """Under torchrun (RANK, WORLD_SIZE, ... in the environment) join its process group, nccl on CUDA and gloo on
    the CPU, silence every rank's printing but rank 0's, and return this rank's device; else return `device`."""
    if "RANK" not in os.environ:
        return device
    cuda = torch.device(device).type == "cuda"
    torch.distributed.init_process_group("nccl" if cuda else "gloo", timeout=datetime.timedelta(seconds=timeout))
    if distributed()[0]:
        sys.stdout = open(os.devnull, "w")  # rank 0 alone prints
    return f"cuda:{os.environ['LOCAL_RANK']}" if cuda else device


def train(model, loss_fn, data, steps, cfg: Config, device, name, log_every, after_step=None):
    """AdamW on `loss_fn(model, data, idx) -> scalar` for `steps` steps of
    cfg.batch_size samples, in shuffled epochs; after_step(step, model), if
    given, is called after every step. Returns the loss history. Under
    torchrun the model is wrapped in DistributedDataParallel and each rank
    takes its own cfg.batch_size samples of a step: the global batch is
    cfg.batch_size x the ranks. Each rank's BatchNorm normalises its own
    samples (DDP's default; rank 0's running statistics are broadcast)."""
    model.to(device).train()
    rank, world = distributed()
    net = model if world == 1 else nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)
    opt = torch.optim.AdamW(model.parameters(), cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=max(steps, 1), pct_start=0.15)
    gen = np.random.default_rng(cfg.seed)
    n = len(data["images"])
    history = []
    start = time.time()
    order = np.concatenate([gen.permutation(n) for _ in range(steps * cfg.batch_size * world // n + 1)])  # epochs
    for step in range(1, steps + 1):
        first = ((step - 1) * world + rank) * cfg.batch_size  # this rank's shard of the step's global batch
        loss = loss_fn(net, data, np.sort(order[first : first + cfg.batch_size]))
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        history.append(loss.item())
        if after_step:
            after_step(step, model)
        if log_every and (step % log_every == 0 or step == steps):
            print(
                f"  {name} step {step:4d}/{steps}  loss {np.mean(history[-log_every:]):.4f}"
                f"  {time.time() - start:5.1f}s",
                flush=True,
            )
    return history


OBJECTIVES = ("4d", "3d", "depth")


def pretraining_labels(cfg: Config, objective):
    """The label-free targets an objective trains on, besides the images."""
    if objective == "depth":
        return ("lidar_depth",)
    return ("occupancy",) + ("lidar_depth",) * (cfg.depth_weight > 0)


def pretrain(cfg: Config, data, device="cpu", steps=None, objective="4d", init=None, log_every=25):
    """Label-free pre-training. objective "4d": occupancy now and at the F
    next keyframes (paper Sec. 3.1.2, Eq. 1); "3d": the current occupancy only
    (Occ-BEV, the paper's UniWorld-3D); "depth": each camera's depth bins
    against its projected LiDAR (monocular depth pre-training, as DD3D;
    supervised as BEVDepth does), which trains the image encoder alone. The
    occupancy objectives add that depth loss, weighted cfg.depth_weight.
    `init`: an encoder state to start from. Returns the model and its loss
    history."""
    if objective not in OBJECTIVES:
        raise ValueError(f"objective = {objective!r}: choose one of {OBJECTIVES}")
    torch.manual_seed(cfg.seed)  # weight init; scenes and batches draw from their own generators, seeded by cfg.seed
    model = UniWorld(cfg)
    T = 1 if objective == "3d" else 1 + cfg.future_frames  # volumes supervised
    if init is not None:
        load_state(model.encoder, init, "encoder")
    needs = pretraining_labels(cfg, objective)
    missing = [k for k in needs if k not in data]
    if missing:
        raise ValueError(f"pretrain {objective}: the data has no {missing}; build it with these labels (LABELS)")

    def loss_fn(model, data, idx):
        batch = to_device(data, idx, device, INPUTS + needs)
        if objective == "depth":  # the current keyframe's images, each on its own
            return depth_loss(model(batch, objective), batch["lidar_depth"].flatten(0, 1))
        logits, depth_logits = model(batch, objective)  # (B, T, D, H, W), (B*N, Dd, h, w)
        total = focal_loss(logits[:, :T], batch["occupancy"][:, :T], cfg.focal_alpha, cfg.focal_gamma)
        if "lidar_depth" in batch:
            total = total + cfg.depth_weight * depth_loss(depth_logits, batch["lidar_depth"].flatten(0, 1))
        return total

    steps = cfg.pretrain_steps if steps is None else steps
    return model, train(model, loss_fn, data, steps, cfg, device, f"pretrain {objective}", log_every)


def finetune(cfg: Config, data, task="semantic", init=None, device="cpu", steps=None, log_every=25, after_step=None):
    """Fine-tune on a downstream task from scratch (init None) or from a
    pre-trained encoder's state dict, `init`; after_step as in train. Returns
    the model and its loss history."""
    torch.manual_seed(cfg.seed + 1)  # the heads' (and scratch encoders') init
    model = UniWorld(cfg, task)
    if init is not None:
        load_state(model.encoder, init, "encoder")
    weights = class_weights(data["semantic"]).to(device) if task == "semantic" else None

    def loss_fn(model, data, idx):
        batch = to_device(data, idx, device)
        out = model(batch)  # (B, head_channels, H, W)
        if task == "semantic":
            target = torch.tensor(data["semantic"][idx], device=device).long()  # (B, D, H, W)
            return F.cross_entropy(semantic_logits(out), target, weight=weights)
        if task == "detection":
            return detection_loss(out, data["boxes"][idx], cfg)
        return motion_loss(out, data["motion"][idx])

    name = f"finetune {task} ({'pre-trained' if init is not None else 'blind' if cfg.blind else 'scratch'})"
    steps = cfg.finetune_steps if steps is None else steps
    return model, train(model, loss_fn, data, steps, cfg, device, name, log_every, after_step)


def load_state(module, state, what):
    """load_state_dict, with an error that says which checkpoint does not fit (torch's message names the keys)."""
    try:
        module.load_state_dict(state)
    except RuntimeError as e:
        raise ValueError(f"the {what} checkpoint does not fit this config (saved with another Config?): {e}") from None


def save_checkpoint(model, cfg: Config, path):
    write_atomic(path, lambda p: torch.save({"config": dataclasses.asdict(cfg), "state": model.state_dict()}, p))


def load_checkpoint(path, cfg: Config):
    """A pre-trained UniWorld from a file written by save_checkpoint; raises
    if it is not such a file or does not fit `cfg`."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(f"{path} is not a file torch.load can read ({type(e).__name__}: {e})") from None
    if not isinstance(ckpt, dict) or not {"config", "state"} <= set(ckpt):
        what = f"a dict with the keys {sorted(map(str, ckpt))[:5]}" if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{path} is not a checkpoint written by save_checkpoint (config and state): it holds {what}")
    model = UniWorld(cfg)
    load_state(model, ckpt["state"], f"pre-training ({path})")
    return model


def encoder_state(model):
    """The weights that transfer: image encoder, view transform and BEV encoder."""
    return dict(model.encoder.state_dict())  # the entries of model.state_dict() under "encoder.", without it


# ---- 10. Metrics ------------------------------------------------------------


@torch.no_grad()
def predict(model, data, device="cpu"):
    """Model outputs for every sample of `data`, in batches of 8, concatenated on the CPU."""
    model.to(device).eval()
    return torch.cat([model(to_device(data, slice(i, i + 8), device)).cpu() for i in range(0, len(data["images"]), 8)])


def iou(pred, target, mask=None):
    """TP / (TP + FP + FN) summed over all samples (optionally only inside mask)."""
    if mask is not None:
        pred, target = pred & mask, target & mask
    union = np.sum(pred | target)
    return float(np.sum(pred & target) / union) if union else math.nan


def confusion(true, pred, n):
    """(n, n) counts of the cells of each [true, predicted] pair of labels in [0, n); int64 labels."""
    return np.bincount(true.ravel() * n + pred.ravel(), minlength=n * n).reshape(n, n)


def semantic_metrics(pred, target):
    """Per-class IoU from the confusion matrix summed over the held-out set;
    mIoU averages the non-empty classes."""
    conf = confusion(target.astype(np.int64), pred, len(CLASSES))
    tp = np.diag(conf)
    ious = (tp / np.maximum(conf.sum(0) + conf.sum(1) - tp, 1))[1:]  # the non-empty classes
    return dict(miou=float(ious.mean()), per_class_iou=dict(zip(CLASSES[1:], ious.tolist())))


def local_maxima(score):
    """(B, H, W) -> (B, H, W) bool: the cells that are the maximum of their 3x3 neighbourhood."""
    return score == F.max_pool2d(score[:, None], 3, 1, 1)[:, 0]


def decode_boxes(out, cfg: Config, top_k=30):
    """Head output (B, 11, H, W) -> per sample an array (k, 10): the 9 box
    values and a score. Peaks are cells that are the maximum of their 3x3
    neighbourhood (the "NMS" of CenterPoint); the top_k scores are kept."""
    score = out[:, 0].sigmoid()
    peaks = score * local_maxima(score)  # (B, H, W)
    _, H, W = cfg.grid_shape
    results = []
    for b in range(len(out)):
        s, flat = peaks[b].flatten().topk(min(top_k, H * W))
        iy, ix = flat // W, flat % W
        o = out[b, :, iy, ix]  # (11, k) in the head's channel order
        x = cfg.pc_range[0] + (ix + o[1]) * cfg.voxel_size[0]
        y = cfg.pc_range[1] + (iy + o[2]) * cfg.voxel_size[1]
        boxes = torch.stack([x, y, o[3], *o[4:7].exp(), o[7].atan2(o[8]), o[9], o[10], s], 1)  # (k, 10)
        results.append(boxes[s > 0].numpy())
    return results


DIST_THRESHOLDS = (0.5, 1.0, 2.0, 4.0)  # nuScenes centre-distance thresholds, m; the TP errors use 2 m


def match_boxes(preds, gts, threshold):
    """Greedy matching as nuscenes-devkit's `accumulate`: the predictions of all
    samples in descending (score, position in the list) order, so of two equal
    scores the later prediction goes first; each takes the nearest (BEV centre
    distance) unmatched ground-truth box of its sample if it is closer than
    `threshold`. Returns is-TP flags and scores in that order, and the
    (prediction, ground truth) box pairs of the TPs."""
    # (sample, index) grows with the position in the flattened list, so it breaks ties as the devkit's index does
    order = sorted(((p[9], i, j) for i, ps in enumerate(preds) for j, p in enumerate(ps)), reverse=True)
    taken = [np.zeros(len(g), bool) for g in gts]
    tp = []
    scores = []
    pairs = []
    for score, i, j in order:
        p, g = preds[i][j], gts[i]
        # one inf after the boxes, so that a sample without any has an argmin, never below the threshold
        dist = np.append(np.where(taken[i], np.inf, np.hypot(g[:, 0] - p[0], g[:, 1] - p[1])), np.inf)
        k = int(dist.argmin())
        if dist[k] < threshold:
            taken[i][k] = True
            pairs.append((p, g[k]))
        tp.append(dist[k] < threshold)
        scores.append(score)
    return np.array(tp, bool), np.array(scores, float), pairs


RECALLS = np.linspace(0, 1, 101)  # the recall points nuScenes reads AP and the TP errors at
FIRST_RECALL = 11  # nuScenes' min_recall, 0.1: AP and the TP errors count the points above it, RECALLS[11:]
MIN_PRECISION = 0.1  # nuScenes' min_precision


def average_precision(tp, num_gt):
    """nuScenes AP: precision interpolated at RECALLS (0 past the largest
    recall), the part above min_recall and MIN_PRECISION averaged and rescaled
    so that a perfect detector scores 1."""
    if num_gt == 0 or not tp.any():
        return 0.0
    ctp = tp.cumsum()
    prec = np.interp(RECALLS, ctp / num_gt, ctp / np.arange(1, len(tp) + 1), right=0)  # TPs / predictions so far
    prec = np.clip(prec[FIRST_RECALL:] - MIN_PRECISION, 0, None)
    return float(prec.mean() / (1 - MIN_PRECISION))


TP_ERRORS = ("mATE", "mASE", "mAOE", "mAVE")  # errors, lower is better: mAVE is the velocity error in m/s


def tp_errors(tp, scores, pairs, num_gt):
    """nuScenes' TP errors (`accumulate` + `calc_tp`): each error's running mean
    over the TPs in score order, read off at the 101 RECALLS through the score
    reached there, and averaged over the recalls above min_recall (from
    FIRST_RECALL) up to the largest one reached; 1 where that range is empty."""
    worst = dict.fromkeys(TP_ERRORS, 1.0)  # where there is nothing to measure
    if num_gt == 0 or not tp.any():
        return worst
    p, g = map(np.array, zip(*pairs))  # (TP, 10) predictions, (TP, 9) ground truths
    d = p[:, :9] - g  # (TP, 9)
    size_p, size_g = p[:, 3:6], g[:, 3:6]  # (TP, 3): length, width, height
    inter = np.minimum(size_p, size_g).prod(1)  # the boxes aligned on centre and heading
    errors = (  # (TP,) each, in the order of TP_ERRORS
        np.hypot(d[:, 0], d[:, 1]),  # translation, m
        1 - inter / (size_p.prod(1) + size_g.prod(1) - inter),  # scale: 1 - IoU
        abs((d[:, 6] + np.pi) % (2 * np.pi) - np.pi),  # orientation, rad
        np.hypot(d[:, 7], d[:, 8]),  # velocity, m/s
    )
    conf = np.interp(RECALLS, tp.cumsum() / num_gt, scores, right=0)  # score at each recall
    last = max(conf.nonzero()[0], default=0)
    if last < FIRST_RECALL:
        return worst
    out = {}
    for name, e in zip(TP_ERRORS, errors):
        running = e.cumsum() / np.arange(1, len(e) + 1)
        at_recall = np.interp(conf[::-1], scores[tp][::-1], running[::-1])[::-1]  # the running mean at each recall
        out[name] = float(at_recall[FIRST_RECALL : last + 1].mean())
    return out


def detection_metrics(preds, gts):
    """mAP over DIST_THRESHOLDS, the TP errors at 2 m, and NDS, as nuscenes-devkit
    computes them. The differences that remain: one class (vehicle), and no
    attribute error, so NDS = (5 mAP + sum of the four (1 - min(1, error))) / 9
    instead of / 10."""
    gts = [g[~np.isnan(g[:, 0])] for g in gts]
    num_gt = sum(len(g) for g in gts)
    aps = {str(d): average_precision(match_boxes(preds, gts, d)[0], num_gt) for d in DIST_THRESHOLDS}
    err = tp_errors(*match_boxes(preds, gts, 2.0), num_gt)
    m_ap = float(np.mean(list(aps.values())))
    return dict(map=m_ap, nds=(5 * m_ap + sum(1 - min(1.0, e) for e in err.values())) / 9, ap=aps, **err)


def decode_motion(out, min_score=0.3, vehicle=0.5):
    """Motion head output (B, 3T + 1, H, W) -> instance ids (B, T, H, W). The centres now are the 3x3 peaks of
    the heatmap above min_score; every cell with vehicle probability > `vehicle` at a horizon goes to the centre
    nearest to where its offset points; 0 where no centre was found. A vehicle that enters the grid later has no
    centre now, so its cells join the nearest vehicle that is there: unlike FIERY, which finds instances at every
    horizon, this decoding can only follow the vehicles seen now (perfect outputs score VPQ about 0.92, the
    oracle about 0.96)."""
    T = (out.shape[1] - 1) // 3
    H, W = out.shape[-2:]
    occupied = out[:, :T].sigmoid() > vehicle  # (B, T, H, W)
    score = out[:, T].sigmoid()
    peaks = local_maxima(score) & (score > min_score)  # (B, H, W)
    xy = torch.stack(torch.meshgrid(torch.arange(W), torch.arange(H), indexing="xy"))  # (2, H, W): cells' x, y
    ids = torch.zeros_like(occupied, dtype=torch.int64)
    for b in range(len(out)):
        centres = peaks[b].nonzero().flip(1).to(out.dtype)  # (n, 2) as (x, y) cells
        if len(centres):
            pointed = xy + out[b, T + 1 :].unflatten(0, (T, 2))  # (T, 2, H, W): where each cell's offset points
            nearest = torch.cdist(pointed.movedim(1, -1).reshape(-1, 2), centres).argmin(1).view(T, H, W)
            ids[b] = torch.where(occupied[b], nearest + 1, 0)
    return ids.numpy()


def motion_metrics(pred, true):
    """Future instance segmentation, scored as FIERY's evaluation does, on instance ids (S, T, H, W), 0 =
    background: IoU per horizon of the vehicle cells, summed over the set; and VPQ. For VPQ, in every sample and
    horizon a predicted and a true instance match where their IoU > 0.5; a match of a true instance that was
    matched earlier in the sample to another predicted id counts as one FP and one FN (an identity switch);
    unmatched instances are FPs and FNs; VPQ = sum of the matched IoUs / (TP + FP / 2 + FN / 2), over everything."""
    if pred.shape != true.shape or pred.ndim != 4:
        raise ValueError(f"motion_metrics expects two (S, T, H, W) id maps; got {pred.shape} and {true.shape}")
    matched_iou = 0.0
    instances = 0  # true and predicted, of every sample and horizon
    for pred_seq, true_seq in zip(pred, true):
        last_match = {}  # true id -> the predicted id it was last matched to, in this sample
        for p, g in zip(pred_seq.astype(np.int64), true_seq.astype(np.int64)):
            n = max(p.max(), g.max()) + 1
            inter = confusion(g, p, n)  # [true id, predicted id]
            # inter / union, 0 where the union is empty: so is the intersection
            ious = inter / np.maximum(inter.sum(1, keepdims=True) + inter.sum(0, keepdims=True) - inter, 1)
            ious[0, :] = ious[:, 0] = 0  # background is not an instance
            for t, q in np.argwhere(ious > 0.5):  # at most one per instance
                if last_match.get(t, q) == q:  # else an identity switch
                    matched_iou += ious[t, q]
                last_match[t] = q
            instances += len(np.unique(g[g > 0])) + len(np.unique(p[p > 0]))
    # every true instance is a TP or an FN and every predicted one a TP or an FP (a switch is one FP and one FN),
    # so TP + FP / 2 + FN / 2 = (true + predicted instances) / 2
    return dict(
        iou=[iou(pred[:, k] > 0, true[:, k] > 0) for k in range(true.shape[1])],
        vpq=float(matched_iou / max(instances / 2, 1.0)),
    )


THRESHOLDS = np.arange(0.05, 0.95, 0.05)  # the probability thresholds that fitting chooses from


def best_threshold(prob, target):
    """The threshold of THRESHOLDS at which prob > threshold has the best IoU with the boolean target."""
    return float(max(THRESHOLDS, key=lambda th: iou(prob > th, target)))


def fit_thresholds(model, data, device):
    """Per horizon, the probability threshold with the best IoU on the first 32
    samples of the *training* data; held-out scenes never choose it."""
    part = {k: v[:32] for k, v in data.items()}
    prob = predict(model, part, device).sigmoid().numpy()
    return [best_threshold(prob[:, k], part["occupancy"][:, k]) for k in range(prob.shape[1])]


STATIC = "static world (true present)"  # a reference: the true present copied to every horizon
ORACLE = "oracle (true present moved)"  # the true present with each vehicle moved on at its true velocity
FULL = "all occupied"
HELD = ", held still"  # a model's own present copied to every horizon, e.g. "4D pre-training, held still"
FOLLOW_SPEED = MAX_SPEED  # m/s: how far along its path per second the motion slope looks for a car's mass


def cell_geometry(cfg: Config):
    """What moved_present and motion_slope measure boxes against: the cells' centres (H, W, 2) in x and y, m; half
    a cell's diagonal, m, by which a box is widened to reach every cell it touches; and the smear of the fused
    keyframes, s: the fused target spreads a car over +-smear."""
    return (
        voxel_centers(cfg)[0, ..., :2],  # cells
        math.hypot(*cfg.voxel_size[:2]) / 2,  # grow
        (cfg.fused_keyframes - 1) / 2 * cfg.keyframe_dt,  # smear
    )


def shift_cells(grid, dx, dy):
    """grid (..., H, W) moved by dx cells along x (W) and dy cells along y (H), |dx| <= W and |dy| <= H; zeros
    where it moves off."""
    H, W = grid.shape[-2:]
    # padded to (..., 3H, 3W) with zeros a grid wide round it
    return np.pad(grid, [(0, 0)] * (grid.ndim - 2) + [(H, H), (W, W)])[..., H - dy : 2 * H - dy, W - dx : 2 * W - dx]


def moving_boxes(boxes):
    """The rows of a sample's boxes (MAX_BOXES, 9), NaN-padded, that move faster than MOVING_SPEED."""
    return boxes[np.hypot(boxes[:, 7], boxes[:, 8]) > MOVING_SPEED]  # NaN rows compare False


def moved_present(data, cfg: Config):
    """The oracle forecast (S, T, D, H, W) bool: the true present (the target of now) with the voxels above the
    ground of each moving vehicle moved on at its box's velocity, by whole cells, to every horizon; the region
    moved is the box widened by half a cell's diagonal and stretched by the smear of the fused keyframes. What a
    forecast that knew every speed could make of the present; not an upper bound: its whole-cell shifts and widened
    regions can score below the present held still in the band (and new walls coming into view are missed)."""
    present = data["occupancy"][:, 0]  # (S, D, H, W)
    T = data["occupancy"].shape[1]
    cells, grow, smear = cell_geometry(cfg)  # (H, W, 2), m, s
    above = cfg.ground_layer + 1
    out = present[:, None].repeat(T, 1)
    for s, boxes in enumerate(data["boxes"]):
        boxes = moving_boxes(boxes)
        regions = []  # M x (H, W): the cells whose centre lies in a box's footprint, widened and stretched
        for box in boxes:
            loc = rotate_yaw(cells - box[:2], -box[6])  # (H, W, 2) in the box's own axes
            stretch = math.hypot(box[7], box[8]) * smear  # m, at its front and at its back
            region = (abs(loc[..., 0]) <= box[3] / 2 + grow + stretch) & (abs(loc[..., 1]) <= box[4] / 2 + grow)
            out[s, 1:, above:] &= ~region  # every moving vehicle leaves its place first, then each arrives at its next
            regions.append(region)
        for box, region in zip(boxes, regions):
            content = present[s, above:] & region  # (D - above, H, W)
            for k in range(1, T):
                dx, dy = np.round(box[7:9] * k * cfg.keyframe_dt / cfg.voxel_size[:2]).astype(int)
                out[s, k, above:] |= shift_cells(content, dx, dy)
    return out


def stays_in_grid(box, t, stretch, cfg: Config):
    """Whether the footprint of a box (x, y, z, length, width, height, yaw, vx, vy), moved on for t seconds at its
    velocity and stretched by `stretch` m at its front and back, lies inside the grid."""
    centre = box[:2] + box[7:9] * t
    c = abs(math.cos(box[6]))
    s = abs(math.sin(box[6]))
    half = np.array([c, s]) * (box[3] / 2 + stretch) + np.array([s, c]) * box[4] / 2  # its extent along x and y
    return bool(np.all(centre - half >= cfg.pc_range[:2]) and np.all(centre + half <= cfg.pc_range[3:5]))


def motion_pairs(occupancy, data, cfg: Config):
    """What a forecast (S, T, D, H, W), probabilities or bool, knows of the cars' speeds, measured the same way
    for any model: per horizon k, for every moving vehicle of data's boxes, its true displacement |v| k dt and the
    forecast's, m. The forecast's displacement is that of the centroid, along the car's velocity, of its mass (the
    occupancy above the ground, summed over height) in one window, the same now and at k: the car's lane, centred
    on the car now and reaching FOLLOW_SPEED m per second of the horizon and of the fusion's smear each way. Only
    the cars whose box (and smear) stays inside the grid, now and at k, count: one that leaves it would seem to
    slow down; and only where the window holds mass at both times. Returns per horizon an array (P, 2): true,
    forecast (horizon 0's is empty)."""
    mass = occupancy[:, :, cfg.ground_layer + 1 :].sum(2)  # (S, T, H, W)
    T = mass.shape[1]
    cells, grow, smear = cell_geometry(cfg)  # (H, W, 2), m, s
    pairs = [[] for _ in range(T)]
    for s, boxes in enumerate(data["boxes"]):
        for box in moving_boxes(boxes):
            speed = math.hypot(box[7], box[8])
            if not stays_in_grid(box, 0.0, speed * smear, cfg):
                continue
            rel = cells - box[:2]  # (H, W, 2)
            along = rel @ box[7:9] / speed  # (H, W): m along the car's velocity
            lane = abs(rel @ [-box[8], box[7]] / speed) <= box[4] / 2 + grow  # (H, W): m across it, in its width
            for k in range(1, T):
                t = k * cfg.keyframe_dt
                if not stays_in_grid(box, t, speed * smear, cfg):
                    continue
                window = lane & (abs(along) <= box[3] / 2 + grow + FOLLOW_SPEED * (t + smear))  # (H, W)
                now = mass[s, 0] * window
                then = mass[s, k] * window
                if now.sum() and then.sum():  # mass in the window at both times (it is never negative)
                    start = (now * along).sum() / now.sum()
                    end = (then * along).sum() / then.sum()
                    pairs[k].append((speed * t, end - start))
    return [np.array(p).reshape(-1, 2) for p in pairs]


def motion_slope(occupancy, data, cfg: Config):
    """Per horizon, the least-squares slope of motion_pairs' forecast displacement on the true one: 1 when every
    car moved as far as it goes; 0 when nothing is known of the speeds (held still, or spread evenly both ways).
    The oracle scores below 1: other cars of the lane, and those that drive into the window, move too, and its
    shifts are whole cells. [nan, slope at +1, ...]; nan without two distinct true displacements."""
    slopes = []
    for xy in motion_pairs(occupancy, data, cfg):  # (P, 2): true, forecast
        slopes.append(float(np.polyfit(*xy.T, 1)[0]) if len(np.unique(xy[:, 0])) > 1 else math.nan)
    return slopes


def evaluate_pretraining(model, train_data, eval_data, device, objective="4d"):
    """Occupancy IoU per horizon on held-out scenes, over all voxels and over
    the moving-object band, and the motion slope, of the model's forecast; of
    its own present held still (its "now" probabilities, with its "now"
    threshold, copied to every horizon: Cam4DOcc's static world, the baseline a
    forecast has to beat to show it learnt motion); and of three references:
    the oracle (the true present moved by the boxes' velocities: what knowing
    every speed makes of the present), the true present copied forward (ground truth, not a
    rival) and all occupied. The slope follows the probabilities, the IoU their
    thresholded voxels. A model pre-trained on the "3d" objective has no
    forecast, only its present held still. Returns {name: metrics}, the
    probabilities (S, T, D, H, W) and the thresholds."""
    thresholds = fit_thresholds(model, train_data, device)
    prob = predict(model, eval_data, device).sigmoid().numpy()  # (S, T, D, H, W)
    occ = eval_data["occupancy"]
    T = occ.shape[1]
    held = prob[:, :1].repeat(T, 1)
    rows = {}  # name -> (the voxels its IoU scores, the occupancy its motion slope follows)
    if objective == "4d":
        rows["forecast"] = (prob > np.array(thresholds)[:, None, None, None], prob)  # thresholds of each horizon
    rows["held still"] = (held > thresholds[0], held)
    references = {
        ORACLE: moved_present(eval_data, model.cfg),
        STATIC: occ[:, :1].repeat(T, 1),
        FULL: np.ones_like(occ),
    }
    for name, ref in references.items():
        rows[name] = (ref, ref)  # a reference's voxels are its mass too
    scores = {  # IoU and moving-object IoU per horizon, and the motion slope
        name: dict(
            iou=[iou(pred[:, k], occ[:, k]) for k in range(T)],
            iou_moving=[iou(pred[:, k], occ[:, k], eval_data["moving"][:, k]) for k in range(T)],
            slope=motion_slope(mass, eval_data, model.cfg),
        )
        for name, (pred, mass) in rows.items()
    }
    return scores, prob, thresholds


def moved_vehicles(ids):
    """The motion oracle (S, T, H, W): the true future footprints of the vehicles that are there now, the others
    left out. The toy's cars keep their velocities, so these are the vehicles of now moved on at them."""
    return np.stack([np.where(np.isin(seq, seq[0][seq[0] > 0]), seq, 0) for seq in ids])


def fit_motion_thresholds(model, data, device):
    """For decode_motion, on the first 32 samples of the model's own *fine-tuning* scenes: the vehicle probability
    threshold with the best IoU, then the centre score threshold with the best VPQ. After a short fine-tuning the
    probabilities are still low; FIERY's fixed 0.5 would find no vehicle at all."""
    part = {k: v[:32] for k, v in data.items()}
    out = predict(model, part, device)
    ids = part["motion"]  # (S, T, H, W)
    vehicle = best_threshold(out[:, : ids.shape[1]].sigmoid().numpy(), ids > 0)
    centre = max(THRESHOLDS, key=lambda th: motion_metrics(decode_motion(out, th, vehicle), ids)["vpq"])
    return float(centre), vehicle


def evaluate(model: UniWorld, data, device, fit_on):
    """The downstream model's metrics on `data`: mIoU (semantic), mAP, NDS and TP errors (detection), or IoU per
    horizon and VPQ (motion), decoded with thresholds fitted on `fit_on`, the model's fine-tuning data."""
    out = predict(model, data, device)
    if model.task == "semantic":
        return semantic_metrics(semantic_logits(out).argmax(1).numpy(), data["semantic"])
    if model.task == "detection":
        return detection_metrics(decode_boxes(out, model.cfg), data["boxes"])
    centre, vehicle = fit_motion_thresholds(model, fit_on, device)
    return dict(motion_metrics(decode_motion(out, centre, vehicle), data["motion"]), thresholds=[centre, vehicle])


# ---- 11. Plots --------------------------------------------------------------
# Bird's-eye views are drawn with x (forward) up and y (left) to the left, in
# metres, so a plot reads like the view from above the car. Every arm keeps
# one colour in every figure.

BASELINES = {STATIC: "k", ORACLE: "tab:purple", FULL: "tab:pink"}  # references, drawn dashed
ARM_COLORS = {
    "scratch": "gray",
    "blind": "tab:brown",
    "3D pre-training": "tab:orange",
    "4D pre-training": "tab:blue",
    "depth": "tab:green",
    "depth, then 4D": "tab:olive",
    "4D, no history": "tab:cyan",
    "the paper's design": "indigo",
    **BASELINES,
}


def arm_style(arm):
    """An arm's colour and line: a model's own present held still in the model's colour, dotted; a reference
    (BASELINES) dashed."""
    name = arm.removesuffix(HELD)
    return dict(color=ARM_COLORS.get(name), ls="--" if name in BASELINES else ":" if name != arm else "-")


def show_bev(ax, image, cfg: Config, title="", **imshow):
    """Draw a (H, W) or (H, W, 3) grid indexed [y, x] with x up and y to the left; returns the image."""
    x0, y0, _, x1, y1, _ = cfg.pc_range
    shown = ax.imshow(np.swapaxes(image, 0, 1)[:, ::-1], origin="lower", extent=(y1, y0, x0, x1), **imshow)
    ax.set(title=title, xlabel="y (m, left)", ylabel="x (m, forward)")
    return shown


def semantic_bev(semantic):
    """(D, H, W) class ids -> (H, W, 3) colours of the highest non-empty voxel."""
    top = np.zeros(semantic.shape[1:], int)
    for layer in semantic:
        top = np.where(layer > 0, layer, top)
    return CLASS_COLORS[top]


def draw_boxes(ax, boxes, color="k"):
    """Footprints of boxes (M, >=7) (x, y, z, l, w, h, yaw, ...) on a show_bev axis, with a heading tick."""
    ax.axis(ax.axis())  # freeze the view: boxes half outside the grid do not stretch it
    for x, y, _, length, width, _, yaw in boxes[~np.isnan(boxes[:, 0]), :7]:
        # the outline from the front left corner round to it, then the heading tick from the front's middle to the
        # centre: two lines per box
        path = np.array([[1, 1, -1, -1, 1, 1, 0], [1, -1, -1, 1, 1, 0, 0]]).T * [length / 2, width / 2]  # (7, 2)
        pts = rotate_yaw(path, yaw) + [x, y]
        for line in (pts[:5], pts[5:]):
            ax.plot(line[:, 1], line[:, 0], color=color, lw=1)


def plot_cameras(images, cfg: Config):
    """The six images (N, 3, Hi, Wi) in the nuScenes layout: front row, back row."""
    names = camera_rig(cfg)[2]
    fig, axes = plt.subplots(2, 3, figsize=(12, 4.2))
    for ax, name in zip(axes.flat, ("front_left", "front", "front_right", "back_right", "back", "back_left")):
        ax.imshow(np.moveaxis(images[names.index(name)], 0, -1))
        ax.set_title(name)
        ax.axis("off")
    fig.tight_layout()
    return fig


def plot_occupancy(prob, target, cfg: Config, thresholds):
    """Rows: the target, the 4D forecast, and the model's own present held
    still (its "now", with its "now" threshold, copied forward); columns:
    horizons. Each panel is the BEV of voxels above the ground layer, coloured
    by how many of them are occupied in each cell."""
    T = target.shape[0]
    z0 = cfg.ground_layer + 1  # the first layer above the ground
    forecast = prob > np.reshape(thresholds, (-1, 1, 1, 1))
    rows = [("target", target), ("4D forecast", forecast), ("held still", forecast[:1].repeat(T, 0))]
    fig, axes = plt.subplots(3, T, figsize=(3 * T + 1, 9), squeeze=False)
    for row, (name, occ) in zip(axes, rows):
        for k, ax in enumerate(row):
            title = f"{name}, +{k * cfg.keyframe_dt:.1f} s"
            shown = show_bev(ax, occ[k, z0:].sum(0), cfg, title, cmap="viridis", vmin=0, vmax=target.shape[1] - z0)
            ax.label_outer()
    fig.colorbar(shown, ax=axes, shrink=0.6, label="occupied voxels above the ground, per cell")
    return fig


def plot_losses(histories):
    """Loss curves, one panel per {panel: {run label: history}}."""
    fig, axes = plt.subplots(1, len(histories), figsize=(5.2 * len(histories), 3.4), squeeze=False)
    for ax, (name, runs) in zip(axes[0], histories.items()):
        for label, h in runs.items():
            ax.plot(h, label=label, lw=1, color=ARM_COLORS.get(label.split(",")[0]))
        ax.set(title=name, xlabel="step", ylabel="loss", yscale="log")
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def plot_detections(semantic, boxes, detections, cfg: Config):
    """The semantic target with the true boxes, and over them the detector's
    best-scoring boxes, as many as there are true ones (after a short
    fine-tuning few scores clear a fixed threshold)."""
    n = int((~np.isnan(boxes[:, 0])).sum())
    best = detections[np.argsort(-detections[:, 9])[:n]]
    lowest = f", scores >= {best[-1, 9]:.2f}" if n else ""
    bev = semantic_bev(semantic)
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.5))
    show_bev(axes[0], bev, cfg, "semantic target, true boxes (black)")
    show_bev(axes[1], bev * 0.4 + 0.6, cfg, f"the {n} best detections (red{lowest})")
    for ax in axes:
        draw_boxes(ax, boxes)
    draw_boxes(axes[1], best, "red")
    fig.tight_layout()
    return fig


def save_figure(fig, folder, name):
    """Write fig to folder/name, at 100 dpi, and close it."""
    write_atomic(os.path.join(folder, name), lambda p: fig.savefig(p, dpi=100))
    plt.close(fig)


# ---- 12. Demo, experiments, command line ------------------------------------
# The demo and every experiment run one loop: per seed, pre-train each arm's
# encoder (or not), fine-tune it on each task at each label fraction, and keep
# every held-out number in one table, {(task, label fraction, arm): metrics},
# where the pre-training rows (task "occupancy") and the baselines have
# fraction None. A new experiment is declared in three tables: its arms (ARMS),
# what it runs (EXPERIMENTS) and what it claims (CLAIMS). A claim says that one
# entry beats another; over several seeds it is decided on the per-seed paired
# differences d: "holds" if mean(d) > 2 standard errors, "fails" if mean(d) <
# -2 standard errors, a tie otherwise.

METRIC_NAMES = dict(
    miou="mIoU", map="mAP", nds="NDS", iou="IoU", iou_moving="moving-object IoU", vpq="VPQ", slope="motion slope"
)
PER_HORIZON = dict(occupancy=("iou", "iou_moving", "slope"), motion=("iou",))  # a value per horizon, now to +F
SINGLE = dict(semantic=("miou",), detection=("map", "nds", "mAVE"), motion=("vpq",))
# a tiny budget that runs every step in seconds, one sample a step; its numbers mean nothing
QUICK = dict(
    pretrain_steps=4,
    finetune_steps=2,
    batch_size=1,
    pretrain_scenes=2,
    labelled_scenes=2,
    eval_scenes=1,
    keyframes_per_scene=2,
)
FRACTIONS = (0.125, 0.25, 0.5, 1.0)  # of the labelled scenes: 1, 2, 4 and 8 of 8
EXPERIMENT_FINETUNE = 3  # the other experiments fine-tune 3x the demo's steps: at 40 steps scratch uses few labels
CHECKPOINTS = (1, 3, 9)  # convergence scores each fine-tuning run after these multiples of the demo's steps
S = "scratch"
BL = "blind"
P3 = "3D pre-training"
P4 = "4D pre-training"
DE = "depth"
ARMS = {  # name -> (pre-training objectives in turn, for the same total steps; Config overrides of the arm)
    S: ((), {}),
    BL: ((), dict(blind=True)),
    P3: (("3d",), {}),
    P4: (("4d",), {}),
    DE: (("depth",), {}),
    "depth, then 4D": (("depth", "4d"), {}),
    "4D, no history": (("4d",), dict(history_frames=0)),
    **{f"{n} keyframe{'s' * (n > 1)}": (("3d",), dict(fused_keyframes=n)) for n in (1, 3, 5)},
    "3, moving cars moved": (("3d",), dict(move_cars=True)),
    "plain BCE": (("4d",), dict(focal_alpha=0.5, focal_gamma=0.0)),  # = BCE / 2
    "the paper's design": (("4d",), dict(depth_weight=0.0)),  # the default without its one addition
}
PAPER = "the paper's design"
EXPERIMENTS = {  # name -> (arms, label fractions (None: cfg.label_fraction), tasks, seeds by default)
    "demo": ((P4, S, BL), None, TASKS, 1),
    "label-efficiency": ((S, P3, P4), FRACTIONS, TASKS, 3),
    "3d-vs-4d": ((S, BL, P3, P4, "4D, no history"), None, TASKS, 5),
    "depth": ((S, DE, "depth, then 4D", P3, P4), None, TASKS, 4),
    "convergence": ((S, P4), None, ("semantic", "detection"), 3),
    "fusion-frames": ((S, "1 keyframe", "3 keyframes", "5 keyframes", "3, moving cars moved"), None, TASKS, 3),
    "loss": ((S, P4, "plain BCE"), None, TASKS, 5),
    "deviations": ((P4, PAPER), None, TASKS, 4),  # what the default's addition to the paper buys
}
HEADLINE = (("semantic", "miou"), ("detection", "map"), ("motion", "iou", -1))  # -1: the last horizon, +1.5 s
MOVING = tuple(("occupancy", "iou_moving", k) for k in (-2, -1))  # the band at +1.0 s and +1.5 s
GRID = (("occupancy", "iou", -1),)  # all voxels at +1.5 s
SLOPE = (("occupancy", "slope", -1),)  # the motion slope at +1.5 s
HISTORY = (("detection", "mAVE"),)
MOTION = (("motion", "iou", -1), ("motion", "vpq"))
CURVE = tuple((task, metric, k) for task, metric in HEADLINE[:2] + (("detection", "nds"),) for k in (0, -1))
# the paper's numbers for the claims, by task; a string is detection's, the task of most of the paper's tables
HELPS = dict(
    semantic="Occ3D mIoU 42.78 -> 45.92, BEVStereo + UniWorld-3D (Table 4)",
    detection="BEVFormer mAP 0.416 -> 0.432, NDS 0.517 -> 0.530, + UniWorld-4D (Table 2)",
    motion="BEVerse IoU 38.7 -> 40.5, VPQ 33.3 -> 35.0, + UniWorld-4D (Table 1)",
)
MOTION_4D = dict(motion="BEVerse IoU 39.4 -> 40.5, VPQ 34.1 -> 35.0, UniWorld-3D -> 4D (Table 1)")
LABELS_75 = "UniWorld-3D with 75% of the labels matches BEVFormer with all of them (Fig. 4)"
DD3D = "DETR3D: DD3D depth pre-training 0.412 mAP, DD3D + UniWorld-3D 0.431 (Table 3)"
SEEING = [(S, BL, HEADLINE, ""), (P4, BL, HEADLINE, "")]  # what a score owes to seeing, above the layout prior
KNOWS = [(P4, P4 + HELD, MOVING + SLOPE, "")]  # the forecast against its own present held still
CLAIMS = {  # name -> [(a, b, metrics, the paper's number)]: a beats b; an arm, or (arm, label fraction)
    "demo": [(P4, S, HEADLINE + MOTION[1:], HELPS), *SEEING, *KNOWS],
    "label-efficiency": [((arm, 0.5), (S, 1.0), HEADLINE, LABELS_75) for arm in (P3, P4)]
    + [((P4, x), (S, x), HEADLINE, HELPS) for x in FRACTIONS]
    + [(P4, P3, MOTION, MOTION_4D)],
    "3d-vs-4d": [
        *KNOWS,
        (P4, P3 + HELD, MOVING[1:] + GRID, ""),
        (P4, P3, MOTION, MOTION_4D),
        (P3, P4, HEADLINE[1:2], "BEVFormer mAP 0.438 (3D), 0.432 (4D) (Table 2)"),
        (P4, "4D, no history", MOVING[1:] + SLOPE + HISTORY + MOTION, ""),
        (P4, S, HEADLINE, HELPS),
        *SEEING,
    ],
    "depth": [(arm, DE, HEADLINE, DD3D) for arm in ("depth, then 4D", P4, P3)] + [(DE, S, HEADLINE, "")],
    "convergence": [
        (P4, S, CURVE, "BEVFormer on FCOS3D: +4% NDS at the first epoch from Occ-BEV pre-training (Fig. 3)")
    ],
    "fusion-frames": [
        ("3 keyframes", "1 keyframe", HEADLINE, "BEVFormer mAP 0.417 (1 keyframe), 0.438 (3) (Table 5)"),
        ("3 keyframes", "5 keyframes", HEADLINE, "BEVFormer mAP 0.438 (3 keyframes), 0.429 (5) (Table 5)"),
        ("3, moving cars moved", "3 keyframes", HEADLINE, "BEVFormer mAP 0.438 -> 0.445, labelled fusion (Table 7)"),
    ],
    "loss": [(P4, "plain BCE", HEADLINE, "")],  # the focal loss against BCE
    "deviations": [
        (P4, PAPER, (("occupancy", "iou_moving", 0),) + MOVING[1:] + GRID + SLOPE + HEADLINE, ""),
        *[(arm, arm + HELD, MOVING[1:] + SLOPE, "") for arm in (P4, PAPER)],
    ],
}


def experiment_claims(name, cfg: Config):
    """CLAIMS[name] as (a, b, paper): entry a beats entry b; an entry is (task, fraction, arm, metric, index into
    a list-valued metric or None), the fraction cfg.label_fraction for a downstream task unless given."""
    out = []
    for a, b, metrics, paper in CLAIMS[name]:
        by_task = paper if isinstance(paper, dict) else dict(detection=paper)
        for task, metric, *index in metrics:
            default = cfg.label_fraction if task in TASKS else None
            arms = [arm if isinstance(arm, tuple) else (arm, default) for arm in (a, b)]  # (arm, fraction) each
            entries = [(task, fraction, arm, metric, index[0] if index else None) for arm, fraction in arms]
            out.append((*entries, by_task.get(task, "")))
    return out


def label_config(arm):
    """The Config overrides of an arm that change its pre-training labels (arms that share them share a pool)."""
    return tuple((k, v) for k, v in ARMS[arm][1].items() if k in ("fused_keyframes", "move_cars"))


def run_seed(name, cfg: Config, device, workers, log_every):
    """One seed of an experiment: its table {(task, fraction, arm): metrics}, the held-out data and the models of
    the last arm, for the demo's figures."""
    arms, fractions, tasks, _ = EXPERIMENTS[name]
    start = time.time()
    lab = dataset(cfg, "labelled", ("semantic", "boxes", "motion"), workers)
    ev = dataset(cfg, "eval", LABELS, workers)
    if "semantic" in tasks and "semantic" not in ev:
        print("  no semantic fine-tuning: this nuScenes dataroot has no lidarseg (lidarseg.json), its labels' source")
        tasks = [t for t in tasks if t != "semantic"]
    # pre-training data per way of making the labels (LABEL_FREE: every pre-training target); their images show
    # cfg.history_frames past keyframes
    pools = {
        key: dataset(dataclasses.replace(cfg, **dict(key)), "pretrain", LABEL_FREE, workers)
        for key in {label_config(arm) for arm in arms if ARMS[arm][0]}
    }
    print(f"  rendered cameras, LiDAR and labels in {time.time() - start:.1f}s", flush=True)
    motion = ev["motion"]
    rows = {("motion", None, ORACLE): motion_metrics(moved_vehicles(motion), motion)}
    rows["motion", None, STATIC] = motion_metrics(motion[:, :1].repeat(motion.shape[1], 1), motion)  # held still
    states = {}
    models = {}
    for arm in arms:  # pre-training, each objective in turn, for the same total number of steps
        objectives, overrides = ARMS[arm]
        pool = pools.get(label_config(arm))
        c = dataclasses.replace(cfg, **overrides)
        for objective in objectives:
            steps = cfg.pretrain_steps // len(objectives)
            model, loss = pretrain(c, pool, device, steps, objective, states.get(arm), log_every)
            states[arm] = encoder_state(model)
        if objectives and objectives[-1] in ("3d", "4d"):
            scores, _, thresholds = evaluate_pretraining(model, pool, ev, device, objectives[-1])
            own = "forecast" if "forecast" in scores else "held still"  # a 3D model has only its present held still
            scores[own].update(threshold=thresholds, loss=loss)
            names = {"forecast": arm, "held still": arm + HELD}
            rows.update({("occupancy", None, names.get(k, k)): metrics for k, metrics in scores.items()})
            models["occupancy"] = model
    checkpoints = [n * cfg.finetune_steps for n in (CHECKPOINTS if name == "convergence" else (1,))]
    # fine-tuning, scored at each checkpoint
    for arm, fraction, task in itertools.product(arms, fractions or (cfg.label_fraction,), tasks):
        c = dataclasses.replace(cfg, **ARMS[arm][1])
        part = subset(lab, fraction)
        scores = []
        score = functools.partial(score_at, checkpoints, scores, ev, device, part)
        models[task], loss = finetune(c, part, task, states.get(arm), device, checkpoints[-1], log_every, score)
        metrics = scores[0]
        if len(scores) > 1:  # convergence: a list over the checkpoints per metric (those that are dicts left out)
            metrics = {k: [s[k] for s in scores] for k, v in metrics.items() if not isinstance(v, dict)}
            metrics["steps"] = checkpoints
        rows[task, fraction, arm] = dict(metrics, scenes=len(np.unique(part["scene"])), loss=loss)
    return rows, ev, models


def score_at(checkpoints, scores, data, device, fit_on, step, model):
    """after_step of a fine-tuning run: at each of the checkpoints (steps), append the model's metrics on data."""
    if step in checkpoints:
        scores.append(evaluate(model, data, device, fit_on))
        model.train()  # evaluate left it in eval mode


def run_experiment(name, cfg: Config, seeds, folder, device, workers):
    """An experiment (or the demo) over `seeds` seeds: prints the tables and the claims, writes results.json and
    figures into folder."""
    start = time.time()
    demo = name == "demo"
    steps = cfg.finetune_steps * (1 if name in ("demo", "convergence") else EXPERIMENT_FINETUNE)
    rank, world = distributed()
    if world > 1:
        print(f"data-parallel over {world} processes: each step's batch is {world} x {cfg.batch_size}, at lr {cfg.lr}")
    runs = []
    for s in range(seeds):
        c = dataclasses.replace(cfg, seed=cfg.seed + s, finetune_steps=steps)
        print(f"{name}, seed {c.seed} ({s + 1} of {seeds})", flush=True)
        rows, ev, models = run_seed(name, c, device, workers, 25 if demo else 0)  # log every 25 steps in the demo
        runs.append(rows)
    summary = summarize(runs)
    # the claims whose entries were run (no semantic ones on a nuScenes dataroot without lidarseg)
    claims = judge([c for c in experiment_claims(name, cfg) if all(e[:3] in runs[0] for e in c[:2])], runs, cfg)
    print_results(summary, seeds, cfg)
    print_claims(claims)
    if rank:  # rank 0 alone writes
        return
    if demo:
        demo_figures(cfg, runs[0], ev, models, folder, device)
    else:
        save_figure(plot_experiment(name, summary, seeds, cfg), folder, f"{name}.png")
    res = dict(
        experiment=name,
        seeds=seeds,
        seconds=round(time.time() - start, 1),
        config=dataclasses.asdict(cfg),
        claims=claims,
        runs=[records(rows) for rows in runs],
    )
    write_text(os.path.join(folder, "results.json"), json.dumps(res, indent=1))
    print(f"\nwrote {folder}/results.json and figures in {res['seconds']:.0f}s")
    return res


def summarize(runs):
    """{(task, fraction, arm): {metric: (mean, std) over the seeds}}, elementwise for list-valued metrics."""
    summary = {}
    for key, metrics in runs[0].items():
        for metric, v in metrics.items():
            if isinstance(v, (int, float, list)):
                values = np.array([rows[key][metric] for rows in runs], float)
                summary.setdefault(key, {})[metric] = (values.mean(0).tolist(), values.std(0).tolist())
    return summary


def records(table):
    """{(task, fraction, arm): metrics} -> a list of dicts, for JSON, without the loss histories."""
    return [
        dict(zip(("task", "fraction", "arm"), key), **{k: v for k, v in metrics.items() if k != "loss"})
        for key, metrics in table.items()
    ]


def percent(fraction):
    """A label fraction as the tables print it: "25%", "12.5%"."""
    return f"{fraction:.1%}".replace(".0%", "%")


def labels_text(fraction):
    """A label fraction with its word: "25% labels"; "" for the pre-training rows (fraction None)."""
    return "" if fraction is None else f"{percent(fraction)} labels"


def row_name(task, arm, other=None):
    """How an entry reads in the tables and claims: on the occupancy rows a pre-trained model's forecast, or its
    present held still ("its own" when `other` is its forecast); elsewhere the arm's name."""
    model = arm.removesuffix(HELD)
    if task != "occupancy" or model in BASELINES:
        return arm
    short = {P3: "the 3D", P4: "the 4D"}.get(model)  # the forecast of the 4D model is "the 4D forecast"
    if arm == model:
        return f"{short} forecast" if short else f"the forecast of {model}"
    if other == model:
        return "its own present held still"
    return f"{short} model's present held still" if short else f"the present of {model}, held still"


def claim_text(a, b, cfg: Config):
    """What the claim "entry a beats entry b" compares, e.g. "4D pre-training vs scratch, semantic mIoU, 25%
    labels"."""
    task, fraction_a, arm_a, metric, k = a
    fraction_b, arm_b = b[1:3]
    what = f"{task} {METRIC_NAMES.get(metric, metric)}"
    if k is not None:
        if metric in PER_HORIZON.get(task, ()):
            horizon = k % (1 + cfg.future_frames)
            what += f" at +{horizon * cfg.keyframe_dt:.1f} s" if horizon else " now"
        else:  # a score over the fine-tuning checkpoints (convergence)
            what += f" after {CHECKPOINTS[k] * cfg.finetune_steps} steps"
    if fraction_a != fraction_b:
        return f"{arm_a} with {percent(fraction_a)} of the labels vs {arm_b} with {percent(fraction_b)}, {what}"
    labels = "" if fraction_a is None else f", {labels_text(fraction_a)}"
    return f"{row_name(task, arm_a)} vs {row_name(task, arm_b, arm_a)}, {what}{labels}"


def judge(claims, runs, cfg: Config):
    """Each claim (a, b, paper): entry a beats entry b, decided on the paired differences over the runs (one
    table per seed). With one seed there is no verdict, only which one is ahead."""
    out = []
    for a, b, paper in claims:
        metric, k = a[3:]
        values = np.array([[rows[e[:3]][metric] for rows in runs] for e in (a, b)], float)  # (2, seeds, ...)
        if k is not None:
            values = values[..., k]  # (2, seeds)
        values = values[:, np.isfinite(values).all(0)]  # the seeds that score both (a slope is nan without cars)
        d = (values[0] - values[1]) * (-1 if metric in TP_ERRORS else 1)  # > 0 where a is better (errors: lower)
        diff = float(d.mean())
        if len(d) > 1:
            se = float(d.std(ddof=1) / math.sqrt(len(d)))
            verdict = "holds" if diff > 2 * se else "fails" if diff < -2 * se else "tie"
        else:
            se = None
            verdict = "ahead" if diff > 0 else "behind" if diff < 0 else "level"
        mean_a, mean_b = values.mean(1).tolist()
        out.append(
            dict(
                verdict=verdict,
                claim=claim_text(a, b, cfg),
                arm=row_name(a[0], a[2]),
                a=mean_a,
                b=mean_b,
                diff=diff,
                se=se,
                seeds=len(d),
                paper=paper,
            )
        )
    return out


VERDICT_WORDS = dict(
    ahead="{} ahead", behind="{} behind", level="level", holds="holds: {} ahead", tie="tie", fails="FAILS: {} behind"
)  # one seed: ahead, behind, level; over seeds: holds, tie, fails


def verdict_text(claim):
    """A claim's paired difference (over seeds with its s.e. and d / s.e.) and its outcome in words."""
    d = claim["diff"]
    se = claim["se"]
    words = VERDICT_WORDS[claim["verdict"]].format(claim["arm"])
    if se is None:
        return f"{d:+.3f}: {words}"
    ratio = f", {d / se:+.2f} s.e." if se else ""  # none where every seed gives the same difference
    return f"{d:+.3f} ± {se:.3f}{ratio}, {claim['seeds']} seeds: {words}"


def claim_line(claim):
    """One claim as it is printed: what it compares, both means, the verdict."""
    return f"{claim['claim']}: {claim['a']:.3f} vs {claim['b']:.3f}, {verdict_text(claim)}"


def print_claims(claims):
    """The claims, one line each, after a note when one seed can give no verdicts."""
    print()
    if claims and claims[0]["se"] is None:
        print("  One seed, so no verdicts: each line says which is ahead; the experiments decide over seeds.")
    for claim in claims:
        print(f"  {claim_line(claim)}")


def value_text(mean, std, seeds):
    """A mean, with its std over the seeds when there are several; "—" for none (nan)."""
    if math.isnan(mean):
        return "—"
    return f"{mean:.3f}±{std:.3f}" if seeds > 1 else f"{mean:.3f}"


def print_table(header, rows, seeds):
    """The header over the columns of cells, then per row (what, entry, cells): what, the entry's name, the cells."""
    width = max(14 if seeds > 1 else 8, *(len(h) + 2 for h in header))
    for what, entry, cells in [("", "", header), *rows]:  # the header first, over the cells' columns
        print(f"  {what:<32}{entry:<36}" + "".join(f"{c:>{width}}" for c in cells))


def print_rows(summary, metrics, header, seeds):
    """One line per entry of summary and list-valued metric of `metrics` {task: names}, a column per element of
    the list; in the order of `metrics`, then of the summary, the references (BASELINES) last."""
    entries = sorted(summary.items(), key=lambda item: item[0][2] in BASELINES)
    rows = []
    for task, names in metrics.items():
        for metric in names:
            for (t, fraction, arm), values in entries:
                # a single number is skipped: the references' VPQ next to the convergence curves
                if t != task or metric not in values or not isinstance(values[metric][0], list):
                    continue
                cells = [value_text(m, s, seeds) for m, s in zip(*values[metric])]
                if arm in (STATIC, ORACLE) and metric != "slope":  # now, both are the target (they have no curves)
                    cells[0] = "= target"
                rows.append(
                    (f"{task} {METRIC_NAMES.get(metric, metric)} {labels_text(fraction)}", row_name(task, arm), cells)
                )
    print_table(header, rows, seeds)


def print_results(summary, seeds, cfg: Config):
    """The held-out means (± std over the seeds) in two tables: the metrics per horizon, then the single numbers
    (per fine-tuning checkpoint, for convergence)."""
    horizons = ["now"] + [f"+{k * cfg.keyframe_dt:.1f} s" for k in range(1, 1 + cfg.future_frames)]
    print(f"\nOn the held-out scenes, {seeds} seed(s), mean{' ± std' if seeds > 1 else ''}; per horizon:")
    print_rows(summary, PER_HORIZON, horizons, seeds)
    band = summary.get(("occupancy", None, FULL))
    if band:
        share = band["iou_moving"][0][-1]
        print(f"  (all occupied scores {share:.3f} in the band at {horizons[-1]}: its IoU there is the share of the")
        print("  band's voxels that are occupied, high because the fused LiDAR smears every moving car along its path)")
    steps = [v["steps"][0] for v in summary.values() if "steps" in v]
    if steps:
        print("\nOver the fine-tuning steps (mAVE: the velocity error in m/s, lower is better):")
        print_rows(summary, SINGLE, [f"{n:.0f} steps" for n in steps[0]], seeds)
        return
    columns = [
        (t, m) for t, names in SINGLE.items() for m in names if any(k[0] == t and m in v for k, v in summary.items())
    ]
    print("\nSingle numbers (mAVE: the velocity error in m/s, lower is better):")
    rows = []
    for fraction, arm in dict.fromkeys(k[1:] for k in summary if k[0] in SINGLE):
        found = [summary.get((task, fraction, arm), {}).get(metric) for task, metric in columns]
        rows.append((labels_text(fraction), arm, ["" if v is None else value_text(*v, seeds) for v in found]))
    print_table([METRIC_NAMES.get(m, m) for _, m in columns], rows, seeds)


HEADLINES = (  # the README's table: (experiment, claim), judged over the seeds of every results file pooled
    ("3d-vs-4d", "4D pre-training vs scratch, semantic mIoU, 25% labels"),
    ("3d-vs-4d", "4D pre-training vs scratch, detection mAP, 25% labels"),
    ("3d-vs-4d", "4D pre-training vs scratch, motion IoU at +1.5 s, 25% labels"),
    ("3d-vs-4d", "4D pre-training vs blind, detection mAP, 25% labels"),
    ("label-efficiency", "4D pre-training with 50% of the labels vs scratch with 100%, detection mAP"),
    ("depth", "depth, then 4D vs depth, detection mAP, 25% labels"),
    ("convergence", "4D pre-training vs scratch, detection NDS after 40 steps, 25% labels"),
    ("3d-vs-4d", "the 4D forecast vs its own present held still, occupancy moving-object IoU at +1.5 s"),
    ("3d-vs-4d", "the 4D forecast vs its own present held still, occupancy motion slope at +1.5 s"),
    ("3d-vs-4d", "4D pre-training vs 3D pre-training, motion IoU at +1.5 s, 25% labels"),
    ("3d-vs-4d", "3D pre-training vs 4D pre-training, detection mAP, 25% labels"),
    ("fusion-frames", "3 keyframes vs 1 keyframe, detection mAP, 25% labels"),
)


def load_runs(folders):
    """{experiment: [(the command that made it, Config, runs)]} from every FOLDER/*/results.json, one entry per
    file (a set of seeds); runs: one table per seed."""
    found = {}
    default = Config()
    for path in sorted(p for folder in folders for p in glob.glob(os.path.join(folder, "*", "results.json"))):
        res = json.load(open(path))
        cfg = Config(**{k: tuple(v) if isinstance(v, list) else v for k, v in res["config"].items()})
        runs = [{(r["task"], r["fraction"], r["arm"]): r for r in rows} for rows in res["runs"]]
        changed = [k for k in FIELDS if k != "seed" and getattr(cfg, k) != getattr(default, k)]
        settings = " ".join(f"{k}={json.dumps(getattr(cfg, k), separators=(',', ':'))}" for k in changed)
        out = os.path.basename(os.path.dirname(os.path.dirname(path)))  # the folder, as named from the repository
        command = f"--experiment {res['experiment']} --seed {cfg.seed} --seeds {res['seeds']} --out {out}"
        command += f" --set {settings}" * bool(changed)
        found.setdefault(res["experiment"], []).append((command, cfg, runs))
    return found


def markdown_row(cells):
    """A row of a markdown table."""
    return f"| {' | '.join(cells)} |"


def pooled_claims(found):
    """{experiment: [(a, b, claim)]}: each claim's entries a and b (task, label fraction, arm, metric, index) and
    the claim judged over the seeds of every results file of the experiment together; found: load_runs'."""
    out = {}
    for name, sets in found.items():
        cfg = sets[0][1]
        claims = experiment_claims(name, cfg)
        judged = judge(claims, [r for _, _, runs in sets for r in runs], cfg)  # every set's seeds together
        out[name] = [(a, b, c) for (a, b, _), c in zip(claims, judged)]
    return out


def results_table(folders):
    """The results document, markdown, from FOLDER/*/results.json of every folder: the headline claims judged over
    the seeds of every file together, then each experiment's claims judged at each file's seeds and pooled."""
    found = load_runs(folders)
    pooled = {name: [c for *_, c in judged] for name, judged in pooled_claims(found).items()}
    sections = []  # the lines of each experiment's section
    for name, sets in found.items():
        cfg = sets[0][1]
        claims = experiment_claims(name, cfg)
        by_set = {command: judge(claims, runs, cfg) for command, _, runs in sets}
        sections += ["", f"## `{name}`", ""] + [f"- set {i}: `python uniworld.py {s}`" for i, s in enumerate(by_set, 1)]
        header = ["claim", "the paper"] + [f"set {i}" for i, _ in enumerate(by_set, 1)] + ["pooled"]
        sections += ["", markdown_row(header), markdown_row(["---"] * len(header))]
        for judged in zip(*by_set.values(), pooled[name]):  # a claim, judged at each set's seeds and pooled
            c = judged[-1]
            sections.append(markdown_row([c["claim"], c["paper"] or "—"] + [verdict_text(j) for j in judged]))
    lines = [
        "# Results",
        "",
        f"Written by `python uniworld.py --table {' '.join(folders)} --write FILE` from the results.json files of"
        " those folders, made by the",
        "commands listed with each experiment. On held-out scenes; each claim is decided on the per-seed paired",
        "differences of its two entries: holds above 2 standard errors, fails below -2, a tie between.",
        "",
        "## Headline",
        "",
        markdown_row(["claim", "the paper", "the toy: a vs b", "paired difference ± s.e."]),
        markdown_row(["---"] * 4),
    ]
    lines += [
        markdown_row([text, c["paper"] or "—", f"{c['a']:.3f} vs {c['b']:.3f}", verdict_text(c)])
        for name, text in HEADLINES
        for c in pooled.get(name, [])
        if c["claim"] == text
    ]
    return "\n".join(lines + sections) + "\n"


def demo_figures(cfg: Config, rows, ev, models, folder, device):
    """The demo's checkpoint and figures, of the first held-out sample."""
    save_checkpoint(models["occupancy"], cfg, os.path.join(folder, "uniworld_pretrained.pt"))
    first = {k: v[:1] for k, v in ev.items()}
    pre = rows["occupancy", None, P4]
    prob = predict(models["occupancy"], first, device).sigmoid().numpy()[0]
    save_figure(plot_cameras(ev["images"][0, -1], cfg), folder, "cameras.png")
    save_figure(plot_occupancy(prob, ev["occupancy"][0], cfg, pre["threshold"]), folder, "occupancy.png")
    losses = {
        "pre-training": {P4: pre["loss"]},
        **{t: {f"{a}, {f:.0%}": r["loss"] for (u, f, a), r in rows.items() if u == t and f} for t in TASKS},
    }
    save_figure(plot_losses(losses), folder, "losses.png")
    detections = decode_boxes(predict(models["detection"], first, device), cfg)[0]
    semantic = ev["semantic"][0] if "semantic" in ev else np.zeros(cfg.grid_shape, np.int8)  # nuScenes, no lidarseg
    save_figure(plot_detections(semantic, ev["boxes"][0], detections, cfg), folder, "bev.png")


def plot_experiment(name, summary, seeds, cfg: Config):
    """One panel per headline metric and one of the moving-band IoU of pre-training, each at the last horizon
    where it has several: a bar per arm (and label fraction), in the arm's colour; a model's own present held
    still hatched //, a reference hatched .."""
    panels = [p for p in HEADLINE if any(k[0] == p[0] and k[1] for k in summary)]  # the tasks fine-tuned
    if any(k[0] == "occupancy" and k[2] not in BASELINES for k in summary):  # and the pre-trained models' band
        panels.append(("occupancy", "iou_moving"))
    fig, axes = plt.subplots(1, len(panels), figsize=(4.4 * len(panels), 4.6), squeeze=False)
    for ax, (task, metric, *_) in zip(axes[0], panels):
        keys = [k for k in summary if k[0] == task and metric in summary[k]]
        names = [f"{k[2]}, {labels_text(k[1])}" if k[1] else row_name(*k[::2]) for k in keys]
        steps = summary[keys[0]].get("steps", [None])[0]  # convergence: the score over the fine-tuning steps
        for i, key in enumerate(keys):
            mean, std = summary[key][metric]
            style = arm_style(key[2])
            if steps:
                ax.errorbar(steps, mean, std, marker="o", capsize=3, label=names[i], **style)
            else:
                ax.bar(
                    i,
                    np.ravel(mean)[-1],
                    yerr=np.ravel(std)[-1],
                    capsize=3,
                    color=style["color"],
                    hatch={"-": None, ":": "//", "--": ".."}[style["ls"]],
                    edgecolor="k",
                    lw=0.5,
                )
        if steps:
            ax.set(xlabel="fine-tuning steps", xscale="log", xticks=steps, xticklabels=[f"{s:.0f}" for s in steps])
            ax.minorticks_off()
            ax.legend(fontsize=8)
        else:
            ax.set_xticks(range(len(keys)), names, rotation=60, ha="right", fontsize=8)
        at = f" at +{cfg.future_frames * cfg.keyframe_dt:.1f} s" if task in PER_HORIZON else ""
        ax.set(title=f"{task} {METRIC_NAMES[metric]}{at}", ylabel=METRIC_NAMES[metric])
    fig.suptitle(f"{name}: held-out scenes, mean and std over {seeds} seed(s)")
    fig.tight_layout()
    return fig


BENCH_STEPS = 10  # pre-training steps --bench times (after a first one that warms up)


def median_ms(fn):
    """The median time of fn() over 9 calls after a warm-up one, ms."""
    return 1000 * float(np.median(timeit.repeat(fn, number=1, repeat=10)[1:]))


def run_bench(cfg: Config):
    """What sets the demo's time: rendering (the median of repeats), and pre-training steps in ms and in GFLOP/s,
    next to a plain float32 matrix multiply's GFLOP/s, the most this machine gives."""
    t_render = median_ms(functools.partial(render_frame, make_scene(cfg, 0), 0, cfg))
    print(f"render one keyframe (6 images {cfg.image_size} and a LiDAR sweep): {t_render:.1f} ms")
    data = scene_samples(cfg, 1, pretraining_labels(cfg, "4d"))
    with FlopCounterMode(display=False) as counter:
        pretrain(cfg, data, steps=1, log_every=0)
    gflop = counter.get_total_flops() / 1e9
    start = time.perf_counter()
    pretrain(cfg, data, steps=1 + BENCH_STEPS, log_every=0)
    step_ms = 1000 * (time.perf_counter() - start) / (1 + BENCH_STEPS)
    speed = f"{step_ms:.1f} ms, {gflop:.2f} GFLOP, {gflop / step_ms * 1000:.1f} GFLOP/s"
    print(f"a pre-training step (batch {cfg.batch_size}; forward, backward, AdamW): {speed}")
    print(f"  {cfg.batch_size / step_ms * 1000:.1f} samples/s on each of {distributed()[1]} process(es)")
    a = torch.randn(1024, 1024)
    matmul = 2 * 1024**3 / 1e6 / median_ms(functools.partial(torch.mm, a, a))
    print(f"a 1024 x 1024 float32 matrix multiply: {matmul:.1f} GFLOP/s")
    bench_nuscenes(cfg)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].replace("\n", " "))
    add = parser.add_argument
    add("--demo", action="store_true", help="pre-train, fine-tune, evaluate; write results.json and figures")
    add("--experiment", choices=[e for e in EXPERIMENTS if e != "demo"], help="one of the paper's experiments")
    add("--make-data", metavar="DIR", help="write the small dataset (data_tiny) into DIR")
    add("--bench", action="store_true", help="time rendering and the training step, against the machine's limit")
    add("--table", nargs="+", metavar="DIR", help="print the results document from DIR/*/results.json, pooled")
    add("--write", metavar="FILE", help="with --table: write the document to FILE instead of printing it")
    add("--nuscenes", metavar="DIR", default="", help="run on the nuScenes dataroot DIR instead of the toy world")
    add("--version", default="v1.0-mini", help="the nuScenes version, a folder of tables in DIR (default v1.0-mini)")
    add("--export-nuscenes", metavar="DIR", help=f"write the toy's demo pools into DIR as nuScenes {TOY_VERSION}")
    add("--seed", type=int, default=0, help="the one seed of scenes, weights and batches (default 0)")
    add("--seeds", type=int, help="seeds of an experiment: seed, seed + 1, ... (default: 3 to 5, see EXPERIMENTS)")
    add("--device", default="cpu", help="torch device: cpu (default) or cuda")
    add("--out", help="output folder (default runs/demo; an experiment writes OUT/NAME-SEED-LASTSEED, OUT runs)")
    add("--workers", type=int, default=2, help="processes that render scenes (default 2)")
    add("--quick", action="store_true", help="a tiny budget and one seed: runs in seconds, numbers meaningless")
    add("--set", nargs="+", default=[], metavar="FIELD=VALUE", help="override Config fields (JSON values)")
    args = parser.parse_args(argv)
    args.device = join_process_group(args.device)  # under torchrun; nothing without it
    cfg = Config(seed=args.seed, nuscenes=args.nuscenes, version=args.version, **(QUICK if args.quick else {}))
    for item in args.set:
        name, _, text = item.partition("=")
        if name not in FIELDS:
            parser.error(f"--set {item}: Config has no field {name!r}; its fields are {', '.join(sorted(FIELDS))}")
        try:
            cfg = dataclasses.replace(cfg, **{name: type(getattr(cfg, name))(json.loads(text))})
        except (ValueError, TypeError) as e:
            parser.error(f"--set {item}: {e}")
    if (args.seeds is not None and args.seeds < 1) or args.workers < 0:
        parser.error("--seeds must be >= 1 and --workers >= 0")
    kind = args.device.split(":")[0]
    cuda = torch.cuda.is_available()
    if kind != "cpu" and not (kind == "cuda" and cuda):
        parser.error(f"--device {args.device}: use cpu or cuda ({'a' if cuda else 'no'} CUDA device here)")
    if args.demo or args.experiment:
        name = "demo" if args.demo else args.experiment
        seeds = args.seeds or (1 if args.quick else EXPERIMENTS[name][3])
        if args.demo:
            folder = args.out or "runs/demo"
        else:  # OUT/NAME-SEED-LASTSEED
            folder = os.path.join(args.out or "runs", f"{name}-{cfg.seed}-{cfg.seed + seeds - 1}")
        run_experiment(name, cfg, seeds, folder, args.device, args.workers)
    elif args.make_data:
        make_data_tiny(args.make_data, cfg)
        print(f"wrote {os.path.join(args.make_data, 'scenes.npz')}")
    elif args.bench:
        run_bench(cfg)
    elif args.export_nuscenes:
        export_nuscenes(cfg, args.export_nuscenes)
        print(f"wrote the toy's demo pools into {args.export_nuscenes} as nuScenes {TOY_VERSION}")
    elif args.table:
        text = results_table(args.table)
        if args.write:
            write_text(args.write, text)
            print(f"wrote {args.write}")
        else:
            print(text, end="")
    else:
        parser.print_help()


if __name__ == "__main__":
    main()
