//! The synchronous contract between the service and a pose engine.
//!
//! The service (`api/`, `store/`) only ever calls [`PoseEngine`]: it decodes and validates wire
//! input into the types below, runs the engine on a blocking thread, persists [`PoseEngine::Model`]
//! with serde, and encodes the answers. Nothing here is async or knows a protocol type.
//!
//! Units and frames: poses are `camera_from_object` (object coordinates → camera coordinates) with
//! the translation in millimetres, as in BOP (`cam_R_m2c`, `cam_t_m2c`); depth is in millimetres.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::engine::confidence::ConfidenceCues;
use crate::error::{Error, Result};
use crate::frame::RgbdFrame;
use crate::math::{Iso3, Mat3, Real, Vec3};

/// Largest deviation of `RᵀR` from identity (per entry) accepted for a rotation given as a matrix.
pub const ROTATION_TOLERANCE: f64 = 1e-3;

/// A posed reference frame: what the robot's kinematics give for one view of a new object.
#[derive(Debug, Clone)]
pub struct ReferenceFrame {
    /// The validated RGB-D frame.
    pub frame: RgbdFrame,
    /// Pose of the object in this frame's camera, translation in mm.
    pub camera_from_object: Iso3,
}

impl ReferenceFrame {
    /// Pairs a frame with its pose, rejecting a non-finite pose or an object behind the camera.
    pub fn new(frame: RgbdFrame, camera_from_object: Iso3) -> Result<Self> {
        check_pose("camera_from_object", &camera_from_object)?;
        if camera_from_object.translation.vector.z <= 0.0 {
            return Err(Error::invalid(
                "camera_from_object.translation",
                "z must be > 0 (the object centre must lie in front of the camera)",
            ));
        }
        Ok(Self {
            frame,
            camera_from_object,
        })
    }
}

/// Checks that an already-built pose is finite and its rotation a unit quaternion.
///
/// `field` names the pose in the error (e.g. `"prior.camera_from_object"`).
pub fn check_pose(field: &str, pose: &Iso3) -> Result<()> {
    let q = pose.rotation.quaternion();
    if !q.coords.iter().all(|c| c.is_finite()) {
        return Err(Error::invalid(
            format!("{field}.rotation"),
            "must be finite",
        ));
    }
    if (q.norm() - 1.0).abs() > ROTATION_TOLERANCE as Real {
        return Err(Error::invalid(
            format!("{field}.rotation"),
            format!("quaternion norm {} is not 1", q.norm()),
        ));
    }
    if !pose.translation.vector.iter().all(|c| c.is_finite()) {
        return Err(Error::invalid(
            format!("{field}.translation"),
            "must be finite",
        ));
    }
    Ok(())
}

/// Builds a pose from a row-major 3×3 rotation and a translation in mm, as BOP and the wire carry
/// them, rejecting NaN, a non-orthonormal matrix or a reflection (det −1).
pub fn pose_from_rotation_matrix(
    field: &str,
    rotation_row_major: &[f64; 9],
    translation_mm: &[f64; 3],
) -> Result<Iso3> {
    let rot_field = format!("{field}.rotation");
    if !rotation_row_major.iter().all(|v| v.is_finite()) {
        return Err(Error::invalid(rot_field, "must be finite"));
    }
    if !translation_mm.iter().all(|v| v.is_finite()) {
        return Err(Error::invalid(
            format!("{field}.translation"),
            "must be finite",
        ));
    }
    let r = nalgebra::Matrix3::<f64>::from_row_slice(rotation_row_major);
    let off = (r.transpose() * r - nalgebra::Matrix3::identity())
        .abs()
        .max();
    if off > ROTATION_TOLERANCE {
        return Err(Error::invalid(
            rot_field,
            format!(
                "not orthonormal (max |RᵀR − I| = {off:.2e}, tolerance {ROTATION_TOLERANCE:.0e})"
            ),
        ));
    }
    let det = r.determinant();
    if det < 0.0 {
        return Err(Error::invalid(
            rot_field,
            format!("determinant {det:.3} is not +1 (a reflection, not a rotation)"),
        ));
    }
    let r32: Mat3 = r.cast::<Real>();
    let rotation = nalgebra::UnitQuaternion::from_matrix(&r32);
    let t = Vec3::new(
        translation_mm[0] as Real,
        translation_mm[1] as Real,
        translation_mm[2] as Real,
    );
    Ok(Iso3::from_parts(t.into(), rotation))
}

/// Knobs of registration; `Default` gives the values the service uses when the client sets none.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RegisterOptions {
    /// Upper bound on self-adaptation steps (the paper saw its best results near 12).
    pub max_adaptation_iterations: u32,
    /// Adaptation stops once the contrastive loss falls below this (paper: 0.01).
    pub loss_stop: f32,
    /// Seed of every random choice in registration, so that a registration can be repeated.
    pub seed: u64,
}

impl Default for RegisterOptions {
    fn default() -> Self {
        Self {
            max_adaptation_iterations: 30,
            loss_stop: 0.01,
            seed: 0,
        }
    }
}

/// What registration reports back to the caller (and the service persists next to the model).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RegisterReport {
    /// Final contrastive loss of the self-adaptation.
    pub loss: f32,
    /// Adaptation steps actually run.
    pub iterations: u32,
    /// Points in the fused canonical cloud.
    pub canonical_points: u32,
    /// Diameter estimated from the canonical cloud, mm (never an input).
    pub diameter_mm: f32,
    /// Wall time of registration, ms.
    pub time_ms: f64,
    /// Symmetry found in the fused cloud: whether ADD or ADD-S fits this object.
    #[serde(default)]
    pub symmetry: SymmetryReport,
}

/// How the object looks the same when turned, as registration found it from the fused cloud:
/// tells a caller whether the rotation about an axis is defined, and so whether ADD or ADD-S is fair.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum SymmetryKind {
    /// Registered before the service detected symmetry (an older stored object).
    #[default]
    Unknown,
    /// The shape alone fixes the rotation.
    None,
    /// The shape turns into itself about an axis but the print does not: colour fixes the rotation.
    TextureFixed,
    /// Neither shape nor colour changes when turned about the axis: the rotation about it is arbitrary.
    Continuous,
    /// A half turn about the axis changes neither shape nor colour (a plain box).
    Discrete,
}

/// The symmetry registration found, with its axis.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct SymmetryReport {
    /// What kind.
    pub kind: SymmetryKind,
    /// Unit direction of the axis, object frame (zero for `None` and `Unknown`).
    pub axis_in_object: [f32; 3],
    /// A point on the axis, object frame, mm.
    pub axis_point_mm: [f32; 3],
}

/// A presence threshold at the cosine's floor turns the presence test off: the best segment
/// answers however low it scores (segment scores are similarities minus a size cost, so they
/// can fall below −1). What a caller that knows the object is in the frame sends.
pub const PRESENCE_TEST_OFF: f32 = -1.0;

/// Knobs of one query.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EstimateOptions {
    /// Presence threshold on the target segment's score against r* (cosine, −1..1): below it the
    /// answer is `NotPresent`; [`PRESENCE_TEST_OFF`] never says so; `None` uses the engine's own
    /// (a floor on the found answer's confidence, which reads the segment's score too).
    pub min_confidence: Option<f32>,
    /// A pose expected to be close (e.g. the previous frame's in a stream); the engine may start
    /// from it but must check it against the frame rather than trust it.
    pub prior_camera_from_object: Option<Iso3>,
}

/// Whether the object was found in the frame; "not present" is a normal answer, not an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Presence {
    /// The object is in the frame; the estimate carries its pose.
    Found,
    /// No segment scored above the threshold.
    NotPresent,
}

/// How an answer given a prior pose was reached: whether the prior still fits the frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum Track {
    /// No prior was given: the full pipeline answered.
    #[default]
    Unspecified,
    /// The prior was refined against the depth around it and still fits: segmentation,
    /// retrieval and global registration were skipped.
    Tracking,
    /// The prior no longer fit; the full pipeline found the object again.
    Redetected,
    /// The prior no longer fit and the full pipeline found nothing: `NotPresent`.
    Lost,
}

impl Track {
    /// The state a stream reports for an object it answered before: an answer reached
    /// without a prior (the object was lost on an earlier frame) is a re-detection when
    /// found and still lost when not.
    pub fn in_stream(self, status: Presence, answered_before: bool) -> Track {
        match (self, answered_before, status) {
            (Track::Unspecified, true, Presence::Found) => Track::Redetected,
            (Track::Unspecified, true, Presence::NotPresent) => Track::Lost,
            (t, _, _) => t,
        }
    }
}

/// A binary mask, run-length encoded row-major: run lengths alternate background, foreground,
/// background, …, starting with background (possibly a zero-length run).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct MaskRle {
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Alternating run lengths; they sum to `width * height`.
    pub runs: Vec<u32>,
}

impl MaskRle {
    /// Encodes a row-major full-resolution bitmap (`true` = object), rejecting a wrong length.
    pub fn from_bitmap(width: u32, height: u32, bitmap: &[bool]) -> Result<Self> {
        if bitmap.len() != width as usize * height as usize {
            return Err(Error::invalid(
                "mask",
                format!(
                    "bitmap has {} pixels, expected {width}×{height}",
                    bitmap.len()
                ),
            ));
        }
        let mut runs = Vec::new();
        let mut current = false;
        let mut len = 0u32;
        for &px in bitmap {
            if px != current {
                runs.push(len);
                current = px;
                len = 0;
            }
            len += 1;
        }
        runs.push(len);
        Ok(Self {
            width,
            height,
            runs,
        })
    }

    /// Decodes to a row-major bitmap, rejecting runs that do not cover the image exactly.
    pub fn to_bitmap(&self) -> Result<Vec<bool>> {
        let total = self.width as u64 * self.height as u64;
        let sum: u64 = self.runs.iter().map(|&r| r as u64).sum();
        if sum != total {
            return Err(Error::invalid(
                "mask.runs",
                format!(
                    "runs sum to {sum}, expected {}×{} = {total}",
                    self.width, self.height
                ),
            ));
        }
        let mut out = Vec::with_capacity(total as usize);
        for (i, &r) in self.runs.iter().enumerate() {
            out.extend(std::iter::repeat_n(i % 2 == 1, r as usize));
        }
        Ok(out)
    }

    /// Number of foreground pixels.
    pub fn area(&self) -> u64 {
        self.runs.iter().skip(1).step_by(2).map(|&r| r as u64).sum()
    }
}

/// The square region of interest the query stage cropped around the object (RPM output).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Roi {
    /// Centre column, pixels.
    pub center_u_px: f32,
    /// Centre row, pixels.
    pub center_v_px: f32,
    /// Side length, pixels (d̂·f / z).
    pub size_px: f32,
}

/// Wall time of one pipeline stage; the name is static so metric labels stay bounded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StageTiming {
    /// Stage name, e.g. `"segment"`, `"rpm"`, `"initial_pose"`, `"refine"`, `"polish"`.
    pub stage: &'static str,
    /// Milliseconds spent in it.
    pub ms: f64,
}

/// The answer for one object in one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate {
    /// Found or not present.
    pub status: Presence,
    /// Pose (translation mm); `Some` exactly when `status` is `Found`.
    pub camera_from_object: Option<Iso3>,
    /// Found: the probability that the pose is right, in (0, 1)
    /// (`engine::confidence::pose_confidence`); not present: the best segment's score against r*.
    pub confidence: f32,
    /// Best over second-best segment score.
    pub conf_seg: f32,
    /// Full-resolution mask of the object's visible pixels, when found.
    pub mask: Option<MaskRle>,
    /// Region the initial pose and refinement worked in, when found.
    pub roi: Option<Roi>,
    /// Per-stage wall times in pipeline order.
    pub stage_timings: Vec<StageTiming>,
    /// Whether a prior was followed ([`Track::Unspecified`] without one).
    pub track: Track,
    /// Found: the cues `confidence` was computed from; the evaluation records them, so the
    /// confidence can be trained and checked on generated scenes.
    pub cues: Option<ConfidenceCues>,
}

/// Set by the service when the client goes away or the deadline passes; checked by the engine
/// between stages (and inside long loops) so abandoned work stops early.
#[derive(Debug, Clone, Default)]
pub struct CancelFlag(Arc<AtomicBool>);

impl CancelFlag {
    /// A flag that is not set.
    pub fn new() -> Self {
        Self::default()
    }

    /// Asks the work to stop; idempotent.
    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    /// Whether stopping was asked for.
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }

    /// `Err(Error::Cancelled)` naming the stage reached, once stopping was asked for.
    pub fn check(&self, stage: &str) -> Result<()> {
        if self.is_cancelled() {
            Err(Error::Cancelled(format!("stopped before {stage}")))
        } else {
            Ok(())
        }
    }
}

/// A pose engine: what the service needs of the pipeline, nothing more.
///
/// Calls are synchronous and CPU-bound; the service runs them on a blocking pool behind an
/// admission permit, so one engine instance serves many objects concurrently (`&self`).
pub trait PoseEngine: Send + Sync + 'static {
    /// Everything registration learned about one object; the service persists it with serde
    /// (a compact binary format), so it must round-trip exactly.
    type Model: Serialize + DeserializeOwned + Send + Sync + 'static;

    /// Short name for logs and `/ready` (e.g. `"sa6d"`).
    fn name(&self) -> &str;

    /// Version of `Model`'s serialized layout; the store skips (with a warning) files written
    /// with another version instead of misreading them. Bump it when `Model` changes.
    fn model_version(&self) -> u32;

    /// `Ok` once the engine can serve (models loaded); the service reports it on `/ready`.
    fn ready(&self) -> Result<()> {
        Ok(())
    }

    /// Learns an object from posed references (adaptation, fusion, crops).
    fn register(
        &self,
        references: &[ReferenceFrame],
        options: &RegisterOptions,
        cancel: &CancelFlag,
    ) -> Result<(Self::Model, RegisterReport)>;

    /// Finds the object in one frame.
    fn estimate(
        &self,
        model: &Self::Model,
        frame: &RgbdFrame,
        options: &EstimateOptions,
        cancel: &CancelFlag,
    ) -> Result<Estimate>;

    /// Finds several objects in one frame (`options` has one entry per model, answers come in
    /// the same order). Engines that share per-frame work across objects override it; the
    /// default asks [`PoseEngine::estimate`] object by object.
    fn estimate_many(
        &self,
        models: &[&Self::Model],
        frame: &RgbdFrame,
        options: &[EstimateOptions],
        cancel: &CancelFlag,
    ) -> Result<Vec<Estimate>> {
        if models.len() != options.len() {
            return Err(Error::Internal("one option set per object expected".into()));
        }
        models
            .iter()
            .zip(options)
            .map(|(m, o)| {
                cancel.check("estimation")?;
                self.estimate(m, frame, o, cancel)
            })
            .collect()
    }

    /// Approximate heap size of a model, for the objects-memory metric and limits.
    fn model_size_bytes(&self, model: &Self::Model) -> usize;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rle_round_trips_and_counts_area() {
        let bitmap = [true, true, false, false, false, true];
        let rle = MaskRle::from_bitmap(3, 2, &bitmap).unwrap();
        assert_eq!(rle.runs, vec![0, 2, 3, 1]);
        assert_eq!(rle.area(), 3);
        assert_eq!(rle.to_bitmap().unwrap(), bitmap);
        assert!(MaskRle::from_bitmap(3, 3, &bitmap).is_err());
        let bad = MaskRle {
            width: 3,
            height: 2,
            runs: vec![1, 1],
        };
        assert!(matches!(bad.to_bitmap(), Err(Error::InvalidInput { .. })));
    }

    #[test]
    fn rotation_matrix_is_checked() {
        let id = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let pose = pose_from_rotation_matrix("p", &id, &[1.0, 2.0, 300.0]).unwrap();
        assert_eq!(pose.translation.vector.z, 300.0);
        let scaled = [2.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let e = pose_from_rotation_matrix("p", &scaled, &[0.0; 3]).unwrap_err();
        assert!(matches!(e, Error::InvalidInput { ref field, .. } if field == "p.rotation"));
        let reflection = [-1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        assert!(pose_from_rotation_matrix("p", &reflection, &[0.0; 3]).is_err());
        let e = pose_from_rotation_matrix("p", &id, &[f64::NAN, 0.0, 0.0]).unwrap_err();
        assert!(matches!(e, Error::InvalidInput { ref field, .. } if field == "p.translation"));
    }

    #[test]
    fn cancel_flag_is_shared() {
        let flag = CancelFlag::new();
        let seen_by_engine = flag.clone();
        assert!(seen_by_engine.check("segment").is_ok());
        flag.cancel();
        assert!(matches!(
            seen_by_engine.check("segment"),
            Err(Error::Cancelled(_))
        ));
    }
}
