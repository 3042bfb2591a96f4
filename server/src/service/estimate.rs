//! The query path: admission, queueing, deadline and cancellation around `PoseEngine::estimate`.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::guards::{CancelOnDrop, GaugeGuard};
use super::metrics::{PresenceLabels, StageLabels};
use super::{blocking, validate_object_id, FrameInput, Service};
use crate::engine::contract::{CancelFlag, Estimate, EstimateOptions, PoseEngine, Presence};
use crate::error::{Error, Result};

/// One object's answer, with the model version that gave it.
#[derive(Debug, Clone)]
pub struct ObjectAnswer {
    /// The object asked for.
    pub object_id: String,
    /// `model_version` of the model used.
    pub model_version: u64,
    /// What the engine found.
    pub estimate: Estimate,
}

impl<E: PoseEngine> Service<E> {
    /// Estimates every named object in one frame, in request order. `options` has one entry per
    /// object. `deadline` bounds queueing and work together.
    pub async fn estimate(
        &self,
        object_ids: Vec<String>,
        frame: FrameInput,
        options: Vec<EstimateOptions>,
        deadline: Duration,
    ) -> Result<Vec<ObjectAnswer>> {
        self.check_accepting()?;
        let i = &self.inner;
        if object_ids.is_empty() {
            return Err(Error::invalid("object_ids", "name at least one object"));
        }
        if object_ids.len() > i.limits.max_objects_per_estimate {
            return Err(Error::invalid(
                "object_ids",
                format!(
                    "{} objects named, limit {}",
                    object_ids.len(),
                    i.limits.max_objects_per_estimate
                ),
            ));
        }
        if options.len() != object_ids.len() {
            return Err(Error::Internal("one option set per object expected".into()));
        }
        for id in &object_ids {
            validate_object_id("object_ids", id)?;
        }
        let slot = i
            .admission
            .clone()
            .try_acquire_owned()
            .map_err(|_| Error::Overloaded {
                retry_after_ms: self.retry_after_ms(),
            })?;
        let queued = GaugeGuard::new(&i.metrics.queue_depth);
        let cancel = CancelFlag::new();
        let _cancel_on_drop = CancelOnDrop(cancel.clone());
        let started = Instant::now();
        let inner = i.clone();
        let service = self.clone();
        let work = async move {
            let mut targets = Vec::with_capacity(object_ids.len());
            for id in object_ids {
                let (model, model_version) = service.model_for(&id).await?;
                targets.push((id, model, model_version));
            }
            let worker = inner
                .workers
                .clone()
                .acquire_owned()
                .await
                .map_err(|_| Error::NotReady("shutting down".into()))?;
            drop(queued);
            let in_flight = GaugeGuard::new(&inner.metrics.estimates_in_flight);
            let engine_side = inner.clone();
            blocking(move || {
                let (_slot, _worker, _in_flight) = (slot, worker, in_flight);
                cancel.check("decoding")?;
                let frame = frame.decode("frame")?;
                cancel.check("estimation")?;
                let models: Vec<&E::Model> = targets.iter().map(|(_, m, _)| m.as_ref()).collect();
                let estimates = engine_side
                    .engine
                    .estimate_many(&models, &frame, &options, &cancel)?;
                if estimates.len() != targets.len() {
                    return Err(Error::Internal("one answer per object expected".into()));
                }
                Ok(targets
                    .into_iter()
                    .zip(estimates)
                    .map(|((object_id, _, model_version), estimate)| ObjectAnswer {
                        object_id,
                        model_version,
                        estimate,
                    })
                    .collect::<Vec<_>>())
            })
            .await
        };
        let out = match tokio::time::timeout(deadline, work).await {
            Ok(r) => r?,
            Err(_) => {
                return Err(Error::Cancelled(format!(
                    "deadline of {} ms passed",
                    deadline.as_millis()
                )))
            }
        };
        self.record_estimates(&out, started.elapsed());
        Ok(out)
    }

    /// The object's current model: from the cache, or read from the store and decoded (a cold
    /// load, timed in `/metrics`).
    async fn model_for(&self, object_id: &str) -> Result<(Arc<E::Model>, u64)> {
        let i = &self.inner;
        if let Some(hit) = i.models.get(object_id) {
            i.metrics.model_cache_hits.inc();
            return Ok(hit);
        }
        i.metrics.model_cache_misses.inc();
        let started = Instant::now();
        let epoch = i.models.epoch();
        let stored = i.store.load_model(object_id).await?;
        let current = i.engine.model_version();
        let stored = match stored {
            Some(m) if m.engine_model_version == current => m,
            Some(m) => {
                return Err(Error::FailedPrecondition(format!(
                    "object {object_id} was registered by engine model version {}, this server \
                     runs {current}: register it again",
                    m.engine_model_version
                )))
            }
            None => {
                return Err(Error::FailedPrecondition(format!(
                    "object {object_id} is not registered"
                )))
            }
        };
        let model_version = stored.model_version;
        let engine_side = i.clone();
        let id = object_id.to_owned();
        let (model, bytes) = blocking(move || {
            let model = postcard::from_bytes::<E::Model>(&stored.bytes).map_err(|e| {
                engine_side.metrics.store_corrupt_files.inc();
                Error::Internal(format!(
                    "stored model of object {id} does not decode ({e}); register it again"
                ))
            })?;
            let bytes = engine_side.engine.model_size_bytes(&model);
            Ok((Arc::new(model), bytes))
        })
        .await?;
        self.cache_model(object_id, model.clone(), model_version, bytes, epoch);
        i.metrics
            .model_cold_load_duration
            .observe(started.elapsed().as_secs_f64());
        Ok((model, model_version))
    }

    fn record_estimates(&self, out: &[ObjectAnswer], elapsed: Duration) {
        let m = &self.inner.metrics;
        for e in out.iter().map(|a| &a.estimate) {
            let status = match e.status {
                Presence::Found => "found",
                Presence::NotPresent => "not_present",
            };
            m.estimates.get_or_create(&PresenceLabels { status }).inc();
            for t in &e.stage_timings {
                m.stage_duration
                    .get_or_create(&StageLabels { stage: t.stage })
                    .observe(t.ms / 1000.0);
            }
        }
        let us = elapsed.as_micros() as u64;
        let old = self.inner.estimate_ewma_us.load(Ordering::Relaxed);
        self.inner
            .estimate_ewma_us
            .store((old * 7 + us) / 8, Ordering::Relaxed);
    }

    /// Retry hint under overload: roughly the time for the queue ahead to clear.
    fn retry_after_ms(&self) -> u64 {
        let i = &self.inner;
        let per_estimate_ms = i.estimate_ewma_us.load(Ordering::Relaxed) / 1000;
        let waves =
            (i.limits.max_queued_estimates / i.limits.max_concurrent_estimates.max(1)) as u64 + 1;
        (per_estimate_ms * waves).clamp(10, 10_000)
    }
}
