//! Frame preprocessing: uint8 RGB frames (or JPEG bytes) -> the model's normalised, channels-first input.
//!
//! Shapes: frames are [H, W, 3] uint8 RGB of any size; the output is [v, 3, h, w] (f32 or f16), one
//! block of 3·h·w values per view, written into a caller-owned buffer.
//!
//! The resize is PE's training transform: a squash resize with PIL's antialiased bilinear filter
//! (`fast_image_resize`'s `Convolution(Bilinear)`, which follows PIL's fixed-point convolution to ±1
//! level). `Resample::Interpolated` is the OpenCV-like `INTER_LINEAR` (no antialiasing) for callers that
//! trained that way. Normalisation goes through a 256-entry table per channel built with the very
//! float32 operations of the reference `(x / 255 - mean) / std`, so it is bit-identical to numpy's
//! result for the same resized bytes and costs one load per value.
//!
//! JPEG views resized with the antialiased filter are decoded at the smallest DCT scale (1/2, 1/4, 1/8)
//! that still covers the model input (see `jpeg`), so a 640x480 view for a 128 px input is decoded at
//! 320x240 and never at full size.
//!
//! Scratch buffers (resizer state, the resized image, decoded JPEGs, a gathered copy of a
//! non-contiguous frame) live per thread and are reused, so steady-state calls do not allocate.

use std::cell::RefCell;

use fast_image_resize::images::{TypedImage, TypedImageRef};
use fast_image_resize::pixels::U8x3;
use fast_image_resize::{FilterType, ResizeAlg, ResizeOptions, Resizer};
use half::f16;
use ndarray::ArrayView3;

use crate::error::{ensure_finite, shape_str, CoreError, Result};
use crate::jpeg::{decode_jpeg_covering, decode_jpeg_into};
use crate::threads::for_each_chunk;

/// Largest accepted side, in pixels, of an input frame or of the model input (fast_image_resize uses u32
/// sizes; anything near this is a caller bug, not a camera).
pub const MAX_SIDE: usize = 1 << 15;

/// How frames are resampled to the model input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Resample {
    /// PIL `Image.resize(..., BILINEAR)`: the filter widens with the downscale factor (antialiased).
    Antialiased,
    /// OpenCV `INTER_LINEAR`: a fixed 2x2 kernel whatever the scale (aliases when downscaling).
    Interpolated,
}

/// Element types the preprocessor can write.
pub trait OutputElement: Copy + Send + Sync + 'static {
    /// numpy's name of the dtype, for error messages.
    const DTYPE: &'static str;
    fn from_f32(x: f32) -> Self;
}

impl OutputElement for f32 {
    const DTYPE: &'static str = "float32";
    fn from_f32(x: f32) -> Self {
        x
    }
}

impl OutputElement for f16 {
    const DTYPE: &'static str = "float16";
    fn from_f32(x: f32) -> Self {
        f16::from_f32(x)
    }
}

/// A validated preprocessing recipe: model input size, normalisation and resampling.
#[derive(Debug, Clone)]
pub struct Preprocess {
    height: usize, // model input height h, pixels
    width: usize,  // model input width w, pixels
    resample: Resample,
    table: [[f32; 256]; 3], // table[channel][level] = (level / 255 - mean) / std, in f32
}

impl Preprocess {
    /// `size` is (height, width) of the model input in pixels; `mean` and `std` are per RGB channel, on
    /// the [0, 1] scale.
    pub fn new(
        size: (usize, usize),
        mean: [f64; 3],
        std: [f64; 3],
        resample: Resample,
    ) -> Result<Self> {
        let (height, width) = size;
        if !(1..=MAX_SIDE).contains(&height) || !(1..=MAX_SIDE).contains(&width) {
            return Err(CoreError::value(
                "size",
                format!("(height, width) = ({height}, {width})"),
                format!("both sides in [1, {MAX_SIDE}] pixels"),
            ));
        }
        let mut table = [[0f32; 256]; 3];
        for c in 0..3 {
            ensure_finite(&format!("mean[{c}]"), mean[c])?;
            ensure_finite(&format!("std[{c}]"), std[c])?;
            if std[c] <= 0.0 {
                return Err(CoreError::value(
                    format!("std[{c}]"),
                    std[c].to_string(),
                    "a number > 0",
                ));
            }
            // The reference holds mean and std as float32 arrays, so round them the same way first.
            let (m, s) = (mean[c] as f32, std[c] as f32);
            for (level, entry) in table[c].iter_mut().enumerate() {
                *entry = (level as f32 / 255.0 - m) / s;
            }
        }
        Ok(Preprocess {
            height,
            width,
            resample,
            table,
        })
    }

    /// Output shape [v, 3, h, w] for `views` views.
    pub fn output_shape(&self, views: usize) -> [usize; 4] {
        [views, 3, self.height, self.width]
    }

    /// Resize and normalise `frames` ([H, W, 3] uint8 RGB each, any layout) into `out` ([v, 3, h, w],
    /// C order). Views are spread over the thread budget.
    pub fn run_frames<T: OutputElement>(
        &self,
        frames: &[ArrayView3<'_, u8>],
        out: &mut [T],
    ) -> Result<()> {
        check_views("frames", frames.len())?;
        for (i, frame) in frames.iter().enumerate() {
            let (h, w, c) = frame.dim();
            if c != 3 || !(1..=MAX_SIDE).contains(&h) || !(1..=MAX_SIDE).contains(&w) {
                return Err(CoreError::value(
                    format!("frames[{i}]"),
                    format!("shape {}", shape_str(frame.shape())),
                    format!("an RGB frame of shape (H, W, 3) with 1 <= H, W <= {MAX_SIDE}"),
                ));
            }
        }
        self.check_out(out.len(), frames.len())?;
        self.run_views("frames", out, |i, source| {
            let frame = &frames[i];
            let (h, w, _) = frame.dim();
            Ok(match frame.as_slice() {
                Some(pixels) => Loaded::Borrowed(pixels, (h, w)),
                None => {
                    // Strided views (crops, channel flips, Fortran order) are gathered once into the
                    // per-thread buffer: fast_image_resize reads contiguous rows only.
                    source.clear();
                    source.extend(frame.iter());
                    Loaded::InSource((h, w))
                }
            })
        })
    }

    /// Decode `jpegs`, then resize and normalise them into `out` ([v, 3, h, w], C order), one view each.
    /// With the antialiased resize a view is decoded at the smallest DCT scale that still covers h x w.
    pub fn run_jpegs<T: OutputElement>(&self, jpegs: &[&[u8]], out: &mut [T]) -> Result<()> {
        check_views("jpegs", jpegs.len())?;
        self.check_out(out.len(), jpegs.len())?;
        self.run_views("jpegs", out, |i, source| {
            let arg = format!("jpegs[{i}]");
            let size = match self.resample {
                // The antialiased resize only averages, so a DCT-scaled decode that still covers the
                // model input loses nothing it would keep; the interpolating resize samples pixels, so it
                // gets the full-size frame it was matched against.
                Resample::Antialiased => {
                    decode_jpeg_covering(&arg, jpegs[i], (self.height, self.width), source)?
                }
                Resample::Interpolated => decode_jpeg_into(&arg, jpegs[i], source)?,
            };
            Ok(Loaded::InSource(size))
        })
    }

    /// For each view i (spread over the thread budget): `load(i, source)` yields its [H, W, 3] pixels,
    /// which are resized and normalised into block i of `out`. `kind` names the views in errors.
    fn run_views<'a, T: OutputElement>(
        &self,
        kind: &str,
        out: &mut [T],
        load: impl Fn(usize, &mut Vec<u8>) -> Result<Loaded<'a>> + Sync,
    ) -> Result<()> {
        let table = self.table_as::<T>();
        for_each_chunk(out, 3 * self.height * self.width, |i, view_out| {
            with_scratch(|scratch| {
                let Scratch {
                    resizer,
                    source,
                    resized,
                } = scratch;
                let (pixels, size) = match load(i, source)? {
                    Loaded::Borrowed(pixels, size) => (pixels, size),
                    Loaded::InSource(size) => (source.as_slice(), size),
                };
                self.resize_normalise((kind, i), pixels, size, &table, resizer, resized, view_out)
            })
        })
    }

    fn check_out(&self, len: usize, views: usize) -> Result<()> {
        let shape = self.output_shape(views);
        if len != shape.iter().product::<usize>() {
            return Err(CoreError::value(
                "out",
                format!("{len} elements"),
                format!(
                    "{} elements for shape {}",
                    shape.iter().product::<usize>(),
                    shape_str(&shape)
                ),
            ));
        }
        Ok(())
    }

    fn table_as<T: OutputElement>(&self) -> [[T; 256]; 3] {
        self.table.map(|channel| channel.map(T::from_f32))
    }

    /// One view: `pixels` ([H, W, 3] contiguous) -> `out` ([3, h, w]); `view` = (kind, index) for errors.
    #[allow(clippy::too_many_arguments)]
    fn resize_normalise<T: OutputElement>(
        &self,
        (kind, index): (&str, usize),
        pixels: &[u8],
        (src_h, src_w): (usize, usize),
        table: &[[T; 256]; 3],
        resizer: &mut Resizer,
        resized: &mut Vec<u8>,
        out: &mut [T],
    ) -> Result<()> {
        let (h, w) = (self.height, self.width);
        if (src_h, src_w) == (h, w) {
            normalise_planes(pixels, table, out);
            return Ok(());
        }
        let resize_error = |e: &dyn std::fmt::Display| {
            CoreError::value(
                format!("{kind}[{index}]"),
                format!("a {src_h}x{src_w} frame fast_image_resize refused ({e})"),
                "an RGB frame",
            )
        };
        let src = TypedImageRef::<U8x3>::from_buffer(src_w as u32, src_h as u32, pixels)
            .map_err(|e| resize_error(&e))?;
        resized.resize(h * w * 3, 0);
        let mut dst = TypedImage::<U8x3>::from_buffer(w as u32, h as u32, resized)
            .map_err(|e| resize_error(&e))?;
        let algorithm = match self.resample {
            Resample::Antialiased => ResizeAlg::Convolution(FilterType::Bilinear),
            Resample::Interpolated => ResizeAlg::Interpolation(FilterType::Bilinear),
        };
        resizer
            .resize_typed(&src, &mut dst, &ResizeOptions::new().resize_alg(algorithm))
            .map_err(|e| resize_error(&e))?;
        normalise_planes(resized, table, out);
        Ok(())
    }
}

/// Where a view's [H, W, 3] pixels are: in the caller's frame, or in the per-thread `source` buffer.
enum Loaded<'a> {
    Borrowed(&'a [u8], (usize, usize)),
    InSource((usize, usize)),
}

fn check_views(arg: &str, views: usize) -> Result<()> {
    if views == 0 {
        return Err(CoreError::value(
            arg,
            "an empty sequence",
            "at least one view",
        ));
    }
    Ok(())
}

/// HWC uint8 -> CHW through the per-channel tables. `out` holds 3 planes of `rgb.len() / 3` values.
fn normalise_planes<T: Copy>(rgb: &[u8], table: &[[T; 256]; 3], out: &mut [T]) {
    let plane = rgb.len() / 3;
    let (r, gb) = out.split_at_mut(plane);
    let (g, b) = gb.split_at_mut(plane);
    for (((px, r), g), b) in rgb.chunks_exact(3).zip(r).zip(g).zip(b) {
        *r = table[0][px[0] as usize];
        *g = table[1][px[1] as usize];
        *b = table[2][px[2] as usize];
    }
}

struct Scratch {
    resizer: Resizer,
    source: Vec<u8>,  // decoded JPEG or gathered strided frame, [H, W, 3]
    resized: Vec<u8>, // the resized frame, [h, w, 3]
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch {
        resizer: Resizer::new(),
        source: Vec::new(),
        resized: Vec::new(),
    });
}

fn with_scratch<R>(f: impl FnOnce(&mut Scratch) -> R) -> R {
    // Each closure here runs to completion without re-entering, so the borrow never collides.
    SCRATCH.with(|scratch| f(&mut scratch.borrow_mut()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{s, Array3};

    fn half_scale() -> Preprocess {
        Preprocess::new((1, 2), [0.5; 3], [0.5; 3], Resample::Antialiased).unwrap()
    }

    #[test]
    fn identity_size_only_normalises() {
        let p = Preprocess::new((1, 2), [0.5; 3], [0.5; 3], Resample::Antialiased).unwrap();
        let frame = Array3::from_shape_vec((1, 2, 3), vec![0, 255, 51, 102, 153, 204]).unwrap();
        let mut out = vec![0f32; 6];
        p.run_frames(&[frame.view()], &mut out).unwrap();
        // planes: R = (0, 102), G = (255, 153), B = (51, 204) mapped by (x/255 - .5)/.5
        let expect: Vec<f32> = [0u8, 102, 255, 153, 51, 204]
            .iter()
            .map(|&x| (x as f32 / 255.0 - 0.5) / 0.5)
            .collect();
        assert_eq!(out, expect);
    }

    #[test]
    fn downscale_of_flat_image_stays_flat_and_strided_views_match_contiguous() {
        let frame =
            Array3::from_shape_fn((4, 8, 3), |(y, x, c)| (10 * c + (x / 4) * 100 + y) as u8);
        let p = Preprocess::new((2, 2), [0.0; 3], [1.0; 3], Resample::Antialiased).unwrap();
        let contiguous = frame.to_owned();
        let flipped = frame
            .slice(s![.., ..;-1, ..])
            .as_standard_layout()
            .into_owned();
        let strided = flipped.slice(s![.., ..;-1, ..]); // a negative-stride view equal to `frame`
        assert!(strided.as_slice().is_none());
        let (mut a, mut b) = (vec![0f32; 12], vec![0f32; 12]);
        p.run_frames(&[contiguous.view()], &mut a).unwrap();
        p.run_frames(&[strided], &mut b).unwrap();
        assert_eq!(a, b);
        let flat = Array3::from_elem((5, 7, 3), 77u8);
        let mut out = vec![f16::ZERO; 12];
        p.run_frames(&[flat.view()], &mut out).unwrap();
        assert!(out.iter().all(|&v| v == f16::from_f32(77.0 / 255.0)));
    }

    #[test]
    fn several_views_on_two_threads_match_one_thread() {
        let _guard = crate::threads::tests::BUDGET_LOCK
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        let frames: Vec<Array3<u8>> = (0..3)
            .map(|v| {
                Array3::from_shape_fn((9, 13, 3), |(y, x, c)| {
                    ((x * 7 + y * 3 + c + v * 50) % 256) as u8
                })
            })
            .collect();
        let views: Vec<_> = frames.iter().map(|f| f.view()).collect();
        let p = Preprocess::new(
            (4, 6),
            [0.1, 0.2, 0.3],
            [0.4, 0.5, 0.6],
            Resample::Interpolated,
        )
        .unwrap();
        let mut one = vec![0f32; 3 * 3 * 4 * 6];
        let mut two = one.clone();
        p.run_frames(&views, &mut one).unwrap();
        crate::threads::set_num_threads(2).unwrap();
        let result = p.run_frames(&views, &mut two);
        crate::threads::set_num_threads(1).unwrap();
        result.unwrap();
        assert_eq!(one, two);
    }

    #[test]
    fn bad_arguments_are_named() {
        let err = |r: Result<Preprocess>| r.unwrap_err().to_string();
        assert!(err(Preprocess::new(
            (0, 4),
            [0.5; 3],
            [0.5; 3],
            Resample::Antialiased
        ))
        .starts_with("size:"));
        assert!(err(Preprocess::new(
            (4, 4),
            [0.5; 3],
            [0.5, 0.0, 0.5],
            Resample::Antialiased
        ))
        .starts_with("std[1]:"));
        assert!(err(Preprocess::new(
            (4, 4),
            [f64::NAN, 0.5, 0.5],
            [0.5; 3],
            Resample::Antialiased
        ))
        .starts_with("mean[0]:"));
        let p = half_scale();
        let gray = Array3::<u8>::zeros((4, 4, 1));
        let e = p
            .run_frames(&[gray.view()], &mut [0f32; 6])
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("frames[0]: got shape (4, 4, 1)"), "{e}");
        let rgb = Array3::<u8>::zeros((4, 4, 3));
        let e = p
            .run_frames(&[rgb.view()], &mut [0f32; 5])
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("out: got 5 elements"), "{e}");
        let e = p.run_frames::<f32>(&[], &mut []).unwrap_err().to_string();
        assert!(e.starts_with("frames: got an empty sequence"), "{e}");
        let e = p
            .run_jpegs(&[b"not a jpeg".as_slice()], &mut [0f32; 6])
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("jpegs[0]: not a decodable JPEG"), "{e}");
    }
}
