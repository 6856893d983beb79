//! LESV engine and service.
//!
//! Data flows one way: `scene_io -> fusion -> volume` when building a scene,
//! `volume -> query` when answering, and `api` translates gRPC to and from `query`.

pub mod api;
pub mod auth;
pub mod bench;
pub mod catalog;
pub mod config;
pub mod features;
pub mod fusion;
pub mod geometry;
pub mod gpu;
pub mod jobs;
pub mod metrics;
mod morton;
pub mod onnx;
pub mod query;
pub mod scene_io;
pub mod synthetic;
pub mod text;
pub mod volume;

#[cfg(test)]
mod fuzz;
