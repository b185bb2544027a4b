"""The typed configuration of a PickScan run: one section per stage, every threshold with its default.

Load it from YAML with :func:`load_config`, override single values with ``section.key=value`` strings,
and save the resolved result beside every run's outputs with :func:`dump_config`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator


class Section(BaseModel):
    """Base of every configuration section: unknown keys are errors, values are immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)


class IngestParams(Section):
    """How a capture is read into the scan store."""

    chunk_frames: int = Field(32, ge=1, le=4096)
    """Frames per zarr chunk and per decoding batch; memory use grows with it (about 0.4 MB per frame at 192x256)."""

    fps: float | None = Field(None, gt=0)
    """Frame rate for layouts that do not record one (folders); Record3D captures carry their own."""

    intrinsics: tuple[float, float, float, float] | None = None
    """``(fx, fy, cx, cy)`` in pixels at the depth resolution, for posed folders without ``intrinsics.yaml``."""

    depth_scale: float | None = Field(None, gt=0)
    """Depth units per metre of 16-bit depth images in posed folders (default 1000: millimetres)."""

    imu: Path | None = None
    """IMU sidecar CSV; by default found beside a ``.r3d`` as ``<stem>.imu.csv`` or ``imu.csv``."""


#: The reference's pixel thresholds are for the 192x256 iPhone depth image; ours are fractions of the
#: image area so that they mean the same at any working resolution.
REFERENCE_IMAGE_AREA = 192 * 256


class ArmParams(Section):
    """Arm (hand and forearm) segmentation."""

    backend: Literal["appearance", "onnx", "gt"] = "appearance"
    """``appearance``: learned from the scan itself, no weights; ``onnx``: a user-supplied model; ``gt``: a synthetic
    scan's ground truth (ablations)."""

    onnx_model: Path | None = None
    """ONNX model for the ``onnx`` backend: input (1,3,h,w) float32 RGB in [0,1], output (1,1,h,w) or (1,2,h,w) arm scores."""

    onnx_threshold: float = Field(0.5, ge=0, le=1)
    """Probability above which an ONNX output pixel is arm."""

    gt_path: Path | None = None
    """Ground-truth store for the ``gt`` backend; by default ``gt.zarr`` beside the capture."""

    learn_s: float = Field(1.5, gt=0)
    """Seconds after the arm's entry whose moving, border-connected pixels teach the arm's colours."""

    later_fps: float = Field(1.0, ge=0)
    """Rate at which the rest of the capture is sampled for arm colours the first seconds did not show (a
    sleeve that enters the view after the hand); those regions' colours that are new to the scene, or that the
    first model already calls arm, join the arm's samples. 0 learns from the first seconds only (twice s0:
    arm IoU 0.12 without, 0.93 at 2 Hz)."""

    color_bins: int = Field(32, ge=4, le=64)
    """Bins per channel of the colour histograms of arm and scene."""

    log_odds: float = Field(1.5)
    """A moving pixel is arm when log P(colour | arm) - log P(colour | not arm) exceeds this."""

    min_area_fraction: float = Field(200 / REFERENCE_IMAGE_AREA, ge=0, lt=1)
    """Arm components smaller than this fraction of the image are dropped."""

    table_plane_m: float = Field(0.01, ge=0)
    """Pixels within this distance of the initial cloud's table plane are never arm, and their colours are left
    out of the scene's: only pixels off the initial scene are ever tested, and table the static phase never saw
    is off it, in the bare hand's colour on a wooden table (paper-1 s2, every 150th frame with an arm: arm IoU
    0.917 without, 0.950 with, the worst frame 0.30 against 0.81). 0 keeps them."""


class StaticParams(Section):
    """End of the static phase (the first frame with an arm)."""

    arm_area_fraction: float = Field(1000 / REFERENCE_IMAGE_AREA, gt=0, lt=1)
    """A frame has an arm when its arm mask covers more than this fraction of the image (reference: 1000 px at 192x256)."""

    bootstrap_s: float = Field(2.0, gt=0)
    """Seconds at the start assumed free of the arm, fused into the bootstrap cloud that finds the arm's entry."""

    min_consecutive: int = Field(3, ge=1)
    """The arm must be present in this many consecutive frames, so one noisy frame does not end the static phase."""

    guard_s: float = Field(0.5, ge=0)
    """The initial cloud fuses frames up to this long before the static phase's end: the arm's first sliver
    enters the view before its area passes the threshold, and must not become part of the scene."""


class PoseParams(Section):
    """Camera pose refinement against the initial scene."""

    refine: bool = True
    """Refine the device poses by point-to-plane ICP of static pixels against the initial cloud."""

    keyframe_interval_s: float = Field(0.25, gt=0)
    """Refine one frame per this many seconds and interpolate the correction between them (VIO drift is slow)."""

    max_correspondence_m: float = Field(0.015, gt=0)
    """ICP correspondence distance."""

    iterations: int = Field(8, ge=1)
    """ICP iterations per refined frame."""

    sample_points: int = Field(1500, ge=100)
    """Static points per frame used for ICP (random, seeded)."""

    smoothing_keyframes: int = Field(9, ge=1)
    """Running median of the keyframe corrections over this many keyframes (odd; 1 = none)."""


class OdometryParams(Section):
    """Camera poses by RGB-D odometry, for captures that have none (the ``camera`` step)."""

    rate_hz: float = Field(15.0, gt=0)
    """Odometry runs on frames about this far apart in time (every round(fps / rate_hz)-th frame, and the last);
    the frames in between are interpolated (slerp and linear). 15 Hz keeps steps small at hand-held speeds
    (a few cm, a few degrees) while running a quarter of the 60 fps frames."""

    method: Literal["hybrid", "point_to_plane"] = "point_to_plane"
    """Open3D's tensor RGB-D odometry cost: ``point_to_plane`` (depth only) or ``hybrid`` (depth and intensity).
    Open3D compares intensities at the nearest pixel, without interpolation, which limits hybrid to about half a
    pixel at 192x256 (tests/pickscan_tasks/test_odometry.py); on paper-1 seed 0's first 1200 frames
    (benchmarks/odometry.py, keyframes 0.8/0.1 m/10 deg) point-to-plane erred by 2.1 cm and 1.7 deg (median),
    hybrid by 4.4 cm and 2.2 deg, at half the speed."""

    iterations: tuple[int, int, int] = (10, 5, 3)
    """Gauss-Newton iterations per pyramid level, coarse to fine (Open3D's defaults)."""

    depth_max_m: float = Field(3.0, gt=0)
    """Depth beyond this is not used (Open3D's default; like the rest of the pipeline's 3 m truncation)."""

    max_correspondence_m: float = Field(0.07, gt=0)
    """Depth difference beyond which a pixel pair is not a correspondence (Open3D's ``depth_outlier_trunc``, default 0.07 m)."""

    huber_m: float = Field(0.05, gt=0)
    """Huber threshold of the depth residual (Open3D's ``depth_huber_delta``, default 0.05 m)."""

    min_fitness: float = Field(0.5, ge=0, le=1)
    """A step whose fraction of pixels with a correspondence is below this has failed and takes the prior."""

    max_deviation_m: float = Field(0.05, gt=0)
    """A step whose estimate is farther than this from the prior (gyroscope rotation, constant-velocity
    translation) is implausible at hand-held speeds and takes the prior."""

    max_deviation_deg: float = Field(5.0, gt=0)
    """A step whose rotation differs from the prior's by more than this takes the prior."""

    keyframe_fitness: float = Field(0.6, ge=0, le=1)
    """A frame becomes the new keyframe when its overlap (fitness) with the current keyframe drops below this.
    Fewer keyframes drift less (each hand-over adds the error of one step); measured on paper-1 seed 0's first
    1200 frames (benchmarks/odometry.py): 0.8 / 0.1 m / 10 deg -> 2.1 cm, 1.7 deg median error; 0.6 / 0.2 m /
    20 deg -> 1.1 cm, 0.76 deg; 0.4 / 0.4 m / 40 deg -> 2.3 cm, 2.7 deg (too little overlap left)."""

    keyframe_max_m: float = Field(0.20, gt=0)
    """... or when it is farther than this from the keyframe."""

    keyframe_max_deg: float = Field(20.0, gt=0)
    """... or turned by more than this from the keyframe."""

    gravity_window_s: float = Field(0.5, gt=0)
    """The world's up direction is the mean accelerometer reading over this long at the start (with an IMU)."""


class InitialCloudParams(Section):
    """The initial (static-phase) point cloud and its distance structure."""

    def frame_stride(self, fps: float) -> int:
        """Fuse every this-many-th static frame."""
        return max(1, int(round(fps / self.fuse_fps)))

    voxel_m: float = Field(0.01, gt=0)
    """Voxel size of the fused cloud and of the distance grid (reference: 0.01 m)."""

    fuse_fps: float = Field(20.0, gt=0)
    """Static frames are fused at about this rate (every round(fps / fuse_fps)-th frame, at least every frame)."""

    depth_trunc_m: float = Field(3.0, gt=0)
    """Points farther than this from the camera are not fused (reference: Open3D's default 3 m)."""

    min_views: int = Field(2, ge=1)
    """A voxel enters the cloud only if this many fused frames saw it (removes flying pixels and noise)."""

    min_confidence: int = Field(1, ge=0, le=2)
    """Pixels with a lower depth confidence (0 low, 1 medium, 2 high) are not fused; ignored without confidence."""

    grid_margin_m: float = Field(0.15, gt=0)
    """The distance grid extends this far beyond the cloud; distances of points farther out are upper bounds."""

    max_grid_cells: int = Field(40_000_000, ge=1_000_000)
    """Largest distance grid (cells); a larger scene gets coarser cells (about 4 bytes per cell, plus 12 while building)."""


class MovingParams(Section):
    """Per-pixel distance to the initial cloud (the moving mask is that distance above a threshold)."""

    rho_m: float = Field(0.02, gt=0)
    """A pixel is moving when its 3D point is at least this far from the initial cloud (reference: 0.02 m)."""

    depth_trunc_m: float = Field(3.0, gt=0)
    """Pixels deeper than this have no point (and are not moving)."""


class CandidateParams(Section):
    """Candidate object mask per frame: moving minus arm, split into blobs, the blob nearest the fingertips."""

    min_blob_fraction: float = Field(100 / REFERENCE_IMAGE_AREA, ge=0, lt=1)
    """Blobs smaller than this fraction of the image are dropped (reference: 100 px at 192x256)."""

    connectivity: Literal[4, 8] = 4
    """Pixel connectivity of blobs (reference: 4)."""

    fingertip_band: float = Field(0.10, gt=0, le=1)
    """Fingertips = the arm mask's rows in the top this-fraction of its vertical extent."""

    arm_dilation_px: int = Field(3, ge=0)
    """The arm mask's body is dilated by this many pixels before it is removed (specks of arm colour on a held
    object take no band, :func:`~pickscan_tasks.masks.arm_margin`): its fringe of mixed and flying pixels
    otherwise forms small blobs at the fingertips that keep an interaction open while the hand travels
    (reference: no dilation)."""

    max_fingertip_distance_m: float = Field(0.10, gt=0)
    """The chosen blob's median distance to the fingertips must be at most this; otherwise the frame has no
    candidate (the d_object signal still records the nearest blob's distance)."""

    table_plane_m: float = Field(0.01, ge=0)
    """Pixels within this distance of the initial cloud's dominant plane (the table) are never candidates:
    parts of the table the static phase did not see count as moving, and beside the hand such a patch won
    the blob choice (clutter s0: the best frame of the mug was the table). 0 keeps them."""

    depth_edge_m: float = Field(0.03, gt=0)
    """Neighbouring pixels whose 3D points are farther apart than this are not connected: a held object and the
    wall behind it are one region in the image but not in space (and flying pixels at edges are dropped)."""

    grow_px: int = Field(3, ge=0)
    """The chosen blob grows by up to this many pixels into off-scene (or depth-less), non-arm, non-table pixels
    that continue its surface: its outline, its depth holes and the band the arm's dilation took. Best-frame
    IoU on 7 objects of paper-1, clutter and lego-grid s0: 0.660 without, 0.805 / 0.847 / 0.857 with 2 / 3 / 4
    pixels (1 cm gap). 0 turns it off."""

    grow_gap_m: float = Field(0.01, gt=0)
    """A pixel joins by growth when its 3D point is within this of an adjacent blob pixel's (or has no depth);
    2 and 4 cm gave 0.836 and 0.835 at 3 pixels."""


class InteractionParams(Section):
    """Interaction periods from the two fingertip distance signals."""

    median_kernel: int = Field(11, ge=1)
    """Length (frames, odd) of the NaN-aware median filter of both signals (reference: 11)."""

    @field_validator("median_kernel")
    @classmethod
    def _odd(cls, value: int) -> int:
        if value % 2 == 0:
            raise ValueError("must be odd")
        return value

    hysteresis_m: float = Field(0.005, ge=0)
    """An interaction opens when d_static - d_object rises above +this and closes when it falls below -this."""

    min_duration_s: float = Field(100 / 60, ge=0)
    """Shorter interactions are dropped (reference: more than 100 frames at 60 fps)."""

    merge_gap_s: float = Field(1.5, ge=0)
    """Interactions separated by a gap shorter than this are one: putting an object down and grasping the
    next takes longer (the hand travels between them), while a hand that hides the held object from the
    camera for a moment can make δ dip below the band, and one that leaves the view for a moment closes the
    interaction (``hand_absent_s``). Measured gaps on the twelve benchmark scans: within one handling up to
    1.25 s (paper-3 s1's tuna can, the arm at the image border for 70 frames), between two handlings from 2.25 s
    (paper-3 s1, where the pudding box's end is found late); 1.0 s split paper-3 s1's tuna can in two."""

    hand_absent_s: float = Field(0.5, gt=0)
    """An interaction ends when no arm is seen for this long (the hand left the view after putting the object
    down; the research code had no rule and merged the next interaction into this one)."""

    start_after_last_close: bool = True
    """An interaction starts right after the last sample that said "closed" before it opened, not at the sample
    that opened it. A held object the hand hides leaves no candidate, so the samples between the grasp and the
    object's first sight say neither open nor closed (lego-grid s0: a brick under the fingers opened 333 frames
    after its true contact, temporal IoU 0.35). False: the reference's state machine."""


class BestFrameParams(Section):
    """The best frame of each interaction, among its stable frames (consecutive-frame IoU above a threshold)."""

    iou_threshold: float = Field(0.75, ge=0, le=1)
    """Consecutive candidate masks with IoU above this are stable (reference: 0.75)."""

    rule: Literal["longest_run", "sized_run", "largest_stable"] = "sized_run"
    """How the stable frames are ranked (each choice is then tested for having moved: ``min_vacated_frames``).
    ``longest_run`` (the reference): the highest-IoU frame of each stable run, longest run first.
    ``sized_run``: the same, runs ranked by their number of pairs times the square root of their median mask
    area, so that a small stable piece (of the object, or a hand fragment) does not outlast the whole object.
    ``largest_stable``: every stable frame, largest candidate mask first; it avoids the grasp, when the fingers
    still cover the object, but ranks first any large wrong blob that stays put (a wall patch beside the hand).
    Best-frame IoU with the true mask over the 22 interactions of paper-1 s0/s1/s2, paper-2 s1, paper-3 s2,
    twice, clutter and lego-grid s0, with the moving test: ``sized_run`` mean 0.913, min 0.75;
    ``longest_run`` 0.852 without the test (tuna 0.00: a hand fragment, sugar box 0.20: a 263-px piece)."""

    min_vacated_frames: int = Field(2, ge=0)
    """A handled object moves: the best frame is the first of the ranked choices (at most five tried) whose
    candidate at least this many of the interaction's frames, sampled 15 times a second up to 2 s past its end,
    see through (most of its points: it left the place it had there). An interaction with no such choice is
    the hand passing by objects at rest and is dropped (paper-1 s2: the mustard bottle, put down at the image
    border, "handled" by the retreating hand, 0 frames of 34; the true interactions of eight scans 3 of 36 to
    219 of 299). It also passes over a wall patch that stays put beside the hand (paper-1 s1). 0: no test."""


class EvaluationParams(Section):
    """Scoring a run against ground truth (``pickscan eval``); no processing step reads it."""

    min_mask_iou: float = Field(0.5, gt=0, le=1)
    """A detection matches a true object when their mask IoU, averaged over the frames where either is non-empty,
    is at least this (issue 7: 0.5, the usual detection threshold)."""

    min_temporal_iou: float = Field(0.5, gt=0, le=1)
    """A detected interaction matches a true one when their temporal IoU is at least this (the discovery
    benchmark's threshold, 0.5)."""


class TrackingParams(Section):
    """Mask tracking of every interaction's object through the whole video (weight-free, geometric)."""

    backend: Literal["geometric"] = "geometric"
    """``geometric``: depth, camera poses and rigidity (no weights). Learned trackers plug in behind
    ``pickscan_tasks.tracking.MaskTracker``."""

    model_voxel_m: float = Field(0.004, gt=0)
    """Voxel of the object's point model (about the depth pixel footprint at 0.8 m on the iPhone's 192x256 depth)."""

    model_min_views: int = Field(2, ge=1)
    """A voxel joins the model once this many observations fell in it (the seed frame counts for all)."""

    icp_iterations: int = Field(10, ge=1)
    """Gauss-Newton steps of the frame-to-frame ICP."""

    icp_points: int = Field(600, ge=20)
    """Visible model points used by ICP per frame (random subset; the speed/accuracy trade-off)."""

    icp_gate_m: float = Field(0.03, gt=0)
    """ICP pairs farther apart than this are outliers (a held object moves about 1.5 cm per frame at 0.4 m/s, 30 fps)."""

    icp_point_weight: float = Field(0.3, ge=0)
    """With ``icp_method=point_to_plane``: the weight of its point-to-point residual beside the point-to-plane one
    (which alone slides along flat and cylindrical faces)."""

    icp_method: Literal["point_to_plane", "colored"] = "point_to_plane"
    """``point_to_plane``: the tracker's own depth-only ICP (point-to-plane and point-to-point). ``colored``:
    Open3D's coloured ICP (point-to-plane plus the intensity's gradient), whose texture holds a turn about a
    symmetry axis that the depth does not see (paper-1 s0's mustard bottle: median rotation error 110 -> 10.5
    deg, its reconstruction's chamfer 1.16 -> 0.70 cm) but which has no point-to-point term: a flat face of one
    colour slides off in its own plane (the tracker tests' slab is lost). Not the default; the tracker's own ICP
    takes a photometric residual beside its point-to-point one (``icp_photometric_weight``)."""

    icp_lambda_geometric: float = Field(0.968, ge=0, le=1)
    """With ``icp_method=colored``: the weight of the geometric residual against the photometric one (Open3D's
    default)."""

    icp_photometric_weight: float = Field(0.0, ge=0)
    """With ``icp_method=point_to_plane``: the weight of a photometric residual (the model points' mean colours
    against the frame's intensity where they project) beside the geometric ones, in metres^2 per intensity^2
    (intensity in [0, 1]); 0 leaves it out. With 0.01: paper-1 s0's mustard bottle's median rotation error 111 ->
    7.9 deg and its reconstruction's chamfer 1.16 -> 0.40 cm; over the twelve scans' objects the share of in-hand
    poses within 1 cm and 5 deg 0.024 -> 0.046, the masks unchanged (interaction IoU 0.7982 -> 0.7975 beside the
    place colour gate, ``place_colour_fraction``). Not the default: wrong-object frames 199 -> 219 (lego-grid s0's
    white brick 8 -> 30), and the tracker tests' slab lifts 16.1 instead of 15 cm."""

    icp_photometric_huber: float = Field(0.05, gt=0)
    """The photometric residual's Huber threshold (intensity in [0, 1])."""

    icp_intensity_blur_px: float = Field(1.0, ge=0)
    """The frame's intensity is smoothed by a Gaussian this wide (pixels) before its gradient is taken."""

    min_facing_cos: float = Field(0.2, ge=0, lt=1)
    """ICP targets must face the camera at more than this cosine (flying pixels at depth edges do not)."""

    icp_target_candidate: bool = True
    """During the interaction ICP aligns to the frame's candidate mask where it meets the predicted region."""

    min_inliers: int = Field(30, ge=3)
    """ICP with fewer matched model points than this fails (the frame's pose is unknown)."""

    min_inlier_fraction: float = Field(0.2, ge=0, le=1)
    """ICP with fewer matched points than this fraction of the visible model points fails."""

    max_step_m: float = Field(0.05, gt=0)
    """ICP results moving the object more than this from the prediction between frames are rejected..."""

    max_step_deg: float = Field(20.0, gt=0)
    """...or rotating it more than this (degrees; a hand turns an object by at most about 4 degrees per frame at 30 fps)."""

    candidate_agreement: float = Field(0.5, ge=0, le=1)
    """In an interaction frame the tracked mask joins the candidate mask when it covers this fraction of it."""

    candidate_colour_fraction: float = Field(0.1, ge=0, le=1)
    """A frame's candidate mask (the moving blob at the fingertips) is this object's only when at least this
    fraction of its pixels off the arm are of the object's colour (the colour model learnt at the best frame);
    else the tracker sees no candidate there (0: every candidate is taken). The hand can reach past another
    object moved earlier, which is then the blob at its fingertips: paper-1 s2's brick, detected 108 frames
    before its lift, was fitted onto the mustard bottle beside it (215 wrong-object frames, 2900 of a 3860-pixel
    mask on the bottle; 87 with the gate, on the red mug). On the twelve developer scans, of every third
    interaction frame, candidates lying mostly on another object had at most 0.1 of their pixels of the
    tracked object's colour in 61 of 65 frames, candidates lying mostly on the object itself in 29 of about
    5300. The tracker's ICP keeps every candidate (its targets are the candidate's pixels near the predicted
    silhouette only, and a candidate mostly of unsegmented arm still holds the object's few)."""

    search_margin_px: int = Field(12, ge=0)
    """Pixels around the rendered silhouette searched for the object (the motion from the prediction)."""

    arm_dilation_px: int = Field(2, ge=0)
    """The arm mask's body grows by this many pixels before it is excluded (its fringe of mixed pixels; specks
    of arm colour on the object take no band, :func:`~pickscan_tasks.masks.arm_margin`)."""

    extend_s: float = Field(10.0, ge=0)
    """The in-hand track goes on for up to this many seconds beyond the detected interaction, in both
    directions, for as long as ICP keeps finding the object off the initial scene: the detected span can start
    after the lift and end before the put-down (paper-1 s0's brick: 52 frames late, 145 frames early), and
    the resting places are searched around where the track ends. Backwards it stops where the object meets its
    initial place (no longer off the scene); forwards where it comes to rest (``still_s``). 0: no extension."""

    still_s: float = Field(0.5, gt=0)
    """The extension stops once the object has moved less than ``still_m`` and turned less than ``still_deg``
    over this many seconds: it rests (a hand holding it still still turns it: paper-1 s0's brick)."""

    still_m: float = Field(0.003, gt=0)
    """Metres; see ``still_s`` (the depth noise of a tracked pose is about a millimetre)."""

    still_deg: float = Field(2.0, gt=0)
    """Degrees; see ``still_s``."""

    centre_frames: int = Field(5, ge=1)
    """Frames of candidate points that locate the object at its interaction's start (and end)."""

    place_window_s: float = Field(60.0, gt=0)
    """Seconds before the interaction (and after it) whose points near the object show where it rests. Long
    enough to hold the views of the whole rest (the camera circles the table; twice s0: the mug's resting
    IoU 0.45 -> 0.70 from 2 s to 15 s, the sides seen only early on were missing; 15 -> 60 s at 3 frames/s:
    visible IoU mug 0.60 -> 0.62, brick 0.66 -> 0.70, at less CPU than 15 s at 10 frames/s)."""

    place_guard_s: float = Field(0.3, ge=0)
    """Those windows stop this long before the interaction starts (and begin this long after it ends): the
    detected span can start late and end early by a few frames."""

    place_fps: float = Field(3.0, gt=0)
    """Frames per second sampled in those windows (the camera moves slowly: neighbouring frames repeat the views)."""

    place_margin_m: float = Field(0.03, ge=0)
    """A resting place holds points within the model's radius plus this of the object's centre."""

    place_search_m: float = Field(0.15, ge=0)
    """The resting places are searched this much farther out than the model's radius (plus ``place_margin_m``)
    from where the track or the candidates leave the object: a track that fails in the hand before the span's
    ends leaves it lifted or carried some centimetres from its place (paper-1 s0's brick: 7-13 cm). Only
    points that vanish with the interaction (before it) or arrive with it (after it) qualify, so the wider
    search does not take in neighbours."""

    place_table_m: float = Field(0.015, ge=0)
    """Resting places hold no points within this of the table's plane (the initial cloud's ``table_plane``): an
    object stands on the table, and the table around it is seen through now and then at grazing angles (paper-1
    s0: 555 table points "vanished" with the brick, linked to it). At 1 cm a ring of table voxels 1.0-1.3 cm
    above the plane stayed round paper-3 s0's pudding box and its masks took in the table (resting IoU 0.51;
    0.95 at 1.5 cm)."""

    arrive_s: float = Field(4.0, gt=0)
    """The place after the interaction is made of points that no frame sees empty (through them) later than
    this many seconds after the track's end before they are first seen on (the put-down; the detected end can
    be seconds early or late: paper-1 s0's brick 2.4 s early, its mug 2.8 s late, and the next object was
    lifted 6 s after the mug's detected end) and never seen before the interaction: not an object put down
    later beside it, nor one resting there already."""

    stay_fraction: float = Field(0.5, ge=0, le=1)
    """A point of the place before the interaction is back after it when it is on in at least this fraction of
    the window's frames that see onto or through it (see ``return_fraction``)."""

    return_fraction: float = Field(0.5, ge=0, le=1)
    """The object was put back where it stood when this fraction of its place before the interaction is seen on
    again after it (each point in ``stay_fraction`` of its views); the place after is then that place."""

    place_colour_fraction: float = Field(0.3, ge=0, le=1)
    """Of the pieces of the place after the interaction only those with at least this share of points of the
    object's colour compete (if any has): the next object lifted soon after the track ends also arrived
    (paper-1 s1's mug with ``icp_photometric_weight=0.01``: the mustard bottle, share 0.0, against the mug's
    piece, 0.997). Lego-grid s0's white brick's visible IoU 0.576 -> 0.884; the other objects unchanged."""

    arrive_search_m: float = Field(0.4, ge=0)
    """The place after the interaction is searched this much farther out than the model's radius: only points
    that arrive with the put-down qualify, and the hand can carry the object a long way after a track lost in
    the hand or an early detected end (paper-1 s0's brick: 0.15 finds 63 of its ~250 points, 0.5 all)."""

    place_voxel_m: float = Field(0.006, gt=0)
    """Voxel of a resting place's points (noise of 2-3 mm spreads a surface over neighbouring voxels)."""

    place_min_views: int = Field(3, ge=1)
    """A resting place's voxel must be seen in this many sampled frames (the moving hand is not)."""

    place_link_m: float = Field(0.015, gt=0)
    """A resting place keeps only one piece (:attr:`place_piece_fraction`) of points linked by neighbours closer than this (2.5
    place voxels; twice s0: the top of the brick next to the mug, seen through where the camera pose is off,
    fell in the mug's place)."""

    place_piece_fraction: float = Field(0.5, ge=0, le=1)
    """Of the pieces of the place before the interaction, those with at least this fraction of the largest
    one's points compete, and the one nearest to where the object's track starts wins: a neighbour beside it
    can be larger (paper-1 s0: the cracker box, 448 points, beside the brick, 391). The place after keeps its
    largest piece (the track can end in the hand, still for a few seconds)."""

    vanish_margin_m: float = Field(0.02, gt=0)
    """During the interaction the depth must lie this far behind a point of the place before for it to be seen through."""

    height_cap_fraction: float = Field(0.3, ge=0)
    """``moving.rho_m`` (as the tracker's off-scene distance), ``vanish_margin_m`` and ``place_table_m`` are
    capped at this fraction of the object's size (the middle principal extent of its model once the
    interaction is tracked, at least 5 mm): a small object is low. Lego-grid s0's bricks (2x4 and 2x2, 24 mm
    tall, middle extents 31-32 mm: caps 9.3 and 9.7 mm) rest mostly within 2 cm of the table and the initial cloud, and
    lifted, their places are seen through by less than 2 cm; objects of 67 mm and more keep the thresholds
    (the foam brick's 66 mm, the mug's 101). 0 disables."""

    vanish_min_frames: int = Field(2, ge=1)
    """A point of the place before is the object's when this many sampled interaction frames see through it."""

    vanish_fraction: float = Field(0.8, ge=0, le=1)
    """...and in at least this fraction of the frames that see through or onto it from the first frame that
    sees through it on (a point of the table is seen through now and then, an empty place stays empty; twice
    s0: the neighbouring brick's points fell in the mug's place at 0.2 of all frames; clutter s0: the soup can
    beside the brick, seen through at grazing angles, at about 0.6, the brick's place at 1.0). 0.5 until
    2026-12-20; 0.8 and 0.7 measured on the twelve scans' tracks, 0.8 the better by a little."""

    flicker_fraction: float = Field(0.2, ge=0, le=1)
    """A point of the place before the interaction that the frames before it see through in more than this
    fraction of their views is a neighbour's outline, not the object (clutter s0: the cracker box and soup
    can beside the brick "vanished" with it)."""

    settle_s: float = Field(3.0, ge=0)
    """A point of the place before the interaction that was seen empty first and then on (an object put down
    in the window) belongs to the place only when it has stood there this long before the window ends; the
    hand reaching for the object stands at its place for a second or so (clutter s0's brick)."""

    place_match_m: float = Field(0.015, gt=0)
    """The tracked pose at the interaction's start (end) holds before (after) it when the resting place's
    points lie this close to the model placed there..."""

    place_match_fraction: float = Field(0.5, ge=0, le=1)
    """...for at least this fraction of them; otherwise the rest pose is unknown (NaN)."""

    grow_dilation_px: int = Field(3, ge=0)
    """Candidate-mask pixels this close to the silhouette add points to the model during the interaction."""

    grow_adjacency_m: float = Field(0.015, gt=0)
    """...and within this distance of the model: the surface grows gradually as new sides turn into view."""

    rebuild_every: int = Field(5, ge=1)
    """Frames between model refreshes while it grows."""

    surface_tolerance_m: float = Field(0.01, gt=0)
    """A pixel is the object's when its 3D point is this close to the model (depth noise 2 mm + 0.5 %, voxel 4 mm)."""

    region_dilation_px: int = Field(2, ge=0)
    """Pixels this close to the rendered silhouette may join the mask."""

    presence_fraction: float = Field(0.3, ge=0, le=1)
    """The object is absent (empty mask) when its surface pixels are fewer than this fraction of surface plus
    seen-through pixels (depth behind the rendered surface)."""

    small_place_presence_fraction: float = Field(0.5, ge=0, le=1)
    """A small object's resting place (its heights capped, ``height_cap_fraction``) is asked ``presence_fraction``
    times 2 cm over the cap, up to this: the surface test's tolerance reaches the surfaces around it (lego-grid
    s0's bricks: 30-40 px of the neighbours' tops against 70-90 seen through, in the place of the white brick
    taken away; 141 wrong-object frames at 0.3, 8 at 0.5)."""

    min_mask_px: int = Field(15, ge=1)
    """Masks with fewer surface pixels are empty (a sliver at the image border or behind the hand)."""

    colour_bins: int = Field(32, ge=4, le=64)
    """Chroma levels of the object's colour model (as the arm's, ``arm.color_bins``)."""

    colour_gap_px: int = Field(3, ge=1)
    """The colour model's surroundings start this many pixels outside the best frame's mask (the mixed
    outline belongs to neither side)..."""

    colour_surround_px: int = Field(12, ge=2)
    """...and end this far out (the table, the wall and the neighbours an object is seen against)."""

    colour_ring_px: int = Field(12, ge=0)
    """Each frame's mask grows by at most this many pixels into object-coloured pixels: its outline, the
    parts near the table and the pixels without depth (0 turns the growth off). Twice s0: the brick's dark
    faces lose most of their depth; brick visible IoU 0.70 / 0.77 / 0.80 at 4 / 8 / 12 px, the mug's
    0.620 / 0.624 / 0.624, no wrong-object frame (the mug and the brick are both dark red)."""

    colour_front_m: float = Field(0.05, gt=0)
    """The growth never takes pixels more than this many metres nearer than the mask's nearest (its 5th depth
    percentile), beyond ``colour_front_bleed_px`` of it: what stands in front (paper-1 s0: the red mug
    carried 50 cm in front of the resting red brick took 36 of the brick's frames)."""

    colour_front_bleed_px: int = Field(3, ge=0)
    """Within this many pixels of the mask the growth takes object-coloured pixels whatever their depth: at
    an occluder's edge the depth bleeds over the object's outline."""

    colour_min_log_odds: float = Field(0.0)
    """A pixel joins when its colour's log-odds, object vs surroundings, exceed this: more likely the object's
    (twice s0: the visible IoU of the mug 0.46 -> 0.55 and of the brick 0.42 -> 0.66 with 0.5 on masks
    tracked from depth; with everything else in place, the mug's (both handlings) interaction IoU 0.833 /
    0.859 / 0.860 at 0.5 / 0.25 / 0.0, the brick's 0.836 at each)."""

    held_reach_px: int = Field(3, ge=0)
    """In an interaction frame without pose and candidate the mask is the object-coloured pixels off the
    initial scene in pieces that come this close to the arm (the object in the hand; twice s0: 0.42 mean
    IoU on the mug's frames that were empty)."""

    held_beside_fraction: float = Field(0.5, gt=0, le=1)
    """A held piece (:attr:`held_reach_px`) of which at least this fraction of pixels lies on the surface of
    what rests beside the object (put down off the initial scene by earlier interactions, still there when
    this one starts and staying through it) is that neighbour, not the object: the hand reaching past it to
    lift the object, or holding the object beside it (paper-1 s2's foam brick, lifted from beside the mug put
    down there earlier, both dark red). 1 keeps only pieces entirely on it out."""

    held_depth_m: float = Field(0.25, gt=0)
    """Held pieces and the candidate's pixels in an interaction frame lie within this many metres in depth of
    the hand's median depth (its fingertip rows): the background is off the initial scene too where the static
    phase never saw it, and object-coloured walls joined the hand's piece (paper-2 s1's sugar box: 12716
    background pixels a frame in its masks; interaction IoU 0.086 -> 0.327, its tomato can 0.343 -> 0.778),
    and candidate blobs took in the wall (paper-1 s1's mustard bottle: 3165 background pixels a frame in its
    candidates; 0.610 -> 0.814). 0.15 cut twice s0's brick (0.860 -> 0.803)."""

    hand_band: float = Field(0.5, gt=0, le=1)
    """Held pieces touch the hand: the arm's rows in the top this-fraction of its vertical extent (the arm
    enters from the image's bottom edge, as for the candidates' fingertips; twice s0: the forearm passed
    next to the resting brick, whose colour is close to the mug's)."""

    hand_arm_log_odds: float = Field(0.5)
    """The arm mask misses the hand's shaded fingers beside a held object, and every part of an interaction
    frame's mask (depth, candidate, colour growth) took them in (clutter s0's mug: 231 hand pixels a frame
    against its own 698). Pixels within ``hand_reach_px`` of the arm mask that the arm step's colour model
    (``arm/colour_log_odds``, ``appearance`` backend) scores above this and whose colour is more the hand's
    than the object's (``hand_log_odds``) are the hand and never the object's. Measured on the benchmark's
    discovery outputs, interaction IoU off / 0.5 / 1.0: clutter s0's mug 0.584 / 0.704 / 0.645 and brick
    0.724 / 0.797 / 0.731, paper-1 s0's mug 0.795 / 0.766 / 0.795 (its own lit side is arm-coloured) and
    brick 0.793 / 0.794 / 0.794. Without that colour model (``gt``, ``onnx`` backends) nothing is removed."""

    hand_log_odds: float = Field(0.0)
    """...and whose log-odds hand vs object exceed this: the hand's colours sampled from the arm mask near the
    candidates over the interaction, the object's from the seed mask's pixels that are not arm-coloured (the
    seed is a candidate mask: clutter s0's mug seed held 223 hand pixels of 1153)."""

    hand_frames: int = Field(16, ge=1)
    """Frames spread over the interaction whose arm pixels near the candidate sample the hand's colours."""

    hand_reach_px: int = Field(12, ge=0)
    """The hand's pixels are looked for within this many pixels of the arm mask (square kernel; skin-coloured
    things elsewhere stay)."""

    moved_fraction: float = Field(0.5, ge=0)
    """A frame's mask is of a moved object (in the hand, or put down elsewhere) when at least this fraction of its
    pixels is off the initial scene (moved, or without depth). Then the mask is closed (``close_px``), and in the
    frames tracked in the hand the colour growth takes no pixel of the initial scene farther than
    ``colour_front_bleed_px`` from the mask (paper-2 s0: the sugar box resting beside the tomato can in the
    hand; not once it is put down: a low object's pixels near the table are within ``moving.rho_m`` of the
    scene). Above 1: never."""

    close_px: int = Field(2, ge=0)
    """A moved object's mask (``moved_fraction``) is closed by a square of side 2 * this + 1 (0: not closed), the
    closing adding only pixels off the initial scene. The mask is pieced together (the model's surface, the
    candidate, the colour growth, less the hand and the arm's specks on the object) and keeps slits and pin
    holes between its pieces."""

    fill_dropouts: bool = True
    """A pixel that a frame's mask lacks but the masks of the frames before and after both hold joins it (a piece
    lost for one frame: a fit or a candidate missed, the growth stopped)."""

    held_margin_s: float = Field(10.0, ge=0)
    """Within this many seconds outside the detected interaction, a frame whose resting place is seen through
    takes the held pieces too, between the last frame that sees the object in its place before the
    interaction and the first that sees it in its place after: the detected span can start late and end
    early, and the object is in the hand until it is put down (paper-1 s0: the brick, detected end 4897, back
    in view in the hand at 4900 and put down about 5020; interaction IoU 0.792 -> 0.855). Before it left its place,
    or once it is back, a hand may hold another object of its colour (twice s0: the brick and the mug are
    both dark red: with no bound at all, 2bdc032 gave 10 wrong-object frames; with these ends, none)."""

    nms_stride: int = Field(10, ge=1)
    """Containment is measured on every this-many-th frame (reference: 10)."""

    nms_threshold: float = Field(0.6, ge=0, le=1)
    """Objects whose containment exceeds this are duplicates (reference: 0.6)."""

    nms_min_frames: int = Field(3, ge=1)
    """Containment needs at least this many sampled frames where both masks are non-empty; otherwise it is unknown."""


class ReconstructionParams(Section):
    """Per-object 3D reconstruction: frame selection, masked RGB-D, frame-to-model ICP, pose graph, TSDF fusion."""

    interaction_stride: int = Field(2, ge=1)
    """Every this-many-th frame of the object's span (first to last handled frame) is tracked and fused; 2 halves the
    cost at 60 fps and neighbouring frames add almost no new view (our choice, measured on the benchmark)."""

    rest_stride: int = Field(15, ge=1)
    """Frames outside the span where the object rests are taken every this many frames; the camera moves while
    the object stands still, so they add views of it (the research code fuses only the interaction)."""

    max_rest_frames: int = Field(40, ge=0)
    """At most this many resting frames per object (evenly spread over the candidates), bounding the cost."""

    min_mask_fraction: float = Field(100 / REFERENCE_IMAGE_AREA, ge=0, lt=1)
    """A frame whose fusable object mask covers less than this fraction of the image is skipped (100 px at
    192x256, the candidate blob minimum of discovery)."""

    mask_erosion_px: int = Field(1, ge=0)
    """The object mask is eroded by this many pixels: its rim holds mixed depth of object and background."""

    arm_dilation_px: int = Field(2, ge=0)
    """The arm mask is dilated by this many pixels before its pixels are removed: arm pixels are never fused,
    and the fringe of a finger is as much arm as object."""

    depth_trunc_m: float = Field(2.0, gt=0)
    """Pixels deeper than this are not used (a held object is within arm's length)."""

    icp_method: Literal["point_to_plane", "colored"] = "point_to_plane"
    """Frame-to-model registration: Open3D point-to-plane ICP, or coloured ICP (geometry + photometric; the
    texture pins what the shape leaves free, a mug's turn about its axis). Measured 2026-12-17 with
    ``benchmarks/reconstruction.py`` (true masks and tracker poses, one run each, same stores), median pose
    error point-to-plane -> coloured: paper-1 s0 mug 1.88 -> 1.15 deg, brick 0.97 -> 0.98, mustard 2.08 ->
    2.18; twice s0 mug 1.44 -> 1.60, brick 0.80 -> 0.77; paper-2 s0 sugar box 1.90 -> 1.77, tomato can 2.47 ->
    2.01, bowl 1.56 -> 1.52 (mean 1.64 -> 1.50); mean chamfer 0.322 -> 0.320, 0.241 -> 0.249, 0.458 -> 0.439 cm.
    Not the default: on the reconstruction test's synthetic box (flat-coloured faces) its mesh is no longer
    closed, and two objects still miss 2 degrees either way."""

    icp_max_correspondence_m: float = Field(0.01, gt=0)
    """ICP correspondence distance: the start pose (the tracker's) is within about a centimetre."""

    icp_iterations: int = Field(20, ge=1)
    """ICP iterations per frame."""

    icp_robust_m: float = Field(0.004, gt=0)
    """Tukey threshold of the ICP residual, metres (a few times the depth noise at half a metre)."""

    min_fitness: float = Field(0.5, ge=0, le=1)
    """A frame whose ICP matches less than this fraction of its points to the model mostly shows a side the
    model lacks: it keeps the tracker's own pose and is fused with it."""

    max_correction_deg: float = Field(5.0, gt=0)
    """A registration that turns the object more than this from the tracker's pose is rejected (the frame keeps
    the tracker's pose): ICP slides along symmetric or half-hidden objects (measured: a foam brick held in the
    hand ran 20 degrees off in 10 frames without this bound)."""

    max_correction_m: float = Field(0.01, gt=0)
    """Likewise for the object origin's shift from the tracker's pose (the tracker is within about a centimetre)."""

    hold_rest_poses: bool = True
    """Give every stretch of tracked frames where the tracker holds the object still one pose, the mean of
    its registrations (:func:`pickscan_tasks.reconstruction.hold_resting_poses`), instead of each frame its own
    ICP result: one frame's registration of a small object is off by degrees, and resting frames are most of a
    video."""

    model_voxel_m: float = Field(0.003, gt=0)
    """Voxel of the tracking model (the registered keyframe points) and of the frames' points registered to it."""

    keyframe_interval: int = Field(10, ge=1)
    """Every this-many-th tracked frame becomes a keyframe: it joins the model and the pose graph."""

    loop_angle_deg: float = Field(30.0, gt=0, le=180)
    """Keyframes that are not neighbours but look at the object from directions within this angle get a loop
    closure edge (if their registration succeeds)."""

    max_loops_per_keyframe: int = Field(1, ge=0)
    """At most this many loop closure candidates per keyframe (the closest in viewing direction)."""

    tracker_prior_weight: float = Field(0.1, ge=0)
    """Weight of the tracker's keyframe poses in the pose graph, as a fraction of the mean odometry edge's
    information (0: the tracker's poses only start ICP); they keep frame-to-model tracking from drifting."""

    voxel_m: float = Field(0.002, gt=0)
    """TSDF voxel size in the object frame (2 mm: YCB objects are 4-25 cm; the depth noise is about 1-2 mm)."""

    trunc_voxels: float = Field(4.0, gt=0)
    """TSDF truncation distance in voxels."""

    weight_threshold: float = Field(3.0, ge=0)
    """Voxels fused from fewer frames than this do not produce surface: one frame's flying pixels never form a
    mesh, while a surface seen by a few frames does."""

    hole_size_m: float = Field(0.01, ge=0)
    """Holes of the mesh smaller than this are closed (Open3D ``fill_holes``): sharp corners and edges seen by
    few frames stay below the weight threshold and leave pinholes; larger holes are parts never seen."""

    min_component_fraction: float = Field(0.05, ge=0, le=1)
    """Mesh cleanup keeps the largest connected component and also any other with at least this fraction of
    the triangles (0: largest only). Table and hand fragments that slip through the masks are small pieces;
    a thin shell seen from both sides (a bowl's inner and outer wall, 3 mm apart, within the TSDF's truncation)
    falls apart into large ones: keeping only the largest lost half of paper-2 s1's bowl (chamfer 1.31 against
    0.56 cm at 0.05)."""


class PickScanConfig(Section):
    """Every parameter of a run, by stage."""

    ingest: IngestParams = IngestParams()
    """Reading the capture."""

    arm: ArmParams = ArmParams()
    """Arm segmentation."""

    odometry: OdometryParams = OdometryParams()
    """Camera poses by RGB-D odometry (captures without poses)."""

    static: StaticParams = StaticParams()
    """End of the static phase."""

    poses: PoseParams = PoseParams()
    """Camera pose refinement."""

    initial_cloud: InitialCloudParams = InitialCloudParams()
    """Initial point cloud."""

    moving: MovingParams = MovingParams()
    """Moving distance."""

    candidates: CandidateParams = CandidateParams()
    """Candidate object masks."""

    interactions: InteractionParams = InteractionParams()
    """Interaction detection."""

    best_frame: BestFrameParams = BestFrameParams()
    """Best-frame selection."""

    evaluation: EvaluationParams = EvaluationParams()
    """Scoring against ground truth."""

    tracking: TrackingParams = TrackingParams()
    """Mask tracking and duplicate suppression."""

    reconstruction: ReconstructionParams = ReconstructionParams()
    """Per-object reconstruction and pose refinement."""


class ConfigError(ValueError):
    """A configuration file or override that is not valid; the message is one line for the CLI."""


def _one_line(exc: ValidationError, where: str) -> str:
    first = exc.errors()[0]
    loc = ".".join(str(p) for p in first["loc"])
    return f"{where}: {loc}: {first['msg']}"


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"ingest.chunk_frames=64"`` -> (``["ingest", "chunk_frames"]``, 64); values are parsed as YAML scalars."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    key, value = text.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if len(parts) < 2:
        raise ConfigError(f"--set {text!r}: expected section.key=value")
    return parts, yaml.safe_load(value) if value.strip() else None


def load_config(path: Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> PickScanConfig:
    """Defaults, then the YAML file (if any), then ``section.key=value`` overrides, validated together."""
    data: dict[str, Any] = {}
    where = "defaults"
    if path is not None:
        where = str(path)
        try:
            loaded = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
        except (OSError, yaml.YAMLError) as exc:
            raise ConfigError(f"{path}: cannot read configuration ({exc.__class__.__name__})") from None
        if loaded is not None and not isinstance(loaded, dict):
            raise ConfigError(f"{path}: the configuration must be a mapping of sections")
        data = loaded or {}
    for text in overrides:
        keys, value = parse_override(text)
        node = data
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {text!r}: {k} is not a section")
        node[keys[-1]] = value
        where = "--set" if path is None else f"{path} with --set"
    try:
        return PickScanConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_one_line(exc, where)) from None


def dump_config(config: PickScanConfig, path: Path) -> None:
    """Write the resolved configuration as YAML (every value, defaults included)."""
    Path(path).write_text(yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False), encoding="utf-8")
