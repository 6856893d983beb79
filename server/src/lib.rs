//! The LESV service: the gRPC API, the scene catalog, configuration, metrics, auth, the
//! benchmarks, and (in `main.rs`) the `lesv` binary and its CLI.
//!
//! The engine lives in the crates below this one (`docs/ARCHITECTURE.md`): building a
//! scene is `lesv-scene -> lesv-geometry -> lesv-fusion -> lesv-volume` (run by
//! `lesv-jobs`), answering is `lesv-volume -> lesv-query <- lesv-models`; `api` only
//! translates between gRPC and `lesv-query`.

pub mod api;
pub mod auth;
pub mod bench;
pub mod catalog;
pub mod config;
pub mod metrics;

#[cfg(test)]
mod fuzz;
