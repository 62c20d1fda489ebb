"""Load a uniworld export with nuscenes-devkit 1.2.0 and compare it with uniworld's reader. Run by hand, not by CI:
the devkit pins numpy < 2, so it lives in an environment of its own.

    python3 -m venv /tmp/devkit-venv && /tmp/devkit-venv/bin/pip install nuscenes-devkit==1.2.0
    .venv/bin/python uniworld.py --export-nuscenes /tmp/toy-ns               # the demo's pools, default Config
    /tmp/devkit-venv/bin/python .ci/nuscenes_devkit_check.py /tmp/toy-ns .venv/bin/python

It walks every sample, every sensor's sample_data chain (prev/next, keyframes and sweeps), every annotation chain,
loads every LiDAR file with LidarPointCloud.from_file, and compares the devkit's boxes of every keyframe
(get_sample_data, moved from the LIDAR_TOP frame into the ego frame; box_velocity turned into ego axes) with the boxes
that uniworld's reader makes (run in the project's environment, the second argument). It prints counts and the
largest differences, and exits non-zero if anything disagrees."""

import json
import subprocess
import sys
from collections import Counter

import numpy as np
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import LidarPointCloud
from pyquaternion import Quaternion

root, project_python = sys.argv[1], sys.argv[2]
VERSION = "v1.0-toy"
READER = f"""
import dataclasses, json, os, sys
import numpy as np
import uniworld as uw
cfg = dataclasses.replace(uw.Config(), nuscenes={root!r}, version={VERSION!r})
out = {{}}
for scene in uw.nuscenes_table(os.path.join(cfg.nuscenes, cfg.version), "scene").values():
    data = uw.nuscenes_samples(cfg, scene["name"], ("boxes",))
    for keyframe, boxes in zip(data["keyframe"], data["boxes"]):
        out[f"{{scene['name']}} {{keyframe}}"] = boxes[~np.isnan(boxes[:, 0])].tolist()
json.dump(out, sys.stdout)
""".replace("import uniworld as uw", "import numpy as np, uniworld as uw")

nusc = NuScenes(version=VERSION, dataroot=root, verbose=True)
counts = Counter()
ok = True

for scene in nusc.scene:  # every sample, in order
    token = scene["first_sample_token"]
    while token:
        sample = nusc.get("sample", token)
        counts["samples"] += 1
        token = sample["next"]

for sample in nusc.sample:  # every sensor's chain from each scene's first keyframe, keyframes and sweeps
    if sample["prev"]:
        continue
    for channel, token in sample["data"].items():
        while token:
            sd = nusc.get("sample_data", token)
            counts[f"sample_data {channel}"] += 1
            counts["sweeps (non-key)"] += not sd["is_key_frame"]
            if channel == "LIDAR_TOP":
                points = LidarPointCloud.from_file(nusc.get_sample_data_path(token)).points
                counts["LiDAR points"] += points.shape[1]
            token = sd["next"]

for instance in nusc.instance:  # every annotation chain
    token = instance["first_annotation_token"]
    n = 0
    while token:
        ann = nusc.get("sample_annotation", token)
        n += 1
        counts["annotations"] += 1
        counts["finite box_velocity"] += bool(np.isfinite(nusc.box_velocity(token)).all())
        token = ann["next"]
    ok &= n == instance["nbr_annotations"]

reader = json.loads(subprocess.run([project_python, "-c", READER], capture_output=True, text=True, check=True).stdout)
worst = Counter()
for scene in nusc.scene:
    token = scene["first_sample_token"]
    index = 0
    while token:
        sample = nusc.get("sample", token)
        key = f"{scene['name']} {index}"
        if key in reader:
            lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
            cs = nusc.get("calibrated_sensor", lidar["calibrated_sensor_token"])
            pose = nusc.get("ego_pose", lidar["ego_pose_token"])
            _, boxes, _ = nusc.get_sample_data(lidar["token"])  # in the LIDAR_TOP frame
            found = []
            for box in boxes:
                box.rotate(Quaternion(cs["rotation"]))  # LIDAR_TOP -> ego
                box.translate(np.array(cs["translation"]))
                box.velocity = Quaternion(pose["rotation"]).inverse.rotate(nusc.box_velocity(box.token))  # in ego axes
                width, length, height = box.wlh
                yaw = box.orientation.yaw_pitch_roll[0]
                found.append([*box.center, length, width, height, yaw, *box.velocity[:2]])
            found = np.array(found)
            for box in np.array(reader[key]).reshape(-1, 9):
                match = found[np.argmin(np.linalg.norm(found[:, :3] - box[:3], axis=1))]
                worst["centre, m"] = max(worst["centre, m"], np.abs(match[:3] - box[:3]).max())
                worst["size, m"] = max(worst["size, m"], np.abs(match[3:6] - box[3:6]).max())
                worst["yaw, rad"] = max(worst["yaw, rad"], abs((match[6] - box[6] + np.pi) % (2 * np.pi) - np.pi))
                worst["velocity, m/s"] = max(worst["velocity, m/s"], np.abs(match[7:9] - box[7:9]).max())
                counts["reader boxes compared"] += 1
        index += 1
        token = sample["next"]

for name, n in sorted(counts.items()):
    print(f"{name}: {n}")
for name, value in worst.items():
    print(f"largest difference, devkit vs reader, {name}: {value:.2e}")
    ok &= value < 1e-4
ok &= counts["reader boxes compared"] > 0 and counts["samples"] == len(nusc.sample)
print("OK" if ok else "DISAGREE")
sys.exit(0 if ok else 1)
