//! lmc
