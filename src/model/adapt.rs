//! Label-free adaptation (`dce adapt`): a user's logs cut into fine-tune, calibration and test
//! parts by the hash `dce train` splits with, and a model scored on the test part at the
//! frames' own size. The exact collision images of the logs are the labels: no one annotates.

use super::data::{split_of, Split, TrainingSet};
use super::{resize_nearest, Model};
use crate::metrics::{ErrorSummary, ErrorSums};
use crate::progress::Progress;
use crate::Result;

/// Which part of the user's logs a frame belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Part {
    FineTune,
    Calibration,
    Test,
}

/// The part of the frame at `log_time_ns` of the log with content id `log_id`: one hash, the
/// one [`split_of`] reads, below `test` is the test part, below `test + calibration` the
/// calibration part, the rest fine-tunes. The fine-tune part is exactly `dce train`'s training
/// split at test fraction `test + calibration`.
pub fn part_of(log_id: &[u8; 32], log_time_ns: u64, calibration: f64, test: f64) -> Part {
    if split_of(log_id, log_time_ns, test) == Split::Test {
        Part::Test
    } else if split_of(log_id, log_time_ns, test + calibration) == Split::Test {
        Part::Calibration
    } else {
        Part::FineTune
    }
}

/// MODEL and the adapted model on the test part, at the frames' own size.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Scores {
    pub raw: ErrorSummary,
    /// With the model's margins (`--conservative`); `None` for a model without them.
    pub conservative: Option<ErrorSummary>,
}

/// What `dce.adapt` records.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Provenance {
    pub from_model: String,
    pub from_model_id: String,
    /// SHA-256 of every log, in the order given.
    pub logs_sha256: Vec<String>,
    pub calibration_fraction: f64,
    pub test_fraction: f64,
    pub frames: PartCounts,
    pub time_budget_s: f64,
    pub before: Scores,
    pub after: Scores,
}

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct PartCounts {
    pub fine_tune: u64,
    pub calibration: u64,
    pub test: u64,
}

/// Errors of `model` (raw and with its margins) on the test part, at the frames' own size;
/// counts every part's frames into `counts` on the way.
pub fn score(
    data: &TrainingSet,
    model: &Model,
    part: &dyn Fn(usize, u64) -> Part,
    mut counts: Option<&mut PartCounts>,
    progress: &dyn Progress,
    what: &str,
) -> Result<Scores> {
    let max = model.meta().limits.max_m;
    let (mut raw, mut conservative) = (ErrorSums::new(max), ErrorSums::new(max));
    let calibration = model.meta().calibration.clone();
    let (w, h) = model.input_size();
    let pb = progress.bar(None, what);
    for pair in data.pairs(None) {
        let pair = pair?;
        let p = part(pair.source, pair.log_time_ns);
        if let Some(c) = counts.as_deref_mut() {
            match p {
                Part::FineTune => c.fine_tune += 1,
                Part::Calibration => c.calibration += 1,
                Part::Test => c.test += 1,
            }
        }
        if p != Part::Test {
            continue;
        }
        pb.inc(1);
        let truth = pair.collision.as_ref().unwrap_or(&pair.depth);
        let size = (truth.width, truth.height);
        let e = model.encode_one(&pair.depth)?;
        let recon = &e.reconstruction_m;
        raw.add_image(&resize_nearest(recon, (w, h), size), &truth.depth_m)?;
        if let Some(c) = &calibration {
            let safe = c.conservative(recon, e.lower_m.as_deref(), w as usize)?;
            conservative.add_image(&resize_nearest(&safe, (w, h), size), &truth.depth_m)?;
        }
    }
    pb.finish_and_clear();
    Ok(Scores {
        raw: raw.summary(),
        conservative: calibration.map(|_| conservative.summary()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parts_are_the_train_split_and_two_slices_of_its_test_split() {
        let id = [7u8; 32];
        let (mut n, mut cal, mut test) = (0, 0, 0);
        for t in 0..4000u64 {
            let p = part_of(&id, t * 100_000_000, 0.2, 0.1);
            // The fine-tune part is what `dce train --test-fraction 0.3` trains on.
            assert_eq!(
                p == Part::FineTune,
                split_of(&id, t * 100_000_000, 0.3) == Split::Train
            );
            n += 1;
            cal += (p == Part::Calibration) as u32;
            test += (p == Part::Test) as u32;
        }
        let share = |k: u32| k as f64 / n as f64;
        assert!((share(cal) - 0.2).abs() < 0.03, "{}", share(cal));
        assert!((share(test) - 0.1).abs() < 0.03, "{}", share(test));
    }
}
