//! Prometheus metrics of the service. Every label takes values from a small fixed set (protocol,
//! method, status code, stage name from the engine); object ids never appear.

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::registry::Registry;

/// Labels of request counters and durations.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct RequestLabels {
    /// `grpc` or `http`.
    pub protocol: &'static str,
    /// RPC name, e.g. `Estimate`.
    pub method: &'static str,
    /// Outcome as a gRPC code name, e.g. `OK`, `INVALID_ARGUMENT`.
    pub code: &'static str,
}

/// Labels of duration histograms that do not split by outcome.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct MethodLabels {
    /// `grpc` or `http`.
    pub protocol: &'static str,
    /// RPC name.
    pub method: &'static str,
}

/// Label of per-stage engine timings.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct StageLabels {
    /// Stage name as the engine reports it (static strings, so bounded).
    pub stage: &'static str,
}

/// Label of per-object estimate outcomes.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
pub struct PresenceLabels {
    /// `found` or `not_present`.
    pub status: &'static str,
}

fn duration_histogram() -> Histogram {
    // 1 ms … ~65 s.
    Histogram::new(exponential_buckets(0.001, 2.0, 17))
}

/// All metrics, registered once; cheap to update from any thread.
pub struct Metrics {
    registry: Registry,
    /// Requests by protocol, method and outcome.
    pub requests: Family<RequestLabels, Counter>,
    /// Request wall time by protocol and method, seconds.
    pub request_duration: Family<MethodLabels, Histogram, fn() -> Histogram>,
    /// Engine stage wall time, seconds.
    pub stage_duration: Family<StageLabels, Histogram, fn() -> Histogram>,
    /// Per-object estimate outcomes.
    pub estimates: Family<PresenceLabels, Counter>,
    /// Estimates admitted and waiting for a worker.
    pub queue_depth: Gauge,
    /// Estimates running on the blocking pool.
    pub estimates_in_flight: Gauge,
    /// Objects in the catalogue (all replicas' store).
    pub objects: Gauge,
    /// Decoded models held in this process's cache.
    pub models_cached: Gauge,
    /// Sum of `PoseEngine::model_size_bytes` over cached models.
    pub model_bytes: Gauge,
    /// Estimates whose model was in the cache.
    pub model_cache_hits: Counter,
    /// Estimates whose model had to be read from the store and decoded.
    pub model_cache_misses: Counter,
    /// Models dropped from the cache to stay within its budget.
    pub model_cache_evictions: Counter,
    /// Time to read and decode a model on a cache miss, seconds.
    pub model_cold_load_duration: Histogram,
    /// Stored objects or models skipped because they were damaged.
    pub store_corrupt_files: Counter,
    /// 1 while the service accepts traffic.
    pub ready: Gauge,
}

impl Metrics {
    /// Creates and registers every metric under the `sa6d_` prefix.
    pub fn new() -> Self {
        let mut registry = Registry::with_prefix("sa6d");
        let m = Self {
            requests: Family::default(),
            request_duration: Family::new_with_constructor(duration_histogram),
            stage_duration: Family::new_with_constructor(duration_histogram),
            estimates: Family::default(),
            queue_depth: Gauge::default(),
            estimates_in_flight: Gauge::default(),
            objects: Gauge::default(),
            models_cached: Gauge::default(),
            model_bytes: Gauge::default(),
            model_cache_hits: Counter::default(),
            model_cache_misses: Counter::default(),
            model_cache_evictions: Counter::default(),
            model_cold_load_duration: duration_histogram(),
            store_corrupt_files: Counter::default(),
            ready: Gauge::default(),
            registry: Registry::default(),
        };
        registry.register("requests", "Requests by outcome", m.requests.clone());
        registry.register(
            "request_duration_seconds",
            "Request wall time",
            m.request_duration.clone(),
        );
        registry.register(
            "stage_duration_seconds",
            "Engine stage wall time",
            m.stage_duration.clone(),
        );
        registry.register(
            "estimates",
            "Per-object estimate outcomes",
            m.estimates.clone(),
        );
        registry.register(
            "estimate_queue_depth",
            "Estimates admitted and waiting for a worker",
            m.queue_depth.clone(),
        );
        registry.register(
            "estimates_in_flight",
            "Estimates running on the blocking pool",
            m.estimates_in_flight.clone(),
        );
        registry.register("objects", "Objects in the catalogue", m.objects.clone());
        registry.register(
            "models_cached",
            "Decoded models in this process's cache",
            m.models_cached.clone(),
        );
        registry.register(
            "model_bytes",
            "Approximate memory of cached models",
            m.model_bytes.clone(),
        );
        registry.register(
            "model_cache_hits",
            "Estimates whose model was cached",
            m.model_cache_hits.clone(),
        );
        registry.register(
            "model_cache_misses",
            "Estimates whose model was read from the store",
            m.model_cache_misses.clone(),
        );
        registry.register(
            "model_cache_evictions",
            "Models dropped to stay within the cache budget",
            m.model_cache_evictions.clone(),
        );
        registry.register(
            "model_cold_load_duration_seconds",
            "Time to read and decode a model on a cache miss",
            m.model_cold_load_duration.clone(),
        );
        registry.register(
            "store_corrupt_files",
            "Stored objects or models skipped because they were damaged",
            m.store_corrupt_files.clone(),
        );
        registry.register("ready", "1 while accepting traffic", m.ready.clone());
        Self { registry, ..m }
    }

    /// Counts one finished request and its wall time.
    pub fn record_request(
        &self,
        protocol: &'static str,
        method: &'static str,
        code: &'static str,
        seconds: f64,
    ) {
        self.requests
            .get_or_create(&RequestLabels {
                protocol,
                method,
                code,
            })
            .inc();
        self.request_duration
            .get_or_create(&MethodLabels { protocol, method })
            .observe(seconds);
    }

    /// The text exposition (OpenMetrics, which Prometheus scrapes).
    pub fn encode(&self) -> String {
        let mut out = String::new();
        // Writing into a String cannot fail.
        prometheus_client::encoding::text::encode(&mut out, &self.registry)
            .expect("encoding into a String");
        out
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exposition_names_and_labels() {
        let m = Metrics::new();
        m.record_request("grpc", "Estimate", "OK", 0.02);
        m.stage_duration
            .get_or_create(&StageLabels { stage: "segment" })
            .observe(0.01);
        m.queue_depth.set(3);
        let text = m.encode();
        assert!(text
            .contains("sa6d_requests_total{protocol=\"grpc\",method=\"Estimate\",code=\"OK\"} 1"));
        assert!(
            text.contains("sa6d_stage_duration_seconds_bucket{le=\"0.016\",stage=\"segment\"} 1")
                || text.contains("sa6d_stage_duration_seconds_count{stage=\"segment\"} 1")
        );
        assert!(text.contains("sa6d_estimate_queue_depth 3"));
    }
}
