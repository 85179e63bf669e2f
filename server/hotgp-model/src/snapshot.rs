//! Model snapshots: everything needed to resume serving and warm-started fitting.
//!
//! # Format (version 6)
//!
//! ```text
//! bytes 0..8    magic  b"HOTGPSNP"
//! bytes 8..12   format version, u32 little-endian (currently 6)
//! bytes 12..    postcard encoding (https://postcard.jamesmunns.com, wire format 1.0)
//!               of `Snapshot`: dims, config, model version, normalizers, the core
//!               (GP kind: NN weights and Adam moments, GP flat parameters (layout in
//!               `lmc::Layout`) and GP Adam state; ensemble kind: its members), last
//!               fit report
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
//! residual scaling exponents (in place of on/off flags), 6 stores only the parts of
//! the model's kind (5 stored an unused NN for an ensemble model); 5 is still read. An
//! older snapshot is rejected with a message saying which field it predates, and
//! `hotgpd` then serves that model unfitted, with its transitions, until its next fit.

use serde::{Deserialize, Serialize};

use crate::lmc::{GpParams, ResidualGp};
use crate::mean::{EnsembleParams, GaussianEnsemble, GaussianMlp, MlpParams};
use crate::model::{gp_columns, Core, Dims, FitReport, GpCore, HotGpModel, ModelConfig, ModelKind, Normalizers};
use crate::optim::Adam;
use crate::ModelError;

const MAGIC: &[u8; 8] = b"HOTGPSNP";
const FORMAT_VERSION: u32 = 6;

#[derive(Serialize, Deserialize)]
struct Snapshot {
    dims: Dims,
    config: ModelConfig,
    version: u64,
    norm: Option<Normalizers>,
    core: CoreState,
    last_report: Option<FitReport>,
}

/// The state of a [`Core`], one variant per model kind.
// One per snapshot while it is encoded or decoded: its size does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Serialize, Deserialize)]
enum CoreState {
    Gp {
        nn: MlpParams,
        gp_params: Option<GpParams>,
        gp_adam: Option<Adam>,
    },
    Ensemble(EnsembleParams),
}

/// Format 5: every model held an NN and a GP, and an ensemble besides for that kind.
#[derive(Deserialize)]
struct SnapshotV5 {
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

impl From<SnapshotV5> for Snapshot {
    fn from(v: SnapshotV5) -> Self {
        let core = match (v.config.kind, v.ensemble) {
            (ModelKind::Ensemble, Some(members)) => CoreState::Ensemble(members),
            _ => CoreState::Gp {
                nn: v.nn,
                gp_params: v.gp_params,
                gp_adam: v.gp_adam,
            },
        };
        Snapshot {
            dims: v.dims,
            config: v.config,
            version: v.version,
            norm: v.norm,
            core,
            last_report: v.last_report,
        }
    }
}

/// Decode one postcard value that must fill `bytes` exactly.
fn decode_all<'a, T: Deserialize<'a>>(bytes: &'a [u8]) -> Result<T, ModelError> {
    let (value, rest): (T, &[u8]) =
        postcard::take_from_bytes(bytes).map_err(|e| ModelError::Snapshot(e.to_string()))?;
    if !rest.is_empty() {
        return Err(ModelError::Snapshot(format!("{} trailing bytes", rest.len())));
    }
    Ok(value)
}

impl HotGpModel {
    /// Encode the model (see the module docs for the format).
    pub fn to_bytes(&self) -> Result<Vec<u8>, ModelError> {
        let core = match &self.core {
            Core::Gp(c) => CoreState::Gp {
                nn: c.nn.to_params(),
                gp_params: c.gp.params.clone(),
                gp_adam: c.gp.adam.clone(),
            },
            Core::Ensemble(e) => CoreState::Ensemble(e.to_params()),
        };
        let snap = Snapshot {
            dims: self.dims,
            config: self.config.clone(),
            version: self.version,
            norm: self.norm.clone(),
            core,
            last_report: self.last_report.clone(),
        };
        let mut out = Vec::with_capacity(1 << 20);
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        let body = postcard::to_stdvec(&snap).map_err(|e| ModelError::Snapshot(e.to_string()))?;
        out.extend_from_slice(&body);
        Ok(out)
    }

    /// Decode a model written by [`HotGpModel::to_bytes`] (this format or format 5).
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
        let snap: Snapshot = match format {
            FORMAT_VERSION => decode_all(&bytes[12..])?,
            5 => decode_all::<SnapshotV5>(&bytes[12..])?.into(),
            _ => return Err(ModelError::Snapshot(format!("unsupported snapshot format {format}"))),
        };
        let core = match (snap.config.kind, snap.core) {
            (ModelKind::Gp, CoreState::Gp { nn, gp_params, gp_adam }) => {
                let nn = GaussianMlp::from_params(nn, &snap.config.mlp)?;
                let mut gp = ResidualGp::new(snap.config.gp.clone());
                gp.params = gp_params;
                gp.adam = gp_adam;
                let predictor = match (&gp.params, &snap.norm) {
                    (Some(_), Some(norm)) => {
                        let p = gp.predictor()?;
                        gp_columns(&norm.constant_outputs, p.num_outputs(), snap.dims.output())?;
                        Some(std::sync::Arc::new(p))
                    }
                    _ => None,
                };
                Core::Gp(GpCore { nn, gp, predictor })
            }
            (ModelKind::Ensemble, CoreState::Ensemble(p)) => {
                Core::Ensemble(GaussianEnsemble::from_params(p, &snap.config.ensemble)?)
            }
            (kind, _) => {
                return Err(ModelError::Snapshot(format!(
                    "the config says {kind:?} but the snapshot holds the other kind's parts"
                )))
            }
        };
        Ok(Self {
            dims: snap.dims,
            config: snap.config,
            version: snap.version,
            norm: snap.norm,
            core,
            last_report: snap.last_report,
        })
    }
}
