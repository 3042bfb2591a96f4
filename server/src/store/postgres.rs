//! The shared catalogue in PostgreSQL: any number of replicas on one database.
//!
//! - Schema: created and migrated at connect, under an advisory lock so that replicas starting
//!   together migrate once; `sa6d_schema_version` records what was applied.
//! - Every change that invalidates a cached model (`save_model`, `delete`) sends
//!   `NOTIFY sa6d_objects, '<object_id>'` in its own transaction, so it is seen exactly when it
//!   commits. One connection per replica LISTENs; when it drops, the store reports unhealthy and
//!   reconnects, and once LISTEN is back subscribers are told to drop everything (notifications
//!   may have been missed).
//! - A registration lease is a session advisory lock on a connection taken out of the pool:
//!   if the replica dies, the database closes the connection and the lock is gone.
//! - TLS (rustls) when the URL says `sslmode=require`, trusting the web PKI roots and, with
//!   `sslrootcert=FILE` (PEM), the certificates in that file (a managed database's own CA).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use deadpool_postgres::{Manager, ManagerConfig, Pool, RecyclingMethod, Runtime};
use futures::StreamExt;
use tokio::sync::broadcast;
use tokio_postgres::config::SslMode;
use tokio_postgres::{AsyncMessage, NoTls, Row};

use super::format::{Labels, ObjectMeta, ReferenceRecord};
use super::{
    being_registered, catalogue_full, not_found, too_many_references, Change, ListFilter,
    LocalLeases, ModelSummary, ObjectRecord, ObjectStore, RegistrationLease, StoredModel,
};
use crate::engine::contract::RegisterReport;
use crate::error::{Error, Result};

/// The NOTIFY channel of model changes.
const CHANNEL: &str = "sa6d_objects";
/// Connections per replica: estimates need one only on a cold model, registrations hold one.
const POOL_SIZE: usize = 16;
/// How long a request waits for a connection before the database counts as unavailable.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);
/// Pause between attempts to re-establish the LISTEN connection.
const RELISTEN_PAUSE: Duration = Duration::from_millis(500);
/// Advisory-lock key of schema migration (any constant unlikely to collide with other users).
const MIGRATION_LOCK: i64 = 0x5A6D_0001;
/// Advisory-lock key that serialises creates, so that the object limit is exact.
const CREATE_LOCK: i64 = 0x5A6D_0002;

/// Schema migrations in order; entry `n` brings the schema to version `n + 1`.
const MIGRATIONS: &[&str] = &[r#"
CREATE TABLE sa6d_objects (
    object_id text PRIMARY KEY,
    display_name text NOT NULL,
    labels jsonb NOT NULL DEFAULT '{}',
    created_unix_ms bigint NOT NULL,
    reference_count integer NOT NULL DEFAULT 0,
    model_version bigint NOT NULL DEFAULT 0,
    engine_model_version integer,
    report jsonb,
    model bytea,
    model_bytes bigint NOT NULL DEFAULT 0
);
CREATE TABLE sa6d_references (
    object_id text NOT NULL REFERENCES sa6d_objects ON DELETE CASCADE,
    idx integer NOT NULL,
    record bytea NOT NULL,
    PRIMARY KEY (object_id, idx)
);
"#];

/// Columns of an [`ObjectRecord`], in the order [`record_of`] reads them.
const RECORD_COLUMNS: &str = "object_id, display_name, labels, created_unix_ms, reference_count, \
     model_version, engine_model_version, report, model_bytes";

/// The PostgreSQL catalogue.
pub struct PgStore {
    pool: Pool,
    changes: broadcast::Sender<Change>,
    /// True while the LISTEN connection is up (changes are being heard).
    listening: Arc<AtomicBool>,
    leases: LocalLeases,
    listener: tokio::task::JoinHandle<()>,
}

impl Drop for PgStore {
    fn drop(&mut self) {
        self.listener.abort();
    }
}

/// How connections are secured, from the URL's `sslmode`.
#[derive(Clone)]
enum Tls {
    Off,
    Rustls(tokio_postgres_rustls::MakeRustlsConnect),
}

/// Splits libpq's `sslrootcert=FILE` out of a URL's query, which tokio-postgres does not parse.
fn split_root_cert(url: &str) -> (String, Option<String>) {
    let Some((base, query)) = url.split_once('?') else {
        return (url.to_owned(), None);
    };
    let mut root_cert = None;
    let kept: Vec<&str> = query
        .split('&')
        .filter(|p| match p.strip_prefix("sslrootcert=") {
            Some(file) => {
                root_cert = Some(file.to_owned());
                false
            }
            None => true,
        })
        .collect();
    let url = if kept.is_empty() {
        base.to_owned()
    } else {
        format!("{base}?{}", kept.join("&"))
    };
    (url, root_cert)
}

fn tls_for(config: &tokio_postgres::Config, root_cert: Option<&str>) -> Result<Tls> {
    if config.get_ssl_mode() != SslMode::Require {
        return Ok(Tls::Off);
    }
    let mut roots = rustls::RootCertStore {
        roots: webpki_roots::TLS_SERVER_ROOTS.to_vec(),
    };
    if let Some(file) = root_cert {
        use rustls::pki_types::pem::PemObject;
        let bad = |e: String| Error::invalid("store", format!("sslrootcert {file}: {e}"));
        let certs = rustls::pki_types::CertificateDer::pem_file_iter(file)
            .map_err(|e| bad(e.to_string()))?
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|e| bad(e.to_string()))?;
        if certs.is_empty() {
            return Err(bad("no certificate in the file".into()));
        }
        for cert in certs {
            roots.add(cert).map_err(|e| bad(e.to_string()))?;
        }
    }
    // ring, as everywhere in this server (see `api::run::start`).
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let client = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(|e| Error::Internal(format!("TLS set-up: {e}")))?
        .with_root_certificates(roots)
        .with_no_client_auth();
    Ok(Tls::Rustls(tokio_postgres_rustls::MakeRustlsConnect::new(
        client,
    )))
}

/// A database failure: unreachable or overloaded counts as not ready, anything else internal.
fn db_error(e: tokio_postgres::Error) -> Error {
    if e.is_closed() || e.as_db_error().is_none() {
        Error::NotReady(format!("database unavailable: {e}"))
    } else {
        Error::Internal(format!("database: {e}"))
    }
}

fn pool_error(e: deadpool_postgres::PoolError) -> Error {
    Error::NotReady(format!("database unavailable: {e}"))
}

/// The URL without its password, for logs and errors.
pub fn redacted(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(scheme), Some(at)) if at > scheme => {
            let userinfo = &url[scheme + 3..at];
            let user = userinfo.split(':').next().unwrap_or_default();
            format!("{}{user}@{}", &url[..scheme + 3], &url[at + 1..])
        }
        _ => url.to_owned(),
    }
}

impl PgStore {
    /// Connects, creates or migrates the schema, and starts listening for changes.
    pub async fn connect(url: &str) -> Result<Self> {
        let (driver_url, root_cert) = split_root_cert(url);
        let config: tokio_postgres::Config = driver_url
            .parse()
            .map_err(|e| Error::invalid("store", format!("{}: {e}", redacted(url))))?;
        let tls = tls_for(&config, root_cert.as_deref())?;
        let manager_config = ManagerConfig {
            recycling_method: RecyclingMethod::Fast,
        };
        let manager = match tls.clone() {
            Tls::Off => Manager::from_config(config.clone(), NoTls, manager_config),
            Tls::Rustls(t) => Manager::from_config(config.clone(), t, manager_config),
        };
        let pool = Pool::builder(manager)
            .max_size(POOL_SIZE)
            .runtime(Runtime::Tokio1)
            .wait_timeout(Some(CONNECT_TIMEOUT))
            .create_timeout(Some(CONNECT_TIMEOUT))
            .recycle_timeout(Some(CONNECT_TIMEOUT))
            .build()
            .map_err(|e| Error::Internal(format!("database pool: {e}")))?;
        let mut client = pool.get().await.map_err(|e| {
            Error::NotReady(format!("cannot reach database {}: {e}", redacted(url)))
        })?;
        migrate(&mut client).await?;
        drop(client);
        let changes = broadcast::channel(1024).0;
        let listening = Arc::new(AtomicBool::new(false));
        let mut listen_config = config;
        // A dead database must be noticed on an idle connection too.
        listen_config.keepalives_idle(Duration::from_secs(10));
        let listener = tokio::spawn(listen(
            listen_config,
            tls,
            changes.clone(),
            listening.clone(),
        ));
        let store = Self {
            pool,
            changes,
            listening,
            leases: LocalLeases::default(),
            listener,
        };
        // Serve only once changes are heard, so that nothing is cached unwatched.
        let deadline = tokio::time::Instant::now() + CONNECT_TIMEOUT;
        while !store.listening.load(Ordering::SeqCst) {
            if tokio::time::Instant::now() > deadline {
                return Err(Error::NotReady(format!(
                    "cannot LISTEN on database {}",
                    redacted(url)
                )));
            }
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
        Ok(store)
    }

    async fn client(&self) -> Result<deadpool_postgres::Object> {
        self.pool.get().await.map_err(pool_error)
    }
}

/// Applies the migrations the database lacks, once across replicas.
async fn migrate(client: &mut deadpool_postgres::Object) -> Result<()> {
    let tx = client.transaction().await.map_err(db_error)?;
    tx.execute("SELECT pg_advisory_xact_lock($1)", &[&MIGRATION_LOCK])
        .await
        .map_err(db_error)?;
    tx.batch_execute("CREATE TABLE IF NOT EXISTS sa6d_schema_version (version integer NOT NULL)")
        .await
        .map_err(db_error)?;
    let current: i32 = tx
        .query_one(
            "SELECT COALESCE(max(version), 0) FROM sa6d_schema_version",
            &[],
        )
        .await
        .map_err(db_error)?
        .get(0);
    let known = MIGRATIONS.len() as i32;
    if current > known {
        return Err(Error::Internal(format!(
            "database schema version {current} is newer than this build's {known}; upgrade the server"
        )));
    }
    for (n, sql) in MIGRATIONS.iter().enumerate().skip(current as usize) {
        tx.batch_execute(sql).await.map_err(db_error)?;
        tx.execute(
            "INSERT INTO sa6d_schema_version (version) VALUES ($1)",
            &[&(n as i32 + 1)],
        )
        .await
        .map_err(db_error)?;
        tracing::info!(version = n + 1, "database schema migrated");
    }
    tx.commit().await.map_err(db_error)
}

/// Keeps one LISTEN connection up for the life of the store, forwarding notifications.
async fn listen(
    config: tokio_postgres::Config,
    tls: Tls,
    changes: broadcast::Sender<Change>,
    listening: Arc<AtomicBool>,
) {
    loop {
        let result = match tls.clone() {
            Tls::Off => listen_once(&config, NoTls, &changes, &listening).await,
            Tls::Rustls(t) => listen_once(&config, t, &changes, &listening).await,
        };
        // Cached models keep answering while the connection is down (the replica reports
        // unready meanwhile); what was missed is dropped when LISTEN is back (`listen_once`).
        listening.store(false, Ordering::SeqCst);
        if let Err(e) = result {
            tracing::warn!(error = %e, "database change notifications interrupted; reconnecting");
        }
        tokio::time::sleep(RELISTEN_PAUSE).await;
    }
}

async fn listen_once<T>(
    config: &tokio_postgres::Config,
    tls: T,
    changes: &broadcast::Sender<Change>,
    listening: &AtomicBool,
) -> std::result::Result<(), tokio_postgres::Error>
where
    T: tokio_postgres::tls::MakeTlsConnect<tokio_postgres::Socket>,
    T::Stream: Send + 'static,
{
    let (client, mut connection) = config.connect(tls).await?;
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
    // The connection only makes progress while polled; notifications arrive through it.
    let driver = tokio::spawn(async move {
        let mut messages = futures::stream::poll_fn(move |cx| connection.poll_message(cx));
        while let Some(message) = messages.next().await {
            // The receiver goes only when listen_once returns.
            let _ = tx.send(message?);
        }
        Ok(())
    });
    client.batch_execute(&format!("LISTEN {CHANNEL}")).await?;
    listening.store(true, Ordering::SeqCst);
    // Anything cached before LISTEN took effect may be stale.
    let _ = changes.send(Change::Everything);
    while let Some(message) = rx.recv().await {
        if let AsyncMessage::Notification(n) = message {
            let _ = changes.send(Change::from_payload(n.payload()));
        }
    }
    drop(client);
    match driver.await {
        Ok(result) => result,
        Err(_) => Ok(()),
    }
}

/// Tells every replica (this one included) about a change when `tx` commits.
async fn notify(tx: &deadpool_postgres::Transaction<'_>, change: &Change) -> Result<()> {
    tx.execute(
        "SELECT pg_notify($1, $2)",
        &[&CHANNEL, &change.to_payload()],
    )
    .await
    .map_err(db_error)?;
    Ok(())
}

/// Reads a row of [`RECORD_COLUMNS`].
fn record_of(row: &Row) -> Result<ObjectRecord> {
    let labels: serde_json::Value = row.get(2);
    let labels: Labels = serde_json::from_value(labels)
        .map_err(|e| Error::Internal(format!("stored labels do not decode: {e}")))?;
    let report: Option<serde_json::Value> = row.get(7);
    let model = match report {
        None => None,
        Some(report) => Some(ModelSummary {
            model_version: row.get::<_, i64>(5) as u64,
            engine_model_version: row.get::<_, Option<i32>>(6).unwrap_or_default() as u32,
            report: report_of(report)?,
            stored_bytes: row.get::<_, i64>(8) as u64,
        }),
    };
    Ok(ObjectRecord {
        meta: ObjectMeta {
            object_id: row.get(0),
            display_name: row.get(1),
            labels,
            created_unix_ms: row.get::<_, i64>(3) as u64,
        },
        reference_count: row.get::<_, i32>(4) as usize,
        model,
    })
}

/// Reads a stored report; rows written before a field existed decode with its default.
fn report_of(json: serde_json::Value) -> Result<RegisterReport> {
    serde_json::from_value(json)
        .map_err(|e| Error::Internal(format!("stored report does not decode: {e}")))
}

fn labels_json(labels: &Labels) -> serde_json::Value {
    serde_json::to_value(labels).expect("a string map is JSON")
}

/// A stable 64-bit key of an object's registration lock (FNV-1a of a prefixed id).
fn lease_key(object_id: &str) -> i64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in b"sa6d-register:".iter().chain(object_id.as_bytes()) {
        h ^= u64::from(*b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h as i64
}

/// A registration lease: the in-process one and a session advisory lock held by a connection
/// that never goes back to the pool (closing it is what releases the lock, however we stop).
struct PgLease {
    _local: super::LocalLease,
    _client: deadpool_postgres::ClientWrapper,
}

impl RegistrationLease for PgLease {}

#[async_trait::async_trait]
impl ObjectStore for PgStore {
    fn kind(&self) -> &'static str {
        "postgres"
    }

    async fn create(&self, meta: ObjectMeta, max_objects: usize) -> Result<ObjectRecord> {
        let mut client = self.client().await?;
        let tx = client.transaction().await.map_err(db_error)?;
        tx.execute("SELECT pg_advisory_xact_lock($1)", &[&CREATE_LOCK])
            .await
            .map_err(db_error)?;
        let count: i64 = tx
            .query_one("SELECT count(*) FROM sa6d_objects", &[])
            .await
            .map_err(db_error)?
            .get(0);
        if count as usize >= max_objects {
            return Err(catalogue_full(max_objects));
        }
        let row = tx
            .query_opt(
                &format!(
                    "INSERT INTO sa6d_objects (object_id, display_name, labels, created_unix_ms) \
                     VALUES ($1, $2, $3, $4) ON CONFLICT DO NOTHING RETURNING {RECORD_COLUMNS}"
                ),
                &[
                    &meta.object_id,
                    &meta.display_name,
                    &labels_json(&meta.labels),
                    &(meta.created_unix_ms as i64),
                ],
            )
            .await
            .map_err(db_error)?
            .ok_or_else(|| Error::AlreadyExists(format!("object {}", meta.object_id)))?;
        tx.commit().await.map_err(db_error)?;
        record_of(&row)
    }

    async fn get(&self, object_id: &str) -> Result<ObjectRecord> {
        let client = self.client().await?;
        let row = client
            .query_opt(
                &format!("SELECT {RECORD_COLUMNS} FROM sa6d_objects WHERE object_id = $1"),
                &[&object_id],
            )
            .await
            .map_err(db_error)?
            .ok_or_else(|| not_found(object_id))?;
        record_of(&row)
    }

    async fn list(
        &self,
        after: Option<&str>,
        limit: usize,
        filter: ListFilter,
    ) -> Result<Vec<ObjectRecord>> {
        let (condition, engine_version) = match filter {
            ListFilter::All => ("TRUE", None),
            ListFilter::Registered {
                engine_model_version,
            } => (
                "report IS NOT NULL AND engine_model_version = $3",
                Some(engine_model_version as i32),
            ),
            ListFilter::Collecting {
                engine_model_version,
            } => (
                "(report IS NULL OR engine_model_version IS DISTINCT FROM $3)",
                Some(engine_model_version as i32),
            ),
        };
        let sql = format!(
            "SELECT {RECORD_COLUMNS} FROM sa6d_objects \
             WHERE ($1::text IS NULL OR object_id > $1) AND ($3::integer IS NULL OR {condition}) \
             ORDER BY object_id LIMIT $2"
        );
        let client = self.client().await?;
        let rows = client
            .query(&sql, &[&after, &(limit as i64), &engine_version])
            .await
            .map_err(db_error)?;
        rows.iter().map(record_of).collect()
    }

    async fn count(&self) -> Result<usize> {
        let client = self.client().await?;
        let n: i64 = client
            .query_one("SELECT count(*) FROM sa6d_objects", &[])
            .await
            .map_err(db_error)?
            .get(0);
        Ok(n as usize)
    }

    async fn update(
        &self,
        object_id: &str,
        display_name: Option<String>,
        labels: Option<Labels>,
    ) -> Result<ObjectRecord> {
        let client = self.client().await?;
        let labels = labels.as_ref().map(labels_json);
        let row = client
            .query_opt(
                &format!(
                    "UPDATE sa6d_objects SET display_name = COALESCE($2, display_name), \
                     labels = COALESCE($3, labels) WHERE object_id = $1 RETURNING {RECORD_COLUMNS}"
                ),
                &[&object_id, &display_name, &labels],
            )
            .await
            .map_err(db_error)?
            .ok_or_else(|| not_found(object_id))?;
        record_of(&row)
    }

    async fn add_references(
        &self,
        object_id: &str,
        references: Vec<ReferenceRecord>,
        max_references: usize,
    ) -> Result<usize> {
        let mut client = self.client().await?;
        let tx = client.transaction().await.map_err(db_error)?;
        let before: i32 = tx
            .query_opt(
                "SELECT reference_count FROM sa6d_objects WHERE object_id = $1 FOR UPDATE",
                &[&object_id],
            )
            .await
            .map_err(db_error)?
            .ok_or_else(|| not_found(object_id))?
            .get(0);
        let total = before as usize + references.len();
        if total > max_references {
            return Err(too_many_references(total, max_references));
        }
        let insert = tx
            .prepare("INSERT INTO sa6d_references (object_id, idx, record) VALUES ($1, $2, $3)")
            .await
            .map_err(db_error)?;
        for (n, r) in references.iter().enumerate() {
            let bytes = super::format::encode_reference_row(r);
            tx.execute(&insert, &[&object_id, &(before + n as i32), &bytes])
                .await
                .map_err(db_error)?;
        }
        tx.execute(
            "UPDATE sa6d_objects SET reference_count = $2 WHERE object_id = $1",
            &[&object_id, &(total as i32)],
        )
        .await
        .map_err(db_error)?;
        tx.commit().await.map_err(db_error)?;
        Ok(total)
    }

    async fn references(&self, object_id: &str) -> Result<Vec<ReferenceRecord>> {
        let client = self.client().await?;
        let rows = client
            .query(
                "SELECT idx, record FROM sa6d_references WHERE object_id = $1 ORDER BY idx",
                &[&object_id],
            )
            .await
            .map_err(db_error)?;
        if rows.is_empty() {
            // Tell a missing object from one without references.
            self.get(object_id).await?;
        }
        rows.iter()
            .map(|row| {
                let idx: i32 = row.get(0);
                super::format::decode_reference_row(row.get::<_, &[u8]>(1)).map_err(|e| {
                    Error::Internal(format!(
                        "stored reference {idx} of object {object_id} does not decode: {e}"
                    ))
                })
            })
            .collect()
    }

    async fn save_model(
        &self,
        object_id: &str,
        engine_model_version: u32,
        report: RegisterReport,
        bytes: Vec<u8>,
    ) -> Result<u64> {
        let report = serde_json::to_value(report)
            .map_err(|e| Error::Internal(format!("report does not serialize: {e}")))?;
        let mut client = self.client().await?;
        let tx = client.transaction().await.map_err(db_error)?;
        let version: i64 = tx
            .query_opt(
                "UPDATE sa6d_objects SET model = $2, model_bytes = $3, report = $4, \
                 engine_model_version = $5, model_version = model_version + 1 \
                 WHERE object_id = $1 RETURNING model_version",
                &[
                    &object_id,
                    &bytes,
                    &(bytes.len() as i64),
                    &report,
                    &(engine_model_version as i32),
                ],
            )
            .await
            .map_err(db_error)?
            .ok_or_else(|| not_found(object_id))?
            .get(0);
        let change = Change::Model {
            object_id: object_id.to_owned(),
            model_version: version as u64,
        };
        notify(&tx, &change).await?;
        tx.commit().await.map_err(db_error)?;
        Ok(version as u64)
    }

    async fn load_model(&self, object_id: &str) -> Result<Option<StoredModel>> {
        let client = self.client().await?;
        let row = client
            .query_opt(
                "SELECT model_version, engine_model_version, report, model \
                 FROM sa6d_objects WHERE object_id = $1",
                &[&object_id],
            )
            .await
            .map_err(db_error)?
            .ok_or_else(|| not_found(object_id))?;
        let (Some(report), Some(bytes)) = (
            row.get::<_, Option<serde_json::Value>>(2),
            row.get::<_, Option<Vec<u8>>>(3),
        ) else {
            return Ok(None);
        };
        Ok(Some(StoredModel {
            model_version: row.get::<_, i64>(0) as u64,
            engine_model_version: row.get::<_, Option<i32>>(1).unwrap_or_default() as u32,
            report: report_of(report)?,
            bytes,
        }))
    }

    async fn delete(&self, object_id: &str) -> Result<()> {
        let mut client = self.client().await?;
        let tx = client.transaction().await.map_err(db_error)?;
        let n = tx
            .execute(
                "DELETE FROM sa6d_objects WHERE object_id = $1",
                &[&object_id],
            )
            .await
            .map_err(db_error)?;
        if n == 0 {
            return Err(not_found(object_id));
        }
        notify(&tx, &Change::Deleted(object_id.to_owned())).await?;
        tx.commit().await.map_err(db_error)
    }

    async fn lease_registration(&self, object_id: &str) -> Result<Box<dyn RegistrationLease>> {
        let local = self.leases.take(object_id)?;
        let client = self.client().await?;
        let locked: bool = client
            .query_one("SELECT pg_try_advisory_lock($1)", &[&lease_key(object_id)])
            .await
            .map_err(db_error)?
            .get(0);
        if !locked {
            return Err(being_registered(object_id));
        }
        Ok(Box::new(PgLease {
            _local: local,
            _client: deadpool_postgres::Object::take(client),
        }))
    }

    fn subscribe(&self) -> broadcast::Receiver<Change> {
        self.changes.subscribe()
    }

    async fn health(&self) -> Result<()> {
        if !self.listening.load(Ordering::SeqCst) {
            return Err(Error::NotReady(
                "database change notifications are not connected".into(),
            ));
        }
        let client = self.client().await?;
        client.simple_query("SELECT 1").await.map_err(db_error)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::contract::{SymmetryKind, SymmetryReport};

    #[test]
    fn passwords_stay_out_of_logs() {
        assert_eq!(
            redacted("postgres://sa6d:secret@db:5432/sa6d"),
            "postgres://sa6d@db:5432/sa6d"
        );
        assert_eq!(redacted("postgres://db/sa6d"), "postgres://db/sa6d");
    }

    #[test]
    fn a_root_certificate_file_is_taken_out_of_the_url() {
        assert_eq!(
            split_root_cert("postgres://u@h/db?sslmode=require&sslrootcert=/etc/ca.pem"),
            (
                "postgres://u@h/db?sslmode=require".into(),
                Some("/etc/ca.pem".into())
            )
        );
        assert_eq!(
            split_root_cert("postgres://u@h/db?sslrootcert=ca.pem"),
            ("postgres://u@h/db".into(), Some("ca.pem".into()))
        );
        assert_eq!(
            split_root_cert("postgres://u@h/db"),
            ("postgres://u@h/db".into(), None)
        );
        let config: tokio_postgres::Config = "postgres://u@h/db?sslmode=require".parse().unwrap();
        let e = tls_for(&config, Some("/nonexistent/ca.pem")).err().unwrap();
        assert!(
            e.to_string().contains("store") && e.to_string().contains("sslrootcert"),
            "{e}"
        );
    }

    #[test]
    fn reports_stored_before_symmetry_decode_as_unknown() {
        let old = serde_json::json!({
            "loss": 0.01,
            "iterations": 30,
            "canonical_points": 5000,
            "diameter_mm": 120.0,
            "time_ms": 800.0,
        });
        let report = report_of(old).unwrap();
        assert_eq!(report.symmetry, SymmetryReport::default());
        assert_eq!(report.symmetry.kind, SymmetryKind::Unknown);
        assert_eq!(report.diameter_mm, 120.0);
        let now = RegisterReport {
            symmetry: SymmetryReport {
                kind: SymmetryKind::Continuous,
                axis_in_object: [0.0, 1.0, 0.0],
                axis_point_mm: [0.0, 0.0, 12.5],
            },
            ..report
        };
        assert_eq!(report_of(serde_json::to_value(now).unwrap()).unwrap(), now);
        assert!(report_of(serde_json::json!({"loss": "x"})).is_err());
    }

    #[test]
    fn lease_keys_are_stable_and_distinct() {
        assert_eq!(lease_key("mug"), lease_key("mug"));
        assert_ne!(lease_key("mug"), lease_key("mug2"));
    }
}
