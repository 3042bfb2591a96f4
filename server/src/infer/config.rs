//! Where the models live and how the inference thread runs: one typed struct, usable as clap
//! flags (flatten it into a binary's config) or built in code with [`InferConfig::default`].

use std::path::PathBuf;

/// The set-up command named in every "models missing" error.
pub const SETUP_COMMAND: &str = "make setup";

/// `models/manifest.json` as built into the binary, so an installed server (a container image
/// holds the binaries and the set-up cache, no source tree) checks its models without the file.
pub const EMBEDDED_MANIFEST: &str = include_str!("../../../models/manifest.json");

/// Largest EfficientNet batch the thread runs at once; longer crop lists are split.
pub const MAX_EMBED_BATCH: usize = 32;

/// How the inference thread is set up.
#[derive(Clone, Debug, clap::Args)]
pub struct InferConfig {
    /// Set-up cache holding onnxruntime/ and models/ (default: .cache in the workspace).
    #[arg(long = "cache-dir", env = "SA6D_CACHE_DIR", default_value_os_t = default_cache_dir())]
    pub cache_dir: PathBuf,
    /// A model manifest (relative paths and sha256) to check at start instead of the copy built
    /// into the binary.
    #[arg(long = "models-manifest")]
    pub manifest_path: Option<PathBuf>,
    /// ONNX Runtime intra-op threads per session (default: the number of cores).
    #[arg(long = "infer-threads", env = "SA6D_INFER_THREADS", default_value_t = default_intra_threads())]
    pub intra_threads: usize,
    /// Requests that may wait for the inference thread; one more is refused as overloaded.
    #[arg(long = "infer-queue", env = "SA6D_INFER_QUEUE", default_value_t = 16)]
    pub queue_capacity: usize,
    /// Crops per EfficientNet run (1..=32).
    #[arg(long = "embed-batch", env = "SA6D_EMBED_BATCH", default_value_t = MAX_EMBED_BATCH)]
    pub embed_batch: usize,
    /// Let ONNX Runtime's pool threads spin between runs (lower latency, burns idle CPU).
    #[arg(long = "infer-spin", env = "SA6D_INFER_SPIN", default_value_t = false)]
    pub intra_op_spinning: bool,
}

impl Default for InferConfig {
    fn default() -> Self {
        Self {
            cache_dir: default_cache_dir(),
            manifest_path: None,
            intra_threads: default_intra_threads(),
            queue_capacity: 16,
            embed_batch: MAX_EMBED_BATCH,
            intra_op_spinning: false,
        }
    }
}

impl InferConfig {
    /// The ONNX Runtime shared library taken from the onnxruntime wheel at set-up.
    pub fn onnxruntime_library(&self) -> PathBuf {
        self.cache_dir
            .join("onnxruntime")
            .join("libonnxruntime.so.1.31.1")
    }

    /// The XFeat graph.
    pub fn xfeat_model(&self) -> PathBuf {
        self.cache_dir.join("models").join("xfeat.onnx")
    }

    /// The EfficientNet-Lite0 graph.
    pub fn efficientnet_model(&self) -> PathBuf {
        self.cache_dir
            .join("models")
            .join("efficientnet_lite0.onnx")
    }
}

/// The workspace root, found from this crate's manifest directory so binaries and tests agree.
pub fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// `$SA6D_CACHE_DIR`, else `.cache` under the workspace root.
pub fn default_cache_dir() -> PathBuf {
    std::env::var_os("SA6D_CACHE_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join(".cache"))
}

/// The committed models/ folder (manifest, goldens): `$SA6D_MODELS_DIR`, else `models` in the
/// workspace.
pub fn models_dir() -> PathBuf {
    std::env::var_os("SA6D_MODELS_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join("models"))
}

/// One intra-op thread per core.
pub fn default_intra_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}
