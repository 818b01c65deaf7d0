//! Dataset layouts built from the real frames of `tests/data/frames` (copied under the names each
//! dataset uses), shared by the reader tests and the end-to-end eval tests.

use crate::data_dir;
use std::path::{Path, PathBuf};

/// The KITTI DC drive and frame of `tests/data/frames`.
pub const KITTI_DRIVE: &str = "2011_09_26_drive_0001_sync";
/// The frame number of the KITTI DC frame.
pub const KITTI_FRAME: &str = "0000000005";
/// K of the KITTI frame's image_02 (its `intrinsics.txt`) as a 3x3 text matrix.
pub const KITTI_K_TXT: &str =
    "7.215377e+02 0.0 5.965593e+02\n0.0 7.215377e+02 1.49854e+02\n0.0 0.0 1.0\n";

/// `kitti_dc/.../test_data`: `depth_completion/` and `raw/`.
pub fn kitti_test_data() -> PathBuf {
    data_dir().join("kitti_dc/andreaconti_torch_kitti/tests/test_data")
}
/// The KITTI DC frame: RGB, velodyne_raw and groundtruth of both cameras, intrinsics.txt.
pub fn kitti_dc() -> PathBuf {
    kitti_test_data().join("depth_completion")
}
/// Metric3D's three NYUv2 frames (`rgb/rgb_<id>.jpg`, `depth/sync_depth_<id>.png`).
pub fn nyu_metric3d() -> PathBuf {
    data_dir().join("nyuv2/YvanYin_Metric3D/data/nyu_demo")
}
/// UniDepth's NYUv2 frame (`rgb.png`, `depth.png`, `intrinsics.npy`).
pub fn nyu_unidepth() -> PathBuf {
    data_dir().join("nyuv2/lpiccinelli-eth_UniDepth/assets/demo")
}
/// Open3D's frame of `dataset` (`sunrgbd`, `tum_rgbd`).
pub fn open3d(dataset: &str) -> PathBuf {
    data_dir().join(format!(
        "{dataset}/isl-org_Open3D/test_data/RGBD/other_formats"
    ))
}
/// The ARKit frame (`image.jpg` 1920x1440, `arkit_depth.png` 256x192).
pub fn arkit_dir() -> PathBuf {
    data_dir().join("arkit_iphone_lidar/DepthAnything_PromptDA/assets/example_images")
}

/// Copies `src` to `root/rel`, creating folders.
pub fn put(root: &Path, rel: &str, src: &Path) {
    let dst = root.join(rel);
    std::fs::create_dir_all(dst.parent().expect("parent")).expect("mkdir");
    std::fs::copy(src, &dst)
        .unwrap_or_else(|e| panic!("copy {} -> {}: {e}", src.display(), dst.display()));
}

/// Writes `text` to `root/rel`, creating folders.
pub fn write(root: &Path, rel: &str, text: &str) {
    let dst = root.join(rel);
    std::fs::create_dir_all(dst.parent().expect("parent")).expect("mkdir");
    std::fs::write(&dst, text).unwrap_or_else(|e| panic!("write {}: {e}", dst.display()));
}

/// The KITTI frame in the val_selection_cropped layout (`<drive>_image_<frame>_image_02.png`
/// and its renamed partners).
pub fn kitti_val_selection(root: &Path) {
    let (dc, base) = (kitti_dc(), KITTI_DRIVE);
    let f = KITTI_FRAME;
    put(
        root,
        &format!("image/{base}_image_{f}_image_02.png"),
        &dc.join("test_image.png"),
    );
    put(
        root,
        &format!("velodyne_raw/{base}_velodyne_raw_{f}_image_02.png"),
        &dc.join("velodyne_raw_image_02.png"),
    );
    put(
        root,
        &format!("groundtruth_depth/{base}_groundtruth_depth_{f}_image_02.png"),
        &dc.join("groundtruth_image_02.png"),
    );
    put(
        root,
        &format!("intrinsics/{base}_image_{f}_image_02.txt"),
        &dc.join("intrinsics.txt"),
    );
}

/// The KITTI frame in the anonymous test layout: one name in every folder, no ground truth.
pub fn kitti_anonymous(root: &Path) {
    let dc = kitti_dc();
    put(root, "image/0000000000.png", &dc.join("test_image.png"));
    put(
        root,
        "velodyne_raw/0000000000.png",
        &dc.join("velodyne_raw_image_02.png"),
    );
    put(
        root,
        "intrinsics/0000000000.txt",
        &dc.join("intrinsics.txt"),
    );
}

/// The files of one camera's frame in a train/val layout made by [`kitti_train_val`].
#[derive(Debug, Clone)]
pub struct TrainValFrame {
    /// `image_02` or `image_03`.
    pub camera: &'static str,
    pub rgb: PathBuf,
    pub sparse: PathBuf,
    pub gt: PathBuf,
}

/// The KITTI frame in the train/val layout of `split` for `cameras` (`"image_02"`,
/// `"image_03"`): `proj_depth` PNGs under `depth_root` (in one folder, or `apart` under
/// `data_depth_velodyne/` and `data_depth_annotated/`), and under `raw_root` the rectified RGB,
/// the raw scan and both calibration files of its date.
pub fn kitti_train_val(
    depth_root: &Path,
    raw_root: &Path,
    split: &str,
    cameras: &[&'static str],
    apart: bool,
) -> Vec<TrainValFrame> {
    let (data, drive, f) = (kitti_test_data(), KITTI_DRIVE, KITTI_FRAME);
    let (sparse_root, gt_root) = if apart {
        (
            depth_root.join("data_depth_velodyne"),
            depth_root.join("data_depth_annotated"),
        )
    } else {
        (depth_root.to_path_buf(), depth_root.to_path_buf())
    };
    let date = &drive[..10];
    let mut frames = Vec::new();
    for &camera in cameras {
        let n = &camera[camera.len() - 2..];
        let rel = |kind: &str| format!("{split}/{drive}/proj_depth/{kind}/{camera}/{f}.png");
        let rgb_rel = format!("{date}/{drive}/{camera}/data/{f}.png");
        put(
            &sparse_root,
            &rel("velodyne_raw"),
            &data.join(format!("depth_completion/velodyne_raw_image_{n}.png")),
        );
        put(
            &gt_root,
            &rel("groundtruth"),
            &data.join(format!("depth_completion/groundtruth_image_{n}.png")),
        );
        put(
            raw_root,
            &rgb_rel,
            &data.join(format!("raw/sync_rect/cam_{n}.png")),
        );
        frames.push(TrainValFrame {
            camera,
            rgb: raw_root.join(rgb_rel),
            sparse: sparse_root.join(rel("velodyne_raw")),
            gt: gt_root.join(rel("groundtruth")),
        });
    }
    put(
        raw_root,
        &format!("{date}/{drive}/velodyne_points/data/{f}.bin"),
        &data.join("raw/lidar_data.bin"),
    );
    for calib in ["calib_cam_to_cam.txt", "calib_velo_to_cam.txt"] {
        put(
            raw_root,
            &format!("{date}/{calib}"),
            &data.join("raw").join(calib),
        );
    }
    frames
}

/// The KITTI frame laid out as the VOID sequence `seq` (sparse = velodyne_raw, gt =
/// groundtruth, the same uint16 / 256 encoding), frame `stem`.
pub fn void_sequence(root: &Path, seq: &str, stem: &str) {
    let dc = kitti_dc();
    put(
        root,
        &format!("{seq}/image/{stem}.png"),
        &dc.join("test_image.png"),
    );
    put(
        root,
        &format!("{seq}/sparse_depth/{stem}.png"),
        &dc.join("velodyne_raw_image_02.png"),
    );
    put(
        root,
        &format!("{seq}/ground_truth/{stem}.png"),
        &dc.join("groundtruth_image_02.png"),
    );
    write(root, &format!("{seq}/K.txt"), KITTI_K_TXT);
}

/// The SUN RGB-D frame as scene folder `scene` (`image/`, `depth/`, and with `bfx` the same
/// depth as `depth_bfx/`).
pub fn sunrgbd_scene(root: &Path, scene: &str, bfx: bool) {
    let sun = open3d("sunrgbd");
    put(
        root,
        &format!("{scene}/image/SUN_color.jpg"),
        &sun.join("SUN_color.jpg"),
    );
    let mut depth_dirs = vec!["depth"];
    if bfx {
        depth_dirs.push("depth_bfx");
    }
    for dir in depth_dirs {
        put(
            root,
            &format!("{scene}/{dir}/SUN_depth.png"),
            &sun.join("SUN_depth.png"),
        );
    }
}

/// The TUM frame as a sequence: `rgb/`, `depth/` and their lists (with comment lines).
pub fn tum_sequence(root: &Path) {
    let tum = open3d("tum_rgbd");
    put(
        root,
        "rgb/1305031102.175304.png",
        &tum.join("TUM_color.png"),
    );
    put(
        root,
        "depth/1305031102.160407.png",
        &tum.join("TUM_depth.png"),
    );
    write(
        root,
        "rgb.txt",
        "# color images\n# file\n1305031102.175304 rgb/1305031102.175304.png\n",
    );
    write(
        root,
        "depth.txt",
        "# depth maps\n1305031102.160407 depth/1305031102.160407.png\n",
    );
}

/// The ARKit frame as an export: `wide/frame.jpg`, `lowres_depth/frame.png`.
pub fn arkit_export(root: &Path) {
    put(root, "wide/frame.jpg", &arkit_dir().join("image.jpg"));
    put(
        root,
        "lowres_depth/frame.png",
        &arkit_dir().join("arkit_depth.png"),
    );
}

/// The ids of Metric3D's NYUv2 frames.
pub const NYU_METRIC3D_IDS: [&str; 3] = ["00000", "00050", "00100"];

/// Metric3D's three NYUv2 frames as a generic folder: `rgb/<id>.jpg`, `gt/<id>.png` (mm).
pub fn nyu_gt_folder(root: &Path) {
    let nyu = nyu_metric3d();
    for id in NYU_METRIC3D_IDS {
        put(
            root,
            &format!("rgb/{id}.jpg"),
            &nyu.join(format!("rgb/rgb_{id}.jpg")),
        );
        put(
            root,
            &format!("gt/{id}.png"),
            &nyu.join(format!("depth/sync_depth_{id}.png")),
        );
    }
}

/// The KITTI frame as a generic folder (uint16 / 256 PNGs): `rgb/`, `sparse/` (velodyne_raw),
/// `gt/` (groundtruth), each `0000000005.png`, and `intrinsics.txt`.
pub fn kitti_folder(root: &Path) {
    let (dc, f) = (kitti_dc(), KITTI_FRAME);
    for (dir, file) in [
        ("rgb", "test_image.png"),
        ("sparse", "velodyne_raw_image_02.png"),
        ("gt", "groundtruth_image_02.png"),
    ] {
        put(root, &format!("{dir}/{f}.png"), &dc.join(file));
    }
    write(root, "intrinsics.txt", KITTI_K_TXT);
}
