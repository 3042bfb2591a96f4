//! Boots both servers over one service core and shuts them down gracefully.
//!
//! `run` is what `sa6d-server` calls; `start` gives tests (and embedders) the bound addresses and
//! a handle to stop it, with any listen address (port 0 included).

use std::net::SocketAddr;
use std::time::Duration;

use anyhow::Context;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tonic::service::interceptor::InterceptedService;
use tonic_health::ServingStatus;

use crate::api::auth::ApiKey;
use crate::api::grpc::{auth_interceptor, GrpcApi};
use crate::api::http;
use crate::config::Config;
use crate::engine::contract::PoseEngine;
use crate::service::Service;
use crate::store;

/// Name under which gRPC health reports the pose service.
const SERVICE_NAME: &str = "sa6d.v1.PoseService";

/// A running server.
pub struct ServerHandle<E: PoseEngine> {
    /// Where gRPC listens.
    pub grpc_addr: SocketAddr,
    /// Where HTTP/JSON listens.
    pub http_addr: SocketAddr,
    /// The core, for in-process inspection.
    pub service: Service<E>,
    stop: Option<oneshot::Sender<()>>,
    task: JoinHandle<anyhow::Result<()>>,
}

impl<E: PoseEngine> ServerHandle<E> {
    /// Graceful shutdown: readiness off, both servers drain, in-flight writes finish.
    pub async fn shutdown(mut self) -> anyhow::Result<()> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        self.task.await.context("server task")?
    }

    /// Waits until the server stops by itself (it only does on error).
    pub async fn wait(self) -> anyhow::Result<()> {
        self.task.await.context("server task")?
    }
}

/// Runs until SIGINT or SIGTERM, then shuts down gracefully.
pub async fn run<E: PoseEngine>(config: Config, engine: E) -> anyhow::Result<()> {
    let mut handle = start(config, engine).await?;
    let stop = handle.stop.take();
    tokio::select! {
        _ = shutdown_signal() => {
            tracing::info!("shutdown signal received");
            if let Some(stop) = stop {
                let _ = stop.send(());
            }
            handle.task.await.context("server task")?
        }
        r = &mut handle.task => r.context("server task")?,
    }
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
}

/// Loads the store, binds both listeners and starts serving.
pub async fn start<E: PoseEngine>(config: Config, engine: E) -> anyhow::Result<ServerHandle<E>> {
    // ring builds with a plain C compiler (aws-lc needs cmake); its lack of post-quantum key
    // exchange is why rustls deprecates it. Ignore "already installed" (second start in a process).
    #[allow(deprecated)]
    let _ = rustls::crypto::ring::default_provider().install_default();
    let limits = config.limits();
    let spec = config.store_spec()?;
    let store = store::open(&spec).await.context("opening the store")?;
    tracing::info!(store = store.kind(), "store open");
    let service = Service::new(engine, store, limits);

    let grpc_listener = tokio::net::TcpListener::bind(config.grpc_addr)
        .await
        .with_context(|| format!("binding gRPC to {}", config.grpc_addr))?;
    let grpc_addr = grpc_listener.local_addr()?;
    let http_listener = std::net::TcpListener::bind(config.http_addr)
        .with_context(|| format!("binding HTTP to {}", config.http_addr))?;
    let http_addr = http_listener.local_addr()?;
    let tls = match (&config.tls_cert, &config.tls_key) {
        (Some(c), Some(k)) => Some((
            std::fs::read(c).with_context(|| format!("reading {}", c.display()))?,
            std::fs::read(k).with_context(|| format!("reading {}", k.display()))?,
        )),
        _ => None,
    };
    let key = ApiKey::new(config.api_key.as_deref());
    let max_message = config.max_message_bytes();
    let drain = Duration::from_secs(config.drain_timeout_s);

    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter
        .set_service_status(SERVICE_NAME, ServingStatus::Serving)
        .await;
    health_reporter
        .set_service_status("", ServingStatus::Serving)
        .await;
    // Both reflection versions: many tools still ask `v1alpha` only.
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(sa6d_proto::FILE_DESCRIPTOR_SET)
        .build_v1()
        .context("building reflection")?;
    let reflection_v1alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(sa6d_proto::FILE_DESCRIPTOR_SET)
        .build_v1alpha()
        .context("building reflection (v1alpha)")?;
    let pose =
        sa6d_proto::v1::pose_service_server::PoseServiceServer::new(GrpcApi::new(service.clone()))
            .max_decoding_message_size(max_message)
            .max_encoding_message_size(max_message);
    let mut grpc_builder = tonic::transport::Server::builder();
    if let Some((cert, k)) = &tls {
        let identity = tonic::transport::Identity::from_pem(cert, k);
        grpc_builder = grpc_builder
            .tls_config(tonic::transport::ServerTlsConfig::new().identity(identity))
            .context("gRPC TLS configuration")?;
    }
    let (grpc_stop_tx, grpc_stop_rx) = oneshot::channel::<()>();
    let grpc_server = grpc_builder
        .add_service(health_service)
        .add_service(InterceptedService::new(
            reflection,
            auth_interceptor(key.clone()),
        ))
        .add_service(InterceptedService::new(
            reflection_v1alpha,
            auth_interceptor(key.clone()),
        ))
        .add_service(InterceptedService::new(pose, auth_interceptor(key.clone())))
        .serve_with_incoming_shutdown(
            // No Nagle: small HTTP/2 frames must not wait for delayed ACKs.
            tonic::transport::server::TcpIncoming::from(grpc_listener).with_nodelay(Some(true)),
            async {
                let _ = grpc_stop_rx.await;
            },
        );

    let app = http::router(service.clone(), key.clone(), max_message);
    let http_handle = axum_server::Handle::new();
    let http_server: std::pin::Pin<
        Box<dyn std::future::Future<Output = std::io::Result<()>> + Send>,
    > = match &tls {
        Some((cert, k)) => {
            let rustls = axum_server::tls_rustls::RustlsConfig::from_pem(cert.clone(), k.clone())
                .await
                .context("HTTP TLS configuration")?;
            Box::pin(
                axum_server::from_tcp_rustls(http_listener, rustls)?
                    .handle(http_handle.clone())
                    .serve(app.into_make_service()),
            )
        }
        None => Box::pin(
            axum_server::from_tcp(http_listener)?
                .handle(http_handle.clone())
                .serve(app.into_make_service()),
        ),
    };

    service.mark_ready();
    tracing::info!(%grpc_addr, %http_addr, tls = tls.is_some(), api_key = key.is_required(),
        max_concurrent_estimates = config.max_concurrent_estimates, "sa6d-server listening");

    let (stop_tx, stop_rx) = oneshot::channel::<()>();
    let watcher = tokio::spawn(follow_readiness(service.clone(), health_reporter.clone()));
    let core = service.clone();
    let task = tokio::spawn(async move {
        let mut grpc = tokio::spawn(grpc_server);
        let mut http = tokio::spawn(http_server);
        // Which server (if any) stopped by itself; a finished JoinHandle must not be polled again.
        let (mut grpc_done, mut http_done) = (false, false);
        let stopped_early = tokio::select! {
            _ = stop_rx => None,
            r = &mut grpc => {
                grpc_done = true;
                Some(format!("gRPC server stopped: {r:?}"))
            }
            r = &mut http => {
                http_done = true;
                Some(format!("HTTP server stopped: {r:?}"))
            }
        };
        // Readiness off first, so balancers stop sending before the listeners close.
        watcher.abort();
        core.stop_accepting();
        health_reporter
            .set_service_status(SERVICE_NAME, ServingStatus::NotServing)
            .await;
        health_reporter
            .set_service_status("", ServingStatus::NotServing)
            .await;
        let _ = grpc_stop_tx.send(());
        http_handle.graceful_shutdown(Some(drain));
        if !grpc_done && tokio::time::timeout(drain, &mut grpc).await.is_err() {
            grpc.abort();
        }
        if !http_done && tokio::time::timeout(drain, &mut http).await.is_err() {
            http.abort();
        }
        let flushed = core.drain(drain).await;
        tracing::info!(flushed, "sa6d-server stopped; store flushed");
        match stopped_early {
            Some(why) => anyhow::bail!(why),
            None => Ok(()),
        }
    });
    Ok(ServerHandle {
        grpc_addr,
        http_addr,
        service,
        stop: Some(stop_tx),
        task,
    })
}

/// How often gRPC health and the `sa6d_ready` gauge re-read the engine's readiness.
const READINESS_POLL: Duration = Duration::from_millis(500);

/// Keeps gRPC health and the readiness gauge in step with the engine (the inference thread can
/// die after start-up); `/ready` asks the service directly.
async fn follow_readiness<E: PoseEngine>(
    service: Service<E>,
    reporter: tonic_health::server::HealthReporter,
) {
    let mut serving = true;
    loop {
        tokio::time::sleep(READINESS_POLL).await;
        let ready = service.readiness();
        service.mark_ready();
        if ready.is_ok() != serving {
            serving = ready.is_ok();
            let status = if serving {
                ServingStatus::Serving
            } else {
                tracing::error!(reason = %ready.unwrap_err(), "not ready");
                ServingStatus::NotServing
            };
            reporter.set_service_status(SERVICE_NAME, status).await;
            reporter.set_service_status("", status).await;
        }
    }
}
