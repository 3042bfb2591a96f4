//! Durable object sessions: atomic, checksummed, versioned files in the data directory.
//!
//! One file per object, `<data-dir>/objects/<object_id>.sa6dobj` (layout in [`format`]). A write
//! goes to a temporary file in the same directory, is fsynced, renamed over the old file and the
//! directory is fsynced, so a crash at any point leaves either the old or the new file whole. A
//! delete removes the file and fsyncs the directory. Everything here is blocking I/O: the service
//! calls it from the blocking pool.

pub mod format;

use std::fs::{self, File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

pub use format::{ObjectMeta, ReferenceRecord, Registration, StoredObject};

use crate::error::{Error, Result};

/// File name suffix of object files.
const SUFFIX: &str = "sa6dobj";
/// Prefix of in-progress writes; leftovers of a crash are removed at open.
const TEMP_PREFIX: &str = ".tmp-";

/// A file that could not be read back at start-up; it is left in place and skipped.
#[derive(Debug, Clone)]
pub struct CorruptFile {
    /// The file.
    pub path: PathBuf,
    /// What was wrong with it.
    pub reason: String,
}

/// An object read back at start-up, with the engine model version it was written under.
#[derive(Debug, Clone)]
pub struct LoadedObject {
    /// The stored contents.
    pub object: StoredObject,
    /// `PoseEngine::model_version` recorded in the header.
    pub engine_model_version: u32,
}

/// Result of scanning the data directory.
#[derive(Debug, Default)]
pub struct LoadReport {
    /// Objects that read back whole, ordered by id.
    pub objects: Vec<LoadedObject>,
    /// Files skipped because they are damaged or foreign.
    pub corrupt: Vec<CorruptFile>,
    /// Temporary files of interrupted writes that were removed.
    pub removed_temp_files: usize,
}

/// The object directory.
#[derive(Debug)]
pub struct Store {
    /// `<data-dir>/objects`.
    dir: PathBuf,
    /// Makes temporary names unique within this process.
    temp_counter: AtomicU64,
}

impl Store {
    /// Opens (creating if needed) the object directory under `data_dir`.
    pub fn open(data_dir: &Path) -> Result<Self> {
        let dir = data_dir.join("objects");
        fs::create_dir_all(&dir).map_err(|e| {
            Error::Internal(format!(
                "cannot create data directory {}: {e}",
                dir.display()
            ))
        })?;
        Ok(Self {
            dir,
            temp_counter: AtomicU64::new(0),
        })
    }

    /// Where the object's file lives; `object_id` must already be validated (no separators).
    pub fn path_of(&self, object_id: &str) -> PathBuf {
        self.dir.join(format!("{object_id}.{SUFFIX}"))
    }

    /// Writes the object atomically, replacing any previous version of it.
    pub fn save(&self, object: &StoredObject, engine_model_version: u32) -> Result<()> {
        let bytes = format::encode(object, engine_model_version);
        let target = self.path_of(&object.meta.object_id);
        let n = self.temp_counter.fetch_add(1, Ordering::Relaxed);
        let temp = self.dir.join(format!(
            "{TEMP_PREFIX}{}-{}-{n}",
            object.meta.object_id,
            std::process::id()
        ));
        let written = (|| -> std::io::Result<()> {
            let mut f = OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&temp)?;
            f.write_all(&bytes)?;
            f.sync_all()?;
            drop(f);
            fs::rename(&temp, &target)?;
            sync_dir(&self.dir)
        })();
        if let Err(e) = written {
            let _ = fs::remove_file(&temp);
            return Err(Error::Internal(format!(
                "cannot write {}: {e}",
                target.display()
            )));
        }
        Ok(())
    }

    /// Removes the object's file durably; `NotFound` if there is none.
    pub fn delete(&self, object_id: &str) -> Result<()> {
        let path = self.path_of(object_id);
        match fs::remove_file(&path) {
            Ok(()) => sync_dir(&self.dir)
                .map_err(|e| Error::Internal(format!("cannot sync {}: {e}", self.dir.display()))),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                Err(Error::NotFound(format!("object {object_id}")))
            }
            Err(e) => Err(Error::Internal(format!(
                "cannot delete {}: {e}",
                path.display()
            ))),
        }
    }

    /// Reads one object back (used to register again from stored references).
    pub fn load(&self, object_id: &str) -> Result<LoadedObject> {
        let path = self.path_of(object_id);
        let bytes = match fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(Error::NotFound(format!(
                    "stored file of object {object_id}"
                )))
            }
            Err(e) => {
                return Err(Error::Internal(format!(
                    "cannot read {}: {e}",
                    path.display()
                )))
            }
        };
        let (object, engine_model_version) = format::decode(&bytes)
            .map_err(|e| Error::Internal(format!("{}: {e}", path.display())))?;
        Ok(LoadedObject {
            object,
            engine_model_version,
        })
    }

    /// Scans the directory: removes leftovers of interrupted writes, reads every object file,
    /// and reports (without failing) the ones that are damaged.
    pub fn load_all(&self) -> Result<LoadReport> {
        let mut objects = Vec::new();
        let mut report = self.load_each(&mut |o| objects.push(o))?;
        objects.sort_by(|a, b| a.object.meta.object_id.cmp(&b.object.meta.object_id));
        report.objects = objects;
        Ok(report)
    }

    /// Like [`Store::load_all`], but hands each object to `visit` as soon as it is read (in
    /// directory order) instead of collecting them, so that at start-up only one file's bytes
    /// (mostly reference images) are in memory at a time. `report.objects` stays empty.
    pub fn load_each(&self, visit: &mut dyn FnMut(LoadedObject)) -> Result<LoadReport> {
        let mut report = LoadReport::default();
        let entries = fs::read_dir(&self.dir)
            .map_err(|e| Error::Internal(format!("cannot list {}: {e}", self.dir.display())))?;
        for entry in entries {
            let entry = entry?;
            let path = entry.path();
            let name = entry.file_name().to_string_lossy().into_owned();
            if name.starts_with(TEMP_PREFIX) {
                if fs::remove_file(&path).is_ok() {
                    report.removed_temp_files += 1;
                }
                continue;
            }
            if path.extension().and_then(|e| e.to_str()) != Some(SUFFIX) {
                continue;
            }
            let stem = path
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or_default()
                .to_owned();
            match fs::read(&path)
                .map_err(|e| e.to_string())
                .and_then(|b| format::decode(&b).map_err(|e| e.to_string()))
            {
                Ok((object, _)) if object.meta.object_id != stem => {
                    report.corrupt.push(CorruptFile {
                        path,
                        reason: format!("holds object {:?}, not {stem:?}", object.meta.object_id),
                    })
                }
                Ok((object, engine_model_version)) => visit(LoadedObject {
                    object,
                    engine_model_version,
                }),
                Err(reason) => report.corrupt.push(CorruptFile { path, reason }),
            }
        }
        if report.removed_temp_files > 0 {
            sync_dir(&self.dir)?;
        }
        Ok(report)
    }
}

/// Makes a rename or unlink in `dir` durable.
fn sync_dir(dir: &Path) -> std::io::Result<()> {
    File::open(dir)?.sync_all()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn object(id: &str, refs: usize) -> StoredObject {
        StoredObject {
            meta: ObjectMeta {
                object_id: id.into(),
                display_name: String::new(),
                created_unix_ms: 1,
            },
            references: (0..refs)
                .map(|i| ReferenceRecord {
                    rgb_encoded: vec![i as u8; 100],
                    depth_png16: vec![7; 50],
                    depth_scale_mm: 1.0,
                    intrinsics: crate::math::Intrinsics {
                        fx: 1.0,
                        fy: 1.0,
                        cx: 0.0,
                        cy: 0.0,
                    },
                    rotation_ijkw: [0.0, 0.0, 0.0, 1.0],
                    translation_mm: [0.0, 0.0, 500.0],
                })
                .collect(),
            registration: None,
        }
    }

    fn temp_dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("sa6d-store-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn save_load_delete() {
        let dir = temp_dir("sld");
        let store = Store::open(&dir).unwrap();
        store.save(&object("a", 2), 3).unwrap();
        store.save(&object("b", 1), 3).unwrap();
        store.save(&object("a", 3), 3).unwrap(); // replaces
        let report = store.load_all().unwrap();
        assert_eq!(report.objects.len(), 2);
        assert_eq!(report.objects[0].object.references.len(), 3);
        assert_eq!(report.objects[0].engine_model_version, 3);
        store.delete("a").unwrap();
        assert!(matches!(store.delete("a"), Err(Error::NotFound(_))));
        let report = Store::open(&dir).unwrap().load_all().unwrap();
        assert_eq!(report.objects.len(), 1);
        assert_eq!(report.objects[0].object.meta.object_id, "b");
        fs::remove_dir_all(dir).unwrap();
    }

    #[test]
    fn interrupted_write_and_corruption_leave_other_objects_whole() {
        let dir = temp_dir("crash");
        let store = Store::open(&dir).unwrap();
        store.save(&object("kept", 2), 1).unwrap();
        // A crash mid-write: a half-written temporary file that never got renamed.
        let full = format::encode(&object("kept", 5), 1);
        fs::write(store.dir.join(".tmp-kept-1-0"), &full[..full.len() / 2]).unwrap();
        // A damaged file of another object, and a file of a foreign format.
        let mut bad = format::encode(&object("bad", 1), 1);
        let n = bad.len();
        bad[n - 5] ^= 0xff;
        fs::write(store.path_of("bad"), bad).unwrap();
        fs::write(store.path_of("junk"), b"not an object").unwrap();
        let report = store.load_all().unwrap();
        assert_eq!(report.removed_temp_files, 1);
        assert_eq!(report.objects.len(), 1);
        assert_eq!(report.objects[0].object, object("kept", 2));
        assert_eq!(report.corrupt.len(), 2);
        assert!(report.corrupt.iter().any(|c| c.reason.contains("checksum")));
        fs::remove_dir_all(dir).unwrap();
    }
}
