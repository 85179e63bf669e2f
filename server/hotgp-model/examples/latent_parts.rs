//! Per-op timings of one latent's ELBO forward/backward at M=100, B=256, D=23 (by hand).
use std::time::Instant;

use faer::Mat;
use hotgp_model::kernel::Matern52;
use hotgp_model::linalg::{cholesky_jittered, gemm, solve_lower, solve_lower_transpose};
use hotgp_model::variational::{Latent, LatentForward};

fn time(name: &str, reps: usize, mut f: impl FnMut()) {
    for _ in 0..3 {
        f();
    }
    let t0 = Instant::now();
    for _ in 0..reps {
        f();
    }
    println!("{name:40} {:8.1} us", t0.elapsed().as_secs_f64() * 1e6 / reps as f64);
}

fn main() {
    let (m, d, b) = (100, 23, 256);
    let z = Mat::<f64>::from_fn(m, d, |i, j| ((i * 7 + j * 3) % 11) as f64 / 11.0);
    let x = Mat::<f64>::from_fn(b, d, |i, j| ((i * 5 + j * 13) % 17) as f64 / 17.0);
    let kernel = Matern52 {
        scale: 1.0,
        lengthscale: vec![1.5; d],
    };
    let c = Mat::<f64>::from_fn(m, m, |i, j| {
        if i == j {
            0.9
        } else if i > j {
            0.01
        } else {
            0.0
        }
    });
    let lat = Latent {
        kernel: kernel.clone(),
        z: z.clone(),
        m: vec![0.1; m],
        c: c.clone(),
    };
    let reps = 200;
    let mut fw = LatentForward::default();
    time("forward_into", reps, || {
        lat.forward_into(x.as_ref(), 1e-6, 1e-2, 0.0, &mut fw).unwrap()
    });
    let (mb, vb) = (vec![0.01; b], vec![0.02; b]);
    time("forward_into + backward", reps, || {
        lat.forward_into(x.as_ref(), 1e-6, 1e-2, 0.0, &mut fw).unwrap();
        std::hint::black_box(lat.backward(x.as_ref(), &mut fw, &mb, &vb, 1e-3));
    });
    let (mut k, mut psi) = (Mat::new(), Mat::new());
    time("kernel K_ZX + psi", reps, || {
        kernel.matrix_into(z.as_ref(), x.as_ref(), false, &mut k, &mut psi)
    });
    time("kernel K_ZZ + psi", reps, || {
        kernel.matrix_into(z.as_ref(), z.as_ref(), true, &mut k, &mut psi)
    });
    let kzz = kernel.matrix(z.as_ref(), z.as_ref(), true).k;
    time("cholesky", reps, || {
        std::hint::black_box(cholesky_jittered(kzz.as_ref(), 1e-6, 1e-2).unwrap());
    });
    let l = cholesky_jittered(kzz.as_ref(), 1e-6, 1e-2).unwrap().l;
    let w0 = kernel.matrix_only(z.as_ref(), x.as_ref());
    let mut w = w0.clone();
    time("solve L (M x B)", reps, || {
        w.copy_from(&w0);
        solve_lower(l.as_ref(), &mut w)
    });
    time("copy (M x B)", reps, || w.copy_from(&w0));
    time("solve Lt (M x B)", reps, || {
        w.copy_from(&w0);
        solve_lower_transpose(l.as_ref(), &mut w)
    });
    let mut mm_out = Mat::<f64>::zeros(m, m);
    let mut mb_out = Mat::<f64>::zeros(m, b);
    time("gemm M x M x B  (U W)", reps, || {
        gemm(&mut mb_out, false, c.as_ref(), w0.as_ref(), 1.0)
    });
    time("gemm M x B x M  (T Wt)", reps, || {
        gemm(&mut mm_out, false, w0.as_ref(), w0.transpose(), 1.0)
    });
    let wt = w0.transpose().to_owned();
    time("gemm M x B x M  (T Wt stored)", reps, || {
        gemm(&mut mm_out, false, w0.as_ref(), wt.as_ref(), 1.0)
    });
    let mut wt2 = Mat::<f64>::zeros(b, m);
    time("transpose copy M x B", reps, || wt2.copy_from(w0.transpose()));
    let cu = Mat::<f64>::from_fn(m, 2 * m, |i, j| if j < m { c[(i, j)] } else { c[(j - m, i)] });
    let mut mm2 = Mat::<f64>::zeros(m, 2 * m);
    time("gemm M x M x 2M", reps, || {
        gemm(&mut mm2, false, c.as_ref(), cu.as_ref(), 1.0)
    });
    time("gemm M x M x M", reps, || {
        gemm(&mut mm_out, false, c.as_ref(), c.transpose(), 1.0)
    });
    let mut p = kzz.clone();
    time("solve Lt (M x M)", reps, || {
        p.copy_from(&kzz);
        solve_lower_transpose(l.as_ref(), &mut p)
    });
}
