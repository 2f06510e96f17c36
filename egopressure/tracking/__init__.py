"""Head tracking: the head-mounted camera's pose from the active IR markers
(paper, supplementary "Details about Active IR Marker"): blob detection,
marker identification (Algorithm "Identify Marker"), PnP, slerp.

Entry point: `track_head(ir_frames, calibration, layout, frame_index, cfg) -> HeadTrack`.
"""

from egopressure.tracking.blobs import BlobDetection, detect_blobs
from egopressure.tracking.config import (BlobDetectionConfig, IdentificationConfig, InterpolationConfig, PoseConfig,
                                         TrackingConfig)
from egopressure.tracking.identify import MarkerIdentification, identify_markers
from egopressure.tracking.interpolate import interpolate_poses
from egopressure.tracking.marker_rules import MarkerRules, derive_marker_rules, marker_rules
from egopressure.tracking.pose import PoseEstimate, estimate_pose, solve_pnp
from egopressure.tracking.track import HeadTrack, TrackStatus, track_frame, track_head

__all__ = [
    "BlobDetection", "BlobDetectionConfig", "HeadTrack", "IdentificationConfig", "InterpolationConfig",
    "MarkerIdentification", "MarkerRules", "PoseConfig", "PoseEstimate", "TrackStatus", "TrackingConfig",
    "derive_marker_rules", "detect_blobs", "estimate_pose", "identify_markers", "interpolate_poses",
    "marker_rules", "solve_pnp", "track_frame", "track_head",
]
