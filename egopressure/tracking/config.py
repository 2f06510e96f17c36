"""Configuration of the head-tracking stage (IR blobs -> markers -> ego pose)."""

from __future__ import annotations

from pydantic import Field

from egopressure.configbase import ConfigBase


class BlobDetectionConfig(ConfigBase):
    """Finding the markers' light dots in an IR frame (`egopressure.tracking.blobs`)."""

    background_stride: int = Field(6, ge=1)
    """Pixel stride of the subsample on which the robust background level
    (median) and noise (1.4826 x MAD) of a frame are estimated."""
    threshold_sigma: float = Field(8.0, gt=0)
    """A marker pixel exceeds the background by at least this many noise
    standard deviations."""
    peak_fraction: float = Field(0.3, ge=0, lt=1)
    """... and by at least this fraction of (frame maximum - background): keeps
    the threshold above dim scene texture when the markers are bright."""
    min_area_px: int = Field(3, ge=1)
    """Smallest blob area in pixels (above the threshold); smaller ones are noise."""
    max_area_px: int = Field(400, ge=1)
    """Largest blob area in pixels; larger bright regions are scene, not an LED."""
    max_aspect_ratio: float = Field(2.0, ge=1)
    """Largest bounding-box aspect ratio (long side / short side); merged or
    smeared spots are rejected."""
    min_fill_ratio: float = Field(0.4, gt=0, le=1)
    """Smallest ratio of blob area to bounding-box area; rejects thin or
    ring-shaped components."""
    centroid_margin_px: int = Field(2, ge=0)
    """The intensity-weighted centroid also uses the pixels up to this far
    around a blob that exceed the background by `threshold_sigma` noise
    deviations (the spot's unsaturated wings)."""
    max_blobs: int = Field(32, ge=1)
    """At most this many blobs are kept per frame (the brightest by
    background-subtracted flux)."""


class IdentificationConfig(ConfigBase):
    """Labelling blobs as markers (`egopressure.tracking.identify`)."""

    min_markers: int = Field(4, ge=4)
    """Fewest identified markers for a frame to count as identified (PnP needs 4)."""
    verify_tolerance_px: float = Field(1.5, gt=0)
    """Largest distance (pixels, undistorted) of any labelled blob from its
    marker reprojected by the best rigid pose of the labelling (PnP, IPPE), or
    by a homography without intrinsics: the acceptance test of a labelling."""
    conspicuous_fraction: float = Field(0.5, gt=0, le=1)
    """A labelled blob whose residual exceeds this fraction of
    `verify_tolerance_px` must also be predicted within the tolerance by the
    pose of the other blobs (leave-one-out), else it is dropped: a spurious
    blob near a hidden marker's place can pull the fit towards itself."""
    search_tolerance_px: float = Field(4.0, gt=0)
    """Distance (pixels) within which a marker predicted by a 4-point hypothesis
    counts as found on a blob, before refinement."""
    max_rotation_defect: float = Field(0.15, gt=0)
    """With intrinsics: a hypothesis homography (plane -> normalised image) must
    be close to [r1 r2 t] of a rigid pose: |cos(h1, h2)| and |log(|h1|/|h2|)|
    both at most this."""
    basis_quadruples: int = Field(40, ge=1)
    """At most this many 4-marker subsets of the layout per stage of the
    escalating hypothesis search (a stage's subsets leave one fully visible for
    any k hidden markers); the last stage uses every convex subset."""
    unique_markers: int = Field(6, ge=4)
    """A labelling of fewer markers than this is only accepted once the search
    covered every rival that explains as many markers: with 4 or 5 points a
    wrong labelling can fit too."""
    max_hypotheses: int = Field(60000, ge=1)
    """Cap on the hypotheses of an escalation stage (blob quads x layout quads
    x 4); when it stops the search early, labellings of fewer than
    `unique_markers` markers are rejected."""
    ambiguity_ratio: float = Field(2.0, ge=1)
    """Of two labellings with as many markers, the better one wins only if the
    other's RMS residual is at least this many times larger; else the frame is
    ambiguous and rejected."""
    min_quad_shape: float = Field(0.02, ge=0)
    """4-subsets (of blobs or markers) whose smallest corner triangle is below
    this fraction of their squared longest side are too close to collinear to
    define a homography and are not used as hypotheses."""
    max_candidates: int = Field(14, ge=4)
    """At most this many blobs (the most confident) enter the hypothesis search."""
    max_refinements: int = Field(8, ge=1)
    """At most this many distinct top-scoring hypotheses per search stage are
    refined on their inliers and verified."""
    refine_slack: int = Field(2, ge=0)
    """Hypotheses predicting more than this many markers fewer than the best
    verified labelling are not refined (they cannot become an equal rival)."""


class PoseConfig(ConfigBase):
    """PnP on the identified markers (`egopressure.tracking.pose`)."""

    method: str = Field("ippe", pattern="^(ippe|iterative)$")
    """OpenCV PnP solver: 'ippe' (planar, both solutions compared) or 'iterative'."""
    refine: bool = True
    """Refine with cv2.solvePnPRefineLM on all identified markers."""
    max_reprojection_error_px: float = Field(1.0, gt=0)
    """A frame whose mean reprojection error exceeds this (pixels) is rejected
    (paper: 1 px filters frames with ambiguous marker recognition)."""


class InterpolationConfig(ConfigBase):
    """Filling frames without a tracked pose (`egopressure.tracking.interpolate`)."""

    enabled: bool = True
    """Fill rejected and missing frames between tracked ones by slerp (rotation)
    and linear interpolation (camera position)."""
    max_gap_frames: int = Field(30, ge=1)
    """Longest run of untracked frames that is filled; longer runs stay lost."""


class PredictionConfig(ConfigBase):
    """Marker identification from the previous frame's pose (`egopressure.tracking.track`): every
    marker is projected with that pose and takes the blob that is its mutual nearest within
    `tolerance_px`. The labelling is kept only when it includes every marker the previous frame
    used, and the pose of its PnP passes the reprojection gate with every marker within
    `IdentificationConfig.verify_tolerance_px`. Anything else goes to the full search, as does
    the first frame of each block of `block_frames`, so the result does not depend on how many
    threads share the frames."""

    enabled: bool = True
    """Try the previous frame's pose before the search (off: every frame is searched)."""
    tolerance_px: float = Field(6.0, gt=0)
    """How far (pixels) a blob may lie from its marker projected with the previous pose (head
    motion between two frames at 30 Hz)."""
    block_frames: int = Field(30, ge=1)
    """Frames are tracked in blocks of this many in order; each block starts with a full search."""


class TrackingConfig(ConfigBase):
    """Head tracking: the head-mounted camera's pose from the active IR markers."""

    blobs: BlobDetectionConfig = Field(default_factory=BlobDetectionConfig)
    """Blob detection in the IR frames."""
    identification: IdentificationConfig = Field(default_factory=IdentificationConfig)
    """Marker identification (the paper's algorithm and the verified search)."""
    pose: PoseConfig = Field(default_factory=PoseConfig)
    """PnP and the reprojection-error gate."""
    interpolation: InterpolationConfig = Field(default_factory=InterpolationConfig)
    """Slerp over frames without a tracked pose."""
    prediction: PredictionConfig = Field(default_factory=PredictionConfig)
    """Identification by the previous frame's pose, before the search."""
