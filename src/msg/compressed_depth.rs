//! Compressed depth images to raw pixels: ROS `image_transport`'s compressedDepth plugin
//! (`sensor_msgs/CompressedImage`, ROS 1 and ROS 2) and 16-bit PNG depth in
//! `foxglove.CompressedImage`.
//!
//! compressedDepth, as ros-perception/image_transport_plugins' compressed_depth_image_transport
//! (src/codec.cpp, src/rvl_codec.cpp) writes and reads it:
//! - `format` is `"<encoding>; compressedDepth <codec>"` with codec `png` or `rvl`; releases before
//!   RVL wrote `"<encoding>; compressedDepth"` (PNG). The encoding is the raw image's: `16UC1` /
//!   `mono16` (millimetres) or `32FC1` (metres).
//! - `data` is a 12-byte `ConfigHeader` (native = little-endian: int32 format, 0 = INV_DEPTH;
//!   `float32 depthParam[2]`) followed by the compressed pixels. The publisher fills depthParam
//!   only for 32-bit images; for 16-bit ones it is whatever was on the stack, so it is ignored.
//! - 16-bit images are sent as they are (pixels above depth_max zeroed by the publisher).
//!   32-bit images are sent as quantised inverse depth: `q = (u16)(A / d + B)` for `d < depth_max`
//!   (else 0), with `A = depthParam[0]`, `B = depthParam[1]`; decoding gives `d = A / (q - B)`
//!   (float32 arithmetic, as the codec does it) and `q = 0` gives NaN (no data).
//! - `png`: a 16-bit greyscale PNG of those u16 values. `rvl`: u32 cols, u32 rows, then Andrew
//!   Wilson's RVL code of the cols x rows u16 values (see [`rvl_decode`]).
//!
//! Foxglove `png`: a 16-bit greyscale PNG of millimetres, read as `16UC1` (no config header).
//!
//! Every length is checked against the bytes there are before anything is allocated by it, and
//! the decoded image is capped at [`MAX_DECODED_PIXELS`].

use super::{CompressedImage, ImageFamily, RawImage};
use crate::{Error, Result};

/// Bytes of compressed_depth_image_transport's `ConfigHeader` (`int32 + float32[2]`).
pub const CONFIG_HEADER_LEN: usize = 12;

/// `ConfigHeader::format` for inverse depth, the only value the publisher writes.
const INV_DEPTH: i32 = 0;

/// The largest decoded image, in pixels (a 32FC1 image of this size is 256 MiB): a corrupt
/// size field must not make the reader allocate gigabytes.
pub const MAX_DECODED_PIXELS: u64 = 1 << 26;

/// How a compressed image's pixels are coded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DepthCodec {
    /// compressedDepth with a PNG payload (`compressedDepth png`, or the older `compressedDepth`).
    CompressedDepthPng,
    /// compressedDepth with an RVL payload (`compressedDepth rvl`).
    CompressedDepthRvl,
    /// A bare 16-bit greyscale PNG of millimetres (`foxglove.CompressedImage` format `png`).
    Png16,
}

/// The raw encoding and the codec a `format` names, or why it is not compressed depth dce reads.
pub fn parse_format(family: ImageFamily, format: &str) -> Result<(String, DepthCodec)> {
    let not_depth = |why: &str| {
        Error::decode(format!(
            "compressed image format {format:?} {why}; dce reads compressedDepth \
             (\"16UC1; compressedDepth png\", \"16UC1; compressedDepth rvl\", \
             \"32FC1; compressedDepth png\", ...) and foxglove.CompressedImage \"png\" (16-bit depth)"
        ))
    };
    if matches!(
        family,
        ImageFamily::FoxgloveProtobuf | ImageFamily::FoxgloveJson
    ) {
        // Foxglove's formats are bare names: jpeg, png, webp, avif.
        return if format.eq_ignore_ascii_case("png") {
            Ok(("16UC1".to_string(), DepthCodec::Png16))
        } else {
            Err(not_depth("is not a depth format"))
        };
    }
    // As codec.cpp's decodeCompressedDepthImage reads it: the encoding before the first ';',
    // the codec named after it; no ';' at all is the oldest form, PNG.
    let (encoding, codec) = match format.find(';') {
        None => (format, DepthCodec::CompressedDepthPng),
        Some(split) => {
            let ending = &format[split..];
            let codec = if ending.contains("compressedDepth png") {
                DepthCodec::CompressedDepthPng
            } else if ending.contains("compressedDepth rvl") {
                DepthCodec::CompressedDepthRvl
            } else if ending.contains("compressedDepth") && !ending.contains("compressedDepth ") {
                DepthCodec::CompressedDepthPng
            } else if ending.contains("compressedDepth ") {
                return Err(not_depth(
                    "names a compressedDepth codec other than png and rvl",
                ));
            } else {
                return Err(not_depth("is not compressedDepth"));
            };
            (&format[..split], codec)
        }
    };
    match encoding {
        "16UC1" | "mono16" | "32FC1" => Ok((encoding.to_string(), codec)),
        _ => Err(not_depth(&format!(
            "has raw encoding {encoding:?}, not a depth encoding (16UC1, mono16, 32FC1)"
        ))),
    }
}

/// The decoded depth image of a compressed image message: `16UC1`/`mono16` or `32FC1`
/// little-endian pixels, rows unpadded, the message's header.
pub fn decompress(family: ImageFamily, message: &CompressedImage) -> Result<RawImage> {
    let (encoding, codec) = parse_format(family, &message.format)?;
    let inverse_depth = encoding == "32FC1";
    let (width, height, values) = match codec {
        DepthCodec::Png16 => png16(&message.data, "the PNG")?,
        DepthCodec::CompressedDepthPng | DepthCodec::CompressedDepthRvl => {
            let payload = compressed_depth_payload(&message.data, &message.format)?;
            if inverse_depth {
                // Checked before the pixels are decoded: a bad header fails fast.
                quantisation(&message.data)?;
            }
            if codec == DepthCodec::CompressedDepthPng {
                png16(payload, "the compressedDepth PNG")?
            } else {
                rvl_image(payload)?
            }
        }
    };
    let data = if inverse_depth {
        let (a, b) = quantisation(&message.data)?;
        let mut out = Vec::with_capacity(values.len() * 4);
        for q in values {
            // codec.cpp: depthQuantA / ((float)q - depthQuantB), 0 = no data.
            let depth = if q == 0 { f32::NAN } else { a / (q as f32 - b) };
            out.extend_from_slice(&depth.to_le_bytes());
        }
        out
    } else {
        values.iter().flat_map(|v| v.to_le_bytes()).collect()
    };
    let bytes_per_pixel = if inverse_depth { 4 } else { 2 };
    Ok(RawImage {
        header: message.header.clone(),
        height,
        width,
        encoding,
        is_bigendian: false,
        step: width * bytes_per_pixel,
        data,
    })
}

/// The compressed pixels after the config header, once the header is checked.
fn compressed_depth_payload<'a>(data: &'a [u8], format: &str) -> Result<&'a [u8]> {
    // codec.cpp decodes only when there is more than the header.
    if data.len() <= CONFIG_HEADER_LEN {
        return Err(Error::decode(format!(
            "compressedDepth ({format:?}): data has {} bytes, not more than the {CONFIG_HEADER_LEN}-byte config header",
            data.len()
        )));
    }
    let kind = i32::from_le_bytes([data[0], data[1], data[2], data[3]]);
    if kind != INV_DEPTH {
        return Err(Error::decode(format!(
            "compressedDepth ({format:?}): config header compression format is {kind} \
             (bytes {:02x?}), expected {INV_DEPTH} (INV_DEPTH): not a compressedDepth header",
            &data[..4]
        )));
    }
    Ok(&data[CONFIG_HEADER_LEN..])
}

/// The inverse depth quantisation (A, B) of a 32FC1 compressedDepth header.
fn quantisation(data: &[u8]) -> Result<(f32, f32)> {
    let f = |at: usize| f32::from_le_bytes([data[at], data[at + 1], data[at + 2], data[at + 3]]);
    let (a, b) = (f(4), f(8));
    // The publisher writes A = z0 (z0 + 1) with z0 >= 1, and B = 1 - A / depth_max.
    if !(a.is_finite() && a > 0.0 && b.is_finite()) {
        return Err(Error::decode(format!(
            "compressedDepth 32FC1: config header quantisation depthParam = ({a}, {b}) is not \
             an inverse depth quantisation (A must be finite and positive, B finite)"
        )));
    }
    Ok((a, b))
}

fn check_size(width: u64, height: u64, what: &str) -> Result<()> {
    if width == 0 || height == 0 {
        return Err(Error::decode(format!(
            "{what} is {width}x{height}: an image with no pixels"
        )));
    }
    if width * height > MAX_DECODED_PIXELS {
        return Err(Error::decode(format!(
            "{what} is {width}x{height} = {} pixels, more than dce decodes ({MAX_DECODED_PIXELS})",
            width * height
        )));
    }
    Ok(())
}

/// A 16-bit greyscale PNG: (width, height, values in row order).
fn png16(bytes: &[u8], what: &str) -> Result<(u32, u32, Vec<u16>)> {
    let err = |e: png::DecodingError| Error::decode(format!("{what} does not decode: {e}"));
    let mut decoder = png::Decoder::new_with_limits(
        std::io::Cursor::new(bytes),
        png::Limits {
            bytes: (MAX_DECODED_PIXELS * 2) as usize,
        },
    );
    // No expansion or stripping: the samples as stored.
    decoder.set_transformations(png::Transformations::IDENTITY);
    let mut reader = decoder.read_info().map_err(err)?;
    let info = reader.info();
    let (width, height) = (info.width, info.height);
    let (color, depth) = (info.color_type, info.bit_depth);
    if color != png::ColorType::Grayscale || depth != png::BitDepth::Sixteen {
        return Err(Error::decode(format!(
            "{what} is {width}x{height} {depth:?}-bit {color:?}, not 16-bit greyscale depth"
        )));
    }
    check_size(width as u64, height as u64, what)?;
    let Some(len) = reader.output_buffer_size() else {
        return Err(Error::decode(format!(
            "{what} is {width}x{height}: too large to decode"
        )));
    };
    let mut buf = vec![0u8; len];
    let frame = reader.next_frame(&mut buf).map_err(err)?;
    let row = frame.line_size;
    let mut values = Vec::with_capacity(width as usize * height as usize);
    for r in buf.chunks_exact(row).take(height as usize) {
        // PNG stores 16-bit samples big-endian.
        values.extend(
            r[..width as usize * 2]
                .chunks_exact(2)
                .map(|s| u16::from_be_bytes([s[0], s[1]])),
        );
    }
    Ok((width, height, values))
}

/// compressedDepth's RVL payload: u32 cols, u32 rows (little-endian), then the RVL code.
fn rvl_image(payload: &[u8]) -> Result<(u32, u32, Vec<u16>)> {
    let Some((size, code)) = payload.split_first_chunk::<8>() else {
        return Err(Error::decode(format!(
            "compressedDepth RVL: payload has {} bytes, shorter than its 8-byte size (cols, rows)",
            payload.len()
        )));
    };
    let cols = u32::from_le_bytes([size[0], size[1], size[2], size[3]]);
    let rows = u32::from_le_bytes([size[4], size[5], size[6], size[7]]);
    check_size(cols as u64, rows as u64, "the compressedDepth RVL image")?;
    let values = rvl_decode(code, cols as usize * rows as usize)?;
    Ok((cols, rows, values))
}

/// Reads the 4-bit groups of RVL code in the order the encoder wrote them: each 32-bit word is
/// stored little-endian and holds 8 nibbles, the first in its top 4 bits.
struct Nibbles<'a> {
    code: &'a [u8],
    next_word: usize,
    word: u32,
    left: u32,
}

impl Nibbles<'_> {
    /// One variable-length value: 3 bits per nibble, least significant first, the nibble's top
    /// bit set when another follows (rvl_codec.cpp's DecodeVLE).
    fn value(&mut self) -> Result<u32> {
        let mut value = 0u32;
        let mut shift = 0u32;
        loop {
            if self.left == 0 {
                let at = self.next_word * 4;
                let Some(w) = self.code.get(at..at + 4) else {
                    return Err(Error::decode(format!(
                        "compressedDepth RVL: the code ends after {} bytes in the middle of the image \
                         (truncated data)",
                        self.code.len()
                    )));
                };
                self.word = u32::from_le_bytes([w[0], w[1], w[2], w[3]]);
                self.next_word += 1;
                self.left = 8;
            }
            let nibble = self.word >> 28;
            self.word <<= 4;
            self.left -= 1;
            value |= (nibble & 0x7) << shift;
            if nibble & 0x8 == 0 {
                return Ok(value);
            }
            shift += 3;
            // DecodeVLE shifts by 29 - 3k: past 10 nibbles its shift goes negative (undefined
            // behaviour in C); no value the encoder writes is that long.
            if shift >= 30 {
                return Err(Error::decode(format!(
                    "compressedDepth RVL: a value at word {} runs past 10 nibbles (corrupt code)",
                    self.next_word - 1
                )));
            }
        }
    }
}

/// RVL ("Fast Lossless Depth Image Compression", A. D. Wilson, 2017) as rvl_codec.cpp's
/// DecompressRVL reads it: runs of (zero count, non-zero count, then each non-zero pixel as the
/// zigzag-coded difference to the previous non-zero pixel), until `pixels` are decoded.
pub fn rvl_decode(code: &[u8], pixels: usize) -> Result<Vec<u16>> {
    let mut out = Vec::with_capacity(pixels);
    let mut nibbles = Nibbles {
        code,
        next_word: 0,
        word: 0,
        left: 0,
    };
    let mut previous: u16 = 0;
    let past_end = |what: &str, n: u32, at: usize| {
        Error::decode(format!(
            "compressedDepth RVL: a run of {n} {what} pixels at pixel {at} passes the end of the \
             {pixels}-pixel image (corrupt code)"
        ))
    };
    while out.len() < pixels {
        let zeros = nibbles.value()?;
        if zeros as usize > pixels - out.len() {
            return Err(past_end("zero", zeros, out.len()));
        }
        out.resize(out.len() + zeros as usize, 0);
        let nonzeros = nibbles.value()?;
        if nonzeros as usize > pixels - out.len() {
            return Err(past_end("non-zero", nonzeros, out.len()));
        }
        for _ in 0..nonzeros {
            let positive = nibbles.value()?;
            let delta = ((positive >> 1) as i32) ^ -((positive & 1) as i32);
            // unsigned short arithmetic, as in the codec.
            let current = previous.wrapping_add(delta as u16);
            out.push(current);
            previous = current;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// rvl_codec.cpp's CompressRVL, transcribed, to check the decoder against.
    fn rvl_encode(input: &[u16]) -> Vec<u8> {
        struct W {
            out: Vec<u8>,
            word: u32,
            written: u32,
        }
        impl W {
            fn vle(&mut self, mut value: u32) {
                loop {
                    let mut nibble = value & 0x7;
                    value >>= 3;
                    if value != 0 {
                        nibble |= 0x8;
                    }
                    self.word = (self.word << 4) | nibble;
                    self.written += 1;
                    if self.written == 8 {
                        self.out.extend_from_slice(&self.word.to_le_bytes());
                        self.written = 0;
                        self.word = 0;
                    }
                    if value == 0 {
                        break;
                    }
                }
            }
        }
        let mut w = W {
            out: Vec::new(),
            word: 0,
            written: 0,
        };
        let mut i = 0;
        let mut previous = 0u16;
        while i < input.len() {
            let zeros = input[i..].iter().take_while(|&&v| v == 0).count();
            i += zeros;
            w.vle(zeros as u32);
            let nonzeros = input[i..].iter().take_while(|&&v| v != 0).count();
            w.vle(nonzeros as u32);
            for &current in &input[i..i + nonzeros] {
                let delta = current as i32 - previous as i32;
                let positive = ((delta << 1) ^ (delta >> 31)) as u32;
                w.vle(positive);
                previous = current;
            }
            i += nonzeros;
        }
        if w.written > 0 {
            let last = w.word << (4 * (8 - w.written));
            w.out.extend_from_slice(&last.to_le_bytes());
        }
        w.out
    }

    #[test]
    fn rvl_decodes_what_the_codec_encodes() {
        let cases: Vec<Vec<u16>> = vec![
            vec![0; 17],
            vec![1, 2, 3, 65535, 0, 0, 1, 65535, 0],
            (0..3000u32).map(|i| ((i * 7919) % 65536) as u16).collect(),
            (0..500u32)
                .map(|i| if i % 13 < 5 { 0 } else { (i * 3) as u16 })
                .collect(),
        ];
        for values in cases {
            let code = rvl_encode(&values);
            assert_eq!(rvl_decode(&code, values.len()).unwrap(), values);
            // One word short is a truncation error, not a panic.
            if code.len() >= 4 {
                let e = rvl_decode(&code[..code.len() - 4], values.len()).unwrap_err();
                assert!(e.to_string().contains("truncated"), "{e}");
            }
        }
    }

    #[test]
    fn rvl_rejects_runs_past_the_image_and_overlong_values() {
        // 9 zeros claimed for a 4-pixel image: nibble 0b1001 0b0001 = 1 + 8.
        let word = 0x9100_0000u32.to_le_bytes();
        let e = rvl_decode(&word, 4).unwrap_err().to_string();
        assert!(e.contains("passes the end"), "{e}");
        // Eleven continuation nibbles.
        let mut code = 0xffff_ffffu32.to_le_bytes().to_vec();
        code.extend(0xffff_ffffu32.to_le_bytes());
        let e = rvl_decode(&code, 4).unwrap_err().to_string();
        assert!(e.contains("past 10 nibbles"), "{e}");
    }

    #[test]
    fn formats_parse_as_the_codec_reads_them() {
        let ros = ImageFamily::Ros2Cdr;
        let p = |f: &str| parse_format(ros, f).map_err(|e| e.to_string());
        assert_eq!(
            p("16UC1; compressedDepth png").unwrap(),
            ("16UC1".into(), DepthCodec::CompressedDepthPng)
        );
        assert_eq!(
            p("16UC1; compressedDepth").unwrap(),
            ("16UC1".into(), DepthCodec::CompressedDepthPng)
        );
        assert_eq!(
            p("32FC1; compressedDepth rvl").unwrap(),
            ("32FC1".into(), DepthCodec::CompressedDepthRvl)
        );
        assert_eq!(
            p("mono16; compressedDepth png").unwrap().0,
            "mono16".to_string()
        );
        assert!(p("16UC1; compressedDepth zstd")
            .unwrap_err()
            .contains("other than png and rvl"));
        assert!(p("bgr8; jpeg compressed bgr8")
            .unwrap_err()
            .contains("not compressedDepth"));
        assert!(p("jpeg").unwrap_err().contains("not a depth encoding"));
        assert!(p("rgb8; compressedDepth png")
            .unwrap_err()
            .contains("not a depth encoding"));
        let fox = ImageFamily::FoxgloveProtobuf;
        assert_eq!(
            parse_format(fox, "png").unwrap(),
            ("16UC1".into(), DepthCodec::Png16)
        );
        assert!(parse_format(fox, "jpeg").is_err());
    }
}
