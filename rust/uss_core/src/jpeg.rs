//! JPEG decoding to interleaved RGB with zune-jpeg (pure Rust, SIMD; no libjpeg-turbo or NASM needed).
//!
//! Grayscale and CMYK streams are converted to RGB by the decoder, so every caller sees [H, W, 3].

use ndarray::Array3;
use zune_core::bytestream::ZCursor;
use zune_core::colorspace::ColorSpace;
use zune_core::options::DecoderOptions;
use zune_jpeg::JpegDecoder;

use crate::error::{CoreError, Result};
use crate::preprocess::MAX_SIDE;

/// Decode `data` into `out` (resized to H·W·3, reusing its capacity) and return (H, W).
pub(crate) fn decode_jpeg_into(
    arg: &str,
    data: &[u8],
    out: &mut Vec<u8>,
) -> Result<(usize, usize)> {
    // Strict: a truncated or corrupt stream is an error, not a frame half filled with grey.
    let options = DecoderOptions::default()
        .jpeg_set_out_colorspace(ColorSpace::RGB)
        .set_strict_mode(true)
        .set_max_width(MAX_SIDE)
        .set_max_height(MAX_SIDE);
    let mut decoder = JpegDecoder::new_with_options(ZCursor::new(data), options);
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
    decoder
        .decode_into(out)
        .map_err(|e| CoreError::decode(arg, e.to_string().trim()))?;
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
