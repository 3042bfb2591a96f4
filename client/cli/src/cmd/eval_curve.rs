//! `sa6d eval-curve`: accuracy against the number of references (the paper's figure) from one
//! BOP result CSV per reference count, e.g. the `results.csv` of `sa6d eval --refs N --out DIR`
//! runs: a table and a PNG plot.

use std::path::PathBuf;

use anyhow::Context;
use sa6d::dataset::{csv::read_results, Dataset};
use sa6d::eval::plot::{write_accuracy_vs_refs, Series};
use sa6d::eval::report::{accuracy_vs_refs_table, mean_add_01d, per_object};
use sa6d::eval::{evaluate, EvalOptions};

/// Options of `sa6d eval-curve`.
#[derive(clap::Args)]
pub struct Args {
    /// BOP dataset root (holds models/ and the split folders).
    #[arg(long)]
    dataset: PathBuf,
    /// Split holding the ground truth.
    #[arg(long, default_value = "test")]
    split: String,
    /// A result CSV and its number of references, `N=CSV`; once per reference count.
    #[arg(long = "csv", value_name = "N=CSV", required = true)]
    curves: Vec<String>,
    /// Where to write the plot (PNG).
    #[arg(long, default_value = "accuracy_vs_refs.png")]
    plot: PathBuf,
}

/// One `N=CSV` argument.
fn parse_point(spec: &str) -> anyhow::Result<(usize, PathBuf)> {
    let (n, path) = spec
        .split_once('=')
        .with_context(|| format!("--csv {spec:?}: expected N=CSV"))?;
    let n = n
        .trim()
        .parse()
        .with_context(|| format!("--csv {spec:?}: N is not a number"))?;
    Ok((n, PathBuf::from(path)))
}

/// Runs the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    let ds = Dataset::open(&args.dataset)
        .with_context(|| format!("opening {}", args.dataset.display()))?;
    let opts = EvalOptions {
        split: args.split.clone(),
        ..Default::default()
    };
    let mut curve = Vec::new();
    for spec in &args.curves {
        let (n, path) = parse_point(spec)?;
        let est = read_results(&path).with_context(|| format!("reading {}", path.display()))?;
        let rows = per_object(&ds, &evaluate(&ds, &est, &opts)?);
        curve.push((n, mean_add_01d(&rows).0));
    }
    curve.sort_by_key(|c| c.0);
    println!("{}", accuracy_vs_refs_table(&curve));
    let series = Series {
        label: "CSV".into(),
        points: curve.iter().map(|&(n, a)| (n as f64, a)).collect(),
        colour: [210, 40, 40],
    };
    write_accuracy_vs_refs(&args.plot, &[series])?;
    println!("plot: {}", args.plot.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_parse_as_count_and_path() {
        assert_eq!(
            parse_point("20=r20.csv").unwrap(),
            (20, PathBuf::from("r20.csv"))
        );
        assert!(parse_point("r20.csv").is_err());
        assert!(parse_point("x=r.csv").is_err());
    }
}
