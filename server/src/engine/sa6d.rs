//! [`Sa6dEngine`]: the real pose engine behind the service's [`PoseEngine`] contract. This is the
//! one place where the contract's millimetres become the pipeline's metres and back.

use std::sync::Arc;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::engine::confidence::{confidence_cues, pose_confidence};
use crate::engine::contract::{
    CancelFlag, Estimate, EstimateOptions, MaskRle, PoseEngine, Presence, ReferenceFrame,
    RegisterOptions, RegisterReport, SymmetryKind, SymmetryReport, PRESENCE_TEST_OFF,
};
use crate::engine::crops::roi_for_pose;
use crate::engine::many::{query_many, ObjectQuery};
use crate::engine::model::{ObjectModel, MODEL_VERSION};
use crate::engine::nets::Networks;
use crate::engine::query::{detect, QueryConfig, QueryInputs, QueryOutcome};
use crate::engine::register::{register, RefInput};
use crate::error::Result;
use crate::frame::RgbdFrame;
use crate::math::Iso3;
use crate::vision::adapt::AdaptConfig;
use crate::vision::segment::{GeometricSegmentor, LearnedSegmentor, Segmentor, SegmentorConfig};

use crate::units::mm_from_m;
pub use crate::units::{pose_m_to_mm, pose_mm_to_m};

/// Settings of the engine. A JSON file can override any subset of the defaults
/// ([`EngineConfig::from_json_file`]); unknown keys and out-of-range values are refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
#[non_exhaustive]
pub struct EngineConfig {
    /// Query-stage knobs (ablation, hypothesis counts, identification).
    pub query: QueryConfig,
    /// Adaptation knobs (the per-call iteration cap, stop loss and seed override these).
    pub adapt: AdaptConfig,
    /// In-plane rolls of the reference crop embeddings ([`DEFAULT_ROLL_STEPS`] = every 45°).
    pub roll_steps: usize,
    /// Thresholds of the geometric segmentor (unused once [`Sa6dEngine::with_segmentor`]
    /// replaces it); its plane, fragment and band settings also serve the learned one.
    pub segment: SegmentorConfig,
    /// Which segmentor: `geometric` (default) or `learned`.
    pub segmentor: SegmentorKind,
}

/// Default in-plane rolls of the reference crops: eight, one every 45°. Retrieval compares a
/// query crop with every roll, so fewer rolls mean fewer embeddings at registration and a
/// coarser in-plane start for the pose.
pub const DEFAULT_ROLL_STEPS: usize = 8;

impl Default for EngineConfig {
    fn default() -> Self {
        Self {
            query: QueryConfig::default(),
            adapt: AdaptConfig::default(),
            roll_steps: DEFAULT_ROLL_STEPS,
            segment: SegmentorConfig::default(),
            segmentor: SegmentorKind::default(),
        }
    }
}

/// Which segmentor the engine uses ([`EngineConfig::segmentor`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SegmentorKind {
    /// The hand-set geometric rules ([`GeometricSegmentor`]): the default while the learned
    /// grouping's poses on real frames trail theirs.
    #[default]
    Geometric,
    /// The learned grouping ([`LearnedSegmentor`]): better segments on generated and real
    /// frames, poses at least as good on generated ones.
    Learned,
}

/// The segmentor `config` names over `nets`. The learned one needs the networks' pair model
/// (ONNX Runtime); without it (hand-made test networks) the geometric one stands in.
pub fn segmentor_for(nets: &dyn Networks, config: &EngineConfig) -> Arc<dyn Segmentor> {
    match (config.segmentor, nets.pair_scorer()) {
        (SegmentorKind::Learned, Some(scorer)) => {
            Arc::new(LearnedSegmentor::new(scorer, config.segment.clone()))
        }
        (SegmentorKind::Learned, None) => {
            tracing::warn!("no pair model in these networks: the geometric segmentor stands in");
            Arc::new(GeometricSegmentor::new(config.segment.clone()))
        }
        (SegmentorKind::Geometric, _) => Arc::new(GeometricSegmentor::new(config.segment.clone())),
    }
}

/// The SA6D pipeline: segmentor, networks and settings; stateless per object (`&self`).
pub struct Sa6dEngine {
    nets: Arc<dyn Networks>,
    segmentor: Arc<dyn Segmentor>,
    /// The learned grouping that cuts registration's targets ([`crate::engine::cut`]), when the
    /// segmentor is the geometric one and the networks have the pair model.
    cutter: Option<Arc<dyn Segmentor>>,
    config: EngineConfig,
}

impl Sa6dEngine {
    /// An engine over the given networks with the segmentor the settings name
    /// ([`segmentor_for`]).
    pub fn new(nets: Arc<dyn Networks>, config: EngineConfig) -> Self {
        let cutter = nets
            .pair_scorer()
            .filter(|_| config.segmentor == SegmentorKind::Geometric)
            .map(|scorer| -> Arc<dyn Segmentor> {
                Arc::new(LearnedSegmentor::new(scorer, config.segment.clone()))
            });
        Self {
            segmentor: segmentor_for(nets.as_ref(), &config),
            cutter,
            nets,
            config,
        }
    }

    /// Replaces the segmentor (e.g. a trained one).
    pub fn with_segmentor(mut self, segmentor: Arc<dyn Segmentor>) -> Self {
        self.segmentor = segmentor;
        self
    }

    /// The settings.
    pub fn config(&self) -> &EngineConfig {
        &self.config
    }

    /// The query in metres with every refined hypothesis: what `estimate` answers from, kept
    /// whole for diagnostics and evaluation tools.
    pub fn query_detailed(
        &self,
        model: &ObjectModel,
        frame: &RgbdFrame,
        options: &EstimateOptions,
        cancel: &CancelFlag,
    ) -> Result<QueryOutcome> {
        let mut outs = self.query_many(&[model], frame, std::slice::from_ref(options), cancel)?;
        outs.pop()
            .ok_or_else(|| crate::Error::Internal("no answer for the object".into()))
    }

    /// [`Self::query_detailed`] for several objects of one frame, sharing the per-frame work
    /// ([`query_many`]).
    fn query_many(
        &self,
        models: &[&ObjectModel],
        frame: &RgbdFrame,
        options: &[EstimateOptions],
        cancel: &CancelFlag,
    ) -> Result<Vec<QueryOutcome>> {
        let priors: Vec<Option<Iso3>> = options
            .iter()
            .map(|o| o.prior_camera_from_object.as_ref().map(pose_mm_to_m))
            .collect();
        let objects: Vec<ObjectQuery<'_>> = models
            .iter()
            .zip(options)
            .zip(&priors)
            .map(|((model, o), prior)| ObjectQuery {
                model,
                config: self.query_config(o),
                prior: prior.as_ref(),
            })
            .collect();
        query_many(
            &objects,
            frame,
            self.segmentor.as_ref(),
            self.nets.as_ref(),
            cancel,
        )
    }

    /// The query settings of one object's options (its presence threshold).
    fn query_config(&self, options: &EstimateOptions) -> QueryConfig {
        let mut cfg = self.config.query;
        if let Some(c) = options.min_confidence {
            cfg.min_confidence = Some(if c <= PRESENCE_TEST_OFF { f32::MIN } else { c });
        }
        cfg
    }

    /// [`Self::query_detailed`] from a target mask the caller already has (one flag per frame
    /// pixel): the outcome behind [`Self::estimate_with_mask`], for diagnostics.
    pub fn query_detailed_with_mask(
        &self,
        model: &ObjectModel,
        frame: &RgbdFrame,
        target_mask: &[bool],
        options: &EstimateOptions,
        cancel: &CancelFlag,
    ) -> Result<QueryOutcome> {
        let prior = options.prior_camera_from_object.as_ref().map(pose_mm_to_m);
        let inputs = QueryInputs {
            prior: prior.as_ref(),
            given_mask: Some(target_mask),
            ..QueryInputs::default()
        };
        detect(
            model,
            frame,
            self.segmentor.as_ref(),
            self.nets.as_ref(),
            &self.config.query,
            &inputs,
            cancel,
        )
    }

    /// An estimate from a target mask the caller already has (one flag per frame pixel), which
    /// replaces segmentation and identification: the evaluation's ground-truth-mask rows.
    pub fn estimate_with_mask(
        &self,
        model: &ObjectModel,
        frame: &RgbdFrame,
        target_mask: &[bool],
        options: &EstimateOptions,
        cancel: &CancelFlag,
    ) -> Result<Estimate> {
        let out = self.query_detailed_with_mask(model, frame, target_mask, options, cancel)?;
        to_estimate(model, frame, out)
    }
}

/// The contract's answer (mm, RLE mask, ROI, confidence) from a query outcome in metres.
fn to_estimate(model: &ObjectModel, frame: &RgbdFrame, out: QueryOutcome) -> Result<Estimate> {
    let (w, h) = (frame.width(), frame.height());
    let mask = out
        .mask
        .as_ref()
        .map(|m| MaskRle::from_bitmap(w, h, m))
        .transpose()?;
    Ok(match out.camera_from_object {
        Some(pose_m) => {
            let cues = confidence_cues(
                &out,
                &model.canonical.points_in_object,
                model.diameter_m,
                model.adapted.present_threshold,
            );
            Estimate {
                status: Presence::Found,
                camera_from_object: Some(pose_m_to_mm(&pose_m)),
                confidence: cues.as_ref().map_or(0.0, pose_confidence),
                conf_seg: out.conf_seg,
                mask,
                roi: roi_for_pose(&frame.intrinsics, &pose_m, model.diameter_m),
                stage_timings: out.timings,
                track: out.track,
                cues,
            }
        }
        None => Estimate {
            status: Presence::NotPresent,
            camera_from_object: None,
            confidence: out.segment_confidence,
            conf_seg: out.conf_seg,
            mask: None,
            roi: None,
            stage_timings: out.timings,
            track: out.track,
            cues: None,
        },
    })
}

impl PoseEngine for Sa6dEngine {
    type Model = ObjectModel;

    fn name(&self) -> &str {
        "sa6d"
    }

    fn model_version(&self) -> u32 {
        MODEL_VERSION
    }

    fn ready(&self) -> Result<()> {
        self.nets.ready()
    }

    fn register(
        &self,
        references: &[ReferenceFrame],
        options: &RegisterOptions,
        cancel: &CancelFlag,
    ) -> Result<(ObjectModel, RegisterReport)> {
        let started = Instant::now();
        let inputs: Vec<RefInput<'_>> = references
            .iter()
            .map(|r| RefInput {
                frame: &r.frame,
                camera_from_object: pose_mm_to_m(&r.camera_from_object),
            })
            .collect();
        let mut adapt = self.config.adapt.clone();
        adapt.max_iterations = options.max_adaptation_iterations;
        adapt.stop_loss = options.loss_stop;
        adapt.seed = options.seed;
        let reg = register(
            &inputs,
            self.segmentor.as_ref(),
            self.cutter.as_deref(),
            self.nets.as_ref(),
            &adapt,
            self.config.roll_steps,
            cancel,
        )?;
        let report = RegisterReport {
            loss: reg.loss,
            iterations: reg.iterations,
            canonical_points: reg.model.canonical.points_in_object.len() as u32,
            diameter_mm: mm_from_m(reg.model.diameter_m),
            time_ms: started.elapsed().as_secs_f64() * 1e3,
            symmetry: symmetry_report(&reg.model.symmetry()),
        };
        tracing::debug!(?reg.timings, "registered object");
        Ok((reg.model, report))
    }

    fn estimate(
        &self,
        model: &ObjectModel,
        frame: &RgbdFrame,
        options: &EstimateOptions,
        cancel: &CancelFlag,
    ) -> Result<Estimate> {
        let out = self.query_detailed(model, frame, options, cancel)?;
        to_estimate(model, frame, out)
    }

    fn estimate_many(
        &self,
        models: &[&ObjectModel],
        frame: &RgbdFrame,
        options: &[EstimateOptions],
        cancel: &CancelFlag,
    ) -> Result<Vec<Estimate>> {
        if models.len() != options.len() {
            return Err(crate::Error::Internal(
                "one option set per object expected".into(),
            ));
        }
        let outs = self.query_many(models, frame, options, cancel)?;
        models
            .iter()
            .zip(outs)
            .map(|(m, out)| to_estimate(m, frame, out))
            .collect()
    }

    fn model_size_bytes(&self, model: &ObjectModel) -> usize {
        model.size_bytes()
    }
}

/// The contract's view of a model's symmetry (axis point in mm).
fn symmetry_report(s: &crate::geometry::symmetry::Symmetry) -> SymmetryReport {
    use crate::geometry::symmetry::SymmetryClass;
    let kind = match s.class {
        SymmetryClass::None => SymmetryKind::None,
        SymmetryClass::TextureFixed => SymmetryKind::TextureFixed,
        SymmetryClass::Continuous => SymmetryKind::Continuous,
        SymmetryClass::Discrete => SymmetryKind::Discrete,
    };
    let p = s.axis_point.coords * 1e3;
    SymmetryReport {
        kind,
        axis_in_object: [s.axis_dir.x, s.axis_dir.y, s.axis_dir.z],
        axis_point_mm: [p.x, p.y, p.z],
    }
}
