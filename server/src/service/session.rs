//! One object's in-memory state and the small RAII helpers the service uses around engine work.

use std::sync::{Arc, RwLock, RwLockReadGuard, RwLockWriteGuard};

use prometheus_client::metrics::gauge::Gauge;

use crate::engine::contract::{CancelFlag, RegisterReport};
use crate::store::ObjectMeta;

/// Lifecycle of an object.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjectState {
    /// Collecting references; not usable for estimates yet.
    Collecting,
    /// Has a model.
    Registered,
}

/// What the API reports about an object.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectInfo {
    /// Identity.
    pub meta: ObjectMeta,
    /// Lifecycle state.
    pub state: ObjectState,
    /// References stored for it.
    pub reference_count: usize,
    /// Set once registered.
    pub report: Option<RegisterReport>,
    /// Model memory, bytes (0 before registration).
    pub model_size_bytes: usize,
}

/// A registered model, shared by every estimate running on it.
pub(crate) struct Registered<M> {
    pub model: Arc<M>,
    pub report: RegisterReport,
    pub model_size_bytes: usize,
}

/// Mutable state of one object; locked only for short reads and writes, never across `.await`.
pub(crate) struct SessionState<M> {
    pub meta: ObjectMeta,
    pub reference_count: usize,
    pub registered: Option<Registered<M>>,
    /// Set by delete (and by a failed create) so that operations queued on `op_lock` see it.
    pub deleted: bool,
}

/// One object session.
pub(crate) struct Session<M> {
    /// Serializes mutations of this object (add references, register, delete). The owned guard
    /// travels into the blocking task, so a cancelled request cannot let a second mutation in
    /// while its write is still running.
    pub op_lock: Arc<tokio::sync::Mutex<()>>,
    /// Snapshot read by every request.
    state: RwLock<SessionState<M>>,
}

impl<M> Session<M> {
    pub fn new(state: SessionState<M>) -> Self {
        Self {
            op_lock: Arc::new(tokio::sync::Mutex::new(())),
            state: RwLock::new(state),
        }
    }

    /// Read access; a panic elsewhere never makes the state unreadable.
    pub fn read(&self) -> RwLockReadGuard<'_, SessionState<M>> {
        self.state.read().unwrap_or_else(|p| p.into_inner())
    }

    /// Write access.
    pub fn write(&self) -> RwLockWriteGuard<'_, SessionState<M>> {
        self.state.write().unwrap_or_else(|p| p.into_inner())
    }

    /// The public view.
    pub fn info(&self) -> ObjectInfo {
        let s = self.read();
        ObjectInfo {
            meta: s.meta.clone(),
            state: if s.registered.is_some() {
                ObjectState::Registered
            } else {
                ObjectState::Collecting
            },
            reference_count: s.reference_count,
            report: s.registered.as_ref().map(|r| r.report),
            model_size_bytes: s.registered.as_ref().map_or(0, |r| r.model_size_bytes),
        }
    }
}

/// Sets the flag when dropped: the request future is dropped when the client goes away, and
/// the engine, still running on the blocking pool, then sees the flag and stops.
pub(crate) struct CancelOnDrop(pub CancelFlag);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.cancel();
    }
}

/// Increments a gauge now and decrements it when dropped, so counts rebalance on every path.
pub(crate) struct GaugeGuard(Gauge);

impl GaugeGuard {
    pub fn new(gauge: &Gauge) -> Self {
        gauge.inc();
        Self(gauge.clone())
    }
}

impl Drop for GaugeGuard {
    fn drop(&mut self) {
        self.0.dec();
    }
}
