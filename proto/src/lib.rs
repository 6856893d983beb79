//! The `lesv.v1` wire contract, generated from `proto/lesv/v1/*.proto`.
//!
//! Both the server and the client crate depend on this crate; it holds no logic.

pub mod v1 {
    tonic::include_proto!("lesv.v1");
}

#[doc(hidden)]
pub mod revision1;

/// Encoded `FileDescriptorSet` of every lesv proto, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/lesv_descriptor.bin"));
