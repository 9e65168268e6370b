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
/// bits, which covers its 64-bit look-ahead. JPEG reserves the all-ones codes (T.81 Annex C), so a block
/// that reads into them fails to decode.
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
        DecodeErrors::Format(message) if message.starts_with("Bad Huffman Code 0xFFFF,") => {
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

    /// 50x38 fixtures of one frame (testdata/make.py writes them).
    const FIXTURES: [(&str, &[u8]); 7] = [
        ("444", include_bytes!("testdata/444.jpg")),
        ("422", include_bytes!("testdata/422.jpg")),
        ("420", include_bytes!("testdata/420.jpg")),
        ("gray", include_bytes!("testdata/gray.jpg")),
        ("progressive", include_bytes!("testdata/progressive.jpg")),
        ("420_cv", include_bytes!("testdata/420_cv.jpg")),
        (
            "420_cv_restarts",
            include_bytes!("testdata/420_cv_restarts.jpg"),
        ),
    ];
    const SIZE: (usize, usize) = (38, 50);

    fn fixture(name: &str) -> &'static [u8] {
        FIXTURES.iter().find(|(n, _)| *n == name).unwrap().1
    }

    fn full(data: &[u8]) -> Result<(Vec<u8>, (usize, usize))> {
        let mut out = Vec::new();
        decode_jpeg_into("data", data, &mut out).map(|size| (out, size))
    }

    fn covering(data: &[u8], cover: (usize, usize)) -> Result<(Vec<u8>, (usize, usize))> {
        let mut out = Vec::new();
        decode_jpeg_covering("data", data, cover, &mut out).map(|size| (out, size))
    }

    /// |scaled - mean of the s x s full-size pixels it stands for| over the output pixels whose block lies
    /// inside the frame: (mean, max) in levels.
    fn diff_to_block_means(scaled: &[u8], full: &[u8], s: usize) -> (f64, f64) {
        let (h, w) = SIZE;
        let width = w.div_ceil(s);
        let (mut sum, mut max, mut n) = (0.0, 0f64, 0);
        for y in 0..h / s {
            for x in 0..w / s {
                for c in 0..3 {
                    let mean: f64 = (0..s * s)
                        .map(|i| full[((y * s + i / s) * w + x * s + i % s) * 3 + c] as f64)
                        .sum::<f64>()
                        / (s * s) as f64;
                    let d = (scaled[(y * width + x) * 3 + c] as f64 - mean).abs();
                    (sum, max, n) = (sum + d, max.max(d), n + 1);
                }
            }
        }
        (sum / n as f64, max)
    }

    #[test]
    fn the_scale_is_the_largest_that_still_covers_both_axes() {
        assert_eq!(dct_scale((480, 640), (128, 128)), 2); // 240 rows still cover 128; 120 would not
        assert_eq!(dct_scale((479, 641), (128, 128)), 2);
        assert_eq!(dct_scale((720, 1280), (128, 128)), 4);
        assert_eq!(dct_scale((1080, 1920), (128, 128)), 8);
        assert_eq!(dct_scale((1080, 1920), (128, 1000)), 1); // one axis decides
        assert_eq!(dct_scale((240, 320), (128, 128)), 1); // already small: full size
        assert_eq!(dct_scale((1020, 1020), (128, 128)), 4); // Pillow's draft rule: 1020 // 128 = 7
    }

    #[test]
    fn scaled_decodes_are_the_block_means_of_the_full_decode() {
        // 4:4:4 and grayscale: the means up to the two decoders' rounding (zune-jpeg's integer IDCT
        // rounds each full-size pixel). Subsampled chroma differs by design: zune-jpeg upsamples it with
        // a triangle filter, the scaled decode averages it in the DCT domain, so colour edges differ
        // (the Python tests hold both subsamplings to libjpeg-turbo's scaled decode instead).
        for (name, mean_tol, max_tol) in [
            ("444", 1.0, 3.0),
            ("gray", 1.0, 3.0),
            ("420", 2.0, 40.0),
            ("422", 2.0, 40.0),
        ] {
            let data = fixture(name);
            let (reference, _) = full(data).unwrap();
            for s in [2, 4, 8] {
                let (scaled, size) = covering(data, (SIZE.0 / s, SIZE.1 / s)).unwrap();
                assert_eq!(
                    size,
                    (SIZE.0.div_ceil(s), SIZE.1.div_ceil(s)),
                    "{name} 1/{s}"
                );
                let (mean, max) = diff_to_block_means(&scaled, &reference, s);
                assert!(
                    mean <= mean_tol && max <= max_tol,
                    "{name} 1/{s}: mean {mean}, max {max}"
                );
            }
        }
        let (gray, _) = covering(fixture("gray"), (4, 4)).unwrap();
        assert!(gray
            .chunks_exact(3)
            .all(|px| px[0] == px[1] && px[1] == px[2]));
    }

    #[test]
    fn restart_markers_change_no_pixel() {
        for cover in [(19, 25), (9, 12), (4, 6), SIZE] {
            let plain = covering(fixture("420_cv"), cover).unwrap();
            assert_eq!(
                covering(fixture("420_cv_restarts"), cover).unwrap(),
                plain,
                "{cover:?}"
            );
        }
    }

    #[test]
    fn progressive_and_small_frames_decode_at_full_size() {
        for (name, cover) in [("progressive", (4, 4)), ("444", (20, 20)), ("444", SIZE)] {
            let data = fixture(name);
            assert_eq!(
                covering(data, cover).unwrap(),
                full(data).unwrap(),
                "{name} {cover:?}"
            );
        }
        assert_eq!(full(fixture("444")).unwrap().1, SIZE);
    }

    #[test]
    fn a_sequential_stream_without_its_end_marker_still_decodes() {
        // (zune-jpeg wants the EOI after a progressive frame's last scan.)
        for (name, data) in FIXTURES.iter().filter(|(name, _)| *name != "progressive") {
            let cut = &data[..data.len() - 2]; // drop the EOI marker
            assert_eq!(&data[data.len() - 2..], [0xFF, 0xD9]);
            assert_eq!(full(cut).unwrap(), full(data).unwrap(), "{name}");
            assert_eq!(
                covering(cut, (4, 4)).unwrap(),
                covering(data, (4, 4)).unwrap(),
                "{name}"
            );
        }
    }

    /// `data` with the frame header's size patched to `(height, width)`.
    fn claiming(data: &[u8], (height, width): (usize, usize)) -> Vec<u8> {
        let sof = data.windows(2).position(|m| m == [0xFF, 0xC0]).unwrap();
        let mut patched = data.to_vec();
        patched[sof + 5..sof + 7].copy_from_slice(&(height as u16).to_be_bytes());
        patched[sof + 7..sof + 9].copy_from_slice(&(width as u16).to_be_bytes());
        patched
    }

    #[test]
    fn a_header_claiming_more_pixels_than_the_data_holds_is_refused() {
        for name in ["444", "420", "gray"] {
            // Far more blocks than bytes: refused by the survey, before any decoding.
            let huge = claiming(fixture(name), (4096, 4096));
            for result in [
                full(&huge),
                covering(&huge, (128, 128)),
                covering(&huge, (4096, 4096)),
            ] {
                let e = result.unwrap_err().to_string();
                assert!(
                    e.contains("scan 0 ends before its last block") && e.contains("4096x4096"),
                    "{e}"
                );
            }
            // Twice the rows: plausible in bytes, so the decoders find that the data runs out.
            let tall = claiming(fixture(name), (2 * SIZE.0, SIZE.1));
            for result in [full(&tall), covering(&tall, (8, 8))] {
                let e = result.unwrap_err().to_string();
                assert!(e.contains(huffman::DATA_ENDS_EARLY), "{name}: {e}");
            }
        }
    }

    #[test]
    fn every_truncation_is_an_error_and_no_corruption_panics() {
        for (name, data) in FIXTURES {
            let scans = Survey::read("data", data).unwrap().scans;
            let (first, end) = (scans[0].data.start, scans.last().unwrap().data.end);
            // Every cut in the headers' last bytes and the scans' last 64 bytes, every 5th elsewhere.
            let cuts = (0..end)
                .filter(|&c| c % 5 == 0 || (first - 8..first).contains(&c) || c + 64 >= end);
            for cut in cuts {
                let (head, with_eoi) = (&data[..cut], [&data[..cut], &[0xFF, 0xD9]].concat());
                for stream in [head, with_eoi.as_slice()] {
                    let results = [full(stream), covering(stream, (4, 4))];
                    // zune-jpeg zero-fills a progressive scan cut short; the survey bounds its cost.
                    if name != "progressive" {
                        assert!(results.iter().all(|r| r.is_err()), "{name} cut at {cut}");
                    }
                }
            }
            let mut corrupt = data.to_vec();
            for i in (2..data.len()).step_by(3) {
                let flip = [0x01, 0x80, 0xFF][i / 3 % 3];
                corrupt[i] ^= flip;
                let _ = full(&corrupt); // Ok or Err, never a panic
                let _ = covering(&corrupt, (9, 12));
                corrupt[i] ^= flip;
            }
        }
    }

    #[test]
    fn garbage_and_truncated_streams_are_errors() {
        let e = decode_jpeg(b"").unwrap_err().to_string();
        assert!(e.starts_with("data: not a decodable JPEG"), "{e}");
        let e = decode_jpeg(&[0xFF, 0xD8, 0xFF, 0xDB, 0x00]).unwrap_err();
        assert!(matches!(e, CoreError::Decode { .. }));
    }
}
