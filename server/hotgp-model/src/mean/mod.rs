//! Neural-network mean (placeholder until written).
