//! The parts of the `sa6d` tool that the black-box tests share: wire messages built from engine
//! types and files, and the connection flags.

pub mod server_args;
pub mod wire;

pub use server_args::{runtime, ServerArgs};
