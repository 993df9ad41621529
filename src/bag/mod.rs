//! ROS 1 `.bag` files and ROS 2 bag folders as [`crate::source::MessageSource`]s.
//!
//! CONTRACT: `is_bag(path)` says whether a path is a bag (a `.bag` file / ROS 1 magic, or a
//! folder with `metadata.yaml`, or a `.db3` file); `open(path)` opens it. `crate::log::Log::open`
//! calls these, so every command reads bags directly.
//!
//! - [`ros1`]: ROS 1 bag format 2.0 (chunks uncompressed, bz2 or lz4), with or without an index.
//! - [`ros2`]: ROS 2 bag folders (`metadata.yaml` with `.db3` sqlite3 and/or `.mcap` files), and a
//!   lone `.db3` file; schemas from the bag's stored definitions, else from [`defs`].
//!
//! Every length read from a file is checked against the bytes there before anything is
//! allocated for it, and damage is an [`crate::Error::Log`] naming the file and the byte offset.

use std::borrow::Cow;
use std::io::Read;
use std::path::Path;

use crate::source::MessageSource;

pub mod defs;
pub mod ros1;
pub mod ros2;

/// Whether `path` is a ROS 1 bag, a ROS 2 bag folder or a ROS 2 `.db3` file.
///
/// Any folder counts (so that a folder without `metadata.yaml` gets a clear error from
/// [`open`] rather than "is a directory"), as do `.bag` and `.db3` files, a bag's
/// `metadata.yaml`, and any file starting with the ROS 1 bag magic.
pub fn is_bag(path: &Path) -> bool {
    if crate::storage::is_url(path) {
        return is_remote_bag(path);
    }
    if path.is_dir() {
        return true;
    }
    if path.file_name().is_some_and(|n| n == "metadata.yaml") {
        return true;
    }
    matches!(
        path.extension().and_then(|e| e.to_str()),
        Some("bag") | Some("db3")
    ) || ros1::has_magic(path)
}

/// [`is_bag`] for a URL: a prefix counts as a folder (a ROS 2 bag), an object by its name or
/// its first bytes (read through the block cache, so the MCAP reader that follows reuses them).
fn is_remote_bag(url: &Path) -> bool {
    let local = crate::storage::localize(url);
    if !crate::storage::is_remote(url) {
        return is_bag(&local);
    }
    if url.to_string_lossy().ends_with('/')
        || url.file_name().is_some_and(|n| n == "metadata.yaml")
        || matches!(
            url.extension().and_then(|e| e.to_str()),
            Some("bag") | Some("db3")
        )
    {
        return true;
    }
    if url.extension().is_some_and(|e| e == "mcap") {
        return false;
    }
    crate::storage::is_dir(url) || ros1::has_magic(url)
}

/// A source read from a local copy of a remote bag, which it keeps until dropped.
struct LocalCopy {
    source: Box<dyn MessageSource>,
    _dir: crate::storage::LocalCopyGuard,
}

impl MessageSource for LocalCopy {
    fn channels(&self) -> &[crate::source::SourceChannel] {
        self.source.channels()
    }
    fn profile(&self) -> &str {
        self.source.profile()
    }
    fn messages(
        &mut self,
    ) -> Box<dyn Iterator<Item = crate::Result<crate::source::SourceMessage<'static>>> + '_> {
        self.source.messages()
    }
    fn warnings(&self) -> Vec<String> {
        self.source.warnings()
    }
    fn set_recover(&mut self, recover: bool) {
        self.source.set_recover(recover)
    }
}

/// Opens a bag as a message source.
pub fn open(path: &Path) -> crate::Result<Box<dyn MessageSource>> {
    if crate::storage::is_url(path) {
        let local = crate::storage::localize(path);
        if !crate::storage::is_remote(path) {
            return open(&local);
        }
        // A ROS 1 bag is read in ranges like an MCAP file; ROS 2 bags (sqlite needs a local
        // file, and a folder is several objects) are copied to a temporary folder first.
        let is_ros1 = path.extension().is_some_and(|e| e == "bag")
            || (!path.to_string_lossy().ends_with('/')
                && path.extension().is_none_or(|e| e != "db3" && e != "yaml")
                && ros1::has_magic(path));
        if is_ros1 {
            return Ok(Box::new(ros1::Ros1Bag::open(path)?));
        }
        let Some((dir, local)) = crate::storage::local_copy(path)? else {
            return open(path);
        };
        let source = open(&local)?;
        return Ok(Box::new(LocalCopy { source, _dir: dir }));
    }
    if path.is_dir() {
        return Ok(Box::new(ros2::Ros2Bag::open_folder(path)?));
    }
    if path.file_name().is_some_and(|n| n == "metadata.yaml") {
        let folder = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        return Ok(Box::new(ros2::Ros2Bag::open_folder(folder)?));
    }
    if !path.exists() {
        return Err(crate::Error::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such file or folder"),
        ));
    }
    if path.extension().is_some_and(|e| e == "db3") || ros2::has_sqlite_magic(path) {
        return Ok(Box::new(ros2::Ros2Bag::open_db3(path)?));
    }
    Ok(Box::new(ros1::Ros1Bag::open(path)?))
}

/// Decompresses a block that its container says is `size` bytes uncompressed.
///
/// `compression` is the ROS 1 chunk name (`none`, `bz2`, `lz4`) or `zstd` (ROS 2 bags). The
/// output never grows past `size` (plus one byte, to notice a lying header), and memory is
/// reserved as data actually comes out, so a header claiming gigabytes costs nothing.
pub(crate) fn decompress<'a>(
    compression: &str,
    data: &'a [u8],
    size: usize,
) -> Result<Cow<'a, [u8]>, String> {
    let out = match compression {
        "none" | "" => Cow::Borrowed(data),
        "bz2" => Cow::Owned(read_bounded(bzip2::read::BzDecoder::new(data), size)?),
        "lz4" => {
            let decoder = lz4::Decoder::new(data).map_err(|e| format!("not an LZ4 frame: {e}"))?;
            Cow::Owned(read_bounded(decoder, size)?)
        }
        "zstd" => {
            let decoder =
                zstd::stream::read::Decoder::with_buffer(data).map_err(|e| format!("zstd: {e}"))?;
            Cow::Owned(read_bounded(decoder, size)?)
        }
        other => {
            return Err(format!(
                "unknown compression '{other}' (dce reads none, bz2, lz4 and zstd)"
            ))
        }
    };
    if out.len() != size {
        let got = if out.len() > size {
            format!("more than {size}")
        } else {
            out.len().to_string()
        };
        return Err(format!(
            "decompresses to {got} bytes, the header says {size} (damaged?)"
        ));
    }
    Ok(out)
}

fn read_bounded(reader: impl Read, size: usize) -> Result<Vec<u8>, String> {
    // Reserve what the header claims only up to a modest cap: the rest comes as it is produced.
    let mut out = Vec::with_capacity(size.min(8 << 20));
    reader
        .take(size as u64 + 1)
        .read_to_end(&mut out)
        .map_err(|e| format!("damaged compressed data: {e}"))?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    #[test]
    fn decompress_checks_size_and_names_unknown_compression() {
        let text = b"hello hello hello hello".repeat(10);
        let mut bz = bzip2::write::BzEncoder::new(Vec::new(), bzip2::Compression::best());
        bz.write_all(&text).unwrap();
        let bz = bz.finish().unwrap();
        assert_eq!(
            decompress("bz2", &bz, text.len()).unwrap().as_ref(),
            &text[..]
        );
        let short = decompress("bz2", &bz, text.len() - 1).unwrap_err();
        assert!(short.contains("more than"), "{short}");
        let long = decompress("bz2", &bz, text.len() + 5).unwrap_err();
        assert!(long.contains(&text.len().to_string()), "{long}");
        assert!(decompress("bz2", &bz[..bz.len() / 2], text.len()).is_err());

        let mut lz = lz4::EncoderBuilder::new().build(Vec::new()).unwrap();
        lz.write_all(&text).unwrap();
        let (lz, r) = lz.finish();
        r.unwrap();
        assert_eq!(
            decompress("lz4", &lz, text.len()).unwrap().as_ref(),
            &text[..]
        );
        assert!(decompress("lz4", &lz[..lz.len() / 2], text.len()).is_err());
        assert!(decompress("lz4", b"garbage!", 3).is_err());

        let unknown = decompress("brotli", &text, text.len()).unwrap_err();
        assert!(
            unknown.contains("unknown compression 'brotli'"),
            "{unknown}"
        );
        assert!(decompress("none", &text, text.len() + 1).is_err());
    }

    #[test]
    fn a_lying_size_does_not_allocate_it() {
        // 4 GiB claimed, a few bytes given: fails on the size, without reserving 4 GiB.
        let err = decompress("bz2", b"BZh91AY&SY", u32::MAX as usize).unwrap_err();
        assert!(!err.is_empty());
    }
}
