//! DCT-domain scaled decoding of sequential (baseline or extended, 8-bit) JPEGs with one scan:
//! grayscale, or three components (YCbCr or RGB) with sampling factors that divide the largest by 1, 2
//! or 4, which covers 4:4:4, 4:2:2, 4:2:0 and 4:4:0.
//!
//! At scale 1/s every 8x8 luma block becomes k = 8/s pixels a side through the reduced IDCT, so the
//! full-size image is never formed. A subsampled chroma block is reduced less, to k times its subsampling
//! ratio per axis, which lands it on the luma grid with no upsampling step (libjpeg-turbo does the same
//! for 4:2:0, and upsamples 4:2:2 chroma with a triangle filter). The output is ceil(W/s) x ceil(H/s)
//! RGB, libjpeg's scaled size. Other frames (progressive, CMYK, several scans, or chroma that would need
//! more than 8 pixels a block: 4:1:1 at 1/2) return `None` from `Plan::new` and take the full-size path.

use super::huffman::{BitReader, HuffmanTable};
use super::idct::reduce_block;
use super::survey::{Coding, Survey};
use crate::error::{CoreError, Result};

/// Natural (row-major) index of the k-th coefficient in zig-zag order.
const ZIGZAG: [usize; 64] = [
    0, 1, 8, 16, 9, 2, 3, 10, 17, 24, 32, 25, 18, 11, 4, 5, 12, 19, 26, 33, 40, 48, 41, 34, 27, 20,
    13, 6, 7, 14, 21, 28, 35, 42, 49, 56, 57, 50, 43, 36, 29, 22, 15, 23, 30, 37, 44, 51, 58, 59,
    52, 45, 38, 31, 39, 46, 53, 60, 61, 54, 47, 55, 62, 63,
];

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Color {
    Gray,
    YCbCr,
    Rgb,
}

struct Channel {
    blocks_x: usize,   // blocks across one MCU
    blocks_y: usize,   // blocks down one MCU
    k: (usize, usize), // output pixels per block, (x, y)
    quant: [f32; 64],  // zig-zag order
    dc: HuffmanTable,
    ac: HuffmanTable,
}

/// How one frame decodes at one scale.
pub(crate) struct Plan {
    pub height: usize, // output, pixels
    pub width: usize,
    mcus: (usize, usize),     // (across, down)
    mcu_size: (usize, usize), // output pixels of one MCU, (x, y)
    restart_interval: usize,
    color: Color,
    channels: Vec<Channel>,
}

impl Plan {
    /// The plan for decoding at 1/`scale` (2, 4 or 8), or None when the frame needs the full-size decoder.
    pub fn new(survey: &Survey, scale: usize) -> Option<Plan> {
        let frame = &survey.frame;
        let [scan] = survey.scans.as_slice() else {
            return None;
        };
        let count = frame.components.len();
        let sequential = matches!(frame.coding, Coding::Baseline | Coding::Extended);
        if !sequential
            || frame.precision != 8
            || !matches!(count, 1 | 3)
            || scan.components.len() != count
        {
            return None;
        }
        let k = 8 / scale;
        // A lone component is coded block by block whatever its sampling factors say.
        let (h_max, v_max) = if count == 1 {
            (1, 1)
        } else {
            (frame.h_max, frame.v_max)
        };
        let tables = &survey.first_scan_tables;
        let mut channels = Vec::with_capacity(count);
        for sc in &scan.components {
            let comp = &frame.components[sc.index];
            let (h, v) = if count == 1 { (1, 1) } else { (comp.h, comp.v) };
            let (kx, ky) = (k * h_max / h, k * v_max / v);
            let exact = h_max % h == 0 && v_max % v == 0;
            if !exact || !kx.is_power_of_two() || !ky.is_power_of_two() || kx > 8 || ky > 8 {
                return None;
            }
            let quant = tables.quant[comp.quant]?.map(f32::from);
            let dc = HuffmanTable::new(tables.dc[sc.dc_table].as_ref()?).ok()?;
            let ac = HuffmanTable::new(tables.ac[sc.ac_table].as_ref()?).ok()?;
            channels.push(Channel {
                blocks_x: h,
                blocks_y: v,
                k: (kx, ky),
                quant,
                dc,
                ac,
            });
        }
        let color = match (count, survey.adobe_transform) {
            (1, _) => Color::Gray,
            (_, Some(0)) => Color::Rgb,
            (_, None) if frame.components.iter().map(|c| c.id).eq(*b"RGB") => Color::Rgb,
            _ => Color::YCbCr,
        };
        Some(Plan {
            height: frame.height.div_ceil(scale),
            width: frame.width.div_ceil(scale),
            mcus: (
                frame.width.div_ceil(8 * h_max),
                frame.height.div_ceil(8 * v_max),
            ),
            mcu_size: (k * h_max, k * v_max),
            restart_interval: scan.restart_interval,
            color,
            channels,
        })
    }
}

/// Decode `data` as `plan` says into `out` (resized to H·W·3 RGB); returns (H, W).
pub(crate) fn decode(
    arg: &str,
    data: &[u8],
    survey: &Survey,
    plan: &Plan,
    out: &mut Vec<u8>,
) -> Result<(usize, usize)> {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("bmi2") {
        // SAFETY: the CPU has the features `decode_avx2` is compiled for.
        return unsafe { decode_avx2(arg, data, survey, plan, out) };
    }
    decode_portable(arg, data, survey, plan, out)
}

/// `decode_portable` compiled for AVX2 (8-lane IDCT passes) and BMI2 (cheaper bit-reader shifts).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,bmi1,bmi2")]
fn decode_avx2(
    arg: &str,
    data: &[u8],
    survey: &Survey,
    plan: &Plan,
    out: &mut Vec<u8>,
) -> Result<(usize, usize)> {
    decode_portable(arg, data, survey, plan, out)
}

#[inline(always)]
fn decode_portable(
    arg: &str,
    data: &[u8],
    survey: &Survey,
    plan: &Plan,
    out: &mut Vec<u8>,
) -> Result<(usize, usize)> {
    let corrupt = |message: String| CoreError::decode(arg, message);
    let scan = &survey.scans[0];
    let mut reader = BitReader::new(&data[scan.data.clone()]);
    let (mcus_x, mcus_y) = plan.mcus;
    let plane_width = mcus_x * plan.mcu_size.0;
    let plane_len = plane_width * plan.mcu_size.1;
    // One MCU row of each channel, on the output grid.
    let mut planes = vec![0u8; plane_len * plan.channels.len()];
    out.resize(plan.height * plan.width * 3, 0);
    let mut predictions = [0i32; 3];
    let mut coef = [0f32; 64];
    let mut next_restart = 0u8;
    for my in 0..mcus_y {
        for mx in 0..mcus_x {
            let mcu = my * mcus_x + mx;
            if plan.restart_interval > 0 && mcu > 0 && mcu % plan.restart_interval == 0 {
                reader.restart(next_restart).map_err(corrupt)?;
                next_restart = (next_restart + 1) & 7;
                predictions = [0; 3];
            }
            for (c, channel) in plan.channels.iter().enumerate() {
                let plane = &mut planes[c * plane_len..(c + 1) * plane_len];
                for by in 0..channel.blocks_y {
                    for bx in 0..channel.blocks_x {
                        let masks =
                            decode_block(&mut reader, channel, &mut predictions[c], &mut coef)
                                .map_err(|e| corrupt(e.into()))?;
                        let x0 = (mx * channel.blocks_x + bx) * channel.k.0;
                        let y0 = by * channel.k.1;
                        reduce_block(
                            &coef,
                            masks,
                            channel.k,
                            &mut plane[y0 * plane_width + x0..],
                            plane_width,
                        );
                    }
                }
            }
        }
        let first_row = my * plan.mcu_size.1;
        let rows = plan.mcu_size.1.min(plan.height.saturating_sub(first_row));
        for r in 0..rows {
            let line =
                &mut out[(first_row + r) * plan.width * 3..(first_row + r + 1) * plan.width * 3];
            let at = |c: usize| &planes[c * plane_len + r * plane_width..][..plan.width];
            match plan.color {
                Color::Gray => gray_to_rgb(at(0), line),
                Color::YCbCr => ycbcr_to_rgb([at(0), at(1), at(2)], line),
                Color::Rgb => interleave([at(0), at(1), at(2)], line),
            }
        }
    }
    reader.finish_interval().map_err(|e| corrupt(e.into()))?;
    Ok((plan.height, plan.width))
}

/// One block's Huffman-coded coefficients, dequantised into `coef` (natural order); returns the masks of
/// the rows and of the columns that hold a non-zero coefficient.
#[inline(always)]
fn decode_block(
    reader: &mut BitReader<'_>,
    channel: &Channel,
    prediction: &mut i32,
    coef: &mut [f32; 64],
) -> std::result::Result<(u8, u8), &'static str> {
    *coef = [0.0; 64];
    reader.refill()?;
    let size = reader.symbol(&channel.dc)?;
    if size > 16 {
        return Err("a DC difference of more than 16 bits (corrupt data)");
    }
    *prediction = prediction.wrapping_add(reader.value(u32::from(size)));
    coef[0] = *prediction as f32 * channel.quant[0];
    let (mut rows, mut columns) = (1u8, 1u8);
    let mut k = 1;
    while k < 64 {
        if reader.bits() < 32 {
            reader.refill()?;
        }
        let (run, value) = match reader.fast_coefficient(&channel.ac) {
            Some(coefficient) => coefficient,
            None => {
                let symbol = reader.symbol(&channel.ac)?;
                let (run, size) = (usize::from(symbol >> 4), u32::from(symbol & 15));
                if size == 0 {
                    if run != 15 {
                        break; // end of block
                    }
                    k += 16; // sixteen zeros
                    continue;
                }
                (run, reader.value(size))
            }
        };
        k += run;
        if k > 63 {
            return Err("a coefficient run past the end of its block (corrupt data)");
        }
        let natural = ZIGZAG[k];
        coef[natural] = value as f32 * channel.quant[k];
        rows |= 1 << (natural >> 3);
        columns |= 1 << (natural & 7);
        k += 1;
    }
    Ok((rows, columns))
}

fn gray_to_rgb(luma: &[u8], line: &mut [u8]) {
    for (px, &y) in line.chunks_exact_mut(3).zip(luma) {
        px.fill(y);
    }
}

fn interleave([r, g, b]: [&[u8]; 3], line: &mut [u8]) {
    for (((px, &r), &g), &b) in line.chunks_exact_mut(3).zip(r).zip(g).zip(b) {
        px.copy_from_slice(&[r, g, b]);
    }
}

/// JFIF YCbCr -> RGB with libjpeg's 16-bit fixed-point constants and rounding.
#[inline(always)]
fn ycbcr_to_rgb([y, cb, cr]: [&[u8]; 3], line: &mut [u8]) {
    const HALF: i32 = 1 << 15;
    for (((px, &y), &cb), &cr) in line.chunks_exact_mut(3).zip(y).zip(cb).zip(cr) {
        let (y, cb, cr) = (i32::from(y), i32::from(cb) - 128, i32::from(cr) - 128);
        let r = y + ((91881 * cr + HALF) >> 16); // 1.40200
        let g = y + ((-22554 * cb - 46802 * cr + HALF) >> 16); // 0.34414, 0.71414
        let b = y + ((116130 * cb + HALF) >> 16); // 1.77200
        px.copy_from_slice(&[clamp(r), clamp(g), clamp(b)]);
    }
}

#[inline]
fn clamp(v: i32) -> u8 {
    v.clamp(0, 255) as u8
}
