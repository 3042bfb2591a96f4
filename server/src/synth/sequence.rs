//! Test sequences for tracking: the test frames of a target as one static cluttered scene seen
//! by a camera sweeping slowly around it, frame ids in time order, optionally with the target
//! taken away for the middle third of the frames and put back where it was.

use std::ops::Range;
use std::sync::Arc;

use crate::math::Iso3;
use crate::synth::camera::{sweep_cameras, viewpoint_of};
use crate::synth::generate::{rng_for, World, TAG_SEQUENCE};
use crate::synth::scene::{aim_point, Layout};

/// How the test frames of each target form one sequence (`sa6d synth --sequence`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Sequence {
    /// One static scene, the camera moving smoothly.
    Static,
    /// As `static`, but the target is taken away for the middle third of the frames and put
    /// back at the same place for the last third.
    Removed,
}

impl Sequence {
    /// The flag value, as written to `synth_info.json`.
    pub fn name(self) -> &'static str {
        match self {
            Sequence::Static => "static",
            Sequence::Removed => "removed",
        }
    }

    /// Frame indices of an `n`-frame sequence that do not show the target.
    pub fn absent_frames(self, n: usize) -> Range<usize> {
        match self {
            Sequence::Static => 0..0,
            Sequence::Removed => removed_frames(n),
        }
    }
}

/// Frames of an `n`-frame `removed` sequence without the target: indices in [n/3, 2n/3).
pub fn removed_frames(n: usize) -> Range<usize> {
    n / 3..2 * n / 3
}

impl World {
    /// The `n` frames (layout, camera_from_world) of target `t`'s test sequence: the layout that
    /// [`World::test_frame`] draws for image 0, seen along a slow sweep that starts where that
    /// frame's camera stands. Frames without the target share a layout that lacks it.
    pub fn sequence(
        &self,
        seed: u64,
        t: usize,
        n: usize,
        mode: Sequence,
    ) -> Vec<(Arc<Layout>, Iso3)> {
        let (layout, first_camera) = self.test_frame(seed, t, 0);
        let target = &layout.placements[0];
        let aim = aim_point(target, self.height_of(target));
        let mut rng = rng_for(seed, &[TAG_SEQUENCE, t as u64]);
        let cameras = sweep_cameras(&mut rng, viewpoint_of(&first_camera, aim), aim, n);
        let without = Arc::new(Layout {
            placements: layout.placements[1..].to_vec(),
            table: layout.table,
            light: layout.light,
        });
        let with = Arc::new(layout);
        let absent = mode.absent_frames(n);
        cameras
            .into_iter()
            .enumerate()
            .map(|(i, cam)| {
                let l = if absent.contains(&i) { &without } else { &with };
                (l.clone(), cam)
            })
            .collect()
    }
}
