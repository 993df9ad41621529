//! Writing MCAP files: [`LogWriter`] for new logs (synth, datasets) and the output-file
//! handling the rewrite path shares. Every output is written to a temporary file in the
//! output's folder and renamed into place only when complete; an error, a drop before
//! `finish()` or an interrupt removes the temporary file. Output is deterministic: no wall-clock
//! time goes into a file, and chunks are compressed on one thread.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use crate::msg::{self, ImageFamily, SchemaKind};
use crate::storage::Location;
use crate::{Error, Result};

/// Uncompressed bytes per chunk: a few 270x480 depth frames. Readers hold one chunk in memory.
pub const CHUNK_SIZE_BYTES: u64 = 4 << 20;

/// The library string dce writes into the MCAP header of logs it makes.
pub fn library() -> String {
    format!("dce {}", crate::VERSION)
}

/// zstd level of written chunks: depth frames are float noise to zstd, which gets about the
/// same ratio from level 1 as from its default (3), at less of the time.
pub const ZSTD_LEVEL: u32 = 1;

pub(crate) fn write_options(profile: &str, library: &str) -> mcap::WriteOptions {
    mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .compression_level(ZSTD_LEVEL)
        .chunk_size(Some(CHUNK_SIZE_BYTES))
        .profile(profile)
        .library(library)
        // Multithreaded zstd output depends on the thread count; rayon has the cores anyway.
        .compression_threads(0)
}

pub(crate) fn mcap_err(path: &Path, e: mcap::McapError) -> Error {
    match e {
        mcap::McapError::Io(io) => Error::io(path, io),
        other => Error::log(path, format!("writing: {other}")),
    }
}

/// Where an output's bytes go: a temporary local file, or (for a URL) a multipart upload.
/// The mcap writer needs `Seek`; an upload cannot seek, so it gets `NoSeek` (which only tells
/// the position) and a writer made with `disable_seeking` (see [`OutputFile::write_options`]),
/// which writes the same bytes.
pub(crate) enum Sink {
    Local(BufWriter<File>),
    #[cfg(feature = "remote")]
    Remote(mcap::write::NoSeek<BufWriter<crate::storage::remote::Upload>>),
}

impl std::io::Write for Sink {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match self {
            Sink::Local(w) => w.write(buf),
            #[cfg(feature = "remote")]
            Sink::Remote(w) => w.write(buf),
        }
    }
    fn write_all(&mut self, buf: &[u8]) -> std::io::Result<()> {
        match self {
            Sink::Local(w) => w.write_all(buf),
            #[cfg(feature = "remote")]
            Sink::Remote(w) => w.write_all(buf),
        }
    }
    fn flush(&mut self) -> std::io::Result<()> {
        match self {
            Sink::Local(w) => w.flush(),
            #[cfg(feature = "remote")]
            Sink::Remote(w) => w.flush(),
        }
    }
}

impl std::io::Seek for Sink {
    fn seek(&mut self, pos: std::io::SeekFrom) -> std::io::Result<u64> {
        match self {
            Sink::Local(w) => w.seek(pos),
            #[cfg(feature = "remote")]
            Sink::Remote(w) => w.seek(pos),
        }
    }
    fn stream_position(&mut self) -> std::io::Result<u64> {
        match self {
            Sink::Local(w) => w.stream_position(),
            #[cfg(feature = "remote")]
            Sink::Remote(w) => w.stream_position(),
        }
    }
}

/// A file being written: a temporary file beside its target, renamed into place by
/// [`OutputFile::persist`], removed when dropped before that. For a URL target the bytes are
/// streamed as a multipart upload, completed by `persist` and aborted when dropped before.
pub(crate) struct OutputFile {
    temp: Option<tempfile::NamedTempFile>,
    target: PathBuf,
    _guard: super::interrupt::OutputGuard,
}

impl OutputFile {
    /// Creates the temporary file (or starts the upload) for `target` and a buffered handle
    /// to write it. Where the target lives was decided by whoever made the [`Location`].
    pub fn create(target: &Location) -> Result<(Self, Sink)> {
        let Some(target) = target.local() else {
            return Self::create_remote(target.given());
        };
        let dir = match target.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        if target.is_dir() {
            return Err(Error::usage(format!(
                "{}: is a folder; give a file name for the output",
                target.display()
            )));
        }
        if !dir.is_dir() {
            return Err(Error::usage(format!(
                "{}: the output folder {} does not exist",
                target.display(),
                dir.display()
            )));
        }
        let name = target
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        // The guard first: a signal that comes once the temporary file exists must find the
        // handler installed and the file counted, or the process would die and leave it.
        let guard = super::interrupt::OutputGuard::new();
        let temp = tempfile::Builder::new()
            .prefix(&format!(".{name}."))
            .suffix(".tmp")
            .tempfile_in(&dir)
            .map_err(|e| Error::io(&dir, e))?;
        let file = temp
            .as_file()
            .try_clone()
            .map_err(|e| Error::io(temp.path(), e))?;
        Ok((
            OutputFile {
                temp: Some(temp),
                target: target.to_path_buf(),
                _guard: guard,
            },
            Sink::Local(BufWriter::with_capacity(1 << 20, file)),
        ))
    }

    #[cfg(feature = "remote")]
    fn create_remote(target: &Path) -> Result<(Self, Sink)> {
        if target.to_string_lossy().ends_with('/') {
            return Err(Error::usage(format!(
                "{}: is a prefix (ends in /); give an object name for the output",
                target.display()
            )));
        }
        // As for a file: a signal from now on stops the work, so the upload can be aborted.
        let guard = super::interrupt::OutputGuard::new();
        let upload = crate::storage::remote::Upload::start(target)?;
        Ok((
            OutputFile {
                temp: None,
                target: target.to_path_buf(),
                _guard: guard,
            },
            Sink::Remote(mcap::write::NoSeek::new(BufWriter::with_capacity(
                1 << 20,
                upload,
            ))),
        ))
    }

    #[cfg(not(feature = "remote"))]
    fn create_remote(target: &Path) -> Result<(Self, Sink)> {
        // Reading the URL gives the error that says how to get a build that writes it.
        Err(match crate::storage::open(target) {
            Err(e) => Error::io(target, e),
            Ok(_) => Error::usage(format!("{}: cannot write URLs", target.display())),
        })
    }

    /// The mcap writer options for this output: seeking is off for an upload.
    pub fn write_options(&self, profile: &str, library: &str) -> mcap::WriteOptions {
        write_options(profile, library).disable_seeking(self.temp.is_none())
    }

    pub fn target(&self) -> &Path {
        &self.target
    }

    /// Flushes `writer`, gives the file the usual permissions and renames it into place (or
    /// completes the upload).
    pub fn persist(self, writer: Sink) -> Result<()> {
        if super::interrupt::requested() {
            return Err(Error::Interrupted);
        }
        // One variant in a build without `remote`: a `let` would not compile with it.
        #[allow(clippy::infallible_destructuring_match)]
        let file = match writer {
            Sink::Local(w) => w,
            #[cfg(feature = "remote")]
            Sink::Remote(w) => {
                let upload = w
                    .into_inner()
                    .into_inner()
                    .map_err(|e| Error::io(&self.target, e.into_error()))?;
                return upload.finish().map_err(|e| Error::io(&self.target, e));
            }
        };
        let Some(temp) = self.temp else {
            return Err(Error::log(&self.target, "no temporary file to persist"));
        };
        let file = file
            .into_inner()
            .map_err(|e| Error::io(&self.target, e.into_error()))?;
        file.sync_all().map_err(|e| Error::io(&self.target, e))?;
        drop(file);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            // tempfile makes files 0600; outputs are ordinary files.
            std::fs::set_permissions(temp.path(), std::fs::Permissions::from_mode(0o644))
                .map_err(|e| Error::io(temp.path(), e))?;
        }
        temp.persist(&self.target)
            .map_err(|e| Error::io(&self.target, e.error))?;
        Ok(())
    }
}

/// A new MCAP log: zstd chunks, written to a temporary file and renamed into place by
/// [`LogWriter::finish`]. Dropping it unfinished removes the temporary file.
pub struct LogWriter {
    writer: Option<mcap::Writer<Sink>>,
    out: Option<OutputFile>,
    sequences: HashMap<u16, u32>,
    messages: u64,
}

impl LogWriter {
    /// Starts a log at `path` with MCAP profile `profile` (`"ros2"`, `"ros1"`, or `""`).
    pub fn create(path: &Path, profile: &str) -> Result<Self> {
        let (out, file) = OutputFile::create(&Location::of(path))?;
        let writer = out
            .write_options(profile, &library())
            .create(file)
            .map_err(|e| mcap_err(path, e))?;
        Ok(LogWriter {
            writer: Some(writer),
            out: Some(out),
            sequences: HashMap::new(),
            messages: 0,
        })
    }

    fn path(&self) -> PathBuf {
        self.out
            .as_ref()
            .map(|o| o.target().to_path_buf())
            .unwrap_or_default()
    }

    fn w(&mut self) -> Result<&mut mcap::Writer<Sink>> {
        let path = self.path();
        self.writer
            .as_mut()
            .ok_or_else(|| Error::log(path, "the log writer is finished"))
    }

    /// Adds a channel of dce's own message `kind` in `family` (schema from `schemas/`), and returns
    /// its id for [`LogWriter::write`].
    pub fn add_channel(
        &mut self,
        topic: &str,
        family: ImageFamily,
        kind: SchemaKind,
        metadata: &BTreeMap<String, String>,
    ) -> Result<u16> {
        let (name, encoding, data) = msg::schema_for(family, kind);
        self.add_channel_with_schema(
            topic,
            name,
            encoding,
            data,
            msg::message_encoding(family, kind),
            metadata,
        )
    }

    /// Adds a channel with any schema (`schema_encoding` "" and empty data: no schema).
    pub fn add_channel_with_schema(
        &mut self,
        topic: &str,
        schema_name: &str,
        schema_encoding: &str,
        schema_data: &[u8],
        message_encoding: &str,
        metadata: &BTreeMap<String, String>,
    ) -> Result<u16> {
        let path = self.path();
        let w = self.w()?;
        let schema_id =
            if schema_encoding.is_empty() && schema_data.is_empty() && schema_name.is_empty() {
                0
            } else {
                w.add_schema(schema_name, schema_encoding, schema_data)
                    .map_err(|e| mcap_err(&path, e))?
            };
        w.add_channel(schema_id, topic, message_encoding, metadata)
            .map_err(|e| mcap_err(&path, e))
    }

    /// Writes one message; sequence numbers count up per channel from 0.
    pub fn write(
        &mut self,
        channel: u16,
        log_time_ns: u64,
        publish_time_ns: u64,
        bytes: &[u8],
    ) -> Result<()> {
        let seq = self.sequences.entry(channel).or_insert(0);
        let sequence = *seq;
        *seq = seq.wrapping_add(1);
        self.write_with_sequence(channel, sequence, log_time_ns, publish_time_ns, bytes)
    }

    /// Writes one message with the sequence number it had at its source (e.g. a bag's).
    pub fn write_with_sequence(
        &mut self,
        channel: u16,
        sequence: u32,
        log_time_ns: u64,
        publish_time_ns: u64,
        bytes: &[u8],
    ) -> Result<()> {
        if super::interrupt::requested() {
            return Err(Error::Interrupted);
        }
        let path = self.path();
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence,
            log_time: log_time_ns,
            publish_time: publish_time_ns,
        };
        self.w()?
            .write_to_known_channel(&header, bytes)
            .map_err(|e| mcap_err(&path, e))?;
        self.messages += 1;
        Ok(())
    }

    /// Writes a metadata record.
    pub fn write_metadata(&mut self, name: &str, map: &BTreeMap<String, String>) -> Result<()> {
        let path = self.path();
        let m = mcap::records::Metadata {
            name: name.to_string(),
            metadata: map.clone(),
        };
        self.w()?.write_metadata(&m).map_err(|e| mcap_err(&path, e))
    }

    /// Writes an attachment (e.g. a dataset's manifest or a model file).
    pub fn attach(
        &mut self,
        name: &str,
        media_type: &str,
        log_time_ns: u64,
        data: &[u8],
    ) -> Result<()> {
        let path = self.path();
        let a = mcap::Attachment {
            log_time: log_time_ns,
            create_time: log_time_ns,
            name: name.to_string(),
            media_type: media_type.to_string(),
            data: std::borrow::Cow::Borrowed(data),
        };
        self.w()?.attach(&a).map_err(|e| mcap_err(&path, e))
    }

    /// Messages written so far.
    pub fn messages(&self) -> u64 {
        self.messages
    }

    /// Writes the summary and renames the file into place.
    pub fn finish(mut self) -> Result<()> {
        let path = self.path();
        let mut w = self
            .writer
            .take()
            .ok_or_else(|| Error::log(&path, "the log writer is finished"))?;
        w.finish().map_err(|e| mcap_err(&path, e))?;
        let file = w.into_inner();
        let out = self
            .out
            .take()
            .ok_or_else(|| Error::log(&path, "the log writer is finished"))?;
        out.persist(file)
    }
}

impl Drop for LogWriter {
    fn drop(&mut self) {
        // Unfinished: drop the mcap writer first (it writes its summary into the temporary
        // file), then the temporary file, which removes it.
        drop(self.writer.take());
        drop(self.out.take());
    }
}
