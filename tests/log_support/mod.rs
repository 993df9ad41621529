//! Small logs made by the tests themselves (dce's LogWriter and the mcap crate), so the log
//! layer's tests need no fixture files beyond the conformance corpus.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use dce::log::LogWriter;
use dce::msg::{self, CameraInfo, Header, ImageFamily, RawImage, SchemaKind};

pub const DEPTH: &str = "/cam/depth/image_raw";
pub const INFO: &str = "/cam/depth/camera_info";

/// The depth in metres of pixel (u, v) of frame `i` in the test logs.
pub fn depth_at(i: u32, u: u32, v: u32) -> f32 {
    1.0 + 0.01 * u as f32 + 0.02 * v as f32 + 0.5 * i as f32
}

pub fn header(i: u32) -> Header {
    Header {
        seq: i,
        stamp_sec: 100 + i as i64,
        stamp_nsec: 5_000 + i,
        frame_id: "cam_depth".into(),
    }
}

/// A `w` x `h` depth image of frame `i`: 32FC1 metres or 16UC1 millimetres, rows padded by
/// `pad` bytes.
pub fn image(i: u32, w: u32, h: u32, encoding: &str, pad: u32) -> RawImage {
    let bpp = if encoding == "32FC1" { 4 } else { 2 };
    let step = w * bpp + pad;
    let mut data = Vec::new();
    for v in 0..h {
        for u in 0..w {
            let d = depth_at(i, u, v);
            if encoding == "32FC1" {
                data.extend_from_slice(&d.to_le_bytes());
            } else {
                data.extend_from_slice(&((d * 1000.0).round() as u16).to_le_bytes());
            }
        }
        data.extend(std::iter::repeat_n(0xEEu8, pad as usize));
    }
    RawImage {
        header: header(i),
        height: h,
        width: w,
        encoding: encoding.into(),
        is_bigendian: false,
        step,
        data,
    }
}

pub fn camera_info(w: u32, h: u32, fx: f64) -> CameraInfo {
    CameraInfo {
        header: header(0),
        width: w,
        height: h,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: [
            fx,
            0.0,
            w as f64 / 2.0,
            0.0,
            fx + 1.0,
            h as f64 / 2.0,
            0.0,
            0.0,
            1.0,
        ],
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [
            fx,
            0.0,
            w as f64 / 2.0,
            0.0,
            0.0,
            fx + 1.0,
            h as f64 / 2.0,
            0.0,
            0.0,
            0.0,
            1.0,
            0.0,
        ],
        binning_x: 0,
        binning_y: 0,
    }
}

/// What a test log holds.
#[derive(Clone)]
pub struct Spec {
    pub family: ImageFamily,
    pub frames: u32,
    pub width: u32,
    pub height: u32,
    pub encoding: &'static str,
    pub pad: u32,
    /// Camera info size (None: no camera info channel).
    pub info: Option<(u32, u32)>,
    /// Extra channels: an rgb8 image on /cam/color/image_raw and a string-ish /chatter.
    pub extras: bool,
}

impl Default for Spec {
    fn default() -> Self {
        Spec {
            family: ImageFamily::Ros2Cdr,
            frames: 5,
            width: 8,
            height: 6,
            encoding: "32FC1",
            pad: 0,
            info: Some((8, 6)),
            extras: true,
        }
    }
}

/// Frame `i` is logged at this time (ns); camera info 1 ms before it.
pub fn frame_time(i: u32) -> u64 {
    1_000_000_000 + i as u64 * 100_000_000
}

/// Writes a log per `spec` with dce's LogWriter.
pub fn write_log(path: &Path, spec: &Spec) -> PathBuf {
    let profile = match spec.family {
        ImageFamily::Ros2Cdr => "ros2",
        ImageFamily::Ros1 => "ros1",
        _ => "",
    };
    let mut w = LogWriter::create(path, profile).unwrap();
    let none = BTreeMap::new();
    let depth = w
        .add_channel(DEPTH, spec.family, SchemaKind::Image, &none)
        .unwrap();
    let info = spec.info.map(|_| {
        w.add_channel(INFO, spec.family, SchemaKind::CameraInfo, &none)
            .unwrap()
    });
    let (color, chatter) = if spec.extras {
        let c = w
            .add_channel(
                "/cam/color/image_raw",
                spec.family,
                SchemaKind::Image,
                &none,
            )
            .unwrap();
        let t = w
            .add_channel_with_schema("/chatter", "", "", &[], "text", &none)
            .unwrap();
        (Some(c), Some(t))
    } else {
        (None, None)
    };
    for i in 0..spec.frames {
        let t = frame_time(i);
        if let (Some(ch), Some((iw, ih))) = (info, spec.info) {
            w.write(
                ch,
                t - 1_000_000,
                t - 1_000_000,
                &msg::encode_camera_info(spec.family, &camera_info(iw, ih, 100.0)),
            )
            .unwrap();
        }
        let img = image(i, spec.width, spec.height, spec.encoding, spec.pad);
        w.write(depth, t, t + 7, &msg::encode_image(spec.family, &img))
            .unwrap();
        if let (Some(c), Some(t2)) = (color, chatter) {
            let rgb = RawImage {
                header: header(i),
                height: 2,
                width: 2,
                encoding: "rgb8".into(),
                is_bigendian: false,
                step: 6,
                data: vec![7; 12],
            };
            w.write(c, t + 1, t + 1, &msg::encode_image(spec.family, &rgb))
                .unwrap();
            w.write(t2, t + 2, t + 2, format!("hello {i}").as_bytes())
                .unwrap();
        }
    }
    let mut meta = BTreeMap::new();
    meta.insert("made_by".to_string(), "dce tests".to_string());
    w.write_metadata("test", &meta).unwrap();
    w.attach("notes.txt", "text/plain", 5, b"some notes")
        .unwrap();
    w.finish().unwrap();
    path.to_path_buf()
}

/// Options for logs written with the mcap crate directly.
#[derive(Clone, Copy)]
pub struct Raw {
    pub compression: Option<mcap::Compression>,
    pub chunked: bool,
    pub chunk_size: Option<u64>,
}

/// A ROS 2 depth log written by the mcap crate (so tests control chunking and compression):
/// `frames` 32FC1 frames of 8x6 on DEPTH with camera info on INFO.
pub fn write_raw(
    path: &Path,
    frames: u32,
    raw: Raw,
    mutate: impl Fn(u32, &mut RawImage),
) -> PathBuf {
    let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    let mut w = mcap::WriteOptions::new()
        .compression(raw.compression)
        .use_chunks(raw.chunked)
        .chunk_size(raw.chunk_size)
        .profile("ros2")
        .create(file)
        .unwrap();
    let (n, e, d) = msg::schema_for(ImageFamily::Ros2Cdr, SchemaKind::Image);
    let img_schema = w.add_schema(n, e, d).unwrap();
    let (n, e, d) = msg::schema_for(ImageFamily::Ros2Cdr, SchemaKind::CameraInfo);
    let info_schema = w.add_schema(n, e, d).unwrap();
    let depth = w
        .add_channel(img_schema, DEPTH, "cdr", &BTreeMap::new())
        .unwrap();
    let info = w
        .add_channel(info_schema, INFO, "cdr", &BTreeMap::new())
        .unwrap();
    for i in 0..frames {
        let t = frame_time(i);
        let ci = msg::encode_camera_info(ImageFamily::Ros2Cdr, &camera_info(8, 6, 100.0));
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: info,
                sequence: i,
                log_time: t - 1_000_000,
                publish_time: t,
            },
            &ci,
        )
        .unwrap();
        let mut img = image(i, 8, 6, "32FC1", 0);
        mutate(i, &mut img);
        let bytes = msg::encode_image(ImageFamily::Ros2Cdr, &img);
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: depth,
                sequence: 1000 + i,
                log_time: t,
                publish_time: t + 3,
            },
            &bytes,
        )
        .unwrap();
    }
    w.finish().unwrap();
    drop(w);
    path.to_path_buf()
}

/// Files in `dir` (to check that no temporary file is left behind).
pub fn files_in(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// Runs the dce binary.
pub fn dce(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_dce"))
        .args(args)
        .output()
        .unwrap()
}

pub fn text(o: &std::process::Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}
