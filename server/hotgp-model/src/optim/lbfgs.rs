//! L-BFGS (Nocedal & Wright, 2006, Alg. 7.4, two-loop recursion) for deterministic
//! full-batch objectives, where it needs far fewer gradient evaluations than Adam.

/// Limited-memory BFGS state: the last `memory` curvature pairs `(s, y)`.
#[derive(Clone, Debug)]
pub struct Lbfgs {
    memory: usize,
    s: std::collections::VecDeque<Vec<f64>>,
    y: std::collections::VecDeque<Vec<f64>>,
}

impl Lbfgs {
    /// Empty state keeping up to `memory` pairs.
    pub fn new(memory: usize) -> Self {
        Self {
            memory: memory.max(1),
            s: Default::default(),
            y: Default::default(),
        }
    }

    /// Whether no curvature pair is stored yet (the direction is then `−g`).
    pub fn is_empty(&self) -> bool {
        self.s.is_empty()
    }

    /// Forget every pair (after a failed line search the model of the Hessian is stale).
    pub fn reset(&mut self) {
        self.s.clear();
        self.y.clear();
    }

    /// Record the step `s = x₊ − x` and gradient change `y = g₊ − g`. Pairs with
    /// `sᵀy ≤ ε‖s‖‖y‖` are skipped: only positive curvature keeps the inverse-Hessian
    /// model positive definite, which guarantees a descent direction (the line search
    /// here checks only sufficient decrease, not the curvature condition).
    pub fn push(&mut self, s: Vec<f64>, y: Vec<f64>) -> bool {
        let sy = dot(&s, &y);
        if sy.is_nan() || sy <= 1e-10 * norm(&s) * norm(&y) {
            return false;
        }
        if self.s.len() == self.memory {
            self.s.pop_front();
            self.y.pop_front();
        }
        self.s.push_back(s);
        self.y.push_back(y);
        true
    }

    /// The quasi-Newton descent direction `−H g` (two-loop recursion, initial Hessian
    /// scaled by `sᵀy / yᵀy` of the newest pair).
    pub fn direction(&self, g: &[f64]) -> Vec<f64> {
        let mut q: Vec<f64> = g.to_vec();
        let k = self.s.len();
        let mut alpha = vec![0.0; k];
        for i in (0..k).rev() {
            let rho = 1.0 / dot(&self.y[i], &self.s[i]);
            alpha[i] = rho * dot(&self.s[i], &q);
            axpy(&mut q, -alpha[i], &self.y[i]);
        }
        if let (Some(s), Some(y)) = (self.s.back(), self.y.back()) {
            let gamma = dot(s, y) / dot(y, y);
            q.iter_mut().for_each(|v| *v *= gamma);
        }
        for i in 0..k {
            let rho = 1.0 / dot(&self.y[i], &self.s[i]);
            let beta = rho * dot(&self.y[i], &q);
            axpy(&mut q, alpha[i] - beta, &self.s[i]);
        }
        q.iter_mut().for_each(|v| *v = -*v);
        q
    }
}

/// `aᵀb`.
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Euclidean norm.
pub fn norm(a: &[f64]) -> f64 {
    dot(a, a).sqrt()
}

/// `y += alpha·x`.
pub fn axpy(y: &mut [f64], alpha: f64, x: &[f64]) {
    y.iter_mut().zip(x).for_each(|(a, b)| *a += alpha * b);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// L-BFGS with a backtracking line search minimizes the Rosenbrock function (a curved
    /// valley where steepest descent crawls) to high accuracy in few iterations.
    #[test]
    fn lbfgs_minimizes_rosenbrock() {
        let f = |x: &[f64]| -> (f64, Vec<f64>) {
            let (a, b) = (x[0], x[1]);
            let v = (1.0 - a).powi(2) + 100.0 * (b - a * a).powi(2);
            let g = vec![-2.0 * (1.0 - a) - 400.0 * a * (b - a * a), 200.0 * (b - a * a)];
            (v, g)
        };
        let mut x = vec![-1.2, 1.0];
        let (mut fx, mut g) = f(&x);
        let mut opt = Lbfgs::new(5);
        let mut iters = 0;
        while norm(&g) > 1e-10 && iters < 200 {
            iters += 1;
            let d = opt.direction(&g);
            let slope = dot(&d, &g);
            assert!(slope < 0.0, "not a descent direction");
            let mut step = if opt.is_empty() { 1e-3 } else { 1.0 };
            let (xn, fxn, gn) = loop {
                let xn: Vec<f64> = x.iter().zip(&d).map(|(a, b)| a + step * b).collect();
                let (v, gn) = f(&xn);
                if v <= fx + 1e-4 * step * slope {
                    break (xn, v, gn);
                }
                step *= 0.5;
            };
            let s = xn.iter().zip(&x).map(|(a, b)| a - b).collect();
            let y = gn.iter().zip(&g).map(|(a, b)| a - b).collect();
            opt.push(s, y);
            (x, fx, g) = (xn, fxn, gn);
        }
        assert!(
            (x[0] - 1.0).abs() < 1e-6 && (x[1] - 1.0).abs() < 1e-6,
            "{x:?} after {iters}"
        );
        assert!(iters < 100, "{iters} iterations");
        assert!(fx < 1e-12);
    }
}
