//! Throwaway PostgreSQL clusters for the tests: a data directory in a temporary directory (a copy
//! of one `initdb` per process), `postgres` on 127.0.0.1 on a free port, everything stopped and
//! removed on drop. No mock database.
//!
//! A test either owns a cluster ([`require_postgres`]) or takes a fresh database on the one
//! cluster its test binary shares ([`fresh_database`], removed when the process exits).
//!
//! As root (CI runs as root on a fresh machine) the binaries run as `nobody`, because `initdb`
//! and `postgres` refuse to run as root. Every server is spawned from one long-lived thread with
//! a parent-death signal, so that even a test binary killed outright leaves no server behind.

use std::fs::File;
use std::io::{self, Read, Seek, SeekFrom};
use std::net::{TcpListener, TcpStream};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::mpsc;
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};

/// The role every cluster is created with (trust authentication, no password).
pub const USER: &str = "sa6d";
/// The database that [`TempPostgres::start`] creates and [`TempPostgres::url`] names.
pub const DATABASE: &str = "sa6d";
/// The unprivileged account the server runs as when the tests run as root.
pub const ROOT_RUNS_AS: &str = "nobody";

/// How long a server may take to accept connections (a loaded 2-core CI machine included).
const READY_TIMEOUT: Duration = Duration::from_secs(60);
/// How long an immediate shutdown may take before the server is killed.
const STOP_TIMEOUT: Duration = Duration::from_secs(10);
/// Start attempts, each on a fresh port: another process may take a port between probe and bind.
const PORT_ATTEMPTS: usize = 5;

/// A running throwaway cluster; dropping it stops the server and removes its directory.
pub struct TempPostgres {
    /// The server process (the postmaster itself, not a wrapper), reaped on drop.
    child: Option<Child>,
    /// Holds the data directory, the socket and the log; removed on drop after the server stops.
    dir: Option<tempfile::TempDir>,
    bindir: PathBuf,
    port: u16,
    run_as: Option<(u32, u32)>,
}

impl TempPostgres {
    /// Creates and starts a cluster with the database [`DATABASE`]; the error says why not
    /// (missing binaries, `initdb` output, or the tail of the server log).
    pub fn start() -> Result<TempPostgres> {
        let bindir = find_bindir().ok_or_else(|| {
            anyhow!("PostgreSQL server binaries not found (see tests/install-postgres.sh)")
        })?;
        let run_as = if is_root() {
            Some(account_ids(ROOT_RUNS_AS)?)
        } else {
            None
        };
        let dir = tempfile::Builder::new()
            .prefix(&format!("sa6d-pg-{}-", std::process::id()))
            .tempdir_in(base_dir(run_as.is_some()))
            .context("creating the cluster directory")?;
        if let Some((uid, gid)) = run_as {
            std::os::unix::fs::chown(dir.path(), Some(uid), Some(gid))
                .with_context(|| format!("giving {} to {ROOT_RUNS_AS}", dir.path().display()))?;
        }
        // The socket path is limited to about 107 bytes (sun_path).
        if dir.path().as_os_str().len() > 80 {
            bail!(
                "cluster directory path too long for a Unix socket: {}",
                dir.path().display()
            );
        }
        let mut pg = TempPostgres {
            child: None,
            dir: Some(dir),
            bindir,
            port: 0,
            run_as,
        };
        pg.copy_template()?;
        pg.start_server()?;
        pg.create_database(DATABASE)?;
        Ok(pg)
    }

    /// The connection URL of the database [`DATABASE`].
    pub fn url(&self) -> String {
        self.url_of(DATABASE)
    }

    /// Creates a further (empty) database and returns its URL, for tests that need their own.
    pub fn database(&self, name: &str) -> Result<String> {
        self.create_database(name)?;
        Ok(self.url_of(name))
    }

    /// The TCP port the server listens on (127.0.0.1).
    pub fn port(&self) -> u16 {
        self.port
    }

    /// The server's process id, to check that it is gone after drop.
    pub fn pid(&self) -> u32 {
        self.child.as_ref().map_or(0, Child::id)
    }

    /// The directory holding the data directory, socket and log; removed on drop.
    pub fn dir(&self) -> &Path {
        self.dir
            .as_ref()
            .expect("directory lives until drop")
            .path()
    }

    /// The tail of the server log, for error messages.
    pub fn log_tail(&self) -> String {
        tail(&self.dir().join("postgres.log"), 4096)
    }

    fn url_of(&self, db: &str) -> String {
        format!("postgres://{USER}@127.0.0.1:{}/{db}", self.port)
    }

    fn data_dir(&self) -> PathBuf {
        self.dir().join("data")
    }

    fn command(&self, program: &str) -> Command {
        tool(&self.bindir, self.run_as, self.dir(), program)
    }

    /// The data directory, copied from the process's template (one `initdb` per process).
    fn copy_template(&self) -> Result<()> {
        let template = template(&self.bindir, self.run_as)?;
        // `cp -a` keeps the owner (the server account when root) and the 0700 mode.
        let out = Command::new("cp")
            .arg("-a")
            .arg(template)
            .arg(self.data_dir())
            .output()
            .context("running cp")?;
        if !out.status.success() {
            bail!(
                "copying the template data directory failed: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
        Ok(())
    }

    fn start_server(&mut self) -> Result<()> {
        let mut last = String::new();
        for _ in 0..PORT_ATTEMPTS {
            self.port = free_port()?;
            let log = File::create(self.dir().join("postgres.log")).context("creating the log")?;
            let mut c = self.command("postgres");
            c.arg("-D")
                .arg(self.data_dir())
                .arg("-p")
                .arg(self.port.to_string())
                .arg("-k")
                .arg(self.dir())
                .args(["-c", "listen_addresses=127.0.0.1"])
                .args(["-c", "fsync=off", "-c", "synchronous_commit=off"])
                .args(["-c", "full_page_writes=off", "-c", "max_connections=200"])
                .stdout(log.try_clone()?)
                .stderr(log);
            // SIGQUIT is PostgreSQL's immediate shutdown: the postmaster takes its backends along.
            self.child =
                Some(spawn_with_parent_death(c, libc::SIGQUIT).context("starting postgres")?);
            match self.wait_ready()? {
                Ready::Yes => return Ok(()),
                Ready::PortTaken(log) => last = log,
            }
        }
        bail!("postgres could not bind a free port in {PORT_ATTEMPTS} attempts; log:\n{last}")
    }

    /// Waits until the postmaster reports `ready` and the port accepts connections.
    fn wait_ready(&mut self) -> Result<Ready> {
        let deadline = Instant::now() + READY_TIMEOUT;
        let pid_file = self.data_dir().join("postmaster.pid");
        loop {
            let child = self.child.as_mut().expect("server spawned");
            if let Some(status) = child.try_wait()? {
                self.child = None;
                let log = self.log_tail();
                if log.contains("could not bind") || log.contains("already in use") {
                    return Ok(Ready::PortTaken(log));
                }
                bail!("postgres exited during start-up ({status}); log:\n{log}");
            }
            let ready = std::fs::read_to_string(&pid_file)
                .ok()
                .and_then(|s| s.lines().nth(7).map(|l| l.trim() == "ready"))
                .unwrap_or(false);
            if ready && TcpStream::connect(("127.0.0.1", self.port)).is_ok() {
                return Ok(Ready::Yes);
            }
            if Instant::now() > deadline {
                bail!(
                    "postgres did not accept connections within {READY_TIMEOUT:?}; log:\n{}",
                    self.log_tail()
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn create_database(&self, name: &str) -> Result<()> {
        let valid = !name.is_empty()
            && name.len() <= 63
            && name
                .bytes()
                .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_');
        if !valid {
            bail!("database name {name:?}: use 1 to 63 of [a-z0-9_]");
        }
        let mut c = self.command("createdb");
        c.args(["-h", "127.0.0.1", "-p", &self.port.to_string(), "-U", USER])
            .arg("--maintenance-db=postgres")
            .arg(name);
        let out = run_to_end(c).context("running createdb")?;
        if !out.status.success() {
            bail!(
                "createdb {name} failed ({}): {}",
                out.status,
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
        Ok(())
    }

    /// Immediate shutdown, then SIGKILL if the server does not exit in time; always reaps it.
    fn stop(&mut self) {
        let Some(mut child) = self.child.take() else {
            return;
        };
        let pid = child.id() as libc::pid_t;
        // SAFETY: signals our own unreaped child, so the pid cannot have been reused.
        unsafe { libc::kill(pid, libc::SIGQUIT) };
        let deadline = Instant::now() + STOP_TIMEOUT;
        while Instant::now() < deadline {
            if let Ok(Some(_)) = child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let _ = child.kill();
        let _ = child.wait();
    }
}

impl Drop for TempPostgres {
    fn drop(&mut self) {
        self.stop();
        if let Some(dir) = self.dir.take() {
            let path = dir.path().to_path_buf();
            if let Err(e) = dir.close() {
                eprintln!("could not remove {}: {e}", path.display());
            }
        }
    }
}

enum Ready {
    Yes,
    PortTaken(String),
}

/// A cluster for a test that needs PostgreSQL, or `None` (with a message) when PostgreSQL is
/// not installed; under `CI` or `SA6D_REQUIRE_POSTGRES` a missing installation fails the test.
pub fn require_postgres() -> Option<TempPostgres> {
    if find_bindir().is_none() {
        let required = ["CI", "SA6D_REQUIRE_POSTGRES"]
            .iter()
            .any(|v| std::env::var_os(v).is_some_and(|s| !s.is_empty()));
        if required {
            panic!(
                "PostgreSQL is required (CI / SA6D_REQUIRE_POSTGRES) but its server binaries \
                 were not found; run tests/install-postgres.sh as root"
            );
        }
        eprintln!("skipped: PostgreSQL is not installed (tests/install-postgres.sh)");
        return None;
    }
    match TempPostgres::start() {
        Ok(pg) => Some(pg),
        Err(e) => panic!("throwaway PostgreSQL cluster: {e:#}"),
    }
}

/// The cluster shared by the tests of one process, stopped and removed by an `atexit` handler.
static SHARED: OnceLock<Mutex<Option<TempPostgres>>> = OnceLock::new();

/// The URL of a new, empty database on the cluster this test binary shares (started on first
/// use), or `None` when PostgreSQL is not installed, as [`require_postgres`]: starting a
/// cluster per test costs about two seconds, a database about a tenth of that.
pub fn fresh_database() -> Option<String> {
    use std::sync::atomic::{AtomicU32, Ordering};
    static NEXT: AtomicU32 = AtomicU32::new(0);
    let shared = SHARED.get_or_init(|| {
        let pg = require_postgres();
        if pg.is_some() {
            // SAFETY: registers a plain function without captures.
            unsafe { libc::atexit(remove_shared_cluster) };
        }
        Mutex::new(pg)
    });
    let guard = shared.lock().unwrap_or_else(|e| e.into_inner());
    let pg = guard.as_ref()?;
    let name = format!("test_{}", NEXT.fetch_add(1, Ordering::Relaxed));
    Some(
        pg.database(&name)
            .unwrap_or_else(|e| panic!("database on the shared cluster: {e:#}")),
    )
}

/// Stops and removes the shared cluster at process exit. When another thread holds the lock
/// the server still dies by its parent-death signal; only the directory is left then.
extern "C" fn remove_shared_cluster() {
    if let Some(shared) = SHARED.get() {
        if let Ok(mut guard) = shared.try_lock() {
            drop(guard.take());
        }
    }
}

/// The directory with `initdb`, `postgres` and `createdb`: the one behind `initdb` on PATH,
/// then `pg_config --bindir`, then the newest `/usr/lib/postgresql/<version>/bin`.
pub fn find_bindir() -> Option<PathBuf> {
    let complete = |d: &Path| {
        ["initdb", "postgres", "createdb"]
            .iter()
            .all(|b| d.join(b).is_file())
    };
    let on_path = std::env::var_os("PATH").and_then(|p| {
        std::env::split_paths(&p)
            .map(|d| d.join("initdb"))
            .find(|f| f.is_file())
            .and_then(|f| std::fs::canonicalize(f).ok())
            .and_then(|f| f.parent().map(Path::to_path_buf))
    });
    let from_pg_config = Command::new("pg_config")
        .arg("--bindir")
        .stderr(Stdio::null())
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| PathBuf::from(String::from_utf8_lossy(&o.stdout).trim()));
    let mut versions: Vec<(Vec<u32>, PathBuf)> = std::fs::read_dir("/usr/lib/postgresql")
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let v: Option<Vec<u32>> = name.split('.').map(|p| p.parse().ok()).collect();
            v.map(|v| (v, e.path().join("bin")))
        })
        .collect();
    versions.sort();
    on_path
        .into_iter()
        .chain(from_pg_config)
        .chain(versions.into_iter().rev().map(|(_, d)| d))
        .find(|d| complete(d))
}

fn is_root() -> bool {
    // SAFETY: geteuid has no preconditions.
    unsafe { libc::geteuid() == 0 }
}

/// The uid and gid of an existing account, via `id` (which also sees non-file accounts).
fn account_ids(name: &str) -> Result<(u32, u32)> {
    let id = |flag: &str| -> Result<u32> {
        let out = Command::new("id")
            .args([flag, name])
            .output()
            .with_context(|| format!("running id {flag} {name}"))?;
        if !out.status.success() {
            bail!(
                "no account {name:?} to run PostgreSQL as (it refuses root): {}",
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
        Ok(String::from_utf8_lossy(&out.stdout).trim().parse()?)
    };
    Ok((id("-u")?, id("-g")?))
}

/// Where the cluster directory goes: the temporary directory, unless the unprivileged account
/// could not reach it (a root-only TMPDIR), then /tmp.
fn base_dir(unprivileged: bool) -> PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let tmp = std::env::temp_dir();
    if !unprivileged {
        return tmp;
    }
    let traversable = tmp
        .ancestors()
        .all(|a| std::fs::metadata(a).is_ok_and(|m| m.permissions().mode() & 0o001 != 0));
    if traversable {
        tmp
    } else {
        PathBuf::from("/tmp")
    }
}

/// A command for a PostgreSQL binary, as the server account, in `cwd`, without the caller's
/// `PG*` environment (which would redirect the client tools elsewhere).
fn tool(bindir: &Path, run_as: Option<(u32, u32)>, cwd: &Path, program: &str) -> Command {
    let mut c = Command::new(bindir.join(program));
    for (k, _) in std::env::vars_os() {
        if k.to_string_lossy().starts_with("PG") {
            c.env_remove(k);
        }
    }
    c.env("LC_ALL", "C").env_remove("LANG").current_dir(cwd);
    if let Some((uid, gid)) = run_as {
        c.uid(uid).gid(gid);
    }
    c.stdin(Stdio::null());
    c
}

/// The freshly initialised data directory every cluster of this process starts from:
/// `initdb` takes most of a cluster's start, a copy a fraction of it.
static TEMPLATE: OnceLock<std::result::Result<tempfile::TempDir, String>> = OnceLock::new();

/// The template's data directory, created on first use and removed at process exit.
fn template(bindir: &Path, run_as: Option<(u32, u32)>) -> Result<PathBuf> {
    let made = TEMPLATE.get_or_init(|| {
        let made = init_template(bindir, run_as).map_err(|e| format!("{e:#}"));
        if made.is_ok() {
            // SAFETY: registers a plain function without captures.
            unsafe { libc::atexit(remove_template) };
        }
        made
    });
    match made {
        Ok(dir) => Ok(dir.path().join("data")),
        Err(e) => bail!("{e}"),
    }
}

fn init_template(bindir: &Path, run_as: Option<(u32, u32)>) -> Result<tempfile::TempDir> {
    let base = base_dir(run_as.is_some());
    remove_stale(&base);
    let dir = tempfile::Builder::new()
        .prefix(&format!("sa6d-pg-template-{}-", std::process::id()))
        .tempdir_in(&base)
        .context("creating the template directory")?;
    if let Some((uid, gid)) = run_as {
        std::os::unix::fs::chown(dir.path(), Some(uid), Some(gid))
            .with_context(|| format!("giving {} to {ROOT_RUNS_AS}", dir.path().display()))?;
    }
    let mut c = tool(bindir, run_as, dir.path(), "initdb");
    c.arg("-D")
        .arg(dir.path().join("data"))
        .args(["-U", USER, "--auth=trust", "--encoding=UTF8", "--locale=C"])
        .arg("--no-sync");
    let out = run_to_end(c).context("running initdb")?;
    if !out.status.success() {
        bail!(
            "initdb failed ({}): {}{}",
            out.status,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    Ok(dir)
}

/// Removes what killed test processes left in `base` (their directory names carry their pid),
/// so that a `kill -9` costs disk space only until the next run.
fn remove_stale(base: &Path) {
    for entry in std::fs::read_dir(base).into_iter().flatten().flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(rest) = name.strip_prefix("sa6d-pg-") else {
            continue;
        };
        let rest = rest.strip_prefix("template-").unwrap_or(rest);
        let Some(Ok(pid)) = rest.split('-').next().map(str::parse::<u32>) else {
            continue;
        };
        if !Path::new(&format!("/proc/{pid}")).exists() {
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
}

/// Removes the template directory at process exit.
extern "C" fn remove_template() {
    if let Some(Ok(dir)) = TEMPLATE.get() {
        let _ = std::fs::remove_dir_all(dir.path());
    }
}

/// A port that was free a moment ago on 127.0.0.1.
fn free_port() -> Result<u16> {
    let l = TcpListener::bind("127.0.0.1:0").context("probing for a free port")?;
    Ok(l.local_addr()?.port())
}

/// Runs a short-lived tool to completion (with the parent-death signal too).
fn run_to_end(mut c: Command) -> Result<Output> {
    c.stdout(Stdio::piped()).stderr(Stdio::piped());
    let child = spawn_with_parent_death(c, libc::SIGKILL)?;
    Ok(child.wait_with_output()?)
}

/// Spawns `c` so that it receives `signal` when this process dies, however it dies.
///
/// The parent-death signal fires when the *thread* that forked the child exits, so all children
/// are forked by one thread that lives as long as the process.
fn spawn_with_parent_death(mut c: Command, signal: libc::c_int) -> Result<Child> {
    type Job = (Command, mpsc::Sender<io::Result<Child>>);
    static SPAWNER: OnceLock<Mutex<mpsc::Sender<Job>>> = OnceLock::new();
    let parent = std::process::id();
    // SAFETY: prctl and getppid are async-signal-safe; the closure allocates nothing. It runs
    // after the uid change, which would otherwise clear the setting.
    unsafe {
        c.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, signal as libc::c_ulong) != 0 {
                return Err(io::Error::last_os_error());
            }
            if libc::getppid() as u32 != parent {
                // The parent died before the signal was armed.
                return Err(io::Error::from_raw_os_error(libc::ESRCH));
            }
            Ok(())
        });
    }
    let spawner = SPAWNER.get_or_init(|| {
        let (tx, rx) = mpsc::channel::<Job>();
        std::thread::Builder::new()
            .name("postgres-spawner".into())
            .spawn(move || {
                for (mut c, reply) in rx {
                    let _ = reply.send(c.spawn());
                }
            })
            .expect("spawning the postgres spawner thread");
        Mutex::new(tx)
    });
    let (reply, answer) = mpsc::channel();
    spawner
        .lock()
        .map_err(|_| anyhow!("spawner lock poisoned"))?
        .send((c, reply))
        .map_err(|_| anyhow!("spawner thread gone"))?;
    Ok(answer
        .recv()
        .map_err(|_| anyhow!("spawner thread gone"))??)
}

/// The last `max` bytes of a file, lossily decoded.
fn tail(path: &Path, max: u64) -> String {
    let Ok(mut f) = File::open(path) else {
        return format!("(no log at {})", path.display());
    };
    let len = f.metadata().map(|m| m.len()).unwrap_or(0);
    let _ = f.seek(SeekFrom::Start(len.saturating_sub(max)));
    let mut buf = Vec::new();
    let _ = f.read_to_end(&mut buf);
    String::from_utf8_lossy(&buf).into_owned()
}
