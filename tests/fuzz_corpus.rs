//! Replays every committed fuzz corpus file (`fuzz/corpus/<target>/`) through the same entry
//! points the cargo-fuzz targets call (`dce::fuzzing`): a crash the fuzzer found and that was
//! fixed stays fixed, without a fuzzer or a nightly compiler.

use std::path::Path;

fn replay(target: &str) {
    let (_, entry) = dce::fuzzing::TARGETS
        .iter()
        .find(|(name, _)| *name == target)
        .unwrap();
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("fuzz/corpus")
        .join(target);
    let mut inputs: Vec<_> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .collect();
    inputs.sort();
    assert!(!inputs.is_empty(), "{}: no corpus", dir.display());
    for path in inputs {
        let data = std::fs::read(&path).unwrap();
        let name = path.display().to_string();
        if let Err(panic) = std::panic::catch_unwind(|| entry(&data)) {
            let why = panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default();
            panic!("{target} panics on {name}: {why}");
        }
    }
}

#[test]
fn every_target_has_a_corpus() {
    for (name, _) in dce::fuzzing::TARGETS {
        assert!(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("fuzz/fuzz_targets")
                .join(format!("{name}.rs"))
                .exists(),
            "{name} has no cargo-fuzz target"
        );
    }
}

#[test]
fn msg_cdr() {
    replay("msg_cdr");
}

#[test]
fn msg_ros1() {
    replay("msg_ros1");
}

#[test]
fn msg_protobuf() {
    replay("msg_protobuf");
}

#[test]
fn mcap_read() {
    replay("mcap_read");
}

#[test]
fn mcap_rewrite() {
    replay("mcap_rewrite");
}

#[test]
fn bag_ros1() {
    replay("bag_ros1");
}

#[test]
fn bag_ros2() {
    replay("bag_ros2");
}
