//! `sa6d objects ls|get|rm`: inspect and remove objects on a running server.

use anyhow::Context;
use sa6d_cli::ServerArgs;
use sa6d_client::pb;

/// Options of `sa6d objects`.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    server: ServerArgs,
    #[command(subcommand)]
    action: Action,
}

/// What to do.
#[derive(clap::Subcommand)]
enum Action {
    /// List every object.
    Ls,
    /// Show one object.
    Get {
        /// Object id.
        id: String,
    },
    /// Delete objects.
    Rm {
        /// Object ids.
        #[arg(required = true)]
        ids: Vec<String>,
    },
}

fn state(o: &pb::Object) -> &'static str {
    match pb::ObjectState::try_from(o.state) {
        Ok(pb::ObjectState::Registered) => "registered",
        Ok(pb::ObjectState::Collecting) => "collecting",
        Ok(pb::ObjectState::Unspecified) | Err(_) => "unknown",
    }
}

fn line(o: &pb::Object) -> String {
    let r = o.report.unwrap_or_default();
    format!(
        "{:<24} {:<11} refs={:<3} diameter_mm={:<7.1} points={:<7} model_kb={:<7} {}",
        o.object_id,
        state(o),
        o.reference_count,
        r.diameter_mm,
        r.canonical_points,
        o.model_size_bytes / 1024,
        o.display_name
    )
}

/// Runs the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    sa6d_cli::runtime()?.block_on(async {
        let mut client = args.server.connect().await?;
        match args.action {
            Action::Ls => {
                let objects = client.list_objects().await.context("list")?;
                for o in &objects {
                    println!("{}", line(o));
                }
                eprintln!("{} objects", objects.len());
            }
            Action::Get { id } => {
                println!("{}", line(&client.get_object(&id).await.context("get")?))
            }
            Action::Rm { ids } => {
                for id in ids {
                    client
                        .delete_object(&id)
                        .await
                        .with_context(|| format!("delete {id}"))?;
                    println!("deleted {id}");
                }
            }
        }
        Ok(())
    })
}
