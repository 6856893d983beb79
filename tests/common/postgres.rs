//! A real PostgreSQL for the tests: Debian's server binaries, a cluster initialised in a
//! scratch directory, run by an unprivileged user (`postgres` when the tests run as root)
//! on a free loopback port, and stopped on drop.
//!
//! Without PostgreSQL installed the tests that need it are skipped with a message, unless
//! `LESV_REQUIRE_POSTGRES=1` (`.ci/run` installs it and sets that), which makes its
//! absence a failure.

use std::path::{Path, PathBuf};
use std::process::Command;

pub struct Postgres {
    _dir: tempfile::TempDir,
    data: PathBuf,
    bin: PathBuf,
    pub port: u16,
    /// The user the server runs as, when the tests run as root.
    run_as: Option<String>,
}

/// The newest installed server's `bin` directory.
fn server_bin() -> Option<PathBuf> {
    let mut found: Vec<(u32, PathBuf)> = std::fs::read_dir("/usr/lib/postgresql")
        .ok()?
        .flatten()
        .filter_map(|e| {
            let version = e.file_name().to_str()?.parse::<u32>().ok()?;
            let bin = e.path().join("bin");
            bin.join("initdb").exists().then_some((version, bin))
        })
        .collect();
    found.sort();
    found.pop().map(|(_, bin)| bin)
}

impl Postgres {
    /// A fresh cluster, or `None` (with a message) when PostgreSQL is not installed.
    pub fn start() -> Option<Postgres> {
        Postgres::start_with_tls(None)
    }

    /// [`Postgres::start`] taking TLS connections too, with this certificate chain and
    /// key (PEM files).
    pub fn start_with_tls(tls: Option<(&Path, &Path)>) -> Option<Postgres> {
        let Some(bin) = server_bin() else {
            assert!(
                std::env::var("LESV_REQUIRE_POSTGRES").is_err(),
                "LESV_REQUIRE_POSTGRES is set but no PostgreSQL server is installed (apt-get install postgresql)"
            );
            eprintln!("skipped: PostgreSQL is not installed (apt-get install postgresql)");
            return None;
        };
        let root = unsafe { libc::geteuid() } == 0;
        let run_as = root.then(|| "postgres".to_string());
        let dir = tempfile::tempdir().unwrap();
        let data = dir.path().join("pgdata");
        std::fs::create_dir(&data).unwrap();
        if let Some(user) = &run_as {
            // The server refuses to run as root: its user owns the cluster and must be
            // able to reach it.
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(dir.path(), std::fs::Permissions::from_mode(0o755)).unwrap();
            let chown = Command::new("chown")
                .args([&format!("{user}:"), data.to_str().unwrap()])
                .status()
                .unwrap();
            assert!(chown.success(), "chown {user} {}", data.display());
        }
        let postgres = Postgres {
            _dir: dir,
            data,
            bin,
            port: super::free_port(),
            run_as,
        };
        postgres.run(
            "initdb",
            &[
                "-D",
                postgres.data.to_str().unwrap(),
                "-A",
                "trust",
                "-U",
                "lesv",
                "-E",
                "UTF8",
                "--no-sync",
            ],
        );
        let mut options = format!(
            "-p {} -k {} -c listen_addresses=127.0.0.1 -c fsync=off -c synchronous_commit=off -c full_page_writes=off",
            postgres.port,
            postgres.data.display()
        );
        if let Some((cert, key)) = tls {
            // The server reads them as its own user, and wants the key private.
            use std::os::unix::fs::PermissionsExt;
            for (from, name) in [(cert, "server.crt"), (key, "server.key")] {
                let to = postgres.data.join(name);
                std::fs::copy(from, &to).unwrap();
                std::fs::set_permissions(&to, std::fs::Permissions::from_mode(0o600)).unwrap();
                if let Some(user) = &postgres.run_as {
                    let chown = Command::new("chown")
                        .args([&format!("{user}:"), to.to_str().unwrap()])
                        .status()
                        .unwrap();
                    assert!(chown.success());
                }
            }
            options.push_str(" -c ssl=on -c ssl_cert_file=server.crt -c ssl_key_file=server.key");
        }
        let log = postgres.data.join("server.log");
        postgres.run(
            "pg_ctl",
            &[
                "-D",
                postgres.data.to_str().unwrap(),
                "-o",
                &options,
                "-l",
                log.to_str().unwrap(),
                "-w",
                "-t",
                "60",
                "start",
            ],
        );
        Some(postgres)
    }

    /// One of the server's programs, run as its user.
    fn command(&self, program: &str) -> Command {
        let path = self.bin.join(program);
        match &self.run_as {
            Some(user) => {
                let mut c = Command::new("runuser");
                c.args(["-u", user, "--"]).arg(&path);
                c
            }
            None => Command::new(&path),
        }
    }

    /// Runs one of the server's programs, failing the test on an error.
    fn run(&self, program: &str, args: &[&str]) {
        let out = self
            .command(program)
            .args(args)
            .current_dir(self.data.parent().unwrap_or(Path::new("/")))
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{program} {args:?} failed:\n{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }

    /// How the client programs (createdb, psql) reach the server.
    fn client_args(&self) -> [String; 6] {
        [
            "-h",
            "127.0.0.1",
            "-p",
            &self.port.to_string(),
            "-U",
            "lesv",
        ]
        .map(String::from)
    }

    /// A new, empty database and its URL.
    pub fn database(&self, name: &str) -> String {
        let out = Command::new(self.bin.join("createdb"))
            .args(self.client_args())
            .arg(name)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "createdb {name}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        format!("postgres://lesv@127.0.0.1:{}/{name}", self.port)
    }

    /// One SQL statement through psql, its rows as text (`|`-separated).
    pub fn sql(&self, database: &str, statement: &str) -> String {
        let out = Command::new(self.bin.join("psql"))
            .args(self.client_args())
            .args([
                "-d",
                database,
                "-At",
                "-v",
                "ON_ERROR_STOP=1",
                "-c",
                statement,
            ])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "psql {statement:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout).unwrap()
    }
}

impl Drop for Postgres {
    fn drop(&mut self) {
        let _ = self
            .command("pg_ctl")
            .args(["-D", self.data.to_str().unwrap(), "-m", "immediate", "stop"])
            .output();
    }
}
