use std::time::Instant;
use candle_core::{Device, Tensor};
use faer::{Mat, MatMut, MatRef, Par, Accum};
fn main() -> candle_core::Result<()> {
    let (m, k, n) = (1000, 200, 200);
    let a: Vec<f64> = (0..m * k).map(|i| (i as f64).sin()).collect();
    let b: Vec<f64> = (0..k * n).map(|i| (i as f64).cos()).collect();
    let mut c = vec![0.0; m * n];
    let t0 = Instant::now();
    let mut s = 0.0;
    for _ in 0..10 { for v in &a[..256*200] { s += v.exp(); } }
    println!("FIRST plain exp loop 256x200: {:.3} ms {s}", t0.elapsed().as_secs_f64() * 100.0);
    for (name, par) in [("seq", Par::Seq), ("rayon", Par::rayon(0))] {
        let t0 = Instant::now();
        for _ in 0..10 {
            faer::linalg::matmul::matmul(MatMut::from_row_major_slice_mut(&mut c, m, n), Accum::Replace,
                MatRef::from_row_major_slice(&a, m, k), MatRef::from_row_major_slice(&b, k, n), 1.0, par);
        }
        println!("faer row-major {name}: {:.3} ms", t0.elapsed().as_secs_f64() * 100.0);
        let am = Mat::from_fn(m, k, |i, j| a[i * k + j]);
        let bm = Mat::from_fn(k, n, |i, j| b[i * n + j]);
        let mut cm = Mat::<f64>::zeros(m, n);
        let t0 = Instant::now();
        for _ in 0..10 {
            faer::linalg::matmul::matmul(cm.as_mut(), Accum::Replace, am.as_ref(), bm.as_ref(), 1.0, par);
        }
        println!("faer col-major {name}: {:.3} ms", t0.elapsed().as_secs_f64() * 100.0);
    }
    unsafe { std::arch::x86_64::_mm256_zeroupper(); }
    let ta = Tensor::from_slice(&a, (m, k), &Device::Cpu)?;
    let tb = Tensor::from_slice(&b, (k, n), &Device::Cpu)?;
    let t0 = Instant::now();
    for _ in 0..10 { std::hint::black_box(ta.matmul(&tb)?); }
    println!("candle matmul: {:.3} ms", t0.elapsed().as_secs_f64() * 100.0);
    let t0 = Instant::now();
    for _ in 0..10 { std::hint::black_box(ta.silu()?); }
    println!("candle silu 1000x200: {:.3} ms", t0.elapsed().as_secs_f64() * 100.0);
    let t0 = Instant::now();
    for _ in 0..10 { std::hint::black_box(ta.exp()?); }
    println!("candle exp 1000x200: {:.3} ms", t0.elapsed().as_secs_f64() * 100.0);
    let ts = Tensor::from_slice(&a[..256 * 200], (256, 200), &Device::Cpu)?;
    let t0 = Instant::now();
    for _ in 0..10 { std::hint::black_box(ts.exp()?); }
    println!("candle exp 256x200: {:.3} ms", t0.elapsed().as_secs_f64() * 100.0);
    let t0 = Instant::now();
    for _ in 0..10 { std::hint::black_box((&ts + &ts)?); }
    println!("candle add 256x200: {:.3} ms", t0.elapsed().as_secs_f64() * 100.0);
    let t0 = Instant::now();
    let mut s = 0.0;
    for _ in 0..10 { for v in &a[..256*200] { s += v.exp(); } }
    println!("plain exp loop (dirty) 256x200: {:.3} ms {s}", t0.elapsed().as_secs_f64() * 100.0);
    unsafe { std::arch::x86_64::_mm256_zeroupper(); }
    let t0 = Instant::now();
    let mut s = 0.0;
    for _ in 0..10 { for v in &a[..256*200] { s += v.exp(); } }
    println!("plain exp loop after vzeroupper 256x200: {:.3} ms {s}", t0.elapsed().as_secs_f64() * 100.0);
    Ok(())
}
