//! The committed bag fixtures (`tests/fixtures/bags`, made by `make_bags.py` with `rosbags`) and
//! the messages their `.expected.json` files list, shared by the bag, convert and recover tests.

use std::path::{Path, PathBuf};

use serde_json::Value;
use sha2::{Digest, Sha256};

pub fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/bags")
        .join(name)
}

/// A fixture's `.expected.json`.
pub fn expected(name: &str) -> Value {
    let text = std::fs::read_to_string(fixture(&format!("{name}.expected.json"))).unwrap();
    serde_json::from_str(&text).unwrap()
}

/// Lower-case hex SHA-256, as the `.expected.json` files write it.
pub fn sha(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// One message an `.expected.json` lists.
#[derive(Debug, Clone)]
pub struct Expected {
    pub topic: String,
    pub log_time_ns: u64,
    pub sha256: String,
    pub len: usize,
}

/// The messages of an `.expected.json`, in its order.
pub fn expected_messages(exp: &Value) -> Vec<Expected> {
    exp["messages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| Expected {
            topic: m["topic"].as_str().unwrap().to_string(),
            log_time_ns: m["log_time_ns"].as_u64().unwrap(),
            sha256: m["sha256"].as_str().unwrap().to_string(),
            len: m["len"].as_u64().unwrap() as usize,
        })
        .collect()
}
