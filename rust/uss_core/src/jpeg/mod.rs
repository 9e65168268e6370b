//! JPEG decoding to interleaved RGB, strict and bounded by the data.
//!
//! - Full size: zune-jpeg (pure Rust, SIMD; no libjpeg-turbo or NASM needed), strict mode.
//! - Scaled: when the caller needs no more than 1/2, 1/4 or 1/8 of the frame on both axes (a 640x480
//!   view for a 128x128 model input), sequential frames are decoded in the DCT domain at that scale by
//!   [`scaled`], which never forms the full-size image; other frames take the full-size path.
//!
//! Before either, [`survey`] walks the segments and refuses a frame whose scans hold too few bytes for
//! the blocks its header claims, so no frame costs more than its data. Grayscale and CMYK streams come
//! out as RGB, so every caller sees [H, W, 3].

mod huffman;
mod idct;
mod scaled;
mod survey;

use ndarray::Array3;
use zune_core::bytestream::ZCursor;
use zune_core::colorspace::ColorSpace;
use zune_core::options::DecoderOptions;
use zune_jpeg::errors::DecodeErrors;
use zune_jpeg::JpegDecoder;

use crate::error::{CoreError, Result};
use crate::preprocess::MAX_SIDE;
use survey::Survey;

/// Decode `data` at full size into `out` (resized to H·W·3, reusing its capacity) and return (H, W).
pub(crate) fn decode_jpeg_into(
    arg: &str,
    data: &[u8],
    out: &mut Vec<u8>,
) -> Result<(usize, usize)> {
    let survey = Survey::read(arg, data)?;
    decode_full_size(arg, data, &survey, out)
}

/// Decode `data` into `out` at the smallest DCT scale (1/1, 1/2, 1/4, 1/8) whose output still covers
/// `cover` = (h, w) pixels on both axes, so that a resize to `cover` only shrinks; returns (H, W) as
/// decoded.
pub(crate) fn decode_jpeg_covering(
    arg: &str,
    data: &[u8],
    cover: (usize, usize),
    out: &mut Vec<u8>,
) -> Result<(usize, usize)> {
    let survey = Survey::read(arg, data)?;
    let scale = dct_scale((survey.frame.height, survey.frame.width), cover);
    if scale > 1 {
        if let Some(plan) = scaled::Plan::new(&survey, scale) {
            return scaled::decode(arg, data, &survey, &plan, out);
        }
    }
    decode_full_size(arg, data, &survey, out)
}

/// The largest s in {8, 4, 2, 1} with s * cover <= size on both axes (Pillow's `Image.draft` rule), so
/// every output pixel of the 1/s decode stands for whole s x s source blocks and the output covers `cover`.
pub(crate) fn dct_scale(
    (height, width): (usize, usize),
    (cover_h, cover_w): (usize, usize),
) -> usize {
    let fit = (height / cover_h.max(1)).min(width / cover_w.max(1));
    [8, 4, 2].into_iter().find(|&s| s <= fit).unwrap_or(1)
}

/// What follows a single scan handed to zune-jpeg: eight 0xFF data bytes (stuffed as FF 00), all one
/// bits, which covers its 64-bit look-ahead. No Huffman code is all ones, so a block that reads into them
/// fails to decode.
const SCAN_PADDING: [u8; 16] = [
    0xFF, 0x00, 0xFF, 0x00, 0xFF, 0x00, 0xFF, 0x00, 0xFF, 0x00, 0xFF, 0x00, 0xFF, 0x00, 0xFF, 0x00,
];

fn decode_full_size(
    arg: &str,
    data: &[u8],
    survey: &Survey,
    out: &mut Vec<u8>,
) -> Result<(usize, usize)> {
    // zune-jpeg feeds zero bits past a marker, so a scan that ends early but is followed by an EOI
    // marker would decode into garbage. A single-scan sequential frame is therefore handed over cut at
    // the end of its scan, with one-bit padding and no EOI: blocks that run past the data read the
    // padding, which no code matches, or meet the end of the buffer; strict mode refuses both. A stream
    // cut inside its scan gets the same padding, where zune-jpeg alone would decode the bits left in its
    // buffer and zeros after them.
    let padded;
    let stream = match survey.scans.as_slice() {
        [scan] if survey.frame.coding != survey::Coding::Progressive => {
            padded = [&data[..scan.data.end], &SCAN_PADDING].concat();
            padded.as_slice()
        }
        _ => data,
    };
    // Strict: a truncated or corrupt stream is an error, not a frame half filled with grey.
    let options = DecoderOptions::default()
        .jpeg_set_out_colorspace(ColorSpace::RGB)
        .set_strict_mode(true)
        .set_max_width(MAX_SIDE)
        .set_max_height(MAX_SIDE);
    let mut decoder = JpegDecoder::new_with_options(ZCursor::new(stream), options);
    decoder
        .decode_headers()
        .map_err(|e| CoreError::decode(arg, e.to_string().trim()))?;
    let (width, height) = decoder
        .dimensions()
        .ok_or_else(|| CoreError::decode(arg, "no frame header"))?;
    if width == 0 || height == 0 {
        return Err(CoreError::decode(
            arg,
            format!("image of {width}x{height} pixels"),
        ));
    }
    out.resize(height * width * 3, 0);
    decoder.decode_into(out).map_err(|e| match e {
        // Out of data, or (with the padding above) sixteen one bits where a code should be: the blocks
        // ran past the scan.
        DecodeErrors::ExhaustedData | DecodeErrors::FormatStatic("Premature end of buffer") => {
            CoreError::decode(arg, huffman::DATA_ENDS_EARLY)
        }
        DecodeErrors::HuffmanDecode(message) if message.contains("0xFFFF") => {
            CoreError::decode(arg, huffman::DATA_ENDS_EARLY)
        }
        other => CoreError::decode(arg, other.to_string().trim()),
    })?;
    Ok((height, width))
}

/// Decode one JPEG into a new [H, W, 3] uint8 RGB array.
pub fn decode_jpeg(data: &[u8]) -> Result<Array3<u8>> {
    let mut pixels = Vec::new();
    let (height, width) = decode_jpeg_into("data", data, &mut pixels)?;
    Array3::from_shape_vec((height, width, 3), pixels).map_err(|e| {
        CoreError::decode(
            "data",
            format!("decoder returned a buffer of the wrong size ({e})"),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn garbage_and_truncated_streams_are_errors() {
        let e = decode_jpeg(b"").unwrap_err().to_string();
        assert!(e.starts_with("data: not a decodable JPEG"), "{e}");
        let e = decode_jpeg(&[0xFF, 0xD8, 0xFF, 0xDB, 0x00]).unwrap_err();
        assert!(matches!(e, CoreError::Decode { .. }));
    }
}
