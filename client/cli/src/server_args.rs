//! The connection flags of the service subcommands and the CLI's runtime.

use std::path::PathBuf;
use std::time::Duration;

use sa6d_client::{Client, ConnectOptions};

/// The connection flags every service subcommand takes.
#[derive(Debug, Clone, clap::Args)]
pub struct ServerArgs {
    /// gRPC address of the server.
    #[arg(
        long,
        global = true,
        env = "SA6D_SERVER",
        default_value = "http://127.0.0.1:50051"
    )]
    pub server: String,
    /// API key, sent as `authorization: Bearer <key>`.
    #[arg(long, global = true, env = "SA6D_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// PEM CA certificate to trust for an `https://` server.
    #[arg(long, global = true, env = "SA6D_CA_CERT")]
    pub ca_cert: Option<PathBuf>,
    /// Deadline of each call, ms.
    #[arg(long, global = true, default_value_t = 120_000)]
    pub timeout_ms: u64,
}

impl ServerArgs {
    /// Connects with these flags.
    pub async fn connect(&self) -> anyhow::Result<Client> {
        Client::connect(ConnectOptions {
            url: self.server.clone(),
            api_key: self.api_key.clone(),
            ca_cert: self.ca_cert.clone(),
            timeout: Some(Duration::from_millis(self.timeout_ms)),
        })
        .await
    }
}

/// The runtime of one CLI command (two workers: the machine has few cores).
pub fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?)
}
