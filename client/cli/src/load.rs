//! The closed-loop load driver behind `sa6d load`, in the library so the black-box tests run it
//! against a server on loopback: N clients, each sending its next frame when the previous answer
//! arrives, either as unary `Estimate` calls or over one `EstimateStream` per client.
//!
//! A call refused as overloaded (`RESOURCE_EXHAUSTED`) is counted apart from errors, and that
//! client waits the server's hint ([`sa6d_client::retry_delay`]), else a capped exponential
//! backoff, before its next request; a refused stream is reopened after the same wait.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sa6d_client::{pb, Client};
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Code, Status};

/// First wait after a refusal that carries no hint; doubled for each refusal in a row.
const BACKOFF_FIRST: Duration = Duration::from_millis(20);
/// Longest wait after refusals that carry no hint.
const BACKOFF_CAP: Duration = Duration::from_secs(2);
/// Extra random wait, as a share of the base wait, so refused clients do not return together.
const JITTER_SHARE: f64 = 0.25;
/// Largest recorded latency, µs (ten minutes).
const MAX_LATENCY_US: u64 = 600_000_000;

/// What to send, how hard and for how long.
#[derive(Debug, Clone)]
pub struct Plan {
    /// Registered object ids to estimate in every frame.
    pub objects: Vec<String>,
    /// Frames cycled through, one after another.
    pub frames: Arc<Vec<pb::Frame>>,
    /// Concurrent clients (or streams).
    pub concurrency: usize,
    /// How long to keep sending; the answers in flight at the end are waited for.
    pub duration: Duration,
    /// One `EstimateStream` per client instead of unary `Estimate` calls.
    pub stream: bool,
}

impl Plan {
    /// The request carrying frame number `i` (cycling).
    fn request(&self, i: usize) -> pb::EstimateRequest {
        pb::EstimateRequest {
            object_ids: self.objects.clone(),
            frame: Some(self.frames[i % self.frames.len()].clone()),
            ..Default::default()
        }
    }
}

/// Running totals over all clients, for a progress display while the load runs.
#[derive(Debug, Default)]
pub struct Progress {
    /// Answered calls (frames, with `--stream`).
    pub served: AtomicU64,
    /// Calls refused as overloaded.
    pub refused: AtomicU64,
    /// Calls that failed otherwise.
    pub failed: AtomicU64,
}

/// What one client saw.
struct Tally {
    /// Client-side latency of served calls only, µs.
    latency_us: Histogram<u64>,
    refused: u64,
    /// Time spent waiting after refusals.
    refused_wait: Duration,
    errors: BTreeMap<String, u64>,
    answers: BTreeMap<String, u64>,
}

impl Tally {
    fn new() -> Self {
        Self {
            latency_us: latency_histogram(),
            refused: 0,
            refused_wait: Duration::ZERO,
            errors: BTreeMap::new(),
            answers: BTreeMap::new(),
        }
    }

    /// Records an answered call that took `latency`.
    fn served(&mut self, latency: Duration, response: &pb::EstimateResponse, progress: &Progress) {
        self.latency_us
            .saturating_record(latency.as_micros() as u64);
        for e in &response.estimates {
            *self.answers.entry(answer_label(e)).or_default() += 1;
        }
        progress.served.fetch_add(1, Ordering::Relaxed);
    }

    /// Records a failed call; returns how long this client waits before its next request.
    fn failed(&mut self, status: &Status, backoff: &mut Backoff, progress: &Progress) -> Duration {
        if status.code() == Code::ResourceExhausted {
            self.refused += 1;
            progress.refused.fetch_add(1, Ordering::Relaxed);
            let wait = backoff.after_refusal(status);
            self.refused_wait += wait;
            wait
        } else {
            *self
                .errors
                .entry(format!("{:?}", status.code()))
                .or_default() += 1;
            progress.failed.fetch_add(1, Ordering::Relaxed);
            Duration::ZERO
        }
    }
}

/// The label an answer is counted under in the report: its presence (`FOUND`, `NOT_PRESENT`),
/// and after a slash how a stream reached it when it says so (`FOUND/TRACKING`,
/// `NOT_PRESENT/LOST`). The one place to add more of the answer to the breakdown.
pub fn answer_label(estimate: &pb::ObjectEstimate) -> String {
    let presence = pb::Presence::try_from(estimate.status).unwrap_or_default();
    let presence = presence.as_str_name().trim_start_matches("PRESENCE_");
    match pb::TrackState::try_from(estimate.track).unwrap_or_default() {
        pb::TrackState::Unspecified => presence.to_string(),
        track => format!(
            "{presence}/{}",
            track.as_str_name().trim_start_matches("TRACK_STATE_")
        ),
    }
}

/// The wait after each refusal: the server's hint, else an exponential step from
/// [`BACKOFF_FIRST`] capped at [`BACKOFF_CAP`]; either plus up to [`JITTER_SHARE`] more.
struct Backoff {
    refusals_in_a_row: u32,
    rng: ChaCha8Rng,
}

impl Backoff {
    /// A backoff whose jitter is seeded by the client's index (runs repeat).
    fn new(seed: u64) -> Self {
        Self {
            refusals_in_a_row: 0,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    fn after_refusal(&mut self, status: &Status) -> Duration {
        self.refusals_in_a_row = self.refusals_in_a_row.saturating_add(1);
        let base = sa6d_client::retry_delay(status).unwrap_or_else(|| {
            let doublings = (self.refusals_in_a_row - 1).min(16);
            (BACKOFF_FIRST * 2u32.pow(doublings)).min(BACKOFF_CAP)
        });
        base.mul_f64(1.0 + self.rng.gen_range(0.0..JITTER_SHARE))
    }

    /// An answer came: the next refusal starts from the first step again.
    fn reset(&mut self) {
        self.refusals_in_a_row = 0;
    }
}

fn latency_histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, MAX_LATENCY_US, 3).expect("static bounds")
}

/// Sleeps `wait`, but not past `until`.
async fn sleep_before(wait: Duration, until: Instant) {
    let now = Instant::now();
    if !wait.is_zero() && now < until {
        tokio::time::sleep(wait.min(until - now)).await;
    }
}

/// One client: its connection, its counts and where it is in the frames.
struct Worker {
    client: Client,
    plan: Arc<Plan>,
    until: Instant,
    progress: Arc<Progress>,
    tally: Tally,
    backoff: Backoff,
    next_frame: usize,
}

impl Worker {
    /// Client number `index` starts at frame `index` and seeds its jitter with it.
    fn new(
        client: Client,
        plan: Arc<Plan>,
        index: usize,
        until: Instant,
        p: Arc<Progress>,
    ) -> Self {
        Self {
            client,
            plan,
            until,
            progress: p,
            tally: Tally::new(),
            backoff: Backoff::new(index as u64),
            next_frame: index,
        }
    }

    /// The next request, moving on through the frames.
    fn next_request(&mut self) -> pb::EstimateRequest {
        self.next_frame += 1;
        self.plan.request(self.next_frame - 1)
    }

    fn answered(&mut self, latency: Duration, response: &pb::EstimateResponse) {
        self.tally.served(latency, response, &self.progress);
        self.backoff.reset();
    }

    /// Counts the failure and waits as long as it asks (not past the end of the run).
    async fn failed(&mut self, status: &Status) {
        let wait = self.tally.failed(status, &mut self.backoff, &self.progress);
        sleep_before(wait, self.until).await;
    }

    /// Unary `Estimate` calls back to back until the end of the run.
    async fn run_unary(mut self) -> Tally {
        while Instant::now() < self.until {
            let request = self.next_request();
            let t0 = Instant::now();
            match self.client.estimate_with(request).await {
                Ok(r) => self.answered(t0.elapsed(), &r),
                Err(s) => self.failed(&s).await,
            }
        }
        self.tally
    }

    /// One `EstimateStream` kept open until the end of the run, reopened after a refusal or an
    /// error (the server closes a stream after answering a frame with an error).
    async fn run_stream(mut self) -> Tally {
        while Instant::now() < self.until {
            if let Err(s) = self.one_stream().await {
                self.failed(&s).await;
            }
        }
        self.tally
    }

    /// Runs one stream until the end of the run, one frame in flight at a time.
    async fn one_stream(&mut self) -> Result<(), Status> {
        let (tx, rx) = tokio::sync::mpsc::channel(1);
        let mut answers = self
            .client
            .raw()
            .estimate_stream(ReceiverStream::new(rx))
            .await?
            .into_inner();
        while Instant::now() < self.until {
            let t0 = Instant::now();
            tx.send(self.next_request())
                .await
                .map_err(|_| Status::cancelled("request stream closed"))?;
            let answer = answers
                .message()
                .await?
                .ok_or_else(|| Status::unavailable("the server ended the stream"))?;
            self.answered(t0.elapsed(), &answer);
        }
        Ok(())
    }
}

/// What a load run measured, merged over its clients.
#[derive(Debug)]
pub struct Report {
    /// The plan's mode, for the printed header.
    pub stream: bool,
    /// Concurrent clients (or streams).
    pub concurrency: usize,
    /// From the first request to the last answer.
    pub elapsed: Duration,
    /// Client-side latency of served calls (frames with `--stream`), µs.
    pub latency_us: Histogram<u64>,
    /// Served calls (frames) per client, in client order.
    pub served_per_client: Vec<u64>,
    /// Calls (or streams) refused as overloaded.
    pub refused: u64,
    /// Total time clients waited after refusals.
    pub refused_wait: Duration,
    /// Other failures by gRPC code.
    pub errors: BTreeMap<String, u64>,
    /// Answers per object by [`answer_label`].
    pub answers: BTreeMap<String, u64>,
}

impl Report {
    /// Served calls (frames) over all clients.
    pub fn served(&self) -> u64 {
        self.latency_us.len()
    }

    /// Failures other than refusals.
    pub fn error_count(&self) -> u64 {
        self.errors.values().sum()
    }

    /// Every attempt: served, refused and failed.
    pub fn attempts(&self) -> u64 {
        self.served() + self.refused + self.error_count()
    }

    /// Refused attempts over all attempts (0 when nothing was sent).
    pub fn refused_share(&self) -> f64 {
        self.refused as f64 / self.attempts().max(1) as f64
    }

    /// Served calls (frames) per second over all clients.
    pub fn rate(&self) -> f64 {
        self.served() as f64 / self.elapsed.as_secs_f64().max(1e-9)
    }

    /// Latency quantile `q` of served calls, ms.
    pub fn latency_ms(&self, q: f64) -> f64 {
        self.latency_us.value_at_quantile(q) as f64 / 1000.0
    }

    /// The report for people, ending with the machine-readable line ([`Report::summary_line`]).
    pub fn lines(&self) -> Vec<String> {
        let mode = if self.stream { "stream" } else { "unary" };
        let what = if self.stream { "frames" } else { "requests" };
        let mut out = vec![format!(
            "mode={mode} concurrency={} duration_s={:.1}",
            self.concurrency,
            self.elapsed.as_secs_f64()
        )];
        out.push(format!(
            "{what} ok={} refused={} ({:.1}% of {} attempts, {:.1} s waited) errors={}",
            self.served(),
            self.refused,
            100.0 * self.refused_share(),
            self.attempts(),
            self.refused_wait.as_secs_f64(),
            self.error_count()
        ));
        for (code, n) in &self.errors {
            out.push(format!("  error {code}: {n}"));
        }
        let answers: Vec<String> = self
            .answers
            .iter()
            .map(|(k, n)| format!("{k}={n}"))
            .collect();
        out.push(format!("answers {}", answers.join(" ")));
        out.push(format!(
            "latency_ms p50={:.1} p90={:.1} p99={:.1} max={:.1} mean={:.1}",
            self.latency_ms(0.5),
            self.latency_ms(0.9),
            self.latency_ms(0.99),
            self.latency_us.max() as f64 / 1000.0,
            self.latency_us.mean() / 1000.0
        ));
        if self.stream {
            let secs = self.elapsed.as_secs_f64().max(1e-9);
            let fps: Vec<String> = self
                .served_per_client
                .iter()
                .map(|n| format!("{:.2}", *n as f64 / secs))
                .collect();
            out.push(format!("fps per stream: {}", fps.join(" ")));
        }
        out.push(self.summary_line());
        out
    }

    /// The last line, for scripts: `throughput=<x>/s p50=<ms>ms p99=<ms>ms errors=<n>
    /// refused=<share>`; with `--stream` `fps=<total>/s per_stream=<x>/s` in front of `p50`.
    pub fn summary_line(&self) -> String {
        let rate = if self.stream {
            format!(
                "fps={:.2}/s per_stream={:.2}/s",
                self.rate(),
                self.rate() / self.concurrency.max(1) as f64
            )
        } else {
            format!("throughput={:.2}/s", self.rate())
        };
        format!(
            "{rate} p50={:.1}ms p99={:.1}ms errors={} refused={:.3}",
            self.latency_ms(0.5),
            self.latency_ms(0.99),
            self.error_count(),
            self.refused_share()
        )
    }
}

/// Runs the plan against `client`'s server; `progress` counts as it goes.
pub async fn run(client: &Client, plan: Plan, progress: Arc<Progress>) -> anyhow::Result<Report> {
    let plan = Arc::new(plan);
    let concurrency = plan.concurrency.max(1);
    let started = Instant::now();
    let until = started + plan.duration;
    let mut tasks = Vec::with_capacity(concurrency);
    for index in 0..concurrency {
        let stream = plan.stream;
        let worker = Worker::new(client.clone(), plan.clone(), index, until, progress.clone());
        tasks.push(tokio::spawn(async move {
            if stream {
                worker.run_stream().await
            } else {
                worker.run_unary().await
            }
        }));
    }
    let mut report = Report {
        stream: plan.stream,
        concurrency,
        elapsed: Duration::ZERO,
        latency_us: latency_histogram(),
        served_per_client: Vec::with_capacity(concurrency),
        refused: 0,
        refused_wait: Duration::ZERO,
        errors: BTreeMap::new(),
        answers: BTreeMap::new(),
    };
    for task in tasks {
        let tally = task.await?;
        report.latency_us.add(&tally.latency_us)?;
        report.served_per_client.push(tally.latency_us.len());
        report.refused += tally.refused;
        report.refused_wait += tally.refused_wait;
        merge(&mut report.errors, tally.errors);
        merge(&mut report.answers, tally.answers);
    }
    report.elapsed = started.elapsed();
    Ok(report)
}

fn merge(into: &mut BTreeMap<String, u64>, from: BTreeMap<String, u64>) {
    for (k, n) in from {
        *into.entry(k).or_default() += n;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_follows_the_hint_else_doubles_to_the_cap() {
        let mut b = Backoff::new(1);
        let hinted = <Status as tonic_types::StatusExt>::with_error_details(
            Code::ResourceExhausted,
            "overloaded",
            tonic_types::ErrorDetails::with_retry_info(Some(Duration::from_millis(300))),
        );
        for _ in 0..5 {
            let w = b.after_refusal(&hinted);
            assert!(
                w >= Duration::from_millis(300) && w < Duration::from_millis(376),
                "{w:?}"
            );
        }
        let mut b = Backoff::new(1);
        let bare = Status::resource_exhausted("overloaded");
        let waits: Vec<Duration> = (0..12).map(|_| b.after_refusal(&bare)).collect();
        assert!(waits[0] >= BACKOFF_FIRST && waits[0] < BACKOFF_FIRST * 2);
        assert!(waits[1] >= BACKOFF_FIRST * 2);
        assert!(waits[11] >= BACKOFF_CAP && waits[11] <= BACKOFF_CAP.mul_f64(1.0 + JITTER_SHARE));
        b.reset();
        assert!(b.after_refusal(&bare) < BACKOFF_FIRST * 2);
    }

    #[test]
    fn answers_are_labelled_by_presence_and_track() {
        let label = |status: pb::Presence, track: pb::TrackState| {
            answer_label(&pb::ObjectEstimate {
                status: status as i32,
                track: track as i32,
                ..Default::default()
            })
        };
        use pb::{Presence as P, TrackState as T};
        assert_eq!(label(P::NotPresent, T::Unspecified), "NOT_PRESENT");
        assert_eq!(label(P::Found, T::Unspecified), "FOUND");
        assert_eq!(label(P::Found, T::Tracking), "FOUND/TRACKING");
        assert_eq!(label(P::Found, T::Redetected), "FOUND/REDETECTED");
        assert_eq!(label(P::NotPresent, T::Lost), "NOT_PRESENT/LOST");
        // An unknown track value reads as unspecified (prost's default).
        let e = pb::ObjectEstimate {
            status: P::Found as i32,
            track: 42,
            ..Default::default()
        };
        assert_eq!(answer_label(&e), "FOUND");
    }
}
