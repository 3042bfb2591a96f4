//! The inference `Backend` trait and the ONNX Runtime backend on its own thread.
