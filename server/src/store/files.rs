//! The embedded catalogue: atomic, checksummed, versioned files in the data directory.
//!
//! One file per object, `<data-dir>/objects/<object_id>.sa6dobj` (layout in [`super::format`]).
//! A write goes to a temporary file in the same directory, is fsynced, renamed over the old file
//! and the directory is fsynced, so a crash at any point leaves either the old or the new file
//! whole. A delete removes the file and fsyncs the directory. At open every file is read once to
//! build an index of records (no references, no models); models are read back on demand. Meant
//! for one server per directory.

use std::collections::BTreeMap;
use std::fs::{self, File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};

use tokio::sync::broadcast;

use super::format::{self, Labels, ObjectMeta, ReferenceRecord, Registration, StoredObject};
use super::{
    catalogue_full, not_found, too_many_references, Change, ListFilter, LocalLeases, ModelSummary,
    ObjectRecord, ObjectStore, RegistrationLease, StoredModel,
};
use crate::engine::contract::RegisterReport;
use crate::error::{Error, Result};

/// File name suffix of object files.
const SUFFIX: &str = "sa6dobj";
/// Prefix of in-progress writes; leftovers of a crash are removed at open.
const TEMP_PREFIX: &str = ".tmp-";

/// A file that could not be read back at open; it is left in place and skipped.
#[derive(Debug, Clone)]
pub struct CorruptFile {
    /// The file.
    pub path: PathBuf,
    /// What was wrong with it.
    pub reason: String,
}

/// What opening the directory found besides the objects.
#[derive(Debug, Default, Clone)]
pub struct OpenReport {
    /// Files skipped because they are damaged or foreign.
    pub corrupt: Vec<CorruptFile>,
    /// Temporary files of interrupted writes that were removed.
    pub removed_temp_files: usize,
}

/// The object directory and its index.
pub struct FileStore {
    inner: Arc<Inner>,
}

struct Inner {
    /// `<data-dir>/objects`.
    dir: PathBuf,
    /// Makes temporary names unique within this process.
    temp_counter: AtomicU64,
    /// Every object's record, by id; changed only after its file is durable.
    index: RwLock<BTreeMap<String, ObjectRecord>>,
    /// Serialises read-modify-write of the files.
    write_lock: Mutex<()>,
    changes: broadcast::Sender<Change>,
    leases: LocalLeases,
    opened: OpenReport,
}

impl FileStore {
    /// Opens (creating if needed) the object directory under `data_dir` and indexes it (blocking
    /// I/O). Damaged files are logged and skipped.
    pub fn open(data_dir: &Path) -> Result<Self> {
        let dir = data_dir.join("objects");
        fs::create_dir_all(&dir).map_err(|e| {
            Error::Internal(format!(
                "cannot create data directory {}: {e}",
                dir.display()
            ))
        })?;
        let mut index = BTreeMap::new();
        let opened = scan(&dir, &mut |object, engine_model_version| {
            let record = record_of(&object, engine_model_version);
            index.insert(object.meta.object_id, record);
        })?;
        for c in &opened.corrupt {
            tracing::warn!(path = %c.path.display(), reason = %c.reason, "skipping damaged object file");
        }
        Ok(Self {
            inner: Arc::new(Inner {
                dir,
                temp_counter: AtomicU64::new(0),
                index: RwLock::new(index),
                write_lock: Mutex::new(()),
                changes: broadcast::channel(1024).0,
                leases: LocalLeases::default(),
                opened,
            }),
        })
    }

    /// What opening found (damaged files, removed leftovers).
    pub fn open_report(&self) -> &OpenReport {
        &self.inner.opened
    }

    /// Where the object's file lives; `object_id` must already be validated (no separators).
    pub fn path_of(&self, object_id: &str) -> PathBuf {
        self.inner.path_of(object_id)
    }

    /// Runs blocking file work on the blocking pool.
    async fn run<T: Send + 'static>(
        &self,
        f: impl FnOnce(&Inner) -> Result<T> + Send + 'static,
    ) -> Result<T> {
        let inner = self.inner.clone();
        tokio::task::spawn_blocking(move || f(&inner))
            .await
            .map_err(|e| Error::Internal(format!("store task failed: {e}")))?
    }
}

/// The index entry of a stored object.
fn record_of(object: &StoredObject, engine_model_version: u32) -> ObjectRecord {
    ObjectRecord {
        meta: object.meta.clone(),
        reference_count: object.references.len(),
        model: object.registration.as_ref().map(|r| ModelSummary {
            model_version: r.model_version,
            engine_model_version,
            report: r.report,
            stored_bytes: r.model.len() as u64,
        }),
    }
}

impl Inner {
    fn path_of(&self, object_id: &str) -> PathBuf {
        self.dir.join(format!("{object_id}.{SUFFIX}"))
    }

    fn read_index(&self) -> std::sync::RwLockReadGuard<'_, BTreeMap<String, ObjectRecord>> {
        self.index.read().unwrap_or_else(|p| p.into_inner())
    }

    fn write_index(&self) -> std::sync::RwLockWriteGuard<'_, BTreeMap<String, ObjectRecord>> {
        self.index.write().unwrap_or_else(|p| p.into_inner())
    }

    fn lock_writes(&self) -> std::sync::MutexGuard<'_, ()> {
        self.write_lock.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Reads one object file back.
    fn load(&self, object_id: &str) -> Result<(StoredObject, u32)> {
        let path = self.path_of(object_id);
        let bytes = match fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Err(not_found(object_id)),
            Err(e) => {
                return Err(Error::Internal(format!(
                    "cannot read {}: {e}",
                    path.display()
                )))
            }
        };
        format::decode(&bytes).map_err(|e| Error::Internal(format!("{}: {e}", path.display())))
    }

    /// Writes the object atomically and updates the index; the caller holds `write_lock`.
    fn save(&self, object: &StoredObject, engine_model_version: u32) -> Result<ObjectRecord> {
        let bytes = format::encode(object, engine_model_version);
        let id = &object.meta.object_id;
        let target = self.path_of(id);
        let n = self.temp_counter.fetch_add(1, Ordering::Relaxed);
        let temp = self
            .dir
            .join(format!("{TEMP_PREFIX}{id}-{}-{n}", std::process::id()));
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
        let record = record_of(object, engine_model_version);
        self.write_index().insert(id.clone(), record.clone());
        Ok(record)
    }

    /// Read-modify-write of one object under the write lock.
    fn modify<T>(
        &self,
        object_id: &str,
        f: impl FnOnce(&mut StoredObject, &mut u32) -> Result<T>,
    ) -> Result<(T, ObjectRecord)> {
        let _writes = self.lock_writes();
        let (mut object, mut engine_model_version) = self.load(object_id)?;
        let out = f(&mut object, &mut engine_model_version)?;
        let record = self.save(&object, engine_model_version)?;
        Ok((out, record))
    }

    fn notify(&self, change: Change) {
        // No receiver is not an error: nobody caches models yet.
        let _ = self.changes.send(change);
    }
}

#[async_trait::async_trait]
impl ObjectStore for FileStore {
    fn kind(&self) -> &'static str {
        "files"
    }

    async fn create(&self, meta: ObjectMeta, max_objects: usize) -> Result<ObjectRecord> {
        self.run(move |s| {
            let _writes = s.lock_writes();
            {
                let index = s.read_index();
                if index.contains_key(&meta.object_id) {
                    return Err(Error::AlreadyExists(format!("object {}", meta.object_id)));
                }
                if index.len() >= max_objects {
                    return Err(catalogue_full(max_objects));
                }
            }
            let object = StoredObject {
                meta,
                references: Vec::new(),
                registration: None,
            };
            s.save(&object, 0)
        })
        .await
    }

    async fn get(&self, object_id: &str) -> Result<ObjectRecord> {
        self.inner
            .read_index()
            .get(object_id)
            .cloned()
            .ok_or_else(|| not_found(object_id))
    }

    async fn list(
        &self,
        after: Option<&str>,
        limit: usize,
        filter: ListFilter,
    ) -> Result<Vec<ObjectRecord>> {
        use std::ops::Bound;
        let index = self.inner.read_index();
        let lower = after.map_or(Bound::Unbounded, |a| Bound::Excluded(a.to_owned()));
        Ok(index
            .range((lower, Bound::Unbounded))
            .map(|(_, r)| r)
            .filter(|r| filter.accepts(r))
            .take(limit)
            .cloned()
            .collect())
    }

    async fn count(&self) -> Result<usize> {
        Ok(self.inner.read_index().len())
    }

    async fn update(
        &self,
        object_id: &str,
        display_name: Option<String>,
        labels: Option<Labels>,
    ) -> Result<ObjectRecord> {
        let id = object_id.to_owned();
        self.run(move |s| {
            let ((), record) = s.modify(&id, |o, _| {
                if let Some(name) = display_name {
                    o.meta.display_name = name;
                }
                if let Some(labels) = labels {
                    o.meta.labels = labels;
                }
                Ok(())
            })?;
            Ok(record)
        })
        .await
    }

    async fn add_references(
        &self,
        object_id: &str,
        references: Vec<ReferenceRecord>,
        max_references: usize,
    ) -> Result<usize> {
        let id = object_id.to_owned();
        self.run(move |s| {
            let (total, _) = s.modify(&id, |o, _| {
                let total = o.references.len() + references.len();
                if total > max_references {
                    return Err(too_many_references(total, max_references));
                }
                o.references.extend(references);
                Ok(total)
            })?;
            Ok(total)
        })
        .await
    }

    async fn references(&self, object_id: &str) -> Result<Vec<ReferenceRecord>> {
        let id = object_id.to_owned();
        self.run(move |s| Ok(s.load(&id)?.0.references)).await
    }

    async fn save_model(
        &self,
        object_id: &str,
        engine_model_version: u32,
        report: RegisterReport,
        bytes: Vec<u8>,
    ) -> Result<u64> {
        let id = object_id.to_owned();
        self.run(move |s| {
            let (version, _) = s.modify(&id, |o, engine_version| {
                let model_version = o.registration.as_ref().map_or(0, |r| r.model_version) + 1;
                o.registration = Some(Registration {
                    model_version,
                    report,
                    model: bytes,
                });
                *engine_version = engine_model_version;
                Ok(model_version)
            })?;
            s.notify(Change::Model {
                object_id: id,
                model_version: version,
            });
            Ok(version)
        })
        .await
    }

    async fn load_model(&self, object_id: &str) -> Result<Option<StoredModel>> {
        let id = object_id.to_owned();
        self.run(move |s| {
            let (object, engine_model_version) = s.load(&id)?;
            Ok(object.registration.map(|r| StoredModel {
                model_version: r.model_version,
                engine_model_version,
                report: r.report,
                bytes: r.model,
            }))
        })
        .await
    }

    async fn delete(&self, object_id: &str) -> Result<()> {
        let id = object_id.to_owned();
        self.run(move |s| {
            let _writes = s.lock_writes();
            if !s.read_index().contains_key(&id) {
                return Err(not_found(&id));
            }
            let path = s.path_of(&id);
            match fs::remove_file(&path) {
                // A file already gone (removed by hand) still deletes the object.
                Ok(()) => sync_dir(&s.dir).map_err(|e| {
                    Error::Internal(format!("cannot sync {}: {e}", s.dir.display()))
                })?,
                Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                Err(e) => {
                    return Err(Error::Internal(format!(
                        "cannot delete {}: {e}",
                        path.display()
                    )))
                }
            }
            s.write_index().remove(&id);
            s.notify(Change::Deleted(id));
            Ok(())
        })
        .await
    }

    async fn lease_registration(&self, object_id: &str) -> Result<Box<dyn RegistrationLease>> {
        Ok(Box::new(self.inner.leases.take(object_id)?))
    }

    fn damaged_at_open(&self) -> usize {
        self.inner.opened.corrupt.len()
    }

    fn subscribe(&self) -> broadcast::Receiver<Change> {
        self.inner.changes.subscribe()
    }

    async fn health(&self) -> Result<()> {
        Ok(())
    }
}

/// Reads every object file under `dir`, handing each to `visit`; removes leftovers of
/// interrupted writes and reports (without failing) damaged files.
fn scan(dir: &Path, visit: &mut dyn FnMut(StoredObject, u32)) -> Result<OpenReport> {
    let mut report = OpenReport::default();
    let entries = fs::read_dir(dir)
        .map_err(|e| Error::Internal(format!("cannot list {}: {e}", dir.display())))?;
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
            Ok((object, _)) if object.meta.object_id != stem => report.corrupt.push(CorruptFile {
                path,
                reason: format!("holds object {:?}, not {stem:?}", object.meta.object_id),
            }),
            Ok((object, engine_model_version)) => visit(object, engine_model_version),
            Err(reason) => report.corrupt.push(CorruptFile { path, reason }),
        }
    }
    if report.removed_temp_files > 0 {
        sync_dir(dir)?;
    }
    Ok(report)
}

/// Makes a rename or unlink in `dir` durable.
fn sync_dir(dir: &Path) -> std::io::Result<()> {
    File::open(dir)?.sync_all()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::contract::SymmetryReport;

    fn object(id: &str, refs: usize) -> StoredObject {
        StoredObject {
            meta: ObjectMeta {
                object_id: id.into(),
                display_name: String::new(),
                labels: Labels::new(),
                created_unix_ms: 1,
            },
            references: (0..refs).map(|i| reference(i as u8)).collect(),
            registration: None,
        }
    }

    fn reference(fill: u8) -> ReferenceRecord {
        ReferenceRecord {
            rgb_encoded: vec![fill; 100],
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
        }
    }

    #[test]
    fn interrupted_write_and_corruption_leave_other_objects_whole() {
        let dir = tempfile::tempdir().unwrap();
        let objects = dir.path().join("objects");
        fs::create_dir_all(&objects).unwrap();
        let good = format::encode(&object("kept", 2), 1);
        fs::write(objects.join("kept.sa6dobj"), &good).unwrap();
        // A crash mid-write: a half-written temporary file that never got renamed.
        fs::write(objects.join(".tmp-kept-1-0"), &good[..good.len() / 2]).unwrap();
        // A damaged file of another object, and a file of a foreign format.
        let mut bad = format::encode(&object("bad", 1), 1);
        let n = bad.len();
        bad[n - 5] ^= 0xff;
        fs::write(objects.join("bad.sa6dobj"), bad).unwrap();
        fs::write(objects.join("junk.sa6dobj"), b"not an object").unwrap();
        let store = FileStore::open(dir.path()).unwrap();
        let report = store.open_report();
        assert_eq!(report.removed_temp_files, 1);
        assert_eq!(report.corrupt.len(), 2);
        assert!(report.corrupt.iter().any(|c| c.reason.contains("checksum")));
        let index = store.inner.read_index();
        assert_eq!(index.len(), 1);
        assert_eq!(index["kept"].reference_count, 2);
    }

    #[tokio::test]
    async fn a_model_version_grows_and_survives_reopening() {
        let dir = tempfile::tempdir().unwrap();
        let store = FileStore::open(dir.path()).unwrap();
        store.create(object("a", 0).meta, 10).await.unwrap();
        store
            .add_references("a", vec![reference(1), reference(2)], 4)
            .await
            .unwrap();
        let report = RegisterReport {
            loss: 0.1,
            iterations: 1,
            canonical_points: 10,
            diameter_mm: 100.0,
            time_ms: 1.0,
            symmetry: SymmetryReport::default(),
        };
        let mut changes = store.subscribe();
        assert_eq!(store.save_model("a", 7, report, vec![1]).await.unwrap(), 1);
        assert_eq!(store.save_model("a", 7, report, vec![2]).await.unwrap(), 2);
        assert_eq!(
            changes.recv().await.unwrap(),
            Change::Model {
                object_id: "a".into(),
                model_version: 1
            }
        );
        drop(store);
        let store = FileStore::open(dir.path()).unwrap();
        let model = store.load_model("a").await.unwrap().unwrap();
        assert_eq!((model.model_version, model.bytes), (2, vec![2]));
        assert_eq!(store.get("a").await.unwrap().reference_count, 2);
    }
}
