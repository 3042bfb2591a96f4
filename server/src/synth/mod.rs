//! The deterministic software renderer of cluttered tabletop scenes and its object generators.
