//! `sa6d objects ls|get|update|rm`: inspect, label and remove objects on a running server.

use std::collections::{BTreeMap, HashMap};

use anyhow::Context;
use sa6d_cli::ServerArgs;
use sa6d_client::{pb, Client};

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
    /// List objects, ordered by id: every one, or one page with `--page-size`.
    Ls(LsArgs),
    /// Show one object.
    Get {
        /// Object id.
        id: String,
    },
    /// Set or remove labels and change the display name of one object.
    #[command(alias = "label")]
    Update(UpdateArgs),
    /// Delete objects.
    Rm {
        /// Object ids.
        #[arg(required = true)]
        ids: Vec<String>,
    },
}

/// Options of `sa6d objects ls`.
#[derive(clap::Args)]
struct LsArgs {
    /// Print one page of this many objects (at most 1000) and its next page token on stderr;
    /// without it every page is followed.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..=1000))]
    page_size: Option<u32>,
    /// Start after the page that gave out this token (`next_page_token` of an earlier `ls`).
    #[arg(long, value_name = "T")]
    page_token: Option<String>,
    /// Only objects in this state.
    #[arg(long, value_enum)]
    state: Option<StateArg>,
}

/// The states `ls --state` filters on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum StateArg {
    /// Still collecting references.
    Collecting,
    /// Has a model; estimates work.
    Registered,
}

impl From<StateArg> for pb::ObjectState {
    fn from(s: StateArg) -> Self {
        match s {
            StateArg::Collecting => pb::ObjectState::Collecting,
            StateArg::Registered => pb::ObjectState::Registered,
        }
    }
}

/// Options of `sa6d objects update`.
#[derive(clap::Args)]
struct UpdateArgs {
    /// Object id.
    id: String,
    /// Labels to set, merged into the object's labels (a key given again takes the new value).
    #[arg(value_name = "KEY=VALUE", value_parser = parse_label)]
    labels: Vec<(String, String)>,
    /// Remove this label (repeatable).
    #[arg(long = "remove", value_name = "KEY", conflicts_with = "replace")]
    remove: Vec<String>,
    /// The given labels become all of the object's labels (none given: remove every label).
    #[arg(long)]
    replace: bool,
    /// New display name ("" clears it).
    #[arg(long, value_name = "NAME")]
    name: Option<String>,
}

/// Parses one `KEY=VALUE` label; the server checks the key's characters and the lengths.
pub fn parse_label(s: &str) -> Result<(String, String), String> {
    match s.split_once('=') {
        Some((key, value)) if !key.is_empty() => Ok((key.to_owned(), value.to_owned())),
        _ => Err(format!(
            "expected KEY=VALUE with a non-empty KEY, got {s:?}"
        )),
    }
}

/// Labels from `KEY=VALUE` pairs; a key given twice is refused, naming `flag`.
pub fn label_map(
    flag: &str,
    pairs: &[(String, String)],
) -> anyhow::Result<HashMap<String, String>> {
    let mut out = HashMap::new();
    for (key, value) in pairs {
        if out.insert(key.clone(), value.clone()).is_some() {
            anyhow::bail!("{flag}: label {key:?} is given twice");
        }
    }
    Ok(out)
}

fn state(o: &pb::Object) -> &'static str {
    match pb::ObjectState::try_from(o.state) {
        Ok(pb::ObjectState::Registered) => "registered",
        Ok(pb::ObjectState::Collecting) => "collecting",
        Ok(pb::ObjectState::Unspecified) | Err(_) => "unknown",
    }
}

/// The symmetry kind registration found, as one word (`unknown` before registration or for
/// objects registered before the service detected symmetry).
pub(crate) fn symmetry(r: &pb::RegisterReport) -> &'static str {
    let kind = r.symmetry.map_or(Ok(pb::SymmetryKind::Unspecified), |s| {
        pb::SymmetryKind::try_from(s.kind)
    });
    match kind {
        Ok(pb::SymmetryKind::None) => "none",
        Ok(pb::SymmetryKind::TextureFixed) => "texture_fixed",
        Ok(pb::SymmetryKind::Continuous) => "continuous",
        Ok(pb::SymmetryKind::Discrete) => "discrete",
        Ok(pb::SymmetryKind::Unspecified) | Err(_) => "unknown",
    }
}

/// Labels as `{key=value,…}`, ordered by key.
fn labels_text(labels: &HashMap<String, String>) -> String {
    let sorted: BTreeMap<_, _> = labels.iter().collect();
    let pairs: Vec<String> = sorted.iter().map(|(k, v)| format!("{k}={v}")).collect();
    format!("{{{}}}", pairs.join(","))
}

fn line(o: &pb::Object) -> String {
    let r = o.report.unwrap_or_default();
    format!(
        "{:<24} {:<11} v={:<3} refs={:<3} diameter_mm={:<7.1} points={:<7} symmetry={:<13} model_kb={:<7} labels={} {}",
        o.object_id,
        state(o),
        o.model_version,
        o.reference_count,
        r.diameter_mm,
        r.canonical_points,
        symmetry(&r),
        o.model_size_bytes / 1024,
        labels_text(&o.labels),
        o.display_name
    )
}

/// The `ListObjects` request of the first page `ls` asks for.
fn first_request(a: &LsArgs) -> pb::ListObjectsRequest {
    pb::ListObjectsRequest {
        page_size: a.page_size.unwrap_or(1000),
        page_token: a.page_token.clone().unwrap_or_default(),
        state: a.state.map_or(pb::ObjectState::Unspecified, Into::into) as i32,
    }
}

async fn ls(client: &mut Client, a: LsArgs) -> anyhow::Result<()> {
    let mut request = first_request(&a);
    let mut count = 0;
    loop {
        let page = client.list_page(request.clone()).await.context("list")?;
        for o in &page.objects {
            println!("{}", line(o));
        }
        count += page.objects.len();
        if a.page_size.is_some() {
            eprintln!("{count} objects");
            if page.next_page_token.is_empty() {
                eprintln!("last page");
            } else {
                eprintln!("next page: --page-token {}", page.next_page_token);
            }
            return Ok(());
        }
        if page.next_page_token.is_empty() {
            eprintln!("{count} objects");
            return Ok(());
        }
        request.page_token = page.next_page_token;
    }
}

/// The `UpdateObject` request for `a`, given the object's current labels (needed only to merge).
fn update_request(
    a: &UpdateArgs,
    current: Option<&HashMap<String, String>>,
) -> anyhow::Result<pb::UpdateObjectRequest> {
    let given = label_map("KEY=VALUE", &a.labels)?;
    let mut request = pb::UpdateObjectRequest {
        object_id: a.id.clone(),
        ..Default::default()
    };
    if let Some(name) = &a.name {
        request.display_name = name.clone();
        request.update_mask.push("display_name".into());
    }
    if a.replace {
        request.labels = given;
        request.update_mask.push("labels".into());
    } else if !given.is_empty() || !a.remove.is_empty() {
        let mut labels = current
            .context("the object's labels are needed to merge")?
            .clone();
        for key in &a.remove {
            if labels.remove(key).is_none() && !given.contains_key(key) {
                anyhow::bail!("--remove: {} has no label {key:?}", a.id);
            }
        }
        labels.extend(given);
        request.labels = labels;
        request.update_mask.push("labels".into());
    }
    if request.update_mask.is_empty() {
        anyhow::bail!("nothing to change: give KEY=VALUE labels, --remove, --replace or --name");
    }
    Ok(request)
}

/// Whether `a` merges into the current labels (so they must be read first).
fn merges(a: &UpdateArgs) -> bool {
    !a.replace && (!a.labels.is_empty() || !a.remove.is_empty())
}

async fn update(client: &mut Client, a: UpdateArgs) -> anyhow::Result<()> {
    let current = if merges(&a) {
        Some(client.get_object(&a.id).await.context("get")?.labels)
    } else {
        None
    };
    let request = update_request(&a, current.as_ref())?;
    let object = client.update_object(request).await.context("update")?;
    println!("{}", line(&object));
    Ok(())
}

/// Runs the subcommand.
pub fn run(args: Args) -> anyhow::Result<()> {
    sa6d_cli::runtime()?.block_on(async {
        let mut client = args.server.connect().await?;
        match args.action {
            Action::Ls(a) => ls(&mut client, a).await?,
            Action::Get { id } => {
                println!("{}", line(&client.get_object(&id).await.context("get")?))
            }
            Action::Update(a) => update(&mut client, a).await?,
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

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    fn action(argv: &[&str]) -> Result<Action, clap::Error> {
        let argv = ["sa6d", "objects"].iter().chain(argv);
        match crate::Cli::try_parse_from(argv)?.command {
            crate::Command::Objects(a) => Ok(a.action),
            _ => panic!("not an objects command"),
        }
    }

    fn ls_args(argv: &[&str]) -> LsArgs {
        match action(argv).unwrap() {
            Action::Ls(a) => a,
            _ => panic!("not ls"),
        }
    }

    fn update_args(argv: &[&str]) -> UpdateArgs {
        match action(argv).unwrap_or_else(|e| panic!("{argv:?}: {e}")) {
            Action::Update(a) => a,
            _ => panic!("not update"),
        }
    }

    #[test]
    fn ls_asks_for_one_page_or_follows_them_all() {
        let every = first_request(&ls_args(&["ls"]));
        assert_eq!(
            every,
            pb::ListObjectsRequest {
                page_size: 1000,
                ..Default::default()
            }
        );
        let a = ls_args(&[
            "ls",
            "--page-size",
            "5",
            "--page-token",
            "o1.61",
            "--state",
            "registered",
        ]);
        assert_eq!(
            first_request(&a),
            pb::ListObjectsRequest {
                page_size: 5,
                page_token: "o1.61".into(),
                state: pb::ObjectState::Registered as i32,
            }
        );
        let a = ls_args(&["ls", "--state", "collecting"]);
        assert_eq!(first_request(&a).state, pb::ObjectState::Collecting as i32);
    }

    #[test]
    fn bad_ls_flags_are_refused_naming_the_flag() {
        for (argv, flag) in [
            (&["ls", "--page-size", "abc"][..], "--page-size"),
            (&["ls", "--page-size", "0"][..], "--page-size"),
            (&["ls", "--page-size", "1001"][..], "--page-size"),
            (&["ls", "--state", "done"][..], "--state"),
        ] {
            let e = action(argv)
                .err()
                .unwrap_or_else(|| panic!("{argv:?} parsed"));
            assert!(e.to_string().contains(flag), "{argv:?}: {e}");
        }
    }

    #[test]
    fn update_merges_replaces_and_removes_labels() {
        let current: HashMap<String, String> =
            [("sku".into(), "A-1".into()), ("bin".into(), "3".into())].into();
        let a = update_args(&["label", "mug", "bin=4", "colour=red", "--remove", "sku"]);
        assert!(merges(&a));
        let r = update_request(&a, Some(&current)).unwrap();
        assert_eq!(r.object_id, "mug");
        assert_eq!(r.update_mask, ["labels"]);
        assert_eq!(
            r.labels,
            [("bin".into(), "4".into()), ("colour".into(), "red".into())].into()
        );

        let a = update_args(&["update", "mug", "a=", "--replace", "--name", "Mug"]);
        assert!(!merges(&a));
        let r = update_request(&a, None).unwrap();
        assert_eq!(r.update_mask, ["display_name", "labels"]);
        assert_eq!(r.display_name, "Mug");
        assert_eq!(r.labels, [("a".into(), String::new())].into());

        let r = update_request(&update_args(&["update", "mug", "--replace"]), None).unwrap();
        assert!(r.labels.is_empty() && r.update_mask == ["labels"]);
        let r = update_request(&update_args(&["update", "mug", "--name", ""]), None).unwrap();
        assert_eq!(r.update_mask, ["display_name"]);
    }

    #[test]
    fn bad_update_arguments_are_refused_naming_the_flag() {
        let e = action(&["update", "mug", "novalue"]).err().unwrap();
        assert!(e.to_string().contains("KEY=VALUE"), "{e}");
        let e = action(&["update", "mug", "=v"]).err().unwrap();
        assert!(e.to_string().contains("KEY=VALUE"), "{e}");
        let e = action(&["update", "mug", "--replace", "--remove", "a"])
            .err()
            .unwrap();
        assert!(e.to_string().contains("--remove"), "{e}");
        let e = update_request(&update_args(&["update", "mug"]), None).unwrap_err();
        assert!(e.to_string().contains("nothing to change"), "{e}");
        let a = update_args(&["update", "mug", "a=1", "a=2"]);
        let e = update_request(&a, Some(&HashMap::new())).unwrap_err();
        assert!(e.to_string().contains("\"a\" is given twice"), "{e}");
        let a = update_args(&["update", "mug", "--remove", "nope"]);
        let e = update_request(&a, Some(&HashMap::new())).unwrap_err();
        assert!(e.to_string().contains("--remove"), "{e}");
    }

    #[test]
    fn lines_show_the_version_and_sorted_labels() {
        let o = pb::Object {
            object_id: "mug".into(),
            display_name: "Red mug".into(),
            model_version: 2,
            labels: [("sku".into(), "A-1".into()), ("bin".into(), "3".into())].into(),
            ..Default::default()
        };
        let l = line(&o);
        assert!(l.contains(" v=2 "), "{l}");
        assert!(l.contains(" symmetry=unknown "), "{l}");
        assert!(l.contains("labels={bin=3,sku=A-1} Red mug"), "{l}");
        let registered = pb::Object {
            report: Some(pb::RegisterReport {
                symmetry: Some(pb::Symmetry {
                    kind: pb::SymmetryKind::Continuous as i32,
                    axis_z: 1.0,
                    ..Default::default()
                }),
                ..Default::default()
            }),
            ..o
        };
        let l = line(&registered);
        assert!(l.contains(" symmetry=continuous "), "{l}");
    }
}
