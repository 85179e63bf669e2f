//! Sampling rules (placeholder until written).
