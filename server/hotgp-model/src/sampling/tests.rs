//! Tests of the sampling rules (statistical ones use fixed seeds and 5-standard-error
//! tolerances derived from the Gaussian sampling error of each statistic).

use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::*;
use crate::{ModelError, Prediction};

fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// A random SPD `t × t` matrix `A Aᵀ / t + 0.05 I` with well-spread correlations.
fn random_spd(t: usize, rng: &mut impl Rng) -> Vec<f64> {
    let a: Vec<f64> = (0..t * t).map(|_| rng.sample(StandardNormal)).collect();
    let mut s = vec![0.0; t * t];
    for i in 0..t {
        for j in 0..t {
            let v: f64 = (0..t).map(|p| a[i * t + p] * a[j * t + p]).sum();
            s[i * t + j] = v / t as f64 + if i == j { 0.05 } else { 0.0 };
        }
    }
    s
}

fn random_prediction(n: usize, t: usize, rng: &mut impl Rng) -> Prediction {
    let mut p = Prediction::zeros(n, t);
    for v in p.mean.iter_mut() {
        *v = rng.sample(StandardNormal);
    }
    for i in 0..n {
        let c = random_spd(t, rng);
        p.cov[i * t * t..(i + 1) * t * t].copy_from_slice(&c);
    }
    p
}

/// `n` copies of one point.
fn repeated(mean: &[f64], cov: &[f64], n: usize) -> Prediction {
    let t = mean.len();
    Prediction {
        n,
        t,
        mean: mean.repeat(n),
        cov: cov.repeat(n),
    }
}

/// A fixed 4-output point with strong reward–state correlations (ρ = 0.6, −0.5, 0.3).
fn correlated_point() -> (Vec<f64>, Vec<f64>) {
    let sd = [0.5, 2.0, 1.0, 1.5];
    let corr = [
        [1.0, 0.2, 0.1, 0.6],
        [0.2, 1.0, 0.0, -0.5],
        [0.1, 0.0, 1.0, 0.3],
        [0.6, -0.5, 0.3, 1.0],
    ];
    let mut cov = vec![0.0; 16];
    for i in 0..4 {
        for j in 0..4 {
            cov[i * 4 + j] = corr[i][j] * sd[i] * sd[j];
        }
    }
    (vec![0.3, -1.0, 2.0, 0.5], cov)
}

/// Empirical mean (given `center`) and second moment about `center` of rows of width `k`.
fn moments(rows: &[f64], k: usize, center: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let n = (rows.len() / k) as f64;
    let mut mean = vec![0.0; k];
    let mut cov = vec![0.0; k * k];
    for row in rows.chunks_exact(k) {
        for a in 0..k {
            let ea = row[a] - center[a];
            mean[a] += ea / n;
            for b in 0..k {
                cov[a * k + b] += ea * (row[b] - center[b]) / n;
            }
        }
    }
    (mean, cov)
}

/// Checks the sample mean offset (≈ 0) and second moment (≈ `cov`) within 5 standard
/// errors: `se(mean_a) = sqrt(C_aa/N)`, `se(S_ab) = sqrt((C_aa C_bb + C_ab²)/N)`.
fn assert_gaussian_moments(rows: &[f64], k: usize, center: &[f64], cov: &[f64], what: &str) {
    let n = (rows.len() / k) as f64;
    let (m, s) = moments(rows, k, center);
    for a in 0..k {
        let se = (cov[a * k + a] / n).sqrt();
        assert!(m[a].abs() < 5.0 * se, "{what}: mean offset {a} = {} (se {se})", m[a]);
        for b in 0..k {
            let c = cov[a * k + b];
            let se = ((cov[a * k + a] * cov[b * k + b] + c * c) / n).sqrt();
            let got = s[a * k + b];
            assert!(
                (got - c).abs() < 5.0 * se,
                "{what}: cov[{a},{b}] = {got}, want {c} (se {se})"
            );
        }
    }
}

fn corr(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len() as f64;
    let mx = x.iter().sum::<f64>() / n;
    let my = y.iter().sum::<f64>() / n;
    let sxy: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    let sxx: f64 = x.iter().map(|a| (a - mx).powi(2)).sum();
    let syy: f64 = y.iter().map(|b| (b - my).powi(2)).sum();
    sxy / (sxx * syy).sqrt()
}

fn column(rows: &[f64], k: usize, j: usize) -> Vec<f64> {
    rows.chunks_exact(k).map(|r| r[j]).collect()
}

fn hot_gp(q_lo: f64, q_hi: f64, sample_state: bool, reward_scale: RewardScale) -> Rule {
    Rule::HotGp {
        q_lo,
        q_hi,
        sample_state,
        reward_scale,
    }
}

const N_STAT: usize = 20_000;

#[test]
fn mean_rule_returns_the_mean() {
    let pred = random_prediction(50, 5, &mut rng(1));
    let y = draw(&Rule::Mean, &pred, None, &mut rng(2)).expect("valid");
    assert_eq!(y, pred.mean);
}

#[test]
fn sample_matches_mean_and_covariance() {
    let (mean, cov) = correlated_point();
    let pred = repeated(&mean, &cov, N_STAT);
    let y = draw(&Rule::Sample, &pred, None, &mut rng(3)).expect("valid");
    assert_gaussian_moments(&y, 4, &mean, &cov, "sample");
}

#[test]
fn hot_gp_conditioning_identity_holds_exactly() {
    let t = 7;
    let d = t - 1;
    let pred = random_prediction(500, t, &mut rng(4));
    for scale in [RewardScale::StdDev, RewardScale::Variance] {
        for (q_lo, q_hi) in [(0.1, 1.0), (0.5, 1.0), (0.3, 0.9), (0.999, 1.0)] {
            let tn = TruncStdNormal::from_percentiles(q_lo, q_hi).expect("valid");
            let y = draw(&hot_gp(q_lo, q_hi, false, scale), &pred, None, &mut rng(5)).expect("valid");
            for i in 0..pred.n {
                let (m, c, yi) = (pred.mean_of(i), pred.cov_of(i), &y[i * t..(i + 1) * t]);
                let srr = c[d * t + d];
                let dr = yi[d] - m[d];
                for j in 0..d {
                    let shift = c[j * t + d] * dr / srr;
                    let err = (yi[j] - m[j] - shift).abs();
                    let tol = 1e-12 * (m[j].abs() + shift.abs()) + 1e-300;
                    assert!(err <= tol, "point {i} dim {j}: err {err:e} (tol {tol:e})");
                }
                // The standardized reward lies in the band.
                let sigma = match scale {
                    RewardScale::StdDev => srr.sqrt(),
                    RewardScale::Variance => srr,
                };
                let z = dr / sigma;
                let slack = 1e-12 * (1.0 + z.abs() + m[d].abs() / sigma);
                assert!(z >= tn.lo() - slack && z <= tn.hi() + slack, "z = {z} outside band");
            }
        }
    }
}

#[test]
fn hot_gp_state_sampling_has_the_conditional_covariance() {
    let (mean, cov) = correlated_point();
    let (t, d) = (4, 3);
    let srr = cov[d * t + d];
    let mut schur = vec![0.0; d * d];
    for a in 0..d {
        for b in 0..d {
            schur[a * d + b] = cov[a * t + b] - cov[a * t + d] * cov[b * t + d] / srr;
        }
    }
    let pred = repeated(&mean, &cov, N_STAT);
    for (q_lo, q_hi) in [(0.3, 1.0), (0.9, 1.0), (0.05, 0.5)] {
        let y = draw(&hot_gp(q_lo, q_hi, true, RewardScale::StdDev), &pred, None, &mut rng(6)).expect("valid");
        // Residuals about the conditional mean given each draw's own r'.
        let mut resid = Vec::with_capacity(N_STAT * d);
        for yi in y.chunks_exact(t) {
            let k = (yi[d] - mean[d]) / srr;
            for j in 0..d {
                resid.push(yi[j] - mean[j] - cov[j * t + d] * k);
            }
        }
        assert_gaussian_moments(&resid, d, &[0.0; 3], &schur, "hot_gp conditional");
    }
}

#[test]
fn hot_gp_full_band_with_state_sampling_is_the_joint_gaussian() {
    let (mean, cov) = correlated_point();
    let pred = repeated(&mean, &cov, N_STAT);
    let y = draw(&hot_gp(0.0, 1.0, true, RewardScale::StdDev), &pred, None, &mut rng(7)).expect("valid");
    assert_gaussian_moments(&y, 4, &mean, &cov, "hot_gp(0, 1)");
}

#[test]
fn optimistic_independent_decorrelates_states_from_reward() {
    let (mean, cov) = correlated_point();
    let (t, d) = (4, 3);
    let pred = repeated(&mean, &cov, N_STAT);
    let n = N_STAT as f64;
    let indep = Rule::OptimisticIndependent {
        q_lo: 0.0,
        q_hi: 1.0,
        reward_scale: RewardScale::StdDev,
    };
    let y_ind = draw(&indep, &pred, None, &mut rng(8)).expect("valid");
    let y_hot = draw(&hot_gp(0.0, 1.0, true, RewardScale::StdDev), &pred, None, &mut rng(8)).expect("valid");
    let r_ind = column(&y_ind, t, d);
    let r_hot = column(&y_hot, t, d);
    for j in 0..d {
        let want = cov[j * t + d] / (cov[j * t + j] * cov[d * t + d]).sqrt();
        // se of a sample correlation ≈ (1 − ρ²)/sqrt(N).
        let c_ind = corr(&column(&y_ind, t, j), &r_ind);
        assert!(c_ind.abs() < 5.0 / n.sqrt(), "independent dim {j}: corr {c_ind}");
        let c_hot = corr(&column(&y_hot, t, j), &r_hot);
        let se = (1.0 - want * want) / n.sqrt();
        assert!(
            (c_hot - want).abs() < 5.0 * se,
            "hot_gp dim {j}: corr {c_hot} want {want}"
        );
    }
    // Marginals of the independent rule are still N(μ_j, Σ_jj), the state dims mutually
    // uncorrelated.
    let mut diag = vec![0.0; t * t];
    for j in 0..t {
        diag[j * t + j] = cov[j * t + j];
    }
    assert_gaussian_moments(&y_ind, t, &mean, &diag, "optimistic_independent");
}

#[test]
fn optimistic_reward_matches_hot_gp_reward() {
    let pred = random_prediction(200, 5, &mut rng(9));
    for scale in [RewardScale::StdDev, RewardScale::Variance] {
        let a = draw(&hot_gp(0.2, 1.0, false, scale), &pred, None, &mut rng(10)).expect("valid");
        let indep = Rule::OptimisticIndependent {
            q_lo: 0.2,
            q_hi: 1.0,
            reward_scale: scale,
        };
        // One uniform per point first in both rules; the independent rule then draws normals,
        // so compare point 0 only (same stream prefix) and the band for all points.
        let b = draw(&indep, &pred, None, &mut rng(10)).expect("valid");
        assert_eq!(a[4], b[4]);
        for i in 0..pred.n {
            let (m, c) = (pred.mean_of(i), pred.cov_of(i));
            let sigma = match scale {
                RewardScale::StdDev => c[24].sqrt(),
                RewardScale::Variance => c[24],
            };
            assert!(b[i * 5 + 4] >= m[4] + sigma * normal::ppf(0.2) - 1e-12 * (1.0 + sigma));
        }
    }
}

#[test]
fn variance_scale_reproduces_the_reference_formula() {
    let mut g = rng(11);
    let n = 1000;
    let mut pred = Prediction::zeros(n, 3);
    for i in 0..n {
        let c = random_spd(3, &mut g);
        pred.cov[i * 9..(i + 1) * 9].copy_from_slice(&c);
        // Spread Σ_rr over [0.01, 9] to make σ_r vs Σ_rr matter.
        let f = 0.01 + 9.0 * i as f64 / n as f64;
        let srr = pred.cov[i * 9 + 8];
        for k in 0..3 {
            pred.cov[i * 9 + k * 3 + 2] *= (f / srr).sqrt();
            pred.cov[i * 9 + 2 * 3 + k] *= (f / srr).sqrt();
        }
        pred.mean[i * 3 + 2] = g.sample(StandardNormal);
    }
    let q_lo = 0.1;
    let var = draw(
        &hot_gp(q_lo, 1.0, false, RewardScale::Variance),
        &pred,
        None,
        &mut rng(12),
    )
    .expect("valid");
    let std = draw(
        &hot_gp(q_lo, 1.0, false, RewardScale::StdDev),
        &pred,
        None,
        &mut rng(12),
    )
    .expect("valid");
    let mut u_rng = rng(12);
    for i in 0..n {
        let u = open_uniform(&mut u_rng);
        let z = normal::ppf(q_lo + u * (1.0 - q_lo));
        let (mu_r, srr) = (pred.mean[i * 3 + 2], pred.cov[i * 9 + 8]);
        // The reference formula forms q_lo + U(1 − q_lo) near 1 with absolute rounding
        // 1.1e-16, i.e. an error ≲ 1e-16/φ(z) in z; the sampler uses the survival side.
        let tol_z = 1e-14 * (1.0 + z.abs()) + 2.3e-16 / normal::pdf(z);
        let want_var = mu_r + srr * z;
        let want_std = mu_r + srr.sqrt() * z;
        assert!(
            (var[i * 3 + 2] - want_var).abs() <= srr * tol_z + 1e-15 * mu_r.abs(),
            "point {i}"
        );
        assert!(
            (std[i * 3 + 2] - want_std).abs() <= srr.sqrt() * tol_z + 1e-15 * mu_r.abs(),
            "point {i}"
        );
    }
}

#[test]
fn hucrl_with_zero_eta_is_the_mean() {
    let pred = random_prediction(30, 6, &mut rng(13));
    let eta = vec![0.0; 30 * 5];
    let y = draw(&Rule::Hucrl { beta: 2.0 }, &pred, Some(&eta), &mut rng(14)).expect("valid");
    assert_eq!(y, pred.mean);
}

#[test]
fn hucrl_hallucinates_along_the_cholesky_factor() {
    let (t, d) = (6, 5);
    let pred = random_prediction(40, t, &mut rng(15));
    let mut g = rng(16);
    let eta: Vec<f64> = (0..40 * d).map(|_| 2.0 * g.random::<f64>() - 1.0).collect();
    let beta = 1.7;
    let y = draw(&Rule::Hucrl { beta }, &pred, Some(&eta), &mut rng(17)).expect("valid");
    for i in 0..pred.n {
        let (m, c) = (pred.mean_of(i), pred.cov_of(i));
        let sss = DMatrix::from_fn(d, d, |a, b| c[a * t + b]);
        let ssr = DVector::from_fn(d, |a, _| c[a * t + d]);
        let l = sss.clone().cholesky().expect("SPD").l();
        let e = DVector::from_column_slice(&eta[i * d..(i + 1) * d]);
        let ds = &l * &e * beta;
        for j in 0..d {
            let got = y[i * t + j] - m[j];
            assert!((got - ds[j]).abs() <= 1e-12 * (1.0 + ds[j].abs()), "point {i} dim {j}");
        }
        let dr = ssr.dot(&sss.cholesky().expect("SPD").solve(&ds));
        let got = y[i * t + d] - m[d];
        assert!(
            (got - dr).abs() <= 1e-11 * (1.0 + dr.abs()),
            "point {i} reward: {got} vs {dr}"
        );
    }
}

#[test]
fn hucrl_random_search_picks_the_best_candidate() {
    let (n, t, d) = (25, 4, 3);
    let pred = random_prediction(n, t, &mut rng(18));
    let (beta, clip) = (0.8, 0.3);
    let mut rounds: Vec<Vec<f64>> = Vec::new();
    // A reward that prefers large first components and small last ones.
    let score = |delta: &[f64]| delta[0] - 0.5 * delta[2];
    let y = hucrl_random_search(
        &pred,
        beta,
        6,
        clip,
        |cand| {
            rounds.push(cand.to_vec());
            Ok(cand.chunks_exact(d).map(score).collect())
        },
        &mut rng(19),
    )
    .expect("valid");
    assert_eq!(rounds.len(), 7);
    for i in 0..n {
        let (m, c) = (pred.mean_of(i), pred.cov_of(i));
        assert_eq!(&rounds[0][i * d..(i + 1) * d], &m[..d], "candidate 0 is the mean");
        let mut best = (f64::NEG_INFINITY, 0);
        for (k, round) in rounds.iter().enumerate() {
            let cand = &round[i * d..(i + 1) * d];
            for j in 0..d {
                let bound = (beta * c[j * t + j].sqrt()).min(clip);
                let err_ok = bound * (1.0 + 1e-12) + 1e-15 * m[j].abs();
                assert!((cand[j] - m[j]).abs() <= err_ok, "perturbation too big");
            }
            if score(cand) > best.0 {
                best = (score(cand), k);
            }
        }
        let chosen = &rounds[best.1][i * d..(i + 1) * d];
        assert_eq!(&y[i * t..i * t + d], chosen, "point {i}");
        assert_eq!(y[i * t + d], best.0);
    }
    // The clamp binds for some candidate here (β σ > clip for the larger variances).
    let binds = rounds[1..].iter().any(|r| {
        r.iter()
            .zip(rounds[0].iter())
            .any(|(a, b)| ((a - b).abs() - clip).abs() < 1e-14)
    });
    assert!(binds);
    // Zero random candidates: the mean with its reward_at score.
    let y0 = hucrl_random_search(
        &pred,
        HUCRL_DEFAULT_BETA,
        0,
        HUCRL_DEFAULT_CLIP,
        |cand| Ok(cand.chunks_exact(d).map(score).collect()),
        &mut rng(20),
    )
    .expect("valid");
    for i in 0..n {
        assert_eq!(&y0[i * t..i * t + d], &pred.mean_of(i)[..d]);
    }
    assert_eq!(HUCRL_DEFAULT_NUM_SAMPLES, 5);
}

#[test]
fn invalid_inputs_give_typed_errors() {
    let good = random_prediction(5, 3, &mut rng(21));
    let g = &mut rng(22);
    let hot = hot_gp(0.1, 1.0, false, RewardScale::StdDev);

    let mut p = good.clone();
    p.mean[4] = f64::NAN;
    assert!(matches!(
        draw(&Rule::Mean, &p, None, g),
        Err(ModelError::NonFinite { .. })
    ));
    let mut p = good.clone();
    p.cov[10] = f64::INFINITY;
    assert!(matches!(draw(&hot, &p, None, g), Err(ModelError::NonFinite { .. })));
    let mut p = good.clone();
    p.cov[3 * 9 + 8] = 0.0;
    match draw(&hot, &p, None, g) {
        Err(ModelError::InvalidParameter { reason, .. }) => assert!(reason.contains("point 3")),
        other => panic!("Σ_rr = 0 gave {other:?}"),
    }
    let mut p = good.clone();
    p.cov[2 * 9 + 4] = -1.0;
    match draw(&Rule::Sample, &p, None, g) {
        Err(ModelError::InvalidParameter { reason, .. }) => assert!(reason.contains("point 2")),
        other => panic!("negative state variance gave {other:?}"),
    }
    let mut p = good.clone();
    p.mean.pop();
    assert!(matches!(
        draw(&Rule::Mean, &p, None, g),
        Err(ModelError::Dimension { .. })
    ));
    let mut p = good.clone();
    p.cov.push(1.0);
    assert!(matches!(
        draw(&Rule::Mean, &p, None, g),
        Err(ModelError::Dimension { .. })
    ));
    let p = Prediction {
        n: 2,
        t: 0,
        mean: vec![],
        cov: vec![],
    };
    assert!(matches!(
        draw(&Rule::Mean, &p, None, g),
        Err(ModelError::Dimension { .. })
    ));

    for (q_lo, q_hi) in [(f64::NAN, 1.0), (0.5, 0.5), (0.7, 0.2), (-0.1, 1.0), (0.1, 1.1)] {
        for rule in [
            hot_gp(q_lo, q_hi, true, RewardScale::StdDev),
            Rule::OptimisticIndependent {
                q_lo,
                q_hi,
                reward_scale: RewardScale::Variance,
            },
        ] {
            assert!(
                matches!(draw(&rule, &good, None, g), Err(ModelError::InvalidParameter { .. })),
                "{rule:?}"
            );
        }
    }

    let hucrl = Rule::Hucrl { beta: 1.0 };
    let ok_eta = vec![0.5; 5 * 2];
    assert!(draw(&hucrl, &good, Some(&ok_eta), g).is_ok());
    let bad_etas: [Option<&[f64]>; 5] = [
        None,
        Some(&[0.0; 9][..]),
        Some(&[0.0; 11][..]),
        Some(&[1.5; 10][..]),
        Some(&[f64::NAN; 10][..]),
    ];
    for eta in bad_etas {
        let r = draw(&hucrl, &good, eta, g);
        assert!(
            matches!(r, Err(ModelError::InvalidParameter { name: "eta", .. })),
            "{eta:?}: {r:?}"
        );
    }
    for beta in [-1.0, f64::NAN, f64::INFINITY] {
        let r = draw(&Rule::Hucrl { beta }, &good, Some(&ok_eta), g);
        assert!(matches!(r, Err(ModelError::InvalidParameter { name: "beta", .. })));
    }

    // Indefinite covariance at point 1: the pivot in the flattened outputs is reported.
    let mut p = good.clone();
    let bad = [1.0, 2.0, 0.0, 2.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    p.cov[9..18].copy_from_slice(&bad);
    match draw(&Rule::Sample, &p, None, g) {
        Err(ModelError::NotPositiveDefinite { index, .. }) => assert_eq!(index, 3 + 1),
        other => panic!("indefinite Σ gave {other:?}"),
    }
    match draw(&hucrl, &p, Some(&ok_eta), g) {
        Err(ModelError::NotPositiveDefinite { index, .. }) => assert_eq!(index, 3 + 1),
        other => panic!("indefinite Σ_ss gave {other:?}"),
    }

    // Overflowing results are reported, never returned.
    let p = Prediction {
        n: 1,
        t: 1,
        mean: vec![0.0],
        cov: vec![f64::MAX / 2.0],
    };
    let r = draw(&hot_gp(0.99, 1.0, false, RewardScale::Variance), &p, None, g);
    assert!(matches!(r, Err(ModelError::NonFinite { .. })), "{r:?}");

    // Random search: reward_at must return n finite rewards; its errors propagate.
    let d = 2;
    let wrong_len = hucrl_random_search(&good, 0.1, 2, 0.1, |_| Ok(vec![0.0; 4]), g);
    assert!(matches!(wrong_len, Err(ModelError::Dimension { .. })));
    let nan = hucrl_random_search(&good, 0.1, 2, 0.1, |c| Ok(vec![f64::NAN; c.len() / d]), g);
    assert!(matches!(nan, Err(ModelError::NonFinite { .. })));
    let fails = hucrl_random_search(&good, 0.1, 2, 0.1, |_| Err(ModelError::NotFitted), g);
    assert_eq!(fails, Err(ModelError::NotFitted));
    let bad_clip = hucrl_random_search(&good, 0.1, 2, f64::NAN, |_| Ok(vec![0.0; 5]), g);
    assert!(matches!(
        bad_clip,
        Err(ModelError::InvalidParameter { name: "clip", .. })
    ));
}

#[test]
fn same_seed_same_draws() {
    let pred = random_prediction(20, 4, &mut rng(23));
    let eta = vec![-0.25; 20 * 3];
    let rules = [
        Rule::Mean,
        Rule::Sample,
        hot_gp(0.1, 1.0, false, RewardScale::StdDev),
        hot_gp(0.3, 0.95, true, RewardScale::Variance),
        Rule::OptimisticIndependent {
            q_lo: 0.5,
            q_hi: 1.0,
            reward_scale: RewardScale::StdDev,
        },
        Rule::Hucrl { beta: 0.5 },
    ];
    for rule in &rules {
        let a = draw(rule, &pred, Some(&eta), &mut rng(24)).expect("valid");
        let b = draw(rule, &pred, Some(&eta), &mut rng(24)).expect("valid");
        assert_eq!(a, b, "{rule:?}");
        let random = !matches!(rule, Rule::Mean | Rule::Hucrl { .. });
        if random {
            let c = draw(rule, &pred, Some(&eta), &mut rng(25)).expect("valid");
            assert_ne!(a, c, "{rule:?}");
        }
    }
}

#[test]
fn reward_only_outputs_work() {
    // t = 1: no state dimensions at all.
    let p = Prediction {
        n: 3,
        t: 1,
        mean: vec![0.0, 1.0, 2.0],
        cov: vec![1.0, 4.0, 0.25],
    };
    let rules = [
        Rule::Mean,
        Rule::Sample,
        hot_gp(0.5, 1.0, true, RewardScale::StdDev),
        Rule::OptimisticIndependent {
            q_lo: 0.5,
            q_hi: 1.0,
            reward_scale: RewardScale::StdDev,
        },
        Rule::Hucrl { beta: 0.5 },
    ];
    for rule in &rules {
        let y = draw(rule, &p, Some(&[]), &mut rng(26)).expect("valid");
        assert_eq!(y.len(), 3);
        assert!(y.iter().all(|v| v.is_finite()));
    }
}

#[test]
fn rules_round_trip_through_serde() {
    let rules = [
        Rule::Mean,
        Rule::Sample,
        hot_gp(0.1, 1.0, true, RewardScale::Variance),
        Rule::OptimisticIndependent {
            q_lo: 0.2,
            q_hi: 0.9,
            reward_scale: RewardScale::StdDev,
        },
        Rule::Hucrl { beta: 0.001 },
    ];
    for rule in rules {
        let s = serde_json::to_string(&rule).expect("serializable");
        let back: Rule = serde_json::from_str(&s).expect("deserializable");
        assert_eq!(back, rule, "{s}");
    }
    let parsed: Rule = serde_json::from_str(r#"{"hot_gp": {"q_lo": 0.1, "q_hi": 1.0}}"#).expect("defaults");
    assert_eq!(parsed, hot_gp(0.1, 1.0, false, RewardScale::StdDev));
    let parsed: Rule = serde_json::from_str(r#""mean""#).expect("unit variant");
    assert_eq!(parsed, Rule::Mean);
}

/// Timing, not a test of behaviour: `cargo test -p hotgp-model --release sampling::tests::timing
/// -- --ignored --nocapture`.
#[test]
#[ignore]
fn timing() {
    let pred = random_prediction(1000, 18, &mut rng(27));
    let eta = vec![0.1; 1000 * 17];
    let rules = [
        ("mean", Rule::Mean),
        ("hot_gp", hot_gp(0.3, 1.0, false, RewardScale::StdDev)),
        (
            "optimistic_independent",
            Rule::OptimisticIndependent {
                q_lo: 0.3,
                q_hi: 1.0,
                reward_scale: RewardScale::StdDev,
            },
        ),
        ("hot_gp+state", hot_gp(0.3, 1.0, true, RewardScale::StdDev)),
        ("sample", Rule::Sample),
        ("hucrl", Rule::Hucrl { beta: 0.5 }),
    ];
    let mut g = rng(28);
    for (name, rule) in &rules {
        let reps = 200;
        let mut best = f64::INFINITY;
        let start_all = std::time::Instant::now();
        for _ in 0..reps {
            let start = std::time::Instant::now();
            let y = draw(rule, &pred, Some(&eta), &mut g).expect("valid");
            best = best.min(start.elapsed().as_secs_f64());
            std::hint::black_box(y);
        }
        let mean = start_all.elapsed().as_secs_f64() / f64::from(reps);
        eprintln!(
            "{name:>24}: n=1000 t=18  best {:8.1} µs  mean {:8.1} µs",
            best * 1e6,
            mean * 1e6
        );
    }
}

#[test]
fn finiteness_scan_catches_every_position() {
    for len in 0..20 {
        let v = vec![1.5; len];
        assert!(check::ensure_finite(&v, "v").is_ok());
        for pos in 0..len {
            for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
                let mut w = v.clone();
                w[pos] = bad;
                assert_eq!(check::ensure_finite(&w, "v"), Err(ModelError::NonFinite { what: "v" }));
            }
        }
    }
}
