//! Per-column z-scoring, and the transition layout `x = [s, a]`, `y = [s' − s, r]`.

use faer::{Mat, MatRef};
use serde::{Deserialize, Serialize};

use crate::ModelError;

/// Columns with a standard deviation below this are left unscaled (std set to 1), as in
/// the reference: a constant input carries no information and must not blow up.
const MIN_STD: f64 = 1e-12;

/// Per-column mean and standard deviation (unbiased), in f64.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    /// Column means.
    pub mean: Vec<f64>,
    /// Column standard deviations (never below `MIN_STD` = 1e-12; 1 for constant columns).
    pub std: Vec<f64>,
}

impl Normalizer {
    /// Fit to the rows of `x` (at least one row).
    pub fn fit(x: MatRef<'_, f64>) -> Self {
        let (n, d) = (x.nrows(), x.ncols());
        let mean: Vec<f64> = (0..d)
            .map(|j| (0..n).map(|i| x[(i, j)]).sum::<f64>() / n.max(1) as f64)
            .collect();
        let std = (0..d)
            .map(|j| {
                let ss: f64 = (0..n).map(|i| (x[(i, j)] - mean[j]).powi(2)).sum();
                let s = (ss / (n.saturating_sub(1)).max(1) as f64).sqrt();
                if s < MIN_STD {
                    1.0
                } else {
                    s
                }
            })
            .collect();
        Self { mean, std }
    }

    /// Fit to the rows of `x` selected by `rows`.
    pub fn fit_rows(x: MatRef<'_, f64>, rows: &[usize]) -> Self {
        let sub = Mat::<f64>::from_fn(rows.len(), x.ncols(), |i, j| x[(rows[i], j)]);
        Self::fit(sub.as_ref())
    }

    /// Identity normalizer of dimension `d`.
    pub fn identity(d: usize) -> Self {
        Self {
            mean: vec![0.0; d],
            std: vec![1.0; d],
        }
    }

    /// `(x − mean) / std`.
    pub fn apply(&self, x: MatRef<'_, f64>) -> Mat<f64> {
        assert_eq!(x.ncols(), self.mean.len(), "normalizer dimension");
        Mat::from_fn(x.nrows(), x.ncols(), |i, j| (x[(i, j)] - self.mean[j]) / self.std[j])
    }
}

/// A batch of real transitions (rows are transitions).
#[derive(Clone, Debug)]
pub struct Transitions {
    /// `n × d` states.
    pub states: Mat<f64>,
    /// `n × m` actions.
    pub actions: Mat<f64>,
    /// `n × d` next states.
    pub next_states: Mat<f64>,
    /// `n` rewards.
    pub rewards: Vec<f64>,
}

impl Transitions {
    /// Check shapes against each other and finiteness of every value.
    pub fn validate(&self) -> Result<(), ModelError> {
        let n = self.states.nrows();
        for (what, got) in [
            ("actions rows", self.actions.nrows()),
            ("next_states rows", self.next_states.nrows()),
            ("rewards", self.rewards.len()),
        ] {
            if got != n {
                return Err(ModelError::Dimension { what, expected: n, got });
            }
        }
        if self.next_states.ncols() != self.states.ncols() {
            return Err(ModelError::Dimension {
                what: "next_states columns",
                expected: self.states.ncols(),
                got: self.next_states.ncols(),
            });
        }
        check_finite(self.states.as_ref(), "states")?;
        check_finite(self.actions.as_ref(), "actions")?;
        check_finite(self.next_states.as_ref(), "next_states")?;
        if self.rewards.iter().any(|r| !r.is_finite()) {
            return Err(ModelError::NonFinite { what: "rewards" });
        }
        Ok(())
    }

    /// Number of transitions.
    pub fn len(&self) -> usize {
        self.states.nrows()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Inputs `[s, a]`, `n × (d + m)`.
    pub fn inputs(&self) -> Mat<f64> {
        inputs(self.states.as_ref(), self.actions.as_ref())
    }

    /// Targets `[s' − s, r]`, `n × (d + 1)`.
    pub fn targets(&self) -> Mat<f64> {
        let d = self.states.ncols();
        Mat::from_fn(self.len(), d + 1, |i, j| {
            if j < d {
                self.next_states[(i, j)] - self.states[(i, j)]
            } else {
                self.rewards[i]
            }
        })
    }
}

/// `[s, a]` row by row.
pub fn inputs(states: MatRef<'_, f64>, actions: MatRef<'_, f64>) -> Mat<f64> {
    let d = states.ncols();
    Mat::from_fn(states.nrows(), d + actions.ncols(), |i, j| {
        if j < d {
            states[(i, j)]
        } else {
            actions[(i, j - d)]
        }
    })
}

/// `Err(NonFinite)` if any entry is NaN or infinite.
pub fn check_finite(x: MatRef<'_, f64>, what: &'static str) -> Result<(), ModelError> {
    for j in 0..x.ncols() {
        for i in 0..x.nrows() {
            if !x[(i, j)].is_finite() {
                return Err(ModelError::NonFinite { what });
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zscore_has_zero_mean_unit_std_and_leaves_constant_columns_unscaled() {
        let x = Mat::<f64>::from_fn(50, 3, |i, j| if j == 2 { 4.0 } else { (i * (j + 1)) as f64 * 0.3 });
        let nz = Normalizer::fit(x.as_ref());
        let z = nz.apply(x.as_ref());
        for j in 0..2 {
            let m: f64 = (0..50).map(|i| z[(i, j)]).sum::<f64>() / 50.0;
            let v: f64 = (0..50).map(|i| (z[(i, j)] - m).powi(2)).sum::<f64>() / 49.0;
            assert!(m.abs() < 1e-12 && (v - 1.0).abs() < 1e-12);
        }
        assert_eq!(nz.std[2], 1.0);
        assert!((0..50).all(|i| z[(i, 2)] == 0.0));
    }

    #[test]
    fn targets_are_state_change_then_reward() {
        let t = Transitions {
            states: Mat::from_fn(2, 2, |i, j| (i + j) as f64),
            actions: Mat::from_fn(2, 1, |i, _| i as f64),
            next_states: Mat::from_fn(2, 2, |i, j| (i + j) as f64 * 3.0),
            rewards: vec![0.5, -1.0],
        };
        let y = t.targets();
        assert_eq!((y[(1, 0)], y[(1, 1)], y[(1, 2)]), (2.0, 4.0, -1.0));
        assert_eq!(t.inputs().ncols(), 3);
        let mut bad = t.clone();
        bad.rewards[0] = f64::NAN;
        assert_eq!(bad.validate(), Err(ModelError::NonFinite { what: "rewards" }));
    }
}
