//! Generated types of `proto/sa6d/v1/*.proto` (the wire contract only).
