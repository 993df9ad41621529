//! ROS 2 bags: a folder with `metadata.yaml` and its storage files (`.db3` sqlite3 and/or
//! `.mcap`), or a lone `.db3` file.
//!
//! Messages are CDR. A channel's schema is the bag's stored definition where it has one (the
//! `message_definitions` table of Iron and later `.db3` files, the schema records of `.mcap`
//! files), else the bundled definition of a common type ([`super::defs`]), else none (with a
//! warning). QoS profiles go to channel metadata under `offered_qos_profiles` and the type hash
//! under `topic_type_hash`, as rosbag2's MCAP storage writes them.
//!
//! Files are read one after the other in the order `metadata.yaml` lists them (rosbag2 splits a
//! recording into files by time), each in timestamp order. A `.db3` is read by a thread that
//! hands rows over a small bounded queue, so memory holds a few messages, not the file. An
//! `.mcap` is read by dce's own MCAP reader (`crate::source::reader`, the one plain `.mcap` logs go
//! through: one chunk in memory, CRCs checked, every length bounded by the file), its channels
//! taken from its summary section, or from a pass over the file where it has none.

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap, VecDeque};
use std::fs::File;
use std::io::{BufReader, Read, Seek};
use std::path::{Path, PathBuf};
use std::sync::mpsc;

use crate::source::reader::{read_summary_section, McapReader, MAGIC, MAX_RECORD_BYTES};
use crate::source::records::{op, parse, split_records, Rec};
use crate::source::{MessageSource, SourceChannel, SourceMessage, SourceSchema};
use crate::{Error, Result};

const SQLITE_MAGIC: &[u8] = b"SQLite format 3\0";

/// How many decoded rows a `.db3` reader thread may run ahead of its consumer.
const DB3_QUEUE: usize = 16;

/// A single message decompressed past this is treated as damage (`compression_mode: message`).
const MAX_MESSAGE_BYTES: usize = 1 << 31;

/// Whether the file starts with the SQLite 3 magic.
pub fn has_sqlite_magic(path: &Path) -> bool {
    let mut head = [0u8; 16];
    File::open(path)
        .and_then(|mut f| f.read_exact(&mut head))
        .is_ok()
        && head == SQLITE_MAGIC
}

fn has_mcap_magic(path: &Path) -> bool {
    let mut head = [0u8; 8];
    File::open(path)
        .and_then(|mut f| f.read_exact(&mut head))
        .is_ok()
        && &head == MAGIC
}

/// How the bag compressed its data.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Compression {
    None,
    /// Each message's bytes are a zstd frame.
    MessageZstd,
    /// Each storage file is zstd-compressed whole (decompressed to a temporary file to read).
    FileZstd,
}

/// One storage file of the bag.
enum Storage {
    Db3 {
        /// The file read (a temporary copy for `compression_mode: file`).
        path: PathBuf,
        /// The file as the user knows it, for messages.
        shown: PathBuf,
        /// topics.id -> channel id.
        topic_channel: HashMap<i64, u16>,
        /// Holds the decompressed copy of a `compression_mode: file` bag alive.
        _temp: Option<tempfile::TempPath>,
    },
    Mcap {
        path: PathBuf,
        shown: PathBuf,
        /// The file's channel id -> our channel id.
        channel_map: HashMap<u16, u16>,
        _temp: Option<tempfile::TempPath>,
    },
}

impl Storage {
    fn shown(&self) -> &Path {
        match self {
            Storage::Db3 { shown, .. } | Storage::Mcap { shown, .. } => shown,
        }
    }
}

/// A ROS 2 bag opened for reading.
pub struct Ros2Bag {
    path: PathBuf,
    storages: Vec<Storage>,
    channels: Vec<SourceChannel>,
    compression: Compression,
    warnings: Vec<String>,
    /// `--recover` for the next messages pass ([`MessageSource::set_recover`]).
    recover: bool,
}

impl std::fmt::Debug for Ros2Bag {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ros2Bag")
            .field("path", &self.path)
            .field("channels", &self.channels.len())
            .finish()
    }
}

/// What `metadata.yaml` says about one topic (used where the storage file says less).
#[derive(Debug, Default, Clone)]
struct YamlTopic {
    offered_qos_profiles: Option<String>,
    type_description_hash: Option<String>,
}

/// The parts of `metadata.yaml` dce uses.
#[derive(Debug, Default)]
struct BagMetadata {
    files: Vec<String>,
    compression: Option<(String, String)>,
    topics: HashMap<String, YamlTopic>,
}

fn parse_metadata(path: &Path, text: &str) -> Result<BagMetadata> {
    use serde_yaml_ng::Value;
    let root: Value = serde_yaml_ng::from_str(text).map_err(|e| {
        let at = e
            .location()
            .map(|l| format!("at byte {} (line {}): ", l.index(), l.line()))
            .unwrap_or_default();
        Error::log(path, format!("{at}not YAML: {e}"))
    })?;
    let info = root.get("rosbag2_bagfile_information").ok_or_else(|| {
        Error::log(
            path,
            "no 'rosbag2_bagfile_information' section: not a rosbag2 metadata.yaml",
        )
    })?;
    let text_of = |v: &Value| -> Option<String> {
        match v {
            Value::String(s) => Some(s.clone()),
            Value::Null => None,
            other => serde_yaml_ng::to_string(other)
                .ok()
                .map(|s| s.trim_end().to_string()),
        }
    };
    let mut meta = BagMetadata::default();
    // Newer bags list `files` (with per-file details); all list `relative_file_paths`.
    if let Some(paths) = info.get("relative_file_paths").and_then(Value::as_sequence) {
        for p in paths {
            let p = p
                .as_str()
                .ok_or_else(|| Error::log(path, "relative_file_paths holds a non-string entry"))?;
            meta.files.push(p.to_string());
        }
    }
    if meta.files.is_empty() {
        if let Some(files) = info.get("files").and_then(Value::as_sequence) {
            for f in files {
                if let Some(p) = f.get("path").and_then(Value::as_str) {
                    meta.files.push(p.to_string());
                }
            }
        }
    }
    let mode = info
        .get("compression_mode")
        .and_then(text_of)
        .unwrap_or_default();
    let format = info
        .get("compression_format")
        .and_then(text_of)
        .unwrap_or_default();
    if !mode.is_empty() && !mode.eq_ignore_ascii_case("none") {
        meta.compression = Some((mode, format));
    }
    if let Some(topics) = info
        .get("topics_with_message_count")
        .and_then(Value::as_sequence)
    {
        for t in topics {
            let Some(m) = t.get("topic_metadata") else {
                continue;
            };
            let Some(name) = m.get("name").and_then(Value::as_str) else {
                continue;
            };
            let topic = YamlTopic {
                offered_qos_profiles: m.get("offered_qos_profiles").and_then(text_of),
                type_description_hash: m
                    .get("type_description_hash")
                    .and_then(text_of)
                    .filter(|s| !s.is_empty()),
            };
            meta.topics.insert(name.to_string(), topic);
        }
    }
    Ok(meta)
}

impl Ros2Bag {
    /// Opens a bag folder through its `metadata.yaml`.
    pub fn open_folder(folder: &Path) -> Result<Self> {
        let yaml_path = folder.join("metadata.yaml");
        if !yaml_path.is_file() {
            let has_storage = std::fs::read_dir(folder)
                .map_err(|e| Error::io(folder, e))?
                .filter_map(|e| e.ok())
                .any(|e| {
                    e.path()
                        .extension()
                        .is_some_and(|x| x == "db3" || x == "mcap")
                });
            let hint = if has_storage {
                ": open one of its .db3 files directly, or rebuild the metadata with `ros2 bag reindex`"
            } else {
                ""
            };
            return Err(Error::log(
                folder,
                format!("no metadata.yaml here, so this is not a ROS 2 bag folder{hint}"),
            ));
        }
        let text = std::fs::read_to_string(&yaml_path).map_err(|e| Error::io(&yaml_path, e))?;
        let meta = parse_metadata(&yaml_path, &text)?;
        if meta.files.is_empty() {
            return Err(Error::log(
                &yaml_path,
                "lists no storage files (relative_file_paths is empty)",
            ));
        }
        let compression = match &meta.compression {
            None => Compression::None,
            Some((mode, format)) => {
                if !format.eq_ignore_ascii_case("zstd") {
                    return Err(Error::log(
                        &yaml_path,
                        format!(
                            "unknown compression format '{format}' (mode '{mode}'): dce reads zstd"
                        ),
                    ));
                }
                match mode.to_ascii_lowercase().as_str() {
                    "message" => Compression::MessageZstd,
                    "file" => Compression::FileZstd,
                    other => {
                        return Err(Error::log(
                            &yaml_path,
                            format!("unknown compression mode '{other}'"),
                        ))
                    }
                }
            }
        };
        let mut bag = Ros2Bag {
            path: folder.to_path_buf(),
            storages: Vec::new(),
            channels: Vec::new(),
            compression,
            warnings: Vec::new(),
            recover: false,
        };
        for relative in &meta.files {
            let file = resolve_storage_file(folder, relative).ok_or_else(|| {
                Error::log(
                    &yaml_path,
                    format!(
                        "lists storage file '{relative}', which is not in {}",
                        folder.display()
                    ),
                )
            })?;
            bag.add_storage(&file, &meta.topics)?;
        }
        Ok(bag)
    }

    /// Opens a lone `.db3` file (no `metadata.yaml` needed: its tables say everything).
    pub fn open_db3(path: &Path) -> Result<Self> {
        let mut bag = Ros2Bag {
            path: path.to_path_buf(),
            storages: Vec::new(),
            channels: Vec::new(),
            compression: Compression::None,
            warnings: Vec::new(),
            recover: false,
        };
        bag.add_storage(path, &HashMap::new())?;
        Ok(bag)
    }

    /// Things the user should be told (schemaless channels, decompression to a temporary file).
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }

    fn add_storage(&mut self, file: &Path, yaml_topics: &HashMap<String, YamlTopic>) -> Result<()> {
        let mut temp = None;
        let mut read_path = file.to_path_buf();
        if self.compression == Compression::FileZstd {
            let decompressed = decompress_to_temp(file)?;
            self.warnings.push(format!(
                "{}: compressed whole (zstd): read from a decompressed temporary copy",
                file.display()
            ));
            read_path = decompressed.to_path_buf();
            temp = Some(decompressed);
        }
        if has_sqlite_magic(&read_path) {
            let warned = self.warnings.len();
            let topic_channel = match self.db3_channels(file, &read_path, yaml_topics, false) {
                Ok(map) => map,
                Err(e) => {
                    // A file cut short is refused whole unless sqlite is told to read the pages
                    // that are there: then the topics (near the start) usually read, and the
                    // messages pass fails at the damage (or, with --recover, goes past it).
                    self.warnings.truncate(warned);
                    self.db3_channels(file, &read_path, yaml_topics, true)
                        .map_err(|_| e)?
                }
            };
            self.storages.push(Storage::Db3 {
                path: read_path,
                shown: file.to_path_buf(),
                topic_channel,
                _temp: temp,
            });
        } else if has_mcap_magic(&read_path) {
            let channel_map = self.mcap_channels(file, &read_path)?;
            self.storages.push(Storage::Mcap {
                path: read_path,
                shown: file.to_path_buf(),
                channel_map,
                _temp: temp,
            });
        } else {
            return Err(Error::log(
                file,
                "at byte 0: neither a sqlite3 (.db3) nor an MCAP storage file",
            ));
        }
        Ok(())
    }

    /// The channel id for a topic, shared by every storage file that has it.
    fn channel_for(&mut self, candidate: SourceChannel) -> Result<u16> {
        if let Some(c) = self.channels.iter().find(|c| {
            c.topic == candidate.topic
                && c.message_encoding == candidate.message_encoding
                && c.schema.as_ref().map(|s| &s.name) == candidate.schema.as_ref().map(|s| &s.name)
        }) {
            return Ok(c.id);
        }
        let id = u16::try_from(self.channels.len()).map_err(|_| {
            Error::log(
                &self.path,
                "more than 65535 topics: MCAP channel ids are 16 bits",
            )
        })?;
        self.channels.push(SourceChannel { id, ..candidate });
        Ok(id)
    }

    fn db3_channels(
        &mut self,
        shown: &Path,
        path: &Path,
        yaml_topics: &HashMap<String, YamlTopic>,
        salvage: bool,
    ) -> Result<HashMap<i64, u16>> {
        let db = open_db(shown, path, salvage)?;
        let sql = |e: rusqlite::Error| Error::log(shown, format!("sqlite: {e}"));
        if !table_exists(&db, "topics").map_err(sql)?
            || !table_exists(&db, "messages").map_err(sql)?
        {
            return Err(Error::log(
                shown,
                "a sqlite3 file without the 'topics' and 'messages' tables of a ROS 2 bag",
            ));
        }
        let qos_col = if column_exists(&db, "topics", "offered_qos_profiles").map_err(sql)? {
            "offered_qos_profiles"
        } else {
            "NULL"
        };
        let hash_col = if column_exists(&db, "topics", "type_description_hash").map_err(sql)? {
            "type_description_hash"
        } else {
            "NULL"
        };
        let query = format!("SELECT id, name, type, serialization_format, {qos_col}, {hash_col} FROM topics ORDER BY id");
        let mut stmt = db.prepare(&query).map_err(sql)?;
        type TopicRow = (i64, String, String, String, Option<String>, Option<String>);
        let rows: Vec<TopicRow> = stmt
            .query_map([], |r| {
                Ok((
                    r.get(0)?,
                    r.get(1)?,
                    r.get(2)?,
                    r.get(3)?,
                    r.get(4)?,
                    r.get(5)?,
                ))
            })
            .map_err(sql)?
            .collect::<rusqlite::Result<_>>()
            .map_err(sql)?;
        drop(stmt);

        let mut stored: HashMap<String, (String, String)> = HashMap::new();
        if table_exists(&db, "message_definitions").map_err(sql)? {
            let mut stmt = db
                .prepare("SELECT topic_type, encoding, encoded_message_definition FROM message_definitions ORDER BY id")
                .map_err(sql)?;
            let defs = stmt
                .query_map([], |r| {
                    Ok((
                        r.get::<_, String>(0)?,
                        r.get::<_, String>(1)?,
                        r.get::<_, String>(2)?,
                    ))
                })
                .map_err(sql)?;
            for d in defs {
                let (ty, encoding, text) = d.map_err(sql)?;
                // rosbag2 stores an empty definition where it could not find one when recording.
                if !text.is_empty() {
                    stored.entry(ty).or_insert((encoding, text));
                }
            }
        }

        let mut map = HashMap::new();
        for (topic_id, name, ty, format, qos, hash) in rows {
            let yaml = yaml_topics.get(&name).cloned().unwrap_or_default();
            let schema = match stored.get(&ty) {
                Some((encoding, text)) => Some(SourceSchema {
                    name: ty.clone(),
                    encoding: encoding.clone(),
                    data: text.clone().into_bytes(),
                }),
                None => match super::defs::definition(&ty) {
                    Some(text) => Some(SourceSchema {
                        name: ty.clone(),
                        encoding: "ros2msg".into(),
                        data: text.as_bytes().to_vec(),
                    }),
                    None => {
                        self.warnings.push(format!(
                            "{}: topic {name} has type {ty}, whose definition neither the bag stores nor dce bundles: its channel is schemaless",
                            shown.display()
                        ));
                        None
                    }
                },
            };
            let mut metadata = BTreeMap::new();
            if let Some(q) = qos.or(yaml.offered_qos_profiles) {
                metadata.insert("offered_qos_profiles".to_string(), q);
            }
            if let Some(h) = hash
                .filter(|h| !h.is_empty())
                .or(yaml.type_description_hash)
            {
                metadata.insert("topic_type_hash".to_string(), h);
            }
            let encoding = if format.is_empty() {
                "cdr".to_string()
            } else {
                format
            };
            let id = self.channel_for(SourceChannel {
                id: 0,
                topic: name,
                message_encoding: encoding,
                schema,
                metadata,
            })?;
            map.insert(topic_id, id);
        }
        Ok(map)
    }

    fn mcap_channels(&mut self, shown: &Path, path: &Path) -> Result<HashMap<u16, u16>> {
        let file_channels = match read_mcap_summary(shown, path)? {
            Some(channels) => channels,
            None => {
                self.warnings.push(format!(
                    "{}: MCAP without a summary (unfinished?): scanned for its channels",
                    shown.display()
                ));
                scan_mcap_channels(shown, path)?
            }
        };
        let mut map = HashMap::new();
        for (file_id, channel) in file_channels {
            let id = self.channel_for(channel)?;
            map.insert(file_id, id);
        }
        Ok(map)
    }

    fn message_bytes(
        &self,
        shown: &Path,
        topic_channel: u16,
        log_time_ns: u64,
        data: Vec<u8>,
    ) -> Result<Vec<u8>> {
        if self.compression != Compression::MessageZstd {
            return Ok(data);
        }
        let decoder = zstd::stream::read::Decoder::with_buffer(&data[..])
            .map_err(|e| Error::log(shown, format!("zstd: {e}")))?;
        let mut out = Vec::with_capacity(data.len().saturating_mul(4).min(64 << 20));
        decoder
            .take(MAX_MESSAGE_BYTES as u64 + 1)
            .read_to_end(&mut out)
            .map_err(|e| {
                let topic = self
                    .channels
                    .get(usize::from(topic_channel))
                    .map(|c| c.topic.clone())
                    .unwrap_or_default();
                Error::Message {
                    path: shown.to_path_buf(),
                    topic,
                    log_time_ns,
                    reason: format!("damaged zstd message: {e}"),
                }
            })?;
        if out.len() > MAX_MESSAGE_BYTES {
            return Err(Error::log(
                shown,
                format!("a message decompresses to more than {MAX_MESSAGE_BYTES} bytes"),
            ));
        }
        Ok(out)
    }
}

fn resolve_storage_file(folder: &Path, relative: &str) -> Option<PathBuf> {
    let direct = folder.join(relative);
    if direct.is_file() {
        return Some(direct);
    }
    // Bags of the first ROS 2 releases list their files without the extension; a listed
    // file may also carry a folder prefix that a moved bag no longer has.
    let name = Path::new(relative).file_name()?;
    [
        folder.join(name),
        folder.join(format!("{relative}.db3")),
        folder.join(format!("{relative}.mcap")),
    ]
    .into_iter()
    .find(|candidate| candidate.is_file())
}

fn decompress_to_temp(file: &Path) -> Result<tempfile::TempPath> {
    let input = File::open(file).map_err(|e| Error::io(file, e))?;
    let mut temp =
        tempfile::NamedTempFile::new().map_err(|e| Error::io(std::env::temp_dir(), e))?;
    zstd::stream::copy_decode(BufReader::new(input), temp.as_file_mut())
        .map_err(|e| Error::log(file, format!("damaged zstd file: {e}")))?;
    Ok(temp.into_temp_path())
}

/// A read-only connection. `salvage`: read a file cut short, see below.
fn open_db(shown: &Path, path: &Path, salvage: bool) -> Result<rusqlite::Connection> {
    use rusqlite::OpenFlags;
    if !has_sqlite_magic(path) {
        return Err(Error::log(shown, "at byte 0: not a sqlite3 file"));
    }
    let db = rusqlite::Connection::open_with_flags(
        path,
        OpenFlags::SQLITE_OPEN_READ_ONLY | OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )
    .map_err(|e| Error::log(shown, format!("sqlite: {e}")))?;
    // A file cut short (a recording that lost power) holds fewer pages than its header says:
    // sqlite refuses such a file whole unless the schema is "writable" (on a read-only
    // connection that writes nothing). Then it reads the pages there, and a page that is not
    // there reads as zeros, which is damage sqlite reports where the page is needed. (A page
    // cut in the middle would read as partly zeros, which sqlite may not notice: the messages
    // pass salvages from a copy cut to whole pages.)
    if salvage {
        db.execute_batch("PRAGMA writable_schema = ON")
            .map_err(|e| Error::log(shown, format!("sqlite: {e}")))?;
    }
    Ok(db)
}

fn table_exists(db: &rusqlite::Connection, table: &str) -> rusqlite::Result<bool> {
    db.query_row(
        "SELECT EXISTS(SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = ?1)",
        [table],
        |r| r.get(0),
    )
}

fn column_exists(db: &rusqlite::Connection, table: &str, column: &str) -> rusqlite::Result<bool> {
    let n: i64 = db.query_row(
        "SELECT COUNT(*) FROM pragma_table_info(?1) WHERE name = ?2",
        [table, column],
        |r| r.get(0),
    )?;
    Ok(n > 0)
}

/// An error of dce's MCAP reader on `path` (a temporary copy for `compression_mode: file`),
/// told about the storage file as the user knows it.
fn named(e: Error, path: &Path, shown: &Path) -> Error {
    match e {
        Error::Log { path: p, reason } if p == path => {
            Error::log(shown, format!("MCAP storage file: {reason}"))
        }
        Error::Io { path: p, error } if p == path => Error::io(shown, error),
        other => other,
    }
}

fn mcap_err(shown: &Path, e: impl std::fmt::Display) -> Error {
    Error::log(shown, format!("MCAP storage file: {e}"))
}

/// The file's channels (id, channel with its schema) from its summary section: `None` where
/// the file has no footer or summary that reads whole (an unfinished file: the caller scans).
fn read_mcap_summary(shown: &Path, path: &Path) -> Result<Option<Vec<(u16, SourceChannel)>>> {
    let mut file = crate::storage::open(path).map_err(|e| Error::io(shown, e))?;
    let file_len = file.len().map_err(|e| Error::io(shown, e))?;
    // Past the magic and header, and no bigger than dce reads.
    let summary = match read_summary_section(&mut file, file_len, MAX_RECORD_BYTES) {
        Some(s) if s.start >= MAGIC.len() as u64 && s.crc_holds() => s.bytes,
        _ => return Ok(None),
    };
    let Ok(raw) = split_records(&summary) else {
        return Ok(None);
    };
    let mut schemas: HashMap<u16, SourceSchema> = HashMap::new();
    let mut channels: BTreeMap<u16, (u16, SourceChannel)> = BTreeMap::new();
    for (opcode, _, body) in raw {
        if !matches!(opcode, op::SCHEMA | op::CHANNEL) {
            continue;
        }
        match parse(opcode, body, false) {
            Ok(Some(Rec::Schema {
                id,
                name,
                encoding,
                data,
            })) => {
                schemas.insert(
                    id,
                    SourceSchema {
                        name,
                        encoding,
                        data,
                    },
                );
            }
            Ok(Some(Rec::Channel {
                id,
                schema_id,
                topic,
                message_encoding,
                metadata,
            })) => {
                channels.entry(id).or_insert((
                    schema_id,
                    SourceChannel {
                        id: 0,
                        topic,
                        message_encoding,
                        schema: None,
                        metadata,
                    },
                ));
            }
            Ok(_) => {}
            Err(_) => return Ok(None),
        }
    }
    Ok(Some(
        channels
            .into_iter()
            .map(|(id, (schema_id, mut channel))| {
                channel.schema = schemas.get(&schema_id).cloned();
                (id, channel)
            })
            .collect(),
    ))
}

/// The channels of an MCAP without a summary, found by reading it through (one chunk in memory
/// at a time). Damage does not stop the pass (the reader goes past it as `--recover` does:
/// whether the messages pass may is decided then): an unfinished file that ends in the middle
/// of a record keeps what came before. A file in which no channel reads is an error naming the
/// damage.
fn scan_mcap_channels(shown: &Path, path: &Path) -> Result<Vec<(u16, SourceChannel)>> {
    let mut reader = McapReader::new(path, true, false).map_err(|e| named(e, path, shown))?;
    let mut schemas: HashMap<u16, SourceSchema> = HashMap::new();
    let mut channels = Vec::new();
    let mut seen = std::collections::HashSet::new();
    while let Some(group) = reader.next_group() {
        let group = match group {
            Ok(g) => g,
            Err(e) if channels.is_empty() => return Err(named(e, path, shown)),
            Err(_) => break,
        };
        for rec in group.records {
            match rec {
                Rec::Schema {
                    id,
                    name,
                    encoding,
                    data,
                } => {
                    schemas.insert(
                        id,
                        SourceSchema {
                            name,
                            encoding,
                            data,
                        },
                    );
                }
                Rec::Channel {
                    id,
                    schema_id,
                    topic,
                    message_encoding,
                    metadata,
                } if seen.insert(id) => {
                    channels.push((
                        id,
                        SourceChannel {
                            id: 0,
                            topic,
                            message_encoding,
                            schema: schemas.get(&schema_id).cloned(),
                            metadata,
                        },
                    ));
                }
                _ => {}
            }
        }
    }
    let lost = reader.take_lost();
    if channels.is_empty() && !lost.is_empty() {
        return Err(mcap_err(
            shown,
            format!("no channel could be read: {}", lost.join("; ")),
        ));
    }
    Ok(channels)
}

/// A message on its way out of a storage reader: (our channel id, log time, publish time, sequence, bytes).
type Row = (u16, u64, u64, u32, Vec<u8>);

/// Reads every message of one `.db3` in timestamp order, on its own thread.
///
/// With `recover`, a read that fails (a damaged page, or pages missing from a truncated file)
/// does not end it: the rows not handed out yet are read on in id order (the order rosbag2
/// inserted them, as they arrived), past the rows that cannot be read, and each run of those
/// comes out as an error item saying which ids were lost and between which log times. sqlite
/// itself finds the rows (a seek by id per probe): dce does not parse the file's pages.
fn spawn_db3(
    shown: PathBuf,
    path: PathBuf,
    topic_channel: HashMap<i64, u16>,
    recover: bool,
) -> mpsc::Receiver<Result<Row>> {
    let (tx, rx) = mpsc::sync_channel(DB3_QUEUE);
    std::thread::spawn(move || {
        let mut rows = Db3Rows {
            shown,
            topic_channel,
            recover,
            sequences: HashMap::new(),
            handed_out: IdRanges::default(),
            tx,
        };
        if let Err(e) = rows.run(&path) {
            let _ = rows.tx.send(Err(e));
        }
    });
    rx
}

/// A set of row ids kept as runs (start -> end, inclusive): rows come out of a `.db3` in
/// timestamp order, which is id order in bags recorded live, so a pass over millions of rows
/// costs a few runs, not a set entry per row.
#[derive(Debug, Default)]
struct IdRanges(BTreeMap<i64, i64>);

impl IdRanges {
    fn contains(&self, id: i64) -> bool {
        self.0
            .range(..=id)
            .next_back()
            .is_some_and(|(_, &end)| end >= id)
    }

    fn insert(&mut self, id: i64) {
        if self.contains(id) {
            return;
        }
        let before = self
            .0
            .range(..id)
            .next_back()
            .filter(|(_, &end)| end.checked_add(1) == Some(id))
            .map(|(&start, _)| start);
        let after = id
            .checked_add(1)
            .and_then(|next| self.0.remove(&next).map(|end| (next, end)));
        let end = after.map_or(id, |(_, end)| end);
        match before {
            Some(start) => {
                self.0.insert(start, end);
            }
            None => {
                self.0.insert(id, end);
            }
        }
    }
}

/// A row of the messages table: id, topic id, timestamp, data.
type DbRow = (i64, i64, i64, Vec<u8>);

/// Why a `.db3` pass stopped early.
enum Db3Stop {
    /// The consumer stopped reading.
    Consumer,
    /// sqlite could not read on: the error, and the id of the last row read whole before it.
    Damage(rusqlite::Error, Option<i64>),
}

/// The state of one `.db3` reader thread.
struct Db3Rows {
    shown: PathBuf,
    topic_channel: HashMap<i64, u16>,
    recover: bool,
    sequences: HashMap<u16, u32>,
    /// With `recover`: the ids handed out by the timestamp-ordered pass, so that the id-ordered
    /// pass after damage hands out each row once.
    handed_out: IdRanges,
    tx: mpsc::SyncSender<Result<Row>>,
}

impl Db3Rows {
    /// Hands a row (or, with `recover`, a note of what was lost) to the consumer: false when
    /// it stopped reading.
    fn send(&self, item: Result<Row>) -> bool {
        self.tx.send(item).is_ok()
    }

    /// The row as a message; a row whose fields do not make one is an error (with `recover`,
    /// only that row is lost).
    fn row(&mut self, topic_id: i64, timestamp: i64, data: Vec<u8>) -> Result<Row> {
        let channel = *self.topic_channel.get(&topic_id).ok_or_else(|| {
            Error::log(
                &self.shown,
                format!("a message of topic id {topic_id}, which the topics table does not have"),
            )
        })?;
        let time_ns = u64::try_from(timestamp).map_err(|_| {
            Error::log(
                &self.shown,
                format!("a message with negative timestamp {timestamp}"),
            )
        })?;
        let sequence = self.sequences.entry(channel).or_default();
        let row = (channel, time_ns, time_ns, *sequence, data);
        *sequence = sequence.wrapping_add(1);
        Ok(row)
    }

    /// Hands out one row read from the file: false when the consumer stopped, or (without
    /// `recover`) the row was an error.
    fn hand_out(&mut self, id: i64, topic_id: i64, timestamp: i64, data: Vec<u8>) -> bool {
        let row = self.row(topic_id, timestamp, data);
        let ok = row.is_ok();
        if self.recover {
            self.handed_out.insert(id);
        }
        self.send(row) && (ok || self.recover)
    }

    fn run(&mut self, path: &Path) -> Result<()> {
        let db = open_db(&self.shown, path, false)?;
        let stop = self.by_time(&db);
        drop(db);
        match stop {
            Ok(()) | Err(Db3Stop::Consumer) => Ok(()),
            Err(Db3Stop::Damage(e, _)) if !self.recover => Err(Error::log(
                &self.shown,
                format!(
                    "sqlite: {e}, reading the messages table (the file is damaged or cut \
                     short); pass --recover to keep the rows that read"
                ),
            )),
            Err(Db3Stop::Damage(e, _)) => {
                let (whole, _temp) = self.whole_pages(path)?;
                let db = open_db(&self.shown, whole.as_deref().unwrap_or(path), true)?;
                self.by_id(&db, e.to_string())
            }
        }
    }

    /// With `recover`: where the file ends inside a page (whose missing part sqlite would read
    /// as zeros, maybe without noticing), a temporary copy without that page, and a note of it.
    fn whole_pages(&self, path: &Path) -> Result<(Option<PathBuf>, Option<tempfile::TempPath>)> {
        let io = |e| Error::io(&self.shown, e);
        let mut file = File::open(path).map_err(io)?;
        let len = file.metadata().map_err(io)?.len();
        let mut head = [0u8; 18];
        file.read_exact(&mut head).map_err(io)?;
        let page = match u16::from_be_bytes([head[16], head[17]]) {
            1 => 65536,
            n => u64::from(n),
        };
        if page < 512 || len % page == 0 {
            return Ok((None, None));
        }
        let whole = len - len % page;
        let mut temp =
            tempfile::NamedTempFile::new().map_err(|e| Error::io(std::env::temp_dir(), e))?;
        file.seek(std::io::SeekFrom::Start(0)).map_err(io)?;
        std::io::copy(&mut (&mut file).take(whole), temp.as_file_mut())
            .map_err(|e| Error::io(temp.path(), e))?;
        let note = format!(
            "the file ends {} bytes into page {} (of {page} bytes): read without that page",
            len % page,
            whole / page + 1
        );
        let _ = self.send(Err(Error::log(&self.shown, note)));
        let temp = temp.into_temp_path();
        Ok((Some(temp.to_path_buf()), Some(temp)))
    }

    /// Every row in timestamp order, as rosbag2 reads them.
    fn by_time(&mut self, db: &rusqlite::Connection) -> std::result::Result<(), Db3Stop> {
        let damage = |e| Db3Stop::Damage(e, None);
        let mut stmt = db
            .prepare("SELECT id, topic_id, timestamp, data FROM messages ORDER BY timestamp, id")
            .map_err(damage)?;
        let mut rows = stmt.query([]).map_err(damage)?;
        while let Some(row) = rows.next().map_err(damage)? {
            let (id, topic_id, timestamp, data) = (|| {
                Ok::<_, rusqlite::Error>((
                    row.get::<_, i64>(0)?,
                    row.get::<_, i64>(1)?,
                    row.get::<_, i64>(2)?,
                    row.get::<_, Vec<u8>>(3)?,
                ))
            })()
            .map_err(damage)?;
            if !self.hand_out(id, topic_id, timestamp, data) {
                return Err(Db3Stop::Consumer);
            }
        }
        Ok(())
    }

    /// The first row with id `from` or more, read whole: `Ok(None)` when there is none.
    fn probe(db: &rusqlite::Connection, from: i64) -> rusqlite::Result<Option<DbRow>> {
        use rusqlite::OptionalExtension;
        db.query_row(
            "SELECT id, topic_id, timestamp, data FROM messages WHERE id >= ?1 ORDER BY id LIMIT 1",
            [from],
            |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?, r.get(3)?)),
        )
        .optional()
    }

    /// With `recover`, after the timestamp-ordered pass failed (sqlite's error `what`): the
    /// rows it did not hand out, in id order, going past runs of rows that cannot be read.
    fn by_id(&mut self, db: &rusqlite::Connection, what: String) -> Result<()> {
        let mut lost_first = Some(what);
        // The next id to read, and the log time of the last row read whole before it.
        let mut from = i64::MIN;
        let mut time_before: Option<i64> = None;
        loop {
            match self.by_id_from(db, from, &mut time_before) {
                Ok(()) => break,
                Err(Db3Stop::Consumer) => return Ok(()),
                Err(Db3Stop::Damage(e, last)) => {
                    let bad_from = last.map_or(from, |l| l.saturating_add(1));
                    let reason = match lost_first.take() {
                        Some(first) if first != e.to_string() => {
                            format!("sqlite: {first} (in timestamp order), then {e} (by id)")
                        }
                        _ => format!("sqlite: {e}"),
                    };
                    match Self::skip_damage(db, bad_from) {
                        Some((next, next_time)) => {
                            let ids = if bad_from == i64::MIN {
                                format!("the rows up to id {}", next - 1)
                            } else {
                                format!("the rows from id {bad_from} to id {}", next - 1)
                            };
                            let times = match time_before {
                                Some(t) => format!(" (between log time {t} and {next_time} ns)"),
                                None => format!(" (before log time {next_time} ns)"),
                            };
                            let note = format!(
                                "{reason}: {ids} of the messages table could not be read{times} \
                                 and were lost; went on at id {next}"
                            );
                            if !self.send(Err(Error::log(&self.shown, note))) {
                                return Ok(());
                            }
                            from = next;
                        }
                        None => {
                            let note = match time_before {
                                _ if bad_from == i64::MIN => format!(
                                    "{reason}: no row of the messages table could be read (is \
                                     the file truncated?)"
                                ),
                                Some(t) => format!(
                                    "{reason}: the rows from id {bad_from} on of the messages \
                                     table (log time after {t} ns) could not be read and were \
                                     lost (is the file truncated?)"
                                ),
                                None => format!(
                                    "{reason}: the rows from id {bad_from} on of the messages \
                                     table could not be read and were lost (is the file \
                                     truncated?)"
                                ),
                            };
                            let _ = self.send(Err(Error::log(&self.shown, note)));
                            return Ok(());
                        }
                    }
                }
            }
        }
        if let Some(what) = lost_first {
            // Every row read in id order: the damage was in the timestamp order only (an index).
            let note = format!(
                "sqlite: {what}, reading the messages in timestamp order (the timestamp index \
                 is damaged?): every row read in id order instead, none lost"
            );
            let _ = self.send(Err(Error::log(&self.shown, note)));
        }
        Ok(())
    }

    fn by_id_from(
        &mut self,
        db: &rusqlite::Connection,
        from: i64,
        time_before: &mut Option<i64>,
    ) -> std::result::Result<(), Db3Stop> {
        let mut last = None;
        let mut stmt = db
            .prepare(
                "SELECT id, topic_id, timestamp, data FROM messages WHERE id >= ?1 ORDER BY id",
            )
            .map_err(|e| Db3Stop::Damage(e, None))?;
        let mut rows = stmt.query([from]).map_err(|e| Db3Stop::Damage(e, None))?;
        loop {
            let row = match rows.next() {
                Ok(Some(row)) => row,
                Ok(None) => return Ok(()),
                Err(e) => return Err(Db3Stop::Damage(e, last)),
            };
            let read = (|| {
                Ok::<_, rusqlite::Error>((
                    row.get::<_, i64>(0)?,
                    row.get::<_, i64>(1)?,
                    row.get::<_, i64>(2)?,
                    row.get::<_, Vec<u8>>(3)?,
                ))
            })();
            let (id, topic_id, timestamp, data) = read.map_err(|e| Db3Stop::Damage(e, last))?;
            last = Some(id);
            *time_before = Some(timestamp);
            if self.handed_out.contains(id) {
                continue;
            }
            if !self.hand_out(id, topic_id, timestamp, data) {
                return Err(Db3Stop::Consumer);
            }
        }
    }

    /// The smallest id after `bad_from` from which a row reads whole, with its log time,
    /// assuming the rows that cannot be read are a run: a doubling search for an id from which
    /// sqlite reads (a row, or the end of the table), then a binary search back to the first.
    /// `None` when no later row reads.
    fn skip_damage(db: &rusqlite::Connection, bad_from: i64) -> Option<(i64, i64)> {
        let mut lo = bad_from; // from here nothing reads
        let mut step: i64 = 1;
        let mut hi = loop {
            let at = bad_from.checked_add(step)?;
            match Self::probe(db, at) {
                Ok(_) => break at,
                Err(_) => {
                    lo = at;
                    step = step.checked_mul(2)?;
                }
            }
        };
        while hi - lo > 1 {
            let mid = lo + (hi - lo) / 2;
            match Self::probe(db, mid) {
                Ok(_) => hi = mid,
                Err(_) => lo = mid,
            }
        }
        match Self::probe(db, hi) {
            Ok(Some((id, _, t, _))) => Some((id, t)),
            _ => None,
        }
    }
}

/// Messages of the bag: storage files one after the other.
struct Ros2Messages<'a> {
    bag: &'a Ros2Bag,
    next_storage: usize,
    current: Option<Box<dyn Iterator<Item = Result<Row>> + 'a>>,
    done: bool,
}

impl<'a> Ros2Messages<'a> {
    fn open_storage(&self, storage: &'a Storage) -> Box<dyn Iterator<Item = Result<Row>> + 'a> {
        match storage {
            Storage::Db3 {
                path,
                shown,
                topic_channel,
                ..
            } => Box::new(
                spawn_db3(
                    shown.clone(),
                    path.clone(),
                    topic_channel.clone(),
                    self.bag.recover,
                )
                .into_iter(),
            ),
            Storage::Mcap {
                path,
                shown,
                channel_map,
                ..
            } => Box::new(McapMessages::new(
                shown.clone(),
                path.clone(),
                channel_map.clone(),
                self.bag.recover,
            )),
        }
    }
}

impl Iterator for Ros2Messages<'_> {
    type Item = Result<SourceMessage<'static>>;

    fn next(&mut self) -> Option<Self::Item> {
        while !self.done {
            if let Some(current) = &mut self.current {
                match current.next() {
                    Some(Ok((channel_id, log_time_ns, publish_time_ns, sequence, data))) => {
                        let shown = self
                            .bag
                            .storages
                            .get(self.next_storage.wrapping_sub(1))
                            .map(Storage::shown)
                            .unwrap_or(&self.bag.path);
                        return Some(
                            match self.bag.message_bytes(shown, channel_id, log_time_ns, data) {
                                Ok(data) => Ok(SourceMessage {
                                    channel_id,
                                    sequence,
                                    log_time_ns,
                                    publish_time_ns,
                                    data: Cow::Owned(data),
                                }),
                                Err(e) => {
                                    // With --recover only this message is lost.
                                    self.done = !self.bag.recover;
                                    Err(e)
                                }
                            },
                        );
                    }
                    Some(Err(e)) => {
                        // With --recover the storage reader noted what it went past and goes
                        // on (it ends its own stream where nothing more can be read).
                        self.done = !self.bag.recover;
                        return Some(Err(e));
                    }
                    None => self.current = None,
                }
            }
            let Some(storage) = self.bag.storages.get(self.next_storage) else {
                self.done = true;
                break;
            };
            self.next_storage += 1;
            self.current = Some(self.open_storage(storage));
        }
        None
    }
}

/// The messages of an MCAP storage file in file order, read by dce's MCAP reader (the one plain
/// `.mcap` logs go through): one chunk in memory at a time, chunk CRCs checked, every length
/// bounded by the file, damage an error naming the storage file. With `recover` the reader goes
/// past damage as it does for plain MCAP logs, and each thing it went past comes out as an
/// error item (naming the storage file) without ending the stream.
struct McapMessages {
    shown: PathBuf,
    path: PathBuf,
    channel_map: HashMap<u16, u16>,
    reader: Option<McapReader>,
    /// The reader reached the end of the data section (or gave up).
    finished: bool,
    /// The messages of the chunk read last, not yet handed out, and (with `recover`) what the
    /// reader went past before them.
    pending: VecDeque<Result<Row>>,
    recover: bool,
    done: bool,
}

impl McapMessages {
    fn new(shown: PathBuf, path: PathBuf, channel_map: HashMap<u16, u16>, recover: bool) -> Self {
        McapMessages {
            shown,
            path,
            channel_map,
            reader: None,
            finished: false,
            pending: VecDeque::new(),
            recover,
            done: false,
        }
    }

    /// What the reader went past (with `recover`), queued as errors naming the storage file.
    fn queue_lost(&mut self) {
        if let Some(reader) = self.reader.as_mut() {
            for note in reader.take_lost() {
                self.pending.push_back(Err(mcap_err(&self.shown, note)));
            }
        }
    }

    /// Fills `pending` from the next group: `Ok(false)` at the end of the file.
    fn fill(&mut self) -> Result<bool> {
        if self.finished {
            return Ok(false);
        }
        if self.reader.is_none() {
            self.reader = Some(
                McapReader::new(&self.path, self.recover, false)
                    .map_err(|e| named(e, &self.path, &self.shown))?,
            );
        }
        let Some(reader) = self.reader.as_mut() else {
            return Ok(false);
        };
        let group = match reader.next_group() {
            None => {
                self.finished = true;
                self.queue_lost();
                return Ok(!self.pending.is_empty());
            }
            Some(g) => g.map_err(|e| named(e, &self.path, &self.shown))?,
        };
        self.queue_lost();
        for rec in group.records {
            let Rec::Message {
                channel_id,
                sequence,
                log_time,
                publish_time,
                data,
            } = rec
            else {
                continue;
            };
            let row = match self.channel_map.get(&channel_id) {
                Some(&channel) => Ok((channel, log_time, publish_time, sequence, data)),
                None => Err(mcap_err(
                    &self.shown,
                    format!(
                        "a message on channel {channel_id} at log time {log_time} ns, \
                         which the file does not declare"
                    ),
                )),
            };
            self.pending.push_back(row);
        }
        Ok(true)
    }
}

impl Iterator for McapMessages {
    type Item = Result<Row>;

    fn next(&mut self) -> Option<Self::Item> {
        while !self.done {
            if let Some(item) = self.pending.pop_front() {
                if item.is_err() && !self.recover {
                    self.done = true;
                    self.pending.clear();
                }
                return Some(item);
            }
            match self.fill() {
                Ok(true) => {}
                Ok(false) => self.done = true,
                Err(e) => {
                    self.done = true;
                    return Some(Err(e));
                }
            }
        }
        None
    }
}

impl MessageSource for Ros2Bag {
    fn channels(&self) -> &[SourceChannel] {
        &self.channels
    }

    fn profile(&self) -> &str {
        "ros2"
    }

    fn messages(&mut self) -> Box<dyn Iterator<Item = Result<SourceMessage<'static>>> + '_> {
        Box::new(Ros2Messages {
            bag: self,
            next_storage: 0,
            current: None,
            done: false,
        })
    }

    fn warnings(&self) -> Vec<String> {
        self.warnings.clone()
    }

    fn set_recover(&mut self, recover: bool) {
        self.recover = recover;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metadata_yaml_gives_files_compression_and_qos() {
        let text = r#"
rosbag2_bagfile_information:
  version: 9
  storage_identifier: sqlite3
  relative_file_paths:
    - a_0.db3
    - a_1.db3
  compression_format: zstd
  compression_mode: MESSAGE
  topics_with_message_count:
    - topic_metadata:
        name: /x
        type: std_msgs/msg/String
        serialization_format: cdr
        offered_qos_profiles:
          - history: keep_last
            depth: 5
        type_description_hash: RIHS01_ab
      message_count: 3
"#;
        let meta = parse_metadata(Path::new("m.yaml"), text).unwrap();
        assert_eq!(meta.files, ["a_0.db3", "a_1.db3"]);
        assert_eq!(
            meta.compression,
            Some(("MESSAGE".to_string(), "zstd".to_string()))
        );
        let x = &meta.topics["/x"];
        assert!(x
            .offered_qos_profiles
            .as_deref()
            .unwrap()
            .contains("depth: 5"));
        assert_eq!(x.type_description_hash.as_deref(), Some("RIHS01_ab"));
    }

    #[test]
    fn id_ranges_merge_runs() {
        let mut ids = IdRanges::default();
        for id in [5, 6, 7, 9, 1, 8, i64::MAX, i64::MIN, 3, 2] {
            ids.insert(id);
            assert!(ids.contains(id));
        }
        ids.insert(6);
        assert_eq!(
            ids.0.iter().map(|(&a, &b)| (a, b)).collect::<Vec<_>>(),
            [(i64::MIN, i64::MIN), (1, 3), (5, 9), (i64::MAX, i64::MAX)]
        );
        assert!(!ids.contains(4) && !ids.contains(0) && !ids.contains(10));
    }

    #[test]
    fn bad_metadata_yaml_names_the_byte() {
        let err = parse_metadata(
            Path::new("bag/metadata.yaml"),
            "rosbag2_bagfile_information:\n  files: [a\n",
        )
        .unwrap_err();
        let text = err.to_string();
        assert!(
            text.contains("bag/metadata.yaml") && text.contains("at byte"),
            "{text}"
        );
        let err = parse_metadata(Path::new("m.yaml"), "other: 1\n").unwrap_err();
        assert!(err.to_string().contains("rosbag2_bagfile_information"));
    }
}
