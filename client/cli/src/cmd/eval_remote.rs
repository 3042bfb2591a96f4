//! `sa6d eval --server URL`: connects and runs the plan through the server
//! ([`sa6d_cli::eval_remote`]), then prints the same figures as the in-process runner.

use std::path::PathBuf;
use std::time::Duration;

use sa6d::dataset::Dataset;
use sa6d::eval::protocol::{Plan, ProtocolRun};
use sa6d_cli::eval_remote::run_plan;
use sa6d_client::{Client, ConnectOptions};

use crate::cmd::eval_pipeline::print_figures;

/// Deadline of each call (registration included).
const CALL_TIMEOUT: Duration = Duration::from_secs(300);

/// Where and how to connect: the server's URL from `--server`, the API key and CA certificate
/// from `SA6D_API_KEY` and `SA6D_CA_CERT` (as for the other service commands).
fn connect_options(url: &str) -> ConnectOptions {
    ConnectOptions {
        url: url.to_string(),
        api_key: std::env::var("SA6D_API_KEY").ok().filter(|k| !k.is_empty()),
        ca_cert: std::env::var_os("SA6D_CA_CERT").map(PathBuf::from),
        timeout: Some(CALL_TIMEOUT),
    }
}

/// Runs `plan` through the server at `url`, prints the same figures as the in-process runner
/// and returns the run.
pub fn run(ds: &Dataset, plan: &Plan, url: &str) -> anyhow::Result<ProtocolRun> {
    println!("## pipeline through {url}\n");
    let run = sa6d_cli::runtime()?.block_on(async {
        let mut client = Client::connect(connect_options(url)).await?;
        run_plan(&mut client, ds, plan, &mut |o| eprintln!("{}", o.summary())).await
    })?;
    print_figures(&run);
    Ok(run)
}
