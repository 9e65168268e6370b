//! Reduced inverse DCT: an 8x8 block of coefficients straight to kx x ky pixels (k = 1, 2, 4 or 8 per axis).
//!
//! Each output pixel is the exact mean of the 8/k x 8/k full-size pixels it stands for: the 1-D kernel is
//! the 8-point IDCT basis averaged over each group of 8/k samples, applied to columns then rows. That is
//! what libjpeg's reduced IDCTs compute (jidctred.c: "the averages of adjacent outputs"), so a scaled
//! decode matches libjpeg-turbo's `scale_denom` output up to rounding. Arithmetic is f32: the values
//! stay far inside its 24-bit mantissa, and hostile coefficients cannot overflow it.

use std::sync::OnceLock;

/// The 1-D kernels of the k-point reductions, k = 1, 2, 4, 8 (index log2 k).
struct Kernels {
    by_output: [[[f32; 8]; 8]; 4], // [level][n][u]: weight of coefficient u in output sample n
    by_coef: [[[f32; 8]; 8]; 4],   // [level][u][n]: the same, transposed
}

fn kernels() -> &'static Kernels {
    static KERNELS: OnceLock<Kernels> = OnceLock::new();
    KERNELS.get_or_init(|| {
        let mut by_output = [[[0f32; 8]; 8]; 4];
        let mut by_coef = [[[0f32; 8]; 8]; 4];
        for level in 0..4 {
            let k = 1 << level;
            let group = 8 / k;
            for n in 0..k {
                for u in 0..8 {
                    let scale = if u == 0 { 0.5 / 2f64.sqrt() } else { 0.5 };
                    let sum: f64 = (n * group..(n + 1) * group)
                        .map(|m| {
                            ((2 * m + 1) as f64 * u as f64 * std::f64::consts::PI / 16.0).cos()
                        })
                        .sum();
                    // Frequencies that average out over each group (u = 4 for k = 4; 2, 4, 6 for k = 2)
                    // sum to rounding noise: make them exact zeros, which the passes skip (`CONTRIBUTING`).
                    let weight = if sum.abs() < 1e-9 {
                        0.0
                    } else {
                        (scale * sum / group as f64) as f32
                    };
                    by_output[level][n][u] = weight;
                    by_coef[level][u][n] = weight;
                }
            }
        }
        Kernels { by_output, by_coef }
    })
}

/// CONTRIBUTING[log2 k]: bit u set when coefficient row / column u reaches a k-point output at all.
const CONTRIBUTING: [u8; 4] = [0b0000_0001, 0b1010_1011, 0b1110_1111, 0b1111_1111];

/// Dequantised coefficients `coef` (natural order) -> `ky` rows of `kx` pixels at `out[y * stride + x]`,
/// level-shifted and clamped to 0..=255. `rows` / `columns`: bit v set when row / column v of `coef`
/// holds a non-zero value (bit 0 always), so that the passes skip the empty ones.
#[inline(always)]
pub(crate) fn reduce_block(
    coef: &[f32; 64],
    (rows, columns): (u8, u8),
    (kx, ky): (usize, usize),
    out: &mut [u8],
    stride: usize,
) {
    macro_rules! dispatch {
        ($(($x:literal, $y:literal)),*) => {
            match (kx, ky) {
                $(($x, $y) => reduce::<$x, $y>(coef, rows, columns, out, stride),)*
                _ => unreachable!("reduced IDCT sizes are 1, 2, 4 or 8 per axis"),
            }
        };
    }
    dispatch!(
        (1, 1),
        (1, 2),
        (1, 4),
        (1, 8),
        (2, 1),
        (2, 2),
        (2, 4),
        (2, 8),
        (4, 1),
        (4, 2),
        (4, 4),
        (4, 8),
        (8, 1),
        (8, 2),
        (8, 4),
        (8, 8)
    );
}

#[inline(always)]
fn reduce<const KX: usize, const KY: usize>(
    coef: &[f32; 64],
    rows: u8,
    columns: u8,
    out: &mut [u8],
    stride: usize,
) {
    let rows = rows & CONTRIBUTING[KY.trailing_zeros() as usize];
    let columns = columns & CONTRIBUTING[KX.trailing_zeros() as usize];
    if rows <= 1 && columns <= 1 {
        // DC only: a flat block at the mean, C0 / 8.
        let level = to_level(coef[0] / 8.0);
        for y in 0..KY {
            out[y * stride..y * stride + KX].fill(level);
        }
        return;
    }
    let kernels = kernels();
    let kern_y = &kernels.by_output[KY.trailing_zeros() as usize];
    let kern_x = &kernels.by_coef[KX.trailing_zeros() as usize];
    // Vertical pass over the non-empty rows: partial[y][u] = sum over v of kern_y[y][v] * coef[v][u].
    let mut partial = [[0f32; 8]; KY];
    for v in set_bits(rows) {
        let row: &[f32] = &coef[v * 8..v * 8 + 8];
        for (acc, weights) in partial.iter_mut().zip(kern_y) {
            let weight = weights[v];
            for (a, &c) in acc.iter_mut().zip(row) {
                *a += weight * c;
            }
        }
    }
    // Horizontal pass over the non-empty columns, written as sums of kernel rows so that it vectorises.
    for (y, acc) in partial.iter().enumerate() {
        let mut line = [0f32; KX];
        for u in set_bits(columns) {
            let value = acc[u];
            for (l, &w) in line.iter_mut().zip(&kern_x[u][..KX]) {
                *l += value * w;
            }
        }
        for (pixel, &sample) in out[y * stride..y * stride + KX].iter_mut().zip(&line) {
            *pixel = to_level(sample);
        }
    }
}

/// Indices of the set bits of `mask`, lowest first.
fn set_bits(mut mask: u8) -> impl Iterator<Item = usize> {
    std::iter::from_fn(move || {
        (mask != 0).then(|| {
            let bit = mask.trailing_zeros() as usize;
            mask &= mask - 1;
            bit
        })
    })
}

#[inline(always)]
#[allow(clippy::manual_clamp)] // `clamp` keeps a NaN, which the unchecked cast below must never see
fn to_level(sample: f32) -> u8 {
    // `max` and `min` return the other operand for a NaN, so the value is a number in 0..=255 and the cast
    // needs none of `as`'s saturation checks (the hottest line of a scaled decode with them).
    let level = (sample + 128.5).max(0.0).min(255.0);
    // SAFETY: `level` is finite and within u8's range (above).
    unsafe { level.to_int_unchecked::<u8>() }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The full 8x8 IDCT of `coef` by definition, in f64.
    fn full_idct(coef: &[f32; 64]) -> [[f64; 8]; 8] {
        let c = |u: usize| if u == 0 { 0.5f64.sqrt() } else { 1.0 };
        let mut out = [[0f64; 8]; 8];
        for (y, row) in out.iter_mut().enumerate() {
            for (x, px) in row.iter_mut().enumerate() {
                let mut s = 0.0;
                for v in 0..8 {
                    for u in 0..8 {
                        s += c(u)
                            * c(v)
                            * coef[v * 8 + u] as f64
                            * ((2 * x + 1) as f64 * u as f64 * std::f64::consts::PI / 16.0).cos()
                            * ((2 * y + 1) as f64 * v as f64 * std::f64::consts::PI / 16.0).cos();
                    }
                }
                *px = s / 4.0 + 128.0;
            }
        }
        out
    }

    #[test]
    fn levels_round_half_up_and_saturate() {
        let cases = [
            (-0.6, 127),
            (-0.5, 128),
            (0.49, 128),
            (126.5, 255),
            (-128.6, 0),
            (1e30, 255),
        ];
        for (sample, level) in cases {
            assert_eq!(to_level(sample), level, "{sample}");
        }
        assert_eq!(to_level(f32::NAN), 0);
        assert_eq!(to_level(f32::NEG_INFINITY), 0);
        assert_eq!(to_level(f32::INFINITY), 255);
    }

    #[test]
    fn reduced_outputs_are_means_of_the_full_idct() {
        let mut coef = [0f32; 64];
        for (i, c) in coef.iter_mut().enumerate() {
            *c = ((i * 37 % 23) as f32 - 11.0) * (64.0 - i as f32) / 8.0; // busy but in range
        }
        let full = full_idct(&coef);
        for (kx, ky) in [(8, 8), (4, 4), (2, 2), (1, 1), (8, 4), (4, 2)] {
            let mut out = [0u8; 64];
            reduce_block(&coef, (0xFF, 0xFF), (kx, ky), &mut out, 8);
            let (gx, gy) = (8 / kx, 8 / ky);
            for y in 0..ky {
                for x in 0..kx {
                    let mean: f64 = (0..gy)
                        .flat_map(|dy| (0..gx).map(move |dx| (dy, dx)))
                        .map(|(dy, dx)| full[y * gy + dy][x * gx + dx])
                        .sum::<f64>()
                        / (gx * gy) as f64;
                    let want = mean.round().clamp(0.0, 255.0);
                    assert!(
                        (out[y * 8 + x] as f64 - want).abs() <= 1.0,
                        "{kx}x{ky} at ({y}, {x})"
                    );
                }
            }
        }
        let mut flat = [0f32; 64];
        flat[0] = 80.0; // mean level 128 + 80 / 8 = 138
        let mut out = [0u8; 4];
        reduce_block(&flat, (1, 1), (2, 2), &mut out, 2);
        assert_eq!(out, [138; 4]);
    }
}
