//! `sa6d register`: registers one object of a BOP dataset on a running server (create → add
//! references → register) from the references `sa6d eval` would draw for it: the same flags, the
//! same routine (`sa6d::eval::protocol::references_of`), so the same views.

use std::path::PathBuf;

use anyhow::Context;
use sa6d::dataset::Dataset;
use sa6d::eval::protocol::{references_of, View};
use sa6d_cli::ServerArgs;

use crate::cmd::eval_pipeline::ReferenceArgs;

/// Options of `sa6d register`.
#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    server: ServerArgs,
    /// BOP dataset root (holds `models/` and the split folders).
    #[arg(long)]
    dataset: PathBuf,
    /// Test split (where `--ref-split none` takes the references from).
    #[arg(long, default_value = "test")]
    split: String,
    /// BOP object id.
    #[arg(long)]
    object: u32,
    /// Which references.
    #[command(flatten)]
    references: ReferenceArgs,
    /// Object id on the server (default `obj_<object, 6 digits>`).
    #[arg(long)]
    id: Option<String>,
    /// Delete an existing object of that id first.
    #[arg(long)]
    replace: bool,
    /// A label of the created object (repeatable).
    #[arg(long = "label", value_name = "KEY=VALUE", value_parser = crate::cmd::objects::parse_label)]
    labels: Vec<(String, String)>,
}

/// The views registered for `object`: (their split, the views), as `sa6d eval` draws them.
fn chosen_views(
    ds: &Dataset,
    split: &str,
    references: &ReferenceArgs,
    object: u32,
) -> anyhow::Result<(String, Vec<View>)> {
    Ok(references_of(ds, &references.draw(split), object)?)
}

/// Runs the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    let labels = crate::cmd::objects::label_map("--label", &args.labels)?;
    let ds = Dataset::open(&args.dataset)
        .with_context(|| format!("opening {}", args.dataset.display()))?;
    let (ref_split, views) = chosen_views(&ds, &args.split, &args.references, args.object)?;
    let references = sa6d_cli::eval_remote::reference_frames(&ds, &ref_split, args.object, &views)?;
    let id = args
        .id
        .clone()
        .unwrap_or_else(|| format!("obj_{:06}", args.object));
    eprintln!(
        "{} views of split {ref_split} chosen ({:?}, seed {})",
        references.len(),
        args.references.ref_select,
        args.references.seed
    );
    sa6d_cli::runtime()?.block_on(async {
        let mut client = args.server.connect().await?;
        if args.replace {
            match client.delete_object(&id).await {
                Ok(()) => eprintln!("deleted existing {id}"),
                Err(s) if s.code() == tonic::Code::NotFound => {}
                Err(s) => return Err(s).context("delete"),
            }
        }
        let create = sa6d_client::pb::CreateObjectRequest {
            object_id: id.clone(),
            display_name: format!("BOP object {}", args.object),
            labels,
        };
        client.raw().create_object(create).await.context("create")?;
        let added = client.add_references(&id, references).await.context("add references")?;
        eprintln!("{} references stored", added.reference_count);
        let started = std::time::Instant::now();
        let object = client
            .register_with(sa6d_client::pb::RegisterRequest {
                object_id: id.clone(),
                max_adaptation_iterations: None,
                seed: Some(args.references.seed),
                loss_stop: None,
            })
            .await
            .context("register")?;
        let r = object.report.unwrap_or_default();
        println!(
            "registered {id}: loss={:.4} iterations={} canonical_points={} diameter_mm={:.1} symmetry={} time_ms={:.0} (round trip {:.0} ms)",
            r.loss,
            r.iterations,
            r.canonical_points,
            r.diameter_mm,
            crate::cmd::objects::symmetry(&r),
            r.time_ms,
            started.elapsed().as_secs_f64() * 1000.0
        );
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use sa6d::engine::RefSelect;
    use sa6d::eval::protocol::{plan, ProtocolConfig};
    use sa6d::synth::{generate, SynthConfig};

    #[test]
    fn labels_are_repeatable_and_bad_ones_name_the_flag() {
        use clap::Parser;
        let argv = ["sa6d", "register", "--dataset", "d", "--object", "1"];
        let parsed = crate::Cli::try_parse_from(
            argv.iter()
                .chain(&["--label", "sku=A-1", "--label", "bin=3"]),
        );
        let Ok(crate::Cli {
            command: crate::Command::Register(args),
        }) = parsed
        else {
            panic!("register did not parse");
        };
        assert_eq!(
            args.labels,
            [("sku".into(), "A-1".into()), ("bin".into(), "3".into())]
        );
        let e = crate::Cli::try_parse_from(argv.iter().chain(&["--label", "sku"]))
            .err()
            .unwrap();
        assert!(e.to_string().contains("--label"), "{e}");
        let twice = [
            ("a".to_string(), "1".to_string()),
            ("a".to_string(), "2".to_string()),
        ];
        let e = crate::cmd::objects::label_map("--label", &twice).unwrap_err();
        assert!(e.to_string().starts_with("--label"), "{e}");
    }

    #[test]
    fn register_and_eval_draw_the_same_views() {
        let dir = std::env::temp_dir().join(format!("sa6d-register-views-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let synth = SynthConfig {
            seed: 5,
            objects: 2,
            refs: 8,
            tests: 2,
            distractors: 1,
            ..Default::default()
        };
        generate(&synth, &dir, &|_, _| {}).unwrap();
        let ds = Dataset::open(&dir).unwrap();
        for (select, ref_split) in [
            (RefSelect::Fps, "ref"),
            (RefSelect::Random, "ref"),
            (RefSelect::Fps, "none"),
        ] {
            let references = ReferenceArgs {
                refs: 3,
                ref_select: select,
                ref_split: ref_split.into(),
                seed: 9,
            };
            let cfg = ProtocolConfig {
                draw: references.draw("test"),
                objects: vec![1, 2],
                max_queries_per_object: None,
                gt_masks: false,
                detect_presence: false,
                stream: false,
            };
            let Ok(planned) = plan(&ds, &cfg) else {
                // `none` needs two test frames of an object in one scene; skip if the set lacks them.
                assert_eq!(ref_split, "none");
                continue;
            };
            for object in &planned.objects {
                let (split, views) = chosen_views(&ds, "test", &references, object.obj_id).unwrap();
                assert_eq!(split, object.ref_split);
                assert_eq!(views, object.references, "{select:?} {ref_split}");
                assert!(!views.is_empty() && views.len() <= 3);
            }
        }
        let _ = std::fs::remove_dir_all(&dir);
    }
}
