"""The simulated sensors and what they return: a Kinect-like RGB-D camera fused into fragments, a spinning LiDAR.

Sensor effects: Kinect-like depth noise sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2 m, disparity quantisation (1/8
pixel, i.e. a depth step of 2.85e-3 z^2 m), random dropout, grazing-angle dropout, per-object dropout (dark or
shiny materials, foliage), range limits; LiDAR range noise and 2 mm range quantisation. A scan is a Fragment:
points in the fragment frame with the sensor model and poses that took them.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from dpcr_ros.clouds import voxel_downsample
from dpcr_ros.data.simulator.scene import Scene
from dpcr_ros.errors import DpcrError
from dpcr_ros.geometry import invert_transform, transform_points


@dataclass(frozen=True)
class PinholeCamera:
    """A Kinect-like depth camera. ``stride`` casts one ray per ``stride`` pixels in each direction (speed).

    Ranges are depths along the optical axis in metres.
    """

    width: int = 640
    height: int = 480
    fx: float = 585.0
    fy: float = 585.0
    cx: float = 320.0
    cy: float = 240.0
    min_range_m: float = 0.8   # Kinect v1's default near limit; 3DMatch fragments keep 0.8 - 3.5 m
    max_range_m: float = 3.5
    stride: int = 4

    def as_dict(self) -> dict:
        return {"model": "pinhole", "width": self.width, "height": self.height, "fx": self.fx, "fy": self.fy,
                "cx": self.cx, "cy": self.cy, "min_range_m": self.min_range_m, "max_range_m": self.max_range_m}


@dataclass(frozen=True)
class SpinningLidar:
    """A spinning multi-beam LiDAR (HDL-64E-like defaults: 64 beams from +2 to -24.8 deg, 360 deg azimuth)."""

    beams: int = 64
    azimuth_steps: int = 1800
    elevation_min_deg: float = -24.8
    elevation_max_deg: float = 2.0
    min_range_m: float = 2.5
    max_range_m: float = 100.0

    def as_dict(self) -> dict:
        return {"model": "spherical", "beams": self.beams, "azimuth_steps": self.azimuth_steps,
                "elevation_min_deg": self.elevation_min_deg, "elevation_max_deg": self.elevation_max_deg,
                "min_range_m": self.min_range_m, "max_range_m": self.max_range_m}


# Spinning LiDARs that ROS users drive with (vertical field of view and azimuth resolution at 10 Hz from the
# makers' data sheets): Velodyne VLP-16, HDL-32E, HDL-64E (KITTI) and a 128-beam Ouster OS1-128.
LIDAR_MODELS = {
    "vlp16": SpinningLidar(beams=16, azimuth_steps=1800, elevation_min_deg=-15.0, elevation_max_deg=15.0,
                           min_range_m=1.0, max_range_m=100.0),
    "hdl32": SpinningLidar(beams=32, azimuth_steps=2170, elevation_min_deg=-30.67, elevation_max_deg=10.67,
                           min_range_m=1.0, max_range_m=100.0),
    "hdl64": SpinningLidar(),
    "os128": SpinningLidar(beams=128, azimuth_steps=1024, elevation_min_deg=-22.5, elevation_max_deg=22.5,
                           min_range_m=0.8, max_range_m=120.0),
}


@dataclass(frozen=True)
class SensorEffects:
    """Noise and missing returns. Depth noise sigma(z) = a + b (z - z0)^2 metres (Kinect-like; LiDAR: a only)."""

    noise_a_m: float = 0.0012
    noise_b_per_m: float = 0.0019
    noise_z0_m: float = 0.4
    disparity_step: float = 2.85e-3  # depth step = disparity_step * z^2 m (1/8 px disparity, f b = 43.9 px m)
    range_step_m: float = 0.0        # LiDAR range quantisation
    dropout: float = 0.03            # random missing returns
    grazing_start_deg: float = 70.0  # incidence angle where grazing dropout starts ...
    grazing_full_deg: float = 85.0   # ... and where no return survives

    @classmethod
    def kinect(cls) -> "SensorEffects":
        return cls()

    @classmethod
    def lidar(cls) -> "SensorEffects":
        # HDL-64E: ~2 cm range accuracy, 2 mm range resolution; almost no grazing losses before 80 deg
        return cls(noise_a_m=0.02, noise_b_per_m=0.0, disparity_step=0.0, range_step_m=0.002, dropout=0.05,
                   grazing_start_deg=80.0, grazing_full_deg=89.0)


def _scene_effects(scene: Scene, effects: SensorEffects) -> SensorEffects:
    """``effects`` adjusted by the scene's sensor variation (none for scenes without one)."""
    variation = scene.params.get("sensor_variation")
    if not variation:
        return effects
    return replace(effects, noise_a_m=effects.noise_a_m * variation["noise_scale"],
                   noise_b_per_m=effects.noise_b_per_m * variation["noise_scale"], dropout=variation["dropout"],
                   disparity_step=effects.disparity_step * variation["step_scale"],
                   range_step_m=effects.range_step_m * variation["step_scale"],
                   grazing_start_deg=min(variation["grazing_start_deg"], effects.grazing_full_deg - 1.0))


@dataclass
class Fragment:
    """One simulated scan: points in the fragment frame and everything known about how they were taken.

    ``pose`` maps fragment-frame points into the scene frame. ``sensor_pose`` is the pose of the (first) sensor in
    the fragment frame (identity here: RGB-D fragments live in their first camera's frame, LiDAR scans in the
    sensor frame); ``sensor_trajectory`` (F, 4, 4) are all fused sensor poses in the fragment frame.
    """

    points: np.ndarray
    pose: np.ndarray
    sensor: PinholeCamera | SpinningLidar
    sensor_pose: np.ndarray = field(default_factory=lambda: np.eye(4))
    sensor_trajectory: np.ndarray | None = None
    name: str = ""

    def viewpoint_dict(self) -> dict:
        """The sensor model and pose as plain JSON values (the viewpoints.json entry of this fragment)."""
        return {**self.sensor.as_dict(), "pose": self.sensor_pose.tolist()}

    def viewpoint(self):
        """The svc.Viewpoint of this fragment."""
        from dpcr_ros.data.registration import viewpoint_from_dict

        return viewpoint_from_dict(self.viewpoint_dict())


def scan_rgbd(scene: Scene, camera_poses: np.ndarray, rng: np.random.Generator,
              camera: PinholeCamera = PinholeCamera(), effects: SensorEffects = SensorEffects.kinect(),
              resolution_m: float | None = 0.01, fusion: str = "tsdf") -> Fragment:
    """Fuse the depth frames taken at ``camera_poses`` (F, 4, 4; camera -> scene, optical frame) into one fragment
    in the frame of the first camera.

    ``fusion="tsdf"`` integrates the noisy depth images into a TSDF volume of ``resolution_m`` voxels and extracts
    its surface points, as 3DMatch built its fragments (50 Kinect frames, TSDF, ~6 mm): averaging over frames
    thins the noise and removes the disparity banding. ``fusion="points"`` keeps every back-projected depth pixel
    (voxelised at ``resolution_m`` when given): the raw per-frame sensor model.
    """
    if fusion not in ("tsdf", "points"):
        raise DpcrError(f"fusion must be 'tsdf' or 'points', got {fusion!r}")
    if fusion == "tsdf" and not resolution_m:
        raise DpcrError("TSDF fusion needs a voxel size (resolution_m > 0)")
    camera_poses = np.asarray(camera_poses, float).reshape(-1, 4, 4)
    us, vs = np.meshgrid(np.arange(camera.stride / 2, camera.width, camera.stride),
                         np.arange(camera.stride / 2, camera.height, camera.stride))
    rays_camera = np.stack([(us.ravel() - camera.cx) / camera.fx, (vs.ravel() - camera.cy) / camera.fy,
                            np.ones(us.size)], axis=1)  # z component 1: the hit distance is the depth
    first_inverse = invert_transform(camera_poses[0])
    trajectory = np.einsum("ij,kjl->kil", first_inverse, camera_poses)  # camera poses in the fragment frame
    fused, volume = [], None
    if fusion == "tsdf":
        import open3d as o3d

        volume = o3d.pipelines.integration.ScalableTSDFVolume(
            voxel_length=resolution_m, sdf_trunc=max(0.04, 4 * resolution_m),
            color_type=o3d.pipelines.integration.TSDFVolumeColorType.NoColor)
        intrinsic = o3d.camera.PinholeCameraIntrinsic(us.shape[1], us.shape[0], camera.fx / camera.stride,
                                                      camera.fy / camera.stride,
                                                      (camera.cx - camera.stride / 2) / camera.stride,
                                                      (camera.cy - camera.stride / 2) / camera.stride)
        blank = o3d.geometry.Image(np.zeros((*us.shape, 3), np.uint8))
    for pose, pose_in_fragment in zip(camera_poses, trajectory):
        directions = rays_camera @ pose[:3, :3].T
        depth, normals, dropout = scene.cast(pose[:3, 3], directions)
        keep = np.isfinite(depth) & (depth >= camera.min_range_m) & (depth <= camera.max_range_m)
        keep &= _survives(rng, directions, normals, dropout, effects)
        z = depth[keep]
        z = z + rng.normal(size=z.size) * (effects.noise_a_m + effects.noise_b_per_m * (z - effects.noise_z0_m) ** 2)
        if effects.disparity_step > 0:  # Kinect depth comes from quantised disparity: steps grow with z^2
            z = _quantise_disparity(z, effects.disparity_step)
        if volume is not None:
            image = np.zeros(us.size, np.float32)  # 0 = no return
            image[keep] = z
            rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
                blank, o3d.geometry.Image(image.reshape(us.shape)), depth_scale=1.0,
                depth_trunc=camera.max_range_m + 0.5, convert_rgb_to_intensity=False)
            volume.integrate(rgbd, intrinsic, invert_transform(pose_in_fragment))
        else:
            fused.append(transform_points(pose_in_fragment, rays_camera[keep] * z[:, None]))
    if volume is not None:
        points = np.asarray(volume.extract_point_cloud().points, dtype=np.float64)
    else:
        points = np.concatenate(fused) if fused else np.zeros((0, 3))
        if len(points) and resolution_m:
            points = voxel_downsample(points, resolution_m)
    if len(points) == 0:
        raise DpcrError("the simulated camera saw nothing (empty fragment): check the scene and poses")
    return Fragment(points=points, pose=camera_poses[0].copy(), sensor=camera, sensor_pose=np.eye(4),
                    sensor_trajectory=trajectory)


def _quantise_disparity(z: np.ndarray, step: float) -> np.ndarray:
    """Round depth to the Kinect's disparity levels: disparity ~ 1 / z in units where one level is ``step`` z^2."""
    levels = np.round(1.0 / (step * np.maximum(z, 1e-3)))
    return 1.0 / (step * np.maximum(levels, 1.0))


def _survives(rng, directions, normals, dropout, effects: SensorEffects) -> np.ndarray:
    """Which returns survive random, per-material and grazing-angle dropout."""
    unit = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    incidence = np.degrees(np.arccos(np.clip(np.abs(np.sum(unit * normals, axis=1)), 0.0, 1.0)))
    grazing = np.clip((incidence - effects.grazing_start_deg) / (effects.grazing_full_deg - effects.grazing_start_deg),
                      0.0, 1.0)
    survive = (1.0 - effects.dropout) * (1.0 - np.minimum(dropout, 1.0)) * (1.0 - grazing)
    return rng.random(len(directions)) < survive


def scan_lidar(scene: Scene, sensor_pose: np.ndarray, rng: np.random.Generator,
               lidar: SpinningLidar = SpinningLidar(), effects: SensorEffects = SensorEffects.lidar()) -> Fragment:
    """One 360 deg scan from ``sensor_pose`` (sensor -> scene), returned in the sensor frame."""
    elevations = np.radians(np.linspace(lidar.elevation_max_deg, lidar.elevation_min_deg, lidar.beams))
    elevations = elevations + rng.normal(scale=np.radians(0.02), size=lidar.beams)  # per-beam calibration error
    azimuths = np.linspace(-np.pi, np.pi, lidar.azimuth_steps, endpoint=False) + rng.uniform(0, 2 * np.pi
                                                                                            / lidar.azimuth_steps)
    elevation, azimuth = np.meshgrid(elevations, azimuths, indexing="ij")
    rays_sensor = np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                            np.sin(elevation)], axis=-1).reshape(-1, 3)
    sensor_pose = np.asarray(sensor_pose, float)
    distance, normals, dropout = scene.cast(sensor_pose[:3, 3], rays_sensor @ sensor_pose[:3, :3].T)
    keep = np.isfinite(distance) & (distance >= lidar.min_range_m) & (distance <= lidar.max_range_m)
    keep &= _survives(rng, rays_sensor @ sensor_pose[:3, :3].T, normals, dropout, effects)
    distance = distance[keep] + rng.normal(scale=effects.noise_a_m, size=int(keep.sum()))
    if effects.range_step_m > 0:
        distance = np.round(distance / effects.range_step_m) * effects.range_step_m
    points = rays_sensor[keep] * distance[:, None]
    if len(points) == 0:
        raise DpcrError("the simulated LiDAR saw nothing (empty scan): check the scene and pose")
    return Fragment(points=points, pose=sensor_pose.copy(), sensor=lidar, sensor_pose=np.eye(4),
                    sensor_trajectory=np.eye(4)[None])
