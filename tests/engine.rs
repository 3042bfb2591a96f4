//! `CentroidTestEngine`: a small deterministic `PoseEngine`, a **test double** that stands in for
//! the real SA6D pipeline (issue #6) until it lands, so the service can be tested end to end.
//!
//! It still does real work on every frame. Registration segments each reference by region
//! growing on depth from the projected object centre, learns the object's mean colour and how far
//! the visible surface's centroid lies in front of the centre. Estimation segments the query by
//! colour, back-projects the mask, and moves its centroid back along the viewing ray by the learned
//! offset. Rotation is not estimated (the prior's, else the first reference's): fixtures use
//! spheres, whose pose is fixed by the translation.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use sa6d::engine::contract::{
    CancelFlag, Estimate, EstimateOptions, MaskRle, PoseEngine, Presence, ReferenceFrame,
    RegisterOptions, RegisterReport, Roi, StageTiming, SymmetryReport, Track,
};
use sa6d::error::{Error, Result};
use sa6d::frame::RgbdFrame;
use sa6d::math::{Iso3, Point3, Vec3};
use serde::{Deserialize, Serialize};

/// Largest per-channel colour difference still counted as the object.
const COLOUR_TOLERANCE: f32 = 40.0;
/// Depth step between neighbours that still belongs to one surface, mm.
const DEPTH_STEP_MM: f32 = 15.0;
/// Fewer matching pixels than this means "not present".
const MIN_PIXELS: usize = 20;

/// What the test engine learns about an object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CentroidModel {
    /// Mean RGB of the object's pixels over all references.
    pub colour: [f32; 3],
    /// Mean distance from the visible-surface centroid to the object centre, mm.
    pub surface_to_centre_mm: f32,
    /// Largest distance of a surface point from the centre, mm.
    pub radius_mm: f32,
    /// Rotation (i, j, k, w) of the first reference, returned when there is no prior.
    pub rotation_ijkw: [f32; 4],
}

/// The test double. `delay` makes each estimate take at least that long (checking the cancel
/// flag every millisecond), for overload, deadline and drain tests.
#[derive(Debug, Clone, Default)]
pub struct CentroidTestEngine {
    /// Extra time spent in every estimate.
    pub delay: Duration,
    /// Estimates that stopped because the service cancelled them.
    pub cancelled: Arc<AtomicUsize>,
    /// Estimates that ran to the end.
    pub completed: Arc<AtomicUsize>,
    /// Added to the model version (1), to play an engine upgrade that changes the model layout.
    pub version_bump: u32,
    /// Set to play an engine whose inference died: `ready` then fails.
    pub broken: Arc<AtomicBool>,
    /// Extra time spent in every registration (checking the cancel flag), for tests of
    /// registrations that overlap or die half-way.
    pub register_delay: Duration,
}

impl CentroidTestEngine {
    /// An engine whose estimates take at least `delay`.
    pub fn with_delay(delay: Duration) -> Self {
        Self {
            delay,
            ..Self::default()
        }
    }
}

/// Pixels connected to `seed` over depth steps below `DEPTH_STEP_MM`.
fn grow_region(frame: &RgbdFrame, seed: (u32, u32)) -> Vec<bool> {
    let (w, h) = (frame.width(), frame.height());
    let mut inside = vec![false; (w * h) as usize];
    let d = &frame.depth_mm;
    if d.at(seed.0, seed.1) <= 0.0 {
        return inside;
    }
    let mut stack = vec![seed];
    inside[(seed.1 * w + seed.0) as usize] = true;
    while let Some((u, v)) = stack.pop() {
        let here = d.at(u, v);
        let neighbours = [
            (u.wrapping_sub(1), v),
            (u + 1, v),
            (u, v.wrapping_sub(1)),
            (u, v + 1),
        ];
        for (nu, nv) in neighbours {
            if nu >= w || nv >= h {
                continue;
            }
            let i = (nv * w + nu) as usize;
            let there = d.at(nu, nv);
            if !inside[i] && there > 0.0 && (there - here).abs() < DEPTH_STEP_MM {
                inside[i] = true;
                stack.push((nu, nv));
            }
        }
    }
    inside
}

/// Back-projected points of the masked pixels, in camera coordinates (mm).
fn points(frame: &RgbdFrame, mask: &[bool]) -> Vec<Point3> {
    let w = frame.width();
    mask.iter()
        .enumerate()
        .filter(|(_, m)| **m)
        .filter_map(|(i, _)| {
            let (u, v) = (i as u32 % w, i as u32 / w);
            let z = frame.depth_mm.at(u, v);
            (z > 0.0).then(|| frame.intrinsics.back_project(u as f64, v as f64, z as f64))
        })
        .collect()
}

fn centroid(ps: &[Point3]) -> Point3 {
    let sum = ps.iter().fold(Vec3::zeros(), |a, p| a + p.coords);
    Point3::from(sum / ps.len().max(1) as f32)
}

impl PoseEngine for CentroidTestEngine {
    type Model = CentroidModel;

    fn name(&self) -> &str {
        "centroid-test-double"
    }

    fn model_version(&self) -> u32 {
        1 + self.version_bump
    }

    fn ready(&self) -> Result<()> {
        if self.broken.load(Ordering::SeqCst) {
            Err(Error::NotReady("test engine marked broken".into()))
        } else {
            Ok(())
        }
    }

    fn register(
        &self,
        references: &[ReferenceFrame],
        _options: &RegisterOptions,
        cancel: &CancelFlag,
    ) -> Result<(CentroidModel, RegisterReport)> {
        let started = Instant::now();
        while started.elapsed() < self.register_delay {
            cancel.check("test engine registration delay")?;
            std::thread::sleep(Duration::from_millis(1));
        }
        let mut colour = [0f64; 3];
        let mut n_colour = 0usize;
        let (mut offsets, mut radius, mut total_points) = (Vec::new(), 0f32, 0usize);
        for (n, r) in references.iter().enumerate() {
            cancel.check("reference segmentation")?;
            let centre = Point3::from(r.camera_from_object.translation.vector);
            let Some((u, v)) = r.frame.intrinsics.project(&centre) else {
                continue;
            };
            let (u, v) = (u.round() as i64, v.round() as i64);
            if u < 0 || v < 0 || u >= r.frame.width() as i64 || v >= r.frame.height() as i64 {
                continue;
            }
            let mask = grow_region(&r.frame, (u as u32, v as u32));
            let ps = points(&r.frame, &mask);
            if ps.len() < MIN_PIXELS {
                tracing::debug!(
                    reference = n,
                    "centre pixel not on the object; reference skipped"
                );
                continue;
            }
            for (px, m) in r.frame.rgb.pixels().zip(&mask) {
                if *m {
                    for (sum, v) in colour.iter_mut().zip(px.0) {
                        *sum += v as f64;
                    }
                    n_colour += 1;
                }
            }
            offsets.push((centroid(&ps) - centre).norm());
            radius = ps
                .iter()
                .map(|p| (p - centre).norm())
                .fold(radius, f32::max);
            total_points += ps.len();
        }
        if offsets.is_empty() {
            return Err(Error::FailedPrecondition(
                "no reference shows the object at its projected centre".into(),
            ));
        }
        let q = references[0].camera_from_object.rotation.quaternion();
        let model = CentroidModel {
            colour: colour.map(|c| (c / n_colour as f64) as f32),
            surface_to_centre_mm: offsets.iter().sum::<f32>() / offsets.len() as f32,
            radius_mm: radius,
            rotation_ijkw: [q.i, q.j, q.k, q.w],
        };
        let report = RegisterReport {
            loss: 0.0,
            iterations: 0,
            canonical_points: total_points as u32,
            diameter_mm: 2.0 * radius,
            time_ms: started.elapsed().as_secs_f64() * 1000.0,
            symmetry: SymmetryReport::default(),
        };
        Ok((model, report))
    }

    fn estimate(
        &self,
        model: &CentroidModel,
        frame: &RgbdFrame,
        options: &EstimateOptions,
        cancel: &CancelFlag,
    ) -> Result<Estimate> {
        let until = Instant::now() + self.delay;
        while Instant::now() < until {
            if cancel.is_cancelled() {
                self.cancelled.fetch_add(1, Ordering::SeqCst);
                return Err(Error::Cancelled("test engine delay".into()));
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        let t0 = Instant::now();
        cancel.check("segment")?;
        let mut colour_error = 0f32;
        let mask: Vec<bool> = frame
            .rgb
            .pixels()
            .map(|p| {
                let e = (0..3)
                    .map(|c| (p.0[c] as f32 - model.colour[c]).abs())
                    .fold(0f32, f32::max);
                let hit = e < COLOUR_TOLERANCE;
                if hit {
                    colour_error += e;
                }
                hit
            })
            .collect();
        let segment_ms = t0.elapsed().as_secs_f64() * 1000.0;
        cancel.check("centroid")?;
        let t1 = Instant::now();
        let ps = points(frame, &mask);
        let hits = mask.iter().filter(|m| **m).count();
        let confidence = if hits == 0 {
            0.0
        } else {
            1.0 - colour_error / hits as f32 / COLOUR_TOLERANCE
        };
        let threshold = options.min_confidence.unwrap_or(0.3);
        let timings = |centroid_ms| {
            vec![
                StageTiming {
                    stage: "segment",
                    ms: segment_ms,
                },
                StageTiming {
                    stage: "centroid",
                    ms: centroid_ms,
                },
            ]
        };
        if ps.len() < MIN_PIXELS || confidence < threshold {
            self.completed.fetch_add(1, Ordering::SeqCst);
            return Ok(Estimate {
                status: Presence::NotPresent,
                camera_from_object: None,
                confidence,
                conf_seg: 0.0,
                mask: None,
                roi: None,
                stage_timings: timings(t1.elapsed().as_secs_f64() * 1000.0),
                track: Track::Unspecified,
                cues: None,
            });
        }
        let c = centroid(&ps);
        let centre = c + c.coords.normalize() * model.surface_to_centre_mm;
        let rotation = match &options.prior_camera_from_object {
            Some(prior) => prior.rotation,
            None => {
                let [i, j, k, w] = model.rotation_ijkw;
                nalgebra::UnitQuaternion::new_normalize(nalgebra::Quaternion::new(w, i, j, k))
            }
        };
        let pose = Iso3::from_parts(centre.coords.into(), rotation);
        let (u, v) = frame.intrinsics.project(&centre).unwrap_or((0.0, 0.0));
        let roi = Roi {
            center_u_px: u as f32,
            center_v_px: v as f32,
            size_px: (2.0 * model.radius_mm as f64 * frame.intrinsics.fx / centre.z as f64) as f32,
        };
        let mask = MaskRle::from_bitmap(frame.width(), frame.height(), &mask)?;
        self.completed.fetch_add(1, Ordering::SeqCst);
        Ok(Estimate {
            status: Presence::Found,
            camera_from_object: Some(pose),
            confidence,
            conf_seg: ps.len() as f32 / hits as f32,
            mask: Some(mask),
            roi: Some(roi),
            stage_timings: timings(t1.elapsed().as_secs_f64() * 1000.0),
            track: Track::Unspecified,
            cues: None,
        })
    }

    fn model_size_bytes(&self, _model: &CentroidModel) -> usize {
        std::mem::size_of::<CentroidModel>()
    }
}
