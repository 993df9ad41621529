//! Foxglove's JSON encoding of `foxglove.RawImage` / `foxglove.CameraCalibration`, and of dce's
//! own `dce.Latent`: field names as in the protobuf schemas, times as `{"sec", "nsec"}`, bytes as
//! standard base64 (with padding).

use serde_json::{json, Map, Value};

use super::{CameraInfo, CompressedImage, Header, Latent, RawImage};
use crate::{Error, Result};

fn parse<'a>(data: &[u8], what: &str, storage: &'a mut Value) -> Result<&'a Map<String, Value>> {
    *storage = serde_json::from_slice(data)
        .map_err(|e| Error::decode(format!("JSON {what}: not valid JSON: {e}")))?;
    storage
        .as_object()
        .ok_or_else(|| Error::decode(format!("JSON {what}: top level is not an object")))
}

struct Fields<'a> {
    obj: &'a Map<String, Value>,
    what: &'static str,
}

impl<'a> Fields<'a> {
    fn err(&self, field: &str, reason: impl std::fmt::Display) -> Error {
        Error::decode(format!("JSON {}: field `{field}` {reason}", self.what))
    }

    fn required(&self, field: &str) -> Result<&'a Value> {
        self.obj
            .get(field)
            .ok_or_else(|| self.err(field, "is missing"))
    }

    fn u32(&self, field: &str) -> Result<u32> {
        let v = self.required(field)?;
        v.as_u64()
            .and_then(|n| u32::try_from(n).ok())
            .ok_or_else(|| self.err(field, format!("is {v}, not an integer in 0..=4294967295")))
    }

    fn string(&self, field: &str, required: bool) -> Result<String> {
        match self.obj.get(field) {
            None if !required => Ok(String::new()),
            None => Err(self.err(field, "is missing")),
            Some(Value::String(s)) => Ok(s.clone()),
            Some(v) => Err(self.err(field, format!("is {}, not a string", kind(v)))),
        }
    }

    /// A number array; `null` items read as NaN (JSON cannot spell NaN, serde writes null).
    fn numbers(&self, field: &str, required: bool) -> Result<Vec<f64>> {
        let items = match self.obj.get(field) {
            None if !required => return Ok(Vec::new()),
            None => return Err(self.err(field, "is missing")),
            Some(Value::Array(items)) => items,
            Some(v) => return Err(self.err(field, format!("is {}, not an array", kind(v)))),
        };
        items
            .iter()
            .enumerate()
            .map(|(i, v)| match v {
                Value::Null => Ok(f64::NAN),
                v => v.as_f64().ok_or_else(|| {
                    self.err(field, format!("item {i} is {}, not a number", kind(v)))
                }),
            })
            .collect()
    }

    /// `timestamp: {sec, nsec}` and `frame_id` into a header (both optional).
    fn header(&self) -> Result<Header> {
        let mut header = Header {
            frame_id: self.string("frame_id", false)?,
            ..Header::default()
        };
        match self.obj.get("timestamp") {
            None | Some(Value::Null) => {}
            Some(Value::Object(ts)) => {
                let sec = ts.get("sec").unwrap_or(&Value::Null);
                let nsec = ts.get("nsec").unwrap_or(&Value::Null);
                header.stamp_sec = sec.as_i64().ok_or_else(|| {
                    self.err("timestamp.sec", format!("is {sec}, not an integer"))
                })?;
                header.stamp_nsec = nsec
                    .as_u64()
                    .and_then(|n| u32::try_from(n).ok())
                    .ok_or_else(|| {
                        self.err(
                            "timestamp.nsec",
                            format!("is {nsec}, not an integer in u32 range"),
                        )
                    })?;
            }
            Some(v) => {
                return Err(self.err("timestamp", format!("is {}, not {{sec, nsec}}", kind(v))))
            }
        }
        Ok(header)
    }
}

fn kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "null",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}

fn timestamp(header: &Header) -> Value {
    json!({ "sec": header.stamp_sec, "nsec": header.stamp_nsec })
}

/// `foxglove.RawImage` in JSON.
pub(crate) fn decode_image(data: &[u8]) -> Result<RawImage> {
    let mut storage = Value::Null;
    let f = Fields {
        obj: parse(data, "foxglove.RawImage", &mut storage)?,
        what: "foxglove.RawImage",
    };
    let header = f.header()?;
    let pixels = match f.required("data")? {
        Value::String(s) => base64_decode(s).map_err(|e| f.err("data", e))?,
        v => return Err(f.err("data", format!("is {}, not a base64 string", kind(v)))),
    };
    Ok(RawImage {
        header,
        height: f.u32("height")?,
        width: f.u32("width")?,
        encoding: f.string("encoding", true)?,
        is_bigendian: false,
        step: f.u32("step")?,
        data: pixels,
    })
}

/// `foxglove.CompressedImage` in JSON.
pub(crate) fn decode_compressed_image(data: &[u8]) -> Result<CompressedImage> {
    const WHAT: &str = "foxglove.CompressedImage";
    let mut storage = Value::Null;
    let f = Fields {
        obj: parse(data, WHAT, &mut storage)?,
        what: WHAT,
    };
    let header = f.header()?;
    let bytes = match f.required("data")? {
        Value::String(s) => base64_decode(s).map_err(|e| f.err("data", e))?,
        v => return Err(f.err("data", format!("is {}, not a base64 string", kind(v)))),
    };
    Ok(CompressedImage {
        header,
        format: f.string("format", true)?,
        data: bytes,
    })
}

pub(crate) fn encode_image(image: &RawImage) -> Vec<u8> {
    let value = json!({
        "timestamp": timestamp(&image.header),
        "frame_id": image.header.frame_id,
        "width": image.width,
        "height": image.height,
        "encoding": image.encoding,
        "step": image.step,
        "data": base64_encode(&image.data),
    });
    value.to_string().into_bytes()
}

/// `foxglove.CameraCalibration` in JSON.
pub(crate) fn decode_camera_info(data: &[u8]) -> Result<CameraInfo> {
    const WHAT: &str = "foxglove.CameraCalibration";
    let mut storage = Value::Null;
    let f = Fields {
        obj: parse(data, WHAT, &mut storage)?,
        what: WHAT,
    };
    let k = f.numbers("K", true)?;
    let r = f.numbers("R", false)?;
    let p = f.numbers("P", false)?;
    Ok(CameraInfo {
        header: f.header()?,
        height: f.u32("height")?,
        width: f.u32("width")?,
        distortion_model: f.string("distortion_model", false)?,
        d: f.numbers("D", false)?,
        k: super::protobuf::fixed_len("JSON foxglove.CameraCalibration", "K", &k, false)?,
        r: super::protobuf::fixed_len("JSON foxglove.CameraCalibration", "R", &r, true)?,
        p: super::protobuf::fixed_len("JSON foxglove.CameraCalibration", "P", &p, true)?,
        binning_x: 0,
        binning_y: 0,
    })
}

pub(crate) fn encode_camera_info(info: &CameraInfo) -> Vec<u8> {
    let value = json!({
        "timestamp": timestamp(&info.header),
        "frame_id": info.header.frame_id,
        "width": info.width,
        "height": info.height,
        "distortion_model": info.distortion_model,
        "D": info.d,
        "K": info.k,
        "R": info.r,
        "P": info.p,
    });
    value.to_string().into_bytes()
}

/// `dce.Latent` in JSON (schemas/jsonschema/dce.Latent.json).
pub(crate) fn decode_latent(data: &[u8]) -> Result<Latent> {
    const WHAT: &str = "dce.Latent";
    let mut storage = Value::Null;
    let f = Fields {
        obj: parse(data, WHAT, &mut storage)?,
        what: WHAT,
    };
    let floats = |field: &str| -> Result<Vec<f32>> {
        Ok(f.numbers(field, true)?
            .into_iter()
            .map(|v| v as f32)
            .collect())
    };
    Ok(Latent {
        header: f.header()?,
        model_id: f.string("model_id", true)?,
        mean: floats("mean")?,
        log_variance: floats("log_variance")?,
    })
}

pub(crate) fn encode_latent(latent: &Latent) -> Vec<u8> {
    /// Serialised through a struct so f32 values print in their shortest f32 form.
    #[derive(serde::Serialize)]
    struct LatentJson<'a> {
        timestamp: Value,
        frame_id: &'a str,
        model_id: &'a str,
        mean: &'a [f32],
        log_variance: &'a [f32],
    }
    let value = LatentJson {
        timestamp: timestamp(&latent.header),
        frame_id: &latent.header.frame_id,
        model_id: &latent.model_id,
        mean: &latent.mean,
        log_variance: &latent.log_variance,
    };
    // Serialising plain strings, numbers and slices cannot fail.
    serde_json::to_vec(&value).unwrap_or_default()
}

const BASE64: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";

/// Standard base64 with `=` padding.
pub fn base64_encode(bytes: &[u8]) -> String {
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [
            chunk[0],
            *chunk.get(1).unwrap_or(&0),
            *chunk.get(2).unwrap_or(&0),
        ];
        let n = ((b[0] as u32) << 16) | ((b[1] as u32) << 8) | b[2] as u32;
        for i in 0..4 {
            if i <= chunk.len() {
                out.push(BASE64[((n >> (18 - 6 * i)) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

/// Standard base64; padding optional, anything outside the alphabet is an error.
pub fn base64_decode(text: &str) -> std::result::Result<Vec<u8>, String> {
    let body = text.trim_end_matches('=');
    if text.len() - body.len() > 2 {
        return Err(format!(
            "is not base64: {} padding characters",
            text.len() - body.len()
        ));
    }
    if body.len() % 4 == 1 {
        return Err(format!(
            "is not base64: {} characters cannot end a group",
            body.len()
        ));
    }
    let mut out = Vec::with_capacity(body.len() / 4 * 3 + 2);
    let (mut acc, mut bits) = (0u32, 0u32);
    for (i, c) in body.bytes().enumerate() {
        let v = match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            b'/' => 63,
            _ => return Err(format!("is not base64: byte 0x{c:02x} at character {i}")),
        };
        acc = (acc << 6) | v as u32;
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
            acc &= (1 << bits) - 1;
        }
    }
    Ok(out)
}
