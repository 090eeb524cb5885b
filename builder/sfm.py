"""Structure-from-Motion of one driving scene with pycolmap (COLMAP 4.x).

One camera model per channel with the calibrated nuScenes intrinsics held fixed
(PINHOLE, never refined), SIFT features, image pairs chosen from the planar
nuScenes poses (sequential within a channel + spatial neighbours across
channels, never exhaustive), incremental mapping with the planar camera centres
as robust position priors in bundle adjustment (σ 3 cm in xy, 20 cm in z), largest
model kept. Without the priors the six per-channel chains, linked only by the
narrow overlap of neighbouring cameras, bend against each other by ~1° on the
embedded world; with them the model's internal rotation error drops to ~0.2°.
Then one more global bundle adjustment of the kept model with a robust (Cauchy,
0.5 px) loss on the reprojection errors (`final_bundle_adjustment`): COLMAP's global
BA is least squares over observations up to `max_error_px`, and the heavy tail of
those errors, not the priors, the pairs or the feature count, limited the relative
poses (docs/lift.md, "What limits the lift's accuracy").

Pixel convention: the project (SPEC §1) puts the centre of the top-left pixel at
(0, 0); COLMAP puts it at (0.5, 0.5). The only place this matters here is the
principal point handed to COLMAP (cx + 0.5, cy + 0.5); keypoints stay inside
COLMAP and poses are convention-free. No other module converts.
"""
from __future__ import annotations

import contextlib
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np

from rubik_dataset.errors import ConfigError, InputDataError, RubikError
from rubik_dataset.geometry import camera_center
from rubik_dataset.images import check_complete, read_bytes

COLMAP_PIXEL_OFFSET = 0.5  # COLMAP pixel-centre convention (top-left centre at (0.5, 0.5))
FINAL_BA_MODES = ("none", "free")  # SfmOptions.final_ba
FINAL_BA_LOSSES = ("trivial", "soft_l1", "huber", "cauchy")  # SfmOptions.final_ba_loss


class SfmImage(Protocol):
    """What the SfM needs of an image (builder.nuscenes.CameraImage satisfies it)."""

    filename: str
    channel: str
    timestamp: int
    width: int
    height: int
    K: np.ndarray
    cam_from_world: np.ndarray


@dataclass(frozen=True)
class SfmOptions:
    """pycolmap settings; the defaults are sized for small images and 2 CPU cores."""

    max_num_features: int = 1024  # SIFT features per image
    max_image_size: int = 1600  # longer side for extraction (COLMAP rescales keypoints back)
    first_octave: int = -1  # -1 upsamples once: more features on small images, ~3x slower than 0
    peak_threshold: float = 0.0015  # SIFT DoG threshold (COLMAP: 0.0067); low for small, smooth images
    edge_threshold: float = 20.0  # SIFT edge rejection (COLMAP: 10)
    sequential_overlap: int = 10  # next N images of the same channel, by time
    spatial_neighbors: int = 8  # nearest images of any channel (planar centres)
    spatial_max_distance_m: float = 25.0
    max_view_angle_deg: float = 100.0  # spatial pairs must look roughly the same way
    min_num_inliers: int = 15  # two-view geometry
    max_error_px: float = 4.0  # two-view RANSAC, triangulation and observation filtering (abs. pose: 3×)
    init_min_tri_angle_deg: float = 4.0  # forward motion gives small angles; COLMAP's 16° is for photo collections
    init_min_num_inliers: int = 50  # COLMAP: 100
    abs_pose_min_num_inliers: int = 15  # COLMAP: 30; few features on small images
    min_model_size: int = 10
    # nuScenes camera centres as position priors in bundle adjustment (robust loss): they tie the
    # per-channel chains together, which weak cross-channel overlap alone does not; the Sim(3)
    # stage still finds the images whose prior is wrong
    position_priors: bool = True
    prior_sigma_xy_m: float = 0.03  # planar xy error is mount height × tilt: a few cm
    prior_sigma_z_m: float = 0.2  # planar heights are the mount heights; the terrain varies ±0.2 m
    # refine the focal lengths and principal points in bundle adjustment (a diagnostic: the
    # nuScenes calibration is trusted, and a shared per-channel camera absorbs little)
    refine_intrinsics: bool = False
    # one more global bundle adjustment of the kept model after mapping, run to convergence with a
    # robust loss on the reprojection errors (COLMAP's global BA uses a squared loss, so the
    # observations it keeps up to max_error_px pull the poses): "none" or "free" (reprojection
    # only, gauge fixed by two cameras; the chains tied by the priors during mapping stay tied).
    # On the CI world a free Cauchy BA at 0.5 px cuts the relative rotation error of near pairs
    # from 0.057° to 0.032° (docs/lift.md)
    final_ba: str = "free"
    final_ba_loss: str = "cauchy"  # "trivial", "soft_l1", "huber", "cauchy"
    final_ba_loss_scale_px: float = 0.5  # where the loss turns robust, pixels
    final_ba_iterations: int = 100  # Ceres iterations of the final bundle adjustment
    num_threads: int = 2
    device: str = "auto"  # "auto" (CUDA when pycolmap has it), "cpu", "cuda"
    seed: int = 0
    verbose: bool = False  # COLMAP's INFO log

    def __post_init__(self):
        if self.final_ba not in FINAL_BA_MODES:
            raise ConfigError(f"SfmOptions.final_ba={self.final_ba!r}: expected one of {FINAL_BA_MODES}")
        if self.final_ba_loss not in FINAL_BA_LOSSES:
            raise ConfigError(f"SfmOptions.final_ba_loss={self.final_ba_loss!r}: expected one of {FINAL_BA_LOSSES}")
        if not self.final_ba_loss_scale_px > 0:
            raise ConfigError(f"SfmOptions.final_ba_loss_scale_px={self.final_ba_loss_scale_px}: must be > 0")
        if self.final_ba_iterations < 1:
            raise ConfigError(f"SfmOptions.final_ba_iterations={self.final_ba_iterations}: must be >= 1")


@dataclass
class SfmResult:
    """The largest reconstruction. `cam_from_model[filename]` is a 4×4 pose in the model's frame."""

    cam_from_model: dict[str, np.ndarray]
    reconstruction: object | None  # pycolmap.Reconstruction
    reproj_error_px: float
    n_points3D: int
    n_models: int
    n_pairs: int
    n_verified_pairs: int
    timings_s: dict = field(default_factory=dict)
    # filename -> (observations with a 3-D point, their mean reprojection error px, mean track length)
    image_quality: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- pairs (pure)
def _optical_axes(cam_from_world: np.ndarray) -> np.ndarray:
    """World direction of each camera's +z (viewing) axis: the third row of R."""
    return cam_from_world[:, 2, :3]


def select_pairs(images: Sequence[SfmImage], opts: SfmOptions) -> list[tuple[int, int]]:
    """Image index pairs (i < j) to match.

    Sequential: each image with the next `sequential_overlap` images of its channel
    (by timestamp). Spatial: each image with its `spatial_neighbors` nearest
    images of any channel by planar camera centre (within `spatial_max_distance_m`)
    whose viewing directions differ by less than `max_view_angle_deg`, which links
    the channels (and revisits) without exhaustive matching.
    """
    n = len(images)
    pairs: set[tuple[int, int]] = set()
    by_channel: dict[str, list[int]] = {}
    for i, im in enumerate(images):
        by_channel.setdefault(im.channel, []).append(i)
    for idx in by_channel.values():
        idx = sorted(idx, key=lambda i: images[i].timestamp)
        for a in range(len(idx)):
            for b in range(a + 1, min(len(idx), a + 1 + opts.sequential_overlap)):
                pairs.add((min(idx[a], idx[b]), max(idx[a], idx[b])))
    if opts.spatial_neighbors > 0 and n > 1:
        T = np.stack([np.asarray(im.cam_from_world, dtype=np.float64) for im in images])
        c = camera_center(T)[:, :2]
        ax = _optical_axes(T)
        d = np.linalg.norm(c[:, None] - c[None], axis=-1)
        cos = np.clip(ax @ ax.T, -1, 1)
        ok = (d <= opts.spatial_max_distance_m) & (cos >= np.cos(np.deg2rad(opts.max_view_angle_deg)))
        np.fill_diagonal(ok, False)
        d = np.where(ok, d, np.inf)
        k = min(opts.spatial_neighbors, n - 1)
        nn = np.argsort(d, axis=1, kind="stable")[:, :k]
        for i in range(n):
            for j in nn[i]:
                if np.isfinite(d[i, j]):
                    pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


# --------------------------------------------------------------------------- pycolmap plumbing
def use_cuda(opts: SfmOptions) -> bool:
    import pycolmap

    if opts.device == "cuda" and not pycolmap.has_cuda:
        raise RubikError("SfM device 'cuda' requested but this pycolmap build has no CUDA "
                         "(pycolmap.has_cuda is False); use device='auto' or 'cpu'")
    return opts.device == "cuda" or (opts.device == "auto" and bool(pycolmap.has_cuda))


def colmap_camera_params(K: np.ndarray) -> str:
    """PINHOLE 'fx,fy,cx,cy' in COLMAP's pixel convention (the one conversion point)."""
    K = np.asarray(K, dtype=np.float64)
    if abs(K[0, 1]) > 1e-9:
        raise InputDataError(f"intrinsics with skew {K[0, 1]} cannot be a COLMAP PINHOLE camera")
    fx, fy = K[0, 0], K[1, 1]
    cx, cy = K[0, 2] + COLMAP_PIXEL_OFFSET, K[1, 2] + COLMAP_PIXEL_OFFSET
    return ",".join(repr(float(v)) for v in (fx, fy, cx, cy))


@contextlib.contextmanager
def _colmap_log(verbose: bool):
    import pycolmap

    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 0 if verbose else 2  # 2 = ERROR
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def _camera_groups(images: Sequence[SfmImage]) -> dict[tuple, list[int]]:
    """One COLMAP camera per (channel, size, K): a channel's intrinsics are fixed in a scene."""
    groups: dict[tuple, list[int]] = {}
    for i, im in enumerate(images):
        key = (im.channel, int(im.width), int(im.height), colmap_camera_params(im.K))
        groups.setdefault(key, []).append(i)
    return groups



def model_poses(rec) -> dict[str, np.ndarray]:
    """image name -> 4×4 cam_from_model of every posed image of a pycolmap Reconstruction."""
    poses = {}
    for image in rec.images.values():
        if image.has_pose:
            T = np.eye(4)
            T[:3] = image.cam_from_world().matrix()
            poses[image.name] = T
    return poses

def image_quality(rec) -> dict[str, tuple[int, float, float]]:
    """Per posed image of a Reconstruction: (number of its keypoints with a 3-D point, their
    mean reprojection error in pixels, the mean track length of those points). Few points,
    a large error or short tracks mean a weakly constrained pose."""
    out = {}
    points = rec.points3D
    for image in rec.images.values():
        if not image.has_pose:
            continue
        obs = [(p.xy, points[p.point3D_id]) for p in image.points2D if p.has_point3D()]
        if not obs:
            out[image.name] = (0, float("nan"), float("nan"))
            continue
        xy = np.array([o[0] for o in obs], np.float64)
        X = np.array([o[1].xyz for o in obs], np.float64)
        T = image.cam_from_world().matrix()
        Xc = X @ T[:, :3].T + T[:, 3]
        K = image.camera.calibration_matrix()
        uv = Xc @ K.T
        uv = uv[:, :2] / uv[:, 2:3]
        err = np.linalg.norm(uv - xy, axis=1)
        track = np.array([o[1].track.length() for o in obs], np.float64)
        out[image.name] = (len(obs), float(err.mean()), float(track.mean()))
    return out


def mapping_options(opts: SfmOptions):
    """pycolmap.IncrementalPipelineOptions of `opts` (mapping and its bundle adjustments)."""
    import pycolmap

    mapping = pycolmap.IncrementalPipelineOptions(
        num_threads=opts.num_threads, random_seed=opts.seed, extract_colors=False,
        min_model_size=opts.min_model_size, min_num_matches=opts.min_num_inliers,
        ba_refine_focal_length=opts.refine_intrinsics, ba_refine_principal_point=opts.refine_intrinsics,
        ba_refine_extra_params=False)
    mapping.mapper.abs_pose_refine_focal_length = False
    mapping.mapper.abs_pose_refine_extra_params = False
    mapping.mapper.init_min_tri_angle = opts.init_min_tri_angle_deg
    mapping.mapper.init_min_num_inliers = opts.init_min_num_inliers
    mapping.mapper.abs_pose_min_num_inliers = opts.abs_pose_min_num_inliers
    mapping.use_prior_position = opts.position_priors
    mapping.use_robust_loss_on_prior_position = True
    mapping.mapper.init_max_error = opts.max_error_px
    mapping.mapper.filter_max_reproj_error = opts.max_error_px
    mapping.mapper.abs_pose_max_error = 3 * opts.max_error_px
    mapping.triangulation.merge_max_reproj_error = opts.max_error_px
    mapping.triangulation.complete_max_reproj_error = opts.max_error_px
    mapping.mapper.num_threads = opts.num_threads
    mapping.mapper.random_seed = opts.seed
    return mapping


def reconstruct(image_root: str | Path, images: Sequence[SfmImage], work_dir: str | Path,
                opts: SfmOptions | None = None) -> SfmResult:
    """Run the SfM of `images` (paths relative to `image_root`) in `work_dir` (recreated).

    Returns the largest model; `cam_from_model` is empty when COLMAP built none.
    Raises InputDataError for missing or unreadable images.
    """
    import pycolmap

    opts = opts or SfmOptions()
    root = Path(image_root)
    work = Path(work_dir)
    names = [im.filename for im in images]
    if len(set(names)) != len(names):
        raise InputDataError("SfM input lists an image twice; image filenames must be unique within a scene")
    missing = [n for n in names if not (root / n).is_file()]
    if missing:
        raise InputDataError(f"{len(missing)} image(s) missing under {root}, e.g. {missing[0]}; "
                             "check --root points at the nuScenes folder holding samples/ and sweeps/")
    for n in names:  # COLMAP registers a truncated JPEG (libjpeg only warns): refuse it first
        check_complete(read_bytes(root / n), root / n)
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    db_path = work / "database.db"
    cuda = use_cuda(opts)
    device = pycolmap.Device.cuda if cuda else pycolmap.Device.cpu
    pycolmap.set_random_seed(opts.seed)
    timings: dict[str, float] = {}

    with _colmap_log(opts.verbose):
        t0 = time.perf_counter()
        ext = pycolmap.FeatureExtractionOptions(num_threads=opts.num_threads, use_gpu=cuda,
                                                max_image_size=opts.max_image_size)
        ext.sift.max_num_features = opts.max_num_features
        ext.sift.first_octave = opts.first_octave
        ext.sift.peak_threshold = opts.peak_threshold
        ext.sift.edge_threshold = opts.edge_threshold
        for (channel, w, h, params), idx in _camera_groups(images).items():
            reader = pycolmap.ImageReaderOptions(camera_model="PINHOLE", camera_params=params)
            pycolmap.extract_features(db_path, root, image_names=[names[i] for i in idx],
                                      camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                      extraction_options=ext, device=device)
        _check_database(db_path, images)
        if opts.position_priors:
            _write_position_priors(db_path, images, opts)
        timings["extract"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        pairs = select_pairs(images, opts)
        pairs_file = work / "pairs.txt"
        pairs_file.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
        match = pycolmap.FeatureMatchingOptions(num_threads=opts.num_threads, use_gpu=cuda)
        verify = pycolmap.TwoViewGeometryOptions(min_num_inliers=opts.min_num_inliers)
        verify.ransac.random_seed = opts.seed
        verify.ransac.max_error = opts.max_error_px
        pycolmap.match_image_pairs(db_path, matching_options=match,
                                   pairing_options=pycolmap.ImportedPairingOptions(match_list_path=str(pairs_file)),
                                   verification_options=verify, device=device)
        db = pycolmap.Database.open(db_path)
        n_verified = db.num_verified_image_pairs()
        db.close()
        timings["match"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        mapping = mapping_options(opts)
        (work / "models").mkdir()
        models = pycolmap.incremental_mapping(db_path, root, work / "models", mapping)
        timings["map"] = time.perf_counter() - t0

        if not models:
            return SfmResult({}, None, float("nan"), 0, 0, len(pairs), n_verified, timings)
        rec = max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
        if opts.final_ba != "none":
            t0 = time.perf_counter()
            final_bundle_adjustment(rec, mapping, opts)
            timings["final_ba"] = time.perf_counter() - t0
    return SfmResult(model_poses(rec), rec, float(rec.compute_mean_reprojection_error()), int(rec.num_points3D()),
                     len(models), len(pairs), n_verified, timings, image_quality(rec))


def final_bundle_adjustment(rec, mapping, opts: SfmOptions) -> None:
    """Global bundle adjustment of `rec` in place (`SfmOptions.final_ba`): every posed image,
    reprojection errors only under `final_ba_loss`, the gauge fixed by two cameras, the
    intrinsics fixed unless `refine_intrinsics`; `mapping` gives the remaining BA options."""
    import pycolmap

    ba = mapping.get_global_bundle_adjustment()
    ba.refine_focal_length = ba.refine_principal_point = opts.refine_intrinsics
    ba.refine_extra_params = False
    ba.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, opts.final_ba_loss.upper())
    ba.ceres.loss_function_scale = opts.final_ba_loss_scale_px
    solver = ba.ceres.solver_options
    solver.max_num_iterations = opts.final_ba_iterations
    solver.function_tolerance, solver.gradient_tolerance, solver.parameter_tolerance = 1e-12, 1e-12, 1e-12
    solver.num_threads = opts.num_threads
    config = pycolmap.BundleAdjustmentConfig()
    for image_id, image in rec.images.items():
        if image.has_pose:
            config.add_image(image_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    adjuster = pycolmap.create_default_bundle_adjuster(ba, config, rec)
    adjuster.solve()
    # under a robust loss an outlier point is nearly free to wander (behind a camera, to
    # infinity: a mean reprojection error of 4e149 px was seen once); drop what COLMAP's mapper
    # drops after each global BA, with its thresholds
    obs = pycolmap.ObservationManager(rec)
    obs.filter_observations_with_negative_depth()
    obs.filter_all_points3D(mapping.mapper.filter_max_reproj_error, mapping.mapper.filter_min_tri_angle)
    rec.update_point_3d_errors()  # the points' stored errors (mean_reprojection_error) are the mapper's


def _check_database(db_path: Path, images: Sequence[SfmImage]) -> None:
    """Every image was read, and its camera is the fixed calibrated one."""
    import pycolmap

    db = pycolmap.Database.open(db_path)
    try:
        cams = {c.camera_id: c for c in db.read_all_cameras()}
        got = {im.name: im for im in db.read_all_images()}
        for im in images:
            if im.filename not in got:
                raise InputDataError(f"COLMAP could not read image {im.filename} (corrupt or not an image?)")
            cam = cams[got[im.filename].camera_id]
            if (cam.width, cam.height) != (int(im.width), int(im.height)):
                raise InputDataError(f"{im.filename}: image is {cam.width}×{cam.height} px but its nuScenes "
                                     f"record says {im.width}×{im.height}; the intrinsics would not apply")
            want = np.array([float(v) for v in colmap_camera_params(im.K).split(",")])
            if cam.model_name != "PINHOLE" or not np.allclose(cam.params, want):
                raise RubikError(f"{im.filename}: COLMAP camera {cam.model_name} {list(cam.params)} "
                                 f"instead of the fixed PINHOLE {list(want)}")
    finally:
        db.close()


def _write_position_priors(db_path: Path, images: Sequence[SfmImage], opts: SfmOptions) -> None:
    """One Cartesian position prior per image: its planar nuScenes camera centre."""
    import pycolmap

    cov = np.diag([opts.prior_sigma_xy_m ** 2, opts.prior_sigma_xy_m ** 2, opts.prior_sigma_z_m ** 2])
    centres = {im.filename: camera_center(np.asarray(im.cam_from_world, np.float64)) for im in images}
    db = pycolmap.Database.open(db_path)
    try:
        for image in db.read_all_images():
            db.write_pose_prior(pycolmap.PosePrior(
                corr_data_id=image.data_id, position=centres[image.name], position_covariance=cov,
                coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN))
    finally:
        db.close()


def write_model(result: SfmResult, out_dir: str | Path) -> Path | None:
    """Write the kept model (COLMAP binary) to `out_dir` (recreated); None without a model."""
    out = Path(out_dir)
    if out.exists():
        shutil.rmtree(out)
    if result.reconstruction is None:
        return None
    out.mkdir(parents=True)
    result.reconstruction.write(out)
    return out

