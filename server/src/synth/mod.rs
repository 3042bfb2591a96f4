//! The deterministic scene generator: a software rasterizer of cluttered, occluded tabletop
//! scenes with procedural (or loaded) textured objects, sensor noise, and a BOP writer.
//!
//! - [`generate::generate`] writes a whole dataset (see README "Scenes, datasets and evaluation");
//!   [`generate::World`] gives access to single noise-free renders for tests and tools.
//! - Building blocks: [`raster`] (z-buffer), [`render`] (shading, masks), [`mesh`], [`shapes`],
//!   [`objects`] (the catalogue), [`textures`], [`scene`] (layouts), [`camera`], [`noise`],
//!   [`external`] (OBJ/PLY files), [`writer`] (BOP files), [`sequence`] (test frames as one
//!   moving-camera sequence).

pub mod camera;
pub mod contact;
pub mod external;
pub mod generate;
pub mod mesh;
pub mod noise;
pub mod objects;
pub mod raster;
pub mod render;
pub mod scene;
pub mod sequence;
pub mod shapes;
pub mod textures;
pub mod writer;

#[cfg(test)]
mod tests;

pub use generate::{generate, SynthConfig, SynthSummary, World};
pub use sequence::Sequence;
