//! Configuration of `sa6d-server`: one typed struct, every flag with an environment equivalent.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::Parser;

use crate::service::Limits;

/// The sa6d pose service: gRPC and HTTP/JSON over one engine.
#[derive(Debug, Clone, Parser)]
#[command(name = "sa6d-server", version, about)]
pub struct Config {
    /// Directory holding registered objects (created if missing); the catalogue when `--store`
    /// is not given.
    #[arg(long, env = "SA6D_DATA_DIR", default_value = "sa6d-data")]
    pub data_dir: PathBuf,

    /// Shared catalogue for several replicas: `postgres://USER[:PASSWORD]@HOST:PORT/DB`
    /// (`?sslmode=require` for TLS, `&sslrootcert=FILE` to trust a PEM CA too). Without it,
    /// objects live in files under `--data-dir`.
    #[arg(long, env = "SA6D_STORE", hide_env_values = true)]
    pub store: Option<String>,

    /// Memory for decoded models, MiB; the least recently used are dropped past it and read
    /// back from the store on their next estimate.
    #[arg(long, env = "SA6D_MODEL_CACHE_MB", default_value_t = 2048)]
    pub model_cache_mb: usize,

    /// gRPC listen address (port 0 picks a free port).
    #[arg(long, env = "SA6D_GRPC_ADDR", default_value = "127.0.0.1:50051")]
    pub grpc_addr: SocketAddr,

    /// HTTP/JSON listen address (`/v1/...`, `/docs`, `/health`, `/ready`, `/metrics`).
    #[arg(long, env = "SA6D_HTTP_ADDR", default_value = "127.0.0.1:8080")]
    pub http_addr: SocketAddr,

    /// API key; when set, every PoseService call and `/v1` request needs
    /// `authorization: Bearer <key>`. Health, readiness, metrics and docs stay open.
    #[arg(long, env = "SA6D_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,

    /// PEM certificate chain; with `--tls-key`, both servers speak TLS only.
    #[arg(long, env = "SA6D_TLS_CERT", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,

    /// PEM private key of `--tls-cert`.
    #[arg(long, env = "SA6D_TLS_KEY", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,

    /// Estimates running at once; each holds one blocking-pool thread.
    #[arg(long, env = "SA6D_MAX_CONCURRENT_ESTIMATES", default_value_t = 2)]
    pub max_concurrent_estimates: usize,

    /// Estimates waiting for a worker; past this, requests get RESOURCE_EXHAUSTED / 429 at once.
    #[arg(long, env = "SA6D_MAX_QUEUED_ESTIMATES", default_value_t = 16)]
    pub max_queued_estimates: usize,

    /// Registrations running at once.
    #[arg(long, env = "SA6D_MAX_CONCURRENT_REGISTRATIONS", default_value_t = 1)]
    pub max_concurrent_registrations: usize,

    /// Objects in the catalogue at most (a guard on the store's disk, not on memory: models
    /// beyond `--model-cache-mb` are read back on demand).
    #[arg(long, env = "SA6D_MAX_OBJECTS", default_value_t = 100_000)]
    pub max_objects: usize,

    /// References per object at most.
    #[arg(long, env = "SA6D_MAX_REFERENCES", default_value_t = 64)]
    pub max_references: usize,

    /// Objects one estimate request may name.
    #[arg(long, env = "SA6D_MAX_OBJECTS_PER_ESTIMATE", default_value_t = 16)]
    pub max_objects_per_estimate: usize,

    /// Largest request or response message, MiB (gRPC messages and HTTP bodies).
    #[arg(long, env = "SA6D_MAX_MESSAGE_MB", default_value_t = 64)]
    pub max_message_mb: usize,

    /// Deadline of an estimate, ms (queueing included); a shorter client deadline wins.
    #[arg(long, env = "SA6D_REQUEST_TIMEOUT_MS", default_value_t = 10_000)]
    pub request_timeout_ms: u64,

    /// Deadline of a registration, ms.
    #[arg(long, env = "SA6D_REGISTER_TIMEOUT_MS", default_value_t = 120_000)]
    pub register_timeout_ms: u64,

    /// Seconds to wait for in-flight requests at shutdown.
    #[arg(long, env = "SA6D_DRAIN_TIMEOUT_S", default_value_t = 30)]
    pub drain_timeout_s: u64,

    /// Knobs of the pose engine.
    #[command(flatten)]
    pub engine: EngineConfig,
}

/// What the pose engine needs to start; read by the engine's constructor, not by the service.
#[derive(Debug, Clone, clap::Args)]
pub struct EngineConfig {
    /// Threads of ONNX Runtime's intra-op pool and, as many again, of the geometry pool (rayon).
    #[arg(long, env = "SA6D_INFERENCE_THREADS", default_value_t = 2)]
    pub inference_threads: usize,

    /// Set-up cache with the ONNX Runtime library and converted models (default `<repo>/.cache`).
    #[arg(long, env = "SA6D_CACHE_DIR")]
    pub cache_dir: Option<PathBuf>,
}

impl Config {
    /// Defaults with both servers on free loopback ports, for tests and tools.
    pub fn for_loopback(data_dir: PathBuf) -> Self {
        let mut c = Self::parse_from(["sa6d-server"]);
        c.data_dir = data_dir;
        c.store = None;
        c.grpc_addr = "127.0.0.1:0".parse().expect("literal address");
        c.http_addr = "127.0.0.1:0".parse().expect("literal address");
        c.api_key = None;
        c.tls_cert = None;
        c.tls_key = None;
        c
    }

    /// The catalogue these flags name; a `--store` that is not a PostgreSQL URL is refused.
    pub fn store_spec(&self) -> crate::error::Result<crate::store::StoreSpec> {
        use crate::store::StoreSpec;
        match &self.store {
            None => Ok(StoreSpec::Files(self.data_dir.clone())),
            Some(url) if url.starts_with("postgres://") || url.starts_with("postgresql://") => {
                Ok(StoreSpec::Postgres(url.clone()))
            }
            Some(other) => Err(crate::error::Error::invalid(
                "store",
                format!(
                    "{:?} is not a postgres:// URL (leave --store out for files under --data-dir)",
                    crate::store::postgres::redacted(other)
                ),
            )),
        }
    }

    /// The service limits these flags describe.
    pub fn limits(&self) -> Limits {
        Limits {
            max_objects: self.max_objects,
            max_references: self.max_references,
            max_concurrent_estimates: self.max_concurrent_estimates.max(1),
            max_queued_estimates: self.max_queued_estimates,
            max_concurrent_registrations: self.max_concurrent_registrations.max(1),
            max_objects_per_estimate: self.max_objects_per_estimate.max(1),
            request_timeout: Duration::from_millis(self.request_timeout_ms),
            register_timeout: Duration::from_millis(self.register_timeout_ms),
            model_cache_bytes: self.model_cache_mb.saturating_mul(1 << 20),
        }
    }

    /// Largest message in bytes.
    pub fn max_message_bytes(&self) -> usize {
        self.max_message_mb.saturating_mul(1024 * 1024)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_parse_and_help_shows_defaults() {
        let c = Config::try_parse_from([
            "sa6d-server",
            "--data-dir",
            "d",
            "--max-concurrent-estimates",
            "4",
        ])
        .unwrap();
        assert_eq!(c.max_concurrent_estimates, 4);
        assert_eq!(c.limits().request_timeout, Duration::from_millis(10_000));
        let help = <Config as clap::CommandFactory>::command()
            .render_long_help()
            .to_string();
        assert!(help.contains("[default: 127.0.0.1:50051]"), "{help}");
        assert!(help.contains("SA6D_API_KEY"));
        assert!(Config::try_parse_from(["sa6d-server", "--tls-cert", "c.pem"]).is_err());
    }
}
