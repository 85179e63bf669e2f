//! Adam (Kingma & Ba, 2015) over a flat parameter vector, as PyTorch's
//! `torch.optim.Adam`: bias-corrected moments, `eps` added to the root of the
//! bias-corrected second moment, and optionally coupled L2 weight decay (the decay
//! `wd · w` is added to the gradient before the moment updates; not AdamW's decoupled
//! decay).
//!
//! One state type for the GP's and the NN's fits. They compute the bias correction of
//! the second moment in two ways that are equal in exact arithmetic and round
//! differently: [`Adam::step`] divides by $\sqrt{v / (1 - β_2^t)}$, [`Adam::step_decayed`]
//! by $\sqrt v / \sqrt{1 - β_2^t}$ (PyTorch's order). Each keeps its own so that every fit
//! stays bit for bit what it was measured as (`docs/model.md`, "One Adam").

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// First exponential-decay rate.
pub const BETA1: f64 = 0.9;
/// Second exponential-decay rate.
pub const BETA2: f64 = 0.999;
/// Denominator guard.
pub const EPS: f64 = 1e-8;

/// Adam state; it persists across fits so warm starts keep their moments.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Adam {
    /// Learning rate.
    pub lr: f64,
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator guard.
    pub eps: f64,
    /// Steps taken.
    pub step: u64,
    m: Vec<f64>,
    v: Vec<f64>,
}

impl Adam {
    /// Fresh state for `n` parameters.
    pub fn new(n: usize, lr: f64) -> Self {
        Self::from_moments(vec![0.0; n], vec![0.0; n], 0, lr)
    }

    /// State with these first and second moments after `step` steps (a snapshot's).
    pub fn from_moments(m: Vec<f64>, v: Vec<f64>, step: u64, lr: f64) -> Self {
        assert_eq!(m.len(), v.len(), "Adam moments");
        Self {
            lr,
            beta1: BETA1,
            beta2: BETA2,
            eps: EPS,
            step,
            m,
            v,
        }
    }

    /// First and second moments, one per parameter.
    pub fn moments(&self) -> (&[f64], &[f64]) {
        (&self.m, &self.v)
    }

    /// Number of parameters this state is for.
    pub fn len(&self) -> usize {
        self.m.len()
    }

    /// Whether it tracks no parameters.
    pub fn is_empty(&self) -> bool {
        self.m.is_empty()
    }

    /// One descent step on `params` along the loss gradient `grad`, no weight decay.
    /// Long vectors are updated in parallel chunks (element-wise, so the result does not
    /// depend on the threads).
    pub fn step(&mut self, params: &mut [f64], grad: &[f64]) {
        assert_eq!(params.len(), self.m.len(), "Adam state size");
        assert_eq!(grad.len(), self.m.len(), "gradient size");
        self.step += 1;
        let b1t = 1.0 - self.beta1.powi(self.step as i32);
        let b2t = 1.0 - self.beta2.powi(self.step as i32);
        let step_size = self.lr / b1t;
        let (b1, b2, eps) = (self.beta1, self.beta2, self.eps);
        // Zipped slices (no bounds checks) let it vectorize. Serial, it was ~3% of a
        // 224k-parameter ELBO step, all of it outside the per-latent parallel part.
        type Chunk<'a> = ((&'a mut [f64], &'a [f64]), (&'a mut [f64], &'a mut [f64]));
        let body = |((p, g), (m, v)): Chunk<'_>| {
            for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                *p -= step_size * *m / ((*v / b2t).sqrt() + eps);
            }
        };
        const CHUNK: usize = 1 << 14;
        if params.len() <= CHUNK {
            body(((params, grad), (&mut self.m, &mut self.v)));
        } else {
            params
                .par_chunks_mut(CHUNK)
                .zip(grad.par_chunks(CHUNK))
                .zip(self.m.par_chunks_mut(CHUNK).zip(self.v.par_chunks_mut(CHUNK)))
                .for_each(body);
        }
    }

    /// One step with coupled L2 weight decay `wd`, in PyTorch's order of operations, on
    /// the calling thread (the NN's training steps run single-threaded by design).
    pub fn step_decayed(&mut self, params: &mut [f64], grad: &[f64], wd: f64) {
        assert_eq!(params.len(), self.m.len(), "Adam state size");
        assert_eq!(grad.len(), self.m.len(), "gradient size");
        self.step += 1;
        let t = self.step as f64;
        let (b1, b2, eps) = (self.beta1, self.beta2, self.eps);
        let bc1 = 1.0 - b1.powf(t);
        let bc2_sqrt = (1.0 - b2.powf(t)).sqrt();
        let step_size = self.lr / bc1;
        for (((p, &g), m), v) in params.iter_mut().zip(grad).zip(&mut self.m).zip(&mut self.v) {
            let g = g + wd * *p;
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            *p -= step_size * *m / (v.sqrt() / bc2_sqrt + eps);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn minimizes_a_quadratic_and_matches_a_hand_computed_first_step() {
        let mut p = vec![3.0, -2.0];
        let mut adam = Adam::new(2, 0.1);
        // First step of Adam moves each coordinate by lr·sign(g) (bias correction).
        adam.step(&mut p, &[6.0, -4.0]);
        assert!((p[0] - 2.9).abs() < 1e-9 && (p[1] + 1.9).abs() < 1e-9);
        for _ in 0..2000 {
            let g = [2.0 * p[0], 2.0 * p[1]];
            adam.step(&mut p, &g);
        }
        assert!(p[0].abs() < 1e-3 && p[1].abs() < 1e-3, "{p:?}");
    }

    #[test]
    fn decayed_steps_match_hand_computed_pytorch_adam() {
        // PyTorch: p=1, g=0.5, wd=0.1 → g'=0.6; step 1 moves by lr·sign(g') (m̂/√v̂ = 1).
        let mut a = Adam::new(1, 0.01);
        let mut p = [1.0];
        a.step_decayed(&mut p, &[0.5], 0.1);
        assert!((p[0] - (1.0 - 0.01 * 0.6 / (0.6 + EPS))).abs() < 1e-15);
        // Step 2 with the same raw gradient: recompute by hand.
        let g2 = 0.5 + 0.1 * p[0];
        let m = BETA1 * 0.1 * 0.6 + 0.1 * g2;
        let v = BETA2 * 0.001 * 0.36 + 0.001 * g2 * g2;
        let expect = p[0] - 0.01 / (1.0 - BETA1 * BETA1) * m / (v.sqrt() / (1.0 - BETA2 * BETA2).sqrt() + EPS);
        a.step_decayed(&mut p, &[0.5], 0.1);
        assert!((p[0] - expect).abs() < 1e-15, "{} vs {expect}", p[0]);
        assert_eq!(a.step, 2);
    }

    /// The two forms of the bias correction agree to rounding.
    #[test]
    fn both_forms_agree_without_decay() {
        let mut p1: Vec<f64> = (0..50).map(|i| (i as f64 * 0.37).sin()).collect();
        let mut p2 = p1.clone();
        let (mut a1, mut a2) = (Adam::new(50, 0.01), Adam::new(50, 0.01));
        for k in 0..200 {
            let g: Vec<f64> = p1
                .iter()
                .enumerate()
                .map(|(i, p)| 2.0 * p + (k * i) as f64 * 1e-3)
                .collect();
            a1.step(&mut p1, &g);
            let g: Vec<f64> = p2
                .iter()
                .enumerate()
                .map(|(i, p)| 2.0 * p + (k * i) as f64 * 1e-3)
                .collect();
            a2.step_decayed(&mut p2, &g, 0.0);
        }
        for (a, b) in p1.iter().zip(&p2) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
    }
}
