//! The parts of the `sa6d` tool that the black-box tests share: wire messages built from engine
//! types and files, the connection flags, the load driver of `sa6d load` and the remote runner
//! of `sa6d eval --server`.

pub mod eval_remote;
pub mod load;
pub mod server_args;
pub mod wire;

pub use server_args::{runtime, ServerArgs};
