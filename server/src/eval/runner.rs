//! The in-process runner of a [`Plan`]: any [`PoseEngine`] registers each planned object and
//! answers its queries; the answers become BOP result rows for [`crate::eval::evaluate`].

use std::time::Instant;

use crate::dataset::{Dataset, PoseEstimate};
use crate::engine::contract::{
    CancelFlag, Estimate, EstimateOptions, PoseEngine, Presence, ReferenceFrame,
};
use crate::engine::sa6d::Sa6dEngine;
use crate::error::Result;
use crate::eval::canonical::check_against_dataset;
use crate::eval::protocol::{
    gt_visible_mask, AbsentAnswer, ObjectPlan, ObjectRun, Plan, ProtocolRun, StreamAnswer,
};
use crate::frame::RgbdFrame;
use crate::math::Point3;

/// What the protocol needs beyond the service contract: an estimate from a target mask the
/// caller already has, replacing segmentation and identification (the ground-truth-mask rows).
/// No service caller has such a mask, so it stays out of [`PoseEngine`].
pub trait EvalEngine: PoseEngine {
    /// Like [`PoseEngine::estimate`], with the object's visible pixels given (one flag per
    /// frame pixel, row-major).
    fn estimate_with_mask(
        &self,
        model: &Self::Model,
        frame: &RgbdFrame,
        target_mask: &[bool],
        options: &EstimateOptions,
        cancel: &CancelFlag,
    ) -> Result<Estimate>;

    /// The model's canonical cloud, object frame, metres: the protocol checks it against the
    /// true model ([`check_against_dataset`]).
    fn canonical_points_in_object<'a>(&self, model: &'a Self::Model) -> &'a [Point3];
}

impl EvalEngine for Sa6dEngine {
    fn estimate_with_mask(
        &self,
        model: &Self::Model,
        frame: &RgbdFrame,
        target_mask: &[bool],
        options: &EstimateOptions,
        cancel: &CancelFlag,
    ) -> Result<Estimate> {
        Sa6dEngine::estimate_with_mask(self, model, frame, target_mask, options, cancel)
    }

    fn canonical_points_in_object<'a>(&self, model: &'a Self::Model) -> &'a [Point3] {
        &model.canonical.points_in_object
    }
}

/// Runs `plan` with `engine` (whose settings apply); `progress` hears about each object as it
/// finishes.
pub fn run_in_process<E: EvalEngine>(
    ds: &Dataset,
    engine: &E,
    plan: &Plan,
    progress: &mut dyn FnMut(&ObjectRun),
) -> Result<ProtocolRun> {
    let mut run = ProtocolRun::default();
    let cancel = CancelFlag::new();
    for object in &plan.objects {
        let obj = run_object(ds, engine, plan, object, &cancel, &mut run)?;
        progress(&obj);
        run.objects.push(obj);
    }
    Ok(run)
}

/// Registers one planned object and asks its queries; appends the answers to `run`.
fn run_object<E: EvalEngine>(
    ds: &Dataset,
    engine: &E,
    plan: &Plan,
    object: &ObjectPlan,
    cancel: &CancelFlag,
    run: &mut ProtocolRun,
) -> Result<ObjectRun> {
    let refs = object
        .references
        .iter()
        .map(|v| {
            let frame = ds
                .scene(&object.ref_split, v.scene_id)?
                .load_frame(v.im_id)?;
            ReferenceFrame::new(frame, v.camera_from_object)
        })
        .collect::<Result<Vec<_>>>()?;
    let t0 = Instant::now();
    let (model, report) = engine.register(&refs, &plan.register, cancel)?;
    let register_ms = t0.elapsed().as_secs_f64() * 1e3;
    drop(refs);
    let obj_id = object.obj_id;
    let mut obj = ObjectRun {
        obj_id,
        references: object
            .references
            .iter()
            .map(|v| (v.scene_id, v.im_id))
            .collect(),
        register_ms,
        model_bytes: engine.model_size_bytes(&model),
        diameter_mm: report.diameter_mm,
        fusion: Some(check_against_dataset(
            ds,
            obj_id,
            report.diameter_mm,
            engine.canonical_points_in_object(&model),
        )?),
        queries: 0,
        not_present: 0,
        symmetry: report.symmetry.kind,
        symmetric_in_dataset: ds.model_info(obj_id).is_ok_and(|i| i.is_symmetric()),
    };
    if plan.stream {
        stream_object(ds, engine, plan, object, &model, cancel, run, &mut obj)?;
        return Ok(obj);
    }
    for q in &object.queries {
        let (s, im) = (q.scene_id, q.im_id);
        let frame = ds.scene(&plan.test_split, s)?.load_frame(im)?;
        tracing::debug!(scene_id = s, im_id = im, obj_id, "eval query");
        let t = Instant::now();
        let est = if plan.gt_masks {
            let mask = gt_visible_mask(ds, &plan.test_split, s, im, obj_id)?;
            engine.estimate_with_mask(&model, &frame, &mask, &plan.estimate, cancel)?
        } else {
            engine.estimate(&model, &frame, &plan.estimate, cancel)?
        };
        let ms = t.elapsed().as_secs_f64() * 1e3;
        run.latencies_ms.push(ms);
        run.queried.push((s, im, obj_id));
        for st in &est.stage_timings {
            run.stage_ms.entry(st.stage).or_default().push(st.ms);
        }
        obj.queries += 1;
        if let Some(c) = est.cues {
            run.cues.push(((s, im, obj_id), c));
        }
        match (est.status, est.camera_from_object) {
            (Presence::Found, Some(pose)) => run.estimates.push(PoseEstimate {
                scene_id: s,
                im_id: im,
                obj_id,
                score: est.confidence as f64,
                camera_from_object: pose,
                time_s: ms / 1e3,
            }),
            _ => obj.not_present += 1,
        }
    }
    for &(s, im) in &object.absent {
        let frame = ds.scene(&plan.test_split, s)?.load_frame(im)?;
        let t = Instant::now();
        let est = engine.estimate(&model, &frame, &plan.estimate, cancel)?;
        let found = est.status == Presence::Found;
        run.absent.push(AbsentAnswer {
            obj_id,
            found,
            confidence: if found { est.confidence } else { 0.0 },
            cues: est.cues,
            ms: t.elapsed().as_secs_f64() * 1e3,
        });
    }
    Ok(obj)
}

/// Plays `object`'s sequence as a stream: the previous frame's found pose (same scene) is the
/// next frame's prior, as `EstimateStream` does; answers of frames that show the object become
/// result rows, every answer a [`StreamAnswer`]. Each frame is also answered without a prior
/// (the full pipeline), side by side, for the baseline figures.
#[allow(clippy::too_many_arguments)]
fn stream_object<E: EvalEngine>(
    ds: &Dataset,
    engine: &E,
    plan: &Plan,
    object: &ObjectPlan,
    model: &E::Model,
    cancel: &CancelFlag,
    run: &mut ProtocolRun,
    obj: &mut ObjectRun,
) -> Result<()> {
    let obj_id = object.obj_id;
    let mut scene = None;
    let mut prior = None;
    for f in &object.sequence {
        let answered_before = scene == Some(f.scene_id);
        if !answered_before {
            prior = None;
        }
        scene = Some(f.scene_id);
        let frame = ds
            .scene(&plan.test_split, f.scene_id)?
            .load_frame(f.im_id)?;
        let options = EstimateOptions {
            prior_camera_from_object: prior,
            ..plan.estimate
        };
        let t = Instant::now();
        let est = engine.estimate(model, &frame, &options, cancel)?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let track = est.track.in_stream(est.status, answered_before);
        let found = est.status == Presence::Found;
        let t = Instant::now();
        let base = engine.estimate(model, &frame, &plan.estimate, cancel)?;
        let base_ms = t.elapsed().as_secs_f64() * 1e3;
        let base_found = base.status == Presence::Found;
        if let (true, Some(pose)) = (base_found && f.present, base.camera_from_object) {
            run.unstreamed.push(PoseEstimate {
                scene_id: f.scene_id,
                im_id: f.im_id,
                obj_id,
                score: base.confidence as f64,
                camera_from_object: pose,
                time_s: base_ms / 1e3,
            });
        }
        tracing::debug!(
            obj_id,
            scene_id = f.scene_id,
            im_id = f.im_id,
            present = f.present,
            found,
            ?track,
            ms,
            confidence = est.confidence,
            "stream answer"
        );
        prior = est.camera_from_object.filter(|_| found);
        run.stream.push(StreamAnswer {
            frame: *f,
            obj_id,
            found,
            track,
            ms,
            unstreamed: Some((base_found, base_ms)),
        });
        if !f.present {
            continue;
        }
        run.latencies_ms.push(ms);
        run.queried.push((f.scene_id, f.im_id, obj_id));
        for st in &est.stage_timings {
            run.stage_ms.entry(st.stage).or_default().push(st.ms);
        }
        obj.queries += 1;
        if let Some(c) = est.cues {
            run.cues.push(((f.scene_id, f.im_id, obj_id), c));
        }
        match (est.status, est.camera_from_object) {
            (Presence::Found, Some(pose)) => run.estimates.push(PoseEstimate {
                scene_id: f.scene_id,
                im_id: f.im_id,
                obj_id,
                score: est.confidence as f64,
                camera_from_object: pose,
                time_s: ms / 1e3,
            }),
            _ => obj.not_present += 1,
        }
    }
    Ok(())
}
