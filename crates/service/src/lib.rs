//! The gRPC service: the API that translates between gRPC and `lesv-query` (`api`), the
//! scene catalog that loads and re-verifies volumes (`catalog`), the configuration file
//! (`config`), Prometheus metrics (`metrics`) and bearer-token checks (`auth`). The `lesv`
//! binary (`server/`) starts it; nothing here parses command lines.

pub mod api;
pub mod auth;
pub mod catalog;
pub mod config;
pub mod metrics;
