//! The MBPO baseline: a bootstrap ensemble of [`GaussianMlp`]s with elites.

use std::time::Instant;

use faer::{Mat, MatRef};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::matmul::clear_upper_registers;
use super::mlp::{GaussianMlp, MeanLogVar, MlpParams};
use super::train::{check_data, EarlyStop, ValSet};
use super::MlpConfig;
use crate::{ModelError, PartialPrediction, Prediction};

/// Size of the ensemble and the network/training settings of each member.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EnsembleConfig {
    /// Number of members.
    pub members: usize,
    /// Number of elites (members used for prediction), at most `members`.
    pub elites: usize,
    /// Architecture and training of every member.
    pub mlp: MlpConfig,
}

impl Default for EnsembleConfig {
    fn default() -> Self {
        Self {
            members: 7,
            elites: 5,
            // The MBPO baseline trains its members as the reference does (plain NLL).
            mlp: MlpConfig {
                nll_beta: 0.0,
                ..MlpConfig::default()
            },
        }
    }
}

/// What one [`GaussianEnsemble::fit`] did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnsembleReport {
    /// Epochs run.
    pub epochs: usize,
    /// Epoch whose weights were kept (0: none improved).
    pub best_epoch: usize,
    /// Per member, validation MSE before the first epoch.
    pub initial_val_mse: Vec<f64>,
    /// Per member, validation MSE of the kept weights.
    pub member_val_mse: Vec<f64>,
    /// Elites chosen (member indices, best first).
    pub elites: Vec<usize>,
    /// Per epoch, training NLL averaged over members.
    pub train_loss: Vec<f64>,
    /// Per epoch, per member validation MSE.
    pub val_mse: Vec<Vec<f64>>,
    /// Wall-clock seconds of the fit.
    pub seconds: f64,
}

/// Serializable state of a [`GaussianEnsemble`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnsembleParams {
    /// Every member's weights and Adam state.
    pub members: Vec<MlpParams>,
    /// Elite member indices.
    pub elites: Vec<usize>,
    /// Per member validation MSE of the last fit.
    pub val_mse: Vec<f64>,
}

/// Bootstrap ensemble of Gaussian MLPs (MBPO's `GaussianMLP` with `ensemble_size` 7).
///
/// Members are separate [`GaussianMlp`]s, trained in parallel on the rayon pool (one
/// thread each); early stopping is joint, as in the reference: an epoch counts as an
/// improvement if any member improves, and the weights of all members at the last such
/// epoch are kept.
#[derive(Clone, Debug)]
pub struct GaussianEnsemble {
    cfg: EnsembleConfig,
    members: Vec<GaussianMlp>,
    elites: Vec<usize>,
    val_mse: Vec<f64>,
}

/// The `k` indices of the smallest scores (NaN last), best first.
fn lowest(scores: &[f64], k: usize) -> Vec<usize> {
    let key = |s: f64| if s.is_nan() { f64::INFINITY } else { s };
    let mut idx: Vec<usize> = (0..scores.len()).collect();
    idx.sort_by(|&a, &b| key(scores[a]).total_cmp(&key(scores[b])));
    idx.truncate(k);
    idx
}

impl GaussianEnsemble {
    /// `cfg.members` freshly initialized members, member seeds drawn from `seed`; the
    /// first `cfg.elites` members are the elites until the first fit.
    pub fn new(d_in: usize, d_out: usize, cfg: &EnsembleConfig, seed: u64) -> Result<Self, ModelError> {
        if cfg.members == 0 || cfg.elites == 0 || cfg.elites > cfg.members {
            return Err(ModelError::InvalidParameter {
                name: "elites",
                reason: format!("need 1 ≤ elites ({}) ≤ members ({})", cfg.elites, cfg.members),
            });
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let members = (0..cfg.members)
            .map(|_| GaussianMlp::new(d_in, d_out, &cfg.mlp, rng.random::<u64>()))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            members,
            elites: (0..cfg.elites).collect(),
            val_mse: vec![f64::NAN; cfg.members],
        })
    }

    /// The members.
    pub fn members(&self) -> &[GaussianMlp] {
        &self.members
    }

    /// Elite member indices, lowest validation MSE first.
    pub fn elites(&self) -> &[usize] {
        &self.elites
    }

    /// Per member validation MSE of the kept weights of the last fit (NaN before any).
    pub fn member_val_mse(&self) -> &[f64] {
        &self.val_mse
    }

    /// Trains all members on bootstrap resamples (with replacement, drawn once per fit) of
    /// `train`, minibatch positions reshuffled each epoch and shared by the members, with
    /// joint early stopping on the validation MSE over `val` (`train` if empty); then
    /// picks as elites the members with the lowest validation MSE of the kept weights.
    pub fn fit(
        &mut self,
        x: MatRef<'_, f64>,
        y: MatRef<'_, f64>,
        train: &[usize],
        val: &[usize],
        rng: &mut ChaCha8Rng,
    ) -> Result<EnsembleReport, ModelError> {
        let start = Instant::now();
        let (d_in, d_out) = (self.members[0].d_in(), self.members[0].d_out());
        check_data(d_in, d_out, x, y, train, val)?;
        let n = train.len();
        let boots: Vec<Vec<usize>> = (0..self.members.len())
            .map(|_| (0..n).map(|_| train[rng.random_range(0..n)]).collect())
            .collect();
        let vs = ValSet::new(x, y, if val.is_empty() { train } else { val });
        let scores = |ms: &[GaussianMlp]| ms.iter().map(|m| m.val_mse(&vs)).collect::<Result<Vec<_>, _>>();
        let initial = scores(&self.members)?;
        let mut stop = EarlyStop::new(&initial, &self.cfg.mlp);
        let weights = |ms: &[GaussianMlp]| ms.iter().map(|m| m.params.clone()).collect::<Vec<_>>();
        let mut best = (0, weights(&self.members), initial.clone());
        let (mut train_loss, mut val_hist) = (Vec::new(), Vec::new());
        let mut pos: Vec<usize> = (0..n).collect();
        let bs = self.cfg.mlp.batch_size;
        for epoch in 1..=self.cfg.mlp.max_epochs {
            pos.shuffle(rng);
            let losses = self
                .members
                .par_iter_mut()
                .zip(&boots)
                .map(|(m, boot)| {
                    clear_upper_registers();
                    let mut sum = 0.0;
                    for b in pos.chunks(bs) {
                        let rows: Vec<usize> = b.iter().map(|&p| boot[p]).collect();
                        sum += m.train_batch(x, y, &rows)? * b.len() as f64;
                    }
                    m.refresh()?;
                    Ok(sum / n as f64)
                })
                .collect::<Result<Vec<f64>, ModelError>>()?;
            let s = scores(&self.members)?;
            train_loss.push(losses.iter().sum::<f64>() / losses.len() as f64);
            if stop.update(&s) {
                best = (epoch, weights(&self.members), s.clone());
            }
            val_hist.push(s);
            if stop.done() {
                break;
            }
        }
        // Only the weights go back to the best epoch; Adam moments carry on (as the
        // reference's `load_state_dict` of the model alone).
        let (best_epoch, best_weights, kept) = best;
        for (m, w) in self.members.iter_mut().zip(best_weights) {
            m.params = w;
            m.refresh()?;
        }
        self.elites = lowest(&kept, self.cfg.elites);
        self.val_mse = kept;
        Ok(EnsembleReport {
            epochs: val_hist.len(),
            best_epoch,
            initial_val_mse: initial,
            member_val_mse: self.val_mse.clone(),
            elites: self.elites.clone(),
            train_loss,
            val_mse: val_hist,
            seconds: start.elapsed().as_secs_f64(),
        })
    }

    /// Every member's (mean, log-variance), each `n × T`.
    pub fn predict_members(&self, x: MatRef<'_, f64>) -> Result<Vec<MeanLogVar>, ModelError> {
        self.members.iter().map(|m| m.predict(x)).collect()
    }

    /// For each of `n` rows the member that predicts it: a random permutation of the rows
    /// cut into `elites` contiguous, equal-as-possible blocks, block `k` going to elite `k`
    /// (the reference's `random_model` propagation; it requires `n` divisible by the
    /// number of elites, here the first `n mod E` blocks get one row more).
    pub fn elite_assignment(&self, n: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
        let e = self.elites.len();
        let mut perm: Vec<usize> = (0..n).collect();
        perm.shuffle(rng);
        let mut out = vec![0; n];
        for (p, &row) in perm.iter().enumerate() {
            out[row] = self.elites[p * e / n.max(1)];
        }
        out
    }

    /// Prediction of row `i` by member `assignment[i]`, with the diagonal covariance
    /// `diag(exp(logvar))`.
    pub fn predict_assigned(&self, x: MatRef<'_, f64>, assignment: &[usize]) -> Result<Prediction, ModelError> {
        if assignment.len() != x.nrows() {
            return Err(ModelError::Dimension {
                what: "assignment",
                expected: x.nrows(),
                got: assignment.len(),
            });
        }
        if let Some(&bad) = assignment.iter().find(|&&k| k >= self.members.len()) {
            return Err(ModelError::InvalidParameter {
                name: "assignment",
                reason: format!("member {bad} out of range"),
            });
        }
        let t = self.members[0].d_out();
        let mut pred = Prediction::zeros(x.nrows(), t);
        for (k, m) in self.members.iter().enumerate() {
            let rows: Vec<usize> = (0..x.nrows()).filter(|&i| assignment[i] == k).collect();
            if rows.is_empty() {
                continue;
            }
            let xs = Mat::from_fn(rows.len(), x.ncols(), |i, j| x[(rows[i], j)]);
            let (mu, lv) = m.predict(xs.as_ref())?;
            for (r, &i) in rows.iter().enumerate() {
                for j in 0..t {
                    pred.mean[i * t + j] = mu[(r, j)];
                    pred.cov[(i * t + j) * t + j] = lv[(r, j)].exp();
                }
            }
        }
        Ok(pred)
    }

    /// [`Self::predict_assigned`] as a [`PartialPrediction`] (the covariance is diagonal, so
    /// nothing is lost); without `with_cov` only the mean heads run.
    pub fn predict_assigned_partial(
        &self,
        x: MatRef<'_, f64>,
        assignment: &[usize],
        with_cov: bool,
    ) -> Result<PartialPrediction, ModelError> {
        if assignment.len() != x.nrows() {
            return Err(ModelError::Dimension {
                what: "assignment",
                expected: x.nrows(),
                got: assignment.len(),
            });
        }
        if let Some(&bad) = assignment.iter().find(|&&k| k >= self.members.len()) {
            return Err(ModelError::InvalidParameter {
                name: "assignment",
                reason: format!("member {bad} out of range"),
            });
        }
        let t = self.members[0].d_out();
        let mut pred = PartialPrediction::zeros(x.nrows(), t, with_cov);
        for (k, m) in self.members.iter().enumerate() {
            let rows: Vec<usize> = (0..x.nrows()).filter(|&i| assignment[i] == k).collect();
            if rows.is_empty() {
                continue;
            }
            let xs = Mat::from_fn(rows.len(), x.ncols(), |i, j| x[(rows[i], j)]);
            let (mu, lv) = if with_cov {
                let (mu, lv) = m.predict(xs.as_ref())?;
                (mu, Some(lv))
            } else {
                (m.predict_mean(xs.as_ref())?, None)
            };
            for (r, &i) in rows.iter().enumerate() {
                for j in 0..t {
                    pred.mean[i * t + j] = mu[(r, j)];
                }
                if let Some(lv) = &lv {
                    for j in 0..t {
                        pred.var[i * t + j] = lv[(r, j)].exp();
                    }
                    pred.reward_cov[i * t + t - 1] = lv[(r, t - 1)].exp();
                }
            }
        }
        Ok(pred)
    }

    /// [`Self::predict_random_elite`] as a [`PartialPrediction`] (same elites for the same
    /// `rng` state).
    pub fn predict_random_elite_partial(
        &self,
        x: MatRef<'_, f64>,
        rng: &mut ChaCha8Rng,
        with_cov: bool,
    ) -> Result<PartialPrediction, ModelError> {
        let a = self.elite_assignment(x.nrows(), rng);
        self.predict_assigned_partial(x, &a, with_cov)
    }

    /// Each row predicted by a uniformly random elite ([`Self::elite_assignment`]).
    pub fn predict_random_elite(&self, x: MatRef<'_, f64>, rng: &mut ChaCha8Rng) -> Result<Prediction, ModelError> {
        let a = self.elite_assignment(x.nrows(), rng);
        self.predict_assigned(x, &a)
    }

    /// The ensemble's weights, optimizer states and elites, for a snapshot.
    pub fn to_params(&self) -> EnsembleParams {
        EnsembleParams {
            members: self.members.iter().map(GaussianMlp::to_params).collect(),
            elites: self.elites.clone(),
            val_mse: self.val_mse.clone(),
        }
    }

    /// Rebuilds an ensemble from [`Self::to_params`].
    pub fn from_params(p: EnsembleParams, cfg: &EnsembleConfig) -> Result<Self, ModelError> {
        let k = p.members.len();
        if k != cfg.members || p.val_mse.len() != k || p.elites.len() != cfg.elites || p.elites.iter().any(|&e| e >= k)
        {
            return Err(ModelError::Snapshot(format!(
                "ensemble of {k} members / elites {:?} does not match the configuration ({} / {})",
                p.elites, cfg.members, cfg.elites
            )));
        }
        let members = p
            .members
            .into_iter()
            .map(|m| GaussianMlp::from_params(m, &cfg.mlp))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            members,
            elites: p.elites,
            val_mse: p.val_mse,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mean::stable_split_train_val;
    use rand_distr::StandardNormal;

    fn data(n: usize, seed: u64) -> (Mat<f64>, Mat<f64>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let x = Mat::from_fn(n, 3, |_, _| rng.sample::<f64, _>(StandardNormal));
        let y = Mat::from_fn(n, 2, |i, j| {
            (x[(i, j)] + 0.5 * x[(i, 2)]).sin() + 0.1 * rng.sample::<f64, _>(StandardNormal)
        });
        (x, y)
    }

    type Fitted = (GaussianEnsemble, Mat<f64>, Mat<f64>, Vec<usize>, EnsembleReport);

    fn fitted() -> Result<Fitted, ModelError> {
        let cfg = EnsembleConfig {
            mlp: MlpConfig {
                hidden: 32,
                layers: 2,
                ..MlpConfig::default()
            },
            ..Default::default()
        };
        let (x, y) = data(600, 1);
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let (tr, va) = stable_split_train_val(600, 0.2, 2);
        let mut ens = GaussianEnsemble::new(3, 2, &cfg, 3)?;
        let rep = ens.fit(x.as_ref(), y.as_ref(), &tr, &va, &mut rng)?;
        Ok((ens, x, y, va, rep))
    }

    #[test]
    fn elites_are_the_members_with_lowest_validation_mse() -> Result<(), ModelError> {
        let (ens, x, y, va, rep) = fitted()?;
        assert!(rep.epochs < 500 && rep.best_epoch >= 1 && rep.epochs == rep.best_epoch + 5);
        let scores: Vec<f64> = ens
            .members()
            .iter()
            .map(|m| m.validation_mse(x.as_ref(), y.as_ref(), &va))
            .collect::<Result<_, _>>()?;
        // The recorded scores are those of the kept weights, and the members differ.
        assert_eq!(scores, ens.member_val_mse());
        assert!(scores.windows(2).all(|w| w[0] != w[1]));
        let elites = ens.elites();
        assert_eq!(elites.len(), 5);
        let worst_elite = elites.iter().map(|&k| scores[k]).fold(f64::MIN, f64::max);
        for k in (0..7).filter(|k| !elites.contains(k)) {
            assert!(
                scores[k] > worst_elite,
                "member {k} ({}) beats an elite ({worst_elite})",
                scores[k]
            );
        }
        assert!(elites.windows(2).all(|w| scores[w[0]] <= scores[w[1]]));
        assert_eq!(rep.elites, elites);
        Ok(())
    }

    /// For each row, the member whose own prediction it is (exactly one must match).
    fn owners(ens: &GaussianEnsemble, x: MatRef<'_, f64>, p: &Prediction) -> Result<Vec<usize>, ModelError> {
        let all = ens.predict_members(x)?;
        let t = p.t;
        (0..p.n)
            .map(|i| {
                let hits: Vec<usize> = (0..all.len())
                    .filter(|&k| {
                        (0..t).all(|j| {
                            (all[k].0[(i, j)] - p.mean_of(i)[j]).abs() < 1e-12
                                && (all[k].1[(i, j)].exp() - p.cov_of(i)[j * t + j]).abs() < 1e-12
                        })
                    })
                    .collect();
                match hits.as_slice() {
                    [k] => Ok(*k),
                    _ => Err(ModelError::Network(format!("row {i} matches members {hits:?}"))),
                }
            })
            .collect()
    }

    #[test]
    fn random_elite_uses_only_elites_and_splits_the_batch_equally() -> Result<(), ModelError> {
        let (ens, _, _, _, _) = fitted()?;
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for n in [500, 503] {
            let (xq, _) = data(n, 10 + n as u64);
            let p = ens.predict_random_elite(xq.as_ref(), &mut rng)?;
            // Diagonal covariance.
            for i in 0..n {
                let c = p.cov_of(i);
                assert!(c[1] == 0.0 && c[2] == 0.0 && c[0] > 0.0 && c[3] > 0.0);
            }
            let own = owners(&ens, xq.as_ref(), &p)?;
            let mut counts = [0usize; 7];
            for &k in &own {
                counts[k] += 1;
            }
            for (k, c) in counts.iter().enumerate() {
                let expect = if ens.elites().contains(&k) {
                    n / 5..=n.div_ceil(5)
                } else {
                    0..=0
                };
                assert!(expect.contains(c), "n {n}: member {k} got {c} rows");
            }
        }
        // The assignment is a random permutation: two draws differ.
        let a = ens.elite_assignment(500, &mut rng);
        assert_ne!(a, ens.elite_assignment(500, &mut rng));
        Ok(())
    }

    #[test]
    fn snapshot_round_trip_gives_identical_predictions() -> Result<(), ModelError> {
        let (ens, x, _, _, _) = fitted()?;
        let bytes = postcard::to_allocvec(&ens.to_params()).map_err(|e| ModelError::Snapshot(e.to_string()))?;
        let p: EnsembleParams = postcard::from_bytes(&bytes).map_err(|e| ModelError::Snapshot(e.to_string()))?;
        let cfg = EnsembleConfig {
            mlp: ens.members()[0].config().clone(),
            ..Default::default()
        };
        let back = GaussianEnsemble::from_params(p, &cfg)?;
        assert_eq!(back.elites(), ens.elites());
        let (mut r1, mut r2) = (ChaCha8Rng::seed_from_u64(5), ChaCha8Rng::seed_from_u64(5));
        assert!(ens.predict_random_elite(x.as_ref(), &mut r1)? == back.predict_random_elite(x.as_ref(), &mut r2)?);
        let wrong = EnsembleConfig { elites: 3, ..cfg };
        assert!(GaussianEnsemble::from_params(ens.to_params(), &wrong).is_err());
        Ok(())
    }
}
