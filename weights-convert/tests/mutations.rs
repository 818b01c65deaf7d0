//! Deterministic mutation testing: thousands of corrupted variants of the fixture checkpoints
//! (bytes flipped in the object pickle, in the legacy file, cut short) must each give an
//! error or a valid conversion, never a panic, and never allocate more than the file justifies
//! (a 4 TiB request would abort the test process).

use std::path::PathBuf;

use weights_convert::pickle::{self, Arena, Value};
use weights_convert::zip::ZipArchive;
use weights_convert::{state_dict, tensor, torch_format};

fn checkpoints() -> PathBuf {
    let fixtures = match std::env::var_os("DPROMPT_FIXTURES") {
        Some(d) if !d.is_empty() => PathBuf::from(d),
        _ => PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/data/fixtures"),
    };
    fixtures.join("checkpoints")
}

/// A small deterministic generator (64-bit LCG, high bits).
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> u64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        self.0 >> 33
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

/// Reads `data` as a whole checkpoint, down to every tensor's bytes.
fn exercise(data: &[u8]) {
    let Ok(ckpt) = torch_format::read(data) else {
        return;
    };
    let Ok(sd) = state_dict::select(&ckpt, None) else {
        return;
    };
    for t in &sd.tensors {
        let Some(storage) = ckpt.storages.get(t.decl.storage) else {
            continue;
        };
        if let Ok(v) = tensor::validate(&t.name, &t.decl, storage, ckpt.data) {
            // Bounded: a view can only address its storage (and broadcasts are small here).
            if v.numel() <= 1 << 24 {
                let mut sink = std::io::sink();
                let _ = v.write_to(v.dtype, &mut sink);
            }
        }
    }
}

fn mutate(base: &[u8], rng: &mut Lcg, range: std::ops::Range<usize>) -> Vec<u8> {
    let mut d = base.to_vec();
    for _ in 0..1 + rng.below(4) {
        let at = range.start + rng.below(range.len());
        d[at] = match rng.below(4) {
            0 => d[at] ^ (1 << rng.below(8)),
            1 => 0xff,
            2 => 0,
            _ => rng.next() as u8,
        };
    }
    d
}

#[test]
fn corrupted_object_pickles_never_panic() {
    let mut rng = Lcg(2024);
    for name in [
        "Depthprompting_depthformer_nyu.tar",
        "protocol4.pth",
        "strided_views.pth",
        "state_dict_bf16.pth",
    ] {
        let file = std::fs::read(checkpoints().join(name)).expect("fixture");
        let zip = ZipArchive::parse(&file).expect("zip");
        let entry = zip
            .entries()
            .iter()
            .find(|e| e.name.ends_with("/data.pkl"))
            .expect("data.pkl");
        let pkl = zip.read(entry).expect("read").to_vec();
        for i in 0..1500 {
            let d = mutate(&pkl, &mut rng, 0..pkl.len());
            let cut = if i % 5 == 0 {
                rng.below(d.len())
            } else {
                d.len()
            };
            let mut arena = Arena::default();
            let mut pid = |_: &Value, _: usize| Ok(Value::Storage(0));
            let _ = pickle::load(&d[..cut], 0, "fuzz", &mut arena, &mut pid);
        }
    }
}

#[test]
fn corrupted_legacy_files_never_panic() {
    let mut rng = Lcg(7);
    let base = std::fs::read(checkpoints().join("legacy_format.pth")).expect("fixture");
    // The pickles and storage headers are in the first few KiB; mutate there mostly.
    let head = base.len().min(4096);
    for i in 0..3000 {
        let range = if i % 10 == 0 { 0..base.len() } else { 0..head };
        let mut d = mutate(&base, &mut rng, range);
        if i % 7 == 0 {
            d.truncate(rng.below(d.len()));
        }
        exercise(&d);
    }
}

#[test]
fn corrupted_zip_structures_never_panic() {
    let mut rng = Lcg(99);
    let base = std::fs::read(checkpoints().join("depthformer_swinl_22k.pth")).expect("fixture");
    // The central directory and end records sit in the last ~1.2 KiB.
    let tail = base.len().saturating_sub(1500)..base.len();
    for i in 0..3000 {
        let mut d = mutate(&base, &mut rng, tail.clone());
        if i % 9 == 0 {
            d.truncate(rng.below(d.len()));
        }
        exercise(&d);
    }
}
