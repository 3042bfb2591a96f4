//! Several `sa6d-test-server` processes on one PostgreSQL database, over real sockets: every
//! replica serves every object, changes reach the others within a second, one registration per
//! object at a time across replicas (and a replica killed mid-registration frees it), and the
//! catalogue survives restarts. The database is a throwaway cluster the tests start themselves
//! (skipped with a message where PostgreSQL is not installed, unless `CI` is set).

use std::net::TcpListener;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use sa6d_client::{pb, Client, ConnectOptions};
use sa6d_tests::fixtures;
use sa6d_tests::postgres::fresh_database;
use tonic::Code;

/// How long a change may take to reach another replica.
const PROPAGATION: Duration = Duration::from_secs(1);

/// A server process; killed (SIGKILL) when dropped.
struct Replica {
    child: Child,
    grpc: String,
    http: String,
    _data_dir: tempfile::TempDir,
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port()
}

impl Replica {
    /// Starts a replica on `store` and waits until `/ready` says so. A free port can be taken
    /// by someone else between the probe and the bind: the start is then tried on new ports.
    async fn start(store: &str, register_delay_ms: u64) -> Replica {
        for _ in 0..5 {
            if let Some(r) = Self::try_start(store, register_delay_ms).await {
                return r;
            }
        }
        panic!("replica did not start in 5 tries");
    }

    async fn try_start(store: &str, register_delay_ms: u64) -> Option<Replica> {
        let data_dir = tempfile::tempdir().unwrap();
        let (grpc_port, http_port) = (free_port(), free_port());
        let child = Command::new(env!("CARGO_BIN_EXE_sa6d-test-server"))
            .args(["--store", store])
            .arg("--data-dir")
            .arg(data_dir.path())
            .args(["--grpc-addr", &format!("127.0.0.1:{grpc_port}")])
            .args(["--http-addr", &format!("127.0.0.1:{http_port}")])
            .env("SA6D_TEST_REGISTER_DELAY_MS", register_delay_ms.to_string())
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .spawn()
            .expect("sa6d-test-server starts");
        let mut r = Replica {
            child,
            grpc: format!("http://127.0.0.1:{grpc_port}"),
            http: format!("http://127.0.0.1:{http_port}"),
            _data_dir: data_dir,
        };
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let ready = reqwest::get(format!("{}/ready", r.http)).await;
            if ready.is_ok_and(|a| a.status().is_success()) {
                return Some(r);
            }
            if r.child.try_wait().ok().flatten().is_some() {
                return None; // exited: its log says why (a port taken, most likely)
            }
            assert!(Instant::now() < deadline, "replica not ready within 30 s");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    async fn client(&self) -> Client {
        Client::connect(ConnectOptions::new(self.grpc.clone()))
            .await
            .expect("client connects")
    }

    /// SIGKILL, as a crashed machine would.
    fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Replica {
    fn drop(&mut self) {
        self.kill();
    }
}

async fn create_with_references(c: &mut Client, id: &str, n: usize, seed: u64) {
    c.create_object(id, "red sphere").await.expect("create");
    c.add_references(id, fixtures::references(n, seed, true))
        .await
        .expect("add references");
}

/// The model version that answered one estimate of `id`, or the error's code.
async fn answer(c: &mut Client, id: &str) -> Result<u64, Code> {
    match c.estimate(&[id], fixtures::query_frame()).await {
        Ok(r) => Ok(r.estimates[0].model_version),
        Err(s) => Err(s.code()),
    }
}

/// Polls until `check` holds, returning how long it took; fails past `limit`.
async fn within(limit: Duration, what: &str, mut check: impl AsyncFnMut() -> bool) -> Duration {
    let started = Instant::now();
    loop {
        if check().await {
            return started.elapsed();
        }
        assert!(started.elapsed() < limit, "{what}: not within {limit:?}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Waits until exactly `n` registration leases (granted advisory locks in the database) are
/// held, so that a test starts its competing request while the first one surely runs.
async fn wait_for_leases(url: &str, n: i64) {
    let (db, conn) = tokio_postgres::connect(url, tokio_postgres::NoTls)
        .await
        .expect("test connection");
    tokio::spawn(conn);
    within(
        Duration::from_secs(10),
        "registration leases held",
        async || {
            let held: i64 = db
                .query_one(
                    "SELECT count(*) FROM pg_locks WHERE locktype = 'advisory' AND granted \
                 AND database = (SELECT oid FROM pg_database WHERE datname = current_database())",
                    &[],
                )
                .await
                .unwrap()
                .get(0);
            held == n
        },
    )
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replicas_serve_one_catalogue_and_see_each_others_changes() {
    let Some(url) = fresh_database() else { return };
    let (a, b) = tokio::join!(Replica::start(&url, 0), Replica::start(&url, 0));
    let (mut ca, mut cb) = (a.client().await, b.client().await);

    // Registered on A, estimated on B.
    create_with_references(&mut ca, "s", 4, 1).await;
    assert_eq!(ca.register("s").await.unwrap().model_version, 1);
    assert_eq!(answer(&mut cb, "s").await, Ok(1));
    assert_eq!(cb.get_object("s").await.unwrap().model_version, 1);

    // More references and a new registration on A: B answers with the new model within 1 s.
    ca.add_references("s", fixtures::references(2, 2, true))
        .await
        .unwrap();
    assert_eq!(
        answer(&mut cb, "s").await,
        Ok(1),
        "the old model answers meanwhile"
    );
    let again = ca.register("s").await.unwrap();
    assert_eq!((again.model_version, again.reference_count), (2, 6));
    let took = within(PROPAGATION, "new model on B", async || {
        answer(&mut cb, "s").await == Ok(2)
    })
    .await;
    eprintln!("new model reached the other replica in {took:?}");

    // Deleted on B: A says NOT_FOUND within 1 s.
    assert_eq!(answer(&mut ca, "s").await, Ok(2));
    cb.delete_object("s").await.unwrap();
    let took = within(PROPAGATION, "delete on A", async || {
        answer(&mut ca, "s").await == Err(Code::NotFound)
    })
    .await;
    eprintln!("delete reached the other replica in {took:?}");
    assert_eq!(ca.get_object("s").await.unwrap_err().code(), Code::NotFound);

    // Both restart; the catalogue is whole.
    create_with_references(&mut ca, "kept", 3, 3).await;
    ca.register("kept").await.unwrap();
    create_with_references(&mut cb, "collecting", 2, 4).await;
    let before = ca.list_objects().await.unwrap();
    drop((a, b));
    let (a, b) = tokio::join!(Replica::start(&url, 0), Replica::start(&url, 0));
    for r in [&a, &b] {
        let mut c = r.client().await;
        assert_eq!(c.list_objects().await.unwrap(), before);
        assert_eq!(answer(&mut c, "kept").await, Ok(1));
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_registration_per_object_across_replicas_and_a_killed_one_lets_go() {
    let Some(url) = fresh_database() else { return };
    let (a, b) = tokio::join!(Replica::start(&url, 3000), Replica::start(&url, 3000));
    let mut a = a;
    let (mut ca, mut cb) = (a.client().await, b.client().await);
    create_with_references(&mut ca, "o", 4, 5).await;

    // A registers (3 s); B's attempt over gRPC and HTTP is refused at once, with the reason.
    let mut running = a.client().await;
    let first = tokio::spawn(async move { running.register("o").await });
    wait_for_leases(&url, 1).await;
    let refused = cb.register("o").await.unwrap_err();
    assert_eq!(refused.code(), Code::Aborted, "{refused:?}");
    assert!(
        refused.message().contains("being registered"),
        "{}",
        refused.message()
    );
    let http = reqwest::Client::new()
        .post(format!("{}/v1/objects/o/register", b.http))
        .body("{}")
        .send()
        .await
        .unwrap();
    assert_eq!(http.status(), 409);
    // A second request on the same replica is refused too.
    assert_eq!(ca.register("o").await.unwrap_err().code(), Code::Aborted);
    assert_eq!(first.await.unwrap().unwrap().model_version, 1);

    // Estimates keep answering during a re-registration, from both replicas.
    let mut running = a.client().await;
    let second = tokio::spawn(async move { running.register("o").await });
    let until = Instant::now() + Duration::from_millis(2000);
    while Instant::now() < until {
        assert_eq!(answer(&mut ca, "o").await, Ok(1));
        assert_eq!(answer(&mut cb, "o").await, Ok(1));
    }
    assert_eq!(second.await.unwrap().unwrap().model_version, 2);

    // A dies half-way through a registration: B can register the object right after.
    let mut running = a.client().await;
    wait_for_leases(&url, 0).await;
    let doomed = tokio::spawn(async move { running.register("o").await });
    wait_for_leases(&url, 1).await;
    assert_eq!(cb.register("o").await.unwrap_err().code(), Code::Aborted);
    a.kill();
    assert!(
        doomed.await.unwrap().is_err(),
        "the killed replica's call fails"
    );
    let started = Instant::now();
    let mut refused = 0;
    let registered = loop {
        let attempt = Instant::now();
        match cb.register("o").await {
            Ok(o) => break o,
            Err(s) if s.code() == Code::Aborted && started.elapsed() < Duration::from_secs(5) => {
                refused += 1;
                tokio::time::sleep(Duration::from_millis(50)).await
            }
            Err(s) => panic!("registration after the kill: {s:?}"),
        }
        assert!(attempt.elapsed() < Duration::from_secs(1));
    };
    assert_eq!(registered.model_version, 3);
    eprintln!(
        "after the kill: {refused} attempts refused, then one ran ({:?} in all, 3 s of it the \
         registration)",
        started.elapsed()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_thousand_objects_page_through_both_replicas_without_gaps() {
    let Some(url) = fresh_database() else { return };
    let (a, b) = tokio::join!(Replica::start(&url, 0), Replica::start(&url, 0));
    let (mut ca, mut cb) = (a.client().await, b.client().await);
    let mut ids: Vec<String> = (0..1000).map(|i| format!("item-{i:04}")).collect();
    // Half created on each replica, interleaved.
    for (n, id) in ids.iter().enumerate() {
        let c = if n % 2 == 0 { &mut ca } else { &mut cb };
        c.create_object(id, "").await.unwrap();
    }
    ids.sort();
    let mut seen = Vec::new();
    let mut token = String::new();
    for page in 0.. {
        let c = if page % 2 == 0 { &mut ca } else { &mut cb };
        let r = c
            .list_page(pb::ListObjectsRequest {
                page_size: 100,
                page_token: token.clone(),
                state: 0,
            })
            .await
            .unwrap();
        assert!(r.objects.len() <= 100);
        seen.extend(r.objects.into_iter().map(|o| o.object_id));
        if r.next_page_token.is_empty() {
            assert_eq!(page, 9, "ten pages of 100");
            break;
        }
        token = r.next_page_token;
    }
    assert_eq!(seen, ids, "every object once, in order");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lost_database_makes_the_replica_unready_but_cached_models_answer() {
    let Some(pg) = sa6d_tests::postgres::require_postgres() else {
        return;
    };
    let r = Replica::start(&pg.url(), 0).await;
    let mut c = r.client().await;
    create_with_references(&mut c, "s", 3, 8).await;
    c.register("s").await.unwrap();
    assert_eq!(answer(&mut c, "s").await, Ok(1));
    drop(pg);
    let http = r.http.clone();
    within(Duration::from_secs(5), "/ready says 503", async || {
        let ready = reqwest::get(format!("{http}/ready")).await.unwrap();
        ready.status() == 503
    })
    .await;
    assert_eq!(
        answer(&mut c, "s").await,
        Ok(1),
        "the cached model still answers"
    );
    let e = c.get_object("s").await.unwrap_err();
    assert_eq!(e.code(), Code::Unavailable, "{e:?}");
    assert!(e.message().contains("database"), "{}", e.message());
}
