//! RoIAlign prompt pooling over a token-major grid, bit-compatible with torchvision's CPU kernel.
//!
//! Dims: p = gh·gw grid tokens, c channels, k boxes, (ph, pw) output bins.
//! Tokens are [p, c] exactly as the encoder emits them (row-major grid, no transpose); boxes are
//! [k, 4] (x1, y1, x2, y2) in input-image pixels; the output is [k, c, ph, pw] like
//! `torchvision.ops.roi_align`.
//!
//! Every float operation follows torchvision's `roi_align_forward_kernel_impl` in float32 and in the
//! same order (REFERENCE.md §6), so results match its CPU build bit for bit. The only difference is the
//! loop nest: torchvision walks channels outermost over a [c, h, w] map; here a bin's samples are
//! accumulated for all channels at once, which reads whole token rows and vectorises over channels
//! without reassociating any per-channel sum.

use std::borrow::Cow;

use ndarray::ArrayView2;

use crate::error::{ensure_finite, shape_str, CoreError, Result};
use crate::threads::for_each_chunk;

/// Largest accepted output side and fixed sampling ratio: far beyond any prompt encoder.
pub const MAX_OUTPUT_SIDE: usize = 1024;
/// Bound on the bilinear samples of one box (bins × samples per bin); an adaptive grid over an absurd
/// box would otherwise run for minutes.
pub const MAX_SAMPLES_PER_BOX: i64 = 1 << 22;

/// RoIAlign settings with `torchvision.ops.roi_align` semantics.
#[derive(Debug, Clone, Copy)]
pub struct RoiAlign {
    output_size: (usize, usize), // (ph, pw) bins
    spatial_scale: f32,          // grid cells per input pixel, e.g. 1/16 for a patch-16 encoder
    sampling_ratio: i64,         // samples per bin side; <= 0 adapts to ceil(box side / bins)
    aligned: bool,               // shift by half a cell so a box edge maps to a cell edge
}

/// One bilinear sample: four token rows and their weights, in torchvision's order.
#[derive(Debug, Clone, Copy, Default)]
struct Sample {
    pos: [usize; 4], // (y_low, x_low), (y_low, x_high), (y_high, x_low), (y_high, x_high) as token rows
    w: [f32; 4],
}

impl RoiAlign {
    pub fn new(
        output_size: (usize, usize),
        spatial_scale: f64,
        sampling_ratio: i64,
        aligned: bool,
    ) -> Result<Self> {
        let (ph, pw) = output_size;
        if !(1..=MAX_OUTPUT_SIDE).contains(&ph) || !(1..=MAX_OUTPUT_SIDE).contains(&pw) {
            return Err(CoreError::value(
                "output_size",
                format!("({ph}, {pw})"),
                format!("two sides in [1, {MAX_OUTPUT_SIDE}]"),
            ));
        }
        ensure_finite("spatial_scale", spatial_scale)?;
        // torchvision converts the scale to the tensor dtype before any arithmetic; so do we.
        let scale = spatial_scale as f32;
        if scale <= 0.0 || !scale.is_finite() {
            return Err(CoreError::value(
                "spatial_scale",
                spatial_scale.to_string(),
                "a float32 number > 0",
            ));
        }
        if sampling_ratio > MAX_OUTPUT_SIDE as i64 {
            return Err(CoreError::value(
                "sampling_ratio",
                sampling_ratio.to_string(),
                format!("<= 0 (adaptive) or in [1, {MAX_OUTPUT_SIDE}]"),
            ));
        }
        Ok(RoiAlign {
            output_size,
            spatial_scale: scale,
            sampling_ratio,
            aligned,
        })
    }

    /// Output shape [k, c, ph, pw].
    pub fn output_shape(&self, boxes: usize, channels: usize) -> [usize; 4] {
        [boxes, channels, self.output_size.0, self.output_size.1]
    }

    /// Pool `tokens` ([p, c] over a (gh, gw) grid) inside each of `boxes` ([k, 4]) into `out`
    /// ([k, c, ph, pw], C order). Boxes are spread over the thread budget.
    pub fn run(
        &self,
        tokens: ArrayView2<'_, f32>,
        grid: (usize, usize),
        boxes: ArrayView2<'_, f32>,
        out: &mut [f32],
    ) -> Result<()> {
        let (p, c) = tokens.dim();
        let (gh, gw) = grid;
        if gh == 0 || gw == 0 || gh.checked_mul(gw) != Some(p) {
            return Err(CoreError::value(
                "grid",
                format!("({gh}, {gw})"),
                format!(
                    "(height, width) with height * width = {p}, the token count of tokens {}",
                    shape_str(&[p, c])
                ),
            ));
        }
        // Keep every token row index representable as torchvision's int positions.
        if p > i32::MAX as usize {
            return Err(CoreError::value(
                "tokens",
                format!("{p} tokens"),
                format!("at most {}", i32::MAX),
            ));
        }
        if boxes.ncols() != 4 {
            return Err(CoreError::value(
                "boxes",
                format!("shape {}", shape_str(boxes.shape())),
                "shape (k, 4) holding (x1, y1, x2, y2) in input pixels",
            ));
        }
        let shape = self.output_shape(boxes.nrows(), c);
        if out.len() != shape.iter().product::<usize>() {
            return Err(CoreError::value(
                "out",
                format!("{} elements", out.len()),
                format!(
                    "{} elements for shape {}",
                    shape.iter().product::<usize>(),
                    shape_str(&shape)
                ),
            ));
        }
        let plans = boxes
            .rows()
            .into_iter()
            .enumerate()
            .map(|(k, b)| self.plan_box(k, [b[0], b[1], b[2], b[3]], grid))
            .collect::<Result<Vec<_>>>()?;
        let tokens: Cow<'_, [f32]> = match tokens.as_slice() {
            Some(rows) => Cow::Borrowed(rows),
            None => Cow::Owned(tokens.iter().copied().collect()), // strided input: one gather
        };
        for_each_chunk(out, c * shape[2] * shape[3], |k, box_out| {
            pool_box(&plans[k], &tokens, c, box_out);
            Ok(())
        })
    }

    /// Sampling plan of box `k`: torchvision's `pre_calc_for_bilinear_interpolate`, same float ops.
    fn plan_box(
        &self,
        k: usize,
        [x1, y1, x2, y2]: [f32; 4],
        (height, width): (usize, usize),
    ) -> Result<BoxPlan> {
        for (name, v) in [("x1", x1), ("y1", y1), ("x2", x2), ("y2", y2)] {
            if !v.is_finite() {
                return Err(CoreError::value(
                    format!("boxes[{k}]"),
                    format!("{name} = {v}"),
                    "finite coordinates",
                ));
            }
        }
        let (ph, pw) = self.output_size;
        let s = self.spatial_scale;
        let offset = if self.aligned { 0.5f32 } else { 0.0 };
        let (start_w, start_h) = (x1 * s - offset, y1 * s - offset);
        let (end_w, end_h) = (x2 * s - offset, y2 * s - offset);
        let (mut roi_w, mut roi_h) = (end_w - start_w, end_h - start_h);
        if !self.aligned {
            // torchvision forces malformed boxes to 1x1 cells (std::max keeps a NaN; ours are finite).
            roi_w = roi_w.max(1.0);
            roi_h = roi_h.max(1.0);
        }
        if !roi_w.is_finite() || !roi_h.is_finite() {
            return Err(CoreError::value(
                format!("boxes[{k}]"),
                format!("({x1}, {y1}, {x2}, {y2})"),
                "a box whose scaled size fits float32",
            ));
        }
        let bin_h = roi_h / ph as f32;
        let bin_w = roi_w / pw as f32;
        // A float -> int conversion: torchvision's `int = ceil(float)`; Rust's `as` saturates instead of
        // overflowing, and the cap below rejects anything that large.
        let grid_h = if self.sampling_ratio > 0 {
            self.sampling_ratio
        } else {
            (roi_h / ph as f32).ceil() as i64
        };
        let grid_w = if self.sampling_ratio > 0 {
            self.sampling_ratio
        } else {
            (roi_w / pw as f32).ceil() as i64
        };
        let samples = grid_h
            .max(0)
            .saturating_mul(grid_w.max(0))
            .saturating_mul((ph * pw) as i64);
        if samples > MAX_SAMPLES_PER_BOX {
            return Err(CoreError::value(
                format!("boxes[{k}]"),
                format!("({x1}, {y1}, {x2}, {y2}), {grid_h}x{grid_w} samples per bin"),
                format!("at most {MAX_SAMPLES_PER_BOX} bilinear samples per box (shrink the box or fix sampling_ratio)"),
            ));
        }
        // torchvision divides by max(gh * gw, 1) even when a negative side makes the loops empty.
        let count = (grid_h * grid_w).max(1) as f32;
        let (gh, gw) = (grid_h.max(0) as usize, grid_w.max(0) as usize);
        let count_int = (grid_h * grid_w).max(1) as u64;
        let mut plan = BoxPlan {
            samples_per_bin: gh * gw,
            count,
            count_reciprocal: count_int.is_power_of_two().then(|| 1.0 / count),
            samples: Vec::with_capacity(ph * pw * gh * gw),
        };
        for py in 0..ph {
            for px in 0..pw {
                for iy in 0..gh {
                    let y = start_h + py as f32 * bin_h + (iy as f32 + 0.5) * bin_h / gh as f32;
                    for ix in 0..gw {
                        let x = start_w + px as f32 * bin_w + (ix as f32 + 0.5) * bin_w / gw as f32;
                        plan.samples.push(bilinear_sample(y, x, height, width));
                    }
                }
            }
        }
        Ok(plan)
    }
}

/// One box's samples in (ph, pw, iy, ix) order and its divisor.
struct BoxPlan {
    samples_per_bin: usize,
    count: f32,
    // 1 / count when count is a power of two: then x * (1 / count) is exactly x / count (both are the
    // correctly rounded x / count), and a multiply costs a fraction of a vector division.
    count_reciprocal: Option<f32>,
    samples: Vec<Sample>,
}

/// torchvision's bilinear weights for the point (y, x) in grid cells.
fn bilinear_sample(y: f32, x: f32, height: usize, width: usize) -> Sample {
    let (hf, wf) = (height as f32, width as f32);
    if !((-1.0..=hf).contains(&y) && (-1.0..=wf).contains(&x)) {
        // Outside: weights 0 at token 0; still counted in the bin's divisor.
        return Sample::default();
    }
    // `if (y <= 0) y = 0;` as written: f32::max may keep a -0.0, which would flip the sign of a zero weight.
    let y = if y <= 0.0 { 0.0 } else { y };
    let x = if x <= 0.0 { 0.0 } else { x };
    let (mut y, mut x) = (y, x);
    let (mut y_low, mut x_low) = (y as usize, x as usize); // truncation, as the C cast
    let y_high = if y_low >= height - 1 {
        y_low = height - 1;
        y = y_low as f32;
        y_low
    } else {
        y_low + 1
    };
    let x_high = if x_low >= width - 1 {
        x_low = width - 1;
        x = x_low as f32;
        x_low
    } else {
        x_low + 1
    };
    let (ly, lx) = (y - y_low as f32, x - x_low as f32);
    let (hy, hx) = (1.0 - ly, 1.0 - lx);
    Sample {
        pos: [
            y_low * width + x_low,
            y_low * width + x_high,
            y_high * width + x_low,
            y_high * width + x_high,
        ],
        w: [hy * hx, hy * lx, ly * hx, ly * lx],
    }
}

/// Accumulate one box into `out` ([c, ph, pw]) with the widest vectors the CPU has. The instruction set
/// only changes the vector width: each channel's sum keeps its order and no multiply-add is fused
/// (Rust never contracts), so every path gives the same bits. `LANES` channels are pooled per pass, as
/// many as keep the accumulators in registers (8 AVX-512, 8 AVX or 8 SSE registers' worth).
fn pool_box(plan: &BoxPlan, tokens: &[f32], c: usize, out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F, checked just above.
            return unsafe { pool_box_avx512(plan, tokens, c, out) };
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            return unsafe { pool_box_avx2(plan, tokens, c, out) };
        }
    }
    pool_box_generic::<32>(plan, tokens, c, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn pool_box_avx512(plan: &BoxPlan, tokens: &[f32], c: usize, out: &mut [f32]) {
    pool_box_generic::<128>(plan, tokens, c, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn pool_box_avx2(plan: &BoxPlan, tokens: &[f32], c: usize, out: &mut [f32]) {
    pool_box_generic::<64>(plan, tokens, c, out)
}

#[inline(always)]
fn pool_box_generic<const LANES: usize>(plan: &BoxPlan, tokens: &[f32], c: usize, out: &mut [f32]) {
    // Channel blocks outermost: a block of every token row the box touches stays in L1 while all bins
    // sample it. Each block is pooled bin-major into `scratch` ([bins, N], whole-vector stores and
    // divisions), then transposed into its contiguous run of the [c, ph, pw] output. Blocks of LANES
    // channels, then 8, then 1 cover any channel count with register-sized accumulators.
    let mut scratch = vec![0f32; (out.len() / c) * LANES];
    let c0 = pool_blocks::<LANES>(plan, tokens, c, 0, &mut scratch, out);
    let c0 = pool_blocks::<8>(plan, tokens, c, c0, &mut scratch, out);
    pool_blocks::<1>(plan, tokens, c, c0, &mut scratch, out);
}

/// Pool whole blocks of N channels from channel `c0` on; returns the first channel left over.
#[inline(always)]
fn pool_blocks<const N: usize>(
    plan: &BoxPlan,
    tokens: &[f32],
    c: usize,
    mut c0: usize,
    scratch: &mut [f32],
    out: &mut [f32],
) -> usize {
    let bins = out.len() / c;
    while c0 + N <= c {
        pool_block::<N>(
            plan,
            tokens,
            c,
            c0,
            scratch,
            &mut out[c0 * bins..(c0 + N) * bins],
        );
        c0 += N;
    }
    c0
}

/// Channels c0..c0+N of every bin of one box into `out` ([N, bins]).
#[inline(always)]
fn pool_block<const N: usize>(
    plan: &BoxPlan,
    tokens: &[f32],
    c: usize,
    c0: usize,
    scratch: &mut [f32],
    out: &mut [f32],
) {
    let bins = out.len() / N;
    let row = |p: usize| -> &[f32; N] {
        let start = p * c + c0;
        tokens[start..start + N]
            .try_into()
            .expect("a slice of N channels")
    };
    let pooled = &mut scratch[..bins * N];
    for (bin, dst) in pooled.chunks_exact_mut(N).enumerate() {
        let mut acc = [0f32; N];
        for sample in &plan.samples[bin * plan.samples_per_bin..(bin + 1) * plan.samples_per_bin] {
            let [p1, p2, p3, p4] = sample.pos;
            let [w1, w2, w3, w4] = sample.w;
            let (f1, f2, f3, f4) = (row(p1), row(p2), row(p3), row(p4));
            for i in 0..N {
                // torchvision: output_val += w1*f1 + w2*f2 + w3*f3 + w4*f4, evaluated left to right.
                acc[i] += ((w1 * f1[i] + w2 * f2[i]) + w3 * f3[i]) + w4 * f4[i];
            }
        }
        match plan.count_reciprocal {
            Some(r) => dst.iter_mut().zip(acc).for_each(|(d, a)| *d = a * r),
            None => dst
                .iter_mut()
                .zip(acc)
                .for_each(|(d, a)| *d = a / plan.count),
        }
    }
    for (i, channel) in out.chunks_exact_mut(bins).enumerate() {
        for (o, bin) in channel.iter_mut().zip(pooled.chunks_exact(N)) {
            *o = bin[i];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{arr2, Array2};

    fn grid_tokens(h: usize, w: usize, c: usize) -> Array2<f32> {
        // token (y, x), channel ch = 100*ch + 10*y + x: bilinear in (y, x), so exact at any point
        Array2::from_shape_fn((h * w, c), |(p, ch)| {
            (100 * ch + 10 * (p / w) + p % w) as f32
        })
    }

    #[test]
    fn centre_of_a_bin_interpolates_a_linear_grid_exactly() {
        let tokens = grid_tokens(4, 5, 2);
        let op = RoiAlign::new((1, 1), 1.0, 1, false).unwrap();
        let boxes = arr2(&[[1.0f32, 1.0, 3.0, 3.0]]); // one sample at (y, x) = (2, 2)
        let mut out = vec![0f32; 2];
        op.run(tokens.view(), (4, 5), boxes.view(), &mut out)
            .unwrap();
        assert_eq!(out, [22.0, 122.0]);
    }

    #[test]
    fn box_outside_the_grid_pools_zeros_and_zero_sized_aligned_box_is_empty() {
        let tokens = grid_tokens(3, 3, 1);
        let far = arr2(&[[50.0f32, 50.0, 60.0, 60.0]]);
        let mut out = vec![1f32; 4];
        RoiAlign::new((2, 2), 1.0, 2, false)
            .unwrap()
            .run(tokens.view(), (3, 3), far.view(), &mut out)
            .unwrap();
        assert_eq!(out, [0.0; 4]);
        let point = arr2(&[[1.0f32, 1.0, 1.0, 1.0]]);
        RoiAlign::new((2, 2), 1.0, -1, true)
            .unwrap()
            .run(tokens.view(), (3, 3), point.view(), &mut out)
            .unwrap();
        assert_eq!(out, [0.0; 4]); // adaptive grid of a zero-sized box has no samples
    }

    #[test]
    fn token_major_layout_is_read_without_transpose() {
        let tokens = grid_tokens(2, 2, 3);
        let t = tokens.t().as_standard_layout().into_owned(); // [c, p] in C order; its transpose is strided
        let strided = t.t();
        assert!(strided.as_slice().is_none());
        let boxes = arr2(&[[0.0f32, 0.0, 2.0, 2.0], [0.5, 0.0, 1.5, 1.0]]);
        let op = RoiAlign::new((2, 2), 1.0, -1, false).unwrap();
        let (mut a, mut b) = (vec![0f32; 24], vec![0f32; 24]);
        op.run(tokens.view(), (2, 2), boxes.view(), &mut a).unwrap();
        op.run(strided, (2, 2), boxes.view(), &mut b).unwrap();
        assert_eq!(a, b);
    }

    #[test]
    fn every_vector_width_gives_the_same_bits() {
        // 300 channels exercise the wide, 8-wide and 1-wide passes; weights are irrational-ish.
        let (h, w, c) = (5, 7, 300);
        let tokens: Vec<f32> = (0..h * w * c)
            .map(|i| ((i * 7919) % 1000) as f32 / 37.0 - 13.0)
            .collect();
        let op = RoiAlign::new((3, 2), 0.7, -1, true).unwrap();
        let plan = op.plan_box(0, [0.3, -1.2, 8.9, 5.1], (h, w)).unwrap();
        let mut reference = vec![0f32; c * 6];
        pool_box_generic::<1>(&plan, &tokens, c, &mut reference);
        let mut out = vec![0f32; c * 6];
        pool_box_generic::<32>(&plan, &tokens, c, &mut out);
        assert_eq!(out, reference);
        pool_box(&plan, &tokens, c, &mut out); // whatever this CPU dispatches to
        assert_eq!(out, reference);
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 is present, checked just above.
            unsafe { pool_box_avx2(&plan, &tokens, c, &mut out) };
            assert_eq!(out, reference);
        }
    }

    #[test]
    fn bad_arguments_are_named() {
        let tokens = grid_tokens(2, 2, 1);
        let op = RoiAlign::new((2, 2), 1.0, -1, false).unwrap();
        let e = |r: Result<()>| r.unwrap_err().to_string();
        let boxes = arr2(&[[0.0f32, 0.0, 1.0, 1.0]]);
        assert!(
            e(op.run(tokens.view(), (3, 2), boxes.view(), &mut [0.0; 4]))
                .starts_with("grid: got (3, 2)")
        );
        let nan = arr2(&[[0.0f32, f32::NAN, 1.0, 1.0]]);
        assert!(e(op.run(tokens.view(), (2, 2), nan.view(), &mut [0.0; 4]))
            .starts_with("boxes[0]: got y1 = NaN"));
        let three = arr2(&[[0.0f32, 0.0, 1.0]]);
        assert!(
            e(op.run(tokens.view(), (2, 2), three.view(), &mut [0.0; 4]))
                .starts_with("boxes: got shape (1, 3)")
        );
        assert!(
            e(op.run(tokens.view(), (2, 2), boxes.view(), &mut [0.0; 3]))
                .starts_with("out: got 3 elements")
        );
        let huge = arr2(&[[0.0f32, 0.0, 1e9, 1e9]]);
        assert!(
            e(op.run(tokens.view(), (2, 2), huge.view(), &mut [0.0; 4])).starts_with("boxes[0]:")
        );
        assert!(RoiAlign::new((0, 2), 1.0, -1, false)
            .unwrap_err()
            .to_string()
            .starts_with("output_size:"));
        assert!(RoiAlign::new((2, 2), 0.0, -1, false)
            .unwrap_err()
            .to_string()
            .starts_with("spatial_scale:"));
        assert!(RoiAlign::new((2, 2), 1e300, -1, false)
            .unwrap_err()
            .to_string()
            .starts_with("spatial_scale:"));
    }
}
