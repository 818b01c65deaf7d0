//! `DepthCompleter::load_resident` of an f16 safetensors file keeps the weight matrices f16 in
//! memory: the heap bytes the loaded completer holds are counted by a counting allocator (this
//! file is its own test binary, with this one test, so nothing else allocates beside it) and
//! compared with the bytes of the file's tensors at each precision.

use std::alloc::{GlobalAlloc, Layout, System};
use std::collections::HashMap;
use std::sync::atomic::{AtomicIsize, Ordering};

use candle_core::{DType, Device, Tensor};
use candle_dprompt::api::{DepthCompleter, Preset, Resident};
use candle_dprompt::weights::loader::SafetensorsFile;
use candle_dprompt::weights::resident::is_matrix_weight;

/// Live heap bytes of the process.
static LIVE: AtomicIsize = AtomicIsize::new(0);

struct Counting;

// SAFETY: forwards to the system allocator and only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        LIVE.fetch_add(l.size() as isize, Ordering::Relaxed);
        unsafe { System.alloc(l) }
    }
    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        LIVE.fetch_add(l.size() as isize, Ordering::Relaxed);
        unsafe { System.alloc_zeroed(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        LIVE.fetch_sub(l.size() as isize, Ordering::Relaxed);
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        LIVE.fetch_add(new as isize - l.size() as isize, Ordering::Relaxed);
        unsafe { System.realloc(p, l, new) }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// Heap bytes held by the completer `load` returns (measured around the call, the completer
/// alive).
fn held_by(load: impl FnOnce() -> DepthCompleter) -> (isize, DepthCompleter) {
    let before = LIVE.load(Ordering::SeqCst);
    let c = load();
    (LIVE.load(Ordering::SeqCst) - before, c)
}

#[test]
fn an_f16_file_stays_f16_in_memory() {
    let dev = Device::Cpu;
    let tiny = dprompt_tests::workspace_root().join("weights/tiny.safetensors");
    let file = SafetensorsFile::open(&tiny).expect("tiny weights");
    let (mut matrix_values, mut other_values) = (0usize, 0usize);
    let mut half: HashMap<String, Tensor> = HashMap::new();
    for (name, e) in file.tensors() {
        let n: usize = e.shape.iter().product();
        match is_matrix_weight(name, &e.shape) {
            true => matrix_values += n,
            false => other_values += n,
        }
        let t = file.tensor(name, DType::F32, &dev).expect("tensor");
        half.insert(name.clone(), t.to_dtype(DType::F16).expect("f16"));
    }
    drop(file);
    let dir = tempfile::tempdir().expect("tempdir");
    let f16_path = dir.path().join("tiny-f16.safetensors");
    candle_core::safetensors::save(&half, &f16_path).expect("save f16");
    drop(half);

    let load = |r: Resident| {
        DepthCompleter::load_resident(Some(&f16_path), Preset::Tiny, &dev, DType::F32, r)
            .unwrap_or_else(|e| panic!("load {r}: {e}"))
    };
    let (f32_bytes, f32_model) = held_by(|| load(Resident::F32));
    let (f16_bytes, f16_model) = held_by(|| load(Resident::F16));
    let f32_weights = 4 * (matrix_values + other_values);
    let f16_weights = 2 * matrix_values + 4 * other_values;
    println!(
        "tiny model, f16 file: {matrix_values} matrix values, {other_values} others; held: \
         f32 resident {f32_bytes} B (weights {f32_weights} B), f16 resident {f16_bytes} B \
         (weights {f16_weights} B)"
    );
    // f32 resident: one f32 copy of every weight (the conv layers keep only their prepared
    // form) and little else.
    assert!(f32_bytes as f64 >= 0.95 * f32_weights as f64, "{f32_bytes}");
    assert!(f32_bytes as f64 <= 1.25 * f32_weights as f64, "{f32_bytes}");
    // f16 resident: the matrices in two bytes each, never widened into a kept f32 copy: the
    // bytes saved are (nearly) two per matrix value (what else a loaded model holds, its
    // structs, zero biases, the merged decoder heads, is the same at both precisions).
    let saved = f32_bytes - f16_bytes;
    assert!(
        saved as f64 >= 0.85 * (2 * matrix_values) as f64,
        "f16 resident holds {f16_bytes} B against f32's {f32_bytes} B: {saved} B saved, \
         expected about {} B",
        2 * matrix_values
    );
    assert!(
        f16_bytes * 100 < f32_bytes * 65,
        "{f16_bytes} vs {f32_bytes}"
    );

    // Both predict, and alike.
    let rgb = image::RgbImage::from_fn(96, 64, |x, y| image::Rgb([x as u8 * 2, y as u8 * 3, 90]));
    let points: Vec<(usize, usize, f32)> = (0..40)
        .map(|i| ((7 * i) % 96, (5 * i) % 64, 2.0 + 0.05 * i as f32))
        .collect();
    let sparse = candle_dprompt::api::SparseDepth::from_points(96, 64, &points).expect("points");
    let a = f32_model.complete(&rgb, &sparse).expect("f32");
    let b = f16_model.complete(&rgb, &sparse).expect("f16");
    let (a, b) = (a.depth.data(), b.depth.data());
    let num: f64 = a.iter().zip(b).map(|(x, y)| f64::from(x - y).powi(2)).sum();
    let den: f64 = a.iter().map(|x| f64::from(*x).powi(2)).sum();
    let rel = (num / den).sqrt();
    println!("tiny model, relative RMS f16 vs f32 resident: {rel:.2e}");
    assert!(rel < 1e-2, "{rel}");
}
