//! Invariants and finite-difference checks of the LMC GP.

use faer::Mat;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::fit::{closed_form_sweep_for_tests, variational_optimum_for_tests};
use super::*;

fn random_params(l: Layout, rng: &mut ChaCha8Rng) -> GpParams {
    let mut p = GpParams::zeros(l, 1e-4);
    for q in 0..l.q {
        let lat = Latent {
            kernel: Matern52 {
                scale: 0.5 + rng.random::<f64>(),
                lengthscale: (0..l.d).map(|_| 0.6 + rng.random::<f64>()).collect(),
            },
            z: Mat::<f64>::from_fn(l.m, l.d, |_, _| 2.0 * rng.random::<f64>() - 1.0),
            m: (0..l.m).map(|_| rng.random::<f64>() - 0.5).collect(),
            c: Mat::<f64>::from_fn(l.m, l.m, |i, j| {
                if i == j {
                    0.5 + 0.5 * rng.random::<f64>()
                } else if i > j {
                    0.2 * (rng.random::<f64>() - 0.5)
                } else {
                    0.0
                }
            }),
        };
        p.set_latent(q, &lat);
    }
    p.set_mix(&Mat::<f64>::from_fn(l.q, l.t, |_, _| rng.random::<f64>() - 0.5));
    p.set_noise(&Noise {
        task: (0..l.t).map(|_| 0.1 + 0.2 * rng.random::<f64>()).collect(),
        global: 0.05,
        factor: Mat::<f64>::from_fn(l.t, l.r, |_, _| 0.3 * (rng.random::<f64>() - 0.5)),
    });
    p
}

fn data(n: usize, d: usize, t: usize, rng: &mut ChaCha8Rng) -> (Mat<f64>, Mat<f64>) {
    let x = Mat::<f64>::from_fn(n, d, |_, _| 2.0 * rng.random::<f64>() - 1.0);
    let y = Mat::<f64>::from_fn(n, t, |i, k| {
        (x[(i, 0)] * (k + 1) as f64).sin() + 0.3 * rng.random::<f64>()
    });
    (x, y)
}

/// Every parameter group: kernel scale and lengthscales, inducing inputs, variational
/// mean and factor, mixing matrix, task/global noise and the correlated-noise factor.
#[test]
fn elbo_gradient_matches_central_differences_for_every_parameter() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let l = Layout {
        d: 3,
        t: 3,
        q: 2,
        m: 4,
        r: 2,
    };
    let p = random_params(l, &mut rng);
    let (x, y) = data(7, l.d, l.t, &mut rng);
    let jit = Jitter {
        kzz: 1e-6,
        max: 1e-6,
        latent: 0.0,
        output: 1e-3,
    };
    let mut g = vec![0.0; l.len()];
    elbo(&p, x.as_ref(), y.as_ref(), 20.0, jit, Some(&mut g)).unwrap();
    let (_, _, _, _, co) = l.latent_fields();
    let h = 1e-5;
    let mut checked = 0;
    for i in 0..l.len() {
        let in_latent = i < l.mix();
        if in_latent {
            let off = i % l.latent_len();
            if off >= co {
                let (r, c) = ((off - co) % l.m, (off - co) / l.m);
                if r < c {
                    assert_eq!(g[i], 0.0, "upper triangle of C must get no gradient");
                    continue;
                }
            }
        }
        let (mut pp, mut pm) = (p.clone(), p.clone());
        pp.flat[i] += h;
        pm.flat[i] -= h;
        let fp = elbo(&pp, x.as_ref(), y.as_ref(), 20.0, jit, None).unwrap().elbo;
        let fm = elbo(&pm, x.as_ref(), y.as_ref(), 20.0, jit, None).unwrap().elbo;
        let fd = -(fp - fm) / (2.0 * h);
        assert!(
            (fd - g[i]).abs() <= 1e-6 * (1.0 + fd.abs()),
            "param {i}: fd {fd:e} analytic {:e}",
            g[i]
        );
        checked += 1;
    }
    // 2 latents × (1 + 3 + 12 + 4 + 10 lower-C) + 6 (A) + 3 + 1 + 6 (noise).
    assert_eq!(checked, 76);
}

/// Exact GP log marginal likelihood of one output: y ~ N(0, s a² K + σ² I).
fn exact_lml_and_mean(x: &Mat<f64>, y: &[f64], k: &Matern52, a: f64, s2: f64, xs: &Mat<f64>) -> (f64, Vec<f64>) {
    let n = x.nrows();
    let mut kk = k.matrix_only(x.as_ref(), x.as_ref());
    for j in 0..n {
        for i in 0..n {
            kk[(i, j)] *= a * a;
        }
        kk[(j, j)] += s2;
    }
    let ch = crate::linalg::cholesky_jittered(kk.as_ref(), 0.0, 0.0).unwrap();
    let mut alpha = Mat::<f64>::from_fn(n, 1, |i, _| y[i]);
    crate::linalg::solve_lower(ch.l.as_ref(), &mut alpha);
    let quad: f64 = (0..n).map(|i| alpha[(i, 0)].powi(2)).sum();
    let logdet: f64 = (0..n).map(|i| 2.0 * ch.l[(i, i)].ln()).sum();
    crate::linalg::solve_lower_transpose(ch.l.as_ref(), &mut alpha);
    let ksx = k.matrix_only(xs.as_ref(), x.as_ref());
    let mean = (0..xs.nrows())
        .map(|i| a * a * (0..n).map(|j| ksx[(i, j)] * alpha[(j, 0)]).sum::<f64>())
        .collect();
    (
        -0.5 * (quad + logdet + n as f64 * (2.0 * std::f64::consts::PI).ln()),
        mean,
    )
}

/// With Z = X and the optimal q(v), the sparse bound is tight: the ELBO equals the exact
/// log marginal likelihood and predictions equal the exact GP's; with fewer inducing
/// points the ELBO stays below it.
#[test]
fn sparse_gp_with_inducing_at_data_equals_exact_gp_and_bounds_it_otherwise() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let n = 25;
    let (x, y) = data(n, 2, 1, &mut rng);
    let yv: Vec<f64> = (0..n).map(|i| y[(i, 0)]).collect();
    let kern = Matern52 {
        scale: 1.2,
        lengthscale: vec![0.7, 1.1],
    };
    let (a, tau, g) = (0.9, 0.08, 0.02);
    let xs = Mat::<f64>::from_fn(5, 2, |_, _| rng.random::<f64>());
    let (lml, exact_mean) = exact_lml_and_mean(&x, &yv, &kern, a, tau + g, &xs);
    let jit = Jitter {
        kzz: 1e-10,
        max: 1e-10,
        latent: 0.0,
        output: 0.0,
    };
    for m in [n, 8] {
        let l = Layout {
            d: 2,
            t: 1,
            q: 1,
            m,
            r: 0,
        };
        let mut p = GpParams::zeros(l, 1e-6);
        let z = Mat::<f64>::from_fn(m, 2, |i, k| x[(i, k)]);
        p.set_latent(
            0,
            &Latent {
                kernel: kern.clone(),
                z,
                m: vec![0.0; m],
                c: Mat::identity(m, m),
            },
        );
        p.set_mix(&Mat::from_fn(1, 1, |_, _| a));
        p.set_noise(&Noise {
            task: vec![tau],
            global: g,
            factor: Mat::zeros(1, 0),
        });
        closed_form_sweep_for_tests(&mut p, x.as_ref(), y.as_ref(), n as f64, jit);
        let e = elbo(&p, x.as_ref(), y.as_ref(), n as f64, jit, None).unwrap().elbo * n as f64;
        if m == n {
            assert!((e - lml).abs() < 1e-7 * lml.abs().max(1.0), "elbo {e} lml {lml}");
            let pred = GpPredictor::new(&p, jit).unwrap().predict(xs.as_ref());
            for (i, em) in exact_mean.iter().enumerate() {
                assert!((pred.mean[i] - em).abs() < 1e-7, "mean {i}: {} vs {em}", pred.mean[i]);
            }
        } else {
            assert!(e < lml, "bound violated: elbo {e} > lml {lml}");
        }
    }
}

/// One closed-form sweep on random parameters with `q` latents over `n` points: the
/// layout, the ELBO before and after, and the ELBO gradient after.
fn sweep_case(q: usize, n: usize, seed: u64) -> (Layout, f64, f64, Vec<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let l = Layout {
        d: 2,
        t: 3,
        q,
        m: 5,
        r: 1,
    };
    let mut p = random_params(l, &mut rng);
    let (x, y) = data(n, l.d, l.t, &mut rng);
    let jit = Jitter {
        kzz: 1e-6,
        max: 1e-6,
        latent: 0.0,
        output: 0.0,
    };
    let nd = n as f64;
    let before = elbo(&p, x.as_ref(), y.as_ref(), nd, jit, None).unwrap().elbo;
    closed_form_sweep_for_tests(&mut p, x.as_ref(), y.as_ref(), nd, jit);
    let mut g = vec![0.0; l.len()];
    let after = elbo(&p, x.as_ref(), y.as_ref(), nd, jit, Some(&mut g)).unwrap().elbo;
    (l, before, after, g)
}

/// Largest |gradient| over latent `q`'s variational parameters (m and C).
fn variational_grad_max(l: Layout, g: &[f64], q: usize) -> f64 {
    let (_, _, _, mo, _) = l.latent_fields();
    let base = l.latent(q);
    g[base + mo..base + l.latent_len()]
        .iter()
        .fold(0.0f64, |a, v| a.max(v.abs()))
}

/// The closed-form sweep maximizes the ELBO over q(v): the gradient w.r.t. the
/// variational parameters vanishes after a sweep on a single latent.
#[test]
fn closed_form_update_is_a_stationary_point_for_one_latent() {
    let (l, before, after, g) = sweep_case(1, 30, 8);
    assert!(after > before);
    let gmax = variational_grad_max(l, &g, 0);
    assert!(gmax < 1e-8, "variational gradient {gmax:e}");
}

/// With several latents the sweep is Gauss–Seidel: the last latent's update sees every
/// earlier latent's new mean (through the running residual), so after the sweep the
/// ELBO is stationary in the last latent's q(v), and it never went down.
#[test]
fn closed_form_sweep_over_several_latents_ends_stationary_in_the_last() {
    let (l, before, after, g) = sweep_case(3, 40, 21);
    assert!(after > before, "{after} <= {before}");
    let gmax = variational_grad_max(l, &g, l.q - 1);
    assert!(gmax < 1e-8, "last latent's variational gradient {gmax:e}");
    // The first latent was updated against the others' old means: not stationary now.
    let first = variational_grad_max(l, &g, 0);
    assert!(
        first > 1e-6,
        "first latent's gradient {first:e}: the sweep did not couple them"
    );
}

/// Batched prediction equals the same formulas evaluated point by point from the ELBO's
/// forward pass (mean and marginal variances), and the covariance is symmetric PD.
#[test]
fn predictor_matches_the_training_forward_pass() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let l = Layout {
        d: 3,
        t: 4,
        q: 3,
        m: 6,
        r: 2,
    };
    let p = random_params(l, &mut rng);
    let (x, _) = data(9, l.d, l.t, &mut rng);
    let jit = Jitter {
        kzz: 1e-6,
        max: 1e-6,
        latent: 0.0,
        output: 1e-4,
    };
    let pred = GpPredictor::new(&p, jit).unwrap().predict(x.as_ref());
    let a = p.mix();
    let sn = p.noise().covariance();
    for i in 0..x.nrows() {
        let xi = x.subrows(i, 1);
        let fw: Vec<_> = (0..l.q)
            .map(|q| p.latent(q).forward(xi, jit.kzz, jit.max, 0.0).unwrap())
            .collect();
        for r in 0..l.t {
            let m: f64 = (0..l.q).map(|q| a[(q, r)] * fw[q].mean[0]).sum();
            assert!((pred.mean_of(i)[r] - m).abs() < 1e-10);
            for c in 0..l.t {
                let mut v: f64 = (0..l.q).map(|q| a[(q, r)] * a[(q, c)] * fw[q].var[0]).sum();
                v += sn[(r, c)] + if r == c { jit.output } else { 0.0 };
                assert!((pred.cov_of(i)[r * l.t + c] - v).abs() < 1e-10);
            }
        }
    }
}

/// The joint variational optimum with several coupled latents (correlated noise, dense
/// mixing) zeroes the gradient of every variational parameter at once, and no
/// Gauss–Seidel sweep can improve on it.
#[test]
fn variational_optimum_is_a_joint_stationary_point() {
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    let l = Layout {
        d: 2,
        t: 4,
        q: 3,
        m: 6,
        r: 2,
    };
    let mut p = random_params(l, &mut rng);
    let (x, y) = data(40, l.d, l.t, &mut rng);
    let jit = Jitter {
        kzz: 1e-6,
        max: 1e-6,
        latent: 0.0,
        output: 0.0,
    };
    // num_data ≠ n: the scale N/n enters every block.
    let num_data = 55.0;
    let before = elbo(&p, x.as_ref(), y.as_ref(), num_data, jit, None).unwrap().elbo;
    variational_optimum_for_tests(&mut p, x.as_ref(), y.as_ref(), num_data, jit);
    let mut g = vec![0.0; l.len()];
    let at = elbo(&p, x.as_ref(), y.as_ref(), num_data, jit, Some(&mut g))
        .unwrap()
        .elbo;
    assert!(at > before);
    let (_, _, _, mo, _) = l.latent_fields();
    for q in 0..l.q {
        let b = l.latent(q);
        let gmax = g[b + mo..b + l.latent_len()].iter().fold(0.0f64, |a, v| a.max(v.abs()));
        assert!(gmax < 1e-8, "latent {q}: variational gradient {gmax:e}");
    }
    let mut swept = p.clone();
    closed_form_sweep_for_tests(&mut swept, x.as_ref(), y.as_ref(), num_data, jit);
    let after = elbo(&swept, x.as_ref(), y.as_ref(), num_data, jit, None).unwrap().elbo;
    assert!((after - at).abs() < 1e-10, "sweep moved the optimum: {at} → {after}");
}

/// The profile ELBO F(θ) = max_v L(θ, v) has gradient ∂L/∂θ at the optimal v (envelope
/// theorem): what the L-BFGS fit uses. Checked against central differences of F itself,
/// re-solving q(v) at each perturbed θ, for a coordinate of every hyperparameter group.
#[test]
fn profile_elbo_gradient_matches_central_differences() {
    let mut rng = ChaCha8Rng::seed_from_u64(32);
    let l = Layout {
        d: 2,
        t: 3,
        q: 2,
        m: 5,
        r: 1,
    };
    let mut p = random_params(l, &mut rng);
    let (x, y) = data(30, l.d, l.t, &mut rng);
    let jit = Jitter {
        kzz: 1e-6,
        max: 1e-6,
        latent: 0.0,
        output: 0.0,
    };
    let n = x.nrows() as f64;
    let profile = |p: &GpParams| -> f64 {
        let mut p = p.clone();
        variational_optimum_for_tests(&mut p, x.as_ref(), y.as_ref(), n, jit);
        elbo(&p, x.as_ref(), y.as_ref(), n, jit, None).unwrap().elbo
    };
    variational_optimum_for_tests(&mut p, x.as_ref(), y.as_ref(), n, jit);
    let mut g = vec![0.0; l.len()];
    elbo(&p, x.as_ref(), y.as_ref(), n, jit, Some(&mut g)).unwrap();
    let (os, ls, zo, _, _) = l.latent_fields();
    let coords = [
        l.latent(0) + os,
        l.latent(1) + ls + 1,
        l.latent(0) + zo + 3,
        l.mix() + 2,
        l.task_noise() + 1,
        l.global_noise(),
        l.noise_factor() + 2,
    ];
    for &k in &coords {
        let h = 1e-5;
        let (mut hi, mut lo) = (p.clone(), p.clone());
        hi.flat[k] += h;
        lo.flat[k] -= h;
        let fd = (profile(&hi) - profile(&lo)) / (2.0 * h);
        // grad is of the loss −L.
        let an = -g[k];
        assert!(
            (fd - an).abs() < 1e-6 * (1.0 + an.abs()),
            "coord {k}: fd {fd:e} vs {an:e}"
        );
    }
}

/// A full L-BFGS fit raises the ELBO well above the Adam fit with the same evaluation
/// budget and ends on a converged, finite report.
#[test]
fn lbfgs_fit_converges_and_beats_adam_on_equal_budget() {
    let mut rng = ChaCha8Rng::seed_from_u64(33);
    let (x, y) = data(120, 2, 3, &mut rng);
    let cfg = GpConfig {
        num_inducing: 15,
        noise_rank: 1,
        optimizer: GpOptimizer::Lbfgs,
        ..GpConfig::default()
    };
    let mut gp = ResidualGp::new(cfg.clone());
    let rep = gp
        .fit(x.as_ref(), y.as_ref(), &mut ChaCha8Rng::seed_from_u64(1))
        .unwrap();
    assert!(rep.converged, "L-BFGS did not converge in {} iterations", rep.epochs);
    assert!(rep.elbo.is_finite() && rep.elbo_history.windows(2).all(|w| w[1] >= w[0] - 1e-12));
    let mut adam = ResidualGp::new(GpConfig {
        optimizer: GpOptimizer::Adam,
        max_epochs: rep.evaluations,
        batch_size: 120,
        tol: -1.0,
        ..cfg
    });
    let rep_adam = adam
        .fit(x.as_ref(), y.as_ref(), &mut ChaCha8Rng::seed_from_u64(1))
        .unwrap();
    assert!(
        rep.elbo > rep_adam.elbo,
        "L-BFGS {} vs Adam {}",
        rep.elbo,
        rep_adam.elbo
    );
}

#[test]
fn bad_gp_configs_are_refused_at_creation_naming_the_field() {
    use crate::model::{Dims, HotGpModel, ModelConfig};
    let dims = Dims { state: 3, action: 1 };
    type Set = fn(&mut ModelConfig);
    let cases: [(&str, Set); 9] = [
        ("gp.num_inducing", |c| c.gp.num_inducing = 0),
        ("gp.num_latents", |c| c.gp.num_latents = Some(0)),
        ("gp.batch_size", |c| c.gp.batch_size = 0),
        ("gp.window", |c| c.gp.window = 0),
        ("gp.lr", |c| c.gp.lr = f64::NAN),
        ("gp.noise_floor", |c| c.gp.noise_floor = -1.0),
        ("gp.max_jitter", |c| c.gp.max_jitter = c.gp.kzz_jitter / 2.0),
        ("gp.init_signal_fraction", |c| c.gp.init_signal_fraction = 1.0),
        ("gp_subsample", |c| c.gp_subsample = 1),
    ];
    for (field, set) in cases {
        let mut cfg = ModelConfig::default();
        set(&mut cfg);
        match HotGpModel::new(dims, cfg) {
            Err(crate::ModelError::InvalidParameter { name, .. }) => assert_eq!(name, field),
            Err(e) => panic!("{field}: wrong error {e}"),
            Ok(_) => panic!("{field}: accepted"),
        }
    }
    assert!(HotGpModel::new(dims, ModelConfig::default()).is_ok());
}
