//! What a dataset holds (the library behind `dce dataset info`): frames per split, image size,
//! the build's options and collision parameters, value statistics by distance band, and the
//! sources, all from the metadata records of [`crate::dataset`].

use std::collections::BTreeMap;
use std::path::Path;

use crate::dataset::{self as ds, metadata_field as get, Histogram};

/// A dataset described, as JSON (`dce dataset info --json`) and as text.
#[derive(Debug, Clone)]
pub struct Description {
    pub json: serde_json::Value,
    pub text: String,
}

/// What the dataset at `path` holds, from its metadata (no message is read).
pub fn describe(path: &Path) -> anyhow::Result<Description> {
    let meta = ds::read_metadata(path)?;
    let dataset = meta.get(ds::META_DATASET).ok_or_else(|| {
        anyhow::anyhow!(
            "{}: no {} metadata record: not a dce dataset",
            path.display(),
            ds::META_DATASET
        )
    })?;
    let stats = meta.get(ds::META_STATS).ok_or_else(|| {
        anyhow::anyhow!("{}: no {} metadata record", path.display(), ds::META_STATS)
    })?;
    let collision = meta.get("dce.collision").cloned().unwrap_or_default();
    let hist = |key: &str| -> anyhow::Result<Histogram> {
        let text = get(stats, key, ds::META_STATS, path)?;
        Histogram::parse(text).ok_or_else(|| {
            anyhow::anyhow!(
                "{}: {} {key} {text:?}: expected 5 counts",
                path.display(),
                ds::META_STATS
            )
        })
    };
    let depth_hist = hist("depth_histogram")?;
    let collision_hist = hist("collision_histogram")?;
    let sources: Vec<&BTreeMap<String, String>> = meta
        .iter()
        .filter(|(k, _)| k.starts_with(ds::META_SOURCE_PREFIX))
        .map(|(_, v)| v)
        .collect();
    let num = |key: &str| -> anyhow::Result<u64> {
        let t = get(stats, key, ds::META_STATS, path)?;
        t.parse().map_err(|_| {
            anyhow::anyhow!(
                "{}: {} {key} {t:?}: not a count",
                path.display(),
                ds::META_STATS
            )
        })
    };
    let bands = |h: &Histogram| -> serde_json::Value {
        let shares = h.shares();
        serde_json::Value::Object(
            ds::BAND_NAMES
                .iter()
                .zip(h.0.iter())
                .zip(shares.iter())
                .map(|((n, c), s)| (n.to_string(), serde_json::json!({"pixels": c, "share": s})))
                .collect(),
        )
    };
    let valid_share = {
        let t = depth_hist.total().max(1) as f64;
        (depth_hist.0[1] + depth_hist.0[2] + depth_hist.0[3]) as f64 / t
    };
    let out = serde_json::json!({
        "dataset": path,
        "frames": num("frames")?,
        "frames_train": num("frames_train")?,
        "frames_test": num("frames_test")?,
        "image_size": get(dataset, "image_size", ds::META_DATASET, path)?,
        "valid_share": valid_share,
        "depth_bands": bands(&depth_hist),
        "collision_bands": bands(&collision_hist),
        "build": dataset,
        "collision": collision,
        "sources": sources,
    });
    let mut lines = vec![
        format!(
            "{}: dce dataset (dce {})",
            path.display(),
            dataset
                .get("dce_version")
                .map(|s| s.as_str())
                .unwrap_or("?")
        ),
        format!(
            "frames: {} ({} train, {} test), image size {}",
            num("frames")?,
            num("frames_train")?,
            num("frames_test")?,
            out["image_size"].as_str().unwrap_or("?")
        ),
        format!(
            "collision: robot radius {} m, method {}, range {}-{} m",
            collision
                .get("robot_radius_m")
                .map(|s| s.as_str())
                .unwrap_or("?"),
            collision.get("method").map(|s| s.as_str()).unwrap_or("?"),
            collision
                .get("min_range_m")
                .map(|s| s.as_str())
                .unwrap_or("?"),
            collision
                .get("max_range_m")
                .map(|s| s.as_str())
                .unwrap_or("?"),
        ),
        format!(
            "options: every {}, resize {}, min-valid {}, test fraction {}",
            dataset.get("every").map(|s| s.as_str()).unwrap_or("?"),
            dataset.get("resize").map(|s| s.as_str()).unwrap_or("?"),
            dataset.get("min_valid").map(|s| s.as_str()).unwrap_or("?"),
            dataset
                .get("test_fraction")
                .map(|s| s.as_str())
                .unwrap_or("?"),
        ),
        format!("valid share: {:.1} %", valid_share * 100.0),
    ];
    for (name, h) in [("depth", &depth_hist), ("collision", &collision_hist)] {
        let s = h.shares();
        lines.push(format!(
            "{name} bands: {}",
            ds::BAND_NAMES
                .iter()
                .zip(s.iter())
                .map(|(n, v)| format!("{n} {:.1} %", v * 100.0))
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    lines.push(format!("sources ({}):", sources.len()));
    for s in &sources {
        lines.push(format!(
            "  {} ({} bytes, sha256 {}): {} frames written of {} read, topics {}",
            s.get("path").map(|s| s.as_str()).unwrap_or("?"),
            s.get("size_bytes").map(|s| s.as_str()).unwrap_or("?"),
            s.get("sha256").map(|s| s.as_str()).unwrap_or("?"),
            s.get("frames_written").map(|s| s.as_str()).unwrap_or("?"),
            s.get("frames_read").map(|s| s.as_str()).unwrap_or("?"),
            s.get("depth_topics").map(|s| s.as_str()).unwrap_or("?"),
        ));
    }
    Ok(Description {
        json: out,
        text: lines.join("\n"),
    })
}
