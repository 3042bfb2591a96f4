//! Thin protocol edges (gRPC, HTTP/JSON): decode, call the engine, encode. Nothing below uses these types.
