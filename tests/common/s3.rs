//! A real S3-compatible server for the tests: moto's standalone server (PyPI
//! `moto[server]`, installed by scripts/setup-tools into .tools/s3-venv), on a free
//! loopback port, with one bucket, stopped on drop.
//!
//! Without it the tests that need it are skipped with a message, unless
//! `LESV_REQUIRE_S3=1` (`.ci/run` sets it), which makes its absence a failure.

use std::io::{Read, Write};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The credentials moto accepts (it checks none); the AWS SDKs still want some.
pub const ACCESS_KEY: &str = "lesv-test";
pub const SECRET_KEY: &str = "lesv-test-secret";

pub struct S3 {
    child: Child,
    pub endpoint: String,
    pub bucket: String,
}

fn moto_server() -> Option<PathBuf> {
    let here = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.tools/s3-venv/bin/moto_server");
    here.exists().then_some(here)
}

/// One plain HTTP request to the server; returns the status line.
fn request(port: u16, line: &str) -> std::io::Result<String> {
    let mut stream = std::net::TcpStream::connect(("127.0.0.1", port))?;
    stream.set_read_timeout(Some(Duration::from_secs(10)))?;
    write!(
        stream,
        "{line} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n"
    )?;
    let mut answer = String::new();
    stream.read_to_string(&mut answer)?;
    Ok(answer.lines().next().unwrap_or("").to_string())
}

impl S3 {
    /// A fresh server with bucket `lesv`, or `None` (with a message) without moto.
    pub fn start() -> Option<S3> {
        let Some(program) = moto_server() else {
            assert!(
                std::env::var("LESV_REQUIRE_S3").is_err(),
                "LESV_REQUIRE_S3 is set but .tools/s3-venv/bin/moto_server is missing (scripts/setup-tools)"
            );
            eprintln!("skipped: no S3-compatible server (scripts/setup-tools installs moto)");
            return None;
        };
        let port = super::free_port();
        let child = Command::new(program)
            .args(["-H", "127.0.0.1", "-p", &port.to_string()])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start moto_server");
        let s3 = S3 {
            child,
            endpoint: format!("http://127.0.0.1:{port}"),
            bucket: "lesv".into(),
        };
        let started = Instant::now();
        loop {
            match request(port, "PUT /lesv") {
                Ok(status) if status.contains(" 200") => break,
                Ok(status) => panic!("moto refused to create the bucket: {status}"),
                Err(_) if started.elapsed() < Duration::from_secs(60) => {
                    std::thread::sleep(Duration::from_millis(200))
                }
                Err(e) => panic!("moto_server did not come up on port {port}: {e}"),
            }
        }
        Some(s3)
    }

    /// `s3://lesv/PREFIX`.
    pub fn url(&self, prefix: &str) -> String {
        format!("s3://{}/{prefix}", self.bucket)
    }

    /// The environment a `lesv` process needs to reach the server.
    pub fn env(&self) -> Vec<(&'static str, &'static str)> {
        vec![
            ("AWS_ACCESS_KEY_ID", ACCESS_KEY),
            ("AWS_SECRET_ACCESS_KEY", SECRET_KEY),
            ("AWS_REGION", "us-east-1"),
        ]
    }

    /// The store from this process.
    pub fn volumes(&self, prefix: &str) -> lesv_store::ObjectVolumes {
        lesv_store::ObjectVolumes::connect_as(
            &self.url(prefix),
            Some(&self.endpoint),
            Some((ACCESS_KEY, SECRET_KEY)),
        )
        .unwrap()
    }
}

impl Drop for S3 {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
