//! The Glimpse gRPC API, generated from `proto/glimpse.proto`.
//!
//! Generated code lives in the one [`pb`] module; the coordinator and workers map it to
//! domain types in one place each.

#[allow(clippy::all, clippy::pedantic, missing_docs)]
pub mod pb {
    tonic::include_proto!("glimpse.v1");

    /// Encoded file descriptor set, for gRPC server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        tonic::include_file_descriptor_set!("glimpse_descriptor");
}
