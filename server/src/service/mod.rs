//! The one core both edges call: the catalogue, admission, deadlines, the model cache.
//!
//! Edges (`api::grpc`, `api::http`) only convert; every rule (limits, states, what is stored when)
//! lives here, once. The catalogue (objects, references, models) lives in the store, which may be
//! shared with other replicas; this process keeps only decoded models of recently used objects
//! ([`models::ModelCache`], a byte budget), dropped when the store says they changed. Engine work
//! runs on the blocking pool.

mod estimate;
mod guards;
pub mod input;
pub mod metrics;
mod models;
mod object;

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use tokio::sync::{broadcast, Semaphore};

pub use estimate::ObjectAnswer;
pub use input::{ColorInput, DepthInput, FrameInput, ReferenceInput};
pub use metrics::Metrics;
pub use object::{
    validate_display_name, validate_labels, validate_object_id, ListQuery, ObjectInfo, ObjectPage,
    ObjectState, ObjectUpdate, DEFAULT_PAGE_SIZE, MAX_OBJECT_ID_LEN, MAX_PAGE_SIZE,
};

use crate::engine::contract::{CancelFlag, PoseEngine, RegisterOptions};
use crate::error::{Error, Result};
use crate::store::{Change, Labels, ListFilter, ObjectMeta, ObjectRecord, ObjectStore};
use guards::CancelOnDrop;
use models::ModelCache;

/// How often the store's health is read for `/ready`.
const HEALTH_PERIOD: Duration = Duration::from_secs(1);
/// Health checks between two readings of the catalogue's size for `/metrics` (a count over
/// every object is not free on a large catalogue).
const COUNT_EVERY: u32 = 10;

/// The service's limits (from `Config`).
#[derive(Debug, Clone)]
pub struct Limits {
    /// Objects the catalogue holds at most.
    pub max_objects: usize,
    /// References one object holds at most.
    pub max_references: usize,
    /// Estimates running at once (engine work on the blocking pool).
    pub max_concurrent_estimates: usize,
    /// Estimates admitted and waiting for a worker; beyond this, requests are refused at once.
    pub max_queued_estimates: usize,
    /// Registrations running at once.
    pub max_concurrent_registrations: usize,
    /// Objects one estimate request may name.
    pub max_objects_per_estimate: usize,
    /// Deadline of an estimate (a shorter client deadline wins).
    pub request_timeout: Duration,
    /// Deadline of a registration.
    pub register_timeout: Duration,
    /// Decoded models kept in memory at most, bytes.
    pub model_cache_bytes: usize,
}

struct Inner<E: PoseEngine> {
    engine: E,
    store: Arc<dyn ObjectStore>,
    models: ModelCache<E::Model>,
    limits: Limits,
    /// Estimates admitted (running or queued); `try_acquire` failing means overload.
    admission: Arc<Semaphore>,
    /// Estimates running.
    workers: Arc<Semaphore>,
    /// Registrations running.
    registrations: Arc<Semaphore>,
    metrics: Metrics,
    /// False once shutdown began.
    accepting: AtomicBool,
    /// Whether the store answered its last health check.
    store_healthy: AtomicBool,
    /// Smoothed estimate wall time, µs, for the retry-after hint.
    estimate_ewma_us: AtomicU64,
}

/// The pose service over one engine; cheap to clone (shared state).
pub struct Service<E: PoseEngine> {
    inner: Arc<Inner<E>>,
}

impl<E: PoseEngine> Clone for Service<E> {
    fn clone(&self) -> Self {
        Self {
            inner: self.inner.clone(),
        }
    }
}

/// Runs blocking work on the blocking pool; a panic there becomes `Internal`, never a crash.
async fn blocking<T: Send + 'static>(f: impl FnOnce() -> Result<T> + Send + 'static) -> Result<T> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| Error::Internal(format!("worker task failed: {e}")))?
}

fn now_unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

impl<E: PoseEngine> Service<E> {
    /// The service over an open store. Reads nothing of the catalogue: models load on first
    /// use. Starts two background tasks (change notifications, health), which end with the
    /// last clone of the service.
    pub fn new(engine: E, store: Arc<dyn ObjectStore>, limits: Limits) -> Self {
        let metrics = Metrics::new();
        metrics
            .store_corrupt_files
            .inc_by(store.damaged_at_open() as u64);
        let workers = limits.max_concurrent_estimates.max(1);
        let changes = store.subscribe();
        let service = Self {
            inner: Arc::new(Inner {
                engine,
                models: ModelCache::new(limits.model_cache_bytes),
                store,
                admission: Arc::new(Semaphore::new(workers + limits.max_queued_estimates)),
                workers: Arc::new(Semaphore::new(workers)),
                registrations: Arc::new(Semaphore::new(limits.max_concurrent_registrations.max(1))),
                limits,
                metrics,
                accepting: AtomicBool::new(true),
                store_healthy: AtomicBool::new(true),
                estimate_ewma_us: AtomicU64::new(100_000),
            }),
        };
        tokio::spawn(follow_changes(Arc::downgrade(&service.inner), changes));
        tokio::spawn(follow_health(Arc::downgrade(&service.inner)));
        service
    }

    /// The metrics, for the edges and `/metrics`.
    pub fn metrics(&self) -> &Metrics {
        &self.inner.metrics
    }

    /// The limits in force.
    pub fn limits(&self) -> &Limits {
        &self.inner.limits
    }

    /// `Ok` while the service accepts traffic, the store answers and the engine is ready.
    pub fn readiness(&self) -> Result<()> {
        if !self.inner.accepting.load(Ordering::SeqCst) {
            return Err(Error::NotReady("shutting down".into()));
        }
        if !self.inner.store_healthy.load(Ordering::SeqCst) {
            return Err(Error::NotReady(format!(
                "the {} store does not answer",
                self.inner.store.kind()
            )));
        }
        self.inner.engine.ready()
    }

    /// First step of shutdown: new work is refused with `NotReady`.
    pub fn stop_accepting(&self) {
        self.inner.accepting.store(false, Ordering::SeqCst);
        self.inner.metrics.ready.set(0);
    }

    /// Marks the service ready (after start-up).
    pub fn mark_ready(&self) {
        let ready = self.readiness().is_ok();
        self.inner.metrics.ready.set(ready as i64);
    }

    /// Waits until no engine work is running (or `timeout` passes); returns whether everything
    /// finished. Store writes are single transactions or atomic renames: nothing to wait for.
    pub async fn drain(&self, timeout: Duration) -> bool {
        let i = &self.inner;
        let workers = i.limits.max_concurrent_estimates.max(1) as u32;
        let regs = i.limits.max_concurrent_registrations.max(1) as u32;
        let all = async {
            let _w = i.workers.acquire_many(workers).await;
            let _r = i.registrations.acquire_many(regs).await;
        };
        tokio::time::timeout(timeout, all).await.is_ok()
    }

    fn check_accepting(&self) -> Result<()> {
        if self.inner.accepting.load(Ordering::SeqCst) {
            Ok(())
        } else {
            Err(Error::NotReady("shutting down".into()))
        }
    }

    /// The public view of a stored record.
    fn info_of(&self, record: ObjectRecord) -> ObjectInfo {
        let version = self.inner.engine.model_version();
        let usable = record.model.filter(|m| m.engine_model_version == version);
        ObjectInfo {
            meta: record.meta,
            state: if usable.is_some() {
                ObjectState::Registered
            } else {
                ObjectState::Collecting
            },
            reference_count: record.reference_count,
            report: usable.map(|m| m.report),
            model_size_bytes: usable.map_or(0, |m| m.stored_bytes as usize),
            model_version: record.model.map_or(0, |m| m.model_version),
        }
    }

    /// Creates an empty object and persists it.
    pub async fn create_object(
        &self,
        object_id: String,
        display_name: String,
        labels: Labels,
    ) -> Result<ObjectInfo> {
        self.check_accepting()?;
        validate_object_id("object_id", &object_id)?;
        validate_display_name("display_name", &display_name)?;
        validate_labels("labels", &labels)?;
        let meta = ObjectMeta {
            object_id,
            display_name,
            labels,
            created_unix_ms: now_unix_ms(),
        };
        let record = self
            .inner
            .store
            .create(meta, self.inner.limits.max_objects)
            .await?;
        tracing::debug!(object_id = %record.meta.object_id, "object created");
        self.refresh_object_count().await;
        Ok(self.info_of(record))
    }

    /// Changes an object's display name and/or labels.
    pub async fn update_object(&self, object_id: &str, update: ObjectUpdate) -> Result<ObjectInfo> {
        self.check_accepting()?;
        validate_object_id("object_id", object_id)?;
        if let Some(name) = &update.display_name {
            validate_display_name("display_name", name)?;
        }
        if let Some(labels) = &update.labels {
            validate_labels("labels", labels)?;
        }
        let record = self
            .inner
            .store
            .update(object_id, update.display_name, update.labels)
            .await?;
        Ok(self.info_of(record))
    }

    /// Appends references, all or nothing: every one is decoded and validated first. A
    /// registered object keeps answering with its current model until the next `register`.
    /// Returns (added, total).
    pub async fn add_references(
        &self,
        object_id: &str,
        references: Vec<ReferenceInput>,
    ) -> Result<(usize, usize)> {
        self.check_accepting()?;
        if references.is_empty() {
            return Err(Error::invalid(
                "references",
                "at least one reference is needed",
            ));
        }
        let i = &self.inner;
        let before = i.store.get(object_id).await?.reference_count;
        let total = before + references.len();
        if total > i.limits.max_references {
            return Err(crate::store::too_many_references(
                total,
                i.limits.max_references,
            ));
        }
        let added = references.len();
        let records = blocking(move || {
            references
                .into_iter()
                .enumerate()
                .map(|(n, r)| r.into_record(&format!("references[{n}]")))
                .collect::<Result<Vec<_>>>()
        })
        .await?;
        let total = i
            .store
            .add_references(object_id, records, i.limits.max_references)
            .await?;
        tracing::debug!(object_id, added, total, "references added");
        Ok((added, total))
    }

    /// Builds a new model from every stored reference and swaps it in atomically; the previous
    /// model (if any) answers estimates until then. One registration per object at a time,
    /// across replicas: a second one gets `Aborted`.
    pub async fn register(&self, object_id: &str, options: RegisterOptions) -> Result<ObjectInfo> {
        self.check_accepting()?;
        let i = self.inner.clone();
        let record = i.store.get(object_id).await?;
        if record.reference_count == 0 {
            return Err(Error::FailedPrecondition(format!(
                "object {object_id} has no references"
            )));
        }
        // The lease first: a second registration of the same object is ABORTED, not overload.
        let _lease = i.store.lease_registration(object_id).await?;
        // Held by the engine work and by this call until the model is saved, so that neither a
        // client that went away nor a drain at shutdown lets a registration be half counted.
        let permit = Arc::new(i.registrations.clone().try_acquire_owned().map_err(|_| {
            Error::Overloaded {
                retry_after_ms: 1000,
            }
        })?);
        let engine_permit = permit.clone();
        let cancel = CancelFlag::new();
        let _cancel_on_drop = CancelOnDrop(cancel.clone());
        let limit = i.limits.register_timeout;
        let work = async {
            let records = i.store.references(object_id).await?;
            let engine_side = i.clone();
            let engine_cancel = cancel.clone();
            let (model, report, bytes) = blocking(move || {
                let (cancel, _permit) = (engine_cancel, engine_permit);
                let references = records
                    .iter()
                    .enumerate()
                    .map(|(n, r)| input::decode_record(r, &format!("references[{n}]")))
                    .collect::<Result<Vec<_>>>()
                    .map_err(|e| {
                        Error::Internal(format!("stored reference does not decode: {e}"))
                    })?;
                cancel.check("registration")?;
                let (model, report) =
                    engine_side
                        .engine
                        .register(&references, &options, &cancel)?;
                let bytes = postcard::to_stdvec(&model)
                    .map_err(|e| Error::Internal(format!("model does not serialize: {e}")))?;
                Ok((model, report, bytes))
            })
            .await?;
            cancel.check("saving the model")?;
            let epoch = i.models.epoch();
            let model_size_bytes = i.engine.model_size_bytes(&model);
            let model_version = i
                .store
                .save_model(object_id, i.engine.model_version(), report, bytes)
                .await?;
            self.cache_model(
                object_id,
                Arc::new(model),
                model_version,
                model_size_bytes,
                epoch,
            );
            Ok::<_, Error>(())
        };
        match tokio::time::timeout(limit, work).await {
            Ok(r) => r?,
            Err(_) => {
                return Err(Error::Cancelled(format!(
                    "registration deadline of {} ms passed",
                    limit.as_millis()
                )))
            }
        }
        drop(permit);
        let info = self.info_of(i.store.get(object_id).await?);
        tracing::debug!(object_id, model_version = info.model_version, report = ?info.report,
            "object registered");
        Ok(info)
    }

    /// One object's state.
    pub async fn get_object(&self, object_id: &str) -> Result<ObjectInfo> {
        validate_object_id("object_id", object_id)?;
        Ok(self.info_of(self.inner.store.get(object_id).await?))
    }

    /// One page of objects, ordered by id.
    pub async fn list_objects(&self, query: ListQuery) -> Result<ObjectPage> {
        let after = object::parse_page_token(&query.page_token)?;
        let page_size = match query.page_size {
            0 => DEFAULT_PAGE_SIZE,
            n => n.min(MAX_PAGE_SIZE),
        };
        let engine_model_version = self.inner.engine.model_version();
        let filter = match query.state {
            None => ListFilter::All,
            Some(ObjectState::Registered) => ListFilter::Registered {
                engine_model_version,
            },
            Some(ObjectState::Collecting) => ListFilter::Collecting {
                engine_model_version,
            },
        };
        let mut records = self
            .inner
            .store
            .list(after.as_deref(), page_size + 1, filter)
            .await?;
        let more = records.len() > page_size;
        records.truncate(page_size);
        let next_page_token = match (more, records.last()) {
            (true, Some(last)) => object::page_token_after(&last.meta.object_id),
            _ => String::new(),
        };
        Ok(ObjectPage {
            objects: records.into_iter().map(|r| self.info_of(r)).collect(),
            next_page_token,
        })
    }

    /// Deletes the object, its references and its model, durably; estimates already running
    /// finish on their copy of the model.
    pub async fn delete_object(&self, object_id: &str) -> Result<()> {
        self.check_accepting()?;
        validate_object_id("object_id", object_id)?;
        self.inner.store.delete(object_id).await?;
        self.inner.models.invalidate(object_id, None);
        self.refresh_cache_gauges();
        self.refresh_object_count().await;
        tracing::debug!(object_id, "object deleted");
        Ok(())
    }

    fn cache_model(
        &self,
        object_id: &str,
        model: Arc<E::Model>,
        model_version: u64,
        bytes: usize,
        epoch: u64,
    ) {
        let i = &self.inner;
        if let Some(change) = i
            .models
            .insert(object_id, model, model_version, bytes, epoch)
        {
            i.metrics
                .model_cache_evictions
                .inc_by(change.evicted as u64);
        }
        self.refresh_cache_gauges();
    }

    fn refresh_cache_gauges(&self) {
        let (models, bytes) = self.inner.models.usage();
        self.inner.metrics.models_cached.set(models as i64);
        self.inner.metrics.model_bytes.set(bytes as i64);
    }

    async fn refresh_object_count(&self) {
        if let Ok(n) = self.inner.store.count().await {
            self.inner.metrics.objects.set(n as i64);
        }
    }
}

/// Drops cached models the store says changed, for as long as the service lives.
async fn follow_changes<E: PoseEngine>(
    inner: std::sync::Weak<Inner<E>>,
    mut changes: broadcast::Receiver<Change>,
) {
    loop {
        let change = changes.recv().await;
        let Some(i) = inner.upgrade() else { return };
        match change {
            Ok(Change::Model {
                object_id,
                model_version,
            }) => i.models.invalidate(&object_id, Some(model_version)),
            Ok(Change::Deleted(object_id)) => i.models.invalidate(&object_id, None),
            // Missed notifications (here or at the database): nothing cached can be trusted.
            Ok(Change::Everything) | Err(broadcast::error::RecvError::Lagged(_)) => {
                i.models.clear()
            }
            Err(broadcast::error::RecvError::Closed) => return,
        }
        let (models, bytes) = i.models.usage();
        i.metrics.models_cached.set(models as i64);
        i.metrics.model_bytes.set(bytes as i64);
    }
}

/// Reads the store's health every [`HEALTH_PERIOD`] and the object count every
/// [`COUNT_EVERY`] of those.
async fn follow_health<E: PoseEngine>(inner: std::sync::Weak<Inner<E>>) {
    for round in 0u32.. {
        let store = match inner.upgrade() {
            Some(i) => i.store.clone(),
            None => return,
        };
        let started = Instant::now();
        let healthy = tokio::time::timeout(HEALTH_PERIOD, store.health()).await;
        let count = match round % COUNT_EVERY {
            0 => Some(store.count().await),
            _ => None,
        };
        let Some(i) = inner.upgrade() else { return };
        let ok = matches!(healthy, Ok(Ok(())));
        if i.store_healthy.swap(ok, Ordering::SeqCst) != ok {
            match &healthy {
                Ok(Ok(())) => tracing::info!(store = store.kind(), "store answers again"),
                Ok(Err(e)) => tracing::warn!(store = store.kind(), error = %e, "store unhealthy"),
                Err(_) => tracing::warn!(store = store.kind(), "store health check timed out"),
            }
        }
        if let Some(Ok(n)) = count {
            i.metrics.objects.set(n as i64);
        }
        drop((i, store));
        tokio::time::sleep(HEALTH_PERIOD.saturating_sub(started.elapsed())).await;
    }
}
