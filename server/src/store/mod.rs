//! The catalogue: objects, their references and their models, behind one trait with two backends.
//!
//! - [`files::FileStore`] (the default, `--data-dir`): one checksummed file per object, for one
//!   server and nothing to install.
//! - [`postgres::PgStore`] (`--store postgres://…`): rows in PostgreSQL, shared by any number of
//!   replicas; changes reach every replica through LISTEN/NOTIFY and registrations are leased
//!   with advisory locks that die with their connection.
//!
//! Both keep the same rules: a mutation is durable when it returns, a model is replaced
//! atomically with a new `model_version`, and [`ObjectStore::subscribe`] tells every holder of
//! cached models what changed.

pub mod files;
pub mod format;
pub mod postgres;

use std::sync::Arc;

use tokio::sync::broadcast;

pub use format::{Labels, ObjectMeta, ReferenceRecord, Registration, StoredObject};

use crate::engine::contract::RegisterReport;
use crate::error::{Error, Result};

/// Where the catalogue lives, from `--store` / `--data-dir`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StoreSpec {
    /// Files under this directory.
    Files(std::path::PathBuf),
    /// A PostgreSQL URL (`postgres://USER@HOST:PORT/DB`, `?sslmode=require` for TLS).
    Postgres(String),
}

/// Opens the catalogue the spec names (creating or migrating it).
pub async fn open(spec: &StoreSpec) -> Result<Arc<dyn ObjectStore>> {
    Ok(match spec {
        StoreSpec::Files(dir) => {
            let dir = dir.clone();
            let store = tokio::task::spawn_blocking(move || files::FileStore::open(&dir))
                .await
                .map_err(|e| Error::Internal(format!("store task failed: {e}")))??;
            Arc::new(store)
        }
        StoreSpec::Postgres(url) => Arc::new(postgres::PgStore::connect(url).await?),
    })
}

/// A model as stored, summarised (no bytes): what listing and state need.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ModelSummary {
    /// Counts registrations of the object from 1.
    pub model_version: u64,
    /// `PoseEngine::model_version` of the engine that wrote it.
    pub engine_model_version: u32,
    /// What registration reported.
    pub report: RegisterReport,
    /// Size of the serialized model, bytes.
    pub stored_bytes: u64,
}

/// Everything about an object but its references' and model's bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectRecord {
    /// Identity, name and labels.
    pub meta: ObjectMeta,
    /// References stored.
    pub reference_count: usize,
    /// The current model, if any.
    pub model: Option<ModelSummary>,
}

/// A model with its bytes, as read back for decoding.
#[derive(Debug, Clone)]
pub struct StoredModel {
    /// Counts registrations of the object from 1.
    pub model_version: u64,
    /// `PoseEngine::model_version` of the engine that wrote it.
    pub engine_model_version: u32,
    /// What registration reported.
    pub report: RegisterReport,
    /// postcard(`PoseEngine::Model`).
    pub bytes: Vec<u8>,
}

/// Which objects a listing returns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ListFilter {
    /// All of them.
    All,
    /// Only those with a model this engine version can use.
    Registered {
        /// The running engine's `PoseEngine::model_version`.
        engine_model_version: u32,
    },
    /// Only those without such a model.
    Collecting {
        /// The running engine's `PoseEngine::model_version`.
        engine_model_version: u32,
    },
}

impl ListFilter {
    /// Whether a record passes.
    pub fn accepts(&self, record: &ObjectRecord) -> bool {
        let usable = |v: u32| record.model.is_some_and(|m| m.engine_model_version == v);
        match *self {
            ListFilter::All => true,
            ListFilter::Registered {
                engine_model_version,
            } => usable(engine_model_version),
            ListFilter::Collecting {
                engine_model_version,
            } => !usable(engine_model_version),
        }
    }
}

/// What changed in the catalogue, as told to every subscriber (every replica, for PostgreSQL).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Change {
    /// The object has a new model: cached copies of older versions are stale.
    Model {
        /// The object.
        object_id: String,
        /// Its new `model_version`.
        model_version: u64,
    },
    /// The object was deleted: drop cached copies.
    Deleted(String),
    /// Changes may have been missed (the notification connection was lost and is back): drop
    /// every copy.
    Everything,
}

impl Change {
    /// The NOTIFY payload of a change (`m <version> <id>`, `d <id>`); ids hold no spaces.
    pub fn to_payload(&self) -> String {
        match self {
            Change::Model {
                object_id,
                model_version,
            } => format!("m {model_version} {object_id}"),
            Change::Deleted(object_id) => format!("d {object_id}"),
            Change::Everything => "*".into(),
        }
    }

    /// Reads a payload back; anything unknown means "drop everything", which is always safe.
    pub fn from_payload(payload: &str) -> Self {
        let mut parts = payload.splitn(3, ' ');
        match (parts.next(), parts.next(), parts.next()) {
            (Some("m"), Some(v), Some(id)) => match v.parse() {
                Ok(model_version) => Change::Model {
                    object_id: id.to_owned(),
                    model_version,
                },
                Err(_) => Change::Everything,
            },
            (Some("d"), Some(id), None) => Change::Deleted(id.to_owned()),
            _ => Change::Everything,
        }
    }
}

/// Held while one registration of an object runs; dropping it lets the next one in.
pub trait RegistrationLease: Send {}

/// The catalogue operations the service needs; every mutation is durable when it returns.
#[async_trait::async_trait]
pub trait ObjectStore: Send + Sync + 'static {
    /// Short name for logs and `/metrics` (`files`, `postgres`).
    fn kind(&self) -> &'static str;

    /// Creates an empty object; `AlreadyExists` if the id is taken, `FailedPrecondition` when
    /// `max_objects` are stored.
    async fn create(&self, meta: ObjectMeta, max_objects: usize) -> Result<ObjectRecord>;

    /// One object; `NotFound` if there is none.
    async fn get(&self, object_id: &str) -> Result<ObjectRecord>;

    /// Up to `limit` objects with ids after `after` (all when `None`), ordered by id.
    async fn list(
        &self,
        after: Option<&str>,
        limit: usize,
        filter: ListFilter,
    ) -> Result<Vec<ObjectRecord>>;

    /// Number of objects stored.
    async fn count(&self) -> Result<usize>;

    /// Replaces the display name and/or the labels.
    async fn update(
        &self,
        object_id: &str,
        display_name: Option<String>,
        labels: Option<Labels>,
    ) -> Result<ObjectRecord>;

    /// Appends references, all or none; `InvalidInput` (field `references`) past
    /// `max_references`. Returns the new total. The current model stays until the next
    /// registration replaces it.
    async fn add_references(
        &self,
        object_id: &str,
        references: Vec<ReferenceRecord>,
        max_references: usize,
    ) -> Result<usize>;

    /// Every reference of the object, in the order added.
    async fn references(&self, object_id: &str) -> Result<Vec<ReferenceRecord>>;

    /// Replaces the model atomically and returns its new `model_version`.
    async fn save_model(
        &self,
        object_id: &str,
        engine_model_version: u32,
        report: RegisterReport,
        bytes: Vec<u8>,
    ) -> Result<u64>;

    /// The current model with its bytes; `Ok(None)` when the object has none.
    async fn load_model(&self, object_id: &str) -> Result<Option<StoredModel>>;

    /// Deletes the object, its references and its model.
    async fn delete(&self, object_id: &str) -> Result<()>;

    /// Takes the registration lease of the object, or `Aborted` when another registration
    /// (on any replica) holds it.
    async fn lease_registration(&self, object_id: &str) -> Result<Box<dyn RegistrationLease>>;

    /// Objects skipped at open because they were damaged (file store only).
    fn damaged_at_open(&self) -> usize {
        0
    }

    /// Changes made by anyone (this process included) from now on.
    fn subscribe(&self) -> broadcast::Receiver<Change>;

    /// `Ok` while the store can serve (the database answers).
    async fn health(&self) -> Result<()>;
}

/// In-process registration leases by object id: the whole lease for the file store, the first
/// half of it for PostgreSQL (two requests on one replica never reach the database lock).
#[derive(Default)]
pub(crate) struct LocalLeases {
    held: Arc<dashmap::DashSet<String>>,
}

/// Releases a [`LocalLeases`] entry when dropped.
pub(crate) struct LocalLease {
    held: Arc<dashmap::DashSet<String>>,
    object_id: String,
}

impl LocalLeases {
    /// Takes the lease of `object_id`, or `Aborted`.
    pub fn take(&self, object_id: &str) -> Result<LocalLease> {
        if !self.held.insert(object_id.to_owned()) {
            return Err(being_registered(object_id));
        }
        Ok(LocalLease {
            held: self.held.clone(),
            object_id: object_id.to_owned(),
        })
    }
}

impl Drop for LocalLease {
    fn drop(&mut self) {
        self.held.remove(&self.object_id);
    }
}

impl RegistrationLease for LocalLease {}

/// The error of a registration refused because another one runs.
pub(crate) fn being_registered(object_id: &str) -> Error {
    Error::Aborted(format!(
        "object {object_id} is being registered by another request; retry when it finishes"
    ))
}

/// The error of a missing object.
pub(crate) fn not_found(object_id: &str) -> Error {
    Error::NotFound(format!("object {object_id}"))
}

/// The error of a full catalogue.
pub(crate) fn catalogue_full(max_objects: usize) -> Error {
    Error::FailedPrecondition(format!(
        "object limit of {max_objects} reached; delete objects first"
    ))
}

/// The error of too many references.
pub(crate) fn too_many_references(total: usize, max_references: usize) -> Error {
    Error::invalid(
        "references",
        format!("object would hold {total} references, limit {max_references}"),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn change_payloads_round_trip() {
        for c in [
            Change::Model {
                object_id: "a-1_b".into(),
                model_version: 12,
            },
            Change::Deleted("x".into()),
            Change::Everything,
        ] {
            assert_eq!(Change::from_payload(&c.to_payload()), c);
        }
        assert_eq!(Change::from_payload("m x y"), Change::Everything);
        assert_eq!(Change::from_payload(""), Change::Everything);
    }
}
