//! One training pair and the split it belongs to: what the logs' reader ([`super::data`]) and
//! the synthetic stream ([`super::synth_data`]) both produce, so neither needs the other's
//! types.

use sha2::{Digest, Sha256};

use super::ModelKind;
use crate::{DepthImage, Intrinsics};

/// Which part of the data a frame belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize)]
pub enum Split {
    Train,
    Test,
}

/// The split of the frame at `log_time_ns` of the log whose content id is `log_id`:
/// SHA-256(log_id, log time as 8 little-endian bytes), its first 8 bytes (big-endian) as a
/// fraction of 2^64, test below `test_fraction`.
pub fn split_of(log_id: &[u8; 32], log_time_ns: u64, test_fraction: f64) -> Split {
    let mut h = Sha256::new();
    h.update(log_id);
    h.update(log_time_ns.to_le_bytes());
    let d = h.finalize();
    let x = u64::from_be_bytes([d[0], d[1], d[2], d[3], d[4], d[5], d[6], d[7]]);
    if (x as f64) < test_fraction * 18446744073709551616.0 {
        Split::Test
    } else {
        Split::Train
    }
}

/// A depth frame and what the network should reconstruct from it.
#[derive(Debug, Clone)]
pub struct Pair {
    /// Index into [`super::data::TrainingSet::sources`] ([`super::synth_data::SYNTH_SOURCE`] for a synthetic pair).
    pub source: usize,
    pub topic: String,
    pub log_time_ns: u64,
    pub split: Split,
    /// The depth frame (at the set's resize size, if any).
    pub depth: DepthImage,
    /// The collision image of the same size; `None` when the set was opened for a VAE.
    pub collision: Option<DepthImage>,
    /// The camera at the pair's size.
    pub intrinsics: Intrinsics,
}

impl Pair {
    /// What the network is trained to output: the collision image (DCE) or the depth (VAE).
    pub fn target(&self, kind: ModelKind) -> &DepthImage {
        match (kind, &self.collision) {
            (ModelKind::Dce, Some(c)) => c,
            _ => &self.depth,
        }
    }
}
