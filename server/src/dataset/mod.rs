//! BOP datasets: reading and writing scenes, cameras, ground truth and result CSVs.
//!
//! - [`bop`]: [`bop::Dataset`] → [`bop::Scene`] → [`bop::View`] (frame + [`bop::GtInstance`]s), masks,
//!   [`bop::ModelInfo`] (diameter, symmetries), meshes.
//! - [`json`]: the BOP JSON files, parsed and validated (rotations, scales, sizes).
//! - [`ply`]: PLY meshes ([`ply::ModelMesh`]), read and write.
//! - [`csv`]: BOP result CSV ([`csv::PoseEstimate`]).

use std::path::PathBuf;

pub mod bop;
pub mod csv;
pub mod json;
pub mod ply;

pub use bop::{Dataset, GtInfo, GtInstance, ModelInfo, Scene, SceneCamera, View};
pub use csv::PoseEstimate;
pub use ply::ModelMesh;

/// Where the shared data folder is (`../shared` beside the checkout), so tests and tools find
/// `shared/data/...` without machine paths: `SA6D_SHARED_DIR` if set, else the checkout's sibling.
pub fn shared_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("SA6D_SHARED_DIR") {
        return PathBuf::from(dir);
    }
    // server/ → workspace root → its parent, which holds shared/.
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared")
}

/// The real YCB-Video development frames, or `None` (with a message on stderr saying so) when the
/// folder is missing, so that tests needing real data skip on a bare checkout. Under CI (`CI`
/// set, as CI runners do) a missing folder panics instead: there the data must be beside the
/// checkout, and a silent skip would hide that.
pub fn ycbv_real_dev() -> Option<PathBuf> {
    let dir = shared_dir().join("data/ycbv-real-dev");
    if dir.join("test").is_dir() {
        return Some(dir);
    }
    let msg = format!(
        "real data not found at {} (set SA6D_SHARED_DIR)",
        dir.display()
    );
    if std::env::var_os("CI").is_some_and(|v| !v.is_empty() && v != "false" && v != "0") {
        panic!("{msg}; CI is set, so tests that need it fail instead of skipping");
    }
    eprintln!("skipping: {msg}");
    None
}
