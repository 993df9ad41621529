//! Sharding a set of inputs over the tasks of a job array, for the engines teams already run
//! (Slurm job arrays, Kubernetes Indexed Jobs, AWS Batch array jobs, GCP Batch, Cloud Run jobs):
//! dce has no scheduler of its own. Each task runs the same command with `--shard I/N` (or
//! `--shard auto`, which reads the task's index and count from the engine's environment) and
//! takes the inputs whose shard is I.
//!
//! An input's shard is a stable hash of its relative path (the path below the folder or prefix
//! it was found in, `/`-separated; a file given by itself is its file name): the first 8 bytes
//! of SHA-256 of the path's UTF-8 bytes, big-endian, modulo N. It depends on nothing but the
//! name, so every task of an array agrees on it without talking to the others, a retried task
//! takes the same inputs, and adding a log to a folder moves no other log between shards.

use std::fmt;
use std::str::FromStr;

use sha2::{Digest, Sha256};

use crate::{Error, Result};

/// One part of N: index in `0..count`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Shard {
    pub index: u32,
    pub count: u32,
}

impl Shard {
    /// The whole set: shard 0 of 1.
    pub const ALL: Shard = Shard { index: 0, count: 1 };

    pub fn new(index: u32, count: u32) -> Result<Shard> {
        if count == 0 {
            return Err(Error::usage("shard count 0: need at least 1"));
        }
        if index >= count {
            return Err(Error::usage(format!(
                "shard {index}/{count}: the index counts from 0, so it must be below {count}"
            )));
        }
        Ok(Shard { index, count })
    }

    /// The shard, in `0..count`, of an input with this relative path.
    pub fn of(relative_path: &str, count: u32) -> u32 {
        let digest = Sha256::digest(relative_path.as_bytes());
        let mut first = [0u8; 8];
        first.copy_from_slice(&digest[..8]);
        (u64::from_be_bytes(first) % u64::from(count.max(1))) as u32
    }

    /// Whether the input with this relative path belongs to this shard.
    pub fn contains(&self, relative_path: &str) -> bool {
        Shard::of(relative_path, self.count) == self.index
    }

    pub fn is_all(&self) -> bool {
        self.count == 1
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// What `--shard` says: a fixed `I/N`, or `auto` (index and count from the engine's
/// environment) with an optional count for engines that only set an index (`auto/N`, for
/// Kubernetes Indexed Jobs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ShardSpec {
    Fixed(Shard),
    Auto { count: Option<u32> },
}

impl FromStr for ShardSpec {
    type Err = Error;

    fn from_str(s: &str) -> Result<ShardSpec> {
        let bad = || {
            Error::usage(format!(
                "--shard {s:?}: expected I/N (e.g. 0/4), auto, or auto/N"
            ))
        };
        let number = |t: &str| t.trim().parse::<u32>().map_err(|_| bad());
        match s.trim().split_once('/') {
            None if s.trim() == "auto" => Ok(ShardSpec::Auto { count: None }),
            None => Err(bad()),
            Some(("auto", n)) => {
                let n = number(n)?;
                if n == 0 {
                    return Err(bad());
                }
                Ok(ShardSpec::Auto { count: Some(n) })
            }
            Some((i, n)) => Ok(ShardSpec::Fixed(Shard::new(number(i)?, number(n)?)?)),
        }
    }
}

/// Environment variables of the engines `--shard auto` knows, in the order they are tried:
/// (engine, index variable, count variable). Kubernetes sets no count: it comes from `auto/N`.
pub const ENGINES: [(&str, &str, Option<&str>); 5] = [
    (
        "Slurm job array",
        "SLURM_ARRAY_TASK_ID",
        Some("SLURM_ARRAY_TASK_COUNT"),
    ),
    ("Kubernetes Indexed Job", "JOB_COMPLETION_INDEX", None),
    (
        "AWS Batch array job",
        "AWS_BATCH_JOB_ARRAY_INDEX",
        Some("AWS_BATCH_JOB_ARRAY_SIZE"),
    ),
    ("GCP Batch", "BATCH_TASK_INDEX", Some("BATCH_TASK_COUNT")),
    (
        "Cloud Run job",
        "CLOUD_RUN_TASK_INDEX",
        Some("CLOUD_RUN_TASK_COUNT"),
    ),
];

impl ShardSpec {
    /// The shard this process takes, reading the engines' variables from the environment.
    pub fn resolve(&self) -> Result<Shard> {
        self.resolve_with(|name| std::env::var(name).ok())
    }

    /// [`ShardSpec::resolve`] with the environment given as a lookup (tests).
    pub fn resolve_with(&self, env: impl Fn(&str) -> Option<String>) -> Result<Shard> {
        let count_given = match *self {
            ShardSpec::Fixed(shard) => return Ok(shard),
            ShardSpec::Auto { count } => count,
        };
        let read = |name: &str| -> Result<Option<u32>> {
            match env(name) {
                None => Ok(None),
                Some(v) => v.trim().parse::<u32>().map(Some).map_err(|_| {
                    Error::usage(format!("--shard auto: {name}={v:?} is not a task number"))
                }),
            }
        };
        for (engine, index_var, count_var) in ENGINES {
            let Some(mut index) = read(index_var)? else {
                continue;
            };
            let mut count_env = match count_var {
                Some(c) => read(c)?,
                None => None,
            };
            if index_var == "SLURM_ARRAY_TASK_ID" {
                // `--array=1-4` numbers tasks from 1; `--array=0-6:2` steps. Shards need 0..N.
                let min = read("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
                let step = read("SLURM_ARRAY_TASK_STEP")?.unwrap_or(1);
                if step != 1 {
                    return Err(Error::usage(format!(
                        "--shard auto: this Slurm array steps by {step} (SLURM_ARRAY_TASK_STEP); use a contiguous --array=0-{}",
                        count_env.unwrap_or(1).saturating_sub(1)
                    )));
                }
                let max = read("SLURM_ARRAY_TASK_MAX")?;
                if let (Some(max), Some(n)) = (max, count_env) {
                    if max < min || max - min + 1 != n {
                        return Err(Error::usage(format!(
                            "--shard auto: Slurm array {min}-{max} has gaps ({n} tasks): use a contiguous --array"
                        )));
                    }
                }
                index = index.checked_sub(min).ok_or_else(|| {
                    Error::usage(format!(
                        "--shard auto: SLURM_ARRAY_TASK_ID {index} is below SLURM_ARRAY_TASK_MIN {min}"
                    ))
                })?;
                // A single task has no count variable on some Slurm versions.
                if count_env.is_none() {
                    count_env = max.map(|m| m + 1 - min);
                }
            }
            let count = match (count_given, count_env) {
                (Some(a), Some(b)) if a != b => {
                    return Err(Error::usage(format!(
                        "--shard auto/{a}: the {engine} says {b} tasks ({})",
                        count_var.unwrap_or("?")
                    )))
                }
                (Some(a), _) => a,
                (None, Some(b)) => b,
                (None, None) => {
                    return Err(Error::usage(format!(
                        "--shard auto: {index_var} is set ({engine}) but no task count: give it as --shard auto/N"
                    )))
                }
            };
            return Shard::new(index, count)
                .map_err(|e| Error::usage(format!("--shard auto ({engine}, {index_var}): {e}")));
        }
        Err(Error::usage(format!(
            "--shard auto: none of {} is set; run inside a job array or give --shard I/N",
            ENGINES
                .iter()
                .map(|(_, v, _)| *v)
                .collect::<Vec<_>>()
                .join(", ")
        )))
    }
}

/// The relative path `Shard::of` hashes, for an input found as `path` under the folder `root`
/// it was given as (`None`: the file was given by itself, so its file name).
pub fn relative_name(path: &std::path::Path, root: Option<&std::path::Path>) -> String {
    let rel = root
        .and_then(|r| path.strip_prefix(r).ok())
        .filter(|r| !r.as_os_str().is_empty())
        .map(|r| r.to_path_buf())
        .or_else(|| path.file_name().map(std::path::PathBuf::from))
        .unwrap_or_else(|| path.to_path_buf());
    rel.components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect::<Vec<_>>()
        .join("/")
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;
    use std::path::Path;

    fn env(pairs: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
        let map: HashMap<String, String> = pairs
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        move |k| map.get(k).cloned()
    }

    #[test]
    fn parses_fixed_and_auto() {
        assert_eq!(
            "2/4".parse::<ShardSpec>().unwrap(),
            ShardSpec::Fixed(Shard { index: 2, count: 4 })
        );
        assert_eq!(
            "auto".parse::<ShardSpec>().unwrap(),
            ShardSpec::Auto { count: None }
        );
        assert_eq!(
            "auto/8".parse::<ShardSpec>().unwrap(),
            ShardSpec::Auto { count: Some(8) }
        );
        for bad in ["4/4", "1/0", "x/2", "3", "", "auto/0", "-1/2"] {
            assert!(bad.parse::<ShardSpec>().is_err(), "{bad:?} parsed");
        }
        let e = "4/4".parse::<ShardSpec>().unwrap_err().to_string();
        assert!(e.contains("below 4"), "{e}");
    }

    #[test]
    fn every_input_is_in_exactly_one_shard_and_shards_are_balanced() {
        let names: Vec<String> = (0..4000)
            .map(|i| format!("robot{}/run-{i}.mcap", i % 7))
            .collect();
        for count in [1u32, 2, 3, 4, 16] {
            let mut sizes = vec![0usize; count as usize];
            for n in &names {
                let owners: Vec<u32> = (0..count)
                    .filter(|&i| Shard { index: i, count }.contains(n))
                    .collect();
                assert_eq!(owners.len(), 1, "{n} in shards {owners:?} of {count}");
                sizes[owners[0] as usize] += 1;
            }
            let mean = names.len() as f64 / count as f64;
            for s in sizes {
                assert!(
                    (s as f64 - mean).abs() < 0.15 * mean + 10.0,
                    "{s} vs {mean}"
                );
            }
        }
        // Stable across runs and machines: the hash of a name is fixed.
        assert_eq!(
            Shard::of("a.mcap", 1_000_003),
            Shard::of("a.mcap", 1_000_003)
        );
        assert_ne!(Shard::of("a.mcap", u32::MAX), Shard::of("b.mcap", u32::MAX));
    }

    #[test]
    fn auto_reads_each_engine() {
        let auto = ShardSpec::Auto { count: None };
        let s = auto
            .resolve_with(env(&[
                ("SLURM_ARRAY_TASK_ID", "3"),
                ("SLURM_ARRAY_TASK_COUNT", "4"),
            ]))
            .unwrap();
        assert_eq!(s, Shard { index: 3, count: 4 });
        // --array=1-4: task ids 1..4 are shards 0..3.
        let s = auto
            .resolve_with(env(&[
                ("SLURM_ARRAY_TASK_ID", "1"),
                ("SLURM_ARRAY_TASK_COUNT", "4"),
                ("SLURM_ARRAY_TASK_MIN", "1"),
                ("SLURM_ARRAY_TASK_MAX", "4"),
            ]))
            .unwrap();
        assert_eq!(s, Shard { index: 0, count: 4 });
        let stepped = auto.resolve_with(env(&[
            ("SLURM_ARRAY_TASK_ID", "2"),
            ("SLURM_ARRAY_TASK_COUNT", "4"),
            ("SLURM_ARRAY_TASK_STEP", "2"),
        ]));
        assert!(stepped.unwrap_err().to_string().contains("steps by 2"));
        let k8s = auto.resolve_with(env(&[("JOB_COMPLETION_INDEX", "5")]));
        assert!(k8s.unwrap_err().to_string().contains("--shard auto/N"));
        let s = ShardSpec::Auto { count: Some(8) }
            .resolve_with(env(&[("JOB_COMPLETION_INDEX", "5")]))
            .unwrap();
        assert_eq!(s, Shard { index: 5, count: 8 });
        let s = auto
            .resolve_with(env(&[
                ("AWS_BATCH_JOB_ARRAY_INDEX", "0"),
                ("AWS_BATCH_JOB_ARRAY_SIZE", "2"),
            ]))
            .unwrap();
        assert_eq!(s, Shard { index: 0, count: 2 });
        let s = auto
            .resolve_with(env(&[("BATCH_TASK_INDEX", "1"), ("BATCH_TASK_COUNT", "3")]))
            .unwrap();
        assert_eq!(s, Shard { index: 1, count: 3 });
        let s = auto
            .resolve_with(env(&[
                ("CLOUD_RUN_TASK_INDEX", "9"),
                ("CLOUD_RUN_TASK_COUNT", "10"),
            ]))
            .unwrap();
        assert_eq!(
            s,
            Shard {
                index: 9,
                count: 10
            }
        );
        let mismatch = ShardSpec::Auto { count: Some(3) }
            .resolve_with(env(&[("BATCH_TASK_INDEX", "1"), ("BATCH_TASK_COUNT", "4")]));
        assert!(mismatch.unwrap_err().to_string().contains("says 4 tasks"));
        let none = auto.resolve_with(env(&[]));
        let e = none.unwrap_err().to_string();
        assert!(e.contains("none of SLURM_ARRAY_TASK_ID"), "{e}");
        let garbage = auto.resolve_with(env(&[
            ("BATCH_TASK_INDEX", "one"),
            ("BATCH_TASK_COUNT", "4"),
        ]));
        assert!(garbage
            .unwrap_err()
            .to_string()
            .contains("not a task number"));
        let out_of_range = auto.resolve_with(env(&[
            ("AWS_BATCH_JOB_ARRAY_INDEX", "4"),
            ("AWS_BATCH_JOB_ARRAY_SIZE", "4"),
        ]));
        assert!(out_of_range.is_err());
    }

    #[test]
    fn relative_names_are_slash_separated_below_the_root() {
        let root = Path::new("/data/bags");
        assert_eq!(
            relative_name(Path::new("/data/bags/r1/a.mcap"), Some(root)),
            "r1/a.mcap"
        );
        assert_eq!(relative_name(Path::new("/x/y/b.bag"), None), "b.bag");
        assert_eq!(relative_name(Path::new("/x/y/b.bag"), Some(root)), "b.bag");
    }
}
