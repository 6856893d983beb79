//! The `lesv` binary's library half: the benchmarks `lesv bench` runs (`bench`), kept in
//! a library so that `benches/` and the integration tests can call them. The service is
//! `lesv-service`, the engine the crates under `crates/` (docs/ARCHITECTURE.md).

pub mod bench;
