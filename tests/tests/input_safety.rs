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
            if (i + seed).is_multiple_of(97) {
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

/// CRC-32 (IEEE) of `bytes`, for PNG chunks.
fn crc32(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c ^= u32::from(b);
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

/// A DEFLATE bit stream, least significant bit first.
#[derive(Default)]
struct Bits {
    out: Vec<u8>,
    acc: u64,
    n: u32,
}

impl Bits {
    fn put(&mut self, value: u32, nbits: u32) {
        self.acc |= u64::from(value) << self.n;
        self.n += nbits;
        while self.n >= 8 {
            self.out.push(self.acc as u8);
            self.acc >>= 8;
            self.n -= 8;
        }
    }

    /// A Huffman code, which DEFLATE packs most significant bit first.
    fn code(&mut self, code: u32, len: u32) {
        let rev = (0..len).fold(0, |r, i| r | (((code >> i) & 1) << (len - 1 - i)));
        self.put(rev, len);
    }

    fn finish(mut self) -> Vec<u8> {
        if self.n > 0 {
            self.out.push(self.acc as u8);
        }
        self.out
    }
}

/// A zlib stream of `n` zero bytes in one fixed-Huffman block: a literal 0, then matches of
/// length 258 at distance 1 (13 bits for 258 bytes), the rest as literals.
fn zlib_zeros(n: u64) -> Vec<u8> {
    let mut b = Bits::default();
    b.put(1, 1); // BFINAL
    b.put(1, 2); // BTYPE 01: fixed Huffman codes
    b.code(0x30, 8); // literal 0
    let mut left = n - 1;
    while left >= 258 {
        b.code(0xC5, 8); // length code 285 = 258
        b.code(0, 5); // distance code 0 = 1
        left -= 258;
    }
    for _ in 0..left {
        b.code(0x30, 8);
    }
    b.code(0, 7); // end of block (256)
    let mut out = vec![0x78, 0x01];
    out.extend(b.finish());
    let adler = ((n % 65521) << 16) | 1;
    out.extend((adler as u32).to_be_bytes());
    out
}

/// A valid 8-bit greyscale PNG of `w` x `h` black pixels, a few KB per 100 MP.
fn black_png(w: u32, h: u32) -> Vec<u8> {
    let chunk = |out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]| {
        out.extend((data.len() as u32).to_be_bytes());
        let mut body = kind.to_vec();
        body.extend_from_slice(data);
        out.extend_from_slice(&body);
        out.extend(crc32(&body).to_be_bytes());
    };
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = w.to_be_bytes().to_vec();
    ihdr.extend(h.to_be_bytes());
    ihdr.extend([8, 0, 0, 0, 0]); // 8-bit, greyscale, deflate, adaptive filters, no interlace
    chunk(&mut out, b"IHDR", &ihdr);
    chunk(
        &mut out,
        b"IDAT",
        &zlib_zeros(u64::from(h) * (1 + u64::from(w))),
    );
    chunk(&mut out, b"IEND", &[]);
    out
}

/// Runs `dprompt args...` and returns (exit status, stderr, peak RSS of the child in MiB).
#[cfg(target_os = "linux")]
// The child is reaped by wait4, which std does not know about.
#[allow(clippy::zombie_processes)]
fn run_measured(args: &[&str], dir: &Path) -> (i32, String, f64) {
    let err_path = dir.join("stderr.txt");
    let err_file = std::fs::File::create(&err_path).expect("stderr file");
    let child = Command::new(dprompt_binary())
        .args(args)
        .stdout(std::process::Stdio::null())
        .stderr(err_file)
        .spawn()
        .expect("spawn dprompt");
    let mut status = 0;
    // SAFETY: an all-zero rusage is a valid value; wait4 fills it for this child only.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: waits for our own child; the pointers are to live locals.
    let pid = unsafe { libc::wait4(child.id() as libc::pid_t, &mut status, 0, &mut usage) };
    assert_eq!(pid, child.id() as libc::pid_t, "wait4");
    let code = if libc::WIFEXITED(status) {
        libc::WEXITSTATUS(status)
    } else {
        -1
    };
    let stderr = std::fs::read_to_string(&err_path).expect("stderr");
    // ru_maxrss is in KiB on Linux.
    (code, stderr, usage.ru_maxrss as f64 / 1024.0)
}

#[test]
fn the_bomb_generator_makes_valid_pngs() {
    let small = black_png(64, 48);
    let img = image::load_from_memory(&small).expect("decodes");
    assert_eq!((img.width(), img.height()), (64, 48));
    assert!(img.to_luma8().into_raw().iter().all(|&v| v == 0));
    assert!(black_png(20_000, 20_000).len() < 4 << 20, "a small file");
}

#[cfg(target_os = "linux")]
#[test]
fn a_20000x20000_png_bomb_is_refused_with_bounded_memory() {
    let dir = tempfile::tempdir().expect("tmp");
    let bomb = dir.path().join("bomb.png");
    std::fs::write(&bomb, black_png(20_000, 20_000)).expect("write bomb");
    let csv = dir.path().join("bomb.csv");
    std::fs::write(&csv, "x,y,depth_m\n10,10,1.5\n19990,19990,2.0\n").expect("csv");
    let out = dir.path().join("out");
    let (code, err, peak_mib) = run_measured(
        &[
            "infer",
            "--quiet",
            "--method",
            "nearest",
            "--accept-grey",
            "--rgb",
            s(&bomb),
            "--sparse",
            s(&csv),
            "--out",
            s(&out),
        ],
        dir.path(),
    );
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("bomb.png") && err.contains("20000x20000") && err.contains("--max-pixels"),
        "{err}"
    );
    assert!(peak_mib < 200.0, "peak RSS {peak_mib:.0} MiB");
    assert!(!out.join("bomb_depth.npy").exists());
    // As the sparse input (a 16-bit depth map is expected there, the budget comes first).
    let rgb = dir.path().join("small.png");
    write_rgb(&rgb, 64, 48, 3);
    // `infer` on the small frame with `sparse` as its sparse input, measured.
    let with_sparse = |sparse: &Path| {
        run_measured(
            &[
                "infer",
                "--quiet",
                "--method",
                "nearest",
                "--rgb",
                s(&rgb),
                "--sparse",
                s(sparse),
                "--out",
                s(&out),
            ],
            dir.path(),
        )
    };
    let (code, err, peak_mib) = with_sparse(&bomb);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("bomb.png") && err.contains("20000x20000"),
        "{err}"
    );
    assert!(peak_mib < 200.0, "peak RSS {peak_mib:.0} MiB");
    // An .npy whose header claims 10^10 values.
    let npy = dir.path().join("claims.npy");
    let mut header =
        "{'descr': '<f4', 'fortran_order': False, 'shape': (100000, 100000), }".to_string();
    while !(10 + header.len() + 1).is_multiple_of(64) {
        header.push(' ');
    }
    header.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend((header.len() as u16).to_le_bytes());
    bytes.extend(header.as_bytes());
    bytes.extend([0u8; 64]);
    std::fs::write(&npy, bytes).expect("npy");
    let (code, err, peak_mib) = with_sparse(&npy);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("claims.npy") && err.contains("10000000000"),
        "{err}"
    );
    assert!(peak_mib < 200.0, "peak RSS {peak_mib:.0} MiB");
}

#[test]
fn truncated_images_and_wrong_colour_types_are_refused_naming_the_file() {
    let dir = tempfile::tempdir().expect("tmp");
    let (w, h) = (64u32, 48u32);
    let sparse = dir.path().join("sparse.png");
    write_sparse(&sparse, w as usize, h as usize, 4);
    let pixels: Vec<u8> = (0..w * h * 3).map(|i| (i * 13 % 251) as u8).collect();
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new(&mut jpeg)
        .encode(&pixels, w, h, image::ExtendedColorType::Rgb8)
        .expect("jpeg");
    let png_path = dir.path().join("whole.png");
    write_rgb(&png_path, w, h, 4);
    let png = read(&png_path);
    let out = dir.path().join("out");
    let mut cases: Vec<(PathBuf, &str)> = Vec::new();
    for (name, bytes, needle) in [
        ("cut.jpg", &jpeg[..jpeg.len() * 2 / 3], "truncated"),
        ("cut.png", &png[..png.len() / 2], "truncated"),
        ("no_iend.png", &png[..png.len() - 12], "IEND"),
    ] {
        let p = dir.path().join(name);
        std::fs::write(&p, bytes).expect("write");
        cases.push((p, needle));
    }
    let deep = dir.path().join("depth16.png");
    write_sparse(&deep, w as usize, h as usize, 5);
    cases.push((deep, "16-bit greyscale"));
    let grey = dir.path().join("grey.png");
    image::GrayImage::from_pixel(w, h, image::Luma([90]))
        .save(&grey)
        .expect("grey");
    cases.push((grey.clone(), "--accept-grey"));
    for (rgb, needle) in &cases {
        let o = infer_nearest(rgb, &sparse, &out);
        let err = text(&o.stderr);
        let name = rgb.file_name().and_then(|n| n.to_str()).unwrap_or_default();
        assert_eq!(o.status.code(), Some(1), "{name}: {err}");
        assert!(err.contains(name) && err.contains(needle), "{name}: {err}");
    }
    // The whole files are read; grey with the flag.
    let jpg = dir.path().join("whole.jpg");
    std::fs::write(&jpg, &jpeg).expect("write");
    for rgb in [&jpg, &png_path] {
        let o = infer_nearest(rgb, &sparse, &out);
        assert!(o.status.success(), "{}", text(&o.stderr));
    }
    let o = run(&[
        "infer",
        "--quiet",
        "--method",
        "nearest",
        "--accept-grey",
        "--rgb",
        s(&grey),
        "--sparse",
        s(&sparse),
        "--out",
        s(&out),
    ]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    // A truncated depth PNG as the sparse input is refused too.
    let cut_sparse = dir.path().join("cut_sparse.png");
    let sp = read(&sparse);
    std::fs::write(&cut_sparse, &sp[..sp.len() - 12]).expect("write");
    let o = infer_nearest(&png_path, &cut_sparse, &out);
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("cut_sparse.png") && err.contains("IEND"),
        "{err}"
    );
}

/// `weights/tiny.safetensors` with `edit(key's header entry, key's data bytes)` applied to the
/// tensor `key`, written to `out`.
fn edited_tiny(out: &Path, key: &str, edit: impl FnOnce(&mut serde_json::Value, &mut [u8])) {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("../weights/tiny.safetensors");
    let mut bytes = read(&src);
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    let mut header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(&bytes[8..8 + n]).expect("header");
    let entry = header.get_mut(key).expect("key in tiny weights");
    let offsets: Vec<usize> = entry["data_offsets"]
        .as_array()
        .expect("offsets")
        .iter()
        .map(|v| v.as_u64().expect("offset") as usize)
        .collect();
    let mut data = bytes[8 + n + offsets[0]..8 + n + offsets[1]].to_vec();
    edit(entry, &mut data);
    bytes[8 + n + offsets[0]..8 + n + offsets[1]].copy_from_slice(&data);
    let mut text = serde_json::to_vec(&header).expect("json");
    assert!(text.len() <= n, "edited header longer than the original");
    text.resize(n, b' ');
    bytes[8..8 + n].copy_from_slice(&text);
    std::fs::write(out, bytes).expect("write weights");
}

#[test]
fn weights_of_the_wrong_dtype_or_with_nan_are_refused_naming_key_and_file() {
    let dir = tempfile::tempdir().expect("tmp");
    let rgb = dir.path().join("f.png");
    let sparse = dir.path().join("f_sparse.png");
    write_rgb(&rgb, 96, 64, 6);
    write_sparse(&sparse, 96, 64, 6);
    let key = "conv1_dep.0.weight";
    let relabelled = dir.path().join("relabelled.safetensors");
    edited_tiny(&relabelled, key, |e, _| {
        assert_eq!(e["dtype"], "F32");
        e["dtype"] = serde_json::Value::from("I32");
    });
    let nan = dir.path().join("nan.safetensors");
    edited_tiny(&nan, key, |_, data| {
        data[4..8].copy_from_slice(&f32::NAN.to_le_bytes());
        data[12..16].copy_from_slice(&f32::INFINITY.to_le_bytes());
    });
    let out = dir.path().join("out");
    let infer = |weights: &Path, extra: &[&str]| {
        let mut args = vec![
            "infer",
            "--quiet",
            "--preset",
            "tiny",
            "--weights",
            s(weights),
            "--rgb",
            s(&rgb),
            "--sparse",
            s(&sparse),
            "--out",
            s(&out),
        ];
        args.extend_from_slice(extra);
        run(&args)
    };
    let o = infer(&relabelled, &[]);
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("relabelled.safetensors") && err.contains(key) && err.contains("I32"),
        "{err}"
    );
    let o = infer(&nan, &[]);
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("nan.safetensors")
            && err.contains(key)
            && err.contains("2 of ")
            && err.contains("NaN"),
        "{err}"
    );
    // The scan can be turned off; the dtype check cannot.
    let o = infer(&nan, &["--skip-weight-scan"]);
    assert!(
        !text(&o.stderr).contains("NaN or infinite"),
        "{}",
        text(&o.stderr)
    );
    let o = infer(&relabelled, &["--skip-weight-scan"]);
    assert!(text(&o.stderr).contains("I32"), "{}", text(&o.stderr));
    // The untouched file runs.
    let tiny = Path::new(env!("CARGO_MANIFEST_DIR")).join("../weights/tiny.safetensors");
    let o = infer(&tiny, &[]);
    assert!(o.status.success(), "{}", text(&o.stderr));
}

#[test]
fn convert_weights_refuses_integer_and_nan_tensors_naming_them() {
    let fixture =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("data/fixtures/checkpoints/legacy_format.pth");
    let bytes = read(&fixture);
    let dir = tempfile::tempdir().expect("tmp");
    let bin = built_binary("convert-weights", "weights-convert");
    let convert = |input: &Path, extra: &[&str]| {
        let out = input.with_extension("safetensors");
        let o = Command::new(&bin)
            .arg(input)
            .arg(&out)
            .args(extra)
            .output()
            .expect("run convert-weights");
        (o, out)
    };
    // The legacy format has no checksums: its float storages become int32 storages of the
    // same size by renaming the storage class.
    let pos = bytes
        .windows(12)
        .position(|w| w == b"FloatStorage")
        .expect("a float storage");
    let mut ints = bytes[..pos].to_vec();
    ints.extend_from_slice(b"IntStorage");
    ints.extend_from_slice(&bytes[pos + 12..]);
    let ints_path = dir.path().join("ints.pth");
    std::fs::write(&ints_path, &ints).expect("write");
    let (o, out) = convert(&ints_path, &["--kind", "depthprompting"]);
    let err = text(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("ints.pth") && err.contains("int32") && err.contains("is stored as"),
        "{err}"
    );
    assert!(!out.exists(), "nothing written");
    // NaN in the first float storage.
    let ckpt = weights_convert::torch_format::read(&bytes).expect("fixture reads");
    let storage = ckpt
        .storages
        .iter()
        .find(|s| s.dtype == weights_convert::DType::F32)
        .expect("a float storage");
    let range = storage.bytes.clone().expect("legacy storage bytes");
    let base = ckpt.data.as_ptr() as usize - bytes.as_ptr() as usize;
    let at = base + range.start;
    let mut nan = bytes.clone();
    nan[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    let nan_path = dir.path().join("nan.pth");
    std::fs::write(&nan_path, &nan).expect("write");
    let (o, out) = convert(&nan_path, &[]);
    let err = text(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("nan.pth") && err.contains("NaN or infinite") && err.contains("tensor "),
        "{err}"
    );
    assert!(!out.exists(), "nothing written");
    let (o, out) = convert(&nan_path, &["--allow-non-finite"]);
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert!(out.is_file());
}

/// The cost of the weights' value scan on an official-size file (procedural NYU weights, f32,
/// 1.3 GB): `cargo test --release -p dprompt-tests --test input_safety -- --ignored
/// --nocapture scan_cost`. Prints the scan alone and `DepthCompleter::load` with and without
/// it (the file warm in the page cache; the best of three).
#[test]
#[ignore = "measurement: writes a 1.3 GB file"]
fn scan_cost_on_official_size_weights() {
    use candle_core::{DType, Device, Tensor};
    use candle_dprompt::api::{DepthCompleter, Preset};
    use candle_dprompt::weights::loader::{set_value_scan, SafetensorsFile};
    use candle_dprompt::weights::procedural::ProceduralWeights;
    use candle_dprompt::weights::recording::RecordingBackend;
    use std::time::Instant;
    let dev = Device::Cpu;
    let dir = tempfile::tempdir().expect("tmp");
    let path = dir.path().join("nyu_procedural.safetensors");
    let (vb, log) = RecordingBackend::var_builder(ProceduralWeights::fixtures(1), DType::F32, &dev);
    drop(
        candle_dprompt::model::DepthPrompting::new(
            &candle_dprompt::config::DepthPromptConfig::nyu(),
            vb,
        )
        .expect("keys"),
    );
    let gen = ProceduralWeights::fixtures(1);
    let mut tensors: std::collections::HashMap<String, Tensor> = Default::default();
    for (k, s) in log.shapes() {
        tensors.insert(k.clone(), gen.tensor(&k, &s, &dev).expect("tensor"));
    }
    candle_core::safetensors::save(&tensors, &path).expect("save");
    drop(tensors);
    let size = std::fs::metadata(&path).expect("meta").len();
    let best = |f: &dyn Fn()| {
        (0..3)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .fold(f64::INFINITY, f64::min)
    };
    let file = SafetensorsFile::open(&path).expect("open");
    let keys: Vec<String> = file.tensors().keys().cloned().collect();
    let scan = best(&|| assert!(keys.iter().all(|k| file.value_problem(k).is_none())));
    let load = |on: bool| {
        set_value_scan(on);
        best(&|| {
            DepthCompleter::load(Some(&path), Preset::Nyu, &dev, DType::F32).expect("load");
        })
    };
    let without = load(false);
    let with = load(true);
    set_value_scan(true);
    println!(
        "official-size NYU weights, {:.2} GB f32, {} tensors: scan {scan:.3} s; \
         DepthCompleter::load {with:.3} s with the scan, {without:.3} s without",
        size as f64 / 1e9,
        keys.len()
    );
    assert!(scan < with, "the scan is part of the load");
}

/// The KITTI raw calibration folder of the test data, copied to `dir` with `edit` applied to
/// (file name, text).
fn edited_calib(dir: &Path, edit: impl Fn(&str, String) -> String) -> PathBuf {
    let src = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("data/frames/kitti_dc/andreaconti_torch_kitti/tests/test_data/raw");
    let out = dir.join("calib");
    std::fs::create_dir_all(&out).expect("mkdir");
    for name in ["calib_cam_to_cam.txt", "calib_velo_to_cam.txt"] {
        let text = std::fs::read_to_string(src.join(name)).expect("calib");
        std::fs::write(out.join(name), edit(name, text)).expect("write calib");
    }
    out
}

#[test]
fn messages_name_the_right_key_file_and_flag() {
    let dir = tempfile::tempdir().expect("tmp");
    let rgb = dir.path().join("scan.png");
    write_rgb(&rgb, 1242, 375, 7);
    // A Velodyne scan of a few points in front of the car.
    let scan = dir.path().join("scan.bin");
    let points: Vec<u8> = (0..200)
        .flat_map(|i| [5.0 + i as f32 * 0.2, (i % 7) as f32 - 3.0, -1.0, 0.5])
        .flat_map(f32::to_le_bytes)
        .collect();
    std::fs::write(&scan, points).expect("scan");
    let out = dir.path().join("out");
    let infer_scan = |calib: &Path| {
        run(&[
            "infer",
            "--quiet",
            "--preset",
            "kitti",
            "--method",
            "nearest",
            "--rgb",
            s(&rgb),
            "--sparse",
            s(&scan),
            "--calib",
            s(calib),
            "--out",
            s(&out),
        ])
    };
    // A calibration value that is not a number: named as such, with its file and line.
    let calib = edited_calib(dir.path(), |name, text| {
        if name == "calib_cam_to_cam.txt" {
            text.replacen("P_rect_02: 7.215377e+02", "P_rect_02: 7.215377e+O2", 1)
        } else {
            text
        }
    });
    let o = infer_scan(&calib);
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("calib_cam_to_cam.txt:")
            && err.contains("P_rect_02")
            && err.contains("\"7.215377e+O2\" is not a number"),
        "{err}"
    );
    assert!(!err.contains("missing"), "{err}");
    // A NaN: the file is named.
    let calib = edited_calib(dir.path(), |name, text| {
        if name == "calib_velo_to_cam.txt" {
            text.replacen("T: -4.069766e-03", "T: nan", 1)
        } else {
            text
        }
    });
    let o = infer_scan(&calib);
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("calib_velo_to_cam.txt:") && err.contains("'T'") && err.contains("not finite"),
        "{err}"
    );
    // The unmodified calibration runs.
    let calib = edited_calib(dir.path(), |_, text| text);
    let o = infer_scan(&calib);
    assert!(o.status.success(), "{}", text(&o.stderr));

    // An OS error says its cause once.
    let missing = dir.path().join("no_such_frame.png");
    let sparse = dir.path().join("s.png");
    write_sparse(&sparse, 16, 12, 3);
    let o = infer_nearest(&missing, &sparse, &out);
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("no_such_frame.png"), "{err}");
    assert_eq!(err.matches("No such file or directory").count(), 1, "{err}");

    // The PyTorch checkpoint hint: a --check convert-weights accepts, or none for tiny.
    let pth = dir.path().join("Depthprompting_depthformer_nyu.tar");
    std::fs::write(&pth, b"not read").expect("write");
    let small = dir.path().join("small.png");
    write_rgb(&small, 16, 12, 3);
    for (preset, want, unwanted) in [
        ("nyu", "--check nyu", "--check tiny"),
        ("tiny", "--kind depthprompting`", "--check"),
    ] {
        let o = run(&[
            "infer",
            "--quiet",
            "--preset",
            preset,
            "--weights",
            s(&pth),
            "--rgb",
            s(&small),
            "--sparse",
            s(&sparse),
            "--out",
            s(&out),
        ]);
        let err = text(&o.stderr);
        assert!(!o.status.success(), "{err}");
        assert!(
            err.contains("convert-weights") && err.contains(want),
            "{preset}: {err}"
        );
        assert!(!err.contains(unwanted), "{preset}: {err}");
    }
    let help = text(
        &Command::new(built_binary("convert-weights", "weights-convert"))
            .arg("--help")
            .output()
            .expect("help")
            .stdout,
    );
    assert!(help.contains("nyu") && !help.contains("tiny"), "{help}");
}

#[test]
fn sparse_points_beyond_the_presets_range_are_dropped_and_counted() {
    let dir = tempfile::tempdir().expect("tmp");
    let rgb = dir.path().join("far.png");
    write_rgb(&rgb, 40, 30, 8);
    let csv = dir.path().join("far.csv");
    std::fs::write(&csv, "x,y,depth_m\n1,1,1.5\n5,5,2.5\n9,9,1e30\n20,20,25\n").expect("csv");
    let out = dir.path().join("out");
    let o = run(&[
        "infer",
        "--quiet",
        "--method",
        "nearest",
        "--rgb",
        s(&rgb),
        "--sparse",
        s(&csv),
        "--out",
        s(&out),
    ]);
    let err = text(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("dropped 2 sparse point(s) beyond 20 m"),
        "{err}"
    );
    assert!(
        text(&o.stdout).contains("2 sparse points"),
        "{}",
        text(&o.stdout)
    );
    let depth = dprompt_tools::io::npy::read_depth_npy(&out.join("far_depth.npy")).expect("npy");
    assert!(
        depth.data().iter().all(|&v| v <= 2.5),
        "no far point was used"
    );
    // --max-sparse-depth raises the limit; a limit under every point leaves none.
    let o = run(&[
        "infer",
        "--quiet",
        "--method",
        "nearest",
        "--max-sparse-depth",
        "30",
        "--rgb",
        s(&rgb),
        "--sparse",
        s(&csv),
        "--out",
        s(&out),
    ]);
    let err = text(&o.stderr);
    assert!(
        o.status.success() && err.contains("dropped 1 sparse point(s) beyond 30 m"),
        "{err}"
    );
    let o = run(&[
        "infer",
        "--quiet",
        "--method",
        "nearest",
        "--max-sparse-depth",
        "1",
        "--rgb",
        s(&rgb),
        "--sparse",
        s(&csv),
        "--out",
        s(&out),
    ]);
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("far.csv") && err.contains("all 4 points lie beyond"),
        "{err}"
    );
}

/// `dprompt eval --quiet --dataset folder --root ROOT --methods nearest EXTRA...`.
fn eval_nearest(root: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "eval",
        "--quiet",
        "--dataset",
        "folder",
        "--root",
        s(root),
        "--methods",
        "nearest",
    ];
    args.extend_from_slice(extra);
    run(&args)
}

#[test]
fn eval_on_error_stops_by_default_and_skip_lists_the_frame() {
    let dir = tempfile::tempdir().expect("tmp");
    let root = dir.path().join("frames");
    for sub in ["rgb", "gt"] {
        std::fs::create_dir_all(root.join(sub)).expect("mkdir");
    }
    let (w, h) = (48u32, 32u32);
    for i in 0..3 {
        let gt: Vec<f32> = (0..w * h)
            .map(|p| 1.0 + ((p + i) % 40) as f32 / 10.0)
            .collect();
        let gt = DepthMap::new(w as usize, h as usize, gt).expect("gt");
        write_depth_png(&root.join(format!("gt/{i:04}.png")), &gt, 1000.0).expect("gt png");
        write_rgb(&root.join(format!("rgb/{i:04}.png")), w, h, i);
    }
    // Frame 0001's image is cut short.
    let bad = root.join("rgb/0001.png");
    let bytes = read(&bad);
    std::fs::write(&bad, &bytes[..bytes.len() / 2]).expect("truncate");
    let eval = |out: &Path, extra: &[&str]| {
        let mut args = vec!["--samples", "50", "--out", s(out)];
        args.extend_from_slice(extra);
        eval_nearest(&root, &args)
    };
    let out = dir.path().join("stop");
    let o = eval(&out, &[]);
    let err = text(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("0001.png") && err.contains("truncated"),
        "{err}"
    );
    let out = dir.path().join("skip");
    let o = eval(&out, &["--on-error", "skip"]);
    let (stdout, err) = (text(&o.stdout), text(&o.stderr));
    assert!(o.status.success(), "{err}");
    assert!(stdout.contains("2 frames, 1 skipped on error"), "{stdout}");
    let json: serde_json::Value =
        serde_json::from_slice(&read(&out.join("eval.json"))).expect("eval.json");
    assert_eq!(json["frames"], 2, "the skipped frame is not averaged");
    let skipped = json["skipped_frames"].as_array().expect("skipped_frames");
    assert_eq!(skipped.len(), 1, "{json}");
    assert_eq!(skipped[0]["id"], "0001");
    assert_eq!(skipped[0]["position"], 1);
    let reason = skipped[0]["reason"].as_str().unwrap_or_default();
    assert!(
        reason.contains("0001.png") && reason.contains("truncated"),
        "{reason}"
    );
    let images = &json["settings"][0]["results"][0]["images"];
    assert_eq!(images, 2, "{json}");
    // Fixed, the same command resumes and evaluates the frame it skipped.
    write_rgb(&bad, w, h, 1);
    let o = eval(&out, &["--on-error", "skip"]);
    let stdout = text(&o.stdout);
    assert!(o.status.success(), "{}", text(&o.stderr));
    assert!(
        stdout.contains("3 frames") && !stdout.contains("skipped on error"),
        "{stdout}"
    );
    let json: serde_json::Value =
        serde_json::from_slice(&read(&out.join("eval.json"))).expect("eval.json");
    assert!(json.get("skipped_frames").is_none(), "{json}");
}

#[test]
fn eval_drops_shipped_sparse_points_beyond_the_range_with_a_warning() {
    let dir = tempfile::tempdir().expect("tmp");
    let root = dir.path().join("frames");
    for sub in ["rgb", "sparse", "gt"] {
        std::fs::create_dir_all(root.join(sub)).expect("mkdir");
    }
    let (w, h) = (48usize, 32usize);
    let gt = DepthMap::new(w, h, vec![2.0; w * h]).expect("gt");
    write_depth_png(&root.join("gt/0000.png"), &gt, 1000.0).expect("gt png");
    write_rgb(&root.join("rgb/0000.png"), w as u32, h as u32, 3);
    // Three points at 2 m and one at 60 m (beyond the nyu preset's 20 m).
    let mut sparse = vec![0f32; w * h];
    for (i, z) in [(100, 2.0), (500, 2.0), (900, 2.0), (1300, 60.0)] {
        sparse[i] = z;
    }
    let sparse = DepthMap::new(w, h, sparse).expect("sparse");
    write_depth_png(&root.join("sparse/0000.png"), &sparse, 1000.0).expect("sparse png");
    let eval = |extra: &[&str]| eval_nearest(&root, extra);
    let o = eval(&[]);
    let (stdout, err) = (text(&o.stdout), text(&o.stderr));
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("frame 0000: dropped 1 sparse point(s) beyond --max-sparse-depth 20 m"),
        "{err}"
    );
    // Without the far point, nearest fill of three exact points on a flat 2 m wall is exact.
    let rmse_line = stdout
        .lines()
        .find(|l| l.contains("nearest"))
        .unwrap_or_else(|| panic!("{stdout}"));
    assert!(rmse_line.contains("0.0000"), "{stdout}");
    // A limit above the point keeps it (and says nothing).
    let o = eval(&["--max-sparse-depth", "100"]);
    let err = text(&o.stderr);
    assert!(o.status.success() && !err.contains("dropped"), "{err}");
}
