//! The wire `Rule` oneof to the model library's `RolloutRule`, with every parameter checked
//! up front so a bad rule is INVALID_ARGUMENT before any model math runs.

use hotgp_model::model::RolloutRule;
use hotgp_model::sampling::{RewardScale, Rule, TruncStdNormal};

use crate::error::ServiceError;
use crate::pb::{self, rule::Rule as PbRule};

/// The rule used when neither the request nor `create` names one: HOT-GP with the
/// percentile band [0.5, 1] (the paper's default), conditional-mean states, σ_r scaling.
pub fn default_rule() -> pb::Rule {
    pb::Rule {
        rule: Some(PbRule::HotGp(pb::HotGpRule {
            q_lo: 0.5,
            q_hi: 1.0,
            sample_state: false,
            reward_scale: pb::RewardScale::StdDev as i32,
        })),
    }
}

/// An unset or empty rule means "the default"; anything else is kept as sent.
pub fn resolve(rule: Option<&pb::Rule>, default: &pb::Rule) -> pb::Rule {
    match rule {
        Some(r) if r.rule.is_some() => *r,
        _ => *default,
    }
}

/// prost reads an unknown enum number as the default silently; reject it instead.
fn reward_scale(n: i32) -> Result<RewardScale, ServiceError> {
    match pb::RewardScale::try_from(n) {
        Ok(pb::RewardScale::StdDev) => Ok(RewardScale::StdDev),
        Ok(pb::RewardScale::Variance) => Ok(RewardScale::Variance),
        Err(_) => Err(ServiceError::decode(format!("reward_scale: unknown enum number {n}"))),
    }
}

fn percentiles(q_lo: f64, q_hi: f64) -> Result<(), ServiceError> {
    TruncStdNormal::from_percentiles(q_lo, q_hi)
        .map(|_| ())
        .map_err(ServiceError::from)
}

fn non_negative(name: &str, v: f64) -> Result<(), ServiceError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(ServiceError::invalid(format!(
            "{name} must be finite and >= 0, got {v}"
        )))
    }
}

/// Maps and validates a (resolved, non-empty) wire rule.
pub fn to_model(rule: &pb::Rule) -> Result<RolloutRule, ServiceError> {
    let r = rule
        .rule
        .as_ref()
        .ok_or_else(|| ServiceError::invalid("rule: no rule set"))?;
    Ok(match r {
        PbRule::Mean(_) => RolloutRule::Draw(Rule::Mean),
        PbRule::Sample(_) => RolloutRule::Draw(Rule::Sample),
        PbRule::HotGp(h) => {
            let scale = reward_scale(h.reward_scale)?;
            percentiles(h.q_lo, h.q_hi)?;
            RolloutRule::Draw(Rule::HotGp {
                q_lo: h.q_lo,
                q_hi: h.q_hi,
                sample_state: h.sample_state,
                reward_scale: scale,
            })
        }
        PbRule::OptimisticIndependent(o) => {
            let scale = reward_scale(o.reward_scale)?;
            percentiles(o.q_lo, o.q_hi)?;
            RolloutRule::Draw(Rule::OptimisticIndependent {
                q_lo: o.q_lo,
                q_hi: o.q_hi,
                reward_scale: scale,
            })
        }
        PbRule::Hucrl(h) => {
            non_negative("beta", h.beta)?;
            RolloutRule::Draw(Rule::Hucrl { beta: h.beta })
        }
        PbRule::HucrlSearch(h) => {
            non_negative("beta", h.beta)?;
            // +inf is "no clipping" (as the client documents); NaN and negatives are not.
            if h.clip.is_nan() || h.clip < 0.0 {
                return Err(ServiceError::invalid(format!(
                    "clip must be >= 0 (inf = no clipping), got {}",
                    h.clip
                )));
            }
            RolloutRule::HucrlSearch {
                beta: h.beta,
                num_samples: h.num_samples as usize,
                clip: h.clip,
            }
        }
    })
}

/// Whether the rule reads the request's `eta`.
pub fn needs_eta(rule: &RolloutRule) -> bool {
    matches!(rule, RolloutRule::Draw(Rule::Hucrl { .. }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pb::ErrorCode;

    fn wrap(r: PbRule) -> pb::Rule {
        pb::Rule { rule: Some(r) }
    }

    #[test]
    fn maps_every_rule() {
        assert_eq!(
            to_model(&wrap(PbRule::Mean(pb::MeanRule {}))).unwrap(),
            RolloutRule::Draw(Rule::Mean)
        );
        assert_eq!(
            to_model(&wrap(PbRule::Sample(pb::SampleRule {}))).unwrap(),
            RolloutRule::Draw(Rule::Sample)
        );
        assert_eq!(
            to_model(&default_rule()).unwrap(),
            RolloutRule::Draw(Rule::HotGp {
                q_lo: 0.5,
                q_hi: 1.0,
                sample_state: false,
                reward_scale: RewardScale::StdDev
            })
        );
        assert_eq!(
            to_model(&wrap(PbRule::HotGp(pb::HotGpRule {
                q_lo: 0.1,
                q_hi: 0.9,
                sample_state: true,
                reward_scale: pb::RewardScale::Variance as i32
            })))
            .unwrap(),
            RolloutRule::Draw(Rule::HotGp {
                q_lo: 0.1,
                q_hi: 0.9,
                sample_state: true,
                reward_scale: RewardScale::Variance
            })
        );
        assert_eq!(
            to_model(&wrap(PbRule::OptimisticIndependent(pb::OptimisticIndependentRule {
                q_lo: 0.2,
                q_hi: 1.0,
                reward_scale: 0
            })))
            .unwrap(),
            RolloutRule::Draw(Rule::OptimisticIndependent {
                q_lo: 0.2,
                q_hi: 1.0,
                reward_scale: RewardScale::StdDev
            })
        );
        let hucrl = to_model(&wrap(PbRule::Hucrl(pb::HucrlRule { beta: 1.5 }))).unwrap();
        assert_eq!(hucrl, RolloutRule::Draw(Rule::Hucrl { beta: 1.5 }));
        assert!(needs_eta(&hucrl));
        let search = to_model(&wrap(PbRule::HucrlSearch(pb::HucrlSearchRule {
            beta: 0.001,
            num_samples: 5,
            clip: 0.025,
        })))
        .unwrap();
        assert_eq!(
            search,
            RolloutRule::HucrlSearch {
                beta: 0.001,
                num_samples: 5,
                clip: 0.025
            }
        );
        assert!(!needs_eta(&search));
        // clip = inf is "no clipping" (the client's documented spelling).
        let unclipped = to_model(&wrap(PbRule::HucrlSearch(pb::HucrlSearchRule {
            beta: 0.001,
            num_samples: 5,
            clip: f64::INFINITY,
        })))
        .unwrap();
        assert_eq!(
            unclipped,
            RolloutRule::HucrlSearch {
                beta: 0.001,
                num_samples: 5,
                clip: f64::INFINITY
            }
        );
    }

    #[test]
    fn rejects_bad_parameters() {
        let code = |r: PbRule| to_model(&wrap(r)).unwrap_err().code;
        let hot = |q_lo, q_hi, reward_scale| {
            PbRule::HotGp(pb::HotGpRule {
                q_lo,
                q_hi,
                sample_state: false,
                reward_scale,
            })
        };
        assert_eq!(code(hot(0.9, 0.5, 0)), ErrorCode::InvalidArgument);
        assert_eq!(code(hot(-0.1, 0.5, 0)), ErrorCode::InvalidArgument);
        assert_eq!(code(hot(0.5, 1.5, 0)), ErrorCode::InvalidArgument);
        assert_eq!(code(hot(f64::NAN, 1.0, 0)), ErrorCode::InvalidArgument);
        assert_eq!(code(hot(0.5, 1.0, 7)), ErrorCode::Decode);
        assert_eq!(
            code(PbRule::OptimisticIndependent(pb::OptimisticIndependentRule {
                q_lo: 0.5,
                q_hi: 1.0,
                reward_scale: -1
            })),
            ErrorCode::Decode
        );
        assert_eq!(
            code(PbRule::Hucrl(pb::HucrlRule { beta: -1.0 })),
            ErrorCode::InvalidArgument
        );
        for clip in [f64::NAN, -0.5, f64::NEG_INFINITY] {
            assert_eq!(
                code(PbRule::HucrlSearch(pb::HucrlSearchRule {
                    beta: 0.1,
                    num_samples: 3,
                    clip
                })),
                ErrorCode::InvalidArgument,
                "clip {clip}"
            );
        }
        assert_eq!(
            to_model(&pb::Rule { rule: None }).unwrap_err().code,
            ErrorCode::InvalidArgument
        );
    }

    #[test]
    fn empty_rule_resolves_to_default() {
        let d = default_rule();
        assert_eq!(resolve(None, &d), d);
        assert_eq!(resolve(Some(&pb::Rule { rule: None }), &d), d);
        let mean = wrap(PbRule::Mean(pb::MeanRule {}));
        assert_eq!(resolve(Some(&mean), &d), mean);
    }
}
