//! The per-point `T × T` algebra of the sampling rules: the hand-written loops of
//! `sampling::chol` against nalgebra (`DMatrix`, buffers reused, no allocation per
//! point), in interleaved rounds; printed: median times and the median of the per-round
//! ratios. Not a test. Results and the decision they support: `docs/model.md`
//! ("Per-point algebra").
//!
//! `cargo run --release -p hotgp-model --example small_linalg_bench`
//!
//! Per point, two workloads from the rules: `sample` (Cholesky of the full `T × T`
//! covariance, `y = μ + L ξ`) and `hucrl` (Cholesky of `Σ_ss`, `L_ss⁻¹ Σ_sr`, `L_ss η`
//! and their dot product: the conditioning). Both sides compute the same numbers (checked).

use std::hint::black_box;
use std::time::Instant;

use hotgp_model::sampling::chol::{add_lower_times, cholesky_jittered, forward_solve};
use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// `n` random SPD `t × t` covariances, row-major, and a standard normal vector per point.
fn problem(n: usize, t: usize, seed: u64) -> (Vec<f64>, Vec<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut cov = vec![0.0; n * t * t];
    for c in cov.chunks_exact_mut(t * t) {
        let a: Vec<f64> = (0..t * t).map(|_| rng.sample(StandardNormal)).collect();
        for i in 0..t {
            for j in 0..t {
                let s: f64 = (0..t).map(|k| a[i * t + k] * a[j * t + k]).sum();
                c[i * t + j] = s / t as f64 + if i == j { 0.1 } else { 0.0 };
            }
        }
    }
    let xi = (0..n * t).map(|_| rng.sample(StandardNormal)).collect();
    (cov, xi)
}

fn sample_hand(cov: &[f64], xi: &[f64], t: usize, out: &mut [f64]) {
    let mut l = vec![0.0; t * t];
    for ((c, x), y) in cov
        .chunks_exact(t * t)
        .zip(xi.chunks_exact(t))
        .zip(out.chunks_exact_mut(t))
    {
        cholesky_jittered(t, |a, b| c[a * t + b], &mut l).expect("SPD");
        y.fill(0.0);
        add_lower_times(&l, t, x, y);
    }
}

fn sample_nalgebra(cov: &[f64], xi: &[f64], t: usize, out: &mut [f64]) {
    let mut buf = DMatrix::<f64>::zeros(t, t);
    let mut x = DVector::<f64>::zeros(t);
    let mut y = DVector::<f64>::zeros(t);
    for ((c, xs), ys) in cov
        .chunks_exact(t * t)
        .zip(xi.chunks_exact(t))
        .zip(out.chunks_exact_mut(t))
    {
        // Row-major symmetric: read as column-major it is the same matrix.
        buf.as_mut_slice().copy_from_slice(c);
        x.as_mut_slice().copy_from_slice(xs);
        let l = buf.cholesky().expect("SPD").unpack();
        l.mul_to(&x, &mut y);
        ys.copy_from_slice(y.as_slice());
        buf = l;
    }
}

fn hucrl_hand(cov: &[f64], eta: &[f64], t: usize, out: &mut [f64]) {
    let d = t - 1;
    let mut l = vec![0.0; d * d];
    let mut w = vec![0.0; d];
    for ((c, e), y) in cov
        .chunks_exact(t * t)
        .zip(eta.chunks_exact(t))
        .zip(out.chunks_exact_mut(t))
    {
        cholesky_jittered(d, |a, b| c[a * t + b], &mut l).expect("SPD");
        y.fill(0.0);
        add_lower_times(&l, d, &e[..d], &mut y[..d]);
        for (j, wj) in w.iter_mut().enumerate() {
            *wj = c[j * t + d];
        }
        forward_solve(&l, d, &mut w);
        y[d] = w.iter().zip(&e[..d]).map(|(a, b)| a * b).sum::<f64>();
    }
}

fn hucrl_nalgebra(cov: &[f64], eta: &[f64], t: usize, out: &mut [f64]) {
    let d = t - 1;
    let mut buf = DMatrix::<f64>::zeros(d, d);
    let mut e = DVector::<f64>::zeros(d);
    let mut w = DVector::<f64>::zeros(d);
    let mut y = DVector::<f64>::zeros(d);
    for ((c, es), ys) in cov
        .chunks_exact(t * t)
        .zip(eta.chunks_exact(t))
        .zip(out.chunks_exact_mut(t))
    {
        for i in 0..d {
            for j in 0..d {
                buf[(i, j)] = c[i * t + j];
            }
            w[i] = c[i * t + d];
        }
        e.as_mut_slice().copy_from_slice(&es[..d]);
        let l = buf.cholesky().expect("SPD").unpack();
        l.mul_to(&e, &mut y);
        l.solve_lower_triangular_mut(&mut w);
        ys[..d].copy_from_slice(y.as_slice());
        ys[d] = w.dot(&e);
        buf = l;
    }
}

type Kernel = fn(&[f64], &[f64], usize, &mut [f64]);

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let rounds = 9;
    let n = 20_000;
    println!("workload  T   hand ns/pt  nalgebra ns/pt  nalgebra/hand  max |diff|  ({rounds} rounds of {n} points)");
    for t in [4usize, 11, 18, 24] {
        let (cov, xi) = problem(n, t, t as u64);
        let cases: [(&str, Kernel, Kernel); 2] = [
            ("sample", sample_hand, sample_nalgebra),
            ("hucrl", hucrl_hand, hucrl_nalgebra),
        ];
        for (name, hand, alg) in cases {
            let (mut a, mut b) = (vec![0.0; n * t], vec![0.0; n * t]);
            hand(&cov, &xi, t, &mut a);
            alg(&cov, &xi, t, &mut b);
            let diff = a.iter().zip(&b).fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
            assert!(diff < 1e-9, "{name} T {t}: results differ by {diff}");
            let (mut th, mut ta) = (Vec::new(), Vec::new());
            for _ in 0..rounds {
                let s = Instant::now();
                hand(black_box(&cov), &xi, t, &mut a);
                th.push(s.elapsed().as_secs_f64());
                let s = Instant::now();
                alg(black_box(&cov), &xi, t, &mut b);
                ta.push(s.elapsed().as_secs_f64());
            }
            let ratio = median(ta.iter().zip(&th).map(|(a, h)| a / h).collect());
            println!(
                "{name:8} {t:3} {:11.0} {:15.0} {:14.2} {diff:11.1e}",
                median(th) * 1e9 / n as f64,
                median(ta) * 1e9 / n as f64,
                ratio
            );
        }
    }
}
