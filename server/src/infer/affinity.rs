//! The learned segmentor's pair model on ONNX Runtime. The model is small (125 kB) and
//! trained by the project (`models/train_segmentor.py`), so it is committed and built into the
//! binary rather than installed by set-up.

use std::sync::Mutex;

use ort::environment::Environment;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::TensorRef;

use crate::vision::segment::affinity::PAIR_FEATURES;
use crate::vision::segment::PairScorer;
use crate::{Error, Result};

/// `models/segment_affinity.onnx`: pair rows in (`pairs`, n × 26), probabilities out (`same`).
pub static SEGMENT_AFFINITY_ONNX: &[u8] = include_bytes!("../../../models/segment_affinity.onnx");

/// [`PairScorer`] over the built-in model, one session shared behind a lock (a run takes
/// microseconds).
pub struct OrtPairScorer {
    session: Mutex<Session>,
}

fn ort_error(what: &str, e: impl std::fmt::Display) -> Error {
    Error::Internal(format!("onnx runtime, segment affinity model, {what}: {e}"))
}

impl OrtPairScorer {
    /// Loads the built-in model in `env` on one thread (the pair rows of a frame are a few
    /// hundred at most).
    pub fn new(env: &Environment) -> Result<Self> {
        let session = Session::builder(env)
            .map_err(|e| ort_error("session", e))?
            .with_optimization_level(GraphOptimizationLevel::Level3)
            .map_err(|e| ort_error("optimisation", e))?
            .with_intra_threads(1)
            .map_err(|e| ort_error("threads", e))?
            .with_inter_threads(1)
            .map_err(|e| ort_error("threads", e))?
            .commit_from_memory(SEGMENT_AFFINITY_ONNX)
            .map_err(|e| ort_error("load", e))?;
        Ok(Self {
            session: Mutex::new(session),
        })
    }
}

impl PairScorer for OrtPairScorer {
    fn same_object(&self, rows: &[f32]) -> Result<Vec<f32>> {
        if !rows.len().is_multiple_of(PAIR_FEATURES) {
            return Err(Error::invalid(
                "pairs",
                format!(
                    "has {} values, not a multiple of {PAIR_FEATURES}",
                    rows.len()
                ),
            ));
        }
        let n = rows.len() / PAIR_FEATURES;
        if n == 0 {
            return Ok(Vec::new());
        }
        let view = TensorRef::from_array_view((vec![n, PAIR_FEATURES], rows))
            .map_err(|e| ort_error("input tensor", e))?;
        let mut session = self
            .session
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        let out = session
            .run(ort::inputs!["pairs" => view])
            .map_err(|e| ort_error("run", e))?;
        let (_, same) = out["same"]
            .try_extract_tensor::<f32>()
            .map_err(|e| ort_error("same", e))?;
        if same.len() != n {
            return Err(ort_error(
                "same",
                format!("{} values for {n} pairs", same.len()),
            ));
        }
        Ok(same.to_vec())
    }
}
