//! Micro-timings of the building blocks (for profiling by hand).
use std::time::Instant;

use faer::Mat;
use hotgp_model::kernel::Matern52;
use hotgp_model::linalg::{cholesky_jittered, gemm};

fn main() {
    let (m, d, b) = (100, 23, 1000);
    let z = Mat::<f64>::from_fn(m, d, |i, j| ((i * 7 + j * 3) % 11) as f64 / 11.0);
    let x = Mat::<f64>::from_fn(b, d, |i, j| ((i * 5 + j * 13) % 17) as f64 / 17.0);
    let k = Matern52 {
        scale: 1.0,
        lengthscale: vec![4.8; d],
    };
    let reps = 50;
    let t0 = Instant::now();
    for _ in 0..reps {
        std::hint::black_box(k.matrix_only(z.as_ref(), x.as_ref()));
    }
    println!(
        "kernel {m}x{b}: {:.3} ms",
        t0.elapsed().as_secs_f64() * 1e3 / reps as f64
    );
    // Distances alone, then with the Matérn fill (k and ψ), into reused buffers.
    let (mut kb, mut psi) = (Mat::<f64>::new(), Mat::<f64>::new());
    let t0 = Instant::now();
    for _ in 0..reps {
        k.sq_dist_into(z.as_ref(), x.as_ref(), false, &mut kb);
    }
    let t_dist = t0.elapsed().as_secs_f64() / reps as f64;
    let t0 = Instant::now();
    for _ in 0..reps {
        k.matrix_into(z.as_ref(), x.as_ref(), false, &mut kb, &mut psi);
    }
    let t_all = t0.elapsed().as_secs_f64() / reps as f64;
    println!(
        "sq_dist {m}x{b}: {:.3} ms; with fill: {:.3} ms ({:.2} ns per entry for the fill)",
        t_dist * 1e3,
        t_all * 1e3,
        (t_all - t_dist) * 1e9 / (m * b) as f64
    );
    let kzz = k.matrix(z.as_ref(), z.as_ref(), true).k;
    let t0 = Instant::now();
    for _ in 0..reps {
        std::hint::black_box(cholesky_jittered(kzz.as_ref(), 1e-6, 1e-2).unwrap());
    }
    println!("cholesky {m}: {:.3} ms", t0.elapsed().as_secs_f64() * 1e3 / reps as f64);
    let kx = k.matrix_only(z.as_ref(), x.as_ref());
    let mut out = Mat::<f64>::zeros(m, b);
    let t0 = Instant::now();
    for _ in 0..reps {
        gemm(&mut out, false, kzz.as_ref(), kx.as_ref(), 1.0);
    }
    let s = t0.elapsed().as_secs_f64() / reps as f64;
    println!(
        "gemm {m}x{m}x{b}: {:.3} ms ({:.1} GFLOP/s)",
        s * 1e3,
        2.0 * (m * m * b) as f64 / s / 1e9
    );
}
