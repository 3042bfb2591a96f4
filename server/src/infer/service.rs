//! The inference thread: one thread owns the backend and serves commands from a bounded queue.
//!
//! Callers (synchronous geometry/vision code, or async handlers via `spawn_blocking`) hold a
//! cheap, cloneable [`Inference`] handle. A full queue is an immediate, typed
//! [`Error::Overloaded`]; the thread exits once every handle is dropped.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::Instant;

use super::backend::{Backend, Tensor, XfeatOutput};
use crate::{Error, Result};

/// A unit of work for the inference thread, with the caller's span and a reply slot.
enum Command {
    Xfeat {
        input: Tensor,
        span: tracing::Span,
        reply: SyncSender<Result<XfeatOutput>>,
    },
    Embed {
        input: Tensor,
        span: tracing::Span,
        reply: SyncSender<Result<Tensor>>,
    },
}

/// State the thread publishes for every handle: readiness and recent service time.
#[derive(Debug)]
struct Shared {
    /// True from the end of warm-up until the thread exits.
    ready: AtomicBool,
    /// Exponential moving average of one command's service time, in microseconds.
    service_us: AtomicU64,
    /// Queue capacity, for the retry-after estimate.
    capacity: usize,
    /// The backend's own description, for logs and benchmarks.
    description: String,
}

/// A handle to the inference thread: cheap to clone, `Send + Sync`, usable from any thread.
#[derive(Clone)]
pub struct Inference {
    queue: SyncSender<Command>,
    shared: Arc<Shared>,
    /// The learned segmentor's pair model, when the backend has one (ONNX Runtime).
    pair_scorer: Option<Arc<dyn crate::vision::segment::PairScorer>>,
    /// Crops per EfficientNet run in `embed_crops`.
    embed_batch: usize,
}

impl std::fmt::Debug for Inference {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Inference")
            .field("backend", &self.shared.description)
            .field("ready", &self.is_ready())
            .field("queue_capacity", &self.shared.capacity)
            .field("embed_batch", &self.embed_batch)
            .finish()
    }
}

/// A submitted command whose answer has not been collected yet.
pub struct Pending<T> {
    reply: Receiver<Result<T>>,
}

impl<T> Pending<T> {
    /// Blocks until the inference thread answers.
    pub fn wait(self) -> Result<T> {
        self.reply
            .recv()
            .unwrap_or_else(|_| Err(Error::NotReady("inference thread stopped".into())))
    }
}

/// Runs once on the inference thread before it reports ready.
pub type WarmUp<B> = Box<dyn FnOnce(&mut B) -> Result<()> + Send>;

impl Inference {
    /// Starts the thread: `make_backend` builds the backend on it (so the backend need not be
    /// `Send`), `warm_up` runs once, then the handle is returned. Errors from either are returned
    /// here and the thread is gone.
    pub fn spawn<B, F>(make_backend: F, warm_up: WarmUp<B>, queue_capacity: usize) -> Result<Self>
    where
        B: Backend + 'static,
        F: FnOnce() -> Result<B> + Send + 'static,
    {
        if queue_capacity == 0 {
            return Err(Error::invalid("queue_capacity", "must be at least 1"));
        }
        let (queue, commands) = mpsc::sync_channel::<Command>(queue_capacity);
        let (started_tx, started_rx) = mpsc::sync_channel::<Result<Arc<Shared>>>(1);
        std::thread::Builder::new()
            .name("sa6d-infer".into())
            .spawn(move || {
                let started = make_backend().and_then(|mut backend| {
                    let t0 = Instant::now();
                    warm_up(&mut backend)?;
                    let shared = Arc::new(Shared {
                        ready: AtomicBool::new(true),
                        service_us: AtomicU64::new(t0.elapsed().as_micros() as u64),
                        capacity: queue_capacity,
                        description: backend.describe(),
                    });
                    Ok((backend, shared))
                });
                match started {
                    Ok((backend, shared)) => {
                        let _ = started_tx.send(Ok(shared.clone()));
                        // Not ready any more once the loop ends, even by a panic in the backend.
                        let _not_ready_on_exit = NotReadyOnDrop(&shared);
                        serve(backend, commands, &shared);
                        tracing::info!("inference thread stopped");
                    }
                    Err(e) => {
                        let _ = started_tx.send(Err(e));
                    }
                }
            })
            .map_err(|e| Error::Internal(format!("cannot spawn the inference thread: {e}")))?;
        let shared = started_rx
            .recv()
            .map_err(|_| Error::Internal("inference thread died while starting".into()))??;
        tracing::info!(backend = %shared.description, queue_capacity, "inference ready");
        Ok(Self {
            queue,
            shared,
            pair_scorer: None,
            embed_batch: super::config::MAX_EMBED_BATCH,
        })
    }

    /// Adds the learned segmentor's pair model ([`Inference::pair_scorer`]).
    pub fn with_pair_scorer(mut self, scorer: Arc<dyn crate::vision::segment::PairScorer>) -> Self {
        self.pair_scorer = Some(scorer);
        self
    }

    /// The learned segmentor's pair model, when the backend provides one.
    pub fn pair_scorer(&self) -> Option<Arc<dyn crate::vision::segment::PairScorer>> {
        self.pair_scorer.clone()
    }

    /// Sets the crops per EfficientNet run used by `embed_crops` (clamped to 1..=32).
    pub fn with_embed_batch(mut self, batch: usize) -> Self {
        self.embed_batch = batch.clamp(1, super::config::MAX_EMBED_BATCH);
        self
    }

    /// Crops per EfficientNet run used by `embed_crops`.
    pub fn embed_batch(&self) -> usize {
        self.embed_batch
    }

    /// Whether the thread is warmed up and serving.
    pub fn is_ready(&self) -> bool {
        self.shared.ready.load(Ordering::Acquire)
    }

    /// What runs behind this handle (runtime, thread counts).
    pub fn description(&self) -> &str {
        &self.shared.description
    }

    /// Queues an XFeat run on a prepared `[N, 3, H, W]` tensor without waiting for it.
    pub fn submit_xfeat(&self, input: Tensor) -> Result<Pending<XfeatOutput>> {
        let (reply, rx) = mpsc::sync_channel(1);
        let span = tracing::Span::current();
        self.enqueue(Command::Xfeat { input, span, reply })?;
        Ok(Pending { reply: rx })
    }

    /// Queues an EfficientNet run on a prepared `[N, 3, 224, 224]` tensor without waiting.
    pub fn submit_embed(&self, input: Tensor) -> Result<Pending<Tensor>> {
        let (reply, rx) = mpsc::sync_channel(1);
        let span = tracing::Span::current();
        self.enqueue(Command::Embed { input, span, reply })?;
        Ok(Pending { reply: rx })
    }

    /// Runs XFeat on a prepared tensor and waits for the raw heads.
    pub fn run_xfeat(&self, input: Tensor) -> Result<XfeatOutput> {
        self.submit_xfeat(input)?.wait()
    }

    /// Runs EfficientNet on a prepared batch and waits for the raw `[N, 1280]` embeddings.
    pub fn run_embed(&self, input: Tensor) -> Result<Tensor> {
        self.submit_embed(input)?.wait()
    }

    fn enqueue(&self, command: Command) -> Result<()> {
        match self.queue.try_send(command) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(_)) => Err(Error::Overloaded {
                retry_after_ms: self.retry_after_ms(),
            }),
            Err(TrySendError::Disconnected(_)) => {
                Err(Error::NotReady("inference thread stopped".into()))
            }
        }
    }

    /// Time for a full queue to drain at the recent service rate, at least 1 ms.
    fn retry_after_ms(&self) -> u64 {
        let us = self.shared.service_us.load(Ordering::Relaxed);
        (us * self.shared.capacity as u64).div_ceil(1000).max(1)
    }
}

/// Clears the ready flag when dropped.
struct NotReadyOnDrop<'a>(&'a Shared);

impl Drop for NotReadyOnDrop<'_> {
    fn drop(&mut self) {
        self.0.ready.store(false, Ordering::Release);
    }
}

/// The thread's loop; ends when every sender is gone.
fn serve<B: Backend>(mut backend: B, commands: Receiver<Command>, shared: &Shared) {
    while let Ok(command) = commands.recv() {
        let t0 = Instant::now();
        match command {
            Command::Xfeat { input, span, reply } => {
                let _entered = span.enter();
                let out = backend.xfeat(&input);
                tracing::trace!(shape = ?input.shape(), elapsed_us = t0.elapsed().as_micros() as u64, "xfeat");
                // The caller may have given up; nothing to do then.
                let _ = reply.send(out);
            }
            Command::Embed { input, span, reply } => {
                let _entered = span.enter();
                let out = backend.efficientnet(&input);
                tracing::trace!(shape = ?input.shape(), elapsed_us = t0.elapsed().as_micros() as u64, "efficientnet");
                let _ = reply.send(out);
            }
        }
        let us = t0.elapsed().as_micros() as u64;
        let old = shared.service_us.load(Ordering::Relaxed);
        shared
            .service_us
            .store((old * 7 + us).div_ceil(8), Ordering::Relaxed);
    }
}
