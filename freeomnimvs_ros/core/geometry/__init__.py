"""Rig geometry: camera models, rig calibration, ERP grid and the spherical-sweep table."""

from .camera import CameraModel, DoubleSphereCamera, EquidistantCamera, OcamCamera
from .erp import InvDepthHypotheses, erp_lonlat, erp_pixel_of_ray, erp_rays, lonlat_to_ray, rig_to_ros
from .rig import (
    RigCalibration,
    RigCalibrationError,
    RigCamera,
    default_rig_path,
    load_rig,
    rig_from_dict,
    save_rig,
)
from .sweep import SweepGrid, build_sweep_grid, load_or_build_sweep_grid

__all__ = [
    "CameraModel", "DoubleSphereCamera", "EquidistantCamera", "OcamCamera", "InvDepthHypotheses", "erp_lonlat", "erp_pixel_of_ray",
    "erp_rays", "lonlat_to_ray", "rig_to_ros", "RigCalibration", "RigCalibrationError", "RigCamera",
    "default_rig_path", "load_rig", "rig_from_dict", "save_rig", "SweepGrid", "build_sweep_grid",
    "load_or_build_sweep_grid",
]
