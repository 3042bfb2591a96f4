//! Typed client of the sa6d service (gRPC): what another Rust program needs to call the API.
//!
//! [`Client`] wraps the generated `PoseServiceClient` with the API key, TLS and deadlines. It
//! depends only on the wire contract (`sa6d-proto`) and tonic, not on the engine.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
pub use sa6d_proto::v1 as pb;
use tonic::metadata::MetadataValue;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic::{Request, Status};

/// How to reach a server.
#[derive(Debug, Clone)]
pub struct ConnectOptions {
    /// `http://host:port` or `https://host:port` of the gRPC listener.
    pub url: String,
    /// Sent as `authorization: Bearer <key>` when set.
    pub api_key: Option<String>,
    /// PEM CA certificate to trust for `https` (e.g. a self-signed server certificate).
    pub ca_cert: Option<PathBuf>,
    /// Deadline of every call (sent as `grpc-timeout`).
    pub timeout: Option<Duration>,
}

impl ConnectOptions {
    /// Plain options for `url`.
    pub fn new(url: impl Into<String>) -> Self {
        Self {
            url: url.into(),
            api_key: None,
            ca_cert: None,
            timeout: None,
        }
    }
}

/// Adds the bearer key to every call.
#[derive(Clone)]
pub struct Auth(Option<MetadataValue<tonic::metadata::Ascii>>);

impl tonic::service::Interceptor for Auth {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

/// The generated client with the interceptor in front.
pub type Raw = pb::pose_service_client::PoseServiceClient<InterceptedService<Channel, Auth>>;

/// A connected client; cheap to clone (one HTTP/2 connection, multiplexed).
#[derive(Clone)]
pub struct Client {
    raw: Raw,
}

impl Client {
    /// Connects (lazily verifying TLS) to the server's gRPC listener.
    pub async fn connect(opts: ConnectOptions) -> anyhow::Result<Self> {
        let mut endpoint = Endpoint::from_shared(opts.url.clone())
            .with_context(|| format!("bad server URL {}", opts.url))?;
        if let Some(t) = opts.timeout {
            endpoint = endpoint.timeout(t);
        }
        if opts.url.starts_with("https://") {
            let mut tls = ClientTlsConfig::new();
            if let Some(ca) = &opts.ca_cert {
                let pem = std::fs::read(ca).with_context(|| format!("reading {}", ca.display()))?;
                tls = tls.ca_certificate(Certificate::from_pem(pem));
            }
            endpoint = endpoint.tls_config(tls)?;
        }
        let channel = endpoint
            .connect()
            .await
            .with_context(|| format!("connecting to {}", opts.url))?;
        let key = match opts.api_key.as_deref().filter(|k| !k.is_empty()) {
            Some(k) => Some(
                format!("Bearer {k}")
                    .parse()
                    .context("API key is not valid header text")?,
            ),
            None => None,
        };
        let raw = pb::pose_service_client::PoseServiceClient::with_interceptor(channel, Auth(key))
            .max_decoding_message_size(256 * 1024 * 1024)
            .max_encoding_message_size(256 * 1024 * 1024);
        Ok(Self { raw })
    }

    /// The generated client, for calls this wrapper does not cover.
    pub fn raw(&mut self) -> &mut Raw {
        &mut self.raw
    }

    /// Creates an empty object.
    pub async fn create_object(
        &mut self,
        object_id: &str,
        display_name: &str,
    ) -> Result<pb::Object, Status> {
        let req = pb::CreateObjectRequest {
            object_id: object_id.into(),
            display_name: display_name.into(),
            labels: Default::default(),
        };
        Ok(self.raw.create_object(req).await?.into_inner())
    }

    /// Changes an object's display name and/or labels (see `UpdateObjectRequest`).
    pub async fn update_object(
        &mut self,
        request: pb::UpdateObjectRequest,
    ) -> Result<pb::Object, Status> {
        Ok(self.raw.update_object(request).await?.into_inner())
    }

    /// Streams references to an object (all or nothing on the server).
    pub async fn add_references(
        &mut self,
        object_id: &str,
        references: Vec<pb::ReferenceFrame>,
    ) -> Result<pb::AddReferencesResponse, Status> {
        let id = object_id.to_owned();
        let stream =
            tokio_stream::iter(
                references
                    .into_iter()
                    .map(move |r| pb::AddReferencesRequest {
                        object_id: id.clone(),
                        reference: Some(r),
                    }),
            );
        Ok(self.raw.add_references(stream).await?.into_inner())
    }

    /// Registers the object with default options.
    pub async fn register(&mut self, object_id: &str) -> Result<pb::Object, Status> {
        self.register_with(pb::RegisterRequest {
            object_id: object_id.into(),
            ..Default::default()
        })
        .await
    }

    /// Registers with explicit options.
    pub async fn register_with(&mut self, req: pb::RegisterRequest) -> Result<pb::Object, Status> {
        let r = self.raw.register(req).await?.into_inner();
        r.object
            .ok_or_else(|| Status::internal("server sent no object"))
    }

    /// Estimates objects in one frame.
    pub async fn estimate(
        &mut self,
        object_ids: &[&str],
        frame: pb::Frame,
    ) -> Result<pb::EstimateResponse, Status> {
        let req = pb::EstimateRequest {
            object_ids: object_ids.iter().map(|s| s.to_string()).collect(),
            frame: Some(frame),
            ..Default::default()
        };
        self.estimate_with(req).await
    }

    /// Estimates with a full request (priors, threshold).
    pub async fn estimate_with(
        &mut self,
        req: pb::EstimateRequest,
    ) -> Result<pb::EstimateResponse, Status> {
        Ok(self.raw.estimate(req).await?.into_inner())
    }

    /// Runs frames through `EstimateStream` and collects the answers in order.
    pub async fn estimate_stream(
        &mut self,
        requests: Vec<pb::EstimateRequest>,
    ) -> Result<Vec<pb::EstimateResponse>, Status> {
        let mut out = self
            .raw
            .estimate_stream(tokio_stream::iter(requests))
            .await?
            .into_inner();
        let mut responses = Vec::new();
        while let Some(r) = out.message().await? {
            responses.push(r);
        }
        Ok(responses)
    }

    /// One object.
    pub async fn get_object(&mut self, object_id: &str) -> Result<pb::Object, Status> {
        let req = pb::GetObjectRequest {
            object_id: object_id.into(),
        };
        Ok(self.raw.get_object(req).await?.into_inner())
    }

    /// One page of objects.
    pub async fn list_page(
        &mut self,
        request: pb::ListObjectsRequest,
    ) -> Result<pb::ListObjectsResponse, Status> {
        Ok(self.raw.list_objects(request).await?.into_inner())
    }

    /// Every object, following pages of the largest size.
    pub async fn list_objects(&mut self) -> Result<Vec<pb::Object>, Status> {
        let mut request = pb::ListObjectsRequest {
            page_size: 1000,
            ..Default::default()
        };
        let mut out = Vec::new();
        loop {
            let page = self.list_page(request.clone()).await?;
            out.extend(page.objects);
            if page.next_page_token.is_empty() {
                return Ok(out);
            }
            request.page_token = page.next_page_token;
        }
    }

    /// Deletes an object.
    pub async fn delete_object(&mut self, object_id: &str) -> Result<(), Status> {
        let req = pb::DeleteObjectRequest {
            object_id: object_id.into(),
        };
        self.raw.delete_object(req).await?;
        Ok(())
    }
}

/// The field violations of an `INVALID_ARGUMENT` status, as `(field, reason)`.
pub fn bad_request_fields(status: &Status) -> Vec<(String, String)> {
    use tonic_types::StatusExt;
    status
        .get_error_details()
        .bad_request()
        .map(|b| {
            b.field_violations
                .iter()
                .map(|v| (v.field.clone(), v.description.clone()))
                .collect()
        })
        .unwrap_or_default()
}

/// How long a refused caller should wait before trying again, as the server asked: the
/// `google.rpc.RetryInfo` detail's delay, else the `retry-after-ms` metadata entry; `None` when
/// the status carries neither (the caller picks its own backoff). Callers decide which codes
/// are refusals; the sa6d server sends the hint with `RESOURCE_EXHAUSTED`.
pub fn retry_delay(status: &Status) -> Option<Duration> {
    use tonic_types::StatusExt;
    status
        .get_error_details()
        .retry_info()
        .and_then(|r| r.retry_delay)
        .or_else(|| {
            let ms = status.metadata().get("retry-after-ms")?.to_str().ok()?;
            ms.trim().parse().ok().map(Duration::from_millis)
        })
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::Code;
    use tonic_types::{ErrorDetails, StatusExt};

    #[test]
    fn retry_delay_prefers_retry_info_then_metadata() {
        let mut s = Status::with_error_details(
            Code::ResourceExhausted,
            "overloaded",
            ErrorDetails::with_retry_info(Some(Duration::from_millis(120))),
        );
        s.metadata_mut().insert("retry-after-ms", 999.into());
        assert_eq!(retry_delay(&s), Some(Duration::from_millis(120)));

        let mut s = Status::resource_exhausted("overloaded");
        s.metadata_mut().insert("retry-after-ms", 250.into());
        assert_eq!(retry_delay(&s), Some(Duration::from_millis(250)));

        let mut s = Status::resource_exhausted("overloaded");
        s.metadata_mut()
            .insert("retry-after-ms", "soon".parse().unwrap());
        assert_eq!(retry_delay(&s), None);
        assert_eq!(retry_delay(&Status::unavailable("down")), None);
    }
}
