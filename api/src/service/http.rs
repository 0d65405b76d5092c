//! The HTTP API (axum). Errors are JSON `{"error": …, "field": …}`; 5xx bodies carry no
//! internals (the log has them, under the same id).

use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::extract::{DefaultBodyLimit, FromRequestParts, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use futures_util::StreamExt;
use serde::Deserialize;
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

use super::jobs::{self, hex, new_job_id, random_id};
use super::store::{canonical_time, Store};

pub struct AppState {
    pub store: Store,
    /// The analysis domains: inspect rules for uploads, report sections.
    pub registry: Arc<fieldcal_analysis::domain::Registry>,
    /// Where recordings and tables are kept (and the data directory).
    pub storage: super::storage::Storage,
    pub token: String,
    pub max_upload_bytes: u64,
    /// A JSON body must arrive within it, and an upload may not pause longer (408).
    pub body_timeout: Duration,
    pub wake: Arc<tokio::sync::Notify>,
}

/// The largest JSON request body (and the limit of any body extractor outside uploads).
pub const MAX_JSON_BODY: usize = 1 << 20;

type S = State<Arc<AppState>>;

/// How much of an upload refused mid-body (storage full, over the size limit) is still read
/// and dropped before the error is sent, so the client gets to read it. The drain also ends
/// after one body timeout in all (a client trickling bytes cannot hold it open longer).
const DRAIN_BYTES: u64 = 64 << 20;

#[derive(Debug)]
pub struct ApiError {
    status: StatusCode,
    message: String,
    field: Option<String>,
}

impl ApiError {
    pub fn new(status: StatusCode, message: impl Into<String>, field: Option<&str>) -> Self {
        ApiError {
            status,
            message: message.into(),
            field: field.map(str::to_string),
        }
    }

    #[cfg(test)]
    pub fn status(&self) -> StatusCode {
        self.status
    }
}

/// `axum::extract::Query` whose rejection (a malformed or repeated parameter) is a 400 in the
/// API's JSON error shape; axum's own is plain text.
pub struct Query<T>(pub T);

impl<T: serde::de::DeserializeOwned, St: Send + Sync> FromRequestParts<St> for Query<T> {
    type Rejection = ApiError;
    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        state: &St,
    ) -> Result<Self, ApiError> {
        axum::extract::Query::<T>::from_request_parts(parts, state)
            .await
            .map(|axum::extract::Query(v)| Query(v))
            .map_err(|e| ApiError::new(StatusCode::BAD_REQUEST, e.body_text(), Some("query")))
    }
}

/// `axum::extract::Path`, rejecting in the JSON error shape too.
pub struct UrlPath<T>(pub T);

impl<T: serde::de::DeserializeOwned + Send, St: Send + Sync> FromRequestParts<St> for UrlPath<T> {
    type Rejection = ApiError;
    async fn from_request_parts(
        parts: &mut axum::http::request::Parts,
        state: &St,
    ) -> Result<Self, ApiError> {
        axum::extract::Path::<T>::from_request_parts(parts, state)
            .await
            .map(|axum::extract::Path(v)| UrlPath(v))
            .map_err(|e| ApiError::new(StatusCode::BAD_REQUEST, e.body_text(), Some("path")))
    }
}

/// Is this (or what caused it) the disk being full, a quota, or the file-size limit? SQLite
/// says "database or disk is full" (SQLITE_FULL) or, when its write-ahead log cannot grow,
/// "disk I/O error" (SQLITE_IOERR_WRITE): either way the store could not write, and the
/// transaction was rolled back.
fn out_of_space(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        let text = c.to_string();
        c.downcast_ref::<std::io::Error>()
            .and_then(fieldcal_ingest::error::out_of_space_cause)
            .is_some()
            || text.contains("database or disk is full")
            || text.contains("disk I/O error")
    })
}

impl From<anyhow::Error> for ApiError {
    fn from(e: anyhow::Error) -> Self {
        if out_of_space(&e) {
            eprintln!("storage full: {e:#}");
            return ApiError {
                status: StatusCode::INSUFFICIENT_STORAGE,
                message: "the service could not write (its disk is full, a file-size limit was reached, or the disk failed a write); nothing was stored, try again when there is space".into(),
                field: None,
            };
        }
        let id = random_id();
        eprintln!("internal error {id}: {e:#}");
        ApiError {
            status: StatusCode::INTERNAL_SERVER_ERROR,
            message: format!("internal error (id {id}; details are in the service log)"),
            field: None,
        }
    }
}

impl From<std::io::Error> for ApiError {
    fn from(e: std::io::Error) -> Self {
        anyhow::Error::from(e).into()
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut body = serde_json::json!({ "error": self.message });
        if let Some(f) = self.field {
            body["field"] = f.into();
        }
        let mut r = (self.status, Json(body)).into_response();
        if self.status == StatusCode::UNAUTHORIZED {
            r.headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        r
    }
}

type ApiResult<T> = Result<T, ApiError>;

fn authorize(s: &AppState, headers: &HeaderMap) -> ApiResult<()> {
    let got = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "));
    match got {
        Some(t) if token_matches(t.trim(), &s.token) => Ok(()),
        Some(_) => Err(ApiError::new(StatusCode::UNAUTHORIZED, "the bearer token is not valid", Some("Authorization"))),
        None => Err(ApiError::new(StatusCode::UNAUTHORIZED, "write endpoints need `Authorization: Bearer TOKEN` (the token configured for the service, else the one it generated in DATA/token)", Some("Authorization"))),
    }
}

/// Constant time in the content: both sides are hashed to 32 bytes first, so a token of
/// another length takes the same comparison (and an empty token never matches).
pub(super) fn token_matches(given: &str, token: &str) -> bool {
    let (a, b) = (
        Sha256::digest(given.as_bytes()),
        Sha256::digest(token.as_bytes()),
    );
    bool::from(a.as_slice().ct_eq(b.as_slice())) && !token.is_empty()
}

/// A robot, constant, table, recording or job name from the URL or the query: one the store
/// can hold (letters, digits, `.`, `_`, `-`; not starting with `.`), else a 400 before
/// anything is looked up. Rules out `..`, `/`, `\`, NUL and quotes however they are encoded.
fn checked_name<'a>(value: &'a str, field: &str) -> ApiResult<&'a str> {
    if fieldcal_ingest::trial::is_safe_name(value) {
        return Ok(value);
    }
    let shown: String = value.chars().take(80).collect();
    Err(ApiError::new(
        StatusCode::BAD_REQUEST,
        format!("{field} {shown:?} is not a name fieldcal stores (letters, digits, `.`, `_` and `-`, 1 to 200 characters, not starting with `.`)"),
        Some(field),
    ))
}

fn checked_opt<'a>(value: &'a Option<String>, field: &str) -> ApiResult<Option<&'a str>> {
    value.as_deref().map(|v| checked_name(v, field)).transpose()
}

/// A JSON endpoint's body: at most [`MAX_JSON_BODY`] bytes (413), in full within the body
/// timeout (408), both as JSON errors.
pub(super) async fn read_json_body(
    s: &AppState,
    headers: &HeaderMap,
    body: Body,
) -> ApiResult<Vec<u8>> {
    let too_large = || {
        ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            format!("the body exceeds the limit of {MAX_JSON_BODY} bytes"),
            Some("body"),
        )
    };
    if headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok())
        .is_some_and(|n| n > MAX_JSON_BODY as u64)
    {
        return Err(too_large());
    }
    let mut stream = body.into_data_stream();
    let mut out = Vec::new();
    let read = async {
        while let Some(chunk) = stream.next().await {
            let chunk = chunk.map_err(|e| {
                ApiError::new(
                    StatusCode::BAD_REQUEST,
                    format!("the body was interrupted: {e}"),
                    Some("body"),
                )
            })?;
            if out.len() + chunk.len() > MAX_JSON_BODY {
                return Err(too_large());
            }
            out.extend_from_slice(&chunk);
        }
        Ok(())
    };
    match tokio::time::timeout(s.body_timeout, read).await {
        Ok(r) => r.map(|()| out),
        Err(_) => Err(body_timed_out(s.body_timeout, "in full")),
    }
}

fn body_timed_out(t: Duration, how: &str) -> ApiError {
    ApiError::new(
        StatusCode::REQUEST_TIMEOUT,
        format!(
            "the body did not arrive {how} within {}",
            humantime::format_duration(t)
        ),
        Some("body"),
    )
}

/// Serve `app` on `listener` until `shutdown`, then finish the requests in flight. Like
/// `axum::serve`, with a header-read timeout: a connection that has not sent a request's
/// headers within `header_read_timeout` (also between kept-alive requests) is closed.
pub async fn serve(
    listener: tokio::net::TcpListener,
    app: Router,
    header_read_timeout: Duration,
    shutdown: impl std::future::Future<Output = ()>,
) -> std::io::Result<()> {
    use hyper_util::rt::{TokioIo, TokioTimer};
    let (stop, stopped) = tokio::sync::watch::channel(());
    let mut connections = tokio::task::JoinSet::new();
    let mut shutdown = std::pin::pin!(shutdown);
    loop {
        let stream = tokio::select! {
            r = listener.accept() => match r {
                Ok((stream, _)) => stream,
                Err(e) if matches!(e.kind(), std::io::ErrorKind::ConnectionAborted | std::io::ErrorKind::ConnectionReset | std::io::ErrorKind::ConnectionRefused) => continue,
                Err(e) => {
                    // Out of file descriptors and the like: wait, as axum::serve does.
                    eprintln!("accepting a connection: {e}");
                    tokio::time::sleep(Duration::from_secs(1)).await;
                    continue;
                }
            },
            () = &mut shutdown => break,
        };
        let service = hyper_util::service::TowerToHyperService::new(app.clone());
        let mut stopped = stopped.clone();
        connections.spawn(async move {
            let mut builder = hyper::server::conn::http1::Builder::new();
            builder
                .timer(TokioTimer::new())
                .header_read_timeout(header_read_timeout);
            let conn = builder.serve_connection(TokioIo::new(stream), service);
            let mut conn = std::pin::pin!(conn);
            tokio::select! {
                _ = conn.as_mut() => {}
                _ = stopped.changed() => {
                    conn.as_mut().graceful_shutdown();
                    let _ = conn.await;
                }
            }
        });
        while connections.try_join_next().is_some() {}
    }
    drop(listener);
    let _ = stop.send(());
    while connections.join_next().await.is_some() {}
    Ok(())
}

pub fn router(state: Arc<AppState>) -> Router {
    Router::new()
        .route("/v1/openapi.json", get(openapi))
        .route(
            "/v1/recordings",
            post(upload)
                .get(list_recordings)
                .layer(DefaultBodyLimit::disable()),
        )
        .route("/v1/recordings/{id}", get(get_recording))
        .route("/v1/jobs", post(create_job).get(list_jobs))
        .route("/v1/jobs/{id}", get(get_job).delete(cancel_job))
        .route("/v1/robots/{robot}/calibration", get(calibration))
        .route("/v1/robots/{robot}/calibration/{name}", get(calibration_at))
        .route(
            "/v1/robots/{robot}/calibration/{name}/history",
            get(calibration_history),
        )
        .route("/v1/tables", get(list_tables))
        .route("/v1/tables/{name}", get(get_table))
        .route("/v1/findings", get(findings))
        .route("/report", get(report))
        .route(
            "/",
            get(|| async { axum::response::Redirect::to("/report") }),
        )
        .fallback(|| async {
            ApiError::new(
                StatusCode::NOT_FOUND,
                "no such endpoint; see /v1/openapi.json",
                None,
            )
        })
        // Any body extractor outside uploads; JSON endpoints read with `read_json_body`.
        .layer(DefaultBodyLimit::max(MAX_JSON_BODY))
        .with_state(state)
}

async fn openapi() -> Json<serde_json::Value> {
    Json(super::openapi::document())
}

/// Streamed upload: written to `DATA/incoming/*.part` while hashed, refused beyond the size
/// limit, validated, then moved under its content hash. Nothing is stored on any refusal.
///
/// `Content-Type: text/csv` uploads a published table instead (`?name=FILE.csv`, optional
/// `&robot=`): checked against the registry's table specs, a bad cell is a 422 naming the
/// column and row.
async fn upload(
    State(s): S,
    headers: HeaderMap,
    Query(q): Query<UploadQuery>,
    body: Body,
) -> ApiResult<Response> {
    authorize(&s, &headers)?;
    let is_csv = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.trim().to_ascii_lowercase().starts_with("text/csv"));
    if is_csv && q.name.as_deref().is_none_or(str::is_empty) {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            "a CSV table upload needs ?name=FILE.csv (its file name)",
            Some("name"),
        ));
    }
    let given = if is_csv { None } else { q.given(&s.registry)? };
    if let Some(len) = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok())
    {
        if len > s.max_upload_bytes {
            return Err(ApiError::new(
                StatusCode::PAYLOAD_TOO_LARGE,
                format!(
                    "the upload is {len} bytes; the limit is {} bytes",
                    s.max_upload_bytes
                ),
                Some("Content-Length"),
            ));
        }
    }
    // Spooled and hashed, and sent on to an object store as it arrives; dropped (a refusal,
    // an error, a client gone) it leaves nothing.
    let (folder, ext) = if is_csv {
        ("tables", "csv")
    } else {
        ("recordings", "mcap")
    };
    let mut upload = s.storage.begin(folder, ext).await?;
    let mut size = 0u64;
    let mut stream = body.into_data_stream();
    let outcome: ApiResult<()> = async {
        loop {
            let next = tokio::time::timeout(s.body_timeout, stream.next())
                .await
                .map_err(|_| body_timed_out(s.body_timeout, "without a pause"))?;
            let Some(chunk) = next else { break };
            let chunk = chunk.map_err(|e| {
                ApiError::new(
                    StatusCode::BAD_REQUEST,
                    format!("the upload was interrupted: {e}"),
                    Some("body"),
                )
            })?;
            size += chunk.len() as u64;
            if size > s.max_upload_bytes {
                return Err(ApiError::new(
                    StatusCode::PAYLOAD_TOO_LARGE,
                    format!(
                        "the upload exceeds the limit of {} bytes",
                        s.max_upload_bytes
                    ),
                    Some("body"),
                ));
            }
            upload.write(&chunk).await?;
        }
        Ok(())
    }
    .await;
    if let Err(e) = outcome {
        if [
            StatusCode::INSUFFICIENT_STORAGE,
            StatusCode::PAYLOAD_TOO_LARGE,
        ]
        .contains(&e.status)
        {
            // Refused while the client is still sending: what was received goes, and the
            // rest is read and dropped (up to DRAIN_BYTES), so that the client reads the
            // error instead of a connection closed under its write (a broken pipe).
            drop(upload);
            let mut drained = 0u64;
            // (A body timeout beyond a day is taken as a day: no Instant overflow.)
            let deadline = tokio::time::Instant::now()
                + s.body_timeout.min(std::time::Duration::from_secs(86_400));
            while drained < DRAIN_BYTES {
                match tokio::time::timeout_at(deadline, stream.next()).await {
                    Ok(Some(Ok(chunk))) => drained += chunk.len() as u64,
                    _ => break,
                }
            }
        }
        return Err(e);
    }
    let (hash, size) = upload.finish().await?;
    if size == 0 {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            "the body is empty; send the MCAP file as the request body",
            Some("body"),
        ));
    }
    let admitted = if is_csv {
        jobs::admit_table(
            &s.store,
            &s.registry,
            &s.storage,
            upload,
            &hash,
            size,
            q.name.as_deref().unwrap_or(""),
            q.robot.as_deref(),
        )
        .await?
    } else {
        jobs::admit(
            &s.store,
            &s.registry,
            &s.storage,
            upload,
            &hash,
            size,
            given.as_ref(),
        )
        .await?
    };
    match admitted {
        Ok((row, new)) => {
            let mut r = (
                if new {
                    StatusCode::CREATED
                } else {
                    StatusCode::OK
                },
                Json(serde_json::json!({ "recording": row, "new": new })),
            )
                .into_response();
            r.headers_mut().insert(
                header::LOCATION,
                HeaderValue::from_str(&format!("/v1/recordings/{}", row.id)).expect("hex"),
            );
            Ok(r)
        }
        Err(rej) => Err(ApiError {
            status: StatusCode::from_u16(rej.status).unwrap_or(StatusCode::UNPROCESSABLE_ENTITY),
            message: rej.message,
            field: rej.field,
        }),
    }
}

#[derive(Deserialize)]
struct UploadQuery {
    name: Option<String>,
    robot: Option<String>,
    /// For a plain rosbag2 recording without fieldcal.trial metadata.
    kind: Option<String>,
    trial_id: Option<String>,
    /// environment.json as JSON text (URL-encoded), for the same.
    environment: Option<String>,
}

impl UploadQuery {
    /// The trial metadata given for an MCAP upload, checked before the body is read.
    fn given(
        &self,
        reg: &fieldcal_analysis::domain::Registry,
    ) -> ApiResult<Option<fieldcal_ingest::recording::Given>> {
        use fieldcal_ingest::recording::Given;
        let bad = |m: String, f: &str| ApiError::new(StatusCode::BAD_REQUEST, m, Some(f));
        match (&self.kind, &self.robot, &self.trial_id) {
            (None, None, None) if self.environment.is_none() => Ok(None),
            (Some(k), Some(r), Some(t)) => {
                reg.domain_of(k).map_err(|e| ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, e.to_string(), Some("kind")))?;
                let env = match &self.environment {
                    Some(e) => Some(fieldcal_ingest::trial::Environment::from_json(e.as_bytes()).map_err(|e| ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, e.to_string(), Some("environment")))?),
                    None => None,
                };
                Given::new(k, r, t, env).map(Some).map_err(|e| ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, e.to_string(), Some("kind")))
            }
            _ => Err(bad("a recording without fieldcal.trial metadata needs all of ?kind=, &robot= and &trial_id= (and &environment= for kinds with walls)".into(), "kind")),
        }
    }
}

#[derive(Deserialize)]
struct RobotQuery {
    robot: Option<String>,
}

async fn list_recordings(
    State(s): S,
    Query(q): Query<RobotQuery>,
) -> ApiResult<Json<serde_json::Value>> {
    Ok(Json(
        serde_json::json!({ "recordings": s.store.recordings(checked_opt(&q.robot, "robot")?).await? }),
    ))
}

async fn get_recording(
    State(s): S,
    UrlPath(id): UrlPath<String>,
) -> ApiResult<Json<serde_json::Value>> {
    checked_name(&id, "id")?;
    let r = s.store.recording(&id).await?.ok_or_else(|| {
        ApiError::new(
            StatusCode::NOT_FOUND,
            format!("no recording {id}"),
            Some("id"),
        )
    })?;
    Ok(Json(
        serde_json::json!({ "recording": r, "validation": s.store.validation(&id).await? }),
    ))
}

async fn create_job(State(s): S, headers: HeaderMap, body: Body) -> ApiResult<Response> {
    authorize(&s, &headers)?;
    let body = read_json_body(&s, &headers, body).await?;
    let v: serde_json::Value = serde_json::from_slice(&body).map_err(|e| {
        ApiError::new(
            StatusCode::BAD_REQUEST,
            format!("the body is not JSON: {e}"),
            Some("body"),
        )
    })?;
    let obj = v.as_object().ok_or_else(|| ApiError::new(StatusCode::BAD_REQUEST, "the body must be an object: {\"recordings\": [ids]}, {\"robot\": name} or {\"all\": true}", Some("body")))?;
    if let Some(k) = obj
        .keys()
        .find(|k| !["recordings", "robot", "kind", "all"].contains(&k.as_str()))
    {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            format!("unknown field `{k}`; known: recordings, robot (with kind), all"),
            Some(k),
        ));
    }
    let what: Vec<&str> = ["recordings", "robot", "all"]
        .into_iter()
        .filter(|k| obj.contains_key(*k))
        .collect();
    if what.len() > 1 {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            format!(
                "give one of recordings, robot and all, not {}",
                what.join(" and ")
            ),
            Some(what[1]),
        ));
    }
    if obj.contains_key("kind") && !obj.contains_key("robot") {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            "`kind` selects one analysis group of a robot: give it with `robot`",
            Some("kind"),
        ));
    }
    let request = if let Some(ids) = obj.get("recordings") {
        let ids = ids.as_array().filter(|a| !a.is_empty()).ok_or_else(|| {
            ApiError::new(
                StatusCode::BAD_REQUEST,
                "`recordings` must be a non-empty array of recording ids",
                Some("recordings"),
            )
        })?;
        for (i, id) in ids.iter().enumerate() {
            let field = format!("recordings[{i}]");
            let id = id.as_str().ok_or_else(|| {
                ApiError::new(
                    StatusCode::BAD_REQUEST,
                    "recording ids are strings",
                    Some(&field),
                )
            })?;
            checked_name(id, &field)?;
            if s.store.recording(id).await?.is_none() {
                return Err(ApiError::new(
                    StatusCode::UNPROCESSABLE_ENTITY,
                    format!("no recording {id}"),
                    Some(&format!("recordings[{i}]")),
                ));
            }
        }
        serde_json::json!({ "recordings": ids })
    } else if let Some(robot) = obj.get("robot") {
        let robot = robot.as_str().ok_or_else(|| {
            ApiError::new(
                StatusCode::BAD_REQUEST,
                "`robot` is a string",
                Some("robot"),
            )
        })?;
        checked_name(robot, "robot")?;
        let rows = s.store.recordings(Some(robot)).await?;
        if rows.is_empty() {
            return Err(ApiError::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                format!("no recordings of robot {robot}"),
                Some("robot"),
            ));
        }
        match obj.get("kind") {
            None => serde_json::json!({ "robot": robot }),
            Some(kind) => {
                let kind = kind.as_str().ok_or_else(|| {
                    ApiError::new(StatusCode::BAD_REQUEST, "`kind` is a string", Some("kind"))
                })?;
                if !rows.iter().any(|r| r.kind == kind) {
                    let mut have: Vec<&str> = rows.iter().map(|r| r.kind.as_str()).collect();
                    have.sort();
                    have.dedup();
                    return Err(ApiError::new(
                        StatusCode::UNPROCESSABLE_ENTITY,
                        format!(
                            "robot {robot} has no recordings of kind `{kind}` (it has {})",
                            have.join(", ")
                        ),
                        Some("kind"),
                    ));
                }
                serde_json::json!({ "robot": robot, "kind": kind })
            }
        }
    } else if obj.get("all") == Some(&serde_json::Value::Bool(true)) {
        serde_json::json!({ "all": true })
    } else {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            "say what to analyse: {\"recordings\": [ids]}, {\"robot\": name} or {\"all\": true}",
            Some("body"),
        ));
    };
    let id = new_job_id();
    s.store.create_job(&id, &request).await?;
    s.wake.notify_one();
    let job = s.store.job(&id).await?;
    let mut r = (
        StatusCode::ACCEPTED,
        Json(serde_json::json!({ "job": job })),
    )
        .into_response();
    r.headers_mut().insert(
        header::LOCATION,
        HeaderValue::from_str(&format!("/v1/jobs/{id}")).expect("ascii"),
    );
    Ok(r)
}

async fn list_jobs(State(s): S) -> ApiResult<Json<serde_json::Value>> {
    Ok(Json(serde_json::json!({ "jobs": s.store.jobs().await? })))
}

async fn get_job(State(s): S, UrlPath(id): UrlPath<String>) -> ApiResult<Json<serde_json::Value>> {
    checked_name(&id, "id")?;
    let j =
        s.store.job(&id).await?.ok_or_else(|| {
            ApiError::new(StatusCode::NOT_FOUND, format!("no job {id}"), Some("id"))
        })?;
    Ok(Json(serde_json::json!({ "job": j })))
}

async fn cancel_job(
    State(s): S,
    headers: HeaderMap,
    UrlPath(id): UrlPath<String>,
) -> ApiResult<Json<serde_json::Value>> {
    authorize(&s, &headers)?;
    checked_name(&id, "id")?;
    match s.store.cancel_job(&id).await? {
        None => Err(ApiError::new(
            StatusCode::NOT_FOUND,
            format!("no job {id}"),
            Some("id"),
        )),
        Some((j, true)) => Ok(Json(serde_json::json!({ "job": j }))),
        Some((j, false)) => Err(ApiError::new(
            StatusCode::CONFLICT,
            format!(
                "job {id} has already ended ({}); nothing to cancel",
                j.status
            ),
            Some("id"),
        )),
    }
}

/// A JSON response with a strong ETag over its bytes; 304 when the client has it.
fn with_etag(headers: &HeaderMap, value: serde_json::Value) -> Response {
    let body = serde_json::to_vec(&value).expect("serialisable");
    let tag = format!("\"{}\"", &hex(&Sha256::digest(&body))[..32]);
    let hit = headers
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.split(',').any(|t| t.trim() == tag || t.trim() == "*"));
    let mut r = if hit {
        StatusCode::NOT_MODIFIED.into_response()
    } else {
        ([(header::CONTENT_TYPE, "application/json")], body).into_response()
    };
    r.headers_mut()
        .insert(header::ETAG, HeaderValue::from_str(&tag).expect("hex"));
    r.headers_mut()
        .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    r
}

async fn calibration(
    State(s): S,
    headers: HeaderMap,
    UrlPath(robot): UrlPath<String>,
) -> ApiResult<Response> {
    checked_name(&robot, "robot")?;
    let c = s.store.constants_in_force(&robot).await?;
    if c.is_empty() && !s.store.robots().await?.contains(&robot) {
        return Err(ApiError::new(
            StatusCode::NOT_FOUND,
            format!("no robot {robot}"),
            Some("robot"),
        ));
    }
    Ok(with_etag(
        &headers,
        serde_json::json!({ "robot": robot, "constants": c }),
    ))
}

#[derive(Deserialize)]
struct AtQuery {
    at: Option<String>,
}

async fn calibration_at(
    State(s): S,
    headers: HeaderMap,
    UrlPath((robot, name)): UrlPath<(String, String)>,
    Query(q): Query<AtQuery>,
) -> ApiResult<Response> {
    checked_name(&robot, "robot")?;
    checked_name(&name, "name")?;
    let at = match &q.at {
        Some(t) => Some(canonical_time(humantime::parse_rfc3339_weak(t).map_err(
            |e| {
                ApiError::new(
                    StatusCode::BAD_REQUEST,
                    format!("`{t}` is not an RFC 3339 time: {e}"),
                    Some("at"),
                )
            },
        )?)),
        None => None,
    };
    let c = s
        .store
        .constant_at(&robot, &name, at.as_deref())
        .await?
        .ok_or_else(|| {
            ApiError::new(
                StatusCode::NOT_FOUND,
                match &q.at {
                    Some(t) => format!("no version of {name} for {robot} was in force at {t}"),
                    None => format!("no constant {name} for {robot}"),
                },
                Some(if q.at.is_some() { "at" } else { "name" }),
            )
        })?;
    Ok(with_etag(
        &headers,
        serde_json::to_value(c).map_err(anyhow::Error::from)?,
    ))
}

async fn calibration_history(
    State(s): S,
    UrlPath((robot, name)): UrlPath<(String, String)>,
) -> ApiResult<Json<serde_json::Value>> {
    checked_name(&robot, "robot")?;
    checked_name(&name, "name")?;
    let versions = s.store.constant_history(&robot, &name).await?;
    if versions.is_empty() {
        return Err(ApiError::new(
            StatusCode::NOT_FOUND,
            format!("no constant {name} for {robot}"),
            Some("name"),
        ));
    }
    Ok(Json(
        serde_json::json!({ "robot": robot, "name": name, "versions": versions, "drift": s.store.drift(&robot, &name).await? }),
    ))
}

/// Tables of the newest analyses: name → (robot, kind, parquet path, csv path), the paths
/// relative to the storage ([`super::storage::Storage::local_copy`] gives a file).
async fn tables(s: &AppState) -> ApiResult<Vec<(String, String, String, String, String)>> {
    let mut out = Vec::new();
    for (robot, kind, _doc, tables) in s.store.latest_analyses().await? {
        for (name, p) in tables.as_object().into_iter().flatten() {
            let Some(p) = p.as_str() else { continue };
            if !p.ends_with(".parquet") {
                continue;
            }
            out.push((
                name.clone(),
                robot.clone(),
                kind.clone(),
                p.to_string(),
                format!("{}.csv", p.trim_end_matches(".parquet")),
            ));
        }
    }
    Ok(out)
}

async fn list_tables(State(s): S) -> ApiResult<Json<serde_json::Value>> {
    let t: Vec<serde_json::Value> = tables(&s).await?.into_iter().map(|(n, r, k, _, _)| serde_json::json!({ "name": n, "robot": r, "kind": k, "formats": ["csv", "parquet", "json"] })).collect();
    Ok(Json(serde_json::json!({ "tables": t })))
}

#[derive(Deserialize)]
struct TableQuery {
    format: Option<String>,
    robot: Option<String>,
}

async fn get_table(
    State(s): S,
    UrlPath(name): UrlPath<String>,
    Query(q): Query<TableQuery>,
) -> ApiResult<Response> {
    checked_name(&name, "name")?;
    checked_opt(&q.robot, "robot")?;
    let all = tables(&s).await?;
    let matching: Vec<_> = all
        .iter()
        .filter(|t| t.0 == name && q.robot.as_ref().is_none_or(|r| &t.1 == r))
        .collect();
    let t = match matching.as_slice() {
        [] => {
            return Err(ApiError::new(
                StatusCode::NOT_FOUND,
                format!(
                    "no table {name}{}; GET /v1/tables lists them",
                    q.robot
                        .as_ref()
                        .map(|r| format!(" for robot {r}"))
                        .unwrap_or_default()
                ),
                Some("name"),
            ))
        }
        [one] => *one,
        _ => {
            return Err(ApiError::new(
                StatusCode::BAD_REQUEST,
                format!("table {name} exists for several robots; add ?robot=…"),
                Some("robot"),
            ))
        }
    };
    let format = q.format.as_deref().unwrap_or("csv");
    // The stored files, resolved (from an object store: copied to the cache) only for the
    // format asked for.
    let parquet = || s.storage.local_copy(&t.3);
    match format {
        "csv" => {
            // Large tables are stored as Parquet only: their CSV is made on request.
            let csv = match s.storage.local_copy(&t.4).await {
                Ok(p) if tokio::fs::try_exists(&p).await.unwrap_or(false) => Some(p),
                _ => None,
            };
            let body = if let Some(csv) = csv {
                tokio::fs::read(&csv).await?
            } else {
                let pq = parquet().await?;
                tokio::task::spawn_blocking(move || {
                    fieldcal_analysis::measured::Table::read_written(&pq)?.to_csv_bytes()
                })
                .await
                .map_err(anyhow::Error::from)?
                .map_err(anyhow::Error::from)?
            };
            Ok(([(header::CONTENT_TYPE, "text/csv; charset=utf-8")], body).into_response())
        }
        "parquet" => Ok((
            [(header::CONTENT_TYPE, "application/vnd.apache.parquet")],
            tokio::fs::read(parquet().await?).await?,
        )
            .into_response()),
        "json" => {
            let pq = parquet().await?;
            let rows = tokio::task::spawn_blocking(move || json_rows(&pq))
                .await
                .map_err(anyhow::Error::from)?
                .map_err(anyhow::Error::from)?;
            Ok(
                Json(serde_json::json!({ "name": name, "robot": t.1, "kind": t.2, "rows": rows }))
                    .into_response(),
            )
        }
        other => Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            format!("format `{other}`: csv, parquet or json"),
            Some("format"),
        )),
    }
}

/// A stored table's rows as JSON objects; a table without rows is `[]` (issue 10: it was a 500).
fn json_rows(
    parquet: &std::path::Path,
) -> fieldcal_analysis::Result<Vec<serde_json::Map<String, serde_json::Value>>> {
    fieldcal_analysis::measured::Table::read_written(parquet).map(|t| t.to_json_rows())
}

#[cfg(test)]
#[test]
fn an_empty_table_is_an_empty_json_array() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("t.csv");
    // A stored table is named by its Parquet path; its CSV copy is read when there is one.
    let pq = dir.path().join("t.parquet");
    std::fs::write(&p, "a,b\n").unwrap();
    assert_eq!(json_rows(&pq).unwrap().len(), 0);
    std::fs::write(&p, "a,b\n1,x\n").unwrap();
    let rows = json_rows(&pq).unwrap();
    assert_eq!(
        (rows.len(), rows[0]["a"].as_f64(), rows[0]["b"].as_str()),
        (1, Some(1.0), Some("x"))
    );
}

async fn findings(State(s): S, Query(q): Query<RobotQuery>) -> ApiResult<Json<serde_json::Value>> {
    Ok(Json(
        serde_json::json!({ "findings": s.store.findings(checked_opt(&q.robot, "robot")?).await? }),
    ))
}

async fn report(State(s): S) -> ApiResult<Html<String>> {
    Ok(Html(build_report(&s).await?))
}

/// The report page: one section per stored analysis (the domain's own section, in registry
/// order), the findings, the constants in force.
pub async fn build_report(s: &AppState) -> ApiResult<String> {
    use super::report::*;
    let mut sections = Vec::new();
    let mut engine = env!("CARGO_PKG_VERSION").to_string();
    let mut analyses = s.store.latest_analyses().await?;
    // In registry order, then robot.
    let order = |kind: &str| {
        s.registry
            .domain_of(kind)
            .map(|(i, _)| i)
            .unwrap_or(usize::MAX)
    };
    analyses.sort_by(|a, b| (order(&a.1), &a.0).cmp(&(order(&b.1), &b.0)));
    for (robot, _kind, doc, tables) in analyses {
        if let Some(e) = doc["engine_version"].as_str() {
            engine = e.to_string();
        }
        let section: Option<ReportSection> =
            serde_json::from_value(doc["report_section"].clone()).ok();
        let text = match tables["report"].as_str() {
            Some(p) => match s.storage.local_copy(p).await {
                Ok(path) => tokio::fs::read_to_string(path).await.ok(),
                Err(_) => None,
            },
            None => None,
        };
        sections.push(domain_section(&robot, section.as_ref(), text.as_deref()));
    }
    sections.push(findings_table(&s.store.findings(None).await?));
    for robot in s.store.robots().await? {
        let c = s.store.constants_in_force(&robot).await?;
        if !c.is_empty() {
            sections.push(constants_table(&robot, &c));
            let mut drifts = Vec::new();
            for k in &c {
                drifts.push(s.store.drift(&robot, &k.name).await?);
            }
            sections.push(history_section(&robot, &c, &drifts));
        }
    }
    Ok(page(&sections, &engine, &super::store::now()))
}
