//! Small RAII helpers the service uses around engine work.

use prometheus_client::metrics::gauge::Gauge;

use crate::engine::contract::CancelFlag;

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
