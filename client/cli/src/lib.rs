//! The parts of the `sa6d` tool that the black-box tests share: wire messages built from engine
//! types and files, the connection flags and the load driver of `sa6d load`.

pub mod load;
pub mod server_args;
pub mod wire;

pub use server_args::{runtime, ServerArgs};
