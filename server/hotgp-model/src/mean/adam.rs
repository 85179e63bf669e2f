//! Adam over a flat parameter vector with coupled L2 weight decay, exactly as PyTorch's
//! `torch.optim.Adam(weight_decay = wd)`: the decay `wd · w` is added to the gradient
//! before the moment updates (not AdamW's decoupled decay).

/// First exponential-decay rate of Adam.
pub(crate) const BETA1: f64 = 0.9;
/// Second exponential-decay rate of Adam.
pub(crate) const BETA2: f64 = 0.999;
/// Denominator guard of Adam.
pub(crate) const EPS: f64 = 1e-8;

/// Moments and step count; persists across fits (warm start).
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Adam {
    /// First moments, one per parameter.
    pub m: Vec<f64>,
    /// Second moments, one per parameter.
    pub v: Vec<f64>,
    /// Number of steps taken so far.
    pub step: u64,
}

impl Adam {
    /// Zero moments for `n` parameters.
    pub fn new(n: usize) -> Self {
        Self {
            m: vec![0.0; n],
            v: vec![0.0; n],
            step: 0,
        }
    }

    /// One Adam step on `params` given `grad` (same length), learning rate `lr`, coupled
    /// weight decay `wd`.
    pub fn update(&mut self, params: &mut [f64], grad: &[f64], lr: f64, wd: f64) {
        self.step += 1;
        let t = self.step as f64;
        let bc1 = 1.0 - BETA1.powf(t);
        let bc2_sqrt = (1.0 - BETA2.powf(t)).sqrt();
        let step_size = lr / bc1;
        for (((p, &g), m), v) in params.iter_mut().zip(grad).zip(&mut self.m).zip(&mut self.v) {
            let g = g + wd * *p;
            *m = BETA1 * *m + (1.0 - BETA1) * g;
            *v = BETA2 * *v + (1.0 - BETA2) * g * g;
            *p -= step_size * *m / (v.sqrt() / bc2_sqrt + EPS);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_steps_match_hand_computed_pytorch_adam() {
        // PyTorch: p=1, g=0.5, wd=0.1 → g'=0.6; step 1 moves by lr·sign(g') (m̂/√v̂ = 1).
        let mut a = Adam::new(1);
        let mut p = [1.0];
        a.update(&mut p, &[0.5], 0.01, 0.1);
        assert!((p[0] - (1.0 - 0.01 * 0.6 / (0.6 + EPS))).abs() < 1e-15);
        // Step 2 with the same raw gradient: recompute by hand.
        let g2 = 0.5 + 0.1 * p[0];
        let m = BETA1 * 0.1 * 0.6 + 0.1 * g2;
        let v = BETA2 * 0.001 * 0.36 + 0.001 * g2 * g2;
        let expect = p[0] - 0.01 / (1.0 - BETA1 * BETA1) * m / (v.sqrt() / (1.0 - BETA2 * BETA2).sqrt() + EPS);
        a.update(&mut p, &[0.5], 0.01, 0.1);
        assert!((p[0] - expect).abs() < 1e-15, "{} vs {expect}", p[0]);
        assert_eq!(a.step, 2);
    }
}
