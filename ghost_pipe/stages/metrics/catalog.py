"""What each figure of metrics.json means: its unit, which direction is better, one line of meaning
(EVALUATION.md's definitions), keyed by (group, key) as metrics.json nests them. Read by the report's
Metrics section; a figure missing here is shown with its key alone.
"""

from __future__ import annotations

from dataclasses import dataclass

LOWER, HIGHER, NEITHER = "lower", "higher", ""


@dataclass(frozen=True)
class MetricInfo:
    name: str          # what a reader calls it
    unit: str          # "" where it has none
    better: str        # LOWER, HIGHER or NEITHER (a setting or a count, not a quality)
    meaning: str


_M = MetricInfo
CATALOG: dict[tuple[str, str], MetricInfo] = {
    # Section 1: the aligned clouds, exact nearest neighbours.
    ("reconstruction", "acc"): _M("Accuracy", "m", LOWER, "mean distance from each predicted point to the nearest GT point"),
    ("reconstruction", "acc_med"): _M("Accuracy, median", "m", LOWER, "median of the same distances"),
    ("reconstruction", "comp"): _M("Completeness", "m", LOWER, "mean distance from each GT point to the nearest predicted point"),
    ("reconstruction", "comp_med"): _M("Completeness, median", "m", LOWER, "median of the same distances"),
    ("reconstruction", "nc"): _M("Normal consistency", "", HIGHER, "mean |n_pred . n_GT| of nearest neighbours, both directions (1 = parallel)"),
    ("reconstruction", "nc_med"): _M("Normal consistency, median", "", HIGHER, "the medians of both directions, averaged"),
    ("reconstruction", "chamfer"): _M("Chamfer (Long3D)", "m", LOWER, "GHOST's Long3D Chamfer: the two clipped mean distances summed"),
    # Section 3: depth maps with one scale per sequence.
    ("depth", "abs_rel"): _M("Depth AbsRel", "", LOWER, "mean |d - d_GT| / d_GT over valid GT pixels, after the sequence's scale"),
    ("depth", "delta_1_25"): _M("Depth delta < 1.25", "share", HIGHER, "share of pixels with max(d / d_GT, d_GT / d) < 1.25"),
    ("depth", "scale"): _M("Depth scale", "", NEITHER, "the one scale applied to the sequence's predicted depths (L1-optimal)"),
    ("depth", "valid_pixels"): _M("Valid GT pixels", "pixels", NEITHER, "pixels the depth figures average over"),
    ("depth", "gt_resolution"): _M("GT depth resolution", "", NEITHER, "the grid the depths are compared on"),
    # Cameras.
    ("pose", "rre_deg"): _M("Relative rotation error", "deg", LOWER, "mean rotation error of every pair of frames' relative pose"),
    ("pose", "rre_consecutive_deg"): _M("Relative rotation error, consecutive", "deg", LOWER, "the same over consecutive frames only"),
    ("pose", "frames"): _M("Frames", "", NEITHER, "frames the rotation errors are measured on"),
    ("trajectory", "ate_rmse"): _M("ATE", "m", LOWER, "RMSE of the camera centres after a Sim(3) alignment to GT (as evo's APE)"),
    ("trajectory", "rpe_translation_rmse"): _M("RPE translation", "m", LOWER, "RMSE of the translation error of consecutive frames' relative motion (as evo's RPE)"),
    ("trajectory", "rpe_rotation_deg"): _M("RPE rotation", "deg", LOWER, "mean rotation angle of the same errors"),
    ("trajectory", "alignment_scale"): _M("Alignment scale", "", NEITHER, "the Sim(3) scale taking the prediction to GT units"),
    ("trajectory", "frames"): _M("Frames", "", NEITHER, "frames in the trajectory comparison"),
    ("trajectory", "refined"): _M("Refined", "", NEITHER, "whether these are the refine stage's cameras"),
    ("trajectory", "cameras"): _M("Cameras", "", NEITHER, "whose cameras: head (the model's camera head), tracked (the track stage's), refined"),
    # Section 2: how the predicted cloud was put into the GT's frame before the cloud metrics.
    ("alignment", "scale"): _M("Alignment scale", "", NEITHER, "scale from the prediction's units to metres"),
    ("alignment", "icp_fitness"): _M("ICP fitness", "share", HIGHER, "share of predicted points within the ICP threshold of GT after ICP"),
    ("alignment", "icp_threshold"): _M("ICP threshold", "m", NEITHER, "largest correspondence distance ICP uses"),
    ("alignment", "icp_max_iterations"): _M("ICP iterations", "", NEITHER, "ICP's iteration cap"),
    ("alignment", "icp_transform"): _M("ICP transform", "", NEITHER, "the rigid correction ICP found (4 x 4)"),
    ("alignment", "crop_size"): _M("Crop size", "px", NEITHER, "the evaluators' centre crop"),
    ("alignment", "num_points"): _M("Points", "", NEITHER, "points in the aligned clouds"),
    ("alignment", "pred_points_before_sampling"): _M("Predicted points before sampling", "", NEITHER, "finite predicted points (7-Scenes / NRGBD: crop pixel pairs) a seeded uniform sample of `Points` was drawn from ([evaluate] max_points, long3d_max_points)"),
    ("alignment", "gt_points_before_sampling"): _M("GT points before sampling", "", NEITHER, "GT points (Long3D: the map's finite points) the sample was drawn from"),
    ("alignment", "sample_seed"): _M("Sample seed", "", NEITHER, "seed of the uniform random sample"),
    ("alignment", "gt_shift_z"): _M("GT depth shift", "m", NEITHER, "shift subtracted from the GT's z before scaling"),
    ("alignment", "pred_shift_z"): _M("Predicted depth shift", "model units", NEITHER, "shift subtracted from the prediction's z before scaling"),
}


# Groups measured the same way as another on other cameras (evaluate.py): the stream's before refine, the
# camera head's own.
SAME_AS = {"trajectory_before_refine": "trajectory", "trajectory_head": "trajectory"}


def describe(group: str, key: str) -> MetricInfo | None:
    return CATALOG.get((SAME_AS.get(group, group), key))
