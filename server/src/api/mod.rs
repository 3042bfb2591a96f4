//! Thin protocol edges (gRPC, HTTP/JSON): decode, call the engine, encode. Nothing below uses these types.

pub mod auth;
pub mod convert;
mod docs_page;
pub mod grpc;
pub mod http;
pub mod run;
pub mod stream;
