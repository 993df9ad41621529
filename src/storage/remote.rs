//! Object storage through `object_store`, bridged to dce's synchronous readers and writers by
//! one small tokio runtime.
//!
//! Reads: [`RangeReader`] (`Read + Seek`) fetches an object in blocks of
//! `DCE_REMOTE_BLOCK_MB` (default 4) by ranged GETs, only the blocks a reader touches, each at
//! most once per process: fetched blocks are kept in an unnamed temporary file (the OS removes
//! it when dce exits), so the index pass and the rewrite pass that follow it, and chunk-level
//! reads by the trainer, read the network once. Nothing is held in memory beyond the block
//! being copied; an MCAP reader asks for the footer and summary first and then the chunks it
//! wants, so a log is read in requests that add up to at most its size.
//!
//! Writes: [`Upload`] streams an output as a multipart upload in parts of 8 MiB (at most 4 in
//! flight); `finish` completes it, and dropping it unfinished (an error, Ctrl-C, a lost
//! connection) aborts it, so no object appears.
//!
//! Stores are built from the URL and the environment as `object_store` reads it (`AWS_*`,
//! `GOOGLE_*`, `AZURE_*`: credentials, `AWS_ENDPOINT_URL`, `AWS_ALLOW_HTTP`, ...). Transient
//! failures (timeouts, 5xx, lost connections) are retried with exponential backoff:
//! `DCE_REMOTE_RETRIES` times (default 10) within `DCE_REMOTE_RETRY_TIMEOUT_S` seconds (default
//! 180). `DCE_REMOTE_STATS=1` prints the requests and bytes read when dce exits.

use std::collections::HashMap;
use std::fs::File;
use std::io::{Read, Seek, SeekFrom, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

use futures::TryStreamExt;
use object_store::path::Path as ObjPath;
use object_store::{
    BackoffConfig, ObjectStore, ObjectStoreExt, ObjectStoreScheme, RetryConfig, WriteMultipart,
};

use super::Kind;
use crate::{Error, Result};

/// Bytes per multipart part (S3 wants at least 5 MiB for every part but the last).
const PART_BYTES: usize = 8 << 20;
/// Parts uploading at once: bounds an upload's memory to about 32 MiB.
const PARTS_IN_FLIGHT: usize = 4;
/// Objects whose fetched blocks are kept (batch mode reads one log after another).
const OBJECTS_KEPT: usize = 4;

static REQUESTS: AtomicU64 = AtomicU64::new(0);
static BYTES: AtomicU64 = AtomicU64::new(0);

/// (GET requests, bytes received) of ranged reads and downloads so far in this process.
pub fn stats() -> (u64, u64) {
    (
        REQUESTS.load(Ordering::Relaxed),
        BYTES.load(Ordering::Relaxed),
    )
}

fn runtime() -> &'static tokio::runtime::Runtime {
    static RT: OnceLock<tokio::runtime::Runtime> = OnceLock::new();
    RT.get_or_init(|| {
        // Two workers: the work is waiting on the network, and the cores belong to rayon.
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("dce-remote")
            .enable_all()
            .build()
            .expect("the tokio runtime starts")
    })
}

fn block_on<F: std::future::Future>(f: F) -> F::Output {
    runtime().block_on(f)
}

fn env_u64(name: &str, default: u64) -> u64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or(default)
}

fn retry_config() -> RetryConfig {
    RetryConfig {
        backoff: BackoffConfig {
            init_backoff: Duration::from_millis(100),
            max_backoff: Duration::from_secs(15),
            base: 2.0,
        },
        max_retries: env_u64("DCE_REMOTE_RETRIES", 10) as usize,
        retry_timeout: Duration::from_secs(env_u64("DCE_REMOTE_RETRY_TIMEOUT_S", 180)),
    }
}

/// An object store error as an io error (the caller's path names the URL), in object_store's
/// own words, which name the request and the HTTP status of a refused one.
pub(crate) fn os_err(e: object_store::Error) -> std::io::Error {
    let kind = match &e {
        object_store::Error::NotFound { .. } => std::io::ErrorKind::NotFound,
        object_store::Error::PermissionDenied { .. }
        | object_store::Error::Unauthenticated { .. } => std::io::ErrorKind::PermissionDenied,
        _ => std::io::ErrorKind::Other,
    };
    // The caller names the URL; object_store's text has the request and the HTTP status.
    let text = match &e {
        object_store::Error::NotFound { .. } => "no such object (HTTP 404)".to_string(),
        _ => e.to_string(),
    };
    std::io::Error::new(kind, text)
}

/// The store that serves a URL and the object's path in it. Stores are kept per scheme and
/// authority (one connection pool per bucket).
fn store_for(url_text: &str) -> std::io::Result<(Arc<dyn ObjectStore>, ObjPath)> {
    static STORES: OnceLock<Mutex<HashMap<String, Arc<dyn ObjectStore>>>> = OnceLock::new();
    let bad = |why: String| std::io::Error::new(std::io::ErrorKind::InvalidInput, why);
    let url = url::Url::parse(url_text).map_err(|e| bad(format!("{url_text}: not a URL: {e}")))?;
    let (scheme, path) = ObjectStoreScheme::parse(&url).map_err(|e| {
        bad(format!(
            "{url_text}: not an object storage URL dce knows: {e}"
        ))
    })?;
    let key = url[..url::Position::BeforePath].to_string();
    let stores = STORES.get_or_init(Default::default);
    if let Some(s) = stores.lock().ok().and_then(|m| m.get(&key).cloned()) {
        return Ok((s, path));
    }
    let built: std::result::Result<Arc<dyn ObjectStore>, object_store::Error> = match scheme {
        ObjectStoreScheme::AmazonS3 => object_store::aws::AmazonS3Builder::from_env()
            .with_url(url_text)
            .with_retry(retry_config())
            .build()
            .map(|s| Arc::new(s) as _),
        ObjectStoreScheme::GoogleCloudStorage => {
            object_store::gcp::GoogleCloudStorageBuilder::from_env()
                .with_url(url_text)
                .with_retry(retry_config())
                .build()
                .map(|s| Arc::new(s) as _)
        }
        ObjectStoreScheme::MicrosoftAzure => object_store::azure::MicrosoftAzureBuilder::from_env()
            .with_url(url_text)
            .with_retry(retry_config())
            .build()
            .map(|s| Arc::new(s) as _),
        ObjectStoreScheme::Http => object_store::http::HttpBuilder::new()
            .with_url(key.clone())
            .with_retry(retry_config())
            .build()
            .map(|s| Arc::new(s) as _),
        other => {
            return Err(bad(format!(
                "{url_text}: {other:?} URLs are not object storage dce reads (use s3://, gs://, \
                 az://, http(s):// or file://)"
            )))
        }
    };
    let store = built.map_err(|e| {
        std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("{url_text}: cannot set up the object store: {e}"),
        )
    })?;
    if let Ok(mut m) = stores.lock() {
        m.insert(key, store.clone());
    }
    Ok((store, path))
}

fn url_of(path: &Path) -> String {
    path.to_string_lossy().into_owned()
}

/// An object being read: its size, and the blocks fetched so far (kept in `spill`).
struct RemoteObject {
    url: String,
    store: Arc<dyn ObjectStore>,
    path: ObjPath,
    len: u64,
    block: u64,
    spill: File,
    /// Which blocks `spill` holds. The lock is held while a block is fetched, so two readers
    /// never fetch the same block.
    have: Mutex<Vec<bool>>,
}

impl RemoteObject {
    fn open(url: &str) -> std::io::Result<Arc<RemoteObject>> {
        static OBJECTS: OnceLock<Mutex<Vec<Arc<RemoteObject>>>> = OnceLock::new();
        let objects = OBJECTS.get_or_init(Default::default);
        if let Ok(mut list) = objects.lock() {
            if let Some(i) = list.iter().position(|o| o.url == url) {
                let o = list.remove(i);
                list.push(o.clone());
                return Ok(o);
            }
        }
        let (store, path) = store_for(url)?;
        let meta = block_on(store.head(&path)).map_err(os_err)?;
        // KiB granularity for tests (small blocks on small logs); MiB is what users set.
        let block = match std::env::var("DCE_REMOTE_BLOCK_KB") {
            Ok(_) => env_u64("DCE_REMOTE_BLOCK_KB", 4096).clamp(64, 1 << 20) << 10,
            Err(_) => env_u64("DCE_REMOTE_BLOCK_MB", 4).clamp(1, 1024) << 20,
        };
        let blocks = meta.size.div_ceil(block) as usize;
        let spill = tempfile::tempfile()?;
        let o = Arc::new(RemoteObject {
            url: url.to_string(),
            store,
            path,
            len: meta.size,
            block,
            spill,
            have: Mutex::new(vec![false; blocks]),
        });
        if let Ok(mut list) = objects.lock() {
            list.push(o.clone());
            // Readers hold their own reference; dropping it here only ends the sharing.
            while list.len() > OBJECTS_KEPT {
                list.remove(0);
            }
        }
        Ok(o)
    }

    /// Makes sure block `i` is in `spill`.
    fn ensure(&self, i: usize) -> std::io::Result<()> {
        let mut have = self
            .have
            .lock()
            .map_err(|_| std::io::Error::other("a reader of this object panicked"))?;
        if have[i] {
            return Ok(());
        }
        let start = i as u64 * self.block;
        let end = (start + self.block).min(self.len);
        REQUESTS.fetch_add(1, Ordering::Relaxed);
        let bytes = block_on(self.store.get_range(&self.path, start..end)).map_err(|e| {
            let e = os_err(e);
            std::io::Error::new(e.kind(), format!("reading bytes {start}..{end}: {e}"))
        })?;
        BYTES.fetch_add(bytes.len() as u64, Ordering::Relaxed);
        if bytes.len() as u64 != end - start {
            // The object changed (was cut short or replaced) since it was opened.
            return Err(std::io::Error::new(
                std::io::ErrorKind::UnexpectedEof,
                format!(
                    "{}: asked for bytes {start}..{end} and got {} bytes; the object changed \
                     while it was read",
                    self.url,
                    bytes.len()
                ),
            ));
        }
        self.spill.write_all_at(&bytes, start)?;
        have[i] = true;
        Ok(())
    }
}

/// A `Read + Seek` view of an object (see the module docs).
pub struct RangeReader {
    obj: Arc<RemoteObject>,
    pos: u64,
}

impl RangeReader {
    pub fn open(path: &Path) -> std::io::Result<RangeReader> {
        Ok(RangeReader {
            obj: RemoteObject::open(&url_of(path))?,
            pos: 0,
        })
    }

    pub fn len(&self) -> u64 {
        self.obj.len
    }

    pub fn is_empty(&self) -> bool {
        self.obj.len == 0
    }
}

impl Read for RangeReader {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let len = self.obj.len;
        if self.pos >= len || buf.is_empty() {
            return Ok(0);
        }
        let i = (self.pos / self.obj.block) as usize;
        self.obj.ensure(i)?;
        let block_end = ((i as u64 + 1) * self.obj.block).min(len);
        let n = (buf.len() as u64).min(block_end - self.pos) as usize;
        self.obj.spill.read_exact_at(&mut buf[..n], self.pos)?;
        self.pos += n as u64;
        Ok(n)
    }
}

impl Seek for RangeReader {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        let new = match pos {
            SeekFrom::Start(p) => Some(p),
            SeekFrom::End(d) => self.obj.len.checked_add_signed(d),
            SeekFrom::Current(d) => self.pos.checked_add_signed(d),
        };
        match new {
            Some(p) => {
                self.pos = p;
                Ok(p)
            }
            None => Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "seek before the start of the object",
            )),
        }
    }
}

/// What is at a URL: an object, a prefix with objects under it, or nothing.
pub fn kind(path: &Path) -> Result<Kind> {
    let url = url_of(path);
    let (store, obj) = store_for(&url).map_err(|e| Error::io(path, e))?;
    if !url.ends_with('/') {
        // Opened (and kept) rather than only asked about: the reader that follows needs it.
        match RemoteObject::open(&url) {
            Ok(_) => return Ok(Kind::File),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(Error::io(path, e)),
        }
    }
    let mut listing = store.list(Some(&obj));
    match block_on(listing.try_next()) {
        Ok(Some(_)) => Ok(Kind::Folder),
        Ok(None) => Ok(Kind::Missing),
        Err(e) => Err(Error::io(path, os_err(e))),
    }
}

/// The objects under a prefix, relative to it, in name order.
pub fn list(dir: &Path) -> Result<Vec<PathBuf>> {
    let url = url_of(dir);
    let (store, prefix) = store_for(&url).map_err(|e| Error::io(dir, e))?;
    let metas: Vec<object_store::ObjectMeta> =
        block_on(store.list(Some(&prefix)).try_collect()).map_err(|e| Error::io(dir, os_err(e)))?;
    let base = prefix.as_ref().to_string();
    let mut out: Vec<PathBuf> = metas
        .iter()
        .filter_map(|m| {
            let full = m.location.as_ref();
            let rel = if base.is_empty() {
                full
            } else {
                full.strip_prefix(base.as_str())?.strip_prefix('/')?
            };
            (!rel.is_empty()).then(|| PathBuf::from(rel))
        })
        .collect();
    out.sort();
    Ok(out)
}

/// Downloads an object, or every object under a prefix, into a new temporary folder (for
/// sqlite, which reads only local files); streamed to disk, never whole in memory.
///
/// The copies of the last few URLs are kept (each pass over a bag reopens it): a later call
/// for the same URL gives the same copy.
pub fn download(path: &Path) -> Result<(Arc<tempfile::TempDir>, PathBuf)> {
    type Copies = Vec<(String, Arc<tempfile::TempDir>, PathBuf)>;
    static COPIES: OnceLock<Mutex<Copies>> = OnceLock::new();
    let url = url_of(path);
    let copies = COPIES.get_or_init(Default::default);
    if let Some((_, dir, local)) = copies
        .lock()
        .ok()
        .and_then(|c| c.iter().find(|(u, _, _)| *u == url).cloned())
    {
        return Ok((dir, local));
    }
    let (dir, local) = download_new(path)?;
    let dir = Arc::new(dir);
    if let Ok(mut c) = copies.lock() {
        c.push((url, dir.clone(), local.clone()));
        // Holders keep their own reference: the folder goes when the last one is dropped.
        while c.len() > 2 {
            c.remove(0);
        }
    }
    Ok((dir, local))
}

fn download_new(path: &Path) -> Result<(tempfile::TempDir, PathBuf)> {
    let url = url_of(path);
    let dir = tempfile::Builder::new()
        .prefix("dce-remote")
        .tempdir()
        .map_err(|e| Error::io(std::env::temp_dir(), e))?;
    let name = url
        .trim_end_matches('/')
        .rsplit('/')
        .next()
        .filter(|n| !n.is_empty())
        .unwrap_or("object")
        .to_string();
    let local = dir.path().join(&name);
    let files: Vec<(String, PathBuf)> = match kind(path)? {
        Kind::File => vec![(url.clone(), local.clone())],
        Kind::Folder => list(path)?
            .into_iter()
            .map(|rel| {
                let u = super::join(path, &rel).to_string_lossy().into_owned();
                (u, local.join(rel))
            })
            .collect(),
        Kind::Missing => {
            return Err(Error::io(
                path,
                std::io::Error::new(std::io::ErrorKind::NotFound, "no such object or prefix"),
            ))
        }
    };
    for (u, to) in files {
        if let Some(parent) = to.parent() {
            std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        }
        let (store, obj) = store_for(&u).map_err(|e| Error::io(&u, e))?;
        let mut file = File::create(&to).map_err(|e| Error::io(&to, e))?;
        block_on(async {
            REQUESTS.fetch_add(1, Ordering::Relaxed);
            let mut stream = store.get(&obj).await?.into_stream();
            while let Some(b) = stream.try_next().await? {
                BYTES.fetch_add(b.len() as u64, Ordering::Relaxed);
                file.write_all(&b)
                    .map_err(|e| object_store::Error::Generic {
                        store: "local copy",
                        source: Box::new(e),
                    })?;
            }
            Ok::<_, object_store::Error>(())
        })
        .map_err(|e| Error::io(&u, os_err(e)))?;
    }
    Ok((dir, local))
}

/// The size of an object.
pub fn size(path: &Path) -> Result<u64> {
    let url = url_of(path);
    let (store, obj) = store_for(&url).map_err(|e| Error::io(path, e))?;
    block_on(store.head(&obj))
        .map(|m| m.size)
        .map_err(|e| Error::io(path, os_err(e)))
}

/// An output streamed as a multipart upload (see the module docs).
pub struct Upload {
    upload: Option<WriteMultipart>,
}

impl Upload {
    pub fn start(path: &Path) -> Result<Upload> {
        let url = url_of(path);
        let (store, obj) = store_for(&url).map_err(|e| Error::io(path, e))?;
        let upload = block_on(store.put_multipart(&obj)).map_err(|e| {
            Error::io(path, {
                let e = os_err(e);
                std::io::Error::new(e.kind(), format!("starting the upload: {e}"))
            })
        })?;
        Ok(Upload {
            upload: Some(WriteMultipart::new_with_chunk_size(upload, PART_BYTES)),
        })
    }

    /// Uploads what is left and completes the upload: the object appears now.
    pub fn finish(mut self) -> std::io::Result<()> {
        let Some(up) = self.upload.take() else {
            return Err(std::io::Error::other("the upload was finished already"));
        };
        let _rt = runtime().enter();
        block_on(up.finish()).map(|_| ()).map_err(|e| {
            let e = os_err(e);
            std::io::Error::new(e.kind(), format!("completing the upload: {e}"))
        })
    }
}

impl Write for Upload {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        // No check of the interrupt flag here: the writers notice it between records, as for
        // a local file, and return `Error::Interrupted` (exit code 130); dropping the upload
        // then aborts it. (An `Interrupted` io error would only make `write_all` retry.)
        let Some(up) = self.upload.as_mut() else {
            return Err(std::io::Error::other("the upload was finished already"));
        };
        // Parts are sent by tasks on the runtime; waiting for capacity bounds memory and
        // brings back the error of a part that failed (after its retries).
        let _rt = runtime().enter();
        block_on(up.wait_for_capacity(PARTS_IN_FLIGHT)).map_err(|e| {
            let e = os_err(e);
            std::io::Error::new(e.kind(), format!("uploading: {e}"))
        })?;
        up.write(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Drop for Upload {
    fn drop(&mut self) {
        if let Some(up) = self.upload.take() {
            // Unfinished: abort, so that the parts sent are discarded and no object appears.
            // A lost connection may make this fail too; the object is not created either way.
            let _rt = runtime().enter();
            let _ = block_on(up.abort());
        }
    }
}
