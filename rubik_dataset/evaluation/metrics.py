"""Pose errors, success and AUC (SPEC §5). NumPy, vectorised over pairs; failures are `inf`."""
from __future__ import annotations

import numpy as np

from rubik_dataset.geometry import angle_between_deg, rotation_error_deg

ROT_THRESHOLD_DEG = 5.0
TRANS_THRESHOLD_M = 2.0
AUC_THRESHOLDS_DEG = (5.0, 10.0, 20.0)
AUC_THRESHOLDS_M = (0.5, 1.0, 2.0)


def pose_errors(R, t, cam2_from_cam1_gt):
    """(rot_err_deg, trans_err_m, trans_err_deg) of an estimate (R, metric t) against a 4×4 ground truth.

    Works on single poses or batches (leading dims). The translation angle is
    min(α, 180° − α) (an essential matrix fixes t only up to sign); it is 0 when
    either translation is zero-length, like the authors' clipping of the cosine."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.asarray(cam2_from_cam1_gt, dtype=np.float64)
    R_gt, t_gt = T[..., :3, :3], T[..., :3, 3]
    rot = np.asarray(rotation_error_deg(R, R_gt))
    trans_m = np.linalg.norm(t - t_gt, axis=-1)
    ang = np.asarray(angle_between_deg(t, t_gt))
    ang = np.minimum(ang, 180.0 - ang)
    return rot, trans_m, ang


def is_success(rot_err_deg, trans_err_m, rot_thr: float = ROT_THRESHOLD_DEG,
               trans_thr: float = TRANS_THRESHOLD_M):
    """Rotation error < 5° and metric translation error < 2 m (strict, `inf` fails)."""
    return (np.asarray(rot_err_deg) < rot_thr) & (np.asarray(trans_err_m) < trans_thr)


def error_auc(errors, thresholds) -> np.ndarray:
    """Area under the recall-vs-error curve up to each threshold, normalised to [0, 1].

    As in glue-factory / LoFTR: errors sorted, recall (i+1)/N, a (0, 0) origin,
    the curve cut at the threshold and integrated with the trapezoid rule.
    `inf` (failures) and NaN count as never recalled; N counts them."""
    e = np.asarray(errors, dtype=np.float64).ravel()
    n = len(e)
    thresholds = np.atleast_1d(np.asarray(thresholds, dtype=np.float64))
    if n == 0:
        return np.full(len(thresholds), np.nan)
    e = np.where(np.isnan(e), np.inf, e)
    e = np.sort(e)
    recall = np.arange(1, n + 1) / n
    e = np.r_[0.0, e]
    recall = np.r_[0.0, recall]
    out = []
    for thr in thresholds:
        last = int(np.searchsorted(e, thr))
        x = np.r_[e[:last], thr]
        y = np.r_[recall[:last], recall[last - 1]]
        out.append(np.trapezoid(y, x=x) / thr)
    return np.asarray(out)


def pose_auc(rot_err_deg, trans_err_deg, thresholds=AUC_THRESHOLDS_DEG) -> np.ndarray:
    """AUC of max(rotation error, translation angle) at 5/10/20° (the usual relative-pose AUC)."""
    return error_auc(np.maximum(np.asarray(rot_err_deg), np.asarray(trans_err_deg)), thresholds)


def rotation_auc(rot_err_deg, thresholds=AUC_THRESHOLDS_DEG) -> np.ndarray:
    """AUC of the rotation error alone at 5/10/20° (defined without a metric scale)."""
    return error_auc(rot_err_deg, thresholds)


def translation_auc(trans_err_m, thresholds=AUC_THRESHOLDS_M) -> np.ndarray:
    """AUC of the metric translation error at 0.5/1/2 m. NaN errors (pairs without a metric
    scale, e.g. no depth) are left out rather than counted as failures; all-NaN gives NaN."""
    e = np.asarray(trans_err_m, dtype=np.float64).ravel()
    e = e[~np.isnan(e)]
    return error_auc(e, thresholds)


def error_auc_batch(errors, thresholds) -> np.ndarray:
    """`error_auc` for many error sets at once: (B, N) -> (B, T), same curve and cut (for bootstraps)."""
    e = np.sort(np.where(np.isnan(errors), np.inf, np.asarray(errors, dtype=np.float64)), axis=-1)
    b, n = e.shape
    thresholds = np.atleast_1d(np.asarray(thresholds, dtype=np.float64))
    prev = np.concatenate([np.zeros((b, 1)), e[:, :-1]], 1)
    j = np.arange(1, n + 1)
    out = np.empty((b, len(thresholds)))
    for i, thr in enumerate(thresholds):
        inside = e < thr                                   # a prefix, the errors are sorted
        k = inside.sum(1)
        seg = np.where(inside, (e - np.where(inside, prev, 0.0)) * (2 * j - 1) / (2 * n), 0.0).sum(1)
        e_k = np.where(k > 0, np.take_along_axis(e, np.maximum(k - 1, 0)[:, None], 1)[:, 0], 0.0)
        out[:, i] = (seg + (thr - e_k) * k / n) / thr
    return out
