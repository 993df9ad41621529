//! Where logs live: local paths, or object storage URLs (`s3://`, `gs://`, `az://`,
//! `http(s)://`, `file://`) with the `remote` feature.
//!
//! A URL travels through dce as a `Path` holding the URL text (`Path::new("s3://b/k.mcap")`), so
//! every error that names a path names the URL, and `join` builds the names under a prefix. The
//! readers open their inputs through [`open`](crate::storage::open), which gives a local file or a ranged reader over
//! the object ([`InputFile`](crate::storage::InputFile), `Read + Seek`); outputs go through [`crate::log::writer`], which
//! streams a URL target as a multipart upload completed only on success.
//!
//! A URL ending in `/` (or one that names a prefix with objects under it) is a folder of logs;
//! one with `metadata.yaml` under it is a ROS 2 bag folder.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use crate::{Error, Result};

#[cfg(feature = "remote")]
pub mod remote;

/// Whether `path` is a URL (`scheme://...`) rather than a local path.
pub fn is_url(path: &Path) -> bool {
    let Some(s) = path.to_str() else {
        return false;
    };
    match s.find("://") {
        // At least two characters of scheme, so that a Windows drive (`C://`) is a path.
        Some(i) if i >= 2 => s[..i]
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '+' || c == '-' || c == '.'),
        _ => false,
    }
}

/// The local path a `file://` URL names; `None` for other URLs and paths.
pub fn file_url_path(path: &Path) -> Option<PathBuf> {
    let s = path.to_str()?;
    let rest = s.strip_prefix("file://")?;
    // `file:///abs/path` (empty host) or `file://localhost/abs/path`.
    let rest = rest.strip_prefix("localhost").unwrap_or(rest);
    Some(PathBuf::from(percent_decode(rest)))
}

fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        let hex = b
            .get(i + 1..i + 3)
            .and_then(|h| std::str::from_utf8(h).ok());
        if b[i] == b'%' {
            if let Some(v) = hex.and_then(|h| u8::from_str_radix(h, 16).ok()) {
                out.push(v);
                i += 3;
                continue;
            }
        }
        out.push(b[i]);
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

/// Whether `path` is a URL that needs object storage (a URL other than `file://`).
pub fn is_remote(path: &Path) -> bool {
    is_url(path) && file_url_path(path).is_none()
}

/// A `file://` URL as its local path; anything else as it is.
pub fn localize(path: &Path) -> PathBuf {
    file_url_path(path).unwrap_or_else(|| path.to_path_buf())
}

/// A path or URL with where it lives decided once: a local path (a `file://` URL as the path
/// it names) or an object in storage. Commands resolve their input ([`crate::log::Input`]) and
/// output to one and pass it down, so the readers and writers below do not ask again.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Location {
    given: PathBuf,
    /// `None` for an object in storage.
    local: Option<PathBuf>,
}

impl Location {
    pub fn of(path: &Path) -> Location {
        Location {
            given: path.to_path_buf(),
            local: (!is_remote(path)).then(|| localize(path)),
        }
    }

    /// The path or URL as given (what messages name).
    pub fn given(&self) -> &Path {
        &self.given
    }

    /// The local path; `None` for an object in storage.
    pub fn local(&self) -> Option<&Path> {
        self.local.as_deref()
    }

    pub fn is_remote(&self) -> bool {
        self.local.is_none()
    }
}

/// The error a build without the `remote` feature gives for a URL.
#[cfg(not(feature = "remote"))]
fn no_remote(path: &Path) -> Error {
    Error::usage(format!(
        "{}: this dce was built without object storage support (the `remote` cargo feature); \
         rebuild with `--features remote`, or copy the object to a local file first",
        path.display()
    ))
}

/// An input opened for reading: a local file or a ranged reader over an object.
pub enum InputFile {
    Local(File),
    #[cfg(feature = "remote")]
    Remote(remote::RangeReader),
}

impl InputFile {
    /// The length in bytes (the object's size as listed when it was opened).
    pub fn len(&self) -> std::io::Result<u64> {
        match self {
            InputFile::Local(f) => Ok(f.metadata()?.len()),
            #[cfg(feature = "remote")]
            InputFile::Remote(r) => Ok(r.len()),
        }
    }

    pub fn is_empty(&self) -> std::io::Result<bool> {
        Ok(self.len()? == 0)
    }
}

impl Read for InputFile {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        match self {
            InputFile::Local(f) => f.read(buf),
            #[cfg(feature = "remote")]
            InputFile::Remote(r) => r.read(buf),
        }
    }
}

impl Seek for InputFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        match self {
            InputFile::Local(f) => f.seek(pos),
            #[cfg(feature = "remote")]
            InputFile::Remote(r) => r.seek(pos),
        }
    }
}

/// Opens a file or an object for reading. The error is a plain io error (callers name the
/// path): for an object, its text names the URL and the HTTP status.
pub fn open(path: &Path) -> std::io::Result<InputFile> {
    open_at(&Location::of(path))
}

/// [`open`] of a [`Location`].
pub fn open_at(at: &Location) -> std::io::Result<InputFile> {
    if let Some(p) = at.local() {
        return File::open(p).map(InputFile::Local);
    }
    #[cfg(feature = "remote")]
    {
        remote::RangeReader::open(at.given()).map(InputFile::Remote)
    }
    #[cfg(not(feature = "remote"))]
    {
        Err(std::io::Error::other(no_remote(at.given()).to_string()))
    }
}

/// What is at a path or URL.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Missing,
    File,
    /// A folder, or a prefix with objects under it.
    Folder,
}

/// Whether `path` is a file, a folder (prefix) or nothing.
pub fn kind(path: &Path) -> Result<Kind> {
    kind_at(&Location::of(path))
}

/// [`kind`] of a [`Location`].
pub fn kind_at(at: &Location) -> Result<Kind> {
    if let Some(p) = at.local() {
        return Ok(if p.is_dir() {
            Kind::Folder
        } else if p.exists() {
            Kind::File
        } else {
            Kind::Missing
        });
    }
    #[cfg(feature = "remote")]
    {
        remote::kind(at.given())
    }
    #[cfg(not(feature = "remote"))]
    {
        Err(no_remote(at.given()))
    }
}

pub fn is_dir(path: &Path) -> bool {
    matches!(kind(path), Ok(Kind::Folder))
}

pub fn exists(path: &Path) -> bool {
    !matches!(kind(path), Ok(Kind::Missing) | Err(_))
}

/// Every file under a folder or prefix, as paths relative to it, in name order.
pub fn list_files(dir: &Path) -> Result<Vec<PathBuf>> {
    if !is_remote(dir) {
        let root = localize(dir);
        let mut out = Vec::new();
        collect_local(&root, &root, &mut out)?;
        out.sort();
        return Ok(out);
    }
    #[cfg(feature = "remote")]
    {
        remote::list(dir)
    }
    #[cfg(not(feature = "remote"))]
    {
        Err(no_remote(dir))
    }
}

fn collect_local(root: &Path, dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let p = entry.path();
        if p.is_dir() {
            collect_local(root, &p, out)?;
        } else if let Ok(rel) = p.strip_prefix(root) {
            out.push(rel.to_path_buf());
        }
    }
    Ok(())
}

/// The size in bytes of a file or object, or of every file under a folder or prefix.
pub fn size(path: &Path) -> Result<u64> {
    match kind(path)? {
        Kind::Folder => {
            let mut total = 0;
            for rel in list_files(path)? {
                total += size(&join(path, &rel))?;
            }
            Ok(total)
        }
        _ => open(path)
            .and_then(|f| f.len())
            .map_err(|e| Error::io(path, e)),
    }
}

/// `dir` joined with a relative name; for a URL prefix with exactly one `/` between them.
pub fn join(dir: &Path, rel: &Path) -> PathBuf {
    if is_url(dir) {
        let d = dir.to_string_lossy();
        let r = rel.to_string_lossy().replace('\\', "/");
        PathBuf::from(format!(
            "{}/{}",
            d.trim_end_matches('/'),
            r.trim_start_matches('/')
        ))
    } else {
        dir.join(rel)
    }
}

/// Keeps a local copy of a remote object (see [`local_copy`]) while it is held.
#[cfg(feature = "remote")]
pub type LocalCopyGuard = std::sync::Arc<tempfile::TempDir>;
#[cfg(not(feature = "remote"))]
pub type LocalCopyGuard = ();

/// A local copy of a remote ROS 2 bag folder or `.db3` file (sqlite reads only files), in a
/// temporary folder removed when the returned guard is dropped; `None` for local paths.
pub fn local_copy(path: &Path) -> Result<Option<(LocalCopyGuard, PathBuf)>> {
    if !is_remote(path) {
        return Ok(None);
    }
    #[cfg(feature = "remote")]
    {
        remote::download(path).map(Some)
    }
    #[cfg(not(feature = "remote"))]
    {
        Err(no_remote(path))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_and_paths() {
        assert!(is_url(Path::new("s3://bucket/key.mcap")));
        assert!(is_url(Path::new("https://host/x")));
        assert!(!is_url(Path::new("/tmp/x.mcap")));
        assert!(!is_url(Path::new("C://x")));
        assert!(!is_url(Path::new("relative/file.mcap")));
        assert!(is_remote(Path::new("gs://b/k")));
        assert!(!is_remote(Path::new("file:///tmp/x.mcap")));
        assert_eq!(
            localize(Path::new("file:///tmp/a%20b.mcap")),
            PathBuf::from("/tmp/a b.mcap")
        );
        assert_eq!(
            join(Path::new("s3://b/logs/"), Path::new("a/x.mcap")),
            PathBuf::from("s3://b/logs/a/x.mcap")
        );
        assert_eq!(
            join(Path::new("s3://b/logs"), Path::new("x.mcap")),
            PathBuf::from("s3://b/logs/x.mcap")
        );
    }
}
