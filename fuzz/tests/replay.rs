//! Replays every fuzz input on the stable toolchain: the seed corpora (`corpus/NAME/`), every
//! crash reproducer the fuzzer found (`regressions/NAME/`, kept after the fix), and, for the
//! MCAP targets, the real recordings in `../shared/interop/` (read from there, never copied).
//! An input that panics fails the test and is named.

use std::alloc::{GlobalAlloc, Layout, System};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use fieldcal_fuzz::TARGETS;

/// The system allocator, noting the largest single request: a reader that believes a length
/// from the input and reserves it up front shows here (libFuzzer reports it as out-of-memory;
/// on a machine with enough memory it would pass unnoticed).
struct Largest;

static LARGEST: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Largest {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LARGEST.fetch_max(layout.size(), Ordering::Relaxed);
        System.alloc(layout)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LARGEST.fetch_max(new_size, Ordering::Relaxed);
        System.realloc(ptr, layout, new_size)
    }
}

#[global_allocator]
static ALLOCATOR: Largest = Largest;

/// What one input may make a reader reserve at once: a chunk may expand 256 times (the
/// reader's bound), plus room for the analyses' own tables.
fn allocation_bound(input_len: usize) -> usize {
    input_len * 260 + (64 << 20)
}

fn files(dir: &Path) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|rd| rd.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    out.retain(|p| p.is_file() && p.file_name().is_none_or(|n| n != ".gitkeep"));
    out.sort();
    out
}

fn interop() -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/interop");
    let mut f = files(&dir);
    f.retain(|p| p.extension().is_some_and(|e| e == "mcap"));
    f
}

#[test]
fn every_corpus_file_and_crash_reproducer_replays_without_a_panic() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut failures = Vec::new();
    let mut replayed = 0;
    for (name, run) in TARGETS {
        let seeds = files(&root.join("corpus").join(name));
        assert!(
            !seeds.is_empty(),
            "fuzz/corpus/{name}/ has no seeds (make fuzz-seeds)"
        );
        let mut inputs = seeds;
        inputs.extend(files(&root.join("regressions").join(name)));
        if name.contains("mcap") || *name == "upload_validation" {
            inputs.extend(interop());
        }
        for path in inputs {
            let bytes = std::fs::read(&path).unwrap();
            replayed += 1;
            LARGEST.store(0, Ordering::Relaxed);
            let outcome = catch_unwind(AssertUnwindSafe(|| run(&bytes)));
            let largest = LARGEST.load(Ordering::Relaxed);
            if largest > allocation_bound(bytes.len()) {
                failures.push(format!(
                    "{name} on {}: one allocation of {largest} bytes for a {}-byte input",
                    path.display(),
                    bytes.len()
                ));
            }
            if let Err(e) = outcome {
                let what = e
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                failures.push(format!("{name} on {}: {what}", path.display()));
            }
        }
    }
    assert!(
        failures.is_empty(),
        "{} of {replayed} inputs panicked:\n{}",
        failures.len(),
        failures.join("\n")
    );
    eprintln!("{replayed} fuzz inputs replayed");
}

#[test]
fn every_target_has_its_libfuzzer_binary() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let manifest = std::fs::read_to_string(root.join("Cargo.toml")).unwrap();
    for (name, _) in TARGETS {
        let src = std::fs::read_to_string(root.join("fuzz_targets").join(format!("{name}.rs")))
            .unwrap_or_else(|e| panic!("fuzz_targets/{name}.rs: {e}"));
        assert!(
            src.contains(&format!("fieldcal_fuzz::{name}(")),
            "fuzz_targets/{name}.rs does not call fieldcal_fuzz::{name}"
        );
        assert!(
            manifest.contains(&format!("name = \"{name}\"")),
            "fuzz/Cargo.toml declares no [[bin]] {name}"
        );
    }
}
