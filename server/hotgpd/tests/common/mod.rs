//! What the integration tests share: the byte-level calls of [`hotgpd::raw`].

pub use hotgpd::raw;
