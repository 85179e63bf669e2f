//! The configuration a model is created with: the model library's `ModelConfig` plus what
//! the server keeps per model (its FIFO transition capacity), as one JSON object, and the
//! checks of its sizes against the server's [`Limits`] that run before anything is
//! allocated.

use hotgp_model::model::{Dims, ModelConfig, ModelKind};
use serde_json::Value;

use crate::config::Limits;
use crate::error::ServiceError;
use crate::pb::ErrorCode;

/// Transitions a model keeps unless its config says otherwise: the reference's 100k-step
/// runs plus their 5000 exploration steps, with room to spare. Older rows are evicted
/// first-in first-out, like a replay buffer.
pub const DEFAULT_MAX_TRANSITIONS: usize = 110_000;

/// The key of the per-model capacity in a model's config JSON.
pub const MAX_TRANSITIONS_KEY: &str = "max_transitions";

/// A model's configuration: `ModelConfig`'s keys and `max_transitions`, side by side.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelSettings {
    pub model: ModelConfig,
    /// FIFO capacity of the model's stored transitions.
    pub max_transitions: usize,
}

impl Default for ModelSettings {
    fn default() -> Self {
        Self {
            model: ModelConfig::default(),
            max_transitions: DEFAULT_MAX_TRANSITIONS,
        }
    }
}

impl ModelSettings {
    /// Parses a config JSON object (empty: every default), rejecting unknown keys at every
    /// nesting level: serde's `deny_unknown_fields` is not on every nested config struct,
    /// and a misspelt key that silently falls back to its default is the worst kind of
    /// config bug.
    pub fn parse(json: &str) -> Result<Self, ServiceError> {
        if json.trim().is_empty() {
            return Ok(Self::default());
        }
        let invalid = |e: String| ServiceError::invalid(format!("config_json: {e}"));
        let mut given: Value = serde_json::from_str(json).map_err(|e| invalid(e.to_string()))?;
        let max_transitions = match given.as_object_mut().and_then(|o| o.remove(MAX_TRANSITIONS_KEY)) {
            None => DEFAULT_MAX_TRANSITIONS,
            Some(v) => v
                .as_u64()
                .and_then(|n| usize::try_from(n).ok())
                .filter(|&n| n >= 1)
                .ok_or_else(|| invalid(format!("{MAX_TRANSITIONS_KEY} must be a positive integer, got {v}")))?,
        };
        let model: ModelConfig = serde_json::from_value(given.clone()).map_err(|e| invalid(e.to_string()))?;
        let resolved = serde_json::to_value(&model).map_err(|e| invalid(e.to_string()))?;
        match unknown_key(&given, &resolved, "") {
            Some(key) => Err(invalid(format!("unknown key {key:?}"))),
            None => Ok(Self { model, max_transitions }),
        }
    }

    /// The resolved config as JSON: every default filled in.
    pub fn to_json(&self) -> String {
        let mut v = serde_json::to_value(&self.model).unwrap_or(Value::Null);
        if let Some(o) = v.as_object_mut() {
            o.insert(MAX_TRANSITIONS_KEY.into(), Value::from(self.max_transitions));
        }
        v.to_string()
    }
}

/// The first key path of `given` that `resolved` (the same config with every default
/// filled in) lacks.
fn unknown_key(given: &Value, resolved: &Value, path: &str) -> Option<String> {
    let (Value::Object(g), Value::Object(r)) = (given, resolved) else {
        return None;
    };
    g.iter().find_map(|(k, v)| {
        let here = if path.is_empty() {
            k.clone()
        } else {
            format!("{path}.{k}")
        };
        match r.get(k) {
            None => Some(here),
            Some(rv) => unknown_key(v, rv, &here),
        }
    })
}

/// LIMIT_EXCEEDED naming the field, the value and the limit.
fn exceeded(field: &str, value: impl std::fmt::Display, limit: usize, flag: &str) -> ServiceError {
    ServiceError::new(
        ErrorCode::LimitExceeded,
        format!(
            "{field} = {value} exceeds this server's limit of {limit} (--{})",
            flag.replace('_', "-")
        ),
    )
}

fn at_most(field: &str, value: usize, limit: usize, flag: &str) -> Result<(), ServiceError> {
    if value > limit {
        Err(exceeded(field, value, limit, flag))
    } else {
        Ok(())
    }
}

/// Weights of an MLP `d_in → hidden^layers → 2·d_out` (mean and log-variance heads),
/// saturating (a config this large is refused anyway).
fn mlp_params(d_in: usize, d_out: usize, hidden: usize, layers: usize) -> usize {
    let first = d_in.saturating_add(1).saturating_mul(hidden);
    let middle = hidden
        .saturating_add(1)
        .saturating_mul(hidden)
        .saturating_mul(layers.saturating_sub(1));
    let heads = hidden.saturating_add(1).saturating_mul(d_out).saturating_mul(2);
    first.saturating_add(middle).saturating_add(heads)
}

impl Limits {
    /// The state and action dims against the limits.
    pub fn check_dims(&self, dims: Dims) -> Result<(), ServiceError> {
        at_most("state_dim", dims.state, self.max_state_dim, "max_state_dim")?;
        at_most("action_dim", dims.action, self.max_action_dim, "max_action_dim")
    }

    /// Every size a model config can name, against the limits; cheap arithmetic only, so
    /// it runs before the model (its weights, its GP) is allocated.
    pub fn check_model(&self, dims: Dims, s: &ModelSettings) -> Result<(), ServiceError> {
        self.check_dims(dims)?;
        let c = &s.model;
        at_most(
            MAX_TRANSITIONS_KEY,
            s.max_transitions,
            self.max_transitions,
            "max_transitions",
        )?;
        let (d_in, d_out) = (dims.input(), dims.output());
        for (prefix, mlp) in [("mlp", &c.mlp), ("ensemble.mlp", &c.ensemble.mlp)] {
            at_most(&format!("{prefix}.hidden"), mlp.hidden, self.max_hidden, "max_hidden")?;
            at_most(&format!("{prefix}.layers"), mlp.layers, self.max_layers, "max_layers")?;
            at_most(
                &format!("{prefix}.max_epochs"),
                mlp.max_epochs,
                self.max_epochs,
                "max_epochs",
            )?;
        }
        at_most("ensemble.members", c.ensemble.members, self.max_members, "max_members")?;
        // The mean MLP always exists; the ensemble's members only for the ensemble kind.
        let members = match c.kind {
            ModelKind::Ensemble => c.ensemble.members,
            ModelKind::Gp => 0,
        };
        let params = mlp_params(d_in, d_out, c.mlp.hidden, c.mlp.layers).saturating_add(
            mlp_params(d_in, d_out, c.ensemble.mlp.hidden, c.ensemble.mlp.layers).saturating_mul(members),
        );
        if params > self.max_nn_params {
            return Err(exceeded(
                "NN weights (mlp and ensemble members)",
                params,
                self.max_nn_params,
                "max_nn_params",
            ));
        }
        let gp = &c.gp;
        at_most("gp.num_inducing", gp.num_inducing, self.max_inducing, "max_inducing")?;
        let latents = gp.num_latents.unwrap_or(d_out);
        at_most("gp.num_latents", latents, self.max_latents, "max_latents")?;
        at_most("gp.noise_rank", gp.noise_rank, self.max_latents, "max_latents")?;
        at_most(
            "gp_subsample",
            c.gp_subsample,
            self.max_gp_subsample,
            "max_gp_subsample",
        )?;
        for (field, v) in [
            ("gp.max_epochs", gp.max_epochs),
            ("gp.min_epochs", gp.min_epochs),
            ("gp.max_iters", gp.max_iters),
            ("gp.kmeans_iters", gp.kmeans_iters),
            ("gp.window", gp.window),
            ("gp.lbfgs_memory", gp.lbfgs_memory),
        ] {
            at_most(field, v, self.max_epochs, "max_epochs")?;
        }
        let elements = latents
            .saturating_mul(gp.num_inducing)
            .saturating_mul(gp.num_inducing.saturating_add(c.gp_subsample));
        if elements > self.max_gp_elements {
            return Err(exceeded(
                "GP kernel matrix entries (latents x num_inducing x (num_inducing + gp_subsample))",
                elements,
                self.max_gp_elements,
                "max_gp_elements",
            ));
        }
        Ok(())
    }

    /// The cost knobs of a rollout rule.
    pub fn check_rule_cost(&self, num_samples: usize) -> Result<(), ServiceError> {
        at_most(
            "hucrl_search.num_samples",
            num_samples,
            self.max_hucrl_samples,
            "max_hucrl_samples",
        )
    }

    /// A rough upper bound of the working memory of a rollout of `n` rows at `dims`
    /// under a rule that builds the full covariance (`full_cov`), with the reply.
    pub fn rollout_bytes(n: usize, dims: Dims, full_cov: bool, return_prediction: bool) -> usize {
        let (d_in, t) = (dims.input(), dims.output());
        // Per row: inputs (raw, normalized, gathered), NN mean and log-variance, GP mean,
        // the outputs; plus the covariance entries the rule reads.
        let mut per_row = 4 * d_in + 8 * t;
        let cov = if full_cov { t * t } else { 2 * t };
        // The covariance itself, and with return_prediction its encoded copy and the
        // encoded reply.
        per_row += cov * if return_prediction { 3 } else { 1 };
        n.saturating_mul(per_row).saturating_mul(8)
    }

    /// The encoded size of a rollout reply of `n` rows (an upper bound, framing included).
    pub fn rollout_reply_bytes(n: usize, dims: Dims, return_prediction: bool) -> usize {
        let (d, t) = (dims.state, dims.output());
        let mut values = n * (d + 1);
        if return_prediction {
            values += n * (t + t * t);
        }
        values.saturating_mul(8).saturating_add(256)
    }
}

/// Whether a model-library rule reads the full covariance.
pub fn needs_full_cov(rule: &hotgp_model::model::RolloutRule) -> bool {
    match rule {
        hotgp_model::model::RolloutRule::Draw(r) => hotgp_model::sampling::partial_rule(r).is_none(),
        hotgp_model::model::RolloutRule::HucrlSearch { .. } => false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dims() -> Dims {
        Dims { state: 17, action: 6 }
    }

    fn code(json: &str) -> Option<ErrorCode> {
        let s = match ModelSettings::parse(json) {
            Ok(s) => s,
            Err(e) => return Some(e.code),
        };
        Limits::default().check_model(dims(), &s).err().map(|e| e.code)
    }

    #[test]
    fn the_default_and_the_reference_sizes_pass() {
        assert_eq!(code(""), None);
        assert_eq!(code(r#"{"kind": "ensemble"}"#), None);
        assert_eq!(code(r#"{"max_transitions": 260000}"#), None);
        let humanoid = Dims { state: 348, action: 17 };
        assert!(Limits::default()
            .check_model(humanoid, &ModelSettings::default())
            .is_ok());
    }

    #[test]
    fn every_size_past_its_limit_is_refused_naming_the_field() {
        for (json, field) in [
            (r#"{"mlp": {"hidden": 1000000000}}"#, "mlp.hidden"),
            (r#"{"mlp": {"layers": 100}}"#, "mlp.layers"),
            (r#"{"mlp": {"max_epochs": 1000000}}"#, "mlp.max_epochs"),
            (r#"{"ensemble": {"mlp": {"hidden": 100000}}}"#, "ensemble.mlp.hidden"),
            (r#"{"ensemble": {"members": 1000, "elites": 5}}"#, "ensemble.members"),
            (r#"{"gp": {"num_inducing": 100000000}}"#, "gp.num_inducing"),
            (r#"{"gp": {"num_latents": 100000}}"#, "gp.num_latents"),
            (r#"{"gp": {"noise_rank": 100000}}"#, "gp.noise_rank"),
            (r#"{"gp": {"max_epochs": 100000000}}"#, "gp.max_epochs"),
            (r#"{"gp": {"max_iters": 100000000}}"#, "gp.max_iters"),
            (r#"{"gp_subsample": 10000000}"#, "gp_subsample"),
            (r#"{"max_transitions": 1000000000}"#, "max_transitions"),
            (r#"{"mlp": {"hidden": 2048, "layers": 16}}"#, "NN weights"),
            (r#"{"gp": {"num_inducing": 4000}, "gp_subsample": 20000}"#, "GP kernel"),
        ] {
            let s = ModelSettings::parse(json).unwrap();
            let e = Limits::default().check_model(dims(), &s).unwrap_err();
            assert_eq!(e.code, ErrorCode::LimitExceeded, "{json}");
            assert!(e.message.starts_with(field), "{json}: {}", e.message);
            assert!(e.message.contains("limit of"), "{json}: {}", e.message);
        }
        let big = Dims {
            state: 100_000,
            action: 1,
        };
        let e = Limits::default()
            .check_model(big, &ModelSettings::default())
            .unwrap_err();
        assert!(e.message.starts_with("state_dim = 100000"), "{}", e.message);
    }

    #[test]
    fn max_transitions_round_trips_and_is_validated() {
        let s = ModelSettings::parse(r#"{"max_transitions": 5, "seed": 3}"#).unwrap();
        assert_eq!((s.max_transitions, s.model.seed), (5, 3));
        let back = ModelSettings::parse(&s.to_json()).unwrap();
        assert_eq!(back, s);
        assert_eq!(
            ModelSettings::parse("").unwrap().max_transitions,
            DEFAULT_MAX_TRANSITIONS
        );
        for bad in [
            r#"{"max_transitions": 0}"#,
            r#"{"max_transitions": -3}"#,
            r#"{"max_transitions": "x"}"#,
        ] {
            assert_eq!(code(bad), Some(ErrorCode::InvalidArgument), "{bad}");
        }
        assert_eq!(code(r#"{"mlp": {"hiden": 3}}"#), Some(ErrorCode::InvalidArgument));
    }
}
