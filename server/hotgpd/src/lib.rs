//! # hotgpd
//!
//! The HOT-GP model server: Zenoh queryables `<prefix>/<model>/{create,transitions,fit,
//! rollout,status,delete}` and `<prefix>/list` over the `hotgp-model` library, with
//! transitions and snapshots in SQLite. `main.rs` is thin: it parses flags ([`config`]), opens the
//! [`service::Service`] and calls [`server::run`].
//!
//! Modules: [`wire`] (keys, typed requests and replies, encoding within the limits),
//! [`service`] (one handler per operation), [`registry`] (stored models, loaded on
//! demand), [`model`] (one model's data and served version), [`fitworker`] (queued fits
//! on worker threads), [`storage`] (SQLite), [`server`] (Zenoh).

/// This build: the package version and the commit it was built from (`<commit>-dirty` when
/// server sources differed from it), as `hotgpd --version`, health and status report it.
pub const BUILD: &str = concat!(env!("CARGO_PKG_VERSION"), " ", env!("HOTGPD_BUILD"));

pub mod array;
pub mod config;
pub mod error;
pub mod fitqueue;
pub mod fitworker;
pub mod gate;
pub mod health;
pub mod model;
pub mod modelconf;
pub mod ownership;
pub mod pb;
pub mod raw;
pub mod registry;
pub mod report;
pub mod rules;
pub mod server;
pub mod service;
pub mod storage;
pub mod wire;
