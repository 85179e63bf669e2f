//! Constant outputs: an output whose every training target was the same value (a goal
//! position carried in the state, a sparse reward never yet collected) is predicted as
//! that value exactly, with no covariance with the rest, and the residual GP models only
//! the outputs that vary.

use faer::MatRef;

use crate::{ModelError, PartialPrediction, Prediction};

/// Standard deviation given to a constant output's prediction, relative to
/// `max(1, |value|)`: small enough to be exact for any use, positive so that every
/// covariance stays positive definite (Cholesky, NLL, conditioning on a constant reward).
const CONSTANT_OUTPUT_REL_STD: f64 = 1e-9;

/// The standard deviation a constant output with this value is predicted with.
pub(crate) fn constant_output_sd(value: f64) -> f64 {
    CONSTANT_OUTPUT_REL_STD * value.abs().max(1.0)
}

/// Columns of `y` whose entries are all equal.
pub(crate) fn constant_columns(y: MatRef<'_, f64>) -> Vec<bool> {
    (0..y.ncols())
        .map(|j| (1..y.nrows()).all(|i| y[(i, j)] == y[(0, j)]))
        .collect()
}

/// The outputs the residual GP models: those that are not constant (all of them when
/// every output is). A constant output's residuals are the NN's junk around a value that
/// never moves, which the residual normalizer would blow up to unit variance: the GP
/// would spend a latent and its noise on them and could couple them with the rest.
pub(crate) fn gp_columns_to_fit(constant: &[bool]) -> Vec<usize> {
    let varying: Vec<usize> = (0..constant.len()).filter(|&j| !constant[j]).collect();
    if varying.is_empty() {
        (0..constant.len()).collect()
    } else {
        varying
    }
}

/// The outputs a fitted GP with `gp_outputs` outputs stands for, in a model with `t`:
/// every output (a GP fit on all of them, as snapshots before this rule hold), or
/// exactly the non-constant ones.
pub(crate) fn gp_columns(constant: &[bool], gp_outputs: usize, t: usize) -> Result<Vec<usize>, ModelError> {
    if gp_outputs == t {
        return Ok((0..t).collect());
    }
    let cols = if constant.len() == t {
        gp_columns_to_fit(constant)
    } else {
        Vec::new()
    };
    if cols.len() != gp_outputs {
        return Err(ModelError::Snapshot(format!(
            "the GP has {gp_outputs} outputs; the model has {t}, of which {} vary",
            cols.len()
        )));
    }
    Ok(cols)
}

/// `p` (over the outputs `cols`) placed into a `t`-output prediction; the other outputs
/// get mean 0 and no (co)variance until [`pin_constant_outputs`] fills them in.
pub(crate) fn embed(p: Prediction, cols: &[usize], t: usize) -> Prediction {
    if p.t == t {
        return p;
    }
    let g = p.t;
    let mut out = Prediction::zeros(p.n, t);
    for i in 0..p.n {
        for (a, &ca) in cols.iter().enumerate() {
            out.mean[i * t + ca] = p.mean[i * g + a];
            for (b, &cb) in cols.iter().enumerate() {
                out.cov[i * t * t + ca * t + cb] = p.cov[i * g * g + a * g + b];
            }
        }
    }
    out
}

/// [`embed`] for a partial prediction: `p` covers the outputs `cols`; its reward column
/// is the reward's only when the reward is among them (it is then the last of `cols`).
pub(crate) fn embed_partial(p: PartialPrediction, cols: &[usize], t: usize) -> PartialPrediction {
    if p.t == t {
        return p;
    }
    let g = p.t;
    let with_cov = p.has_cov();
    let mut out = PartialPrediction::zeros(p.n, t, with_cov);
    let reward_in_gp = cols.last() == Some(&(t - 1));
    for i in 0..p.n {
        for (a, &ca) in cols.iter().enumerate() {
            out.mean[i * t + ca] = p.mean[i * g + a];
            if with_cov {
                out.var[i * t + ca] = p.var[i * g + a];
                if reward_in_gp {
                    out.reward_cov[i * t + ca] = p.reward_cov[i * g + a];
                }
            }
        }
    }
    out
}

/// Overwrites each constant output `j` of `p`: mean = its training value, variance
/// `(CONSTANT_OUTPUT_REL_STD · max(1, |value|))²`, covariance with every other output 0.
/// Without this such an output is a z-score of nothing (its normalizer scale is 1): the
/// NN and GP predict small junk there, so imagined rollouts drift a quantity that never
/// moves, and the GP may couple that junk with the reward.
pub(crate) fn pin_constant_outputs(p: &mut Prediction, constant: &[bool], value: &[f64]) {
    let t = p.t;
    for (j, _) in constant.iter().enumerate().filter(|(_, c)| **c) {
        let sd = constant_output_sd(value[j]);
        for i in 0..p.n {
            p.mean[i * t + j] = value[j];
            let c = &mut p.cov[i * t * t..(i + 1) * t * t];
            for k in 0..t {
                c[j * t + k] = 0.0;
                c[k * t + j] = 0.0;
            }
            c[j * t + j] = sd * sd;
        }
    }
}

/// [`pin_constant_outputs`] for a partial prediction.
pub(crate) fn pin_constant_partial(p: &mut PartialPrediction, constant: &[bool], value: &[f64]) {
    let t = p.t;
    let r = t - 1;
    let with_cov = p.has_cov();
    for (j, _) in constant.iter().enumerate().filter(|(_, c)| **c) {
        let sd = constant_output_sd(value[j]);
        for i in 0..p.n {
            p.mean[i * t + j] = value[j];
            if !with_cov {
                continue;
            }
            p.var[i * t + j] = sd * sd;
            if j == r {
                for k in 0..t {
                    p.reward_cov[i * t + k] = 0.0;
                }
            }
            p.reward_cov[i * t + j] = if j == r { sd * sd } else { 0.0 };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_gp_covers_the_varying_outputs_or_all_of_an_old_fit() {
        let constant = [true, false, false, true, false];
        assert_eq!(gp_columns_to_fit(&constant), vec![1, 2, 4]);
        assert_eq!(gp_columns_to_fit(&[true, true]), vec![0, 1], "nothing varies: fit all");
        assert_eq!(gp_columns(&constant, 3, 5).unwrap(), vec![1, 2, 4]);
        // A GP fit on every output (snapshots from before): all columns, pins still apply.
        assert_eq!(gp_columns(&constant, 5, 5).unwrap(), vec![0, 1, 2, 3, 4]);
        assert!(matches!(gp_columns(&constant, 4, 5), Err(ModelError::Snapshot(_))));
        assert!(matches!(gp_columns(&[], 3, 5), Err(ModelError::Snapshot(_))));
    }

    #[test]
    fn embed_places_each_entry_at_its_output() {
        let (n, g, t) = (2, 2, 4);
        let cols = [1, 3];
        let mut p = Prediction::zeros(n, g);
        for i in 0..n {
            for a in 0..g {
                p.mean[i * g + a] = (10 * i + a) as f64;
                for b in 0..g {
                    p.cov[i * g * g + a * g + b] = (100 * i + 10 * a + b) as f64;
                }
            }
        }
        let e = embed(p.clone(), &cols, t);
        assert_eq!((e.n, e.t), (n, t));
        for i in 0..n {
            for j in 0..t {
                let a = cols.iter().position(|&c| c == j);
                let want = a.map_or(0.0, |a| p.mean[i * g + a]);
                assert_eq!(e.mean[i * t + j], want);
                for k in 0..t {
                    let b = cols.iter().position(|&c| c == k);
                    let want = match (a, b) {
                        (Some(a), Some(b)) => p.cov[i * g * g + a * g + b],
                        _ => 0.0,
                    };
                    assert_eq!(e.cov[i * t * t + j * t + k], want, "point {i} [{j},{k}]");
                }
            }
        }
        assert_eq!(embed(p.clone(), &[0, 1], g), p, "same size: unchanged");
    }
}
