//! `hotgp_model::model::FitReport` to the wire `FitReport`.

use hotgp_model::model::{FitReport, MeanReport};

use crate::pb;

/// The wire report; `seconds_queued` is per request and set by the caller.
pub fn to_pb(r: &FitReport) -> pb::FitReport {
    let (train_loss, val_mse, best_epoch) = match &r.mean {
        MeanReport::Mlp(m) => (m.train_loss.clone(), m.val_mse.clone(), m.best_epoch),
        MeanReport::Ensemble(e) => {
            // Per epoch, the members' validation MSE averaged (the wire has one curve).
            let val = e
                .val_mse
                .iter()
                .map(|members| members.iter().sum::<f64>() / members.len().max(1) as f64)
                .collect();
            (e.train_loss.clone(), val, e.best_epoch)
        }
    };
    let mut out = pb::FitReport {
        version: r.version,
        num_transitions: r.num_transitions as u64,
        num_train: r.num_train as u64,
        num_val: r.num_val as u64,
        seconds_mean: r.seconds_mean,
        seconds_gp: r.seconds_gp,
        seconds: r.seconds,
        mean_train_loss: train_loss,
        mean_val_mse: val_mse,
        mean_best_epoch: u32::try_from(best_epoch).unwrap_or(u32::MAX),
        // serde_json fails only on non-string map keys, which the report has none of.
        report_json: serde_json::to_string(r).unwrap_or_default(),
        ..Default::default()
    };
    if let Some(gp) = &r.gp {
        out.gp_elbo = gp.elbo_history.clone();
        out.gp_converged = gp.converged;
        out.noise_std = gp.noise_diag.iter().map(|v| v.max(0.0).sqrt()).collect();
        out.kernel_scale = gp.outputscales.clone();
        out.mean_lengthscale = gp.mean_lengthscales.clone();
        out.jitter = gp.jitter;
    }
    out
}
