//! Memory bounded by the work, not by numbers in a file: a dataset whose metadata claims
//! enormous sizes (episode and frame counts, an image shape of 100,000 x 100,000) is opened
//! and read under a counting allocator, and the most memory the reader holds at once stays
//! under a small bound while it refuses (or reads) the dataset.
//!
//! One test in this binary, so no other test's allocations are counted.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use serde_json::Value;
use std::alloc::{GlobalAlloc, Layout, System};
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use valuerl_data::Dataset;

/// The system allocator, counting the bytes held now and the most held since the last reset.
struct Counting;

static HELD: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

// SAFETY: every call is forwarded to the system allocator unchanged; the counters are only
// bookkeeping.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: forwarded as is.
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let now = HELD.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
            PEAK.fetch_max(now, Ordering::Relaxed);
        }
        p
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded as is.
        unsafe { System.dealloc(ptr, layout) };
        HELD.fetch_sub(layout.size(), Ordering::Relaxed);
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// The most bytes held at once above what was held before, while `f` runs.
fn peak_during<T>(f: impl FnOnce() -> T) -> (T, usize) {
    let before = HELD.load(Ordering::Relaxed);
    PEAK.store(before, Ordering::Relaxed);
    let out = f();
    (out, PEAK.load(Ordering::Relaxed).saturating_sub(before))
}

/// An edit of `info.json`.
type Edit = Box<dyn FnOnce(&mut Value)>;

/// The lerobot-made image fixture with `edit` applied to its `info.json`.
fn fixture_with(dir: &Path, name: &str, edit: impl FnOnce(&mut Value)) -> std::path::PathBuf {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot_v30_images");
    let root = dir.join(name);
    valuerl_fs::copy_tree(&src, &root).unwrap();
    let info = root.join("meta/info.json");
    let mut v: Value = serde_json::from_slice(&std::fs::read(&info).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(&info, serde_json::to_vec_pretty(&v).unwrap()).unwrap();
    root
}

/// Opens `root` and reads every episode with its images: whether all of it read.
fn open_and_read(root: &Path) -> Result<(), String> {
    let ds = Dataset::open(root).map_err(|e| e.to_string())?;
    for m in &ds.episodes {
        ds.episode(m.episode_index, true)
            .map_err(|e| e.to_string())?;
    }
    Ok(())
}

#[test]
fn numbers_in_metadata_do_not_size_allocations() {
    const BOUND: usize = 32 << 20;
    // The counter sees what is held: a 64 MiB buffer shows as 64 MiB.
    let (_, big) = peak_during(|| std::hint::black_box(vec![1u8; 64 << 20]).len());
    assert!(big >= 64 << 20, "{big}");
    let dir = tempfile::tempdir().unwrap();
    let (plain, base) = peak_during(|| open_and_read(&fixture_with(dir.path(), "plain", |_| {})));
    plain.unwrap();
    let cases: Vec<(&str, Edit)> = vec![
        (
            "total_frames",
            Box::new(|v| v["total_frames"] = 1_000_000_000_000_000u64.into()),
        ),
        (
            "total_episodes",
            Box::new(|v| v["total_episodes"] = 1_000_000_000_000u64.into()),
        ),
        (
            "image shape",
            Box::new(|v| {
                v["features"]["observation.images.cam"]["shape"] =
                    serde_json::json!([100_000, 100_000, 3])
            }),
        ),
        (
            "state width",
            Box::new(|v| {
                v["features"]["observation.state"]["shape"] = serde_json::json!([4_000_000_000u64])
            }),
        ),
        ("fps", Box::new(|v| v["fps"] = 1_000_000_000u64.into())),
        (
            "chunks_size",
            Box::new(|v| v["chunks_size"] = 1_000_000_000_000u64.into()),
        ),
    ];
    for (name, edit) in cases {
        let root = fixture_with(dir.path(), &name.replace(' ', "-"), edit);
        let (result, peak) = peak_during(|| open_and_read(&root));
        eprintln!(
            "{name}: {} with at most {:.1} MiB held (a plain read: {:.1} MiB)",
            match &result {
                Ok(()) => "read".to_string(),
                Err(e) => format!("refused ({e})"),
            },
            peak as f64 / (1 << 20) as f64,
            base as f64 / (1 << 20) as f64
        );
        assert!(
            peak < BOUND,
            "{name}: the reader held {peak} bytes at once (bound {BOUND})"
        );
    }
}
