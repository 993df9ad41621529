//! What an input path names, decided once: one MCAP log, one bag (ROS 1 `.bag`, a ROS 2 bag
//! folder, its `.db3` or `metadata.yaml`), or a folder (prefix) of logs, local or in object
//! storage. A command resolves its input where it starts ([`Input::resolve`]) and passes the
//! [`Input`] down; [`crate::log::Log::open_input`] opens it by its kind without asking again.

use std::path::Path;

use crate::storage::Location;
use crate::{Error, Result};

/// The kinds of input dce reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputKind {
    /// An MCAP file or object.
    Mcap,
    /// A ROS 1 `.bag` or a ROS 2 bag (folder, `.db3` or `metadata.yaml`), read through
    /// [`crate::source::MessageSource`].
    Bag,
    /// A folder or prefix of logs (batch mode: one job per log under it).
    Folder,
}

/// An input path with its kind and where it lives (local or an object in storage).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Input {
    at: Location,
    kind: InputKind,
}

impl Input {
    /// What `path` names. An error, naming the path, when nothing is there.
    pub fn resolve(path: &Path) -> Result<Input> {
        let at = Location::of(path);
        let kind = crate::storage::kind_at(&at)?;
        if kind == crate::storage::Kind::Missing {
            let why = if crate::storage::is_url(path) {
                "no such object or prefix (HTTP 404)"
            } else {
                "no such file or folder"
            };
            return Err(Error::io(
                path,
                std::io::Error::new(std::io::ErrorKind::NotFound, why),
            ));
        }
        Ok(Input {
            kind: Self::kind_of(path, kind == crate::storage::Kind::Folder),
            at,
        })
    }

    /// The kind of an input that exists (`folder`: a folder or a prefix with objects under it).
    fn kind_of(path: &Path, folder: bool) -> InputKind {
        if folder && !is_bag_folder(path) {
            InputKind::Folder
        } else if crate::bag::is_bag(path) {
            InputKind::Bag
        } else {
            InputKind::Mcap
        }
    }

    /// Whether `path` is a folder (prefix) of logs, not one log; `false` when nothing is there
    /// (opening it as one log then names the problem).
    pub fn is_folder_of_logs(path: &Path) -> bool {
        matches!(crate::storage::kind(path), Ok(crate::storage::Kind::Folder))
            && !is_bag_folder(path)
    }

    /// The path or URL as given.
    pub fn path(&self) -> &Path {
        self.at.given()
    }

    /// Where the input lives: a local path, or an object in storage.
    pub fn location(&self) -> &Location {
        &self.at
    }

    pub fn kind(&self) -> InputKind {
        self.kind
    }
}

/// Whether a folder (or prefix) is one ROS 2 bag rather than a folder of logs: it has a
/// `metadata.yaml`, or `.db3` files whose metadata is missing (opening it then says so).
pub fn is_bag_folder(p: &Path) -> bool {
    if crate::storage::is_url(p) {
        return crate::storage::exists(&crate::storage::join(p, Path::new("metadata.yaml")));
    }
    p.join("metadata.yaml").is_file()
        || std::fs::read_dir(p).is_ok_and(|entries| {
            entries
                .filter_map(|e| e.ok())
                .any(|e| e.path().extension().is_some_and(|x| x == "db3"))
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inputs_are_told_apart_once() {
        let dir = tempfile::tempdir().unwrap();
        let p = |n: &str| dir.path().join(n);
        std::fs::write(p("a.mcap"), b"\x89MCAP0\r\n").unwrap();
        std::fs::write(p("b.bag"), b"#ROSBAG V2.0\n").unwrap();
        std::fs::create_dir(p("ros2")).unwrap();
        std::fs::write(
            p("ros2/metadata.yaml"),
            b"rosbag2_bagfile_information: {}\n",
        )
        .unwrap();
        std::fs::create_dir(p("fleet")).unwrap();
        let kind = |n: &str| Input::resolve(&p(n)).unwrap().kind();
        assert_eq!(kind("a.mcap"), InputKind::Mcap);
        assert_eq!(kind("b.bag"), InputKind::Bag);
        assert_eq!(kind("ros2"), InputKind::Bag);
        assert_eq!(kind("ros2/metadata.yaml"), InputKind::Bag);
        assert_eq!(kind("fleet"), InputKind::Folder);
        assert!(Input::is_folder_of_logs(&p("fleet")));
        assert!(!Input::is_folder_of_logs(&p("ros2")));
        assert!(!Input::is_folder_of_logs(&p("missing")));
        let err = Input::resolve(&p("missing.mcap")).unwrap_err().to_string();
        assert!(
            err.contains("missing.mcap") && err.contains("no such file"),
            "{err}"
        );
    }
}
