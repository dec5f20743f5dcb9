//! SIMD lanes for the tile kernels, and the choice of instruction set.
//!
//! The compiler does not vectorize the blend loops on its own (their short fixed trip counts are unrolled
//! first, and the selects and mixed integer lanes defeat the SLP vectorizer), so the kernels are generic over
//! [`Lanes`]: 4 lanes of SSE2 (the x86-64 baseline), 8 of AVX2 or 16 of AVX-512F (detected at run time), or 4
//! plain array lanes on other architectures. Every operation is the IEEE operation of the scalar code, lane
//! by lane and in the same order, without FMA, so every width computes bit-identical images and gradients.
//!
//! The wide implementations are only sound inside functions compiled with their target feature, after
//! detection; [`SimdLevel`] is the only way the kernels are entered.

use std::ops::{Add, Div, Mul, Sub};

/// Pixel columns of a tile row; the kernels hold `TILE_COLUMNS / N` vectors per row.
pub const TILE_COLUMNS: usize = 16;

/// A vector of `N` f32.
pub trait Lanes: Copy + Add<Output = Self> + Sub<Output = Self> + Mul<Output = Self> + Div<Output = Self> {
    const N: usize;
    type Mask: LaneMask;
    type Int: LaneInt<Mask = Self::Mask, Float = Self>;
    fn splat(v: f32) -> Self;
    /// The first `N` values of `s` (`s.len() ≥ N`).
    fn load(s: &[f32]) -> Self;
    fn store(self, s: &mut [f32]);
    /// `min` with SSE semantics: the second operand when either is NaN.
    fn min(self, o: Self) -> Self;
    fn le(self, o: Self) -> Self::Mask;
    fn lt(self, o: Self) -> Self::Mask;
    fn ge(self, o: Self) -> Self::Mask;
    fn gt(self, o: Self) -> Self::Mask;
    /// `m ? a : b` per lane.
    fn select(m: Self::Mask, a: Self, b: Self) -> Self;
    /// Truncation to i32 (exact for the integral values the exponential passes).
    fn to_int(self) -> Self::Int;
}

/// Lane-wise booleans.
pub trait LaneMask: Copy {
    fn and(self, o: Self) -> Self;
    /// `self & !o`.
    fn and_not(self, o: Self) -> Self;
    fn or(self, o: Self) -> Self;
    fn count(self) -> u32;
    fn any(self) -> bool;
}

/// A vector of `N` u32 (compared as signed: values stay below 2³¹).
pub trait LaneInt: Copy {
    type Mask: LaneMask;
    type Float;
    fn splat(v: u32) -> Self;
    fn load(s: &[u32]) -> Self;
    fn store(self, s: &mut [u32]);
    fn add(self, o: Self) -> Self;
    /// Shift left by 23: builds an f32 exponent field.
    fn shl23(self) -> Self;
    fn bits_as_float(self) -> Self::Float;
    fn lt(self, o: Self) -> Self::Mask;
    fn select(m: Self::Mask, a: Self, b: Self) -> Self;
    /// All bits set where the mask is true: for storing masks.
    fn from_mask(m: Self::Mask) -> Self;
    /// Non-zero lanes.
    fn to_mask(self) -> Self::Mask;
}

/// The instruction set the tile kernels run with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum SimdLevel {
    /// Four array lanes: what non-x86 targets get (and a reference for the others).
    Portable,
    /// Four lanes, always available on x86-64.
    Sse2,
    /// Eight lanes.
    Avx2,
    /// Sixteen lanes: one tile row per vector.
    Avx512,
}

impl SimdLevel {
    /// The widest level this machine runs, unless the environment variable `DGSG_SPLAT_SIMD`
    /// (`portable`, `sse2`, `avx2`, `avx512`) asks for a narrower one (for comparisons and benchmarks).
    pub fn detect() -> SimdLevel {
        static LEVEL: std::sync::OnceLock<SimdLevel> = std::sync::OnceLock::new();
        *LEVEL.get_or_init(|| {
            let best = SimdLevel::available().into_iter().max().unwrap_or(SimdLevel::Portable);
            match std::env::var("DGSG_SPLAT_SIMD").ok().as_deref() {
                Some("portable") => SimdLevel::Portable,
                Some("sse2") => best.min(SimdLevel::Sse2),
                Some("avx2") => best.min(SimdLevel::Avx2),
                _ => best,
            }
        })
    }

    /// Every level this machine can run.
    pub fn available() -> Vec<SimdLevel> {
        #[allow(unused_mut)]
        let mut levels = vec![SimdLevel::Portable];
        #[cfg(target_arch = "x86_64")]
        {
            levels.push(SimdLevel::Sse2);
            if std::arch::is_x86_feature_detected!("avx2") {
                levels.push(SimdLevel::Avx2);
            }
            if std::arch::is_x86_feature_detected!("avx512f") {
                levels.push(SimdLevel::Avx512);
            }
        }
        levels
    }

    /// Runs `kernel` with the lane type of this level, inside a function compiled for its instruction set.
    /// Falls back to the portable lanes where the level is not available (so a wrong level is slow, never
    /// unsound).
    #[inline(always)]
    pub fn dispatch<K: LaneKernel>(self, kernel: K) -> K::Output {
        #[cfg(target_arch = "x86_64")]
        {
            match self {
                SimdLevel::Avx512 if std::arch::is_x86_feature_detected!("avx512f") => {
                    // SAFETY: AVX-512F was detected on this machine.
                    return unsafe { x86::run_avx512(kernel) };
                }
                SimdLevel::Avx2 if std::arch::is_x86_feature_detected!("avx2") => {
                    // SAFETY: AVX2 was detected on this machine.
                    return unsafe { x86::run_avx2(kernel) };
                }
                SimdLevel::Sse2 | SimdLevel::Avx2 | SimdLevel::Avx512 => return kernel.run::<x86::F4>(),
                SimdLevel::Portable => {}
            }
        }
        kernel.run::<portable::P4>()
    }
}

/// A computation generic over the lane type, run through [`SimdLevel::dispatch`].
pub trait LaneKernel {
    type Output;
    fn run<L: Lanes>(self) -> Self::Output;
}

/// Left-to-right sum of per-column partial sums (the backward pass's reduction across a tile row): a fixed
/// order, so every lane width gives the same result.
#[inline(always)]
pub fn sum_columns(columns: &[f32]) -> f32 {
    let mut sum = 0.0f32;
    for &c in columns {
        sum += c;
    }
    sum
}

pub mod portable {
    //! Four lanes as arrays: the fallback, and the definition of what each lane computes.
    use super::*;

    #[derive(Clone, Copy)]
    pub struct P4([f32; 4]);
    #[derive(Clone, Copy)]
    pub struct PM4([bool; 4]);
    #[derive(Clone, Copy)]
    pub struct PU4([u32; 4]);

    macro_rules! binary {
        ($tr:ident, $f:ident, $op:tt) => {
            impl $tr for P4 {
                type Output = P4;
                #[inline(always)]
                fn $f(self, o: P4) -> P4 {
                    P4(std::array::from_fn(|i| self.0[i] $op o.0[i]))
                }
            }
        };
    }
    binary!(Add, add, +);
    binary!(Sub, sub, -);
    binary!(Mul, mul, *);
    binary!(Div, div, /);

    impl Lanes for P4 {
        const N: usize = 4;
        type Mask = PM4;
        type Int = PU4;
        #[inline(always)]
        fn splat(v: f32) -> Self {
            P4([v; 4])
        }
        #[inline(always)]
        fn load(s: &[f32]) -> Self {
            P4([s[0], s[1], s[2], s[3]])
        }
        #[inline(always)]
        fn store(self, s: &mut [f32]) {
            s[..4].copy_from_slice(&self.0)
        }
        #[inline(always)]
        fn min(self, o: Self) -> Self {
            P4(std::array::from_fn(|i| if self.0[i] < o.0[i] { self.0[i] } else { o.0[i] }))
        }
        #[inline(always)]
        fn le(self, o: Self) -> PM4 {
            PM4(std::array::from_fn(|i| self.0[i] <= o.0[i]))
        }
        #[inline(always)]
        fn lt(self, o: Self) -> PM4 {
            PM4(std::array::from_fn(|i| self.0[i] < o.0[i]))
        }
        #[inline(always)]
        fn ge(self, o: Self) -> PM4 {
            PM4(std::array::from_fn(|i| self.0[i] >= o.0[i]))
        }
        #[inline(always)]
        fn gt(self, o: Self) -> PM4 {
            PM4(std::array::from_fn(|i| self.0[i] > o.0[i]))
        }
        #[inline(always)]
        fn select(m: PM4, a: Self, b: Self) -> Self {
            P4(std::array::from_fn(|i| if m.0[i] { a.0[i] } else { b.0[i] }))
        }
        #[inline(always)]
        fn to_int(self) -> PU4 {
            PU4(self.0.map(|v| v as i32 as u32))
        }
    }

    impl LaneMask for PM4 {
        #[inline(always)]
        fn and(self, o: Self) -> Self {
            PM4(std::array::from_fn(|i| self.0[i] & o.0[i]))
        }
        #[inline(always)]
        fn and_not(self, o: Self) -> Self {
            PM4(std::array::from_fn(|i| self.0[i] & !o.0[i]))
        }
        #[inline(always)]
        fn or(self, o: Self) -> Self {
            PM4(std::array::from_fn(|i| self.0[i] | o.0[i]))
        }
        #[inline(always)]
        fn count(self) -> u32 {
            self.0.iter().map(|&b| b as u32).sum()
        }
        #[inline(always)]
        fn any(self) -> bool {
            self.0.iter().any(|&b| b)
        }
    }

    impl LaneInt for PU4 {
        type Mask = PM4;
        type Float = P4;
        #[inline(always)]
        fn splat(v: u32) -> Self {
            PU4([v; 4])
        }
        #[inline(always)]
        fn load(s: &[u32]) -> Self {
            PU4([s[0], s[1], s[2], s[3]])
        }
        #[inline(always)]
        fn store(self, s: &mut [u32]) {
            s[..4].copy_from_slice(&self.0)
        }
        #[inline(always)]
        fn add(self, o: Self) -> Self {
            PU4(std::array::from_fn(|i| self.0[i].wrapping_add(o.0[i])))
        }
        #[inline(always)]
        fn shl23(self) -> Self {
            PU4(self.0.map(|v| v << 23))
        }
        #[inline(always)]
        fn bits_as_float(self) -> P4 {
            P4(self.0.map(f32::from_bits))
        }
        #[inline(always)]
        fn lt(self, o: Self) -> PM4 {
            PM4(std::array::from_fn(|i| (self.0[i] as i32) < (o.0[i] as i32)))
        }
        #[inline(always)]
        fn select(m: PM4, a: Self, b: Self) -> Self {
            PU4(std::array::from_fn(|i| if m.0[i] { a.0[i] } else { b.0[i] }))
        }
        #[inline(always)]
        fn from_mask(m: PM4) -> Self {
            PU4(m.0.map(|b| if b { u32::MAX } else { 0 }))
        }
        #[inline(always)]
        fn to_mask(self) -> PM4 {
            PM4(self.0.map(|v| v != 0))
        }
    }
}

// Private: the wide types must only ever be used through `SimdLevel::dispatch`, after detection.
#[cfg(target_arch = "x86_64")]
mod x86 {
    //! SSE2 (4 lanes), AVX2 (8) and AVX-512F (16).
    //!
    //! SAFETY, for every `unsafe` block here: the SSE2 intrinsics are part of the x86-64 baseline, so they
    //! exist on every machine this compiles for; the AVX2 and AVX-512F types are only constructed inside
    //! [`run_avx2`] and [`run_avx512`], which [`SimdLevel::dispatch`] calls after detecting the feature, and
    //! everything they do is inlined into those functions. Loads and stores go through slices whose length is
    //! checked against the lane count first, with unaligned instructions.
    use super::*;
    use core::arch::x86_64::*;

    /// Runs a kernel with 8 lanes. Everything generic below is `#[inline(always)]`, so it is compiled here,
    /// with AVX2 enabled.
    ///
    /// # Safety
    /// The machine must support AVX2.
    #[target_feature(enable = "avx2")]
    pub unsafe fn run_avx2<K: LaneKernel>(kernel: K) -> K::Output {
        kernel.run::<F8>()
    }

    /// Runs a kernel with 16 lanes.
    ///
    /// # Safety
    /// The machine must support AVX-512F.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn run_avx512<K: LaneKernel>(kernel: K) -> K::Output {
        kernel.run::<F16>()
    }

    /// One lane type of `$n` lanes from the intrinsics of its instruction set: `$F` floats, `$M` masks, `$U`
    /// integers. Each operation is given as the expression on the raw vectors (`a`, `b` the operands, `m` a
    /// mask); the macro wraps them, so the three instruction sets differ only in the intrinsics they name.
    macro_rules! x86_lanes {
        (
            $F:ident($fv:ty), $M:ident($mv:ty), $U:ident($uv:ty), $n:literal,
            float: [add $add:ident, sub $sub:ident, mul $mul:ident, div $div:ident, splat $splat:ident,
                load $load:ident, store $store:ident, min $min:ident, to_int $to_int:ident],
            compare: |$ca:ident, $cb:ident| [le $le:expr, lt $lt:expr, ge $ge:expr, gt $gt:expr],
            select: |$sm:ident, $sa:ident, $sb:ident| $select:expr,
            mask: |$ma:ident, $mb:ident| [and $and:expr, and_not $and_not:expr, or $or:expr, count $count:expr,
                any $any:expr],
            int: [splat $isplat:ident, load $iload:ident, store $istore:ident, add $iadd:ident, shl23 $ishl:ident,
                as_float $as_float:ident],
            int_ops: |$ia:ident, $ib:ident, $im:ident| [lt $ilt:expr, select $iselect:expr, from_mask $from_mask:expr,
                to_mask $to_mask:expr]
        ) => {
            #[derive(Clone, Copy)]
            pub struct $F($fv);
            #[derive(Clone, Copy)]
            pub struct $M($mv);
            #[derive(Clone, Copy)]
            pub struct $U($uv);

            impl Add for $F {
                type Output = $F;
                #[inline(always)]
                fn add(self, o: $F) -> $F {
                    unsafe { $F($add(self.0, o.0)) }
                }
            }
            impl Sub for $F {
                type Output = $F;
                #[inline(always)]
                fn sub(self, o: $F) -> $F {
                    unsafe { $F($sub(self.0, o.0)) }
                }
            }
            impl Mul for $F {
                type Output = $F;
                #[inline(always)]
                fn mul(self, o: $F) -> $F {
                    unsafe { $F($mul(self.0, o.0)) }
                }
            }
            impl Div for $F {
                type Output = $F;
                #[inline(always)]
                fn div(self, o: $F) -> $F {
                    unsafe { $F($div(self.0, o.0)) }
                }
            }

            impl Lanes for $F {
                const N: usize = $n;
                type Mask = $M;
                type Int = $U;
                #[inline(always)]
                fn splat(v: f32) -> Self {
                    unsafe { $F($splat(v)) }
                }
                #[inline(always)]
                fn load(s: &[f32]) -> Self {
                    let s = &s[..$n];
                    unsafe { $F($load(s.as_ptr())) }
                }
                #[inline(always)]
                fn store(self, s: &mut [f32]) {
                    let s = &mut s[..$n];
                    unsafe { $store(s.as_mut_ptr(), self.0) }
                }
                #[inline(always)]
                fn min(self, o: Self) -> Self {
                    unsafe { $F($min(self.0, o.0)) }
                }
                #[inline(always)]
                fn le(self, o: Self) -> $M {
                    let ($ca, $cb) = (self.0, o.0);
                    unsafe { $M($le) }
                }
                #[inline(always)]
                fn lt(self, o: Self) -> $M {
                    let ($ca, $cb) = (self.0, o.0);
                    unsafe { $M($lt) }
                }
                #[inline(always)]
                fn ge(self, o: Self) -> $M {
                    let ($ca, $cb) = (self.0, o.0);
                    unsafe { $M($ge) }
                }
                #[inline(always)]
                fn gt(self, o: Self) -> $M {
                    let ($ca, $cb) = (self.0, o.0);
                    unsafe { $M($gt) }
                }
                #[inline(always)]
                fn select(m: $M, a: Self, b: Self) -> Self {
                    let ($sm, $sa, $sb) = (m.0, a.0, b.0);
                    unsafe { $F($select) }
                }
                #[inline(always)]
                fn to_int(self) -> $U {
                    unsafe { $U($to_int(self.0)) }
                }
            }

            #[allow(unused_unsafe)]
            impl LaneMask for $M {
                #[inline(always)]
                fn and(self, o: Self) -> Self {
                    let ($ma, $mb) = (self.0, o.0);
                    unsafe { $M($and) }
                }
                #[inline(always)]
                fn and_not(self, o: Self) -> Self {
                    let ($ma, $mb) = (self.0, o.0);
                    unsafe { $M($and_not) }
                }
                #[inline(always)]
                fn or(self, o: Self) -> Self {
                    let ($ma, $mb) = (self.0, o.0);
                    unsafe { $M($or) }
                }
                #[inline(always)]
                fn count(self) -> u32 {
                    let ($ma, _) = (self.0, ());
                    unsafe { $count }
                }
                #[inline(always)]
                fn any(self) -> bool {
                    let ($ma, _) = (self.0, ());
                    unsafe { $any }
                }
            }

            impl LaneInt for $U {
                type Mask = $M;
                type Float = $F;
                #[inline(always)]
                fn splat(v: u32) -> Self {
                    unsafe { $U($isplat(v as i32)) }
                }
                #[inline(always)]
                fn load(s: &[u32]) -> Self {
                    let s = &s[..$n];
                    unsafe { $U($iload(s.as_ptr().cast())) }
                }
                #[inline(always)]
                fn store(self, s: &mut [u32]) {
                    let s = &mut s[..$n];
                    unsafe { $istore(s.as_mut_ptr().cast(), self.0) }
                }
                #[inline(always)]
                fn add(self, o: Self) -> Self {
                    unsafe { $U($iadd(self.0, o.0)) }
                }
                #[inline(always)]
                fn shl23(self) -> Self {
                    unsafe { $U($ishl::<23>(self.0)) }
                }
                #[inline(always)]
                fn bits_as_float(self) -> $F {
                    unsafe { $F($as_float(self.0)) }
                }
                #[inline(always)]
                fn lt(self, o: Self) -> $M {
                    let ($ia, $ib) = (self.0, o.0);
                    unsafe { $M($ilt) }
                }
                #[inline(always)]
                fn select(m: $M, a: Self, b: Self) -> Self {
                    let ($im, $ia, $ib) = (m.0, a.0, b.0);
                    unsafe { $U($iselect) }
                }
                #[inline(always)]
                fn from_mask(m: $M) -> Self {
                    let $im = m.0;
                    unsafe { $U($from_mask) }
                }
                #[inline(always)]
                fn to_mask(self) -> $M {
                    let $ia = self.0;
                    unsafe { $M($to_mask) }
                }
            }
        };
    }

    x86_lanes!(
        F4(__m128), M4(__m128), U4(__m128i), 4,
        float: [add _mm_add_ps, sub _mm_sub_ps, mul _mm_mul_ps, div _mm_div_ps, splat _mm_set1_ps,
            load _mm_loadu_ps, store _mm_storeu_ps, min _mm_min_ps, to_int _mm_cvttps_epi32],
        compare: |a, b| [le _mm_cmple_ps(a, b), lt _mm_cmplt_ps(a, b), ge _mm_cmpge_ps(a, b), gt _mm_cmpgt_ps(a, b)],
        select: |m, a, b| _mm_or_ps(_mm_and_ps(m, a), _mm_andnot_ps(m, b)),
        mask: |a, b| [and _mm_and_ps(a, b), and_not _mm_andnot_ps(b, a), or _mm_or_ps(a, b),
            count (_mm_movemask_ps(a) as u32).count_ones(), any _mm_movemask_ps(a) != 0],
        int: [splat _mm_set1_epi32, load _mm_loadu_si128, store _mm_storeu_si128, add _mm_add_epi32,
            shl23 _mm_slli_epi32, as_float _mm_castsi128_ps],
        int_ops: |a, b, m| [
            lt _mm_castsi128_ps(_mm_cmplt_epi32(a, b)),
            select {
                let m = _mm_castps_si128(m);
                _mm_or_si128(_mm_and_si128(m, a), _mm_andnot_si128(m, b))
            },
            from_mask _mm_castps_si128(m),
            to_mask _mm_castsi128_ps(_mm_xor_si128(_mm_cmpeq_epi32(a, _mm_setzero_si128()), _mm_set1_epi32(-1)))
        ]
    );

    x86_lanes!(
        F8(__m256), M8(__m256), U8(__m256i), 8,
        float: [add _mm256_add_ps, sub _mm256_sub_ps, mul _mm256_mul_ps, div _mm256_div_ps, splat _mm256_set1_ps,
            load _mm256_loadu_ps, store _mm256_storeu_ps, min _mm256_min_ps, to_int _mm256_cvttps_epi32],
        compare: |a, b| [
            le _mm256_cmp_ps::<_CMP_LE_OQ>(a, b),
            lt _mm256_cmp_ps::<_CMP_LT_OQ>(a, b),
            ge _mm256_cmp_ps::<_CMP_GE_OQ>(a, b),
            gt _mm256_cmp_ps::<_CMP_GT_OQ>(a, b)
        ],
        select: |m, a, b| _mm256_blendv_ps(b, a, m),
        mask: |a, b| [and _mm256_and_ps(a, b), and_not _mm256_andnot_ps(b, a), or _mm256_or_ps(a, b),
            count (_mm256_movemask_ps(a) as u32).count_ones(), any _mm256_movemask_ps(a) != 0],
        int: [splat _mm256_set1_epi32, load _mm256_loadu_si256, store _mm256_storeu_si256, add _mm256_add_epi32,
            shl23 _mm256_slli_epi32, as_float _mm256_castsi256_ps],
        int_ops: |a, b, m| [
            lt _mm256_castsi256_ps(_mm256_cmpgt_epi32(b, a)),
            select _mm256_blendv_epi8(b, a, _mm256_castps_si256(m)),
            from_mask _mm256_castps_si256(m),
            to_mask {
                let zero = _mm256_cmpeq_epi32(a, _mm256_setzero_si256());
                _mm256_castsi256_ps(_mm256_xor_si256(zero, _mm256_set1_epi32(-1)))
            }
        ]
    );

    x86_lanes!(
        F16(__m512), M16(__mmask16), U16(__m512i), 16,
        float: [add _mm512_add_ps, sub _mm512_sub_ps, mul _mm512_mul_ps, div _mm512_div_ps, splat _mm512_set1_ps,
            load _mm512_loadu_ps, store _mm512_storeu_ps, min _mm512_min_ps, to_int _mm512_cvttps_epi32],
        compare: |a, b| [
            le _mm512_cmp_ps_mask::<_CMP_LE_OQ>(a, b),
            lt _mm512_cmp_ps_mask::<_CMP_LT_OQ>(a, b),
            ge _mm512_cmp_ps_mask::<_CMP_GE_OQ>(a, b),
            gt _mm512_cmp_ps_mask::<_CMP_GT_OQ>(a, b)
        ],
        select: |m, a, b| _mm512_mask_blend_ps(m, b, a),
        // AVX-512 masks are plain 16-bit integers.
        mask: |a, b| [and a & b, and_not a & !b, or a | b, count a.count_ones(), any a != 0],
        int: [splat _mm512_set1_epi32, load _mm512_loadu_si512, store _mm512_storeu_si512, add _mm512_add_epi32,
            shl23 _mm512_slli_epi32, as_float _mm512_castsi512_ps],
        int_ops: |a, b, m| [
            lt _mm512_cmplt_epi32_mask(a, b),
            select _mm512_mask_blend_epi32(m, b, a),
            from_mask _mm512_maskz_set1_epi32(m, -1),
            to_mask _mm512_test_epi32_mask(a, a)
        ]
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Checks one lane type against the scalar meaning of each operation.
    struct Check;
    impl LaneKernel for Check {
        type Output = ();
        fn run<L: Lanes>(self) {
            let n = L::N;
            let a: Vec<f32> = (0..n).map(|i| [1.5, -2.0, 0.25, 3.0][i % 4] * (1 + i / 4) as f32).collect();
            let b: Vec<f32> = (0..n).map(|i| [0.5, 4.0, -1.0, 3.0][i % 4] * (1 + i / 4) as f32).collect();
            let (la, lb) = (L::load(&a), L::load(&b));
            let mut out = vec![0.0f32; n];
            let expect = |out: &[f32], f: &dyn Fn(f32, f32) -> f32| {
                for i in 0..n {
                    assert_eq!(out[i].to_bits(), f(a[i], b[i]).to_bits(), "lane {i} of {n}");
                }
            };
            (la + lb).store(&mut out);
            expect(&out, &|x, y| x + y);
            (la - lb).store(&mut out);
            expect(&out, &|x, y| x - y);
            (la * lb).store(&mut out);
            expect(&out, &|x, y| x * y);
            (la / lb).store(&mut out);
            expect(&out, &|x, y| x / y);
            la.min(lb).store(&mut out);
            expect(&out, &|x, y| if x < y { x } else { y });
            L::select(la.gt(lb), la, lb).store(&mut out);
            expect(&out, &|x, y| if x > y { x } else { y });
            assert_eq!(la.gt(lb).count() as usize, (0..n).filter(|&i| a[i] > b[i]).count());
            assert_eq!(la.le(lb).and_not(la.lt(lb)).count() as usize, (0..n).filter(|&i| a[i] == b[i]).count());
            assert_eq!(la.ge(lb).or(la.lt(lb)).count() as usize, n);
            assert!(!la.lt(la).any());
            let ints: Vec<u32> = (0..n as u32).collect();
            let li = <L::Int as LaneInt>::load(&ints);
            let mut iout = vec![0u32; n];
            <L::Int as LaneInt>::select(li.lt(<L::Int as LaneInt>::splat(3)), <L::Int as LaneInt>::splat(9), li)
                .store(&mut iout);
            assert!(iout.iter().enumerate().all(|(i, &v)| v == if i < 3 { 9 } else { i as u32 }));
            <L::Int as LaneInt>::from_mask(la.gt(lb)).to_mask().count();
            assert_eq!(<L::Int as LaneInt>::from_mask(la.gt(lb)).to_mask().count(), la.gt(lb).count());
            let exps: Vec<f32> = (0..n).map(|i| i as f32 - 4.0).collect();
            L::load(&exps).to_int().add(<L::Int as LaneInt>::splat(127)).shl23().bits_as_float().store(&mut out);
            assert!(out.iter().enumerate().all(|(i, &v)| v == 2f32.powi(i as i32 - 4)));
        }
    }

    #[test]
    fn every_available_width_matches_the_scalar_operations() {
        for level in SimdLevel::available() {
            level.dispatch(Check);
        }
    }

    #[test]
    fn column_sums_run_left_to_right() {
        let c: [f32; 16] = std::array::from_fn(|i| i as f32);
        assert_eq!(sum_columns(&c), 120.0);
        // 1e8 + 1 − 1e8 loses the 1 left to right (it would survive (1e8 − 1e8) + 1).
        assert_eq!(sum_columns(&[1e8, 1.0, -1e8]), 0.0);
    }
}
