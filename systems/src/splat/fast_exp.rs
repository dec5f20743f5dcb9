//! The exponential of the rasterizer's inner loops.
//!
//! `f32::exp` calls libm, which the compiler cannot vectorize; the tile kernels evaluate one Gaussian over a
//! 16-pixel row at a time, so an exp made of plain arithmetic lets the whole row run in SIMD lanes. Forward,
//! backward and the reference renderer all use this function, so they agree bit for bit.

use super::lanes::{LaneInt, Lanes};

const LOG2_E: f32 = std::f32::consts::LOG2_E;
// ln 2 split in a high part exact in f32 and a low remainder (Cody–Waite), so that x − k·ln2 is exact enough.
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
// Adding then subtracting 1.5·2²³ rounds an f32 of magnitude < 2²² to the nearest integer with plain adds
// (vectorizable, unlike `round`, under the baseline x86-64 target).
const ROUND_MAGIC: f32 = 12_582_912.0;
// Degree-5 minimax polynomial of (e^r − 1 − r)/r² on |r| ≤ ln2/2 (the classic Cephes expf coefficients,
// highest degree first; the last is 0.5 in f32).
const POLY: [f32; 6] = [1.987_569_2e-4, 1.398_2e-3, 8.333_452e-3, 4.166_579_6e-2, 1.666_666_5e-1, 0.5];

/// e^x = e^r · 2^k with k = round(x / ln2) and |r| ≤ ln2/2, for x in [−87, 88], where 2^k is a normal
/// float. The shared core of the scalar functions, and what each lane of [`exp_nonpositive_lanes`] computes.
#[inline(always)]
fn exp_in_range(x: f32) -> f32 {
    let k = (x * LOG2_E + ROUND_MAGIC) - ROUND_MAGIC;
    let r = x - k * LN2_HI - k * LN2_LO;
    let mut p = POLY[0];
    for c in &POLY[1..] {
        p = p * r + c;
    }
    let er = p * (r * r) + r + 1.0;
    er * f32::from_bits(((k as i32 + 127) as u32) << 23)
}

/// e^x for x ≤ 0, relative error below 3e-7 down to x = −87; inputs below −87 (and NaN) return 0 —
/// the rasterizer only asks for exp of non-positive powers, and anything under e^−87 is far below alpha_min.
#[inline(always)]
pub fn exp_nonpositive(x: f32) -> f32 {
    // NaN compares false and becomes −87, then the final select gives 0 for it as for the underflow range.
    let in_range = x >= -87.0;
    let x = if in_range { x.min(0.0) } else { -87.0 };
    let e = exp_in_range(x);
    if in_range { e } else { 0.0 }
}

/// e^x for any x, with the same polynomial: relative error below 3e-7 on [−87, 88]; 0 below −87, +∞ above 88
/// (e^88 ≈ 1.7e38 is the last power of e below f32::MAX; a Gaussian that large is culled anyway), NaN for NaN.
/// For the per-Gaussian exponentials of the projection, where libm's `expf` was a fifth of the cost.
#[inline]
pub fn exp_fast(x: f32) -> f32 {
    if x.is_nan() {
        return x;
    }
    if x > 88.0 {
        return f32::INFINITY;
    }
    if x < -87.0 {
        return 0.0;
    }
    exp_in_range(x)
}

/// [`exp_nonpositive`] on a vector: the same operations in the same order, so each lane is bit-identical to
/// the scalar function.
#[inline(always)]
pub fn exp_nonpositive_lanes<L: Lanes>(x: L) -> L {
    let in_range = x.ge(L::splat(-87.0));
    let x = L::select(in_range, x.min(L::splat(0.0)), L::splat(-87.0));
    let magic = L::splat(ROUND_MAGIC);
    let k = (x * L::splat(LOG2_E) + magic) - magic;
    let r = x - k * L::splat(LN2_HI) - k * L::splat(LN2_LO);
    let mut p = L::splat(POLY[0]);
    for &c in &POLY[1..] {
        p = p * r + L::splat(c);
    }
    let er = p * (r * r) + r + L::splat(1.0);
    let two_k = k.to_int().add(<L::Int as LaneInt>::splat(127)).shl23().bits_as_float();
    L::select(in_range, er * two_k, L::splat(0.0))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::splat::lanes::{LaneKernel, SimdLevel};

    struct ExpCheck;
    impl LaneKernel for ExpCheck {
        type Output = ();
        fn run<L: Lanes>(self) {
            let n = L::N;
            let mut x = -90.0f32;
            let mut buf = vec![0.0f32; n];
            let mut out = vec![0.0f32; n];
            while x <= 1.0 {
                for (i, b) in buf.iter_mut().enumerate() {
                    *b = [x, x * 0.37, -x.abs() * 0.011, x - 0.123][i % 4] - (i / 4) as f32 * 0.71;
                }
                exp_nonpositive_lanes(L::load(&buf)).store(&mut out);
                for i in 0..n {
                    assert_eq!(out[i].to_bits(), exp_nonpositive(buf[i]).to_bits(), "x = {}", buf[i]);
                }
                x += 0.0131;
            }
            let special: Vec<f32> = (0..n).map(|i| [f32::NAN, f32::NEG_INFINITY, -0.0, 0.0][i % 4]).collect();
            exp_nonpositive_lanes(L::load(&special)).store(&mut out);
            assert!(out.chunks(4).all(|c| c == [0.0, 0.0, 1.0, 1.0]));
        }
    }

    #[test]
    fn every_lane_width_is_bit_identical_to_the_scalar_function() {
        for level in SimdLevel::available() {
            level.dispatch(ExpCheck);
        }
    }

    #[test]
    fn matches_std_exp_over_the_range_used() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x <= 0.0 {
            let exact = (x as f64).exp();
            let rel = ((exp_nonpositive(x) as f64 - exact) / exact).abs();
            worst = worst.max(rel);
            x += 0.000_37;
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
    }

    #[test]
    fn general_exp_matches_std_over_both_signs() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x <= 88.0 {
            let exact = (x as f64).exp();
            worst = worst.max(((exp_fast(x) as f64 - exact) / exact).abs());
            x += 0.000_61;
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert_eq!(exp_fast(89.0), f32::INFINITY);
        assert_eq!(exp_fast(-88.0), 0.0);
        assert!(exp_fast(f32::NAN).is_nan());
        assert_eq!(exp_fast(0.0), 1.0);
    }

    #[test]
    fn out_of_range_and_nan_give_zero_or_one() {
        assert_eq!(exp_nonpositive(-100.0), 0.0);
        assert_eq!(exp_nonpositive(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp_nonpositive(f32::NAN), 0.0);
        // Positive inputs are clamped to 0 (the rasterizer's powers are never positive).
        assert_eq!(exp_nonpositive(3.0), 1.0);
    }
}
