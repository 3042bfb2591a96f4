//! The model manifest check at start: every produced file must exist under the cache and hash
//! to the sha256 the models/ exporters recorded, or start-up fails with a `NotReady` that names
//! the file and the set-up command.

use std::io::Read;
use std::path::Path;

use sha2::{Digest, Sha256};

use super::config::SETUP_COMMAND;
use crate::{Error, Result};

/// One produced file: its path relative to the set-up cache and its expected sha256 (hex).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ManifestEntry {
    /// Relative to the cache directory, e.g. `models/xfeat.onnx`.
    pub path: String,
    /// Lower-case hex digest.
    pub sha256: String,
    /// `os-arch` the digest holds on (e.g. `linux-x86_64` for a native library); `None` when
    /// it holds everywhere.
    pub platform: Option<String>,
}

impl ManifestEntry {
    /// Whether this entry's digest is comparable on the running platform.
    pub fn applies_here(&self) -> bool {
        self.platform
            .as_deref()
            .is_none_or(|p| p == current_platform())
    }
}

/// The running platform in the manifest's `os-arch` spelling.
pub fn current_platform() -> String {
    format!("{}-{}", std::env::consts::OS, std::env::consts::ARCH)
}

/// What models/manifest.json promises.
#[derive(Clone, Debug)]
pub struct ModelManifest {
    /// The files to check.
    pub entries: Vec<ManifestEntry>,
    /// The command that (re)creates them.
    pub setup_command: String,
}

impl ModelManifest {
    /// Reads and parses a manifest file; a missing file is `NotReady` (set-up has not run or the
    /// checkout is incomplete).
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| {
            Error::NotReady(format!(
                "model manifest {} unreadable ({e}); run `{SETUP_COMMAND}`",
                path.display()
            ))
        })?;
        Self::parse(&text).map_err(|reason| {
            Error::NotReady(format!("model manifest {}: {reason}", path.display()))
        })
    }

    /// Parses the manifest. Accepted shapes for `files`: a list of `{path, sha256}` objects, or
    /// an object mapping a path to its digest (a string or `{sha256}`).
    pub fn parse(text: &str) -> std::result::Result<Self, String> {
        let root: serde_json::Value =
            serde_json::from_str(text).map_err(|e| format!("not JSON: {e}"))?;
        let setup_command = ["setup", "setup_command"]
            .iter()
            .find_map(|k| root.get(*k).and_then(|v| v.as_str()))
            .unwrap_or(SETUP_COMMAND)
            .to_string();
        let files = ["files", "artifacts", "outputs"]
            .iter()
            .find_map(|k| root.get(*k))
            .ok_or("no `files` list")?;
        let mut entries = Vec::new();
        match files {
            serde_json::Value::Array(items) => {
                for item in items {
                    let path = item.get("path").and_then(|v| v.as_str());
                    let sha = item.get("sha256").and_then(|v| v.as_str());
                    let platform = item.get("platform").and_then(|v| v.as_str());
                    match (path, sha) {
                        (Some(p), Some(s)) => {
                            let mut e = entry(p, s)?;
                            e.platform = platform.map(str::to_string);
                            entries.push(e);
                        }
                        _ => return Err(format!("entry without path/sha256: {item}")),
                    }
                }
            }
            serde_json::Value::Object(map) => {
                for (p, v) in map {
                    let sha = v
                        .as_str()
                        .or_else(|| v.get("sha256").and_then(|s| s.as_str()))
                        .ok_or_else(|| format!("entry {p} has no sha256"))?;
                    entries.push(entry(p, sha)?);
                }
            }
            _ => return Err("`files` is neither a list nor an object".into()),
        }
        if entries.is_empty() {
            return Err("no files listed".into());
        }
        Ok(Self {
            entries,
            setup_command,
        })
    }

    /// Hashes every listed file under `cache_dir` (skipping digests of other platforms); the
    /// first missing or altered one is the error.
    pub fn verify(&self, cache_dir: &Path) -> Result<()> {
        for e in self.entries.iter().filter(|e| e.applies_here()) {
            let file = cache_dir.join(&e.path);
            let actual = sha256_file(&file).map_err(|err| {
                Error::NotReady(format!(
                    "set-up file {} is missing ({err}); run `{}`",
                    file.display(),
                    self.setup_command
                ))
            })?;
            if actual != e.sha256 {
                return Err(Error::NotReady(format!(
                    "set-up file {} is altered (sha256 {actual}, manifest says {}); run `{}`",
                    file.display(),
                    e.sha256,
                    self.setup_command
                )));
            }
        }
        Ok(())
    }

    /// Whether the manifest lists a file whose relative path ends with `name`.
    pub fn lists(&self, name: &str) -> bool {
        self.entries.iter().any(|e| e.path.ends_with(name))
    }
}

fn entry(path: &str, sha: &str) -> std::result::Result<ManifestEntry, String> {
    let sha = sha.trim().to_ascii_lowercase();
    if sha.len() != 64 || !sha.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(format!("entry {path}: sha256 {sha:?} is not 64 hex digits"));
    }
    if Path::new(path).is_absolute() || path.split(['/', '\\']).any(|c| c == "..") {
        return Err(format!("entry {path}: paths must be relative to the cache"));
    }
    Ok(ManifestEntry {
        path: path.to_string(),
        sha256: sha,
        platform: None,
    })
}

/// Lower-case hex sha256 of a file, read in chunks.
pub fn sha256_file(path: &Path) -> std::io::Result<String> {
    let mut file = std::fs::File::open(path)?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = file.read(&mut buf)?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hasher
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    const EMPTY_SHA: &str = "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855";

    #[test]
    fn parses_list_and_map_forms() {
        let list = format!(
            r#"{{"setup":"make setup","files":[{{"path":"models/a.onnx","sha256":"{EMPTY_SHA}"}}]}}"#
        );
        let m = ModelManifest::parse(&list).unwrap();
        assert_eq!(m.entries[0].path, "models/a.onnx");
        let map = format!(r#"{{"files":{{"models/b.onnx":{{"sha256":"{EMPTY_SHA}"}}}}}}"#);
        let m = ModelManifest::parse(&map).unwrap();
        assert_eq!(m.entries[0].path, "models/b.onnx");
        assert_eq!(m.setup_command, SETUP_COMMAND);
    }

    #[test]
    fn rejects_bad_digests_and_escaping_paths() {
        let bad = r#"{"files":[{"path":"a","sha256":"xyz"}]}"#;
        assert!(ModelManifest::parse(bad).unwrap_err().contains("64 hex"));
        let up = format!(r#"{{"files":{{"../a":"{EMPTY_SHA}"}}}}"#);
        assert!(ModelManifest::parse(&up).unwrap_err().contains("relative"));
    }

    #[test]
    fn reads_the_built_in_manifest() {
        let m = ModelManifest::parse(crate::infer::config::EMBEDDED_MANIFEST).unwrap();
        assert!(m.lists("xfeat.onnx") && m.lists("efficientnet_lite0.onnx"));
        assert_eq!(m.setup_command, SETUP_COMMAND);
        let lib = m
            .entries
            .iter()
            .find(|e| e.path.contains("libonnxruntime"))
            .unwrap();
        assert_eq!(lib.platform.as_deref(), Some("linux-x86_64"));
    }

    #[test]
    fn verify_names_missing_and_altered_files() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("empty.bin"), b"").unwrap();
        let m =
            ModelManifest::parse(&format!(r#"{{"files":{{"empty.bin":"{EMPTY_SHA}"}}}}"#)).unwrap();
        m.verify(dir.path()).unwrap();

        std::fs::write(dir.path().join("empty.bin"), b"x").unwrap();
        let err = m.verify(dir.path()).unwrap_err().to_string();
        assert!(
            err.contains("empty.bin") && err.contains("altered"),
            "{err}"
        );
        assert!(err.contains(SETUP_COMMAND), "{err}");

        // A digest for another platform is not compared.
        let other = format!(
            r#"{{"files":[{{"path":"empty.bin","sha256":"{EMPTY_SHA}","platform":"plan9-mips"}}]}}"#
        );
        ModelManifest::parse(&other)
            .unwrap()
            .verify(dir.path())
            .unwrap();

        std::fs::remove_file(dir.path().join("empty.bin")).unwrap();
        let err = m.verify(dir.path()).unwrap_err();
        assert!(
            matches!(err, Error::NotReady(ref s) if s.contains("missing")),
            "{err}"
        );
    }
}
