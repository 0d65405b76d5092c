//! Replays every fuzz input on the stable toolchain: the seed corpora (`corpus/NAME/`), every
//! crash reproducer the fuzzer found (`regressions/NAME/`, kept after the fix), and, for the
//! MCAP targets, the real recordings in `../shared/interop/` (read from there, never copied).
//! An input that panics fails the test and is named.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

use fieldcal_fuzz::TARGETS;

fn files(dir: &Path) -> Vec<PathBuf> {
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|rd| rd.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    out.retain(|p| p.is_file() && !p.file_name().is_some_and(|n| n == ".gitkeep"));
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
            seeds.len() >= 1,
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
            if let Err(e) = catch_unwind(AssertUnwindSafe(|| run(&bytes))) {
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
