//! Hostile and faulty inputs through the release binaries (issue 19): outputs that would
//! overwrite an input are refused before anything runs, with the input's bytes unchanged
//! (`dprompt infer`, `convert-weights`); concurrent writers of one output leave whole files.
//! Every input is generated here.

use candle_dprompt::frame::DepthMap;
use dprompt_tests::dprompt_cli::{
    built_binary, dprompt_binary, output_text as text, path_arg as s, run_dprompt as run,
};
use dprompt_tools::io::atomic::is_temp_file;
use dprompt_tools::io::depth_png::write_depth_png;
use std::path::{Path, PathBuf};
use std::process::Command;

/// An RGB PNG of `w` x `h` with a pattern drawn from `seed`.
fn write_rgb(path: &Path, w: u32, h: u32, seed: u32) {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([
            (x.wrapping_mul(7) ^ seed) as u8,
            (y.wrapping_mul(5) + seed) as u8,
            ((x + y) ^ (seed * 3)) as u8,
        ])
    });
    img.save(path).expect("write rgb png");
}

/// A 16-bit depth PNG (mm) of `w` x `h` with one point in 97 measured, depths from `seed`.
fn write_sparse(path: &Path, w: usize, h: usize, seed: usize) {
    let data: Vec<f32> = (0..w * h)
        .map(|i| {
            if (i + seed) % 97 == 0 {
                0.5 + ((i * 31 + seed * 7) % 500) as f32 / 100.0
            } else {
                0.0
            }
        })
        .collect();
    let map = DepthMap::new(w, h, data).expect("map");
    write_depth_png(path, &map, 1000.0).expect("write sparse png");
}

fn infer_nearest(rgb: &Path, sparse: &Path, out: &Path) -> std::process::Output {
    run(&[
        "infer",
        "--quiet",
        "--method",
        "nearest",
        "--rgb",
        s(rgb),
        "--sparse",
        s(sparse),
        "--out",
        s(out),
    ])
}

fn read(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn infer_refuses_an_output_that_is_an_input_and_leaves_it_unchanged() {
    let dir = tempfile::tempdir().expect("tmp");
    let rgb = dir.path().join("frame.png");
    let sparse = dir.path().join("frame_depth.png");
    write_rgb(&rgb, 40, 30, 1);
    write_sparse(&sparse, 40, 30, 1);
    let (rgb_before, sparse_before) = (read(&rgb), read(&sparse));
    // The README's own naming: `<stem>_depth.png` is both the sparse input and an output.
    let o = infer_nearest(&rgb, &sparse, dir.path());
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("frame_depth.png") && err.contains("--sparse") && err.contains("refusing"),
        "{err}"
    );
    // Through a symlinked --out folder as well.
    #[cfg(unix)]
    {
        let link = dir.path().join("link");
        std::os::unix::fs::symlink(dir.path(), &link).expect("symlink");
        let o = infer_nearest(&rgb, &sparse, &link);
        assert_eq!(o.status.code(), Some(1), "{}", text(&o.stderr));
        assert!(text(&o.stderr).contains("--sparse"), "{}", text(&o.stderr));
    }
    assert_eq!(read(&sparse), sparse_before, "the sparse input was changed");
    assert_eq!(read(&rgb), rgb_before, "the RGB input was changed");
    assert!(
        !dir.path().join("frame_depth.npy").exists(),
        "nothing is written when an output clashes"
    );
    // Another folder works.
    let out = dir.path().join("out");
    let o = infer_nearest(&rgb, &sparse, &out);
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert!(out.join("frame_depth.npy").is_file());
}

#[test]
fn infer_finds_an_unwritable_output_before_running() {
    let dir = tempfile::tempdir().expect("tmp");
    let rgb = dir.path().join("a.png");
    let sparse = dir.path().join("a_sparse.png");
    write_rgb(&rgb, 16, 12, 2);
    write_sparse(&sparse, 16, 12, 2);
    let blocker = dir.path().join("not_a_folder");
    std::fs::write(&blocker, b"x").expect("write");
    // --method model without weights would exit 2 once the model is built: the --out
    // problem is reported first, with status 1.
    let o = run(&[
        "infer",
        "--quiet",
        "--rgb",
        s(&rgb),
        "--sparse",
        s(&sparse),
        "--out",
        s(&blocker),
    ]);
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("--out") && err.contains("not_a_folder") && err.contains("cannot write"),
        "{err}"
    );
    // One cause chain: the OS message appears once.
    let first = err.lines().next().unwrap_or_default();
    assert_eq!(err.matches("not a folder").count(), 1, "{err}");
    assert!(first.starts_with("error: "), "{err}");
}

#[test]
fn convert_weights_refuses_output_equal_to_input_and_keeps_the_checkpoint() {
    let fixture =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("data/fixtures/checkpoints/state_dict_f16.pth");
    let dir = tempfile::tempdir().expect("tmp");
    let pth = dir.path().join("r.pth");
    std::fs::copy(&fixture, &pth).expect("copy");
    let before = read(&pth);
    let bin = built_binary("convert-weights", "weights-convert");
    let mut cases: Vec<PathBuf> = vec![pth.clone(), dir.path().join("./sub/../r.pth")];
    std::fs::create_dir(dir.path().join("sub")).expect("mkdir");
    #[cfg(unix)]
    {
        let link = dir.path().join("link.safetensors");
        std::os::unix::fs::symlink(&pth, &link).expect("symlink");
        cases.push(link);
    }
    for out in &cases {
        let o = Command::new(&bin)
            .arg(&pth)
            .arg(out)
            .output()
            .expect("run convert-weights");
        let err = text(&o.stderr);
        assert!(!o.status.success(), "{}: {err}", out.display());
        assert!(
            err.contains("is the INPUT") && err.contains("r.pth"),
            "{}: {err}",
            out.display()
        );
        assert_eq!(
            read(&pth),
            before,
            "{}: the checkpoint changed",
            out.display()
        );
    }
    let ok = dir.path().join("r.safetensors");
    let o = Command::new(&bin).arg(&pth).arg(&ok).output().expect("run");
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert!(ok.is_file());
}

#[test]
fn concurrent_infer_runs_into_one_folder_leave_whole_files() {
    const WRITERS: usize = 8;
    let dir = tempfile::tempdir().expect("tmp");
    let (w, h) = (320, 240);
    // Writer i reads its own inputs (all with the stem `frame`), so that each writes different
    // bytes under the same output names; alone, writer i writes reference/i/.
    let mut inputs = Vec::new();
    let mut expected: Vec<Vec<(String, Vec<u8>)>> = Vec::new();
    for i in 0..WRITERS {
        let src = dir.path().join(format!("in{i}"));
        std::fs::create_dir(&src).expect("mkdir");
        let (rgb, sparse) = (src.join("frame.png"), src.join("frame_sparse.png"));
        write_rgb(&rgb, w, h, i as u32);
        write_sparse(&sparse, w as usize, h as usize, i);
        let reference = dir.path().join(format!("reference/{i}"));
        let o = infer_nearest(&rgb, &sparse, &reference);
        assert!(o.status.success(), "{}", text(&o.stderr));
        let mut files: Vec<(String, Vec<u8>)> = std::fs::read_dir(&reference)
            .expect("ls")
            .map(|e| {
                let p = e.expect("entry").path();
                (
                    p.file_name().expect("name").to_string_lossy().into_owned(),
                    read(&p),
                )
            })
            .collect();
        files.sort();
        expected.push(files);
        inputs.push((rgb, sparse));
    }
    let shared = dir.path().join("shared");
    for round in 0..3 {
        let children: Vec<_> = inputs
            .iter()
            .map(|(rgb, sparse)| {
                Command::new(dprompt_binary())
                    .args(["infer", "--quiet", "--method", "nearest", "--rgb"])
                    .arg(rgb)
                    .arg("--sparse")
                    .arg(sparse)
                    .arg("--out")
                    .arg(&shared)
                    .stdout(std::process::Stdio::piped())
                    .stderr(std::process::Stdio::piped())
                    .spawn()
                    .expect("spawn")
            })
            .collect();
        for c in children {
            let o = c.wait_with_output().expect("wait");
            assert!(o.status.success(), "round {round}: {}", text(&o.stderr));
        }
        for (name, _) in &expected[0] {
            let got = read(&shared.join(name));
            assert!(
                expected
                    .iter()
                    .any(|files| files.iter().any(|(n, b)| n == name && *b == got)),
                "round {round}: {name} is none of the writers' whole files"
            );
        }
        let temps: Vec<_> = std::fs::read_dir(&shared)
            .expect("ls")
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| is_temp_file(p))
            .collect();
        assert!(
            temps.is_empty(),
            "round {round}: temporary files left: {temps:?}"
        );
    }
}
