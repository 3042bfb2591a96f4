//! The one core both edges call: object sessions, admission, deadlines, persistence.
//!
//! Edges (`api::grpc`, `api::http`) only convert; every rule (limits, states, what is stored when)
//! lives here, once. Engine work and store I/O run on the blocking pool; each mutation of an
//! object holds that object's lock from start to durable write, and its in-memory state changes
//! only after the file is on disk, so memory and disk agree whatever the client does.

mod estimate;
pub mod input;
pub mod metrics;
mod session;

use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use dashmap::mapref::entry::Entry;
use dashmap::DashMap;
use tokio::sync::Semaphore;

pub use input::{ColorInput, DepthInput, FrameInput, ReferenceInput};
pub use metrics::Metrics;
pub use session::{ObjectInfo, ObjectState};

use crate::engine::contract::{CancelFlag, PoseEngine, RegisterOptions};
use crate::error::{Error, Result};
use crate::store::{ObjectMeta, Registration, Store, StoredObject};
use metrics::StateLabels;
use session::{CancelOnDrop, Registered, Session, SessionState};

/// Longest object id accepted.
pub const MAX_OBJECT_ID_LEN: usize = 64;

/// The service's limits (from `Config`).
#[derive(Debug, Clone)]
pub struct Limits {
    /// Objects the service holds at most.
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
}

/// Checks an object id: 1–64 characters from `[A-Za-z0-9_-]` (it names a file on disk).
pub fn validate_object_id(field: &str, id: &str) -> Result<()> {
    if id.is_empty() || id.len() > MAX_OBJECT_ID_LEN {
        return Err(Error::invalid(
            field,
            format!("must be 1–{MAX_OBJECT_ID_LEN} characters, got {}", id.len()),
        ));
    }
    if let Some(c) = id
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || *c == '_' || *c == '-'))
    {
        return Err(Error::invalid(
            field,
            format!("character {c:?} not allowed (use A-Z a-z 0-9 _ -)"),
        ));
    }
    Ok(())
}

struct Inner<E: PoseEngine> {
    engine: E,
    store: Store,
    sessions: DashMap<String, Arc<Session<E::Model>>>,
    /// Objects held or being created; reserved before insertion so the limit is exact.
    object_count: AtomicUsize,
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
    /// Opens the store and loads every object (blocking I/O: call before serving or from the
    /// blocking pool). Damaged files are logged, counted and skipped.
    pub fn open(engine: E, store: Store, limits: Limits) -> Result<Self> {
        let started = Instant::now();
        let metrics = Metrics::new();
        let sessions = DashMap::new();
        let version = engine.model_version();
        // One file at a time: its reference images are dropped as soon as the session is built.
        let report = store.load_each(&mut |loaded| {
            let StoredObject {
                meta,
                references,
                registration,
            } = loaded.object;
            let registered = match registration {
                None => None,
                Some(_) if loaded.engine_model_version != version => {
                    tracing::warn!(object_id = %meta.object_id, stored = loaded.engine_model_version,
                        current = version, "model written by another engine version; register again");
                    None
                }
                Some(reg) => match postcard::from_bytes::<E::Model>(&reg.model) {
                    Ok(model) => Some(Registered {
                        model_size_bytes: engine.model_size_bytes(&model),
                        model: Arc::new(model),
                        report: reg.report,
                    }),
                    Err(e) => {
                        tracing::warn!(object_id = %meta.object_id, error = %e,
                            "stored model does not decode; register again");
                        metrics.store_corrupt_files.inc();
                        None
                    }
                },
            };
            let id = meta.object_id.clone();
            let state = SessionState {
                meta,
                reference_count: references.len(),
                registered,
                deleted: false,
            };
            sessions.insert(id, Arc::new(Session::new(state)));
        })?;
        for c in &report.corrupt {
            tracing::warn!(path = %c.path.display(), reason = %c.reason, "skipping damaged object file");
            metrics.store_corrupt_files.inc();
        }
        let n = sessions.len();
        if n > limits.max_objects {
            tracing::warn!(
                objects = n,
                max = limits.max_objects,
                "more objects stored than the limit; creating new ones is refused"
            );
        }
        tracing::info!(
            objects = n,
            corrupt = report.corrupt.len(),
            removed_temp_files = report.removed_temp_files,
            ms = started.elapsed().as_millis() as u64,
            "store loaded"
        );
        let workers = limits.max_concurrent_estimates.max(1);
        let service = Self {
            inner: Arc::new(Inner {
                engine,
                store,
                sessions,
                object_count: AtomicUsize::new(n),
                admission: Arc::new(Semaphore::new(workers + limits.max_queued_estimates)),
                workers: Arc::new(Semaphore::new(workers)),
                registrations: Arc::new(Semaphore::new(limits.max_concurrent_registrations.max(1))),
                limits,
                metrics,
                accepting: AtomicBool::new(true),
                estimate_ewma_us: AtomicU64::new(100_000),
            }),
        };
        service.refresh_object_gauges();
        Ok(service)
    }

    /// The metrics, for the edges and `/metrics`.
    pub fn metrics(&self) -> &Metrics {
        &self.inner.metrics
    }

    /// The limits in force.
    pub fn limits(&self) -> &Limits {
        &self.inner.limits
    }

    /// `Ok` while the service accepts traffic and the engine is ready.
    pub fn readiness(&self) -> Result<()> {
        if !self.inner.accepting.load(Ordering::SeqCst) {
            return Err(Error::NotReady("shutting down".into()));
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

    /// Waits until no engine work or store write is running (or `timeout` passes); returns
    /// whether everything finished.
    pub async fn drain(&self, timeout: Duration) -> bool {
        let i = &self.inner;
        let workers = i.limits.max_concurrent_estimates.max(1) as u32;
        let regs = i.limits.max_concurrent_registrations.max(1) as u32;
        let all = async {
            let _w = i.workers.acquire_many(workers).await;
            let _r = i.registrations.acquire_many(regs).await;
            // Mutations hold their object's lock until their write is durable.
            let sessions: Vec<_> = i.sessions.iter().map(|e| e.value().clone()).collect();
            for s in sessions {
                let _g = s.op_lock.lock().await;
            }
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

    fn session(&self, object_id: &str) -> Result<Arc<Session<E::Model>>> {
        // Clone the Arc out so no map guard outlives this line.
        let session = self
            .inner
            .sessions
            .get(object_id)
            .map(|e| e.value().clone());
        session.ok_or_else(|| Error::NotFound(format!("object {object_id}")))
    }

    fn refresh_object_gauges(&self) {
        let (mut collecting, mut registered, mut bytes) = (0i64, 0i64, 0i64);
        let sessions: Vec<_> = self
            .inner
            .sessions
            .iter()
            .map(|e| e.value().clone())
            .collect();
        for s in sessions {
            let st = s.read();
            match &st.registered {
                Some(r) => {
                    registered += 1;
                    bytes += r.model_size_bytes as i64;
                }
                None => collecting += 1,
            }
        }
        let m = &self.inner.metrics;
        m.objects
            .get_or_create(&StateLabels {
                state: "collecting",
            })
            .set(collecting);
        m.objects
            .get_or_create(&StateLabels {
                state: "registered",
            })
            .set(registered);
        m.model_bytes.set(bytes);
    }

    /// Creates an empty object and persists it.
    pub async fn create_object(
        &self,
        object_id: String,
        display_name: String,
    ) -> Result<ObjectInfo> {
        self.check_accepting()?;
        validate_object_id("object_id", &object_id)?;
        let i = self.inner.clone();
        let max = i.limits.max_objects;
        i.object_count
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| {
                (n < max).then_some(n + 1)
            })
            .map_err(|_| {
                Error::FailedPrecondition(format!(
                    "object limit of {max} reached; delete objects first"
                ))
            })?;
        let meta = ObjectMeta {
            object_id: object_id.clone(),
            display_name,
            created_unix_ms: now_unix_ms(),
        };
        let session = Arc::new(Session::new(SessionState {
            meta: meta.clone(),
            reference_count: 0,
            registered: None,
            deleted: false,
        }));
        let guard = session
            .op_lock
            .clone()
            .try_lock_owned()
            .expect("a new lock is free");
        match i.sessions.entry(object_id.clone()) {
            Entry::Occupied(_) => {
                i.object_count.fetch_sub(1, Ordering::SeqCst);
                return Err(Error::AlreadyExists(format!("object {object_id}")));
            }
            Entry::Vacant(v) => {
                v.insert(session.clone());
            }
        }
        let version = i.engine.model_version();
        let inner = i.clone();
        let s = session.clone();
        blocking(move || {
            let _guard = guard;
            let stored = StoredObject {
                meta,
                references: Vec::new(),
                registration: None,
            };
            if let Err(e) = inner.store.save(&stored, version) {
                s.write().deleted = true;
                inner
                    .sessions
                    .remove_if(&object_id, |_, v| Arc::ptr_eq(v, &s));
                inner.object_count.fetch_sub(1, Ordering::SeqCst);
                return Err(e);
            }
            Ok(())
        })
        .await?;
        self.refresh_object_gauges();
        tracing::debug!(object_id = %session.read().meta.object_id, "object created");
        Ok(session.info())
    }

    /// Appends references, all or nothing: every one is decoded and validated before the file
    /// is rewritten. Returns (added, total).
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
        let session = self.session(object_id)?;
        let guard = session.op_lock.clone().lock_owned().await;
        let i = self.inner.clone();
        let id = object_id.to_owned();
        let s = session.clone();
        let result = blocking(move || {
            let _guard = guard;
            {
                let st = s.read();
                if st.deleted {
                    return Err(Error::NotFound(format!("object {id}")));
                }
                if st.registered.is_some() {
                    return Err(Error::FailedPrecondition(format!(
                        "object {id} is registered; delete and create it again to change its references"
                    )));
                }
                let total = st.reference_count + references.len();
                if total > i.limits.max_references {
                    return Err(Error::invalid(
                        "references",
                        format!("object would hold {total} references, limit {}", i.limits.max_references),
                    ));
                }
            }
            let added = references.len();
            let records = references
                .into_iter()
                .enumerate()
                .map(|(n, r)| r.into_record(&format!("references[{n}]")))
                .collect::<Result<Vec<_>>>()?;
            let mut stored = i.store.load(&id)?.object;
            // A model of another engine version (kept on disk, not in memory) goes stale here.
            stored.registration = None;
            stored.references.extend(records);
            i.store.save(&stored, i.engine.model_version())?;
            let total = stored.references.len();
            s.write().reference_count = total;
            Ok((added, total))
        })
        .await;
        if let Ok((added, total)) = &result {
            tracing::debug!(object_id, added, total, "references added");
        }
        result
    }

    /// Registers the object from its stored references and persists the model.
    pub async fn register(&self, object_id: &str, options: RegisterOptions) -> Result<ObjectInfo> {
        self.check_accepting()?;
        let session = self.session(object_id)?;
        let guard = session.op_lock.clone().lock_owned().await;
        {
            let st = session.read();
            if st.deleted {
                return Err(Error::NotFound(format!("object {object_id}")));
            }
            if st.reference_count == 0 {
                return Err(Error::FailedPrecondition(format!(
                    "object {object_id} has no references"
                )));
            }
        }
        let permit = self
            .inner
            .registrations
            .clone()
            .try_acquire_owned()
            .map_err(|_| Error::Overloaded {
                retry_after_ms: 1000,
            })?;
        let cancel = CancelFlag::new();
        let _cancel_on_drop = CancelOnDrop(cancel.clone());
        let i = self.inner.clone();
        let id = object_id.to_owned();
        let s = session.clone();
        let work = blocking(move || {
            let (_guard, _permit) = (guard, permit);
            let mut stored = i.store.load(&id)?.object;
            let references = stored
                .references
                .iter()
                .enumerate()
                .map(|(n, r)| input::decode_record(r, &format!("references[{n}]")))
                .collect::<Result<Vec<_>>>()
                .map_err(|e| Error::Internal(format!("stored reference does not decode: {e}")))?;
            cancel.check("registration")?;
            let (model, report) = i.engine.register(&references, &options, &cancel)?;
            cancel.check("saving the model")?;
            let bytes = postcard::to_stdvec(&model)
                .map_err(|e| Error::Internal(format!("model does not serialize: {e}")))?;
            stored.registration = Some(Registration {
                report,
                model: bytes,
            });
            i.store.save(&stored, i.engine.model_version())?;
            let model_size_bytes = i.engine.model_size_bytes(&model);
            s.write().registered = Some(Registered {
                model: Arc::new(model),
                report,
                model_size_bytes,
            });
            Ok(())
        });
        let limit = self.inner.limits.register_timeout;
        match tokio::time::timeout(limit, work).await {
            Ok(r) => r?,
            Err(_) => {
                return Err(Error::Cancelled(format!(
                    "registration deadline of {} ms passed",
                    limit.as_millis()
                )))
            }
        }
        self.refresh_object_gauges();
        let info = session.info();
        tracing::debug!(object_id, report = ?info.report, "object registered");
        Ok(info)
    }

    /// One object's state.
    pub fn get_object(&self, object_id: &str) -> Result<ObjectInfo> {
        Ok(self.session(object_id)?.info())
    }

    /// Every object, ordered by id.
    pub fn list_objects(&self) -> Vec<ObjectInfo> {
        let sessions: Vec<_> = self
            .inner
            .sessions
            .iter()
            .map(|e| e.value().clone())
            .collect();
        let mut out: Vec<_> = sessions.iter().map(|s| s.info()).collect();
        out.sort_by(|a, b| a.meta.object_id.cmp(&b.meta.object_id));
        out
    }

    /// Deletes the object and its file, durably; estimates already running finish on their copy
    /// of the model.
    pub async fn delete_object(&self, object_id: &str) -> Result<()> {
        self.check_accepting()?;
        let session = self.session(object_id)?;
        let guard = session.op_lock.clone().lock_owned().await;
        let i = self.inner.clone();
        let id = object_id.to_owned();
        let s = session.clone();
        blocking(move || {
            let _guard = guard;
            if s.read().deleted {
                return Err(Error::NotFound(format!("object {id}")));
            }
            match i.store.delete(&id) {
                // A file already gone (removed by hand) still deletes the object.
                Ok(()) | Err(Error::NotFound(_)) => {}
                Err(e) => return Err(e),
            }
            s.write().deleted = true;
            i.sessions.remove_if(&id, |_, v| Arc::ptr_eq(v, &s));
            i.object_count.fetch_sub(1, Ordering::SeqCst);
            Ok(())
        })
        .await?;
        self.refresh_object_gauges();
        tracing::debug!(object_id, "object deleted");
        Ok(())
    }
}
