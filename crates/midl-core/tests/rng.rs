//! Seed tree and samplers: reproducible, distinct, resumable streams with the right
//! distributions.

use midl_core::rng::{
    below, fill_normal, fill_uniform, normal_pair, standard_normal, uniform, unit_f64, Rng,
    RngState, Seeds,
};
use rand::RngCore;

fn first_words(mut rng: Rng) -> [u64; 4] {
    std::array::from_fn(|_| rng.next_u64())
}

#[test]
fn same_seed_name_and_index_give_the_same_stream() {
    let a = first_words(Seeds::new(42).fork("env", 3));
    let b = first_words(Seeds::new(42).fork("env", 3));
    assert_eq!(a, b);
    let c = first_words(Seeds::new(42).child("pretrain").fork("env", 3));
    let d = first_words(Seeds::new(42).child("pretrain").fork("env", 3));
    assert_eq!(c, d);
}

#[test]
fn different_seeds_names_indices_and_children_give_different_streams() {
    let root = Seeds::new(42);
    let streams = [
        first_words(root.fork("env", 0)),
        first_words(root.fork("env", 1)),
        first_words(root.fork("env", u64::MAX)),
        first_words(root.fork("envs", 0)),
        first_words(root.fork("member", 0)),
        first_words(root.fork("", 0)),
        first_words(Seeds::new(43).fork("env", 0)),
        first_words(root.child("pretrain").fork("env", 0)),
        first_words(root.child("finetune").fork("env", 0)),
        first_words(root.child("pretrain").child("pretrain").fork("env", 0)),
    ];
    for (i, s) in streams.iter().enumerate() {
        for (j, t) in streams.iter().enumerate().skip(i + 1) {
            // Not one of the first four words may coincide: independent streams share a word
            // with probability 2^-64.
            for k in 0..4 {
                assert_ne!(s[k], t[k], "streams {i} and {j} share word {k}");
            }
        }
    }
    assert_ne!(root.child("a"), root.child("b"));
    assert_ne!(root.child("a"), root);
}

#[test]
fn streams_are_pinned() {
    // The seed tree is part of the reproducibility promise: these words must not change across
    // Rust versions, platforms or refactors. If this fails, every run's randomness has changed.
    assert_eq!(
        first_words(Seeds::new(0).fork("env", 0)),
        [
            0x47ce_eafb_c0ed_565b,
            0x4f66_3fc8_d00a_14d8,
            0x3eb3_8138_d232_6d3f,
            0x3b93_31a2_c7ea_658d
        ],
    );
    assert_eq!(
        first_words(Seeds::new(2024).child("pretrain").fork("member", 3)),
        [
            0x4f18_da4d_0888_b487,
            0x367e_a514_c41e_6472,
            0x691c_1de3_87c3_8101,
            0xb742_0c32_c6e3_3a07
        ],
    );
    // The normal sampler is pinned bit for bit too (it uses no platform libm).
    let mut rng = Seeds::new(5).fork("normal", 0);
    let (x, y) = normal_pair(&mut rng);
    assert_eq!(
        (x.to_bits(), y.to_bits()),
        (0x3ff5_83df_ce00_e164, 0xbfd1_e861_d5a9_592b)
    );
}

#[test]
fn state_round_trip_continues_the_stream() {
    let mut rng = Seeds::new(9).fork("replay", 2);
    let mut burn = [0.0f64; 37];
    fill_normal(&mut burn, &mut rng);
    let _ = rng.next_u32(); // An odd word position.
    let state = RngState::capture(&rng);
    let expected: Vec<u64> = (0..100).map(|_| rng.next_u64()).collect();

    let mut restored = state.restore();
    let got: Vec<u64> = (0..100).map(|_| restored.next_u64()).collect();
    assert_eq!(expected, got);

    let json = serde_json::to_string(&state).unwrap();
    let back: RngState = serde_json::from_str(&json).unwrap();
    assert_eq!(back, state);
    let mut from_json = back.restore();
    let got: Vec<u64> = (0..100).map(|_| from_json.next_u64()).collect();
    assert_eq!(expected, got);

    let seeds = Seeds::new(9).child("x");
    let back: Seeds = serde_json::from_str(&serde_json::to_string(&seeds).unwrap()).unwrap();
    assert_eq!(back, seeds);
}

/// Equal-probability bin edges of the standard normal (its deciles).
const NORMAL_DECILES: [f64; 9] = [
    -1.281_551_565_545,
    -0.841_621_233_573,
    -0.524_400_512_708,
    -0.253_347_103_136,
    0.0,
    0.253_347_103_136,
    0.524_400_512_708,
    0.841_621_233_573,
    1.281_551_565_545,
];

/// The chi-square statistic of `xs` against ten equally likely bins of the standard normal.
fn chi_square_deciles(xs: &[f64]) -> f64 {
    let mut counts = [0usize; 10];
    for &x in xs {
        counts[NORMAL_DECILES.partition_point(|&edge| edge <= x)] += 1;
    }
    let expected = xs.len() as f64 / 10.0;
    counts
        .iter()
        .map(|&c| (c as f64 - expected).powi(2) / expected)
        .sum()
}

/// Mean, variance, skewness and excess kurtosis.
fn moments(xs: &[f64]) -> [f64; 4] {
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let central = |p: i32| xs.iter().map(|x| (x - mean).powi(p)).sum::<f64>() / n;
    let var = central(2);
    [
        mean,
        var,
        central(3) / var.powf(1.5),
        central(4) / (var * var) - 3.0,
    ]
}

#[test]
fn normals_have_the_standard_normal_distribution() {
    const N: usize = 100_000;
    // The 99.9 % quantile of chi-square with 9 degrees of freedom.
    const CHI2_9_999: f64 = 27.877;
    let mut rng = Seeds::new(2024).fork("normal-test", 0);
    let mut xs = vec![0.0f64; N];
    fill_normal(&mut xs, &mut rng);
    let [mean, var, skew, kurt] = moments(&xs);
    // Bounds of about 4.5 standard errors: sd(mean) = 1/sqrt(N), sd(var) = sqrt(2/N),
    // sd(skew) = sqrt(6/N), sd(excess kurtosis) = sqrt(24/N).
    let n = N as f64;
    assert!(mean.abs() < 4.5 / n.sqrt(), "mean {mean}");
    assert!((var - 1.0).abs() < 4.5 * (2.0 / n).sqrt(), "variance {var}");
    assert!(skew.abs() < 4.5 * (6.0 / n).sqrt(), "skewness {skew}");
    assert!(
        kurt.abs() < 4.5 * (24.0 / n).sqrt(),
        "excess kurtosis {kurt}"
    );
    let chi2 = chi_square_deciles(&xs);
    assert!(
        chi2 < CHI2_9_999,
        "chi-square {chi2} over the normal's deciles"
    );

    // Consecutive values are uncorrelated (the two halves of a pair included).
    let lag1 = xs.windows(2).map(|w| w[0] * w[1]).sum::<f64>() / n;
    assert!(lag1.abs() < 4.5 / n.sqrt(), "lag-1 correlation {lag1}");

    // The single-value sampler and f32 have the same distribution.
    let ys: Vec<f64> = (0..N)
        .map(|_| f64::from(standard_normal::<f32, _>(&mut rng)))
        .collect();
    let [mean, var, _, _] = moments(&ys);
    assert!(mean.abs() < 4.5 / n.sqrt(), "f32 mean {mean}");
    assert!(
        (var - 1.0).abs() < 4.5 * (2.0 / n).sqrt(),
        "f32 variance {var}"
    );
    let chi2 = chi_square_deciles(&ys);
    assert!(chi2 < CHI2_9_999, "f32 chi-square {chi2}");
}

#[test]
fn fill_normal_handles_odd_lengths_reproducibly() {
    let mut a = [0.0f32; 7];
    let mut b = [0.0f32; 7];
    fill_normal(&mut a, &mut Seeds::new(3).fork("n", 0));
    fill_normal(&mut b, &mut Seeds::new(3).fork("n", 0));
    assert_eq!(a, b);
    assert!(a.iter().all(|x| x.is_finite()));
    // The first six come in pairs; the seventh is the first value of a fourth pair.
    let mut rng = Seeds::new(3).fork("n", 0);
    for k in 0..3 {
        let (x, y) = normal_pair(&mut rng);
        assert_eq!((a[2 * k], a[2 * k + 1]), (x as f32, y as f32));
    }
    assert_eq!(a[6], normal_pair(&mut rng).0 as f32);
}

#[test]
fn uniform_stays_in_its_half_open_range() {
    let mut rng = Seeds::new(11).fork("uniform", 0);
    let mut xs = vec![0.0f64; 100_000];
    fill_uniform(&mut xs, -2.0, 3.0, &mut rng);
    assert!(xs.iter().all(|&x| (-2.0..3.0).contains(&x)));
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
    // Uniform on [-2, 3): mean 0.5, variance 25/12 (sd of the mean sqrt(25/12 / n)).
    assert!(
        (mean - 0.5).abs() < 4.5 * (25.0 / 12.0 / n).sqrt(),
        "mean {mean}"
    );
    assert!((var - 25.0 / 12.0).abs() < 0.03, "variance {var}");

    // A range one f32 ulp wide: rounding often lands on `hi`, which must be redrawn.
    let lo = 1.0f32;
    let hi = f32::from_bits(lo.to_bits() + 1);
    for _ in 0..1000 {
        assert_eq!(uniform(&mut rng, lo, hi), lo);
    }
    let u: Vec<f64> = (0..1000).map(|_| unit_f64(&mut rng)).collect();
    assert!(u.iter().all(|&x| (0.0..1.0).contains(&x)));
}

#[test]
#[should_panic(expected = "finite lo < hi")]
fn uniform_rejects_an_empty_range() {
    let _ = uniform(&mut Seeds::new(0).fork("u", 0), 1.0f32, 1.0);
}

#[test]
fn below_is_uniform_and_in_range() {
    let mut rng = Seeds::new(12).fork("below", 0);
    let mut counts = [0usize; 7];
    for _ in 0..70_000 {
        counts[below(&mut rng, 7)] += 1;
    }
    let chi2: f64 = counts
        .iter()
        .map(|&c| (c as f64 - 10_000.0).powi(2) / 10_000.0)
        .sum();
    // The 99.9 % quantile of chi-square with 6 degrees of freedom.
    assert!(chi2 < 22.458, "chi-square {chi2}, counts {counts:?}");
    assert_eq!(below(&mut rng, 1), 0);
    let big = usize::MAX / 3 * 2;
    assert!((0..1000).all(|_| below(&mut rng, big) < big));
}
