//! One module per subcommand; each owns its `Args` and `run`.
pub mod align;
pub mod bench;
pub mod bench_inference;
pub mod bench_registration;
pub mod demo;
pub mod engine_config;
pub mod estimate;
pub mod eval;
pub mod eval_curve;
pub mod eval_pipeline;
pub mod eval_remote;
pub mod eval_seg;
pub mod load;
pub mod objects;
pub mod register;
pub mod segment_pairs;
pub mod synth;
