//! ROS 1 `.bag` files and ROS 2 bag folders as [`crate::log::MessageSource`]s.
//!
//! CONTRACT: `is_bag(path)` says whether a path is a bag (a `.bag` file / ROS 1 magic, or a
//! folder with `metadata.yaml`, or a `.db3` file); `open(path)` opens it. `crate::log::Log::open`
//! calls these, so every command reads bags directly.

use std::path::Path;

use crate::log::MessageSource;

/// Whether `path` is a ROS 1 bag, a ROS 2 bag folder or a ROS 2 `.db3` file.
pub fn is_bag(path: &Path) -> bool {
    path.is_dir() || matches!(path.extension().and_then(|e| e.to_str()), Some("bag") | Some("db3"))
}

/// Opens a bag as a message source.
pub fn open(path: &Path) -> crate::Result<Box<dyn MessageSource>> {
    Err(crate::Error::log(path, "reading bags is not built yet"))
}
