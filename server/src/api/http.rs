//! The HTTP/JSON edge: the same operations as gRPC under `/v1`, bodies in proto3 JSON (the
//! generated messages' serde impls), errors as `application/problem+json` naming the field.
//! `/health`, `/ready`, `/metrics` and `/docs` are open; `/v1` needs the API key when one is set.

// `Problem` is the error response itself, built once per failed request; boxing it buys nothing.
#![allow(clippy::result_large_err)]

use std::time::Instant;

use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{Path, Query, Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use sa6d_proto::v1 as pb;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use super::auth::ApiKey;
use super::convert;
use crate::engine::contract::PoseEngine;
use crate::error::Error;
use crate::service::Service;

/// The OpenAPI document, served at `/docs/openapi.json` and rendered as the `/docs` page.
pub const OPENAPI_JSON: &str = include_str!("openapi.json");

/// An RFC 9457 problem response.
#[derive(Debug, Serialize)]
pub struct Problem {
    #[serde(skip)]
    status: StatusCode,
    #[serde(rename = "type")]
    kind: &'static str,
    title: &'static str,
    /// HTTP status, repeated in the body.
    #[serde(rename = "status")]
    status_code: u16,
    /// The gRPC code name of the same error, so both edges can be compared.
    code: &'static str,
    detail: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    field: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    reason: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    retry_after_ms: Option<u64>,
}

impl Problem {
    fn new(status: StatusCode, code: &'static str, detail: String) -> Self {
        Self {
            status,
            kind: "about:blank",
            title: status.canonical_reason().unwrap_or("Error"),
            status_code: status.as_u16(),
            code,
            detail,
            field: None,
            reason: None,
            retry_after_ms: None,
        }
    }
}

impl From<Error> for Problem {
    fn from(e: Error) -> Self {
        let detail = e.to_string();
        match e {
            Error::InvalidInput { field, reason } => Problem {
                field: Some(field),
                reason: Some(reason),
                ..Problem::new(StatusCode::BAD_REQUEST, "INVALID_ARGUMENT", detail)
            },
            Error::NotFound(_) => Problem::new(StatusCode::NOT_FOUND, "NOT_FOUND", detail),
            Error::AlreadyExists(_) => Problem::new(StatusCode::CONFLICT, "ALREADY_EXISTS", detail),
            Error::Overloaded { retry_after_ms } => Problem {
                retry_after_ms: Some(retry_after_ms),
                ..Problem::new(StatusCode::TOO_MANY_REQUESTS, "RESOURCE_EXHAUSTED", detail)
            },
            Error::NotReady(_) => {
                Problem::new(StatusCode::SERVICE_UNAVAILABLE, "UNAVAILABLE", detail)
            }
            Error::FailedPrecondition(_) => {
                Problem::new(StatusCode::BAD_REQUEST, "FAILED_PRECONDITION", detail)
            }
            Error::Aborted(_) => Problem::new(StatusCode::CONFLICT, "ABORTED", detail),
            Error::Cancelled(_) => {
                Problem::new(StatusCode::GATEWAY_TIMEOUT, "DEADLINE_EXCEEDED", detail)
            }
            Error::Internal(m) => {
                tracing::error!(error = %m, "internal error");
                Problem::new(StatusCode::INTERNAL_SERVER_ERROR, "INTERNAL", detail)
            }
        }
    }
}

impl IntoResponse for Problem {
    fn into_response(self) -> Response {
        let body = serde_json::to_vec(&self).unwrap_or_default();
        let mut r = (self.status, body).into_response();
        let h = r.headers_mut();
        h.insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/problem+json"),
        );
        if let Some(ms) = self.retry_after_ms {
            // Retry-After is in whole seconds; round up so clients never come back too early.
            h.insert(
                header::RETRY_AFTER,
                HeaderValue::from(ms.div_ceil(1000).max(1)),
            );
        }
        if self.status == StatusCode::UNAUTHORIZED {
            h.insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        r
    }
}

type HttpResult<T> = Result<(StatusCode, T), Problem>;

/// Serializes a proto message as proto3 JSON.
fn json<T: Serialize>(status: StatusCode, value: &T) -> Response {
    match serde_json::to_vec(value) {
        Ok(body) => (status, [(header::CONTENT_TYPE, "application/json")], body).into_response(),
        Err(e) => Problem::from(Error::Internal(format!("json encode: {e}"))).into_response(),
    }
}

/// Parses a JSON body; an empty body reads as `{}` where `empty_ok`.
fn parse<T: DeserializeOwned + Default>(
    body: Result<Bytes, BytesRejection>,
    empty_ok: bool,
) -> Result<T, Problem> {
    let body = body.map_err(|r| {
        let status = r.status();
        let code = if status == StatusCode::PAYLOAD_TOO_LARGE {
            "RESOURCE_EXHAUSTED"
        } else {
            "INVALID_ARGUMENT"
        };
        Problem {
            field: Some("body".into()),
            ..Problem::new(status, code, r.body_text())
        }
    })?;
    if body.is_empty() && empty_ok {
        return Ok(T::default());
    }
    serde_json::from_slice(&body)
        .map_err(|e| Error::invalid("body", format!("not a valid JSON message: {e}")).into())
}

/// Counts and times one request, then encodes it.
fn finish<E: PoseEngine, T: Serialize>(
    s: &Service<E>,
    method: &'static str,
    started: Instant,
    r: HttpResult<T>,
) -> Response {
    let (code, response) = match r {
        Ok((status, body)) => ("OK", json(status, &body)),
        Err(p) => (p.code, p.into_response()),
    };
    s.metrics()
        .record_request("http", method, code, started.elapsed().as_secs_f64());
    tracing::debug!(
        method,
        code,
        ms = started.elapsed().as_millis() as u64,
        "http request"
    );
    response
}

fn path_id(id: &str, body_id: &str) -> Result<String, Problem> {
    let id = convert::object_id("object_id", id)?;
    if !body_id.is_empty() && body_id != id {
        return Err(Error::invalid(
            "object_id",
            format!("body names {body_id}, path names {id}"),
        )
        .into());
    }
    Ok(id)
}

async fn create_object<E: PoseEngine>(
    State(s): State<Service<E>>,
    body: Result<Bytes, BytesRejection>,
) -> Response {
    let started = Instant::now();
    let r: HttpResult<_> = async {
        let req: pb::CreateObjectRequest = parse(body, false)?;
        let info = s
            .create_object(req.object_id, req.display_name, convert::labels(req.labels))
            .await?;
        Ok((StatusCode::CREATED, convert::object_to_pb(&info)))
    }
    .await;
    finish(&s, "CreateObject", started, r)
}

/// Query parameters of `GET /v1/objects`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct ListParams {
    page_size: Option<String>,
    page_token: Option<String>,
    state: Option<String>,
}

impl ListParams {
    fn into_request(self) -> Result<pb::ListObjectsRequest, Error> {
        let page_size = match self.page_size.as_deref() {
            None | Some("") => 0,
            // Any size past the largest page means the largest page.
            Some(v) => v
                .parse::<u64>()
                .map_err(|_| {
                    Error::invalid("page_size", format!("{v:?} is not a non-negative integer"))
                })?
                .min(u64::from(u32::MAX)) as u32,
        };
        let state = match self
            .state
            .as_deref()
            .map(str::to_ascii_lowercase)
            .as_deref()
        {
            None | Some("") => pb::ObjectState::Unspecified,
            Some("collecting") | Some("object_state_collecting") => pb::ObjectState::Collecting,
            Some("registered") | Some("object_state_registered") => pb::ObjectState::Registered,
            Some(other) => {
                return Err(Error::invalid(
                    "state",
                    format!("{other:?} is not collecting or registered"),
                ))
            }
        };
        Ok(pb::ListObjectsRequest {
            page_size,
            page_token: self.page_token.unwrap_or_default(),
            state: state as i32,
        })
    }
}

async fn list_objects<E: PoseEngine>(
    State(s): State<Service<E>>,
    query: Result<Query<ListParams>, QueryRejection>,
) -> Response {
    let started = Instant::now();
    let r: HttpResult<_> = async {
        let Query(params) = query.map_err(|e| Error::invalid("query", e.body_text()))?;
        let query = convert::list_query(params.into_request()?)?;
        let page = s.list_objects(query).await?;
        Ok((StatusCode::OK, convert::page_to_pb(&page)))
    }
    .await;
    finish(&s, "ListObjects", started, r)
}

async fn update_object<E: PoseEngine>(
    State(s): State<Service<E>>,
    Path(id): Path<String>,
    body: Result<Bytes, BytesRejection>,
) -> Response {
    let started = Instant::now();
    let r: HttpResult<_> = async {
        let mut req: pb::UpdateObjectRequest = parse(body, false)?;
        req.object_id = path_id(&id, &req.object_id)?;
        let (id, update) = convert::object_update(req)?;
        Ok((
            StatusCode::OK,
            convert::object_to_pb(&s.update_object(&id, update).await?),
        ))
    }
    .await;
    finish(&s, "UpdateObject", started, r)
}

async fn get_object<E: PoseEngine>(
    State(s): State<Service<E>>,
    Path(id): Path<String>,
) -> Response {
    let started = Instant::now();
    let r: HttpResult<_> = async {
        let id = convert::object_id("object_id", &id)?;
        Ok((
            StatusCode::OK,
            convert::object_to_pb(&s.get_object(&id).await?),
        ))
    }
    .await;
    finish(&s, "GetObject", started, r)
}

async fn delete_object<E: PoseEngine>(
    State(s): State<Service<E>>,
    Path(id): Path<String>,
) -> Response {
    let started = Instant::now();
    let r: HttpResult<_> = async {
        let id = convert::object_id("object_id", &id)?;
        s.delete_object(&id).await?;
        Ok((StatusCode::OK, pb::DeleteObjectResponse {}))
    }
    .await;
    finish(&s, "DeleteObject", started, r)
}

/// Body of `POST /v1/objects/{id}/references`: the references of one call, in order.
#[derive(Debug, Default, Deserialize)]
#[serde(rename_all = "camelCase")]
struct AddReferencesBody {
    #[serde(default, alias = "object_id")]
    object_id: String,
    #[serde(default)]
    references: Vec<pb::ReferenceFrame>,
}

async fn add_references<E: PoseEngine>(
    State(s): State<Service<E>>,
    Path(id): Path<String>,
    body: Result<Bytes, BytesRejection>,
) -> Response {
    let started = Instant::now();
    let r: HttpResult<_> = async {
        let req: AddReferencesBody = parse(body, false)?;
        let id = path_id(&id, &req.object_id)?;
        let max = s.limits().max_references;
        if req.references.len() > max {
            return Err(Error::invalid(
                "references",
                format!("more than {max} references in one call"),
            )
            .into());
        }
        let inputs = req
            .references
            .into_iter()
            .enumerate()
            .map(|(n, r)| convert::reference(n, r))
            .collect::<Result<Vec<_>, _>>()?;
        let (added, total) = s.add_references(&id, inputs).await?;
        Ok((
            StatusCode::OK,
            pb::AddReferencesResponse {
                object_id: id,
                added: added as u32,
                reference_count: total as u32,
            },
        ))
    }
    .await;
    finish(&s, "AddReferences", started, r)
}

async fn register<E: PoseEngine>(
    State(s): State<Service<E>>,
    Path(id): Path<String>,
    body: Result<Bytes, BytesRejection>,
) -> Response {
    let started = Instant::now();
    let r: HttpResult<_> = async {
        let req: pb::RegisterRequest = parse(body, true)?;
        let id = path_id(&id, &req.object_id)?;
        let options = convert::register_options(&req)?;
        let info = s.register(&id, options).await?;
        Ok((
            StatusCode::OK,
            pb::RegisterResponse {
                object: Some(convert::object_to_pb(&info)),
            },
        ))
    }
    .await;
    finish(&s, "Register", started, r)
}

async fn estimate<E: PoseEngine>(
    State(s): State<Service<E>>,
    body: Result<Bytes, BytesRejection>,
) -> Response {
    let started = Instant::now();
    let r: HttpResult<_> = async {
        let req: pb::EstimateRequest = parse(body, false)?;
        let input = convert::estimate_request(req, &[], &Default::default())?;
        let deadline = s.limits().request_timeout;
        let out = s
            .estimate(input.object_ids, input.frame, input.options, deadline)
            .await?;
        Ok((
            StatusCode::OK,
            pb::EstimateResponse {
                estimates: out.iter().map(convert::answer_to_pb).collect(),
                total_ms: started.elapsed().as_secs_f64() * 1000.0,
                frame_index: 0,
            },
        ))
    }
    .await;
    finish(&s, "Estimate", started, r)
}

/// Media type of the streaming estimate's request and response bodies.
const NDJSON: &str = "application/x-ndjson";

/// `POST /v1/estimate/stream`: the HTTP counterpart of `EstimateStream`. The body is NDJSON, one
/// `EstimateRequest` per line, answered by one `EstimateResponse` line per frame, in order, as
/// each is ready; a failing frame is answered by one problem line and ends the stream (as the
/// gRPC stream ends with a status). A client that goes away cancels the frame in progress.
async fn estimate_stream<E: PoseEngine>(
    s: Service<E>,
    body: axum::body::Body,
    max_line_bytes: usize,
) -> Response {
    use futures::StreamExt;
    let (tx, rx) = tokio::sync::mpsc::channel::<Result<Bytes, std::convert::Infallible>>(2);
    tokio::spawn(async move {
        let mut inbound = body.into_data_stream();
        let mut state = super::stream::StreamState::new();
        let mut pending: Vec<u8> = Vec::new();
        let mut finished = false;
        loop {
            // The next complete line, reading more of the body as needed.
            let line = loop {
                if let Some(n) = pending.iter().position(|&b| b == b'\n') {
                    let rest = pending.split_off(n + 1);
                    break Line::Text(std::mem::replace(&mut pending, rest));
                }
                if pending.len() > max_line_bytes {
                    break Line::TooLong;
                }
                if finished {
                    break if pending.is_empty() {
                        Line::End
                    } else {
                        Line::Text(std::mem::take(&mut pending))
                    };
                }
                let chunk = tokio::select! {
                    c = inbound.next() => c,
                    _ = tx.closed() => return,
                };
                match chunk {
                    Some(Ok(bytes)) => pending.extend_from_slice(&bytes),
                    Some(Err(_)) | None => finished = true,
                }
            };
            let line = match line {
                Line::End => break,
                Line::TooLong => {
                    let p = Problem {
                        field: Some("body".into()),
                        ..Problem::new(
                            StatusCode::PAYLOAD_TOO_LARGE,
                            "RESOURCE_EXHAUSTED",
                            format!("a line is longer than {max_line_bytes} bytes"),
                        )
                    };
                    let _ = tx.send(Ok(problem_line(&p))).await;
                    break;
                }
                Line::Text(t) if t.iter().all(u8::is_ascii_whitespace) => continue,
                Line::Text(t) => t,
            };
            let started = Instant::now();
            let parsed: Result<pb::EstimateRequest, Problem> = serde_json::from_slice(&line)
                .map_err(|e| {
                    Error::invalid("body", format!("not a valid JSON message: {e}")).into()
                });
            let result = match parsed {
                Err(p) => Err(p),
                Ok(req) => tokio::select! {
                    r = state.step(&s, req) => r.map_err(Problem::from),
                    _ = tx.closed() => return,
                },
            };
            let (code, out, failed) = match result {
                Ok(response) => match serde_json::to_vec(&response) {
                    Ok(mut v) => {
                        v.push(b'\n');
                        ("OK", Bytes::from(v), false)
                    }
                    Err(e) => {
                        let p = Problem::from(Error::Internal(format!("json encode: {e}")));
                        (p.code, problem_line(&p), true)
                    }
                },
                Err(p) => (p.code, problem_line(&p), true),
            };
            s.metrics().record_request(
                "http",
                "EstimateStream",
                code,
                started.elapsed().as_secs_f64(),
            );
            if tx.send(Ok(out)).await.is_err() || failed {
                break;
            }
        }
    });
    let body = axum::body::Body::from_stream(tokio_stream::wrappers::ReceiverStream::new(rx));
    (StatusCode::OK, [(header::CONTENT_TYPE, NDJSON)], body).into_response()
}

/// One step of reading an NDJSON body.
enum Line {
    /// A line (with its newline, if it had one).
    Text(Vec<u8>),
    /// More than the message limit without a newline.
    TooLong,
    /// The body ended.
    End,
}

/// A problem as one NDJSON line.
fn problem_line(p: &Problem) -> Bytes {
    let mut v = serde_json::to_vec(p).unwrap_or_default();
    v.push(b'\n');
    Bytes::from(v)
}

async fn health() -> Response {
    (
        StatusCode::OK,
        [(header::CONTENT_TYPE, "application/json")],
        r#"{"status":"ok"}"#,
    )
        .into_response()
}

async fn ready<E: PoseEngine>(State(s): State<Service<E>>) -> Response {
    match s.readiness() {
        Ok(()) => (
            StatusCode::OK,
            [(header::CONTENT_TYPE, "application/json")],
            r#"{"status":"ready"}"#,
        )
            .into_response(),
        Err(e) => Problem::from(e).into_response(),
    }
}

async fn metrics<E: PoseEngine>(State(s): State<Service<E>>) -> Response {
    (
        StatusCode::OK,
        [(
            header::CONTENT_TYPE,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        )],
        s.metrics().encode(),
    )
        .into_response()
}

async fn openapi_json() -> Response {
    (
        StatusCode::OK,
        [(header::CONTENT_TYPE, "application/json")],
        OPENAPI_JSON,
    )
        .into_response()
}

/// The API reference page, rendered once from [`OPENAPI_JSON`].
async fn docs() -> Response {
    static PAGE: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    let page = PAGE.get_or_init(|| {
        let doc = serde_json::from_str(OPENAPI_JSON).unwrap_or(serde_json::Value::Null);
        super::docs_page::render(&doc)
    });
    (
        StatusCode::OK,
        [(header::CONTENT_TYPE, "text/html; charset=utf-8")],
        page.as_str(),
    )
        .into_response()
}

async fn require_key(State(key): State<ApiKey>, req: Request, next: Next) -> Response {
    let header = req
        .headers()
        .get(header::AUTHORIZATION)
        .map(|v| v.as_bytes());
    if key.allows(header) {
        next.run(req).await
    } else {
        Problem::new(
            StatusCode::UNAUTHORIZED,
            "UNAUTHENTICATED",
            "missing or wrong API key (authorization: Bearer <key>)".into(),
        )
        .into_response()
    }
}

/// The whole HTTP application.
pub fn router<E: PoseEngine>(service: Service<E>, key: ApiKey, max_body_bytes: usize) -> Router {
    let v1 = Router::new()
        .route(
            "/v1/objects",
            post(create_object::<E>).get(list_objects::<E>),
        )
        .route(
            "/v1/objects/{object_id}",
            get(get_object::<E>)
                .delete(delete_object::<E>)
                .patch(update_object::<E>),
        )
        .route(
            "/v1/objects/{object_id}/references",
            post(add_references::<E>),
        )
        .route("/v1/objects/{object_id}/register", post(register::<E>))
        .route("/v1/estimate", post(estimate::<E>))
        .route(
            "/v1/estimate/stream",
            post(move |State(s): State<Service<E>>, body: axum::body::Body| {
                estimate_stream(s, body, max_body_bytes)
            }),
        )
        .route_layer(middleware::from_fn_with_state(key, require_key));
    let open = Router::new()
        .route("/health", get(health))
        .route("/ready", get(ready::<E>))
        .route("/metrics", get(metrics::<E>))
        .route("/docs", get(docs))
        .route("/docs/openapi.json", get(openapi_json));
    v1.merge(open)
        .layer(axum::extract::DefaultBodyLimit::max(max_body_bytes))
        .with_state(service)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn openapi_document_parses_and_lists_every_route() {
        let doc: serde_json::Value = serde_json::from_str(OPENAPI_JSON).unwrap();
        let paths = doc["paths"].as_object().unwrap();
        for (p, method, operation) in [
            ("/v1/objects", "post", "CreateObject"),
            ("/v1/objects", "get", "ListObjects"),
            ("/v1/objects/{object_id}", "get", "GetObject"),
            ("/v1/objects/{object_id}", "patch", "UpdateObject"),
            ("/v1/objects/{object_id}", "delete", "DeleteObject"),
            (
                "/v1/objects/{object_id}/references",
                "post",
                "AddReferences",
            ),
            ("/v1/objects/{object_id}/register", "post", "Register"),
            ("/v1/estimate", "post", "Estimate"),
            ("/v1/estimate/stream", "post", "EstimateStream"),
        ] {
            assert_eq!(
                paths[p][method]["operationId"], operation,
                "{method} {p} missing from openapi.json"
            );
        }
        for p in [
            "/health",
            "/ready",
            "/metrics",
            "/docs",
            "/docs/openapi.json",
        ] {
            assert!(paths[p]["get"].is_object(), "{p} missing from openapi.json");
        }
        let register = &paths["/v1/objects/{object_id}/register"]["post"]["responses"];
        assert_eq!(register["409"]["$ref"], "#/components/responses/Aborted");
    }

    #[test]
    fn openapi_query_parameters_are_the_ones_list_accepts() {
        let doc: serde_json::Value = serde_json::from_str(OPENAPI_JSON).unwrap();
        let params = doc["paths"]["/v1/objects"]["get"]["parameters"]
            .as_array()
            .unwrap();
        let names: Vec<&str> = params.iter().filter_map(|p| p["name"].as_str()).collect();
        assert_eq!(names, ["page_size", "page_token", "state"]);
        let all: serde_json::Map<_, _> = names
            .iter()
            .map(|n| (n.to_string(), serde_json::Value::from("")))
            .collect();
        let parsed: ListParams = serde_json::from_value(all.into()).unwrap();
        parsed.into_request().unwrap();
        for state in doc["paths"]["/v1/objects"]["get"]["parameters"][2]["schema"]["enum"]
            .as_array()
            .unwrap()
        {
            let p = ListParams {
                state: state.as_str().map(str::to_owned),
                ..Default::default()
            };
            assert_ne!(p.into_request().unwrap().state, 0, "{state}");
        }
    }

    #[test]
    fn openapi_schemas_name_every_field_of_the_catalogue_messages_and_answers() {
        let doc: serde_json::Value = serde_json::from_str(OPENAPI_JSON).unwrap();
        let labels: std::collections::HashMap<String, String> =
            [("sku".to_string(), "A-1".to_string())].into();
        let object = pb::Object {
            object_id: "a".into(),
            display_name: "a".into(),
            state: pb::ObjectState::Registered as i32,
            reference_count: 1,
            report: Some(pb::RegisterReport {
                loss: 1.0,
                iterations: 1,
                canonical_points: 1,
                diameter_mm: 1.0,
                time_ms: 1.0,
                symmetry: Some(pb::Symmetry {
                    kind: pb::SymmetryKind::Continuous as i32,
                    axis_x: 1.0,
                    axis_y: 1.0,
                    axis_z: 1.0,
                    point_x_mm: 1.0,
                    point_y_mm: 1.0,
                    point_z_mm: 1.0,
                }),
            }),
            model_size_bytes: 1,
            created_unix_ms: 1,
            labels: labels.clone(),
            model_version: 1,
        };
        let report = object.report.unwrap();
        let messages = [
            ("Object", serde_json::to_value(&object).unwrap()),
            ("RegisterReport", serde_json::to_value(report).unwrap()),
            (
                "Symmetry",
                serde_json::to_value(report.symmetry.unwrap()).unwrap(),
            ),
            (
                "CreateObjectRequest",
                serde_json::to_value(pb::CreateObjectRequest {
                    object_id: "a".into(),
                    display_name: "a".into(),
                    labels: labels.clone(),
                })
                .unwrap(),
            ),
            (
                "UpdateObjectRequest",
                serde_json::to_value(pb::UpdateObjectRequest {
                    object_id: "a".into(),
                    display_name: "a".into(),
                    labels,
                    update_mask: vec!["labels".into()],
                })
                .unwrap(),
            ),
            (
                "ListObjectsResponse",
                serde_json::to_value(pb::ListObjectsResponse {
                    objects: vec![object],
                    next_page_token: "t".into(),
                })
                .unwrap(),
            ),
            (
                "ObjectEstimate",
                serde_json::to_value(pb::ObjectEstimate {
                    object_id: "a".into(),
                    model_version: 2,
                    ..Default::default()
                })
                .unwrap(),
            ),
        ];
        for (name, message) in messages {
            let documented = doc["components"]["schemas"][name]["properties"]
                .as_object()
                .unwrap_or_else(|| panic!("schema {name} missing"));
            for field in message.as_object().unwrap().keys() {
                assert!(
                    documented.contains_key(field),
                    "{name}.{field} missing from openapi.json"
                );
            }
        }
    }

    #[test]
    fn problems_carry_field_and_retry_after() {
        let r = Problem::from(Error::Overloaded {
            retry_after_ms: 1500,
        })
        .into_response();
        assert_eq!(r.status(), StatusCode::TOO_MANY_REQUESTS);
        assert_eq!(r.headers()[header::RETRY_AFTER], "2");
        let p = Problem::from(Error::invalid("frame.depth", "bad"));
        assert_eq!(p.field.as_deref(), Some("frame.depth"));
        assert_eq!(p.status, StatusCode::BAD_REQUEST);
    }
}
