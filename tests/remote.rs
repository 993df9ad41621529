//! Object storage end to end, against a real S3 server: `s3s-fs` (crates.io, 0.14.1) started
//! on 127.0.0.1 on a free port with a temporary folder, reached through a small TCP relay that
//! counts the bytes the server sends and can stop the server after a given number of bytes
//! (a server that goes away mid-read or mid-upload).
//!
//! The server binary is `$DCE_S3S_FS` or `s3s-fs` on the PATH (`.ci/s3-server` installs it).
//! Without it these tests say so loudly and pass as skipped, unless `DCE_REQUIRE_S3=1` (CI),
//! where they fail. Batch mode over local folders needs no server and always runs.

use std::io::{Read, Write};
use std::net::{Shutdown, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::log_support::*;

const BUCKET: &str = "bucket";
const KEY_ID: &str = "dcetest";
const SECRET: &str = "dcetestsecret";

fn s3s_binary() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("DCE_S3S_FS") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .map(|d| d.join("s3s-fs"))
        .find(|p| p.is_file())
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn wait_for_port(port: u16) {
    let deadline = Instant::now() + Duration::from_secs(20);
    while TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            Instant::now() < deadline,
            "s3s-fs did not start on port {port}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The S3 server, its data folder and the relay in front of it.
struct S3 {
    bin: PathBuf,
    root: tempfile::TempDir,
    server_port: u16,
    server: Arc<Mutex<Option<Child>>>,
    relay: Relay,
}

/// Forwards 127.0.0.1:port to the server, counting what the server sends (`down`) and what
/// clients send (`up`); past `cut_after` bytes either way it kills the server and drops every
/// connection.
#[derive(Clone)]
struct Relay {
    port: u16,
    down: Arc<AtomicU64>,
    up: Arc<AtomicU64>,
    cut_after: Arc<AtomicU64>,
    cut: Arc<AtomicBool>,
}

fn spawn_server(bin: &Path, root: &Path, port: u16) -> Child {
    let child = Command::new(bin)
        .args([
            "--host",
            "127.0.0.1",
            "--port",
            &port.to_string(),
            "--access-key",
            KEY_ID,
            "--secret-key",
            SECRET,
        ])
        .arg(root)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("starting {}: {e}", bin.display()));
    wait_for_port(port);
    child
}

impl S3 {
    /// The server, or `None` (after saying so) where it is not installed.
    fn start() -> Option<S3> {
        let Some(bin) = s3s_binary() else {
            let msg = "\n\n*** SKIPPED: s3s-fs not found (set DCE_S3S_FS or put it on the PATH; \
                       .ci/s3-server installs it). The object storage tests did not run. ***\n";
            if std::env::var("DCE_REQUIRE_S3").is_ok_and(|v| v == "1") {
                panic!("{msg}DCE_REQUIRE_S3=1: the S3 server is required");
            }
            eprintln!("{msg}");
            return None;
        };
        let root = tempfile::tempdir().unwrap();
        std::fs::create_dir(root.path().join(BUCKET)).unwrap();
        let server_port = free_port();
        let server = Arc::new(Mutex::new(Some(spawn_server(
            &bin,
            root.path(),
            server_port,
        ))));
        let relay = Relay::start(server_port, server.clone());
        Some(S3 {
            bin,
            root,
            server_port,
            server,
            relay,
        })
    }

    fn restart(&self) {
        let mut guard = self.server.lock().unwrap();
        if let Some(mut c) = guard.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
        *guard = Some(spawn_server(&self.bin, self.root.path(), self.server_port));
        self.relay.cut.store(false, Ordering::SeqCst);
        self.relay.cut_after.store(u64::MAX, Ordering::SeqCst);
    }

    fn url(&self, key: &str) -> String {
        format!("s3://{BUCKET}/{key}")
    }

    /// Where the server keeps an object.
    fn file(&self, key: &str) -> PathBuf {
        self.root.path().join(BUCKET).join(key)
    }

    fn put(&self, key: &str, bytes: &[u8]) {
        let f = self.file(key);
        std::fs::create_dir_all(f.parent().unwrap()).unwrap();
        std::fs::write(f, bytes).unwrap();
    }

    /// Every object in the bucket (the server's files, its own bookkeeping left out).
    fn objects(&self) -> Vec<String> {
        let mut out = Vec::new();
        let base = self.root.path().join(BUCKET);
        let mut stack = vec![base.clone()];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else {
                    let rel = p
                        .strip_prefix(&base)
                        .unwrap()
                        .to_string_lossy()
                        .into_owned();
                    if !rel.starts_with('.') && !rel.contains("/.") {
                        out.push(rel);
                    }
                }
            }
        }
        out.sort();
        out
    }

    fn command(&self, args: &[&str]) -> Command {
        let mut c = Command::new(env!("CARGO_BIN_EXE_dce"));
        c.args(args)
            .env(
                "AWS_ENDPOINT_URL",
                format!("http://127.0.0.1:{}", self.relay.port),
            )
            .env("AWS_ALLOW_HTTP", "true")
            .env("AWS_ACCESS_KEY_ID", KEY_ID)
            .env("AWS_SECRET_ACCESS_KEY", SECRET)
            .env("AWS_REGION", "us-east-1")
            .env("DCE_REMOTE_RETRIES", "3")
            .env("DCE_REMOTE_RETRY_TIMEOUT_S", "4")
            .env("DCE_REMOTE_STATS", "1")
            // 1 MiB blocks: a dozen ranged reads per test log.
            .env("DCE_REMOTE_BLOCK_KB", "1024");
        c
    }

    fn dce(&self, args: &[&str]) -> std::process::Output {
        self.command(args).output().unwrap()
    }
}

impl Drop for S3 {
    fn drop(&mut self) {
        if let Ok(mut g) = self.server.lock() {
            if let Some(mut c) = g.take() {
                let _ = c.kill();
                let _ = c.wait();
            }
        }
    }
}

impl Relay {
    fn start(upstream: u16, server: Arc<Mutex<Option<Child>>>) -> Relay {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let relay = Relay {
            port: listener.local_addr().unwrap().port(),
            down: Arc::new(AtomicU64::new(0)),
            up: Arc::new(AtomicU64::new(0)),
            cut_after: Arc::new(AtomicU64::new(u64::MAX)),
            cut: Arc::new(AtomicBool::new(false)),
        };
        let r = relay.clone();
        std::thread::spawn(move || {
            for client in listener.incoming() {
                let Ok(client) = client else { continue };
                let Ok(server_conn) = TcpStream::connect(("127.0.0.1", upstream)) else {
                    let _ = client.shutdown(Shutdown::Both);
                    continue;
                };
                for (from, to, count) in [
                    (
                        client.try_clone().unwrap(),
                        server_conn.try_clone().unwrap(),
                        r.up.clone(),
                    ),
                    (server_conn, client, r.down.clone()),
                ] {
                    let r = r.clone();
                    let server = server.clone();
                    std::thread::spawn(move || pump(from, to, &count, &r, &server));
                }
            }
        });
        relay
    }
}

fn pump(
    mut from: TcpStream,
    mut to: TcpStream,
    count: &AtomicU64,
    r: &Relay,
    server: &Mutex<Option<Child>>,
) {
    let mut buf = vec![0u8; 64 << 10];
    loop {
        if r.cut.load(Ordering::SeqCst) {
            break;
        }
        let n = match from.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => n,
        };
        let total = count.fetch_add(n as u64, Ordering::SeqCst) + n as u64;
        if total >= r.cut_after.load(Ordering::SeqCst) {
            // The server goes away mid-transfer.
            r.cut.store(true, Ordering::SeqCst);
            if let Ok(mut g) = server.lock() {
                if let Some(c) = g.as_mut() {
                    let _ = c.kill();
                    let _ = c.wait();
                }
            }
            break;
        }
        if to.write_all(&buf[..n]).is_err() {
            break;
        }
    }
    let _ = from.shutdown(Shutdown::Both);
    let _ = to.shutdown(Shutdown::Both);
}

/// A log of several chunks and blocks: `frames` 320x240 depth frames of noise (which zstd
/// cannot shrink, so the file is about 300 kB a frame), with camera info.
fn big_log(path: &Path, frames: u32) -> Vec<u8> {
    use dce::log::LogWriter;
    use dce::msg::{self, ImageFamily, RawImage, SchemaKind};
    let (width, height) = (320u32, 240u32);
    let family = ImageFamily::Ros2Cdr;
    let mut w = LogWriter::create(path, "ros2").unwrap();
    let none = std::collections::BTreeMap::new();
    let depth = w
        .add_channel(DEPTH, family, SchemaKind::Image, &none)
        .unwrap();
    let info = w
        .add_channel(INFO, family, SchemaKind::CameraInfo, &none)
        .unwrap();
    let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
    for i in 0..frames {
        let t = frame_time(i);
        let ci = msg::encode_camera_info(family, &camera_info(width, height, 200.0));
        w.write(info, t - 1_000_000, t - 1_000_000, &ci).unwrap();
        let mut data = Vec::with_capacity((width * height * 4) as usize);
        for _ in 0..width * height {
            // xorshift: depths from 0.5 to 9.5 m.
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            let d = 0.5 + (x >> 40) as f32 / (1u64 << 24) as f32 * 9.0;
            data.extend_from_slice(&d.to_le_bytes());
        }
        let img = RawImage {
            header: header(i),
            height,
            width,
            encoding: "32FC1".into(),
            is_bigendian: false,
            step: width * 4,
            data,
        };
        w.write(depth, t, t, &msg::encode_image(family, &img))
            .unwrap();
    }
    w.finish().unwrap();
    std::fs::read(path).unwrap()
}

/// (topic, log time, publish time, data) of every message of an MCAP file.
fn messages(path: &Path) -> Vec<(String, u64, u64, Vec<u8>)> {
    let buf = std::fs::read(path).unwrap();
    mcap::MessageStream::new(&buf)
        .unwrap()
        .map(|m| {
            let m = m.unwrap();
            (
                m.channel.topic.clone(),
                m.log_time,
                m.publish_time,
                m.data.into_owned(),
            )
        })
        .collect()
}

/// (requests, bytes) from `DCE_REMOTE_STATS`'s line on stderr.
fn remote_reads(stderr: &str) -> (u64, u64) {
    let line = stderr
        .lines()
        .find(|l| l.starts_with("dce remote reads:"))
        .unwrap_or_else(|| panic!("no remote stats line in: {stderr}"));
    let nums: Vec<u64> = line
        .split(|c: char| !c.is_ascii_digit())
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().unwrap())
        .collect();
    (nums[0], nums[1])
}

fn ok(o: &std::process::Output) -> (String, String) {
    let (out, err) = text(o);
    assert!(o.status.success(), "dce failed ({:?}): {err}", o.status);
    (out, err)
}

#[test]
fn collide_s3_to_s3_is_the_local_run_and_reads_each_byte_once() {
    let Some(s3) = S3::start() else { return };
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.mcap");
    let bytes = big_log(&input, 40);
    let local_out = dir.path().join("local.mcap");
    let t0 = Instant::now();
    ok(&dce(&[
        "collide",
        input.to_str().unwrap(),
        local_out.to_str().unwrap(),
        "--robot-radius",
        "0.2",
    ]));
    let local_s = t0.elapsed().as_secs_f64();
    s3.put("logs/in.mcap", &bytes);
    let down_before = s3.relay.down.load(Ordering::SeqCst);
    let t0 = Instant::now();
    let o = s3.dce(&[
        "collide",
        &s3.url("logs/in.mcap"),
        &s3.url("out/in.mcap"),
        "--robot-radius",
        "0.2",
    ]);
    let remote_s = t0.elapsed().as_secs_f64();
    let (_, err) = ok(&o);
    let (requests, read) = remote_reads(&err);
    let relayed = s3.relay.down.load(Ordering::SeqCst) - down_before;
    eprintln!(
        "remote collide: {} bytes, {} frames: {requests} GET requests, {read} bytes read \
         ({:.4} of the file), {relayed} bytes from the server in all (headers, listing, upload \
         replies); {remote_s:.2} s remote, {local_s:.2} s local",
        bytes.len(),
        40,
        read as f64 / bytes.len() as f64
    );
    assert!(
        read as f64 <= bytes.len() as f64 * 1.01,
        "read {read} bytes of a {}-byte object",
        bytes.len()
    );
    let remote = std::fs::read(s3.file("out/in.mcap")).unwrap();
    let local = std::fs::read(&local_out).unwrap();
    assert!(
        remote == local,
        "the uploaded output differs from the local run's"
    );
    // And the result reads back through the URL.
    let (info, _) = ok(&s3.dce(&["info", &s3.url("out/in.mcap"), "--json"]));
    assert!(info.contains("/collision"), "{info}");
}

#[test]
fn a_prefix_is_a_folder_of_logs_and_skip_existing_resumes() {
    let Some(s3) = S3::start() else { return };
    let dir = tempfile::tempdir().unwrap();
    for (i, key) in ["set/a.mcap", "set/day2/b.mcap"].iter().enumerate() {
        let p = dir.path().join(format!("{i}.mcap"));
        write_log(&p, &Spec::default());
        s3.put(key, &std::fs::read(&p).unwrap());
    }
    s3.put("set/notes.txt", b"not a log");
    let o = s3.dce(&[
        "collide",
        &s3.url("set/"),
        &s3.url("out/"),
        "--robot-radius",
        "0.2",
        "--json",
    ]);
    let (out, err) = ok(&o);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["files"], 2, "{out}");
    assert_eq!(v["done"], 2, "{out}");
    assert!(err.contains("2 files: 2 done"), "{err}");
    assert!(s3.objects().contains(&"out/a.mcap".to_string()));
    assert!(s3.objects().contains(&"out/day2/b.mcap".to_string()));
    let o = s3.dce(&[
        "collide",
        &s3.url("set/"),
        &s3.url("out/"),
        "--robot-radius",
        "0.2",
        "--json",
        "--skip-existing",
    ]);
    let (out, _) = ok(&o);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["up_to_date"], 2, "{out}");
    // Other options: redone.
    let o = s3.dce(&[
        "collide",
        &s3.url("set/"),
        &s3.url("out/"),
        "--robot-radius",
        "0.3",
        "--json",
        "--skip-existing",
    ]);
    let (out, _) = ok(&o);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["done"], 2, "{out}");
}

#[test]
fn an_upload_that_fails_leaves_no_object() {
    let Some(s3) = S3::start() else { return };
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.mcap");
    let bytes = big_log(&input, 40);
    // Cut short: the rewrite fails on the truncated tail after writing most of the output.
    s3.put("cut.mcap", &bytes[..bytes.len() * 3 / 4]);
    let o = s3.dce(&[
        "collide",
        &s3.url("cut.mcap"),
        &s3.url("out.mcap"),
        "--robot-radius",
        "0.2",
    ]);
    let (_, err) = text(&o);
    assert!(!o.status.success());
    assert!(err.contains("s3://bucket/cut.mcap"), "{err}");
    assert!(
        !s3.objects().contains(&"out.mcap".to_string()),
        "{:?}",
        s3.objects()
    );
}

#[test]
fn a_truncated_object_errors_and_recovers_like_a_local_file() {
    let Some(s3) = S3::start() else { return };
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.mcap");
    let bytes = big_log(&input, 40);
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 3 / 4]).unwrap();
    s3.put("cut.mcap", &bytes[..bytes.len() * 3 / 4]);
    let local = dce(&[
        "collide",
        cut.to_str().unwrap(),
        dir.path().join("x.mcap").to_str().unwrap(),
        "--robot-radius",
        "0.2",
    ]);
    let remote = s3.dce(&[
        "collide",
        &s3.url("cut.mcap"),
        dir.path().join("y.mcap").to_str().unwrap(),
        "--robot-radius",
        "0.2",
    ]);
    assert_eq!(local.status.code(), remote.status.code());
    let (_, lerr) = text(&local);
    let (_, rerr) = text(&remote);
    let lerr = lerr
        .replace(cut.to_str().unwrap(), "IN")
        .replace(dir.path().join("x.mcap").to_str().unwrap(), "OUT");
    let rerr = rerr
        .replace("s3://bucket/cut.mcap", "IN")
        .replace(dir.path().join("y.mcap").to_str().unwrap(), "OUT");
    let first = |s: &str| {
        s.lines()
            .find(|l| l.contains("error"))
            .unwrap_or("")
            .to_string()
    };
    assert_eq!(
        first(&lerr),
        first(&rerr),
        "local:\n{lerr}\nremote:\n{rerr}"
    );
    // --recover keeps the same frames and exits with 3 (data lost) both ways.
    let lx = dir.path().join("lr.mcap");
    let rx = dir.path().join("rr.mcap");
    let l = dce(&[
        "--recover",
        "collide",
        cut.to_str().unwrap(),
        lx.to_str().unwrap(),
        "--robot-radius",
        "0.2",
    ]);
    let r = s3.dce(&[
        "--recover",
        "collide",
        &s3.url("cut.mcap"),
        rx.to_str().unwrap(),
        "--robot-radius",
        "0.2",
    ]);
    assert_eq!(l.status.code(), Some(3), "{}", text(&l).1);
    assert_eq!(r.status.code(), Some(3), "{}", text(&r).1);
    assert!(std::fs::read(&lx).unwrap() == std::fs::read(&rx).unwrap());
}

#[test]
fn the_server_stopping_mid_read_fails_cleanly_and_a_retry_completes() {
    let Some(s3) = S3::start() else { return };
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.mcap");
    let bytes = big_log(&input, 40);
    s3.put("in.mcap", &bytes);
    let out = dir.path().join("out.mcap");
    s3.relay.cut_after.store(
        s3.relay.down.load(Ordering::SeqCst) + bytes.len() as u64 / 2,
        Ordering::SeqCst,
    );
    let o = s3.dce(&[
        "collide",
        &s3.url("in.mcap"),
        out.to_str().unwrap(),
        "--robot-radius",
        "0.2",
    ]);
    let (_, err) = text(&o);
    assert!(!o.status.success(), "{err}");
    assert!(err.contains("s3://bucket/in.mcap"), "{err}");
    assert!(!out.exists());
    assert_eq!(
        files_in(dir.path()),
        vec!["in.mcap".to_string()],
        "no temporary file left"
    );
    s3.restart();
    ok(&s3.dce(&[
        "collide",
        &s3.url("in.mcap"),
        out.to_str().unwrap(),
        "--robot-radius",
        "0.2",
    ]));
    assert!(out.exists());
}

#[test]
fn the_server_stopping_mid_upload_leaves_no_object_and_a_retry_completes() {
    let Some(s3) = S3::start() else { return };
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.mcap");
    let bytes = big_log(&input, 40);
    // From a local file, so that only the upload crosses the relay.
    s3.relay.cut_after.store(
        s3.relay
            .up
            .load(Ordering::SeqCst)
            .max(s3.relay.down.load(Ordering::SeqCst))
            + bytes.len() as u64 / 2,
        Ordering::SeqCst,
    );
    let o = s3.dce(&[
        "collide",
        input.to_str().unwrap(),
        &s3.url("up.mcap"),
        "--robot-radius",
        "0.2",
    ]);
    let (_, err) = text(&o);
    assert!(!o.status.success(), "{err}");
    assert!(err.contains("s3://bucket/up.mcap"), "{err}");
    s3.restart();
    assert!(
        !s3.objects().contains(&"up.mcap".to_string()),
        "{:?}",
        s3.objects()
    );
    ok(&s3.dce(&[
        "collide",
        input.to_str().unwrap(),
        &s3.url("up.mcap"),
        "--robot-radius",
        "0.2",
    ]));
    let local = dir.path().join("local.mcap");
    ok(&dce(&[
        "collide",
        input.to_str().unwrap(),
        local.to_str().unwrap(),
        "--robot-radius",
        "0.2",
    ]));
    assert!(std::fs::read(s3.file("up.mcap")).unwrap() == std::fs::read(&local).unwrap());
}

#[test]
fn a_missing_object_names_the_url_and_the_status() {
    let Some(s3) = S3::start() else { return };
    let o = s3.dce(&["info", &s3.url("nope.mcap")]);
    let (_, err) = text(&o);
    assert!(!o.status.success());
    assert!(
        err.contains("s3://bucket/nope.mcap") && err.contains("404"),
        "{err}"
    );
    // Bad credentials: a permanent error, not retried for minutes.
    let t0 = Instant::now();
    let o = s3
        .command(&["info", &s3.url("nope.mcap")])
        .env("AWS_SECRET_ACCESS_KEY", "wrong")
        .output()
        .unwrap();
    let (_, err) = text(&o);
    assert!(!o.status.success());
    assert!(
        err.contains("s3://bucket/nope.mcap") && err.contains("403"),
        "{err}"
    );
    assert!(t0.elapsed() < Duration::from_secs(30));
}

#[test]
fn batch_mode_over_local_folders() {
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    std::fs::create_dir_all(logs.join("sub")).unwrap();
    write_log(&logs.join("a.mcap"), &Spec::default());
    write_log(&logs.join("sub/b.mcap"), &Spec::default());
    let out = dir.path().join("out");
    let o = dce(&[
        "collide",
        logs.to_str().unwrap(),
        out.to_str().unwrap(),
        "--robot-radius",
        "0.2",
        "--json",
    ]);
    let (stdout, _) = ok(&o);
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(v["done"], 2, "{stdout}");
    // The same bytes as one file at a time, but for the dce.batch record.
    let single = dir.path().join("single.mcap");
    ok(&dce(&[
        "collide",
        logs.join("a.mcap").to_str().unwrap(),
        single.to_str().unwrap(),
        "--robot-radius",
        "0.2",
    ]));
    let meta = dce::dataset::read_metadata(&out.join("a.mcap")).unwrap();
    let rec = &meta["dce.batch"];
    assert_eq!(rec["input"], "a.mcap");
    assert_eq!(rec["command"], "collide");
    assert_eq!(rec["input_sha256"].len(), 64);
    assert!(out.join("sub/b.mcap").exists());
    let o = dce(&[
        "collide",
        logs.to_str().unwrap(),
        out.to_str().unwrap(),
        "--robot-radius",
        "0.2",
        "--json",
        "--skip-existing",
    ]);
    let (stdout, _) = ok(&o);
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(v["up_to_date"], 2, "{stdout}");
    // A changed input is redone.
    write_log(
        &logs.join("a.mcap"),
        &Spec {
            frames: 3,
            ..Spec::default()
        },
    );
    let o = dce(&[
        "collide",
        logs.to_str().unwrap(),
        out.to_str().unwrap(),
        "--robot-radius",
        "0.2",
        "--json",
        "--skip-existing",
    ]);
    let (stdout, _) = ok(&o);
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(v["up_to_date"], 1, "{stdout}");
    assert_eq!(v["done"], 1, "{stdout}");
}

#[test]
fn a_batch_with_a_bad_file_does_the_others_and_fails_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    write_log(&logs.join("a.mcap"), &Spec::default());
    std::fs::write(logs.join("b.mcap"), b"not an mcap file at all").unwrap();
    let out = dir.path().join("out");
    let o = dce(&[
        "collide",
        logs.to_str().unwrap(),
        out.to_str().unwrap(),
        "--robot-radius",
        "0.2",
    ]);
    let (_, err) = text(&o);
    assert!(!o.status.success());
    assert!(
        err.contains("b.mcap") && err.contains("1 of 2 files failed"),
        "{err}"
    );
    assert!(out.join("a.mcap").exists());
    assert!(!out.join("b.mcap").exists());
}

#[test]
fn shards_split_a_folder_and_together_make_the_whole() {
    let dir = tempfile::tempdir().unwrap();
    let logs = dir.path().join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    for name in ["a", "b", "c", "d", "e"] {
        write_log(&logs.join(format!("{name}.mcap")), &Spec::default());
    }
    let out = dir.path().join("out");
    let mut total = 0;
    for i in 0..3 {
        let shard = format!("{i}/3");
        let o = dce(&[
            "collide",
            logs.to_str().unwrap(),
            out.to_str().unwrap(),
            "--robot-radius",
            "0.2",
            "--json",
            "--shard",
            &shard,
        ]);
        let (stdout, _) = ok(&o);
        let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
        assert_eq!(v["files_in_all_shards"], 5, "{stdout}");
        total += v["done"].as_u64().unwrap();
    }
    assert_eq!(total, 5);
    assert_eq!(files_in(&out).len(), 5);
    // One log and --shard: an error, not a silent full run.
    let o = dce(&[
        "collide",
        logs.join("a.mcap").to_str().unwrap(),
        dir.path().join("x.mcap").to_str().unwrap(),
        "--robot-radius",
        "0.2",
        "--shard",
        "0/2",
    ]);
    assert!(!o.status.success());
    assert!(text(&o).1.contains("--shard"), "{}", text(&o).1);
}

#[test]
fn ctrl_c_mid_upload_aborts_it_and_leaves_no_object() {
    let Some(s3) = S3::start() else { return };
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("in.mcap");
    big_log(&input, 40);
    let up_before = s3.relay.up.load(Ordering::SeqCst);
    let mut child = s3
        .command(&[
            "collide",
            input.to_str().unwrap(),
            &s3.url("int.mcap"),
            "--robot-radius",
            "0.2",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Mid-upload is known, not guessed: the upload's first request (made before the first
    // frame is computed) has gone through the relay.
    let deadline = Instant::now() + Duration::from_secs(60);
    while s3.relay.up.load(Ordering::SeqCst) == up_before {
        assert!(Instant::now() < deadline, "the upload did not start");
        assert!(
            child.try_wait().unwrap().is_none(),
            "dce ended before the signal"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    let ok = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok);
    let o = child.wait_with_output().unwrap();
    assert_eq!(
        o.status.code(),
        Some(130),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        !s3.objects().contains(&"int.mcap".to_string()),
        "{:?}",
        s3.objects()
    );
}

#[test]
fn bags_in_a_bucket_convert_as_local_ones() {
    let Some(s3) = S3::start() else { return };
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/bags");
    let dir = tempfile::tempdir().unwrap();
    for (name, key) in [
        (
            "ros2_db3_defs/metadata.yaml",
            "bags/ros2_db3_defs/metadata.yaml",
        ),
        (
            "ros2_db3_defs/ros2_db3_defs.db3",
            "bags/ros2_db3_defs/ros2_db3_defs.db3",
        ),
        ("depth_lz4.bag", "bags/depth_lz4.bag"),
    ] {
        s3.put(key, &std::fs::read(fixtures.join(name)).unwrap());
    }
    // A ROS 2 bag folder (a prefix with metadata.yaml, copied to a temporary folder for
    // sqlite) and a ROS 1 bag (read in ranges), one at a time and as a batch.
    for (local, url) in [
        (
            fixtures.join("ros2_db3_defs"),
            s3.url("bags/ros2_db3_defs/"),
        ),
        (fixtures.join("depth_lz4.bag"), s3.url("bags/depth_lz4.bag")),
    ] {
        let a = dir.path().join("a.mcap");
        let b = dir.path().join("b.mcap");
        ok(&dce(&[
            "convert",
            local.to_str().unwrap(),
            a.to_str().unwrap(),
        ]));
        ok(&s3.dce(&["convert", &url, b.to_str().unwrap()]));
        // The same messages (the files differ only by the input's name, which convert records).
        assert_eq!(messages(&a), messages(&b), "{url}");
    }
    let (out, _) = ok(&s3.dce(&["convert", &s3.url("bags/"), &s3.url("mcap/"), "--json"]));
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["done"], 2, "{out}");
    let objects = s3.objects();
    assert!(
        objects.contains(&"mcap/ros2_db3_defs.mcap".to_string()),
        "{objects:?}"
    );
    assert!(
        objects.contains(&"mcap/depth_lz4.mcap".to_string()),
        "{objects:?}"
    );
}
