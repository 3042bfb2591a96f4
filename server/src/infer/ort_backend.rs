//! The ONNX Runtime backend: the set-up cache's `libonnxruntime` loaded at run time
//! (`load-dynamic`), one session per model, checked against the manifest before loading.

use std::path::Path;
use std::sync::Mutex;

use ort::environment::Environment;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::TensorRef;

use super::backend::{Backend, Tensor, XfeatOutput, EMBED_INPUT_SIDE};
use super::config::{InferConfig, SETUP_COMMAND};
use super::manifest::ModelManifest;
use super::service::{Inference, WarmUp};
use crate::{Error, Result};

/// ONNX Runtime allows one environment per process, ever; every backend shares this one. A
/// failed load is not remembered, so a start after `make setup` can succeed.
static ENVIRONMENT: Mutex<Option<Environment>> = Mutex::new(None);

/// The XFeat and EfficientNet-Lite0 sessions, owned by the inference thread.
pub struct OrtBackend {
    xfeat: Session,
    efficientnet: Session,
    intra_threads: usize,
}

fn ort_error(what: &str, e: impl std::fmt::Display) -> Error {
    Error::Internal(format!("onnx runtime, {what}: {e}"))
}

/// Loads the shared library once per process and returns the environment.
fn environment(library: &Path) -> Result<Environment> {
    let mut slot = ENVIRONMENT
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some(env) = slot.as_ref() {
        return Ok(env.clone());
    }
    let not_ready = |reason: String| {
        Error::NotReady(format!(
            "ONNX Runtime library {}: {reason}; run `{SETUP_COMMAND}`",
            library.display()
        ))
    };
    if !library.is_file() {
        return Err(not_ready("missing".into()));
    }
    let env = ort::init_from(library)
        .map_err(|e| not_ready(e.to_string()))?
        .with_name("sa6d")
        .build()
        .map_err(|e| not_ready(e.to_string()))?;
    tracing::info!(library = %library.display(), "onnx runtime loaded");
    *slot = Some(env.clone());
    Ok(env)
}

impl OrtBackend {
    /// Verifies the manifest, loads the library and both models with the configured threads.
    pub fn new(config: &InferConfig) -> Result<Self> {
        if config.intra_threads == 0 {
            return Err(Error::invalid("intra_threads", "must be at least 1"));
        }
        let (manifest, origin) = match &config.manifest_path {
            Some(path) => (ModelManifest::load(path)?, path.display().to_string()),
            None => (
                ModelManifest::parse(super::config::EMBEDDED_MANIFEST).map_err(|reason| {
                    Error::Internal(format!("built-in model manifest: {reason}"))
                })?,
                "(built in)".to_string(),
            ),
        };
        for required in ["xfeat.onnx", "efficientnet_lite0.onnx"] {
            if !manifest.lists(required) {
                return Err(Error::NotReady(format!(
                    "model manifest {origin} does not list {required}; run `{}`",
                    manifest.setup_command
                )));
            }
        }
        manifest.verify(&config.cache_dir)?;
        let env = environment(&config.onnxruntime_library())?;
        let xfeat = load_session(&env, &config.xfeat_model(), config)?;
        let efficientnet = load_session(&env, &config.efficientnet_model(), config)?;
        for (session, name, input, outputs) in [
            (
                &xfeat,
                "xfeat",
                "image",
                &["descriptors", "keypoint_logits", "reliability"][..],
            ),
            (
                &efficientnet,
                "efficientnet_lite0",
                "image",
                &["embedding"][..],
            ),
        ] {
            let has_input = session.inputs().iter().any(|o| o.name() == input);
            let missing: Vec<_> = outputs
                .iter()
                .filter(|want| !session.outputs().iter().any(|o| o.name() == **want))
                .collect();
            if !has_input || !missing.is_empty() {
                return Err(Error::NotReady(format!(
                    "{name}.onnx lacks input `{input}` or outputs {missing:?}; run `{SETUP_COMMAND}`"
                )));
            }
        }
        Ok(Self {
            xfeat,
            efficientnet,
            intra_threads: config.intra_threads,
        })
    }
}

fn load_session(env: &Environment, model: &Path, config: &InferConfig) -> Result<Session> {
    let what = model.display().to_string();
    Session::builder(env)
        .map_err(|e| ort_error(&what, e))?
        .with_optimization_level(GraphOptimizationLevel::Level3)
        .map_err(|e| ort_error(&what, e))?
        .with_intra_threads(config.intra_threads)
        .map_err(|e| ort_error(&what, e))?
        .with_inter_threads(1)
        .map_err(|e| ort_error(&what, e))?
        .with_intra_op_spinning(config.intra_op_spinning)
        .map_err(|e| ort_error(&what, e))?
        .commit_from_file(model)
        .map_err(|e| ort_error(&what, e))
}

/// Runs `session` on one `image` input and copies out the named f32 outputs.
fn run(session: &mut Session, input: &Tensor, outputs: &[&str]) -> Result<Vec<Tensor>> {
    let view = TensorRef::from_array_view((input.shape().to_vec(), input.data()))
        .map_err(|e| ort_error("input tensor", e))?;
    let result = session
        .run(ort::inputs!["image" => view])
        .map_err(|e| ort_error("run", e))?;
    outputs
        .iter()
        .map(|name| {
            let (shape, data) = result[*name]
                .try_extract_tensor::<f32>()
                .map_err(|e| ort_error(name, e))?;
            let shape = shape.iter().map(|&d| d.max(0) as usize).collect();
            Tensor::new(shape, data.to_vec())
        })
        .collect()
}

impl Backend for OrtBackend {
    fn xfeat(&mut self, image: &Tensor) -> Result<XfeatOutput> {
        let [_, c, h, w] = image.nchw("image")?;
        if c != 3 || h % 32 != 0 || w % 32 != 0 || h == 0 || w == 0 {
            return Err(Error::invalid(
                "image",
                format!(
                    "xfeat needs [N, 3, H, W] with H, W multiples of 32, got {:?}",
                    image.shape()
                ),
            ));
        }
        let mut out = run(
            &mut self.xfeat,
            image,
            &["descriptors", "keypoint_logits", "reliability"],
        )?
        .into_iter();
        let mut next = || out.next().expect("three outputs requested");
        Ok(XfeatOutput {
            descriptors: next(),
            keypoint_logits: next(),
            reliability: next(),
        })
    }

    fn efficientnet(&mut self, batch: &Tensor) -> Result<Tensor> {
        let [n, c, h, w] = batch.nchw("batch")?;
        let side = EMBED_INPUT_SIDE;
        if n == 0 || c != 3 || h != side || w != side {
            return Err(Error::invalid(
                "batch",
                format!(
                    "efficientnet needs [N>0, 3, {side}, {side}], got {:?}",
                    batch.shape()
                ),
            ));
        }
        let mut out = run(&mut self.efficientnet, batch, &["embedding"])?;
        Ok(out.remove(0))
    }

    fn describe(&self) -> String {
        format!(
            "onnxruntime (cpu, {} intra-op threads, 1 inter-op)",
            self.intra_threads
        )
    }
}

/// One XFeat run at 640×480 and one EfficientNet batch, so first requests do not pay for
/// ONNX Runtime's lazy initialisation.
pub fn warm_up<B: Backend>(backend: &mut B) -> Result<()> {
    backend.xfeat(&Tensor::zeros(vec![1, 3, 480, 640]))?;
    backend.efficientnet(&Tensor::zeros(vec![
        1,
        3,
        EMBED_INPUT_SIDE,
        EMBED_INPUT_SIDE,
    ]))?;
    Ok(())
}

impl Inference {
    /// Starts the inference thread with the ONNX Runtime backend described by `config`: manifest
    /// check, library and model loading, warm-up. Missing or altered models are `NotReady`.
    pub fn start(config: &InferConfig) -> Result<Self> {
        let cfg = config.clone();
        let warm: WarmUp<OrtBackend> = Box::new(warm_up);
        let inference =
            Inference::spawn(move || OrtBackend::new(&cfg), warm, config.queue_capacity)?;
        // The backend loaded the library on its thread; the pair model shares the environment.
        let env = environment(&config.onnxruntime_library())?;
        let scorer = super::affinity::OrtPairScorer::new(&env)?;
        Ok(inference
            .with_embed_batch(config.embed_batch)
            .with_pair_scorer(std::sync::Arc::new(scorer)))
    }
}
