//! Multi-process test harness: a site of real `cairn` processes on loopback, on free ports, with
//! multicast scouting off and a unique site id, observed over zenoh. Everything waits on events
//! (liveliness, a log line, a message), each under a timeout; nothing sleeps.

#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::Stdio;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Duration;

use anyhow::{Context, Result, bail};
use cairn_fabric::probe;
use cairn_protocol::{Id, ServiceName, SiteKeys};
use cairn_site_config::{SiteConfig, ViewerConfig};
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::process::{Child, Command};
use tokio::sync::mpsc;

/// A zenoh subscriber with a FIFO channel, as the tests use them.
pub type Sub = zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

pub async fn subscribe(session: &zenoh::Session, key: String) -> Result<Sub> {
    session
        .declare_subscriber(key)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
}

/// The next message on `sub`, decoded as `T`, within `EVENT_TIMEOUT`.
pub async fn next<T: cairn_protocol::Message>(sub: &Sub) -> Result<cairn_protocol::Stamped<T>> {
    let sample = tokio::time::timeout(EVENT_TIMEOUT, sub.recv_async())
        .await
        .with_context(|| format!("no {} within {EVENT_TIMEOUT:?}", T::SCHEMA))?
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(cairn_protocol::decode::<T>(&sample.payload().to_bytes())?)
}

/// Publishes `body` stamped by "test" on `key`.
pub async fn put<T: cairn_protocol::Message>(session: &zenoh::Session, key: String, body: T) -> Result<()> {
    let bytes = cairn_protocol::encode(&cairn_protocol::Stamped::new(0, 0, "", "test", body))?;
    session.put(key, bytes).await.map_err(|e| anyhow::anyhow!("{e}"))
}

/// Calls an rpc: the reply, or the service's `RpcError` as `Err` inside `Ok`.
pub async fn rpc<Q: cairn_protocol::Message, R: cairn_protocol::Message>(
    session: &zenoh::Session,
    key: String,
    body: Q,
    timeout: Duration,
) -> Result<std::result::Result<cairn_protocol::Stamped<R>, cairn_protocol::messages::RpcError>> {
    let payload = cairn_protocol::encode(&cairn_protocol::Stamped::new(0, 0, "", "test", body))?;
    let replies = session
        .get(&key)
        .payload(payload)
        .timeout(timeout)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let reply = replies
        .recv_async()
        .await
        .map_err(|e| anyhow::anyhow!("no reply on {key}: {e}"))?;
    Ok(match reply.result() {
        Ok(sample) => Ok(cairn_protocol::decode::<R>(&sample.payload().to_bytes())?),
        Err(e) => Err(cairn_protocol::decode::<cairn_protocol::messages::RpcError>(&e.payload().to_bytes())?.body),
    })
}

/// Generous bounds: CI machines are slow and shared, and these are bounds, not expectations.
pub const START_TIMEOUT: Duration = Duration::from_secs(60);
pub const EVENT_TIMEOUT: Duration = Duration::from_secs(20);

/// A test that runs a whole mission (the twin at 4×, mapping, scanning and both planners, a
/// sequencer) takes this machine's two cores: two at once starve mapping, which then drops
/// its streams, and stretch each other past their deadlines (a cold CI run had the demo's
/// test time out beside the restart test). They take the site in turn; lighter tests run
/// beside. Waiting is bounded too: by the longest of them, many times over.
pub async fn whole_site() -> Result<tokio::sync::MutexGuard<'static, ()>> {
    static WHOLE_SITE: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());
    tokio::time::timeout(Duration::from_secs(3600), WHOLE_SITE.lock())
        .await
        .context("another whole-site test held the site for an hour")
}

/// The value of `service`'s metric `name`, from its `ping` answer (0 while it has none).
pub async fn metric(session: &zenoh::Session, keys: &SiteKeys, service: ServiceName, name: &str) -> Result<u64> {
    Ok(probe::metric(session, keys, service, name, EVENT_TIMEOUT).await?)
}

pub fn cairn_exe() -> &'static str {
    env!("CARGO_BIN_EXE_cairn")
}

/// A free TCP port on loopback (the OS picks it; we release it for the child to bind).
pub fn free_port() -> Result<u16> {
    let listener = std::net::TcpListener::bind(("127.0.0.1", 0))?;
    Ok(listener.local_addr()?.port())
}

fn unique_site_id(test: &str) -> Result<Id> {
    static COUNTER: AtomicU32 = AtomicU32::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let id = format!("t{}-{}-{n}", std::process::id(), test.replace('_', "-"));
    Ok(Id::parse("site id", &id[..id.len().min(Id::MAX_LEN)])?)
}

/// A process whose stderr lines are forwarded to the test's output and can be waited for.
pub struct Proc {
    pub name: String,
    pub child: Child,
    lines: mpsc::UnboundedReceiver<String>,
}

impl Proc {
    pub fn spawn(name: &str, args: &[&str]) -> Result<Proc> {
        Self::spawn_with_env(name, args, &[])
    }

    /// As `spawn`, with extra environment variables (e.g. `CAIRN_FAULT` in debug builds).
    pub fn spawn_with_env(name: &str, args: &[&str], env: &[(&str, &str)]) -> Result<Proc> {
        let mut command = Command::new(cairn_exe());
        let mut child = cairn_fabric::child::ends_with_parent(&mut command)
            .args(args)
            .envs(env.iter().copied())
            .env("RUST_LOG", "info,zenoh=warn")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .kill_on_drop(true)
            .spawn()
            .with_context(|| format!("cannot start cairn {}", args.join(" ")))?;
        let (tx, lines) = mpsc::unbounded_channel();
        for stream in [
            child
                .stderr
                .take()
                .map(|s| Box::new(s) as Box<dyn tokio::io::AsyncRead + Unpin + Send>),
            child.stdout.take().map(|s| Box::new(s) as _),
        ]
        .into_iter()
        .flatten()
        {
            let tx = tx.clone();
            let label = name.to_string();
            tokio::spawn(async move {
                let mut reader = BufReader::new(stream).lines();
                while let Ok(Some(line)) = reader.next_line().await {
                    eprintln!("[{label}] {line}");
                    let _ = tx.send(line);
                }
            });
        }
        Ok(Proc {
            name: name.to_string(),
            child,
            lines,
        })
    }

    /// Waits for an output line containing `needle`; returns it.
    pub async fn wait_for_line(&mut self, needle: &str, timeout: Duration) -> Result<String> {
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            match tokio::time::timeout_at(deadline, self.lines.recv()).await {
                Ok(Some(line)) if line.contains(needle) => return Ok(line),
                Ok(Some(_)) => {}
                Ok(None) => bail!("{} ended before printing {needle:?}", self.name),
                Err(_) => bail!("{} did not print {needle:?} within {timeout:?}", self.name),
            }
        }
    }

    pub fn pid(&self) -> Result<i32> {
        Ok(self.child.id().context("the process has already exited")? as i32)
    }

    pub fn signal(&self, signal: i32) -> Result<()> {
        let pid = self.pid()?;
        // SAFETY: kill(2) has no memory-safety preconditions.
        if unsafe { libc::kill(pid, signal) } != 0 {
            bail!("cannot signal {}: {}", self.name, std::io::Error::last_os_error());
        }
        Ok(())
    }

    /// Waits for the process to exit.
    pub async fn wait_exit(&mut self, timeout: Duration) -> Result<std::process::ExitStatus> {
        tokio::time::timeout(timeout, self.child.wait())
            .await
            .with_context(|| format!("{} did not exit within {timeout:?}", self.name))?
            .context("wait")
    }
}

/// A test site: its file, its router, its services and an observer session.
pub struct TestSite {
    pub dir: tempfile::TempDir,
    pub site_file: PathBuf,
    pub config: SiteConfig,
    pub keys: SiteKeys,
    pub router: Option<Proc>,
    pub services: BTreeMap<ServiceName, Proc>,
    session: Option<zenoh::Session>,
}

impl TestSite {
    /// The embedded localhost site with a unique id, a free router port, the viewer writing to
    /// a file in the test's folder, and `edit` applied.
    pub fn new(test: &str, edit: impl FnOnce(&mut SiteConfig)) -> Result<TestSite> {
        let mut config = SiteConfig::embedded_default()?;
        config.site.id = unique_site_id(test)?;
        let dir = tempfile::Builder::new().prefix("cairn-test-").tempdir()?;
        let port = free_port()?;
        for machine in config.machines.values_mut() {
            machine.listen = vec![format!("tcp/127.0.0.1:{port}")];
        }
        config.fabric.reconnect_ms = 100;
        // Few stones: the simulator settles them before it comes up.
        if let cairn_site_config::InventoryConfig::Simulated { count, .. } = &mut config.inventory {
            *count = 3;
        }
        config.viewer = ViewerConfig::Save {
            path: dir.path().join("viewer.rrd"),
        };
        edit(&mut config);
        assert!(
            !config.fabric.multicast_scouting,
            "tests run with multicast scouting off"
        );
        let site_file = dir.path().join("site.toml");
        std::fs::write(&site_file, config.to_toml()?)?;
        // Load it back as the processes will, so that a test site is a valid site.
        let config = SiteConfig::load(&site_file)?;
        let keys = SiteKeys::new(config.site_id().clone());
        Ok(TestSite {
            dir,
            site_file,
            config,
            keys,
            router: None,
            services: BTreeMap::new(),
            session: None,
        })
    }

    pub fn site_arg(&self) -> String {
        self.site_file.display().to_string()
    }

    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }

    /// Starts the router and waits until it says it is up.
    pub async fn start_router(&mut self) -> Result<()> {
        let mut router = Proc::spawn("router", &["router", "--site", &self.site_arg()])?;
        router.wait_for_line("router up", START_TIMEOUT).await?;
        self.router = Some(router);
        Ok(())
    }

    pub fn spawn_service(&mut self, service: ServiceName) -> Result<()> {
        self.spawn_service_with_env(service, &[])
    }

    /// As `spawn_service`, with extra environment variables.
    pub fn spawn_service_with_env(&mut self, service: ServiceName, env: &[(&str, &str)]) -> Result<()> {
        let proc = Proc::spawn_with_env(
            service.as_str(),
            &["serve", service.as_str(), "--site", &self.site_arg()],
            env,
        )?;
        self.services.insert(service, proc);
        Ok(())
    }

    pub fn service(&mut self, service: ServiceName) -> Result<&mut Proc> {
        self.services
            .get_mut(&service)
            .with_context(|| format!("{service} was not started"))
    }

    /// The observer session, opened on first use (the router must be up).
    pub async fn session(&mut self) -> Result<zenoh::Session> {
        if let Some(s) = &self.session {
            return Ok(s.clone());
        }
        let machine = self.machine();
        let session = probe::open_observer(&self.config, &machine).await?;
        self.session = Some(session.clone());
        Ok(session)
    }

    pub fn machine(&self) -> Id {
        self.config
            .machines
            .keys()
            .next()
            .cloned()
            .expect("a test site has a machine")
    }

    /// Starts these services and waits on liveliness until all are alive.
    pub async fn start(&mut self, services: &[ServiceName]) -> Result<()> {
        if self.router.is_none() {
            self.start_router().await?;
        }
        for &s in services {
            self.spawn_service(s)?;
        }
        let session = self.session().await?;
        probe::wait_alive(&session, &self.keys, services, START_TIMEOUT).await?;
        Ok(())
    }

    /// Runs a `cairn` subcommand against this site to completion; returns its stdout.
    pub async fn cairn(&self, args: &[&str]) -> Result<String> {
        let out = Command::new(cairn_exe())
            .args(args)
            .arg("--site")
            .arg(&self.site_file)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .output();
        let out = tokio::time::timeout(EVENT_TIMEOUT, out)
            .await
            .context("cairn timed out")??;
        let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
        if !out.status.success() {
            bail!(
                "cairn {} failed with {}:\n{stdout}\n{}",
                args.join(" "),
                out.status,
                String::from_utf8_lossy(&out.stderr)
            );
        }
        Ok(stdout)
    }
}

impl Drop for TestSite {
    fn drop(&mut self) {
        // kill_on_drop ends the children; a stopped one (SIGSTOP) must be continued to die.
        for proc in self.services.values().chain(self.router.iter()) {
            if let Some(pid) = proc.child.id() {
                // SAFETY: kill(2) has no memory-safety preconditions.
                unsafe {
                    libc::kill(pid as i32, libc::SIGCONT);
                }
            }
        }
    }
}

/// Whether a process with this pid still exists.
pub fn pid_alive(pid: u32) -> bool {
    // SAFETY: kill(2) with signal 0 only checks for existence.
    unsafe { libc::kill(pid as i32, 0) == 0 }
}

/// What the site's services declared on their router while a test ran, read from zenoh's admin
/// space (the router's own tables, not what a node says of itself): for each service, the key
/// expressions it subscribed to and declared publishers on.
#[derive(Debug, Default)]
pub struct Declarations {
    /// The services whose liveliness tokens the router held.
    pub seen: std::collections::BTreeSet<ServiceName>,
    pub subscribed: BTreeMap<ServiceName, std::collections::BTreeSet<String>>,
    pub published: BTreeMap<ServiceName, std::collections::BTreeSet<String>>,
}

impl Declarations {
    /// The services (the twin excepted, which serves them) that subscribed to a key of the
    /// twin's truth or published on its scenario key, with the key: none on an honest site.
    pub fn touching_the_twins_truth(&self, keys: &SiteKeys) -> Vec<String> {
        let intersects = |a: &str, b: &str| match (
            zenoh::key_expr::KeyExpr::try_from(a),
            zenoh::key_expr::KeyExpr::try_from(b),
        ) {
            (Ok(a), Ok(b)) => a.intersects(&b),
            _ => false,
        };
        let truth = keys.truth_stones_all().replace("/stones/*", "/**");
        let scenario = keys.sim_scenario();
        let mut found = Vec::new();
        for (service, subscribed) in &self.subscribed {
            for key in subscribed.iter().filter(|k| intersects(k, &truth)) {
                if *service != ServiceName::Sim {
                    found.push(format!("{service} subscribes to {key}"));
                }
            }
        }
        for (service, published) in &self.published {
            for key in published.iter().filter(|k| intersects(k, &scenario)) {
                found.push(format!("{service} publishes on {key}"));
            }
        }
        found
    }
}

/// Fails unless the services kept off the twin's truth and scenario while the admin space
/// showed the twin's own declarations of them (so that an empty admin space fails too).
pub fn assert_keep_off_the_twins_truth(declared: &Declarations, keys: &SiteKeys) {
    assert_eq!(
        declared.touching_the_twins_truth(keys),
        Vec::<String>::new(),
        "{declared:#?}"
    );
    let sim = ServiceName::Sim;
    assert!(
        declared
            .published
            .get(&sim)
            .is_some_and(|k| k.contains(&keys.truth_machine()))
            && declared
                .subscribed
                .get(&sim)
                .is_some_and(|k| k.contains(&keys.sim_scenario())),
        "the admin space did not show the twin's truth and scenario keys: {declared:#?}"
    );
}

/// Reads the router's admin space every second until `stop`, gathering what each service
/// declares (services known by their liveliness tokens, a restarted one under each of its
/// sessions).
pub fn watch_declarations(
    session: zenoh::Session,
    keys: SiteKeys,
    mut stop: tokio::sync::oneshot::Receiver<()>,
) -> tokio::task::JoinHandle<Result<Declarations>> {
    tokio::spawn(async move {
        type ByZid = BTreeMap<String, std::collections::BTreeSet<String>>;
        // `@/<router zid>/router/<kind>/<key expr>` → the key expr and the clients declaring it.
        async fn read(session: &zenoh::Session, kind: &str, into: &mut ByZid) -> Result<()> {
            let replies = session
                .get(format!("@/*/router/{kind}/**"))
                .timeout(EVENT_TIMEOUT)
                .await
                .map_err(|e| anyhow::anyhow!("admin space {kind}: {e}"))?;
            let marker = format!("/router/{kind}/");
            while let Ok(reply) = replies.recv_async().await {
                let Ok(sample) = reply.result() else { continue };
                let admin_key = sample.key_expr().as_str();
                let Some((_, key)) = admin_key.split_once(&marker) else {
                    continue;
                };
                let sources: serde_json::Value = serde_json::from_slice(&sample.payload().to_bytes())
                    .with_context(|| format!("admin space {admin_key}"))?;
                for zid in sources["clients"].as_array().into_iter().flatten() {
                    if let Some(zid) = zid.as_str() {
                        into.entry(zid.to_string()).or_default().insert(key.to_string());
                    }
                }
            }
            Ok(())
        }
        let (mut tokens, mut subscribed, mut published) = (ByZid::new(), ByZid::new(), ByZid::new());
        let mut every = tokio::time::interval(Duration::from_secs(1));
        loop {
            // One last read after `stop`, so that what stood at the end is in.
            let stopping = tokio::select! {
                _ = &mut stop => true,
                _ = every.tick() => false,
            };
            read(&session, "token", &mut tokens).await?;
            read(&session, "subscriber", &mut subscribed).await?;
            read(&session, "publisher", &mut published).await?;
            if stopping {
                break;
            }
        }
        let service_of: BTreeMap<&String, ServiceName> = tokens
            .iter()
            .filter_map(|(zid, keys_of)| {
                keys_of
                    .iter()
                    .find_map(|k| keys.parse_alive(k).ok())
                    .map(|(service, _)| (zid, service))
            })
            .collect();
        let mut declared = Declarations {
            seen: service_of.values().copied().collect(),
            ..Declarations::default()
        };
        for (from, into) in [
            (&subscribed, &mut declared.subscribed),
            (&published, &mut declared.published),
        ] {
            for (zid, keys_of) in from {
                if let Some(service) = service_of.get(zid) {
                    into.entry(*service).or_default().extend(keys_of.iter().cloned());
                }
            }
        }
        Ok(declared)
    })
}
