//! Every committed seed (`corpus/<target>/`) and every minimized crash the fuzzer found
//! (`regressions/<target>/`, named after the bug) through its target's harness, without
//! libFuzzer: a plain `cargo test` re-checks them all.

use std::path::Path;

fn inputs(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut files: Vec<_> = entries
        .map(|e| e.expect("a readable corpus entry").path())
        .filter(|p| p.is_file() && p.file_name().is_some_and(|n| n != "README.md"))
        .map(|p| {
            let bytes = std::fs::read(&p).expect("a readable corpus file");
            (p.display().to_string(), bytes)
        })
        .collect();
    files.sort();
    files
}

fn run(kind: &str, at_least_one: bool) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut total = 0;
    for (name, target) in hotgp_fuzz::TARGETS {
        let files = inputs(&root.join(kind).join(name));
        if at_least_one {
            assert!(!files.is_empty(), "no {kind} inputs for target {name}");
        }
        for (path, bytes) in &files {
            eprintln!("{name}: {path}");
            target(bytes);
        }
        total += files.len();
    }
    eprintln!("{total} {kind} inputs passed");
}

#[test]
fn every_seed_passes_its_target() {
    run("corpus", true);
}

#[test]
fn every_minimized_crash_passes_its_target() {
    run("regressions", false);
}

#[test]
fn empty_and_garbage_inputs_pass_every_target() {
    for (name, target) in hotgp_fuzz::TARGETS {
        for bytes in [&b""[..], &[0xff; 64][..], &[0x0a, 0x80, 0x80, 0x80, 0x80, 0x10][..]] {
            eprintln!("{name}: {bytes:?}");
            target(bytes);
        }
    }
}
