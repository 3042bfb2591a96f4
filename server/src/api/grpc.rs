//! The gRPC edge: `sa6d.v1.PoseService` over the shared service core.

use std::collections::HashMap;
use std::future::Future;
use std::pin::Pin;
use std::time::{Duration, Instant};

use futures::Stream;
use sa6d_proto::v1 as pb;
use tokio_stream::wrappers::ReceiverStream;
use tonic::metadata::MetadataMap;
use tonic::{Code, Request, Response, Status, Streaming};
use tonic_types::{ErrorDetails, StatusExt};

use super::auth::ApiKey;
use super::convert;
use super::stream::StreamState;
use crate::engine::contract::PoseEngine;
use crate::error::Error;
use crate::service::Service;

/// Maps the engine error to a gRPC status, with rich details where a client can act on them.
pub fn to_status(e: Error) -> Status {
    match e {
        Error::InvalidInput { field, reason } => Status::with_error_details(
            Code::InvalidArgument,
            format!("invalid {field}: {reason}"),
            ErrorDetails::with_bad_request_violation(field, reason),
        ),
        Error::NotFound(m) => Status::not_found(m),
        Error::AlreadyExists(m) => Status::already_exists(m),
        Error::Overloaded { retry_after_ms } => {
            let mut s = Status::with_error_details(
                Code::ResourceExhausted,
                format!("overloaded, retry after {retry_after_ms} ms"),
                ErrorDetails::with_retry_info(Some(Duration::from_millis(retry_after_ms))),
            );
            s.metadata_mut()
                .insert("retry-after-ms", retry_after_ms.into());
            s
        }
        Error::NotReady(m) => Status::unavailable(m),
        Error::FailedPrecondition(m) => Status::failed_precondition(m),
        Error::Aborted(m) => Status::aborted(m),
        Error::Cancelled(m) => Status::deadline_exceeded(m),
        Error::Internal(m) => {
            tracing::error!(error = %m, "internal error");
            Status::internal(m)
        }
    }
}

/// The metric label of a gRPC code.
pub fn code_label(c: Code) -> &'static str {
    match c {
        Code::Ok => "OK",
        Code::Cancelled => "CANCELLED",
        Code::Unknown => "UNKNOWN",
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::NotFound => "NOT_FOUND",
        Code::AlreadyExists => "ALREADY_EXISTS",
        Code::PermissionDenied => "PERMISSION_DENIED",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::FailedPrecondition => "FAILED_PRECONDITION",
        Code::Aborted => "ABORTED",
        Code::OutOfRange => "OUT_OF_RANGE",
        Code::Unimplemented => "UNIMPLEMENTED",
        Code::Internal => "INTERNAL",
        Code::Unavailable => "UNAVAILABLE",
        Code::DataLoss => "DATA_LOSS",
        Code::Unauthenticated => "UNAUTHENTICATED",
    }
}

/// The client's `grpc-timeout` header (e.g. `250m`), if any.
fn client_timeout(metadata: &MetadataMap) -> Option<Duration> {
    let v = metadata.get("grpc-timeout")?.to_str().ok()?;
    let (digits, unit) = v.split_at(v.len().checked_sub(1)?);
    let n: u64 = digits.parse().ok()?;
    Some(match unit {
        "H" => Duration::from_secs(n * 3600),
        "M" => Duration::from_secs(n * 60),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    })
}

/// Interceptor that requires the API key (when one is configured).
pub fn auth_interceptor(
    key: ApiKey,
) -> impl FnMut(Request<()>) -> Result<Request<()>, Status> + Clone {
    move |req: Request<()>| {
        let header = req.metadata().get("authorization").map(|v| v.as_bytes());
        if key.allows(header) {
            Ok(req)
        } else {
            Err(Status::unauthenticated(
                "missing or wrong API key (authorization: Bearer <key>)",
            ))
        }
    }
}

/// Implements the generated `PoseService` trait.
pub struct GrpcApi<E: PoseEngine> {
    service: Service<E>,
}

impl<E: PoseEngine> GrpcApi<E> {
    /// Wraps the service core.
    pub fn new(service: Service<E>) -> Self {
        Self { service }
    }

    /// Runs one call, counting its outcome and wall time.
    async fn observe<T>(
        &self,
        method: &'static str,
        call: impl Future<Output = Result<T, Status>>,
    ) -> Result<Response<T>, Status> {
        let started = Instant::now();
        let result = call.await;
        let code = match &result {
            Ok(_) => Code::Ok,
            Err(s) => s.code(),
        };
        self.service.metrics().record_request(
            "grpc",
            method,
            code_label(code),
            started.elapsed().as_secs_f64(),
        );
        tracing::debug!(
            method,
            code = code_label(code),
            ms = started.elapsed().as_millis() as u64,
            "grpc request"
        );
        result.map(Response::new)
    }
}

type EstimateStreamOut = Pin<Box<dyn Stream<Item = Result<pb::EstimateResponse, Status>> + Send>>;

#[tonic::async_trait]
impl<E: PoseEngine> pb::pose_service_server::PoseService for GrpcApi<E> {
    async fn create_object(
        &self,
        req: Request<pb::CreateObjectRequest>,
    ) -> Result<Response<pb::Object>, Status> {
        self.observe("CreateObject", async {
            let r = req.into_inner();
            let info = self
                .service
                .create_object(r.object_id, r.display_name, convert::labels(r.labels))
                .await
                .map_err(to_status)?;
            Ok(convert::object_to_pb(&info))
        })
        .await
    }

    async fn add_references(
        &self,
        req: Request<Streaming<pb::AddReferencesRequest>>,
    ) -> Result<Response<pb::AddReferencesResponse>, Status> {
        self.observe("AddReferences", async {
            let mut stream = req.into_inner();
            let max = self.service.limits().max_references;
            let mut object_id: Option<String> = None;
            let mut inputs = Vec::new();
            while let Some(msg) = stream.message().await? {
                let n = inputs.len();
                match (&object_id, msg.object_id.as_str()) {
                    (None, id) => {
                        object_id = Some(convert::object_id("object_id", id).map_err(to_status)?)
                    }
                    (Some(_), "") => {}
                    (Some(first), id) if id == first => {}
                    (Some(first), id) => {
                        return Err(to_status(Error::invalid(
                            format!("references[{n}].object_id"),
                            format!("{id} differs from the stream's object {first}"),
                        )))
                    }
                }
                if n >= max {
                    return Err(to_status(Error::invalid(
                        "references",
                        format!("more than {max} references in one call"),
                    )));
                }
                let reference = msg
                    .reference
                    .ok_or_else(|| Error::invalid(format!("references[{n}]"), "missing"))
                    .and_then(|r| convert::reference(n, r))
                    .map_err(to_status)?;
                inputs.push(reference);
            }
            let object_id = object_id.ok_or_else(|| {
                to_status(Error::invalid("references", "the stream held no message"))
            })?;
            let (added, total) = self
                .service
                .add_references(&object_id, inputs)
                .await
                .map_err(to_status)?;
            Ok(pb::AddReferencesResponse {
                object_id,
                added: added as u32,
                reference_count: total as u32,
            })
        })
        .await
    }

    async fn register(
        &self,
        req: Request<pb::RegisterRequest>,
    ) -> Result<Response<pb::RegisterResponse>, Status> {
        self.observe("Register", async {
            let r = req.into_inner();
            let id = convert::object_id("object_id", &r.object_id).map_err(to_status)?;
            let options = convert::register_options(&r).map_err(to_status)?;
            let info = self
                .service
                .register(&id, options)
                .await
                .map_err(to_status)?;
            Ok(pb::RegisterResponse {
                object: Some(convert::object_to_pb(&info)),
            })
        })
        .await
    }

    async fn estimate(
        &self,
        req: Request<pb::EstimateRequest>,
    ) -> Result<Response<pb::EstimateResponse>, Status> {
        let limit = self.service.limits().request_timeout;
        let deadline = client_timeout(req.metadata()).map_or(limit, |t| t.min(limit));
        self.observe("Estimate", async {
            let started = Instant::now();
            let input = convert::estimate_request(req.into_inner(), &[], &HashMap::new())
                .map_err(to_status)?;
            let out = self
                .service
                .estimate(input.object_ids, input.frame, input.options, deadline)
                .await
                .map_err(to_status)?;
            Ok(pb::EstimateResponse {
                estimates: out.iter().map(convert::answer_to_pb).collect(),
                total_ms: started.elapsed().as_secs_f64() * 1000.0,
                frame_index: 0,
            })
        })
        .await
    }

    type EstimateStreamStream = EstimateStreamOut;

    async fn estimate_stream(
        &self,
        req: Request<Streaming<pb::EstimateRequest>>,
    ) -> Result<Response<Self::EstimateStreamStream>, Status> {
        let service = self.service.clone();
        let mut inbound = req.into_inner();
        let (tx, rx) = tokio::sync::mpsc::channel(2);
        tokio::spawn(async move {
            let mut state = StreamState::new();
            loop {
                let msg = tokio::select! {
                    m = inbound.message() => m,
                    _ = tx.closed() => break,
                };
                let msg = match msg {
                    Ok(Some(m)) => m,
                    Ok(None) => break,
                    Err(status) => {
                        let _ = tx.send(Err(status)).await;
                        break;
                    }
                };
                let started = Instant::now();
                // Dropping the step when the client leaves cancels the engine work.
                let result = tokio::select! {
                    r = state.step(&service, msg) => r,
                    _ = tx.closed() => break,
                };
                let (code, reply) = match result {
                    Ok(response) => (Code::Ok, Ok(response)),
                    Err(e) => {
                        let s = to_status(e);
                        (s.code(), Err(s))
                    }
                };
                service.metrics().record_request(
                    "grpc",
                    "EstimateStream",
                    code_label(code),
                    started.elapsed().as_secs_f64(),
                );
                let failed = reply.is_err();
                if tx.send(reply).await.is_err() || failed {
                    break;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn get_object(
        &self,
        req: Request<pb::GetObjectRequest>,
    ) -> Result<Response<pb::Object>, Status> {
        self.observe("GetObject", async {
            let id =
                convert::object_id("object_id", &req.get_ref().object_id).map_err(to_status)?;
            let info = self.service.get_object(&id).await.map_err(to_status)?;
            Ok(convert::object_to_pb(&info))
        })
        .await
    }

    async fn list_objects(
        &self,
        req: Request<pb::ListObjectsRequest>,
    ) -> Result<Response<pb::ListObjectsResponse>, Status> {
        self.observe("ListObjects", async {
            let query = convert::list_query(req.into_inner()).map_err(to_status)?;
            let page = self.service.list_objects(query).await.map_err(to_status)?;
            Ok(convert::page_to_pb(&page))
        })
        .await
    }

    async fn update_object(
        &self,
        req: Request<pb::UpdateObjectRequest>,
    ) -> Result<Response<pb::Object>, Status> {
        self.observe("UpdateObject", async {
            let (id, update) = convert::object_update(req.into_inner()).map_err(to_status)?;
            let info = self
                .service
                .update_object(&id, update)
                .await
                .map_err(to_status)?;
            Ok(convert::object_to_pb(&info))
        })
        .await
    }

    async fn delete_object(
        &self,
        req: Request<pb::DeleteObjectRequest>,
    ) -> Result<Response<pb::DeleteObjectResponse>, Status> {
        self.observe("DeleteObject", async {
            let id =
                convert::object_id("object_id", &req.get_ref().object_id).map_err(to_status)?;
            self.service.delete_object(&id).await.map_err(to_status)?;
            Ok(pb::DeleteObjectResponse {})
        })
        .await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeout_header_parses() {
        let mut m = MetadataMap::new();
        assert_eq!(client_timeout(&m), None);
        m.insert("grpc-timeout", "250m".parse().unwrap());
        assert_eq!(client_timeout(&m), Some(Duration::from_millis(250)));
        m.insert("grpc-timeout", "3S".parse().unwrap());
        assert_eq!(client_timeout(&m), Some(Duration::from_secs(3)));
        m.insert("grpc-timeout", "x".parse().unwrap());
        assert_eq!(client_timeout(&m), None);
    }

    #[test]
    fn invalid_input_carries_the_field() {
        let s = to_status(Error::invalid("frame.depth.depth_scale_mm", "must be > 0"));
        assert_eq!(s.code(), Code::InvalidArgument);
        let details = s.get_error_details();
        let v = &details.bad_request().unwrap().field_violations[0];
        assert_eq!(v.field, "frame.depth.depth_scale_mm");
        let s = to_status(Error::Overloaded {
            retry_after_ms: 120,
        });
        assert_eq!(s.code(), Code::ResourceExhausted);
        assert_eq!(
            s.get_error_details().retry_info().unwrap().retry_delay,
            Some(Duration::from_millis(120))
        );
    }
}
