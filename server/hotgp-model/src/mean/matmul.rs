//! A 2-D matrix product as a candle custom op, computed by faer with a per-call
//! thread setting (see the module docs of [`crate::mean`]).

use std::borrow::Cow;

use candle_core::{bail, CpuStorage, CustomOp2, Layout, Shape, Tensor};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

pub(crate) use crate::linalg::clear_upper_registers;

/// `a · b` for 2-D f64 tensors, differentiable in both arguments.
#[derive(Clone, Copy, Debug)]
pub(crate) struct MatMul {
    /// Threads of the GEMM (and of the GEMMs of its backward pass).
    pub par: Par,
}

/// A 2-D operand as faer can read it.
pub(crate) enum Operand<'a> {
    RowMajor(Cow<'a, [f64]>),
    ColMajor(&'a [f64]),
}

impl Operand<'_> {
    /// The operand as an `r × c` faer view.
    pub(crate) fn view(&self, r: usize, c: usize) -> MatRef<'_, f64> {
        match self {
            Operand::RowMajor(s) => MatRef::from_row_major_slice(s, r, c),
            Operand::ColMajor(s) => MatRef::from_column_major_slice(s, r, c),
        }
    }
}

/// A 2-D operand and its shape; copied only if neither row- nor column-contiguous.
pub(crate) fn operand<'a>(s: &'a [f64], l: &Layout) -> candle_core::Result<(Operand<'a>, usize, usize)> {
    let (r, c) = match l.dims() {
        [r, c] => (*r, *c),
        d => bail!("hotgp matmul: expected a 2-D operand, got shape {d:?}"),
    };
    let (sr, sc) = (l.stride()[0], l.stride()[1]);
    let o = l.start_offset();
    let len = r * c;
    if len == 0 {
        return Ok((Operand::RowMajor(Cow::Owned(Vec::new())), r, c));
    }
    if (sc == 1 || c == 1) && (sr == c || r == 1) {
        return Ok((Operand::RowMajor(Cow::Borrowed(&s[o..o + len])), r, c));
    }
    if (sr == 1 || r == 1) && (sc == r || c == 1) {
        return Ok((Operand::ColMajor(&s[o..o + len]), r, c));
    }
    let gathered = (0..r)
        .flat_map(|i| (0..c).map(move |j| s[o + i * sr + j * sc]))
        .collect();
    Ok((Operand::RowMajor(Cow::Owned(gathered)), r, c))
}

impl CustomOp2 for MatMul {
    fn name(&self) -> &'static str {
        "hotgp-faer-matmul"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (CpuStorage::F64(a), CpuStorage::F64(b)) = (s1, s2) else {
            bail!("hotgp matmul: only f64 is supported");
        };
        let (a, m, k) = operand(a, l1)?;
        let (b, k2, n) = operand(b, l2)?;
        if k != k2 {
            bail!("hotgp matmul: inner dimensions differ ({k} vs {k2})");
        }
        let mut out = vec![0.0; m * n];
        if m * n > 0 {
            let dst = MatMut::from_row_major_slice_mut(&mut out, m, n);
            matmul(dst, Accum::Replace, a.view(m, k), b.view(k, n), 1.0, self.par);
            clear_upper_registers();
        }
        Ok((CpuStorage::F64(out), Shape::from((m, n))))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let ga = grad.apply_op2_no_bwd(&b.t()?, self)?;
        let gb = a.t()?.apply_op2_no_bwd(grad, self)?;
        Ok((Some(ga), Some(gb)))
    }
}

/// `a · b` through [`MatMul`] (tracked by autograd).
#[cfg(test)]
pub(crate) fn mm(a: &Tensor, b: &Tensor, par: Par) -> candle_core::Result<Tensor> {
    a.apply_op2(b, MatMul { par })
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn matches_candle_matmul_and_its_gradients() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let a = Var::from_vec((0..12).map(|i| (i as f64).sin()).collect(), (3, 4), &dev)?;
        let b = Var::from_vec((0..20).map(|i| (i as f64 * 0.7).cos()).collect(), (4, 5), &dev)?;
        let w = Tensor::from_vec((0..15).map(|i| i as f64 - 7.0).collect(), (3, 5), &dev)?;
        for par in [Par::Seq, Par::rayon(2)] {
            let ours = mm(a.as_tensor(), b.as_tensor(), par)?;
            let theirs = a.as_tensor().matmul(b.as_tensor())?;
            let d = (&ours - &theirs)?.abs()?.max_all()?.to_scalar::<f64>()?;
            assert!(d < 1e-12, "forward differs by {d}");
            let g1 = (ours * &w)?.sum_all()?.backward()?;
            let g2 = (theirs * &w)?.sum_all()?.backward()?;
            for v in [&a, &b] {
                let (Some(x), Some(y)) = (g1.get(v.as_tensor()), g2.get(v.as_tensor())) else {
                    panic!("missing gradient");
                };
                let d = (x - y)?.abs()?.max_all()?.to_scalar::<f64>()?;
                assert!(d < 1e-12, "gradient differs by {d}");
            }
        }
        // A strided (non-contiguous) operand: a column slice.
        let big = Tensor::from_vec((0..30).map(|i| i as f64).collect(), (5, 6), &dev)?;
        let sl = big.narrow(1, 1, 4)?;
        let ours = mm(&sl, b.as_tensor(), Par::Seq)?;
        let theirs = sl.contiguous()?.matmul(b.as_tensor())?;
        let d = (&ours - &theirs)?.abs()?.max_all()?.to_scalar::<f64>()?;
        assert!(d < 1e-12, "strided forward differs by {d}");
        Ok(())
    }
}
