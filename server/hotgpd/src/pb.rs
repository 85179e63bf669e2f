//! The wire types, generated from `proto/hotgp.proto` by build.rs (prost + protox).
#![allow(
    missing_docs,
    clippy::doc_markdown,
    clippy::large_enum_variant,
    clippy::enum_variant_names
)]

include!(concat!(env!("OUT_DIR"), "/hotgp.v1.rs"));
