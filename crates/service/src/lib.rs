//! The gRPC service: the API that translates between gRPC and `lesv-query` (`api`), the
//! scene catalog that loads and re-verifies volumes (`catalog`), the configuration file
//! (`config`), Prometheus metrics (`metrics`), bearer-token checks (`auth`) and the browser
//! viewer with its JSON endpoints (`viewer`). The `lesv`
//! binary (`server/`) starts it; nothing here parses command lines.

pub mod api;
pub mod auth;
pub mod catalog;
pub mod config;
pub mod metrics;
pub mod viewer;
