//! Seeded randomness: one run seed forked into named, independent, reproducible streams.
//!
//! A run owns one [`Seeds`], built from its `u64` seed. Every consumer asks for its own stream by
//! name and index (`seeds.fork("env", i)`, `seeds.fork("member", k)`), and a crate that needs a
//! whole family of streams takes a sub-tree (`seeds.child("pretrain")`) and forks from that. The
//! streams are [`Rng`]s passed around as arguments; nothing here is global or thread-local.
//!
//! Reproducibility is the point, so every step is spelled out here rather than borrowed:
//!
//! - The mapping from (run seed, path of names, index) to a ChaCha key is a hash written in this
//!   file from SplitMix64's mixing function. It depends on nothing that may change with the Rust
//!   version or the platform (unlike `std`'s `DefaultHasher`), and a test pins its output.
//! - Streams of one name share a ChaCha key and differ in ChaCha's 64-bit stream number, which is
//!   the index, so `fork(name, i)` and `fork(name, j)` never overlap for `i != j`; distinct names
//!   get keys from the hash, distinct with overwhelming probability.
//! - The samplers ([`unit_f64`], [`uniform`], [`below`], [`standard_normal`], [`fill_normal`]) use
//!   only IEEE-754 arithmetic (`+ - * /` and `sqrt`, all correctly rounded) and a logarithm
//!   written here, so their outputs are bit-for-bit the same on every platform; they do not go
//!   through `rand`'s distributions, whose algorithms may change between `rand` releases.
//! - An [`Rng`]'s position is captured by [`RngState`] (key, stream, word position), which
//!   serialises with serde and restores the generator exactly, for checkpoints and resume.
//!
//! ```
//! use midl_core::rng::{fill_normal, Seeds};
//!
//! let seeds = Seeds::new(7);
//! let mut env_rng = seeds.fork("env", 0);
//! let mut noise = [0.0f32; 4];
//! fill_normal(&mut noise, &mut env_rng);
//!
//! // The same seed, name and index give the same numbers, run after run.
//! let mut again = [0.0f32; 4];
//! fill_normal(&mut again, &mut Seeds::new(7).fork("env", 0));
//! assert_eq!(noise, again);
//! ```

use rand::{RngCore, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::Float;

/// The generator behind every stream: ChaCha with 8 rounds.
///
/// Eight rounds rather than 12 or 20 because midl needs statistical quality and speed, not
/// cryptographic strength: ChaCha8 passes the standard statistical batteries (TestU01's BigCrush,
/// PractRand) with a wide margin, is counter-based (so a position can be saved and restored
/// exactly, see [`RngState`]), and is the fastest of the three. The extra rounds of ChaCha12
/// (`rand`'s `StdRng`) buy security margin against cryptanalysis, which sampling noise does not need.
pub type Rng = rand_chacha::ChaCha8Rng;

/// SplitMix64's increment, the golden ratio in 64-bit fixed point.
const GAMMA: u64 = 0x9e37_79b9_7f4a_7c15;

/// Domain tag for the key of a stream family (`fork`).
const FORK_TAG: u64 = 0x666f_726b_5f6d_6964; // "fork_mid"
/// Domain tag for the key of a sub-tree (`child`).
const CHILD_TAG: u64 = 0x6368_696c_645f_6d69; // "child_mi"

/// SplitMix64's output function: a bijection on `u64` with full avalanche.
#[inline]
const fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Absorbs one word into a running hash.
#[inline]
const fn absorb(h: u64, x: u64) -> u64 {
    mix64(h.wrapping_add(GAMMA) ^ mix64(x))
}

/// Hashes (key, domain tag, name) into a new 64-bit key.
///
/// The name is absorbed as its byte length followed by its bytes in little-endian 8-byte words
/// (the last one zero-padded); the length prefix keeps `"a"` and `"a\0"` apart.
fn derive_key(key: u64, tag: u64, name: &str) -> u64 {
    let bytes = name.as_bytes();
    let mut h = absorb(mix64(key), tag);
    h = absorb(h, bytes.len() as u64);
    for chunk in bytes.chunks(8) {
        let mut word = [0u8; 8];
        word[..chunk.len()].copy_from_slice(chunk);
        h = absorb(h, u64::from_le_bytes(word));
    }
    h
}

/// Expands a 64-bit key into a 256-bit ChaCha key with the SplitMix64 generator.
fn expand_key(key: u64) -> [u8; 32] {
    let mut seed = [0u8; 32];
    let mut state = key;
    for word in seed.chunks_exact_mut(8) {
        state = state.wrapping_add(GAMMA);
        word.copy_from_slice(&mix64(state).to_le_bytes());
    }
    seed
}

/// A node of the seed tree: the run's seed, or a named sub-tree of it.
///
/// `Seeds` is a 64-bit key and costs nothing to copy; it is serialisable so that a checkpoint can
/// record where its streams came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Seeds {
    key: u64,
}

impl Seeds {
    /// The root of a run's seed tree.
    pub fn new(run_seed: u64) -> Self {
        Self { key: run_seed }
    }

    /// The stream `index` of the family `name`, e.g. `seeds.fork("env", 3)`.
    ///
    /// The same node, name and index always give the same stream, on every platform. Streams of
    /// one name differ in ChaCha's stream number (`index`) and so never overlap; streams of
    /// different names, or of different nodes, have different keys.
    pub fn fork(&self, name: &str, index: u64) -> Rng {
        let mut rng = Rng::from_seed(expand_key(derive_key(self.key, FORK_TAG, name)));
        rng.set_stream(index);
        rng
    }

    /// The sub-tree `name`, e.g. `seeds.child("pretrain")`, to fork further streams from.
    ///
    /// A child's streams are independent of its parent's: `seeds.child("a").fork("x", 0)` and
    /// `seeds.fork("x", 0)` differ.
    pub fn child(&self, name: &str) -> Self {
        Self {
            key: derive_key(self.key, CHILD_TAG, name),
        }
    }
}

/// The exact position of an [`Rng`], for checkpoints: its key, stream number and word position.
///
/// [`RngState::capture`] followed by [`RngState::restore`] gives a generator that continues with
/// exactly the numbers the original would have produced next. Serialises with serde (in JSON the
/// word position is a plain integer that can exceed 64 bits).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct RngState {
    /// The 256-bit ChaCha key.
    pub key: [u8; 32],
    /// ChaCha's stream number (the `index` of [`Seeds::fork`]).
    pub stream: u64,
    /// How many 32-bit words of the stream have been consumed.
    pub word_pos: u128,
}

impl RngState {
    /// Records where `rng` stands.
    pub fn capture(rng: &Rng) -> Self {
        Self {
            key: rng.get_seed(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos(),
        }
    }

    /// A generator at exactly the recorded position.
    pub fn restore(&self) -> Rng {
        let mut rng = Rng::from_seed(self.key);
        rng.set_stream(self.stream);
        rng.set_word_pos(self.word_pos);
        rng
    }
}

/// A uniform `f64` in `[0, 1)`, a multiple of 2⁻⁵³ (one `next_u64`, its top 53 bits).
#[inline]
pub fn unit_f64<R: RngCore + ?Sized>(rng: &mut R) -> f64 {
    (rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// A uniform value in `[lo, hi)`.
///
/// Computed in `f64` as `lo + (hi - lo) u` with `u` from [`unit_f64`]; when rounding to `T` would
/// give `hi` itself, the draw is repeated, so `hi` is never returned.
///
/// # Panics
/// If `lo` or `hi` is not finite, `lo >= hi`, or `hi - lo` overflows.
#[track_caller]
pub fn uniform<T: Float, R: RngCore + ?Sized>(rng: &mut R, lo: T, hi: T) -> T {
    let (l, h) = (lo.to_f64(), hi.to_f64());
    assert!(
        l.is_finite() && h.is_finite() && l < h,
        "uniform needs finite lo < hi, got [{lo}, {hi})"
    );
    let width = h - l;
    assert!(
        width.is_finite(),
        "uniform: the width of [{lo}, {hi}) overflows"
    );
    loop {
        let x = T::of(l + width * unit_f64(rng));
        if x < hi {
            return x;
        }
    }
}

/// Fills `out` with independent uniform values in `[lo, hi)`, as [`uniform`].
///
/// # Panics
/// As [`uniform`].
#[track_caller]
pub fn fill_uniform<T: Float, R: RngCore + ?Sized>(out: &mut [T], lo: T, hi: T, rng: &mut R) {
    for x in out {
        *x = uniform(rng, lo, hi);
    }
}

/// A uniform integer in `0..n` without bias (Lemire's multiply-and-reject method on 64 bits, so
/// the result is the same on 32- and 64-bit platforms).
///
/// # Panics
/// If `n == 0`.
#[track_caller]
pub fn below<R: RngCore + ?Sized>(rng: &mut R, n: usize) -> usize {
    assert!(n > 0, "below(0): the range 0..0 is empty");
    let n = n as u64;
    // Values of the low half below this threshold would over-represent some results.
    let threshold = n.wrapping_neg() % n;
    loop {
        let wide = u128::from(rng.next_u64()) * u128::from(n);
        if (wide as u64) >= threshold {
            return (wide >> 64) as usize;
        }
    }
}

/// `ln 2` split so that `k * LN2_HI` is exact for the exponents `k` of an `f64` (fdlibm's split:
/// the high part has its low 21 bits zero, the low part is the rest).
const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000);
/// The rest of `ln 2` after [`LN2_HI`].
const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76);

/// The natural logarithm of a positive normal `f64`, from IEEE arithmetic only.
///
/// `x = 2^k m` with `m` in `[√½, √2)`, and `ln m = 2 atanh t` with `t = (m - 1)/(m + 1)`, summed as
/// the odd power series (`|t| < 0.172`, so 12 terms reach below 2⁻⁵³). Within a few ulp of the
/// exact value; unlike `f64::ln`, the result does not depend on the platform's libm.
fn portable_ln(x: f64) -> f64 {
    debug_assert!(
        x.is_normal() && x > 0.0,
        "portable_ln needs a positive normal number"
    );
    const TERMS: usize = 12;
    const COEFFS: [f64; TERMS] = {
        let mut c = [0.0; TERMS];
        let mut k = 0;
        while k < TERMS {
            c[k] = 1.0 / (2 * k + 1) as f64;
            k += 1;
        }
        c
    };
    let bits = x.to_bits();
    let mut k = ((bits >> 52) & 0x7ff) as i64 - 1023;
    let mut m = f64::from_bits((bits & 0x000f_ffff_ffff_ffff) | 0x3ff0_0000_0000_0000);
    if m > std::f64::consts::SQRT_2 {
        m *= 0.5;
        k += 1;
    }
    let t = (m - 1.0) / (m + 1.0);
    let t2 = t * t;
    let mut series = 0.0;
    for c in COEFFS.iter().rev() {
        series = series * t2 + c;
    }
    let kf = k as f64;
    kf * LN2_HI + (kf * LN2_LO + 2.0 * t * series)
}

/// Two independent standard normal values (Marsaglia's polar method).
///
/// Draws points uniformly in the square `[-1, 1)²` until one falls strictly inside the unit disc
/// (about 79 % of draws do), then scales it by `√(-2 ln s / s)` with `s` its squared radius.
pub fn normal_pair<R: RngCore + ?Sized>(rng: &mut R) -> (f64, f64) {
    loop {
        let u = 2.0 * unit_f64(rng) - 1.0;
        let v = 2.0 * unit_f64(rng) - 1.0;
        let s = u * u + v * v;
        // `s > 0` also keeps `ln` away from zero; the smallest non-zero `s` is 2⁻¹⁰⁴, a normal number.
        if s < 1.0 && s > 0.0 {
            let scale = (-2.0 * portable_ln(s) / s).sqrt();
            return (u * scale, v * scale);
        }
    }
}

/// One standard normal value (the first of a [`normal_pair`]; the second is discarded).
///
/// To draw many, [`fill_normal`] uses both values of each pair and needs half the draws.
pub fn standard_normal<T: Float, R: RngCore + ?Sized>(rng: &mut R) -> T {
    T::of(normal_pair(rng).0)
}

/// Fills `out` with independent standard normal values, two per [`normal_pair`] (an odd length
/// discards the second value of the last pair).
pub fn fill_normal<T: Float, R: RngCore + ?Sized>(out: &mut [T], rng: &mut R) {
    let mut pairs = out.chunks_exact_mut(2);
    for pair in &mut pairs {
        let (x, y) = normal_pair(rng);
        pair[0] = T::of(x);
        pair[1] = T::of(y);
    }
    if let [last] = pairs.into_remainder() {
        *last = T::of(normal_pair(rng).0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hash_is_pinned() {
        // These values fix the seed tree's hash: changing them changes every run's streams.
        assert_eq!(mix64(0), 0);
        assert_eq!(mix64(1), 0x5692_161d_100b_05e5);
        assert_ne!(derive_key(0, FORK_TAG, "a"), derive_key(0, FORK_TAG, "a\0"));
        assert_ne!(derive_key(0, FORK_TAG, "x"), derive_key(0, CHILD_TAG, "x"));
        assert_ne!(derive_key(0, FORK_TAG, ""), derive_key(1, FORK_TAG, ""));
    }

    #[test]
    fn portable_ln_matches_std() {
        let mut rng = Seeds::new(1).fork("ln", 0);
        let mut worst = 0.0f64;
        for _ in 0..100_000 {
            // Squared radii span many binades; cover them with a random exponent as well.
            let x = (unit_f64(&mut rng) + f64::EPSILON) * 2f64.powi(-(below(&mut rng, 100) as i32));
            let err = (portable_ln(x) - x.ln()).abs() / x.ln().abs().max(1.0);
            worst = worst.max(err);
        }
        for x in [
            0.5,
            1.0,
            2.0,
            std::f64::consts::SQRT_2,
            1.0 - f64::EPSILON,
            2f64.powi(-104),
        ] {
            let err = (portable_ln(x) - x.ln()).abs() / x.ln().abs().max(1.0);
            worst = worst.max(err);
        }
        assert!(
            worst < 4.0 * f64::EPSILON,
            "portable_ln is {worst:e} away from std's ln"
        );
    }
}
