"""Why KISS-ICP drifts in height on the simulated drives: its drift over the first scans of a town drive,
and the pull that consecutive scans exert on each other by themselves.

1. KISS-ICP odometry (kiss_slam_config("outdoor")) over the first ``--scans`` scans: the final position error
   (height and horizontal) and the relative pitch, for the drive as it is, without the ground's points (sensor-frame
   z below -1.4 m; the sensor is 1.73 m up) and with a VLP-16 (a symmetric beam fan) instead of the HDL-32E.
2. Point-to-plane ICP (open3d, 0.3 m voxels) between consecutive scans started AT the ground truth: the mean
   residual pitch and height over ``--pairs`` pairs, scan k+1 onto k (forward), k onto k+1 (backward), and two
   scans taken from the same pose with other noise draws. Unbiased data and estimator give means near 0.

    python benchmarks/odometry_drift.py [--seed 20] [--scans 400] [--pairs 40]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

GROUND_BELOW_M = -1.4


def odometry_drift(drive, scans: int, drop_ground: bool) -> dict:
    from kiss_icp.kiss_icp import KissICP

    from dpcr_ros.geometry import invert_transform
    from dpcr_ros.integrations.kiss_slam import kiss_slam_config

    odometry = KissICP(kiss_slam_config("outdoor").kiss_icp_config())
    for index in range(scans):
        points = np.asarray(drive.scan(index), np.float64)
        if drop_ground:
            points = points[points[:, 2] > GROUND_BELOW_M]
        odometry.register_frame(points, np.empty((0,)))
    truth = invert_transform(drive.poses[0]) @ drive.poses[scans - 1]
    pose = np.asarray(odometry.last_pose)
    error = invert_transform(truth) @ pose
    path = float(np.linalg.norm(np.diff(drive.poses[:scans, :3, 3], axis=0), axis=1).sum())
    return {"path_m": path, "height_m": float(pose[2, 3] - truth[2, 3]),
            "horizontal_m": float(np.linalg.norm(pose[:2, 3] - truth[:2, 3])),
            "pitch_deg": float(np.degrees(np.arcsin(-error[2, 0])))}


def pair_pull(drive, pairs: int, mode: str) -> dict:
    import open3d as o3d

    from dpcr_ros.data.simulator.sensors import scan_lidar
    from dpcr_ros.geometry import invert_transform

    def cloud(points):
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(0.3)

    pitch, height = [], []
    for k in range(pairs):
        if mode == "same pose":
            target = drive.scan(k)
            source = scan_lidar(drive.scene, drive.poses[k], np.random.default_rng([7, k]), drive.lidar,
                                drive.effects).points
            truth = np.eye(4)
        else:
            a, b = (k, k + 1) if mode == "forward" else (k + 1, k)
            target, source = drive.scan(a), drive.scan(b)
            truth = invert_transform(drive.poses[a]) @ drive.poses[b]
        target_cloud, source_cloud = cloud(target), cloud(source)
        target_cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.0, max_nn=30))
        result = o3d.pipelines.registration.registration_icp(
            source_cloud, target_cloud, 1.0, truth, o3d.pipelines.registration.TransformationEstimationPointToPlane())
        error = invert_transform(truth) @ np.asarray(result.transformation)
        pitch.append(np.degrees(np.arcsin(-error[2, 0])))
        height.append(error[2, 3])
    return {"pitch_deg": float(np.mean(pitch)), "pitch_sd": float(np.std(pitch)),
            "height_mm": 1000 * float(np.mean(height)), "height_sd": 1000 * float(np.std(height))}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seed", type=int, default=20)
    parser.add_argument("--scans", type=int, default=400)
    parser.add_argument("--pairs", type=int, default=40)
    args = parser.parse_args(argv)
    from dpcr_ros.data.simulator.drives import town_drive

    drive = town_drive(args.seed)
    print(f"{drive.name}: KISS-ICP over its first {args.scans} scans\n")
    print("| variant | path (m) | height error (m) | horizontal error (m) | relative pitch (deg) |\n"
          "|---|---|---|---|---|")
    for label, variant, drop_ground in (("as simulated (HDL-32E)", drive, False),
                                        ("without the ground's points", drive, True),
                                        ("VLP-16 (symmetric fan)", town_drive(args.seed, lidar="vlp16"), False)):
        f = odometry_drift(variant, args.scans, drop_ground)
        print(f"| {label} | {f['path_m']:.0f} | {f['height_m']:+.2f} | {f['horizontal_m']:.2f} | "
              f"{f['pitch_deg']:+.2f} |", flush=True)
    print(f"\npoint-to-plane ICP between consecutive scans, started at the ground truth ({args.pairs} pairs)\n")
    print("| pair | mean residual pitch (deg) | sd | mean residual height (mm) | sd |\n|---|---|---|---|---|")
    for mode in ("forward", "backward", "same pose"):
        f = pair_pull(drive, args.pairs, mode)
        print(f"| {mode} | {f['pitch_deg']:+.4f} | {f['pitch_sd']:.4f} | {f['height_mm']:+.2f} | "
              f"{f['height_sd']:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
