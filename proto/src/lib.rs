//! # stance-proto
//!
//! The Stance service contract, `stance.v1` (`proto/stance/v1/stance.proto`), compiled for
//! Rust: message types, the tonic server trait and the client. The proto file is the
//! reference for every field's meaning, units and error codes.

pub mod codec;
pub mod repeated;
pub mod widths;

/// The `stance.v1` package.
pub mod v1 {
    #![allow(missing_docs, clippy::all)]
    tonic::include_proto!("stance.v1");

    /// The encoded `FileDescriptorSet` of `stance.v1`, for gRPC server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/stance_v1_descriptor.bin"));
}
