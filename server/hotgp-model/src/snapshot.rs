//! Model snapshots: everything needed to resume serving and warm-started fitting.
//!
//! # Format (version 5)
//!
//! ```text
//! bytes 0..8    magic  b"HOTGPSNP"
//! bytes 8..12   format version, u32 little-endian (currently 5)
//! bytes 12..    postcard encoding (https://postcard.jamesmunns.com, wire format 1.0)
//!               of `Snapshot`: dims, config, model version, normalizers, NN weights
//!               and Adam moments, ensemble members, GP flat parameters (layout in
//!               `lmc::Layout`) and GP Adam state, last fit report
//! ```
//!
//! f64 values are stored as their 8 little-endian bytes, so a round trip reproduces
//! predictions bit for bit. A reader rejects a wrong magic, an unknown version and
//! trailing bytes with [`ModelError::Snapshot`].
//!
//! Versions: 1 stored kernel scales and lengthscales through softplus (2: log), had no
//! GP optimizer settings in `GpConfig` and no evaluation counts in
//! the GP fit report; postcard is not self-describing, so those fields changed the
//! layout and version-1 snapshots are rejected (none were deployed). 3 added
//! `MlpConfig::nll_beta`, 4 the normalizers' `constant_outputs`, 5 their per-output
//! residual scaling exponents (in place of on/off flags). An older snapshot is
//! rejected with a message saying which field it predates, and `hotgpd` then serves that
//! model unfitted, with its transitions, until its next fit.

use serde::{Deserialize, Serialize};

use crate::lmc::{GpParams, ResidualGp};
use crate::mean::{EnsembleParams, GaussianEnsemble, GaussianMlp, MlpParams};
use crate::model::{Dims, FitReport, HotGpModel, ModelConfig, Normalizers};
use crate::optim::Adam;
use crate::ModelError;

const MAGIC: &[u8; 8] = b"HOTGPSNP";
const FORMAT_VERSION: u32 = 5;

#[derive(Serialize, Deserialize)]
struct Snapshot {
    dims: Dims,
    config: ModelConfig,
    version: u64,
    norm: Option<Normalizers>,
    nn: MlpParams,
    ensemble: Option<EnsembleParams>,
    gp_params: Option<GpParams>,
    gp_adam: Option<Adam>,
    last_report: Option<FitReport>,
}

impl HotGpModel {
    /// Encode the model (see the module docs for the format).
    pub fn to_bytes(&self) -> Result<Vec<u8>, ModelError> {
        let snap = Snapshot {
            dims: self.dims,
            config: self.config.clone(),
            version: self.version,
            norm: self.norm.clone(),
            nn: self.nn.to_params(),
            ensemble: self.ensemble.as_ref().map(|e| e.to_params()),
            gp_params: self.gp.params.clone(),
            gp_adam: self.gp.adam.clone(),
            last_report: self.last_report.clone(),
        };
        let mut out = Vec::with_capacity(1 << 20);
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        let body = postcard::to_stdvec(&snap).map_err(|e| ModelError::Snapshot(e.to_string()))?;
        out.extend_from_slice(&body);
        Ok(out)
    }

    /// Decode a model written by [`HotGpModel::to_bytes`].
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, ModelError> {
        if bytes.len() < 12 || &bytes[..8] != MAGIC {
            return Err(ModelError::Snapshot("not a HOT-GP snapshot (bad magic)".into()));
        }
        let mut v = [0u8; 4];
        v.copy_from_slice(&bytes[8..12]);
        let format = u32::from_le_bytes(v);
        let predates = match format {
            2 => Some("mlp.nll_beta (format 3)"),
            3 => Some("the constant-output record (format 4)"),
            4 => Some("the residual scaling exponents (format 5)"),
            _ => None,
        };
        if let Some(what) = predates {
            return Err(ModelError::Snapshot(format!(
                "snapshot format {format} predates {what}; refit the model to replace it"
            )));
        }
        if format != FORMAT_VERSION {
            return Err(ModelError::Snapshot(format!("unsupported snapshot format {format}")));
        }
        let (snap, rest): (Snapshot, &[u8]) =
            postcard::take_from_bytes(&bytes[12..]).map_err(|e| ModelError::Snapshot(e.to_string()))?;
        if !rest.is_empty() {
            return Err(ModelError::Snapshot(format!("{} trailing bytes", rest.len())));
        }
        let nn = GaussianMlp::from_params(snap.nn, &snap.config.mlp)?;
        let ensemble = match snap.ensemble {
            Some(p) => Some(GaussianEnsemble::from_params(p, &snap.config.ensemble)?),
            None => None,
        };
        let mut gp = ResidualGp::new(snap.config.gp.clone());
        gp.params = snap.gp_params;
        gp.adam = snap.gp_adam;
        let predictor = match (&gp.params, &snap.norm) {
            (Some(_), Some(norm)) => {
                let p = gp.predictor()?;
                crate::model::gp_columns(&norm.constant_outputs, p.num_outputs(), snap.dims.output())?;
                Some(std::sync::Arc::new(p))
            }
            _ => None,
        };
        Ok(Self {
            dims: snap.dims,
            config: snap.config,
            version: snap.version,
            norm: snap.norm,
            nn,
            ensemble,
            gp,
            predictor,
            last_report: snap.last_report,
        })
    }
}
