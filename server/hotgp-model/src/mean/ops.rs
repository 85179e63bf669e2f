//! Fused candle ops of the MLP, each one pass over its data: a linear layer
//! (`x · W + b` in one GEMM), SiLU and the log-variance soft clamp, with backward passes.

use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Shape, Tensor};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, Par};

use super::matmul::{clear_upper_registers, operand, MatMul};
use crate::vexp;

/// The contiguous f64 values of a tensor's storage.
fn values<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> candle_core::Result<&'a [f64]> {
    let CpuStorage::F64(v) = s else {
        bail!("{what}: only f64 is supported");
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => bail!("{what}: expected a contiguous tensor"),
    }
}

/// `x · W + b` for `x: n × k`, `W: k × m`, `b: m`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Linear {
    /// Threads of the GEMMs.
    pub par: Par,
}

impl CustomOp3 for Linear {
    fn name(&self) -> &'static str {
        "hotgp-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (CpuStorage::F64(x), CpuStorage::F64(w)) = (s1, s2) else {
            bail!("hotgp linear: only f64 is supported");
        };
        let (x, n, k) = operand(x, l1)?;
        let (w, k2, m) = operand(w, l2)?;
        let b = values(s3, l3, "hotgp linear bias")?;
        if k != k2 || b.len() != m {
            bail!("hotgp linear: shapes {n}×{k} · {k2}×{m} + {} do not match", b.len());
        }
        let mut out = Vec::with_capacity(n * m);
        for _ in 0..n {
            out.extend_from_slice(b);
        }
        if n * m > 0 && k > 0 {
            let dst = MatMut::from_row_major_slice_mut(&mut out, n, m);
            matmul(dst, Accum::Add, x.view(n, k), w.view(k, m), 1.0, self.par);
            clear_upper_registers();
        }
        Ok((CpuStorage::F64(out), Shape::from((n, m))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let mm = MatMul { par: self.par };
        let gx = if x.track_op() {
            Some(grad.apply_op2_no_bwd(&w.t()?, &mm)?)
        } else {
            None
        };
        let gw = x.t()?.apply_op2_no_bwd(grad, &mm)?;
        Ok((gx, Some(gw), Some(grad.apply_op1_no_bwd(&ColumnSums)?)))
    }
}

/// Column sums of a 2-D f64 tensor (the bias gradient), one row-major pass.
struct ColumnSums;

impl CustomOp1 for ColumnSums {
    fn name(&self) -> &'static str {
        "hotgp-column-sums"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let CpuStorage::F64(v) = s else {
            bail!("hotgp column sums: only f64 is supported");
        };
        let (g, n, m) = operand(v, l)?;
        let g = g.view(n, m);
        let mut out = vec![0.0; m];
        for i in 0..n {
            for (j, o) in out.iter_mut().enumerate() {
                *o += g[(i, j)];
            }
        }
        Ok((CpuStorage::F64(out), Shape::from(m)))
    }
}

fn sigmoid(z: f64) -> f64 {
    1.0 / (1.0 + (-z).exp())
}

/// `log(1 + eᶻ)`, stable for any `z`.
fn softplus(z: f64) -> f64 {
    z.max(0.0) + (-z.abs()).exp().ln_1p()
}

/// Applies `f` element-wise to a contiguous f64 tensor.
fn map1(s: &CpuStorage, l: &Layout, what: &str, f: impl Fn(f64) -> f64) -> candle_core::Result<(CpuStorage, Shape)> {
    let v = values(s, l, what)?;
    Ok((CpuStorage::F64(v.iter().map(|&z| f(z)).collect()), l.shape().clone()))
}

/// `grad ⊙ f'(arg)` for contiguous f64 tensors of the same shape.
struct Chain<F> {
    name: &'static str,
    df: F,
}

impl<F: Fn(f64) -> f64> CustomOp2 for Chain<F> {
    fn name(&self) -> &'static str {
        self.name
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let z = values(s1, l1, self.name)?;
        let g = values(s2, l2, self.name)?;
        if z.len() != g.len() {
            bail!("{}: argument and gradient sizes differ", self.name);
        }
        let out = z.iter().zip(g).map(|(&z, &g)| g * (self.df)(z)).collect();
        Ok((CpuStorage::F64(out), l1.shape().clone()))
    }
}

fn chain(arg: &Tensor, grad: &Tensor, name: &'static str, df: impl Fn(f64) -> f64) -> candle_core::Result<Tensor> {
    arg.apply_op2_no_bwd(&grad.contiguous()?, &Chain { name, df })
}

/// SiLU `z · σ(z)`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Silu;

impl CustomOp1 for Silu {
    fn name(&self) -> &'static str {
        "hotgp-silu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        map1(s, l, "hotgp silu", |z| z / (1.0 + vexp::exp(-z)))
    }

    /// `silu'(z) = σ(z) · (1 + z · (1 − σ(z)))`, with `σ(z) = silu(z) / z` read off the
    /// forward result (no second `exp`).
    fn bwd(&self, arg: &Tensor, res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(arg.apply_op3_no_bwd(res, &grad.contiguous()?, &SiluGrad)?))
    }
}

/// `grad ⊙ silu'(z)` from `z`, `silu(z)` and `grad`.
struct SiluGrad;

impl CustomOp3 for SiluGrad {
    fn name(&self) -> &'static str {
        "hotgp-silu-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let z = values(s1, l1, "hotgp silu grad")?;
        let y = values(s2, l2, "hotgp silu grad")?;
        let g = values(s3, l3, "hotgp silu grad")?;
        if z.len() != y.len() || z.len() != g.len() {
            bail!("hotgp silu grad: sizes differ");
        }
        let out = z
            .iter()
            .zip(y)
            .zip(g)
            .map(|((&z, &y), &g)| {
                let s = if z == 0.0 { 0.5 } else { y / z };
                g * s * (1.0 + z * (1.0 - s))
            })
            .collect();
        Ok((CpuStorage::F64(out), l1.shape().clone()))
    }
}

/// The reference soft clamp of the log-variance: `u = max − softplus(max − z)`, then
/// `min + softplus(u − min)`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct SoftClamp {
    /// Lower soft bound.
    pub min: f64,
    /// Upper soft bound.
    pub max: f64,
}

impl SoftClamp {
    fn upper(&self, z: f64) -> f64 {
        self.max - softplus(self.max - z)
    }

    fn apply(&self, z: f64) -> f64 {
        self.min + softplus(self.upper(z) - self.min)
    }
}

impl CustomOp1 for SoftClamp {
    fn name(&self) -> &'static str {
        "hotgp-soft-clamp"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        map1(s, l, "hotgp soft clamp", |z| self.apply(z))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> candle_core::Result<Option<Tensor>> {
        let c = *self;
        let d = move |z: f64| sigmoid(c.upper(z) - c.min) * sigmoid(c.max - z);
        Ok(Some(chain(arg, grad, "hotgp soft clamp grad", d)?))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn max_diff(a: &Tensor, b: &Tensor) -> candle_core::Result<f64> {
        (a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f64>()
    }

    #[test]
    fn fused_ops_match_candle_composites_forward_and_backward() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let x = Var::from_vec((0..12).map(|i| (i as f64 * 1.3).sin() * 3.0).collect(), (4, 3), &dev)?;
        let w = Var::from_vec((0..15).map(|i| (i as f64 * 0.7).cos()).collect(), (3, 5), &dev)?;
        let b = Var::from_vec((0..5).map(|i| i as f64 - 2.0).collect(), 5, &dev)?;
        let wt = Tensor::from_vec((0..20).map(|i| (i as f64).sin()).collect(), (4, 5), &dev)?;
        let (min, max) = (-1.0, 0.5);
        let ours = x.apply_op3(&w, &b, Linear { par: Par::Seq })?.apply_op1(Silu)?;
        let ours = ours.apply_op1(SoftClamp { min, max })?;
        let sp = |t: &Tensor| -> candle_core::Result<Tensor> { (t.exp()? + 1.0)?.log() };
        let theirs = x.matmul(&w)?.broadcast_add(&b)?.silu()?;
        let upper = sp(&theirs.affine(-1.0, max)?)?.affine(-1.0, max)?;
        let theirs = sp(&upper.affine(1.0, -min)?)?.affine(1.0, min)?;
        assert!(max_diff(&ours, &theirs)? < 1e-13);
        let g1 = (ours * &wt)?.sum_all()?.backward()?;
        let g2 = (theirs * &wt)?.sum_all()?.backward()?;
        for v in [&x, &w, &b] {
            let (Some(a), Some(c)) = (g1.get(v.as_tensor()), g2.get(v.as_tensor())) else {
                panic!("missing gradient");
            };
            assert!(max_diff(a, c)? < 1e-12, "gradient differs by {}", max_diff(a, c)?);
        }
        Ok(())
    }
}
