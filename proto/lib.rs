//! Generated types of `proto/sa6d/v1/*.proto` (the wire contract only).
//!
//! `v1` holds the messages, the `PoseService` client and server, and proto3-JSON serde impls
//! (used by the HTTP/JSON API); `FILE_DESCRIPTOR_SET` feeds gRPC reflection.

/// The `sa6d.v1` package.
#[allow(clippy::all, missing_docs)]
pub mod v1 {
    include!(concat!(env!("OUT_DIR"), "/sa6d.v1.rs"));
    include!(concat!(env!("OUT_DIR"), "/sa6d.v1.serde.rs"));
}

/// Encoded `FileDescriptorSet` of every sa6d proto file, for tonic-reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/sa6d_descriptor.bin"));
